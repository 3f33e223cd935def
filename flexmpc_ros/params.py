"""Parameters of the flexible four-link mechanism (paper Table 1 plus the spec's additions).

All defaults live here, once. ROS parameters and command-line options are declared from these
dataclasses (field ``metadata``: ``doc``, ``unit``, ``min``, ``max``).
"""
from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, fields, replace

import numpy as np


def _f(default, doc: str, unit: str = "", lo: float | None = None, hi: float | None = None):
    md = {"doc": doc, "unit": unit}
    if lo is not None:
        md["min"] = lo
    if hi is not None:
        md["max"] = hi
    return field(default=default, metadata=md)


def validate_fields(obj) -> None:
    """Check every field against its ``min``/``max`` metadata; ``ValueError`` names the bound.

    Numeric fields must be finite; integer fields must be integers.
    """
    for f in fields(obj):
        v = getattr(obj, f.name)
        md = f.metadata
        if isinstance(f.default, bool) or isinstance(v, (str, tuple)) or v is None:
            continue
        if isinstance(f.default, int) and not isinstance(v, (int, np.integer)):
            raise ValueError(f"{type(obj).__name__}.{f.name} must be an integer, got {v!r}")
        if not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
            raise ValueError(f"{type(obj).__name__}.{f.name} must be a finite number, got {v!r}")
        if "min" in md and v < md["min"]:
            raise ValueError(
                f"{type(obj).__name__}.{f.name} must be >= "
                f"{md['min']} {md.get('unit', '')}".rstrip()
                + f", got {v!r}"
            )
        if "max" in md and v > md["max"]:
            raise ValueError(
                f"{type(obj).__name__}.{f.name} must be <= "
                f"{md['max']} {md.get('unit', '')}".rstrip()
                + f", got {v!r}"
            )


#: The elastic coordinates that may be held at zero to define the ERLS (docs/model.md).
ERLS_CHOICES = ("B_y", "B_x", "A_rotation")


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


@dataclass(frozen=True)
class PlantParams:
    """Physical and mesh parameters of the mechanism.

    Defaults: the paper's Table 1, with the flexural inertia corrected to 1.1102e-10 m^4
    (the printed 11.102e-10 contradicts the 6 mm square section; see docs/model.md).
    """

    E: float = _f(210e9, "Young's modulus", "Pa", 1e6, 1e16)
    J: float = _f(1.1102e-10, "flexural (second) moment of area of the section", "m^4", 1e-16, 1e-4)
    A: float = _f(36e-6, "cross-section area (6 mm x 6 mm), for the axial stiffness EA", "m^2",
                  1e-10, 1e-1)
    m: float = _f(0.272, "mass per unit length, all links", "kg/m", 1e-4, 1e3)
    L1: float = _f(0.3728, "crank length (A->B, actuated)", "m", 1e-3, 10.0)
    L2: float = _f(0.525, "coupler length (B->C)", "m", 1e-3, 10.0)
    L3: float = _f(0.632, "follower length (D->C)", "m", 1e-3, 10.0)
    L4: float = _f(0.3595, "ground length (A->D, rigid chassis)", "m", 1e-3, 10.0)
    alpha: float = _f(8.72e-2, "Rayleigh damping, mass-proportional", "1/s", 0.0, 1e3)
    beta: float = _f(2.1e-5, "Rayleigh damping, stiffness-proportional", "s", 0.0, 1.0)
    J_m: float = _f(0.0, "motor/hub inertia on the crank", "kg m^2", 0.0, 10.0)
    n_el_crank: int = _f(1, "finite elements on the crank", "", 1, 16)
    n_el_coupler: int = _f(1, "finite elements on the coupler", "", 1, 16)
    n_el_follower: int = _f(2, "finite elements on the follower (even: a node at mid-span)",
                            "", 2, 16)
    erls_zeroed: str = field(default="B_y", metadata={
        "doc": "elastic coordinate held at zero to define the ERLS: 'B_y' (Y translation of the "
               "crank tip B: q is the crank's chord angle, the default; the emulator switches "
               "to 'B_x' where the crank is near vertical), 'B_x' or 'A_rotation' (the spec's "
               "choice: q is the hub angle); see docs/model.md", "unit": ""})

    def __post_init__(self):
        validate_fields(self)
        if self.erls_zeroed not in ERLS_CHOICES:
            raise ValueError(
                f"PlantParams.erls_zeroed must be one of {ERLS_CHOICES}, got {self.erls_zeroed!r}"
            )
        if self.n_el_follower % 2:
            raise ValueError(
                f"PlantParams.n_el_follower must be even (the sensor node sits at mid-span), "
                f"got {self.n_el_follower}"
            )

    @property
    def EA(self) -> float:
        """Axial stiffness [N]."""
        return self.E * self.A

    @property
    def EJ(self) -> float:
        """Bending stiffness [N m^2]."""
        return self.E * self.J

    def scaled(self, **factors: float) -> PlantParams:
        """A copy with the named fields multiplied by the given factors (``scaled(L1=1.2)``)."""
        bad = [k for k in factors if k not in PERTURBABLE]
        if bad:
            raise ValueError(f"cannot perturb {bad}; perturbable parameters are {PERTURBABLE}")
        return replace(self, **{k: getattr(self, k) * float(v) for k, v in factors.items()})


#: Physical parameters that ``--perturb NAME=FACTOR`` may scale.
PERTURBABLE = ("E", "J", "A", "m", "L1", "L2", "L3", "L4", "alpha", "beta", "J_m")


@dataclass(frozen=True)
class ActuatorSensorConfig:
    """Torque actuator and sensors of the emulated plant (spec Section 6)."""

    tau_max_nm: float = _f(5.0, "torque saturation |tau| <= tau_max", "N m", 0.0, 1e4)
    torque_gain: float = _f(1.0, "applied torque = gain * commanded (robustness tests: 0.7, 1.3)",
                            "", 0.0, 10.0)
    torque_noise_std_nm: float = _f(0.0, "white torque noise added to the applied torque", "N m",
                                    0.0, 1e3)
    noise_q_std_rad: float = _f(0.0, "encoder white noise on q", "rad", 0.0, 1.0)
    noise_u10_std_m: float = _f(0.0, "white noise on the measured u10_local", "m", 0.0, 1.0)
    seed: int = _f(0, "seed of the plant's noise generator", "", 0, 2**31 - 1)

    def __post_init__(self):
        validate_fields(self)


def parse_perturbations(items: list[str] | None) -> dict[str, float]:
    """Parse ``["L1=1.2", "m=0.7"]`` into ``{"L1": 1.2, "m": 0.7}`` (``ValueError`` if bad)."""
    out: dict[str, float] = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"expected NAME=FACTOR, got {item!r}")
        try:
            factor = float(value)
        except ValueError:
            raise ValueError(f"expected a number after '=' in {item!r}") from None
        if not (math.isfinite(factor) and factor > 0):
            raise ValueError(f"factor in {item!r} must be a positive number")
        out[name.strip()] = factor
    return out
