"""Kalman observer: closed-form scalar DARE, convergence, offset-free disturbance models,
non-finite and wrong-size input, and the plant's linearized model."""
import math

import numpy as np
import pytest
import scipy.signal

from flexmpc_ros.control import riccati as riccati_module
from flexmpc_ros.control.observer import (
    KalmanObserver,
    ObserverConfig,
    solve_filter_riccati,
)
from flexmpc_ros.model.linear import LinearSystem

TOL = {
    "riccati_rel": 1e-9,  # DARE solution vs closed form (scalar)
    "exact": 1e-12,  # algebraic identities of one step
    "converged_rel": 1e-6,  # estimation error after convergence, relative to the state's peak
    "converge_frac": 0.10,  # "within 10 % of the signal's amplitude" (paper, Section 4.2)
    "offset_rel": 1e-6,  # steady-state offsets removed by the disturbance model
}

DT_S = 1e-3
J_KGM2 = 0.026  # reflected crank inertia of the plant (spec/model.md, Section 5)


def rigid_flexible_toy(dt_s=DT_S, f_hz=39.0, zeta=0.003, coupling_m=0.1):
    """Rigid crank J q'' = tau carrying one flexible mode driven by the crank's acceleration.

    States ``[deta, dq, eta, q]`` (velocities first, as the plant's ``[u', q', u, q]``),
    outputs ``q`` and ``u10_local = eta``; ZOH-discretized with scipy.signal.cont2discrete.
    """
    w = 2 * math.pi * f_hz
    A = np.array([
        [-2 * zeta * w, 0.0, -w * w, 0.0],
        [0.0, 0.0, 0.0, 0.0],
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
    ])
    B = np.array([[-coupling_m / J_KGM2], [1.0 / J_KGM2], [0.0], [0.0]])
    C = np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 1.0, 0.0]])
    D = np.zeros((2, 1))
    Ad, Bd, Cd, Dd, _ = scipy.signal.cont2discrete((A, B, C, D), dt_s, method="zoh")
    return LinearSystem(Ad, Bd, Cd, Dd, dt_s, ("deta", "dq", "eta", "q"), ("tau",),
                        ("q", "u10_local"))


def stable_two_mass_toy(dt_s=DT_S, k1=400.0, k2=900.0, c=5.0, m1=0.2, m2=0.1):
    """Grounded two-mass spring-damper chain (no rigid mode), force on mass 1, outputs the two
    positions named ``q`` and ``u10_local``."""
    M = np.diag([m1, m2])
    K = np.array([[k1 + k2, -k2], [-k2, k2]])
    Cd = c * np.array([[2.0, -1.0], [-1.0, 1.0]])
    Mi = np.linalg.inv(M)
    A = np.block([[-Mi @ Cd, -Mi @ K], [np.eye(2), np.zeros((2, 2))]])
    B = np.vstack([Mi @ np.array([[1.0], [0.0]]), np.zeros((2, 1))])
    C = np.hstack([np.zeros((2, 2)), np.eye(2)])
    Ad, Bd, Cd_, Dd, _ = scipy.signal.cont2discrete((A, B, C, np.zeros((2, 1))), dt_s)
    return LinearSystem(Ad, Bd, Cd_, Dd, dt_s, ("dx1", "dx2", "x1", "x2"), ("tau",),
                        ("q", "u10_local"))


def _simulate(sys, x0, u_fn, n, plant=None, gain=1.0, bias=0.0):
    """True trajectory of ``plant`` (default ``sys``) with input gain and bias."""
    plant = sys if plant is None else plant
    x = np.array(x0, dtype=float)
    xs, ys, us = [], [], []
    u_prev = 0.0
    for k in range(n):
        xs.append(x.copy())
        ys.append(plant.C @ x)
        us.append(u_prev)
        u = u_fn(k)
        x = plant.A @ x + plant.B[:, 0] * (gain * u + bias)
        u_prev = u
    return np.array(xs), np.array(ys), np.array(us)


# --- closed form -------------------------------------------------------------------------


@pytest.mark.parametrize("alpha", [1.0, 0.7])
@pytest.mark.parametrize("scale", [0.0, 2.0])
def test_scalar_riccati_and_gain_match_closed_form(alpha, scale):
    # x+ = a x + b (u + w), y = c x + v. With a' = a/alpha the DARE
    #   P = a'^2 P - a'^2 c^2 P^2 / (c^2 P + r) + q
    # is c^2 P^2 + (r - a'^2 r - q c^2) P - q r = 0, whose positive root is the solution;
    # L = c P / (c^2 P + r).
    a, b, c = 0.95, 0.4, 2.0
    cfg = ObserverConfig(
        torque_noise_std_nm=0.3, state_noise_scale=scale, q_noise_std_rad=0.05,
        convergence_radius=alpha,
    )
    sys = LinearSystem([[a]], [[b]], [[c]], [[0.0]], DT_S, ("q",), ("tau",), ("q",))
    obs = KalmanObserver(sys, cfg)
    q = 0.3**2 * b**2 * (1 + scale**2)
    r = 0.05**2
    ap = a / alpha
    bq = r - ap**2 * r - q * c**2
    P = (-bq + math.sqrt(bq**2 + 4 * c**2 * q * r)) / (2 * c**2)
    L = c * P / (c**2 * P + r)
    assert obs.P[0, 0] == pytest.approx(P, rel=TOL["riccati_rel"])
    assert obs.gain[0, 0] == pytest.approx(L, rel=TOL["riccati_rel"])
    assert obs.spectral_radius == pytest.approx(abs((1 - L * c) * a), rel=TOL["riccati_rel"])
    assert obs.spectral_radius < alpha


def test_doubling_and_scipy_agree_on_toy():
    sys = rigid_flexible_toy()
    obs = KalmanObserver(sys, ObserverConfig(convergence_radius=1.0))
    P_sda = riccati_module._doubling(sys.A, sys.C, obs.Q, obs.R)
    assert np.allclose(P_sda, obs.P, rtol=1e-6, atol=1e-6 * np.abs(obs.P).max())


def test_current_estimator_equations_of_one_step():
    sys = rigid_flexible_toy()
    obs = KalmanObserver(sys)
    x0 = np.array([0.01, -0.2, 1e-4, 0.3])
    obs.reset(x0)
    y0 = np.array([0.31, 2e-4])
    x = obs.step(y0, 0.0)  # first step after reset: the prior is corrected, not predicted
    assert np.allclose(x, x0 + obs.gain @ (y0 - sys.C @ x0), rtol=0, atol=TOL["exact"])
    y1, u0 = np.array([0.30, 1e-4]), 1.5
    prior = sys.A @ x + sys.B[:, 0] * u0
    x1 = obs.step(y1, u0)
    assert np.allclose(x1, prior + obs.gain @ (y1 - sys.C @ prior), rtol=0, atol=TOL["exact"])
    assert np.allclose(obs.last_innovation, y1 - sys.C @ prior, rtol=0, atol=TOL["exact"])
    # the MPC's prediction model is the augmented system
    assert obs.augmented is sys and obs.nstates == 4 and obs.disturbance_names == ()


# --- convergence -------------------------------------------------------------------------


def test_converges_from_minus_1p3_times_true_state():
    """Paper, Section 4.2: estimate started at -1.3 x the true state (sign and 30 % off)."""
    sys = rigid_flexible_toy()
    obs = KalmanObserver(sys)
    x0 = np.array([0.02, 1.0, 2e-4, 0.3])
    n = 300
    xs, ys, us = _simulate(sys, x0, lambda k: 2.0 * math.sin(2 * math.pi * 5 * k * DT_S), n)
    obs.reset(-1.3 * x0)
    est = np.array([obs.step(ys[k], us[k]) for k in range(n)])
    rel = np.abs(est - xs) / np.max(np.abs(xs), axis=0)
    n_within = 15  # 15 ms at 1 kHz (measured: 10); the slowest error pole is below 0.8
    assert np.all(rel[n_within:] < TOL["converge_frac"]), rel[n_within:].max(axis=0)
    assert np.all(rel[-50:] < TOL["converged_rel"])
    assert obs.spectral_radius < obs.config.convergence_radius


def test_error_dynamics_follow_closed_loop_matrix():
    """Invariance: on the model itself e(k|k) = (I - L C) A e(k-1|k-1) exactly."""
    sys = rigid_flexible_toy()
    obs = KalmanObserver(sys, ObserverConfig(disturbance="none"))
    x0 = np.array([0.0, 0.5, 1e-4, 0.1])
    xs, ys, us = _simulate(sys, x0, lambda k: 0.3 * (k % 7 - 3), 40)
    obs.reset(np.zeros(4))
    e = obs.step(ys[0], us[0]) - xs[0]
    F = (np.eye(4) - obs.gain @ sys.C) @ sys.A
    for k in range(1, 40):
        e_next = obs.step(ys[k], us[k]) - xs[k]
        assert np.allclose(e_next, F @ e, rtol=1e-9, atol=1e-12)
        e = e_next


def test_slower_radius_gives_standard_kalman_filter_and_slower_poles():
    sys = rigid_flexible_toy()
    fast = KalmanObserver(sys, ObserverConfig(convergence_radius=0.3))
    standard = KalmanObserver(sys, ObserverConfig(convergence_radius=1.0))
    assert fast.spectral_radius < 0.3 < standard.spectral_radius < 1.0


# --- disturbance models ------------------------------------------------------------------


def test_input_disturbance_removes_offset_under_torque_gain_and_bias_mismatch():
    sys = rigid_flexible_toy()
    n = 1500
    u_fn = lambda k: 0.05 if k < 800 else -0.02  # noqa: E731
    xs, ys, us = _simulate(sys, np.zeros(4), u_fn, n, gain=1.3, bias=0.01)
    err = {}
    for model in ("none", "input"):
        obs = KalmanObserver(sys, ObserverConfig(disturbance=model))
        est = np.array([obs.step(ys[k], us[k]) for k in range(n)])
        err[model] = np.abs(est[-1, :4] - xs[-1])
        if model == "input":
            assert obs.disturbance_names == ("d_tau",)
            assert obs.augmented.state_names[-1] == "d_tau" and obs.nstates == 5
            d_true = 0.3 * u_fn(n - 1) + 0.01  # applied minus commanded torque [N m]
            assert est[-1, 4] == pytest.approx(d_true, rel=TOL["offset_rel"])
    dq_peak = np.max(np.abs(xs[:, 1]))
    assert err["input"][1] < TOL["offset_rel"] * dq_peak
    assert err["none"][1] > 1e3 * err["input"][1]  # without it the velocity stays biased


def test_output_disturbance_removes_output_offset_under_stiffness_mismatch():
    model = stable_two_mass_toy()
    plant = stable_two_mass_toy(k1=520.0, k2=700.0)  # stiffer/softer springs than modelled
    n = 3000
    xs, ys, us = _simulate(model, np.zeros(4), lambda k: 2.0, n, plant=plant)
    innovations = {}
    for dist in ("none", "output"):
        obs = KalmanObserver(model, ObserverConfig(disturbance=dist))
        for k in range(n):
            obs.step(ys[k], us[k])
        innovations[dist] = np.abs(obs.last_innovation)
        if dist == "output":  # no integrating output: one integrator per output
            assert obs.disturbance_names == ("d_q", "d_u10_local")
            y_hat = obs.augmented.C @ obs.x_hat
            assert np.allclose(y_hat, ys[-1], rtol=TOL["offset_rel"], atol=0)
    scale = np.abs(ys[-1])
    assert np.all(innovations["output"] < TOL["offset_rel"] * scale)
    # without the disturbance model the estimate is no fixed point of the model: the
    # prediction misses the measurement every step (by ~3e-3 of q here)
    assert np.max(innovations["none"] / scale) > 1e3 * TOL["offset_rel"]


def test_output_disturbance_skips_integrating_output():
    """q of a rigid body cannot carry an output integrator (unobservable at z = 1)."""
    obs = KalmanObserver(rigid_flexible_toy(), ObserverConfig(disturbance="output"))
    assert obs.disturbance_names == ("d_u10_local",)
    C = obs.augmented.C
    assert C[1, -1] == 1.0 and C[0, -1] == 0.0


# --- bad input ---------------------------------------------------------------------------


@pytest.mark.parametrize("bad", ["y_nan", "y_inf", "u_nan", "u_array_inf"])
def test_non_finite_input_predicts_only(bad):
    sys = rigid_flexible_toy()
    obs = KalmanObserver(sys)
    obs.reset(np.array([0.0, 0.1, 0.0, 0.0]))
    x = obs.step([0.0, 0.0], 0.0)
    y, u = np.array([0.001, 1e-5]), 0.7
    if bad == "y_nan":
        y[1] = math.nan
    elif bad == "y_inf":
        y[0] = math.inf
    elif bad == "u_nan":
        u = math.nan
    else:
        u = np.array([math.inf])
    out = obs.step(y, u)
    u_used = 0.0 if bad.startswith("u_") else u
    if bad == "u_array_inf":
        assert u[0] == math.inf                   # the caller's array is left as it was
    assert np.allclose(out, sys.A @ x + sys.B[:, 0] * u_used, rtol=0, atol=TOL["exact"])
    assert np.all(np.isfinite(out)) and np.all(np.isfinite(obs.x_hat))
    assert obs.last_step_predict_only and obs.n_predict_only == 1
    assert np.all(np.isnan(obs.last_innovation))
    obs.step([0.001, 1e-5], 0.0)
    assert not obs.last_step_predict_only and obs.n_predict_only == 1


def test_step_predict_only_and_overflowing_measurement_stay_finite():
    sys = rigid_flexible_toy()
    obs = KalmanObserver(sys)
    x = obs.step([0.0, 0.0], 0.0)
    assert np.allclose(obs.step_predict_only(1.0), sys.A @ x + sys.B[:, 0], atol=TOL["exact"])
    assert obs.n_predict_only == 1
    out = obs.step([1e308, -1e308], 0.0)  # the correction overflows: fall back to prediction
    assert np.all(np.isfinite(out)) and obs.last_step_predict_only and obs.n_predict_only == 2


@pytest.mark.parametrize(
    "y, u",
    [(np.zeros(3), 0.0), (np.zeros(1), 0.0), (np.zeros((2, 1)), 0.0), (np.zeros(2), [0.0, 1.0]),
     (np.zeros(2), np.zeros((1, 1, 1)))],
)
def test_wrong_sizes_raise(y, u):
    obs = KalmanObserver(rigid_flexible_toy())
    with pytest.raises(ValueError):
        obs.step(y, u)


def test_reset_sizes_and_values():
    obs = KalmanObserver(rigid_flexible_toy(), ObserverConfig(disturbance="input"))
    obs.reset(np.ones(4))  # plant-sized: disturbance appended as zero
    assert np.array_equal(obs.x_hat, np.r_[np.ones(4), 0.0])
    obs.reset(np.arange(5.0))
    assert np.array_equal(obs.x_hat, np.arange(5.0))
    for bad in (np.ones(3), np.ones((5, 1)) * np.ones((1, 2)), [0, 0, math.nan, 0, 0]):
        with pytest.raises(ValueError):
            obs.reset(bad)


def test_construction_errors():
    toy = rigid_flexible_toy()
    continuous = LinearSystem(np.zeros((2, 2)), np.ones((2, 1)), [[1.0, 0.0]], [[0.0]], None,
                              output_names=("q",))
    with pytest.raises(ValueError, match="discrete"):
        KalmanObserver(continuous)
    renamed = LinearSystem(toy.A, toy.B, toy.C, toy.D, toy.dt_s, toy.state_names, toy.input_names,
                           ("q", "strain"))
    with pytest.raises(ValueError, match="strain"):
        KalmanObserver(renamed)
    # an input disturbance on a system that cannot see it (output only the flexible mode,
    # rigid part hidden): not detectable
    blind = LinearSystem(toy.A, toy.B, toy.C[1:], toy.D[1:], toy.dt_s, toy.state_names,
                         toy.input_names, ("u10_local",))
    with pytest.raises(ValueError):
        KalmanObserver(blind, ObserverConfig(disturbance="input"))
    with pytest.raises(ValueError):
        KalmanObserver(toy, config={"disturbance": "none"})


@pytest.mark.parametrize(
    "kw",
    [dict(disturbance="state"), dict(q_noise_std_rad=0.0), dict(torque_noise_std_nm=-1.0),
     dict(convergence_radius=1.2), dict(convergence_radius=0.0), dict(u10_noise_std_m=math.nan),
     dict(state_noise_scale=True), dict(input_disturbance_std_nm=0.0)],
)
def test_config_validation(kw):
    with pytest.raises(ValueError):
        ObserverConfig(**kw)


def test_riccati_raises_when_not_detectable():
    # an unobservable unstable mode: no stabilizing solution
    A = np.diag([1.2, 0.5])
    C = np.array([[0.0, 1.0]])
    with pytest.raises(ValueError, match="Riccati"):
        solve_filter_riccati(A, C, np.eye(2), np.eye(1))


# --- the plant's own model ----------------------------------------------------------------


def _plant_linear_model():
    erls = pytest.importorskip("flexmpc_ros.model.erls")
    return erls.ErlsModel().linearize(0.0).discretize(DT_S)


@pytest.mark.parametrize("disturbance", ["none", "input", "output"])
def test_plant_model_observer_converges(disturbance):
    """On the 26-state linearized plant: -1.3 x a vibrating state, errors of q, u1, u10, u12
    within 10 % of their amplitude after 25 ms and stable error dynamics."""
    sys = _plant_linear_model()
    obs = KalmanObserver(sys, ObserverConfig(disturbance=disturbance))
    assert obs.spectral_radius < obs.config.convergence_radius
    expected = {"none": (), "input": ("d_tau",), "output": ("d_u10_erls",)}[disturbance]
    assert obs.disturbance_names == expected
    x = np.zeros(sys.nstates)
    for k in range(20):  # 5 N m for 3 ms, then 17 ms of free vibration (spec Section 4.1)
        x = sys.A @ x + sys.B[:, 0] * (5.0 if k < 3 else 0.0)
    n = 200
    xs, ys, us = _simulate(sys, x, lambda k: 0.0, n)
    obs.reset(-1.3 * x)
    est = np.array([obs.step(ys[k], us[k]) for k in range(n)])[:, : sys.nstates]
    # u2 (B y) is the zeroed ERLS coordinate of the default model; u1 (B x) stands in for it
    idx = [sys.state_index(name) for name in ("q", "u1", "u10", "u12")]
    rel = np.abs(est[:, idx] - xs[:, idx]) / np.max(np.abs(xs[:, idx]), axis=0)
    assert np.all(rel[25:] < TOL["converge_frac"]), rel[25:].max(axis=0)


def test_riccati_solutions_are_reused_for_equal_inputs_only():
    """The DARE is solved once per distinct input; a stored solution comes back as a copy."""
    from flexmpc_ros.control import riccati

    rng = np.random.default_rng(3)
    A = 0.9 * np.eye(4) + 0.01 * rng.standard_normal((4, 4))
    C = rng.standard_normal((2, 4))
    Q, R = np.eye(4), np.eye(2)
    riccati._cache.clear()
    P1, _ = riccati.solve_filter_riccati(A, C, Q, R)
    P1[0, 0] = 1e9                                   # the caller's copy, not the stored one
    P2, _ = riccati.solve_filter_riccati(A, C, Q, R)
    assert len(riccati._cache) == 1 and P2[0, 0] != 1e9
    P3, _ = riccati.solve_filter_riccati(A, C, 2 * Q, R)
    assert len(riccati._cache) == 2 and not np.allclose(P3, P2)
    res = A @ P2 @ A.T - A @ P2 @ C.T @ np.linalg.solve(C @ P2 @ C.T + R, C @ P2 @ A.T) + Q - P2
    assert np.linalg.norm(res) < 1e-9 * np.linalg.norm(P2)
