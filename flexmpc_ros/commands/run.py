"""``flexmpc run``: the ROS 2 nodes as separate processes, one scenario, recorded, metrics printed.

The scenario options are those of ``flexmpc simulate`` (same defaults: S0), so
``flexmpc run --mode lockstep`` and ``flexmpc simulate`` run the same blocks and give the same
metrics. ``--param NODE:NAME=VALUE`` sets any declared ROS parameter of a node (``ros2 param``
names: ``controller:mpc.hp=155``, ``plant:command_timeout_s=0.5``); scenario parameters
(``control_dt_s``, ``model.*``, ``perturb.*``, ``observer.*``, ``mpc.*``, ``pid.*`` ...) are the
run's and reach every node that uses them. See :mod:`flexmpc_ros.ros.launch` for how the graph
is started, connected and stopped.

Exit status: 0 after a complete run; 1 when a node failed to start, the graph did not connect,
a node died or the recording is unreadable (the message names the node and shows its stderr),
or when the plant faulted (dead point: the metrics of the run so far are printed, as by
``flexmpc simulate``);
2 for bad arguments; 130 when interrupted (every started process is stopped first).
"""
from __future__ import annotations

import signal
import sys
import time
from pathlib import Path

from flexmpc_ros.commands._common import emit_json

#: the ``--foxglove`` port when none is given: Foxglove's default for a WebSocket connection
FOXGLOVE_PORT = 8765

HELP = ("start the ROS 2 nodes as processes, run one scenario (lockstep or realtime), "
        "record it and print the metrics")


def add_arguments(p) -> None:
    p.add_argument("--controller", choices=("mpc", "pid"), default="mpc",
                   help="controller node(s): mpc (observer_node + controller_node) or pid_node")
    # the scenario options of `flexmpc simulate` (same names, same defaults: scenario S0)
    from flexmpc_ros.commands.simulate import add_scenario_arguments

    add_scenario_arguments(p)
    p.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep: the plant waits for every command (results equal the "
                        "in-process simulation); realtime: 1 kHz wall clock, zero-order hold")
    p.add_argument("--bag", metavar="FILE.mcap", default=None,
                   help="recording to write (default runs/<controller>-<mode>-<time>.mcap)")
    p.add_argument("--param", nargs="*", action="extend", default=[], metavar="NODE:NAME=VALUE",
                   help="set a ROS parameter of a node (plant, observer, controller, pid, "
                        "recorder)")
    p.add_argument("--domain-id", type=int, default=None, metavar="N",
                   help="ROS domain id (default: a free one from 1..100); with --namespace, "
                        "graphs of other namespaces may share it")
    p.add_argument("--namespace", default="", metavar="NS",
                   help="ROS namespace of the graph (/rig2): its nodes, topics, /clock and "
                        "/diagnostics are under it; the recording holds those names")
    p.add_argument("--foxglove", nargs="?", type=int, const=FOXGLOVE_PORT, default=None,
                   metavar="PORT",
                   help="serve the running graph live over the Foxglove WebSocket protocol on "
                        f"PORT (default {FOXGLOVE_PORT}; the recorder serves it, on "
                        "127.0.0.1 unless --param recorder:foxglove_host=...)")
    p.add_argument("--discovery", choices=("localhost", "subnet", "env"), default="localhost",
                   help="ROS_AUTOMATIC_DISCOVERY_RANGE of the nodes (default localhost)")
    p.add_argument("--connect-timeout", type=float, default=30.0, metavar="S",
                   help="time for the graph to connect before giving up (default 30 s)")
    p.add_argument("--log-dir", metavar="DIR", default=None,
                   help="keep the node logs and parameter files here")
    p.add_argument("--rt-priority", type=int, default=20, metavar="N",
                   help="realtime mode: SCHED_FIFO priority of the node threads (plant N+2, "
                        "controllers N+1, recorder N) where permitted; 0: normal scheduling "
                        "(default 20)")
    p.add_argument("--no-pin", action="store_true",
                   help="realtime mode: leave the processes to the scheduler instead of binding "
                        "the plant and the controller side to a CPU each")
    p.add_argument("--layout", choices=("composed", "processes"), default=None,
                   help="MPC graph: observer and controller nodes composed in one process "
                        "(the default) or each in its own process (the default with --inject: "
                        "the faults kill or stop one of them)")
    from flexmpc_ros.ros.faults.cases import CLI_CASES  # no rclpy there

    p.add_argument("--inject", default=None, metavar="CASE[@T_S]", action="append",
                   help=f"realtime mode: inject a fault at T_S s of the run ({', '.join(CLI_CASES)}"
                        "; default time: a quarter of the run) and print what happened after "
                        "the run; repeat for a sequence (in time order, at least 1 s apart "
                        "after the previous one's end)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(_parser=p)


def _default_bag(controller: str, mode: str) -> str:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return str(Path("runs") / f"{controller}-{mode}-{stamp}.mcap")


def run(args) -> int:
    from flexmpc_ros.analysis.faults import fault_report, format_report
    from flexmpc_ros.commands.simulate import scenario_from_args
    from flexmpc_ros.ros import launch

    parser = args._parser
    scenario = scenario_from_args(args, parser)
    try:
        overrides = launch.parse_param_overrides(args.param, args.controller)
        scenario = launch.apply_scenario_overrides(scenario, overrides)
    except ValueError as exc:
        parser.error(str(exc))
    if args.domain_id is not None and not 0 <= args.domain_id <= 232:
        parser.error(f"--domain-id must be in 0..232, got {args.domain_id}")
    if not 0 <= args.rt_priority <= 97:
        parser.error(f"--rt-priority must be in 0..97, got {args.rt_priority}")
    if not args.connect_timeout > 0:
        parser.error(f"--connect-timeout must be positive, got {args.connect_timeout}")
    if args.foxglove is not None and not 1 <= args.foxglove <= 65535:
        parser.error(f"--foxglove PORT must be in 1..65535, got {args.foxglove}")
    from flexmpc_ros.recording.topics import validate_namespace

    try:
        namespace = validate_namespace(args.namespace)
    except ValueError as exc:
        parser.error(f"--namespace: {exc}")
    bag = args.bag or _default_bag(args.controller, args.mode)
    injector = None
    if args.inject is not None:
        from flexmpc_ros.ros.faults.cases import parse_injects
        from flexmpc_ros.ros.faults.injector import FaultInjector

        if args.mode != "realtime":
            parser.error("--inject needs --mode realtime")
        if args.layout == "composed":
            parser.error("--inject needs --layout processes (it kills and stops the observer "
                         "and the controller one at a time)")
        try:
            planned = parse_injects(args.inject, scenario.duration_s, args.controller)
        except ValueError as exc:
            parser.error(str(exc))
        injector = FaultInjector(planned, rt_priority=args.rt_priority)

    def on_term(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        res = launch.run_graph(
            scenario, mode=args.mode, bag=bag, overrides=overrides, domain_id=args.domain_id,
            discovery=args.discovery, connect_timeout_s=args.connect_timeout,
            log_dir=args.log_dir, rt_priority=args.rt_priority, on_started=injector,
            layout=args.layout, pin=not args.no_pin, namespace=namespace,
            foxglove_port=args.foxglove or 0,
            announce=lambda text: print(f"flexmpc run: {text}", file=sys.stderr, flush=True),
        )
    except launch.LaunchError as exc:
        print(f"flexmpc run: error: {exc}", file=sys.stderr)
        if exc.plant_status is not None and injector is not None:
            _report_partial(exc.plant_status, injector, bag)
        return 1
    except KeyboardInterrupt:
        print("flexmpc run: interrupted; all nodes stopped", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, old)

    from flexmpc_ros.commands.inspect import load_run, metrics_or_error

    run_data, status = load_run(res.bag, "flexmpc run")
    if run_data is None:
        return 1
    metrics, reason = metrics_or_error(run_data)
    if metrics is None:
        print(f"flexmpc run: error: {reason}", file=sys.stderr)
        return 1
    out = dict(metrics)
    from flexmpc_ros.analysis.runs import recording_shortfall

    short = recording_shortfall(run_data, res.plant_status, res.mode)
    out["messages_lost_tail"] = sum(short.values())
    if short:
        out["messages_lost"] = (out.get("messages_lost") or 0) + out["messages_lost_tail"]
        print("flexmpc run: warning: the recording lacks messages the plant sent: "
              + ", ".join(f"{t} {n}" for t, n in short.items()), file=sys.stderr)
    out.update({
        "bag": res.bag, "mode": res.mode, "controller": res.controller,
        "domain_id": res.domain_id, "wall_s": res.wall_s, "connect_s": res.connect_s,
        "steps_per_wall_s": res.steps_per_wall_s,
        "cpu_cores": {k: round(v, 4) for k, v in res.cpu_cores.items()},
        "cpu_cores_total": round(sum(res.cpu_cores.values()), 4),
    })
    for key in ("late_commands", "missed_commands", "watchdog_periods", "overruns",
                "latency_median_us", "latency_p99_us"):
        v = res.plant_status.get(key)
        if v is not None:
            try:
                out[f"plant_{key}"] = float(v)
            except ValueError:
                pass
    out["fault"] = res.fault
    fifo_failed = any(n.startswith("SCHED_FIFO") for n in res.notes)
    out["rt_priority"] = args.rt_priority if res.mode == "realtime" and not fifo_failed else 0
    out["cpu_pinned"] = res.mode == "realtime" and not args.no_pin and not any(
        n.startswith("CPU binding") for n in res.notes)
    for note in res.notes:
        print(f"flexmpc run: note: {note}", file=sys.stderr)
    status_code = 0 if res.fault is None else 1
    fault_reports = None
    if injector is not None:
        fault_reports = fault_report(run_data, injector)
        out["faults"] = fault_reports
    if args.json:
        emit_json(out)
        return status_code
    from flexmpc_ros.analysis.runs import run_label
    from flexmpc_ros.sim.metrics import format_tables

    print(format_tables([(run_label(run_data), metrics)]))
    sp = res.steps_per_wall_s
    print(f"{res.mode} run over ROS 2 (domain {res.domain_id}): {res.wall_s:.2f} s wall"
          + (f", {sp:.0f} plant periods per wall second" if sp else ""))
    if res.mode == "realtime":
        for key in ("on_time_fraction", "latency_median_us", "latency_p99_us",
                    "late_commands", "messages_lost", "plant_tick_gaps"):
            if key in metrics:
                print(f"  {key}: {metrics[key]}")
    if res.fault:
        print(f"plant fault: {res.fault}")
    if fault_reports is not None:
        print(format_report(fault_reports))
    print(f"recorded to {res.bag}")
    return status_code


def _report_partial(plant_status: dict, injector, bag) -> None:
    """The run went through but the recorder failed (``--inject disk-full``): what the plant
    did, and the fault figures from what the recording holds up to its last flush."""
    from flexmpc_ros.analysis.faults import fault_report, format_report
    from flexmpc_ros.recording.reader import read_run

    print(f"the control loop ran to its end without the recorder: plant {plant_status.get('state')}"
          f", {plant_status.get('steps')} periods, {plant_status.get('watchdog_periods')} "
          "watchdog periods")
    try:
        run = read_run(bag)
    except Exception as exc:  # noqa: BLE001 - a report, not the run's outcome
        print(f"recording {bag} unreadable: {exc}")
        return
    print(format_report(fault_report(run, injector)))
    print(f"recorded to {bag} (up to the recorder's last flush; truncated: {run.truncated})")
