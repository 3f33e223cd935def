"""The graph of a run: which nodes, how they map onto processes, the endpoints each must
have matched before the plant starts, and the parameters of each node."""
from __future__ import annotations

import json
from collections.abc import Iterable
from typing import Any

from ...recording import topics
from .. import params as ros_params
from .errors import LaunchError

NODES = ("plant", "observer", "controller", "pid", "recorder")
MODULES = {n: f"flexmpc_ros.ros.{n}_node" for n in NODES}
#: the process that hosts the observer and the MPC nodes in the composed layout
COMPOSED = "observer_controller"
MODULES[COMPOSED] = "flexmpc_ros.ros.composed"
#: how the MPC graph's nodes map onto processes: one process per node, or the observer and
#: the controller composed in one (the default: one process and one middleware hop fewer)
LAYOUTS = ("composed", "processes")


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


def expected_matches(controller: str, mode: str, recorded: Iterable[str] | None = None,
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
    recorded = set(topics.TOPIC_TYPES if recorded is None else recorded)
    sim = mode == "lockstep"
    ctrl = "controller" if controller == "mpc" else "pid"
    # composed: the observer and the controller hand estimates and commands over in-process
    local = controller == "mpc" and layout == "composed"
    pubs: dict[str, list[str]] = {
        topics.MEASUREMENT: ["plant"], topics.PLANT_STATE: ["plant"],
        topics.TORQUE_COMMAND: [ctrl], topics.REFERENCE: ["launcher"],
        topics.STATE_ESTIMATE: ["observer"] if controller == "mpc" else [],
        topics.CLOCK: ["plant"] if sim else [],
    }
    subs: dict[str, list[str]] = {
        topics.MEASUREMENT: ["observer"] if controller == "mpc" else ["pid"],
        topics.PLANT_STATE: [],
        topics.TORQUE_COMMAND: ["plant"] + (["observer"] if controller == "mpc" and not local
                                       else []),
        topics.REFERENCE: [ctrl],
        topics.STATE_ESTIMATE: ["controller"] if controller == "mpc" and not local else [],
        topics.CLOCK: ([n for n in graph_nodes(controller) if n != "plant"] if sim else []),
    }
    for t in recorded:
        subs.setdefault(t, []).append("recorder")
    out: dict[str, dict[str, int]] = {n: {} for n in graph_nodes(controller)}
    reported_pub = {
        "plant": [topics.MEASUREMENT, topics.PLANT_STATE] + ([topics.CLOCK] if sim else []),
        "observer": [topics.STATE_ESTIMATE], "controller": [topics.TORQUE_COMMAND],
        "pid": [topics.TORQUE_COMMAND], "recorder": [],
    }
    reported_sub = {
        "plant": [topics.TORQUE_COMMAND],
        "observer": [topics.MEASUREMENT] + ([] if local else [topics.TORQUE_COMMAND]),
        "controller": ([] if local else [topics.STATE_ESTIMATE]) + [topics.REFERENCE],
        "pid": [topics.MEASUREMENT, topics.REFERENCE], "recorder": sorted(recorded),
    }
    for node in out:
        for t in reported_pub[node]:
            out[node][f"pub {t}"] = len(subs.get(t, []))
        for t in reported_sub[node]:
            out[node][f"sub {t}"] = len(pubs.get(t, [])) + (
                len(graph_nodes(controller)) if t == topics.DIAGNOSTICS else 0)
    return out


#: Realtime: the plant holds its run until the first command, for at most this long [s].
FIRST_COMMAND_S = 2.0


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
        values.update(ros_params.scenario_parameter_values(scenario, node))
    if node == "plant":
        values["start"] = "trigger"
        if mode == "realtime":      # the run starts once the loop is closed (plant_node)
            values["first_command_s"] = FIRST_COMMAND_S
    if node == "observer" and mode == "realtime":
        values["input_delay_steps"] = 1
    if node != "plant":
        values["use_sim_time"] = mode == "lockstep"
    for n, name, value in overrides:
        if n == node and not is_scenario_param(name):
            values[name] = value
    return values


def missing_matches(status: dict[str, dict], expected: dict[str, dict[str, int]], controller: str,
                    ) -> dict[str, list[str]]:
    """What each node still lacks: ``status`` (the nodes' last ``/diagnostics`` values)
    against ``expected`` (:func:`expected_matches`); a controller also needs the reference.
    Empty when the graph is connected."""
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


def is_scenario_param(name: str) -> bool:
    """True for a parameter of the scenario (it goes to every node that uses it, through the
    scenario), False for an operational parameter of one node."""
    return name in ros_params.SCENARIO_DOCS or name.split(".", 1)[0] in (
        "model", "perturb", "observer", "mpc", "pid")
