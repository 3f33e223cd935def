"""The fast JointState CDR codec of the nodes against rclpy and mcap_ros2 (no processes)."""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest

pytest.importorskip("rclpy")

from mcap_ros2.decoder import DecoderFactory  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from flexmpc_ros.recording import topics  # noqa: E402
from flexmpc_ros.recording.msgdefs import message_definition  # noqa: E402
from flexmpc_ros.ros.codec import (  # noqa: E402
    CdrError,
    JointStateCodec,
    decode_joint_state,
    header_stamp_ns,
    split_stamp,
)

TOL = {"exact": 0.0}  # CDR carries float64 bit for bit

NAME_SETS = [
    topics.MEASUREMENT_NAMES,
    topics.COMMAND_NAMES,
    topics.PLANT_STATE_NAMES,
    ("q", "q_erls", "u1", "d_tau"),
    ("a",),  # odd string lengths exercise the padding
    ("abc", "de", "fghij"),
    (),
]


def _rng_arrays(n, seed):
    rng = np.random.default_rng(seed)
    return rng.standard_normal(n), rng.standard_normal(n), rng.standard_normal(n)


@pytest.mark.parametrize("names", NAME_SETS)
@pytest.mark.parametrize("with_effort", [True, False])
def test_encode_reads_back_with_rclpy(names, with_effort):
    c = JointStateCodec(names)
    pos, vel, eff = _rng_arrays(len(names), 1)
    stamp = 1_234_567_890_123
    data = c.encode(stamp, pos, vel, eff if with_effort else None)
    m = deserialize_message(data, JointState)
    assert tuple(m.name) == tuple(names)
    assert (m.header.stamp.sec, m.header.stamp.nanosec) == (1234, 567_890_123)
    assert m.header.frame_id == ""
    np.testing.assert_array_equal(np.asarray(m.position), pos)
    np.testing.assert_array_equal(np.asarray(m.velocity), vel)
    if with_effort:
        np.testing.assert_array_equal(np.asarray(m.effort), eff)
    else:
        assert len(m.effort) == 0


@pytest.mark.parametrize("names", NAME_SETS)
def test_decode_reads_rclpy_bytes(names):
    pos, vel, eff = _rng_arrays(len(names), 2)
    m = JointState()
    m.header.stamp.sec, m.header.stamp.nanosec = 7, 999_999_999
    m.name = list(names)
    m.position, m.velocity, m.effort = pos.tolist(), vel.tolist(), []
    data = serialize_message(m)
    for dec in (JointStateCodec(names).decode, JointStateCodec(("other",)).decode,
                decode_joint_state):
        d = dec(data)
        assert d.stamp_ns == 7_999_999_999
        assert d.names == tuple(names)
        np.testing.assert_array_equal(d.position, pos)
        np.testing.assert_array_equal(d.velocity, vel)
        assert d.effort.shape == (0,)


def test_mcap_ros2_decoder_reads_codec_bytes():
    from mcap.records import Schema

    schema = Schema(id=1, name=topics.JOINT_STATE, encoding="ros2msg",
                    data=message_definition(topics.JOINT_STATE).encode())
    decoder = DecoderFactory().decoder_for("cdr", schema)
    c = JointStateCodec(topics.PLANT_STATE_NAMES)
    pos, vel, eff = _rng_arrays(len(topics.PLANT_STATE_NAMES), 3)
    m = decoder(c.encode(42, pos, vel, eff))
    assert list(m.name) == list(topics.PLANT_STATE_NAMES)
    np.testing.assert_array_equal(np.asarray(m.effort), eff)
    assert m.header.stamp.nanosec == 42


def test_special_values_survive():
    c = JointStateCodec(("a", "b", "c"))
    vals = np.array([np.nan, np.inf, -0.0])
    d = c.decode(c.encode(0, vals))
    assert np.isnan(d.position[0]) and np.isinf(d.position[1])
    assert np.signbit(d.position[2])


def test_wrong_sizes_and_names_are_refused():
    c = JointStateCodec(("crank",))
    with pytest.raises(ValueError, match="1 entries"):
        c.encode(0, [1.0, 2.0])
    with pytest.raises(TypeError):
        JointStateCodec(("ok", 3))


@pytest.mark.parametrize("cut", [0, 3, 8, 13, 20, 30])
def test_truncated_or_garbage_bytes_raise_cdr_error(cut):
    data = JointStateCodec(topics.MEASUREMENT_NAMES).encode(5, [1.0, 2.0, 3.0])
    with pytest.raises(CdrError):
        decode_joint_state(data[:cut] if cut else b"\x00\x00\x00\x00garbage")
    with pytest.raises((CdrError, IndexError)):
        JointStateCodec(topics.MEASUREMENT_NAMES).decode(data[: len(data) - 9])


def test_array_count_past_the_end_is_refused():
    data = bytearray(JointStateCodec(("x",)).encode(0, [1.0]))
    # position count sits right after the names block; claim a huge array
    off = data.index(struct.pack("<I", 1), 16 + 4)
    data[off:off + 4] = struct.pack("<I", 10**6)
    with pytest.raises(CdrError):
        decode_joint_state(bytes(data))


def test_header_stamp_of_every_recorded_type():
    c = Clock()
    c.clock.sec, c.clock.nanosec = 3, 4
    assert header_stamp_ns(serialize_message(c)) == 3_000_000_004
    from diagnostic_msgs.msg import DiagnosticArray

    a = DiagnosticArray()
    a.header.stamp.sec, a.header.stamp.nanosec = 1, 2
    assert header_stamp_ns(serialize_message(a)) == 1_000_000_002
    assert header_stamp_ns(b"\x00\x01") is None
    assert header_stamp_ns(b"\x00\x00\x00\x00" + bytes(8)) is None  # big endian: not ours


def test_split_stamp():
    assert split_stamp(1_500_000_001) == (1, 500_000_001)
    assert split_stamp(-1) == (-1, 999_999_999)
    with pytest.raises(ValueError, match="int32"):
        split_stamp(2**31 * 1_000_000_000)


@pytest.mark.parametrize("names", NAME_SETS[:-1])
@pytest.mark.parametrize("sizes", [(1, 0, 1), (0, 0, 1), (1, 1, 1), (1, 0, 0), (0, 0, 0)])
def test_fixed_layout_packs_the_codecs_bytes_and_reads_them_back(names, sizes):
    c = JointStateCodec(names)
    n = len(names)
    sizes = tuple(k * n for k in sizes)
    f = c.fixed(sizes)
    arrays = [a if k else None for a, k in zip(_rng_arrays(n, 4), sizes, strict=True)]
    values = [v for a in arrays if a is not None for v in a.tolist()]
    stamp = 1_234_567_890_123
    data = f.pack(stamp, *values)
    assert data == c.encode(stamp, *arrays)
    assert len(data) == f.size
    assert f.unpack(data) == (stamp, *values)
    m = deserialize_message(data, JointState)
    assert tuple(m.name) == tuple(names)
    np.testing.assert_array_equal(np.asarray(m.position), arrays[0] if sizes[0] else [])


def test_fixed_layout_refuses_what_is_not_its_layout():
    c = JointStateCodec(topics.MEASUREMENT_NAMES)
    f = c.fixed((3, 0, 3))
    good = f.pack(5, 1.0, 2.0, 3.0, 0.5, 0.0, 0.0)
    assert f.unpack(good) == (5, 1.0, 2.0, 3.0, 0.5, 0.0, 0.0)
    other_names = JointStateCodec(("crank", "follower_midspan", "follower_midspan_chorD"))
    assert f.unpack(other_names.encode(5, [1.0, 2.0, 3.0], None, [0.5, 0.0, 0.0])) is None
    assert f.unpack(c.encode(5, [1.0, 2.0, 3.0])) is None              # no effort
    assert f.unpack(c.encode(5, [1.0, 2.0, 3.0], [0.0] * 3, [0.5, 0.0, 0.0])) is None
    assert f.unpack(good[:-8]) is None and f.unpack(good + b"\x00" * 8) is None
    assert f.unpack(b"\x01\x00" + good[2:]) is None                    # big endian
    lying = bytearray(good)
    lying[88:92] = struct.pack("<I", 2)                                # position count 2
    assert f.unpack(bytes(lying)) is None
    with pytest.raises(CdrError):
        c.decode(bytes(lying)[:40])
    assert math.isnan(f.unpack(f.pack(5, math.nan, 2.0, 3.0, 0.5, 0.0, 0.0))[1])


def test_fixed_layout_checks_its_arguments():
    c = JointStateCodec(topics.COMMAND_NAMES)
    with pytest.raises(ValueError, match="sizes"):
        c.fixed((0, 0, 2))
    with pytest.raises(ValueError, match="sizes"):
        c.fixed((1, 1))
    f = c.fixed((0, 0, 1))
    with pytest.raises(ValueError, match="1 values expected, got 2"):
        f.pack(0, 1.0, 2.0)
    with pytest.raises(ValueError, match="int32"):
        f.pack(2**31 * 10**9, 1.0)
