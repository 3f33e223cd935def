"""``flexmpc run --param NODE:NAME=VALUE``: parsing with the declared types, and the
scenario-level values applied to the scenario."""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import replace
from typing import Any

from .. import params as ros_params
from .errors import LaunchError
from .topology import NODES, is_scenario_param


def _node_config_class(node: str):
    if node == "plant":
        from ..plant_node import PlantNodeConfig
        return PlantNodeConfig
    if node == "observer":
        from ..observer_node import ObserverNodeConfig
        return ObserverNodeConfig
    if node in ("controller", "pid"):
        from ..controller_node import ControllerNodeConfig
        return ControllerNodeConfig
    from ..recorder_node import RecorderConfig
    return RecorderConfig


def declared_parameters(node: str) -> dict[str, str]:
    """``{parameter: kind}`` a node declares (operational and scenario parameters)."""
    from ...control.mpc import MpcConfig
    from ...control.observer import ObserverConfig
    from ...control.pid import PidConfig
    from ...params import PlantParams
    from ...sim.closedloop import Scenario

    if node not in NODES:
        raise LaunchError(f"unknown node {node!r}; the nodes are {NODES}")
    out = dict(ros_params.field_kinds(_node_config_class(node)))
    if node == "recorder":
        return out
    defaults = Scenario()
    out.update({n: ros_params.value_kind(getattr(defaults, n))
                for n in ros_params.NODE_SCALARS[node]})
    groups = {"model": PlantParams, "perturb": ros_params.Perturbations,
              "observer": ObserverConfig, "mpc": MpcConfig, "pid": PidConfig}
    for g in ros_params.NODE_GROUPS[node]:
        out.update({f"{g}.{k}": v for k, v in ros_params.field_kinds(groups[g]).items()})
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


def apply_scenario_overrides(scenario, overrides: Iterable[tuple[str, str, Any]]):
    """The scenario with the scenario-level ``--param`` values applied (all nodes see them)."""
    from ...sim import closedloop

    for _node, name, value in overrides:
        if not is_scenario_param(name):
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
