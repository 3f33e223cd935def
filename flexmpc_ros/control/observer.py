r"""Steady-state Kalman observer on the measurements ``[q, u10_local]`` (paper, Section 4.2).

The paper estimates the full state of the linearized plant, together with the state of a
measurement-noise/disturbance model, with a "standard Kalman asymptotic estimator" in the
*current estimator* form of its eq. (15). This module does the same with an optional
offset-free disturbance model in the manner of MATLAB's MPC Toolbox:

``disturbance="none"``
    the plant model alone.
``disturbance="output"``
    integrated white noise on each measured output, :math:`y = C x + D u + d_y`,
    :math:`d_{y,k+1} = d_{y,k} + w_{y,k}`; states ``"d_<output name>"``. An output whose
    integrator would make the augmented model unobservable at :math:`z = 1` (an integrating
    output: the crank angle ``q`` of this plant, a rigid double integrator, cannot tell a
    constant offset from a constant position) gets no integrator; :attr:`KalmanObserver.
    disturbance_names` lists those that were added.
``disturbance="input"``
    integrated white noise added to each input, :math:`x_{k+1} = A x_k + B (u_k + d_{u,k})`,
    :math:`d_{u,k+1} = d_{u,k} + w_{u,k}`; states ``"d_<input name>"`` (``"d_tau"``). This is the
    natural choice for the crank: it estimates a constant torque bias (friction, gain error
    during a hold) and gives offset-free tracking of ``q``.

The MPC predicts with :attr:`KalmanObserver.augmented` and starts its prediction from the
estimate returned by :meth:`KalmanObserver.step`; the disturbance states are then part of its
initial state and, having no input, stay constant over the horizon.

Timing (docs/design.md): at :math:`t_k` the observer gets the measurement :math:`y_k` and the
command :math:`u_{k-1}` that was held over the previous period, predicts with it and corrects:

.. math::
    \hat x(k|k-1) &= A \hat x(k-1|k-1) + B u_{k-1} \\
    \hat x(k|k) &= \hat x(k|k-1) + L\,\bigl(y_k - C \hat x(k|k-1) - D u_{k-1}\bigr) \\
    L &= P C^T (C P C^T + R)^{-1}, \qquad
    P = A P A^T - A P C^T (C P C^T + R)^{-1} C P A^T + Q

(all matrices of the augmented model; :math:`P` is the steady a-priori covariance, the
solution of the discrete algebraic Riccati equation). The estimation error obeys
:math:`e(k|k) = (I - L C) A\, e(k-1|k-1)`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np
import scipy.linalg

from flexmpc_ros.model.linear import LinearSystem

DISTURBANCE_MODELS = ("none", "output", "input")

# Output names of the plant (docs/design.md) and the config field holding each one's noise.
_MEAS_NOISE_FIELD = {"q": "q_noise_std_rad", "u10_local": "u10_noise_std_m"}
_OUTPUT_DIST_FIELD = {"q": "output_disturbance_std_q_rad", "u10_local": "output_disturbance_std_u10_m"}


@dataclass(frozen=True)
class ObserverConfig:
    r"""Noise model of :class:`KalmanObserver` (all standard deviations per sample).

    The covariances are those of the discrete model at the observer's own period ``dt_s``:

    .. math::
        Q = \operatorname{blkdiag}\bigl(\sigma_\tau^2 B B^T + \sigma_x^2 I,\;
        \sigma_d^2 I\bigr), \qquad R = \operatorname{diag}(\sigma_q^2, \sigma_{u10}^2)

    They are tuning knobs as much as physics. The defaults aim at a *fast* observer at 1 kHz
    on this plant (rigid double integrator in ``q`` with reflected inertia about
    0.026 kg m^2, elastic modes near 39 Hz and 59 Hz with damping ratio about 0.003): the
    measurement noise is the size of a real encoder's and strain gauge's resolution
    (1e-5 rad, 1e-6 m), and the torque noise, 0.2 N m, puts the rigid-body observer poles
    near :math:`\sqrt{\sigma_\tau / (J \sigma_q)} \approx 900` rad/s (about 140 Hz), well above
    the elastic modes and below the 500 Hz Nyquist frequency, so that an estimate started at
    -1.3 times the true state converges within a few milliseconds (paper, Section 4.2). A
    small diagonal state noise keeps every mode in the Kalman gain, also those the torque
    hardly excites, which would otherwise converge only with the structure's own damping.
    """

    torque_noise_std_nm: float = field(
        default=0.2,
        metadata={
            "doc": "process noise on the torque input, entering through B (model error, "
            "torque ripple)",
            "unit": "N m",
            "min": 0.0,
        },
    )
    state_noise_std: float = field(
        default=1e-6,
        metadata={
            "doc": "diagonal process noise added to every plant state, in that state's own SI "
            "unit per sample (m, rad, m/s, rad/s)",
            "unit": "state unit",
            "min": 0.0,
        },
    )
    q_noise_std_rad: float = field(
        default=1e-5,
        metadata={"doc": "measurement noise of the crank encoder q", "unit": "rad", "min": 1e-15},
    )
    u10_noise_std_m: float = field(
        default=1e-6,
        metadata={
            "doc": "measurement noise of the follower mid-span deflection u10_local",
            "unit": "m",
            "min": 1e-15,
        },
    )
    disturbance: str = field(
        default="none",
        metadata={
            "doc": "offset-free disturbance model: 'none', 'output' (integrators on the "
            "measured outputs) or 'input' (integrator on the torque)",
            "unit": "",
        },
    )
    output_disturbance_std_q_rad: float = field(
        default=1e-6,
        metadata={
            "doc": "noise driving the integrated output disturbance on q (disturbance='output')",
            "unit": "rad",
            "min": 1e-15,
        },
    )
    output_disturbance_std_u10_m: float = field(
        default=1e-7,
        metadata={
            "doc": "noise driving the integrated output disturbance on u10_local "
            "(disturbance='output')",
            "unit": "m",
            "min": 1e-15,
        },
    )
    input_disturbance_std_nm: float = field(
        default=0.01,
        metadata={
            "doc": "noise driving the integrated torque disturbance (disturbance='input')",
            "unit": "N m",
            "min": 1e-15,
        },
    )

    def __post_init__(self):
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "disturbance":
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"ObserverConfig.{f.name} must be a real number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"ObserverConfig.{f.name} must be finite, got {value!r}")
            lo = f.metadata.get("min")
            if lo is not None and value < lo:
                raise ValueError(f"ObserverConfig.{f.name} must be >= {lo}, got {value!r}")
        if self.disturbance not in DISTURBANCE_MODELS:
            raise ValueError(
                f"ObserverConfig.disturbance must be one of {DISTURBANCE_MODELS}, "
                f"got {self.disturbance!r}"
            )


def _unobservable_at_one(A: np.ndarray, C: np.ndarray) -> bool:
    """PBH test: True if some mode at z = 1 is unobservable from C."""
    n = A.shape[0]
    M = np.vstack([A - np.eye(n), C])
    s = np.linalg.svd(M, compute_uv=False)
    tol = max(M.shape) * np.finfo(float).eps * max(s[0], 1.0) * 1e3
    return bool(s[-1] <= tol)


class KalmanObserver:
    """Steady-state Kalman filter, current-estimator form, with optional disturbance model.

    Parameters
    ----------
    sys : LinearSystem
        Discrete plant model (``dt_s`` set), outputs named ``"q"`` and/or ``"u10_local"``.
    config : ObserverConfig
        Noise model and disturbance model.

    Attributes
    ----------
    augmented : LinearSystem
        ``sys`` with the disturbance states appended (the model the MPC predicts with).
    disturbance_names : tuple of str
        Names of the appended states (empty for ``disturbance="none"``).
    gain : ndarray, shape ``(nstates, noutputs)``
        Kalman gain :math:`L` of the current-estimator form.
    P : ndarray, shape ``(nstates, nstates)``
        Steady a-priori error covariance (DARE solution).
    Q, R : ndarray
        Process ``(nstates, nstates)`` and measurement ``(noutputs, noutputs)`` covariances.
    last_innovation : ndarray, shape ``(noutputs,)``
        :math:`y_k - C \\hat x(k|k-1) - D u_{k-1}` of the last step (NaN on predict-only steps).
    last_step_predict_only : bool
        True if the last step did not use a measurement.
    n_predict_only : int
        Number of predict-only steps since construction or :meth:`reset`.

    Raises
    ------
    ValueError
        If ``sys`` is continuous, has an output other than ``"q"`` and ``"u10_local"``, or the
        augmented model is not detectable (no stabilizing Riccati solution).
    """

    def __init__(self, sys: LinearSystem, config: ObserverConfig | None = None):
        if config is None:
            config = ObserverConfig()
        if not isinstance(config, ObserverConfig):
            raise ValueError(f"config must be an ObserverConfig, got {type(config).__name__}")
        if not isinstance(sys, LinearSystem):
            raise ValueError(f"sys must be a LinearSystem, got {type(sys).__name__}")
        if not sys.is_discrete:
            raise ValueError("sys must be discrete (dt_s set); call sys.discretize(dt_s) first")
        for name in sys.output_names:
            if name not in _MEAS_NOISE_FIELD:
                raise ValueError(
                    f"output {name!r} has no measurement-noise setting; expected outputs among "
                    f"{tuple(_MEAS_NOISE_FIELD)}"
                )
        self.config = config
        self.sys = sys
        self.augmented, self.disturbance_names, q_dist = self._augment(sys, config)

        A, C = self.augmented.A, self.augmented.C
        n_plant, n = sys.nstates, self.augmented.nstates
        Q = np.zeros((n, n))
        Q[:n_plant, :n_plant] = config.torque_noise_std_nm**2 * (sys.B @ sys.B.T)
        Q[:n_plant, :n_plant] += config.state_noise_std**2 * np.eye(n_plant)
        Q[n_plant:, n_plant:] = np.diag(q_dist**2)
        R = np.diag([getattr(config, _MEAS_NOISE_FIELD[name]) ** 2 for name in sys.output_names])
        try:
            P = scipy.linalg.solve_discrete_are(A.T, C.T, Q, R)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise ValueError(
                f"no stabilizing Kalman gain for this model and noise setting "
                f"(disturbance={config.disturbance!r}): {exc}"
            ) from exc
        P = 0.5 * (P + P.T)
        L = np.linalg.solve(C @ P @ C.T + R, C @ P).T
        if not np.all(np.isfinite(L)):
            raise ValueError("the Kalman gain is not finite; check the noise setting")
        rho = float(np.max(np.abs(np.linalg.eigvals((np.eye(n) - L @ C) @ A))))
        if not rho < 1.0:
            raise ValueError(
                f"the estimation error dynamics are not stable (spectral radius {rho:.6f} >= 1); "
                f"the augmented model is not detectable"
            )
        for arr in (Q, R, P, L):
            arr.setflags(write=False)
        self.Q, self.R, self.P, self.gain = Q, R, P, L
        self.spectral_radius = rho
        self.reset()

    @staticmethod
    def _augment(sys: LinearSystem, config: ObserverConfig):
        n, m, p = sys.nstates, sys.ninputs, sys.noutputs
        if config.disturbance == "none":
            return sys, (), np.zeros(0)
        if config.disturbance == "input":
            A = np.block([[sys.A, sys.B], [np.zeros((m, n)), np.eye(m)]])
            B = np.vstack([sys.B, np.zeros((m, m))])
            C = np.hstack([sys.C, sys.D])
            names = tuple(f"d_{u}" for u in sys.input_names)
            if _unobservable_at_one(A, C):
                raise ValueError(
                    "the input disturbance model is not observable from the outputs "
                    f"{sys.output_names}; use disturbance='output' or 'none'"
                )
            std = np.full(m, config.input_disturbance_std_nm)
            aug = LinearSystem(
                A, B, C, sys.D, sys.dt_s,
                sys.state_names + names, sys.input_names, sys.output_names,
            )
            return aug, names, std
        # "output": add integrators one output at a time, keeping observability at z = 1.
        kept: list[int] = []
        for j in range(p):
            trial = kept + [j]
            k = len(trial)
            A = np.block([[sys.A, np.zeros((n, k))], [np.zeros((k, n)), np.eye(k)]])
            E = np.zeros((p, k))
            E[trial, np.arange(k)] = 1.0
            if not _unobservable_at_one(A, np.hstack([sys.C, E])):
                kept = trial
        k = len(kept)
        A = np.block([[sys.A, np.zeros((n, k))], [np.zeros((k, n)), np.eye(k)]])
        B = np.vstack([sys.B, np.zeros((k, m))])
        E = np.zeros((p, k))
        E[kept, np.arange(k)] = 1.0
        names = tuple(f"d_{sys.output_names[j]}" for j in kept)
        std = np.array([getattr(config, _OUTPUT_DIST_FIELD[sys.output_names[j]]) for j in kept])
        aug = LinearSystem(
            A, B, np.hstack([sys.C, E]), sys.D, sys.dt_s,
            sys.state_names + names, sys.input_names, sys.output_names,
        )
        return aug, names, std

    @property
    def nstates(self) -> int:
        """Number of estimated states (plant plus disturbance)."""
        return self.augmented.nstates

    @property
    def x_hat(self) -> np.ndarray:
        """Current estimate, shape ``(nstates,)`` (a copy)."""
        return self._x.copy()

    def reset(self, x0_hat=None) -> None:
        """Restart the estimate.

        Parameters
        ----------
        x0_hat : array, shape ``(nstates,)`` or ``(sys.nstates,)``, optional
            Prior estimate :math:`\\hat x(0|-1)` for the first measurement; a plant-sized
            vector gets zero disturbance states appended. Default zero. The first
            :meth:`step` after a reset corrects this prior without predicting.
        """
        n, n_plant = self.nstates, self.sys.nstates
        if x0_hat is None:
            x = np.zeros(n)
        else:
            x = np.array(x0_hat, dtype=float).reshape(-1) if np.ndim(x0_hat) <= 1 else None
            if x is None or x.shape[0] not in (n, n_plant):
                raise ValueError(
                    f"x0_hat must have shape ({n},) or ({n_plant},), got {np.shape(x0_hat)}"
                )
            if not np.all(np.isfinite(x)):
                raise ValueError("x0_hat must be finite")
            if x.shape[0] == n_plant and n != n_plant:
                x = np.concatenate([x, np.zeros(n - n_plant)])
        self._x = x
        self._prior_pending = True
        self.last_innovation = np.full(self.augmented.noutputs, np.nan)
        self.last_step_predict_only = False
        self.n_predict_only = 0

    def _input(self, u_prev) -> np.ndarray:
        m = self.augmented.ninputs
        u = np.asarray(u_prev, dtype=float).reshape(-1) if np.ndim(u_prev) <= 1 else None
        if u is None or u.shape[0] != m:
            raise ValueError(f"u_prev must be a scalar or shape ({m},), got {np.shape(u_prev)}")
        return u

    def _predict(self, u: np.ndarray) -> np.ndarray:
        if self._prior_pending:
            return self._x.copy()
        return self.augmented.A @ self._x + self.augmented.B @ u

    def step(self, y, u_prev) -> np.ndarray:
        """One period: predict with ``u_prev``, correct with ``y``; return :math:`\\hat x(k|k)`.

        Parameters
        ----------
        y : array, shape ``(noutputs,)``
            Measurement :math:`y_k` in the order of ``sys.output_names`` (``[q_rad,
            u10_local_m]`` for the plant).
        u_prev : float or array, shape ``(ninputs,)``
            Command :math:`u_{k-1}` held over the previous period [N m].

        Returns
        -------
        ndarray, shape ``(nstates,)``
            The corrected estimate (a copy). If ``y`` or ``u_prev`` has a non-finite entry the
            step is predict-only (with ``u_prev`` replaced by zero if it is the non-finite
            one), ``last_step_predict_only`` is set and ``n_predict_only`` counts it. The
            estimate stays finite: should an update overflow, the step falls back to the
            prediction, and if that overflows too, to the previous estimate.

        Raises
        ------
        ValueError
            If ``y`` or ``u_prev`` has the wrong size.
        """
        p = self.augmented.noutputs
        y = np.asarray(y, dtype=float)
        if y.shape != (p,):
            raise ValueError(f"y must have shape ({p},), got {y.shape}")
        u = self._input(u_prev)
        u_ok = bool(np.all(np.isfinite(u)))
        if not u_ok:
            u = np.zeros_like(u)
        if not (u_ok and np.all(np.isfinite(y))):
            return self._advance(u, None)
        return self._advance(u, y)

    def step_predict_only(self, u_prev) -> np.ndarray:
        """One period without a measurement (stale or lost): :math:`\\hat x(k|k-1)`.

        Parameters
        ----------
        u_prev : float or array, shape ``(ninputs,)``
            Command held over the previous period [N m]; non-finite entries count as zero.

        Returns
        -------
        ndarray, shape ``(nstates,)``
            The predicted estimate (a copy); counted in ``n_predict_only``.
        """
        u = self._input(u_prev)
        if not np.all(np.isfinite(u)):
            u = np.zeros_like(u)
        return self._advance(u, None)

    def _advance(self, u: np.ndarray, y: np.ndarray | None) -> np.ndarray:
        with np.errstate(over="ignore", invalid="ignore"):
            prior = self._predict(u)
            x_new = None
            if y is not None and np.all(np.isfinite(prior)):
                aug = self.augmented
                innovation = y - aug.C @ prior - aug.D @ u
                x_new = prior + self.gain @ innovation
                if not np.all(np.isfinite(x_new)):
                    x_new = None
        self._prior_pending = False
        if x_new is not None:
            self._x = x_new
            self.last_innovation = innovation
            self.last_step_predict_only = False
        else:
            if np.all(np.isfinite(prior)):
                self._x = prior
            self.last_innovation = np.full(self.augmented.noutputs, np.nan)
            self.last_step_predict_only = True
            self.n_predict_only += 1
        return self._x.copy()
