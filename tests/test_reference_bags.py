"""The committed reference recordings (bags/, written by `flexmpc demo --bags bags`) against a
fresh in-process run of the same scenario: Table 2 and the series are pinned, so the simulation
and the graph cannot drift together unnoticed, and the README's claims against the paper hold.
"""
import math
from pathlib import Path

import numpy as np
import pytest

from flexmpc_ros.analysis.runs import response_series, run_metrics
from flexmpc_ros.recording.reader import read_run
from flexmpc_ros.sim.closedloop import Scenario, simulate
from flexmpc_ros.sim.metrics import CHORD_KEYS, CHORD_PREFIX, METRIC_KEYS, PAPER_TABLE2

BAGS = Path(__file__).resolve().parent.parent / "bags"
CASES = {  # file: (paper's row, scenario)
    "s0_mpc_1khz.mcap": ("MPC @ 1 kHz", Scenario()),
    "s0_mpc_100hz.mcap": ("MPC @ 100 Hz", Scenario(control_dt_s=0.01)),
    "s0_pid.mcap": ("PID", Scenario(controller="pid")),
}
TOL = {
    # settling and rise times are read on the 1 ms sample grid: a last-digit difference of
    # floating point (another CPU's fused multiply-add in the compiled kernels) may move a
    # crossing by one sample
    "time_ms": 1.0 + 1e-9,
    "overshoot_pct": 1e-3,
    "peak_rel": 1e-6,
    # q and u10 sample by sample, relative to the signal's peak
    "series_rel": 1e-6,
}
TIME_KEYS = ("settle_1mm_ms", "settle_0p1mm_ms", "settle_0p02mm_ms", "rise_ms")


def _close(key, got, want):
    if want is None or isinstance(want, bool):
        return got == want
    if key.removeprefix(CHORD_PREFIX) in TIME_KEYS:
        return abs(got - want) <= TOL["time_ms"]
    if key == "overshoot_pct":
        return abs(got - want) <= TOL["overshoot_pct"]
    return math.isclose(got, want, rel_tol=TOL["peak_rel"], abs_tol=1e-12)


@pytest.fixture(scope="module", params=sorted(CASES))
def case(request):
    name = request.param
    label, scenario = CASES[name]
    return label, read_run(BAGS / name), simulate(scenario)


def test_reference_recording_equals_a_fresh_run(case):
    _, run, fresh = case
    got = run_metrics(run)
    for key in METRIC_KEYS + tuple(CHORD_PREFIX + k for k in CHORD_KEYS):
        assert _close(key, got[key], fresh.metrics[key]), (key, got[key], fresh.metrics[key])
    s = response_series(run)
    for rec, new in ((s["q_rad"], fresh.q_rad), (s["u10_m"], fresh.u10_erls_m),
                     (s["u10_chord_m"], fresh.u10_chord_m)):
        assert rec.shape == new.shape
        assert np.max(np.abs(rec - new)) <= TOL["series_rel"] * np.max(np.abs(new))


def test_table2_claims_against_the_paper_hold(case):
    """README: on u10_erls both MPC rows beat the paper's in every column; the PID needs at
    least 5 times the MPC's time to settle below 0.02 mm (spec benchmarks.md)."""
    label, run, _ = case
    m = run_metrics(run)
    if label == "PID":
        mpc = run_metrics(read_run(BAGS / "s0_mpc_1khz.mcap"))
        assert m["settle_0p02mm_ms"] >= 5.0 * mpc["settle_0p02mm_ms"]
        assert m["overshoot_pct"] > 20.0               # the paper's picture: large overshoot
        return
    for key, paper in PAPER_TABLE2[label].items():
        assert m[key] is not None and m[key] <= paper, (label, key, m[key], paper)
