"""The configuration helper shared by every configuration dataclass: kinds, bounds, choices,
infinite values, the error message, presets; and that every math-layer config uses it."""
import math
from dataclasses import dataclass, fields
from typing import ClassVar

import numpy as np
import pytest

from flexmpc_ros.config import config_field, field_kinds, preset, validate_fields
from flexmpc_ros.control.mpc import MpcConfig
from flexmpc_ros.control.observer import ObserverConfig
from flexmpc_ros.control.pid import PidConfig
from flexmpc_ros.params import PERTURBABLE, ActuatorSensorConfig, Perturbations, PlantParams
from flexmpc_ros.sim import closedloop


@dataclass(frozen=True)
class Demo:
    PRESETS: ClassVar[dict[str, dict]] = {"fast": dict(gain=2.0, n=3)}

    gain: float = config_field(1.0, "a gain", "N m", 0.0, 10.0, lo_open=True)
    limit: float = config_field(math.inf, "a limit (inf: none)", "m", 0.0, infinite=True)
    n: int = config_field(1, "a count", "steps", 1, 5)
    on: bool = config_field(True, "a switch")
    mode: str = config_field("a", "a mode", choices=("a", "b"))
    name: str = config_field("x", "a name")
    note: str = config_field("", "a note (empty: none)")
    factor: float = config_field(1.0, "a factor", "", 1e-3, 1e3, expects="a positive factor")

    def __post_init__(self):
        validate_fields(self)


@pytest.mark.parametrize("kw, message", [
    (dict(gain=0.0), "Demo.gain must be > 0.0 N m, got 0.0"),
    (dict(gain=11.0), "Demo.gain must be <= 10.0 N m, got 11.0"),
    (dict(gain=math.nan), "Demo.gain must be a number, got nan"),
    (dict(gain=math.inf), "Demo.gain must be finite, got inf"),
    (dict(gain=True), "Demo.gain must be a number, got True"),
    (dict(gain="1"), "Demo.gain must be a number, got '1'"),
    (dict(limit=-1.0), "Demo.limit must be >= 0.0 m, got -1.0"),
    (dict(n=2.0), "Demo.n must be an integer, got 2.0"),
    (dict(n=True), "Demo.n must be an integer, got True"),
    (dict(n=0), "Demo.n must be >= 1 steps, got 0"),
    (dict(on=1), "Demo.on must be a bool, got 1"),
    (dict(mode="c"), "Demo.mode must be one of ('a', 'b'), got 'c'"),
    (dict(name=""), "Demo.name must be a non-empty string, got ''"),
    (dict(note=3), "Demo.note must be a string, got 3"),
    (dict(factor=0.0), "Demo.factor must be a positive factor >= 0.001, got 0.0"),
])
def test_refusals_name_the_field_the_expected_and_the_actual_value(kw, message):
    with pytest.raises(ValueError) as err:
        Demo(**kw)
    assert str(err.value) == message


def test_accepted_values():
    Demo(gain=np.float32(2.0), limit=math.inf, n=np.int64(5), on=np.bool_(False), mode="b",
         note="", factor=3)


def test_presets_override_the_defaults_only_by_name():
    assert preset(Demo, "fast") == Demo(gain=2.0, n=3)
    assert preset(Demo, "fast", n=4).n == 4
    with pytest.raises(ValueError, match="no preset 'slow'"):
        preset(Demo, "slow")


CONFIGS = (MpcConfig, ObserverConfig, PidConfig, PlantParams, ActuatorSensorConfig,
           Perturbations)


@pytest.mark.parametrize("cls", CONFIGS, ids=lambda c: c.__name__)
def test_every_math_config_declares_its_fields_with_the_helper(cls):
    field_kinds(cls)                            # every default is a parameter kind
    for f in fields(cls):
        assert f.metadata.get("doc") and "unit" in f.metadata, f.name
    cls()                                       # the defaults are valid


def test_the_closed_loop_defaults_are_named_presets():
    assert closedloop.default_mpc_config(1e-3) == preset(MpcConfig, "s0_1khz")
    assert closedloop.default_mpc_config(1e-2) == preset(MpcConfig, "s0_100hz")
    assert closedloop.default_observer_config() == preset(ObserverConfig, "closed_loop")
    assert closedloop.default_pid_config() == PidConfig()
    assert closedloop.realtime_pid_config() == preset(PidConfig, "realtime_delay")


def test_perturbations_cover_the_perturbable_parameters_and_the_gain():
    assert tuple(f.name for f in fields(Perturbations)) == PERTURBABLE + ("torque_gain",)
    with pytest.raises(ValueError, match="Perturbations.L1 must be a positive factor"):
        Perturbations(L1=-1.0)
