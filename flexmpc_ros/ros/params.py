"""ROS parameters declared from the configuration dataclasses, validated by building them.

Every tunable of the math layer lives once, as a field of a frozen dataclass with
``metadata={"doc", "unit", "min", "max"}`` (spec/style.md, item 5). :class:`ConfigParameters`
declares one ROS parameter per field (``<prefix><field>``) with

- the field's type (bool, int, float, str; a float field accepts no integer value, as usual in
  ROS 2 -- write ``5.0``),
- a description ``doc [unit]``,
- an ``IntegerRange`` / ``FloatingPointRange`` from ``min``/``max``,
- ``read_only`` for the fields that cannot change while the node runs (a horizon, a period,
  the plant's physics),

builds the dataclass once from the values given at start (a ``ValueError`` there is a start
failure: the node says why and exits nonzero), and validates every later change by building
the dataclass anew in the on-set-parameters callback: a ``ValueError`` (or the node's extra
cross-check) refuses the change with its message as the reason. An accepted change is applied
after the set completes (post-set callback marks it pending; the node takes it at its next
step with :meth:`ConfigParameters.take_update`), so a step never sees half a change.
"""
from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Callable, Iterable
from typing import Any

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    ParameterType,
    SetParametersResult,
)
from rclpy.node import Node
from rclpy.parameter import Parameter

from ..config import field_default, field_kinds, value_kind  # noqa: F401 (launch.params_cli)
from ..params import Perturbations, perturbations_of

_INT64_MAX = 2**63 - 1
_DOUBLE_MAX = sys.float_info.max

_ROS_TYPE = {
    "bool": ParameterType.PARAMETER_BOOL,
    "int": ParameterType.PARAMETER_INTEGER,
    "float": ParameterType.PARAMETER_DOUBLE,
    "str": ParameterType.PARAMETER_STRING,
}


def describe(md, kind: str, read_only: bool, name: str) -> ParameterDescriptor:
    """The ParameterDescriptor of one config field from its metadata (doc, unit, min, max)."""
    md = md or {}
    doc = md.get("doc", "")
    unit = md.get("unit", "")
    text = f"{doc} [{unit}]" if unit else doc
    if read_only:
        text += " (read-only at run time)"
    desc = ParameterDescriptor(
        name=name, type=_ROS_TYPE[kind], description=text, read_only=read_only
    )
    lo, hi = md.get("min"), md.get("max")
    if kind == "int" and (lo is not None or hi is not None):
        lo_i = -_INT64_MAX - 1 if lo is None else int(math.ceil(lo))
        hi_i = _INT64_MAX if hi is None or math.isinf(hi) else int(math.floor(hi))
        desc.integer_range = [IntegerRange(from_value=lo_i, to_value=hi_i, step=1)]
    elif kind == "float" and (lo is not None or hi is not None):
        lo_f = -_DOUBLE_MAX if lo is None or math.isinf(lo) else float(lo)
        hi_f = _DOUBLE_MAX if hi is None or math.isinf(hi) else float(hi)
        # a range excludes +-inf; fields whose bound is infinite take any value
        if not (lo is not None and math.isinf(lo)) and not (hi is not None and math.isinf(hi)):
            desc.floating_point_range = [
                FloatingPointRange(from_value=lo_f, to_value=hi_f, step=0.0)
            ]
    if md.get("min_exclusive"):
        desc.additional_constraints = f"> {lo}"
    return desc


class ConfigParameters:
    """Declare a config dataclass as ROS parameters and keep it in step with them.

    Parameters
    ----------
    node : rclpy.node.Node
    cls : type
        Frozen dataclass whose fields carry ``metadata`` (doc, unit, min, max).
    prefix : str
        Parameter name prefix, e.g. ``"mpc."`` (``""`` for none).
    defaults : instance of ``cls``, optional
        Default values (the class defaults if None).
    read_only : iterable of str or True
        Fields that cannot change at run time (True: all of them).
    check : callable, optional
        ``check(config)`` raising ``ValueError`` for a combination the dataclass itself accepts
        but this node cannot use (e.g. a period that does not match the loop).
    only : iterable of str, optional
        Declare only these fields (the others keep their defaults in the built object).
    docs : dict, optional
        ``{field: {"doc", "unit", "min", "max"}}`` for fields whose dataclass carries no
        metadata.

    Attributes
    ----------
    config : instance of ``cls``
        The configuration in force.

    Raises
    ------
    ValueError
        If the values given at start do not build a valid configuration (message names the
        parameter prefix and the dataclass's reason).
    """

    def __init__(
        self,
        node: Node,
        cls,
        prefix: str = "",
        defaults=None,
        read_only: Iterable[str] | bool = (),
        check: Callable[[Any], None] | None = None,
        only: Iterable[str] | None = None,
        docs: dict[str, dict] | None = None,
    ):
        self._node = node
        self._cls = cls
        self._prefix = prefix
        self._check = check
        all_fields = {f.name: f for f in dataclasses.fields(cls)}
        if only is not None:
            only = tuple(only)
            missing = [n for n in only if n not in all_fields]
            if missing:
                raise ValueError(f"{cls.__name__} has no fields {missing}")
            self._fields = {n: all_fields[n] for n in only}
        else:
            self._fields = all_fields
        self._docs = docs or {}
        ro_all = read_only is True
        ro = set(self._fields) if ro_all else set(read_only or ())
        unknown = ro - set(self._fields)
        if unknown:
            raise ValueError(f"read_only names unknown fields of {cls.__name__}: {sorted(unknown)}")
        self.read_only = frozenset(ro)
        self._kinds: dict[str, str] = {}
        self._names: dict[str, str] = {}  # parameter name -> field name
        for name, f in self._fields.items():
            value = field_default(f) if defaults is None else getattr(defaults, name)
            kind = value_kind(value)
            self._kinds[name] = kind
            pname = prefix + name
            self._names[pname] = name
            md = f.metadata if f.metadata else self._docs.get(name, {})
            node.declare_parameter(pname, value, describe(md, kind, name in ro, pname))
        values = {name: node.get_parameter(prefix + name).value for name in self._fields}
        self._base = defaults
        try:
            self.config = self._build(values)
        except (ValueError, TypeError) as exc:
            raise ValueError(f"parameters {prefix}*: {exc}") from None
        self._values = values
        self._candidate: dict | None = None
        self._pending = None
        node.add_on_set_parameters_callback(self._on_set)
        node.add_post_set_parameters_callback(self._post_set)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return tuple(self._names)

    def _build(self, values: dict):
        if self._base is not None and len(self._fields) < len(dataclasses.fields(self._cls)):
            cfg = dataclasses.replace(self._base, **values)
        else:
            cfg = self._cls(**values)
        if self._check is not None:
            self._check(cfg)
        return cfg

    def _on_set(self, params: list[Parameter]) -> SetParametersResult:
        mine = [p for p in params if p.name in self._names]
        if not mine:
            return SetParametersResult(successful=True)
        values = dict(self._values)
        for p in mine:
            values[self._names[p.name]] = p.value
        try:
            cfg = self._build(values)
        except (ValueError, TypeError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self._candidate = (values, cfg)
        return SetParametersResult(successful=True)

    def _post_set(self, params: list[Parameter]) -> None:
        if not any(p.name in self._names for p in params) or self._candidate is None:
            return
        values, cfg = self._candidate
        self._candidate = None
        self._values = values
        self._pending = cfg

    def take_update(self):
        """The accepted new configuration if one is pending (then it is in force), else None."""
        cfg = self._pending
        if cfg is not None:
            self._pending = None
            old = self.config
            self.config = cfg
            changed = [n for n in self._fields if getattr(old, n) != getattr(cfg, n)]
            what = ", ".join(changed) or "nothing"
            self._node.get_logger().info(f"{self._prefix or 'parameters'}: applied {what}")
        return cfg


# ---------------------------------------------------------------------- the scenario
#: Descriptions of the scalar fields of :class:`flexmpc_ros.sim.closedloop.Scenario` (which
#: carries no field metadata), as ROS parameters.
SCENARIO_DOCS: dict[str, dict] = {
    "step_rad": {"doc": "reference step of the crank from q0", "unit": "rad",
                 "min": -6.3, "max": 6.3},
    "duration_s": {"doc": "simulated duration of the run", "unit": "s", "min": 1e-3,
                   "max": 1e6},
    "control_dt_s": {"doc": "control period Ts (a multiple of the 1 ms plant period); "
                     "measurements are published, and commands expected, every Ts",
                     "unit": "s", "min": 1e-3, "max": 1.0},
    "q0_rad": {"doc": "initial crank angle and linearization point of the controller's model",
               "unit": "rad", "min": -6.3, "max": 6.3},
    "torque_noise_std_nm": {"doc": "white noise added to the applied torque", "unit": "N m",
                            "min": 0.0, "max": 1e3},
    "noise_q_std_rad": {"doc": "encoder white noise on the measured q", "unit": "rad",
                        "min": 0.0, "max": 1.0},
    "noise_u10_std_m": {"doc": "white noise on each measured vibration output", "unit": "m",
                        "min": 0.0, "max": 1.0},
    "encoder_counts_per_turn": {"doc": "encoder resolution: the measured q is a whole number "
                                "of 2 pi / counts (0: not quantized)", "unit": "counts/turn",
                                "min": 0, "max": 2**31 - 1},
    "tau_max_nm": {"doc": "actuator torque limit |tau| <= tau_max (controllers are capped to "
                   "it)", "unit": "N m", "min": 0.0, "max": 1e4},
    "seed": {"doc": "seed of the plant's noise generators", "unit": "", "min": 0,
             "max": 2**31 - 1},
    "vibration_output": {"doc": "the vibration output the observer and the MPC use: u10_erls "
                         "(the paper's) or u10_chord (docs/model.md)", "unit": ""},
}


class ScenarioParameters:
    """The scenario a node needs, declared as ROS parameters, and the Scenario built from them.

    Parameters
    ----------
    node : Node
    controller : {"mpc", "pid", "none"}
        Which blocks ``build_blocks`` creates for this node.
    scalars : iterable of str
        Scalar Scenario fields this node uses (no prefix: ``control_dt_s``, ``q0_rad`` ...).
    model : bool
        Declare ``model.*`` (PlantParams, the nominal mechanism).
    perturb : bool
        Declare ``perturb.*`` (the true plant's factors; plant node only).
    observer, mpc, pid : bool
        Declare ``observer.*`` (ObserverConfig), ``mpc.*`` (MpcConfig), ``pid.*`` (PidConfig).

    All scenario parameters are read-only at run time except the MPC's weights, limits and
    solver settings (``MpcController.update_*``) and the PID's gains and clamps.
    """

    def __init__(self, node: Node, controller: str, scalars: Iterable[str], *,
                 model: bool = True, perturb: bool = False, observer: bool = False,
                 mpc: bool = False, pid: bool = False):
        from ..control.mpc import LIMIT_FIELDS, SOLVER_FIELDS, WEIGHT_FIELDS, MpcConfig
        from ..control.observer import ObserverConfig
        from ..control.pid import PidConfig
        from ..params import PlantParams
        from ..sim import closedloop
        from ..sim.closedloop import Scenario

        self.controller = controller
        scalars = tuple(scalars)
        self.scalar = ConfigParameters(node, Scenario, "", read_only=True, only=scalars,
                                       docs=SCENARIO_DOCS, defaults=Scenario(controller=controller))
        dt = self.scalar.config.control_dt_s
        self.model = ConfigParameters(node, PlantParams, "model.", read_only=True) \
            if model else None
        self.perturb = ConfigParameters(node, Perturbations, "perturb.", read_only=True) \
            if perturb else None
        self.observer = ConfigParameters(
            node, ObserverConfig, "observer.", read_only=True,
            defaults=closedloop.default_observer_config(dt)) if observer else None
        mpc_runtime = set(WEIGHT_FIELDS) | set(LIMIT_FIELDS) | set(SOLVER_FIELDS)
        self.mpc = ConfigParameters(
            node, MpcConfig, "mpc.",
            read_only=[f.name for f in dataclasses.fields(MpcConfig) if f.name not in mpc_runtime],
            defaults=closedloop.default_mpc_config(dt)) if mpc else None
        self.pid = ConfigParameters(node, PidConfig, "pid.",
                                    defaults=closedloop.default_pid_config()) if pid else None
        self.scenario = self.build()

    @classmethod
    def for_node(cls, node: Node, kind: str, controller: str) -> ScenarioParameters:
        """The scenario parameters node ``kind`` declares, from :data:`NODE_SCALARS` and
        :data:`NODE_GROUPS` (``kind``: ``"plant"``, ``"observer"``, ``"controller"``,
        ``"pid"``)."""
        groups = NODE_GROUPS[kind]
        return cls(node, controller, NODE_SCALARS[kind],
                   **{g: g in groups for g in ("model", "perturb", "observer", "mpc", "pid")})

    def build(self):
        """The Scenario of the current parameter values (``ValueError`` if inconsistent)."""
        sc = dataclasses.replace(self.scalar.config, controller=self.controller)
        kw = {}
        if self.model is not None:
            kw["model"] = self.model.config
        if self.perturb is not None:
            kw["perturb"] = perturbations_of(self.perturb.config)
        if self.observer is not None:
            kw["observer"] = self.observer.config
        if self.mpc is not None:
            kw["mpc"] = self.mpc.config
        if self.pid is not None:
            kw["pid"] = self.pid.config
        return dataclasses.replace(sc, **kw)


def scenario_parameter_values(scenario, node: str) -> dict[str, Any]:
    """The scenario's values as the parameters ``node`` declares (used by the launcher).

    Parameters
    ----------
    scenario : Scenario
    node : {"plant", "observer", "controller", "pid"}
    """
    out: dict[str, Any] = {}
    for name in NODE_SCALARS[node]:
        out[name] = getattr(scenario, name)
    groups = NODE_GROUPS[node]
    if "model" in groups:
        for f in dataclasses.fields(scenario.model):
            out["model." + f.name] = getattr(scenario.model, f.name)
    if "perturb" in groups:
        factors = dict(scenario.perturb)
        for f in dataclasses.fields(Perturbations):
            out["perturb." + f.name] = float(factors.get(f.name, 1.0))
    if "observer" in groups:
        cfg = scenario.observer_config()
        for f in dataclasses.fields(cfg):
            out["observer." + f.name] = getattr(cfg, f.name)
    if "mpc" in groups:
        cfg = scenario.mpc or scenario.mpc_config()
        for f in dataclasses.fields(cfg):
            out["mpc." + f.name] = getattr(cfg, f.name)
    if "pid" in groups:
        cfg = scenario.pid or scenario.pid_config()
        for f in dataclasses.fields(cfg):
            out["pid." + f.name] = getattr(cfg, f.name)
    return out


#: Scalar Scenario fields each node declares.
NODE_SCALARS: dict[str, tuple[str, ...]] = {
    "plant": ("duration_s", "control_dt_s", "q0_rad", "torque_noise_std_nm", "noise_q_std_rad",
              "noise_u10_std_m", "encoder_counts_per_turn", "tau_max_nm", "seed"),
    "observer": ("control_dt_s", "q0_rad", "vibration_output"),
    "controller": ("control_dt_s", "q0_rad", "tau_max_nm", "vibration_output"),
    "pid": ("control_dt_s", "tau_max_nm"),
}
#: Parameter groups each node declares.
NODE_GROUPS: dict[str, tuple[str, ...]] = {
    "plant": ("model", "perturb"),
    "observer": ("model", "observer"),
    "controller": ("model", "observer", "mpc"),
    "pid": ("pid",),
}
