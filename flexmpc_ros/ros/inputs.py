"""Inputs that several nodes share: the reference of the controllers."""
from __future__ import annotations

import math
from collections.abc import Callable

from rclpy.node import Node

from ..recording import topics
from .qos import QOS_OVERRIDES, qos


class ReferenceInput:
    """The ``/flexmpc/reference`` subscription of a controller (transient local, keep last 1).

    A reference is accepted when its names are ``[crank]`` and it has one finite position;
    anything else is refused and counted (the previous reference stays in force).

    Attributes
    ----------
    q_ref_rad : float or None
        The reference in force (None until one arrived).
    n_received, n_refused : int
    """

    def __init__(self, node: Node, on_new: Callable[[], None] | None = None):
        from sensor_msgs.msg import JointState

        self.q_ref_rad: float | None = None
        self.n_received = 0
        self.n_refused = 0
        self._on_new = on_new
        self.sub = node.create_subscription(
            JointState, topics.node_topic(topics.REFERENCE), self._on_msg, qos(topics.REFERENCE),
            qos_overriding_options=QOS_OVERRIDES(),
        )

    def _on_msg(self, msg) -> None:
        self.n_received += 1
        if tuple(msg.name) != topics.COMMAND_NAMES or len(msg.position) != 1 or not math.isfinite(
            msg.position[0]
        ):
            self.n_refused += 1
            return
        self.q_ref_rad = float(msg.position[0])
        if self._on_new is not None:
            self._on_new()
