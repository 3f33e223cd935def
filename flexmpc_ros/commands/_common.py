"""Helpers shared by the command modules: JSON output, perturbation parsing, plant options."""
from __future__ import annotations

import argparse
import json
import math
import sys

from flexmpc_ros.params import PERTURBABLE, PlantParams, parse_perturbations


def emit_json(obj) -> None:
    """Print ``obj`` as the one JSON object on stdout (NaN/inf become null)."""

    def clean(v):
        if isinstance(v, float) and not math.isfinite(v):
            return None
        if isinstance(v, dict):
            return {k: clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if hasattr(v, "tolist"):
            return clean(v.tolist())
        return v

    json.dump(clean(obj), sys.stdout, sort_keys=True)
    sys.stdout.write("\n")


def add_plant_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mesh", type=int, nargs=3, metavar=("CRANK", "COUPLER", "FOLLOWER"),
                   default=None, help="finite elements per link (default 1 1 2, the paper's)")
    p.add_argument("--erls-zeroed", choices=("B_y", "A_rotation"), default="B_y",
                   help="elastic coordinate held at zero to define the ERLS (see docs/model.md)")
    p.add_argument("--J-paper", action="store_true",
                   help="use the flexural inertia as printed in Table 1 (11.102e-10 m^4)")


def plant_params_from_args(args, parser: argparse.ArgumentParser) -> PlantParams:
    kw = {"erls_zeroed": args.erls_zeroed}
    if args.mesh is not None:
        kw.update(n_el_crank=args.mesh[0], n_el_coupler=args.mesh[1], n_el_follower=args.mesh[2])
    if getattr(args, "J_paper", False):
        kw["J"] = 11.102e-10
    try:
        return PlantParams(**kw)
    except ValueError as exc:
        parser.error(str(exc))


def perturbations_from_args(items, parser, allowed=PERTURBABLE) -> dict[str, float]:
    try:
        d = parse_perturbations(items)
    except ValueError as exc:
        parser.error(str(exc))
    bad = [k for k in d if k not in allowed]
    if bad:
        parser.error(f"--perturb: unknown parameter(s) {bad}; expected one of {list(allowed)}")
    return d
