"""Message builders: plain dicts with the fields of the ROS 2 messages (no rclpy).

The dicts have exactly the field names of the ``.msg`` definitions, so the same dict serializes
with :func:`flexmpc_ros.recording.cdr.encode` and compares with what
``mcap_ros2.decoder.DecoderFactory`` decodes. Times are integer nanoseconds (``stamp_ns``);
``builtin_interfaces/Time`` splits them as ROS does (``sec = floor(ns / 1e9)``,
``0 <= nanosec < 1e9``).
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

NS_PER_S = 1_000_000_000
_INT32_MIN, _INT32_MAX = -(2**31), 2**31 - 1

# diagnostic_msgs/DiagnosticStatus levels
OK, WARN, ERROR, STALE = 0, 1, 2, 3


def stamp_ns_from_s(t_s: float) -> int:
    """Seconds -> integer nanoseconds, rounded to the nearest nanosecond.

    Raises
    ------
    ValueError
        If ``t_s`` is not finite.
    """
    t = float(t_s)
    if not math.isfinite(t):
        raise ValueError(f"time must be finite seconds, got {t_s!r}")
    return int(round(t * NS_PER_S))


def _as_ns(stamp_ns) -> int:
    if isinstance(stamp_ns, (bool, np.bool_)):
        raise TypeError(f"stamp_ns must be an integer number of nanoseconds, got {stamp_ns!r}")
    if isinstance(stamp_ns, (int, np.integer)):
        return int(stamp_ns)
    if isinstance(stamp_ns, (float, np.floating)):
        if not math.isfinite(stamp_ns):
            raise ValueError(f"stamp_ns must be finite, got {stamp_ns!r}")
        return int(round(float(stamp_ns)))
    raise TypeError(f"stamp_ns must be an integer number of nanoseconds, got {stamp_ns!r}")


def time_msg(stamp_ns) -> dict:
    """``builtin_interfaces/Time`` dict ``{"sec", "nanosec"}`` of ``stamp_ns``.

    Raises
    ------
    ValueError
        If the seconds do not fit in int32.
    """
    ns = _as_ns(stamp_ns)
    sec, nanosec = divmod(ns, NS_PER_S)
    if not _INT32_MIN <= sec <= _INT32_MAX:
        raise ValueError(
            f"stamp {ns} ns is outside the int32 seconds range of builtin_interfaces/Time"
        )
    return {"sec": sec, "nanosec": nanosec}


def time_to_ns(t) -> int:
    """Inverse of :func:`time_msg` for a dict or an object with ``sec``/``nanosec``."""
    if isinstance(t, Mapping):
        return int(t["sec"]) * NS_PER_S + int(t["nanosec"])
    return int(t.sec) * NS_PER_S + int(t.nanosec)


def header(stamp_ns, frame_id: str = "") -> dict:
    """``std_msgs/Header`` dict."""
    if not isinstance(frame_id, str):
        raise TypeError(f"frame_id must be a str, got {type(frame_id).__name__}")
    return {"stamp": time_msg(stamp_ns), "frame_id": frame_id}


def _float_array(field: str, values, n_names: int) -> np.ndarray:
    arr = np.asarray(values if values is not None else (), dtype=np.float64).reshape(-1)
    if arr.size not in (0, n_names):
        raise ValueError(
            f"JointState.{field} must be empty or have one entry per name ({n_names}), "
            f"got {arr.size}"
        )
    return arr


def joint_state(
    stamp_ns,
    names: Sequence[str],
    position: Iterable[float] = (),
    velocity: Iterable[float] = (),
    effort: Iterable[float] = (),
    frame_id: str = "",
) -> dict:
    """``sensor_msgs/JointState`` dict.

    Parameters
    ----------
    stamp_ns : int
        Header stamp [ns].
    names : sequence of str, shape ``(n,)``
    position, velocity, effort : array_like, shape ``(n,)`` or empty
        Stored as float64 arrays (NaN allowed: it is a valid float64 and means "not available").

    Raises
    ------
    ValueError
        If a non-empty array does not have one entry per name.
    TypeError
        If a name is not a str.
    """
    names_t = tuple(names)
    for nm in names_t:
        if not isinstance(nm, str):
            raise TypeError(f"JointState names must be str, got {nm!r}")
    n = len(names_t)
    return {
        "header": header(stamp_ns, frame_id),
        "name": list(names_t),
        "position": _float_array("position", position, n),
        "velocity": _float_array("velocity", velocity, n),
        "effort": _float_array("effort", effort, n),
    }


def _level(level) -> int:
    if isinstance(level, (bytes, bytearray)):
        if len(level) != 1:
            raise ValueError(f"diagnostic level bytes must have length 1, got {level!r}")
        level = level[0]
    if isinstance(level, bool) or not isinstance(level, (int, np.integer)):
        raise TypeError(f"diagnostic level must be an int 0..255 (OK=0 .. STALE=3), got {level!r}")
    if not 0 <= int(level) <= 255:
        raise ValueError(f"diagnostic level must be in 0..255 (OK=0 .. STALE=3), got {level}")
    return int(level)


def diagnostic_status(
    name: str,
    level: int = OK,
    message: str = "",
    hardware_id: str = "",
    values: Mapping[str, object] | None = None,
) -> dict:
    """``diagnostic_msgs/DiagnosticStatus`` dict; ``values`` become ``KeyValue`` pairs (str)."""
    for field, v in (("name", name), ("message", message), ("hardware_id", hardware_id)):
        if not isinstance(v, str):
            raise TypeError(f"DiagnosticStatus.{field} must be a str, got {v!r}")
    kv = []
    for k, v in (values or {}).items():
        if not isinstance(k, str):
            raise TypeError(f"DiagnosticStatus value keys must be str, got {k!r}")
        kv.append({"key": k, "value": v if isinstance(v, str) else str(v)})
    return {
        "level": _level(level),
        "name": name,
        "message": message,
        "hardware_id": hardware_id,
        "values": kv,
    }


def diagnostic_array(stamp_ns, statuses: Iterable[Mapping], frame_id: str = "") -> dict:
    """``diagnostic_msgs/DiagnosticArray`` dict.

    Parameters
    ----------
    statuses : iterable of dict
        Each with ``name`` and optionally ``level`` (int 0..3), ``message``, ``hardware_id``,
        ``values`` (``{key: value}``, values converted with ``str``).
    """
    out = []
    for s in statuses:
        if not isinstance(s, Mapping) or "name" not in s:
            raise ValueError(f"each diagnostic status must be a dict with a 'name', got {s!r}")
        values = s.get("values") or {}
        if isinstance(values, list):  # already KeyValue dicts
            values = {kv["key"]: kv["value"] for kv in values}
        out.append(
            diagnostic_status(
                s["name"],
                s.get("level", OK),
                s.get("message", ""),
                s.get("hardware_id", ""),
                values,
            )
        )
    return {"header": header(stamp_ns, frame_id), "status": out}


def clock(stamp_ns) -> dict:
    """``rosgraph_msgs/Clock`` dict."""
    return {"clock": time_msg(stamp_ns)}
