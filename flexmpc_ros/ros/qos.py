"""The QoS of the project's topics as ``rclpy.qos.QoSProfile``.

:func:`qos` turns the plain QoS dicts of :mod:`flexmpc_ros.recording.topics` into
``rclpy.qos.QoSProfile`` (one source for nodes, recorder and recordings). Publishers and
subscriptions are created with ``QoSOverridingOptions.with_default_policies()``
(:data:`QOS_OVERRIDES`), so every topic's history/depth/reliability/durability is also a
(read-only) ROS parameter ``qos_overrides.<topic>.<publisher|subscription>.<policy>``, as in
rclcpp.
"""
from __future__ import annotations

from collections.abc import Mapping

from rclpy.duration import Duration
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    LivelinessPolicy,
    QoSProfile,
    ReliabilityPolicy,
)
from rclpy.qos_overriding_options import QoSOverridingOptions

from ..recording import topics
from ..recording.topics import DURATION_INFINITE, default_qos, validate_qos

_HISTORY = {
    "system_default": HistoryPolicy.SYSTEM_DEFAULT,
    "keep_last": HistoryPolicy.KEEP_LAST,
    "keep_all": HistoryPolicy.KEEP_ALL,
}
_RELIABILITY = {
    "system_default": ReliabilityPolicy.SYSTEM_DEFAULT,
    "reliable": ReliabilityPolicy.RELIABLE,
    "best_effort": ReliabilityPolicy.BEST_EFFORT,
    "best_available": ReliabilityPolicy.BEST_AVAILABLE,
}
_DURABILITY = {
    "system_default": DurabilityPolicy.SYSTEM_DEFAULT,
    "transient_local": DurabilityPolicy.TRANSIENT_LOCAL,
    "volatile": DurabilityPolicy.VOLATILE,
    "best_available": DurabilityPolicy.BEST_AVAILABLE,
}
_LIVELINESS = {
    "system_default": LivelinessPolicy.SYSTEM_DEFAULT,
    "automatic": LivelinessPolicy.AUTOMATIC,
    "manual_by_topic": LivelinessPolicy.MANUAL_BY_TOPIC,
    "best_available": LivelinessPolicy.BEST_AVAILABLE,
}


def _duration(d: dict) -> Duration | None:
    if d == DURATION_INFINITE:
        return None
    return Duration(seconds=d["sec"], nanoseconds=d["nsec"])


def qos_from_dict(d: Mapping) -> QoSProfile:
    """``rclpy.qos.QoSProfile`` of a QoS dict in rosbag2's vocabulary (recording.topics).

    Raises
    ------
    ValueError
        For an invalid dict or a policy rclpy cannot express (e.g. ``unknown``).
    """
    d = validate_qos(dict(d))
    try:
        kwargs = {
            "history": _HISTORY[d["history"]],
            "depth": d["depth"],
            "reliability": _RELIABILITY[d["reliability"]],
            "durability": _DURABILITY[d["durability"]],
            "liveliness": _LIVELINESS[d["liveliness"]],
            "avoid_ros_namespace_conventions": d["avoid_ros_namespace_conventions"],
        }
    except KeyError as exc:
        raise ValueError(f"QoS policy value {exc} cannot be used by a node") from None
    for key in ("deadline", "lifespan", "liveliness_lease_duration"):
        dur = _duration(d[key])
        if dur is not None:
            kwargs[key] = dur
    return QoSProfile(**kwargs)



#: History depth of the publishers of the 1 kHz topics: 100 ms of messages, so that a reliable
#: subscriber whose middleware threads fall behind (the recorder, on a loaded machine) gets
#: every message resent instead of losing what a depth of 10 (10 ms) would have overwritten;
#: a slow Python thread behind them is covered by the subscription's own depth. Not deeper:
#: a reliable reader acknowledges in bulk, when the writer's heartbeat asks it, and Fast DDS
#: removes the acknowledged messages from the writer's history one by one, each with a linear
#: search of it. With 1000 messages the recorder acknowledged about 920 at a time, once every
#: 0.92 s, and that removal took one receive thread of the writing process about 3 ms, during
#: which the process took no message: 2 to 5 late periods each time in the controller process
#: (docs/performance.md, "Acknowledgements"). Subscribers of the control path keep the table's
#: depth (they only want the newest).
PUBLISHER_DEPTH = 100


def pub_qos(topic: str) -> QoSProfile:
    """QoS of a node's publisher of a per-period topic: the table's, depth ``PUBLISHER_DEPTH``."""
    return qos(topic, depth=PUBLISHER_DEPTH)


def qos(topic: str, depth: int | None = None, mode: str = "lockstep",
        control_reader: bool = False) -> QoSProfile:
    """The QoS of a project topic (design.md's table), optionally with another depth; a reader
    on the control path in ``mode`` (see :func:`~flexmpc_ros.recording.topics.default_qos`)."""
    d = default_qos(topic, mode, control_reader)
    if depth is not None:
        d["depth"] = int(depth)
    return qos_from_dict(d)


def qos_to_dict(profile: QoSProfile) -> dict:
    """Inverse of :func:`qos_from_dict` for the policies the recordings store."""
    inv = {
        "history": {v: k for k, v in _HISTORY.items()},
        "reliability": {v: k for k, v in _RELIABILITY.items()},
        "durability": {v: k for k, v in _DURABILITY.items()},
    }
    return topics.qos_profile(
        history=inv["history"].get(profile.history, "keep_last"),
        depth=int(profile.depth),
        reliability=inv["reliability"].get(profile.reliability, "reliable"),
        durability=inv["durability"].get(profile.durability, "volatile"),
    )


QOS_OVERRIDES = QoSOverridingOptions.with_default_policies
