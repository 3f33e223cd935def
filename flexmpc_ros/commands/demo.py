"""flexmpc demo: the main job — MPC at 1 kHz, MPC at 100 Hz and PID on scenario S0, recorded to
``out/demo/bags/`` and compared against the paper's Table 2, with the overlay plot (the
committed ``bags/`` hold reference recordings of the same runs).

By default the three runs go over ROS 2 in lockstep mode (separate node processes, an isolated
domain); ``--inprocess`` runs the same scenario without ROS 2.
"""
from __future__ import annotations

import sys
from pathlib import Path

HELP = "main job: MPC 1 kHz, MPC 100 Hz and PID on S0 (over ROS 2), recorded and compared"

RUNS = (
    ("mpc_1khz", "mpc", 1000.0),
    ("mpc_100hz", "mpc", 100.0),
    ("pid", "pid", 1000.0),
)


def add_arguments(p) -> None:
    p.add_argument("--out", default="out/demo", metavar="DIR", help="table and plot go here")
    p.add_argument("--bags", default="out/demo/bags", metavar="DIR",
                   help="recordings go here (the reference recordings in bags/ are kept as they "
                        "are unless this names that folder)")
    p.add_argument("--duration", type=float, default=4.0, metavar="S")
    p.add_argument("--inprocess", action="store_true",
                   help="simulate in process instead of running the ROS 2 graph")


def _scenario(controller, fc, duration):
    from flexmpc_ros.sim.closedloop import Scenario

    return Scenario(controller=controller, control_dt_s=round(1.0 / fc, 9), duration_s=duration)


def _record_inprocess(controller, fc, duration, bag: Path) -> str:
    from flexmpc_ros.recording.simrec import SimRecorder
    from flexmpc_ros.sim.closedloop import simulate

    simulate(_scenario(controller, fc, duration), recorder=SimRecorder(bag))
    return "in process"


def _record_ros(controller, fc, duration, bag: Path) -> str:
    from flexmpc_ros.ros.launch import run_graph

    res = run_graph(_scenario(controller, fc, duration), mode="lockstep", bag=str(bag))
    if res.fault:
        raise RuntimeError(f"plant fault: {res.fault}")
    sps = res.steps_per_wall_s
    return (f"over ROS 2, lockstep, domain {res.domain_id}, {res.wall_s:.1f} s wall"
            + (f", {sps:.0f} plant steps/s" if sps else ""))


def run(args) -> int:
    from flexmpc_ros.cli import main as cli_main

    out = Path(args.out)
    bags = Path(args.bags)
    out.mkdir(parents=True, exist_ok=True)
    bags.mkdir(parents=True, exist_ok=True)
    record = _record_inprocess if args.inprocess else _record_ros
    files = []
    for name, controller, fc in RUNS:
        bag = bags / f"s0_{name}.mcap"
        print(f"[demo] {name}: {controller} at {fc:g} Hz -> {bag}", file=sys.stderr, flush=True)
        try:
            how = record(controller, fc, args.duration, bag)
        except Exception as exc:  # report which run failed, with the reason
            print(f"[demo] {name} failed: {exc}", file=sys.stderr)
            return 1
        print(f"[demo]   done ({how})", file=sys.stderr, flush=True)
        files.append(str(bag))
    print("[demo] comparison (paper's Table 2 layout, ours next to the paper's):",
          file=sys.stderr)
    return cli_main(["compare", *files, "--plot", str(out / "table2.png")])
