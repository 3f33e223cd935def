"""The fault injector: the ``on_started`` hook of a run that applies its faults in order."""
from __future__ import annotations

import contextlib
import os
import threading
import time
from dataclasses import dataclass, field

from .cases import REGISTRY, Fault
from .watcher import Slot, Watcher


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


def in_thread(fn, priority: int | None, timeout_s: float | None = None):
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
    #: what the report of the case takes (the case's attributes: :class:`.cases.FaultCase`)
    counters: tuple[tuple[str, str], ...] = ()
    peak_counters: tuple[tuple[str, str], ...] = ()
    interrupts_node: bool = False


class FaultInjector:
    """``on_started`` hook of :func:`~flexmpc_ros.ros.launch.run_graph` running ``faults``.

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
        self.own_priority = max(int(rt_priority) - 1, 1) if rt_priority else None
        self.slots: list[Slot] = []

    def __call__(self, procs) -> None:
        self._run(procs)

    _watcher: Watcher | None = None

    def prepare(self, procs) -> None:
        """Before the plant starts (``run_graph`` calls it): the injector's participant joins
        the graph now, not in the middle of the run (a participant that joins a running graph
        can stall the plant for about a third of a second: Fast DDS's shared-memory port
        checks). The start then waits (5 s at most) until its endpoints are matched with the
        nodes' and every node's status has reached it, so that the matching is over before
        the loop runs."""
        domain = int(procs.env["ROS_DOMAIN_ID"])
        self._watcher = in_thread(lambda: Watcher(domain, procs.namespace),
                                  self.own_priority)
        self._watcher.wait_joined(list(procs.procs), 5.0)

    def _run(self, procs) -> None:
        self.t_start_ns = time.time_ns()
        t0 = time.monotonic()
        domain = int(procs.env["ROS_DOMAIN_ID"])
        # its middleware threads inherit the creating thread's policy: with SCHED_FIFO beside
        # the realtime nodes it discovers them in ms instead of seconds (normal priority)
        watcher = self._watcher or in_thread(lambda: Watcher(domain, procs.namespace),
                                             self.own_priority)
        self._watcher = None
        try:
            for f in self.faults:
                wait = f.at_s - (time.monotonic() - t0)
                if wait > 0:
                    time.sleep(wait)
                if procs.procs["plant"].poll() is not None:
                    ev = self._event(f)
                    ev.error = "the plant had already finished"
                    self.events.append(ev)
                    break
                self.events.append(self._one(f, procs, watcher))
            time.sleep(0.3)  # the statuses after the last fault
        finally:
            with watcher.lock:
                self.diagnostics = list(watcher.log)
            watcher.close()
            for slot in self.slots:
                slot.close()
            self.slots.clear()

    @staticmethod
    def _event(f: Fault) -> FaultEvent:
        """A new event of fault ``f``, with what its report takes from the case."""
        case = REGISTRY[f.case]
        return FaultEvent(f.case, time.time_ns(), counters=case.counters,
                          peak_counters=case.peak_counters,
                          interrupts_node=case.interrupts_node)

    def _one(self, f: Fault, procs, watcher: Watcher) -> FaultEvent:
        """Run fault ``f`` (its case's action) on the graph ``procs``."""
        ev = self._event(f)
        if f.kind.mpc_only and "controller" not in procs.procs:
            ev.error = "no MPC controller in this graph"
            return ev
        return f.kind.inject(self, f, procs, watcher, ev)
