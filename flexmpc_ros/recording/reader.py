"""Reading flexmpc recordings (and any rosbag2 MCAP with these types) into numpy arrays.

Messages are decoded by the official path: ``mcap``'s reader with
``mcap_ros2.decoder.DecoderFactory`` (built from the ``ros2msg`` schema stored in the file).

Two reading paths:

- complete file (footer and summary present): ``mcap.reader.make_reader(...)`` with the
  summary, ``iter_decoded_messages`` and ``iter_metadata``;
- file cut short (a killed recorder; no footer) or without a summary: a linear pass with
  ``mcap.stream_reader.StreamReader`` over the records, stopping at the first incomplete record;
  everything before it (schemas, channels, metadata, complete chunks) is kept and
  :attr:`RunData.truncated` is ``True``. ``make_reader(...).iter_messages()`` does not cover this
  case: its summary lookup raises on a file without a footer.
"""
from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from mcap.reader import make_reader
from mcap.records import Channel, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory

from .bag import RUN_METADATA_NAME, TOPIC_NAMES_METADATA_NAME
from .messages import NS_PER_S
from .qos import qos_from_yaml
from .topics import (
    APPLIED_COMMAND,
    CLOCK,
    COMMAND_JOINT,
    COMMAND_NAMES,
    DIAGNOSTICS,
    JOINT_STATE,
    JOINT_STATE_TOPICS,
    PLANT_STATE,
)

MCAP_MAGIC = b"\x89MCAP0\r\n"


class RecordingError(Exception):
    """The file exists but is not a readable MCAP recording."""


@dataclass
class JointSeries:
    """One ``sensor_msgs/JointState`` topic as arrays.

    Attributes
    ----------
    topic : str
    names : tuple of str, shape ``(k,)``
        Joint names in first-seen order (messages with other names are mapped by name).
    stamp_ns, log_time_ns, publish_time_ns : int64 array, shape ``(n,)``
        Header stamp, MCAP receive time and MCAP source time [ns], in file order.
    position, velocity, effort : float array, shape ``(n, k)``
        NaN where a message had no value for that joint (empty array in the message).
    """

    topic: str
    names: tuple[str, ...] = ()
    stamp_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    log_time_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    publish_time_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    position: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    velocity: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))
    effort: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])

    @property
    def t_s(self) -> np.ndarray:
        """Header stamps [s], shape ``(n,)``."""
        return self.stamp_ns.astype(np.float64) / NS_PER_S

    @property
    def log_time_s(self) -> np.ndarray:
        """Receive times [s], shape ``(n,)``."""
        return self.log_time_ns.astype(np.float64) / NS_PER_S

    def index(self, name: str) -> int:
        """Column of joint ``name``; ``KeyError`` naming the available joints."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(
                f"{self.topic} has no joint {name!r}; it has {list(self.names)}"
            ) from None

    def column(self, name: str, field_name: str = "position") -> np.ndarray:
        """Values of joint ``name`` in ``position``, ``velocity`` or ``effort``, shape ``(n,)``."""
        if field_name not in ("position", "velocity", "effort"):
            raise ValueError(
                f"field_name must be 'position', 'velocity' or 'effort', got {field_name!r}"
            )
        if len(self) == 0:
            return np.zeros(0)
        return getattr(self, field_name)[:, self.index(name)]

    def has(self, name: str) -> bool:
        return name in self.names


@dataclass
class DiagnosticSample:
    """One ``diagnostic_msgs/DiagnosticArray``: stamps [ns] and its statuses as dicts."""

    stamp_ns: int
    log_time_ns: int
    statuses: list[dict]


@dataclass
class TopicInfo:
    """A channel of the recording.

    ``topic`` is the project's name of the topic (``/flexmpc/plant_state``), ``recorded_as``
    the channel's name in the file (``/rig2/flexmpc/plant_state`` for a graph in namespace
    ``/rig2``; the same name where the file has no ``flexmpc_topics`` metadata)."""

    topic: str
    type_name: str
    message_encoding: str
    count: int = 0
    qos: list[dict] | str = field(default_factory=list)  # parsed, or the raw text if unparseable
    type_hash: str = ""
    first_log_time_ns: int | None = None
    last_log_time_ns: int | None = None
    recorded_as: str = ""


@dataclass
class RunData:
    """A recording as arrays.

    Attributes
    ----------
    path : str
    metadata : dict
        The ``flexmpc_run`` metadata with values decoded from JSON (raw text if not JSON).
    all_metadata : dict of str to dict
        Every metadata record, raw strings.
    topics : dict of str to TopicInfo
        Every channel, with message counts, by the project's topic names: a recording of a
        graph in a namespace maps its names back through its ``flexmpc_topics`` metadata
        (the namespace is the ``namespace`` entry of ``metadata``).
    joints : dict of str to JointSeries
        Every JointState topic; the project's JointState topics are always present (empty
        when not recorded).
    diagnostics : list of DiagnosticSample
    clock_ns : int64 array, shape ``(m,)``
        ``/clock`` times.
    truncated : bool
        The file ended before its footer (read up to the last complete record).
    decode_errors : int
        Messages that could not be decoded (skipped).
    """

    path: str
    profile: str = ""
    library: str = ""
    metadata: dict[str, Any] = field(default_factory=dict)
    all_metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    topics: dict[str, TopicInfo] = field(default_factory=dict)
    joints: dict[str, JointSeries] = field(default_factory=dict)
    diagnostics: list[DiagnosticSample] = field(default_factory=list)
    clock_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    truncated: bool = False
    decode_errors: int = 0

    def joint(self, topic: str) -> JointSeries:
        """The JointState series of ``topic`` (empty if the topic was not recorded).

        ``/flexmpc/applied_command`` of a recording that carries the applied command in
        plant_state (joint ``crank_command``) is that joint, as the one joint ``crank``.
        """
        got = self.joints.get(topic)
        if got is None and topic == APPLIED_COMMAND:
            ps = self.joints.get(PLANT_STATE)
            if ps is not None and ps.has(COMMAND_JOINT):
                i = ps.index(COMMAND_JOINT)
                return JointSeries(topic, COMMAND_NAMES, ps.stamp_ns, ps.log_time_ns,
                                   ps.publish_time_ns, ps.position[:, i:i + 1],
                                   ps.velocity[:, i:i + 1], ps.effort[:, i:i + 1])
        return got or JointSeries(topic)

    @property
    def time_base(self) -> str | None:
        """``simulated`` or ``wall``: the clock of the file's times (metadata ``flexmpc_time``;
        ``None`` for a recording without it)."""
        return self.all_metadata.get("flexmpc_time", {}).get("time_base")

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())

    @property
    def start_time_ns(self) -> int | None:
        times = [t.first_log_time_ns for t in self.topics.values()]
        times = [t for t in times if t is not None]
        return min(times) if times else None

    @property
    def end_time_ns(self) -> int | None:
        times = [t.last_log_time_ns for t in self.topics.values()]
        times = [t for t in times if t is not None]
        return max(times) if times else None


def decode_run_metadata(data: dict[str, str]) -> dict[str, Any]:
    """Inverse of :func:`flexmpc_ros.recording.bag.encode_run_metadata` (non-JSON kept as text)."""
    out: dict[str, Any] = {}
    for k, v in data.items():
        try:
            out[k] = json.loads(v)
        except (TypeError, ValueError):
            out[k] = v
    return out


class _JointAccumulator:
    def __init__(self, topic: str) -> None:
        self.topic = topic
        self.stamp: list[int] = []
        self.log: list[int] = []
        self.pub: list[int] = []
        self.rows: list[tuple[tuple[str, ...], list, list, list]] = []

    def add(self, msg, log_time: int, publish_time: int) -> None:
        st = msg.header.stamp
        self.stamp.append(int(st.sec) * NS_PER_S + int(st.nanosec))
        self.log.append(int(log_time))
        self.pub.append(int(publish_time))
        self.rows.append((tuple(msg.name), msg.position, msg.velocity, msg.effort))

    def build(self) -> JointSeries:
        names: list[str] = []
        seen: dict[str, int] = {}
        for nm, *_ in self.rows:
            for s in nm:
                if s not in seen:
                    seen[s] = len(names)
                    names.append(s)
        n, k = len(self.rows), len(names)
        first = tuple(names)
        same_names = all(r[0] == first for r in self.rows)
        arrays = []
        for j in range(1, 4):
            values = [r[j] for r in self.rows]
            lens = {len(v) for v in values}
            if same_names and lens == {k}:  # the usual case: one vectorized conversion
                arr = np.asarray(values, dtype=np.float64).reshape(n, k)
            else:  # names differ between messages, or some arrays are empty / short
                arr = np.full((n, k), np.nan)
                for i, (row, v) in enumerate(zip(self.rows, values, strict=True)):
                    cols = [seen[s] for s in row[0]]
                    m = min(len(v), len(cols))
                    if m:
                        arr[i, cols[:m]] = np.asarray(v[:m], dtype=np.float64)
            arrays.append(arr)
        return JointSeries(
            topic=self.topic,
            names=tuple(names),
            stamp_ns=np.asarray(self.stamp, dtype=np.int64),
            log_time_ns=np.asarray(self.log, dtype=np.int64),
            publish_time_ns=np.asarray(self.pub, dtype=np.int64),
            position=arrays[0],
            velocity=arrays[1],
            effort=arrays[2],
        )


def _status_dict(s) -> dict:
    level = s.level
    if isinstance(level, (bytes, bytearray)):
        level = level[0] if level else 0
    return {
        "level": int(level),
        "name": s.name,
        "message": s.message,
        "hardware_id": s.hardware_id,
        "values": {kv.key: kv.value for kv in s.values},
    }


class _Collector:
    """Turns (schema, channel, message) triples into a RunData."""

    def __init__(self, run: RunData) -> None:
        self.run = run
        self.factory = DecoderFactory()
        self.decoders: dict[int, Any] = {}
        self.joints: dict[str, _JointAccumulator] = {}
        self.clock: list[int] = []
        self.topic_of: dict[str, str] = {}  # name in the file -> the project's name

    def channel(self, schema: Schema | None, ch: Channel) -> TopicInfo:
        topic = self.topic_of.get(ch.topic, ch.topic)
        info = self.run.topics.get(topic)
        if info is None:
            qos_text = ch.metadata.get("offered_qos_profiles", "")
            try:
                qos: list[dict] | str = qos_from_yaml(qos_text)
            except ValueError:
                qos = qos_text
            info = TopicInfo(
                topic=topic,
                recorded_as=ch.topic,
                type_name=schema.name if schema is not None else "",
                message_encoding=ch.message_encoding,
                qos=qos,
                type_hash=ch.metadata.get("topic_type_hash", ""),
            )
            self.run.topics[topic] = info
        return info

    def message(self, schema: Schema | None, ch: Channel, msg: Message) -> None:
        info = self.channel(schema, ch)
        info.count += 1
        lt = int(msg.log_time)
        if info.first_log_time_ns is None or lt < info.first_log_time_ns:
            info.first_log_time_ns = lt
        if info.last_log_time_ns is None or lt > info.last_log_time_ns:
            info.last_log_time_ns = lt
        type_name = info.type_name
        topic = info.topic
        wanted = type_name == JOINT_STATE or topic in (DIAGNOSTICS, CLOCK)
        if not wanted:
            return
        dec = self.decoders.get(ch.id)
        if dec is None:
            try:
                dec = self.factory.decoder_for(ch.message_encoding, schema)
            except Exception:  # noqa: BLE001 - a schema mcap_ros2 cannot parse: skip the topic
                dec = None
            if dec is None:
                self.run.decode_errors += 1
                return
            self.decoders[ch.id] = dec
        try:
            decoded = dec(msg.data)
            if type_name == JOINT_STATE:
                acc = self.joints.get(topic)
                if acc is None:
                    acc = self.joints[topic] = _JointAccumulator(topic)
                acc.add(decoded, msg.log_time, msg.publish_time)
            elif topic == DIAGNOSTICS:
                st = decoded.header.stamp
                self.run.diagnostics.append(
                    DiagnosticSample(
                        stamp_ns=int(st.sec) * NS_PER_S + int(st.nanosec),
                        log_time_ns=lt,
                        statuses=[_status_dict(s) for s in decoded.status],
                    )
                )
            else:  # /clock
                c = decoded.clock
                self.clock.append(int(c.sec) * NS_PER_S + int(c.nanosec))
        except Exception:  # noqa: BLE001 - one corrupt payload must not lose the recording
            self.run.decode_errors += 1

    def metadata(self, md: Metadata) -> None:
        self.run.all_metadata[md.name] = dict(md.metadata)
        if md.name == RUN_METADATA_NAME:
            self.run.metadata = decode_run_metadata(md.metadata)
        elif md.name == TOPIC_NAMES_METADATA_NAME:
            self.topic_of = {name: topic for topic, name in md.metadata.items()}

    def finish(self) -> RunData:
        for topic in JOINT_STATE_TOPICS:
            self.run.joints[topic] = JointSeries(topic)
        for topic, acc in self.joints.items():
            self.run.joints[topic] = acc.build()
        self.run.clock_ns = np.asarray(self.clock, dtype=np.int64)
        return self.run


def _read_indexed(f, run: RunData) -> bool:
    """Summary path; returns False when the file has no usable summary (or no footer)."""
    reader = make_reader(f, decoder_factories=[])
    try:
        summary = reader.get_summary()
    except Exception:  # noqa: BLE001 - no footer / garbage at the end: not a complete file
        return False
    if summary is None:
        return False
    header = reader.get_header()
    run.profile, run.library = header.profile, header.library
    col = _Collector(run)
    for md in reader.iter_metadata():  # first: the topic names of the file
        col.metadata(md)
    for ch in summary.channels.values():  # topics without messages are listed too
        col.channel(summary.schemas.get(ch.schema_id), ch)
    for schema, ch, msg in reader.iter_messages(log_time_order=False):
        col.message(schema, ch, msg)
    col.finish()
    return True


def _read_linear(f, run: RunData) -> None:
    """Record-by-record pass with StreamReader, tolerant of a missing end."""
    f.seek(0)
    col = _Collector(run)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    complete = False
    try:
        for record in StreamReader(f, skip_magic=False).records:
            if isinstance(record, Header):
                run.profile, run.library = record.profile, record.library
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
                col.channel(schemas.get(record.schema_id), record)
            elif isinstance(record, Message):
                ch = channels.get(record.channel_id)
                if ch is None:
                    run.decode_errors += 1
                    continue
                col.message(schemas.get(ch.schema_id), ch, record)
            elif isinstance(record, Metadata):
                col.metadata(record)
            elif isinstance(record, (DataEnd, Footer)):
                complete = True
                if isinstance(record, Footer):
                    break
    except Exception:  # noqa: BLE001 - mcap raises several types for an incomplete last record
        # the process writing the file was killed mid-record: keep everything read before it
        complete = False
    run.truncated = not complete
    col.finish()


def _check_file(path) -> Path:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"no such recording: {p}")
    with open(p, "rb") as f:
        magic = f.read(len(MCAP_MAGIC))
    if magic != MCAP_MAGIC:
        raise RecordingError(f"{p} is not an MCAP file (bad magic {magic[:8]!r})")
    return p


class RawMessage(NamedTuple):
    """One undecoded message with what a republisher needs."""

    topic: str
    type_name: str
    data: bytes  # CDR payload
    log_time_ns: int
    publish_time_ns: int
    offered_qos_profiles: str  # rosbag2 YAML (parse with qos.qos_from_yaml)


def iter_raw_messages(path, topics=None) -> Iterator[RawMessage]:
    """Undecoded messages of a recording (for replay), tolerant of a truncated file.

    Complete files are read through the summary in log-time order; files cut short linearly in
    file order (which is log-time order for files written by :class:`~.bag.BagWriter` from one
    thread), up to the last complete record.

    Parameters
    ----------
    path : str or Path
    topics : iterable of str, optional
        Only these topics.

    Raises
    ------
    FileNotFoundError, RecordingError
        As :func:`read_run`.
    """
    p = _check_file(path)
    wanted = None if topics is None else set(topics)
    with open(p, "rb") as f:
        reader = make_reader(f)
        try:
            summary = reader.get_summary()
        except Exception:  # noqa: BLE001 - no footer: truncated file
            summary = None
        if summary is not None:
            for schema, ch, msg in reader.iter_messages(
                topics=None if wanted is None else sorted(wanted), log_time_order=True
            ):
                yield RawMessage(ch.topic, schema.name if schema else "", bytes(msg.data),
                                 int(msg.log_time), int(msg.publish_time),
                                 ch.metadata.get("offered_qos_profiles", ""))
            return
        f.seek(0)
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        records = StreamReader(f, skip_magic=False).records
        while True:
            try:
                record = next(records)
            except Exception:  # noqa: BLE001 - the end, or an incomplete last record
                return
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                ch = channels.get(record.channel_id)
                if ch is None or (wanted is not None and ch.topic not in wanted):
                    continue
                schema = schemas.get(ch.schema_id)
                yield RawMessage(ch.topic, schema.name if schema else "", bytes(record.data),
                                 int(record.log_time), int(record.publish_time),
                                 ch.metadata.get("offered_qos_profiles", ""))
            elif isinstance(record, Footer):
                return


def read_run(path) -> RunData:
    """Read a recording into a :class:`RunData`.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    RunData

    Raises
    ------
    FileNotFoundError
        If ``path`` does not exist (or is a directory).
    RecordingError
        If the file does not start with the MCAP magic.
    """
    p = _check_file(path)
    run = RunData(path=str(p))
    with open(p, "rb") as f:
        try:
            done = _read_indexed(f, run)
        except Exception:  # noqa: BLE001 - summary present but data damaged: read linearly
            done = False
        if not done:
            run = RunData(path=str(p))
            _read_linear(f, run)
    return run
