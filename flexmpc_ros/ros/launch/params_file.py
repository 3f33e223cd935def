"""The ``--params-file`` YAML a node process is started with."""
from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any


def yaml_value(v: Any) -> str:
    """A Python value as a YAML scalar that rcl parses back to the same type and value."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return ".nan"
        if math.isinf(v):
            return ".inf" if v > 0 else "-.inf"
        text = repr(v)
        mantissa, e, exponent = text.partition("e")
        # YAML 1.1 (PyYAML, rclpy's parameter_dict_from_yaml_file) reads 1e-05 as a string:
        # its floats have a dot in the mantissa
        return f"{mantissa}.0e{exponent}" if e and "." not in mantissa else text
    if isinstance(v, str):
        return json.dumps(v)
    raise TypeError(f"cannot write a parameter of type {type(v).__name__}")


def write_params_file(path: Path, sections: Mapping[str, Mapping[str, Any]]) -> Path:
    """A ``--params-file`` with one section per node name (any namespace: ``/**/<node>``)."""
    lines = []
    for node, values in sections.items():
        lines += [f"/**/{node}:", "  ros__parameters:"]
        for k, v in values.items():
            lines.append(f"    {k}: {yaml_value(v)}")
    path.write_text("\n".join(lines) + "\n")
    return path
