"""CPU time of processes from ``/proc`` (Linux), for the per-period CPU budget of a graph.

``/proc/<pid>/stat`` gives user and system time in clock ticks (usually 10 ms); over a 10 s
run that resolves 0.1 % of a core. A process that has exited reads as ``None``.
"""
from __future__ import annotations

import os
import time
from collections.abc import Mapping

_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of ``pid`` so far [s], or None if it is gone."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            text = f.read()
    except OSError:
        return None
    # the command name (field 2) is in parentheses and may hold spaces: split after it
    fields = text[text.rindex(b")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) * _TICK_S


class CpuMeter:
    """Cores used by each named process between the first and the latest :meth:`sample`.

    Sample often enough that the last sample of a process falls shortly before it exits.
    """

    def __init__(self, pids: Mapping[str, int]):
        self.pids = dict(pids)
        self._first: dict[str, tuple[float, float]] = {}
        self._last: dict[str, tuple[float, float]] = {}

    def sample(self) -> None:
        now = time.monotonic()
        for name, pid in self.pids.items():
            c = cpu_seconds(pid)
            if c is None:
                continue
            self._first.setdefault(name, (now, c))
            self._last[name] = (now, c)

    def cores(self) -> dict[str, float]:
        """Mean cores per process over its sampled window (processes sampled twice or more)."""
        out = {}
        for name, (t0, c0) in self._first.items():
            t1, c1 = self._last[name]
            if t1 - t0 > 0:
                out[name] = (c1 - c0) / (t1 - t0)
        return out
