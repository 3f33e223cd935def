"""rosbag2's ``offered_qos_profiles`` YAML: written exactly as rosbag2 (Jazzy) does, and parsed.

rosbag2 stores, per topic, the list of QoS profiles its publishers offered, as ``YAML::Dump`` of a
block sequence of maps (yaml-cpp style, no trailing newline)::

    - history: keep_last
      depth: 10
      reliability: reliable
      ...
      deadline:
        sec: 9223372036
      ...

Since metadata version 9 (Jazzy) the policies are strings; older bags hold the rmw enum integers,
which :func:`qos_from_yaml` maps to the same strings.
"""
from __future__ import annotations

from .topics import (
    DURABILITY_VALUES,
    HISTORY_VALUES,
    LIVELINESS_VALUES,
    QOS_KEYS,
    RELIABILITY_VALUES,
    validate_qos,
)

_DURATION_KEYS = ("deadline", "lifespan", "liveliness_lease_duration")
_ENUMS = {
    "history": HISTORY_VALUES,
    "reliability": RELIABILITY_VALUES,
    "durability": DURABILITY_VALUES,
    "liveliness": LIVELINESS_VALUES,
}


def qos_to_yaml(profiles) -> str:
    """The ``offered_qos_profiles`` string for one profile dict or a list of them.

    Each profile is completed and checked with :func:`flexmpc_ros.recording.topics.validate_qos`.
    """
    if isinstance(profiles, dict):
        profiles = [profiles]
    profiles = [validate_qos(p) for p in profiles]
    if not profiles:
        return "[]"
    lines: list[str] = []
    for p in profiles:
        first = True
        for key in QOS_KEYS:
            lead = "- " if first else "  "
            first = False
            value = p[key]
            if key in _DURATION_KEYS:
                lines.append(f"{lead}{key}:")
                lines.append(f"    sec: {value['sec']}")
                lines.append(f"    nsec: {value['nsec']}")
            elif isinstance(value, bool):
                lines.append(f"{lead}{key}: {'true' if value else 'false'}")
            else:
                lines.append(f"{lead}{key}: {value}")
    return "\n".join(lines)


def _scalar(key: str, text: str):
    text = text.strip()
    if key in _ENUMS:
        values = _ENUMS[key]
        if text.lstrip("-").isdigit():
            i = int(text)
            return values[i] if 0 <= i < len(values) else "unknown"
        return text
    if key == "avoid_ros_namespace_conventions":
        if text.lower() in ("true", "false"):
            return text.lower() == "true"
        raise ValueError(f"expected true/false for {key}, got {text!r}")
    try:
        return int(text)
    except ValueError as exc:
        raise ValueError(f"expected an integer for {key}, got {text!r}") from exc


def qos_from_yaml(text: str) -> list[dict]:
    """Parse an ``offered_qos_profiles`` string into a list of QoS dicts (string enums).

    Accepts rosbag2's block format (string or integer enums) and an empty ``[]`` / ``""``.

    Raises
    ------
    ValueError
        If the text is not in that format.
    """
    text = (text or "").strip()
    if text in ("", "[]"):
        return []
    profiles: list[dict] = []
    cur: dict | None = None
    nested: str | None = None
    for raw in text.splitlines():
        if not raw.strip():
            continue
        line = raw.rstrip()
        if line.startswith("- "):
            cur = {}
            profiles.append(cur)
            nested = None
            line = "  " + line[2:]
        if cur is None:
            raise ValueError(f"QoS YAML must be a block sequence ('- key: value'), got {raw!r}")
        indent = len(line) - len(line.lstrip(" "))
        key, sep, value = line.strip().partition(":")
        if not sep:
            raise ValueError(f"QoS YAML line is not 'key: value': {raw!r}")
        if indent >= 4 and nested is not None:
            cur[nested][key] = _scalar(key, value)
        elif value.strip() == "":
            nested = key
            cur[key] = {}
        else:
            nested = None
            cur[key] = _scalar(key, value)
    return profiles
