"""recorder_node: records the flexmpc topics to a rosbag2-compatible MCAP file.

Subscribes to every topic raw (CDR bytes, no deserialization) and writes them with
:class:`flexmpc_ros.recording.bag.BagWriter`:

- rosbag2's times: ``log_time`` = when the recorder took the message, on the node's clock
  (system time; simulated time under ``use_sim_time``, as rosbag2 does), ``publish_time`` = when
  it was sent: the DDS source timestamp of the sample (message info). That timestamp is wall
  time; under ``use_sim_time`` the recording's times are all simulated, so the publish time is
  the simulated receive time less the transport delay measured on the wall clock (receipt minus
  source timestamp). Either way ``publish_time <= log_time``, and the file's metadata
  ``flexmpc_time`` names its time base (``simulated`` or ``wall``);
- subscriptions with the topic's QoS (reliable where the publishers are reliable, transient
  local for ``/flexmpc/reference`` so the latched reference is recorded) and a deep queue
  (``depth``, default 10000 messages, 10 s of a 1 kHz topic) so that a stall of the recorder
  loses nothing;
- the chunk in progress is flushed every ``flush_period_s`` (default 0.1 s), so a SIGKILL loses
  at most that much;
- on SIGINT/SIGTERM it keeps taking messages until none arrived for ``drain_s`` (at most
  ``max_drain_s``), then writes the summary and closes the file; the exit status is 0;
- an unwritable path at start, or a write error later (disk full), is reported on stderr and
  ``/diagnostics`` (ERROR) and the recorder exits with status 1; other nodes are unaffected.

Lost messages are counted from the middleware's ``message_lost`` events and reported as
``messages_lost`` in the recorder's diagnostics (which :func:`flexmpc_ros.analysis.runs.
realtime_metrics` reads).

Topic names: the recorder subscribes by the nodes' names (:func:`~flexmpc_ros.recording.
topics.node_topic`), which resolve in its namespace and through its remaps, and records each
topic under that resolved name, as rosbag2 does (``/rig2/flexmpc/plant_state``). The metadata
record ``flexmpc_topics`` maps each project topic to its name in the file, so that the reader
gives the analysis the project's names whatever the namespace.

Live view: with ``foxglove_port`` set, the recorder also serves every topic it takes over the
Foxglove WebSocket protocol (:mod:`flexmpc_ros.ros.liveview`).
"""
from __future__ import annotations

import contextlib
import json
import math
import sys
import time
from dataclasses import dataclass, field

from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import InvalidHandle

from ..config import validate_fields
from ..recording import topics
from ..recording.bag import TOPIC_NAMES_METADATA_NAME, BagWriter
from ..recording.topics import TOPIC_TYPES, default_qos
from .diagnostics import ERROR, OK, WARN, Diagnostics, endpoint_counts
from .node import EXIT_START_FAILURE, FlexNode, run_node, with_message_info
from .params import ConfigParameters
from .qos import qos


def _msg_class(type_name: str):
    from diagnostic_msgs.msg import DiagnosticArray
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState

    classes = {topics.JOINT_STATE: JointState, topics.DIAGNOSTIC_ARRAY: DiagnosticArray,
               topics.CLOCK_TYPE: Clock}
    return classes[type_name]


@dataclass(frozen=True)
class RecorderConfig:
    """Settings of :class:`RecorderNode`."""

    path: str = field(default="", metadata={"doc": "output MCAP file (required)", "unit": ""})
    topics: str = field(
        default="",
        metadata={"doc": "comma-separated project topics to record, e.g. /flexmpc/measurement "
                  "(recorded under the node's namespace and remaps; empty: all flexmpc topics)",
                  "unit": ""},
    )
    flush_period_s: float = field(
        default=0.1,
        metadata={"doc": "end the chunk in progress and hand it to the OS this often (what a "
                  "SIGKILL can lose)", "unit": "s", "min": 0.001, "max": 60.0},
    )
    depth: int = field(
        default=10000,
        metadata={"doc": "subscription queue depth per topic (keep last)", "unit": "messages",
                  "min": 1, "max": 1_000_000},
    )
    compression: str = field(
        default="zstd", metadata={"doc": "chunk compression: zstd, lz4 or none", "unit": ""}
    )
    run_metadata: str = field(
        default="",
        metadata={"doc": "JSON object written as the recording's 'flexmpc_run' metadata",
                  "unit": ""},
    )
    drain_s: float = field(
        default=0.2,
        metadata={"doc": "after a stop signal, close once no message arrived for this long",
                  "unit": "s", "min": 0.0, "max": 10.0},
    )
    max_drain_s: float = field(
        default=2.0,
        metadata={"doc": "after a stop signal, close after this long at the latest", "unit": "s",
                  "min": 0.0, "max": 60.0},
    )
    diagnostics_period_s: float = field(
        default=0.2,
        metadata={"doc": "period of the /diagnostics status", "unit": "s", "min": 0.01,
                  "max": 60.0},
    )
    foxglove_port: int = field(
        default=0,
        metadata={"doc": "serve the recorded topics live over the Foxglove WebSocket protocol "
                  "on this TCP port (0: no live view)", "unit": "", "min": 0, "max": 65535},
    )
    foxglove_host: str = field(
        default="127.0.0.1",
        metadata={"doc": "address the live view listens on (0.0.0.0: every interface)",
                  "unit": ""},
    )

    def __post_init__(self):
        validate_fields(self)
        if not isinstance(self.path, str) or not self.path:
            raise ValueError(f"RecorderConfig.path must be a file name, got {self.path!r}")
        for t in self.topic_list:
            if not t.startswith("/"):
                raise ValueError(f"RecorderConfig.topics must be absolute names, got {t!r}")
            if t not in TOPIC_TYPES:
                raise ValueError(
                    f"RecorderConfig.topics: unknown topic {t!r}; expected some of "
                    f"{sorted(TOPIC_TYPES)}"
                )
        if (not isinstance(self.foxglove_port, int) or isinstance(self.foxglove_port, bool)
                or not 0 <= self.foxglove_port <= 65535):
            raise ValueError(
                f"RecorderConfig.foxglove_port must be a TCP port 1..65535 or 0 (no live view), "
                f"got {self.foxglove_port!r}")
        if not isinstance(self.foxglove_host, str) or not self.foxglove_host.strip():
            raise ValueError(
                f"RecorderConfig.foxglove_host must be an address, got {self.foxglove_host!r}")
        if self.compression not in ("zstd", "lz4", "none"):
            raise ValueError(
                f"RecorderConfig.compression must be zstd, lz4 or none, got {self.compression!r}"
            )
        for name in ("flush_period_s", "drain_s", "max_drain_s", "diagnostics_period_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"RecorderConfig.{name} must be a finite number, got {v!r}")
        if self.run_metadata:
            try:
                md = json.loads(self.run_metadata)
            except ValueError as exc:
                raise ValueError(f"RecorderConfig.run_metadata is not JSON: {exc}") from None
            if not isinstance(md, dict):
                raise ValueError(
                    f"RecorderConfig.run_metadata must be a JSON object, got {type(md).__name__}"
                )

    @property
    def topic_list(self) -> tuple[str, ...]:
        items = [t.strip() for t in self.topics.split(",") if t.strip()]
        return tuple(items) if items else tuple(TOPIC_TYPES)


class RecorderNode(FlexNode):
    """Raw subscriptions to the flexmpc topics, written to MCAP (module docstring)."""

    def __init__(self, **kwargs):
        super().__init__("recorder", **kwargs)
        self.params = ConfigParameters(
            self, RecorderConfig, read_only=set(RecorderConfig.__dataclass_fields__) - {
                "flush_period_s", "drain_s", "max_drain_s"},
        )
        cfg = self.params.config
        self.sim_time = bool(self.get_parameter("use_sim_time").value)
        self.bag = BagWriter(cfg.path, compression=cfg.compression,
                             time_base="simulated" if self.sim_time else "wall")
        self.counts: dict[str, int] = {}
        self.lost = 0
        self.swept = 0                  # taken by sweep(): no executor event was left for them
        self.bad_stamps = 0
        self.no_source_time = 0
        self.write_error: str | None = None
        self._rate_mark = (time.monotonic(), 0)     # (time, messages) at the last status
        self._last_msg = time.monotonic()
        self._stop_at: float | None = None
        #: the name of each topic on the graph (namespace and remaps applied)
        self.recorded_as = {t: self.resolve_topic_name(topics.node_topic(t))
                            for t in cfg.topic_list}
        self.live = None
        try:
            if cfg.run_metadata:
                self.bag.add_run_metadata(json.loads(cfg.run_metadata))
            self.bag.add_metadata(TOPIC_NAMES_METADATA_NAME, self.recorded_as)
            for topic, name in self.recorded_as.items():
                self.bag.add_topic(name, TOPIC_TYPES[topic], default_qos(topic))
            if cfg.foxglove_port:
                from .liveview import LiveView

                self.live = LiveView(
                    {name: TOPIC_TYPES[t] for t, name in self.recorded_as.items()},
                    cfg.foxglove_host, cfg.foxglove_port,
                    name=f"flexmpc_ros {self.get_namespace()}")
        except Exception:
            self.bag.close()
            raise
        self._subs = {}
        for topic in cfg.topic_list:
            self.counts[topic] = 0
            events = SubscriptionEventCallbacks(message_lost=self._on_lost)
            self._subs[topic] = self.create_subscription(
                _msg_class(TOPIC_TYPES[topic]), topics.node_topic(topic),
                with_message_info(self._callback(topic)),
                qos(topic, depth=cfg.depth), raw=True, event_callbacks=events,
            )
        self._flush_timer = self.create_timer(
            cfg.flush_period_s, self._on_flush_timer,
            clock=Clock(clock_type=ClockType.STEADY_TIME),
        )
        self._flush_period = cfg.flush_period_s
        self.diagnostics = Diagnostics(
            self, self._status, cfg.diagnostics_period_s,
            endpoint_counts({}, self._subs),
        )
        self.get_logger().info(f"recording {len(self._subs)} topics to {cfg.path}")
        if self.live is not None:
            self.get_logger().info(f"live view (Foxglove WebSocket) at {self.live.url}")

    # ------------------------------------------------------------------ messages
    def _callback(self, topic: str):
        clock = self.get_clock()
        # receive time on the node's clock: simulated under use_sim_time, else the system
        # clock, which time.time_ns reads without building rclpy Time objects
        sim_time = self.sim_time
        wall_ns = time.time_ns
        bag = self.bag
        counts = self.counts
        data_topic = topic != topics.DIAGNOSTICS  # the quiet check after a stop ignores statuses
        name = self.recorded_as[topic]
        live = self.live.sender(name) if self.live is not None else None

        def on_message(data: bytes, info: dict) -> None:
            if self.write_error is not None:
                return
            wall = wall_ns()
            log_ns = clock.now().nanoseconds if sim_time else wall
            sent = info.get("source_timestamp") or 0
            if sent <= 0:  # an rmw without source timestamps: sent when received
                self.no_source_time += 1
                pub_ns = log_ns
            elif sim_time:
                pub_ns = log_ns - max(0, wall - sent)
            else:
                pub_ns = sent
            pub_ns = min(max(pub_ns, 0), log_ns)
            if live is not None:
                live(data, log_ns)
            try:
                bag.write_raw(name, data, log_ns, pub_ns)
            except OSError as exc:
                self._fail(f"cannot write {bag.path}: {exc}")
                return
            except ValueError:  # not CDR (should not happen on a typed topic)
                self.bad_stamps += 1
                return
            counts[topic] += 1
            if data_topic:
                self._last_msg = time.monotonic()

        return on_message

    def sweep(self) -> int:
        """Take whatever the subscriptions still hold and record it; returns how many.

        The executor takes one message per event the middleware signalled. A message whose
        event was consumed by the take of another (a take racing the middleware's count) stays
        in the reader's history with no event left to take it; the last messages of a run
        would then never reach the file. Before the recorder calls the topics quiet it takes
        until every subscription is empty.
        """
        n = 0
        for sub in self._subs.values():
            while True:
                try:
                    with sub.handle:
                        got = sub.handle.take_message(sub.msg_type, sub.raw)
                except InvalidHandle:
                    break
                if got is None:
                    break
                sub.callback(got[0], got[1])
                n += 1
        self.swept += n
        return n

    def _on_lost(self, status) -> None:
        self.lost += int(status.total_count_change)

    def _fail(self, message: str) -> None:
        self.write_error = message
        self.exit_code = EXIT_START_FAILURE
        print(f"recorder_node: {message}", file=sys.stderr, flush=True)
        self.get_logger().error(message)
        try:
            self.diagnostics.publish()
        except Exception:  # noqa: BLE001 - reporting must not mask the write error
            pass
        # stay FAIL_LINGER_S more (statuses every flush) so that the ERROR reaches
        # /diagnostics' readers before the process exits; then finish
        self._fail_at = time.monotonic()

    FAIL_LINGER_S = 0.5
    _fail_at: float | None = None

    def _on_flush_timer(self) -> None:
        upd = self.params.take_update()
        if upd is not None and upd.flush_period_s != self._flush_period:
            self._flush_period = upd.flush_period_s
            self._flush_timer.timer_period_ns = int(upd.flush_period_s * 1e9)
        if self._fail_at is not None:
            with contextlib.suppress(Exception):
                self.diagnostics.publish()
            if time.monotonic() - self._fail_at >= self.FAIL_LINGER_S:
                self.finished = True
            return
        if self.write_error is None and not self.bag.closed:
            try:
                self.bag.flush()
            except OSError as exc:
                self._fail(f"cannot write {self.bag.path}: {exc}")
                return
        if self._stop_at is not None:
            cfg = self.params.config
            now = time.monotonic()
            if now - self._stop_at >= cfg.max_drain_s:
                self.finished = True
            elif now - self._last_msg >= cfg.drain_s and not self.sweep():
                self.finished = True

    # ------------------------------------------------------------------ stop
    def request_stop(self) -> None:
        """Drain: keep recording until the topics went quiet (``drain_s``), then finish."""
        self.stop_requested = True
        if self._stop_at is None:
            self._stop_at = time.monotonic()
        if self.params.config.drain_s <= 0.0:
            self.finished = True

    def close(self) -> None:
        if self.write_error is None and not self.bag.closed:
            with contextlib.suppress(Exception):
                self.sweep()
        if self.live is not None:
            self.live.close()
            self.live = None
        if not self.bag.closed:
            try:
                self.bag.close()
            except OSError as exc:
                self.exit_code = EXIT_START_FAILURE
                print(f"recorder_node: cannot finish {self.bag.path}: {exc}", file=sys.stderr)
        total = sum(self.counts.values())
        if self.write_error is None and self.exit_code == 0:
            self.get_logger().info(f"closed {self.bag.path}: {total} messages, {self.lost} lost")
        else:
            self.get_logger().error(
                f"gave up on {self.bag.path}: {total} messages taken, readable up to its last "
                f"flush; {self.lost} lost")

    def _status(self):
        total = sum(self.counts.values())
        now = time.monotonic()
        t0, n0 = self._rate_mark
        self._rate_mark = (now, total)
        values = {
            "messages": total,
            "messages_lost": self.lost,
            "messages_swept": self.swept,
            "rate_hz": (total - n0) / (now - t0) if now > t0 else 0.0,
            "bad_stamps": self.bad_stamps,
            "no_source_time": self.no_source_time,
            "path": str(self.bag.path),
        }
        if self.live is not None:
            values["live_view"] = self.live.url
        values.update({f"count {t}": n for t, n in self.counts.items()})
        if self.write_error is not None:
            return ERROR, self.write_error, values
        if self.lost:
            return WARN, f"{self.lost} messages lost", values
        return OK, "recording", values


def main(args=None) -> int:
    """Entry point of the ``recorder_node`` executable."""
    return run_node(RecorderNode, args)


if __name__ == "__main__":
    sys.exit(main())
