"""Faults on a live graph: recorder stops and kills, unwritable files, start failures, garbage
commands at the plant, a lockstep controller that never answers, the realtime watchdog."""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from sensor_msgs.msg import JointState  # noqa: E402

from flexmpc_ros.recording import topics  # noqa: E402
from flexmpc_ros.recording.reader import read_run  # noqa: E402
from flexmpc_ros.ros import launch  # noqa: E402
from flexmpc_ros.ros.codec import JointStateCodec, decode_joint_state  # noqa: E402
from flexmpc_ros.ros.qos import qos  # noqa: E402

pytestmark = pytest.mark.ros

TOL = {
    "kill_loss_s": 0.2,       # a SIGKILLed recorder loses at most this much (flush 0.1 s)
    "wait_s": 30.0,           # how long a test waits for a process or a message
    "watchdog_slack_ticks": 3,  # ticks after the watchdog time until zero torque
}
PY = sys.executable


class LiveGraph:
    """A leased domain, node processes and an rclpy node of the test on it."""

    def __init__(self):
        self.lease = launch.lease_domain()
        self.env = launch.child_env(self.lease.domain_id)
        self.procs: list[subprocess.Popen] = []
        with launch.discovery_env("localhost"):
            self.ctx = rclpy.Context()
            rclpy.init(context=self.ctx, domain_id=self.lease.domain_id,
                       signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        from rclpy.experimental import EventsExecutor

        self.node = rclpy.create_node("test_driver", context=self.ctx,
                                      start_parameter_services=False)
        self.ex = EventsExecutor(context=self.ctx)
        self.ex.add_node(self.node)

    def start(self, module: str, *params: str) -> subprocess.Popen:
        argv = [PY, "-m", f"flexmpc_ros.ros.{module}", "--ros-args"]
        for p in params:
            argv += ["-p", p]
        p = subprocess.Popen(argv, env=self.env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, start_new_session=True)
        self.procs.append(p)
        return p

    def spin_until(self, cond, timeout_s=TOL["wait_s"]) -> bool:
        t0 = time.monotonic()
        while not cond():
            if time.monotonic() - t0 > timeout_s:
                return False
            self.ex.spin_once(timeout_sec=0.01)
        return True

    def spin(self, s: float) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < s:
            self.ex.spin_once(timeout_sec=0.01)

    def trigger_plant(self, status, expected: dict[str, int], publishers=()) -> None:
        """Call /plant/start once the plant reports the expected matched endpoints and the
        test's own publishers have matched their subscribers (both sides, no start race)."""
        from std_srvs.srv import Trigger

        def matched():
            st = status()
            return all(st.get(f"matched {k}") == str(v) for k, v in expected.items()) and all(
                p.get_subscription_count() > 0 for p in publishers)

        assert self.spin_until(matched), f"plant endpoints not matched: {status()}"
        client = self.node.create_client(Trigger, "/plant/start")
        assert self.spin_until(client.service_is_ready)
        fut = client.call_async(Trigger.Request())
        assert self.spin_until(fut.done) and fut.result().success, fut.result()

    @staticmethod
    def stop(p: subprocess.Popen, sig=signal.SIGINT, timeout_s=TOL["wait_s"]) -> int:
        if p.poll() is None:
            os.killpg(p.pid, sig)
        try:
            p.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        return p.returncode

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                self.stop(p, signal.SIGTERM, 5.0)
        self.ex.remove_node(self.node)
        self.ex.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)
        self.lease.release()


@pytest.fixture
def graph():
    g = LiveGraph()
    yield g
    g.close()


# ---------------------------------------------------------------------- recorder
def _publish_measurements(graph, rec_proc, n: int, period_s=0.001):
    """Publish n measurements at 1 kHz once the recorder is matched; returns the publish times."""
    pub = graph.node.create_publisher(JointState, topics.MEASUREMENT, qos(topics.MEASUREMENT))
    from diagnostic_msgs.msg import DiagnosticArray

    ready = {"ok": False}

    def on_diag(msg):
        for st in msg.status:
            vals = {kv.key: kv.value for kv in st.values}
            if st.name == "recorder" and vals.get(f"matched sub {topics.MEASUREMENT}") == "1":
                ready["ok"] = True

    graph.node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, on_diag, 100)
    assert graph.spin_until(lambda: ready["ok"] or rec_proc.poll() is not None)
    assert rec_proc.poll() is None, rec_proc.stderr.read().decode()
    c = JointStateCodec(topics.MEASUREMENT_NAMES)
    t0 = time.perf_counter()
    sent = []
    for k in range(n):
        pub.publish(c.encode(k * 1_000_000, [float(k), 0.0, 0.0]))
        sent.append(time.perf_counter())
        while time.perf_counter() < t0 + (k + 1) * period_s:
            pass
    return sent


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_recorder_stop_signal_gives_a_complete_file(graph, tmp_path, sig):
    bag = tmp_path / "rec.mcap"
    rec = graph.start("recorder_node", f"path:={bag}", 'run_metadata:=\'{"mode": "test"}\'')
    n = 1500
    t_sent_ns = time.time_ns()
    _publish_measurements(graph, rec, n)
    assert graph.stop(rec, sig) == 0, rec.stderr.read().decode()
    run = read_run(bag)
    assert not run.truncated
    m = run.joint(topics.MEASUREMENT)
    np.testing.assert_array_equal(m.position[:, 0], np.arange(n))      # nothing lost
    # rosbag2's times on the wall clock: publish_time = the DDS send time (after the start of
    # the publishing, not the stamps k ms), log_time = the receipt, not before the send
    assert run.time_base == "wall"
    assert np.all(m.publish_time_ns >= t_sent_ns) and np.all(m.publish_time_ns <= m.log_time_ns)
    assert np.all(np.diff(m.publish_time_ns) > 0)                        # one send after another
    assert run.metadata == {"mode": "test"}
    assert topics.MEASUREMENT in run.topics                                   # no empty channels
    assert all(info.count > 0 for info in run.topics.values())
    last = [s for s in run.diagnostics if any(st["name"] == "recorder" for st in s.statuses)]
    assert last and last[-1].statuses[0]["values"]["messages_lost"] == "0"


def test_recorder_sigkill_loses_at_most_the_last_flush(graph, tmp_path):
    bag = tmp_path / "killed.mcap"
    rec = graph.start("recorder_node", f"path:={bag}", "flush_period_s:=0.1")
    n = 1500
    sent = _publish_measurements(graph, rec, n)
    graph.stop(rec, signal.SIGKILL)
    run = read_run(bag)
    assert run.truncated
    got = run.joint(topics.MEASUREMENT).position[:, 0].astype(int)
    assert got.size > 0
    np.testing.assert_array_equal(got, np.arange(got.size))  # a prefix, in order
    lost_s = sent[-1] - sent[got.size - 1]
    print(f"\nSIGKILL: {n - got.size} of {n} messages lost ({lost_s:.3f} s of publishing)")
    assert lost_s <= TOL["kill_loss_s"]


def test_recorder_unwritable_path_exits_nonzero_with_the_reason(graph, tmp_path):
    target = tmp_path / "ro"
    target.mkdir()
    target.chmod(0o500)
    try:
        if os.access(target, os.W_OK):  # running as root: use a path under a file instead
            (tmp_path / "file").write_text("x")
            path = tmp_path / "file" / "rec.mcap"
        else:
            path = target / "rec.mcap"
        rec = graph.start("recorder_node", f"path:={path}")
        rec.wait(timeout=TOL["wait_s"])
        err = rec.stderr.read().decode()
        assert rec.returncode == 1
        assert "cannot start" in err and str(path.parent) in err
    finally:
        target.chmod(0o700)


def test_run_reports_a_node_that_fails_to_start(tmp_path):
    cli = subprocess.run(
        [PY, "-m", "flexmpc_ros.cli", "run", "--controller", "pid", "--duration", "0.2",
         "--bag", str(tmp_path / "x.mcap"), "--param", "plant:on_missing_command=explode"],
        capture_output=True, text=True, timeout=120)
    assert cli.returncode == 1
    assert "plant exited with status 1" in cli.stderr
    assert "on_missing_command" in cli.stderr and "explode" in cli.stderr
    # and the bad-argument path is status 2 with a one-line message
    cli = subprocess.run([PY, "-m", "flexmpc_ros.cli", "run", "--param", "plant:nope=1"],
                         capture_output=True, text=True, timeout=60)
    assert cli.returncode == 2 and "no parameter 'nope'" in cli.stderr
    assert len(cli.stderr.strip().splitlines()) == 1


# ---------------------------------------------------------------------- plant
class FakeController:
    """Answers each measurement with a scripted list of raw commands."""

    def __init__(self, graph, script, mode="lockstep"):
        self.codec = JointStateCodec(topics.COMMAND_NAMES)
        self.meas = JointStateCodec(topics.MEASUREMENT_NAMES)
        self.pub = graph.node.create_publisher(JointState, topics.TORQUE_COMMAND,
                                               qos(topics.TORQUE_COMMAND))
        self.script = script
        self.k = 0
        self.applied: list[tuple[int, float, float]] = []
        self.status: dict = {}
        graph.node.create_subscription(JointState, topics.MEASUREMENT, self.on_meas,
                                       qos(topics.MEASUREMENT, mode=mode, control_reader=True),
                                       raw=True)
        graph.node.create_subscription(JointState, topics.PLANT_STATE, self.on_state,
                                       qos(topics.PLANT_STATE, depth=10000), raw=True)
        from diagnostic_msgs.msg import DiagnosticArray

        graph.node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, self.on_diag, 100)

    def start_plant(self, graph) -> None:
        graph.trigger_plant(lambda: self.status, {f"pub {topics.PLANT_STATE}": 1,
                                                  f"pub {topics.MEASUREMENT}": 1,
                                                  f"sub {topics.TORQUE_COMMAND}": 1}, [self.pub])

    def wait_done(self, graph, n_applied: int) -> None:
        """Take what is still queued: the plant's last status and all applied commands."""
        assert graph.spin_until(lambda: self.status.get("state") in ("finished", "fault")
                                and len(self.applied) >= n_applied), (
            len(self.applied), self.status.get("state"))

    def on_meas(self, data):
        stamp = self.meas.decode(data).stamp_ns
        for msg in self.script(self.k, stamp, self.codec):
            self.pub.publish(msg)
        self.k += 1

    def on_state(self, data):
        """The command the plant applies from this tick (plant_state's last joint)."""
        d = decode_joint_state(data)
        if d.names[-1] != topics.COMMAND_JOINT:
            raise AssertionError(f"plant_state ends with {d.names[-1]!r}, not the command")
        if math.isfinite(d.effort[-1]):          # not the final state (no period after it)
            self.applied.append((d.stamp_ns, float(d.effort[-1]), float(d.position[-1])))

    def on_diag(self, msg):
        for st in msg.status:
            if st.name == "plant":
                self.status = {kv.key: kv.value for kv in st.values}


def test_plant_refuses_garbage_and_clamps(graph):
    n = 40

    def script(k, stamp, c):
        bad_names = JointStateCodec(("elbow",))
        # a stamp between two published ones (from the second measurement on)
        unknown = [c.encode(stamp - 7, None, None, [1.0])] if k else []
        return unknown + [
            c.encode(stamp, None, None, [math.nan]),               # non-finite
            c.encode(stamp, None, None, []),                       # wrong size
            bad_names.encode(stamp, None, None, [1.0]),            # wrong joint name
            c.encode(stamp + 1_000_000, None, None, [1.0]),        # future stamp
            b"\x00\x01\x00\x00\x01",                               # malformed
            c.encode(stamp, None, None, [100.0]),                  # valid, beyond the limit
        ]

    fake = FakeController(graph, script)
    plant = graph.start("plant_node", "mode:=lockstep", f"duration_s:={n / 1000}",
                        "command_timeout_s:=5.0", "start:=trigger")
    fake.start_plant(graph)
    assert graph.spin_until(lambda: plant.poll() is not None), "plant did not finish"
    assert plant.returncode == 0, plant.stderr.read().decode()
    fake.wait_done(graph, n)
    st = fake.status
    assert st["state"] == "finished" and int(st["steps"]) == n
    for reason in ("non_finite", "wrong_size", "wrong_name", "future", "malformed"):
        assert int(st[f"refused_{reason}"]) == n, (reason, st)
    assert int(st["refused_unknown_stamp"]) == n - 1
    assert int(st["commands_accepted"]) == n and int(st["clamped_commands"]) == n
    assert int(st["missed_commands"]) == 0
    taus = np.array([a[1] for a in fake.applied])
    assert taus.size == n and np.all(taus == 5.0)  # clamped to tau_max, never beyond


def test_lockstep_plant_counts_a_silent_controller_as_misses(graph):
    n = 8
    answered = set(range(0, n, 2))  # answer every other measurement only

    def script(k, stamp, c):
        return [c.encode(stamp, None, None, [1.0])] if k in answered else []

    fake = FakeController(graph, script)
    plant = graph.start("plant_node", "mode:=lockstep", f"duration_s:={n / 1000}",
                        "command_timeout_s:=0.2", "on_missing_command:=zero", "start:=trigger")
    fake.start_plant(graph)
    assert graph.spin_until(lambda: plant.poll() is not None)
    assert plant.returncode == 0, plant.stderr.read().decode()
    fake.wait_done(graph, n)
    assert int(fake.status["missed_commands"]) == n - len(answered)
    taus = [a[1] for a in sorted(fake.applied)]
    assert taus == [1.0 if k in answered else 0.0 for k in range(n)]


def test_realtime_watchdog_applies_zero_torque(graph):
    n_ticks, stop_at = 600, 200
    watchdog_s = 0.01

    def script(k, stamp, c):
        return [c.encode(stamp, None, None, [0.05])] if k < stop_at else []

    fake = FakeController(graph, script, mode="realtime")
    plant = graph.start("plant_node", "mode:=realtime", f"duration_s:={n_ticks / 1000}",
                        f"watchdog_s:={watchdog_s}", "on_missing_command:=zero",
                        "start:=trigger")
    fake.start_plant(graph)
    assert graph.spin_until(lambda: plant.poll() is not None)
    assert plant.returncode == 0, plant.stderr.read().decode()
    fake.wait_done(graph, n_ticks)
    applied = sorted(fake.applied)
    taus = np.array([a[1] for a in applied])
    ages = np.array([a[2] for a in applied])
    assert taus.size == n_ticks
    assert np.any(taus == 0.05)
    # once the newest command is older than the watchdog time, zero torque, to the end
    over = np.flatnonzero(ages > watchdog_s + 1e-9)
    assert over.size and np.all(taus[over] == 0.0)
    first_zero = over[0]
    assert np.all(taus[first_zero:] == 0.0)
    last_cmd = np.flatnonzero(taus == 0.05)[-1]
    answered_tick = last_cmd - int(round(ages[last_cmd] / 1e-3))  # its measurement's tick
    assert first_zero - answered_tick <= watchdog_s * 1000 + TOL["watchdog_slack_ticks"]
    assert int(fake.status["watchdog_periods"]) >= n_ticks - first_zero - 1
