"""An independent check of the plant's physics: the same mechanism in Exudyn.

Exudyn (tests/exudyn_mechanism.py) models the four-bar with geometrically exact ANCF cable
elements in absolute coordinates, revolute joints as constraints and its own implicit
generalized-alpha integrator: none of the ERLS machinery (rigid four-bar reference, elastic
coordinates relative to it, the frozen-tangent integrator) is shared. Both runs start at rest
at q = 0, undeformed; the hub torque is held over each 1 ms period; damping is the
stiffness-proportional ``beta`` only (``alpha = 0`` on both sides: Exudyn has no counterpart of
the ERLS's mass-proportional term).

Compared: the encoder angle q (the crank's rotation at the hub) within 1 % of the travel, and
``u10_chord`` (the follower's mid-span distance from its chord D-C) with correlation >= 0.99
and RMS within 3 %, on a 4 / 4 / 8 mesh of ours. The paper's 1 / 1 / 2 mesh is compared too;
its deviation is printed and recorded (``record_property``), not asserted.
"""
from __future__ import annotations

import math
import time

import exudyn_mechanism
import numpy as np
import pytest

from flexmpc_ros.model.kinematics import link_angles
from flexmpc_ros.model.plant import PlantEmulator
from flexmpc_ros.params import ActuatorSensorConfig, PlantParams

DT_S = 1e-3
TOL = {
    # spec (issue 11, item 4). Measured, 5 N m / 3 ms pulse, 1 s: q 0.53 % of the travel,
    # correlation 0.9998, RMS +0.34 % (ours 4/4/8 against Exudyn ANCF 8/8/16)
    "q_pct_travel": 1.0,
    "corr_min": 0.99,
    "rms_rel": 0.03,
}
#: the pulse of the paper's Fig. 5 / our model-accuracy study
PULSE = np.full(3, 5.0)
#: a large move, about 0 -> 120 deg: +2 N m for 175 ms, -2 N m for 188 ms, then zero torque
LARGE_MOVE = np.r_[np.full(175, 2.0), np.full(188, -2.0)]


def ours(mesh: tuple[int, int, int], torque: np.ndarray, t_end_s: float):
    """Our emulator under ``torque`` (held per ms): ``(q, u10_chord)`` sampled every ms."""
    p = PlantParams(alpha=0.0, n_el_crank=mesh[0], n_el_coupler=mesh[1], n_el_follower=mesh[2])
    plant = PlantEmulator(p, ActuatorSensorConfig(tau_max_nm=float(np.max(np.abs(torque)))))
    n_steps = int(round(t_end_s / DT_S))
    q = np.empty(n_steps + 1)
    chord = np.empty(n_steps + 1)
    q[0], chord[0] = plant.model.hub_angle(plant.x), u10_chord(plant.model, plant.x)
    for k in range(n_steps):
        plant.step(float(torque[k]) if k < len(torque) else 0.0, DT_S)
        q[k + 1], chord[k + 1] = plant.model.hub_angle(plant.x), u10_chord(plant.model, plant.x)
    return q, chord


def u10_chord(model, x: np.ndarray) -> float:
    """Signed distance of the follower's mid-span M from the line D -> C (positive to its
    left) [m], from our state: each node's position is its ERLS position plus its elastic
    translation (the ERLS of the integrated coordinate ``q = x[-1]``)."""
    p = model.params
    _, _, u, q = model.split(x)
    th3 = link_angles(q, p.L1, p.L2, p.L3, p.L4).th[2]
    e = np.array([math.cos(th3), math.sin(th3)])
    ix = model.mesh.index
    dc = p.L3 * e + np.array([u[ix["u5"]], u[ix["u6"]]])        # C - D
    dm = 0.5 * p.L3 * e + np.array([u[ix["u9"]], u[ix["u10"]]])  # M - D
    return float((dc[0] * dm[1] - dc[1] * dm[0]) / math.hypot(dc[0], dc[1]))


def deviation(q, chord, ref_q, ref_chord) -> dict[str, float]:
    """q's largest error in % of the reference's travel, u10_chord's correlation and RMS ratio."""
    travel = float(np.max(np.abs(ref_q - ref_q[0])))
    return {
        "travel_deg": math.degrees(travel),
        "q_pct_travel": 100.0 * float(np.max(np.abs(q - ref_q))) / travel,
        "corr": float(np.corrcoef(chord, ref_chord)[0, 1]),
        "rms_ratio": float(np.sqrt(np.mean(chord**2)) / np.sqrt(np.mean(ref_chord**2))),
    }


@pytest.fixture(scope="module")
def pulse_runs():
    t0 = time.perf_counter()
    exu = exudyn_mechanism.simulate(exudyn_mechanism.ExudynMechanism(), PULSE, 1.0)
    t_exu = time.perf_counter() - t0
    assert len(exu.q) == 1001 and exu.t[-1] == pytest.approx(1.0)
    return exu, t_exu


def check(label, mesh, torque, exu, record_property, assert_it: bool):
    q, chord = ours(mesh, torque, exu.t[-1])
    dev = deviation(q, chord, exu.q, exu.u10_chord)
    msg = (f"{label}, ours {mesh[0]}/{mesh[1]}/{mesh[2]} vs Exudyn: travel "
           f"{dev['travel_deg']:.1f} deg, q {dev['q_pct_travel']:.3f} % of it, u10_chord "
           f"correlation {dev['corr']:.5f}, RMS ratio {dev['rms_ratio']:.4f}")
    print(msg)
    for k, v in dev.items():
        record_property(f"{label}_{mesh[0]}_{mesh[1]}_{mesh[2]}_{k}", v)
    if assert_it:
        assert dev["q_pct_travel"] <= TOL["q_pct_travel"], msg
        assert dev["corr"] >= TOL["corr_min"], msg
        assert abs(dev["rms_ratio"] - 1.0) <= TOL["rms_rel"], msg
    return dev


def test_pulse_response_agrees_with_exudyn(pulse_runs, record_property):
    exu, t_exu = pulse_runs
    record_property("exudyn_pulse_wall_s", t_exu)
    # the pulse moves the crank by a fair angle and shakes the follower by a fair amount:
    # otherwise the tolerances below would say little
    assert math.radians(20) < np.max(np.abs(exu.q)) < math.radians(60)
    assert 1e-4 < np.sqrt(np.mean(exu.u10_chord**2)) < 1e-2
    check("pulse", (4, 4, 8), PULSE, exu, record_property, assert_it=True)


def test_pulse_response_of_the_papers_mesh_is_reported(pulse_runs, record_property):
    exu, _ = pulse_runs
    dev = check("pulse", (1, 1, 2), PULSE, exu, record_property, assert_it=False)
    assert all(math.isfinite(v) for v in dev.values())


def test_the_check_tells_a_stiffer_mechanism_apart(pulse_runs):
    """The same comparison fails for a plant 5 % stiffer (modes 2.5 % higher): the
    tolerances are tight enough to see an error in the physics of that size."""
    exu, _ = pulse_runs
    p = PlantParams(alpha=0.0, E=1.05 * 210e9, n_el_crank=4, n_el_coupler=4, n_el_follower=8)
    plant = PlantEmulator(p, ActuatorSensorConfig(tau_max_nm=5.0))
    chord = [u10_chord(plant.model, plant.x)]
    for k in range(1000):
        plant.step(float(PULSE[k]) if k < len(PULSE) else 0.0, DT_S)
        chord.append(u10_chord(plant.model, plant.x))
    assert np.corrcoef(chord, exu.u10_chord)[0, 1] < TOL["corr_min"]
