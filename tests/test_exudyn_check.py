"""An independent check of the plant's physics: the same mechanism in Exudyn.

Exudyn (tests/exudyn_mechanism.py) models the four-bar with geometrically exact ANCF cable
elements in absolute coordinates, revolute joints as constraints and its own implicit
generalized-alpha integrator: none of the ERLS machinery (rigid four-bar reference, elastic
coordinates relative to it, the frozen-tangent integrator) is shared. Both runs start at rest
at q = 0, undeformed; the hub torque is held over each 1 ms period; damping is the
stiffness-proportional ``beta`` only (``alpha = 0`` on both sides: Exudyn has no counterpart of
the ERLS's mass-proportional term).

Two cases: (a) 5 N m for 3 ms from rest, 1 s; (b) a large move to about 120 deg, across our
plant's switch of ERLS chart, 0.8 s. Compared: the encoder angle q (the crank's rotation at
the hub) within 1 % of the travel, and ``u10_chord`` (the follower's mid-span distance from
its chord D-C) with correlation >= 0.99 and RMS within 3 %, on a 4 / 4 / 8 mesh of ours.
The paper's 1 / 1 / 2 mesh is compared too; its deviation is printed and recorded
(``record_property``), not asserted.
"""
from __future__ import annotations

import math
import time

import exudyn_mechanism
import numpy as np
import pytest

from flexmpc_ros.model.plant import PlantEmulator
from flexmpc_ros.params import ActuatorSensorConfig, PlantParams

DT_S = 1e-3
TOL = {
    # spec (issue 11, item 4). Measured, ours 4/4/8 against Exudyn's 4/4/8: 5 N m / 3 ms
    # pulse, 1 s: q 0.53 % of the travel, correlation 0.99989, RMS +0.35 %; large move to
    # 120 deg, 0.8 s: q 0.15 %, correlation 0.9961, RMS +2.7 % (docs/exudyn_check.md)
    "q_pct_travel": 1.0,
    "corr_min": 0.99,
    "rms_rel": 0.03,
}
#: case (a): the 5 N m / 3 ms pulse of the model-accuracy study
PULSE = np.full(3, 5.0)
#: case (b), a large move, about 0 -> 120 deg: +2 N m for 175 ms, -2 N m for 188 ms, then
#: zero torque
LARGE_MOVE = np.r_[np.full(175, 2.0), np.full(188, -2.0)]


def ours(mesh: tuple[int, int, int], torque: np.ndarray, t_end_s: float):
    """Our emulator under ``torque`` (held per ms): ``(q, u10_chord)`` sampled every ms and the
    number of chart switches it made."""
    p = PlantParams(alpha=0.0, n_el_crank=mesh[0], n_el_coupler=mesh[1], n_el_follower=mesh[2])
    plant = PlantEmulator(p, ActuatorSensorConfig(tau_max_nm=float(np.max(np.abs(torque)))))
    n_steps = int(round(t_end_s / DT_S))
    q = np.empty(n_steps + 1)
    chord = np.empty(n_steps + 1)
    q[0], chord[0] = sample(plant)
    for k in range(n_steps):
        plant.step(float(torque[k]) if k < len(torque) else 0.0, DT_S)
        q[k + 1], chord[k + 1] = sample(plant)
    return q, chord, plant.n_chart_switches


def sample(plant: PlantEmulator) -> tuple[float, float]:
    """The encoder angle and ``u10_chord`` of the plant's true state now."""
    return plant.model.hub_angle(plant.x), plant.model.vibration_outputs(plant.x)[1]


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
    q, chord, n_switches = ours(mesh, torque, exu.t[-1])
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
    dev["chart_switches"] = n_switches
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


@pytest.fixture(scope="module")
def large_move_run():
    return exudyn_mechanism.simulate(exudyn_mechanism.ExudynMechanism(), LARGE_MOVE, 0.8)


def test_large_move_agrees_with_exudyn(large_move_run, record_property):
    exu = large_move_run
    # the move reaches about 120 deg and stays inside the crank's travel (163 deg)
    assert math.radians(110) < np.max(exu.q) < math.radians(160)
    assert np.min(exu.q) > -math.radians(1)
    dev = check("large_move", (4, 4, 8), LARGE_MOVE, exu, record_property, assert_it=True)
    assert dev["chart_switches"] >= 1      # the comparison covers a change of chart


def test_large_move_of_the_papers_mesh_is_reported(large_move_run, record_property):
    dev = check("large_move", (1, 1, 2), LARGE_MOVE, large_move_run, record_property,
                assert_it=False)
    assert all(math.isfinite(v) for v in dev.values())


def test_the_check_tells_a_stiffer_mechanism_apart(pulse_runs):
    """The same comparison fails for a plant 2 % stiffer (modes 1 % higher): the tolerances
    see an error in the physics of that size (measured: correlation 0.47, q 2.2 % of the
    travel)."""
    exu, _ = pulse_runs
    p = PlantParams(alpha=0.0, E=1.02 * 210e9, n_el_crank=4, n_el_coupler=4, n_el_follower=8)
    plant = PlantEmulator(p, ActuatorSensorConfig(tau_max_nm=5.0))
    out = [sample(plant)]
    for k in range(1000):
        plant.step(float(PULSE[k]) if k < len(PULSE) else 0.0, DT_S)
        out.append(sample(plant))
    q, chord = np.array(out).T
    dev = deviation(q, chord, exu.q, exu.u10_chord)
    assert dev["corr"] < TOL["corr_min"]
    assert dev["q_pct_travel"] > TOL["q_pct_travel"]
