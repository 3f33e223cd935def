"""Writing rosbag2-compatible MCAP recordings.

A file written by :class:`BagWriter` has what rosbag2's MCAP storage plugin (Jazzy) writes:

- header profile ``ros2``; library ``flexmpc_ros/<version>; mcap-python/<version>``;
- one schema per message type, named ``pkg/msg/Name``, encoding ``ros2msg``, data = the full
  concatenated definition (:func:`flexmpc_ros.recording.msgdefs.message_definition`);
- one channel per topic that has messages (registered with its schema at the topic's first
  message: a topic that stayed silent leaves no empty channel), message encoding ``cdr``,
  metadata ``offered_qos_profiles`` (rosbag2's YAML, :mod:`flexmpc_ros.recording.qos`) and
  ``topic_type_hash`` (``RIHS01_...``);
- messages as rosbag2 writes them: ``log_time`` = when the recorder received the message,
  ``publish_time`` = when it was sent (never after ``log_time``), and a per-channel sequence
  number starting at 1; header stamps and both times in one time base per recording, named in
  the metadata record ``flexmpc_time`` (:data:`TIME_BASES`: ``simulated`` for lockstep and
  in-process runs, ``wall`` for realtime ones);
- zstd-compressed chunks with message indexes, and the summary section (schemas, channels,
  statistics, chunk and metadata indexes) written by :meth:`BagWriter.close`. No attachment
  index: the file has no attachments, and the ``mcap`` writer's (empty) attachment index group
  would leave a summary offset pointing at no records.

Not written: rosbag2's own ``rosbag2`` metadata record (``serialized_metadata``). It is optional;
without it ``ros2 bag info`` builds the bag's metadata from the MCAP summary (and parses the QoS
strings as the current metadata version).

Crash safety. The file is written in place. :meth:`BagWriter.flush` ends the chunk in progress
(``mcap.writer.Writer.flush`` finalizes a chunk early; an empty chunk is not written) and hands
everything to the operating system, so a process killed with SIGKILL afterwards leaves every
flushed message on disk. ``flush_interval_s`` makes the writer do this by itself, at most that
long (wall clock) after the previous flush, when a message is written. A file cut short has no
summary; :func:`flexmpc_ros.recording.reader.read_run` then reads it linearly with
``mcap.stream_reader.StreamReader`` (the official non-seeking reader) up to the last complete
record and reports ``truncated=True``.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path

from mcap.well_known import MessageEncoding, Profile, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, IndexType
from mcap.writer import Writer as McapWriter

from .. import __version__
from . import cdr
from .msgdefs import message_definition, normalize_type_name, type_hash
from .qos import qos_to_yaml
from .topics import TOPIC_TYPES, default_qos

RUN_METADATA_NAME = "flexmpc_run"
#: metadata record naming the recording's time base
TIME_METADATA_NAME = "flexmpc_time"
#: ``simulated``: the plant's simulated time (lockstep over ROS 2, in-process simulations, t = 0
#: at the start); ``wall``: the system clock (realtime runs; ns since the Unix epoch)
TIME_BASES = ("simulated", "wall")
_TIME_DOCS = {
    "simulated": "simulated time of the plant [ns from the run's start]",
    "wall": "system clock [ns since the Unix epoch]",
}
#: metadata record ``{project topic: its name in the file}`` (``/flexmpc/measurement`` ->
#: ``/rig2/flexmpc/measurement`` for a graph in namespace ``/rig2``)
TOPIC_NAMES_METADATA_NAME = "flexmpc_topics"
LIBRARY = f"flexmpc_ros/{__version__}; {LIBRARY_IDENTIFIER}"
DEFAULT_CHUNK_SIZE = 768 * 1024  # rosbag2 / mcap C++ default chunk size [bytes]
_UINT64_MAX = 2**64 - 1

_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
    "": CompressionType.NONE,
}


def _check_time(name: str, t) -> int:
    if isinstance(t, bool) or not hasattr(t, "__index__"):
        raise TypeError(f"{name} must be an integer number of nanoseconds, got {t!r}")
    t = int(t)
    if not 0 <= t <= _UINT64_MAX:
        raise ValueError(f"{name} must be in [0, 2**64) ns (MCAP times are uint64), got {t}")
    return t


def encode_run_metadata(params: dict) -> dict[str, str]:
    """Run parameters -> MCAP metadata map: every value as its JSON text (keys must be str)."""
    out: dict[str, str] = {}
    for k, v in params.items():
        if not isinstance(k, str):
            raise TypeError(f"run parameter names must be str, got {k!r}")
        out[k] = json.dumps(v, sort_keys=True, allow_nan=True, default=_json_default)
    return out


def _json_default(o):
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:  # pragma: no cover - numpy is a dependency
        pass
    if isinstance(o, (tuple, set, frozenset)):
        return list(o)
    raise TypeError(f"run parameter value of type {type(o).__name__} is not JSON serializable")


class BagWriter:
    """Write a rosbag2-compatible MCAP file.

    Parameters
    ----------
    path : str or Path
        Output file, written in place (parent directories are created).
    chunk_size : int
        Uncompressed chunk size [bytes] at which a chunk is closed.
    compression : {"zstd", "lz4", "none"}
    flush_interval_s : float or None
        If set, :meth:`flush` runs automatically when a message is written at least this long
        (wall clock) after the previous flush. ``None``: only explicit flushes and full chunks.
    fsync : bool
        Also ``os.fsync`` on every flush (survives power loss, not only a killed process).
    library : str
        Library string of the MCAP header.
    time_base : {"simulated", "wall"} or None
        The clock of every time in the file, written as metadata ``flexmpc_time`` (``None``:
        no record, e.g. a copy that carries the source's record over).

    Examples
    --------
    >>> with BagWriter("run.mcap") as bag:                     # doctest: +SKIP
    ...     bag.add_run_metadata({"controller": "mpc", "fc_hz": 1000})
    ...     bag.write(MEASUREMENT, joint_state(t_ns, MEASUREMENT_NAMES, [q, u10]), t_ns)
    """

    def __init__(
        self,
        path,
        *,
        chunk_size: int = DEFAULT_CHUNK_SIZE,
        compression: str = "zstd",
        flush_interval_s: float | None = None,
        fsync: bool = False,
        library: str = LIBRARY,
        time_base: str | None = None,
    ) -> None:
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, int) or chunk_size < 1:
            raise ValueError(f"chunk_size must be a positive int [bytes], got {chunk_size!r}")
        if compression not in _COMPRESSION:
            raise ValueError(
                f"compression must be one of {sorted(k for k in _COMPRESSION if k)}, "
                f"got {compression!r}"
            )
        if flush_interval_s is not None and not (float(flush_interval_s) > 0.0):
            raise ValueError(f"flush_interval_s must be > 0 or None, got {flush_interval_s!r}")
        if time_base is not None and time_base not in TIME_BASES:
            raise ValueError(f"time_base must be one of {TIME_BASES} or None, got {time_base!r}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        try:
            self._writer = McapWriter(
                self._file, chunk_size=chunk_size, compression=_COMPRESSION[compression],
                index_types=IndexType.CHUNK | IndexType.MESSAGE | IndexType.METADATA,
            )
        except Exception:  # e.g. lz4 requested but not installed: leave no empty file behind
            self._file.close()
            self.path.unlink(missing_ok=True)
            raise
        self._writer.start(profile=Profile.ROS2, library=library)
        self._file.flush()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._topic_types: dict[str, str] = {}
        self._topic_qos: dict[str, str] = {}
        self._sequence: dict[int, int] = {}
        self._flush_interval_s = None if flush_interval_s is None else float(flush_interval_s)
        self._fsync = bool(fsync)
        self._last_flush = time.monotonic()
        self._closed = False
        self.message_count = 0
        self.time_base = time_base
        if time_base is not None:
            self.add_metadata(TIME_METADATA_NAME, {
                "time_base": time_base,
                "log_time": f"receipt by the recorder, {_TIME_DOCS[time_base]}",
                "publish_time": f"sending by the publisher, {_TIME_DOCS[time_base]}",
                "header_stamps": _TIME_DOCS[time_base],
            })

    # ---- topics ------------------------------------------------------------------------------
    def add_topic(self, topic: str, type_name: str, qos=None) -> None:
        """Register ``topic`` with its type and offered QoS (its MCAP channel is written with
        its first message).

        Parameters
        ----------
        topic : str
            Absolute topic name (``/flexmpc/measurement``).
        type_name : str
            ``pkg/msg/Name`` (``pkg/Name`` accepted).
        qos : dict, list of dict, or None
            Offered QoS profile(s) (:mod:`flexmpc_ros.recording.topics` vocabulary); ``None``
            uses the topic's preset (:func:`~flexmpc_ros.recording.topics.default_qos`).

        Registering the same topic again with the same type does nothing.

        Raises
        ------
        ValueError
            For a topic not starting with ``/``, a topic re-registered with another type, or an
            invalid QoS.
        """
        self._check_open()
        if not isinstance(topic, str) or not topic.startswith("/"):
            raise ValueError(f"topic must be an absolute name starting with '/', got {topic!r}")
        full = normalize_type_name(type_name)
        if topic in self._topic_types:
            if self._topic_types[topic] != full:
                raise ValueError(
                    f"topic {topic} already registered with type {self._topic_types[topic]}, "
                    f"not {full}"
                )
            return
        message_definition(full)  # FileNotFoundError now for a type that is not installed
        self._topic_qos[topic] = qos_to_yaml(default_qos(topic) if qos is None else qos)
        self._topic_types[topic] = full

    def _register_channel(self, topic: str) -> int:
        full = self._topic_types[topic]
        schema_id = self._schemas.get(full)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                name=full,
                encoding=SchemaEncoding.ROS2,
                data=message_definition(full).encode("utf-8"),
            )
            self._schemas[full] = schema_id
        channel_id = self._writer.register_channel(
            topic=topic,
            message_encoding=MessageEncoding.CDR,
            schema_id=schema_id,
            metadata={"offered_qos_profiles": self._topic_qos[topic],
                      "topic_type_hash": type_hash(full)},
        )
        self._channels[topic] = channel_id
        self._sequence[channel_id] = 0
        return channel_id

    def _channel_for(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            if topic not in self._topic_types:
                if topic not in TOPIC_TYPES:
                    raise ValueError(
                        f"topic {topic!r} is not registered; call add_topic(topic, type_name) "
                        "first"
                    )
                self.add_topic(topic, TOPIC_TYPES[topic])
            cid = self._register_channel(topic)
        return cid

    # ---- messages ----------------------------------------------------------------------------
    def write_raw(
        self, topic: str, cdr_bytes: bytes, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """Write one already-serialized CDR message (e.g. from an rclpy raw subscription).

        Parameters
        ----------
        topic : str
            Registered topic, or one of the project's topics (registered on first use).
        cdr_bytes : bytes
            CDR payload including the 4-byte encapsulation header.
        log_time_ns : int
            Receive time [ns], >= 0.
        publish_time_ns : int, optional
            Send time [ns], <= ``log_time_ns``; defaults to ``log_time_ns``.

        Raises
        ------
        ValueError
            For a time outside [0, 2**64) ns, a ``publish_time_ns`` after ``log_time_ns``, or
            bytes without a CDR encapsulation header.
        """
        self._check_open()
        cid = self._channel_for(topic)
        log_t = _check_time("log_time_ns", log_time_ns)
        pub_t = (
            log_t if publish_time_ns is None else _check_time("publish_time_ns", publish_time_ns)
        )
        if pub_t > log_t:
            raise ValueError(
                f"publish_time_ns ({pub_t}) is after log_time_ns ({log_t}): a message is sent "
                "before it is received"
            )
        if not isinstance(cdr_bytes, (bytes, bytearray, memoryview)):
            raise TypeError(f"cdr_bytes must be bytes, got {type(cdr_bytes).__name__}")
        data = bytes(cdr_bytes)
        if len(data) < 4 or data[0] != 0:
            raise ValueError(
                f"cdr_bytes must start with a 4-byte CDR encapsulation header, got {data[:4]!r}"
            )
        self._sequence[cid] += 1
        self._writer.add_message(
            channel_id=cid, log_time=log_t, data=data, publish_time=pub_t,
            sequence=self._sequence[cid],
        )
        self.message_count += 1
        if (
            self._flush_interval_s is not None
            and time.monotonic() - self._last_flush >= self._flush_interval_s
        ):
            self.flush()

    def write(
        self, topic: str, msg, log_time_ns: int, publish_time_ns: int | None = None
    ) -> None:
        """Serialize ``msg`` (a dict from :mod:`flexmpc_ros.recording.messages`) and write it.

        ``publish_time_ns`` defaults to ``log_time_ns`` (a message written where it is made,
        as in an in-process simulation, is sent and received at once).
        """
        self._check_open()
        self._channel_for(topic)
        self.write_raw(
            topic, cdr.encode(self._topic_types[topic], msg), log_time_ns, publish_time_ns
        )

    # ---- metadata, flushing ------------------------------------------------------------------
    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Write an MCAP metadata record (string to string map) and hand it to the OS."""
        self._check_open()
        if not isinstance(name, str) or not name:
            raise ValueError(f"metadata name must be a non-empty str, got {name!r}")
        for k, v in data.items():
            if not isinstance(k, str) or not isinstance(v, str):
                raise TypeError(f"metadata must map str to str, got {k!r}: {v!r}")
        self._writer.add_metadata(name, dict(data))
        self._file.flush()

    def add_run_metadata(self, params: dict) -> None:
        """Write the run's parameters as metadata ``flexmpc_run`` (values as JSON text)."""
        self.add_metadata(RUN_METADATA_NAME, encode_run_metadata(params))

    def flush(self) -> None:
        """End the chunk in progress and hand all written data to the operating system."""
        self._check_open()
        self._writer.flush()
        if self._fsync:
            os.fsync(self._file.fileno())
        self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write the last chunk and the summary, and close the file (idempotent)."""
        if self._closed:
            return
        try:
            self._writer.finish()
            self._file.flush()
            if self._fsync:
                os.fsync(self._file.fileno())
        finally:
            self._closed = True
            self._file.close()

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def topics(self) -> dict[str, str]:
        """Registered topics and their types (with or without messages)."""
        return dict(self._topic_types)

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"BagWriter for {self.path} is closed")

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

