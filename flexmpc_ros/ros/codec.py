"""Fast CDR encoding and decoding of ``sensor_msgs/JointState`` for the 1 kHz topics.

rclpy converts a Python message to C and serializes it in about 35 us, and deserializes one in
about 30 us; at 1 kHz, with three hops between measurement and command, that is a good part of
the latency budget. The nodes therefore publish pre-serialized bytes (``Publisher.publish``
accepts ``bytes``) and subscribe with ``raw=True``, using :class:`JointStateCodec`, whose joint
names are fixed per topic so that everything up to the arrays is a constant prefix.

Layout (XCDR1 little endian, alignment counted from the byte after the 4-byte encapsulation
header; docs of :mod:`flexmpc_ros.recording.cdr`)::

    00 01 00 00 | int32 sec | uint32 nanosec | frame_id: uint32 len, bytes, NUL | pad to 4
    | uint32 n, n x (pad to 4, uint32 len, bytes, NUL) | 3 x (pad to 4, uint32 k,
    [pad to 8, k x float64])                                      position, velocity, effort

The bytes deserialize with ``rclpy.serialization.deserialize_message`` and with
``mcap_ros2``'s decoder (tests/test_ros_codec.py checks both directions). This module imports
numpy only.
"""
from __future__ import annotations

import struct
from collections.abc import Sequence

import numpy as np

from ..recording import topics
from ..recording.messages import NS_PER_S

CDR_LE = b"\x00\x01\x00\x00"
_TIME = struct.Struct("<iI")
_U32 = struct.Struct("<I")
_F8 = np.dtype("<f8")
_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1


def _pad(offset: int, n: int) -> int:
    """Padding bytes that align ``offset`` (counted after the encapsulation header) to ``n``."""
    return (-offset) % n


class CdrError(ValueError):
    """Bytes that are not a well-formed little-endian CDR JointState."""


def split_stamp(stamp_ns: int) -> tuple[int, int]:
    """Integer nanoseconds -> ``(sec, nanosec)`` as ``builtin_interfaces/Time`` holds them.

    Raises
    ------
    ValueError
        If the seconds do not fit in int32.
    """
    sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
    if not _INT32_MIN <= sec <= _INT32_MAX:
        raise ValueError(f"stamp {stamp_ns} ns does not fit builtin_interfaces/Time (int32 sec)")
    return sec, nanosec


def header_stamp_ns(data: bytes) -> int | None:
    """Header stamp [ns] of a serialized message whose first field is a ``Header`` or a ``Time``.

    Every type the project records starts so (JointState, DiagnosticArray: ``std_msgs/Header``;
    rosgraph_msgs/Clock: ``builtin_interfaces/Time``): ``int32 sec`` at byte 4 and ``uint32
    nanosec`` at byte 8, after the encapsulation header. Returns None for a buffer too short or
    not little-endian CDR (``00 01``).
    """
    if len(data) < 12 or data[0] != 0 or data[1] != 1:
        return None
    sec, nanosec = _TIME.unpack_from(data, 4)
    return sec * NS_PER_S + nanosec


class JointStateCodec:
    """Encoder/decoder of JointState messages with a fixed list of joint names.

    Parameters
    ----------
    names : sequence of str, shape ``(n,)``
        Joint names written into every message (``frame_id`` is empty).

    Examples
    --------
    >>> c = JointStateCodec(("crank",))
    >>> data = c.encode(1_500_000, effort=[0.25])
    >>> c.decode(data).effort.tolist()
    [0.25]
    """

    def __init__(self, names: Sequence[str]):
        self.names = tuple(names)
        for s in self.names:
            if not isinstance(s, str):
                raise TypeError(f"joint names must be str, got {s!r}")
        self.n = len(self.names)
        block = bytearray(_U32.pack(1) + b"\x00")  # frame_id "" (length 1: the NUL)
        block += b"\x00" * _pad(8 + len(block), 4)
        block += _U32.pack(self.n)
        for s in self.names:
            block += b"\x00" * _pad(8 + len(block), 4)
            d = s.encode("utf-8")
            block += _U32.pack(len(d) + 1) + d + b"\x00"
        self._prefix_after_stamp = bytes(block)
        self._arrays_at = 12 + len(block)  # absolute offset just past the names
        self._layouts: dict[tuple, tuple[bytes, ...]] = {}

    # ------------------------------------------------------------------ encode
    def _layout(self, present: tuple[bool, bool, bool]) -> tuple[bytes, ...]:
        """The constant byte runs around the stamp and the non-empty arrays, for one pattern of
        non-empty arrays (built once per pattern): the message is ``runs[0] + stamp + runs[1]
        + array + runs[2] + ...``."""
        runs = [CDR_LE]
        cur = bytearray(self._prefix_after_stamp)
        length = 12 + len(cur)
        for has in present:
            pad = _pad(length - 4, 4)
            cur += b"\x00" * pad
            length += pad
            if not has:
                cur += b"\x00\x00\x00\x00"
                length += 4
                continue
            cur += _U32.pack(self.n)
            length += 4
            pad = _pad(length - 4, 8)
            cur += b"\x00" * pad
            length += pad + 8 * self.n
            runs.append(bytes(cur))
            cur = bytearray()
        runs.append(bytes(cur))
        return tuple(runs)

    def encode(self, stamp_ns: int, position=None, velocity=None, effort=None) -> bytes:
        """Serialize one message.

        Parameters
        ----------
        stamp_ns : int
            Header stamp [ns].
        position, velocity, effort : array_like, shape ``(n,)``, or None / empty
            float64 values; None or empty writes an empty array.

        Raises
        ------
        ValueError
            If a non-empty array does not have one entry per name.
        """
        sec, nanosec = split_stamp(stamp_ns)
        values = []
        present = []
        for field, arr in (("position", position), ("velocity", velocity), ("effort", effort)):
            if arr is None:
                present.append(False)
                continue
            if not (type(arr) is np.ndarray and arr.dtype == _F8 and arr.ndim == 1):
                arr = np.asarray(arr, dtype="<f8").reshape(-1)
            if arr.size == 0:
                present.append(False)
                continue
            if arr.size != self.n:
                raise ValueError(
                    f"JointState.{field} must have {self.n} entries (one per name), got "
                    f"{arr.size}"
                )
            present.append(True)
            values.append(arr.tobytes())
        key = tuple(present)
        runs = self._layouts.get(key)
        if runs is None:
            runs = self._layouts[key] = self._layout(key)
        parts = [runs[0], _TIME.pack(sec, nanosec), runs[1]]
        for v, run in zip(values, runs[2:], strict=True):
            parts.append(v)
            parts.append(run)
        return b"".join(parts)

    # ------------------------------------------------------------------ decode
    def decode(self, data: bytes) -> DecodedJointState:
        """Parse a serialized JointState (any names; fast when they are this codec's).

        Raises
        ------
        CdrError
            If the bytes are not a complete little-endian CDR JointState.
        """
        end = self._arrays_at
        if data[12:end] == self._prefix_after_stamp and len(data) >= end:
            stamp = header_stamp_ns(data)
            return _decode_arrays(data, end, stamp, self.names)
        return decode_joint_state(data)

    def fixed(self, sizes: tuple[int, int, int]) -> FixedJointState:
        """The layout of this codec's messages whose position, velocity and effort hold
        ``sizes`` entries (each 0 or one per name), packed and parsed without numpy."""
        return FixedJointState(self, sizes)


class FixedJointState:
    """One JointState layout: fixed names and a fixed number of entries in each array.

    The small messages of the 1 kHz control path (measurement, torque command) always have the
    same layout, so one precompiled :class:`struct.Struct` writes or reads a whole message:
    the constant runs (encapsulation, names, lengths and padding) as byte fields, the stamp
    and the values as numbers. That takes less than half the time of
    :meth:`JointStateCodec.encode` and ``decode``, which build and return numpy arrays; the
    bytes are the same.

    Parameters
    ----------
    codec : JointStateCodec
    sizes : (int, int, int)
        Entries of position, velocity and effort: 0 or ``codec.n`` each.
    """

    def __init__(self, codec: JointStateCodec, sizes: tuple[int, int, int]):
        sizes = tuple(int(k) for k in sizes)
        if len(sizes) != 3 or any(k not in (0, codec.n) for k in sizes):
            raise ValueError(f"sizes must be three of 0 or {codec.n}, got {sizes!r}")
        self.names = codec.names
        self.sizes = sizes
        self.n_values = sum(sizes)
        runs = codec._layout(tuple(k > 0 for k in sizes))
        fmt = ["<", f"{len(runs[0])}s", "iI", f"{len(runs[1])}s"]
        for run in runs[2:]:
            fmt += [f"{codec.n}d", f"{len(run)}s"]
        self._struct = struct.Struct("".join(fmt))
        self.size = self._struct.size
        self._runs = runs
        # the unpacked fields: run, sec, nanosec, run, then per non-empty array its values and
        # the run after them
        n, m = codec.n, len(runs) - 2
        self._run_fields = (0, 3) + tuple(4 + i * (n + 1) + n for i in range(m))
        self._value_fields = tuple(4 + i * (n + 1) + j for i in range(m) for j in range(n))

    def pack(self, stamp_ns: int, *values: float) -> bytes:
        """The message stamped ``stamp_ns`` holding ``values`` (position's, then velocity's,
        then effort's entries, :attr:`n_values` floats).

        Raises
        ------
        ValueError
            Wrong number of values, or a stamp outside ``builtin_interfaces/Time``.
        """
        if len(values) != self.n_values:
            raise ValueError(f"{self.names}: {self.n_values} values expected, got {len(values)}")
        sec, nanosec = split_stamp(stamp_ns)
        runs = self._runs
        if len(runs) == 2:
            return self._struct.pack(runs[0], sec, nanosec, runs[1])
        args = [runs[0], sec, nanosec, runs[1]]
        n = len(self.names)
        for i, run in enumerate(runs[2:]):
            args += values[i * n:(i + 1) * n]
            args.append(run)
        return self._struct.pack(*args)

    def unpack(self, data: bytes) -> tuple | None:
        """``(stamp_ns, v_0, ..., v_{n_values-1})`` of a message of exactly this layout; None
        for any other bytes (other names, sizes or encapsulation; :meth:`JointStateCodec.decode`
        parses those or says what is wrong)."""
        if len(data) != self.size:
            return None
        fields = self._struct.unpack(data)
        runs = self._runs
        for j, run in zip(self._run_fields, runs, strict=True):
            if fields[j] != run:
                return None
        return (fields[1] * NS_PER_S + fields[2], *[fields[j] for j in self._value_fields])


_N_MEAS = len(topics.MEASUREMENT_NAMES)
#: The plant's measurement as it publishes it: a position and an effort per joint.
MEASUREMENT_LAYOUT = JointStateCodec(topics.MEASUREMENT_NAMES).fixed((_N_MEAS, 0, _N_MEAS))
#: A controller's torque command: one effort.
COMMAND_LAYOUT = JointStateCodec(topics.COMMAND_NAMES).fixed((0, 0, 1))


class DecodedJointState:
    """A parsed JointState: ``stamp_ns``, ``names`` (tuple), ``position``, ``velocity``,
    ``effort`` (float64 arrays, read-only views of the buffer)."""

    __slots__ = ("stamp_ns", "names", "position", "velocity", "effort")

    def __init__(self, stamp_ns, names, position, velocity, effort):
        self.stamp_ns = stamp_ns
        self.names = names
        self.position = position
        self.velocity = velocity
        self.effort = effort


_EMPTY = np.zeros(0)
_EMPTY.setflags(write=False)


def _decode_arrays(data: bytes, off: int, stamp: int | None, names: tuple) -> DecodedJointState:
    if stamp is None:
        raise CdrError("not a little-endian CDR buffer")
    arrays = []
    size = len(data)
    try:
        for _ in range(3):
            off += _pad(off - 4, 4)
            (k,) = _U32.unpack_from(data, off)
            off += 4
            if k:
                off += _pad(off - 4, 8)
                if off + 8 * k > size:
                    raise CdrError(f"JointState array of {k} float64 runs past the buffer end")
                arrays.append(np.frombuffer(data, dtype="<f8", count=k, offset=off))
                off += 8 * k
            else:
                arrays.append(_EMPTY)
    except struct.error as exc:
        raise CdrError(f"truncated JointState: {exc}") from None
    return DecodedJointState(stamp, names, arrays[0], arrays[1], arrays[2])


def decode_joint_state(data: bytes) -> DecodedJointState:
    """Parse any serialized little-endian CDR JointState.

    Raises
    ------
    CdrError
        If the buffer is not a complete JointState.
    """
    stamp = header_stamp_ns(data)
    if stamp is None:
        raise CdrError("not a little-endian CDR buffer (expected the 00 01 encapsulation)")
    size = len(data)
    try:
        off = 12
        (ln,) = _U32.unpack_from(data, off)
        off += 4 + ln
        off += _pad(off - 4, 4)
        (n,) = _U32.unpack_from(data, off)
        off += 4
        if n > size:
            raise CdrError(f"JointState claims {n} names in a {size}-byte buffer")
        names = []
        for _ in range(n):
            off += _pad(off - 4, 4)
            (ln,) = _U32.unpack_from(data, off)
            off += 4
            if ln < 1 or off + ln > size:
                raise CdrError("JointState name runs past the buffer end")
            names.append(bytes(data[off: off + ln - 1]).decode("utf-8", errors="replace"))
            off += ln
    except struct.error as exc:
        raise CdrError(f"truncated JointState: {exc}") from None
    return _decode_arrays(data, off, stamp, tuple(names))
