"""The study file: a base scenario, a design (grid, samples or cases) and the plots wanted.

A study file is YAML (one mapping)::

    study: robustness_map            # name: letters, digits, '_' and '-'
    description: free text           # optional
    base:                            # optional: parameters shared by every point
      duration_s: 2.0
      mpc.hp: 55
    grid:                            # a full factorial design: every combination ...
      L1: {start: 0.8, stop: 1.2, num: 5}     # ... of evenly spaced values
      E: [0.7, 1.0, 1.3]                      # ... or of listed values
    # or samples: {n: 50, seed: 1, axes: {L1: {low: 0.8, high: 1.2}, ...}}  (Latin hypercube)
    # or cases: [{name: m_x0.7, m: 0.7}, ...]                          (listed points)
    plots:                           # optional
      - heatmap: {x: L1, y: E, value: settle_0p02mm_ms}       # worst case over the rest
      - heatmap: {x: m, y: torque_gain, at: {L1: 1.0, E: 1.0}} # a slice

Parameters (:data:`PARAMETERS`; ``base``, axes and cases use the same names):

- plant factors, the true plant against the controller's nominal model: ``E``, ``J``, ``A``,
  ``m``, ``L1`` .. ``L4``, ``alpha``, ``beta``, ``J_m`` and ``torque_gain`` (positive factors);
- ``mesh``: the true plant's elements per link ``[crank, coupler, follower]``;
- scenario: ``controller`` (mpc, pid, none), ``step_rad``, ``duration_s``, ``q0_rad``,
  ``control_dt_s`` or ``fc_hz``, ``tau_max_nm``, ``torque_noise_std_nm``,
  ``noise_q_std_rad``, ``noise_u10_std_m``, ``encoder_counts_per_turn`` (q quantized),
  ``command_delay_steps`` (0 or 1: a command applied one period after its measurement, as in
  the realtime graph), ``vibration_output`` (the deflection the observer
  and the MPC use: u10_erls or u10_chord);
- noise seeds: ``seed`` (the noise generator's seed, used as given) or ``replicate`` (an
  index; the seed is then derived from the point, :mod:`flexmpc_ros.studies.points`);
- tuning: ``mpc.<field>``, ``observer.<field>``, ``pid.<field>``, any field of
  :class:`~flexmpc_ros.control.mpc.MpcConfig`,
  :class:`~flexmpc_ros.control.observer.ObserverConfig`,
  :class:`~flexmpc_ros.control.pid.PidConfig`.

Every problem is a :class:`StudyError` whose message starts with the field it is about
(``grid.L1.num``, ``cases[3].m``, ``plots[0].heatmap.x``).
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, fields
from pathlib import Path

from flexmpc_ros.config import field_kinds
from flexmpc_ros.control.mpc import MpcConfig
from flexmpc_ros.control.observer import ObserverConfig
from flexmpc_ros.control.pid import PidConfig
from flexmpc_ros.model.erls import VIBRATION_OUTPUTS
from flexmpc_ros.params import PERTURBABLE
from flexmpc_ros.sim.closedloop import CONTROLLERS
from flexmpc_ros.sim.metrics import CHORD_KEYS, CHORD_PREFIX, METRIC_KEYS

FACTORS = PERTURBABLE + ("torque_gain",)
#: Scenario fields a study may set, with their kind.
SCENARIO_FIELDS = {
    "controller": "str", "step_rad": "float", "duration_s": "float", "q0_rad": "float",
    "control_dt_s": "float", "fc_hz": "float", "tau_max_nm": "float",
    "torque_noise_std_nm": "float", "noise_q_std_rad": "float", "noise_u10_std_m": "float",
    "encoder_counts_per_turn": "int", "command_delay_steps": "int",
    "seed": "int", "replicate": "int", "mesh": "mesh", "vibration_output": "str",
}
CONFIGS = {"mpc": MpcConfig, "observer": ObserverConfig, "pid": PidConfig}
#: Table columns a heatmap may show (numbers of one point's row).
PLOT_VALUES = tuple(k for k in METRIC_KEYS if k != "stable") + tuple(
    CHORD_PREFIX + k for k in CHORD_KEYS) + (
    "qp_iterations_median", "qp_iterations_max", "qp_solve_time_median_us",
    "qp_solve_time_p99_us", "qp_closed_form_fraction", "cpu_s",
)
DESIGNS = ("grid", "samples", "cases")
TOP_KEYS = ("study", "description", "base", "plots") + DESIGNS
NAME_RE = re.compile(r"^[A-Za-z0-9_-]{1,80}$")
CASE_RE = re.compile(r"^[A-Za-z0-9_.-]{1,80}$")
#: Largest number of points of one study (a guard against a mistyped ``num``).
MAX_POINTS = 100_000


class StudyError(ValueError):
    """A study file that cannot be run; the message starts with the field at fault."""


def parameter_kind(name: str) -> str | None:
    """The kind of study parameter ``name`` (``factor``, ``float``, ``int``, ``bool``,
    ``str``, ``mesh``), or None if there is no such parameter."""
    if name in FACTORS:
        return "factor"
    if name in SCENARIO_FIELDS:
        return SCENARIO_FIELDS[name]
    prefix, dot, rest = name.partition(".")
    if dot and prefix in CONFIGS:
        return field_kinds(CONFIGS[prefix]).get(rest)
    return None


def parameter_names() -> list[str]:
    """Every parameter name a study may use."""
    names = list(FACTORS) + list(SCENARIO_FIELDS)
    for prefix, cls in CONFIGS.items():
        names += [f"{prefix}.{f.name}" for f in fields(cls)]
    return names


def check_value(where: str, name: str, value):
    """``value`` of parameter ``name`` in its canonical type, or a StudyError naming ``where``."""
    kind = parameter_kind(name)
    if kind is None:
        raise StudyError(f"{where}: unknown parameter {name!r}; expected a plant factor "
                         f"({', '.join(FACTORS)}), a scenario field "
                         f"({', '.join(SCENARIO_FIELDS)}) or mpc.<field>, observer.<field>, "
                         f"pid.<field>")
    if kind == "mesh":
        if not (isinstance(value, (list, tuple)) and len(value) == 3
                and all(isinstance(n, int) and not isinstance(n, bool) for n in value)):
            raise StudyError(f"{where}: mesh must be three integers [crank, coupler, follower], "
                             f"got {value!r}")
        return tuple(value)
    if kind == "str":
        if not isinstance(value, str):
            raise StudyError(f"{where}: {name} must be a string, got {value!r}")
        if name == "controller" and value not in CONTROLLERS:
            raise StudyError(f"{where}: controller must be one of {CONTROLLERS}, got {value!r}")
        if name == "vibration_output" and value not in VIBRATION_OUTPUTS:
            raise StudyError(f"{where}: vibration_output must be one of {VIBRATION_OUTPUTS}, "
                             f"got {value!r}")
        return value
    if kind == "bool":
        if not isinstance(value, bool):
            raise StudyError(f"{where}: {name} must be true or false, got {value!r}")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise StudyError(f"{where}: {name} must be a number, got {value!r}")
    if kind == "int":
        if not (isinstance(value, int) or float(value).is_integer()):
            raise StudyError(f"{where}: {name} must be an integer, got {value!r}")
        return int(value)
    v = float(value)
    if not math.isfinite(v) and not name.startswith("mpc."):
        raise StudyError(f"{where}: {name} must be finite, got {value!r}")
    if kind == "factor" and not v > 0:
        raise StudyError(f"{where}: plant factor {name} must be positive, got {value!r}")
    return float(f"{v:.12g}")  # 0.1 + 0.2 and 0.3 are the same point


@dataclass(frozen=True)
class Axis:
    """One grid axis: parameter ``name`` and its values, from study field ``field``."""

    name: str
    values: tuple
    field: str


@dataclass(frozen=True)
class Samples:
    """``n`` Latin-hypercube samples of the uniform ranges ``bounds`` (name -> (low, high))."""

    n: int
    seed: int
    bounds: tuple[tuple[str, float, float], ...]


@dataclass(frozen=True)
class Case:
    """One listed point: its ``name`` and parameters."""

    name: str
    params: tuple[tuple[str, object], ...]


@dataclass(frozen=True)
class Heatmap:
    """A map of ``value`` over grid axes ``x`` and ``y``: at the fixed values ``at`` of the
    other axes, or their worst case where ``at`` leaves them free."""

    x: str
    y: str
    value: str = "settle_0p02mm_ms"
    at: tuple[tuple[str, object], ...] = ()


@dataclass(frozen=True)
class Study:
    """A checked study file (:func:`load_study`)."""

    name: str
    description: str
    base: tuple[tuple[str, object], ...]
    design: str
    axes: tuple[Axis, ...] = ()
    samples: Samples | None = None
    cases: tuple[Case, ...] = ()
    plots: tuple[Heatmap, ...] = ()
    source: str = ""

    @property
    def axis_names(self) -> tuple[str, ...]:
        """The parameters that vary between points, in the file's order."""
        if self.design == "grid":
            return tuple(a.name for a in self.axes)
        if self.design == "samples":
            return tuple(n for n, _, _ in self.samples.bounds)
        seen: list[str] = []
        for c in self.cases:
            seen += [k for k, _ in c.params if k not in seen]
        return tuple(seen)


def _mapping(where: str, v) -> dict:
    if not isinstance(v, dict):
        raise StudyError(f"{where}: expected a mapping, got {type(v).__name__} {v!r}")
    bad = [k for k in v if not isinstance(k, str)]
    if bad:
        raise StudyError(f"{where}: keys must be strings, got {bad!r}")
    return v


def _number(where: str, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise StudyError(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def _count(where: str, v, lo: int = 1) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or v < lo:
        raise StudyError(f"{where}: expected an integer >= {lo}, got {v!r}")
    return v


def _unknown_keys(where: str, d: dict, allowed) -> None:
    bad = [k for k in d if k not in allowed]
    if bad:
        raise StudyError(f"{where}.{bad[0]}: unknown key; expected one of {list(allowed)}")


def _params(where: str, d: dict) -> tuple:
    """A mapping of parameters, nested ``mpc: {hp: 55}`` or dotted ``mpc.hp: 55``."""
    out = {}
    for k, v in _mapping(where, d).items():
        if k in CONFIGS and isinstance(v, dict):
            for kk, vv in _mapping(f"{where}.{k}", v).items():
                out[f"{k}.{kk}"] = check_value(f"{where}.{k}.{kk}", f"{k}.{kk}", vv)
        else:
            out[k] = check_value(f"{where}.{k}", k, v)
    if "fc_hz" in out and "control_dt_s" in out:
        raise StudyError(f"{where}.fc_hz: give fc_hz or control_dt_s, not both")
    if "seed" in out and "replicate" in out:
        raise StudyError(f"{where}.replicate: give seed or replicate, not both")
    return tuple(out.items())


def _axis(where: str, name: str, spec) -> Axis:
    if parameter_kind(name) is None:
        check_value(where, name, None)  # raises: unknown parameter
    if isinstance(spec, dict):
        if "values" in spec:
            _unknown_keys(where, spec, ("values",))
            spec = spec["values"]
        else:
            _unknown_keys(where, spec, ("start", "stop", "num"))
            for k in ("start", "stop", "num"):
                if k not in spec:
                    raise StudyError(f"{where}.{k}: missing (an axis is a list of values, "
                                     f"{{values: [...]}} or {{start, stop, num}})")
            a, b = _number(f"{where}.start", spec["start"]), _number(f"{where}.stop", spec["stop"])
            num = _count(f"{where}.num", spec["num"])
            if num > MAX_POINTS:
                raise StudyError(f"{where}.num: at most {MAX_POINTS}, got {num}")
            spec = [a + (b - a) * i / (num - 1) for i in range(num)] if num > 1 else [a]
    if not isinstance(spec, list) or not spec:
        raise StudyError(f"{where}: expected a non-empty list of values, {{values: [...]}} or "
                         f"{{start, stop, num}}, got {spec!r}")
    values = tuple(check_value(f"{where}[{i}]", name, v) for i, v in enumerate(spec))
    for i, v in enumerate(values):
        if v in values[:i]:
            raise StudyError(f"{where}[{i}]: duplicate value {v!r}")
    return Axis(name, values, where)


def _grid(d) -> tuple[Axis, ...]:
    d = _mapping("grid", d)
    if not d:
        raise StudyError("grid: needs at least one axis")
    axes = []
    for name, spec in d.items():
        if name in CONFIGS and isinstance(spec, dict) and not ({"values", "start"} & set(spec)):
            for k, s in spec.items():
                axes.append(_axis(f"grid.{name}.{k}", f"{name}.{k}", s))
        else:
            axes.append(_axis(f"grid.{name}", name, spec))
    n = math.prod(len(a.values) for a in axes)
    if n > MAX_POINTS:
        raise StudyError(f"grid: {n} points, more than the {MAX_POINTS} allowed")
    return tuple(axes)


def _samples(d) -> Samples:
    d = _mapping("samples", d)
    _unknown_keys("samples", d, ("n", "seed", "axes"))
    for k in ("n", "axes"):
        if k not in d:
            raise StudyError(f"samples.{k}: missing")
    n = _count("samples.n", d["n"])
    if n > MAX_POINTS:
        raise StudyError(f"samples.n: at most {MAX_POINTS}, got {n}")
    seed = _count("samples.seed", d.get("seed", 0), lo=0)
    bounds = []
    for name, spec in _mapping("samples.axes", d["axes"]).items():
        where = f"samples.axes.{name}"
        kind = parameter_kind(name)
        if kind is None:
            check_value(where, name, None)
        if kind not in ("factor", "float"):
            raise StudyError(f"{where}: only real-valued parameters can be sampled, {name} is "
                             f"{kind}")
        spec = _mapping(where, spec)
        _unknown_keys(where, spec, ("low", "high"))
        for k in ("low", "high"):
            if k not in spec:
                raise StudyError(f"{where}.{k}: missing")
        lo = check_value(f"{where}.low", name, spec["low"])
        hi = check_value(f"{where}.high", name, spec["high"])
        if not hi > lo:
            raise StudyError(f"{where}.high: must exceed low ({lo}), got {hi}")
        bounds.append((name, lo, hi))
    if not bounds:
        raise StudyError("samples.axes: needs at least one axis")
    return Samples(n, seed, tuple(bounds))


def _cases(d) -> tuple[Case, ...]:
    if not isinstance(d, list) or not d:
        raise StudyError(f"cases: expected a non-empty list of points, got {d!r}")
    out, names = [], set()
    for i, c in enumerate(d):
        c = dict(_mapping(f"cases[{i}]", c))
        name = c.pop("name", None)
        if not isinstance(name, str) or not CASE_RE.match(name):
            raise StudyError(f"cases[{i}].name: expected a name of letters, digits, '_', '.' "
                             f"and '-', got {name!r}")
        if name in names:
            raise StudyError(f"cases[{i}].name: duplicate case name {name!r}")
        names.add(name)
        out.append(Case(name, _params(f"cases[{i}]", c)))
    return tuple(out)


def _plots(d, design: str, axes: tuple[Axis, ...]) -> tuple[Heatmap, ...]:
    if not isinstance(d, list):
        raise StudyError(f"plots: expected a list, got {d!r}")
    by_name = {a.name: a for a in axes}
    out = []
    for i, p in enumerate(d):
        where = f"plots[{i}]"
        p = _mapping(where, p)
        _unknown_keys(where, p, ("heatmap",))
        if "heatmap" not in p:
            raise StudyError(f"{where}: expected {{heatmap: {{x, y, value, at}}}}")
        where += ".heatmap"
        h = _mapping(where, p["heatmap"])
        _unknown_keys(where, h, ("x", "y", "value", "at"))
        if design != "grid":
            raise StudyError(f"{where}: heatmaps need a grid design, this study has {design}")
        for k in ("x", "y"):
            if h.get(k) not in by_name:
                raise StudyError(f"{where}.{k}: must name a grid axis "
                                 f"({', '.join(by_name)}), got {h.get(k)!r}")
        if h["x"] == h["y"]:
            raise StudyError(f"{where}.y: must differ from x ({h['x']!r})")
        value = h.get("value", "settle_0p02mm_ms")
        if value not in PLOT_VALUES:
            raise StudyError(f"{where}.value: expected one of {list(PLOT_VALUES)}, got {value!r}")
        at = []
        for name, v in _mapping(f"{where}.at", h.get("at", {})).items():
            if name not in by_name or name in (h["x"], h["y"]):
                raise StudyError(f"{where}.at.{name}: must name another grid axis")
            v = check_value(f"{where}.at.{name}", name, v)
            if v not in by_name[name].values:
                raise StudyError(f"{where}.at.{name}: {v!r} is not a value of the axis "
                                 f"{list(by_name[name].values)}")
            at.append((name, v))
        out.append(Heatmap(h["x"], h["y"], value, tuple(at)))
    return tuple(out)


def parse_study(doc, source: str = "<study>") -> Study:
    """Check the parsed YAML document ``doc`` of a study file and return the :class:`Study`."""
    doc = _mapping("study file", doc)
    _unknown_keys("study file", doc, TOP_KEYS)
    name = doc.get("study")
    if not isinstance(name, str) or not NAME_RE.match(name):
        raise StudyError(f"study: expected a name of letters, digits, '_' and '-', got {name!r}")
    desc = doc.get("description", "")
    if not isinstance(desc, str):
        raise StudyError(f"description: expected text, got {desc!r}")
    designs = [k for k in DESIGNS if k in doc]
    if len(designs) != 1:
        raise StudyError(f"{'/'.join(designs) or 'grid'}: a study has exactly one of "
                         f"{', '.join(DESIGNS)}, got {designs or 'none'}")
    design = designs[0]
    base = _params("base", doc.get("base", {}) or {})
    axes, samples, cases = (), None, ()
    if design == "grid":
        axes = _grid(doc["grid"])
    elif design == "samples":
        samples = _samples(doc["samples"])
    else:
        cases = _cases(doc["cases"])
    study = Study(name, desc, base, design, axes, samples, cases,
                  _plots(doc.get("plots", []) or [], design, axes), source)
    base_names = {k for k, _ in base}
    for a in study.axis_names:
        if a in base_names and design != "cases":
            raise StudyError(f"{design}.{a}: also set in base; a parameter is either fixed "
                             f"(base) or varied")
    return study


def load_study(path) -> Study:
    """Read and check the study file at ``path`` (StudyError names the field at fault)."""
    import yaml

    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise StudyError(f"study file {str(p)!r}: cannot read it: {exc}") from exc
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise StudyError(f"study file {str(p)!r}: not valid YAML: {exc}") from exc
    return parse_study(doc, str(p))
