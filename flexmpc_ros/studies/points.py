"""The points of a study: each a full closed-loop scenario, its hash key and its seed.

A point's key is the SHA-256 of the canonical JSON of its whole scenario: every field of
:class:`~flexmpc_ros.sim.closedloop.Scenario`, with the controller and observer settings
resolved to the configurations the loop will use (so a default written out and a default left
out are the same point), plus :data:`KEY_VERSION`. The store keeps results under this key,
so a point is computed once whichever study, order or file names it.

Seeds: a point that sets ``seed`` uses it; otherwise the noise seed is derived from the point,
the hash of its scenario with the seed left out and its ``replicate`` index (0 by default).
The same study therefore gives the same table on every run and every cluster, and replicates
of one point differ only in their noise.
"""
from __future__ import annotations

import hashlib
import itertools
import json
from dataclasses import asdict, dataclass, replace

from flexmpc_ros.sim.closedloop import Scenario
from flexmpc_ros.studies.spec import CONFIGS, FACTORS, Study, StudyError, check_value

#: Bumped when what a result means changes (a new metric definition, a changed simulation).
KEY_VERSION = 1
#: Seeds are drawn from [0, SEED_RANGE) (the plant's generator takes a 31-bit seed).
SEED_RANGE = 2**31 - 1


@dataclass(frozen=True)
class Point:
    """One closed loop of a study.

    ``params`` are all the point's parameters (base, then the design's); ``inputs`` only the
    varied ones, the table's input columns; ``origin`` names where in the study file the
    point comes from (error messages).
    """

    index: int
    name: str
    params: tuple[tuple[str, object], ...]
    inputs: tuple[tuple[str, object], ...]
    scenario: Scenario
    key: str
    origin: str


def canonical_scenario(sc: Scenario) -> dict:
    """Every field of ``sc`` with the configurations the loop will use resolved."""
    d = asdict(sc)
    d["perturb"] = [[k, float(v)] for k, v in sorted(sc.perturb)]
    d["mpc"] = asdict(sc.mpc_config()) if sc.controller == "mpc" else None
    d["observer"] = asdict(sc.observer_config()) if sc.controller == "mpc" else None
    d["pid"] = asdict(sc.pid_config()) if sc.controller == "pid" else None
    return d


def _digest(obj) -> str:
    text = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=float)
    return hashlib.sha256(text.encode()).hexdigest()


def scenario_key(sc: Scenario) -> str:
    """The store key of scenario ``sc`` (32 hex digits)."""
    return _digest({"version": KEY_VERSION, "scenario": canonical_scenario(sc)})[:32]


def derived_seed(sc: Scenario, replicate: int = 0) -> int:
    """The noise seed of a point that does not set one: from its scenario and replicate."""
    d = canonical_scenario(replace(sc, seed=0))
    return int(_digest({"scenario": d, "replicate": int(replicate)})[:15], 16) % SEED_RANGE


def build_scenario(params: dict) -> Scenario:
    """The scenario of a point's parameters (checked names and types, :mod:`.spec`).

    Raises ``ValueError`` (from the dataclasses) for values out of range.
    """
    kw = {}
    for k in ("controller", "step_rad", "duration_s", "q0_rad", "control_dt_s", "tau_max_nm",
              "torque_noise_std_nm", "noise_q_std_rad", "noise_u10_std_m",
              "encoder_counts_per_turn", "command_delay_steps", "seed",
              "vibration_output"):
        if k in params:
            kw[k] = params[k]
    if "fc_hz" in params:
        if not params["fc_hz"] > 0:
            raise ValueError(f"fc_hz must be positive, got {params['fc_hz']}")
        kw["control_dt_s"] = round(1.0 / params["fc_hz"], 9)
    if "mesh" in params:
        kw["plant_mesh"] = tuple(params["mesh"])
    # a factor of 1 is the nominal plant: the same point as leaving it out
    kw["perturb"] = tuple(sorted((k, v) for k, v in params.items() if k in FACTORS and v != 1.0))
    sc = Scenario(**kw)
    groups = {prefix: {} for prefix in CONFIGS}
    for k, v in params.items():
        prefix, dot, rest = k.partition(".")
        if dot and prefix in groups:
            groups[prefix][rest] = v
    for prefix, vals in groups.items():
        if not vals:
            continue
        needs = "pid" if prefix == "pid" else "mpc"
        if sc.controller != needs:
            raise ValueError(f"{prefix}.{next(iter(vals))} applies to controller {needs!r}, "
                             f"the point's is {sc.controller!r}")
        cfg = {"mpc": sc.mpc_config, "observer": sc.observer_config, "pid": sc.pid_config}
        sc = replace(sc, **{prefix: replace(cfg[prefix](), **vals)})
    if "seed" not in params:
        sc = replace(sc, seed=derived_seed(sc, params.get("replicate", 0)))
    return sc


def _designs(study: Study):
    """(name, varied params, origin) of each point of the study's design, in order."""
    if study.design == "grid":
        names = [a.name for a in study.axes]
        for i, combo in enumerate(itertools.product(*(a.values for a in study.axes))):
            inputs = tuple(zip(names, combo, strict=True))
            desc = ", ".join(f"{k}={v}" for k, v in inputs)
            yield "", inputs, f"grid point {i} ({desc})"
    elif study.design == "samples":
        from scipy.stats import qmc

        s = study.samples
        u = qmc.LatinHypercube(d=len(s.bounds), seed=s.seed).random(s.n)
        for i, row in enumerate(u):
            inputs = tuple(
                (name, check_value(f"samples.axes.{name}", name, lo + (hi - lo) * x))
                for (name, lo, hi), x in zip(s.bounds, row, strict=True)
            )
            yield "", inputs, f"samples point {i}"
    else:
        for i, c in enumerate(study.cases):
            yield c.name, c.params, f"cases[{i}] ({c.name})"


def expand(study: Study) -> list[Point]:
    """Every point of ``study``, in the file's order; StudyError names a point that cannot
    be built, and two points that are the same scenario."""
    points: list[Point] = []
    seen: dict[str, str] = {}
    for i, (name, inputs, origin) in enumerate(_designs(study)):
        params = dict(study.base)
        params.update(inputs)
        if "seed" in params and "replicate" in params:
            raise StudyError(f"{origin}: sets both seed and replicate")
        try:
            sc = build_scenario(params)
        except ValueError as exc:
            raise StudyError(f"{origin}: {exc}") from exc
        key = scenario_key(sc)
        if key in seen:
            raise StudyError(f"{origin}: the same scenario as {seen[key]}")
        seen[key] = origin
        points.append(Point(i, name, tuple(params.items()), tuple(inputs), sc, key, origin))
    return points
