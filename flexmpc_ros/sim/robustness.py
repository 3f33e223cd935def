"""Linear robustness screening of a closed-loop scenario (:mod:`flexmpc_ros.control.robust`).

:func:`linear_radius` builds the scenario's observer and MPC as the closed loop does and closes
the linear loop around the linearization of the scenario's *true* plant (its perturbed
parameters, mesh and torque gain) at a rest angle, by default the step's final angle. A
radius at or above 1 marks a plant the nonlinear loop does not hold either (docs/
robustness.md compares the two over the corners of the robustness box); below 1 the loop is
stable near rest, which says nothing yet about its settling time.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, replace

from flexmpc_ros.control.robust import closed_loop_radius
from flexmpc_ros.model.erls import ErlsModel
from flexmpc_ros.sim.closedloop import Scenario, build_blocks

#: The robustness box of issue 15: factors of the true plant against the model.
BOX = (("L1", 0.8, 1.2), ("E", 0.7, 1.3), ("m", 0.7, 1.3), ("torque_gain", 0.7, 1.3))


def box_corners(box=BOX) -> list[tuple[tuple[str, float], ...]]:
    """The ``2^d`` corners of ``box`` (``(name, low, high)`` triples) as sorted perturbations,
    in :class:`~flexmpc_ros.sim.closedloop.Scenario`'s ``perturb`` form."""
    names = [b[0] for b in box]
    levels = itertools.product(*[b[1:] for b in box])
    return [tuple(sorted(zip(names, c, strict=True))) for c in levels]


def true_plant_model(scenario: Scenario, q_lin_rad: float):
    """The true plant of ``scenario`` linearized at rest at ``q_lin_rad``, discretized at the
    control period, with the controller's outputs."""
    return ErlsModel(scenario.plant_params()).linearize(
        q_lin_rad, scenario.vibration_output).discretize(scenario.control_dt_s)


def linear_radius(scenario: Scenario, q_lin_rad: float | None = None, blocks=None
                  ) -> tuple[float, float]:
    """Spectral radius (and its frequency [Hz]) of the linear closed loop of ``scenario``'s
    MPC on its true plant, linearized at ``q_lin_rad`` (default: the reference).

    ``blocks``: the scenario's :func:`~flexmpc_ros.sim.closedloop.build_blocks` without plant,
    to reuse the controller over many plants (its tuning must be ``scenario``'s).

    Raises
    ------
    ValueError
        If the scenario's controller is not the MPC.
    """
    if scenario.controller != "mpc":
        raise ValueError(f"linear_radius needs controller='mpc', got {scenario.controller!r}")
    b = blocks if blocks is not None else build_blocks(scenario, with_plant=False)
    q = scenario.q_ref_rad if q_lin_rad is None else q_lin_rad
    gain = dict(scenario.perturb).get("torque_gain", 1.0)
    return closed_loop_radius(b.observer, b.mpc, true_plant_model(scenario, q), gain)


@dataclass(frozen=True)
class TuningPreset:
    """A named MPC and observer tuning at 1 kHz, as overrides of the closed loop's defaults.

    ``mpc``: fields of :class:`~flexmpc_ros.control.mpc.MpcConfig` replaced in
    :func:`~flexmpc_ros.sim.closedloop.default_mpc_config`; ``observer``: the fields of the
    :class:`~flexmpc_ros.control.observer.ObserverConfig` (its own defaults elsewhere), or
    None for :func:`~flexmpc_ros.sim.closedloop.default_observer_config`.
    """

    name: str
    doc: str
    mpc: tuple[tuple[str, float], ...] = ()
    observer: tuple[tuple[str, float], ...] | None = None


#: The observer of box_stable and rig_stable: a fading-memory Kalman filter that trusts u10
#: to 240 um and assumes 2.2 N m of torque noise, without independent state noise.
_FADING_OBSERVER = (("convergence_radius", 0.857), ("state_noise_scale", 0.0),
                    ("torque_noise_std_nm", 2.2), ("u10_noise_std_m", 2.4e-4))

#: The tuning presets (docs/robustness.md has each one's map over :data:`BOX`).
PRESETS = {p.name: p for p in (
    TuningPreset(
        "nominal",
        "the closed loop's defaults, tuned for the nominal plant: 43 of the 81 plants of the "
        "box's 3^4 grid unstable, all with L1 x1.2 among them"),
    TuningPreset(
        "box_stable",
        "the default MPC weights nearly unchanged and a fading-memory Kalman filter "
        "(convergence radius 0.857) that trusts u10 less (240 um) and assumes more torque "
        "noise (2.2 N m), without independent state noise; chosen on the linear closed loop "
        "over the box's 3^4 grid (largest radius below 0.9995 at every point) with the "
        "paper's Table 2 row as a constraint. Every point of the grid stable, nominal row "
        "104 / 286 / 360 ms, 0.23 %; 10 of the 16 corners settle in more than twice the "
        "nominal time (up to 6.5 times)",
        mpc=(("w_u10", 1425.0), ("w_dtau", 0.15), ("terminal_r", 490.0)),
        observer=_FADING_OBSERVER),
    TuningPreset(
        "rig_stable",
        "box_stable with a lighter deflection weight (w_u10 1000 instead of 1425), chosen on "
        "the box under a rig's conditions (true plant on the 4/4/8 and 8/8/16 meshes, one "
        "period of command delay, 2^16-count encoder, 1 um u10 noise), where box_stable loses "
        "two high-gain plants: every point of the box's 3^4 grid stable with and without those "
        "conditions, nominal row 107 / 283 / 378 ms, 0.11 %; 10 to 12 of the 16 corners settle "
        "in more than twice the nominal time",
        mpc=(("w_u10", 1000.0), ("w_dtau", 0.15), ("terminal_r", 490.0)),
        observer=_FADING_OBSERVER),
    TuningPreset(
        "corner_stable",
        "chosen on the linear closed loop over the 16 corners only (largest radius below "
        "0.9995, then the shortest nominal settling time): a heavier move weight, a short "
        "terminal tail, a lighter deflection weight and an observer that trusts u10 less. "
        "It holds the corners but not six plants inside the box (crank x0.8 with E/m about "
        "1.3 to 1.4, the plant's fourth mode near 220 Hz), and it is 3.7 times slower than "
        "the nominal tuning with 7.8 % overshoot: a measured reference point",
        mpc=(("w_u10", 650.0), ("w_dtau", 1.0), ("terminal_r", 55.0)),
        observer=(("convergence_radius", 1.0), ("state_noise_scale", 0.0),
                  ("torque_noise_std_nm", 0.6), ("u10_noise_std_m", 2.5e-6))),
)}
NOMINAL_PRESET = "nominal"
BOX_PRESET = "box_stable"
RIG_PRESET = "rig_stable"
CORNER_PRESET = "corner_stable"


def preset_configs(name: str, dt_s: float = 1e-3):
    """The ``(MpcConfig, ObserverConfig)`` of tuning preset ``name`` (:data:`PRESETS`).

    ``"nominal"`` at any period (the closed loop's defaults); the others are tuned at 1 kHz.

    Raises
    ------
    ValueError
        For an unknown name, or a 1 kHz preset at another period.
    """
    from flexmpc_ros.control.observer import ObserverConfig
    from flexmpc_ros.sim.closedloop import default_mpc_config, default_observer_config

    if name not in PRESETS:
        raise ValueError(f"preset must be one of {tuple(PRESETS)}, got {name!r}")
    preset = PRESETS[name]
    if name != NOMINAL_PRESET and abs(dt_s - 1e-3) > 1e-12:
        raise ValueError(f"preset {name!r} is tuned for dt_s = 0.001, got {dt_s}")
    mpc = replace(default_mpc_config(dt_s), **dict(preset.mpc))
    obs = (default_observer_config(dt_s) if preset.observer is None
           else ObserverConfig(**dict(preset.observer)))
    return mpc, obs
