"""The plant emulator: nonlinear vs linearized impulse response, the work-energy balance of the
motor torque, actuator saturation and gain error, non-finite commands, seeded noise streams,
validation of its inputs and configuration, reset, and faults at the dead points."""
import math

import numpy as np
import pytest

from flexmpc_ros.model.kinematics import dead_point_angle
from flexmpc_ros.model.plant import PlantEmulator, PlantFault
from flexmpc_ros.params import ActuatorSensorConfig, PlantParams
from flexmpc_ros.sim.studies import impulse_response

TOL = {
    # small impulse (0.02 N m, 3 ms, 2 s): q of the nonlinear plant vs its ZOH linearization,
    # in % of the angle travelled (spec: 0.1 %); measured 0.044 % (B_y, 2 Pade sub-steps)
    "lin_q_pct": 0.1,
    # nonlinear minus linear is second order in the impulse: halving it quarters the difference;
    # measured ratios 3.997 (q) and 3.9992 (u10) for 0.02 -> 0.01 N m. A linear-in-amplitude
    # discrepancy (a wrong input gain or integrator bias) gives 2
    "quadratic_ratio": (3.5, 4.5),
    # work-energy balance with alpha = beta = 0: kinetic + elastic energy after a torque pulse
    # equals the motor's work sum tau_k (hub_{k+1} - hub_k) (exact for a held torque). Measured
    # with the hub torque on the uA row added (a patched copy): 5.6e-2 with the emulator's one
    # Pade sub-step (it damps the 545 Hz hub mode, |z| = 3.4), 1.0e-3 with 2, 2e-4 with 4,
    # 1.2e-5 with 2 frozen intervals of 2 sub-steps
    "work_rel": 3e-3,
    # sample standard deviation of 2000 noise samples vs the configured one (its own relative
    # spread is 1 / sqrt(2 N) = 1.6 %: 10 % is six sigma)
    "noise_std_rel": 0.10,
    # correlation of the torque and encoder noise samples (200 samples: independent streams give
    # |r| ~ 0.07; 0.3 is four sigma)
    "noise_corr": 0.3,
    # gain and clamp are plain float arithmetic
    "torque_rel": 1e-15,
}

DT_S = 1e-3


# ---------------------------------------------------------------- linear vs nonlinear
def test_small_impulse_matches_the_linearization():
    res = impulse_response(PlantParams(), torque_nm=0.02, width_s=3e-3, duration_s=2.0)
    err = res.errors()
    assert err["q_travel_final_deg"] > 0.2       # the crank did move (0.26 deg)
    assert err["q_err_pct_max_within_40deg"] < TOL["lin_q_pct"]


def test_nonlinear_minus_linear_is_second_order_in_the_impulse():
    diffs = []
    for amp in (0.02, 0.01):
        r = impulse_response(PlantParams(), torque_nm=amp, width_s=3e-3, duration_s=2.0)
        diffs.append((np.max(np.abs(r.q_nonlinear - r.q_linear)),
                      np.max(np.abs(r.u10_nonlinear - r.u10_linear))))
    lo, hi = TOL["quadratic_ratio"]
    for j in range(2):
        ratio = diffs[0][j] / diffs[1][j]
        assert lo < ratio < hi, (j, ratio)


# ---------------------------------------------------------------- energy input of the motor
def test_energy_gained_equals_the_motor_work():
    plant = PlantEmulator(PlantParams(alpha=0.0, beta=0.0))
    model = plant.model
    work = 0.0
    for k in range(100):
        tau = 0.5 if k < 30 else 0.0
        hub0 = model.hub_angle(plant.x)
        plant.step(tau, DT_S)
        work += plant.last_tau_applied_nm * (model.hub_angle(plant.x) - hub0)
    energy = model.kinetic_energy(plant.x) + model.elastic_energy(plant.x)
    assert abs(energy - work) < TOL["work_rel"] * work


# ---------------------------------------------------------------- actuator
def test_saturation_gain_and_noise_never_exceed_the_limit():
    act = ActuatorSensorConfig(tau_max_nm=5.0, torque_gain=1.3, torque_noise_std_nm=0.5, seed=3)
    plant = PlantEmulator(actuator=act)
    rng = np.random.default_rng(0)
    cmds = np.r_[rng.uniform(-20, 20, 3000), [5.0, -5.0, 4.9, 1e9, -1e9, 0.0]]
    applied = np.array([plant.applied_torque(c) for c in cmds])
    assert np.all(np.abs(applied) <= act.tau_max_nm)
    assert np.sum(np.abs(applied) == act.tau_max_nm) > 100   # it did saturate
    assert plant.n_saturated > 0
    # and through step(): alternate the sign so the crank stays near q0
    for k in range(60):
        plant.step(8.0 if (k // 10) % 2 == 0 else -8.0, DT_S)
        assert abs(plant.last_tau_applied_nm) <= act.tau_max_nm


@pytest.mark.parametrize("gain,cmd,expected", [
    (1.3, 2.0, 2.6),      # scaled
    (1.3, 4.5, 5.0),      # scaled beyond the limit, clamped
    (1.3, -100.0, -5.0),
    (0.7, 10.0, 3.5),     # saturated first, then scaled: a weak motor never reaches the limit
    (1.0, -3.0, -3.0),
])
def test_gain_error_and_saturation_order(gain, cmd, expected):
    plant = PlantEmulator(actuator=ActuatorSensorConfig(tau_max_nm=5.0, torque_gain=gain))
    assert plant.applied_torque(cmd) == pytest.approx(expected, rel=TOL["torque_rel"])
    plant.step(cmd, DT_S)
    assert plant.last_tau_applied_nm == pytest.approx(expected, rel=TOL["torque_rel"])


@pytest.mark.parametrize("noise", [0.0, 0.3])
def test_non_finite_command_gives_zero_torque(noise):
    plant = PlantEmulator(actuator=ActuatorSensorConfig(torque_noise_std_nm=noise, seed=1))
    for i, bad in enumerate([float("nan"), float("inf"), -float("inf")]):
        y = plant.step(bad, DT_S)
        assert plant.n_invalid_commands == i + 1
        assert np.all(np.isfinite(y)) and np.all(np.isfinite(plant.x))
        if noise == 0.0:
            assert plant.last_tau_applied_nm == 0.0
        else:
            assert math.isfinite(plant.last_tau_applied_nm)
            assert abs(plant.last_tau_applied_nm) <= plant.actuator.tau_max_nm
    assert plant.t_s == pytest.approx(3 * DT_S)
    if noise == 0.0:       # nothing was applied: still at rest
        np.testing.assert_array_equal(plant.x, np.zeros(plant.nstates))


# ---------------------------------------------------------------- noise
NOISY = dict(noise_q_std_rad=1e-3, noise_u10_std_m=2e-5, torque_noise_std_nm=0.2)


def _run(act, n=200, cmd=0.3):
    plant = PlantEmulator(actuator=act)
    ys, noise, taus = [], [], []
    for k in range(n):
        ys.append(plant.step(cmd if k % 40 < 20 else -cmd, DT_S))
        noise.append(plant.measure() - plant.true_outputs())
        taus.append(plant.last_tau_applied_nm)
    return plant, np.array(ys), np.array(noise), np.array(taus)


def test_seeded_noise_is_reproducible():
    _, y1, _, t1 = _run(ActuatorSensorConfig(seed=7, **NOISY))
    _, y2, _, t2 = _run(ActuatorSensorConfig(seed=7, **NOISY))
    np.testing.assert_array_equal(y1, y2)
    np.testing.assert_array_equal(t1, t2)
    _, y3, _, t3 = _run(ActuatorSensorConfig(seed=8, **NOISY))
    assert not np.allclose(y1, y3) and not np.allclose(t1, t3)
    # reset() re-seeds: the same sequence again
    plant, y4, _, _ = _run(ActuatorSensorConfig(seed=7, **NOISY))
    plant.reset()
    y5 = np.array([plant.step(0.3 if k % 40 < 20 else -0.3, DT_S) for k in range(200)])
    np.testing.assert_array_equal(y4, y5)


def test_sensor_and_torque_noise_streams_are_independent():
    sensor_only = dict(noise_q_std_rad=1e-3, noise_u10_std_m=2e-5)
    _, _, n_a, _ = _run(ActuatorSensorConfig(seed=5, **sensor_only))
    _, _, n_b, t_b = _run(ActuatorSensorConfig(seed=5, torque_noise_std_nm=0.2, **sensor_only))
    # the torque noise changes the motion, not the sensor noise realization
    np.testing.assert_allclose(n_a, n_b, rtol=0, atol=1e-15)
    _, _, _, t_c = _run(ActuatorSensorConfig(seed=5, torque_noise_std_nm=0.2))
    np.testing.assert_array_equal(t_b, t_c)
    # and the two are not the same numbers
    z_tau = (t_b - np.where(np.arange(200) % 40 < 20, 0.3, -0.3)) / 0.2
    z_q = n_b[:, 0] / 1e-3
    assert abs(np.corrcoef(z_tau, z_q)[0, 1]) < TOL["noise_corr"]


def test_noise_levels_match_the_configuration():
    act = ActuatorSensorConfig(seed=11, **NOISY)
    _, _, noise, taus = _run(act, n=2000, cmd=0.0)
    assert np.std(noise[:, 0]) == pytest.approx(act.noise_q_std_rad, rel=TOL["noise_std_rel"])
    assert np.std(noise[:, 1]) == pytest.approx(act.noise_u10_std_m, rel=TOL["noise_std_rel"])
    assert np.std(taus) == pytest.approx(act.torque_noise_std_nm, rel=TOL["noise_std_rel"])


def test_no_noise_by_default():
    plant = PlantEmulator()
    for _ in range(5):
        y = plant.step(1.0, DT_S)
        np.testing.assert_array_equal(y, plant.true_outputs())
    y = plant.measure()
    y[0] = 99.0                     # a copy: the plant's measurement is unchanged
    assert plant.measure()[0] != 99.0
    assert y.shape == (3,)


def test_encoder_reports_whole_counts_of_q_and_leaves_u10_alone():
    counts = 2**16
    step = 2 * math.pi / counts
    plant = PlantEmulator(actuator=ActuatorSensorConfig(encoder_counts_per_turn=counts))
    errors = []
    for _ in range(300):
        y = plant.step(2.0, DT_S)
        true = plant.true_outputs()
        assert y[0] == round(y[0] / step) * step      # a whole number of counts
        errors.append(y[0] - true[0])
        np.testing.assert_array_equal(y[1:], true[1:])
    errors = np.abs(errors)
    assert errors.max() <= step / 2 * (1 + 1e-9)
    assert errors.max() > step / 4                    # it does quantize (300 distinct angles)
    assert abs(plant.measure()[0] - plant.true_outputs()[0]) <= step / 2 * (1 + 1e-9)


# ---------------------------------------------------------------- validation
@pytest.mark.parametrize("dt", [0.0, -1e-3, float("nan"), float("inf")])
def test_invalid_dt_raises(dt):
    plant = PlantEmulator()
    x0 = plant.x.copy()
    with pytest.raises(ValueError, match="dt_s"):
        plant.step(0.1, dt)
    np.testing.assert_array_equal(plant.x, x0)
    assert plant.t_s == 0.0


@pytest.mark.parametrize("field,value", [
    ("E", -1.0), ("E", float("nan")), ("J", 0.0), ("J", float("inf")), ("A", -1e-6),
    ("m", 0.0), ("L1", -0.3), ("L4", 100.0), ("alpha", -0.1), ("beta", float("nan")),
    ("J_m", -1e-3), ("n_el_crank", 0), ("n_el_crank", 1.5), ("n_el_follower", 3),
    ("n_el_coupler", 100), ("erls_zeroed", "B_z"),
])
def test_invalid_plant_params_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        PlantParams(**{field: value})


@pytest.mark.parametrize("field,value", [
    ("tau_max_nm", -1.0), ("tau_max_nm", float("nan")), ("torque_gain", -0.5),
    ("torque_gain", float("inf")), ("torque_noise_std_nm", -0.1), ("noise_q_std_rad", -1e-3),
    ("noise_u10_std_m", float("nan")), ("seed", -1), ("seed", 1.5),
    ("encoder_counts_per_turn", -1), ("encoder_counts_per_turn", 2.5),
])
def test_invalid_actuator_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        ActuatorSensorConfig(**{field: value})


def test_perturbation_of_unknown_parameter_is_refused():
    with pytest.raises(ValueError, match="n_el_crank"):
        PlantParams().scaled(n_el_crank=2)
    assert PlantParams().scaled(L1=1.2).L1 == pytest.approx(1.2 * 0.3728)


# ---------------------------------------------------------------- reset
def test_reset_restores_rest():
    act = ActuatorSensorConfig(seed=2, noise_q_std_rad=1e-4)
    plant = PlantEmulator(actuator=act, q0_rad=0.2)
    y_first = plant.measure()
    for _ in range(30):
        plant.step(2.0, DT_S)
        plant.step(float("nan"), DT_S)
    assert plant.t_s > 0 and plant.n_invalid_commands == 30
    plant.reset()
    rest = np.zeros(plant.nstates)
    rest[-1] = 0.2
    np.testing.assert_array_equal(plant.x, rest)
    assert plant.t_s == 0.0 and plant.n_invalid_commands == 0 and plant.n_saturated == 0
    assert plant.last_tau_applied_nm == 0.0
    np.testing.assert_array_equal(plant.measure(), y_first)
    plant.reset(q0_rad=-0.4)
    assert plant.x[-1] == -0.4 and np.all(plant.x[:-1] == 0.0)
    q, v = plant.positions_velocities()
    assert q.shape == v.shape == (plant.model.ndof,) and q[0] == -0.4
    assert plant.plant_state_names()[0] == "q"


def test_reset_rejects_bad_states():
    plant = PlantEmulator()
    with pytest.raises(ValueError, match="shape"):
        plant.reset(np.zeros(plant.nstates - 1))
    bad = np.zeros(plant.nstates)
    bad[3] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        plant.reset(bad)
    with pytest.raises(ValueError):       # not assemblable
        plant.reset(q0_rad=3.0)
    with pytest.raises(ValueError):
        PlantEmulator(q0_rad=3.0)
    with pytest.raises(ValueError):       # the chord-angle chart alone is singular there
        PlantEmulator(q0_rad=math.pi / 2, switch_charts=False)
    plant.reset(q0_rad=math.pi / 2)       # with both crank-tip charts it starts in B_x
    assert plant.chart == "B_x" and plant.true_outputs()[0] == pytest.approx(math.pi / 2)


# ---------------------------------------------------------------- faults
@pytest.mark.parametrize("zeroed,switch,fault_by_s",
                         [("B_y", False, 0.2), ("B_y", True, 0.4), ("A_rotation", False, 0.3)])
def test_driven_into_the_end_of_travel_raises_plant_fault(zeroed, switch, fault_by_s):
    # B_y alone stops where the crank turns vertical (~75 deg); with the B_x chart beside it,
    # and A_rotation, at the fold (163 deg)
    plant = PlantEmulator(PlantParams(erls_zeroed=zeroed), switch_charts=switch)
    with pytest.raises(PlantFault, match="valid range"):
        for _ in range(int(fault_by_s / DT_S)):
            x_before, t_before = plant.x.copy(), plant.t_s
            plant.step(5.0, DT_S)
    # the state is left at its last valid value
    np.testing.assert_array_equal(plant.x, x_before)
    assert plant.t_s == t_before
    assert np.all(np.isfinite(plant.x))
    plant.model.angles(plant.x[-1])


def _huge_torque_stays_in_range(zeroed):
    p = PlantParams(erls_zeroed=zeroed)
    dp = dead_point_angle(p.L1, p.L2, p.L3, p.L4)
    plant = PlantEmulator(p, ActuatorSensorConfig(tau_max_nm=1e3))
    with pytest.raises(PlantFault):
        for _ in range(1000):
            plant.step(50.0, DT_S)
            # the crank cannot pass a dead point: every accepted state is inside the travel
            assert abs(plant.x[-1]) < dp, plant.x[-1]


def test_huge_torque_faults_inside_the_travel():
    _huge_torque_stays_in_range("B_y")


def test_huge_torque_faults_inside_the_travel_hub_angle_erls():
    _huge_torque_stays_in_range("A_rotation")
