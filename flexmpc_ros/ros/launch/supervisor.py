"""Run one scenario on the graph: start, connect, run, stop (see :mod:`flexmpc_ros.ros.launch`).

:func:`run_graph` is the sequence of the steps below, each a function of its own; every
process started is stopped on every path (``try/finally``).
"""
from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ...recording import topics
from ..node import MODES
from ..procstat import CpuMeter
from .domain import lease_domain
from .environment import child_env, namespace_arguments
from .errors import LaunchError
from .launcher_node import LauncherNode
from .params_file import write_params_file
from .processes import ProcessSet, check_alive, cpu_plan, pin_cpus, set_realtime_priority
from .topology import MODULES, expected_matches, graph_processes, missing_matches, node_parameters


@dataclass
class RunResult:
    """What one :func:`run_graph` produced."""

    bag: str
    domain_id: int
    mode: str
    controller: str
    wall_s: float
    connect_s: float
    exit_codes: dict[str, int | None]
    log_dir: str
    plant_status: dict = field(default_factory=dict)
    fault: str | None = None  # the plant's fault (dead point ...) when the run ended early
    notes: list[str] = field(default_factory=list)
    #: cores used by each node process while the plant ran (CPU time / wall time)
    cpu_cores: dict[str, float] = field(default_factory=dict)

    @property
    def steps_per_wall_s(self) -> float | None:
        v = self.plant_status.get("steps_per_wall_s")
        return float(v) if v is not None else None


def run_graph(
    scenario,
    *,
    mode: str = "lockstep",
    bag: str | os.PathLike,
    overrides: Iterable[tuple[str, str, Any]] = (),
    domain_id: int | None = None,
    discovery: str = "localhost",
    connect_timeout_s: float = 30.0,
    run_timeout_s: float | None = None,
    log_dir: str | os.PathLike | None = None,
    python: str = sys.executable,
    extra_metadata: Mapping[str, Any] | None = None,
    on_started=None,
    rt_priority: int | None = None,
    layout: str | None = None,
    announce=None,
    pin: bool = True,
    namespace: str = "",
    foxglove_port: int = 0,
) -> RunResult:
    """Start the graph for ``scenario``, run it to the end, stop it (:mod:`flexmpc_ros.ros.launch`).

    Parameters
    ----------
    scenario : Scenario
        ``controller`` must be ``"mpc"`` or ``"pid"``.
    mode : {"lockstep", "realtime"}
    bag : path
        Recording to write.
    overrides : list of (node, name, value)
        From :func:`~.params_cli.parse_param_overrides`; scenario-level ones must already be
        applied to ``scenario`` (:func:`~.params_cli.apply_scenario_overrides`), operational
        ones go to their node.
    domain_id : int, optional
        ROS domain id (default: lease a free one).
    discovery : {"localhost", "subnet", "env"}
        ``ROS_AUTOMATIC_DISCOVERY_RANGE`` of the processes (``env``: leave it as inherited).
    connect_timeout_s, run_timeout_s : float
        Limits for the graph to connect, and for the plant to finish (default: generous for
        the mode and duration).
    log_dir : path, optional
        Where the node logs and parameter files go (default: a temporary directory, removed
        after a successful run).
    on_started : callable, optional
        ``on_started(processes)`` right after the plant started (tests inject faults here).
    rt_priority : int, optional
        Realtime mode: run the nodes' threads with SCHED_FIFO at this priority (plant +2,
        controllers +1, recorder +0), as a realtime deployment would; None or 0: normal
        scheduling. Failure to set it (no permission) is reported in ``RunResult.notes``.
    layout : {"composed", "processes"}, optional
        MPC graph: the observer and the controller in one process
        (:mod:`flexmpc_ros.ros.composed`) or each in its own. Default: what ``on_started``
        asks for in its ``layout`` attribute (the fault injector kills and stops one of them:
        ``processes``), else ``composed``.
    pin : bool
        Realtime mode: bind each process to a CPU (:func:`~.processes.cpu_plan`), where the
        machine has two or more.
    announce : callable, optional
        ``announce(text)`` once the processes are started: the domain id and the nodes, so
        that a user can attach ``ros2 topic echo`` to the running graph.
    namespace : str
        ROS namespace of the graph (``/rig2``; default the root): every node and topic, its
        ``/clock`` and ``/diagnostics`` too, are under it
        (:func:`~.environment.namespace_arguments`); the
        recording holds the names as they were on the graph, and the reader gives the
        analysis the names without the namespace. With ``domain_id`` given, only that
        namespace of the domain is leased, so graphs of other namespaces can share it.
    foxglove_port : int
        Serve the graph's topics live over the Foxglove WebSocket protocol on this port (the
        recorder does: :mod:`flexmpc_ros.ros.liveview`); 0: no live view.

    Returns
    -------
    RunResult

    Raises
    ------
    LaunchError
        With a message naming the node and its stderr tail, or what did not connect.
    """
    namespace = _checked_arguments(mode, discovery, namespace, foxglove_port)
    overrides = list(overrides)
    if foxglove_port:
        overrides.append(("recorder", "foxglove_port", foxglove_port))
    if layout is None:
        layout = getattr(on_started, "layout", "composed")
    processes = graph_processes(scenario.controller, layout)
    if mode == "realtime":
        scenario = _realtime_scenario(scenario, overrides)
    bag = _fresh_recording_path(bag)
    metadata = _run_metadata(scenario, mode, namespace, extra_metadata)
    if run_timeout_s is None:
        run_timeout_s = 60.0 + scenario.duration_s * (2.0 if mode == "realtime" else 20.0)
    _warm_up_kernels()

    own_logs = log_dir is None
    logs = Path(tempfile.mkdtemp(prefix="flexmpc_run_")) if own_logs else Path(log_dir)
    logs.mkdir(parents=True, exist_ok=True)
    lease = lease_domain(domain_id, namespace=namespace)
    procs = ProcessSet(logs, child_env(lease.domain_id, discovery))
    procs.bag = bag
    procs.namespace = namespace
    launcher = None
    ok = False
    try:
        # the launcher's participant first: discovery then finds every node as it comes up
        stamp = 0 if mode == "lockstep" else time.time_ns()
        launcher = LauncherNode(lease.domain_id, discovery, scenario.q_ref_rad, stamp, namespace)
        _start_processes(procs, processes, scenario, mode, bag, overrides, metadata, python,
                         namespace_arguments(namespace))
        if announce is not None:
            announce(_announcement(procs, processes, lease.domain_id, namespace, overrides,
                                   foxglove_port))
        expected = expected_matches(scenario.controller, mode, layout=layout)
        connect_s = _wait_connected(launcher, procs, expected, scenario.controller,
                                    connect_timeout_s)
        notes = _realtime_scheduling(procs, processes, mode, rt_priority, pin)
        # an on_started hook's own participants join before the loop starts (a participant
        # joining a running graph can stall the plant: Fast DDS discovery)
        prepare = getattr(on_started, "prepare", None)
        if prepare is not None:
            prepare(procs)
        _start_plant(launcher, procs)
        t_run = time.monotonic()
        cpu = CpuMeter({p.name: p.pid for p in procs.procs.values()})
        cpu.sample()
        if on_started is not None:
            on_started(procs)
        _run_until_plant_exits(launcher, procs, cpu, t_run, run_timeout_s)
        wall_s = time.monotonic() - t_run
        plant_status = _plant_final_status(launcher)
        codes = _stop_graph(procs, processes, plant_status)
        ok = True
        plant = procs.procs["plant"]
        codes["plant"] = plant.poll()
        fault = plant_status.get("fault") if plant.poll() == _exit_plant_fault() else None
        return RunResult(str(bag), lease.domain_id, mode, scenario.controller, wall_s,
                         connect_s, codes, str(logs), plant_status, fault, notes, cpu.cores())
    finally:
        procs.stop_all()
        if launcher is not None:
            launcher.close()
        lease.release()
        if ok and own_logs:
            shutil.rmtree(logs, ignore_errors=True)


def _exit_plant_fault() -> int:
    """The plant's exit status after a plant fault (a dead point ...): a run that went through."""
    from ..plant_node import EXIT_PLANT_FAULT

    return EXIT_PLANT_FAULT


def _checked_arguments(mode: str, discovery: str, namespace: str, foxglove_port) -> str:
    """Check the run's arguments; returns the namespace in its normal form."""
    if mode not in MODES:
        raise LaunchError(f"mode must be one of {MODES}, got {mode!r}")
    if discovery not in ("localhost", "subnet", "env"):
        raise LaunchError(f"discovery must be localhost, subnet or env, got {discovery!r}")
    try:
        namespace = topics.validate_namespace(namespace)
    except ValueError as exc:
        raise LaunchError(str(exc)) from None
    if (not isinstance(foxglove_port, int) or isinstance(foxglove_port, bool)
            or not 0 <= foxglove_port <= 65535):
        raise LaunchError(f"foxglove_port must be a TCP port 1..65535 or 0 (no live view), "
                          f"got {foxglove_port!r}")
    return namespace


def _realtime_scenario(scenario, overrides: list[tuple[str, str, Any]]):
    """The scenario as the realtime graph runs it
    (:func:`~flexmpc_ros.sim.closedloop.realtime_graph_scenario`), keeping what the user set
    with ``--param``."""
    from ...sim.closedloop import realtime_graph_scenario

    return realtime_graph_scenario(
        scenario,
        keep_mpc_delay=any(name == "mpc.delay_steps" for _n, name, _v in overrides),
        keep_pid=any(name.startswith("pid.") for _n, name, _v in overrides))


def _fresh_recording_path(bag) -> Path:
    """The recording's absolute path, its directory created and an old recording removed (it
    must not pass for this run's if the recorder fails). Anything else, e.g. a device such as
    /dev/full, is opened for writing as it is."""
    bag = Path(bag).resolve()
    bag.parent.mkdir(parents=True, exist_ok=True)
    if bag.is_dir():
        raise LaunchError(f"recording path {bag} is a directory")
    if bag.is_file() or bag.is_symlink():
        bag.unlink()
    return bag


def _run_metadata(scenario, mode: str, namespace: str,
                  extra: Mapping[str, Any] | None) -> dict:
    """The run's description the recorder stores in the recording."""
    metadata = dict(scenario.describe())
    metadata.update({"mode": mode, "transport": "ros2", "namespace": namespace or "/"})
    if extra:
        metadata.update(extra)
    return metadata


def _warm_up_kernels() -> None:
    """Build the compiled kernels (or load them from numba's cache) here once, so that the
    nodes, started together, load them instead of each compiling its own copy."""
    from ...control.observer import warm_up as warm_observer
    from ...model.kernel import warm_up as warm_plant

    warm_plant()
    warm_observer()


def _start_processes(procs: ProcessSet, processes: Mapping[str, tuple[str, ...]], scenario,
                     mode: str, bag: Path, overrides: list[tuple[str, str, Any]],
                     metadata: dict, python: str, ns_args: list[str]) -> None:
    """Start every process in order, each with a parameter file of the nodes it hosts."""
    for pname, hosted in processes.items():
        sections = {n: node_parameters(scenario, n, mode, str(bag), overrides, metadata)
                    for n in hosted}
        pfile = write_params_file(procs.log_dir / f"{pname}.params.yaml", sections)
        argv = [python, "-m", MODULES[pname], "--ros-args", *ns_args,
                "--params-file", str(pfile)]
        for n, key, value in overrides:
            if n in hosted and key.startswith("qos_overrides."):
                argv += ["-p", f"{key}:={value}"]
        procs.start(pname, argv)


def _announcement(procs: ProcessSet, processes: Mapping[str, tuple[str, ...]], domain_id: int,
                  namespace: str, overrides: list[tuple[str, str, Any]],
                  foxglove_port: int) -> str:
    """One line: the domain id, the discovery range, the namespace, the processes and the
    nodes each hosts, and the live view's address."""
    hosted = "; ".join(f"{p} (pid {procs.procs[p].pid}): {', '.join(n)}"
                       for p, n in processes.items())
    rng = procs.env.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "(default)")
    live = ""
    if foxglove_port:
        host = next((v for n, k, v in overrides
                     if n == "recorder" and k == "foxglove_host"), "127.0.0.1")
        live = f"; live view (Foxglove WebSocket): ws://{host}:{foxglove_port}"
    return (f"ROS_DOMAIN_ID={domain_id} ROS_AUTOMATIC_DISCOVERY_RANGE={rng}; "
            f"namespace {namespace or '/'}; processes: {hosted}{live}")


def _wait_connected(launcher: LauncherNode, procs: ProcessSet,
                    expected: dict[str, dict[str, int]], controller: str,
                    timeout_s: float) -> float:
    """Spin until every node reports the matched endpoints of ``expected`` (and the controller
    has the reference); returns the time it took [s]."""
    t0 = time.monotonic()
    while True:
        launcher.spin(0.05)
        check_alive(procs, "while the graph was connecting")
        missing = missing_matches(launcher.status, expected, controller)
        if not missing:
            return time.monotonic() - t0
        if time.monotonic() - t0 > timeout_s:
            detail = "; ".join(f"{n}: {', '.join(m)}" for n, m in missing.items())
            raise LaunchError(
                f"the graph did not connect within {timeout_s:g} s ({detail}); "
                f"logs in {procs.log_dir}")


def _realtime_scheduling(procs: ProcessSet, processes: Iterable[str], mode: str,
                         rt_priority: int | None, pin: bool) -> list[str]:
    """Realtime mode: SCHED_FIFO priorities and CPU binding; returns the notes of what could
    not be set."""
    rt_problems: list[str] = []
    pin_problems: list[str] = []
    if mode == "realtime" and rt_priority:
        rt_problems = set_realtime_priority(procs, int(rt_priority))
    if mode == "realtime" and pin:
        pin_problems = pin_cpus(procs, cpu_plan(processes, os.sched_getaffinity(0)))
    notes = [f"SCHED_FIFO not set: {rt_problems[0]}"] if rt_problems else []
    if pin_problems:
        notes.append(f"CPU binding not set: {pin_problems[0]}")
    return notes


def _start_plant(launcher: LauncherNode, procs: ProcessSet) -> None:
    """Call the plant's start service."""
    started, message = launcher.call_start(10.0)
    if not started:
        check_alive(procs, "at start")
        raise LaunchError(f"plant did not start: {message}; logs in {procs.log_dir}")


def _run_until_plant_exits(launcher: LauncherNode, procs: ProcessSet, cpu: CpuMeter,
                           t_run: float, run_timeout_s: float) -> None:
    """Spin until the plant exits. A recorder that fails (disk full, write error) does not stop
    the control loop: it is reported now, and after the run; any other node that exits fails
    the run."""
    plant = procs.procs["plant"]
    recorder_failed = False
    while plant.poll() is None:
        launcher.spin(0.1)
        cpu.sample()
        others = [p for p in procs.exited() if p.name not in ("plant", "recorder")]
        if others:
            check_alive(procs, "during the run", only=[p.name for p in others])
        rec = procs.procs.get("recorder")
        if not recorder_failed and rec is not None and rec.poll() is not None:
            recorder_failed = True
            print(f"flexmpc: the recorder exited with status {rec.poll()} during the run "
                  f"(the graph keeps running):\n{rec.stderr_tail()}", file=sys.stderr,
                  flush=True)
        if time.monotonic() - t_run > run_timeout_s:
            raise LaunchError(
                f"plant did not finish within {run_timeout_s:g} s; logs in {procs.log_dir}")
    if plant.poll() not in (0, _exit_plant_fault()):
        raise LaunchError(
            f"plant exited with status {plant.poll()}:\n{plant.stderr_tail()}")


def _plant_final_status(launcher: LauncherNode) -> dict:
    """The plant's last status values (waited for up to 1 s after it exited)."""
    t_wait = time.monotonic()
    while (launcher.status.get("plant", {}).get("values", {}).get("state")
           not in ("finished", "fault") and time.monotonic() - t_wait < 1.0):
        launcher.spin(0.05)
    return dict(launcher.status.get("plant", {}).get("values", {}))


def _stop_graph(procs: ProcessSet, processes: Iterable[str], plant_status: dict
                ) -> dict[str, int | None]:
    """Stop the controllers first, the recorder last (it drains and closes the file); returns
    the exit codes, the plant's 0 after a plant fault. A node that did not exit cleanly fails
    the run (a failed recorder's error carries ``plant_status``)."""
    plant = procs.procs["plant"]
    codes = procs.stop([n for n in processes if n not in ("plant", "recorder")], grace_s=5.0)
    codes.update(procs.stop(["recorder"], grace_s=10.0))
    codes["plant"] = 0 if plant.poll() == _exit_plant_fault() else plant.poll()
    if codes.get("recorder") != 0:
        err = LaunchError(
            f"recorder exited with status {codes.get('recorder')}:\n"
            f"{procs.procs['recorder'].stderr_tail()}")
        err.plant_status = plant_status
        raise err
    bad = {n: c for n, c in codes.items() if c not in (0, None)}
    if bad:
        name = next(iter(bad))
        raise LaunchError(f"{name} exited with status {bad[name]}:\n"
                          f"{procs.procs[name].stderr_tail()}")
    return codes
