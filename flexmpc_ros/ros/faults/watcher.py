"""The fault injector's own participants: the watcher (reads ``/diagnostics``, sends
invalid messages, sets parameters) and the empty participant that holds a killed node's
participant id."""
from __future__ import annotations

import contextlib
import math
import threading
import time

from ...recording import topics

#: How long the injector waits for the empty participant of a restart (:class:`Slot`) [s].
SLOT_TIMEOUT_S = 3.0


def injector_node(domain_id: int, name: str, namespace: str = "", **node_kw):
    """A context of the injector's own (localhost discovery, the package's Fast DDS profile,
    no signal handlers) on ``domain_id``, and a node ``name`` in it, in the run's
    ``namespace`` (with the run's remaps of ``/clock`` and ``/diagnostics``)."""
    import rclpy

    from ..launch.environment import discovery_env, namespace_arguments

    args = namespace_arguments(namespace)
    if args:
        node_kw["cli_args"] = ["--ros-args", *args]

    with discovery_env("localhost"):
        ctx = rclpy.Context()
        rclpy.init(context=ctx, domain_id=domain_id,
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    return ctx, rclpy.create_node(name, context=ctx, start_parameter_services=False,
                                  **node_kw)


class Watcher:
    """An rclpy node of the injector: reads /diagnostics, publishes garbage commands."""

    def __init__(self, domain_id: int, namespace: str = ""):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.experimental import EventsExecutor
        from sensor_msgs.msg import JointState

        from ..qos import pub_qos, qos

        self.rclpy = rclpy
        self.ctx, self.node = injector_node(domain_id, "flexmpc_injector", namespace)
        self.ex = EventsExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.lock = threading.Lock()
        self.last_rx: dict[str, float] = {}
        self.log: list[tuple[int, str, dict]] = []  # (wall ns, node, status)
        self.node.create_subscription(DiagnosticArray, topics.node_topic(topics.DIAGNOSTICS),
                                      self._on_diag,
                                      qos(topics.DIAGNOSTICS, depth=100))
        self.pubs = {t: self.node.create_publisher(JointState, topics.node_topic(t), pub_qos(t))
                     for t in (topics.TORQUE_COMMAND, topics.MEASUREMENT)}
        # the reference is transient local: so is this publisher (keep last 1)
        self.pubs[topics.REFERENCE] = self.node.create_publisher(
            JointState, topics.node_topic(topics.REFERENCE), qos(topics.REFERENCE))
        self.pub_cmd = self.pubs[topics.TORQUE_COMMAND]
        self.params: dict[str, object] = {}
        self._stop = False
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.thread.start()

    def _spin(self) -> None:
        while not self._stop:
            with contextlib.suppress(Exception):
                self.ex.spin_once(timeout_sec=0.02)

    def _on_diag(self, msg) -> None:
        now = time.time_ns()
        with self.lock:
            for st in msg.status:
                level = st.level[0] if isinstance(st.level, (bytes, bytearray)) else int(st.level)
                name = st.name.split("/")[-1].split(":")[0]
                self.last_rx[name] = time.monotonic()
                self.log.append((now, name, {"level": level, "message": st.message,
                                             "values": {kv.key: kv.value for kv in st.values}}))

    def wait_status(self, name: str, after: float, timeout_s: float) -> bool:
        """Wait for a status of ``name`` received after monotonic time ``after``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if self.last_rx.get(name, -1.0) > after:
                    return True
            time.sleep(0.02)
        return False

    def wait_joined(self, nodes: list[str], timeout_s: float) -> bool:
        """Wait until each garbage publisher has matched two subscriptions (a node and the
        recorder) and a status of each of ``nodes`` has arrived; False after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                heard = all(n in self.last_rx for n in nodes)
            if heard and all(p.get_subscription_count() >= 2 for p in self.pubs.values()):
                return True
            time.sleep(0.02)
        return False

    def plant_matched(self, key: str) -> int:
        """The plant's last reported count of matched endpoints ``key``."""
        with self.lock:
            for _t, name, st in reversed(self.log):
                if name == "plant" and key in st["values"]:
                    return int(st["values"][key])
        return 0

    @staticmethod
    def _garbage(topic: str, stamp: int) -> tuple[bytes, ...]:
        """Invalid messages for ``topic``, stamped ``stamp`` (one of each kind)."""
        from ..codec import JointStateCodec

        malformed = b"\x00\x01\x00\x00\x01"
        if topic == topics.MEASUREMENT:
            good = JointStateCodec(topics.MEASUREMENT_NAMES)
            return (good.encode(stamp, []),                                     # wrong size
                    JointStateCodec(("crank", "elbow")).encode(stamp, [0.1, 0.0]),  # names
                    good.encode(stamp - 1_000_000_000, [math.nan] * 3),         # 1 s old
                    malformed)
        good = JointStateCodec(topics.COMMAND_NAMES)
        bad_name = JointStateCodec(("elbow",))
        if topic == topics.REFERENCE:
            return (good.encode(stamp, [math.nan]), good.encode(stamp, [math.inf]),
                    bad_name.encode(stamp, [0.2]),
                    JointStateCodec(("crank", "elbow")).encode(stamp, [0.2, 0.2]))
        ten_s = 10_000_000_000
        return (good.encode(stamp, None, None, [math.nan]), good.encode(stamp, None, None, []),
                bad_name.encode(stamp, None, None, [1.0]), malformed,
                good.encode(stamp + ten_s, None, None, [1.0]),        # from the future
                good.encode(stamp - ten_s, None, None, [1.0]))        # far in the past

    def send_garbage(self, duration_s: float, topic: str = topics.TORQUE_COMMAND) -> int:
        """Invalid messages on ``topic`` for ``duration_s`` (commands and measurements every
        1 ms, references every 10 ms), once the subscribers are matched; the count sent."""
        pub = self.pubs[topic]
        n = 0
        key = f"matched sub {topics.TORQUE_COMMAND}"
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            # the node and the recorder; commands: the plant's status counts this one too
            if pub.get_subscription_count() >= 2 and (
                    topic != topics.TORQUE_COMMAND or self.plant_matched(key) >= 2):
                break
            time.sleep(0.01)
        self.matched = pub.get_subscription_count()
        period = 0.01 if topic == topics.REFERENCE else 0.001
        t_end = time.monotonic() + duration_s
        while time.monotonic() < t_end:
            for data in self._garbage(topic, time.time_ns()):
                pub.publish(data)
                n += 1
            time.sleep(period)
        return n

    def _param_client(self, node: str):
        from rclpy.parameter_client import AsyncParameterClient

        if node not in self.params:
            self.params[node] = AsyncParameterClient(self.node, node)
        return self.params[node]

    def _wait(self, future, timeout_s: float):
        deadline = time.monotonic() + timeout_s
        while not future.done():
            if time.monotonic() > deadline:
                raise TimeoutError("no answer")
            time.sleep(0.002)
        return future.result()

    def get_parameters(self, node: str, names, timeout_s: float = 5.0) -> dict:
        """``node``'s parameters ``names`` (through its parameter service)."""
        from rclpy.parameter import parameter_value_to_python

        names = list(names)
        client = self._param_client(node)
        if not client.wait_for_services(timeout_sec=timeout_s):
            raise TimeoutError(f"{node}'s parameter services are not available")
        res = self._wait(client.get_parameters(names), timeout_s)
        return {n: parameter_value_to_python(v) for n, v in zip(names, res.values, strict=True)}

    def set_parameters(self, node: str, values: dict, timeout_s: float = 5.0) -> str | None:
        """Set ``node``'s parameters at once; None if taken, else the node's reason."""
        from rclpy.parameter import Parameter

        client = self._param_client(node)
        if not client.wait_for_services(timeout_sec=timeout_s):
            raise TimeoutError(f"{node}'s parameter services are not available")
        res = self._wait(client.set_parameters_atomically(
            [Parameter(n, value=v) for n, v in values.items()]), timeout_s)
        r = res.result
        return None if r.successful else (r.reason or "refused")

    def close(self) -> None:
        from ..node import close_node

        self._stop = True
        self.thread.join(timeout=2.0)
        close_node(self.ex, self.node, self.ctx)



class Slot:
    """An empty participant that takes the lowest free Fast DDS participant id: made right
    after a kill -9, it holds the dead node's id (and its ports) so that the restarted node gets
    a fresh one. The survivors keep the dead participant until its lease ends (4 s, the
    package's profile), and a restart on the same id is given no data until then; on a fresh id
    it is matched at once (docs/design.md)."""

    def __init__(self, domain_id: int):
        import rclpy

        self.rclpy = rclpy
        # rmw_fastrtps creates the participant with the context's first node
        self.ctx, self.node = injector_node(domain_id, "flexmpc_injector_slot",
                                            enable_rosout=False)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.ctx)

