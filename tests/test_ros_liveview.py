"""Live view: a Foxglove WebSocket client watches a running graph (``flexmpc run --foxglove``).

The client speaks the protocol itself (Foxglove WebSocket protocol v1: ``serverInfo`` and
``advertise`` from the server, ``subscribe`` from the client, binary message frames of opcode
0x01 = ``[op u8][subscription id u32][log time u64][payload]``, little endian) and decodes
each payload with the schema the server advertised, as Foxglove does. It offers both names of
the protocol: foxglove-sdk 0.30's server accepts ``foxglove.sdk.v1`` (the protocol's current
name, same messages) and refuses a client that offers only ``foxglove.websocket.v1``.
"""
from __future__ import annotations

import json
import socket
import struct
import threading
import time

import pytest

pytest.importorskip("rclpy")
websockets_sync = pytest.importorskip("websockets.sync.client")

from mcap.records import Schema  # noqa: E402
from mcap_ros2.decoder import DecoderFactory  # noqa: E402

from flexmpc_ros.recording import topics  # noqa: E402
from flexmpc_ros.recording.reader import read_run  # noqa: E402
from flexmpc_ros.ros import launch  # noqa: E402
from flexmpc_ros.ros.recorder_node import RecorderConfig  # noqa: E402
from flexmpc_ros.sim.closedloop import Scenario  # noqa: E402

NAMESPACE = "/live"
WATCHED = (topics.PLANT_STATE, topics.DIAGNOSTICS)
CONNECT_S = 60.0  # the recorder (the server) starts first; the client retries until then
WANT_MESSAGES = 20
SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Client(threading.Thread):
    """Connects as soon as the server is up, subscribes to the watched topics, decodes."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.port = port
        self.channels: dict[str, dict] = {}
        self.received: dict[str, list] = {t: [] for t in WATCHED}
        self.subprotocol = None
        self.error: BaseException | None = None
        self.done = threading.Event()

    def run(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc
        finally:
            self.done.set()

    def _run(self) -> None:
        deadline = time.monotonic() + CONNECT_S
        while True:
            try:
                ws = websockets_sync.connect(f"ws://127.0.0.1:{self.port}",
                                             subprotocols=SUBPROTOCOLS,
                                             open_timeout=2.0)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        with ws:
            self.subprotocol = ws.subprotocol
            decoders, topic_of = {}, {}
            factory = DecoderFactory()
            while time.monotonic() < deadline + 30.0:
                frame = ws.recv(timeout=30.0)
                if isinstance(frame, str):
                    msg = json.loads(frame)
                    if msg.get("op") != "advertise":
                        continue
                    subs = []
                    for ch in msg["channels"]:
                        self.channels[ch["topic"]] = ch
                        for t in WATCHED:
                            if ch["topic"] == NAMESPACE + t:
                                sub_id = len(topic_of) + 1
                                topic_of[sub_id] = t
                                decoders[sub_id] = factory.decoder_for(
                                    ch["encoding"], Schema(
                                        id=ch["id"], name=ch["schemaName"],
                                        encoding=ch["schemaEncoding"],
                                        data=ch["schema"].encode()))
                                subs.append({"id": sub_id, "channelId": ch["id"]})
                    if subs:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                    continue
                assert frame[0] == 0x01, f"unexpected binary opcode {frame[0]}"
                sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                topic = topic_of[sub_id]
                self.received[topic].append((log_time, decoders[sub_id](frame[13:])))
                if all(len(v) >= WANT_MESSAGES for v in self.received.values()):
                    return


@pytest.mark.ros
def test_foxglove_client_receives_plant_state_and_diagnostics(tmp_path):
    port = _free_port()
    client = _Client(port)
    client.start()
    sc = Scenario(controller="mpc", duration_s=1.0)
    t0 = time.monotonic()
    res = launch.run_graph(sc, mode="lockstep", bag=tmp_path / "run.mcap", namespace=NAMESPACE,
                      foxglove_port=port)
    client.done.wait(5.0)
    print(f"live view run: {time.monotonic() - t0:.1f} s")
    assert client.error is None, repr(client.error)
    assert client.subprotocol in SUBPROTOCOLS
    # every recorded topic is a channel under the graph's name, CDR with a ros2msg schema
    assert set(client.channels) == {NAMESPACE + t for t in topics.TOPIC_TYPES}
    for ch in client.channels.values():
        assert ch["encoding"] == "cdr" and ch["schemaEncoding"] == "ros2msg"
    states = client.received[topics.PLANT_STATE]
    assert len(states) >= WANT_MESSAGES
    for _log_time, m in states:
        assert list(m.name[:2]) == ["q", "q_erls"] and m.name[-1] == topics.COMMAND_JOINT
        assert len(m.position) == len(m.name)
    # the live messages are the recorded ones
    run = read_run(res.bag)
    ps = run.joint(topics.PLANT_STATE)
    by_stamp = dict(zip(ps.stamp_ns.tolist(), ps.column("q").tolist(), strict=True))
    for _log_time, m in states:
        stamp = m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec
        assert by_stamp[stamp] == m.position[0]
    statuses = [s.name for _t, m in client.received[topics.DIAGNOSTICS] for s in m.status]
    assert any(name.endswith("/plant") for name in statuses), statuses


def test_recorder_refuses_a_bad_live_view_port(tmp_path):
    with pytest.raises(ValueError, match="foxglove_port"):
        RecorderConfig(path="x.mcap", foxglove_port=70000)
    with pytest.raises(launch.LaunchError, match="foxglove_port"):
        launch.run_graph(Scenario(duration_s=0.1), bag=tmp_path / "never.mcap",
                     foxglove_port=-1)


def test_recorder_reports_a_busy_live_view_port(tmp_path):
    from flexmpc_ros.ros.liveview import LiveView

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(OSError, match="cannot serve the Foxglove live view"):
            LiveView({topics.PLANT_STATE: topics.JOINT_STATE}, "127.0.0.1", s.getsockname()[1])
