"""Namespaces: two graphs in one ROS domain under two namespaces at the same time do not cross.

Each is a :func:`~flexmpc_ros.ros.launch.run_graph` in its own namespace on the same domain
id (what ``flexmpc run --namespace NS --domain-id N`` does); the runs differ (MPC with a
0.5 rad step, PID with 0.3 rad) and are lockstep, so a graph that took a message, a clock tick
or a reference of the other would no longer equal its in-process simulation.
"""
from __future__ import annotations

import math
import os
import re
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")

from flexmpc_ros.analysis.runs import (  # noqa: E402
    recording_shortfall,
    response_series,
    run_metrics,
)
from flexmpc_ros.recording import topics  # noqa: E402
from flexmpc_ros.recording.reader import read_run  # noqa: E402
from flexmpc_ros.ros import launch  # noqa: E402
from flexmpc_ros.sim.closedloop import Scenario, simulate  # noqa: E402

TOL = 1e-9           # lockstep against the in-process simulation (as tests/test_ros_graph.py)
DURATION_S = 0.5
RUN_TIMEOUT_S = 240  # both graphs on a shared 2-core machine, with start-up


# ---------------------------------------------------------------------- names (no graph)
@pytest.mark.parametrize("given, want", [("", ""), ("/", ""), ("rig2", "/rig2"),
                                         ("/rig2", "/rig2"), ("/lab/rig_2", "/lab/rig_2")])
def test_namespace_canonical_form(given, want):
    assert topics.validate_namespace(given) == want


@pytest.mark.parametrize("bad", ["/rig2/", "/2rig", "/rig-2", "//rig", "/rig 2", 7])
def test_bad_namespace_is_refused_naming_it(bad):
    with pytest.raises(ValueError, match="namespace"):
        topics.validate_namespace(bad)


def test_node_topics_relative_but_clock_and_diagnostics():
    assert topics.node_topic(topics.MEASUREMENT) == "flexmpc/measurement"
    assert topics.node_topic(topics.CLOCK) == "/clock"
    assert topics.node_topic(topics.DIAGNOSTICS) == "/diagnostics"
    assert launch.namespace_arguments("") == []
    assert launch.namespace_arguments("rig2") == [
        "-r", "__ns:=/rig2", "-r", "/diagnostics:=/rig2/diagnostics",
        "-r", "/clock:=/rig2/clock"]


def test_namespace_lease_shares_the_domain_but_not_the_namespace():
    with launch.lease_domain() as whole:
        d = whole.domain_id
        with launch.lease_domain(d, namespace="/rig1"), launch.lease_domain(d, namespace="/rig2"):
            with pytest.raises(launch.LaunchError, match="namespace /rig1 of domain id"):
                launch.lease_domain(d, namespace="/rig1")


def test_run_refuses_a_bad_namespace():
    p = subprocess.run([sys.executable, "-m", "flexmpc_ros.cli", "run", "--namespace", "/a/",
                        "--duration", "0.1"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--namespace" in p.stderr


# ---------------------------------------------------------------------- two graphs
RIGS = {
    "/rig1": Scenario(controller="mpc", duration_s=DURATION_S, step_rad=0.5),
    "/rig2": Scenario(controller="pid", duration_s=DURATION_S, step_rad=0.3),
}


class _Together:
    """``run_graph``'s start hook: each graph waits, connected, until the other one is too, so
    that both are connected at the same time (each launcher checks its exact matched-endpoint
    counts, which a graph seeing the other's endpoints would not have) and both plants run at
    the same time."""

    def __init__(self, barrier: threading.Barrier):
        self.barrier = barrier

    def prepare(self, procs) -> None:
        self.barrier.wait(timeout=RUN_TIMEOUT_S)

    def __call__(self, procs) -> None:
        pass


@pytest.mark.ros
def test_two_namespaced_graphs_in_one_domain_do_not_cross(tmp_path):
    t0 = time.monotonic()
    barrier = threading.Barrier(len(RIGS))
    results: dict[str, object] = {}
    announced: dict[str, tuple[str, bool]] = {}

    def run(ns: str, sc: Scenario, domain_id: int) -> None:
        def announce(text: str) -> None:
            # said while the graph runs: every process it names is alive at that moment
            pids = [int(p) for p in re.findall(r"\(pid (\d+)\)", text)]
            announced[ns] = (text, bool(pids) and all(_alive(p) for p in pids))

        try:
            results[ns] = launch.run_graph(
                sc, mode="lockstep", bag=tmp_path / f"{ns.strip('/')}.mcap", namespace=ns,
                domain_id=domain_id, on_started=_Together(barrier), announce=announce,
                run_timeout_s=RUN_TIMEOUT_S)
        except BaseException as exc:  # noqa: BLE001 - reported below
            results[ns] = exc
            barrier.abort()

    with launch.lease_domain() as lease:  # keeps other runs off this domain while both run
        threads = [threading.Thread(target=run, args=(ns, sc, lease.domain_id))
                   for ns, sc in RIGS.items()]
        for th in threads:
            th.start()
        for th in threads:
            th.join(RUN_TIMEOUT_S)
    print(f"two namespaced graphs: {time.monotonic() - t0:.1f} s")

    for ns, sc in RIGS.items():
        res = results.get(ns)
        assert isinstance(res, launch.RunResult), f"{ns}: {res!r}"
        assert res.domain_id == lease.domain_id
        # the start announcement (flexmpc run prints it): domain, namespace, processes, nodes
        text, alive = announced[ns]
        assert alive, text
        assert f"ROS_DOMAIN_ID={lease.domain_id} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST" in text
        assert f"namespace {ns};" in text and "plant" in text and "recorder" in text, text
        assert ("controller" if sc.controller == "mpc" else "pid") in text, text
        run = read_run(res.bag)
        assert run.metadata["namespace"] == ns
        # the file holds the names of the graph, every one under its namespace
        for topic, info in run.topics.items():
            assert info.recorded_as == ns + topic, (ns, topic, info.recorded_as)
        n = sc.n_plant_steps
        assert int(res.plant_status["steps"]) == n           # the plant ran its whole run
        assert int(res.plant_status["missed_commands"]) == 0
        counts = {t: info.count for t, info in run.topics.items()}
        assert counts[topics.REFERENCE] == 1
        assert 0 < counts[topics.CLOCK] <= n and (np.diff(run.clock_ns) > 0).all()  # its own clock
        assert run.clock_ns[-1] <= DURATION_S * 1e9
        want = {topics.PLANT_STATE: n + 1, topics.MEASUREMENT: n, topics.TORQUE_COMMAND: n}
        short = {t: (counts[t], k) for t, k in want.items() if counts[t] != k}
        assert all(got < k for got, k in short.values()), (ns, short)   # nothing foreign
        if short:
            # two graphs at full lockstep speed on 2 cores: the plant's reliable writer can
            # give up samples the recorder (not in the loop) had not acknowledged; such a loss
            # must never be silent: the recorder reports it and the recording's shortfall
            # against the plant's own count shows it
            print(f"\n{ns}: recorded (got, of) {short}")
            assert run_metrics(run)["messages_lost_reported"] > 0, (ns, short)
            missing = recording_shortfall(run, res.plant_status, "lockstep")
            assert all(missing.get(t) == k - got for t, (got, k) in short.items()
                       if t in (topics.PLANT_STATE, topics.MEASUREMENT)), (ns, short, missing)
        else:
            assert recording_shortfall(run, res.plant_status, "lockstep") == {}
        names = {s["name"] for d in run.diagnostics for s in d.statuses}
        assert names and all(name.startswith(ns.lstrip("/") + "/") for name in names), names
        # lockstep: equal to its own in-process simulation at every recorded tick, so nothing
        # of the other graph came in
        ref = simulate(sc)
        s = response_series(run)
        k = np.round(s["t_ns"] / 1e6).astype(int)  # plant ticks of 1 ms from t = 0
        np.testing.assert_allclose(s["q_rad"], ref.q_rad[k], rtol=0, atol=TOL)
        np.testing.assert_allclose(s["tau_nm"], ref.tau_nm[k], rtol=0, atol=TOL)
        if topics.PLANT_STATE not in short:
            m = run_metrics(run)
            for key in ("settle_1mm_ms", "overshoot_pct", "peak_u10_mm", "max_abs_torque_nm"):
                want_v, got_v = ref.metrics[key], m[key]
                assert (got_v is None and want_v is None) or math.isclose(
                    got_v, want_v, rel_tol=TOL, abs_tol=TOL), (ns, key, got_v, want_v)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True
