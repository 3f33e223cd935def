"""CDR (XCDR1, little endian) serialization of ROS 2 messages without rclpy.

Hand-written encoders for the three types the project records (``sensor_msgs/JointState``,
``diagnostic_msgs/DiagnosticArray``, ``rosgraph_msgs/Clock``). Messages of other types reach a
recording already serialized (:meth:`flexmpc_ros.recording.bag.BagWriter.write_raw`, e.g. a
replay's raw messages). tests/test_recording.py checks the bytes against rclpy and against
``rosbags``' serializer.

The bytes equal ``rclpy.serialization.serialize_message`` of the same message in every data
byte. Two differences are inherent to rclpy/Fast CDR, not to the encoding: Fast CDR leaves
alignment padding bytes uninitialized (here they are zero, as in ``rosbags``), and rclpy's
buffer may end with a few spare bytes past the data (its size estimate is conservative). Both are
ignored by every CDR reader.

Layout reminders: a 4-byte encapsulation header ``00 01 00 00`` (CDR_LE) starts the buffer and
alignment is counted from the byte after it; strings are ``uint32 length incl. NUL`` + bytes +
NUL; sequences are ``uint32 count`` then the elements, a float64 sequence aligning to 8 only
when it has elements.
"""
from __future__ import annotations

import functools
import struct
from collections.abc import Mapping

import numpy as np

CDR_LE_HEADER = b"\x00\x01\x00\x00"

_U32 = struct.Struct("<I")
_I32U32 = struct.Struct("<iI")


def _get(msg, name, default=None):
    """Field ``name`` of a dict or of an object with attributes (decoded or rclpy message)."""
    if isinstance(msg, Mapping):
        return msg.get(name, default)
    return getattr(msg, name, default)


class _Writer:
    __slots__ = ("b",)

    def __init__(self) -> None:
        self.b = bytearray(CDR_LE_HEADER)

    def align(self, n: int) -> None:
        pad = (-(len(self.b) - 4)) % n
        if pad:
            self.b += b"\x00" * pad

    def u8(self, v: int) -> None:
        self.b.append(v)

    def u32(self, v: int) -> None:
        self.align(4)
        self.b += _U32.pack(v)

    def time(self, t) -> None:
        self.align(4)
        self.b += _I32U32.pack(int(_get(t, "sec", 0)), int(_get(t, "nanosec", 0)))

    def string(self, s: str) -> None:
        if not isinstance(s, str):
            raise TypeError(f"expected a str, got {s!r}")
        d = s.encode("utf-8")
        self.u32(len(d) + 1)
        self.b += d
        self.b.append(0)

    def strings(self, seq) -> None:
        self.align(4)  # the block is made of 4-aligned items only, so it can be cached
        self.b += _string_seq_block(tuple(seq or ()))

    def f64s(self, values) -> None:
        arr = np.asarray(values if values is not None else (), dtype="<f8").reshape(-1)
        self.u32(arr.size)
        if arr.size:
            self.align(8)
            self.b += arr.tobytes()

    def header(self, h) -> None:
        self.time(_get(h, "stamp", None) or {"sec": 0, "nanosec": 0})
        self.string(_get(h, "frame_id", "") or "")


@functools.lru_cache(maxsize=256)
def _string_seq_block(seq: tuple) -> bytes:
    """``uint32 count`` + strings, laid out from a 4-aligned offset (joint names repeat)."""
    w = _Writer()
    w.u32(len(seq))
    for s in seq:
        w.string(s)
    return bytes(w.b[4:])


def encode_joint_state(msg) -> bytes:
    """CDR bytes of a ``sensor_msgs/msg/JointState`` (dict or message object)."""
    w = _Writer()
    w.header(_get(msg, "header", None) or {})
    w.strings(_get(msg, "name", ()))
    w.f64s(_get(msg, "position", ()))
    w.f64s(_get(msg, "velocity", ()))
    w.f64s(_get(msg, "effort", ()))
    return bytes(w.b)


def _level_byte(level) -> int:
    if isinstance(level, (bytes, bytearray)):
        return level[0] if level else 0
    return int(level) & 0xFF


def encode_diagnostic_array(msg) -> bytes:
    """CDR bytes of a ``diagnostic_msgs/msg/DiagnosticArray`` (dict or message object)."""
    w = _Writer()
    w.header(_get(msg, "header", None) or {})
    statuses = list(_get(msg, "status", ()) or ())
    w.u32(len(statuses))
    for s in statuses:
        w.u8(_level_byte(_get(s, "level", 0)))
        w.string(_get(s, "name", "") or "")
        w.string(_get(s, "message", "") or "")
        w.string(_get(s, "hardware_id", "") or "")
        values = list(_get(s, "values", ()) or ())
        w.u32(len(values))
        for kv in values:
            w.string(_get(kv, "key", "") or "")
            w.string(_get(kv, "value", "") or "")
    return bytes(w.b)


def encode_clock(msg) -> bytes:
    """CDR bytes of a ``rosgraph_msgs/msg/Clock`` (dict or message object)."""
    w = _Writer()
    w.time(_get(msg, "clock", None) or {"sec": 0, "nanosec": 0})
    return bytes(w.b)


FAST_ENCODERS = {
    "sensor_msgs/msg/JointState": encode_joint_state,
    "diagnostic_msgs/msg/DiagnosticArray": encode_diagnostic_array,
    "rosgraph_msgs/msg/Clock": encode_clock,
}


def encode(type_name: str, msg) -> bytes:
    """CDR bytes of ``msg`` (a dict with the message's fields, or a message object).

    Raises
    ------
    ValueError
        If ``type_name`` is not a ROS type name, or not one of :data:`FAST_ENCODERS` (write
        other types' serialized bytes with ``BagWriter.write_raw``).
    """
    from .msgdefs import normalize_type_name

    full = normalize_type_name(type_name)
    enc = FAST_ENCODERS.get(full)
    if enc is None:
        raise ValueError(
            f"no CDR encoder for {full}: the recorded types are {sorted(FAST_ENCODERS)}; "
            "write serialized messages of other types with BagWriter.write_raw"
        )
    return enc(msg)
