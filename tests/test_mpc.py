"""MPC: closed-form unconstrained gain, limits, soft constraints, fallback, run-time changes.

The toy plant is a rigid crank (double integrator, inertia of the real crank) carrying one
lightly damped flexible mode excited by the crank's acceleration; outputs ``q`` and the modal
deflection ``u10_local``. The controller's prediction model is the plant itself (exact model),
so what the MPC predicts for the next period is what happens.
"""
import math
from dataclasses import fields

import numpy as np
import pytest

from flexmpc_ros.control.mpc import MpcConfig, MpcController, MpcResult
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
}

J_KGM2 = 0.026  # reflected crank inertia of the real plant (spec/model.md)
F_MODE_HZ = 15.0  # one flexible mode
ZETA = 0.01  # light damping: left alone, the mode rings for seconds
COUPLING_M = 0.03  # modal deflection per unit crank acceleration mass term [m rad^-1 ...]
DT_S = 1e-3


def toy_system(dt_s=DT_S, outputs=("q", "u10_local")) -> LinearSystem:
    """Rigid crank + one mode: states [q, dq, e, de], input tau, outputs by name."""
    w = 2.0 * math.pi * F_MODE_HZ
    A = np.array([[0.0, 1.0, 0.0, 0.0],
                  [0.0, 0.0, 0.0, 0.0],
                  [0.0, 0.0, 0.0, 1.0],
                  [0.0, 0.0, -w * w, -2.0 * ZETA * w]])
    B = np.array([[0.0], [1.0 / J_KGM2], [0.0], [-COUPLING_M / J_KGM2]])
    rows = {"q": [1.0, 0.0, 0.0, 0.0], "u10_local": [0.0, 0.0, 1.0, 0.0],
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


def tight(**kw) -> MpcConfig:
    base = dict(eps_abs=1e-10, eps_rel=1e-10, max_iter=20000, polish=True)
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
                        output_names=("q", "u10_local"))
    with pytest.raises(ValueError, match="discrete"):
        MpcController(cont)
    two_in = LinearSystem(sys.A, np.hstack([sys.B, sys.B]), sys.C, np.zeros((2, 2)), DT_S,
                          output_names=sys.output_names)
    with pytest.raises(ValueError, match="1 input"):
        MpcController(two_in)
    with pytest.raises(ValueError, match="no output named 'u10_local'"):
        MpcController(toy_system(outputs=("q", "defl")))


# ---------------------------------------------------------------- closed form


def _closed_form_gain(sys, cfg):
    """Unconstrained MPC gain K: tau = tau_prev + K @ [x, tau_prev, r] (normal equations)."""
    hp, hc, n = cfg.hp, cfg.hc, sys.nstates
    iq, iu = sys.output_index("q"), sys.output_index("u10_local")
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


def test_unconstrained_step_equals_closed_form_gain():
    sys = toy_system()
    cfg = tight(tau_max_nm=1e6, dtau_max_nm=1e6, w_tau=1e-3)
    K = _closed_form_gain(sys, cfg)
    ctrl = MpcController(sys, cfg)
    rng = np.random.default_rng(1)
    for _ in range(5):
        x = rng.normal(size=4) * np.array([0.1, 1.0, 1e-4, 1e-2])
        tau_prev, r = rng.normal(), rng.normal() * 0.3
        res = ctrl.step(x, r, u_prev_nm=tau_prev)
        assert res.status == "solved" and not res.fallback
        expected = tau_prev + K @ np.concatenate([x, [tau_prev, r]])
        assert res.tau_nm == pytest.approx(expected, abs=TOL["closed_form_tau_nm"])
        # the predicted outputs are the model's response to the returned plan
        y_sim = simulate_plan(sys, x, tau_prev, res.dtau_plan_nm, cfg.hp)
        np.testing.assert_allclose(res.y_pred, y_sim, rtol=0, atol=TOL["closed_form_y"])
        assert res.slack_max == 0.0


def test_outputs_are_found_by_name_not_position():
    cfg = tight(tau_max_nm=1e6, dtau_max_nm=1e6)
    a = MpcController(toy_system(), cfg)
    b = MpcController(toy_system(outputs=("u10_local", "q")), cfg)
    x = np.array([0.05, -0.2, 2e-4, 0.0])
    ra, rb = a.step(x, 0.2), b.step(x, 0.2)
    assert ra.tau_nm == pytest.approx(rb.tau_nm, abs=TOL["same_solution_nm"])
    np.testing.assert_allclose(ra.y_pred, rb.y_pred[:, ::-1], atol=TOL["closed_form_y"])


# ---------------------------------------------------------------- closed loop and limits


def test_reference_tracking_converges_and_vibration_weight_kills_the_mode():
    sys = toy_system()
    xs, taus, results = closed_loop(MpcController(sys, MpcConfig()), sys, 0.3, 1500)
    assert not any(r.fallback for r in results)
    assert abs(xs[-1, 0] - 0.3) < TOL["track_rad"]
    assert np.max(np.abs(xs[-300:, 2])) < TOL["residual_u10_m"]
    # without the u10 weight the lightly damped mode is left ringing
    xs0, _, _ = closed_loop(MpcController(sys, MpcConfig(w_u10=0.0)), sys, 0.3, 1500)
    assert np.max(np.abs(xs0[-300:, 2])) > 100 * np.max(np.abs(xs[-300:, 2]))


def test_torque_never_exceeds_its_limit():
    sys = toy_system()
    for tau_max in (5.0, 0.3):
        ctrl = MpcController(sys, MpcConfig(tau_max_nm=tau_max))
        _, taus, results = closed_loop(ctrl, sys, 2.0, 400)
        assert np.all(np.isfinite(taus))
        assert np.max(np.abs(taus)) <= tau_max + TOL["limit_nm"]
        assert np.max(np.abs(taus)) == pytest.approx(tau_max, abs=TOL["active_nm"])  # reached
        assert not any(r.fallback for r in results)


def test_torque_move_limit_is_honoured():
    sys = toy_system()
    dtau_max = 0.05
    ctrl = MpcController(sys, MpcConfig(dtau_max_nm=dtau_max))
    _, taus, results = closed_loop(ctrl, sys, 0.5, 400)
    moves = np.diff(np.concatenate([[0.0], taus]))
    assert np.max(np.abs(moves)) <= dtau_max + TOL["limit_nm"]
    assert np.max(np.abs(moves)) == pytest.approx(dtau_max, abs=TOL["active_nm"])
    assert not any(r.fallback for r in results)


def test_previous_torque_beyond_the_limit_returns_to_the_nearest_limit():
    ctrl = MpcController(toy_system(), MpcConfig(tau_max_nm=5.0, dtau_max_nm=0.5))
    res = ctrl.step(np.zeros(4), 0.0, u_prev_nm=8.0)
    assert not res.fallback
    assert res.tau_nm == pytest.approx(5.0, abs=TOL["active_nm"])
    assert res.tau_nm <= 5.0


def test_default_previous_torque_is_the_last_command():
    ctrl = MpcController(toy_system(), MpcConfig(dtau_max_nm=0.1))
    taus = [ctrl.step(np.zeros(4), 0.5).tau_nm for _ in range(3)]
    assert taus == pytest.approx([0.1, 0.2, 0.3], abs=TOL["active_nm"])
    assert np.max(np.abs(np.diff(np.concatenate([[0.0], taus])))) <= 0.1 + TOL["limit_nm"]
    assert ctrl.u_last_nm == taus[-1]
    # an explicit previous torque overrides it
    tau = ctrl.step(np.zeros(4), 0.5, u_prev_nm=-2.0).tau_nm
    assert tau == pytest.approx(-1.9, abs=TOL["active_nm"]) and tau <= -1.9 + TOL["limit_nm"]


# ---------------------------------------------------------------- soft constraints


def test_soft_q_limit_is_honoured_when_feasible():
    # a limit just above the reference caps the overshoot
    sys = toy_system()
    q_max = 0.51
    free, _, _ = closed_loop(MpcController(sys, MpcConfig()), sys, 0.5, 800)
    assert np.max(free[:, 0]) > q_max + 10 * TOL["soft_q_rad"]  # it would overshoot
    ctrl = MpcController(sys, MpcConfig(q_max_rad=q_max, max_iter=20000))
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
    ctrl = MpcController(toy_system(), MpcConfig(q_max_rad=q_max, tau_max_nm=1.0,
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
    xs_free, _, _ = closed_loop(MpcController(sys, MpcConfig()), sys, 0.5, 600)
    peak = np.max(np.abs(xs_free[:, 2]))
    u10_max = 0.5 * peak
    ctrl = MpcController(sys, MpcConfig(u10_max_m=u10_max, max_iter=20000))
    xs, _, results = closed_loop(ctrl, sys, 0.5, 600)
    assert not any(r.fallback for r in results)
    assert np.max(np.abs(xs[:, 2])) <= u10_max * (1.0 + TOL["soft_u10_rel"])
    assert abs(xs[-1, 0] - 0.5) < 1e-2  # still gets there


# ---------------------------------------------------------------- failures and bad input


def test_solver_failure_applies_the_shifted_plan_then_asks_for_a_safe_stop():
    sys = toy_system()
    ctrl = MpcController(sys, MpcConfig(max_consecutive_failures=7, dtau_max_nm=0.05))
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
    ctrl = MpcController(toy_system(), MpcConfig(time_limit_s=1e-9))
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
    ctrl = MpcController(toy_system(), MpcConfig(dtau_max_nm=0.1))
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
    assert not ctrl.step(np.zeros(4), 0.5).fallback  # and it recovers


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
    ctrl = MpcController(sys, MpcConfig(max_iter=4000))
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
    ctrl = MpcController(sys, MpcConfig(delay_steps=1))
    xs, _, results = closed_loop(ctrl, sys, 0.3, 1500, delay=True)
    assert not any(r.fallback for r in results)
    assert abs(xs[-1, 0] - 0.3) < TOL["track_rad"]
    assert np.max(np.abs(xs[-300:, 2])) < TOL["residual_u10_m"]
