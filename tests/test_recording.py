"""Recordings: message definitions, CDR bytes against rclpy, MCAP layout, round trips, crashes."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader
from mcap_ros2.decoder import DecoderFactory

from flexmpc_ros.recording import cdr, messages, topics
from flexmpc_ros.recording.bag import RUN_METADATA_NAME, BagWriter
from flexmpc_ros.recording.msgdefs import (
    SEPARATOR,
    find_share_dir,
    message_definition,
    msg_dependencies,
    type_hash,
)
from flexmpc_ros.recording.qos import qos_from_yaml, qos_to_yaml
from flexmpc_ros.recording.reader import RecordingError, iter_raw_messages, read_run

TOL = {
    "float_exact": 0.0,  # CDR round trips are bit exact
    "kill_wait_s": 20.0,  # how long to wait for the writer subprocess to report
}

TYPES = (topics.JOINT_STATE, topics.DIAGNOSTIC_ARRAY, topics.CLOCK_TYPE)


# ---------------------------------------------------------------------------------------------
# message definitions
# ---------------------------------------------------------------------------------------------
def _msg_file(pkg: str, name: str) -> str:
    return (find_share_dir(pkg) / "msg" / f"{name}.msg").read_text()


def test_joint_state_definition_is_rosbag2_concatenation():
    # closed form: top-level text, then Header, then Header's dependency Time (depth first)
    expected = (
        _msg_file("sensor_msgs", "JointState")
        + "\n" + "=" * 80 + "\nMSG: std_msgs/Header\n"
        + _msg_file("std_msgs", "Header")
        + "\n" + "=" * 80 + "\nMSG: builtin_interfaces/Time\n"
        + _msg_file("builtin_interfaces", "Time")
    )
    assert message_definition(topics.JOINT_STATE) == expected
    assert SEPARATOR == "=" * 80


def test_diagnostic_array_dependencies_sorted_and_each_once():
    text = message_definition(topics.DIAGNOSTIC_ARRAY)
    msg_lines = [ln for ln in text.splitlines() if ln.startswith("MSG: ")]
    # std::set order of the top-level dependencies, each followed by its own (depth first)
    assert msg_lines == [
        "MSG: diagnostic_msgs/DiagnosticStatus",
        "MSG: diagnostic_msgs/KeyValue",
        "MSG: std_msgs/Header",
        "MSG: builtin_interfaces/Time",
    ]
    assert text.count("=" * 80 + "\nMSG: ") == 4
    # a package-less field type takes the package of the message that uses it
    assert msg_dependencies("Foo a\n# Bar b\nbar_msgs/Baz[] c\nfloat64 d\n", "pkg") == [
        "bar_msgs/Baz",
        "pkg/Foo",
    ]


def test_definitions_parse_with_mcap_ros2_and_type_hashes():
    from mcap.records import Schema

    for ty in TYPES:
        schema = Schema(id=1, name=ty, encoding="ros2msg",
                        data=message_definition(ty).encode())
        assert DecoderFactory().decoder_for("cdr", schema) is not None
    for ty in TYPES:
        h = type_hash(ty)
        assert h.startswith("RIHS01_") and len(h) == len("RIHS01_") + 64
    # the hash is the one rosidl wrote for the type itself (not a dependency's)
    js = json.loads((find_share_dir("sensor_msgs") / "msg" / "JointState.json").read_text())
    own = [e for e in js["type_hashes"] if e["type_name"] == topics.JOINT_STATE]
    assert type_hash("sensor_msgs/JointState") == own[0]["hash_string"]


def test_bad_type_names_are_refused():
    with pytest.raises(ValueError, match="ROS type name"):
        message_definition("JointState")
    with pytest.raises(FileNotFoundError):
        message_definition("sensor_msgs/msg/NoSuchType")
    with pytest.raises(FileNotFoundError, match="looked in"):
        find_share_dir("no_such_pkg_flexmpc")


# ---------------------------------------------------------------------------------------------
# CDR bytes against rclpy
# ---------------------------------------------------------------------------------------------
def _padding_mask(ty: str, msg: dict, monkeypatch) -> np.ndarray:
    """Positions of alignment padding: the bytes that change when the encoder pads with 0xAA."""
    zero = cdr.encode(ty, msg)

    def align_aa(self, n):
        pad = (-(len(self.b) - 4)) % n
        if pad:
            self.b += b"\xaa" * pad

    cdr._string_seq_block.cache_clear()  # cached blocks hold their own padding
    monkeypatch.setattr(cdr._Writer, "align", align_aa)
    marked = cdr.encode(ty, msg)
    monkeypatch.undo()
    cdr._string_seq_block.cache_clear()
    assert len(zero) == len(marked)
    return np.frombuffer(zero, np.uint8) != np.frombuffer(marked, np.uint8)


def _rosbags_typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _rosbags_msg(ts, ty: str, d):
    """A message dict as the ``rosbags`` message object of type ``ty`` (its field definitions)."""
    from rosbags.interfaces import Nodetype

    def value(node, spec, v):
        if node == Nodetype.NAME:
            return _rosbags_msg(ts, spec, v)
        if node == Nodetype.BASE:
            return v
        (sub_node, sub_spec), _size = spec
        if sub_node == Nodetype.BASE and sub_spec[0] not in ("string", "wstring"):
            return np.asarray(v, dtype=sub_spec[0] if sub_spec[0] != "byte" else "uint8")
        return [value(sub_node, sub_spec, x) for x in v]

    _consts, fields = ts.fielddefs[ty]
    return ts.types[ty](**{name: value(node, spec, d[name]) for name, (node, spec) in fields})


def _listify(msg):
    if isinstance(msg, dict):
        return {k: _listify(v) for k, v in msg.items()}
    if isinstance(msg, list):
        return [_listify(v) for v in msg]
    if isinstance(msg, np.ndarray):
        return msg.tolist()
    return msg


def _rclpy_joint_state(d: dict):
    from sensor_msgs.msg import JointState

    m = JointState()
    m.header.stamp.sec = d["header"]["stamp"]["sec"]
    m.header.stamp.nanosec = d["header"]["stamp"]["nanosec"]
    m.header.frame_id = d["header"]["frame_id"]
    m.name = list(d["name"])
    m.position = list(map(float, d["position"]))
    m.velocity = list(map(float, d["velocity"]))
    m.effort = list(map(float, d["effort"]))
    return m


def _rclpy_diagnostics(d: dict):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    m = DiagnosticArray()
    m.header.stamp.sec = d["header"]["stamp"]["sec"]
    m.header.stamp.nanosec = d["header"]["stamp"]["nanosec"]
    for s in d["status"]:
        m.status.append(
            DiagnosticStatus(
                level=bytes([s["level"]]), name=s["name"], message=s["message"],
                hardware_id=s["hardware_id"],
                values=[KeyValue(key=kv["key"], value=kv["value"]) for kv in s["values"]],
            )
        )
    return m


def _rclpy_clock(d: dict):
    from rosgraph_msgs.msg import Clock

    m = Clock()
    m.clock.sec = d["clock"]["sec"]
    m.clock.nanosec = d["clock"]["nanosec"]
    return m


CASES = [
    (topics.JOINT_STATE, messages.joint_state(0, ()), _rclpy_joint_state),
    (topics.JOINT_STATE,
     messages.joint_state(1_234_567_891, topics.MEASUREMENT_NAMES, [0.5, -1.25e-4, -2.5e-5]),
     _rclpy_joint_state),
    (topics.JOINT_STATE,
     messages.joint_state(3_000_000_001, topics.PLANT_STATE_NAMES,
                          np.linspace(-1, 1, len(topics.PLANT_STATE_NAMES)),
                          np.linspace(2, 3, len(topics.PLANT_STATE_NAMES)),
                          [4.5] + [0.0] * (len(topics.PLANT_STATE_NAMES) - 1),
                          frame_id="crank_link"),
     _rclpy_joint_state),
    (topics.JOINT_STATE, messages.joint_state(7, topics.COMMAND_NAMES, [float("nan")],
                                              effort=[-5.0]),
     _rclpy_joint_state),
    (topics.DIAGNOSTIC_ARRAY,
     messages.diagnostic_array(42, [
         {"name": "flexmpc/plant", "level": messages.WARN, "message": "late",
          "values": {"late_commands": 3, "loop_rate_hz": "999.5"}},
         {"name": "x", "hardware_id": "hw0"},
     ]),
     _rclpy_diagnostics),
    (topics.DIAGNOSTIC_ARRAY, messages.diagnostic_array(0, []), _rclpy_diagnostics),
    (topics.CLOCK_TYPE, messages.clock(5_000_000_123), _rclpy_clock),
]


@pytest.mark.parametrize("ty,msg,to_rclpy", CASES)
def test_cdr_equals_rclpy_serialize_message(ty, msg, to_rclpy, monkeypatch):
    from rclpy.serialization import deserialize_message, serialize_message

    ours = cdr.encode(ty, msg)
    # bit-identical to rosbags' serializer (which zeroes its padding too)
    ts = _rosbags_typestore()
    assert ours == bytes(ts.serialize_cdr(_rosbags_msg(ts, ty, msg), ty))
    ref_msg = to_rclpy(msg)
    theirs = serialize_message(ref_msg)
    # Fast CDR may end its buffer with spare bytes and leaves padding uninitialized: compare
    # every data byte, and the padding must be zero on our side.
    assert len(theirs) >= len(ours)
    pad = _padding_mask(ty, _listify(msg), monkeypatch)
    a = np.frombuffer(ours, np.uint8)
    b = np.frombuffer(theirs[: len(ours)], np.uint8)
    assert np.array_equal(a[~pad], b[~pad])
    assert not a[pad].any()
    # and rclpy reads our bytes back as the same message
    back = deserialize_message(ours, type(ref_msg))
    if ty == topics.JOINT_STATE:  # NaN != NaN: compare field by field with NaN equality
        assert list(back.name) == list(ref_msg.name)
        for f in ("position", "velocity", "effort"):
            np.testing.assert_array_equal(np.asarray(getattr(back, f)),
                                          np.asarray(getattr(ref_msg, f)))
        assert back.header == ref_msg.header
    else:
        assert back == ref_msg


def test_encode_refuses_types_it_has_no_encoder_for():
    with pytest.raises(ValueError, match="no CDR encoder for geometry_msgs/msg/Vector3"):
        cdr.encode("geometry_msgs/msg/Vector3", {"x": 1.0, "y": -2.0, "z": 3.5})


# ---------------------------------------------------------------------------------------------
# message builders
# ---------------------------------------------------------------------------------------------
def test_time_split_follows_ros_convention():
    # builtin_interfaces/Time.msg: "-1.7 seconds is represented as {sec: -2, nanosec: 3e8}"
    assert messages.time_msg(-1_700_000_000) == {"sec": -2, "nanosec": 300_000_000}
    assert messages.time_msg(1_700_000_000) == {"sec": 1, "nanosec": 700_000_000}
    assert messages.time_to_ns(messages.time_msg(-1_700_000_000)) == -1_700_000_000
    assert messages.stamp_ns_from_s(0.0015) == 1_500_000


def test_builders_refuse_bad_input():
    with pytest.raises(ValueError, match="one entry per name"):
        messages.joint_state(0, ("a", "b"), [1.0])
    with pytest.raises(ValueError, match="finite"):
        messages.joint_state(float("nan"), ("a",))
    with pytest.raises(TypeError, match="str"):
        messages.joint_state(0, ("a", 3))
    with pytest.raises(ValueError, match="int32"):
        messages.time_msg(2**31 * messages.NS_PER_S)
    with pytest.raises(ValueError, match="0..255"):
        messages.diagnostic_array(0, [{"name": "x", "level": 300}])
    with pytest.raises(ValueError, match="'name'"):
        messages.diagnostic_array(0, [{"level": 0}])
    with pytest.raises(ValueError, match="finite"):
        messages.stamp_ns_from_s(float("inf"))


# ---------------------------------------------------------------------------------------------
# QoS YAML
# ---------------------------------------------------------------------------------------------
def test_qos_yaml_is_rosbag2_jazzy_format():
    expected = textwrap.dedent(
        """\
        - history: keep_last
          depth: 10
          reliability: reliable
          durability: volatile
          deadline:
            sec: 9223372036
            nsec: 854775807
          lifespan:
            sec: 9223372036
            nsec: 854775807
          liveliness: automatic
          liveliness_lease_duration:
            sec: 9223372036
            nsec: 854775807
          avoid_ros_namespace_conventions: false"""
    )
    assert qos_to_yaml(topics.default_qos(topics.MEASUREMENT)) == expected
    assert qos_from_yaml(expected) == [topics.default_qos(topics.MEASUREMENT)]
    two = qos_to_yaml([topics.TOPIC_QOS[topics.REFERENCE], topics.TOPIC_QOS[topics.CLOCK]])
    assert qos_from_yaml(two) == [topics.TOPIC_QOS[topics.REFERENCE],
                                  topics.TOPIC_QOS[topics.CLOCK]]
    assert qos_from_yaml("[]") == [] and qos_to_yaml([]) == "[]"


def test_qos_yaml_reads_integer_enums_of_older_bags():
    # format of a Humble bag (rosbag2 issue #1237): rmw enum integers
    old = ("- history: 3\n  depth: 0\n  reliability: 1\n  durability: 1\n  deadline:\n"
           "    sec: 9223372036\n    nsec: 854775807\n  lifespan:\n    sec: 9223372036\n"
           "    nsec: 854775807\n  liveliness: 1\n  liveliness_lease_duration:\n"
           "    sec: 9223372036\n    nsec: 854775807\n  avoid_ros_namespace_conventions: false")
    (p,) = qos_from_yaml(old)
    assert (p["history"], p["reliability"], p["durability"], p["liveliness"]) == (
        "unknown", "reliable", "transient_local", "automatic")


def test_qos_presets_follow_design_table():
    r = topics.TOPIC_QOS
    assert (r[topics.REFERENCE]["durability"], r[topics.REFERENCE]["depth"]) == ("transient_local",
                                                                                 1)
    assert (r[topics.CLOCK]["reliability"], r[topics.CLOCK]["depth"]) == ("best_effort", 1)
    for t in (topics.MEASUREMENT, topics.PLANT_STATE, topics.STATE_ESTIMATE, topics.TORQUE_COMMAND,
              topics.DIAGNOSTICS):
        assert (r[t]["reliability"], r[t]["durability"], r[t]["history"], r[t]["depth"]) == (
            "reliable", "volatile", "keep_last", 10)
    with pytest.raises(ValueError, match="reliability"):
        topics.qos_profile(reliability="sometimes")
    with pytest.raises(ValueError, match="unknown QoS keys"):
        topics.validate_qos({"depht": 3})
    d = topics.default_qos(topics.MEASUREMENT)
    d["depth"] = 99  # a copy: the preset is unchanged
    assert topics.TOPIC_QOS[topics.MEASUREMENT]["depth"] == 10


# ---------------------------------------------------------------------------------------------
# MCAP files
# ---------------------------------------------------------------------------------------------
def _write_small(path: Path, n: int = 50) -> list[dict]:
    sent = []
    with BagWriter(path, chunk_size=4096, time_base="simulated") as bag:
        bag.add_run_metadata({"controller": "mpc", "fc_hz": 1000.0, "perturb": {"L1": 0.8},
                              "seed": np.int64(3)})
        for topic, ty in topics.TOPIC_TYPES.items():
            bag.add_topic(topic, ty)
        for k in range(n):
            ns = 1_000_000 * k
            m = messages.joint_state(ns, topics.MEASUREMENT_NAMES, [0.01 * k, 1e-5 * k, 5e-6 * k])
            bag.write(topics.MEASUREMENT, m, log_time_ns=ns + 250_000, publish_time_ns=ns + 100_000)
            sent.append(m)
        bag.write(topics.DIAGNOSTICS, messages.diagnostic_array(5, [{"name": "plant",
                                                                     "values": {"a": 1}}]),
                  log_time_ns=6)
        bag.write(topics.CLOCK, messages.clock(9), log_time_ns=9)
    return sent


def test_file_layout_as_rosbag2_writes_it(tmp_path):
    p = tmp_path / "a.mcap"
    _write_small(p)
    with open(p, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert header.profile == "ros2" and header.library.startswith("flexmpc_ros/")
    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == set(TYPES)  # one schema per type
    for name, s in schemas.items():
        assert s.encoding == "ros2msg"
        assert s.data.decode() == message_definition(name)
    chans = {c.topic: c for c in summary.channels.values()}
    # a channel per topic with messages: the registered topics that stayed silent have none
    assert set(chans) == {topics.MEASUREMENT, topics.DIAGNOSTICS, topics.CLOCK}
    for topic, c in chans.items():
        assert c.message_encoding == "cdr"
        assert c.metadata["offered_qos_profiles"] == qos_to_yaml(topics.default_qos(topic))
        assert c.metadata["topic_type_hash"] == type_hash(topics.TOPIC_TYPES[topic])
    assert summary.statistics.message_count == 52
    assert all(c > 0 for c in summary.statistics.channel_message_counts.values())
    assert not summary.attachment_indexes
    assert metadata["flexmpc_time"]["time_base"] == "simulated"
    assert summary.chunk_indexes and all(ci.compression == "zstd" for ci in summary.chunk_indexes)
    run_md = metadata[RUN_METADATA_NAME]
    assert {k: json.loads(v) for k, v in run_md.items()} == {
        "controller": "mpc", "fc_hz": 1000.0, "perturb": {"L1": 0.8}, "seed": 3}


def test_round_trip_with_official_reader(tmp_path):
    p = tmp_path / "b.mcap"
    sent = _write_small(p)
    with open(p, "rb") as f:
        got = [
            (ch.topic, msg.log_time, msg.publish_time, msg.sequence, dec)
            for _, ch, msg, dec in make_reader(f, decoder_factories=[DecoderFactory()])
            .iter_decoded_messages(topics=[topics.MEASUREMENT])
        ]
    assert len(got) == len(sent)
    for (topic, log_t, pub_t, _seq, dec), m in zip(got, sent, strict=True):
        assert topic == topics.MEASUREMENT
        stamp = messages.time_to_ns(m["header"]["stamp"])
        assert (log_t, pub_t) == (stamp + 250_000, stamp + 100_000)
        assert messages.time_to_ns(dec.header.stamp) == stamp
        assert list(dec.name) == m["name"]
        np.testing.assert_array_equal(np.asarray(dec.position), m["position"])
        assert list(dec.velocity) == [] and list(dec.effort) == []
    assert [g[3] for g in got] == list(range(1, len(sent) + 1))  # per-channel sequence
    run = read_run(p)
    js = run.joint(topics.MEASUREMENT)
    assert not run.truncated and run.decode_errors == 0
    np.testing.assert_array_equal(js.position, np.array([m["position"] for m in sent]))
    assert np.all(np.isnan(js.velocity)) and js.velocity.shape == (len(sent), 3)
    assert run.metadata["perturb"] == {"L1": 0.8}
    assert run.diagnostics[0].statuses[0]["values"] == {"a": "1"}
    assert run.clock_ns.tolist() == [9]
    assert len(run.joint(topics.PLANT_STATE)) == 0  # registered, no messages: empty series
    assert topics.PLANT_STATE not in run.topics
    assert run.time_base == "simulated"
    with BagWriter(tmp_path / "c.mcap") as bag:  # publish_time defaults to log_time
        bag.write(topics.MEASUREMENT, sent[3], log_time_ns=7)
    (m,) = iter_raw_messages(tmp_path / "c.mcap")
    assert (m.log_time_ns, m.publish_time_ns) == (7, 7)
    assert read_run(tmp_path / "c.mcap").time_base is None


def test_raw_cdr_from_rclpy_round_trip(tmp_path):
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    p = tmp_path / "raw.mcap"
    msgs = []
    with BagWriter(p) as bag:
        bag.add_topic(topics.PLANT_STATE, topics.JOINT_STATE)
        for k in range(20):
            m = JointState()
            m.header.stamp.sec, m.header.stamp.nanosec = k, 500
            m.name = list(topics.PLANT_STATE_NAMES)
            m.position = [float(k + i) for i in range(len(topics.PLANT_STATE_NAMES))]
            m.velocity = [float(-i) for i in range(len(topics.PLANT_STATE_NAMES))]
            m.effort = [1.5 * k] + [0.0] * (len(topics.PLANT_STATE_NAMES) - 1)
            bag.write_raw(topics.PLANT_STATE, serialize_message(m), k * 10**9 + 900,
                          k * 10**9 + 500)
            msgs.append(m)
    run = read_run(p)
    ps = run.joint(topics.PLANT_STATE)
    assert ps.names == topics.PLANT_STATE_NAMES
    np.testing.assert_array_equal(ps.position, np.array([list(m.position) for m in msgs]))
    np.testing.assert_array_equal(ps.velocity, np.array([list(m.velocity) for m in msgs]))
    np.testing.assert_array_equal(ps.column("q", "effort"), [1.5 * k for k in range(20)])
    assert ps.stamp_ns.tolist() == [k * 10**9 + 500 for k in range(20)]
    assert ps.log_time_ns.tolist() == [k * 10**9 + 900 for k in range(20)]


def test_iter_raw_messages_complete_and_truncated(tmp_path):
    p = tmp_path / "rawit.mcap"
    payloads = [cdr.encode(topics.CLOCK_TYPE, messages.clock(k)) for k in range(30)]
    bag = BagWriter(p)
    for k, data in enumerate(payloads[:20]):
        bag.write_raw(topics.CLOCK, data, 100 + k, k)
        bag.write(topics.REFERENCE, messages.joint_state(k, topics.COMMAND_NAMES, [0.5]), 100 + k)
    bag.flush()
    flushed = p.stat().st_size
    for k, data in enumerate(payloads[20:], start=20):
        bag.write_raw(topics.CLOCK, data, 100 + k, k)
    bag.close()
    got = list(iter_raw_messages(p, topics=[topics.CLOCK]))
    assert [g.data for g in got] == payloads
    assert [(g.log_time_ns, g.publish_time_ns) for g in got] == [(100 + k, k) for k in range(30)]
    assert got[0].type_name == topics.CLOCK_TYPE
    assert qos_from_yaml(got[0].offered_qos_profiles) == [topics.TOPIC_QOS[topics.CLOCK]]
    cut = tmp_path / "rawcut.mcap"
    cut.write_bytes(p.read_bytes()[: flushed + 30])
    got = list(iter_raw_messages(cut))
    assert [g.data for g in got if g.topic == topics.CLOCK] == payloads[:20]
    assert sum(g.topic == topics.REFERENCE for g in got) == 20


def test_writer_refuses_bad_calls(tmp_path):
    bag = BagWriter(tmp_path / "c.mcap")
    bag.add_topic("/x", "sensor_msgs/JointState")
    with pytest.raises(ValueError, match="already registered"):
        bag.add_topic("/x", topics.CLOCK_TYPE)
    with pytest.raises(ValueError, match="not registered"):
        bag.write_raw("/unknown", b"\x00\x01\x00\x00", 0)
    with pytest.raises(ValueError, match="uint64"):
        bag.write(topics.CLOCK, messages.clock(0), log_time_ns=-1)
    with pytest.raises(TypeError, match="nanoseconds"):
        bag.write(topics.CLOCK, messages.clock(0), log_time_ns=1.5)
    with pytest.raises(ValueError, match="encapsulation"):
        bag.write_raw("/x", b"\x01", 0)
    with pytest.raises(ValueError, match="publish_time_ns .* is after log_time_ns"):
        bag.write_raw("/x", b"\x00\x01\x00\x00", 5, 6)
    with pytest.raises(FileNotFoundError):
        bag.add_topic("/y", "sensor_msgs/msg/NoSuchType")
    with pytest.raises(ValueError, match="starting with '/'"):
        bag.add_topic("x", topics.CLOCK_TYPE)
    with pytest.raises(TypeError, match="str to str"):
        bag.add_metadata("m", {"a": 1})
    bag.close()
    bag.close()  # idempotent
    with pytest.raises(RuntimeError, match="closed"):
        bag.write(topics.CLOCK, messages.clock(0), 0)
    with pytest.raises(ValueError, match="compression"):
        BagWriter(tmp_path / "d.mcap", compression="gzip")
    with pytest.raises(ValueError, match="chunk_size"):
        BagWriter(tmp_path / "d.mcap", chunk_size=0)
    with pytest.raises(ValueError, match="time_base"):
        BagWriter(tmp_path / "d.mcap", time_base="sim")


def test_reader_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_run(tmp_path / "missing.mcap")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(RecordingError, match="not an MCAP"):
        read_run(bad)


# ---------------------------------------------------------------------------------------------
# crash safety
# ---------------------------------------------------------------------------------------------
def test_truncated_after_flush_is_readable(tmp_path):
    p = tmp_path / "t.mcap"
    bag = BagWriter(p)  # default chunk size: nothing reaches the disk before a flush
    bag.add_run_metadata({"controller": "pid"})
    for k in range(300):
        bag.write(topics.MEASUREMENT, messages.joint_state(k, topics.MEASUREMENT_NAMES, [k, 0.0,
                                                                                         0.0]), k)
    bag.flush()
    flushed = p.stat().st_size
    for k in range(300, 400):
        bag.write(topics.MEASUREMENT, messages.joint_state(k, topics.MEASUREMENT_NAMES, [k, 0.0,
                                                                                         0.0]), k)
    bag.close()
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    for n_bytes, expect in ((flushed, 300), (flushed + 7, 300), (flushed + 600, 300),
                            (len(data) - 20, 400)):
        cut.write_bytes(data[:n_bytes])
        run = read_run(cut)
        assert run.truncated
        assert len(run.joint(topics.MEASUREMENT)) == expect
        np.testing.assert_array_equal(run.joint(topics.MEASUREMENT).column("crank"),
                                      np.arange(expect))
        assert run.metadata == {"controller": "pid"}
        # the official summary-based path cannot open it; the linear path reads the prefix
        with open(cut, "rb") as f, pytest.raises(Exception):  # noqa: B017
            list(make_reader(f).iter_messages())
        with open(cut, "rb") as f:
            got = []
            with pytest.raises(Exception):  # noqa: B017 - EndOfFile at the cut
                for item in NonSeekingReader(f).iter_messages(log_time_order=False):
                    got.append(item)
            if n_bytes < len(data) - 20:
                assert len(got) == 300
    cut.write_bytes(data[:8])  # only the magic
    run = read_run(cut)
    assert run.truncated and run.message_count == 0


def test_flush_interval_keeps_file_readable_while_open(tmp_path):
    p = tmp_path / "open.mcap"
    bag = BagWriter(p, flush_interval_s=1e-9)  # flushes on every message
    for k in range(5):
        bag.write(topics.CLOCK, messages.clock(k), k)
    run = read_run(p)
    assert run.truncated and run.clock_ns.tolist() == [0, 1, 2, 3, 4]
    bag.close()
    assert not read_run(p).truncated
    with pytest.raises(ValueError, match="flush_interval_s"):
        BagWriter(tmp_path / "x.mcap", flush_interval_s=0)


_KILLED_WRITER = """
import sys, time
from flexmpc_ros.recording.bag import BagWriter
from flexmpc_ros.recording import messages, topics
bag = BagWriter(sys.argv[1])
bag.add_run_metadata({"controller": "mpc"})
k = 0
for k in range(2000):
    bag.write(topics.MEASUREMENT, messages.joint_state(k, topics.MEASUREMENT_NAMES, [k, 0.0, 0.0]),
              k)
bag.flush()
print("flushed", flush=True)
while True:  # keeps writing (unflushed) until killed
    k += 1
    bag.write(topics.MEASUREMENT, messages.joint_state(k, topics.MEASUREMENT_NAMES, [k, 0.0, 0.0]),
              k)
    if k % 1000 == 0:
        time.sleep(0.001)
"""


def test_sigkill_after_flush_keeps_flushed_messages(tmp_path):
    p = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(p)],
                            stdout=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        line = proc.stdout.readline()
        assert line.strip() == "flushed", f"writer said {line!r}"
        assert time.monotonic() - t0 < TOL["kill_wait_s"]
        time.sleep(0.2)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=TOL["kill_wait_s"])
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    run = read_run(p)
    q = run.joint(topics.MEASUREMENT).column("crank")
    assert run.truncated
    assert q.size >= 2000
    np.testing.assert_array_equal(q, np.arange(q.size))  # a gap-free prefix
    assert run.metadata == {"controller": "mpc"}


# ---------------------------------------------------------------------------------------------
# other tools on our files: pymcap-cli doctor, rosbags
# ---------------------------------------------------------------------------------------------
ROOT = Path(__file__).resolve().parents[1]
COMMITTED_BAGS = sorted((ROOT / "bags").glob("*.mcap"))
#: doctor's advisory notes (severity info) that describe a choice, not a fault: the files have
#: no attachments; and the recorder node ends its chunk every flush_period_s (0.1 s: what a
#: SIGKILL can lose), which at the graph's message rates is below doctor's 64 kB median
DOCTOR_NOTES = {"NO_ATTACHMENTS": "any", "SMALL_CHUNKS": "recorder"}


def _simulated_recording(path: Path, controller: str = "pid") -> Path:
    from flexmpc_ros.recording.simrec import SimRecorder
    from flexmpc_ros.sim.closedloop import Scenario, simulate

    simulate(Scenario(controller=controller, duration_s=0.25), SimRecorder(path))
    return path


def doctor_findings(paths) -> dict[str, list[dict]]:
    """``pymcap-cli doctor`` of each file (run side by side): its findings as JSON objects."""
    exe = Path(sys.executable).with_name("pymcap-cli")
    procs = {str(p): subprocess.Popen([str(exe), "doctor", str(p), "--format", "jsonl"],
                                      stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for p in paths}
    out = {}
    for p, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=300)
        lines = [json.loads(ln) for ln in stdout.splitlines() if ln.startswith("{")]
        summary = [ln for ln in lines if ln["type"] == "summary"]
        assert summary and summary[0]["complete"], f"doctor did not finish {p}: {stderr}"
        out[p] = [ln for ln in lines if ln["type"] == "finding"]
    return out


def test_doctor_finds_nothing_on_a_committed_bag_and_an_inprocess_recording(tmp_path):
    """A recording of the recorder node over ROS 2 (lockstep, the smallest of bags/; the three
    are made alike) and one of an in-process simulation."""
    bag = ROOT / "bags" / "s0_mpc_100hz.mcap"
    sim = _simulated_recording(tmp_path / "sim.mcap")
    found = doctor_findings([bag, sim])
    for path, maker in ((bag, "recorder"), (sim, "inprocess")):
        ours = [f for f in found[str(path)]
                if not (f["severity"] == "info" and DOCTOR_NOTES.get(f["code"]) in ("any", maker))]
        assert not ours, f"{path}: {ours[:5]}"


def test_committed_bags_follow_the_time_conventions():
    for path in COMMITTED_BAGS:
        run = read_run(path)
        assert run.time_base == "simulated", path
        assert all(info.count > 0 for info in run.topics.values()), path
        for series in run.joints.values():
            assert np.all(series.publish_time_ns <= series.log_time_ns), (path, series.topic)
        # every stamp is simulated time: within the run, not the wall clock's year
        end = run.end_time_ns
        for series in run.joints.values():
            assert np.all(series.stamp_ns <= end + 10**9), (path, series.topic)
        assert all(0 <= d.stamp_ns <= end + 10**9 for d in run.diagnostics), path


def test_rosbags_reads_what_mcap_reads(tmp_path):
    """rosbags (its own MCAP reader and CDR deserializer) against mcap + mcap_ros2."""
    from rosbags.rosbag2 import Reader

    ts = _rosbags_typestore()
    for path in (_simulated_recording(tmp_path / "mpc.mcap", "mpc"), COMMITTED_BAGS[0]):
        with open(path, "rb") as f:
            theirs = [(ch.topic, m.log_time, dec) for _s, ch, m, dec in
                      make_reader(f, decoder_factories=[DecoderFactory()])
                      .iter_decoded_messages(log_time_order=False)]
        with Reader(path) as reader:
            assert {c.topic: c.msgtype for c in reader.connections} == {
                t: info.type_name for t, info in read_run(path).topics.items()}
            ours = [(c.topic, t, ts.deserialize_cdr(raw, c.msgtype))
                    for c, t, raw in reader.messages()]
        assert len(ours) == len(theirs) > 0
        assert sorted((t, lt) for t, lt, _ in ours) == sorted((t, lt) for t, lt, _ in theirs)
        by_key = {(t, lt, messages.time_to_ns(d.header.stamp)): d for t, lt, d in theirs
                  if t == topics.MEASUREMENT}
        checked = 0
        for topic, lt, msg in ours:
            if topic != topics.MEASUREMENT:
                continue
            ref = by_key[(topic, lt, messages.time_to_ns(msg.header.stamp))]
            assert list(msg.name) == list(ref.name)
            np.testing.assert_array_equal(msg.position, np.asarray(ref.position))
            checked += 1
        assert checked > 0
