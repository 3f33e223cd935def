"""Live view: the recorded topics served over the Foxglove WebSocket protocol (``foxglove-sdk``).

The recorder hosts it (:class:`~flexmpc_ros.ros.recorder_node.RecorderNode`, parameter
``foxglove_port``): it already takes every topic of the graph as CDR bytes, so the live view
needs no DDS reader and no process of its own, and each message is handed on as it is. Each
topic is one channel with the name it has on the graph (``/rig2/flexmpc/plant_state`` in a
namespace), message encoding ``cdr`` and a ``ros2msg`` schema with the full definition, as in
the recordings (:func:`flexmpc_ros.recording.msgdefs.message_definition`), so Foxglove decodes
the messages as it decodes a ROS 2 bag. A message goes to the server only while a client is
subscribed to its channel (:meth:`LiveView.sender`): without a client the recorder pays a
check of about 0.4 us per message.

The server's own threads (Rust, tokio) encode and send the frames; a client too slow for the
stream loses the oldest messages of its queue (``message_backlog_size``), never the recorder's.
"""
from __future__ import annotations

from collections.abc import Callable, Mapping

import foxglove

from ..recording.msgdefs import message_definition, normalize_type_name

#: messages queued per client before the oldest is dropped (1 s of the 1 kHz topics)
BACKLOG_MESSAGES = 4096


class LiveView:
    """A Foxglove WebSocket server with one channel per topic.

    Parameters
    ----------
    topics : mapping of str to str
        ``{topic name on the graph: type name}`` (``sensor_msgs/msg/JointState``).
    host : str
        Address to listen on (``127.0.0.1``: this machine only; ``0.0.0.0``: every interface).
    port : int
        TCP port, 1..65535.
    name : str
        Server name shown by Foxglove.

    Raises
    ------
    OSError
        If the server cannot listen there (port in use, bad address).
    """

    def __init__(self, topics: Mapping[str, str], host: str, port: int,
                 name: str = "flexmpc_ros"):
        self.context = foxglove.Context()
        self.channels: dict[str, foxglove.Channel] = {}
        schemas: dict[str, foxglove.Schema] = {}
        for topic, type_name in topics.items():
            full = normalize_type_name(type_name)
            if full not in schemas:
                schemas[full] = foxglove.Schema(
                    name=full, encoding="ros2msg",
                    data=message_definition(full).encode("utf-8"))
            self.channels[topic] = foxglove.Channel(
                topic, schema=schemas[full], message_encoding="cdr", context=self.context)
        try:
            self.server = foxglove.start_server(
                name=name, host=host, port=int(port), context=self.context,
                message_backlog_size=BACKLOG_MESSAGES)
        except RuntimeError as exc:  # FoxgloveError: bind failures and the like
            for ch in self.channels.values():
                ch.close()
            raise OSError(f"cannot serve the Foxglove live view on {host}:{port}: {exc}") from None
        self.host = host
        self.port = int(self.server.port)

    @property
    def url(self) -> str:
        """The address to open in Foxglove (``ws://host:port``)."""
        return f"ws://{self.host}:{self.port}"

    def sender(self, topic: str) -> Callable[[bytes, int], None]:
        """``send(cdr_bytes, log_time_ns)`` for ``topic``: to the server while a client is
        subscribed to its channel, else nothing."""
        ch = self.channels[topic]
        has_sinks = ch.has_sinks
        log = ch.log

        def send(data: bytes, log_time_ns: int) -> None:
            if has_sinks():
                log(data, log_time=log_time_ns)

        return send

    def close(self) -> None:
        """Stop the server (clients are disconnected) and close the channels."""
        self.server.stop()
        for ch in self.channels.values():
            ch.close()
