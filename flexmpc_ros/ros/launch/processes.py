"""The node processes of a run: start, realtime priorities, CPU binding, stop.

Each node process leads its own process group (``start_new_session``) and gets
``PR_SET_PDEATHSIG``, so a launcher killed with SIGKILL still takes them along. Stopping sends
SIGINT to the group, then SIGTERM after the grace time, then SIGKILL after as long again.
"""
from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .errors import LaunchError
from .topology import COMPOSED


def _set_pdeathsig() -> None:  # pragma: no cover - runs in the child between fork and exec
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - best effort (not Linux)
        pass


@dataclass
class NodeProcess:
    """One started node process and its log files."""

    name: str
    argv: list[str]
    popen: subprocess.Popen
    stdout_path: Path
    stderr_path: Path

    @property
    def pid(self) -> int:
        return self.popen.pid

    def poll(self) -> int | None:
        return self.popen.poll()

    def stderr_tail(self, lines: int = 15) -> str:
        try:
            text = self.stderr_path.read_text(errors="replace")
        except OSError:
            return ""
        out = [ln for ln in text.splitlines() if ln.strip()]
        return "\n".join(out[-lines:])


class ProcessSet:
    """Node processes started by one run; :meth:`stop_all` ends every one of them.

    Each process leads its own process group; stopping sends SIGINT to the group, then SIGTERM
    after ``grace_s``, then SIGKILL after as long again.
    """

    def __init__(self, log_dir: Path, env: Mapping[str, str]):
        self.log_dir = Path(log_dir)
        self.env = dict(env)
        self.procs: dict[str, NodeProcess] = {}
        self.bag: Path | None = None  # the recording the recorder writes (the supervisor)
        self.namespace = ""           # the graph's ROS namespace (the supervisor)

    def start(self, name: str, argv: list[str]) -> NodeProcess:
        out = self.log_dir / f"{name}.stdout.log"
        err = self.log_dir / f"{name}.stderr.log"
        with open(out, "wb") as fo, open(err, "wb") as fe:
            popen = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=fo, stderr=fe, env=self.env,
                start_new_session=True, preexec_fn=_set_pdeathsig,
            )
        proc = NodeProcess(name, argv, popen, out, err)
        self.procs[name] = proc
        return proc

    def exited(self) -> list[NodeProcess]:
        return [p for p in self.procs.values() if p.poll() is not None]

    @staticmethod
    def _signal(proc: NodeProcess, sig: int) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)

    def stop(self, names: Iterable[str], grace_s: float = 5.0) -> dict[str, int]:
        """SIGINT the named processes together, escalate for those still running."""
        procs = [self.procs[n] for n in names if n in self.procs]
        for p in procs:
            if p.poll() is None:
                self._signal(p, signal.SIGINT)
        for sig in (signal.SIGTERM, signal.SIGKILL, None):
            deadline = time.monotonic() + grace_s
            while time.monotonic() < deadline and any(p.poll() is None for p in procs):
                time.sleep(0.02)
            alive = [p for p in procs if p.poll() is None]
            if not alive or sig is None:
                break
            for p in alive:
                self._signal(p, sig)
        for p in procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.popen.wait(timeout=1.0)
        return {p.name: p.poll() for p in procs}

    def stop_all(self, grace_s: float = 3.0) -> None:
        self.stop(list(self.procs), grace_s)


class Processes:
    """Processes by name outside a :class:`ProcessSet` (a restarted node, the floor's relay),
    as the ``procs`` argument of :func:`set_realtime_priority` and :func:`pin_cpus`; each value
    has a ``pid``."""

    def __init__(self, procs: Mapping[str, Any]):
        self.procs = dict(procs)


#: SCHED_FIFO priority offsets above ``rt_priority`` per node (the control path first).
RT_OFFSETS = {"plant": 2, "controller": 1, "observer": 1, COMPOSED: 1, "pid": 1, "recorder": 0}


def _for_each_thread(procs: ProcessSet, settings: Mapping[str, Any], apply) -> list[str]:
    """``apply(tid, value)`` on every thread of each process named in ``settings``; returns the
    problems (the first one per process)."""
    problems = []
    for name, value in settings.items():
        p = procs.procs.get(name)
        if p is None:
            continue
        try:
            tids = [int(t) for t in os.listdir(f"/proc/{p.pid}/task")]
        except OSError as exc:
            problems.append(f"{name}: {exc}")
            continue
        for tid in tids:
            try:
                apply(tid, value)
            except (OSError, AttributeError) as exc:
                problems.append(f"{name}: {exc}")
                break
    return problems


def set_realtime_priority(procs: ProcessSet, base: int) -> list[str]:
    """Give every thread of the node processes a SCHED_FIFO priority (``base`` + offset).

    Returns the problems (empty when all succeeded); needs CAP_SYS_NICE (root). The kernel's
    RT throttling (``sched_rt_runtime_us``) still leaves the rest of the machine its share.
    """
    return _for_each_thread(
        procs, {name: base + RT_OFFSETS.get(name, 0) for name in procs.procs},
        lambda tid, prio: os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(prio)))


def cpu_plan(process_names: Iterable[str], cpus: Iterable[int]) -> dict[str, int]:
    """Which CPU each realtime process runs on: the plant on one, the controller side on
    another, the recorder on a third if there is one, else beside the plant (whose priority is
    higher, so the recorder takes what the plant leaves). Empty with fewer than two CPUs."""
    cpus = sorted(cpus)
    if len(cpus) < 2:
        return {}
    plan = {}
    for name in process_names:
        if name == "plant":
            plan[name] = cpus[0]
        elif name == "recorder":
            plan[name] = cpus[2] if len(cpus) > 2 else cpus[0]
        else:                                   # observer, controller, pid, composed
            plan[name] = cpus[1]
    return plan


def pin_cpus(procs: ProcessSet, plan: Mapping[str, int]) -> list[str]:
    """Bind every thread of each planned process to its CPU; returns the problems.

    Each process then keeps its caches and the plant and the controller never wait for each
    other's core: less CPU per period and a shorter latency tail (docs/design.md, "The realtime
    budget")."""
    return _for_each_thread(procs, plan, lambda tid, cpu: os.sched_setaffinity(tid, {cpu}))


def check_alive(procs: ProcessSet, when: str, only: list[str] | None = None) -> None:
    """Raise :class:`LaunchError` for the first process that has exited (of ``only``, if
    given), naming it, its status, ``when`` and the tail of its stderr."""
    for p in procs.exited():
        if only is not None and p.name not in only:
            continue
        tail = p.stderr_tail()
        raise LaunchError(
            f"{p.name} exited with status {p.poll()} {when}"
            + (f":\n{tail}" if tail else f" (no output; logs in {procs.log_dir})"))
