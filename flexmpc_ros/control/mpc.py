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
        + \sum_{i=0}^{H_p-1} w_\tau\,\tau(k+i)^2
        + \lambda\,(\xi(k+H_p) - \xi_{ref})^T P_f\,(\xi(k+H_p) - \xi_{ref}) \\
        &+ \rho_{1,q}\,\sigma_q + \rho_{2,q}\,\sigma_q^2
         + \rho_{1,u}\,\sigma_u + \rho_{2,u}\,\sigma_u^2 \\
    \text{s.t.}\ & |\tau(k+j)| \le \tau_{max},\quad |\Delta\tau(k+j)| \le \Delta\tau_{max}
        \quad (j < H_c,\ \text{hard}) \\
    & q_{min} - \sigma_q \le \hat q(k+i) \le q_{max} + \sigma_q,\quad
      |\hat u_{10}(k+i)| \le u_{10,max} + \sigma_u \quad (i = 1\dots H_p,\ \text{soft}) \\
    & \sigma_q \ge 0,\ \sigma_u \ge 0 .

Terminal cost (quasi-infinite horizon, ``terminal_cost``, weight :math:`\lambda` =
``terminal_scale``): :math:`P_f` is the cost-to-go of an unconstrained infinite-horizon LQ tail
on the plant part of the model (the observer's disturbance states ``d_*`` get none), from the
DARE, minus the stage cost of the last predicted state that the sum already counts (see
:func:`terminal_lqr_weight`); :math:`\xi_{ref}` is the rest state at the reference
(:func:`rest_state`: every state at rest, the crank output at :math:`r`). Two tails:

``"lqr"``
    :math:`\xi = x`, the tail's input the torque with weight ``terminal_r`` on
    :math:`\tau^2`, stage weight :math:`C_w^T W C_w` (:math:`W = \mathrm{diag}(w_q, w_{u10})`).
``"lqr_moves"`` (default)
    :math:`\xi = [x; \tau(k+H_p-1)]`, the tail's input the torque *move* with weight
    ``terminal_r`` on :math:`\Delta\tau^2`; the torque held at the end of the horizon is part
    of the terminal state, stage weight :math:`\mathrm{blkdiag}(C_w^T W C_w, w_\tau)`. With
    ``terminal_r = w_dtau`` this is the MPC's own cost continued to infinity (exact for the
    unconstrained problem with ``hc = hp``).

The tail ignores the constraints: with the MPC's own move weight it believes it can brake with
any torque, and the predicted approach is too fast. On the flexible four-bar (scenario S0,
``hp = 55``, default stage weights) the overshoot is 13 % without terminal cost, 9 % with the
exact ``"lqr_moves"`` tail (``terminal_r = w_dtau``), 3.7 to 7 % with ``"lqr"`` tails, and
1.9 % with ``"lqr_moves"`` and ``terminal_r = 200``: a large move weight makes the assumed tail
reverse the torque slowly, about as slowly as the torque limit forces the real one to.
Per step the terminal cost changes nothing: it adds a constant to the Hessian and terms in
``x_hat``, ``tau_prev`` and ``r`` to the gradient's precomputed map. With ``delay_steps = 1``
the tail ignores the delay.

The soft constraints share one slack per signal (the largest violation over the horizon) with an
exact :math:`\ell_1` penalty plus a small quadratic, so the QP is always feasible and the
constraints are met exactly whenever they can be (provided the :math:`\ell_1` weight exceeds the
constraint's multiplier). The only hard constraints act on the torque, and they are always
compatible (see :meth:`MpcController.step` for the case of a previous torque outside the limits).

Solver: the condensed QP (``hc`` torque variables plus one slack per finite soft limit) is set
up once in OSQP; per step only the linear cost and the bounds change (``update(q=, l=, u=)``),
the solver is warm-started from its previous solution, and the status is checked after every
solve. A failed solve (status other than *solved* / *solved inaccurate*, a rejected update, or a
non-finite result) applies the next move of the last successful plan (a shifted plan), clamped
to the limits.

The problem is posed in the moves, but OSQP (ADMM, a first-order method) is sensitive to
conditioning, and the move columns of :math:`\Theta` are nearly collinear (a move one period
later has almost the same effect over a 55-period horizon). The solver therefore works by default
on the torque *levels* :math:`\tau(k+j) = \tau(k-1) + \sum_{l \le j}\Delta\tau(k+l)`
(``qp_variables="levels"``): the same minimizer, a Hessian about ten times better conditioned, the
torque limits as plain bounds and the move limits as differences. The cost is normalized, every
constraint row has unit norm, and each slack is scaled so that its penalty gradient is no larger
than the tracking cost's (OSQP's adaptive step otherwise stalls on one huge dual variable).
Soft limits cost iterations: expect tens to hundreds more while one is active (more with a
larger :math:`\ell_1` weight), and most when a limit is pressed on over the whole horizon
(every row active at once); ``soft_stride`` thins the constrained steps.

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

import numba
import numpy as np
import osqp
import scipy.linalg
import scipy.sparse as sp

from flexmpc_ros.control.observer import solve_filter_riccati
from flexmpc_ros.model.linear import LinearSystem

#: OSQP treats bounds at or beyond this magnitude as infinite.
OSQP_INFTY = float(osqp.constant("OSQP_INFTY"))
_SOLVED = (int(osqp.SolverStatus.OSQP_SOLVED), int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE))


@numba.njit(cache=True, nogil=True)
def _assemble_qp_vectors(Gz, z, kb, u0, l0, FsE, lsE, usE, soft0, u_prev, qv_head, lo, up):
    """The QP's linear cost and bounds of one step, in place (compiled: a dozen small numpy
    operations cost more in call overhead than in arithmetic).

    ``qv_head = Gz z``; the input and move box rows ``lo, up[:2 hc] = kb u_prev + (l0, u0)``;
    the soft-constraint rows ``lo, up[soft0:] = (lsE, usE) - FsE z[:ns]``."""
    for i in range(Gz.shape[0]):
        s = 0.0
        for j in range(Gz.shape[1]):
            s += Gz[i, j] * z[j]
        qv_head[i] = s
    for i in range(kb.shape[0]):
        b = kb[i] * u_prev
        lo[i] = b + l0[i]
        up[i] = b + u0[i]
    for i in range(FsE.shape[0]):
        s = 0.0
        for j in range(FsE.shape[1]):
            s += FsE[i, j] * z[j]
        lo[soft0 + i] = lsE[i] - s
        up[soft0 + i] = usE[i] - s


@numba.njit(cache=True, nogil=True)
def _plan_outputs(M, v, Yz, z, n_head):
    """The plan's torque moves ``M v`` and its predicted outputs ``Yz z[:n_head]``."""
    du = np.empty(M.shape[0])
    for i in range(M.shape[0]):
        s = 0.0
        for j in range(v.shape[0]):
            s += M[i, j] * v[j]
        du[i] = s
    y = np.empty(Yz.shape[0])
    for i in range(Yz.shape[0]):
        s = 0.0
        for j in range(n_head):
            s += Yz[i, j] * z[j]
        y[i] = s
    return du, y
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


#: Choices of :attr:`MpcConfig.qp_variables`.
QP_VARIABLES = ("levels", "moves", "whitened")
#: Choices of :attr:`MpcConfig.terminal_cost`.
TERMINAL_COSTS = ("none", "lqr", "lqr_moves")
#: Regularization of the terminal LQ state weight, relative to its largest diagonal entry in
#: the balanced coordinates of A (so that it is tiny for every state whatever its unit).
TERMINAL_STATE_REG = 1e-12


@dataclass(frozen=True)
class MpcConfig:
    """Horizons, weights, limits and solver settings of :class:`MpcController`.

    Weights are per prediction step, in the units of the squared signal; only their ratios
    matter (the QP is normalized internally). The soft-constraint weights are in the same cost
    units as the tracking term. Limits set to ``inf`` are absent from the QP.

    The default weights were tuned on scenario S0 (0.5 rad step, nonlinear plant, Kalman
    observer with ``convergence_radius = 1``, Ts = 1 ms, hp = 55, hc = 5): with the
    ``"lqr_moves"`` terminal cost, ``w_dtau = 0.25``, ``terminal_r = 200`` and ``w_u10 = 1e3``
    give 1.9 % overshoot and |u10| below 0.1 / 0.02 mm after 228 / 366 ms, and stay stable
    under the benchmark's mismatches except a plant crank 20 % longer than the model (a 124 Hz
    mode of the model at 89 Hz in the plant). A larger move weight (0.35, ``terminal_r = 250``)
    keeps that case stable too, at 2.6 % overshoot and 489 ms to 0.02 mm. Without terminal cost
    the 55-step horizon overshoots about 14 % (the plan accelerates too long to brake within
    the torque limit).
    """

    hp: int = _f(55, "prediction horizon H_p", "steps", 1, 5000)
    hc: int = _f(5, "control horizon H_c (number of torque moves; held afterwards)", "steps",
                 1, 500)
    w_q: float = _f(1.0, "weight on the squared crank tracking error (r - q)^2", "1/rad^2",
                    0.0, 1e15)
    w_u10: float = _f(1.0e3, "weight on the squared mid-span deflection u10^2", "1/m^2",
                      0.0, 1e20)
    w_dtau: float = _f(0.25, "weight on the squared torque move dtau^2 (> 0: keeps the "
                       "Hessian positive definite)", "1/(N m)^2", 0.0, 1e15, lo_open=True)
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
    u10_max_m: float = _f(math.inf, "soft limit |u10| <= u10_max on the predicted "
                          "deflection (inf: none)", "m", 0.0, math.inf, lo_open=True)
    soft_q_l1: float = _f(1.0e2, "exact (l1) penalty on the q-limit slack; must exceed the "
                          "limit's multiplier (about 2 (w_q hp + terminal_scale Pf_qq) "
                          "|r - q_limit|, Pf_qq the terminal weight's q entry, see "
                          "MpcController.terminal_weight); larger slows OSQP",
                          "1/rad", 0.0, 1e20)
    soft_q_l2: float = _f(1.0e2, "quadratic penalty on the q-limit slack", "1/rad^2", 0.0, 1e20,
                          lo_open=True)
    soft_u10_l1: float = _f(3.0e4, "exact (l1) penalty on the u10-limit slack (see soft_q_l1)",
                            "1/m", 0.0, 1e25)
    soft_u10_l2: float = _f(1.0e6, "quadratic penalty on the u10-limit slack", "1/m^2",
                            0.0, 1e25, lo_open=True)
    soft_stride: int = _f(1, "soft limits are imposed every soft_stride-th prediction step "
                          "(and always at the last)", "steps", 1, 1000)
    delay_steps: int = _f(0, "periods between measurement and applied torque the model "
                          "accounts for (0 or 1)", "steps", 0, 1)
    max_consecutive_failures: int = _f(10, "consecutive failed steps after which the result "
                                       "asks for a safe stop", "steps", 1, 10**9)
    eps_abs: float = _f(1.0e-5, "OSQP absolute tolerance (the cost is normalized to a largest "
                        "Hessian diagonal of 1)", "", 0.0, 1.0, lo_open=True)
    eps_rel: float = _f(1.0e-4, "OSQP relative tolerance", "", 0.0, 1.0)
    max_iter: int = _f(400, "OSQP iteration limit per solve", "", 1, 10**7)
    time_limit_s: float = _f(0.0, "OSQP run-time limit per solve (0: none)", "s", 0.0, 1e3)
    check_termination: int = _f(5, "OSQP checks convergence every this many iterations", "",
                                1, 10**6)
    rho: float = _f(0.1, "OSQP initial ADMM step rho", "", 0.0, 1e6, lo_open=True)
    alpha: float = _f(1.6, "OSQP over-relaxation", "", 0.0, 2.0, lo_open=True)
    osqp_scaling: int = _f(0, "OSQP Ruiz equilibration passes (0: the QP is already "
                           "equilibrated here)", "", 0, 100)
    adaptive_rho: bool = _f(True, "OSQP adapts rho (refactorizes when it does)")
    adaptive_rho_interval: int = _f(50, "OSQP iterations between rho adaptations (fixed, so "
                                    "that a run is reproducible: OSQP's 0 derives it from the "
                                    "measured setup time)", "", 1, 10**6)
    polish: bool = _f(False, "OSQP solution polishing (exact active set; slower)")
    warm_start: bool = _f(True, "warm-start OSQP from its previous solution")
    qp_variables: str = _f("levels", "the solver's variables: 'levels' (the torques "
                           "tau(k..k+hc-1)), 'moves' (dtau) or 'whitened' (R dtau, 2H = R^T R)")
    terminal_cost: str = _f("lqr_moves", "terminal cost on the predicted state at the horizon's "
                            "end (the infinite-horizon LQ cost-to-go of an unconstrained tail, "
                            "from the DARE): 'lqr_moves' (plant state and held torque, the tail "
                            "moves the torque), 'lqr' (plant state, the tail sets the torque) "
                            "or 'none'")
    terminal_scale: float = _f(1.0, "factor on the terminal weight (1: the LQ cost-to-go)", "",
                               0.0, 1e6)
    terminal_r: float = _f(200.0, "input weight of the terminal LQ tail: on dtau^2 for "
                           "'lqr_moves' (w_dtau: the MPC's own cost continued; larger: the tail "
                           "reverses the torque as slowly as the torque limit forces it to), "
                           "on tau^2 for 'lqr'", "1/(N m)^2", 0.0, 1e15, lo_open=True)
    n_plant_states: int = _f(0, "number of leading plant states that get the terminal cost "
                             "(0: every state whose name does not start with 'd_', i.e. all but "
                             "the observer's disturbance states)", "", 0, 10**6)
    q_output: str = _f("q", "name of the crank-angle output of the prediction model")
    u10_output: str = _f("u10_erls", "name of the mid-span deflection output of the model "
                         "(u10_erls, the paper's, or u10_chord)")

    def __post_init__(self):
        _validate(self)
        if self.hc > self.hp:
            raise ValueError(f"MpcConfig.hc must be <= hp = {self.hp}, got {self.hc}")
        if not self.q_min_rad < self.q_max_rad:
            raise ValueError(
                f"MpcConfig.q_min_rad must be < q_max_rad = {self.q_max_rad} rad, "
                f"got {self.q_min_rad}"
            )
        if self.terminal_cost not in TERMINAL_COSTS:
            raise ValueError(
                f"MpcConfig.terminal_cost must be one of {TERMINAL_COSTS}, "
                f"got {self.terminal_cost!r}"
            )
        if self.qp_variables not in QP_VARIABLES:
            raise ValueError(
                f"MpcConfig.qp_variables must be one of {QP_VARIABLES}, got {self.qp_variables!r}"
            )
        if self.w_q + self.w_u10 + self.w_dtau + self.w_tau <= 0.0:
            raise ValueError(
                "MpcConfig: at least one of w_q, w_u10, w_dtau, w_tau must be > 0, got all 0"
            )


#: Config fields :meth:`MpcController.update_weights` may change.
WEIGHT_FIELDS = ("w_q", "w_u10", "w_dtau", "w_tau", "soft_q_l1", "soft_q_l2", "soft_u10_l1",
                 "soft_u10_l2", "terminal_scale", "terminal_r")
#: Config fields :meth:`MpcController.update_limits` may change.
LIMIT_FIELDS = ("tau_max_nm", "dtau_max_nm", "q_min_rad", "q_max_rad", "u10_max_m")
#: Config fields :meth:`MpcController.update_solver_settings` may change, with OSQP's names.
SOLVER_FIELDS = {"eps_abs": "eps_abs", "eps_rel": "eps_rel", "max_iter": "max_iter",
                 "time_limit_s": "time_limit", "check_termination": "check_termination",
                 "alpha": "alpha", "polish": "polishing", "warm_start": "warm_starting"}


@dataclass(slots=True)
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
    X : ndarray, shape ``(nz, nz + 1 + hc)``
        The terminal state :math:`\hat z(k+H_p) = X [z; \tau(k-1); \Delta\mathcal U]`.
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
    return Y, T[:hp], S


def plant_state_indices(sys: LinearSystem, n_plant_states: int = 0) -> np.ndarray:
    """Indices of the plant states of a (possibly disturbance-augmented) prediction model.

    Parameters
    ----------
    sys : LinearSystem
    n_plant_states : int
        ``> 0``: the first ``n_plant_states`` states. ``0``: every state whose name does not
        start with ``"d_"`` (the observer appends its disturbance states as ``d_<name>``).

    Returns
    -------
    ndarray of int, shape ``(n_plant,)``
    """
    n = sys.nstates
    if n_plant_states > 0:
        if n_plant_states > n:
            raise ValueError(f"n_plant_states must be <= nstates = {n}, got {n_plant_states}")
        return np.arange(n_plant_states)
    idx = np.array([i for i, name in enumerate(sys.state_names) if not name.startswith("d_")],
                   dtype=int)
    if idx.size == 0:
        raise ValueError(f"no plant state (every state name starts with 'd_'): {sys.state_names}")
    return idx


def rest_state(A, c, tol: float = 1e-9) -> np.ndarray:
    r"""Least-norm rest state with unit output: :math:`x = A x`, :math:`c x = 1`.

    The rest states are the null space of :math:`A - I`, found by an SVD of the *balanced*
    matrix :math:`D^{-1} (A - I) D` (``scipy.linalg.matrix_balance``; the plant's model mixes
    metres, radians and their rates, which hides the gap between zero and the small singular
    values of the elastic modes in the unbalanced matrix). Within that null space (orthonormal
    basis :math:`N` in the original coordinates) the least-norm :math:`x = N \alpha` with
    :math:`c N \alpha = 1` is returned; the rest state at a reference ``r`` is ``r`` times it.

    Parameters
    ----------
    A : ndarray, shape ``(n, n)``
        Discrete state matrix.
    c : ndarray, shape ``(n,)``
        Output row (the crank angle's row of ``C``).
    tol : float
        Singular values below ``tol`` times the largest (balanced) count as zero.

    Returns
    -------
    ndarray, shape ``(n,)``

    Raises
    ------
    ValueError
        If no rest state moves the output (no eigenvalue 1 whose eigenvector ``c`` sees).
    """
    n = A.shape[0]
    Ab, (d, _perm) = scipy.linalg.matrix_balance(A, permute=False, separate=True)
    _, sv, vt = np.linalg.svd(Ab - np.eye(n))
    rank = int(np.sum(sv > tol * max(float(sv[0]), 1e-300)))
    if rank == n:
        raise ValueError("the model has no rest state (A - I is regular): a terminal cost "
                         "around the reference needs an integrating output")
    N, _ = np.linalg.qr(d[:, None] * vt[rank:].T)         # back to x = D w, orthonormal
    cn = np.asarray(c, dtype=float) @ N
    nrm2 = float(cn @ cn)
    if not nrm2 > (1e-12 * np.linalg.norm(c)) ** 2:
        raise ValueError("no rest state of the model moves the reference output")
    return N @ (cn / nrm2)


def terminal_lqr_weight(A, B, Q0, r: float, reg: float = TERMINAL_STATE_REG):
    r"""Terminal weight of an infinite-horizon LQ tail: :math:`P - Q_0`.

    :math:`P` solves the control DARE

    .. math::
        P = A^T P A - A^T P B (r + B^T P B)^{-1} B^T P A + Q,\qquad
        Q = Q_0 + \epsilon\,\bar q\,D^{-2},

    with :math:`D` the balancing scaling of ``A`` (``scipy.linalg.matrix_balance``),
    :math:`\bar q` the largest diagonal entry of :math:`D Q_0 D` and :math:`\epsilon` =
    ``reg``: the tiny regularization makes :math:`Q > 0` in balanced units (so the DARE is
    solvable whatever the detectability of the weighted outputs) without changing :math:`P`
    noticeably. The equation is solved by duality with
    :func:`flexmpc_ros.control.observer.solve_filter_riccati` on ``(A^T, B^T)``, which scales
    the badly conditioned plant model (modes up to 6.7 kHz, ``cond(A)`` about 1e18 at 1 ms)
    before calling ``scipy.linalg.solve_discrete_are`` and checks the residual.

    :math:`x^T P x` is the LQ cost-to-go from :math:`x` *including* the stage cost
    :math:`x^T Q_0 x` of :math:`x` itself. The MPC's sum already counts the stage cost of the
    last predicted state, so the terminal weight is the rest,
    :math:`P - Q_0 = (A - BK)^T P (A - BK) + K^T r K + \epsilon\,\bar q\,D^{-2} \succeq 0`.

    Parameters
    ----------
    A : ndarray, shape ``(n, n)``
    B : ndarray, shape ``(n, 1)``
    Q0 : ndarray, shape ``(n, n)``
        Symmetric positive semi-definite stage weight of the state.
    r : float
        Input weight (> 0).
    reg : float
        Relative regularization :math:`\epsilon`.

    Returns
    -------
    Pf : ndarray, shape ``(n, n)``
        The terminal weight :math:`P - Q_0`, symmetric positive semi-definite.
    P : ndarray, shape ``(n, n)``
        The DARE solution.

    Raises
    ------
    ValueError
        If the Riccati equation has no accurate solution.
    """
    _, (d, _perm) = scipy.linalg.matrix_balance(A, permute=False, separate=True)
    qbar = float(np.max(np.diag(Q0) * d * d))
    Q = Q0 + np.diag(reg * (qbar if qbar > 0.0 else 1.0) / (d * d))
    try:
        P, _method = solve_filter_riccati(A.T, B.T, Q, np.array([[float(r)]]))
    except ValueError as exc:
        raise ValueError(f"the terminal cost's control Riccati equation has no solution ({exc})"
                         ) from None
    P = 0.5 * (P + P.T)
    Pf = P - Q0
    return 0.5 * (Pf + Pf.T), P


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
    The cost in the moves is :math:`\Delta\mathcal U^T H \Delta\mathcal U + 2 (G s + g_r r)^T
    \Delta\mathcal U` + const, with ``s = [x_hat, tau_prev]``. The solver's variables ``v``
    give the moves as ``dU = M v + m tau_prev``: ``levels`` (default) ``M`` = first differences,
    ``m = -e_0``; ``moves`` ``M = I``; ``whitened`` ``M = R^-1`` with ``2cH = R^T R`` (an identity
    Hessian, but ill-conditioned move bounds). Terms in ``tau_prev`` are folded into the maps
    of ``s``.

    Decision vector ``theta`` (``nv = hc + [q limits] + [u10 limit]`` entries)::

        theta = [ v_0 ... v_{hc-1} | th_q            | th_u            ]
                  torques [N m]      q slack / k_q     u10 slack / k_u    (a slack only if
                  (levels)           [rad / rad]       [m / m]            its limit is finite)

    Constraint rows (each then divided by its norm; ``L`` lower-triangular ones, ``a = 1 + L m``,
    ``Psi_q s`` etc. include the folded ``tau_prev`` terms)::

        rows          A block                   bounds (lower .. upper)
        tau   (hc)    [L M, 0]                  -tau_max - a tau_prev .. tau_max - a tau_prev
        box   (hc)    [M, 0]                    -dtau_max - m tau_prev .. dtau_max - m tau_prev
        slack (0-2)   [0, I]                    0 .. inf
        q_hi  (nr)    [Theta_q M, -k_q, 0]      -inf .. q_max - Psi_q s
        q_lo  (nr)    [Theta_q M, +k_q, 0]      q_min - Psi_q s .. inf
        u_hi  (nr)    [Theta_u M, 0, -k_u]      -inf .. u10_max - Psi_u s
        u_lo  (nr)    [Theta_u M, 0, +k_u]      -u10_max - Psi_u s .. inf

    with ``nr = ceil(hp / soft_stride)`` constrained prediction steps. ``P`` and ``A`` are set
    up once; they change only when the weights do (``update(Px=, Ax=)``, same pattern). A step
    writes only ``q``, ``l``, ``u``.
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
        self._build_qp()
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

    @property
    def terminal_weight(self) -> np.ndarray | None:
        """Terminal weight ``Pf`` on the terminal cost's state (``None`` without one).

        Shape ``(n_plant, n_plant)`` for ``terminal_cost="lqr"`` (the plant part of the state)
        and ``(n_plant + 1, n_plant + 1)`` for ``"lqr_moves"`` (plant part and the held torque,
        last); read-only, before ``terminal_scale``.
        """
        return None if self._terminal is None else self._terminal["Pf"]

    @property
    def terminal_rest_state(self) -> np.ndarray | None:
        """Rest state of the terminal cost's state for a unit reference (``None`` without one).

        The terminal cost is taken around ``q_ref * terminal_rest_state``; same layout as
        :attr:`terminal_weight`.
        """
        return None if self._terminal is None else self._terminal["x_ref"].copy()

    @property
    def terminal_state_indices(self) -> np.ndarray | None:
        """Indices into ``sys``'s states of the plant part that gets the terminal cost."""
        return None if self._terminal is None else self._terminal["ip"].copy()

    #: Steps taken since :meth:`reset`.
    n_steps: int
    #: Steps that applied the fallback (failed solve or invalid input).
    n_fallbacks: int
    #: Fallback steps in a row (0 after a successful solve).
    consecutive_failures: int
    #: Steps with a non-finite ``x_hat``, reference or previous torque.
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
        """Prediction maps of outputs and torques in ``s = [x_hat, tau_prev]`` and ``dU``."""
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
        Y, T, X = _prediction_matrices(Ad, Bd, Cd, Dd, hp, hc)
        if cfg.delay_steps == 1:
            # the augmented state tau_app(k) equals tau(k-1): fold its column into tau_prev's
            Y[..., nz] += Y[..., n]
            T[:, nz] += T[:, n]
            X[:, nz] += X[:, n]
            Y = np.delete(Y, n, axis=-1)
            T = np.delete(T, n, axis=1)
            X = np.delete(X, n, axis=1)
        ns = n + 1
        self._ns = ns
        self._terminal = None
        if cfg.terminal_cost != "none":
            self._terminal = self._terminal_maps(X[:, :ns], X[:, ns:], T[hp - 1])
        self._Fy = np.ascontiguousarray(Y[..., :ns].reshape(hp * self._np, ns))
        self._Ty = np.ascontiguousarray(Y[..., ns:].reshape(hp * self._np, hc))
        self._Fq, self._Tq = Y[:, self._iq, :ns], Y[:, self._iq, ns:]
        self._Fu, self._Tu = Y[:, self._iu, :ns], Y[:, self._iu, ns:]
        self._Ft, self._Tt = T[:, :ns], T[:, ns:]
        # work vector of a step: z = [x_hat (n), tau_prev, v (hc, last solution), r]
        self._z = np.zeros(ns + hc + 1)

    def _terminal_maps(self, Xs, Xu, T_last) -> dict:
        r"""Model, stage weight and prediction maps of the terminal cost's state.

        Parameters
        ----------
        Xs, Xu : ndarray, shapes ``(nz, ns)``, ``(nz, hc)``
            Terminal state of the prediction model, :math:`\hat z(k+H_p) = X_s s + X_u \Delta
            \mathcal U` (``z`` with the delay state, if any, already folded).
        T_last : ndarray, shape ``(ns + hc,)``
            The torque :math:`\tau(k+H_p-1)` held at the end of the horizon, same maps.

        Returns
        -------
        dict
            ``A, B`` (tail model), ``Cw`` (rows of ``q`` and ``u10`` on its state), ``x_ref``
            (rest state for a unit reference), ``Xs, Xu`` (its prediction maps), ``ip`` (the
            plant states' indices) and the cache ``key, Pf, P``.
        """
        cfg, sys = self._cfg, self._sys
        ip = plant_state_indices(sys, cfg.n_plant_states)
        A, B = sys.A[np.ix_(ip, ip)], sys.B[ip]
        rows = [self._iq, self._iu]
        if np.any(sys.D[rows] != 0.0):
            raise ValueError(f"terminal_cost={cfg.terminal_cost!r} needs D = 0 on the outputs "
                             f"{cfg.q_output!r} and {cfg.u10_output!r}, got {sys.D[rows, 0]}")
        Cw = sys.C[np.ix_(rows, ip)]
        x_ref = rest_state(A, Cw[0])
        Xs, Xu = Xs[ip], Xu[ip]
        if cfg.terminal_cost == "lqr_moves":
            # tail state [x; tau(i-1)], input the move: x+ = A x + B tau(i-1) + B dtau
            npl = ip.size
            Av = np.eye(npl + 1)
            Av[:npl, :npl] = A
            Av[:npl, npl:] = B
            A, B = Av, np.vstack([B, [[1.0]]])
            Cw = np.hstack([Cw, np.zeros((2, 1))])
            x_ref = np.append(x_ref, 0.0)
            Xs = np.vstack([Xs, T_last[None, : Xs.shape[1]]])
            Xu = np.vstack([Xu, T_last[None, Xs.shape[1]:]])
        return dict(A=A, B=B, Cw=Cw, x_ref=x_ref, Xs=np.ascontiguousarray(Xs),
                    Xu=np.ascontiguousarray(Xu), ip=ip, key=None, Pf=None, P=None)

    def _terminal_weight(self) -> np.ndarray:
        """The terminal weight of the config in force (the DARE is solved when weights change)."""
        cfg, term = self._cfg, self._terminal
        key = (cfg.w_q, cfg.w_u10, cfg.w_tau, cfg.terminal_r)
        if term["key"] != key:
            Cw = term["Cw"]
            Q0 = cfg.w_q * np.outer(Cw[0], Cw[0]) + cfg.w_u10 * np.outer(Cw[1], Cw[1])
            if cfg.terminal_cost == "lqr_moves":
                Q0[-1, -1] += cfg.w_tau           # the held torque's stage weight
            Pf, P = terminal_lqr_weight(term["A"], term["B"], Q0, cfg.terminal_r)
            Pf.setflags(write=False)
            P.setflags(write=False)
            term.update(key=key, Pf=Pf, P=P)
        return term["Pf"]

    def _build_qp(self) -> None:
        """Cost, constraint rows and bound constants of the QP from the config.

        The moves are expressed in the solver's variables as ``dU = M v + m tau_prev``
        (see :attr:`MpcConfig.qp_variables`); everything that depends on ``tau_prev`` through
        ``m`` is folded into the ``tau_prev`` column of the maps of ``s``.
        """
        cfg = self._cfg
        hc, hp, nx, ns = cfg.hc, cfg.hp, self._nx, self._ns
        Tq, Tu, Tt = self._Tq, self._Tu, self._Tt
        H = (cfg.w_q * Tq.T @ Tq + cfg.w_u10 * Tu.T @ Tu + cfg.w_tau * Tt.T @ Tt
             + cfg.w_dtau * np.eye(hc))
        G = cfg.w_q * Tq.T @ self._Fq + cfg.w_u10 * Tu.T @ self._Fu + cfg.w_tau * Tt.T @ self._Ft
        g_r = -cfg.w_q * Tq.sum(axis=0)
        term = self._terminal
        if term is not None:
            # (x_N - x_ref r)^T Pf (x_N - x_ref r) with x_N = Xs s + Xu dU: a constant Hessian
            # term and a gradient linear in s and r, i.e. the same per-step product as without
            XuP = cfg.terminal_scale * (term["Xu"].T @ self._terminal_weight())
            H = H + XuP @ term["Xu"]
            H = 0.5 * (H + H.T)
            G = G + XuP @ term["Xs"]
            g_r = g_r - XuP @ term["x_ref"]
        self._H = H
        # normalize the cost (largest Hessian diagonal 1): tolerances then mean the same
        # whatever the overall scale of the weights; the minimizer is unchanged
        c = 1.0 / float(np.max(np.diag(2.0 * H)))
        Hn = 2.0 * c * H
        L = np.tril(np.ones((hc, hc)))                   # tau(k+j) = tau_prev + (L dU)_j
        m = np.zeros(hc)
        if cfg.qp_variables == "levels":                 # v = torques tau(k..k+hc-1)
            M = np.eye(hc) - np.eye(hc, k=-1)
            m[0] = -1.0
            M_mask = M != 0
        elif cfg.qp_variables == "whitened":             # v = R dU, Hn = R^T R
            M = scipy.linalg.solve_triangular(np.linalg.cholesky(Hn).T, np.eye(hc))
            M_mask = np.triu(np.ones((hc, hc), bool))
        else:                                            # v = dU
            M = np.eye(hc)
            M_mask = M != 0
        self._M, self._m_prev = M, m
        Pm = M.T @ Hn @ M
        # linear cost M^T (2c (G s + g_r r) + Hn m tau_prev) as one product with
        # z = [x, tau_prev, v, r] (zero columns for v)
        Gz = np.zeros((hc, ns + hc + 1))
        Gz[:, :ns] = M.T @ (2.0 * c * G)
        Gz[:, nx] += M.T @ (Hn @ m)
        grw = M.T @ (2.0 * c * g_r)
        Gz[:, -1] = grw
        self._Gz = Gz
        # predicted outputs [Psi, Upsilon + Theta m, Theta M] @ z[:ns + hc]
        Fy = self._Fy.copy()
        Fy[:, nx] += self._Ty @ m
        self._Yz = np.ascontiguousarray(np.hstack([Fy, self._Ty @ M]))

        has_q = math.isfinite(cfg.q_min_rad) or math.isfinite(cfg.q_max_rad)
        has_u = math.isfinite(cfg.u10_max_m)
        self._has_q, self._has_u = has_q, has_u
        ns_slack = int(has_q) + int(has_u)
        nv = hc + ns_slack
        self._nv = nv
        self._jq = hc if has_q else -1
        self._ju = hc + int(has_q) if has_u else -1
        # slack scaling sigma = kappa * theta: quadratic term in theta at most 1 (as the
        # moves') and exact-penalty gradient l1 * kappa no larger than the cost gradient of a
        # 1 rad reference error, so that no dual variable dwarfs the others (OSQP's adaptive
        # rho stalls on a huge lone linear cost)
        g0 = max(float(np.linalg.norm(grw)), 1e-12)
        l1q, l2q = c * cfg.soft_q_l1, c * cfg.soft_q_l2          # normalized penalties
        l1u, l2u = c * cfg.soft_u10_l1, c * cfg.soft_u10_l2
        self._sq_scale = min(1.0 / math.sqrt(2.0 * l2q), g0 / l1q if l1q > 0 else math.inf)
        self._su_scale = min(1.0 / math.sqrt(2.0 * l2u), g0 / l1u if l1u > 0 else math.inf)

        zs = np.zeros((hc, ns_slack))
        LM = L @ M
        blocks = [np.hstack([LM, zs]), np.hstack([M, zs]),
                  np.hstack([np.zeros((ns_slack, hc)), np.eye(ns_slack)])]
        LM_mask = np.ones((hc, hc), bool) if cfg.qp_variables == "whitened" else LM != 0
        masks = [np.hstack([LM_mask, zs.astype(bool)]),
                 np.hstack([M_mask, zs.astype(bool)]), blocks[2] != 0]
        soft_F, soft_lo, soft_hi = [], [], []
        idx = np.arange(hp - 1, -1, -cfg.soft_stride)[::-1]    # constrained steps (last kept)
        nr = idx.size
        ninf, pinf = np.full(nr, -np.inf), np.full(nr, np.inf)
        for present, j, T, F, scale, lo_lim, hi_lim in (
            (has_q, self._jq, Tq, self._Fq, self._sq_scale, cfg.q_min_rad, cfg.q_max_rad),
            (has_u, self._ju, Tu, self._Fu, self._su_scale, -cfg.u10_max_m, cfg.u10_max_m),
        ):
            if not present:
                continue
            TM = T[idx] @ M
            Fm = F[idx].copy()
            Fm[:, nx] += T[idx] @ m
            for sign, lo_b, hi_b in ((-1.0, ninf, np.full(nr, hi_lim)),
                                     (1.0, np.full(nr, lo_lim), pinf)):
                blk = np.zeros((nr, nv))
                blk[:, :hc] = TM
                blk[:, j] = sign * scale
                msk = np.zeros((nr, nv), bool)
                msk[:, :hc] = True
                msk[:, j] = True
                blocks.append(blk)
                masks.append(msk)
                soft_F.append(Fm)
                soft_lo.append(lo_b)
                soft_hi.append(hi_b)
        A = np.vstack(blocks)
        mask = np.vstack(masks)
        E = 1.0 / np.maximum(np.linalg.norm(A, axis=1), 1e-300)
        self._A = E[:, None] * A
        self._A_mask = mask
        self._m = A.shape[0]
        self._soft0 = 2 * hc + ns_slack

        # bounds of the tau and box rows, affine in tau_prev: l = l0 + kl tau_prev, u likewise
        tmax, dmax = cfg.tau_max_nm, cfg.dtau_max_nm
        a_tau = 1.0 + L @ m                    # tau rows: tau_j = (L M v)_j + a_tau_j tau_prev
        e2 = E[: 2 * hc]
        self._l0 = e2 * np.concatenate([np.full(hc, -tmax), np.full(hc, -dmax)])
        self._u0 = e2 * np.concatenate([np.full(hc, tmax), np.full(hc, dmax)])
        self._kb = -e2 * np.concatenate([a_tau, m])
        self._E_box0, self._m0 = float(E[hc]), float(m[0])

        def scaled(e, b):
            out = e * np.where(np.isfinite(b), b, 0.0)
            return np.where(np.isposinf(b), OSQP_INFTY, np.where(np.isneginf(b), -OSQP_INFTY, out))

        self._l = np.zeros(self._m)
        self._u = np.zeros(self._m)
        self._l[2 * hc: self._soft0] = 0.0
        self._u[2 * hc: self._soft0] = OSQP_INFTY
        Es = E[self._soft0:]
        if soft_F:
            self._FsE = np.ascontiguousarray(Es[:, None] * np.vstack(soft_F))
            self._lsE = scaled(Es, np.concatenate(soft_lo))
            self._usE = scaled(Es, np.concatenate(soft_hi))
        else:
            self._FsE = np.zeros((0, self._ns))
            self._lsE = self._usE = np.zeros(0)
        self._qv = np.zeros(nv)
        self._qv_head = self._qv[:hc]                 # contiguous view: the cost's moves part
        # compile (or load from numba's cache) the vector assembly now, not in a period
        _assemble_qp_vectors(self._Gz, self._z, self._kb, self._u0, self._l0, self._FsE,
                             self._lsE, self._usE, self._soft0, 0.0, np.zeros(hc),
                             np.zeros(self._m), np.zeros(self._m))
        _plan_outputs(self._M, np.zeros(hc), self._Yz, self._z, self._z.shape[0] - 1)
        self._hc, self._hp = hc, hp
        Pd = np.zeros((nv, nv))
        Pd[:hc, :hc] = Pm
        if has_q:
            self._qv[self._jq] = l1q * self._sq_scale
            Pd[self._jq, self._jq] = 2.0 * l2q * self._sq_scale ** 2
        if has_u:
            self._qv[self._ju] = l1u * self._su_scale
            Pd[self._ju, self._ju] = 2.0 * l2u * self._su_scale ** 2
        self._P_dense = Pd
        self._tau_max = tmax
        self._dtau_max = dmax

    def _P_data(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CSC data, row indices and column pointers of triu(P) on its fixed pattern."""
        hc, nv = self._hc, self._nv
        mask = np.zeros((nv, nv), bool)
        mask[:hc, :hc] = np.triu(np.ones((hc, hc), bool))
        mask[np.arange(hc, nv), np.arange(hc, nv)] = True
        cols, rows = np.nonzero(mask.T)
        indptr = np.searchsorted(cols, np.arange(nv + 1))
        return self._P_dense[rows, cols], rows, indptr

    def _A_data(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CSC data, row indices and column pointers of ``A`` on its fixed pattern."""
        cols, rows = np.nonzero(self._A_mask.T)               # column-major, rows sorted
        indptr = np.searchsorted(cols, np.arange(self._nv + 1))
        return self._A[rows, cols], rows, indptr

    def _setup_solver(self) -> None:
        cfg = self._cfg
        data, rows, indptr = self._A_data()
        A = sp.csc_matrix((data, rows, indptr), shape=(self._m, self._nv))
        P = sp.csc_matrix(self._P_data(), shape=(self._nv, self._nv))
        settings = dict(
            verbose=False,
            eps_abs=cfg.eps_abs,
            eps_rel=cfg.eps_rel,
            max_iter=cfg.max_iter,
            time_limit=cfg.time_limit_s if cfg.time_limit_s > 0 else _NO_TIME_LIMIT_S,
            check_termination=cfg.check_termination,
            rho=cfg.rho,
            alpha=cfg.alpha,
            scaling=cfg.osqp_scaling,
            adaptive_rho=cfg.adaptive_rho,
            adaptive_rho_interval=cfg.adaptive_rho_interval,
            polishing=cfg.polish,
            warm_starting=cfg.warm_start,
        )
        solver = osqp.OSQP()
        solver.setup(P, self._qv.copy(), A, self._l.copy(), self._u.copy(), **settings)
        self._solver = solver
        # The extension object behind the wrapper takes the same vectors as
        # OSQP.update(q=, l=, u=) and solve(), without the wrapper's per-call bookkeeping
        # (bound clipping, a namespace of ~20 info fields: ~15 us of a 20 us step). Bounds are
        # kept within +-OSQP_INFTY here, which is the wrapper's only transformation.
        ext = getattr(solver, "_solver", None)
        ok = all(hasattr(ext, a) for a in ("update_data_vec", "solve", "info", "solution"))
        self._ext = ext if ok else None

    # ------------------------------------------------------------------ run-time changes
    def update_weights(self, **weights: float) -> None:
        """Change cost weights; effective from the next :meth:`step`.

        Parameters
        ----------
        **weights : float
            Any of ``w_q, w_u10, w_dtau, w_tau, soft_q_l1, soft_q_l2, soft_u10_l1,
            soft_u10_l2, terminal_scale, terminal_r`` (validated as in :class:`MpcConfig`).

        Notes
        -----
        ``P`` and ``A`` keep their sparsity patterns, so OSQP's data is updated in place
        (``update(Px=..., Ax=...)``, one refactorization) and the solver stays alive. The warm
        start is reset. A change of ``w_q``, ``w_u10``, ``w_tau`` or ``terminal_r`` solves the
        terminal cost's Riccati equation again (tens of milliseconds on the 26-state plant).
        """
        bad = [k for k in weights if k not in WEIGHT_FIELDS]
        if bad:
            raise ValueError(f"update_weights takes {WEIGHT_FIELDS}, got {bad}")
        self._cfg = replace(self._cfg, **weights)
        self._build_qp()
        self._solver.update(Px=self._P_data()[0], Ax=self._A_data()[0])
        self._solver.warm_start(x=np.zeros(self._nv), y=np.zeros(self._m))

    def update_limits(self, **limits: float) -> None:
        """Change constraint limits; effective from the next :meth:`step`.

        Parameters
        ----------
        **limits : float
            Any of ``tau_max_nm, dtau_max_nm, q_min_rad, q_max_rad, u10_max_m``.

        Notes
        -----
        Changing finite values touches only the bound vectors (the solver and its warm start
        stay). Making a soft limit finite that was infinite, or the reverse, adds or removes
        constraint rows and a slack: the QP is set up anew (warm start lost; plan and
        counters kept).
        """
        bad = [k for k in limits if k not in LIMIT_FIELDS]
        if bad:
            raise ValueError(f"update_limits takes {LIMIT_FIELDS}, got {bad}")
        self._cfg = replace(self._cfg, **limits)
        old = (self._has_q, self._has_u)
        self._build_qp()
        if (self._has_q, self._has_u) != old:
            self._setup_solver()

    def update_solver_settings(self, **settings) -> None:
        """Change OSQP settings that need no new setup; effective from the next :meth:`step`.

        Parameters
        ----------
        **settings
            Any of ``eps_abs, eps_rel, max_iter, time_limit_s, check_termination, alpha,
            polish, warm_start`` (validated as in :class:`MpcConfig`).
        """
        bad = [k for k in settings if k not in SOLVER_FIELDS]
        if bad:
            raise ValueError(f"update_solver_settings takes {tuple(SOLVER_FIELDS)}, got {bad}")
        self._cfg = replace(self._cfg, **settings)
        osqp_settings = {SOLVER_FIELDS[k]: getattr(self._cfg, k) for k in settings}
        if "time_limit" in osqp_settings and osqp_settings["time_limit"] <= 0:
            osqp_settings["time_limit"] = _NO_TIME_LIMIT_S
        self._solver.update_settings(**osqp_settings)

    # ------------------------------------------------------------------ step
    def step(self, x_hat, q_ref_rad, u_prev_nm: float | None = None,
             first_range_nm: tuple[float, float] | None = None) -> MpcResult:
        """Compute the torque for this period.

        Parameters
        ----------
        x_hat : array_like, shape ``(nstates,)``
            State estimate :math:`\\hat x(k|k)` of ``sys``.
        q_ref_rad : float
            Crank reference, held over the horizon [rad].
        u_prev_nm : float, optional
            Torque applied in the previous period :math:`\\tau(k-1)` [N m]; default the torque
            this controller returned last.
        first_range_nm : (float, float), optional
            A range ``(lo, hi)`` [N m] this period's torque must also lie in, e.g. within
            ``dtau_max_nm`` of each torque that may still be in force when it is applied (a
            realtime loop whose last command may or may not have been applied yet). Ignored
            when it does not meet the usual limits around ``u_prev_nm``.

        Returns
        -------
        MpcResult

        Raises
        ------
        ValueError
            ``x_hat`` of the wrong size, a non-scalar reference or previous torque, or a
        ``first_range_nm`` that is not two finite numbers with ``lo <= hi``.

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
        nx = self._nx
        x = np.asarray(x_hat, dtype=float)
        if x.shape != (nx,):
            if x.size == nx and x.ndim == 2 and 1 in x.shape:
                x = x.reshape(nx)
            else:
                raise ValueError(f"x_hat must have shape ({nx},), got {x.shape}")
        if type(q_ref_rad) is not float and np.ndim(q_ref_rad) != 0:
            raise ValueError(f"q_ref_rad must be a scalar, got shape {np.shape(q_ref_rad)}")
        r = float(q_ref_rad)
        if u_prev_nm is None:
            u_prev = self._u_last
        else:
            if type(u_prev_nm) is not float and np.ndim(u_prev_nm) != 0:
                raise ValueError(f"u_prev_nm must be a scalar, got shape {np.shape(u_prev_nm)}")
            u_prev = float(u_prev_nm)
        rng = None
        if first_range_nm is not None:
            try:
                if len(first_range_nm) != 2:
                    raise ValueError
                a_lo, a_hi = float(first_range_nm[0]), float(first_range_nm[1])
            except (TypeError, ValueError):
                raise ValueError(f"first_range_nm must be (lo, hi), got {first_range_nm!r}") \
                    from None
            if not (math.isfinite(a_lo) and math.isfinite(a_hi) and a_lo <= a_hi):
                raise ValueError(f"first_range_nm must be finite with lo <= hi, got "
                                 f"{first_range_nm!r}")
            rng = (a_lo, a_hi)
        self.n_steps += 1
        # one reduction, not ndarray.sum's wrapper (a sum that overflows counts as non-finite)
        if not (math.isfinite(r) and math.isfinite(u_prev)
                and math.isfinite(np.add.reduce(x))):
            self.n_invalid_inputs += 1
            if not math.isfinite(u_prev):
                u_prev = self._u_last
            return self._fallback(u_prev, "invalid input", 0, 0.0, False,
                                  self._usable_range(u_prev, rng))
        rng = self._usable_range(u_prev, rng)

        hc = self._hc
        z = self._z
        z[:nx] = x
        z[nx] = u_prev
        z[-1] = r
        qv, lo, up = self._qv, self._l, self._u
        _assemble_qp_vectors(self._Gz, z, self._kb, self._u0, self._l0, self._FsE, self._lsE,
                             self._usE, self._soft0, u_prev, self._qv_head, lo, up)
        tmax, dmax = self._tau_max, self._dtau_max
        # first move: if tau_prev is further than dtau_max outside the limits, let it return
        # straight to the nearest limit (the box row of dtau_0 widens)
        d_lo, d_hi = min(-dmax, tmax - u_prev), max(dmax, -tmax - u_prev)
        if rng is not None:
            d_lo, d_hi = max(d_lo, rng[0] - u_prev), min(d_hi, rng[1] - u_prev)
        lo[hc] = self._E_box0 * (d_lo - self._m0 * u_prev)
        up[hc] = self._E_box0 * (d_hi - self._m0 * u_prev)

        t0 = time.perf_counter()
        ext = self._ext
        if ext is not None:
            err = ext.update_data_vec(q=qv, l=lo, u=up)
            ext.solve()
            info = ext.info
            status_val, status, iters = info.status_val, info.status, info.iter
            sol = ext.solution.x
        else:
            err = 0
            self._solver.update(q=qv, l=lo, u=up)
            res = self._solver.solve(raise_error=False)
            status_val, status, iters = res.info.status_val, res.info.status, res.info.iter
            sol = res.x
        solve_time = time.perf_counter() - t0

        finite = math.isfinite(np.add.reduce(sol))
        if err or status_val not in _SOLVED or not finite:
            if err:
                status = f"update rejected (OSQP error {err})"
            if not finite:
                self._solver.warm_start(x=np.zeros(self._nv), y=np.zeros(self._m))
            return self._fallback(u_prev, status, iters, solve_time, True, rng)

        v = sol[:hc]
        z[nx + 1: nx + 1 + hc] = v
        du, y_pred = _plan_outputs(self._M, v, self._Yz, z, z.shape[0] - 1)
        if self._m0:
            du[0] -= u_prev
        du.flags.writeable = False                    # shared by the result and the plan
        # the solver's tolerance may leave a limit violated by ~eps: clamp to both
        lo_t, hi_t = self._first_limits(u_prev, rng)
        tau = u_prev + float(du[0])
        tau = lo_t if tau < lo_t else (hi_t if tau > hi_t else tau)
        self._plan = du
        self._plan_age = 0
        self.consecutive_failures = 0
        self._u_last = tau
        sq = max(float(sol[self._jq]) * self._sq_scale, 0.0) if self._has_q else 0.0
        su = max(float(sol[self._ju]) * self._su_scale, 0.0) if self._has_u else 0.0
        smax = max(sq, su / self._cfg.u10_max_m) if self._has_u else sq
        return MpcResult(tau, y_pred.reshape(self._hp, self._np), du, status, iters,
                         solve_time, False, smax, sq, su, False)

    def _first_limits(self, u_prev: float, rng: tuple[float, float] | None = None):
        """Range of this period's torque: within dtau_max of ``u_prev`` and tau_max (the
        nearest limit if ``u_prev`` is far outside), and within ``rng`` if given."""
        tmax, dmax = self._tau_max, self._dtau_max
        lo_t, hi_t = max(u_prev - dmax, -tmax), min(u_prev + dmax, tmax)
        if lo_t > hi_t:                               # tau_prev far outside: nearest limit
            lo_t, hi_t = -tmax, tmax
        if rng is not None:
            lo_t, hi_t = max(lo_t, rng[0]), min(hi_t, rng[1])
        return lo_t, hi_t

    def _usable_range(self, u_prev: float, rng):
        """``rng`` if it meets the usual limits of the first torque around ``u_prev``."""
        if rng is None or not math.isfinite(u_prev):
            return None
        lo_t, hi_t = self._first_limits(u_prev, rng)
        if lo_t <= hi_t:
            return rng
        self.n_first_range_ignored += 1
        return None

    n_first_range_ignored: int = 0

    def _fallback(self, u_prev: float, status: str, iters: int, solve_time: float,
                  predict: bool, rng: tuple[float, float] | None = None) -> MpcResult:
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
        if rng is not None:
            tau = min(max(tau, rng[0]), rng[1])
        self._u_last = tau
        if predict:
            s = self._z[: self._ns]
            y_pred = (self._Fy @ s + self._Ty @ shifted).reshape(cfg.hp, self._np)
        else:
            y_pred = np.full((cfg.hp, self._np), np.nan)
        return MpcResult(tau, y_pred, shifted, status, iters, solve_time, True, math.nan,
                         math.nan, math.nan, safe_stop)
