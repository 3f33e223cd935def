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
        """Median, 99th percentile (linear between ranks, as ``np.percentile``) and maximum.

        The order statistics come from one ``np.partition`` of the samples, not from a sort
        per figure: a node's status reads several of these windows, and it is published
        within a realtime period's slack.
        """
        vals = self._buf[np.isfinite(self._buf)]
        n = vals.size
        if n == 0:
            return {"median": math.nan, "p99": math.nan, "max": math.nan}
        m_lo, m_hi = (n - 1) // 2, n // 2
        rank = 0.99 * (n - 1)
        p_lo, p_hi = math.floor(rank), math.ceil(rank)
        part = np.partition(vals, sorted({m_lo, m_hi, p_lo, p_hi, n - 1}))
        lo, hi = float(part[p_lo]), float(part[p_hi])
        return {
            "median": 0.5 * (float(part[m_lo]) + float(part[m_hi])) * scale,
            "p99": (lo + (hi - lo) * (rank - p_lo)) * scale,
            "max": float(part[n - 1]) * scale,
        }
