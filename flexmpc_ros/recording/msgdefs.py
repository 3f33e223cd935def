"""ROS 2 message definitions as rosbag2 stores them: concatenated ``ros2msg`` text and type hashes.

The ``.msg`` files come from the installed interface packages (``share/<pkg>/msg/<Name>.msg``),
found without rclpy and without a sourced ROS environment:

1. the ament index (``ament_index_python``, i.e. ``AMENT_PREFIX_PATH``) when it knows the package;
2. ``share/<pkg>`` under ``sys.prefix`` and ``sys.base_prefix`` (a venv with the ROS wheels);
3. ``share/<pkg>`` above the package's Python module (``<prefix>/lib/pythonX.Y/site-packages``).

The concatenation follows rosbag2_cpp's ``LocalMessageDefinitionSource::get_full_text``: the
top-level ``.msg`` text verbatim, then for every dependency not yet written (depth first, the
dependencies of one type in sorted order, each type once) a newline, a line of 80 ``=``, a line
``MSG: <type as written in the field, e.g. std_msgs/Header>`` and that type's ``.msg`` text.
Dependencies are found with rosbag2's field-type pattern; names without a package take the
package of the message that uses them.
"""
from __future__ import annotations

import functools
import importlib.util
import json
import re
import sys
from pathlib import Path

SEPARATOR = "=" * 80

# rosbag2_cpp local_message_definition_source.cpp: MSG_FIELD_TYPE_REGEX and PRIMITIVE_TYPES.
_FIELD_TYPE_RE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVE_TYPES = frozenset(
    {
        "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
        "int32", "uint32", "int64", "uint64", "string",
    }
)
_NAME = r"[a-zA-Z][a-zA-Z0-9_]*"
_TYPE_RE = re.compile(rf"^({_NAME})/(?:({_NAME})/)?({_NAME})$")
_MAX_DEPTH = 50


def split_type_name(type_name: str) -> tuple[str, str, str]:
    """Split ``pkg/Name`` or ``pkg/msg/Name`` into ``(pkg, "msg", Name)``.

    Raises
    ------
    ValueError
        If the name is not of either form.
    """
    m = _TYPE_RE.match(type_name or "")
    if m is None:
        raise ValueError(
            f"expected a ROS type name like 'sensor_msgs/msg/JointState', got {type_name!r}"
        )
    return m.group(1), m.group(2) or "msg", m.group(3)


def normalize_type_name(type_name: str) -> str:
    """``sensor_msgs/JointState`` -> ``sensor_msgs/msg/JointState`` (full names pass through)."""
    pkg, ns, name = split_type_name(type_name)
    return f"{pkg}/{ns}/{name}"


def _candidate_share_dirs(package: str) -> list[Path]:
    out: list[Path] = []
    try:  # pure Python, no rclpy; only knows packages on AMENT_PREFIX_PATH
        from ament_index_python.packages import get_package_share_directory

        out.append(Path(get_package_share_directory(package)))
    except Exception:  # noqa: BLE001 - package not on the index, or no index at all
        pass
    for prefix in dict.fromkeys((sys.prefix, sys.base_prefix)):
        out.append(Path(prefix) / "share" / package)
    spec = importlib.util.find_spec(package) if package.isidentifier() else None
    if spec is not None and spec.origin:
        # <prefix>/lib/pythonX.Y/site-packages/<pkg>/__init__.py -> <prefix>/share/<pkg>
        mod_dir = Path(spec.origin).resolve().parent
        for up in mod_dir.parents:
            out.append(up / "share" / package)
    return out


@functools.lru_cache(maxsize=None)
def find_share_dir(package: str) -> Path:
    """The ``share/<package>`` directory holding the package's interface files.

    Raises
    ------
    FileNotFoundError
        Naming the directories that were searched.
    """
    tried = _candidate_share_dirs(package)
    for d in tried:
        if (d / "msg").is_dir():
            return d
    raise FileNotFoundError(
        f"no share/{package}/msg directory found; looked in: "
        + ", ".join(str(d) for d in dict.fromkeys(tried))
    )


def _interface_file(type_name: str, ext: str) -> Path:
    pkg, ns, name = split_type_name(type_name)
    return find_share_dir(pkg) / ns / f"{name}{ext}"


@functools.lru_cache(maxsize=None)
def msg_text(type_name: str) -> str:
    """The verbatim ``.msg`` text of one type (``pkg/Name`` or ``pkg/msg/Name``)."""
    path = _interface_file(type_name, ".msg")
    if not path.is_file():
        raise FileNotFoundError(f"no .msg definition for {type_name!r} at {path}")
    return path.read_text(encoding="utf-8")


def msg_dependencies(text: str, package: str) -> list[str]:
    """Non-primitive field types of one ``.msg`` text, as rosbag2 finds them, sorted.

    Names without a package get ``package``; names are kept as written (``std_msgs/Header``).
    """
    deps: set[str] = set()
    for m in _FIELD_TYPE_RE.finditer(text):
        t = m.group(1)
        if t in _PRIMITIVE_TYPES:
            continue
        deps.add(t if "/" in t else f"{package}/{t}")
    return sorted(deps)  # std::set<std::string> order


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """The complete ``ros2msg`` definition of ``type_name`` as rosbag2 writes it into MCAP schemas.

    Parameters
    ----------
    type_name : str
        ``pkg/msg/Name`` (or ``pkg/Name``).

    Returns
    -------
    str
        Top-level text, then each dependency after ``"\\n" + "=" * 80 + "\\nMSG: pkg/Name\\n"``.
    """
    seen: set[str] = set()

    def append(name: str, depth: int) -> str:
        if depth <= 0:
            raise RuntimeError(f"reached max recursion depth resolving {type_name!r}")
        text = msg_text(name)
        result = text
        for dep in msg_dependencies(text, split_type_name(name)[0]):
            if dep not in seen:
                seen.add(dep)
                result += "\n" + SEPARATOR + "\n" + "MSG: " + dep + "\n" + append(dep, depth - 1)
        return result

    return append(type_name, _MAX_DEPTH)


@functools.lru_cache(maxsize=None)
def type_hash(type_name: str) -> str:
    """The ``RIHS01_...`` type-description hash of ``type_name`` from its rosidl ``.json`` file.

    Returns an empty string when the package ships no type description (as rosbag2 stores it).
    """
    full = normalize_type_name(type_name)
    path = _interface_file(full, ".json")
    if not path.is_file():
        return ""
    data = json.loads(path.read_text(encoding="utf-8"))
    for entry in data.get("type_hashes", ()):
        if entry.get("type_name") == full:
            return str(entry.get("hash_string", ""))
    return ""
