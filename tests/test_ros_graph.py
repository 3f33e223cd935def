"""The ROS 2 graph as processes: lockstep runs equal the in-process simulation, a realtime run
keeps its deadlines, replays reproduce recordings. Each run leases its own domain id."""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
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
from flexmpc_ros.recording.reader import iter_raw_messages, read_run  # noqa: E402
from flexmpc_ros.ros import launch  # noqa: E402
from flexmpc_ros.sim.closedloop import Scenario, simulate  # noqa: E402

pytestmark = pytest.mark.ros

TOL = {
    "metrics": 1e-9,           # lockstep metrics against the in-process simulation
    "series": 1e-9,            # q, u10_local, torque sample by sample
    "replay_command_nm": 1e-9,  # offline replay against the recorded commands
    "replay_estimate": 1e-9,
    # realtime on this shared 2-core machine: loose floors that still catch a broken loop
    # (flexmpc run's figures are in docs/performance.md, not asserted here; a 2 s run is on
    # time 0.95-0.98 on a quiet host, about 0.56 while the kernel throttles SCHED_FIFO nodes)
    "realtime_on_time_min": 0.4,
    "realtime_latency_median_max_us": 5000.0,
}
DURATION_S = 0.5


def _compare_metrics(got: dict, want: dict) -> None:
    for key, ref in want.items():
        v = got[key]
        if ref is None or isinstance(ref, bool):
            assert v == ref, (key, v, ref)
        else:
            assert math.isclose(v, ref, rel_tol=TOL["metrics"], abs_tol=TOL["metrics"]), (
                key, v, ref)


def _run(tmp_path_factory, scenario, mode="lockstep", **kw):
    d = tmp_path_factory.mktemp(f"{scenario.controller}_{mode}")
    res = launch.run_graph(scenario, mode=mode, bag=d / "run.mcap", **kw)
    return res, read_run(res.bag)


@pytest.fixture(scope="module")
def lockstep_mpc(tmp_path_factory):
    sc = Scenario(controller="mpc", duration_s=DURATION_S)
    res, run = _run(tmp_path_factory, sc)
    return sc, res, run


def test_lockstep_mpc_topics_and_counts(lockstep_mpc):
    sc, res, run = lockstep_mpc
    n = sc.n_plant_steps
    counts = {t: info.count for t, info in run.topics.items()}
    assert counts[topics.MEASUREMENT] == n
    assert counts[topics.STATE_ESTIMATE] == n
    assert counts[topics.TORQUE_COMMAND] == n
    assert topics.APPLIED_COMMAND not in counts        # the applied command is in plant_state
    assert counts[topics.PLANT_STATE] == n + 1          # the final state too
    assert np.isfinite(run.joint(topics.APPLIED_COMMAND).effort[:n, 0]).all()
    assert counts[topics.CLOCK] == n
    assert counts[topics.REFERENCE] == 1
    assert counts[topics.DIAGNOSTICS] > 0
    assert not run.truncated and run.decode_errors == 0
    assert run.metadata["mode"] == "lockstep" and run.metadata["controller"] == "mpc"
    # rosbag2's times, all simulated: sent (publish_time) before received (log_time), and
    # the plant's statuses stamped with simulated time like the data
    assert run.time_base == "simulated"
    for js in run.joints.values():
        assert np.all(js.publish_time_ns <= js.log_time_ns), js.topic
    t_end = int(round(sc.duration_s * 1e9))
    assert run.end_time_ns <= t_end
    plant_diag = [d for d in run.diagnostics if d.statuses[0]["name"] == "plant"]
    assert plant_diag and all(0 <= d.stamp_ns <= t_end for d in plant_diag)
    # every command answers the measurement with its stamp
    np.testing.assert_array_equal(np.sort(run.joint(topics.TORQUE_COMMAND).stamp_ns),
                                  np.sort(run.joint(topics.MEASUREMENT).stamp_ns))
    # the plant neither missed nor refused anything
    plant = res.plant_status
    assert int(plant["missed_commands"]) == 0 and int(plant["steps"]) == n
    assert all(int(v) == 0 for k, v in plant.items() if k.startswith("refused_"))
    assert set(res.exit_codes.values()) == {0}


def test_lockstep_mpc_equals_inprocess(lockstep_mpc):
    sc, _res, run = lockstep_mpc
    ref = simulate(sc)
    _compare_metrics(run_metrics(run), ref.metrics)
    s = response_series(run)
    np.testing.assert_allclose(s["q_rad"], ref.q_rad, rtol=0, atol=TOL["series"])
    np.testing.assert_allclose(s["u10_m"], ref.u10_erls_m, rtol=0, atol=TOL["series"])
    np.testing.assert_allclose(s["tau_nm"], ref.tau_nm, rtol=0, atol=TOL["series"])
    cmd = run.joint(topics.TORQUE_COMMAND)
    o = np.argsort(cmd.stamp_ns)
    np.testing.assert_allclose(cmd.effort[o, 0], ref.tau_cmd_nm, rtol=0, atol=TOL["series"])


def test_lockstep_pid_and_mpc_100hz_equal_inprocess(tmp_path_factory):
    for sc in (Scenario(controller="pid", duration_s=DURATION_S),
               Scenario(controller="mpc", duration_s=DURATION_S, control_dt_s=0.01)):
        res, run = _run(tmp_path_factory, sc)
        ref = simulate(sc)
        _compare_metrics(run_metrics(run), ref.metrics)
        counts = {t: info.count for t, info in run.topics.items()}
        assert counts[topics.MEASUREMENT] == sc.n_plant_steps // sc.ticks_per_control
        assert counts[topics.PLANT_STATE] == sc.n_plant_steps + 1
        s = response_series(run)
        np.testing.assert_allclose(s["q_rad"], ref.q_rad, rtol=0, atol=TOL["series"])


def test_realtime_mpc_keeps_deadlines(tmp_path_factory, realtime_host):
    sc = Scenario(controller="mpc", duration_s=2.0)
    res, run = _run(tmp_path_factory, sc, mode="realtime", rt_priority=20)  # as flexmpc run
    m = run_metrics(run)
    counts = {t: info.count for t, info in run.topics.items()}
    assert len(run.joint(topics.APPLIED_COMMAND)) == counts[topics.PLANT_STATE] == sc.n_plant_steps
    # the run starts once the loop is closed: before tick 0 the plant published its resting
    # measurement each period (plant_node, first_command_s), and tick 0 applies a command
    n_pre = int(res.plant_status["prerun_periods"])
    st_meas = run.joint(topics.MEASUREMENT).stamp_ns
    assert counts[topics.MEASUREMENT] == sc.n_plant_steps + n_pre
    assert np.sum(st_meas < run.joint(topics.PLANT_STATE).stamp_ns.min()) == n_pre
    assert m["startup_ticks_without_command"] == 0, m
    assert m["messages_lost"] == 0
    assert m["on_time_fraction"] >= TOL["realtime_on_time_min"], m
    assert m["latency_median_us"] <= TOL["realtime_latency_median_max_us"], m
    assert m["stable"]
    # the stamps are the plant's wall-clock ticks
    st = run.joint(topics.MEASUREMENT).stamp_ns
    assert abs(st[0] * 1e-9 - time.time()) < 600
    # the plant's own measurement-to-command latency, once per command (applied_command velocity)
    ap = run.joint(topics.APPLIED_COMMAND)
    o = np.argsort(ap.stamp_ns)
    age_ticks = np.round(ap.position[o, 0] / 1e-3)
    lat = ap.velocity[o, 0]
    ok = np.isfinite(age_ticks) & np.isfinite(lat)
    answered_tick = (np.arange(len(ap)) - age_ticks)[ok]   # a new command: a new answered tick
    new = np.r_[True, np.diff(answered_tick) != 0]
    plant_lat_us = lat[ok][new] * 1e6
    assert plant_lat_us.size > 0.8 * sc.n_plant_steps and np.all(plant_lat_us > 0)
    print(f"\nplant-side latency median {np.median(plant_lat_us):.0f} us, p99 "
          f"{np.percentile(plant_lat_us, 99):.0f} us")
    print(f"\nrealtime 2 s: on time {m['on_time_fraction']:.4f}, latency median "
          f"{m['latency_median_us']:.0f} us, p99 {m['latency_p99_us']:.0f} us, late "
          f"{m['late_commands']}, lost {m['messages_lost']}, tick gaps {m['plant_tick_gaps']}")


def test_offline_replay_reproduces_the_recorded_run(lockstep_mpc, tmp_path):
    from flexmpc_ros.analysis.replay import replay_offline

    _sc, res, run = lockstep_mpc
    out = replay_offline(res.bag, "mpc", tmp_path / "replayed.mcap")
    assert out["measurements"] == len(run.joint(topics.MEASUREMENT))
    assert out["compared_commands"] == out["measurements"]
    assert out["max_abs_diff_command_nm"] <= TOL["replay_command_nm"]
    assert out["max_abs_diff_estimate"] <= TOL["replay_estimate"]
    rep = read_run(tmp_path / "replayed.mcap")
    assert rep.topics["/flexmpc/replay/torque_command"].count == out["measurements"]
    assert rep.topics[topics.MEASUREMENT].count == run.topics[topics.MEASUREMENT].count
    assert rep.metadata["replay_through"] == "mpc"
    obs = replay_offline(res.bag, "observer", tmp_path / "obs.mcap")
    assert obs["max_abs_diff_estimate"] <= TOL["replay_estimate"]
    assert "/flexmpc/replay/torque_command" not in obs["outputs"]


def test_online_replay_is_recorded_again(lockstep_mpc, tmp_path):
    """flexmpc replay publishes the raw messages; a recorder on the same domain gets them all."""
    _sc, res, _run = lockstep_mpc
    with launch.lease_domain() as lease:
        env = launch.child_env(lease.domain_id)
        bag = tmp_path / "again.mcap"
        replayed = [topics.MEASUREMENT, topics.TORQUE_COMMAND]
        rec = subprocess.Popen(
            [sys.executable, "-m", "flexmpc_ros.ros.recorder_node", "--ros-args",
             "-p", f"path:={bag}", "-p", f"topics:={','.join(replayed)}"],
            env=env, stderr=subprocess.PIPE, start_new_session=True)
        try:
            cli = subprocess.run(
                [sys.executable, "-m", "flexmpc_ros.cli", "replay", res.bag, "--rate", "4",
                 "--topics", *replayed, "--wait-for-subscribers", "20", "--delay", "0.5",
                 "--json"],
                env=env, capture_output=True, text=True, timeout=60)
            assert cli.returncode == 0, cli.stderr
            import json

            summary = json.loads(cli.stdout)
            assert summary["messages"] == 2 * DURATION_S * 1000
            # a 0.5 s recording at rate 4 plays in about 0.125 s
            assert summary["wall_s"] < 0.125 + 0.5
            time.sleep(0.5)
        finally:
            os.killpg(rec.pid, signal.SIGINT)
            _, err = rec.communicate(timeout=20)
        assert rec.returncode == 0, err.decode()
    orig = {(m.topic, m.data) for m in iter_raw_messages(res.bag, replayed)}
    again = {(m.topic, m.data) for m in iter_raw_messages(bag)}
    assert again == orig


def test_two_runs_at_once_do_not_see_each_other(tmp_path):
    """Each run leases its own domain (localhost discovery): both equal the in-process loop."""
    import threading

    sc = [Scenario(controller="pid", duration_s=0.3),
          Scenario(controller="pid", duration_s=0.3, step_rad=0.3)]
    out: dict[int, object] = {}

    def go(i):
        try:
            out[i] = launch.run_graph(sc[i], mode="lockstep", bag=tmp_path / f"run{i}.mcap")
        except Exception as exc:  # noqa: BLE001 - reported below
            out[i] = exc

    threads = [threading.Thread(target=go, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=300)
    for i in range(2):
        assert isinstance(out[i], launch.RunResult), out[i]
    assert out[0].domain_id != out[1].domain_id
    for i in range(2):
        run = read_run(out[i].bag)
        n = run.topics[topics.MEASUREMENT].count
        assert n <= sc[i].n_plant_steps                                  # no foreign messages
        assert run.topics[topics.REFERENCE].count == 1
        assert run.joint(topics.REFERENCE).position[0, 0] == pytest.approx(sc[i].q_ref_rad)
        missing = recording_shortfall(run, out[i].plant_status, "lockstep")
        if n == sc[i].n_plant_steps and not missing:
            _compare_metrics(run_metrics(run), simulate(sc[i]).metrics)
        else:
            # two graphs at full lockstep speed on 2 cores: the plant's reliable writer can
            # give up samples the recorder had not acknowledged; never silently
            print(f"\nrun {i}: recorder took {n} of {sc[i].n_plant_steps} measurements")
            assert run_metrics(run)["messages_lost_reported"] > 0, run_metrics(run)
            assert missing.get(topics.MEASUREMENT, 0) == sc[i].n_plant_steps - n, missing
