"""Configuration dataclasses: field declaration, validation, kinds and named presets.

Every configuration of the math layer (and the nodes' own operation settings) is a frozen
dataclass whose fields are declared with :func:`config_field` and checked in
``__post_init__`` by :func:`validate_fields`. The field's default is the one default of that
setting; ROS parameters and command-line options are declared from the same fields. The
``metadata`` keys:

``doc``, ``unit``
    Description and unit (ROS parameter descriptions, command-line help).
``min``, ``max``
    Inclusive bounds of a number; ``min_exclusive``: the lower bound is strict.
``choices``
    The values a string field may take.
``infinite``
    An infinite value is allowed (it means "no limit"); otherwise numbers must be finite.
``expects``
    How an error message words the expected value (default ``"a number"``).

A tuning that differs from the defaults for a stated purpose is a named preset: a class
attribute ``PRESETS = {name: {field: value}}`` built with :func:`preset`.
"""
from __future__ import annotations

import math
from dataclasses import MISSING, field, fields

import numpy as np

#: Units left out of error messages (dimensionless).
_NO_UNIT = ("", "1")


def config_field(default, doc: str, unit: str = "", lo=None, hi=None, *,
                 lo_open: bool = False, choices: tuple | None = None, infinite: bool = False,
                 expects: str | None = None):
    """A dataclass field with its default and the metadata :func:`validate_fields` checks.

    Parameters
    ----------
    default : bool, int, float or str
        The default; its type is the field's kind (an ``int`` default makes an integer field).
    doc, unit : str
        Description and unit.
    lo, hi : float, optional
        Bounds (inclusive; ``lo_open``: the lower one strict).
    choices : tuple of str, optional
        Allowed values of a string field.
    infinite : bool
        Whether an infinite number is allowed.
    expects : str, optional
        Wording of the expected value in error messages.
    """
    md: dict = {"doc": doc, "unit": unit}
    if lo is not None:
        md["min"] = lo
    if hi is not None:
        md["max"] = hi
    if lo_open:
        md["min_exclusive"] = True
    if choices is not None:
        md["choices"] = tuple(choices)
    if infinite:
        md["infinite"] = True
    if expects is not None:
        md["expects"] = expects
    return field(default=default, metadata=md)


def _is_bool(v) -> bool:
    return isinstance(v, (bool, np.bool_))


def check_field(owner: str, f, v) -> None:
    """Check one value against its field's kind and metadata (see :func:`validate_fields`)."""
    md = f.metadata
    name = f"{owner}.{f.name}"
    default = f.default
    if isinstance(default, bool):
        if not _is_bool(v):
            raise ValueError(f"{name} must be a bool, got {v!r}")
        return
    if isinstance(default, str):
        choices = md.get("choices")
        if choices is not None and (not isinstance(v, str) or v not in choices):
            raise ValueError(f"{name} must be one of {choices}, got {v!r}")
        if not isinstance(v, str):
            raise ValueError(f"{name} must be a string, got {v!r}")
        if default and not v:
            raise ValueError(f"{name} must be a non-empty string, got {v!r}")
        return
    if isinstance(default, int):
        if _is_bool(v) or not isinstance(v, (int, np.integer)):
            raise ValueError(f"{name} must be an integer, got {v!r}")
    elif isinstance(default, float):
        if _is_bool(v) or not isinstance(v, (int, float, np.integer, np.floating)) \
                or math.isnan(v):
            raise ValueError(f"{name} must be {md.get('expects', 'a number')}, got {v!r}")
        if math.isinf(v) and not md.get("infinite"):
            raise ValueError(f"{name} must be finite, got {v!r}")
    else:
        return                                    # tuples, None, nested configs: not checked here
    unit = "" if md.get("unit", "") in _NO_UNIT else f" {md['unit']}"
    what = f"{md['expects']} " if "expects" in md else ""
    lo, hi = md.get("min", -math.inf), md.get("max", math.inf)
    if md.get("min_exclusive") and not v > lo:
        raise ValueError(f"{name} must be {what}> {lo}{unit}, got {v!r}")
    if v < lo:
        raise ValueError(f"{name} must be {what}>= {lo}{unit}, got {v!r}")
    if v > hi:
        raise ValueError(f"{name} must be {what}<= {hi}{unit}, got {v!r}")


def validate_fields(obj) -> None:
    """Check every field of a configuration dataclass against its kind and metadata.

    A field's kind is that of its default: a ``bool`` field takes ``bool`` only; a ``str``
    field a string, non-empty unless its default is empty (one of ``choices`` if given); an
    ``int`` field an integer (not a bool); a ``float`` field an integer or a real number (not
    a bool, not NaN, finite unless ``infinite``). Numbers must lie within ``min``/``max``.
    Fields with another default (a tuple, None, a factory) are left to the class.

    Raises
    ------
    ValueError
        Naming the field (``Class.field``), the expected and the actual value.
    """
    owner = type(obj).__name__
    for f in fields(obj):
        check_field(owner, f, getattr(obj, f.name))


def value_kind(value) -> str:
    """``"bool"``, ``"int"``, ``"float"`` or ``"str"``: the parameter kind of a value (the ROS
    parameter type a configuration field is declared with, and a study file's value type)."""
    if isinstance(value, bool):
        return "bool"
    if isinstance(value, int):
        return "int"
    if isinstance(value, float):
        return "float"
    if isinstance(value, str):
        return "str"
    raise TypeError(f"unsupported config field type {type(value).__name__}")


def field_kinds(cls) -> dict[str, str]:
    """``{field: "bool" | "int" | "float" | "str"}`` of a config dataclass (from its defaults)."""
    return {f.name: value_kind(field_default(f)) for f in fields(cls)}


def field_default(f):
    """The default of a dataclass field (from its default or default factory)."""
    if f.default is not MISSING:
        return f.default
    if f.default_factory is not MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    raise TypeError(f"config field {f.name} has no default")


def preset(cls, name: str, **overrides):
    """``cls`` built from its named preset ``cls.PRESETS[name]`` (then ``overrides``).

    Raises
    ------
    ValueError
        If ``cls`` has no preset of that name.
    """
    presets = getattr(cls, "PRESETS", {})
    if name not in presets:
        raise ValueError(f"{cls.__name__} has no preset {name!r}; presets: {tuple(presets)}")
    return cls(**{**presets[name], **overrides})
