"""What every flexmpc node shares: QoS, diagnostics, statistics, the process entry point.

- :func:`qos` turns the plain QoS dicts of :mod:`flexmpc_ros.recording.topics` into
  ``rclpy.qos.QoSProfile`` (one source for nodes, recorder and recordings). Publishers and
  subscriptions are created with ``QoSOverridingOptions.with_default_policies()``, so every
  topic's history/depth/reliability/durability is also a (read-only) ROS parameter
  ``qos_overrides.<topic>.<publisher|subscription>.<policy>``, as in rclcpp.
- :class:`Diagnostics` publishes ``diagnostic_msgs/DiagnosticArray`` on ``/diagnostics`` from a
  steady-clock timer (wall time, also under ``use_sim_time``), one status per node with its
  loop rate, deadline misses, stale/invalid inputs, solver figures, and the matched-endpoint
  counts that the launcher reads to know the graph is connected.
- :func:`run_node` is the Jazzy ``main`` pattern (init, EventsExecutor, spin, interrupt
  handling, destroy, try_shutdown). SIGINT and SIGTERM both shut the context down (rclpy's
  default signal handlers); the loop then leaves the executor and the node's ``close()`` runs.
  ``EventsExecutor.spin()`` of this rclpy (7.1) does not return after a signal (it spins at
  full CPU), so the loop runs ``spin_until_future_complete(done, timeout_sec=0.1)``.
"""
from __future__ import annotations

import contextlib
import gc
import inspect
import math
import os
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.qos_overriding_options import QoSOverridingOptions
from rclpy.task import Future

from ..recording import topics as T
from ..recording.topics import DURATION_INFINITE, default_qos, validate_qos

OK, WARN, ERROR, STALE = 0, 1, 2, 3
NS_PER_S = 1_000_000_000

#: Exit status of a node whose parameters were refused at start or which failed to set up.
EXIT_START_FAILURE = 1

_HISTORY = {
    "system_default": HistoryPolicy.SYSTEM_DEFAULT,
    "keep_last": HistoryPolicy.KEEP_LAST,
    "keep_all": HistoryPolicy.KEEP_ALL,
}
_RELIABILITY = {
    "system_default": ReliabilityPolicy.SYSTEM_DEFAULT,
    "reliable": ReliabilityPolicy.RELIABLE,
    "best_effort": ReliabilityPolicy.BEST_EFFORT,
    "best_available": ReliabilityPolicy.BEST_AVAILABLE,
}
_DURABILITY = {
    "system_default": DurabilityPolicy.SYSTEM_DEFAULT,
    "transient_local": DurabilityPolicy.TRANSIENT_LOCAL,
    "volatile": DurabilityPolicy.VOLATILE,
    "best_available": DurabilityPolicy.BEST_AVAILABLE,
}
_LIVELINESS = {
    "system_default": LivelinessPolicy.SYSTEM_DEFAULT,
    "automatic": LivelinessPolicy.AUTOMATIC,
    "manual_by_topic": LivelinessPolicy.MANUAL_BY_TOPIC,
    "best_available": LivelinessPolicy.BEST_AVAILABLE,
}


def _duration(d: dict) -> Duration | None:
    if d == DURATION_INFINITE:
        return None
    return Duration(seconds=d["sec"], nanoseconds=d["nsec"])


def qos_from_dict(d: Mapping) -> QoSProfile:
    """``rclpy.qos.QoSProfile`` of a QoS dict in rosbag2's vocabulary (recording.topics).

    Raises
    ------
    ValueError
        For an invalid dict or a policy rclpy cannot express (e.g. ``unknown``).
    """
    d = validate_qos(dict(d))
    try:
        kwargs = {
            "history": _HISTORY[d["history"]],
            "depth": d["depth"],
            "reliability": _RELIABILITY[d["reliability"]],
            "durability": _DURABILITY[d["durability"]],
            "liveliness": _LIVELINESS[d["liveliness"]],
            "avoid_ros_namespace_conventions": d["avoid_ros_namespace_conventions"],
        }
    except KeyError as exc:
        raise ValueError(f"QoS policy value {exc} cannot be used by a node") from None
    for key in ("deadline", "lifespan", "liveliness_lease_duration"):
        dur = _duration(d[key])
        if dur is not None:
            kwargs[key] = dur
    return QoSProfile(**kwargs)


#: History depth of the publishers of the 1 kHz topics: one second of messages, so that a
#: reliable subscriber that stalls (the recorder, on a loaded machine) gets every message
#: resent instead of losing what a depth of 10 (10 ms) would have overwritten. Subscribers of
#: the control path keep the table's depth (they only want the newest).
#: Operating modes of the graph: lockstep (simulated time) and realtime (1 kHz wall clock).
MODES = ("lockstep", "realtime")

PUBLISHER_DEPTH = 1000


def pub_qos(topic: str) -> QoSProfile:
    """QoS of a node's publisher of a per-period topic: the table's, depth ``PUBLISHER_DEPTH``."""
    return qos(topic, depth=PUBLISHER_DEPTH)


def qos(topic: str, depth: int | None = None, mode: str = "lockstep",
        control_reader: bool = False) -> QoSProfile:
    """The QoS of a project topic (design.md's table), optionally with another depth; a reader
    on the control path in ``mode`` (see :func:`~flexmpc_ros.recording.topics.default_qos`)."""
    d = default_qos(topic, mode, control_reader)
    if depth is not None:
        d["depth"] = int(depth)
    return qos_from_dict(d)


def qos_to_dict(profile: QoSProfile) -> dict:
    """Inverse of :func:`qos_from_dict` for the policies the recordings store."""
    inv = {
        "history": {v: k for k, v in _HISTORY.items()},
        "reliability": {v: k for k, v in _RELIABILITY.items()},
        "durability": {v: k for k, v in _DURABILITY.items()},
    }
    return T.qos_profile(
        history=inv["history"].get(profile.history, "keep_last"),
        depth=int(profile.depth),
        reliability=inv["reliability"].get(profile.reliability, "reliable"),
        durability=inv["durability"].get(profile.durability, "volatile"),
    )


QOS_OVERRIDES = QoSOverridingOptions.with_default_policies


# ---------------------------------------------------------------------- statistics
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


def fmt(v) -> str:
    """A diagnostic value as text (floats with 6 significant digits, NaN as ``nan``)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


# ---------------------------------------------------------------------- diagnostics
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
    """

    def __init__(
        self,
        node: Node,
        status: Callable[[], tuple[int, str, dict]],
        period_s: float = 0.2,
        endpoints: Callable[[], dict[str, int]] | None = None,
        stamp_ns: Callable[[], int] | None = None,
    ):
        self._node = node
        self._stamp_ns = stamp_ns
        self._status = status
        self._endpoints = endpoints
        self.name = node.get_fully_qualified_name().lstrip("/")
        self.hardware_id = f"flexmpc_ros pid {os.getpid()}"
        self._pub = node.create_publisher(DiagnosticArray, T.node_topic(T.DIAGNOSTICS),
                                          qos(T.DIAGNOSTICS))
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._timer = node.create_timer(float(period_s), self.publish, clock=steady)
        self._last_endpoints: dict[str, int] | None = None
        if endpoints is not None:  # report a change of the graph at once (the launcher waits)
            self._watch = node.create_timer(0.02, self._check_endpoints, clock=steady)
        self.published = 0

    def _check_endpoints(self) -> None:
        if self._endpoints() != self._last_endpoints:
            self.publish()

    def publish(self) -> None:
        """Publish the node's status now."""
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


def endpoint_counts(publishers: Mapping[str, object], subscriptions: Mapping[str, object]):
    """A callable reporting matched counts: ``{"pub <topic>": n, "sub <topic>": m}``."""

    def counts() -> dict[str, int]:
        out = {f"pub {t}": p.get_subscription_count() for t, p in publishers.items()}
        out.update({f"sub {t}": s.get_publisher_count() for t, s in subscriptions.items()})
        return out

    return counts


def with_message_info(fn: Callable[[object, dict], None]):
    """A subscription callback that gets the message and its message info (a dict with
    ``source_timestamp``, ``received_timestamp`` [ns], ...), under any executor.

    rclpy passes the message info to a callback whose signature takes two arguments.
    ``SingleThreadedExecutor`` then calls ``callback(msg, info)``; the ``EventsExecutor`` of
    rclpy 7.1 (Jazzy) calls ``callback((msg, info))``, one tuple. The wrapper takes both forms.
    """
    def call(*args):
        if len(args) == 1:
            args = args[0]
        fn(args[0], args[1])

    call.__signature__ = inspect.Signature([
        inspect.Parameter("msg", inspect.Parameter.POSITIONAL_ONLY),
        inspect.Parameter("info", inspect.Parameter.POSITIONAL_ONLY),
    ])
    return call


def stamp_ns_of(msg_time) -> int:
    """``builtin_interfaces/Time`` -> integer nanoseconds."""
    return int(msg_time.sec) * NS_PER_S + int(msg_time.nanosec)


def wall_ns() -> int:
    """System (ROS wall) time [ns], the clock of realtime stamps."""
    return time.time_ns()


# ---------------------------------------------------------------------- entry point
class FlexNode(Node):
    """A node the :func:`run_node` loop can stop.

    ``finished`` ends the loop, ``exit_code`` is the process status, :meth:`request_stop` is
    called on SIGINT/SIGTERM (default: finish at once; the recorder first drains its queues),
    :meth:`close` releases resources after the loop (the context is still valid, so a node may
    publish a last status there).
    """

    exit_code: int = 0
    stop_requested: bool = False
    _done: Future | None = None

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.t_created = time.monotonic()

    def input_age_s(self, last_rx: float | None) -> tuple[float, bool]:
        """Seconds since the last input (``last_rx``, monotonic) or, if none came yet, since
        the node was created; and whether one came."""
        if last_rx is None:
            return time.monotonic() - self.t_created, False
        return time.monotonic() - last_rx, True

    @property
    def done_future(self) -> Future:
        """Completed when the node is finished (the executor then returns at once)."""
        if self._done is None:
            self._done = Future()
        return self._done

    @property
    def finished(self) -> bool:
        return self._done is not None and self._done.done()

    @finished.setter
    def finished(self, value: bool) -> None:
        if value and not self.done_future.done():
            self.done_future.set_result(True)

    def request_stop(self) -> None:
        """A stop signal arrived: finish (override to drain first)."""
        self.stop_requested = True
        self.finished = True

    def close(self) -> None:
        """Release resources (files, a last diagnostics message)."""


def run_node(factory: Callable[[], FlexNode | tuple[FlexNode, ...]],
             args: list[str] | None = None) -> int:
    """Run one node, or several nodes composed in one process, until they finish or
    SIGINT/SIGTERM arrives.

    Parameters
    ----------
    factory : callable
        Builds the node, or a tuple of nodes that share this process and its executor (after
        ``rclpy.init``). A ``ValueError`` or ``OSError`` raised there is a start failure: its
        message goes to stderr and the exit status is :data:`EXIT_START_FAILURE`.
    args : list of str, optional
        Command-line arguments (``--ros-args ...``); default ``sys.argv``.

    Returns
    -------
    int
        Exit status: the first nonzero ``exit_code`` of the nodes (0 unless one failed).

    Notes
    -----
    The process installs its own SIGINT/SIGTERM handlers (rclpy's are disabled with
    ``SignalHandlerOptions.NO``): the first signal calls ``request_stop()`` of every node and
    the loop runs on until all of them say ``finished`` (so the recorder can take what is still
    queued); a second signal stops at once. The handler runs in the main thread, at most 0.1 s
    after the signal (the executor returns to Python at least that often).
    """
    import signal

    from rclpy.experimental import EventsExecutor
    from rclpy.signals import SignalHandlerOptions

    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: BLE001 - rcl rejects the --ros-args: say why, exit nonzero
        print(f"{_prog()}: cannot start: {exc}", file=sys.stderr, flush=True)
        return EXIT_START_FAILURE
    nodes: tuple[FlexNode, ...] = ()
    hits = {"n": 0}

    def on_signal(signum, _frame):
        hits["n"] += 1
        if not nodes or hits["n"] > 1:
            raise KeyboardInterrupt
        for n in nodes:
            n.request_stop()

    def exit_code() -> int:
        return next((n.exit_code for n in nodes if n.exit_code), 0)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    rc = 0
    try:
        try:
            made = factory()
            nodes = made if isinstance(made, tuple) else (made,)
        except (ValueError, OSError) as exc:
            print(f"{_prog()}: cannot start: {exc}", file=sys.stderr, flush=True)
            return EXIT_START_FAILURE
        executor = EventsExecutor()
        for n in nodes:
            executor.add_node(n)
        # what exists now lives as long as the nodes: keep it out of the collector's scans
        # (shorter pauses in the 1 kHz loop)
        gc.freeze()
        while rclpy.ok():
            pending = [n for n in nodes if not n.finished]
            if not pending:
                break
            # the executor's own loop (cheaper per event than spin_once from Python); the
            # timeout hands control back so that a signal handler can run
            executor.spin_until_future_complete(pending[0].done_future, timeout_sec=0.1)
        rc = exit_code()
    except (KeyboardInterrupt, ExternalShutdownException):
        rc = exit_code()
    finally:
        try:
            _wait_for_acks(nodes)
            for n in nodes:
                try:
                    n.close()
                finally:
                    n.destroy_node()
        finally:
            rclpy.try_shutdown()
            for s, h in old.items():
                signal.signal(s, h)
    return rc


#: How long a process that stops waits, over all its publishers, for its reliable readers to
#: acknowledge what it published [s].
ACK_WAIT_S = 1.0


def _wait_for_acks(nodes) -> None:
    """Before a node's writers go away, let its reliable readers take what they still lack.

    A reader that fell behind (the recorder on a loaded machine) is repaired by resends from the
    writer's history; once the process exits that history is gone and the tail of the run would
    be lost from the recording without any reader noticing. Bounded by :data:`ACK_WAIT_S` in
    all, so a dead reader cannot hold a stop up.
    """
    deadline = time.monotonic() + ACK_WAIT_S
    for n in nodes:
        for pub in list(n.publishers):
            left = deadline - time.monotonic()
            if left <= 0:
                return
            with contextlib.suppress(Exception):
                pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))


def _prog() -> str:
    return os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "flexmpc node"


# ---------------------------------------------------------------------- shared inputs
class ReferenceInput:
    """The ``/flexmpc/reference`` subscription of a controller (transient local, keep last 1).

    A reference is accepted when its names are ``[crank]`` and it has one finite position;
    anything else is refused and counted (the previous reference stays in force).

    Attributes
    ----------
    q_ref_rad : float or None
        The reference in force (None until one arrived).
    n_received, n_refused : int
    """

    def __init__(self, node: Node, on_new: Callable[[], None] | None = None):
        from sensor_msgs.msg import JointState

        self.q_ref_rad: float | None = None
        self.n_received = 0
        self.n_refused = 0
        self._on_new = on_new
        self.sub = node.create_subscription(
            JointState, T.node_topic(T.REFERENCE), self._on_msg, qos(T.REFERENCE),
            qos_overriding_options=QOS_OVERRIDES(),
        )

    def _on_msg(self, msg) -> None:
        self.n_received += 1
        if tuple(msg.name) != T.COMMAND_NAMES or len(msg.position) != 1 or not math.isfinite(
            msg.position[0]
        ):
            self.n_refused += 1
            return
        self.q_ref_rad = float(msg.position[0])
        if self._on_new is not None:
            self._on_new()


def state_from_estimate(position, velocity, n_elastic: int) -> np.ndarray:
    """The observer's augmented ``x_hat`` from a ``/flexmpc/state_estimate`` message.

    Inverse of :func:`flexmpc_ros.recording.content.state_estimate`: the message holds
    ``position = [q_enc, q, u(n_el), d...]`` and ``velocity = [dq_enc, dq, du(n_el), 0...]``;
    the state is ``[du(n_el), dq, u(n_el), q, d...]``.

    Parameters
    ----------
    position, velocity : array, shape ``(2 + n_elastic + n_d,)``
    n_elastic : int

    Returns
    -------
    ndarray, shape ``(2 * n_elastic + 2 + n_d,)``
    """
    pos = np.asarray(position, dtype=float)
    vel = np.asarray(velocity, dtype=float)
    ne = int(n_elastic)
    d = pos[2 + ne:]
    return np.concatenate([vel[2:2 + ne], vel[1:2], pos[2:2 + ne], pos[1:2], d])
