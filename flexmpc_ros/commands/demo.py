"""flexmpc demo: the main job — MPC at 1 kHz, MPC at 100 Hz and PID on scenario S0, recorded to
``bags/`` and compared against the paper's Table 2, with the overlay plot.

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
    p.add_argument("--bags", default="bags", metavar="DIR", help="recordings go here")
    p.add_argument("--duration", type=float, default=4.0, metavar="S")
    p.add_argument("--inprocess", action="store_true",
                   help="simulate in process instead of running the ROS 2 graph")


def _record_inprocess(name, controller, fc, duration, bag: Path) -> None:
    from flexmpc_ros.recording.simrec import SimRecorder
    from flexmpc_ros.sim.closedloop import Scenario, simulate

    sc = Scenario(controller=controller, control_dt_s=round(1.0 / fc, 9), duration_s=duration)
    simulate(sc, recorder=SimRecorder(bag))


def _record_ros(name, controller, fc, duration, bag: Path) -> None:
    from flexmpc_ros.ros.launcher import run_graph

    run_graph(controller=controller, mode="lockstep", duration_s=duration, bag=str(bag),
              params=[f"controller:fc_hz={fc}"] if controller == "mpc" and fc != 1000.0 else [],
              fc_hz=fc)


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
        how = "in process" if args.inprocess else "over ROS 2 (lockstep)"
        print(f"[demo] {name}: {controller} at {fc:g} Hz {how} -> {bag}", file=sys.stderr,
              flush=True)
        try:
            record(name, controller, fc, args.duration, bag)
        except Exception as exc:  # report which run failed, with the reason
            print(f"[demo] {name} failed: {exc}", file=sys.stderr)
            return 1
        files.append(str(bag))
    print("[demo] comparison (paper's Table 2 layout, ours next to the paper's):",
          file=sys.stderr)
    return cli_main(["compare", *files, "--plot", str(out / "table2.png")])
