"""The environment of the graph's processes: domain id, discovery range, Fast DDS profile,
namespace arguments."""
from __future__ import annotations

import contextlib
import os
import threading
from pathlib import Path

from ...recording import topics

_ENV_LOCK = threading.Lock()


#: Fast DDS participant defaults shipped with the package (faster announcements, 4 s lease)
FASTDDS_PROFILE = Path(__file__).parent.parent / "fastdds_profile.xml"
_PROFILE_KEYS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def profile_env(env) -> None:
    """Name the package's Fast DDS profile in ``env`` unless the user named one of their own."""
    if not any(env.get(k) for k in _PROFILE_KEYS):
        env[_PROFILE_KEYS[0]] = str(FASTDDS_PROFILE)


@contextlib.contextmanager
def discovery_env(discovery: str):
    """rcl reads the discovery range from the environment at init: set it for this process
    (under a lock, so that runs started from several threads do not undo each other's).
    Fast DDS reads its profile file once per process, at the first participant: the package's
    profile stays named for the rest of this process."""
    key = "ROS_AUTOMATIC_DISCOVERY_RANGE"
    with _ENV_LOCK:
        profile_env(os.environ)
        old = os.environ.get(key)
        if discovery == "localhost":
            os.environ[key] = "LOCALHOST"
        elif discovery == "subnet":
            os.environ[key] = "SUBNET"
        try:
            yield
        finally:
            if old is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = old


def child_env(domain_id: int, discovery: str = "localhost") -> dict[str, str]:
    """Environment of a node process: this one plus the domain id and the discovery range."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    if discovery == "localhost":
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    elif discovery == "subnet":
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
    profile_env(env)
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("RCUTILS_COLORIZED_OUTPUT", "0")
    return env


def namespace_arguments(namespace: str) -> list[str]:
    """ROS arguments (after ``--ros-args``) that put a node into ``namespace``, with the
    graph's own simulated time and statuses: ``-r __ns:=NS`` moves the flexmpc topics (they
    are relative), and ``/clock`` and ``/diagnostics``, global by ROS convention, are remapped
    to ``NS/clock`` and ``NS/diagnostics``. Two lockstep graphs in one domain each need their
    own clock, and a graph's launcher judges the graph from its nodes' statuses only. Empty
    for the root namespace.
    """
    ns = topics.validate_namespace(namespace)
    if not ns:
        return []
    out = ["-r", f"__ns:={ns}"]
    for topic in topics.GLOBAL_TOPICS:
        out += ["-r", f"{topic}:={topics.namespaced(topic, ns)}"]
    return out
