"""MPC: closed-form unconstrained gain, limits, soft constraints, fallback, run-time changes.

The toy plant is a rigid crank (double integrator, inertia of the real crank) carrying one
lightly damped flexible mode excited by the crank's acceleration; outputs ``q`` and the modal
deflection ``u10_local``. The controller's prediction model is the plant itself (exact model),
so what the MPC predicts for the next period is what happens.
"""
import math
from dataclasses import fields, replace

import numpy as np
import pytest
import scipy.linalg

from flexmpc_ros.control.mpc import (
    CLOSED_FORM_STATUS,
    MpcConfig,
    MpcController,
    MpcResult,
    plant_state_indices,
    rest_state,
    terminal_lqr_weight,
)
from flexmpc_ros.model.linear import LinearSystem

TOL = {
    "closed_form_tau_nm": 1e-6,  # OSQP (polished) vs normal equations
    "closed_form_y": 1e-7,  # predicted outputs vs direct simulation of the plan [rad, m]
    "limit_nm": 1e-12,  # torque limits are clamped exactly: never beyond
    "active_nm": 1e-3,  # an active limit is reached to within the solver's tolerance
    "track_rad": 1e-4,  # |q - r| after 1.5 s
    "residual_u10_m": 1e-7,  # |u10| after 1.5 s with the vibration weight
    "soft_q_rad": 1e-4,  # closed-loop q above a feasible soft limit
    "soft_u10_rel": 2e-2,  # closed-loop |u10| above a feasible soft limit, relative
    "slack_match_rad": 1e-4,  # reported slack vs largest predicted violation
    "same_solution_nm": 1e-6,  # two controllers solving the same QP
    "same_solution_y": 1e-5,  # their predictions over the horizon [rad, m]
    "terminal_rel": 1e-6,  # terminal weight vs scipy's DARE on the toy (regularization 1e-12)
    "psd_rel": 1e-12,  # smallest eigenvalue of a PSD weight, relative to the largest
    "lqr_gain_nm": 1e-5,  # first move with the terminal cost vs the infinite-horizon LQR
    "rest_state": 1e-12,  # least-norm rest state vs its closed form
}

J_KGM2 = 0.026  # reflected crank inertia of the real plant (spec/model.md)
F_MODE_HZ = 15.0  # one flexible mode
ZETA = 0.01  # light damping: left alone, the mode rings for seconds
COUPLING_M = 0.03  # modal deflection per unit crank acceleration mass term [m rad^-1 ...]
DT_S = 1e-3


def toy_system(dt_s=DT_S, outputs=("q", "u10_erls")) -> LinearSystem:
    """Rigid crank + one mode: states [q, dq, e, de], input tau, outputs by name."""
    w = 2.0 * math.pi * F_MODE_HZ
    A = np.array([[0.0, 1.0, 0.0, 0.0],
                  [0.0, 0.0, 0.0, 0.0],
                  [0.0, 0.0, 0.0, 1.0],
                  [0.0, 0.0, -w * w, -2.0 * ZETA * w]])
    B = np.array([[0.0], [1.0 / J_KGM2], [0.0], [-COUPLING_M / J_KGM2]])
    rows = {"q": [1.0, 0.0, 0.0, 0.0], "u10_erls": [0.0, 0.0, 1.0, 0.0],
            "defl": [0.0, 0.0, 1.0, 0.0]}
    C = np.array([rows[name] for name in outputs])
    cont = LinearSystem(A, B, C, np.zeros((len(outputs), 1)), None,
                        ("q", "dq", "e", "de"), ("tau",), tuple(outputs))
    return cont.discretize(dt_s)


def closed_loop(ctrl, sys, r, n, x0=None, delay=False):
    """Run ``n`` periods; returns states (n+1, 4), commands (n,), results."""
    x = np.zeros(sys.nstates) if x0 is None else np.array(x0, dtype=float)
    xs, taus, results = [x.copy()], [], []
    applied = 0.0
    for _ in range(n):
        res = ctrl.step(x, r)
        results.append(res)
        taus.append(res.tau_nm)
        if not delay:
            applied = res.tau_nm
        x = sys.A @ x + sys.B[:, 0] * applied
        if delay:
            applied = res.tau_nm  # applied from the next period on
        xs.append(x.copy())
    return np.array(xs), np.array(taus), results


def simulate_plan(sys, x0, tau_prev, dtau, hp, delay=False):
    """Outputs y(k+1..k+hp) for the moves ``dtau`` (held after the control horizon)."""
    hc = len(dtau)
    cmd = tau_prev + np.cumsum(dtau)
    u_seq = np.array([cmd[min(i, hc - 1)] for i in range(hp + 1)])
    if delay:
        u_seq = np.concatenate([[tau_prev], u_seq[:-1]])
    x = np.array(x0, dtype=float)
    ys = []
    for i in range(hp):
        x = sys.A @ x + sys.B[:, 0] * u_seq[i]
        ys.append(sys.C @ x + sys.D[:, 0] * u_seq[i + 1])
    return np.array(ys)


#: Cost for the toy tests of limits, soft constraints, fallback and delay: the paper's cost
#: (no terminal cost) with a lively move weight. The defaults are tuned for the flexible
#: four-bar (a +-30 % model mismatch to survive); the terminal cost has its own section below.
TOY_WEIGHTS = dict(w_u10=3.0e3, w_dtau=1.0e-3, terminal_cost="none")


def toy_config(**kw) -> MpcConfig:
    return MpcConfig(**{**TOY_WEIGHTS, **kw})


def tight(**kw) -> MpcConfig:
    base = dict(TOY_WEIGHTS, eps_abs=1e-10, eps_rel=1e-10, max_iter=20000, polish=True)
    base.update(kw)
    return MpcConfig(**base)


# ---------------------------------------------------------------- configuration


def test_config_fields_carry_doc_and_unit_and_defaults_are_the_paper():
    for f in fields(MpcConfig):
        assert f.metadata.get("doc"), f.name
        assert "unit" in f.metadata, f.name
    cfg = MpcConfig()
    assert (cfg.hp, cfg.hc, cfg.tau_max_nm, cfg.delay_steps) == (55, 5, 5.0, 0)


@pytest.mark.parametrize("kw, match", [
    (dict(hp=0), "hp must be >= 1"),
    (dict(hc=6, hp=5), "hc must be <= hp"),
    (dict(hc=2.0), "hc must be an integer"),
    (dict(w_q=math.nan), "w_q must be a number"),
    (dict(w_q=-1.0), "w_q must be >= 0"),
    (dict(w_dtau=0.0), "w_dtau must be > 0"),
    (dict(tau_max_nm=0.0), "tau_max_nm must be > 0"),
    (dict(q_min_rad=0.5, q_max_rad=0.5), "q_min_rad must be < q_max_rad"),
    (dict(u10_max_m=-1e-3), "u10_max_m must be > 0"),
    (dict(delay_steps=2), "delay_steps must be <= 1"),
    (dict(polish=1), "polish must be a bool"),
    (dict(q_output=""), "q_output must be a non-empty string"),
    (dict(terminal_cost="quadratic"), "terminal_cost must be one of"),
    (dict(terminal_scale=-1.0), "terminal_scale must be >= 0"),
    (dict(terminal_r=0.0), "terminal_r must be > 0"),
    (dict(n_plant_states=-1), "n_plant_states must be >= 0"),
    (dict(w_q=0.0, w_u10=0.0, w_dtau=1e-300, w_tau=0.0), None),
])
def test_config_validation(kw, match):
    if match is None:
        MpcConfig(**kw)  # tiny but positive: accepted
        return
    with pytest.raises(ValueError, match=match):
        MpcConfig(**kw)


def test_constructor_rejects_unsuitable_systems():
    sys = toy_system()
    cont = LinearSystem(np.eye(2), np.ones((2, 1)), np.eye(2), np.zeros((2, 1)), None,
                        output_names=("q", "u10_erls"))
    with pytest.raises(ValueError, match="discrete"):
        MpcController(cont)
    two_in = LinearSystem(sys.A, np.hstack([sys.B, sys.B]), sys.C, np.zeros((2, 2)), DT_S,
                          output_names=sys.output_names)
    with pytest.raises(ValueError, match="1 input"):
        MpcController(two_in)
    with pytest.raises(ValueError, match="no output named 'u10_erls'"):
        MpcController(toy_system(outputs=("q", "defl")))


# ---------------------------------------------------------------- closed form


def _closed_form_gain(sys, cfg):
    """Unconstrained MPC gain K: tau = tau_prev + K @ [x, tau_prev, r] (normal equations)."""
    hp, hc, n = cfg.hp, cfg.hc, sys.nstates
    iq, iu = sys.output_index("q"), sys.output_index("u10_erls")
    theta = np.stack([simulate_plan(sys, np.zeros(n), 0.0, np.eye(hc)[j], hp)
                      for j in range(hc)], axis=-1)                      # (hp, p, hc)
    hold = np.array([[1.0 if j <= min(i, hc - 1) else 0.0 for j in range(hc)]
                     for i in range(hp)])                                # tau(k+i) from dU
    # weighted least squares: rows sqrt(w) * (prediction - target)
    M = np.vstack([math.sqrt(cfg.w_q) * theta[:, iq, :], math.sqrt(cfg.w_u10) * theta[:, iu, :],
                   math.sqrt(cfg.w_dtau) * np.eye(hc), math.sqrt(cfg.w_tau) * hold])
    cols = []
    for k in range(n + 2):  # the response to each entry of [x, tau_prev, r]
        e = np.eye(n + 2)[k]
        x0, tau_prev, r = e[:n], e[n], e[n + 1]
        free = simulate_plan(sys, x0, tau_prev, np.zeros(hc), hp)
        b = np.concatenate([math.sqrt(cfg.w_q) * (r - free[:, iq]),
                            -math.sqrt(cfg.w_u10) * free[:, iu], np.zeros(hc),
                            -math.sqrt(cfg.w_tau) * tau_prev * np.ones(hp)])
        cols.append(np.linalg.solve(M.T @ M, M.T @ b))
    return np.array(cols).T[0]  # first move


def _random_unconstrained_steps(ctrl, seed: int, n: int):
    """``n`` steps of ``ctrl`` from random states, previous torques and references of the toy
    system's scale: ``(x, tau_prev, r, result)``, each solved without a fallback."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        x = rng.normal(size=4) * np.array([0.1, 1.0, 1e-4, 1e-2])
        tau_prev, r = rng.normal(), rng.normal() * 0.3
        res = ctrl.step(x, r, u_prev_nm=tau_prev)
        # no constraint can be active: the step's own closed form, or OSQP when it is off
        want = CLOSED_FORM_STATUS if ctrl.config.unconstrained_first else "solved"
        assert res.status == want and not res.fallback
        assert (res.iterations == 0) == ctrl.config.unconstrained_first
        yield x, tau_prev, r, res


@pytest.mark.parametrize("unconstrained_first", [True, False])
def test_unconstrained_step_equals_closed_form_gain(unconstrained_first):
    sys = toy_system()
    cfg = tight(tau_max_nm=1e6, dtau_max_nm=1e6, w_tau=1e-3, terminal_cost="none",
                unconstrained_first=unconstrained_first)
    K = _closed_form_gain(sys, cfg)  # without terminal cost (with: see the terminal section)
    ctrl = MpcController(sys, cfg)
    for x, tau_prev, r, res in _random_unconstrained_steps(ctrl, seed=1, n=5):
        expected = tau_prev + K @ np.concatenate([x, [tau_prev, r]])
        assert res.tau_nm == pytest.approx(expected, abs=TOL["closed_form_tau_nm"])
        # the predicted outputs are the model's response to the returned plan
        y_sim = simulate_plan(sys, x, tau_prev, res.dtau_plan_nm, cfg.hp)
        np.testing.assert_allclose(res.y_pred, y_sim, rtol=0, atol=TOL["closed_form_y"])
        assert res.slack_max == 0.0


def test_outputs_are_found_by_name_not_position():
    cfg = tight(tau_max_nm=1e6, dtau_max_nm=1e6)
    a = MpcController(toy_system(), cfg)
    b = MpcController(toy_system(outputs=("u10_erls", "q")), cfg)
    x = np.array([0.05, -0.2, 2e-4, 0.0])
    ra, rb = a.step(x, 0.2), b.step(x, 0.2)
    assert ra.tau_nm == pytest.approx(rb.tau_nm, abs=TOL["same_solution_nm"])
    np.testing.assert_allclose(ra.y_pred, rb.y_pred[:, ::-1], atol=TOL["closed_form_y"])


# ---------------------------------------------------------------- closed loop and limits


def test_reference_tracking_converges_and_vibration_weight_kills_the_mode():
    sys = toy_system()
    xs, taus, results = closed_loop(MpcController(sys, toy_config()), sys, 0.3, 1500)
    assert not any(r.fallback for r in results)
    assert abs(xs[-1, 0] - 0.3) < TOL["track_rad"]
    assert np.max(np.abs(xs[-300:, 2])) < TOL["residual_u10_m"]
    # without the u10 weight the lightly damped mode is left ringing
    xs0, _, _ = closed_loop(MpcController(sys, toy_config(w_u10=0.0)), sys, 0.3, 1500)
    assert np.max(np.abs(xs0[-300:, 2])) > 100 * np.max(np.abs(xs[-300:, 2]))


def test_torque_never_exceeds_its_limit():
    sys = toy_system()
    for tau_max in (5.0, 0.3):
        ctrl = MpcController(sys, toy_config(tau_max_nm=tau_max))
        _, taus, results = closed_loop(ctrl, sys, 2.0, 400)
        assert np.all(np.isfinite(taus))
        assert np.max(np.abs(taus)) <= tau_max + TOL["limit_nm"]
        assert np.max(np.abs(taus)) == pytest.approx(tau_max, abs=TOL["active_nm"])  # reached
        assert not any(r.fallback for r in results)


def test_torque_move_limit_is_honoured():
    sys = toy_system()
    dtau_max = 0.05
    ctrl = MpcController(sys, toy_config(dtau_max_nm=dtau_max))
    _, taus, results = closed_loop(ctrl, sys, 0.5, 400)
    moves = np.diff(np.concatenate([[0.0], taus]))
    assert np.max(np.abs(moves)) <= dtau_max + TOL["limit_nm"]
    assert np.max(np.abs(moves)) == pytest.approx(dtau_max, abs=TOL["active_nm"])
    assert not any(r.fallback for r in results)


def test_previous_torque_beyond_the_limit_returns_to_the_nearest_limit():
    ctrl = MpcController(toy_system(), toy_config(tau_max_nm=5.0, dtau_max_nm=0.5))
    res = ctrl.step(np.zeros(4), 0.0, u_prev_nm=8.0)
    assert not res.fallback
    assert res.tau_nm == pytest.approx(5.0, abs=TOL["active_nm"])
    assert res.tau_nm <= 5.0


def test_default_previous_torque_is_the_last_command():
    ctrl = MpcController(toy_system(), toy_config(dtau_max_nm=0.1))
    taus = [ctrl.step(np.zeros(4), 0.5).tau_nm for _ in range(3)]
    assert taus == pytest.approx([0.1, 0.2, 0.3], abs=TOL["active_nm"])
    assert np.max(np.abs(np.diff(np.concatenate([[0.0], taus])))) <= 0.1 + TOL["limit_nm"]
    assert ctrl.u_last_nm == taus[-1]
    # an explicit previous torque overrides it
    tau = ctrl.step(np.zeros(4), 0.5, u_prev_nm=-2.0).tau_nm
    assert tau == pytest.approx(-1.9, abs=TOL["active_nm"]) and tau <= -1.9 + TOL["limit_nm"]


def test_first_range_bounds_the_first_torque_in_the_qp_and_in_the_fallback():
    """Two torques may be in force when this one is applied (our last command, late, or the
    plant's): within dtau_max of both, the range (max - dtau, min + dtau)."""
    ctrl = MpcController(toy_system(), toy_config(dtau_max_nm=0.1))
    x = np.zeros(4)
    # planned from 0.0 it would move +0.1; the range keeps it within 0.1 of -0.05 as well
    res = ctrl.step(x, 0.5, u_prev_nm=0.0, first_range_nm=(-0.1, 0.05))
    assert not res.fallback
    assert res.tau_nm == pytest.approx(0.05, abs=TOL["active_nm"])
    assert res.tau_nm <= 0.05 + TOL["limit_nm"]
    # the QP itself had the range: its predicted plan starts there too
    assert res.dtau_plan_nm[0] == pytest.approx(0.05, abs=TOL["active_nm"])
    ctrl.reset(0.0)
    res = ctrl.step(x, -0.5, u_prev_nm=0.0, first_range_nm=(-0.02, 0.3))
    assert res.tau_nm == pytest.approx(-0.02, abs=TOL["active_nm"])
    # a range that misses the limits around u_prev is ignored (and counted)
    ctrl.reset(0.0)
    res = ctrl.step(x, 0.5, u_prev_nm=0.0, first_range_nm=(1.0, 2.0))
    assert res.tau_nm == pytest.approx(0.1, abs=TOL["active_nm"])
    assert ctrl.n_first_range_ignored == 1
    # the fallback (invalid input) clamps the shifted plan into the range too
    ctrl.reset(0.0)
    good = ctrl.step(x, 0.5)
    fb = ctrl.step(np.full(4, np.nan), 0.5, first_range_nm=(good.tau_nm, good.tau_nm + 0.01))
    assert fb.fallback and good.tau_nm <= fb.tau_nm <= good.tau_nm + 0.01 + TOL["limit_nm"]
    for bad in ((0.2, 0.1), (math.nan, 0.1), (0.1,), "ab"):
        with pytest.raises(ValueError, match="first_range_nm"):
            ctrl.step(x, 0.5, first_range_nm=bad)


# ---------------------------------------------------------------- soft constraints


def test_soft_q_limit_is_honoured_when_feasible():
    # a limit just above the reference caps the overshoot
    sys = toy_system()
    q_max = 0.51
    free, _, _ = closed_loop(MpcController(sys, toy_config()), sys, 0.5, 800)
    assert np.max(free[:, 0]) > q_max + 10 * TOL["soft_q_rad"]  # it would overshoot
    ctrl = MpcController(sys, toy_config(q_max_rad=q_max, max_iter=20000))
    xs, _, results = closed_loop(ctrl, sys, 0.5, 800)
    assert not any(r.fallback for r in results)
    assert np.max(xs[:, 0]) <= q_max + TOL["soft_q_rad"]
    # the plan may need a little slack late in the horizon (the torque is held after hc
    # moves), never for the period that is applied
    assert max(r.slack_q_rad for r in results) < 1e-2
    assert max(r.y_pred[0, 0] for r in results) <= q_max + TOL["soft_q_rad"]
    assert abs(xs[-1, 0] - 0.5) < 1e-3


def test_soft_q_limit_is_violated_gracefully_when_infeasible():
    # already past q_max and moving away at 3 rad/s with only 1 N m to brake: the crank must
    # overshoot by at least v^2 J / (2 tau) ~ 0.117 rad more
    q_max = 0.5
    ctrl = MpcController(toy_system(), toy_config(q_max_rad=q_max, tau_max_nm=1.0,
                                                 max_iter=4000))
    res = ctrl.step(np.array([0.6, 3.0, 0.0, 0.0]), 0.0)
    assert res.status in ("solved", "solved inaccurate") and not res.fallback
    assert res.tau_nm == pytest.approx(-1.0, abs=TOL["active_nm"])  # brakes as hard as it can
    violation = np.max(res.y_pred[:, 0]) - q_max
    assert violation > 0.2
    assert res.slack_q_rad == pytest.approx(violation, abs=TOL["slack_match_rad"])
    assert res.slack_max == pytest.approx(res.slack_q_rad)


def test_soft_u10_limit_is_honoured_when_feasible():
    sys = toy_system()
    xs_free, _, _ = closed_loop(MpcController(sys, toy_config()), sys, 0.5, 600)
    peak = np.max(np.abs(xs_free[:, 2]))
    u10_max = 0.5 * peak
    ctrl = MpcController(sys, toy_config(u10_max_m=u10_max, max_iter=20000))
    xs, _, results = closed_loop(ctrl, sys, 0.5, 600)
    assert not any(r.fallback for r in results)
    assert np.max(np.abs(xs[:, 2])) <= u10_max * (1.0 + TOL["soft_u10_rel"])
    assert abs(xs[-1, 0] - 0.5) < 1e-2  # still gets there


# ---------------------------------------------------------------- failures and bad input


def test_solver_failure_applies_the_shifted_plan_then_asks_for_a_safe_stop():
    sys = toy_system()
    ctrl = MpcController(sys, toy_config(max_consecutive_failures=7, dtau_max_nm=0.05))
    x = np.zeros(4)
    first = ctrl.step(x, 0.01)
    assert not first.fallback
    plan = np.array(first.dtau_plan_nm)
    assert np.count_nonzero(plan[1:]) > 0  # a non-trivial plan to shift
    ctrl.update_solver_settings(max_iter=1)
    tau = first.tau_nm
    for k in range(1, 8):
        x = sys.A @ x + sys.B[:, 0] * tau
        res = ctrl.step(x, -0.3 * k)  # a new reference each time: the warm start is no answer
        assert res.fallback and res.status == "maximum iterations reached"
        assert ctrl.n_fallbacks == k and ctrl.consecutive_failures == k
        if k < 7:
            move = np.clip(plan[k], -0.05, 0.05) if k < len(plan) else 0.0
            assert res.tau_nm == pytest.approx(tau + move, abs=TOL["limit_nm"])
            assert not res.safe_stop_required
        else:  # safe stop: ramp towards zero at dtau_max
            assert res.safe_stop_required
            assert res.tau_nm == pytest.approx(tau - min(tau, 0.05), abs=TOL["limit_nm"])
        assert abs(res.tau_nm) <= 5.0
        tau = res.tau_nm
    ctrl.update_solver_settings(max_iter=200)
    ok = ctrl.step(x, 0.0)
    assert not ok.fallback and not ok.safe_stop_required
    assert ctrl.consecutive_failures == 0 and ctrl.n_fallbacks == 7


def test_time_limit_reached_is_a_failure():
    ctrl = MpcController(toy_system(), toy_config(time_limit_s=1e-9))
    res = ctrl.step(np.array([0.0, 1.0, 0.0, 0.0]), 0.5)
    assert res.fallback and res.status == "run time limit reached"
    assert res.tau_nm == 0.0 and ctrl.n_fallbacks == 1


@pytest.mark.parametrize("x, r, u_prev", [
    ([np.nan, 0.0, 0.0, 0.0], 0.5, None),
    ([0.0, np.inf, 0.0, 0.0], 0.5, None),
    ([0.0, 0.0, 0.0, 0.0], math.nan, None),
    ([0.0, 0.0, 0.0, 0.0], 0.5, math.inf),
])
def test_non_finite_inputs_fall_back_safely(x, r, u_prev):
    ctrl = MpcController(toy_system(), toy_config(dtau_max_nm=0.1))
    good = ctrl.step(np.zeros(4), 0.5)
    res = ctrl.step(np.array(x), r, u_prev_nm=u_prev)
    assert isinstance(res, MpcResult)
    assert res.fallback and res.status == "invalid input"
    assert ctrl.n_invalid_inputs == 1 and ctrl.n_fallbacks == 1
    assert math.isfinite(res.tau_nm) and abs(res.tau_nm) <= 5.0
    # the shifted plan, from the last command (a non-finite u_prev is not used)
    move = np.clip(good.dtau_plan_nm[1], -0.1, 0.1)
    assert res.tau_nm == pytest.approx(good.tau_nm + move, abs=TOL["limit_nm"])
    assert np.all(np.isnan(res.y_pred))
    # it recovers, with nothing of the bad input left in the QP: the next step is the one of
    # a controller that never saw it
    twin = MpcController(toy_system(), toy_config(dtau_max_nm=0.1))
    twin.step(np.zeros(4), 0.5)
    x = np.array([0.0, 0.0, 2e-5, 0.0])
    after = ctrl.step(x, 0.5, u_prev_nm=good.tau_nm)
    expected = twin.step(x, 0.5, u_prev_nm=good.tau_nm)
    assert not after.fallback
    assert after.tau_nm == expected.tau_nm
    np.testing.assert_array_equal(after.y_pred, expected.y_pred)


def test_a_non_finite_solution_falls_back_and_restarts_the_solver(monkeypatch):
    ctrl = MpcController(toy_system(), toy_config(dtau_max_nm=0.1))
    twin = MpcController(toy_system(), toy_config(dtau_max_nm=0.1))
    x = np.array([0.0, 0.0, 2e-5, 0.0])
    good = ctrl.step(x, 0.5)
    twin.step(x, 0.5)
    backend = ctrl._solver
    solve, reset = backend.solve, backend.reset_warm_start
    resets = []

    def nan_solution():
        status_val, status, iters, sol = solve()
        return status_val, status, iters, np.full_like(sol, np.nan)

    monkeypatch.setattr(backend, "solve", nan_solution)
    monkeypatch.setattr(backend, "reset_warm_start", lambda: (resets.append(1), reset()))
    res = ctrl.step(x, 0.5, u_prev_nm=good.tau_nm)
    assert res.fallback and res.status == "solved, but the solution is not finite"
    assert resets == [1] and ctrl.n_fallbacks == 1
    move = np.clip(good.dtau_plan_nm[1], -0.1, 0.1)
    assert res.tau_nm == pytest.approx(good.tau_nm + move, abs=TOL["limit_nm"])
    assert np.all(np.isfinite(res.y_pred))            # the shifted plan's prediction
    monkeypatch.setattr(backend, "solve", solve)
    # the next solve starts cold but finds the twin's solution, and its prediction holds no
    # trace of the non-finite one
    after = ctrl.step(x, 0.5, u_prev_nm=res.tau_nm)
    expected = twin.step(x, 0.5, u_prev_nm=res.tau_nm)
    assert not after.fallback
    assert after.tau_nm == pytest.approx(expected.tau_nm, abs=TOL["same_solution_nm"])
    np.testing.assert_allclose(after.y_pred, expected.y_pred, rtol=0,
                               atol=TOL["same_solution_y"])


def test_wrong_sizes_raise():
    ctrl = MpcController(toy_system())
    with pytest.raises(ValueError, match=r"x_hat must have shape \(4,\)"):
        ctrl.step(np.zeros(5), 0.5)
    with pytest.raises(ValueError, match="q_ref_rad must be a scalar"):
        ctrl.step(np.zeros(4), np.array([0.5, 0.5]))
    with pytest.raises(ValueError, match="u_prev_nm must be a scalar"):
        ctrl.step(np.zeros(4), 0.5, u_prev_nm=np.zeros(2))
    assert ctrl.n_steps == 0
    ctrl.step(np.zeros((4, 1)), np.float64(0.5))  # a column vector and numpy scalars are fine


# ---------------------------------------------------------------- run-time changes


def test_weight_change_takes_effect_at_the_next_step():
    sys = toy_system()
    x = np.array([0.0, 0.0, 2e-5, 0.0])
    ctrl = MpcController(sys, tight())
    before = ctrl.step(x, 0.01, u_prev_nm=0.0)
    ctrl.update_weights(w_u10=1e8, w_dtau=1e-2)
    after = ctrl.step(x, 0.01, u_prev_nm=0.0)
    fresh = MpcController(sys, tight(w_u10=1e8, w_dtau=1e-2)).step(x, 0.01, u_prev_nm=0.0)
    assert max(abs(before.tau_nm), abs(after.tau_nm)) < 4.0  # unsaturated: weights decide
    assert after.tau_nm == pytest.approx(fresh.tau_nm, abs=TOL["same_solution_nm"])
    assert abs(after.tau_nm - before.tau_nm) > 1e-2
    assert ctrl.config.w_u10 == 1e8
    with pytest.raises(ValueError, match="update_weights takes"):
        ctrl.update_weights(hp=10)
    with pytest.raises(ValueError, match="w_q must be >= 0"):
        ctrl.update_weights(w_q=-1.0)


def test_limit_change_takes_effect_at_the_next_step():
    sys = toy_system()
    ctrl = MpcController(sys, toy_config(max_iter=4000))
    assert ctrl.step(np.zeros(4), 1.0).tau_nm == pytest.approx(5.0, abs=TOL["active_nm"])
    ctrl.update_limits(tau_max_nm=0.5)
    tau = ctrl.step(np.zeros(4), 1.0).tau_nm
    assert tau == pytest.approx(0.5, abs=TOL["active_nm"]) and tau <= 0.5
    # a soft limit appearing adds rows: the QP is rebuilt and the limit acts
    ctrl.update_limits(q_max_rad=0.2, tau_max_nm=5.0)
    res = ctrl.step(np.array([0.19, 1.0, 0.0, 0.0]), 1.0)
    assert not res.fallback
    assert np.max(res.y_pred[:, 0]) <= 0.2 + TOL["soft_q_rad"]
    ctrl.update_limits(q_max_rad=math.inf)
    res = ctrl.step(np.array([0.19, 1.0, 0.0, 0.0]), 1.0)
    assert not res.fallback and np.max(res.y_pred[:, 0]) > 0.25
    with pytest.raises(ValueError, match="update_limits takes"):
        ctrl.update_limits(w_q=1.0)


# ---------------------------------------------------------------- delay


def test_delay_model_predicts_the_delayed_plant_and_tracks():
    sys = toy_system()
    cfg = tight(delay_steps=1, tau_max_nm=1e6, dtau_max_nm=1e6)
    ctrl = MpcController(sys, cfg)
    x = np.array([0.02, -0.1, 1e-4, 0.0])
    res = ctrl.step(x, 0.3, u_prev_nm=0.7)  # 0.7 N m is being applied during this period
    y_sim = simulate_plan(sys, x, 0.7, res.dtau_plan_nm, cfg.hp, delay=True)
    np.testing.assert_allclose(res.y_pred, y_sim, rtol=0, atol=TOL["closed_form_y"])
    # closed loop on a plant that applies each command one period late
    ctrl = MpcController(sys, toy_config(delay_steps=1))
    xs, _, results = closed_loop(ctrl, sys, 0.3, 1500, delay=True)
    assert not any(r.fallback for r in results)
    assert abs(xs[-1, 0] - 0.3) < TOL["track_rad"]
    assert np.max(np.abs(xs[-300:, 2])) < TOL["residual_u10_m"]


# ---------------------------------------------------------------- terminal cost


def tail_model(sys, form, w_q, w_u10, w_tau=0.0):
    """The terminal LQ problem written out independently: (A, B, Q0, rest state of q = 1)."""
    iq, iu = sys.output_index("q"), sys.output_index("u10_erls")
    Q0 = w_q * np.outer(sys.C[iq], sys.C[iq]) + w_u10 * np.outer(sys.C[iu], sys.C[iu])
    x_ref = np.array([1.0, 0.0, 0.0, 0.0])  # the crank at rest at q = 1, the mode at rest
    if form == "lqr":
        return sys.A, sys.B, Q0, x_ref
    n = sys.nstates
    A = np.block([[sys.A, sys.B], [np.zeros((1, n)), np.ones((1, 1))]])
    B = np.vstack([sys.B, [[1.0]]])
    Q = scipy.linalg.block_diag(Q0, [[w_tau]])
    return A, B, Q, np.append(x_ref, 0.0)


def scipy_tail(A, B, Q0, r):
    """Terminal weight P - Q0 and LQR gain from scipy's DARE (well conditioned toy)."""
    P = scipy.linalg.solve_discrete_are(A, B, Q0, np.array([[r]]))
    K = np.linalg.solve(r + B.T @ P @ B, B.T @ P @ A)
    return P - Q0, K


def plan_end(sys, x0, tau_prev, dtau, hp, delay=False):
    """State after ``hp`` periods of the plan and the torque held at its end."""
    hc = len(dtau)
    cmd = tau_prev + np.cumsum(dtau)
    u_seq = np.array([cmd[min(i, hc - 1)] for i in range(hp)])
    if delay:
        u_seq = np.concatenate([[tau_prev], u_seq[:-1]])
    x = np.array(x0, dtype=float)
    for i in range(hp):
        x = sys.A @ x + sys.B[:, 0] * u_seq[i]
    return x, cmd[min(hp - 1, hc - 1)]


def _closed_form_with_terminal(sys, cfg, Pf, xi_ref):
    """First move of the unconstrained MPC with a terminal cost, by weighted least squares."""
    hp, hc, n = cfg.hp, cfg.hc, sys.nstates
    iq, iu = sys.output_index("q"), sys.output_index("u10_erls")
    delay = cfg.delay_steps == 1
    moves = cfg.terminal_cost == "lqr_moves"
    ev, V = np.linalg.eigh(Pf)
    F = math.sqrt(cfg.terminal_scale) * (np.sqrt(np.clip(ev, 0.0, None))[:, None] * V.T)

    def xi_end(x0, tau_prev, dtau):
        x, tau_end = plan_end(sys, x0, tau_prev, dtau, hp, delay)
        return np.append(x, tau_end) if moves else x

    def rows(x0, tau_prev, dtau, r):  # residual vector of the cost, affine in everything
        y = simulate_plan(sys, x0, tau_prev, dtau, hp, delay)
        hold = tau_prev + np.cumsum(dtau)
        taus = np.array([hold[min(i, hc - 1)] for i in range(hp)])
        return np.concatenate([math.sqrt(cfg.w_q) * (y[:, iq] - r), math.sqrt(cfg.w_u10) * y[:, iu],
                               math.sqrt(cfg.w_dtau) * dtau, math.sqrt(cfg.w_tau) * taus,
                               F @ (xi_end(x0, tau_prev, dtau) - xi_ref * r)])

    zero = np.zeros(n)
    M = np.stack([rows(zero, 0.0, np.eye(hc)[j], 0.0) for j in range(hc)], axis=1)

    def first_move(x0, tau_prev, r):
        b = -rows(x0, tau_prev, np.zeros(hc), r)
        return np.linalg.lstsq(M, b, rcond=None)[0][0]

    return first_move


@pytest.mark.parametrize("form", ["lqr", "lqr_moves"])
def test_terminal_weight_is_the_dare_tail_and_psd(form):
    sys = toy_system()
    cfg = MpcConfig(terminal_cost=form, w_q=1.0, w_u10=3e3, w_tau=1e-3, terminal_r=0.5)
    ctrl = MpcController(sys, cfg)
    A, B, Q0, x_ref = tail_model(sys, form, 1.0, 3e3, 1e-3 if form == "lqr_moves" else 0.0)
    Pf_ref, _ = scipy_tail(A, B, Q0, 0.5)
    Pf = ctrl.terminal_weight
    assert Pf.shape == A.shape
    np.testing.assert_array_equal(Pf, Pf.T)
    ev = np.linalg.eigvalsh(Pf)
    assert ev[0] >= -TOL["psd_rel"] * ev[-1]
    np.testing.assert_allclose(Pf, Pf_ref, rtol=0, atol=TOL["terminal_rel"] * np.abs(Pf_ref).max())
    np.testing.assert_allclose(ctrl.terminal_rest_state, x_ref, atol=TOL["rest_state"])
    assert MpcController(sys, replace_cfg(cfg, terminal_cost="none")).terminal_weight is None


def replace_cfg(cfg, **kw):
    return replace(cfg, **kw)


@pytest.mark.parametrize("unconstrained_first", [True, False])
@pytest.mark.parametrize("form, delay", [("lqr", 0), ("lqr_moves", 0), ("lqr_moves", 1)])
def test_unconstrained_step_with_terminal_cost_equals_closed_form(form, delay,
                                                                   unconstrained_first):
    # the general case: hc < hp, so the held torque and the horizon's end enter the maps
    sys = toy_system()
    cfg = tight(tau_max_nm=1e6, dtau_max_nm=1e6, w_tau=1e-3, w_u10=3e3, w_dtau=1e-2,
                terminal_cost=form, terminal_r=2.0, terminal_scale=0.7, delay_steps=delay,
                unconstrained_first=unconstrained_first)
    ctrl = MpcController(sys, cfg)
    _, _, _, xi_ref = tail_model(sys, form, cfg.w_q, cfg.w_u10)
    first_move = _closed_form_with_terminal(sys, cfg, ctrl.terminal_weight, xi_ref)
    for x, tau_prev, r, res in _random_unconstrained_steps(ctrl, seed=3, n=4):
        expected = tau_prev + first_move(x, tau_prev, r)
        assert res.tau_nm == pytest.approx(expected, abs=TOL["closed_form_tau_nm"])


@pytest.mark.parametrize("form", ["lqr", "lqr_moves"])
def test_terminal_cost_makes_a_short_horizon_act_like_the_infinite_one(form):
    # With hc = hp = N and the MPC's stage cost equal to the tail's, the MPC with the terminal
    # cost *is* the infinite-horizon LQR: its first move is -K (state - rest state at r).
    sys = toy_system()
    rho, N = 1e-2, 8
    if form == "lqr":   # input the torque: weight it by w_tau, (a negligible move weight)
        w = dict(w_tau=rho, w_dtau=1e-9)
    else:               # input the torque move
        w = dict(w_tau=1e-3, w_dtau=rho)
    cfg = tight(hp=N, hc=N, w_q=1.0, w_u10=3e3, tau_max_nm=1e6, dtau_max_nm=1e6,
                terminal_cost=form, terminal_r=rho, **w)
    A, B, Q0, xi_ref = tail_model(sys, form, 1.0, 3e3, w["w_tau"] if form == "lqr_moves" else 0.0)
    _, K = scipy_tail(A, B, Q0, rho)
    with_tail = MpcController(sys, cfg)
    without = MpcController(sys, replace_cfg(cfg, terminal_cost="none"))
    rng = np.random.default_rng(7)
    for _ in range(4):
        x = rng.normal(size=4) * np.array([0.1, 1.0, 1e-4, 1e-2])
        tau_prev, r = rng.normal() * 0.5, rng.normal() * 0.3
        xi = x - xi_ref[:4] * r
        if form == "lqr":
            tau_lqr = float((-K @ xi)[0])
        else:
            tau_lqr = tau_prev + float((-K @ np.append(xi, tau_prev))[0])
        t1 = with_tail.step(x, r, u_prev_nm=tau_prev).tau_nm
        t0 = without.step(x, r, u_prev_nm=tau_prev).tau_nm
        assert t1 == pytest.approx(tau_lqr, abs=TOL["lqr_gain_nm"])
        assert abs(t0 - tau_lqr) > 100 * TOL["lqr_gain_nm"]  # the bare short horizon is not


def test_rest_state_is_the_least_norm_one_and_survives_bad_scaling():
    # two rigid bodies: rest anywhere; the output q1 + q2 = 1 at least norm is q1 = q2 = 1/2
    dt = 1e-3
    one = np.array([[1.0, dt], [0.0, 1.0]])
    A = scipy.linalg.block_diag(one, one)
    c = np.array([1.0, 0.0, 1.0, 0.0])
    np.testing.assert_allclose(rest_state(A, c), [0.5, 0.0, 0.5, 0.0], atol=TOL["rest_state"])
    # the toy in coordinates of wildly different units: the rest state transforms along
    sys = toy_system()
    S = np.diag([1e-3, 1e4, 1e6, 1e-5])
    x_ref = rest_state(S @ sys.A @ np.linalg.inv(S), sys.C[0] @ np.linalg.inv(S))
    np.testing.assert_allclose(x_ref, S @ [1.0, 0.0, 0.0, 0.0], rtol=1e-9, atol=1e-15)
    with pytest.raises(ValueError, match="no rest state"):
        rest_state(0.5 * np.eye(2), np.array([1.0, 0.0]))
    with pytest.raises(ValueError, match="no rest state of the model moves"):
        rest_state(sys.A, sys.C[1])  # the modal deflection is zero at every rest state


def test_terminal_lqr_weight_rejects_an_unsolvable_problem():
    # an unstable mode that the input cannot reach: no stabilizing solution
    A = np.diag([1.5, 0.5])
    B = np.array([[0.0], [1.0]])
    with pytest.raises(ValueError, match="Riccati"):
        terminal_lqr_weight(A, B, np.eye(2), 1.0)


def test_terminal_cost_needs_no_direct_feedthrough():
    sys = toy_system()
    fed = LinearSystem(sys.A, sys.B, sys.C, np.array([[0.1], [0.0]]), DT_S,
                       sys.state_names, sys.input_names, sys.output_names)
    with pytest.raises(ValueError, match="needs D = 0"):
        MpcController(fed, MpcConfig(terminal_cost="lqr_moves"))
    MpcController(fed, MpcConfig(terminal_cost="none"))


def augmented_toy():
    """The toy with an input-disturbance state appended (as the observer's model)."""
    sys = toy_system()
    A = np.block([[sys.A, sys.B], [np.zeros((1, 4)), np.ones((1, 1))]])
    return LinearSystem(A, np.vstack([sys.B, [[0.0]]]), np.hstack([sys.C, np.zeros((2, 1))]),
                        sys.D, DT_S, sys.state_names + ("d_tau",), sys.input_names,
                        sys.output_names)


def test_disturbance_states_get_no_terminal_weight():
    aug = augmented_toy()
    np.testing.assert_array_equal(plant_state_indices(aug), [0, 1, 2, 3])
    np.testing.assert_array_equal(plant_state_indices(aug, 3), [0, 1, 2])
    with pytest.raises(ValueError, match="n_plant_states must be <= nstates = 5"):
        plant_state_indices(aug, 6)
    auto = MpcController(aug, MpcConfig())
    explicit = MpcController(aug, MpcConfig(n_plant_states=4))
    plain = MpcController(toy_system(), MpcConfig())
    np.testing.assert_array_equal(auto.terminal_state_indices, [0, 1, 2, 3])
    np.testing.assert_array_equal(auto.terminal_weight, explicit.terminal_weight)
    np.testing.assert_allclose(auto.terminal_weight, plain.terminal_weight, rtol=1e-12)
    # a zero disturbance: the augmented controller acts as the plain one
    x = np.array([0.05, -0.2, 2e-4, 0.0])
    assert auto.step(np.append(x, 0.0), 0.3).tau_nm == pytest.approx(
        plain.step(x, 0.3).tau_nm, abs=TOL["same_solution_nm"] * 100)


def test_terminal_cost_keeps_the_per_step_work():
    # the terminal term lives in the constant Hessian and the precomputed gradient map: the
    # per-step product and the solver's problem have the same sizes with and without it
    sys = toy_system()
    a = MpcController(sys, MpcConfig(terminal_cost="none"))
    b = MpcController(sys, MpcConfig(terminal_cost="lqr_moves"))
    assert a._qp.Gz.shape == b._qp.Gz.shape and a._z.shape == b._z.shape
    assert (a._qp.nv, a._qp.n_rows) == (b._qp.nv, b._qp.n_rows)


def test_terminal_weight_changes_take_effect_at_the_next_step():
    sys = toy_system()
    x = np.array([0.1, 0.5, 1e-4, 0.0])
    ctrl = MpcController(sys, tight(tau_max_nm=1e6, dtau_max_nm=1e6, terminal_cost="lqr_moves"))
    before = ctrl.step(x, 0.3, u_prev_nm=0.0).tau_nm
    ctrl.update_weights(terminal_r=3.0, terminal_scale=0.5)
    after = ctrl.step(x, 0.3, u_prev_nm=0.0).tau_nm
    fresh_cfg = tight(tau_max_nm=1e6, dtau_max_nm=1e6, terminal_r=3.0, terminal_scale=0.5,
                      terminal_cost="lqr_moves")
    fresh = MpcController(sys, fresh_cfg).step(x, 0.3, u_prev_nm=0.0).tau_nm
    assert after == pytest.approx(fresh, abs=TOL["same_solution_nm"])
    assert abs(after - before) > 1e-3
    ctrl.update_weights(terminal_scale=0.0)  # no terminal term at all
    off = ctrl.step(x, 0.3, u_prev_nm=0.0).tau_nm
    none = MpcController(sys, tight(tau_max_nm=1e6, dtau_max_nm=1e6, terminal_cost="none"))
    assert off == pytest.approx(none.step(x, 0.3, u_prev_nm=0.0).tau_nm,
                                abs=TOL["same_solution_nm"])


def test_terminal_cost_tames_the_overshoot_of_a_short_horizon_under_the_torque_limit():
    # The default terminal cost (slow tail) on the toy: the paper's cost overshoots a 0.5 rad
    # step by about 14 % at hp = 55 (it accelerates too long to brake within 5 N m); with the
    # terminal cost the step is taken without overshoot, tracks and still damps the mode.
    sys = toy_system()
    cfg = toy_config(terminal_cost="lqr_moves", terminal_r=100.0)
    xs0, _, _ = closed_loop(MpcController(sys, toy_config()), sys, 0.5, 1500)
    xs, taus, results = closed_loop(MpcController(sys, cfg), sys, 0.5, 1500)
    assert not any(r.fallback for r in results)
    assert np.max(np.abs(taus)) <= 5.0
    overshoot = (np.max(xs[:, 0]) - 0.5) / 0.5
    assert (np.max(xs0[:, 0]) - 0.5) / 0.5 > 0.1
    assert overshoot < 0.01
    assert abs(xs[-1, 0] - 0.5) < TOL["track_rad"]
    assert np.max(np.abs(xs[-300:, 2])) < 1e-2 * np.max(np.abs(xs[:, 2]))
    # the same with the one-period delay model on a delayed plant
    xs_d, _, res_d = closed_loop(MpcController(sys, replace_cfg(cfg, delay_steps=1)), sys, 0.5,
                                 1500, delay=True)
    assert not any(r.fallback for r in res_d)
    assert (np.max(xs_d[:, 0]) - 0.5) / 0.5 < 0.01 and abs(xs_d[-1, 0] - 0.5) < TOL["track_rad"]


def test_soft_q_limit_with_terminal_cost_needs_the_larger_exact_penalty():
    # The terminal cost pulls towards the reference too: the exact penalty must exceed the
    # multiplier 2 (w_q hp + terminal_scale Pf_qq) |r - q_max| (here about 290 on the toy).
    sys = toy_system()
    x = np.array([0.19, 1.0, 0.0, 0.0])
    cfg = toy_config(terminal_cost="lqr_moves", terminal_r=100.0, q_max_rad=0.2, max_iter=4000)
    pf_qq = MpcController(sys, cfg).terminal_weight[0, 0]
    needed = 2.0 * (cfg.w_q * cfg.hp + pf_qq) * (1.0 - 0.2)
    weak = MpcController(sys, replace_cfg(cfg, soft_q_l1=0.3 * needed)).step(x, 1.0)
    strong = MpcController(sys, replace_cfg(cfg, soft_q_l1=10.0 * needed)).step(x, 1.0)
    assert not weak.fallback and not strong.fallback
    assert np.max(weak.y_pred[:, 0]) > 0.2 + 10 * TOL["soft_q_rad"]
    assert np.max(strong.y_pred[:, 0]) <= 0.2 + TOL["soft_q_rad"]


@pytest.mark.parametrize("dt_s", [1e-3, 1e-2])
def test_terminal_cost_on_the_four_bar_model(dt_s):
    # the real prediction model (26 states, modes up to 6.7 kHz, cond(A) ~ 1e18 at 1 ms) with
    # the observer's input disturbance appended: the DARE is solved accurately, the weight is
    # symmetric PSD, the disturbance state gets none, and the rest state is the crank angle
    from flexmpc_ros.control.observer import KalmanObserver, ObserverConfig
    from flexmpc_ros.sim.closedloop import Scenario, controller_model

    plant = controller_model(Scenario(control_dt_s=dt_s))
    aug = KalmanObserver(plant, ObserverConfig(disturbance="input")).augmented
    cfg = MpcConfig()
    ctrl = MpcController(aug, cfg)
    n = plant.nstates
    np.testing.assert_array_equal(ctrl.terminal_state_indices, np.arange(n))
    Pf = ctrl.terminal_weight
    assert Pf.shape == (n + 1, n + 1)
    np.testing.assert_array_equal(Pf, Pf.T)
    ev = np.linalg.eigvalsh(Pf)
    assert ev[0] >= -TOL["psd_rel"] * ev[-1]
    e_q = np.zeros(n + 1)
    e_q[plant.state_index("q")] = 1.0 / plant.C[plant.output_index("q"), plant.state_index("q")]
    np.testing.assert_allclose(ctrl.terminal_rest_state, e_q, atol=1e-9)
    # Riccati residual of P = Pf + Q0 (the tail model written out here)
    iq, iu = plant.output_index("q"), plant.output_index("u10_erls")
    Av = np.block([[plant.A, plant.B], [np.zeros((1, n)), np.ones((1, 1))]])
    Bv = np.vstack([plant.B, [[1.0]]])
    Cq, Cu = np.append(plant.C[iq], 0.0), np.append(plant.C[iu], 0.0)
    Q0 = cfg.w_q * np.outer(Cq, Cq) + cfg.w_u10 * np.outer(Cu, Cu)
    P = Pf + Q0
    BtPA = Bv.T @ P @ Av
    res = Av.T @ P @ Av - BtPA.T @ BtPA / (cfg.terminal_r + (Bv.T @ P @ Bv)[0, 0]) + Q0 - P
    assert np.linalg.norm(res) <= 1e-6 * np.linalg.norm(P)


def test_per_step_solver_calls_equal_the_public_osqp_api(monkeypatch):
    """The backend's per-step update and solve go to OSQP's compiled solver object; without it
    (the public ``OSQP.update``/``solve`` only) a closed loop gives the very same commands."""
    from flexmpc_ros.control.mpc import backend
    from flexmpc_ros.sim.closedloop import Scenario, build_blocks, simulate

    sc = Scenario(duration_s=0.3)
    assert build_blocks(sc).mpc._solver.direct is not None     # the fast path is in use
    direct = simulate(sc)
    monkeypatch.setattr(backend.OsqpBackend, "EXTENSION_API",
                        backend.OsqpBackend.EXTENSION_API + ("no_such_method",))
    assert build_blocks(sc).mpc._solver.direct is None
    public = simulate(sc)
    np.testing.assert_array_equal(direct.tau_cmd_nm, public.tau_cmd_nm)
    np.testing.assert_array_equal(direct.qp_iterations, public.qp_iterations)


def test_refused_bounds_are_reported_by_the_per_step_update():
    """OSQP keeps its old data for bounds it refuses (l > u); the backend returns the error
    code so that the controller falls back instead of applying a stale plan."""
    from flexmpc_ros.sim.closedloop import Scenario, build_blocks

    solver = build_blocks(Scenario(duration_s=0.01)).mpc._solver
    l = np.full(solver.m, -1.0)
    u = np.full(solver.m, 1.0)
    q = np.zeros(solver.nv)
    assert solver.update_vectors(q, l, u) == 0
    assert solver.update_vectors(q, u, l) != 0


# ---------------------------------------------------------------- the closed form


def test_closed_form_steps_and_osqp_steps_follow_the_same_trajectory():
    # a step of 0.5 rad with |tau| <= 0.3 and |dtau| <= 0.05: the limits are active for most
    # of a second, then the loop settles with none active; both controllers solve the same QPs
    sys = toy_system()
    cfg = tight(tau_max_nm=0.3, dtau_max_nm=0.05)
    a = MpcController(sys, cfg)
    b = MpcController(sys, replace(cfg, unconstrained_first=False))
    xa, ta, ra = closed_loop(a, sys, 0.5, 1500)
    xb, tb, rb = closed_loop(b, sys, 0.5, 1500)
    assert abs(xa[-1, 0] - 0.5) < 1e-3
    np.testing.assert_allclose(ta, tb, rtol=0, atol=TOL["same_solution_nm"])
    kinds = [r.status for r in ra]
    assert "solved" in kinds and CLOSED_FORM_STATUS in kinds    # both kinds of step
    assert kinds[0] == "solved"                  # the first move is limited: OSQP's
    assert a.n_closed_form == kinds.count(CLOSED_FORM_STATUS) and b.n_closed_form == 0
    assert {r.status for r in rb} == {"solved"}
    assert not any(r.fallback for r in ra + rb)
    assert np.max(np.abs(ta)) <= 0.3 + TOL["limit_nm"]
    for r in ra:
        if r.status == CLOSED_FORM_STATUS:
            assert r.iterations == 0 and r.slack_max == 0.0


def test_a_minimizer_that_breaks_a_limit_goes_to_osqp():
    sys = toy_system()
    free = MpcController(sys, tight(tau_max_nm=1e6, dtau_max_nm=1e6))
    tau_free = free.step(np.zeros(4), 1.0).tau_nm      # the unconstrained first move
    limited = MpcController(sys, tight(tau_max_nm=1e6, dtau_max_nm=0.5 * abs(tau_free)))
    res = limited.step(np.zeros(4), 1.0)
    assert abs(tau_free) > 0.5 * abs(tau_free) + 1e-9
    assert res.status == "solved" and res.iterations > 0
    assert res.tau_nm == pytest.approx(math.copysign(0.5 * abs(tau_free), tau_free),
                                       abs=TOL["active_nm"])


def test_the_closed_form_can_be_switched_off_and_on_while_running():
    sys = toy_system()
    ctrl = MpcController(sys, tight(tau_max_nm=1e6, dtau_max_nm=1e6))
    x = np.array([0.01, 0.0, 1e-5, 0.0])
    assert ctrl.step(x, 0.2, 0.0).status == CLOSED_FORM_STATUS
    ctrl.update_solver_settings(unconstrained_first=False)
    on_osqp = ctrl.step(x, 0.2, 0.0)
    assert on_osqp.status == "solved" and on_osqp.iterations > 0
    ctrl.update_solver_settings(unconstrained_first=True)
    again = ctrl.step(x, 0.2, 0.0)
    assert again.status == CLOSED_FORM_STATUS
    assert again.tau_nm == pytest.approx(on_osqp.tau_nm, abs=TOL["same_solution_nm"])


def test_a_singular_move_hessian_leaves_every_step_to_osqp():
    sys = toy_system()
    ctrl = MpcController(sys, tight(tau_max_nm=1e6, dtau_max_nm=1e6))
    ctrl._qp.P_moves_inv = None             # as CondensedQp sets it for a singular block
    res = ctrl.step(np.array([0.01, 0.0, 0.0, 0.0]), 0.2)
    assert res.status == "solved" and ctrl.n_closed_form == 0
