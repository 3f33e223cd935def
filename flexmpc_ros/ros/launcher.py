"""Start the flexmpc graph as processes, run one scenario, stop everything, read the recording.

There is no ``ros2 launch`` here, so :func:`run_graph` does its job:

1. **Isolation.** A ROS domain id is leased (given, or the first free one from 1..100): an
   exclusive ``flock`` on ``<tmp>/flexmpc_ros_domains/<id>.lock`` (so two runs on this machine
   never share one) and a probe that no foreign node is visible on it. Every process gets
   ``ROS_DOMAIN_ID`` and ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (``discovery="subnet"``
   leaves the range to the middleware default).
2. **Start.** Each node runs as ``python -m flexmpc_ros.ros.<node>`` in its own process group
   (``start_new_session``; and ``PR_SET_PDEATHSIG``, so a launcher killed with SIGKILL still
   takes them along), with its parameters in a YAML file (``--params-file``). Order: recorder,
   observer and controller (or the PID), plant. All parameters of the scenario go to every node
   that uses them, from one :class:`~flexmpc_ros.sim.closedloop.Scenario`, so the graph runs the
   same blocks as ``flexmpc simulate``.
3. **Connected.** A small launcher node publishes the reference (transient local) and reads
   ``/diagnostics``: every node reports, per topic, how many endpoints its publishers and
   subscriptions have *matched*. The graph is connected when each count equals what the graph
   table (:func:`expected_matches`) says and the controller has the reference. Until then the
   plant does not step: it runs with ``start:=trigger`` and waits for the ``std_srvs/Trigger``
   service ``/plant/start``, which the launcher calls once the graph is connected. A node that
   exits early fails the run with the tail of its stderr; a graph not connected within
   ``connect_timeout_s`` fails it naming the nodes and the endpoints still missing.
4. **Realtime scheduling.** In realtime mode, once connected, every thread of the node
   processes can be given a SCHED_FIFO priority (``rt_priority``: plant +2, observer/controller
   +1, recorder +0; ``flexmpc run`` does so by default where permitted), as a realtime
   deployment would; on this shared 2-core machine that is what keeps the 1 kHz loop on time.
5. **Run and stop.** The plant exits by itself after the scenario's duration (status 0); then
   observer/controller/PID get SIGINT, the recorder last (it drains its queues and closes the
   file). Each process that does not exit within its grace time gets SIGTERM, then SIGKILL. Every
   process started is stopped on every path (``try/finally``).
6. **Metrics** come from the recording (:func:`flexmpc_ros.analysis.runs.run_metrics`).
"""
from __future__ import annotations

import contextlib
import dataclasses
import errno
import fcntl
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ..recording import topics as T
from . import params as P
from .common import MODES
from .procstat import CpuMeter

NODES = ("plant", "observer", "controller", "pid", "recorder")
MODULES = {n: f"flexmpc_ros.ros.{n}_node" for n in NODES}
#: the process that hosts the observer and the MPC nodes in the composed layout
COMPOSED = "observer_controller"
MODULES[COMPOSED] = "flexmpc_ros.ros.composed"
#: how the MPC graph's nodes map onto processes: one process per node, or the observer and
#: the controller composed in one (the default: one process and one middleware hop fewer)
LAYOUTS = ("composed", "processes")


class LaunchError(RuntimeError):
    """The graph could not be started, connected, run or stopped as it should.

    ``plant_status``: the plant's last status values when the run itself went through (a
    recorder that failed during the run: the control loop ran to its end without it)."""

    plant_status: dict | None = None


# ---------------------------------------------------------------------- domain lease
class DomainLease:
    """An exclusively held ROS domain id (file lock), released by :meth:`release`."""

    def __init__(self, domain_id: int, fd: int | None):
        self.domain_id = domain_id
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(self._fd, fcntl.LOCK_UN)
                os.close(self._fd)
            self._fd = None

    def __enter__(self) -> DomainLease:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _lock_dir() -> Path:
    d = Path(tempfile.gettempdir()) / "flexmpc_ros_domains"
    d.mkdir(parents=True, exist_ok=True)
    return d


def _lock_name(domain_id: int, namespace: str = "") -> str:
    """``<id>.lock`` for a whole domain, ``<id>_rig2.lock`` for namespace ``/rig2`` in it."""
    return f"{domain_id}{namespace.replace('/', '_')}.lock"


def _try_lock(domain_id: int, namespace: str = "") -> int | None:
    fd = os.open(_lock_dir() / _lock_name(domain_id, namespace), os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        os.close(fd)
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return None
        raise
    return fd


def lease_domain(domain_id: int | None = None, candidates: Iterable[int] = range(1, 101),
                 probe_s: float = 0.3, namespace: str = "") -> DomainLease:
    """Lease a domain id: the given one (locked, no probe), or the first free candidate.

    A candidate is free when its lock file can be locked and, with the lock held, no node is
    seen on it within ``probe_s`` (localhost discovery). A given id with a ``namespace`` locks
    only that namespace of the domain: graphs in other namespaces share the domain without
    crossing (their topics, clock and statuses are all under their namespace), so two
    ``flexmpc run --domain-id N --namespace ...`` of different namespaces run side by side.

    Raises
    ------
    LaunchError
        If the given id is out of range or in use by another run, or no candidate is free.
    """
    if domain_id is not None:
        if not (isinstance(domain_id, int) and 0 <= domain_id <= 232):
            raise LaunchError(f"domain id must be an integer in 0..232, got {domain_id!r}")
        fd = _try_lock(domain_id, namespace)
        if fd is None:
            where = f"namespace {namespace} of domain id" if namespace else "domain id"
            raise LaunchError(f"{where} {domain_id} is in use by another flexmpc run")
        return DomainLease(domain_id, fd)
    own = os.environ.get("ROS_DOMAIN_ID", "0")
    for cand in candidates:
        if str(cand) == own:
            continue
        fd = _try_lock(cand)
        if fd is None:
            continue
        if probe_s > 0 and _nodes_visible(cand, probe_s):
            os.close(fd)
            continue
        return DomainLease(cand, fd)
    raise LaunchError("no free ROS domain id found (all of 1..100 are in use)")


def _nodes_visible(domain_id: int, probe_s: float) -> bool:
    import rclpy

    with _discovery_env("localhost"):
        ctx = rclpy.Context()
        rclpy.init(context=ctx, domain_id=domain_id,
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node("flexmpc_domain_probe", context=ctx,
                                 enable_rosout=False, start_parameter_services=False)
        try:
            deadline = time.monotonic() + probe_s
            while time.monotonic() < deadline:
                others = [n for n, _ in node.get_node_names_and_namespaces()
                          if n != "flexmpc_domain_probe"]
                if others:
                    return True
                time.sleep(0.05)
            return False
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


_ENV_LOCK = threading.Lock()


#: Fast DDS participant defaults shipped with the package (faster announcements, 4 s lease)
FASTDDS_PROFILE = Path(__file__).with_name("fastdds_profile.xml")
_PROFILE_KEYS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def _profile_env(env) -> None:
    """Name the package's Fast DDS profile in ``env`` unless the user named one of their own."""
    if not any(env.get(k) for k in _PROFILE_KEYS):
        env[_PROFILE_KEYS[0]] = str(FASTDDS_PROFILE)


@contextlib.contextmanager
def _discovery_env(discovery: str):
    """rcl reads the discovery range from the environment at init: set it for this process
    (under a lock, so that runs started from several threads do not undo each other's).
    Fast DDS reads its profile file once per process, at the first participant: the package's
    profile stays named for the rest of this process."""
    key = "ROS_AUTOMATIC_DISCOVERY_RANGE"
    with _ENV_LOCK:
        _profile_env(os.environ)
        old = os.environ.get(key)
        if discovery == "localhost":
            os.environ[key] = "LOCALHOST"
        elif discovery == "subnet":
            os.environ[key] = "SUBNET"
        try:
            yield
        finally:
            if old is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = old


def child_env(domain_id: int, discovery: str = "localhost") -> dict[str, str]:
    """Environment of a node process: this one plus the domain id and the discovery range."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id)
    if discovery == "localhost":
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    elif discovery == "subnet":
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
    _profile_env(env)
    env["PYTHONUNBUFFERED"] = "1"
    env.setdefault("RCUTILS_COLORIZED_OUTPUT", "0")
    return env


def namespace_arguments(namespace: str) -> list[str]:
    """ROS arguments (after ``--ros-args``) that put a node into ``namespace``, with the
    graph's own simulated time and statuses: ``-r __ns:=NS`` moves the flexmpc topics (they
    are relative), and ``/clock`` and ``/diagnostics``, global by ROS convention, are remapped
    to ``NS/clock`` and ``NS/diagnostics``. Two lockstep graphs in one domain each need their
    own clock, and a graph's launcher judges the graph from its nodes' statuses only. Empty
    for the root namespace.
    """
    ns = T.validate_namespace(namespace)
    if not ns:
        return []
    out = ["-r", f"__ns:={ns}"]
    for topic in T.GLOBAL_TOPICS:
        out += ["-r", f"{topic}:={T.namespaced(topic, ns)}"]
    return out


# ---------------------------------------------------------------------- processes
def _set_pdeathsig() -> None:  # pragma: no cover - runs in the child between fork and exec
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - best effort (not Linux)
        pass


@dataclass
class NodeProcess:
    """One started node process and its log files."""

    name: str
    argv: list[str]
    popen: subprocess.Popen
    stdout_path: Path
    stderr_path: Path

    @property
    def pid(self) -> int:
        return self.popen.pid

    def poll(self) -> int | None:
        return self.popen.poll()

    def stderr_tail(self, lines: int = 15) -> str:
        try:
            text = self.stderr_path.read_text(errors="replace")
        except OSError:
            return ""
        out = [ln for ln in text.splitlines() if ln.strip()]
        return "\n".join(out[-lines:])


class ProcessSet:
    """Node processes started by one run; :meth:`stop_all` ends every one of them.

    Each process leads its own process group; stopping sends SIGINT to the group, then SIGTERM
    after ``grace_s``, then SIGKILL after as long again.
    """

    def __init__(self, log_dir: Path, env: Mapping[str, str]):
        self.log_dir = Path(log_dir)
        self.env = dict(env)
        self.procs: dict[str, NodeProcess] = {}
        self.bag: Path | None = None  # the recording the recorder writes (run_graph)
        self.namespace = ""           # the graph's ROS namespace (run_graph)

    def start(self, name: str, argv: list[str]) -> NodeProcess:
        out = self.log_dir / f"{name}.stdout.log"
        err = self.log_dir / f"{name}.stderr.log"
        with open(out, "wb") as fo, open(err, "wb") as fe:
            popen = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=fo, stderr=fe, env=self.env,
                start_new_session=True, preexec_fn=_set_pdeathsig,
            )
        proc = NodeProcess(name, argv, popen, out, err)
        self.procs[name] = proc
        return proc

    def exited(self) -> list[NodeProcess]:
        return [p for p in self.procs.values() if p.poll() is not None]

    @staticmethod
    def _signal(proc: NodeProcess, sig: int) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)

    def stop(self, names: Iterable[str], grace_s: float = 5.0) -> dict[str, int]:
        """SIGINT the named processes together, escalate for those still running."""
        procs = [self.procs[n] for n in names if n in self.procs]
        for p in procs:
            if p.poll() is None:
                self._signal(p, signal.SIGINT)
        for sig in (signal.SIGTERM, signal.SIGKILL, None):
            deadline = time.monotonic() + grace_s
            while time.monotonic() < deadline and any(p.poll() is None for p in procs):
                time.sleep(0.02)
            alive = [p for p in procs if p.poll() is None]
            if not alive or sig is None:
                break
            for p in alive:
                self._signal(p, sig)
        for p in procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.popen.wait(timeout=1.0)
        return {p.name: p.poll() for p in procs}

    def stop_all(self, grace_s: float = 3.0) -> None:
        self.stop(list(self.procs), grace_s)


# ---------------------------------------------------------------------- parameters
def yaml_value(v: Any) -> str:
    """A Python value as a YAML scalar that rcl parses back to the same type and value."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return ".nan"
        if math.isinf(v):
            return ".inf" if v > 0 else "-.inf"
        text = repr(v)
        mantissa, e, exponent = text.partition("e")
        # YAML 1.1 (PyYAML, rclpy's parameter_dict_from_yaml_file) reads 1e-05 as a string:
        # its floats have a dot in the mantissa
        return f"{mantissa}.0e{exponent}" if e and "." not in mantissa else text
    if isinstance(v, str):
        return json.dumps(v)
    raise TypeError(f"cannot write a parameter of type {type(v).__name__}")


def write_params_file(path: Path, sections: Mapping[str, Mapping[str, Any]]) -> Path:
    """A ``--params-file`` with one section per node name (any namespace: ``/**/<node>``)."""
    lines = []
    for node, values in sections.items():
        lines += [f"/**/{node}:", "  ros__parameters:"]
        for k, v in values.items():
            lines.append(f"    {k}: {yaml_value(v)}")
    path.write_text("\n".join(lines) + "\n")
    return path


def _node_config_class(node: str):
    if node == "plant":
        from .plant_node import PlantNodeConfig
        return PlantNodeConfig
    if node == "observer":
        from .observer_node import ObserverNodeConfig
        return ObserverNodeConfig
    if node in ("controller", "pid"):
        from .controller_node import ControllerNodeConfig
        return ControllerNodeConfig
    from .recorder_node import RecorderConfig
    return RecorderConfig


def declared_parameters(node: str) -> dict[str, str]:
    """``{parameter: kind}`` a node declares (operational and scenario parameters)."""
    from ..control.mpc import MpcConfig
    from ..control.observer import ObserverConfig
    from ..control.pid import PidConfig
    from ..params import PlantParams
    from ..sim.closedloop import Scenario

    if node not in NODES:
        raise LaunchError(f"unknown node {node!r}; the nodes are {NODES}")
    out = dict(P.field_kinds(_node_config_class(node)))
    if node == "recorder":
        return out
    defaults = Scenario()
    out.update({n: P.value_kind(getattr(defaults, n)) for n in P.NODE_SCALARS[node]})
    groups = {"model": PlantParams, "perturb": P.Perturbations, "observer": ObserverConfig,
              "mpc": MpcConfig, "pid": PidConfig}
    for g in P.NODE_GROUPS[node]:
        out.update({f"{g}.{k}": v for k, v in P.field_kinds(groups[g]).items()})
    return out


def _parse_value(kind: str, text: str):
    t = text.strip()
    if kind == "bool":
        low = t.lower()
        if low in ("true", "1", "yes", "on"):
            return True
        if low in ("false", "0", "no", "off"):
            return False
        raise ValueError(f"expected true or false, got {text!r}")
    if kind == "int":
        try:
            return int(t)
        except ValueError:
            raise ValueError(f"expected an integer, got {text!r}") from None
    if kind == "float":
        try:
            return float(t)
        except ValueError:
            raise ValueError(f"expected a number, got {text!r}") from None
    return t


def parse_param_overrides(items: Iterable[str], controller: str) -> list[tuple[str, str, Any]]:
    """Parse ``NODE:NAME=VALUE`` items into ``(node, name, value)`` with the declared type.

    Raises
    ------
    ValueError
        With a one-line message naming what was expected.
    """
    allowed = {"plant", "recorder"} | ({"observer", "controller"} if controller == "mpc"
                                       else {"pid"})
    out = []
    for item in items or ():
        node, sep, rest = item.partition(":")
        name, sep2, value = rest.partition("=")
        if not sep or not sep2 or not name:
            raise ValueError(f"--param expects NODE:NAME=VALUE, got {item!r}")
        node, name = node.strip(), name.strip()
        if node not in allowed:
            raise ValueError(
                f"--param {item!r}: node must be one of {sorted(allowed)} for --controller "
                f"{controller}")
        kinds = declared_parameters(node)
        if name.startswith("qos_overrides."):
            out.append((node, name, value.strip()))
            continue
        if name not in kinds:
            raise ValueError(f"--param {item!r}: {node} has no parameter {name!r}")
        try:
            out.append((node, name, _parse_value(kinds[name], value)))
        except ValueError as exc:
            raise ValueError(f"--param {item!r}: {exc}") from None
    return out


def _is_scenario_param(name: str) -> bool:
    return name in P.SCENARIO_DOCS or name.split(".", 1)[0] in (
        "model", "perturb", "observer", "mpc", "pid")


def apply_scenario_overrides(scenario, overrides: Iterable[tuple[str, str, Any]]):
    """The scenario with the scenario-level ``--param`` values applied (all nodes see them)."""
    from ..sim import closedloop

    for _node, name, value in overrides:
        if not _is_scenario_param(name):
            continue
        group, _, fname = name.partition(".")
        try:
            if not fname:
                scenario = replace(scenario, **{group: value})
            elif group == "model":
                scenario = replace(scenario, model=replace(scenario.model, **{fname: value}))
            elif group == "perturb":
                factors = dict(scenario.perturb)
                factors[fname] = value
                scenario = replace(scenario, perturb=tuple(
                    (k, float(v)) for k, v in factors.items() if v != 1.0))
            elif group == "observer":
                scenario = replace(scenario, observer=replace(
                    scenario.observer_config(), **{fname: value}))
            elif group == "mpc":
                base = scenario.mpc or closedloop.default_mpc_config(scenario.control_dt_s)
                scenario = replace(scenario, mpc=replace(base, **{fname: value}))
            elif group == "pid":
                base = scenario.pid or closedloop.default_pid_config()
                scenario = replace(scenario, pid=replace(base, **{fname: value}))
        except (ValueError, TypeError) as exc:
            raise ValueError(f"--param {name}={value!r}: {exc}") from None
    return scenario


# ---------------------------------------------------------------------- the graph
def graph_nodes(controller: str) -> tuple[str, ...]:
    """Nodes of a run, in start order."""
    if controller == "mpc":
        return ("recorder", "observer", "controller", "plant")
    if controller == "pid":
        return ("recorder", "pid", "plant")
    raise LaunchError(f"controller must be 'mpc' or 'pid', got {controller!r}")


def graph_processes(controller: str, layout: str = "composed") -> dict[str, tuple[str, ...]]:
    """Processes of a run in start order, each with the nodes it hosts."""
    if layout not in LAYOUTS:
        raise LaunchError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    nodes = graph_nodes(controller)
    if controller == "mpc" and layout == "composed":
        return {"recorder": ("recorder",), COMPOSED: ("observer", "controller"),
                "plant": ("plant",)}
    return {n: (n,) for n in nodes}


def expected_matches(controller: str, mode: str, topics: Iterable[str] | None = None,
                     layout: str = "processes"):
    """Matched-endpoint counts each node must report before the plant may start.

    Returns
    -------
    dict
        ``{node: {"pub <topic>": n, "sub <topic>": m}}`` for the endpoints the nodes report
        (``/diagnostics`` and the ``/clock`` subscriptions of ``use_sim_time`` are counted as
        peers only). ``n`` is the number of subscriptions of that topic in the graph (the
        launcher's included), ``m`` the number of publishers.
    """
    recorded = set(T.TOPIC_TYPES if topics is None else topics)
    sim = mode == "lockstep"
    ctrl = "controller" if controller == "mpc" else "pid"
    # composed: the observer and the controller hand estimates and commands over in-process
    local = controller == "mpc" and layout == "composed"
    pubs: dict[str, list[str]] = {
        T.MEASUREMENT: ["plant"], T.PLANT_STATE: ["plant"],
        T.TORQUE_COMMAND: [ctrl], T.REFERENCE: ["launcher"],
        T.STATE_ESTIMATE: ["observer"] if controller == "mpc" else [],
        T.CLOCK: ["plant"] if sim else [],
    }
    subs: dict[str, list[str]] = {
        T.MEASUREMENT: ["observer"] if controller == "mpc" else ["pid"],
        T.PLANT_STATE: [],
        T.TORQUE_COMMAND: ["plant"] + (["observer"] if controller == "mpc" and not local
                                       else []),
        T.REFERENCE: [ctrl],
        T.STATE_ESTIMATE: ["controller"] if controller == "mpc" and not local else [],
        T.CLOCK: ([n for n in graph_nodes(controller) if n != "plant"] if sim else []),
    }
    for t in recorded:
        subs.setdefault(t, []).append("recorder")
    out: dict[str, dict[str, int]] = {n: {} for n in graph_nodes(controller)}
    reported_pub = {
        "plant": [T.MEASUREMENT, T.PLANT_STATE] + ([T.CLOCK] if sim else []),
        "observer": [T.STATE_ESTIMATE], "controller": [T.TORQUE_COMMAND],
        "pid": [T.TORQUE_COMMAND], "recorder": [],
    }
    reported_sub = {
        "plant": [T.TORQUE_COMMAND],
        "observer": [T.MEASUREMENT] + ([] if local else [T.TORQUE_COMMAND]),
        "controller": ([] if local else [T.STATE_ESTIMATE]) + [T.REFERENCE],
        "pid": [T.MEASUREMENT, T.REFERENCE], "recorder": sorted(recorded),
    }
    for node in out:
        for t in reported_pub[node]:
            out[node][f"pub {t}"] = len(subs.get(t, []))
        for t in reported_sub[node]:
            out[node][f"sub {t}"] = len(pubs.get(t, [])) + (
                len(graph_nodes(controller)) if t == T.DIAGNOSTICS else 0)
    return out


def node_parameters(scenario, node: str, mode: str, bag: str | None = None,
                    overrides: Iterable[tuple[str, str, Any]] = (),
                    run_metadata: dict | None = None) -> dict[str, Any]:
    """All parameters of one node for a run (scenario values, mode, start trigger, overrides)."""
    values: dict[str, Any] = {}
    if node == "recorder":
        values["path"] = str(bag)
        if run_metadata is not None:
            values["run_metadata"] = json.dumps(run_metadata, sort_keys=True, default=float)
    else:
        values["mode"] = mode
        values.update(P.scenario_parameter_values(scenario, node))
    if node == "plant":
        values["start"] = "trigger"
    if node == "observer" and mode == "realtime":
        values["input_delay_steps"] = 1
    if node != "plant":
        values["use_sim_time"] = mode == "lockstep"
    for n, name, value in overrides:
        if n == node and not _is_scenario_param(name):
            values[name] = value
    return values


# ---------------------------------------------------------------------- launcher node
class _Launcher:
    """The launcher's own node: reference publisher, diagnostics reader, start client."""

    def __init__(self, domain_id: int, discovery: str, q_ref_rad: float, stamp_ns: int,
                 namespace: str = ""):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.experimental import EventsExecutor
        from sensor_msgs.msg import JointState
        from std_srvs.srv import Trigger

        from .common import qos

        self.rclpy = rclpy
        with _discovery_env(discovery):
            self.ctx = rclpy.Context()
            rclpy.init(context=self.ctx, domain_id=domain_id,
                       signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
        args = namespace_arguments(namespace)
        self.node = rclpy.create_node("flexmpc_launcher", context=self.ctx,
                                      start_parameter_services=False,
                                      cli_args=["--ros-args", *args] if args else None)
        self.executor = EventsExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.status: dict[str, dict] = {}
        self.node.create_subscription(DiagnosticArray, T.node_topic(T.DIAGNOSTICS), self._on_diag,
                                      qos(T.DIAGNOSTICS, depth=100))
        self.ref_pub = self.node.create_publisher(JointState, T.node_topic(T.REFERENCE),
                                                  qos(T.REFERENCE))
        msg = JointState()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(int(stamp_ns), 1_000_000_000)
        msg.name = list(T.COMMAND_NAMES)
        msg.position = [float(q_ref_rad)]
        self.ref_pub.publish(msg)
        # relative: the plant's ~/start in the launcher's namespace
        self.start_client = self.node.create_client(Trigger, "plant/start")
        self.start_service = self.node.resolve_service_name("plant/start")
        self.Trigger = Trigger

    def _on_diag(self, msg) -> None:
        for st in msg.status:
            level = st.level[0] if isinstance(st.level, (bytes, bytearray)) else int(st.level)
            self.status[st.name.split("/")[-1].split(":")[0]] = {
                "level": level, "message": st.message,
                "values": {kv.key: kv.value for kv in st.values},
            }

    def spin(self, duration_s: float) -> None:
        deadline = time.monotonic() + duration_s
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return
            self.executor.spin_once(timeout_sec=min(left, 0.05))

    def call_start(self, timeout_s: float) -> tuple[bool, str]:
        deadline = time.monotonic() + timeout_s
        while not self.start_client.service_is_ready():
            if time.monotonic() > deadline:
                return False, f"the service {self.start_service} did not appear"
            self.spin(0.05)
        fut = self.start_client.call_async(self.Trigger.Request())
        while not fut.done():
            if time.monotonic() > deadline:
                return False, f"no answer from {self.start_service}"
            self.spin(0.02)
        res = fut.result()
        return bool(res.success), res.message

    def close(self) -> None:
        # the executor holds the node: without shutting it down the participant (and the
        # reference publisher) outlive the context and later runs on this domain see them
        with contextlib.suppress(Exception):
            self.executor.remove_node(self.node)
        with contextlib.suppress(Exception):
            self.executor.shutdown()
        with contextlib.suppress(Exception):
            self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.ctx)


def _missing(status: dict[str, dict], expected: dict[str, dict[str, int]], controller: str,
             ) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for node, want in expected.items():
        st = status.get(node)
        if st is None:
            out[node] = ["no /diagnostics status yet"]
            continue
        vals = st["values"]
        miss = []
        for key, n in want.items():
            got = vals.get(f"matched {key}")
            if got is None or int(got) != n:
                miss.append(f"{key}: matched {got}, expected {n}")
        if node in ("controller", "pid") and vals.get("has_reference") != "true":
            miss.append("no reference received")
        if miss:
            out[node] = miss
    return out


# ---------------------------------------------------------------------- run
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
    """Start the graph for ``scenario``, run it to the end, stop it; see the module docstring.

    Parameters
    ----------
    scenario : Scenario
        ``controller`` must be ``"mpc"`` or ``"pid"``.
    mode : {"lockstep", "realtime"}
    bag : path
        Recording to write.
    overrides : list of (node, name, value)
        From :func:`parse_param_overrides`; scenario-level ones must already be applied to
        ``scenario`` (:func:`apply_scenario_overrides`), operational ones go to their node.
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
        MPC graph: the observer and the controller in one process (:mod:`.composed`) or each
        in its own. Default: what ``on_started`` asks for in its ``layout`` attribute (the
        fault injector kills and stops one of them: ``processes``), else ``composed``.
    pin : bool
        Realtime mode: bind each process to a CPU (:func:`cpu_plan`), where the machine has
        two or more.
    announce : callable, optional
        ``announce(text)`` once the processes are started: the domain id and the nodes, so
        that a user can attach ``ros2 topic echo`` to the running graph.
    namespace : str
        ROS namespace of the graph (``/rig2``; default the root): every node and topic, its
        ``/clock`` and ``/diagnostics`` too, are under it (:func:`namespace_arguments`); the
        recording holds the names as they were on the graph, and the reader gives the
        analysis the names without the namespace. With ``domain_id`` given, only that
        namespace of the domain is leased, so graphs of other namespaces can share it.
    foxglove_port : int
        Serve the graph's topics live over the Foxglove WebSocket protocol on this port (the
        recorder does: :mod:`.liveview`); 0: no live view.

    Returns
    -------
    RunResult

    Raises
    ------
    LaunchError
        With a message naming the node and its stderr tail, or what did not connect.
    """
    if mode not in MODES:
        raise LaunchError(f"mode must be one of {MODES}, got {mode!r}")
    if discovery not in ("localhost", "subnet", "env"):
        raise LaunchError(f"discovery must be localhost, subnet or env, got {discovery!r}")
    try:
        namespace = T.validate_namespace(namespace)
    except ValueError as exc:
        raise LaunchError(str(exc)) from None
    ns_args = namespace_arguments(namespace)
    overrides = list(overrides)
    if (not isinstance(foxglove_port, int) or isinstance(foxglove_port, bool)
            or not 0 <= foxglove_port <= 65535):
        raise LaunchError(f"foxglove_port must be a TCP port 1..65535 or 0 (no live view), "
                          f"got {foxglove_port!r}")
    if foxglove_port:
        overrides.append(("recorder", "foxglove_port", foxglove_port))
    if layout is None:
        layout = getattr(on_started, "layout", "composed")
    processes = graph_processes(scenario.controller, layout)
    if mode == "realtime" and scenario.controller == "mpc" and not any(
            name == "mpc.delay_steps" for _n, name, _v in overrides):
        # the realtime plant applies a command from its next tick: let the MPC know
        scenario = replace(scenario, mpc=replace(
            scenario.mpc or scenario.mpc_config(), delay_steps=1))
    if mode == "realtime" and scenario.controller == "pid" and scenario.pid is None and not any(
            name.startswith("pid.") for _n, name, _v in overrides):
        # the default PID is unstable with that delay: the delay-robust tuning
        from ..sim.closedloop import realtime_pid_config
        scenario = replace(scenario, pid=realtime_pid_config())
    bag = Path(bag).resolve()
    bag.parent.mkdir(parents=True, exist_ok=True)
    if bag.is_dir():
        raise LaunchError(f"recording path {bag} is a directory")
    if bag.is_file() or bag.is_symlink():
        bag.unlink()  # an old recording must not pass for this run's if the recorder fails
    # (anything else, e.g. a device such as /dev/full, is opened for writing as it is)
    metadata = dict(scenario.describe())
    metadata.update({"mode": mode, "transport": "ros2", "namespace": namespace or "/"})
    if extra_metadata:
        metadata.update(extra_metadata)
    if run_timeout_s is None:
        run_timeout_s = 60.0 + scenario.duration_s * (2.0 if mode == "realtime" else 20.0)

    # compiled kernels: built (or loaded from numba's cache) here once, so that the nodes,
    # started together, load them instead of each compiling its own copy
    from ..control.observer import warm_up as warm_observer
    from ..model.kernel import warm_up as warm_plant

    warm_plant()
    warm_observer()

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
        launcher = _Launcher(lease.domain_id, discovery, scenario.q_ref_rad, stamp, namespace)
        for pname, hosted in processes.items():
            sections = {n: node_parameters(scenario, n, mode, str(bag), overrides, metadata)
                        for n in hosted}
            pfile = write_params_file(logs / f"{pname}.params.yaml", sections)
            argv = [python, "-m", MODULES[pname], "--ros-args", *ns_args,
                    "--params-file", str(pfile)]
            for n, key, value in overrides:
                if n in hosted and key.startswith("qos_overrides."):
                    argv += ["-p", f"{key}:={value}"]
            procs.start(pname, argv)

        if announce is not None:
            hosted = "; ".join(f"{p} (pid {procs.procs[p].pid}): {', '.join(n)}"
                               for p, n in processes.items())
            rng = procs.env.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "(default)")
            live = ""
            if foxglove_port:
                host = next((v for n, k, v in overrides
                             if n == "recorder" and k == "foxglove_host"), "127.0.0.1")
                live = f"; live view (Foxglove WebSocket): ws://{host}:{foxglove_port}"
            announce(f"ROS_DOMAIN_ID={lease.domain_id} ROS_AUTOMATIC_DISCOVERY_RANGE={rng}; "
                     f"namespace {namespace or '/'}; processes: {hosted}{live}")

        # ---- wait until connected
        expected = expected_matches(scenario.controller, mode, layout=layout)
        t0 = time.monotonic()
        while True:
            launcher.spin(0.05)
            _check_alive(procs, "while the graph was connecting")
            missing = _missing(launcher.status, expected, scenario.controller)
            if not missing:
                break
            if time.monotonic() - t0 > connect_timeout_s:
                detail = "; ".join(f"{n}: {', '.join(m)}" for n, m in missing.items())
                raise LaunchError(
                    f"the graph did not connect within {connect_timeout_s:g} s ({detail}); "
                    f"logs in {logs}")
        connect_s = time.monotonic() - t0
        rt_problems: list[str] = []
        pin_problems: list[str] = []
        if mode == "realtime" and rt_priority:
            rt_problems = set_realtime_priority(procs, int(rt_priority))
        if mode == "realtime" and pin:
            pin_problems = pin_cpus(procs, cpu_plan(processes, os.sched_getaffinity(0)))
        # an on_started hook's own participants join before the loop starts: a participant
        # joining a running graph stalled the plant up to 0.34 s (Fast DDS discovery)
        prepare = getattr(on_started, "prepare", None)
        if prepare is not None:
            prepare(procs)
        started, message = launcher.call_start(10.0)
        if not started:
            _check_alive(procs, "at start")
            raise LaunchError(f"plant did not start: {message}; logs in {logs}")
        t_run = time.monotonic()
        cpu = CpuMeter({p.name: p.pid for p in procs.procs.values()})
        cpu.sample()
        if on_started is not None:
            on_started(procs)

        # ---- run until the plant exits. A recorder that fails (disk full, write error) does
        # not stop the control loop: it is reported after the run
        plant = procs.procs["plant"]
        recorder_failed = False
        while plant.poll() is None:
            launcher.spin(0.1)
            cpu.sample()
            others = [p for p in procs.exited() if p.name not in ("plant", "recorder")]
            if others:
                _check_alive(procs, "during the run", only=[p.name for p in others])
            rec = procs.procs.get("recorder")
            if not recorder_failed and rec is not None and rec.poll() is not None:
                recorder_failed = True
                print(f"flexmpc: the recorder exited with status {rec.poll()} during the run "
                      f"(the graph keeps running):\n{rec.stderr_tail()}", file=sys.stderr,
                      flush=True)
            if time.monotonic() - t_run > run_timeout_s:
                raise LaunchError(
                    f"plant did not finish within {run_timeout_s:g} s; logs in {logs}")
        wall_s = time.monotonic() - t_run
        from .plant_node import EXIT_PLANT_FAULT

        if plant.poll() not in (0, EXIT_PLANT_FAULT):
            raise LaunchError(
                f"plant exited with status {plant.poll()}:\n{plant.stderr_tail()}")
        t_wait = time.monotonic()
        while (launcher.status.get("plant", {}).get("values", {}).get("state")
               not in ("finished", "fault") and time.monotonic() - t_wait < 1.0):
            launcher.spin(0.05)  # the plant's last status
        plant_status = dict(launcher.status.get("plant", {}).get("values", {}))

        # ---- stop: controllers first, the recorder last (it drains and closes the file)
        codes = procs.stop([n for n in processes if n not in ("plant", "recorder")], grace_s=5.0)
        codes.update(procs.stop(["recorder"], grace_s=10.0))
        codes["plant"] = 0 if plant.poll() == EXIT_PLANT_FAULT else plant.poll()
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
        ok = True
        codes["plant"] = plant.poll()
        notes = [f"SCHED_FIFO not set: {rt_problems[0]}"] if rt_problems else []
        if pin_problems:
            notes.append(f"CPU binding not set: {pin_problems[0]}")
        return RunResult(str(bag), lease.domain_id, mode, scenario.controller, wall_s,
                         connect_s, codes, str(logs), plant_status,
                         plant_status.get("fault") if plant.poll() == EXIT_PLANT_FAULT else None,
                         notes, cpu.cores())
    finally:
        procs.stop_all()
        if launcher is not None:
            launcher.close()
        lease.release()
        if ok and own_logs:
            import shutil

            shutil.rmtree(logs, ignore_errors=True)


#: SCHED_FIFO priority offsets above ``rt_priority`` per node (the control path first).
RT_OFFSETS = {"plant": 2, "controller": 1, "observer": 1, COMPOSED: 1, "pid": 1, "recorder": 0}


def _for_each_thread(procs: ProcessSet, settings: Mapping[str, Any], apply) -> list[str]:
    """``apply(tid, value)`` on every thread of each process named in ``settings``; returns the
    problems (the first one per process)."""
    problems = []
    for name, value in settings.items():
        p = procs.procs.get(name)
        if p is None:
            continue
        try:
            tids = [int(t) for t in os.listdir(f"/proc/{p.pid}/task")]
        except OSError as exc:
            problems.append(f"{name}: {exc}")
            continue
        for tid in tids:
            try:
                apply(tid, value)
            except (OSError, AttributeError) as exc:
                problems.append(f"{name}: {exc}")
                break
    return problems


def set_realtime_priority(procs: ProcessSet, base: int) -> list[str]:
    """Give every thread of the node processes a SCHED_FIFO priority (``base`` + offset).

    Returns the problems (empty when all succeeded); needs CAP_SYS_NICE (root). The kernel's
    RT throttling (``sched_rt_runtime_us``) still leaves the rest of the machine its share.
    """
    return _for_each_thread(
        procs, {name: base + RT_OFFSETS.get(name, 0) for name in procs.procs},
        lambda tid, prio: os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(prio)))


def cpu_plan(process_names: Iterable[str], cpus: Iterable[int]) -> dict[str, int]:
    """Which CPU each realtime process runs on: the plant on one, the controller side on
    another, the recorder on a third if there is one, else beside the plant (whose priority is
    higher, so the recorder takes what the plant leaves). Empty with fewer than two CPUs."""
    cpus = sorted(cpus)
    if len(cpus) < 2:
        return {}
    plan = {}
    for name in process_names:
        if name == "plant":
            plan[name] = cpus[0]
        elif name == "recorder":
            plan[name] = cpus[2] if len(cpus) > 2 else cpus[0]
        else:                                   # observer, controller, pid, composed
            plan[name] = cpus[1]
    return plan


def pin_cpus(procs: ProcessSet, plan: Mapping[str, int]) -> list[str]:
    """Bind every thread of each planned process to its CPU; returns the problems.

    Each process then keeps its caches and the plant and the controller never wait for each
    other's core: less CPU per period and a shorter latency tail (docs/design.md, "The realtime
    budget")."""
    return _for_each_thread(procs, plan, lambda tid, cpu: os.sched_setaffinity(tid, {cpu}))


def _check_alive(procs: ProcessSet, when: str, only: list[str] | None = None) -> None:
    for p in procs.exited():
        if only is not None and p.name not in only:
            continue
        tail = p.stderr_tail()
        raise LaunchError(
            f"{p.name} exited with status {p.poll()} {when}"
            + (f":\n{tail}" if tail else f" (no output; logs in {procs.log_dir})"))


def scenario_dict(scenario) -> dict:
    """JSON-friendly description of a scenario (the run's metadata)."""
    return dataclasses.asdict(scenario)
