r"""Constrained linear MPC of the crank torque (paper, Section 5), solved with OSQP.

The controller predicts with a discrete :class:`~flexmpc_ros.model.linear.LinearSystem`
(the observer's augmented model, eq. 16-18) and optimizes the torque *moves*
:math:`\Delta\tau(k+j) = \tau(k+j) - \tau(k+j-1)`, :math:`j = 0 \dots H_c-1`; after the control
horizon the torque is held. With the stacked outputs written as in Maciejowski (eq. 25),

.. math::
    \mathcal{Y}(k) = \Psi\,\hat x(k|k) + \Upsilon\,\tau(k-1) + \Theta\,\Delta\mathcal{U}(k),

the quadratic program solved every period is

.. math::
    \min_{\Delta\mathcal U,\ \sigma_q,\ \sigma_u}\ &\sum_{i=1}^{H_p}
        w_q\,(r - \hat q(k+i))^2 + w_{u10}\,\hat u_{10}(k+i)^2
        + \sum_{j=0}^{H_c-1} w_{\Delta\tau}\,\Delta\tau(k+j)^2
        + \sum_{i=0}^{H_p-1} w_\tau\,\tau(k+i)^2 \\
        &+ \rho_{1,q}\,\sigma_q + \rho_{2,q}\,\sigma_q^2
         + \rho_{1,u}\,\sigma_u + \rho_{2,u}\,\sigma_u^2 \\
    \text{s.t.}\ & |\tau(k+j)| \le \tau_{max},\quad |\Delta\tau(k+j)| \le \Delta\tau_{max}
        \quad (j < H_c,\ \text{hard}) \\
    & q_{min} - \sigma_q \le \hat q(k+i) \le q_{max} + \sigma_q,\quad
      |\hat u_{10}(k+i)| \le u_{10,max} + \sigma_u \quad (i = 1\dots H_p,\ \text{soft}) \\
    & \sigma_q \ge 0,\ \sigma_u \ge 0 .

The soft constraints share one slack per signal (the largest violation over the horizon) with an
exact :math:`\ell_1` penalty plus a small quadratic, so the QP is always feasible and the
constraints are met exactly whenever they can be (provided the :math:`\ell_1` weight exceeds the
constraint's multiplier). The only hard constraints act on the torque, and they are always
compatible (see :meth:`MpcController.step` for the case of a previous torque outside the limits).

Solver: the condensed QP (decision vector of ``hc + 2`` entries) is set up once in OSQP; per step
only the linear cost and the bounds change (``update(q=, l=, u=)``), the solver is warm-started
from its previous solution, and the status is checked after every solve. A failed solve (status
other than *solved* / *solved inaccurate*, or a non-finite result) applies the next move of the
last successful plan (a shifted plan), clamped to the limits.

Delay (``delay_steps = 1``): the torque computed from the measurement of period :math:`k` is
applied one period later, so during period :math:`k` the plant still runs on
:math:`\tau(k-1)`. The prediction model is then augmented with the torque being applied,

.. math::
    \begin{bmatrix} x \\ \tau_{app} \end{bmatrix}_{k+1} =
    \begin{bmatrix} A & B \\ 0 & 0 \end{bmatrix}
    \begin{bmatrix} x \\ \tau_{app} \end{bmatrix}_k +
    \begin{bmatrix} 0 \\ 1 \end{bmatrix} \tau_k,\qquad
    y_k = \begin{bmatrix} C & D \end{bmatrix}
          \begin{bmatrix} x \\ \tau_{app} \end{bmatrix}_k ,

with :math:`\tau_{app}(k) = \tau(k-1)` (the previous command, known to the controller).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields, replace

import numpy as np
import osqp
import scipy.sparse as sp

from flexmpc_ros.model.linear import LinearSystem

#: OSQP treats bounds at or beyond this magnitude as infinite.
OSQP_INFTY = float(osqp.constant("OSQP_INFTY"))
_SOLVED = (int(osqp.SolverStatus.OSQP_SOLVED), int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE))
#: ``time_limit`` OSQP uses when none is wanted (it rejects 0).
_NO_TIME_LIMIT_S = 1e10


def _f(default, doc: str, unit: str = "", lo=None, hi=None, *, lo_open: bool = False):
    md = {"doc": doc, "unit": unit}
    if lo is not None:
        md["min"] = lo
    if hi is not None:
        md["max"] = hi
    if lo_open:
        md["min_exclusive"] = True
    return field(default=default, metadata=md)


def _validate(obj) -> None:
    """Check the fields of a config dataclass against their metadata.

    Booleans must be ``bool``, strings non-empty ``str``, integers ``int``; numbers must not be
    NaN and must lie within ``min``/``max`` (infinite values pass only where the bounds allow
    them). Raises ``ValueError`` naming the field, the expected and the actual value.
    """
    name = type(obj).__name__
    for f in fields(obj):
        v = getattr(obj, f.name)
        md = f.metadata
        unit = f" {md['unit']}" if md.get("unit") else ""
        if isinstance(f.default, bool):
            if not isinstance(v, (bool, np.bool_)):
                raise ValueError(f"{name}.{f.name} must be a bool, got {v!r}")
            continue
        if isinstance(f.default, str):
            if not isinstance(v, str) or not v:
                raise ValueError(f"{name}.{f.name} must be a non-empty string, got {v!r}")
            continue
        if isinstance(f.default, int):
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
                raise ValueError(f"{name}.{f.name} must be an integer, got {v!r}")
        elif isinstance(v, (bool, np.bool_)) or not isinstance(
            v, (int, float, np.integer, np.floating)
        ):
            raise ValueError(f"{name}.{f.name} must be a number, got {v!r}")
        if math.isnan(v):
            raise ValueError(f"{name}.{f.name} must be a number, got {v!r}")
        lo, hi = md.get("min", -math.inf), md.get("max", math.inf)
        if md.get("min_exclusive") and not v > lo:
            raise ValueError(f"{name}.{f.name} must be > {lo}{unit}, got {v!r}")
        if v < lo:
            raise ValueError(f"{name}.{f.name} must be >= {lo}{unit}, got {v!r}")
        if v > hi:
            raise ValueError(f"{name}.{f.name} must be <= {hi}{unit}, got {v!r}")


@dataclass(frozen=True)
class MpcConfig:
    """Horizons, weights, limits and solver settings of :class:`MpcController`.

    Weights are per prediction step, in the units of the squared signal; only their ratios
    matter (the QP is normalized internally). The soft-constraint weights are in the same cost
    units as the tracking term. Limits set to ``inf`` are absent from the QP.
    """

    hp: int = _f(55, "prediction horizon H_p", "steps", 1, 5000)
    hc: int = _f(5, "control horizon H_c (number of torque moves; held afterwards)", "steps",
                 1, 500)
    w_q: float = _f(1.0, "weight on the squared crank tracking error (r - q)^2", "1/rad^2",
                    0.0, 1e15)
    w_u10: float = _f(1.0e5, "weight on the squared mid-span deflection u10_local^2", "1/m^2",
                      0.0, 1e20)
    w_dtau: float = _f(1.0e-4, "weight on the squared torque move dtau^2", "1/(N m)^2",
                       0.0, 1e15)
    w_tau: float = _f(0.0, "weight on the squared torque tau^2 over the prediction horizon",
                      "1/(N m)^2", 0.0, 1e15)
    tau_max_nm: float = _f(5.0, "hard torque limit |tau| <= tau_max", "N m", 0.0, 1e6,
                           lo_open=True)
    dtau_max_nm: float = _f(5.0, "hard limit on the torque move per period |dtau| <= dtau_max",
                            "N m", 0.0, 1e6, lo_open=True)
    q_min_rad: float = _f(-math.inf, "soft lower limit on the predicted crank angle "
                          "(-inf: none)", "rad")
    q_max_rad: float = _f(math.inf, "soft upper limit on the predicted crank angle (inf: none)",
                          "rad")
    u10_max_m: float = _f(math.inf, "soft limit |u10_local| <= u10_max on the predicted "
                          "deflection (inf: none)", "m", 0.0, math.inf, lo_open=True)
    soft_q_l1: float = _f(1.0e4, "exact (l1) penalty on the q-limit slack", "1/rad", 0.0, 1e20)
    soft_q_l2: float = _f(1.0e2, "quadratic penalty on the q-limit slack", "1/rad^2", 0.0, 1e20)
    soft_u10_l1: float = _f(1.0e7, "exact (l1) penalty on the u10-limit slack", "1/m",
                            0.0, 1e25)
    soft_u10_l2: float = _f(1.0e7, "quadratic penalty on the u10-limit slack", "1/m^2",
                            0.0, 1e25)
    delay_steps: int = _f(0, "periods between measurement and applied torque the model "
                          "accounts for (0 or 1)", "steps", 0, 1)
    max_consecutive_failures: int = _f(10, "consecutive failed steps after which the result "
                                       "asks for a safe stop", "steps", 1, 10**9)
    eps_abs: float = _f(1.0e-5, "OSQP absolute tolerance (on the normalized QP)", "",
                        0.0, 1.0, lo_open=True)
    eps_rel: float = _f(1.0e-5, "OSQP relative tolerance", "", 0.0, 1.0)
    max_iter: int = _f(200, "OSQP iteration limit per solve", "", 1, 10**7)
    time_limit_s: float = _f(0.0, "OSQP run-time limit per solve (0: none)", "s", 0.0, 1e3)
    check_termination: int = _f(5, "OSQP checks convergence every this many iterations", "",
                                1, 10**6)
    rho: float = _f(0.1, "OSQP initial ADMM step rho", "", 0.0, 1e6, lo_open=True)
    adaptive_rho: bool = _f(True, "OSQP adapts rho (refactorizes when it does)")
    polish: bool = _f(False, "OSQP solution polishing (exact active set; slower)")
    warm_start: bool = _f(True, "warm-start OSQP from its previous solution")
    q_output: str = _f("q", "name of the crank-angle output of the prediction model")
    u10_output: str = _f("u10_local", "name of the mid-span deflection output")

    def __post_init__(self):
        _validate(self)
        if self.hc > self.hp:
            raise ValueError(f"MpcConfig.hc must be <= hp = {self.hp}, got {self.hc}")
        if not self.q_min_rad < self.q_max_rad:
            raise ValueError(
                f"MpcConfig.q_min_rad must be < q_max_rad = {self.q_max_rad} rad, "
                f"got {self.q_min_rad}"
            )
        if self.w_q + self.w_u10 + self.w_dtau + self.w_tau <= 0.0:
            raise ValueError(
                "MpcConfig: at least one of w_q, w_u10, w_dtau, w_tau must be > 0, got all 0"
            )


#: Config fields :meth:`MpcController.update_weights` may change.
WEIGHT_FIELDS = ("w_q", "w_u10", "w_dtau", "w_tau", "soft_q_l1", "soft_q_l2", "soft_u10_l1",
                 "soft_u10_l2")
#: Config fields :meth:`MpcController.update_limits` may change.
LIMIT_FIELDS = ("tau_max_nm", "dtau_max_nm", "q_min_rad", "q_max_rad", "u10_max_m")


@dataclass(frozen=True, slots=True)
class MpcResult:
    """Outcome of one :meth:`MpcController.step`.

    Attributes
    ----------
    tau_nm : float
        Torque to apply [N m]; finite and within ``|tau| <= tau_max_nm``.
    y_pred : ndarray, shape ``(hp, noutputs)``
        Predicted outputs :math:`\\hat y(k+1|k) \\dots \\hat y(k+H_p|k)` for the plan
        (columns in the order of ``sys.output_names``); NaN when no plan was computed.
    dtau_plan_nm : ndarray, shape ``(hc,)``
        Torque moves of the plan in force (the fallback's shifted plan after a failure) [N m].
    status : str
        OSQP's status text (``"solved"``, ``"maximum iterations reached"``, ...) or
        ``"invalid input"`` when the step was not attempted.
    iterations : int
        ADMM iterations of this solve (0 when not attempted).
    solve_time_s : float
        Wall time of vector update plus solve [s].
    fallback : bool
        True when the shifted previous plan was applied instead of a fresh solution.
    slack_max : float
        Largest soft-constraint violation of the plan relative to its scale
        (``slack_q_rad / 1 rad``, ``slack_u10_m / u10_max_m``); 0 when the limits are met.
    slack_q_rad, slack_u10_m : float
        The two slacks in their own units.
    safe_stop_required : bool
        True once ``max_consecutive_failures`` steps in a row have failed.
    """

    tau_nm: float
    y_pred: np.ndarray
    dtau_plan_nm: np.ndarray
    status: str
    iterations: int
    solve_time_s: float
    fallback: bool
    slack_max: float
    slack_q_rad: float
    slack_u10_m: float
    safe_stop_required: bool


def _prediction_matrices(Ad, Bd, Cd, Dd, hp: int, hc: int):
    r"""Stacked output and input predictions as affine maps of ``[z, tau_prev, dU]``.

    Parameters
    ----------
    Ad, Bd, Cd, Dd : ndarray
        Discrete model, shapes ``(nz, nz)``, ``(nz, 1)``, ``(p, nz)``, ``(p, 1)``.
    hp, hc : int
        Prediction and control horizons.

    Returns
    -------
    Y : ndarray, shape ``(hp, p, nz + 1 + hc)``
        :math:`\hat y(k+i) = Y_{i-1} [z; \tau(k-1); \Delta\mathcal U]`, ``i = 1..hp``
        (so ``Y[..., :nz]`` is :math:`\Psi`, ``Y[..., nz]`` is :math:`\Upsilon`,
        ``Y[..., nz+1:]`` is :math:`\Theta`).
    T : ndarray, shape ``(hp, nz + 1 + hc)``
        :math:`\tau(k+i) = T_i [z; \tau(k-1); \Delta\mathcal U]`, ``i = 0..hp-1``.
    """
    nz = Ad.shape[0]
    nv = nz + 1 + hc
    T = np.zeros((hp + 1, nv))
    T[:, nz] = 1.0
    for i in range(hp + 1):
        T[i, nz + 1: nz + 2 + min(i, hc - 1)] = 1.0
    S = np.zeros((nz, nv))
    S[:, :nz] = np.eye(nz)
    Y = np.empty((hp, Cd.shape[0], nv))
    for i in range(hp):
        S = Ad @ S + Bd @ T[i: i + 1]
        Y[i] = Cd @ S + Dd @ T[i + 1: i + 2]
    return Y, T[:hp]


class MpcController:
    r"""Constrained MPC on a discrete linear model, solved with OSQP (see the module docstring).

    Parameters
    ----------
    sys : LinearSystem
        Discrete prediction model (``dt_s`` set), ``n`` states, one input (torque [N m]),
        outputs including ``config.q_output`` and ``config.u10_output`` (looked up by name).
    config : MpcConfig, optional

    Notes
    -----
    Decision vector of the QP, ``nv = hc + 2`` entries::

        theta = [ dtau_0 ... dtau_{hc-1} | sigma_q | sigma_u ]
                  torque moves [N m]       q slack [rad]   u10 slack / u10_scale [-]

    Constraint rows ``A theta`` (blocks present only where the limit is finite)::

        rows                 A block                    bounds
        tau   (hc)           L (lower-triangular ones)  -tau_max - tau_prev .. tau_max - tau_prev
        box   (hc + 2)       I                          [-dtau_max]*hc, 0, 0 .. [dtau_max]*hc, inf, inf
        q_hi  (hp)           [Theta_q, -1, 0]           -inf .. q_max - Psi_q s
        q_lo  (hp)           [Theta_q, +1, 0]           q_min - Psi_q s .. inf
        u_hi  (hp)           [Theta_u/us, 0, -1]        -inf .. (u10_max - Psi_u s)/us
        u_lo  (hp)           [Theta_u/us, 0, +1]        (-u10_max - Psi_u s)/us .. inf

    with ``s = [x_hat, tau_prev]`` and ``us`` the u10 scale (``u10_max_m`` when the rows were
    built). ``P`` and ``A`` are built once; a step writes only ``q``, ``l``, ``u``.
    """

    def __init__(self, sys: LinearSystem, config: MpcConfig | None = None):
        if not isinstance(sys, LinearSystem):
            raise ValueError(f"sys must be a LinearSystem, got {type(sys).__name__}")
        if sys.dt_s is None:
            raise ValueError("sys must be discrete (dt_s set), got a continuous system")
        if sys.ninputs != 1:
            raise ValueError(f"sys must have 1 input (torque), got {sys.ninputs}")
        config = MpcConfig() if config is None else config
        if not isinstance(config, MpcConfig):
            raise ValueError(f"config must be an MpcConfig, got {type(config).__name__}")
        self._sys = sys
        self._cfg = config
        self._iq = sys.output_index(config.q_output)
        self._iu = sys.output_index(config.u10_output)
        self._nx = sys.nstates
        self._np = sys.noutputs
        self._build_prediction()
        self._build_cost()
        self._setup_solver()
        self.reset()

    # ------------------------------------------------------------------ properties
    @property
    def config(self) -> MpcConfig:
        """The configuration in force."""
        return self._cfg

    @property
    def sys(self) -> LinearSystem:
        """The prediction model as handed over (without the delay augmentation)."""
        return self._sys

    @property
    def dt_s(self) -> float:
        """Control period [s]."""
        return float(self._sys.dt_s)

    @property
    def u_last_nm(self) -> float:
        """Torque returned by the last step [N m] (the default ``u_prev_nm``)."""
        return self._u_last

    n_steps: int
    n_fallbacks: int
    consecutive_failures: int
    n_invalid_inputs: int

    def reset(self, u_prev_nm: float = 0.0) -> None:
        """Forget the plan, the counters and the solver's warm start.

        Parameters
        ----------
        u_prev_nm : float
            Torque applied before the first step [N m].
        """
        u_prev_nm = float(u_prev_nm)
        if not math.isfinite(u_prev_nm):
            raise ValueError(f"u_prev_nm must be finite, got {u_prev_nm!r}")
        self._u_last = u_prev_nm
        self._plan = np.zeros(self._cfg.hc)
        self._plan_age = 0
        self.n_steps = 0
        self.n_fallbacks = 0
        self.consecutive_failures = 0
        self.n_invalid_inputs = 0
        self._solver.warm_start(x=np.zeros(self._nv), y=np.zeros(self._m))

    # ------------------------------------------------------------------ build
    def _build_prediction(self) -> None:
        cfg, sys = self._cfg, self._sys
        n, hp, hc = self._nx, cfg.hp, cfg.hc
        if cfg.delay_steps == 1:
            nz = n + 1
            Ad = np.zeros((nz, nz))
            Ad[:n, :n] = sys.A
            Ad[:n, n:] = sys.B
            Bd = np.zeros((nz, 1))
            Bd[n, 0] = 1.0
            Cd = np.hstack([sys.C, sys.D])
            Dd = np.zeros((sys.noutputs, 1))
        else:
            nz = n
            Ad, Bd, Cd, Dd = sys.A, sys.B, sys.C, sys.D
        Y, T = _prediction_matrices(Ad, Bd, Cd, Dd, hp, hc)
        if cfg.delay_steps == 1:
            # the augmented state tau_app(k) equals tau(k-1): fold its column into tau_prev's
            Y[..., nz] += Y[..., n]
            T[:, nz] += T[:, n]
            Y = np.delete(Y, n, axis=-1)
            T = np.delete(T, n, axis=1)
        ns = n + 1                       # s = [x_hat, tau_prev]
        self._ns = ns
        self._Fy = np.ascontiguousarray(Y[..., :ns].reshape(hp * self._np, ns))
        self._Ty = np.ascontiguousarray(Y[..., ns:].reshape(hp * self._np, hc))
        self._Fq, self._Tq = Y[:, self._iq, :ns], Y[:, self._iq, ns:]
        self._Fu, self._Tu = Y[:, self._iu, :ns], Y[:, self._iu, ns:]
        self._Ft, self._Tt = T[:, :ns], T[:, ns:]
        self._s = np.zeros(ns)

    def _build_cost(self) -> None:
        """Hessian and linear-cost maps of the normalized QP from the weights."""
        cfg = self._cfg
        hc = cfg.hc
        Tq, Tu, Tt = self._Tq, self._Tu, self._Tt
        H = (cfg.w_q * Tq.T @ Tq + cfg.w_u10 * Tu.T @ Tu + cfg.w_tau * Tt.T @ Tt
             + cfg.w_dtau * np.eye(hc))
        # gradient of the cost w.r.t. dU is 2 (G s + g_r r)
        G = cfg.w_q * Tq.T @ self._Fq + cfg.w_u10 * Tu.T @ self._Fu + cfg.w_tau * Tt.T @ self._Ft
        g_r = -cfg.w_q * Tq.sum(axis=0)
        self._u10_scale = cfg.u10_max_m if math.isfinite(cfg.u10_max_m) else 1.0e-3
        us = self._u10_scale
        # normalize so the largest Hessian diagonal is 1: tolerances then mean the same
        # whatever the weights' overall scale (the minimizer is unchanged)
        c = 1.0 / max(float(np.max(np.diag(2.0 * H))), 1e-300)
        self._H = H
        self._cost_scale = c
        self._G = np.ascontiguousarray(2.0 * c * G)
        self._g_r = 2.0 * c * g_r
        Pd = np.zeros((self._nv if hasattr(self, "_nv") else hc + 2,) * 2)
        Pd[:hc, :hc] = 2.0 * c * H
        Pd[hc, hc] = 2.0 * c * cfg.soft_q_l2
        Pd[hc + 1, hc + 1] = 2.0 * c * cfg.soft_u10_l2 * us * us
        self._P_dense = Pd
        self._q_slack = c * np.array([cfg.soft_q_l1, cfg.soft_u10_l1 * us])

    def _P_csc(self) -> sp.csc_matrix:
        """Upper triangle of P with a fixed pattern (dense hc block, slack diagonal)."""
        hc, nv = self._cfg.hc, self._cfg.hc + 2
        rows, cols = np.triu_indices(hc)
        order = np.lexsort((rows, cols))        # CSC: column-major, rows sorted
        rows, cols = rows[order], cols[order]
        rows = np.concatenate([rows, [hc, hc + 1]])
        cols = np.concatenate([cols, [hc, hc + 1]])
        self._P_rows, self._P_cols = rows, cols
        indptr = np.searchsorted(cols, np.arange(nv + 1))
        return sp.csc_matrix((self._P_dense[rows, cols], rows, indptr), shape=(nv, nv))

    def _setup_solver(self) -> None:
        cfg = self._cfg
        hc, hp = cfg.hc, cfg.hp
        nv = hc + 2
        self._nv = nv
        self._P_dense = np.pad(self._P_dense[:nv, :nv], 0)
        us = self._u10_scale
        has_q = math.isfinite(cfg.q_min_rad) or math.isfinite(cfg.q_max_rad)
        has_u = math.isfinite(cfg.u10_max_m)
        self._has_q, self._has_u = has_q, has_u
        zc = np.zeros((hp, 1))
        oc = np.ones((hp, 1))
        blocks = [
            np.hstack([np.tril(np.ones((hc, hc))), np.zeros((hc, 2))]),   # tau
            np.eye(nv),                                                    # box
        ]
        soft_F = []
        if has_q:
            blocks += [np.hstack([self._Tq, -oc, zc]), np.hstack([self._Tq, oc, zc])]
            soft_F += [self._Fq, self._Fq]
        if has_u:
            Tun = self._Tu / us
            blocks += [np.hstack([Tun, zc, -oc]), np.hstack([Tun, zc, oc])]
            soft_F += [self._Fu / us, self._Fu / us]
        A = np.vstack(blocks)
        self._m = A.shape[0]
        self._soft0 = 2 * hc + 2                # first soft row
        self._Fsoft = (np.ascontiguousarray(np.vstack(soft_F)) if soft_F
                       else np.zeros((0, self._ns)))
        self._l = np.full(self._m, -OSQP_INFTY)
        self._u = np.full(self._m, OSQP_INFTY)
        self._lsoft = np.empty(self._m - self._soft0)
        self._usoft = np.empty(self._m - self._soft0)
        self._set_limit_constants()
        self._qv = np.zeros(nv)
        self._qv[hc:] = self._q_slack
        settings = dict(
            verbose=False,
            eps_abs=cfg.eps_abs,
            eps_rel=cfg.eps_rel,
            max_iter=cfg.max_iter,
            time_limit=cfg.time_limit_s if cfg.time_limit_s > 0 else _NO_TIME_LIMIT_S,
            check_termination=cfg.check_termination,
            rho=cfg.rho,
            adaptive_rho=cfg.adaptive_rho,
            polishing=cfg.polish,
            warm_starting=cfg.warm_start,
        )
        solver = osqp.OSQP()
        solver.setup(self._P_csc(), self._qv.copy(), sp.csc_matrix(A), self._l.copy(),
                     self._u.copy(), **settings)
        self._solver = solver
        # The extension object behind the wrapper: per step it takes the same vectors as
        # OSQP.update(q=, l=, u=) and solve(), without the wrapper's per-call bookkeeping
        # (bound clipping, a namespace of ~20 info fields), which would dominate a 30 us step.
        # Bounds are kept within +-OSQP_INFTY here, which is the wrapper's only transformation.
        ext = getattr(solver, "_solver", None)
        self._ext = ext if hasattr(ext, "update_data_vec") and hasattr(ext, "info") else None

    def _set_limit_constants(self) -> None:
        """Constant parts of the bounds (written into l/u once per limit change)."""
        cfg = self._cfg
        hc, hp = cfg.hc, cfg.hp
        self._l[hc: 2 * hc] = -cfg.dtau_max_nm
        self._u[hc: 2 * hc] = cfg.dtau_max_nm
        self._l[2 * hc: 2 * hc + 2] = 0.0
        self._u[2 * hc: 2 * hc + 2] = OSQP_INFTY
        ls, us_ = [], []
        inf = np.full(hp, OSQP_INFTY)
        if self._has_q:
            qmax = min(cfg.q_max_rad, OSQP_INFTY)
            qmin = max(cfg.q_min_rad, -OSQP_INFTY)
            ls += [-inf, np.full(hp, qmin)]
            us_ += [np.full(hp, qmax), inf]
        if self._has_u:
            b = cfg.u10_max_m / self._u10_scale
            ls += [-inf, np.full(hp, -b)]
            us_ += [np.full(hp, b), inf]
        if ls:
            self._lsoft[:] = np.concatenate(ls)
            self._usoft[:] = np.concatenate(us_)
        self._tau_max = cfg.tau_max_nm
        self._dtau_max = cfg.dtau_max_nm

    # ------------------------------------------------------------------ run-time changes
    def update_weights(self, **weights: float) -> None:
        """Change cost weights; effective from the next :meth:`step`.

        Parameters
        ----------
        **weights : float
            Any of ``w_q, w_u10, w_dtau, w_tau, soft_q_l1, soft_q_l2, soft_u10_l1,
            soft_u10_l2`` (validated as in :class:`MpcConfig`).

        Notes
        -----
        The Hessian keeps its sparsity pattern, so OSQP's data is updated in place
        (``update(Px=...)``) and the solver, with its warm start, stays alive.
        """
        bad = [k for k in weights if k not in WEIGHT_FIELDS]
        if bad:
            raise ValueError(f"update_weights takes {WEIGHT_FIELDS}, got {bad}")
        self._cfg = replace(self._cfg, **weights)
        self._build_cost()
        Pd = self._P_dense
        self._solver.update(Px=Pd[self._P_rows, self._P_cols])
        self._qv[self._cfg.hc:] = self._q_slack

    def update_limits(self, **limits: float) -> None:
        """Change constraint limits; effective from the next :meth:`step`.

        Parameters
        ----------
        **limits : float
            Any of ``tau_max_nm, dtau_max_nm, q_min_rad, q_max_rad, u10_max_m``.

        Notes
        -----
        Changing only finite values updates bound vectors (the solver stays alive). Making a
        soft limit finite that was infinite, or the reverse, changes the constraint matrix:
        the QP is set up anew (the warm start is lost, the plan and counters are kept).
        """
        bad = [k for k in limits if k not in LIMIT_FIELDS]
        if bad:
            raise ValueError(f"update_limits takes {LIMIT_FIELDS}, got {bad}")
        new = replace(self._cfg, **limits)
        has_q = math.isfinite(new.q_min_rad) or math.isfinite(new.q_max_rad)
        has_u = math.isfinite(new.u10_max_m)
        self._cfg = new
        if has_q != self._has_q or has_u != self._has_u:
            self._build_cost()
            self._setup_solver()
        else:
            self._set_limit_constants()

    # ------------------------------------------------------------------ step
    def step(self, x_hat, q_ref_rad, u_prev_nm: float | None = None) -> MpcResult:
        """Compute the torque for this period.

        Parameters
        ----------
        x_hat : array_like, shape ``(nstates,)``
            State estimate :math:`\\hat x(k|k)` of ``sys``.
        q_ref_rad : float
            Crank reference over the horizon [rad].
        u_prev_nm : float, optional
            Torque applied in the previous period :math:`\\tau(k-1)` [N m]; default the torque
            this controller returned last.

        Returns
        -------
        MpcResult

        Raises
        ------
        ValueError
            ``x_hat`` of the wrong size, or a non-scalar reference or previous torque.

        Notes
        -----
        Non-finite ``x_hat``, ``q_ref_rad`` or ``u_prev_nm`` are not an error: the step is a
        fallback (counted in ``n_invalid_inputs`` and ``n_fallbacks``; a non-finite
        ``u_prev_nm`` is replaced by the last returned torque). A failed solve falls back to
        the next move of the last successful plan. After ``max_consecutive_failures`` failures
        in a row the result reports ``safe_stop_required`` and, until a solve succeeds again,
        the torque ramps to zero at ``dtau_max_nm`` per period instead of following the old
        plan. If ``|u_prev_nm|`` exceeds ``tau_max_nm`` by more than ``dtau_max_nm``, the first
        move may exceed ``dtau_max_nm``: the torque goes straight back to the nearest limit.
        """
        x = np.asarray(x_hat, dtype=float)
        if x.shape != (self._nx,):
            if x.size == self._nx and x.ndim == 2 and 1 in x.shape:
                x = x.reshape(self._nx)
            else:
                raise ValueError(f"x_hat must have shape ({self._nx},), got {x.shape}")
        if np.ndim(q_ref_rad) != 0:
            raise ValueError(f"q_ref_rad must be a scalar, got shape {np.shape(q_ref_rad)}")
        r = float(q_ref_rad)
        if u_prev_nm is None:
            u_prev = self._u_last
        else:
            if np.ndim(u_prev_nm) != 0:
                raise ValueError(f"u_prev_nm must be a scalar, got shape {np.shape(u_prev_nm)}")
            u_prev = float(u_prev_nm)
        self.n_steps += 1
        if not (math.isfinite(r) and math.isfinite(u_prev) and math.isfinite(float(x.sum()))):
            self.n_invalid_inputs += 1
            if not math.isfinite(u_prev):
                u_prev = self._u_last
            return self._fallback(u_prev, "invalid input", 0, 0.0)

        cfg = self._cfg
        hc = cfg.hc
        s = self._s
        s[: self._nx] = x
        s[self._nx] = u_prev
        qv, lo, up = self._qv, self._l, self._u
        qv[:hc] = self._G @ s
        qv[:hc] += self._g_r * r
        tmax, dmax = self._tau_max, self._dtau_max
        t_lo, t_hi = -tmax - u_prev, tmax - u_prev
        lo[:hc] = t_lo
        up[:hc] = t_hi
        # first move: if tau_prev is further than dtau_max outside the limits, let it return
        lo[hc] = min(-dmax, t_hi)
        up[hc] = max(dmax, t_lo)
        k0 = self._soft0
        if k0 < self._m:
            fs = self._Fsoft @ s
            np.subtract(self._lsoft, fs, out=lo[k0:])
            np.subtract(self._usoft, fs, out=up[k0:])
            np.clip(lo[k0:], -OSQP_INFTY, None, out=lo[k0:])
            np.clip(up[k0:], None, OSQP_INFTY, out=up[k0:])

        t0 = time.perf_counter()
        ext = self._ext
        if ext is not None:
            ext.update_data_vec(q=qv, l=lo, u=up)
            ext.solve()
            info = ext.info
            status_val, status, iters = info.status_val, info.status, info.iter
            sol = ext.solution.x
        else:
            self._solver.update(q=qv, l=lo, u=up)
            res = self._solver.solve(raise_error=False)
            status_val, status, iters = res.info.status_val, res.info.status, res.info.iter
            sol = res.x
        solve_time = time.perf_counter() - t0

        if status_val not in _SOLVED or not math.isfinite(float(sol.sum())):
            if not math.isfinite(float(sol.sum())):
                self._solver.warm_start(x=np.zeros(self._nv), y=np.zeros(self._m))
            return self._fallback(u_prev, status, iters, solve_time)

        du = sol[:hc]
        tau = u_prev + du[0]
        # solver tolerance may leave the limits violated by ~eps: clamp
        if tau > tmax:
            tau = tmax
        elif tau < -tmax:
            tau = -tmax
        self._plan[:] = du
        self._plan_age = 0
        self.consecutive_failures = 0
        self._u_last = tau
        y_pred = self._Fy @ s
        y_pred += self._Ty @ du
        sq = max(float(sol[hc]), 0.0)
        su = max(float(sol[hc + 1]), 0.0)
        return MpcResult(
            tau, y_pred.reshape(cfg.hp, self._np), du.copy(), status, iters, solve_time, False,
            max(sq, su), sq, su * self._u10_scale, False,
        )

    def _fallback(self, u_prev: float, status: str, iters: int, solve_time: float) -> MpcResult:
        """Apply the next move of the last successful plan (or ramp to 0 after a safe stop)."""
        cfg = self._cfg
        self.n_fallbacks += 1
        self.consecutive_failures += 1
        safe_stop = self.consecutive_failures >= cfg.max_consecutive_failures
        self._plan_age += 1
        age = self._plan_age
        hc = cfg.hc
        shifted = np.zeros(hc)
        if age < hc:
            shifted[: hc - age] = self._plan[age:]
        tmax, dmax = self._tau_max, self._dtau_max
        if safe_stop:
            tau = u_prev - min(max(u_prev, -dmax), dmax)
        else:
            tau = u_prev + min(max(float(shifted[0]), -dmax), dmax)
        tau = min(max(tau, -tmax), tmax)
        self._u_last = tau
        y_pred = np.full((cfg.hp, self._np), np.nan)
        if status != "invalid input":
            s = self._s
            s[self._nx] = u_prev
            y_pred = (self._Fy @ s + self._Ty @ shifted).reshape(cfg.hp, self._np)
        return MpcResult(tau, y_pred, shifted, status, iters, solve_time, True, math.nan,
                         math.nan, math.nan, safe_stop)
