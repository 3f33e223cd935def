"""PID: hand-computed steps, derivative filter vs closed form, clamp, anti-windup, bad input."""
import math

import numpy as np
import pytest

from flexmpc_ros.control.pid import PidConfig, PidController

TOL = {
    "exact": 1e-12,  # hand-computed arithmetic
    "filter_rel": 5e-3,  # backward Euler vs continuous first-order filter, dt/tf = 2e-3
    "area_rel": 1e-9,  # the discrete filter preserves the derivative's area exactly
}

J_KGM2 = 0.026  # reflected crank inertia of the plant (spec/model.md, Section 5)


def _cfg(**kw):
    base = dict(
        kp=0.0, ki=0.0, kd=0.0, tf_s=0.0, derivative_on="measurement",
        u_min_nm=-1e6, u_max_nm=1e6, antiwindup="none", kb_per_s=0.0,
    )
    base.update(kw)
    return PidConfig(**base)


def test_hand_computed_steps():
    # kp=2, ki=10, kd=0.5, tf=0.01 s, dt=0.01 s, derivative on measurement:
    #   k=1: e=1,   s=0,    D=0                                u = 2 + 0.1 + 0        = 2.1
    #   k=2: e=0.8, s=-0.2, D=(0.01*0 + 0.5*(-0.2))/0.02 = -5  u = 1.6 + 0.18 - 5     = -3.22
    #   k=3: e=0.7, s=-0.3, D=(0.01*-5 + 0.5*(-0.1))/0.02 = -5 u = 1.4 + 0.25 - 5     = -3.35
    pid = PidController(_cfg(kp=2.0, ki=10.0, kd=0.5, tf_s=0.01))
    out = [pid.step(1.0, y, 0.01) for y in (0.0, 0.2, 0.3)]
    assert out == pytest.approx([2.1, -3.22, -3.35], abs=TOL["exact"])
    assert pid.integral_nm == pytest.approx(0.25, abs=TOL["exact"])
    assert pid.derivative_nm == pytest.approx(-5.0, abs=TOL["exact"])


def test_derivative_on_error_kicks_on_reference_step_measurement_does_not():
    # kd=1, tf=0.01, dt=0.01: an error step of 1 gives D = 1 * 1 / 0.02 = 50 on error, 0 on -y.
    for mode, expected in (("error", 50.0), ("measurement", 0.0)):
        pid = PidController(_cfg(kd=1.0, tf_s=0.01, derivative_on=mode))
        pid.step(0.0, 0.0, 0.01)
        assert pid.step(1.0, 0.0, 0.01) == pytest.approx(expected, abs=TOL["exact"])


def test_filtered_derivative_step_response_matches_closed_form():
    # D(s) = kd s / (tf s + 1) driven by an error step E: d(t) = kd E / tf exp(-t / tf).
    kd, tf, dt, e_step = 0.7, 0.05, 1e-4, 2.0
    pid = PidController(_cfg(kd=kd, tf_s=tf, derivative_on="error"))
    pid.step(0.0, 0.0, dt)
    n = int(5 * tf / dt)
    d = np.array([pid.step(e_step, 0.0, dt) for _ in range(n)])
    t = dt * np.arange(1, n + 1)  # backward Euler: sample k belongs to the end of its period
    exact = kd * e_step / tf * np.exp(-t / tf)
    peak = kd * e_step / tf
    assert np.max(np.abs(d - exact)) <= TOL["filter_rel"] * peak
    # area under the derivative term: sum d dt -> kd E (geometric series, exact in the limit)
    area_exact = kd * e_step * (1.0 - (tf / (tf + dt)) ** n)
    assert np.sum(d) * dt == pytest.approx(area_exact, rel=TOL["area_rel"])


def test_filtered_derivative_ramp_response_matches_closed_form():
    # ramp e = a t into kd s / (tf s + 1): d(t) = kd a (1 - exp(-t / tf)).
    kd, tf, dt, a = 1.5, 0.02, 4e-5, 3.0
    pid = PidController(_cfg(kd=kd, tf_s=tf, derivative_on="error"))
    n = int(4 * tf / dt)
    d = np.array([pid.step(a * k * dt, 0.0, dt) for k in range(n + 1)])
    t = dt * np.arange(n + 1)
    exact = kd * a * (1.0 - np.exp(-t / tf))
    assert np.max(np.abs(d - exact)) <= TOL["filter_rel"] * kd * a


def test_unfiltered_derivative_is_backward_difference():
    pid = PidController(_cfg(kd=2.0, tf_s=0.0))
    pid.step(0.0, 0.1, 0.01)
    assert pid.step(0.0, 0.13, 0.01) == pytest.approx(-2.0 * 0.03 / 0.01, abs=1e-9)


def test_output_is_clamped_and_reports_unclamped_value():
    pid = PidController(_cfg(kp=100.0, u_min_nm=-5.0, u_max_nm=3.0))
    assert pid.step(1.0, 0.0, 0.001) == 3.0
    assert pid.last_unclamped_nm == pytest.approx(100.0)
    assert pid.step(-1.0, 0.0, 0.001) == -5.0


def _held_saturation(antiwindup, n=1000, dt=1e-3):
    """Error held at 1 rad for n steps (a stuck crank), output saturated at 5 N m."""
    pid = PidController(
        _cfg(kp=10.0, ki=50.0, u_min_nm=-5.0, u_max_nm=5.0, antiwindup=antiwindup, kb_per_s=20.0)
    )
    integral = []
    for _ in range(n):
        pid.step(1.0, 0.0, dt)
        integral.append(pid.integral_nm)
    return np.array(integral)


def test_integrator_stops_winding_under_saturation():
    none = _held_saturation("none")
    cond = _held_saturation("conditional_integration")
    back = _held_saturation("back_calculation")
    assert none[-1] == pytest.approx(50.0 * 1.0 * 1.0, rel=1e-9)  # ki e t, winds freely
    assert np.all(cond == 0.0)  # kp e = 10 > 5 from the start: never integrates
    # back calculation settles where ki e + kb (u - v) = 0, i.e. v = u + ki e / kb = 7.5, with
    # v = kp e + I + ki e dt (I stored between steps) -> I = 7.5 - 10 - 0.05 = -2.55
    assert back[-1] == pytest.approx(-2.55, abs=1e-6)
    assert abs(back[-1] - back[-100]) < 1e-6


def _closed_loop(antiwindup, duration_s=3.0, dt=1e-3):
    """Rigid crank J q'' = tau (exact ZOH), PID on q, step 0.5 rad, |tau| <= 1 N m."""
    cfg = PidConfig(
        kp=31.2, ki=208.0, kd=1.56, tf_s=0.002, u_min_nm=-1.0, u_max_nm=1.0,
        antiwindup=antiwindup, kb_per_s=11.5,
    )
    pid = PidController(cfg)
    q = dq = 0.0
    qs = []
    for _ in range(int(duration_s / dt)):
        tau = pid.step(0.5, q, dt)
        q += dq * dt + 0.5 * tau / J_KGM2 * dt**2
        dq += tau / J_KGM2 * dt
        qs.append(q)
    qs = np.array(qs)
    outside = np.flatnonzero(np.abs(qs - 0.5) > 0.02 * 0.5)
    settle_s = (outside[-1] + 1) * dt if outside.size else 0.0
    overshoot = (qs.max() - 0.5) / 0.5
    return overshoot, settle_s


def test_antiwindup_recovers_faster_than_none():
    ov_none, ts_none = _closed_loop("none")
    for mode in ("back_calculation", "conditional_integration"):
        ov, ts = _closed_loop(mode)
        assert ov < 0.5 * ov_none, (mode, ov, ov_none)
        assert ts < 0.7 * ts_none, (mode, ts, ts_none)


@pytest.mark.parametrize(
    "args",
    [(math.nan, 0.0, 1e-3), (0.0, math.inf, 1e-3), (0.0, 0.0, 0.0), (0.0, 0.0, -1e-3),
     (0.0, 0.0, math.nan), (None, 0.0, 1e-3)],
)
def test_invalid_input_holds_last_output_and_state(args):
    cfg = _cfg(kp=2.0, ki=10.0, kd=0.5, tf_s=0.01, u_min_nm=-5.0, u_max_nm=5.0)
    ref, pid = PidController(cfg), PidController(cfg)
    for c in (ref, pid):
        c.step(1.0, 0.0, 0.01)
    held = pid.step(*args)
    assert held == ref.last_output_nm
    assert pid.last_step_invalid and pid.n_invalid_inputs == 1
    # the invalid call left no trace: both continue identically
    assert pid.step(1.0, 0.2, 0.01) == ref.step(1.0, 0.2, 0.01)
    assert not pid.last_step_invalid


def test_invalid_first_input_holds_clamped_zero():
    pid = PidController(_cfg(kp=1.0, u_min_nm=0.5, u_max_nm=2.0))
    assert pid.step(math.nan, 0.0, 1e-3) == 0.5


def test_reset_clears_state():
    pid = PidController(_cfg(kp=1.0, ki=5.0, kd=0.1, tf_s=0.01))
    first = [pid.step(1.0, y, 0.01) for y in (0.0, 0.1, 0.3)]
    pid.step(math.nan, 0.0, 0.01)
    pid.reset()
    assert pid.n_invalid_inputs == 0 and pid.integral_nm == 0.0
    assert [pid.step(1.0, y, 0.01) for y in (0.0, 0.1, 0.3)] == first


@pytest.mark.parametrize(
    "kw",
    [dict(kp=-1.0), dict(ki=math.nan), dict(kd=math.inf), dict(tf_s=-0.1), dict(kb_per_s=-1.0),
     dict(u_min_nm=5.0, u_max_nm=5.0), dict(antiwindup="clamp"), dict(derivative_on="both"),
     dict(kp="1")],
)
def test_config_validation(kw):
    with pytest.raises(ValueError):
        PidConfig(**kw)


def test_config_rejects_wrong_type_controller():
    with pytest.raises(ValueError):
        PidController(config={"kp": 1.0})


# ---------------------------------------------------------------------- delay robustness
def _poles(cfg, delay):
    from flexmpc_ros.control.pid import closed_loop_matrix
    from flexmpc_ros.model.erls import ErlsModel

    sysd = ErlsModel().linearize(0.0).discretize(1e-3)
    return np.linalg.eigvals(closed_loop_matrix(sysd, cfg, delay))


def test_closed_loop_matrix_matches_the_controller_in_a_linear_loop():
    """The matrix's free response equals stepping PidController on the linear plant."""
    from flexmpc_ros.control.pid import closed_loop_matrix
    from flexmpc_ros.model.erls import ErlsModel

    sysd = ErlsModel().linearize(0.0).discretize(1e-3)
    cfg = PidConfig(kp=2.0, kd=0.1, tf_s=0.04, antiwindup="none", u_min_nm=-1e9, u_max_nm=1e9)
    for delay in (0, 1, 2):
        M = closed_loop_matrix(sysd, cfg, delay)
        n = sysd.A.shape[0]
        x0 = np.zeros(n)
        x0[sysd.state_index("q")] = 0.01
        pid = PidController(cfg)
        x, pending = x0.copy(), [0.0] * delay
        z = np.zeros(M.shape[0])
        z[:n] = x0
        z[n + 2] = -float(sysd.C[0] @ x0)          # s_prev: no derivative kick at the start
        for _ in range(50):
            y = float(sysd.C[0] @ x)
            pending.append(pid.step(0.0, y, 1e-3))
            x = sysd.A @ x + sysd.B[:, 0] * pending.pop(0)
            z = M @ z
        assert np.allclose(z[:n], x, rtol=1e-9, atol=1e-12), delay


def test_default_pid_is_unstable_with_one_period_of_delay_the_realtime_tuning_is_not():
    from flexmpc_ros.sim.closedloop import default_pid_config, realtime_pid_config

    nominal, rt = default_pid_config(), realtime_pid_config()
    assert np.max(np.abs(_poles(nominal, 0))) < 1.0
    p1 = _poles(nominal, 1)
    bad = p1[np.abs(p1) > 1.0]
    assert bad.size == 2                                    # one pair, near the third mode
    f = np.abs(np.angle(bad)) / (2 * np.pi * 1e-3)
    assert np.all(np.abs(f - 134.0) < 5.0), f
    for delay in (0, 1):
        assert np.max(np.abs(_poles(rt, delay))) < 1.0, delay
