r"""Steady-state Kalman observer on the measurements ``[q, u10]`` (paper, Section 4.2).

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
    natural choice for the crank: it estimates a constant torque bias (friction, an offset in
    the drive), which a controller using the estimate can then cancel to track ``q`` without
    offset.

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
solution of the discrete algebraic Riccati equation, here solved for :math:`A/\alpha` with
:math:`\alpha` = ``ObserverConfig.convergence_radius``, so that it is the covariance of a
fading-memory filter and the true one only for :math:`\alpha = 1`). The estimation error
obeys :math:`e(k|k) = (I - L C) A\, e(k-1|k-1)`, whose poles lie inside :math:`|z| < \alpha`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numba
import numpy as np

from flexmpc_ros.config import config_field as _f
from flexmpc_ros.config import validate_fields
from flexmpc_ros.control.riccati import solve_filter_riccati
from flexmpc_ros.model.linear import LinearSystem

DISTURBANCE_MODELS = ("none", "output", "input")

# Output names of the plant (docs/design.md) and the config field holding each one's noise.
# Every mid-span deflection output (u10_erls, u10_chord, u10_local) shares the u10 settings.
_U10_OUTPUTS = ("u10_erls", "u10_chord", "u10_local")
_MEAS_NOISE_FIELD = {"q": "q_noise_std_rad", **{k: "u10_noise_std_m" for k in _U10_OUTPUTS}}
_OUTPUT_DIST_FIELD = {
    "q": "output_disturbance_std_q_rad",
    **{k: "output_disturbance_std_u10_m" for k in _U10_OUTPUTS},
}


@dataclass(frozen=True)
class ObserverConfig:
    r"""Noise model and speed of :class:`KalmanObserver` (standard deviations per sample).

    The covariances are those of the discrete model at the observer's own period ``dt_s``
    (so they change meaning with ``dt_s``), with :math:`s` the ``state_noise_scale``:

    .. math::
        Q = \operatorname{blkdiag}\Bigl(\sigma_\tau^2 \bigl(B B^T
            + s^2 \operatorname{diag}(B B^T)\bigr),\; \sigma_d^2 I\Bigr), \qquad
        R = \operatorname{diag}(\sigma_q^2, \sigma_{u10}^2)

    and the gain is the Kalman gain of the model with :math:`A/\alpha`
    (``convergence_radius``), which places every pole of the estimation error dynamics inside
    :math:`|z| < \alpha` (Anderson and Moore, "Optimal Filtering", exponential data weighting).

    Why these defaults (fast observer at 1 kHz on this plant: rigid double integrator in
    ``q``, reflected inertia about 0.026 kg m^2, elastic modes near 39 Hz and 59 Hz with
    damping ratio about 0.003, further modes up to several kHz):

    - The measurement noise is that of a real encoder and strain gauge (1e-5 rad, about one
      count of a 19-bit encoder; 1e-6 m). With the torque noise at 0.2 N m the filter is
      already in the "accurate sensors" regime: making the sensors better or the torque noise
      larger hardly changes the gain, so these two set the noise scale, not the speed.
    - Torque noise alone is rank one: the filter then believes the elastic modes move only in
      the pattern the torque excites. With two sensors for 24 elastic states, the 59 Hz mode
      (weakly seen at the follower mid-span) and the 168 Hz one then converge with a pole at
      about 0.986 per step (70 ms). ``state_noise_scale = 1`` gives every state independent
      noise of the size the torque gives it; that alone leaves the same slow poles.
    - What sets the speed is ``convergence_radius``. With 0.8 the slowest error pole is 0.79
      per step (4 ms time constant) and, on the linearized plant at q0 = 0, an estimate
      started at -1.3 times a vibrating state brings the errors of q, u10 within 10 % of
      their amplitude at once and those of u2, u12 and the velocities within 13 to 18 ms
      (26 states seen through 2 outputs need at least 13 samples to reconstruct; smaller
      radii gain little: 0.5 gives 10 to 14 ms). The price is noise: the
      velocity estimates' noise from the sensors grows about 3-fold over the standard
      Kalman filter's (``convergence_radius = 1``).
    - The disturbance noise is small next to the torque and sensor noise, so that the
      disturbance states take up steady offsets rather than vibration; with
      ``convergence_radius < 1`` they still converge within that radius.
    """

    #: Named tunings (:func:`flexmpc_ros.config.preset`). ``"closed_loop"``: the plain
    #: steady-state Kalman filter (``convergence_radius = 1``), for the closed loop: the faster
    #: default (radius 0.8, used by the observer study) converges in ~15 ms but leaves the loop
    #: unstable under the paper's L1 and E mismatches.
    PRESETS: ClassVar[dict[str, dict]] = {"closed_loop": dict(convergence_radius=1.0)}

    torque_noise_std_nm: float = _f(
        0.2, "process noise on the torque input, entering through B (model error, torque "
        "ripple); must be > 0", "N m", 1e-15)
    state_noise_scale: float = _f(
        1.0, "independent noise on every plant state, as a multiple of the standard deviation "
        "the torque noise gives that state: Q += (scale * torque_noise_std)^2 * diag(B B^T); 0 "
        "keeps the torque noise alone (rank one)", "1", 0.0)
    convergence_radius: float = _f(
        0.8, "prescribed degree of stability alpha: the gain is the Kalman gain of the model "
        "with A/alpha (exponential data weighting, a fading-memory filter), so every pole of "
        "the estimation error dynamics lies inside |z| < alpha; 1 gives the standard Kalman "
        "filter", "1", 0.05, 1.0)
    q_noise_std_rad: float = _f(1e-5, "measurement noise of the crank encoder q", "rad", 1e-15)
    u10_noise_std_m: float = _f(
        1e-6, "measurement noise of the follower mid-span deflection u10", "m", 1e-15)
    disturbance: str = _f(
        "none", "offset-free disturbance model: 'none', 'output' (integrators on the measured "
        "outputs) or 'input' (integrator on the torque)", choices=DISTURBANCE_MODELS)
    output_disturbance_std_q_rad: float = _f(
        1e-6, "noise driving the integrated output disturbance on q (disturbance='output')",
        "rad", 1e-15)
    output_disturbance_std_u10_m: float = _f(
        1e-7, "noise driving the integrated output disturbance on u10_local "
        "(disturbance='output')", "m", 1e-15)
    input_disturbance_std_nm: float = _f(
        0.01, "noise driving the integrated torque disturbance (disturbance='input')", "N m",
        1e-15)

    def __post_init__(self):
        validate_fields(self)


@numba.njit(cache=True, nogil=True)
def _kalman_update(A, B, C, D, L, x, u, y, use_y, from_prior, x_out, innov):
    """One current-estimator period on arrays (compiled: small products in numpy cost more in
    call overhead than in arithmetic). Returns 0: corrected with ``y``; 1: predict only; 2:
    the prediction is not finite (``x_out`` untouched).

    ``from_prior``: ``x`` is already the prior (the first step after a reset). A non-finite
    entry of ``u`` makes the input zero (written into ``u``) and the step predict only; a
    non-finite entry of ``y`` makes it predict only."""
    n = x.shape[0]
    m = u.shape[0]
    p = innov.shape[0]
    for j in range(m):
        if not math.isfinite(u[j]):
            u[:] = 0.0
            use_y = False
            break
    if use_y:
        for i in range(p):
            if not math.isfinite(y[i]):
                use_y = False
                break
    prior = np.empty(n)
    if from_prior:
        prior[:] = x
    else:
        for i in range(n):
            s = 0.0
            for j in range(n):
                s += A[i, j] * x[j]
            for j in range(m):
                s += B[i, j] * u[j]
            prior[i] = s
    for i in range(n):
        if not math.isfinite(prior[i]):
            return 2
    if use_y:
        for i in range(p):
            s = y[i]
            for j in range(n):
                s -= C[i, j] * prior[j]
            for j in range(m):
                s -= D[i, j] * u[j]
            innov[i] = s
        ok = True
        new = np.empty(n)
        for i in range(n):
            s = prior[i]
            for j in range(p):
                s += L[i, j] * innov[j]
            new[i] = s
            if not math.isfinite(s):
                ok = False
        if ok:
            x_out[:] = new
            return 0
    x_out[:] = prior
    return 1


def warm_up() -> None:
    """Compile (or load from numba's cache) the Kalman update for float64 arrays."""
    z = np.zeros((2, 2))
    _kalman_update(z, z[:, :1].copy(), z.copy(), z[:, :1].copy(), z.copy(), np.zeros(2),
                   np.zeros(1), np.zeros(2), True, False, np.empty(2), np.empty(2))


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
        Discrete plant model (``dt_s`` set), outputs named ``"q"`` and/or a u10
        (``"u10_erls"``, ``"u10_chord"``, ``"u10_local"``).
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
        Steady a-priori error covariance (DARE solution for :math:`A/\\alpha`).
    spectral_radius : float
        Largest pole magnitude of the error dynamics :math:`(I - L C) A`, below
        ``convergence_radius``.
    riccati_method : str
        ``"scipy"`` or ``"doubling"`` (see :func:`solve_filter_riccati`).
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
        If ``sys`` is continuous, has an output other than ``"q"`` and a u10, or the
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
        BBt = sys.B @ sys.B.T
        Q[:n_plant, :n_plant] = config.torque_noise_std_nm**2 * (
            BBt + config.state_noise_scale**2 * np.diag(np.diag(BBt))
        )
        Q[n_plant:, n_plant:] = np.diag(q_dist**2)
        R = np.diag([getattr(config, _MEAS_NOISE_FIELD[name]) ** 2 for name in sys.output_names])
        alpha = config.convergence_radius
        P, self.riccati_method = solve_filter_riccati(A / alpha, C, Q, R)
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
        aug = self.augmented
        self._A, self._B, self._C, self._D, self._L = aug.A, aug.B, aug.C, aug.D, L
        self._m, self._p = aug.ninputs, aug.noutputs
        self._y_none = np.zeros(self._p)
        # compile (or load from numba's cache) the update now, not in the first period
        _kalman_update(self._A, self._B, self._C, self._D, self._L, np.zeros(aug.nstates),
                       np.zeros(self._m), self._y_none, True, False, np.empty(aug.nstates),
                       np.empty(self._p))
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
        m = self._m
        if m == 1 and type(u_prev) is float:        # the common case, without conversions
            return np.array((u_prev,))
        # a copy: the kernel zeroes a non-finite input in place
        u = np.array(u_prev, dtype=float).reshape(-1) if np.ndim(u_prev) <= 1 else None
        if u is None or u.shape[0] != m:
            raise ValueError(f"u_prev must be a scalar or shape ({m},), got {np.shape(u_prev)}")
        return u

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
        y = np.asarray(y, dtype=float)
        if y.shape != (self._p,):
            raise ValueError(f"y must have shape ({self._p},), got {y.shape}")
        return self._advance(self._input(u_prev), y)   # the kernel checks both for finiteness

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
        return self._advance(self._input(u_prev), None)

    def _advance(self, u: np.ndarray, y: np.ndarray | None) -> np.ndarray:
        x_new = np.empty(self._x.shape[0])
        innovation = np.empty(self._p)
        code = _kalman_update(self._A, self._B, self._C, self._D, self._L, self._x, u,
                              self._y_none if y is None else y, y is not None,
                              self._prior_pending, x_new, innovation)
        self._prior_pending = False
        if code == 0:
            self._x = x_new
            self.last_innovation = innovation
            self.last_step_predict_only = False
        else:
            if code == 1:
                self._x = x_new
            self.last_innovation = np.full(self._p, np.nan)
            self.last_step_predict_only = True
            self.n_predict_only += 1
        return self._x.copy()
