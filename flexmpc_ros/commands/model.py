"""flexmpc model: the ERLS model's facts at a rest configuration."""
from __future__ import annotations

import sys

from flexmpc_ros.commands._common import add_plant_arguments, emit_json, plant_params_from_args
from flexmpc_ros.model.kinematics import DeadPointError

HELP = "build the ERLS model at q0 and print DOF counts, inertia and natural frequencies"


def add_arguments(p) -> None:
    p.add_argument("--q0", type=float, default=0.0, metavar="RAD",
                   help="rest configuration (crank angle) to linearize at [rad]")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    add_plant_arguments(p)
    p.set_defaults(_parser=p)


def run(args) -> int:
    from flexmpc_ros.sim.studies import model_facts

    params = plant_params_from_args(args, args._parser)
    try:
        facts = model_facts(params, args.q0)
    except DeadPointError as exc:
        print(f"flexmpc model: {exc}", file=sys.stderr)
        return 2
    if args.json:
        emit_json(facts)
        return 0
    print(f"ERLS model at q0 = {args.q0:.4f} rad, mesh {facts['mesh']}, "
          f"zeroed coordinate {facts['zeroed_coordinate']}")
    print(f"  {facts['n_elastic']} elastic + {facts['n_rigid']} rigid DOF, "
          f"{facts['n_states']} states")
    print(f"  reflected inertia S^T M S + J_m = {facts['inertia_kgm2']:.6f} kg m^2")
    print("  natural frequencies, crank free   [Hz]: "
          + ", ".join(f"{f:.2f}" for f in facts["frequencies_hz"]))
    print("  natural frequencies, crank locked [Hz]: "
          + ", ".join(f"{f:.2f}" for f in facts["frequencies_locked_hz"]))
    print("  Rayleigh damping ratios (free modes): "
          + ", ".join(f"{z:.4f}" for z in facts["damping_ratios"]))
    return 0
