"""The emulator over the crank's whole travel: the two crank-tip ERLS charts and the switch
between them (flexmpc_ros/model/charts.py)."""
import math

import numpy as np
import pytest

from flexmpc_ros.model.charts import ChartSwitch, chart_map
from flexmpc_ros.model.erls import ErlsModel
from flexmpc_ros.model.plant import PlantEmulator
from flexmpc_ros.params import PlantParams

DT_S = 1e-3
SWING_DEG = 150.0
LEG_S = 0.6

TOL = {
    # energy of the same state in the two charts at a switch: each chart's mass matrix uses its
    # own rigid link angles, so they agree to the order of the elastic rotations times the
    # elastic share of the motion (measured up to 8e-10)
    "switch_energy_rel": 1e-6,
    # default emulator vs the same scheme with 8 frozen intervals per period (its error is
    # second order in the interval: 64 times smaller), as a fraction of the 300 deg travel;
    # measured 1.8e-4
    "q_vs_refined_of_travel": 1e-3,
}


def _swing_torques() -> np.ndarray:
    """Feed-forward torque of the rigid linkage for a cosine-blended path 0 -> +150 deg
    (0.6 s) -> -150 deg (1.2 s), then 0.5 s at rest: ``I(q) q'' + I'(q) q'^2 / 2``."""
    charts = [ErlsModel(PlantParams(erls_zeroed=z)) for z in ("B_y", "B_x")]

    def inertia(q):
        return charts[0 if abs(math.cos(q)) > 0.5 else 1].reflected_inertia(q)

    a = math.radians(SWING_DEG)
    taus = []
    for k in range(int(round((3 * LEG_S + 0.5) / DT_S))):
        t = (k + 0.5) * DT_S
        if t < LEG_S:
            w = math.pi / LEG_S
            s = w * t
            q = a * (1 - math.cos(s)) / 2
            dq, ddq = a * w * math.sin(s) / 2, a * w * w * math.cos(s) / 2
        elif t < 3 * LEG_S:
            w = math.pi / (2 * LEG_S)
            s = w * (t - LEG_S)
            q, dq, ddq = a * math.cos(s), -a * w * math.sin(s), -a * w * w * math.cos(s)
        else:
            q, dq, ddq = -a, 0.0, 0.0
        h = 1e-5
        di = (inertia(q + h) - inertia(q - h)) / (2 * h)
        taus.append(inertia(q) * ddq + 0.5 * di * dq * dq)
    return np.array(taus)


def _run(taus, **kw):
    plant = PlantEmulator(**kw)
    q, switches = [], []
    for tau in taus:
        n = plant.n_chart_switches
        plant.step(tau, DT_S)
        if plant.n_chart_switches != n:
            switches.append(plant.last_chart_switch)
        q.append(plant.true_outputs()[0])
    return plant, np.array(q), switches


@pytest.fixture(scope="module")
def swing():
    taus = _swing_torques()
    return taus, _run(taus)


def test_the_crank_swings_to_150_deg_both_ways_through_both_charts(swing):
    taus, (plant, q, switches) = swing
    assert np.max(np.abs(taus)) < plant.actuator.tau_max_nm
    assert math.degrees(q.max()) > SWING_DEG - 2 and math.degrees(q.min()) < -SWING_DEG + 2
    # out of B_y and back on the way up, and again twice on the way down through zero
    assert [s.target for s in switches] == ["B_x", "B_y", "B_x", "B_y", "B_x", "B_y"]
    assert plant.chart == "B_y"
    assert np.max(np.abs(plant.x[plant.model.ndof:-1])) < 1e-2   # small elastic motion


def test_energy_is_continuous_at_every_switch(swing):
    _, (_, _, switches) = swing
    for s in switches:
        rel = abs(s.energy_target_j - s.energy_source_j) / s.energy_source_j
        assert rel < TOL["switch_energy_rel"], s


def test_the_swing_agrees_with_the_refined_integrator(swing):
    taus, (_, q, _) = swing
    _, q_ref, switches_ref = _run(taus, n_frozen=8)
    assert len(switches_ref) == 6
    err = np.max(np.abs(q - q_ref))
    assert err < TOL["q_vs_refined_of_travel"] * math.radians(2 * SWING_DEG), err


def test_without_switching_the_chord_chart_stops_at_its_singularity():
    from flexmpc_ros.model.plant import PlantFault

    plant = PlantEmulator(switch_charts=False)
    with pytest.raises(PlantFault, match="vertical"):
        for tau in _swing_torques():
            plant.step(tau, DT_S)


def test_chart_switch_thresholds_must_overlap():
    with pytest.raises(ValueError, match="overlap"):
        ChartSwitch(0.8, 0.8)
    sw = ChartSwitch()
    assert sw.target("B_y", math.radians(50)) == "B_y"
    assert sw.target("B_y", math.radians(60)) == "B_x"
    assert sw.target("B_x", math.radians(40)) == "B_x"        # hysteresis
    assert sw.target("B_x", math.radians(30)) == "B_y"
    assert sw.target("B_x", math.radians(150)) == "B_y"


def test_chart_map_refuses_a_chart_singular_at_the_configuration():
    from flexmpc_ros.model.kinematics import DeadPointError

    bx, by = ErlsModel(PlantParams(erls_zeroed="B_x")), ErlsModel(PlantParams())
    x = np.zeros(bx.nstates)
    x[-1] = math.pi / 2
    with pytest.raises(DeadPointError):
        chart_map(bx, by, x)


def test_default_integrator_keeps_the_undamped_energy_within_half_a_percent_over_2_s():
    """alpha = beta = 0, the 5 N m / 3 ms pulse, then 2 s free: the total energy stays within
    0.5 % of its value after the pulse (measured: largest deviation 0.15 %, which is the ERLS
    equations' own drift: the exact propagator of the frozen system converges to it)."""
    plant = PlantEmulator(PlantParams(alpha=0.0, beta=0.0))
    model = plant.model
    for _ in range(3):
        plant.step(5.0, DT_S)
    e0 = model.kinetic_energy(plant.x) + model.elastic_energy(plant.x)
    dev = 0.0
    for _ in range(2000):
        plant.step(0.0, DT_S)
        m = plant.model
        dev = max(dev, abs((m.kinetic_energy(plant.x) + m.elastic_energy(plant.x)) / e0 - 1.0))
    assert math.degrees(plant.true_outputs()[0]) > 30.0        # the crank travelled
    assert dev < 5e-3, dev
