"""The graph benchmark's parts on a live graph: the middleware floor relay and the budget
report (figures are the benchmark's business; these check that they are measured)."""
from __future__ import annotations

import math

import pytest

pytest.importorskip("rclpy")

from flexmpc_ros.ros import graphbench  # noqa: E402
from flexmpc_ros.ros.floor import measure_floor  # noqa: E402

pytestmark = pytest.mark.ros


def test_floor_relay_measures_cpu_and_round_trip():
    res = measure_floor(1.5, reliability="best_effort", warmup_s=0.5)
    assert res["n"] > 1000                         # about one answer per 1 ms period
    assert 0 < res["rtt_median_us"] <= res["rtt_p99_us"] < 1e5
    assert set(res["cpu_cores"]) == {"ping", "pong"}
    assert all(0 < v < 2 for v in res["cpu_cores"].values())


def test_graph_budget_reports_every_figure_beside_the_floor():
    out = graphbench.graph_budget(1.5, floor_s=1.0, log=lambda _msg: None)
    assert set(out["cpu_cores"]) == {"plant", "observer_controller", "recorder"}
    assert math.isclose(out["graph_cpu_cores"], sum(out["cpu_cores"].values()))
    assert out["latency_ratio_to_floor"] == pytest.approx(
        out["latency_median_us"] / out["floor"]["rtt_median_us"])
    assert out["messages_lost"] is not None and out["lockstep_steps_per_wall_s"] > 0
    assert {"observer", "controller"} <= set(out["node_step_times_us"])
    assert set(out["targets"]) == set(graphbench.TARGETS) | {"on_time_fraction"}
    assert all(isinstance(t["met"], bool) for t in out["targets"].values())


def test_busy_load_starts_and_stops_its_processes():
    with graphbench.busy_load(2) as procs:
        assert all(p.poll() is None for p in procs)
    assert all(p.poll() is not None for p in procs)


def test_the_ratios_floor_is_the_mean_of_the_floors_on_both_sides_of_the_graph():
    before = {"rtt_median_us": 200.0, "rtt_p99_us": 300.0, "n": 5000,
              "cpu_cores": {"ping": 0.2, "pong": 0.1}, "reliability": "best_effort", "depth": 10}
    after = dict(before, rtt_median_us=260.0, rtt_p99_us=340.0, n=4990,
                 cpu_cores={"ping": 0.24, "pong": 0.12})
    f = graphbench.bracketing_floor(before, after)
    assert f["rtt_median_us"] == pytest.approx(230.0)
    assert f["rtt_p99_us"] == pytest.approx(320.0)
    assert f["cpu_cores"] == pytest.approx({"ping": 0.22, "pong": 0.11})
    assert f["n"] == 9990 and f["before"] is before and f["after"] is after
