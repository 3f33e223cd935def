"""The fault cases: one registry of case objects, each with its attributes and its action.

A :class:`FaultCase` says which node it acts on, its default duration, whether it needs the MPC
graph, how long the next fault must wait after it, which ``/diagnostics`` counters its report
gives, and what it does (:meth:`FaultCase.inject`). :data:`REGISTRY` holds one object per case;
:class:`Fault` is one fault of a run (a case, a time, a duration) and :func:`parse_injects`
reads ``flexmpc run --inject CASE[@T_S]``.

Importing this module needs no rclpy (the command line lists the cases before any ROS import);
the actions import the middleware when they run.
"""
from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from typing import ClassVar

from ...recording import topics
from .watcher import SLOT_TIMEOUT_S

#: ``bad-parameters``: invalid changes of the MPC controller, each set (atomically) on its own
BAD_PARAMETERS = ({"mpc.w_u10": -1.0}, {"mpc.hc": 80}, {"mpc.hp": 10}, {"mode": "lockstep"},
                  {"mpc.dtau_max_nm": math.nan}, {"mpc.w_q": "heavy"}, {"stale_after_s": -0.1},
                  {"mpc.q_min_rad": 1.0, "mpc.q_max_rad": 0.5})
#: ``retune``: a valid run-time change of the MPC's limits, then a reference step to show it
RETUNE = {"mpc.tau_max_nm": 1.0, "mpc.dtau_max_nm": 0.25}
RETUNE_STEP_RAD = 0.2
#: ``disk-full``: what the recording may still grow by (RLIMIT_FSIZE of the recorder process).
#: The recorder flushes a chunk every 0.1 s (~34 KB for the 1 kHz graph) and a flush can land
#: between reading the file's size and setting the limit, so the margin holds several chunks:
#: the file then always keeps data written after the fault before the writes fail.
DISK_FULL_MARGIN_BYTES = 160 * 1024


@dataclass(frozen=True, kw_only=True)
class FaultCase:
    """One fault case and what it does.

    Attributes
    ----------
    name : str
        The case's name (``--inject NAME``).
    node : str or None
        The node it acts on (the controller cases act on the PID in a PID graph).
    default_down_s : float
        Duration of the fault when ``--inject`` gives none [s].
    mpc_only : bool
        The case needs the MPC graph (observer and MPC controller nodes).
    cli : bool
        Offered by ``flexmpc run --inject`` (``kill-plant`` ends the run: programmatic only).
    gap_after_s : float
        Time the next fault must leave after this one's end [s].
    counters : tuple of (node, key)
        ``/diagnostics`` counters whose change over the fault's window its report gives.
    peak_counters : tuple of (node, key)
        ``/diagnostics`` values whose largest value in the window its report gives.
    interrupts_node : bool
        The case takes a node of the control path away: its recovery counts only from after
        the plant's watchdog acted (until then the plant may still apply the last command).
    """

    name: str
    node: str | None = None
    default_down_s: float = 0.5
    mpc_only: bool = False
    cli: bool = True
    gap_after_s: float = 1.0
    counters: tuple[tuple[str, str], ...] = ()
    peak_counters: tuple[tuple[str, str], ...] = ()
    interrupts_node: bool = False

    def inject(self, injector, fault: Fault, procs, watcher, ev):
        """Apply ``fault`` to the running graph ``procs``; fills in and returns ``ev``.

        Parameters
        ----------
        injector : FaultInjector
            Its priorities, timeouts and participant slots.
        fault : Fault
        procs : ProcessSet
            The graph's processes.
        watcher : Watcher
            The injector's participant.
        ev : FaultEvent
        """
        raise NotImplementedError


@dataclass(frozen=True, kw_only=True)
class Garbage(FaultCase):
    """For ``down_s``, invalid messages on ``topic`` beside the real publisher's, once the
    garbage publisher has matched the topic's readers."""

    topic: str

    def inject(self, injector, fault, procs, watcher, ev):
        from .injector import in_thread

        # beside realtime nodes the sending thread needs their scheduling too
        ev.garbage_sent = in_thread(lambda: watcher.send_garbage(fault.down_s, self.topic),
                                    injector.own_priority)
        ev.garbage_subscribers = watcher.matched
        ev.t_end_ns = time.time_ns()
        if ev.garbage_subscribers < 2:
            ev.error = f"the garbage publisher had not matched {self.topic}'s readers within 5 s"
        return ev


@dataclass(frozen=True, kw_only=True)
class BadParameters(FaultCase):
    """Invalid run-time changes sent to the node's parameter service one by one: each must be
    refused with a reason, and the run goes on."""

    changes: tuple[dict, ...]

    def inject(self, injector, fault, procs, watcher, ev):
        try:
            for values in self.changes:
                key = ", ".join(f"{k}={v!r}" for k, v in values.items())
                ev.refusals[key] = watcher.set_parameters(self.node, values)
        except TimeoutError as exc:
            ev.error = f"{self.node} parameters: {exc}"
        ev.t_end_ns = time.time_ns()
        taken = [n for n, why in ev.refusals.items() if why is None]
        if taken and ev.error is None:
            ev.error = f"invalid values were taken: {taken}"
        return ev


@dataclass(frozen=True, kw_only=True)
class Retune(FaultCase):
    """Valid limits set at run time, then a reference step of ``step_rad``: the new limits must
    bound the move; the old values are set again after ``down_s``."""

    values: dict
    step_rad: float

    def inject(self, injector, fault, procs, watcher, ev):
        from ..codec import JointStateCodec

        with watcher.lock:
            q_ref = [float(st["values"]["q_ref_rad"]) for _t, n, st in watcher.log
                     if n == self.node and "q_ref_rad" in st["values"]]
        if not q_ref or not math.isfinite(q_ref[-1]):
            ev.error = f"the {self.node} has reported no reference"
            return ev
        try:
            old = watcher.get_parameters(self.node, self.values)
            ev.error = watcher.set_parameters(self.node, self.values)
            t_set = time.time_ns()
            q_new = q_ref[-1] + self.step_rad
            watcher.pubs[topics.REFERENCE].publish(
                JointStateCodec(topics.COMMAND_NAMES).encode(time.time_ns(), [q_new]))
            ev.retuned = {"values": dict(self.values), "q_ref_rad": q_new, "t_set_ns": t_set,
                          "t_reference_ns": time.time_ns()}
            time.sleep(fault.down_s)
            ev.t_end_ns = time.time_ns()
            back = watcher.set_parameters(self.node, old)
        except TimeoutError as exc:
            ev.error = f"{self.node} limits: {exc}"
            return ev
        if back is not None and ev.error is None:
            ev.error = f"restoring {old}: {back}"
        return ev


@dataclass(frozen=True, kw_only=True)
class DiskFull(FaultCase):
    """The recording's file may grow by ``margin_bytes`` more, as on a disk about to be full
    (RLIMIT_FSIZE of the recorder process: its next writes fail with EFBIG, as they would with
    ENOSPC); the recorder must say so and exit nonzero while the rest of the graph runs on."""

    margin_bytes: int

    def inject(self, injector, fault, procs, watcher, ev):
        import resource

        rec = procs.procs.get(self.node)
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
            limit = size + self.margin_bytes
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


@dataclass(frozen=True, kw_only=True)
class ParameterFault(FaultCase):
    """The node's parameters ``values`` set for ``down_s`` through its parameter service, then
    set back."""

    values: dict

    def inject(self, injector, fault, procs, watcher, ev):
        node, values = self.node, self.values
        if node not in procs.procs:
            ev.error = f"no {node} in this graph"
            return ev
        try:
            old = watcher.get_parameters(node, values)
            ev.t_fault_ns = time.time_ns()
            ev.error = watcher.set_parameters(node, values)
            time.sleep(fault.down_s)
            ev.t_end_ns = time.time_ns()
            back = watcher.set_parameters(node, old)
        except TimeoutError as exc:
            ev.error = f"{node} {sorted(values)}: {exc}"
            return ev
        if back is not None:
            ev.error = f"restoring {node} {old}: {back}"
        return ev


@dataclass(frozen=True, kw_only=True)
class ProcessFault(FaultCase):
    """A case that signals the node's process (the controller cases: the PID's in a PID
    graph)."""

    def inject(self, injector, fault, procs, watcher, ev):
        name = self.node
        if name == "controller" and name not in procs.procs:
            name = "pid"
        proc = procs.procs.get(name)
        if proc is None or proc.poll() is not None:
            ev.error = f"no running {name} process"
            return ev
        return self.signal(injector, fault, procs, watcher, ev, name, proc)

    def signal(self, injector, fault, procs, watcher, ev, name, proc):
        """Act on the running process ``proc`` of node ``name``."""
        raise NotImplementedError

    @staticmethod
    def kill(proc) -> None:
        """SIGKILL to the process group; waits for the process."""
        os.killpg(proc.pid, signal.SIGKILL)
        proc.popen.wait(timeout=5.0)


@dataclass(frozen=True, kw_only=True)
class StopNode(ProcessFault):
    """SIGSTOP to the node, SIGCONT after ``down_s``."""

    def signal(self, injector, fault, procs, watcher, ev, name, proc):
        os.killpg(proc.pid, signal.SIGSTOP)
        time.sleep(fault.down_s)
        ev.t_end_ns = time.time_ns()  # before: once resumed, the nodes preempt this thread
        os.killpg(proc.pid, signal.SIGCONT)
        return ev


@dataclass(frozen=True, kw_only=True)
class KillAndRestart(ProcessFault):
    """SIGKILL to the node's process group; after ``down_s`` the same command line (same
    parameter file) is started again, at normal priority, and given its SCHED_FIFO priority
    once it reports on ``/diagnostics``."""

    def signal(self, injector, fault, procs, watcher, ev, name, proc):
        from .injector import in_thread
        from .watcher import Slot

        self.kill(proc)
        # the killed node's participant id: taken, so that the restart gets a fresh one. At
        # normal priority and waited for SLOT_TIMEOUT_S at most: right after a kill the
        # participant's creation can block for good, and at SCHED_FIFO the injector's
        # middleware threads would then spin on both cores
        t_kill = time.monotonic()
        try:
            domain = int(procs.env["ROS_DOMAIN_ID"])
            injector.slots.append(in_thread(lambda: Slot(domain), None, SLOT_TIMEOUT_S))
        except Exception as exc:  # noqa: BLE001 - the restart goes on without it
            ev.notes.append(f"no participant slot for the restart ({exc})")
            print(f"fault injection: no participant slot ({exc})", file=sys.stderr)
        time.sleep(max(fault.down_s - (time.monotonic() - t_kill), 0.0))
        t_restart = time.monotonic()
        ev.t_end_ns = time.time_ns()
        # same command line and parameter file, from the launcher's thread (a node started from
        # a thread that ends gets its PR_SET_PDEATHSIG signal then), at normal priority: its
        # start-up (imports, MPC build) at a realtime priority would use up the kernel's
        # realtime budget and throttle the plant
        new = procs.start(name, proc.argv)
        if watcher.wait_status(name, t_restart, injector.ready_timeout_s):
            ev.t_ready_ns = time.time_ns()
            if injector.restart_rt and injector.rt_priority:
                from ..launch.processes import Processes, set_realtime_priority

                set_realtime_priority(Processes({name: new}), int(injector.rt_priority))
        else:
            ev.error = (f"the restarted {name} did not report within "
                        f"{injector.ready_timeout_s:g} s")
        return ev


@dataclass(frozen=True, kw_only=True)
class KillPlant(ProcessFault):
    """SIGKILL to the plant, then the CPU use of the survivors over the injector's
    ``cpu_window_s`` (from ``/proc/<pid>/stat``) and their ``/diagnostics`` statuses after
    it."""

    #: how long the injector waits for each survivor's status after the CPU window [s]
    status_after_kill_s: ClassVar[float] = 5.0

    def signal(self, injector, fault, procs, watcher, ev, name, proc):
        from .injector import cpu_fractions

        self.kill(proc)
        pids = {n: p.pid for n, p in procs.procs.items()
                if n not in ("plant",) and p.poll() is None}
        ev.cpu_fraction = cpu_fractions(pids, injector.cpu_window_s)
        ev.t_end_ns = time.time_ns()
        # the statuses kept are ones published after the window (a node reports stale input
        # once it had none for 0.5 s); after a kill -9 the survivors' middleware can hold
        # their messages for a while (Fast DDS waits on the dead reader's shared-memory port),
        # so they are waited for, and a long wait is noted
        wait_s = self.status_after_kill_s
        t_window = time.monotonic()
        late = [n for n in pids if n != "recorder"
                and not watcher.wait_status(n, t_window, wait_s)]
        waited = time.monotonic() - t_window
        if late:
            ev.notes.append(f"no status of {', '.join(late)} within {wait_s:g} s after the CPU "
                            "window")
        elif waited > 1.0:
            ev.notes.append(f"statuses arrived {waited:.2f} s after the CPU window")
        with watcher.lock:
            ev.statuses = {n: st for _t, n, st in watcher.log}
        return ev


#: Every fault case, in the order ``flexmpc run --help`` lists them.
REGISTRY: dict[str, FaultCase] = {c.name: c for c in (
    KillAndRestart(name="kill-controller", node="controller", gap_after_s=3.0,
                   interrupts_node=True),
    KillAndRestart(name="kill-observer", node="observer", mpc_only=True, gap_after_s=3.0,
                   interrupts_node=True),
    StopNode(name="stop-controller-200ms", node="controller", default_down_s=0.2,
             interrupts_node=True),
    Garbage(name="garbage-commands", topic=topics.TORQUE_COMMAND),
    Garbage(name="garbage-measurements", topic=topics.MEASUREMENT,
            counters=(("observer", "refused_measurements"),
                      ("observer", "dropped_out_of_order"), ("pid", "invalid_inputs"))),
    Garbage(name="garbage-references", topic=topics.REFERENCE,
            counters=(("controller", "refused_references"), ("pid", "refused_references"))),
    ParameterFault(name="sensor-nan", node="plant", default_down_s=0.2,
                   values={"sensor_fault": "nan_both"},
                   counters=(("plant", "sensor_fault_measurements"),
                             ("observer", "invalid_measurements"), ("pid", "held_outputs"))),
    ParameterFault(name="solver-trouble", node="controller", mpc_only=True, default_down_s=0.3,
                   # the iteration limit alone would not do: at rest the warm start, or even
                   # the cold start, is within the usual tolerances; and with no constraint
                   # active the step would not call OSQP at all
                   values={"mpc.max_iter": 1, "mpc.warm_start": False, "mpc.eps_abs": 1e-15,
                           "mpc.eps_rel": 0.0, "mpc.unconstrained_first": False},
                   counters=(("controller", "fallbacks"),),
                   peak_counters=(("controller", "consecutive_failures"),)),
    BadParameters(name="bad-parameters", node="controller", mpc_only=True, default_down_s=0.0,
                  changes=BAD_PARAMETERS),
    Retune(name="retune", node="controller", mpc_only=True, default_down_s=1.0, values=RETUNE,
           step_rad=RETUNE_STEP_RAD),
    DiskFull(name="disk-full", node="recorder", default_down_s=0.0,
             margin_bytes=DISK_FULL_MARGIN_BYTES),
    KillPlant(name="kill-plant", node="plant", cli=False),
)}

#: cases of ``flexmpc run --inject``
CLI_CASES = tuple(n for n, c in REGISTRY.items() if c.cli)
CASES = CLI_CASES + tuple(n for n, c in REGISTRY.items() if not c.cli)
#: cases that need the MPC graph (observer_node + controller_node)
MPC_ONLY = tuple(n for n, c in REGISTRY.items() if c.mpc_only)
#: the garbage cases and their topics
GARBAGE_TOPICS = {n: c.topic for n, c in REGISTRY.items() if isinstance(c, Garbage)}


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

    @property
    def kind(self) -> FaultCase:
        """The case object of :data:`REGISTRY`."""
        return REGISTRY[self.case]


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
    return Fault(case, t, REGISTRY[case].default_down_s)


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
        if controller != "mpc" and f.kind.mpc_only:
            raise ValueError(f"--inject {f.case} needs --controller mpc")
    faults.sort(key=lambda f: f.at_s)
    for a, b in zip(faults, faults[1:], strict=False):
        earliest = a.at_s + a.down_s + a.kind.gap_after_s
        if b.at_s < earliest - 1e-9:
            raise ValueError(f"--inject {b.case}@{b.at_s:g} is too close to {a.case}@{a.at_s:g}:"
                             f" at the earliest {earliest:g} s")
    return faults
