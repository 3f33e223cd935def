"""The MPC controller: one step per control period, with a defined fallback."""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from flexmpc_ros.control.mpc.backend import (
    DATA_VALIDATION_ERROR,
    NO_TIME_LIMIT_S,
    SOLVED,
    OsqpBackend,
    osqp_settings,
)
from flexmpc_ros.control.mpc.config import LIMIT_FIELDS, SOLVER_FIELDS, WEIGHT_FIELDS, MpcConfig
from flexmpc_ros.control.mpc.prediction import PredictionMaps, prediction_maps
from flexmpc_ros.control.mpc.qp import (
    CondensedQp,
    assemble_qp_vectors,
    plan_moves,
    unconstrained_solution,
)
from flexmpc_ros.control.mpc.terminal import TerminalCost
from flexmpc_ros.model.linear import LinearSystem

#: :attr:`MpcResult.status` of a step solved in closed form (``MpcConfig.unconstrained_first``)
CLOSED_FORM_STATUS = "solved, no constraint active"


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
        Computed when first read: a control loop that never reads it does not pay for the
        ``hp x noutputs`` product in its period.
    dtau_plan_nm : ndarray, shape ``(hc,)``
        Torque moves of the plan in force (the fallback's shifted plan after a failure) [N m].
    status : str
        OSQP's status text (``"solved"``, ``"maximum iterations reached"``, ...),
        :data:`CLOSED_FORM_STATUS` when no constraint was active and the step took the QP's
        exact solution in closed form (``MpcConfig.unconstrained_first``), or ``"invalid
        input"`` when the step was not attempted.
    iterations : int
        ADMM iterations of this solve (0 when not attempted or solved in closed form).
    solve_time_s : float
        Wall time of the closed form, or of OSQP's vector update and solve [s].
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
    #: the prediction, or None until first read
    _y_pred: np.ndarray | None
    dtau_plan_nm: np.ndarray
    status: str
    iterations: int
    solve_time_s: float
    fallback: bool
    slack_max: float
    slack_q_rad: float
    slack_u10_m: float
    safe_stop_required: bool
    #: what ``y_pred`` is computed from: ``(Yz, z_head, shape)``, ``y = Yz @ z_head``
    _y_from: tuple | None = field(default=None, repr=False, compare=False)

    @property
    def y_pred(self) -> np.ndarray:
        if self._y_pred is None:
            Yz, z_head, shape = self._y_from
            self._y_pred = (Yz @ z_head).reshape(shape)
        return self._y_pred


class MpcController:
    r"""Constrained MPC on a discrete linear model, solved with OSQP (package docstring).

    Parameters
    ----------
    sys : LinearSystem
        Discrete prediction model (``dt_s`` set), ``n`` states, one input (torque [N m]),
        outputs including ``config.q_output`` and ``config.u10_output`` (looked up by name).
    config : MpcConfig, optional

    Notes
    -----
    The QP, its decision vector and its constraint rows are laid out in
    :mod:`flexmpc_ros.control.mpc.qp`; ``P`` and ``A`` are set up once and change only when the
    weights do (same sparsity pattern). A step writes only ``q``, ``l``, ``u``.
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
        return None if self._terminal is None else self._terminal.Pf

    @property
    def terminal_rest_state(self) -> np.ndarray | None:
        """Rest state of the terminal cost's state for a unit reference (``None`` without one).

        The terminal cost is taken around ``q_ref * terminal_rest_state``; same layout as
        :attr:`terminal_weight`.
        """
        return None if self._terminal is None else self._terminal.x_ref.copy()

    @property
    def terminal_state_indices(self) -> np.ndarray | None:
        """Indices into ``sys``'s states of the plant part that gets the terminal cost."""
        return None if self._terminal is None else self._terminal.ip.copy()

    #: Steps taken since :meth:`reset`.
    n_steps: int
    #: Steps that applied the fallback (failed solve or invalid input).
    n_fallbacks: int
    #: Fallback steps in a row (0 after a successful solve).
    consecutive_failures: int
    #: Steps with a non-finite ``x_hat``, reference or previous torque.
    n_invalid_inputs: int

    def unconstrained_gain(self) -> tuple[np.ndarray, float]:
        r"""The first torque move of the unconstrained minimizer as a linear law.

        With no constraint active the QP's solution is :math:`\Delta\mathcal U = -H^{-1}(G s
        + g_r r)`, ``s = [x_hat, tau_prev]``; its first entry is

        .. math::
            \Delta\tau(k) = k_s^T s + k_r r ,

        the control law the MPC applies near rest (linear closed-loop analysis,
        :func:`flexmpc_ros.control.robust.closed_loop_matrix`).

        Returns
        -------
        k_s : ndarray, shape ``(nstates + 1,)``
            Gain on ``[x_hat, tau_prev]``.
        k_r : float
            Gain on the reference.
        """
        qp = self._qp
        K = -np.linalg.solve(qp.H, qp.G)
        k_r = -np.linalg.solve(qp.H, qp.g_r)
        return K[0].copy(), float(k_r[0])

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
        self.n_closed_form = 0          # steps solved by unconstrained_solution, not OSQP
        self._solver.reset_warm_start()
        self._osqp_behind = False       # True: closed-form steps since OSQP's last solve

    def _build_prediction(self) -> None:
        """Prediction maps of outputs and torques in ``s = [x_hat, tau_prev]`` and ``dU``."""
        cfg = self._cfg
        hp, hc = cfg.hp, cfg.hc
        Y, T, X = prediction_maps(self._sys, hp, hc, cfg.delay_steps)
        ns = self._nx + 1
        self._terminal = None
        if cfg.terminal_cost != "none":
            self._terminal = TerminalCost(self._sys, cfg, self._iq, self._iu, X[:, :ns],
                                          X[:, ns:], T[hp - 1])
        self._maps = PredictionMaps(Y, T, self._nx, self._iq, self._iu)
        # work vector of a step: z = [x_hat (n), tau_prev, v (hc, last solution), r]
        self._z = np.zeros(ns + hc + 1)

    def _build_qp(self) -> None:
        """The QP of the configuration in force."""
        self._qp = CondensedQp(self._cfg, self._maps, self._terminal, self._z)

    def _setup_solver(self) -> None:
        qp = self._qp
        self._solver = OsqpBackend(qp.P_matrix(), qp.qv, qp.A_matrix(), qp.l, qp.u,
                                   osqp_settings(self._cfg))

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
        self._solver.update_matrices(self._qp.P_csc()[0], self._qp.A_csc()[0])
        self._solver.reset_warm_start()
        self._osqp_behind = False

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
        old = (self._qp.has_q, self._qp.has_u)
        self._build_qp()
        if (self._qp.has_q, self._qp.has_u) != old:
            self._setup_solver()
            self._osqp_behind = False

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
        changed = {SOLVER_FIELDS[k]: getattr(self._cfg, k) for k in settings
                   if SOLVER_FIELDS[k] is not None}
        if "time_limit" in changed and changed["time_limit"] <= 0:
            changed["time_limit"] = NO_TIME_LIMIT_S
        if changed:
            self._solver.update_settings(**changed)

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
        if not (math.isfinite(r) and math.isfinite(u_prev)):
            self.n_invalid_inputs += 1
            if not math.isfinite(u_prev):
                u_prev = self._u_last
            return self._fallback(u_prev, "invalid input", 0, 0.0, False,
                                  self._usable_range(u_prev, rng))
        rng = self._usable_range(u_prev, rng)

        qp = self._qp
        hc = qp.hc
        z = self._z
        z[:nx] = x
        z[nx] = u_prev
        z[-1] = r
        qv, lo, up = qp.qv, qp.l, qp.u
        # the assembly also checks x: a non-finite estimate leaves the QP's vectors unchanged
        if not assemble_qp_vectors(qp.Gz, z, qp.kb, qp.u0, qp.l0, qp.FsE, qp.lsE, qp.usE,
                                   qp.soft0, u_prev, qp.qv_head, lo, up):
            self.n_invalid_inputs += 1
            return self._fallback(u_prev, "invalid input", 0, 0.0, False, rng)
        tmax, dmax = qp.tau_max, qp.dtau_max
        # first move: if tau_prev is further than dtau_max outside the limits, let it return
        # straight to the nearest limit (the box row of dtau_0 widens)
        d_lo, d_hi = min(-dmax, tmax - u_prev), max(dmax, -tmax - u_prev)
        if rng is not None:
            d_lo, d_hi = max(d_lo, rng[0] - u_prev), min(d_hi, rng[1] - u_prev)
        lo[hc] = qp.E_box0 * (d_lo - qp.m0 * u_prev)
        up[hc] = qp.E_box0 * (d_hi - qp.m0 * u_prev)

        t0 = time.perf_counter()
        # every other row has l <= u by construction; this one depends on first_range_nm
        err = DATA_VALIDATION_ERROR if lo[hc] > up[hc] else 0
        if (not err and self._cfg.unconstrained_first and qp.P_moves_inv is not None
                and unconstrained_solution(qp.P_moves_inv, qp.qv_head, qp.A_moves, lo, up,
                                           qp.sol_closed_form)):
            status_val, status, iters, sol = SOLVED[0], CLOSED_FORM_STATUS, 0, qp.sol_closed_form
            self._osqp_behind = True
            self.n_closed_form += 1
        else:
            if not err:
                if self._osqp_behind:       # OSQP's last point is older than the plan
                    self._solver.warm_start_primal(qp.sol_closed_form)  # this step's minimizer
                    self._osqp_behind = False
                err = self._solver.update_vectors(qv, lo, up)
            status_val, status, iters, sol = self._solver.solve()
        solve_time = time.perf_counter() - t0

        # the plan's moves, None if the solution is not finite (v goes into z for y_pred)
        du = plan_moves(qp.M, sol, z, nx + 1)
        if err or status_val not in SOLVED or du is None:
            if err:
                status = f"update rejected (OSQP error {err})"
            if du is None:
                if not err and status_val in SOLVED:
                    status = f"{status}, but the solution is not finite"
                self._solver.reset_warm_start()
            return self._fallback(u_prev, status, iters, solve_time, True, rng)

        if qp.m0:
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
        sq = max(float(sol[qp.jq]) * qp.sq_scale, 0.0) if qp.has_q else 0.0
        su = max(float(sol[qp.ju]) * qp.su_scale, 0.0) if qp.has_u else 0.0
        smax = max(sq, su / self._cfg.u10_max_m) if qp.has_u else sq
        return MpcResult(tau, None, du, status, iters, solve_time, False, smax, sq, su, False,
                         (qp.Yz, z[:-1].copy(), (qp.hp, self._np)))

    def _first_limits(self, u_prev: float, rng: tuple[float, float] | None = None):
        """Range of this period's torque: within dtau_max of ``u_prev`` and tau_max (the
        nearest limit if ``u_prev`` is far outside), and within ``rng`` if given."""
        tmax, dmax = self._qp.tau_max, self._qp.dtau_max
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
        tmax, dmax = self._qp.tau_max, self._qp.dtau_max
        if safe_stop:
            tau = u_prev - min(max(u_prev, -dmax), dmax)
        else:
            tau = u_prev + min(max(float(shifted[0]), -dmax), dmax)
        tau = min(max(tau, -tmax), tmax)
        if rng is not None:
            tau = min(max(tau, rng[0]), rng[1])
        self._u_last = tau
        if predict:
            s = self._z[: self._nx + 1]
            y_pred = (self._maps.Fy @ s + self._maps.Ty @ shifted).reshape(cfg.hp, self._np)
        else:
            y_pred = np.full((cfg.hp, self._np), np.nan)
        return MpcResult(tau, y_pred, shifted, status, iters, solve_time, True, math.nan,
                         math.nan, math.nan, safe_stop)
