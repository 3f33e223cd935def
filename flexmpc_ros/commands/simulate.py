"""flexmpc simulate: the in-process closed loop on the nonlinear plant (deterministic)."""
from __future__ import annotations

import sys
from dataclasses import replace

from flexmpc_ros.commands._common import emit_json, perturbations_from_args
from flexmpc_ros.params import PERTURBABLE

HELP = "in-process closed loop (scenario S0 by default); prints the metrics, optionally records"


def add_arguments(p) -> None:
    p.add_argument("--controller", choices=("mpc", "pid", "none"), default="mpc")
    add_scenario_arguments(p)
    p.add_argument("--out", metavar="FILE.mcap", help="write the run as a rosbag2-style MCAP")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(_parser=p)


def add_scenario_arguments(p) -> None:
    """The scenario options shared by ``flexmpc simulate`` and ``flexmpc run`` (defaults: S0)."""
    p.add_argument("--fc", type=float, default=1000.0, metavar="HZ",
                   help="control frequency [Hz]: 1000 / k for an integer k (plant runs at 1 kHz)")
    p.add_argument("--hp", type=int, default=None, metavar="N", help="MPC prediction horizon")
    p.add_argument("--hc", type=int, default=None, metavar="N", help="MPC control horizon")
    p.add_argument("--step", type=float, default=0.5, metavar="RAD", help="reference step [rad]")
    p.add_argument("--duration", type=float, default=4.0, metavar="S", help="simulated time [s]")
    p.add_argument("--perturb", nargs="*", default=[], metavar="NAME=FACTOR",
                   help="true plant parameters the controller does not know: "
                        + ", ".join(PERTURBABLE + ("torque_gain",)))
    p.add_argument("--torque-noise", type=float, default=0.0, metavar="STD",
                   help="white torque noise added by the actuator [N m]")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="noise seed")
    p.add_argument("--tuning", default=None, metavar="PRESET",
                   help="MPC and observer tuning preset at 1 kHz: nominal (the default), "
                        "box_stable, rig_stable or corner_stable (docs/robustness.md); --hp "
                        "and --hc apply on top")


def scenario_from_args(args, parser):
    from flexmpc_ros.sim.closedloop import Scenario

    factors = perturbations_from_args(args.perturb, parser, PERTURBABLE + ("torque_gain",))
    if not args.fc > 0:
        parser.error(f"--fc must be positive, got {args.fc}")
    try:
        sc = Scenario(
            controller=args.controller, step_rad=args.step, duration_s=args.duration,
            control_dt_s=round(1.0 / args.fc, 9), perturb=tuple(sorted(factors.items())),
            torque_noise_std_nm=args.torque_noise, seed=args.seed,
        )
        if args.tuning is not None:
            sc = _with_tuning(sc, args.tuning, parser)
        if sc.controller == "mpc" and (args.hp is not None or args.hc is not None):
            m = sc.mpc_config()
            sc = replace(sc, mpc=replace(m, hp=args.hp or m.hp, hc=args.hc or m.hc))
    except ValueError as exc:
        parser.error(str(exc))
    return sc


def _with_tuning(sc, name: str, parser):
    """``sc`` with the MPC and observer configurations of tuning preset ``name``."""
    from flexmpc_ros.sim.robustness import PRESETS, preset_configs

    if sc.controller != "mpc":
        parser.error(f"--tuning sets the MPC and its observer; --controller is {sc.controller}")
    if name not in PRESETS:
        parser.error(f"--tuning must be one of {', '.join(PRESETS)}, got {name!r}")
    try:
        mpc, observer = preset_configs(name, sc.control_dt_s)
    except ValueError as exc:
        parser.error(f"--tuning {name}: {exc}")
    return replace(sc, mpc=mpc, observer=observer)


def run(args) -> int:
    from flexmpc_ros.sim.closedloop import simulate

    sc = scenario_from_args(args, args._parser)
    recorder = None
    if args.out:
        from flexmpc_ros.recording.simrec import SimRecorder

        try:
            recorder = SimRecorder(args.out)
        except OSError as exc:
            print(f"flexmpc simulate: cannot write {args.out}: {exc}", file=sys.stderr)
            return 1
    res = simulate(sc, recorder=recorder)
    out = res.summary()
    if args.out:
        out["bag"] = args.out
    if args.json:
        emit_json(out)
    else:
        from flexmpc_ros.sim.metrics import format_tables

        label = {"mpc": f"MPC @ {sc.control_dt_s and 1 / sc.control_dt_s:g} Hz", "pid": "PID",
                 "none": "open loop"}[sc.controller]
        print(format_tables([(label, res.metrics)]))
        if res.fault:
            print(f"plant fault: {res.fault}")
        if args.out:
            print(f"recorded to {args.out}")
    return 0 if res.fault is None else 1
