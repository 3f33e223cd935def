"""Parameters of the flexible four-link mechanism (paper Table 1 plus the spec's additions).

All defaults live here, once. ROS parameters and command-line options are declared from these
dataclasses (fields declared with :func:`flexmpc_ros.config.config_field`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from flexmpc_ros.config import config_field as _f
from flexmpc_ros.config import validate_fields

#: The elastic coordinates that may be held at zero to define the ERLS (docs/model.md).
ERLS_CHOICES = ("B_y", "B_x", "A_rotation")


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
    erls_zeroed: str = _f("B_y", "elastic coordinate held at zero to define the ERLS: 'B_y' "
                          "(Y translation of the crank tip B: q is the crank's chord angle, the "
                          "default; the emulator switches to 'B_x' where the crank is near "
                          "vertical), 'B_x' or 'A_rotation' (the spec's choice: q is the hub "
                          "angle); see docs/model.md", choices=ERLS_CHOICES)

    def __post_init__(self):
        validate_fields(self)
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


def _plant_factor(name: str):
    return _f(1.0, f"factor on the true plant's {name} (the controllers keep the nominal model)",
              "", 1e-3, 1e3, expects="a positive factor")


@dataclass(frozen=True)
class Perturbations:
    """Factors on the true plant's parameters (1: nominal); the controllers keep the nominal
    model. The plant node declares them as ``perturb.*``; ``Scenario.perturb`` holds the
    factors other than 1 (:func:`perturbations_of`)."""

    E: float = _plant_factor("E")
    J: float = _plant_factor("J")
    A: float = _plant_factor("A")
    m: float = _plant_factor("m")
    L1: float = _plant_factor("L1")
    L2: float = _plant_factor("L2")
    L3: float = _plant_factor("L3")
    L4: float = _plant_factor("L4")
    alpha: float = _plant_factor("alpha")
    beta: float = _plant_factor("beta")
    J_m: float = _plant_factor("J_m")
    torque_gain: float = _f(1.0, "factor on the applied torque (actuator gain error)", "",
                            1e-3, 1e3, expects="a positive factor")

    def __post_init__(self):
        validate_fields(self)


#: Physical parameters that ``--perturb NAME=FACTOR`` may scale.
PERTURBABLE = tuple(f.name for f in fields(Perturbations) if f.name != "torque_gain")


def perturbations_of(p: Perturbations) -> tuple[tuple[str, float], ...]:
    """``Scenario.perturb`` from a :class:`Perturbations` (factors equal to 1 left out)."""
    return tuple((f.name, float(getattr(p, f.name))) for f in fields(p)
                 if getattr(p, f.name) != 1.0)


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
    encoder_counts_per_turn: int = _f(
        0, "encoder resolution: the measured q is a whole number of 2 pi / counts (after the "
        "noise; 0: not quantized)", "counts/turn", 0, 2**31 - 1)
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
