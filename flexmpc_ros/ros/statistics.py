"""Running figures of a node: event rates and the spread of latencies and solve times."""
from __future__ import annotations

import math
import time
from collections import deque

import numpy as np


class RateMeter:
    """Events per second over about the last ``window_s`` of wall time (steady clock).

    :meth:`tick` only counts (it runs once per period); :meth:`rate_hz` keeps a snapshot of
    the count at each call and divides the events since the oldest snapshot within the window
    by the time between them, so the figure is as fresh as the calls that read it.
    """

    def __init__(self, window_s: float = 1.0):
        self.window_s = float(window_s)
        self.count = 0
        self._marks: deque[tuple[float, int]] = deque()

    def tick(self, t: float | None = None) -> None:
        self.count += 1

    def rate_hz(self, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        marks = self._marks
        marks.append((now, self.count))
        while len(marks) > 2 and now - marks[1][0] >= self.window_s:
            marks.popleft()
        t0, c0 = marks[0]
        return (self.count - c0) / (now - t0) if now > t0 else 0.0


class Samples:
    """Last ``n`` samples of a figure (latency, solve time) with median / p99 / max."""

    def __init__(self, n: int = 2000):
        self._buf = np.full(int(n), np.nan)
        self._i = 0
        self.count = 0

    def add(self, v: float) -> None:
        self._buf[self._i] = v
        self._i = (self._i + 1) % self._buf.size
        self.count += 1

    def stats(self, scale: float = 1.0) -> dict[str, float]:
        vals = self._buf[np.isfinite(self._buf)]
        if vals.size == 0:
            return {"median": math.nan, "p99": math.nan, "max": math.nan}
        return {
            "median": float(np.median(vals)) * scale,
            "p99": float(np.percentile(vals, 99.0)) * scale,
            "max": float(np.max(vals)) * scale,
        }
