"""Fault injection into a running graph (``flexmpc run --inject CASE[@T_S]``) and its report.

A :class:`FaultInjector` is given to :func:`flexmpc_ros.ros.launcher.run_graph` as
``on_started``; it gets the :class:`~flexmpc_ros.ros.launcher.ProcessSet` right after the plant
started and runs its faults in order, each at its time after the start (wall clock), blocking
the launcher's run loop meanwhile (so a killed node is replaced before the launcher looks):

- ``kill-controller`` / ``kill-observer``: SIGKILL to the node's process group; after
  ``down_s`` the same command line (same parameter file) is started again, at normal
  priority, and given its SCHED_FIFO priority once it reports on ``/diagnostics``;
- ``stop-controller-200ms``: SIGSTOP to the controller, SIGCONT 200 ms later;
- ``garbage-commands``: for ``down_s``, invalid commands on ``/flexmpc/torque_command`` at
  1 kHz (non-finite, wrong size, wrong joint name, malformed CDR), beside the controller's;
- ``garbage-measurements``: the same on ``/flexmpc/measurement`` beside the plant's (wrong
  size, wrong names, malformed CDR, and a NaN measurement stamped 1 s in the past);
- ``garbage-references``: for ``down_s``, invalid references on ``/flexmpc/reference`` at
  100 Hz (NaN, infinite, wrong name, two positions);
- ``sensor-nan``: the plant's ``sensor_fault`` parameter set to ``nan_both`` for ``down_s``
  (its measurements read NaN: a sensor dropout), through its parameter service;
- ``solver-trouble``: the controller's ``mpc.max_iter`` set to 1, ``mpc.warm_start`` to
  false and ``mpc.eps_abs``, ``mpc.eps_rel`` to 1e-15 and 0 for ``down_s`` (every QP stops
  unsolved: "maximum iterations reached"), then back (the iteration limit alone would not do:
  at rest the warm start, or even the cold start, is within the usual tolerances);
- ``bad-parameters``: invalid run-time changes sent to the controller's parameter service one
  by one (a negative weight, a horizon, the mode, a non-finite limit, a wrong type, a soft
  limit with min > max): each must be refused with a reason, and the run goes on;
- ``kill-plant`` (programmatic only: the run then fails): SIGKILL to the plant, then the CPU
  use of the observer and controller over ``cpu_window_s`` is measured from
  ``/proc/<pid>/stat`` and their ``/diagnostics`` statuses are kept.

:func:`fault_report` turns a recording and the injector's events into figures (periods with
zero torque, maximum command age, recovery time, torque step at the resumption, diagnostics
counts and levels); :func:`format_report` prints them.
"""
from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..recording import topics as T

#: cases of ``flexmpc run --inject``
CLI_CASES = ("kill-controller", "kill-observer", "stop-controller-200ms", "garbage-commands",
             "garbage-measurements", "garbage-references", "sensor-nan", "solver-trouble",
             "bad-parameters", "retune", "disk-full")
CASES = CLI_CASES + ("kill-plant",)
CASE_NODE = {"kill-controller": "controller", "kill-observer": "observer",
             "stop-controller-200ms": "controller", "garbage-commands": None,
             "garbage-measurements": None, "garbage-references": None,
             "sensor-nan": "plant", "solver-trouble": "controller", "bad-parameters": "controller",
             "retune": "controller", "disk-full": "recorder", "kill-plant": "plant"}
#: ``bad-parameters``: invalid changes of the MPC controller, each set (atomically) on its own
BAD_PARAMETERS = ({"mpc.w_u10": -1.0}, {"mpc.hc": 80}, {"mpc.hp": 10}, {"mode": "lockstep"},
                  {"mpc.dtau_max_nm": math.nan}, {"mpc.w_q": "heavy"}, {"stale_after_s": -0.1},
                  {"mpc.q_min_rad": 1.0, "mpc.q_max_rad": 0.5})
#: ``retune``: a valid run-time change of the MPC's limits, then a reference step to show it
RETUNE = {"mpc.tau_max_nm": 1.0, "mpc.dtau_max_nm": 0.25}
RETUNE_STEP_RAD = 0.2
#: ``disk-full``: what the recording may still grow by (RLIMIT_FSIZE of the recorder process)
DISK_FULL_MARGIN_BYTES = 64 * 1024
#: the garbage cases: topic, and the subscriptions the garbage publisher must have matched
GARBAGE_TOPICS = {"garbage-commands": T.TORQUE_COMMAND, "garbage-measurements": T.MEASUREMENT,
                  "garbage-references": T.REFERENCE}
#: the parameter cases: node, {parameter: value during the fault}
PARAMETER_FAULTS = {"sensor-nan": ("plant", {"sensor_fault": "nan_both"}),
                    "solver-trouble": ("controller", {"mpc.max_iter": 1,
                                                      "mpc.warm_start": False,
                                                      "mpc.eps_abs": 1e-15, "mpc.eps_rel": 0.0})}
#: ``--inject`` durations other than 0.5 s
DEFAULT_DOWN_S = {"stop-controller-200ms": 0.2, "sensor-nan": 0.2, "solver-trouble": 0.3,
                  "retune": 1.0, "bad-parameters": 0.0, "disk-full": 0.0}
#: counters (node, /diagnostics key) whose change over a fault's window its report gives
CASE_COUNTERS = {
    "garbage-commands": (),
    "garbage-measurements": (("observer", "refused_measurements"),
                             ("observer", "dropped_out_of_order"), ("pid", "invalid_inputs")),
    "garbage-references": (("controller", "refused_references"), ("pid", "refused_references")),
    "sensor-nan": (("plant", "sensor_fault_measurements"), ("observer", "invalid_measurements"),
                   ("pid", "held_outputs")),
    "solver-trouble": (("controller", "fallbacks"),),
}
OK, WARN, ERROR = 0, 1, 2


@dataclass(frozen=True)
class Fault:
    """One fault of a run.

    Attributes
    ----------
    case : str
        One of :data:`CASES`.
    at_s : float
        Wall time after the plant's start [s].
    down_s : float
        Kill cases: time until the node is started again; garbage: how long garbage is sent;
        SIGSTOP: how long the controller is stopped [s].
    """

    case: str = field(metadata={"doc": "fault case", "unit": ""})
    at_s: float = field(default=1.0, metadata={"doc": "time after the start", "unit": "s",
                                               "min": 0.0, "max": 3600.0})
    down_s: float = field(default=0.5, metadata={"doc": "fault duration", "unit": "s",
                                                 "min": 0.0, "max": 60.0})

    def __post_init__(self):
        if self.case not in CASES:
            raise ValueError(f"fault case must be one of {CASES}, got {self.case!r}")
        for name in ("at_s", "down_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= 3600.0):
                raise ValueError(f"Fault.{name} must be a finite time in 0..3600 s, got {v!r}")


def parse_inject(text: str, duration_s: float | None = None) -> Fault:
    """``CASE[@T_S]`` (``--inject``) as a :class:`Fault` (default time: a quarter of the run).

    Raises
    ------
    ValueError
        Naming the cases, or the time expected.
    """
    case, sep, at = str(text).partition("@")
    case = case.strip()
    if case not in CLI_CASES:
        raise ValueError(f"--inject expects CASE[@T_S] with CASE one of {', '.join(CLI_CASES)}, "
                         f"got {text!r}")
    if sep:
        try:
            t = float(at)
        except ValueError:
            raise ValueError(f"--inject: expected a time in s after '@', got {at!r}") from None
    else:
        t = 0.25 * duration_s if duration_s else 1.0
    if duration_s is not None and not (0.0 <= t < duration_s):
        raise ValueError(f"--inject time must be in [0, {duration_s:g}) s (the run), got {t:g}")
    return Fault(case, t, DEFAULT_DOWN_S.get(case, 0.5))


#: cases that need the MPC graph (observer_node + controller_node)
MPC_ONLY = ("kill-observer", "solver-trouble", "bad-parameters", "retune")
#: time a fault must leave after its end before the next one (a restart takes about 1-2 s)
GAP_AFTER_S = {"kill-controller": 3.0, "kill-observer": 3.0}


def parse_injects(texts, duration_s: float | None = None, controller: str = "mpc") -> list[Fault]:
    """Repeated ``--inject`` values as faults in time order.

    Raises
    ------
    ValueError
        A bad value (:func:`parse_inject`), a case the controller's graph has not, or faults too
        close together: each starts at least 1 s (3 s after a kill and restart) after the
        previous one's end.
    """
    faults = [parse_inject(t, duration_s) for t in texts]
    for f in faults:
        if controller != "mpc" and f.case in MPC_ONLY:
            raise ValueError(f"--inject {f.case} needs --controller mpc")
    faults.sort(key=lambda f: f.at_s)
    for a, b in zip(faults, faults[1:], strict=False):
        earliest = a.at_s + a.down_s + GAP_AFTER_S.get(a.case, 1.0)
        if b.at_s < earliest - 1e-9:
            raise ValueError(f"--inject {b.case}@{b.at_s:g} is too close to {a.case}@{a.at_s:g}:"
                             f" at the earliest {earliest:g} s")
    return faults


# ---------------------------------------------------------------------- CPU
def cpu_seconds(pid: int) -> float:
    """utime + stime of a process (all its threads) [s], from ``/proc/<pid>/stat``."""
    with open(f"/proc/{pid}/stat") as f:
        text = f.read()
    fields = text[text.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cpu_fractions(pids: dict[str, int], window_s: float = 1.0) -> dict[str, float]:
    """Share of one core each process used over ``window_s`` of wall time."""
    c0 = {n: cpu_seconds(p) for n, p in pids.items()}
    t0 = time.monotonic()
    time.sleep(window_s)
    dt = time.monotonic() - t0
    return {n: (cpu_seconds(p) - c0[n]) / dt for n, p in pids.items()}


# ---------------------------------------------------------------------- watcher
def _injector_node(domain_id: int, name: str, namespace: str = "", **node_kw):
    """A context of the injector's own (localhost discovery, the package's Fast DDS profile,
    no signal handlers) on ``domain_id``, and a node ``name`` in it, in the run's
    ``namespace`` (with the run's remaps of ``/clock`` and ``/diagnostics``)."""
    import rclpy

    from . import launcher as L

    args = L.namespace_arguments(namespace)
    if args:
        node_kw["cli_args"] = ["--ros-args", *args]

    with L._discovery_env("localhost"):
        ctx = rclpy.Context()
        rclpy.init(context=ctx, domain_id=domain_id,
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    return ctx, rclpy.create_node(name, context=ctx, start_parameter_services=False,
                                  **node_kw)


class _Watcher:
    """An rclpy node of the injector: reads /diagnostics, publishes garbage commands."""

    def __init__(self, domain_id: int, namespace: str = ""):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.experimental import EventsExecutor
        from sensor_msgs.msg import JointState

        from .common import pub_qos, qos

        self.rclpy = rclpy
        self.ctx, self.node = _injector_node(domain_id, "flexmpc_injector", namespace)
        self.ex = EventsExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.lock = threading.Lock()
        self.last_rx: dict[str, float] = {}
        self.log: list[tuple[int, str, dict]] = []  # (wall ns, node, status)
        self.node.create_subscription(DiagnosticArray, T.node_topic(T.DIAGNOSTICS), self._on_diag,
                                      qos(T.DIAGNOSTICS, depth=100))
        self.pubs = {t: self.node.create_publisher(JointState, T.node_topic(t), pub_qos(t))
                     for t in (T.TORQUE_COMMAND, T.MEASUREMENT)}
        # the reference is transient local: so is this publisher (keep last 1)
        self.pubs[T.REFERENCE] = self.node.create_publisher(JointState, T.node_topic(T.REFERENCE),
                                                            qos(T.REFERENCE))
        self.pub_cmd = self.pubs[T.TORQUE_COMMAND]
        self.params: dict[str, object] = {}
        self._stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while not self._stop:
            with contextlib.suppress(Exception):
                self.ex.spin_once(timeout_sec=0.02)

    def _on_diag(self, msg) -> None:
        now = time.time_ns()
        with self.lock:
            for st in msg.status:
                level = st.level[0] if isinstance(st.level, (bytes, bytearray)) else int(st.level)
                name = st.name.split("/")[-1].split(":")[0]
                self.last_rx[name] = time.monotonic()
                self.log.append((now, name, {"level": level, "message": st.message,
                                             "values": {kv.key: kv.value for kv in st.values}}))

    def wait_status(self, name: str, after: float, timeout_s: float) -> bool:
        """Wait for a status of ``name`` received after monotonic time ``after``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if self.last_rx.get(name, -1.0) > after:
                    return True
            time.sleep(0.02)
        return False

    def wait_joined(self, nodes: list[str], timeout_s: float) -> bool:
        """Wait until each garbage publisher has matched two subscriptions (a node and the
        recorder) and a status of each of ``nodes`` has arrived; False after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                heard = all(n in self.last_rx for n in nodes)
            if heard and all(p.get_subscription_count() >= 2 for p in self.pubs.values()):
                return True
            time.sleep(0.02)
        return False

    def plant_matched(self, key: str) -> int:
        """The plant's last reported count of matched endpoints ``key``."""
        with self.lock:
            for _t, name, st in reversed(self.log):
                if name == "plant" and key in st["values"]:
                    return int(st["values"][key])
        return 0

    @staticmethod
    def _garbage(topic: str, stamp: int) -> tuple[bytes, ...]:
        """Invalid messages for ``topic``, stamped ``stamp`` (one of each kind)."""
        from .codec import JointStateCodec

        malformed = b"\x00\x01\x00\x00\x01"
        if topic == T.MEASUREMENT:
            good = JointStateCodec(T.MEASUREMENT_NAMES)
            return (good.encode(stamp, []),                                     # wrong size
                    JointStateCodec(("crank", "elbow")).encode(stamp, [0.1, 0.0]),  # names
                    good.encode(stamp - 1_000_000_000, [math.nan] * 3),         # 1 s old
                    malformed)
        good = JointStateCodec(T.COMMAND_NAMES)
        bad_name = JointStateCodec(("elbow",))
        if topic == T.REFERENCE:
            return (good.encode(stamp, [math.nan]), good.encode(stamp, [math.inf]),
                    bad_name.encode(stamp, [0.2]),
                    JointStateCodec(("crank", "elbow")).encode(stamp, [0.2, 0.2]))
        ten_s = 10_000_000_000
        return (good.encode(stamp, None, None, [math.nan]), good.encode(stamp, None, None, []),
                bad_name.encode(stamp, None, None, [1.0]), malformed,
                good.encode(stamp + ten_s, None, None, [1.0]),        # from the future
                good.encode(stamp - ten_s, None, None, [1.0]))        # far in the past

    def send_garbage(self, duration_s: float, topic: str = T.TORQUE_COMMAND) -> int:
        """Invalid messages on ``topic`` for ``duration_s`` (commands and measurements every
        1 ms, references every 10 ms), once the subscribers are matched; the count sent."""
        pub = self.pubs[topic]
        n = 0
        key = f"matched sub {T.TORQUE_COMMAND}"
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            # the node and the recorder; commands: the plant's status counts this one too
            if pub.get_subscription_count() >= 2 and (
                    topic != T.TORQUE_COMMAND or self.plant_matched(key) >= 2):
                break
            time.sleep(0.01)
        self.matched = pub.get_subscription_count()
        period = 0.01 if topic == T.REFERENCE else 0.001
        t_end = time.monotonic() + duration_s
        while time.monotonic() < t_end:
            for data in self._garbage(topic, time.time_ns()):
                pub.publish(data)
                n += 1
            time.sleep(period)
        return n

    def _param_client(self, node: str):
        from rclpy.parameter_client import AsyncParameterClient

        if node not in self.params:
            self.params[node] = AsyncParameterClient(self.node, node)
        return self.params[node]

    def _wait(self, future, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while not future.done():
            if time.monotonic() > deadline:
                raise TimeoutError("no answer")
            time.sleep(0.002)
        return future.result()

    def get_parameters(self, node: str, names, timeout_s: float = 5.0) -> dict:
        """``node``'s parameters ``names`` (through its parameter service)."""
        from rclpy.parameter import parameter_value_to_python

        names = list(names)
        client = self._param_client(node)
        if not client.wait_for_services(timeout_sec=timeout_s):
            raise TimeoutError(f"{node}'s parameter services are not available")
        res = self._wait(client.get_parameters(names), timeout_s)
        return {n: parameter_value_to_python(v) for n, v in zip(names, res.values, strict=True)}

    def set_parameters(self, node: str, values: dict, timeout_s: float = 5.0) -> str | None:
        """Set ``node``'s parameters at once; None if taken, else the node's reason."""
        from rclpy.parameter import Parameter

        client = self._param_client(node)
        if not client.wait_for_services(timeout_sec=timeout_s):
            raise TimeoutError(f"{node}'s parameter services are not available")
        res = self._wait(client.set_parameters_atomically(
            [Parameter(n, value=v) for n, v in values.items()]), timeout_s)
        r = res.result
        return None if r.successful else (r.reason or "refused")

    def close(self) -> None:
        self._stop = True
        self.thread.join(timeout=2.0)
        with contextlib.suppress(Exception):
            self.ex.remove_node(self.node)
        with contextlib.suppress(Exception):
            self.ex.shutdown()
        with contextlib.suppress(Exception):
            self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.ctx)


#: how long the injector waits for the empty participant of a restart (_Slot)
SLOT_TIMEOUT_S = 3.0
#: kill-plant: how long the injector waits for each survivor's status after the CPU window
STATUS_AFTER_KILL_S = 5.0


class _Slot:
    """An empty participant that takes the lowest free Fast DDS participant id: made right
    after a kill -9, it holds the dead node's id (and its ports) so that the restarted node gets
    a fresh one. The survivors keep the dead participant until its lease ends (4 s, the
    package's profile); a restart on the same id was then not given data for 1-3 s, at times
    not before the run ended (restarts on a fresh id: 0.01-0.3 s; docs/design.md)."""

    def __init__(self, domain_id: int):
        import rclpy

        self.rclpy = rclpy
        # rmw_fastrtps creates the participant with the context's first node
        self.ctx, self.node = _injector_node(domain_id, "flexmpc_injector_slot",
                                             enable_rosout=False)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.ctx)


# ---------------------------------------------------------------------- injector
def _in_thread(fn, priority: int | None, timeout_s: float | None = None):
    """``fn()`` in a new thread running SCHED_FIFO at ``priority`` (unchanged if None, 0 or not
    permitted), so that the threads it creates inherit that policy; returns its result.
    ``timeout_s``: raise TimeoutError if it has not returned by then (the thread is left
    behind as a daemon)."""
    out: dict = {}

    def body():
        if priority:
            with contextlib.suppress(OSError, AttributeError):
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        try:
            out["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller
            out["error"] = exc

    t = threading.Thread(target=body, daemon=True)
    t.start()
    t.join(timeout_s)
    if t.is_alive():
        raise TimeoutError(f"not done within {timeout_s:g} s")
    if "error" in out:
        raise out["error"]
    return out["value"]


class _One:
    """One process as the ``procs`` argument of :func:`launcher.set_realtime_priority`."""

    def __init__(self, name, proc):
        self.procs = {name: proc}


@dataclass
class FaultEvent:
    """What the injector did: wall-clock times [ns] and what it measured."""

    case: str
    t_fault_ns: int
    t_end_ns: int | None = None       # restart / SIGCONT / end of garbage
    t_ready_ns: int | None = None     # restarted node reported on /diagnostics
    garbage_sent: int = 0
    garbage_subscribers: int = 0      # subscriptions the garbage publisher had matched
    cpu_fraction: dict[str, float] = field(default_factory=dict)
    statuses: dict[str, dict] = field(default_factory=dict)  # last status per node, at the end
    refusals: dict[str, str | None] = field(default_factory=dict)  # bad-parameters: reasons
    retuned: dict = field(default_factory=dict)  # retune: values set, new reference, times
    recorder_exit: int | None = None  # disk-full: the recorder's exit status
    notes: list[str] = field(default_factory=list)  # what went otherwise than planned, not an error
    error: str | None = None


class FaultInjector:
    """``on_started`` hook of :func:`~flexmpc_ros.ros.launcher.run_graph` running ``faults``.

    It kills, stops and restarts the observer and the controller one at a time, so the graph
    it runs in has each node in its own process (``layout``).

    Parameters
    ----------
    faults : list of Fault
        Run in order of ``at_s``.
    rt_priority : int, optional
        The run's SCHED_FIFO base priority: the injector's own threads run one below it.
    restart_rt : bool
        Give a restarted node its SCHED_FIFO priority once it reports on /diagnostics (at
        normal priority beside the realtime nodes it does not keep up).
    ready_timeout_s : float
        How long a restarted node may take to report on /diagnostics.
    cpu_window_s : float
        ``kill-plant``: CPU measuring window [s].
    """

    def __init__(self, faults, rt_priority: int | None = None, ready_timeout_s: float = 20.0,
                 cpu_window_s: float = 1.0, restart_rt: bool = True):
        self.faults = sorted(faults, key=lambda f: f.at_s)
        self.layout = "processes"
        self.rt_priority = rt_priority
        self.ready_timeout_s = ready_timeout_s
        self.restart_rt = restart_rt
        self.cpu_window_s = cpu_window_s
        self.events: list[FaultEvent] = []
        self.t_start_ns: int | None = None
        self.diagnostics: list[tuple[int, str, dict]] = []
        # the injector's own threads: below every node (the recorder has rt_priority)
        self._own_priority = max(int(rt_priority) - 1, 1) if rt_priority else None
        self._slots: list[_Slot] = []

    def __call__(self, procs) -> None:
        self._run(procs)

    _watcher: _Watcher | None = None

    def prepare(self, procs) -> None:
        """Before the plant starts (``run_graph`` calls it): the injector's participant joins
        the graph now, not in the middle of the run (a participant that joins a running graph
        can stall the plant for about a third of a second: Fast DDS's shared-memory port
        checks). The start then waits (5 s at most) until its endpoints are matched with the
        nodes' and every node's status has reached it, so that the matching is over before
        the loop runs."""
        domain = int(procs.env["ROS_DOMAIN_ID"])
        self._watcher = _in_thread(lambda: _Watcher(domain, procs.namespace),
                                   self._own_priority)
        self._watcher.wait_joined(list(procs.procs), 5.0)

    def _run(self, procs) -> None:
        from . import launcher as L

        self.t_start_ns = time.time_ns()
        t0 = time.monotonic()
        domain = int(procs.env["ROS_DOMAIN_ID"])
        # its middleware threads inherit the creating thread's policy: with SCHED_FIFO beside
        # the realtime nodes it discovers them in ms instead of seconds (normal priority)
        watcher = self._watcher or _in_thread(lambda: _Watcher(domain, procs.namespace),
                                              self._own_priority)
        self._watcher = None
        try:
            for f in self.faults:
                wait = f.at_s - (time.monotonic() - t0)
                if wait > 0:
                    time.sleep(wait)
                if procs.procs["plant"].poll() is not None:
                    self.events.append(FaultEvent(f.case, time.time_ns(),
                                                  error="the plant had already finished"))
                    break
                self.events.append(self._one(f, procs, watcher, L))
            time.sleep(0.3)  # the statuses after the last fault
        finally:
            with watcher.lock:
                self.diagnostics = list(watcher.log)
            watcher.close()
            for slot in self._slots:
                slot.close()
            self._slots.clear()

    def _one(self, f: Fault, procs, watcher: _Watcher, L) -> FaultEvent:
        name = CASE_NODE[f.case]
        ev = FaultEvent(f.case, time.time_ns())
        if f.case in MPC_ONLY and "controller" not in procs.procs:
            ev.error = "no MPC controller in this graph"
            return ev
        if f.case in GARBAGE_TOPICS:
            topic = GARBAGE_TOPICS[f.case]
            # beside realtime nodes the sending thread needs their scheduling too
            ev.garbage_sent = _in_thread(lambda: watcher.send_garbage(f.down_s, topic),
                                         self._own_priority)
            ev.garbage_subscribers = watcher.matched
            ev.t_end_ns = time.time_ns()
            if ev.garbage_subscribers < 2:
                ev.error = f"the garbage publisher had not matched {topic}'s readers within 5 s"
            return ev
        if f.case == "bad-parameters":
            try:
                for values in BAD_PARAMETERS:
                    key = ", ".join(f"{k}={v!r}" for k, v in values.items())
                    ev.refusals[key] = watcher.set_parameters("controller", values)
            except TimeoutError as exc:
                ev.error = f"controller parameters: {exc}"
            ev.t_end_ns = time.time_ns()
            taken = [n for n, why in ev.refusals.items() if why is None]
            if taken and ev.error is None:
                ev.error = f"invalid values were taken: {taken}"
            return ev
        if f.case == "retune":
            return self._retune(f, procs, watcher, ev)
        if f.case == "disk-full":
            return self._disk_full(procs, watcher, ev)
        if f.case in PARAMETER_FAULTS:
            node, values = PARAMETER_FAULTS[f.case]
            if node not in procs.procs:
                ev.error = f"no {node} in this graph"
                return ev
            try:
                old = watcher.get_parameters(node, values)
                ev.t_fault_ns = time.time_ns()
                ev.error = watcher.set_parameters(node, values)
                time.sleep(f.down_s)
                ev.t_end_ns = time.time_ns()
                back = watcher.set_parameters(node, old)
            except TimeoutError as exc:
                ev.error = f"{node} {sorted(values)}: {exc}"
                return ev
            if back is not None:
                ev.error = f"restoring {node} {old}: {back}"
            return ev
        if name == "controller" and name not in procs.procs:
            name = "pid"
        proc = procs.procs.get(name)
        if proc is None or proc.poll() is not None:
            ev.error = f"no running {name} process"
            return ev
        if f.case == "stop-controller-200ms":
            os.killpg(proc.pid, signal.SIGSTOP)
            time.sleep(f.down_s)
            ev.t_end_ns = time.time_ns()  # before: once resumed, the nodes preempt this thread
            os.killpg(proc.pid, signal.SIGCONT)
            return ev
        os.killpg(proc.pid, signal.SIGKILL)
        proc.popen.wait(timeout=5.0)
        if f.case == "kill-plant":
            pids = {n: p.pid for n, p in procs.procs.items()
                    if n not in ("plant",) and p.poll() is None}
            ev.cpu_fraction = cpu_fractions(pids, self.cpu_window_s)
            ev.t_end_ns = time.time_ns()
            # the statuses kept are ones published after the window (a node reports stale
            # input once it had none for 0.5 s); after a kill -9 the survivors' middleware can
            # hold their messages for a while (Fast DDS waits on the dead reader's
            # shared-memory port), so they are waited for, and a long wait is noted
            t_window = time.monotonic()
            late = [n for n in pids if n != "recorder"
                    and not watcher.wait_status(n, t_window, STATUS_AFTER_KILL_S)]
            waited = time.monotonic() - t_window
            if late:
                ev.notes.append(f"no status of {', '.join(late)} within "
                                f"{STATUS_AFTER_KILL_S:g} s after the CPU window")
            elif waited > 1.0:
                ev.notes.append(f"statuses arrived {waited:.2f} s after the CPU window")
            with watcher.lock:
                ev.statuses = {n: st for _t, n, st in watcher.log}
            return ev
        # the killed node's participant id: taken, so that the restart gets a fresh one. At
        # normal priority and waited for SLOT_TIMEOUT_S at most: right after a kill the
        # participant's creation can block for good, and at SCHED_FIFO the injector's
        # middleware threads would then spin on both cores
        t_kill = time.monotonic()
        try:
            domain = int(procs.env["ROS_DOMAIN_ID"])
            self._slots.append(_in_thread(lambda: _Slot(domain), None, SLOT_TIMEOUT_S))
        except Exception as exc:  # noqa: BLE001 - the restart goes on without it
            ev.notes.append(f"no participant slot for the restart ({exc})")
            print(f"fault injection: no participant slot ({exc})", file=sys.stderr)
        time.sleep(max(f.down_s - (time.monotonic() - t_kill), 0.0))
        t_restart = time.monotonic()
        ev.t_end_ns = time.time_ns()
        # same command line and parameter file, from the launcher's thread (a node started from
        # a thread that ends gets its PR_SET_PDEATHSIG signal then), at normal priority: its
        # start-up (imports, MPC build) at a realtime priority would use up the kernel's
        # realtime budget and throttle the plant
        new = procs.start(name, proc.argv)
        if watcher.wait_status(name, t_restart, self.ready_timeout_s):
            ev.t_ready_ns = time.time_ns()
            if self.restart_rt and self.rt_priority:
                L.set_realtime_priority(_One(name, new), int(self.rt_priority))
        else:
            ev.error = f"the restarted {name} did not report within {self.ready_timeout_s:g} s"
        return ev

    @staticmethod
    def _disk_full(procs, watcher: _Watcher, ev: FaultEvent) -> FaultEvent:
        """The recording's file may grow by DISK_FULL_MARGIN_BYTES more, as on a disk about to
        be full (RLIMIT_FSIZE of the recorder process: its next writes fail with EFBIG, as
        they would with ENOSPC); the recorder must say so and exit nonzero while the rest of
        the graph runs on."""
        import resource

        rec = procs.procs.get("recorder")
        if rec is None or rec.poll() is not None:
            ev.error = "no running recorder"
            return ev
        path = getattr(procs, "bag", None)
        if path is None:
            ev.error = "the run names no recording path"
            return ev
        try:
            size = os.path.getsize(path)
            _soft, hard = resource.prlimit(rec.pid, resource.RLIMIT_FSIZE)
            limit = size + DISK_FULL_MARGIN_BYTES
            if hard != resource.RLIM_INFINITY:
                limit = min(limit, hard)
            resource.prlimit(rec.pid, resource.RLIMIT_FSIZE, (limit, hard))
        except OSError as exc:
            ev.error = f"cannot limit the recorder's file size: {exc}"
            return ev
        t0 = time.monotonic()
        with contextlib.suppress(subprocess.TimeoutExpired):
            rec.popen.wait(timeout=10.0)
        ev.t_end_ns = time.time_ns()
        ev.recorder_exit = rec.poll()
        if ev.recorder_exit is None:
            ev.error = f"the recorder still runs {time.monotonic() - t0:.1f} s after its limit"
        with watcher.lock:
            ev.statuses = {n: st for _t, n, st in watcher.log}
        return ev

    @staticmethod
    def _retune(f: Fault, procs, watcher: _Watcher, ev: FaultEvent) -> FaultEvent:
        """Valid limits set at run time, then a reference step of RETUNE_STEP_RAD: the new
        limits must bound the move; the old values are set again after ``down_s``."""
        from .codec import JointStateCodec

        with watcher.lock:
            q_ref = [float(st["values"]["q_ref_rad"]) for _t, n, st in watcher.log
                     if n == "controller" and "q_ref_rad" in st["values"]]
        if not q_ref or not math.isfinite(q_ref[-1]):
            ev.error = "the controller has reported no reference"
            return ev
        try:
            old = watcher.get_parameters("controller", RETUNE)
            ev.error = watcher.set_parameters("controller", RETUNE)
            t_set = time.time_ns()
            q_new = q_ref[-1] + RETUNE_STEP_RAD
            watcher.pubs[T.REFERENCE].publish(
                JointStateCodec(T.COMMAND_NAMES).encode(time.time_ns(), [q_new]))
            ev.retuned = {"values": dict(RETUNE), "q_ref_rad": q_new, "t_set_ns": t_set,
                          "t_reference_ns": time.time_ns()}
            time.sleep(f.down_s)
            ev.t_end_ns = time.time_ns()
            back = watcher.set_parameters("controller", old)
        except TimeoutError as exc:
            ev.error = f"controller limits: {exc}"
            return ev
        if back is not None and ev.error is None:
            ev.error = f"restoring {old}: {back}"
        return ev


# ---------------------------------------------------------------------- report
def _diag_between(run, t0_ns: int, t1_ns: int) -> list[tuple[int, str, dict]]:
    out = []
    for d in run.diagnostics:
        if t0_ns <= d.log_time_ns <= t1_ns:
            for st in d.statuses:
                out.append((d.log_time_ns, st["name"].split("/")[-1].split(":")[0], st))
    return out


def fault_report(run, injector: FaultInjector, watchdog_s: float = 0.005, dt_s: float = 1e-3,
                 on_time_window_s: float = 0.2) -> list[dict]:
    """Figures of each fault from the recording (``applied_command``, ``/diagnostics``).

    Per event, over the window from the fault to the next fault (or the run's end):
    ``zero_torque_periods`` (applied torque exactly 0), ``watchdog_periods`` (command age beyond
    ``watchdog_s``), ``max_command_age_s``, ``first_watchdog_after_fault_s``,
    ``recovery_s`` (from the end of the fault: restart, SIGCONT, end of garbage, to the first
    tick whose command age is <= 2 periods again), ``on_time_fraction_after`` (ticks with
    age <= 2 periods in ``on_time_window_s`` from then), ``dtau_at_resumption_nm``,
    ``max_dtau_after_recovery_nm`` (largest torque step per period from the tick before the
    first fresh command after the fault to the window's end), and from /diagnostics the
    levels and messages per node plus the plant's counters at the end of the window.
    """
    ap = run.joint(T.APPLIED_COMMAND)
    o = np.argsort(ap.stamp_ns, kind="stable")
    st = ap.stamp_ns[o]
    tau = ap.effort[o, 0] if len(ap) else np.zeros(0)
    age = ap.position[o, 0] if len(ap) else np.zeros(0)
    end_ns = int(st[-1]) if st.size else 0
    out = []
    evs = injector.events
    for i, ev in enumerate(evs):
        t1 = evs[i + 1].t_fault_ns if i + 1 < len(evs) else max(end_ns, ev.t_fault_ns)
        w = (st >= ev.t_fault_ns) & (st < t1)
        a, u, s = age[w], tau[w], st[w]
        rep: dict = {"case": ev.case, "t_fault_s": (ev.t_fault_ns - injector.t_start_ns) * 1e-9,
                     "periods": int(w.sum())}
        if ev.error:
            rep["error"] = ev.error
        if ev.notes:
            rep["notes"] = "; ".join(ev.notes)
        rep["zero_torque_periods"] = int(np.sum(u == 0.0))
        stale = ~(a <= watchdog_s + 1e-12)
        rep["watchdog_periods"] = int(np.sum(stale))
        rep["max_command_age_s"] = float(np.nanmax(a)) if a.size and np.isfinite(a).any() else None
        first = np.flatnonzero(stale)
        rep["first_watchdog_after_fault_s"] = (float((s[first[0]] - ev.t_fault_ns) * 1e-9)
                                               if first.size else None)
        rep["first_zero_after_stale_periods"] = None
        if first.size:
            z = np.flatnonzero((u == 0.0) & (np.arange(u.size) >= first[0]))
            if z.size:
                rep["first_zero_after_stale_periods"] = int(z[0] - first[0])
        t_end = ev.t_end_ns or ev.t_fault_ns
        rep["recovery_s"] = None
        good = (a <= 2 * dt_s + 1e-12) & (s >= t_end)
        if first.size and ev.case in ("kill-controller", "kill-observer", "stop-controller-200ms"):
            # after the watchdog acted: a plant stalled by the kill (Fast DDS shared memory)
            # resumes with its last command, a few of its own ticks old, which is no recovery
            good &= np.arange(a.size) > first[0]
        if good.any():
            k0 = int(np.flatnonzero(good)[0])  # the first command on time after the fault
            rep["recovery_s"] = float((s[k0] - t_end) * 1e-9)
            nxt = s[k0:] < s[k0] + int(on_time_window_s * 1e9)
            rep["on_time_fraction_after"] = float(np.mean(a[k0:][nxt] <= 2 * dt_s + 1e-12))
            # the applied torque's steps, from the tick before the first fresh command on
            seg = u[max(k0 - 1, 0):]
            rep["max_dtau_after_recovery_nm"] = (float(np.max(np.abs(np.diff(seg))))
                                                 if seg.size > 1 else 0.0)
            rep["dtau_at_resumption_nm"] = float(abs(u[k0] - u[k0 - 1])) if k0 else 0.0
        if ev.garbage_sent:
            rep["garbage_sent"] = ev.garbage_sent
            rep["garbage_subscribers"] = ev.garbage_subscribers
        if ev.cpu_fraction:
            rep["cpu_fraction"] = dict(ev.cpu_fraction)
        if ev.refusals:
            rep["refusals"] = dict(ev.refusals)
        if ev.retuned:
            rep.update(_retune_figures(run, ev, s, u, a, watchdog_s))
        if ev.recorder_exit is not None:
            rep["recorder_exit"] = ev.recorder_exit
            rep["recorder_exit_after_s"] = (ev.t_end_ns - ev.t_fault_ns) * 1e-9
        # the last fault's window takes the plant's final status too (sent after its last tick)
        t1_diag = t1 if i + 1 < len(evs) else t1 + 2_000_000_000
        # recorded and as the injector received them (a busy recorder or node may miss or
        # delay some); counters also from the statuses up to 0.5 s after the fault's end
        # (nodes report every 0.2 s: the next fault may start at once)
        def diag_in(t0, t1_):
            return _diag_between(run, t0, t1_) + [
                (t, n, s_) for t, n, s_ in injector.diagnostics if t0 <= t <= t1_]

        diag = diag_in(ev.t_fault_ns, t1_diag)
        diag_counts = diag_in(ev.t_fault_ns, max(t1_diag, t_end + 500_000_000))
        levels: dict[str, dict] = {}
        for _t, n, sts in diag:
            d = levels.setdefault(n, {"max_level": 0, "messages": []})
            d["max_level"] = max(d["max_level"], int(sts["level"]))
            if sts["level"] > OK and sts["message"] not in d["messages"]:
                d["messages"].append(sts["message"])
        rep["diagnostics"] = levels
        before = sorted(diag_in(0, ev.t_fault_ns), key=lambda d: d[0])
        counts = {}
        for node, key in CASE_COUNTERS.get(ev.case, ()):
            v1 = [float(s_["values"][key]) for _t, n, s_ in diag_counts
                  if n == node and key in s_["values"]]
            if not v1:
                continue
            v0 = [float(s_["values"][key]) for _t, n, s_ in before
                  if n == node and key in s_["values"]]
            counts[f"{node} {key}"] = int(max(v1) - (v0[-1] if v0 else 0.0))
        if ev.case == "solver-trouble":
            cf = [float(s_["values"]["consecutive_failures"]) for _t, n, s_ in diag_counts
                  if n == "controller" and "consecutive_failures" in s_["values"]]
            counts["controller max consecutive_failures"] = int(max(cf)) if cf else 0
        if counts:
            rep["node_counts"] = counts
        est = run.joint(T.STATE_ESTIMATE) if T.STATE_ESTIMATE in run.topics else None
        if est is not None and len(est):
            we = (est.stamp_ns >= ev.t_fault_ns) & (est.stamp_ns < t1)
            rep["estimates"] = int(we.sum())
            rep["estimates_finite"] = bool(np.all(np.isfinite(est.position[we])))
        plant_last = [s_["values"] for _t, n, s_ in sorted(diag, key=lambda d: d[0])
                      if n == "plant"]
        if plant_last:
            v = plant_last[-1]
            rep["plant_counts"] = {k: v[k] for k in (
                "watchdog_periods", "not_on_time_periods", "missed_commands", "late_commands",
                "refused_non_finite", "refused_wrong_size", "refused_wrong_name",
                "refused_malformed", "refused_future", "refused_stale", "refused_unknown_stamp",
                "overruns")
                if k in v}
        out.append(rep)
    return out


def _retune_figures(run, ev: FaultEvent, s, u, a, watchdog_s: float) -> dict:
    """``retune``: from the new reference to the fault's end, the largest applied torque and
    step, the crank's final distance to the new reference, and the ticks the watchdog took."""
    w = (s >= ev.retuned["t_reference_ns"]) & (s < ev.t_end_ns)
    uw = u[w]
    out = {"retune_limits": ", ".join(f"{k}={v:g}" for k, v in ev.retuned["values"].items()),
           "retune_q_ref_rad": ev.retuned["q_ref_rad"]}
    if uw.size:
        out["retune_max_abs_tau_nm"] = float(np.max(np.abs(uw)))
        out["retune_max_dtau_nm"] = float(np.max(np.abs(np.diff(uw)))) if uw.size > 1 else 0.0
        out["retune_watchdog_periods"] = int(np.sum(~(a[w] <= watchdog_s + 1e-12)))
    ps = run.joint(T.PLANT_STATE) if T.PLANT_STATE in run.topics else None
    if ps is not None and len(ps):
        before = ps.stamp_ns < ev.t_end_ns
        if before.any():
            k = int(np.argmax(np.where(before, ps.stamp_ns, -1)))
            out["retune_q_error_rad"] = float(ps.position[k, 0] - ev.retuned["q_ref_rad"])
    return out


def format_report(reports: list[dict]) -> str:
    """The figures of :func:`fault_report` as text lines."""
    lines = []
    for r in reports:
        lines.append(f"fault {r['case']} at {r['t_fault_s']:.3f} s"
                     + (f" (error: {r['error']})" if r.get("error") else "")
                     + (f" (note: {r['notes']})" if r.get("notes") else "") + ":")
        for k in ("periods", "zero_torque_periods", "watchdog_periods", "max_command_age_s",
                  "first_watchdog_after_fault_s", "recovery_s", "on_time_fraction_after",
                  "dtau_at_resumption_nm", "max_dtau_after_recovery_nm",
                  "garbage_sent", "garbage_subscribers", "retune_limits", "retune_q_ref_rad",
                  "retune_max_abs_tau_nm", "retune_max_dtau_nm", "retune_watchdog_periods",
                  "retune_q_error_rad", "recorder_exit", "recorder_exit_after_s"):
            if r.get(k) is not None:
                v = r[k]
                lines.append(f"  {k}: {v:.4g}" if isinstance(v, float) else f"  {k}: {v}")
        if r.get("recovery_s") is None:
            lines.append("  recovery_s: not recovered within the window")
        for k, v in r.get("cpu_fraction", {}).items():
            lines.append(f"  cpu {k}: {100 * v:.1f} % of a core")
        for k, v in r.get("plant_counts", {}).items():
            lines.append(f"  plant {k}: {v}")
        for k, v in r.get("node_counts", {}).items():
            lines.append(f"  {k}: +{v}" if "max" not in k else f"  {k}: {v}")
        for k, why in r.get("refusals", {}).items():
            lines.append(f"  refused {k}: {why}")
        if "estimates" in r:
            lines.append(f"  estimates: {r['estimates']} (all finite: {r['estimates_finite']})")
        names = ("OK", "WARN", "ERROR", "STALE")
        for n, d in r.get("diagnostics", {}).items():
            lvl = names[d["max_level"]] if d["max_level"] < 4 else str(d["max_level"])
            msgs = "; ".join(d["messages"][:3])
            lines.append(f"  /diagnostics {n}: worst {lvl}" + (f" ({msgs})" if msgs else ""))
    return "\n".join(lines)
