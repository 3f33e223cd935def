"""Configuration of the MPC: horizons, weights, limits, terminal cost and OSQP settings."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from flexmpc_ros.config import config_field as _f
from flexmpc_ros.config import validate_fields

#: Choices of :attr:`MpcConfig.qp_variables`.
QP_VARIABLES = ("levels", "moves", "whitened")
#: Choices of :attr:`MpcConfig.terminal_cost`.
TERMINAL_COSTS = ("none", "lqr", "lqr_moves")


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

    #: Named tunings for the closed loop of scenario S0 (:func:`flexmpc_ros.config.preset`),
    #: tuned on the nonlinear plant for the paper's u10_erls (a grid over w_u10, w_dtau and
    #: terminal_r on S0 and the robustness cases: the paper's Table 2 row beaten with the fewest
    #: unstable cases). ``"s0_1khz"``: Ts = 1 ms; ``"s0_100hz"``: any period of 5 ms or more,
    #: where Hp 55 and Hc 5 *steps* predict 550 ms, with a lighter move weight and a faster tail.
    PRESETS: ClassVar[dict[str, dict]] = {
        "s0_1khz": dict(w_u10=1.5e3, w_dtau=0.15, terminal_r=400.0),
        "s0_100hz": dict(w_u10=1e3, w_dtau=0.01, terminal_r=6.0),
    }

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
                          "(-inf: none)", "rad", infinite=True)
    q_max_rad: float = _f(math.inf, "soft upper limit on the predicted crank angle (inf: none)",
                          "rad", infinite=True)
    u10_max_m: float = _f(math.inf, "soft limit |u10| <= u10_max on the predicted "
                          "deflection (inf: none)", "m", 0.0, math.inf, lo_open=True,
                          infinite=True)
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
    unconstrained_first: bool = _f(True, "try the QP's unconstrained minimizer first: when it "
                                   "meets every constraint it is the QP's exact solution and "
                                   "OSQP is not called (status 'solved, no constraint "
                                   "active'); false: OSQP every period")
    qp_variables: str = _f("levels", "the solver's variables: 'levels' (the torques "
                           "tau(k..k+hc-1)), 'moves' (dtau) or 'whitened' (R dtau, 2H = R^T R)",
                           choices=QP_VARIABLES)
    terminal_cost: str = _f("lqr_moves", "terminal cost on the predicted state at the horizon's "
                            "end (the infinite-horizon LQ cost-to-go of an unconstrained tail, "
                            "from the DARE): 'lqr_moves' (plant state and held torque, the tail "
                            "moves the torque), 'lqr' (plant state, the tail sets the torque) "
                            "or 'none'", choices=TERMINAL_COSTS)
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
        validate_fields(self)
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
                 "soft_u10_l2", "terminal_scale", "terminal_r")
#: Config fields :meth:`MpcController.update_limits` may change.
LIMIT_FIELDS = ("tau_max_nm", "dtau_max_nm", "q_min_rad", "q_max_rad", "u10_max_m")
#: Config fields :meth:`MpcController.update_solver_settings` may change, with OSQP's names
#: (None: the controller's own, not OSQP's).
SOLVER_FIELDS = {"eps_abs": "eps_abs", "eps_rel": "eps_rel", "max_iter": "max_iter",
                 "time_limit_s": "time_limit", "check_termination": "check_termination",
                 "alpha": "alpha", "polish": "polishing", "warm_start": "warm_starting",
                 "unconstrained_first": None}
