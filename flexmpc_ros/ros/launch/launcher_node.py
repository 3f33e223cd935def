"""The launcher's own node: it publishes the reference, reads ``/diagnostics`` (every node's
matched-endpoint counts) and calls the plant's ``start`` service once the graph is connected."""
from __future__ import annotations

import time

from ...recording import topics
from .environment import discovery_env, namespace_arguments


class LauncherNode:
    """The launcher's own node: reference publisher, diagnostics reader, start client."""

    def __init__(self, domain_id: int, discovery: str, q_ref_rad: float, stamp_ns: int,
                 namespace: str = ""):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.experimental import EventsExecutor
        from sensor_msgs.msg import JointState
        from std_srvs.srv import Trigger

        from ..qos import qos

        self.rclpy = rclpy
        with discovery_env(discovery):
            self.ctx = rclpy.Context()
            rclpy.init(context=self.ctx, domain_id=domain_id,
                       signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        args = namespace_arguments(namespace)
        self.node = rclpy.create_node("flexmpc_launcher", context=self.ctx,
                                      start_parameter_services=False,
                                      cli_args=["--ros-args", *args] if args else None)
        self.executor = EventsExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.status: dict[str, dict] = {}
        self.node.create_subscription(DiagnosticArray, topics.node_topic(topics.DIAGNOSTICS),
                                      self._on_diag,
                                      qos(topics.DIAGNOSTICS, depth=100))
        self.ref_pub = self.node.create_publisher(JointState, topics.node_topic(topics.REFERENCE),
                                                  qos(topics.REFERENCE))
        msg = JointState()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
        msg.name = list(topics.COMMAND_NAMES)
        msg.position = [float(q_ref_rad)]
        self.ref_pub.publish(msg)
        # relative: the plant's ~/start in the launcher's namespace
        self.start_client = self.node.create_client(Trigger, "plant/start")
        self.start_service = self.node.resolve_service_name("plant/start")
        self.Trigger = Trigger

    def _on_diag(self, msg) -> None:
        for st in msg.status:
            level = st.level[0] if isinstance(st.level, (bytes, bytearray)) else int(st.level)
            self.status[st.name.split("/")[-1].split(":")[0]] = {
                "level": level, "message": st.message,
                "values": {kv.key: kv.value for kv in st.values},
            }

    def spin(self, duration_s: float) -> None:
        deadline = time.monotonic() + duration_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            self.executor.spin_once(timeout_sec=min(left, 0.05))

    def call_start(self, timeout_s: float) -> tuple[bool, str]:
        deadline = time.monotonic() + timeout_s
        while not self.start_client.service_is_ready():
            if time.monotonic() > deadline:
                return False, f"the service {self.start_service} did not appear"
            self.spin(0.05)
        fut = self.start_client.call_async(self.Trigger.Request())
        while not fut.done():
            if time.monotonic() > deadline:
                return False, f"no answer from {self.start_service}"
            self.spin(0.02)
        res = fut.result()
        return bool(res.success), res.message

    def close(self) -> None:
        from ..node import close_node

        close_node(self.executor, self.node, self.ctx)
