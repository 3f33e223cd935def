"""Topic names, message types, joint names and QoS presets of the flexmpc graph (plain data).

This is the single source for ``docs/design.md``'s topics table. QoS profiles are plain dicts in
rosbag2's ``offered_qos_profiles`` vocabulary (Jazzy, metadata version 9: string enums)::

    {"history": "keep_last", "depth": 10, "reliability": "reliable", "durability": "volatile",
     "deadline": {"sec": ..., "nsec": ...}, "lifespan": {...}, "liveliness": "automatic",
     "liveliness_lease_duration": {...}, "avoid_ros_namespace_conventions": False}

Durations equal to :data:`DURATION_INFINITE` mean "not set" (what an rmw reports for a publisher
that left them at their defaults). The middleware layer turns these dicts into
``rclpy.qos.QoSProfile``; nothing here imports rclpy.
"""
from __future__ import annotations

import copy
import re

# ---- topic names -------------------------------------------------------------------------
MEASUREMENT = "/flexmpc/measurement"
PLANT_STATE = "/flexmpc/plant_state"
STATE_ESTIMATE = "/flexmpc/state_estimate"
TORQUE_COMMAND = "/flexmpc/torque_command"
REFERENCE = "/flexmpc/reference"
#: The applied command as a topic of its own: the layout of recordings whose plant_state has no
#: ``crank_command`` joint. For the others the reader derives this series from that joint
#: (:meth:`flexmpc_ros.recording.reader.RunData.joint`), so the analysis reads both alike.
APPLIED_COMMAND = "/flexmpc/applied_command"
DIAGNOSTICS = "/diagnostics"
CLOCK = "/clock"

#: topics that ROS keeps global by convention: rclpy's time source reads ``/clock`` and
#: diagnostic_updater writes ``/diagnostics`` (absolute names); a node's namespace leaves them
#: where they are, a remap moves them (``-r /clock:=/rig2/clock``)
GLOBAL_TOPICS: tuple[str, ...] = (DIAGNOSTICS, CLOCK)


def node_topic(topic: str) -> str:
    """The name a node gives its endpoint of ``topic`` (one of :data:`TOPIC_TYPES`).

    The flexmpc topics are relative (``flexmpc/measurement``): they resolve in the node's
    namespace, so ``--ros-args -r __ns:=/rig2`` moves them to ``/rig2/flexmpc/...`` and the
    default namespace keeps the names above. :data:`GLOBAL_TOPICS` stay absolute.
    """
    return topic if topic in GLOBAL_TOPICS else topic.lstrip("/")


_NS_TOKEN = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def validate_namespace(namespace: str) -> str:
    """A ROS namespace in canonical form: ``""`` for the root, else ``/a`` or ``/a/b``.

    A leading ``/`` may be left out (``rig2`` is ``/rig2``); ``/`` alone is the root.

    Raises
    ------
    ValueError
        If a token is not a ROS name token (a letter or ``_``, then letters, digits, ``_``).
    """
    if not isinstance(namespace, str):
        raise ValueError(f"namespace must be a string, got {namespace!r}")
    text = namespace.strip()
    if text in ("", "/"):
        return ""
    tokens = (text[1:] if text.startswith("/") else text).split("/")
    if any(not _NS_TOKEN.match(t) for t in tokens):
        raise ValueError(
            f"namespace must be like /rig2 or /lab/rig2 (tokens of letters, digits and _, not "
            f"starting with a digit), got {namespace!r}")
    return "/" + "/".join(tokens)


def namespaced(topic: str, namespace: str) -> str:
    """``topic`` as a graph started in ``namespace`` names it (``/rig2`` + ``/flexmpc/...``):
    the launcher remaps :data:`GLOBAL_TOPICS` into the namespace too (its nodes' own clock and
    statuses)."""
    return validate_namespace(namespace) + topic


# ---- message types -----------------------------------------------------------------------
JOINT_STATE = "sensor_msgs/msg/JointState"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"

TOPIC_TYPES: dict[str, str] = {
    MEASUREMENT: JOINT_STATE,
    PLANT_STATE: JOINT_STATE,
    STATE_ESTIMATE: JOINT_STATE,
    TORQUE_COMMAND: JOINT_STATE,
    REFERENCE: JOINT_STATE,
    DIAGNOSTICS: DIAGNOSTIC_ARRAY,
    CLOCK: CLOCK_TYPE,
}

JOINT_STATE_TOPICS: tuple[str, ...] = tuple(t for t, ty in TOPIC_TYPES.items() if ty == JOINT_STATE)

# ---- joint names used in the JointState messages ------------------------------------------
#: position ``[q, u10_erls, u10_chord]``: the encoder angle and the two vibration outputs of the
#: follower mid-span (docs/model.md); the controllers use one of the two
MEASUREMENT_NAMES: tuple[str, ...] = ("crank", "follower_midspan", "follower_midspan_chord")
#: Elastic coordinates of the default mesh (1/1/2) in the mesh's order; in a chart, its zeroed
#: coordinate (u2 for B_y, u1 for B_x, uA for A_rotation) is 0. The recorder and the analysis
#: read names from the messages; these constants describe the default (recording/content.py).
ELASTIC_NAMES: tuple[str, ...] = (*(f"u{i}" for i in range(1, 13)), "uA")
N_ELASTIC = len(ELASTIC_NAMES)
#: The follower mid-span's outputs on plant_state: displacements in the chart's follower frame,
#: then the two vibration outputs.
PLANT_OUTPUT_NAMES: tuple[str, ...] = ("u9_local", "u10_local", "u10_erls", "u10_chord")
#: position = index of the ERLS chart in use in ``flexmpc_ros.params.ERLS_CHOICES``
CHART_JOINT = "erls_chart"
#: ``q`` is the crank angle at the motor (encoder), ``q_erls`` the ERLS coordinate.
#: The last joint of plant_state, ``crank_command``, is the command the plant applies from that
#: tick: position = age of the measurement it answers [s], velocity = its measurement-to-command
#: latency at the plant [s], effort = the torque applied [N m] (what
#: :data:`APPLIED_COMMAND` holds, with one message per tick fewer).
COMMAND_JOINT = "crank_command"
PLANT_STATE_NAMES: tuple[str, ...] = ("q", "q_erls", *ELASTIC_NAMES, *PLANT_OUTPUT_NAMES,
                                      CHART_JOINT, COMMAND_JOINT)
#: the estimate is in the controller's model (B_y, u2 zeroed) + disturbance names
STATE_ESTIMATE_NAMES: tuple[str, ...] = ("q", "q_erls", "u1",
                                         *(f"u{i}" for i in range(3, 13)), "uA")
COMMAND_NAMES: tuple[str, ...] = ("crank",)  # torque_command, reference

# ---- QoS ---------------------------------------------------------------------------------
#: rmw's RMW_DURATION_INFINITE as rosbag2 writes it (sec = INT64_MAX // 1e9, nsec = remainder)
DURATION_INFINITE: dict[str, int] = {"sec": 9223372036, "nsec": 854775807}

QOS_KEYS: tuple[str, ...] = (
    "history",
    "depth",
    "reliability",
    "durability",
    "deadline",
    "lifespan",
    "liveliness",
    "liveliness_lease_duration",
    "avoid_ros_namespace_conventions",
)
HISTORY_VALUES = ("system_default", "keep_last", "keep_all", "unknown")
RELIABILITY_VALUES = ("system_default", "reliable", "best_effort", "unknown", "best_available")
DURABILITY_VALUES = ("system_default", "transient_local", "volatile", "unknown", "best_available")
LIVELINESS_VALUES = (
    "system_default", "automatic", "manual_by_node", "manual_by_topic", "unknown",
    "best_available",
)


def qos_profile(
    *,
    reliability: str = "reliable",
    durability: str = "volatile",
    history: str = "keep_last",
    depth: int = 10,
) -> dict:
    """A complete QoS dict (all rosbag2 keys) with unset deadline, lifespan and lease.

    Raises
    ------
    ValueError
        For an unknown policy name or a negative depth.
    """
    for key, value, allowed in (
        ("history", history, HISTORY_VALUES),
        ("reliability", reliability, RELIABILITY_VALUES),
        ("durability", durability, DURABILITY_VALUES),
    ):
        if value not in allowed:
            raise ValueError(f"QoS {key} must be one of {allowed}, got {value!r}")
    if not isinstance(depth, int) or isinstance(depth, bool) or depth < 0:
        raise ValueError(f"QoS depth must be an integer >= 0, got {depth!r}")
    return {
        "history": history,
        "depth": depth,
        "reliability": reliability,
        "durability": durability,
        "deadline": dict(DURATION_INFINITE),
        "lifespan": dict(DURATION_INFINITE),
        "liveliness": "automatic",
        "liveliness_lease_duration": dict(DURATION_INFINITE),
        "avoid_ros_namespace_conventions": False,
    }


TOPIC_QOS: dict[str, dict] = {
    MEASUREMENT: qos_profile(),
    PLANT_STATE: qos_profile(),
    STATE_ESTIMATE: qos_profile(),
    TORQUE_COMMAND: qos_profile(),
    REFERENCE: qos_profile(durability="transient_local", depth=1),
    DIAGNOSTICS: qos_profile(),
    CLOCK: qos_profile(reliability="best_effort", depth=1),
}


#: the topics sent every period: their reliability depends on the mode (:func:`default_qos`)
PER_PERIOD_TOPICS: tuple[str, ...] = (MEASUREMENT, PLANT_STATE, STATE_ESTIMATE, TORQUE_COMMAND)


def default_qos(topic: str, mode: str = "lockstep", control_reader: bool = False) -> dict:
    """A copy of the preset QoS of ``topic`` (reliable, volatile, keep last 10 if not listed).

    Writers and the recorder are always reliable: nothing recorded may be lost, and a
    best-effort recorder that falls behind on a loaded host loses messages (about half of a
    run's plant states). A reader on the
    control path (``control_reader``: the observer, controller, PID and plant taking their
    inputs) is best effort in ``realtime``, ROS 2's sensor-data practice: a late message is no
    use to a 1 kHz loop, and such a reader sends no acknowledgements. In ``lockstep`` it stays
    reliable: the plant waits for every command and the results must equal the in-process
    simulation.
    """
    q = copy.deepcopy(TOPIC_QOS[topic]) if topic in TOPIC_QOS else qos_profile()
    if control_reader and mode == "realtime" and topic in PER_PERIOD_TOPICS:
        q["reliability"] = "best_effort"
    return q


def validate_qos(qos: dict) -> dict:
    """Check a QoS dict and return a complete copy (missing keys from the reliable default).

    Raises
    ------
    ValueError
        Naming the offending key and value.
    """
    if not isinstance(qos, dict):
        raise ValueError(f"QoS must be a dict, got {type(qos).__name__}")
    unknown = set(qos) - set(QOS_KEYS)
    if unknown:
        raise ValueError(f"unknown QoS keys {sorted(unknown)}; expected a subset of {QOS_KEYS}")
    out = qos_profile(
        reliability=qos.get("reliability", "reliable"),
        durability=qos.get("durability", "volatile"),
        history=qos.get("history", "keep_last"),
        depth=qos.get("depth", 10),
    )
    liveliness = qos.get("liveliness", "automatic")
    if liveliness not in LIVELINESS_VALUES:
        raise ValueError(f"QoS liveliness must be one of {LIVELINESS_VALUES}, got {liveliness!r}")
    out["liveliness"] = liveliness
    for key in ("deadline", "lifespan", "liveliness_lease_duration"):
        if key in qos:
            d = qos[key]
            if (
                not isinstance(d, dict)
                or set(d) != {"sec", "nsec"}
                or not all(isinstance(d[k], int) and d[k] >= 0 for k in ("sec", "nsec"))
            ):
                raise ValueError(f"QoS {key} must be {{'sec': int>=0, 'nsec': int>=0}}, got {d!r}")
            out[key] = {"sec": d["sec"], "nsec": d["nsec"]}
    avoid = qos.get("avoid_ros_namespace_conventions", False)
    if not isinstance(avoid, bool):
        raise ValueError(f"QoS avoid_ros_namespace_conventions must be a bool, got {avoid!r}")
    out["avoid_ros_namespace_conventions"] = avoid
    return out
