"""``/diagnostics`` of a node.

:class:`Diagnostics` publishes ``diagnostic_msgs/DiagnosticArray`` on ``/diagnostics`` from a
steady-clock timer (wall time, also under ``use_sim_time``), one status per node with its loop
rate, deadline misses, stale/invalid inputs, solver figures, and the matched-endpoint counts
(:func:`endpoint_counts`) that the launcher reads to know the graph is connected.
"""
from __future__ import annotations

import os
from collections import deque
from collections.abc import Callable, Mapping

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.node import Node

from ..recording import topics
from ..recording.messages import ERROR, NS_PER_S, OK, STALE, WARN
from .qos import qos

__all__ = ["ERROR", "OK", "STALE", "WARN", "Diagnostics", "endpoint_counts", "fmt"]


def fmt(v) -> str:
    """A diagnostic value as text (floats with 6 significant digits, NaN as ``nan``)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


class CounterReport:
    """What a node's warning counters did since its last status.

    :meth:`news` takes the counters now (name -> count), remembers them and returns
    ``"since last report: 3 stale inputs, 1 safe commands"`` for the ones that grew, or None:
    a status then warns once per burst of trouble instead of as long as a count is nonzero.
    """

    def __init__(self):
        self._last: dict[str, int] = {}

    def news(self, now: Mapping[str, int]) -> str | None:
        grown = {k: v - self._last.get(k, 0) for k, v in now.items()}
        self._last = dict(now)
        parts = [f"{v} {k.replace('_', ' ')}" for k, v in grown.items() if v > 0]
        return "since last report: " + ", ".join(parts) if parts else None


class Diagnostics:
    """Periodic ``/diagnostics`` publisher of one node.

    Parameters
    ----------
    node : rclpy.node.Node
    status : callable
        ``status() -> (level, message, values)``: level ``OK``/``WARN``/``ERROR``/``STALE``,
        a message a person understands, and ``{key: value}`` (values become text).
    period_s : float
        Publishing period [s] of wall time (steady clock, so it runs under ``use_sim_time``).
    endpoints : callable, optional
        ``endpoints() -> {key: matched count}``; added to the values as
        ``matched <pub|sub> <topic>`` (read by the launcher's connectivity check).
    stamp_ns : callable, optional
        ``stamp_ns() -> int``: the header stamp [ns]; default the node's clock (simulated
        under ``use_sim_time``). The lockstep plant, the source of simulated time, gives its
        own simulated time, so that a run's statuses share the time base of its data.
    deferred : bool
        A node with a deadline (realtime): when the period comes the status is only marked
        due and goes out at the node's next :func:`publish_due` (at the latest one period
        later, from the timer, if the node's loop has stopped).
    """

    def __init__(
        self,
        node: Node,
        status: Callable[[], tuple[int, str, dict]],
        period_s: float = 0.2,
        endpoints: Callable[[], dict[str, int]] | None = None,
        stamp_ns: Callable[[], int] | None = None,
        deferred: bool = False,
    ):
        self._node = node
        self._stamp_ns = stamp_ns
        self._status = status
        self._endpoints = endpoints
        self.name = node.get_fully_qualified_name().lstrip("/")
        self.hardware_id = f"flexmpc_ros pid {os.getpid()}"
        self._pub = node.create_publisher(DiagnosticArray, topics.node_topic(topics.DIAGNOSTICS),
                                          qos(topics.DIAGNOSTICS))
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.deferred = deferred
        self._timer = node.create_timer(float(period_s), self._on_period, clock=steady)
        self._last_endpoints: dict[str, int] | None = None
        if endpoints is not None:  # report a change of the graph at once (the launcher waits)
            self._watch = node.create_timer(0.02, self._check_endpoints, clock=steady)
        self.published = 0

    def _on_period(self) -> None:
        # deferred and still due from the last period: no control period's slack came
        if not self.deferred or self in _DUE:
            self.publish()
        else:
            _DUE.append(self)

    def _check_endpoints(self) -> None:
        if self._endpoints() != self._last_endpoints:
            self.publish()

    def publish(self) -> None:
        """Publish the node's status now."""
        if self in _DUE:
            _DUE.remove(self)
        level, message, values = self._status()
        st = DiagnosticStatus()
        st.level = bytes([int(level) & 0xFF])
        st.name = self.name
        st.message = message
        st.hardware_id = self.hardware_id
        kv = [KeyValue(key=k, value=fmt(v)) for k, v in values.items()]
        if self._endpoints is not None:
            self._last_endpoints = counts = self._endpoints()
            kv += [KeyValue(key=f"matched {k}", value=str(v)) for k, v in counts.items()]
        st.values = kv
        arr = DiagnosticArray()
        if self._stamp_ns is None:
            arr.header.stamp = self._node.get_clock().now().to_msg()
        else:
            arr.header.stamp.sec, arr.header.stamp.nanosec = divmod(int(self._stamp_ns()), NS_PER_S)
        arr.status = [st]
        self._pub.publish(arr)
        self.published += 1

    def wait_delivered(self, timeout_s: float = 1.0) -> bool:
        """Block until subscribers acknowledged what was published (reliable QoS)."""
        return self._pub.wait_for_all_acked(Duration(seconds=timeout_s))


#: Statuses of this process waiting for the slack of a control period (deferred ones).
_DUE: deque[Diagnostics] = deque()


def publish_due() -> None:
    """Publish the status that has waited longest in this process, if one is due.

    A node with a deadline calls this at the end of its period's work (the realtime plant
    after its tick, the controller side after its command). A status costs several hundred
    microseconds of Python (the values, their text, the message), as much as the period's
    control work; published from its own timer it lands at a random point of the period and
    delays the next measurement's answer past the deadline whenever it lands just before it.
    Published here, it takes the slack that follows the answer, one status per period, so that
    two nodes composed in one process never spend two in one period.
    """
    if _DUE:
        _DUE.popleft().publish()


def endpoint_counts(publishers: Mapping[str, object], subscriptions: Mapping[str, object]):
    """A callable reporting matched counts: ``{"pub <topic>": n, "sub <topic>": m}``."""

    def counts() -> dict[str, int]:
        out = {f"pub {t}": p.get_subscription_count() for t, p in publishers.items()}
        out.update({f"sub {t}": s.get_publisher_count() for t, s in subscriptions.items()})
        return out

    return counts
