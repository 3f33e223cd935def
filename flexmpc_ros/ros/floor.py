"""The middleware's floor: a bare two-process rclpy relay at 1 kHz.

What one 1 kHz hop costs on this machine with nothing of ours in it, measured the way the
graph runs: the same executor (``EventsExecutor``, via :func:`~flexmpc_ros.ros.node.run_node`),
pre-serialized JointState bytes of the measurement's layout (packed as the plant packs them),
the QoS of the measurement topic, the launcher's environment (leased domain, localhost
discovery, the Fast DDS profile) and its realtime scheduling: ``ping`` stands in for the plant
and ``pong`` for the composed observer and controller, each with that process's SCHED_FIFO
priority (where permitted) and CPU. Scheduled otherwise, the relay's round trip depends on
where the kernel puts the two processes more than on the middleware (docs/design.md, "The
realtime budget").

* ``ping``: a 1 kHz steady timer publishes a message stamped with the wall clock on
  ``floor/ping`` and takes the answers on ``floor/pong``; the round trip of each answer is
  ``now - stamp``;
* ``pong``: republishes every ``floor/ping`` message as it is, on ``floor/pong``.

:func:`measure_floor` starts both, lets them run, and returns the CPU of each (cores, from
``/proc``) and the round trip's median and p99. ``flexmpc bench --graph`` puts the graph's
figures beside these, measured in the same run.
"""
from __future__ import annotations

import json
import os
import sys
import time
from types import SimpleNamespace

import numpy as np

from ..recording import topics
from .codec import MEASUREMENT_LAYOUT, JointStateCodec

PING, PONG = "floor/ping", "floor/pong"
_NAMES = topics.MEASUREMENT_NAMES


def _node(role: str, duration_s: float, warmup_s: float, reliability: str, depth: int,
          rt_priority: int, pin: bool):
    from rclpy.clock import Clock, ClockType
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState

    from .node import FlexNode, wall_ns

    # the control path's QoS: reliable writers; readers as ``reliability`` says
    pub_profile = QoSProfile(depth=depth, reliability=ReliabilityPolicy.RELIABLE)
    profile = QoSProfile(depth=depth, reliability={
        "reliable": ReliabilityPolicy.RELIABLE,
        "best_effort": ReliabilityPolicy.BEST_EFFORT}[reliability])

    class Ping(FlexNode):
        def __init__(self):
            super().__init__("floor_ping")
            self.codec = JointStateCodec(_NAMES)
            self.pub = self.create_publisher(JointState, PING, pub_profile)
            self.sub = self.create_subscription(JointState, PONG, self._on_pong, profile,
                                                raw=True)
            self.rtt: list[int] = []
            self.t0 = time.monotonic()
            steady = Clock(clock_type=ClockType.STEADY_TIME)
            self.timer = self.create_timer(1e-3, self._tick, clock=steady)

        def _tick(self):
            el = time.monotonic() - self.t0
            if el > warmup_s + duration_s:
                self.finished = True
                return
            if self.sub.get_publisher_count() > 0:
                self.pub.publish(MEASUREMENT_LAYOUT.pack(wall_ns(), 0.1, 1e-4, 0.0, 0.0, 0.0, 0.0))

        def _on_pong(self, data: bytes):
            now = wall_ns()
            if time.monotonic() - self.t0 > warmup_s:
                self.rtt.append(now - self.codec.decode(data).stamp_ns)

        def close(self):
            rtt = np.array(self.rtt, dtype=float) / 1e3
            print(json.dumps({"n": int(rtt.size),
                              "rtt_median_us": float(np.median(rtt)) if rtt.size else None,
                              "rtt_p99_us": float(np.percentile(rtt, 99)) if rtt.size else None}),
                  flush=True)

    class Pong(FlexNode):
        def __init__(self):
            super().__init__("floor_pong")
            self.pub = self.create_publisher(JointState, PONG, pub_profile)
            self.sub = self.create_subscription(JointState, PING, self.pub.publish, profile,
                                                raw=True)

    node = Ping() if role == "ping" else Pong()
    _schedule_like_the_graph(role, rt_priority, pin)
    return node


def _schedule_like_the_graph(role: str, rt_priority: int, pin: bool) -> None:
    """Every thread of this process (those started later inherit it) as the launcher sets the
    process ``role`` stands in for: SCHED_FIFO at its priority, bound to its CPU."""
    from .launch.processes import Processes, cpu_plan, pin_cpus, set_realtime_priority
    from .launch.topology import COMPOSED

    name = "plant" if role == "ping" else COMPOSED
    me = Processes({name: SimpleNamespace(pid=os.getpid())})
    if rt_priority:
        set_realtime_priority(me, rt_priority)
    if pin:
        pin_cpus(me, cpu_plan(("plant", COMPOSED), os.sched_getaffinity(0)))


def main(argv: list[str] | None = None) -> int:
    """``python -m flexmpc_ros.ros.floor ROLE DURATION_S WARMUP_S RELIABILITY DEPTH
    RT_PRIORITY PIN``."""
    from .node import run_node

    argv = sys.argv[1:] if argv is None else argv
    role, duration_s, warmup_s, reliability, depth, rt_priority, pin = argv[:7]
    return run_node(lambda: _node(role, float(duration_s), float(warmup_s), reliability,
                                  int(depth), int(rt_priority), pin == "1"), args=["floor"])


def measure_floor(duration_s: float = 5.0, *, reliability: str = "reliable", depth: int = 10,
                  warmup_s: float = 1.0, rt_priority: int = 20, pin: bool = True,
                  python: str = sys.executable) -> dict:
    """Run the relay for ``duration_s`` (after ``warmup_s``); CPU per process and round trip.

    The writers are reliable, as the graph's; ``reliability`` is the readers' (best effort:
    the realtime control path's readers). ``rt_priority`` and ``pin`` as ``flexmpc run``'s
    (``--rt-priority``, ``--no-pin``): the scheduling of the graph it is compared with.

    Returns ``{"cpu_cores": {"ping": .., "pong": ..}, "rtt_median_us", "rtt_p99_us", "n",
    "reliability", "depth"}``.
    """
    import subprocess

    from .launch import child_env, lease_domain
    from .procstat import CpuMeter

    with lease_domain() as lease:
        env = child_env(lease.domain_id)
        args = [str(duration_s), str(warmup_s), reliability, str(depth),
                str(int(rt_priority or 0)), "1" if pin else "0"]
        pong = subprocess.Popen([python, "-m", __name__, "pong", *args], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                stdin=subprocess.DEVNULL)
        ping = subprocess.Popen([python, "-m", __name__, "ping", *args], env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                stdin=subprocess.DEVNULL)
        try:
            cpu = CpuMeter({"ping": ping.pid, "pong": pong.pid})
            t_start = time.monotonic()
            deadline = t_start + warmup_s + duration_s + 30.0
            while ping.poll() is None and time.monotonic() < deadline:
                el = time.monotonic() - t_start
                # the window: after start-up and warm-up, before the ping stops
                if warmup_s + 1.0 < el < warmup_s + duration_s:
                    cpu.sample()
                time.sleep(0.1)
            out, err = ping.communicate(timeout=10)
        finally:
            for p in (ping, pong):
                if p.poll() is None:
                    p.send_signal(2)
            for p in (ping, pong):
                try:
                    p.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
        if ping.returncode != 0 or not out.strip():
            raise RuntimeError(f"floor relay failed (status {ping.returncode}): "
                               f"{err.decode(errors='replace')[-500:]}")
    res = json.loads(out.decode().strip().splitlines()[-1])
    res.update({"cpu_cores": cpu.cores(), "reliability": reliability, "depth": depth})
    return res


if __name__ == "__main__":
    sys.exit(main())
