"""ROS parameters from the config dataclasses, QoS mapping and the launcher's plumbing.

Nodes are created in this process on their own rclpy context (no processes, no spinning).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from rcl_interfaces.msg import ParameterType  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy  # noqa: E402

from flexmpc_ros.control.pid import PidConfig  # noqa: E402
from flexmpc_ros.recording import topics  # noqa: E402
from flexmpc_ros.recording.content import state_from_estimate  # noqa: E402
from flexmpc_ros.ros import launch  # noqa: E402
from flexmpc_ros.ros.codec import JointStateCodec  # noqa: E402
from flexmpc_ros.ros.params import ConfigParameters, Perturbations, perturbations_of  # noqa: E402
from flexmpc_ros.ros.qos import qos, qos_from_dict, qos_to_dict  # noqa: E402
from flexmpc_ros.sim.closedloop import Scenario  # noqa: E402

TOL = {"exact": 0.0}


@dataclass(frozen=True)
class DemoConfig:
    """A config with every supported field kind."""

    gain: float = field(default=2.0, metadata={"doc": "a gain", "unit": "N m", "min": 0.0,
                                                "max": 10.0})
    steps: int = field(default=5, metadata={"doc": "a count", "unit": "steps", "min": 1,
                                             "max": 50})
    enabled: bool = field(default=True, metadata={"doc": "a switch"})
    mode: str = field(default="a", metadata={"doc": "a choice"})
    lo: float = field(default=-1.0, metadata={"doc": "lower limit"})
    hi: float = field(default=1.0, metadata={"doc": "upper limit"})

    def __post_init__(self):
        if self.mode not in ("a", "b"):
            raise ValueError(f"DemoConfig.mode must be 'a' or 'b', got {self.mode!r}")
        if not self.lo < self.hi:
            raise ValueError(f"DemoConfig needs lo < hi, got lo={self.lo}, hi={self.hi}")


#: domain id of this module's rclpy context (the ``ctx`` fixture of conftest.py)
RCLPY_DOMAIN_ID = 231


def _node(ctx, name="demo", overrides=()):
    return Node(name, context=ctx, parameter_overrides=list(overrides),
                start_parameter_services=False, enable_rosout=False)


def test_declares_fields_with_type_range_description_and_read_only(ctx):
    node = _node(ctx)
    cp = ConfigParameters(node, DemoConfig, "demo.", read_only=("steps",))
    d = {n: node.describe_parameter(f"demo.{n}") for n in ("gain", "steps", "enabled", "mode")}
    assert d["gain"].type == ParameterType.PARAMETER_DOUBLE
    assert "a gain" in d["gain"].description and "[N m]" in d["gain"].description
    r = d["gain"].floating_point_range[0]
    assert (r.from_value, r.to_value) == (0.0, 10.0)
    assert d["steps"].type == ParameterType.PARAMETER_INTEGER
    assert (d["steps"].integer_range[0].from_value, d["steps"].integer_range[0].to_value) == (1, 50)
    assert d["steps"].read_only and not d["gain"].read_only
    assert d["enabled"].type == ParameterType.PARAMETER_BOOL
    assert d["mode"].type == ParameterType.PARAMETER_STRING
    assert cp.config == DemoConfig()
    node.destroy_node()


def test_change_is_validated_then_applied_after(ctx):
    node = _node(ctx)
    cp = ConfigParameters(node, DemoConfig, "demo.", read_only=("steps",))
    res = node.set_parameters([Parameter("demo.gain", value=3.5)])[0]
    assert res.successful
    assert cp.config.gain == 2.0  # not yet: applied at the node's next step
    new = cp.take_update()
    assert new.gain == 3.5 and cp.config.gain == 3.5
    assert cp.take_update() is None

    # the dataclass's own check refuses, with its reason
    res = node.set_parameters([Parameter("demo.lo", value=5.0)])[0]
    assert not res.successful and "lo < hi" in res.reason
    res = node.set_parameters([Parameter("demo.mode", value="z")])[0]
    assert not res.successful and "'a' or 'b'" in res.reason
    # range, type and read-only are refused by rclpy from the descriptor
    assert not node.set_parameters([Parameter("demo.gain", value=11.0)])[0].successful
    assert not node.set_parameters([Parameter("demo.gain", value="x")])[0].successful
    assert not node.set_parameters([Parameter("demo.steps", value=7)])[0].successful
    assert cp.take_update() is None and cp.config.lo == -1.0
    # an atomic change of two fields that is only valid together
    res = node.set_parameters_atomically([Parameter("demo.lo", value=2.0),
                                          Parameter("demo.hi", value=3.0)])
    assert res.successful
    assert (cp.take_update().lo, cp.config.hi) == (2.0, 3.0)
    node.destroy_node()


def test_invalid_start_values_are_a_start_failure(ctx):
    node = _node(ctx, overrides=[Parameter("demo.lo", value=9.0)])
    with pytest.raises(ValueError, match="demo.*lo < hi"):
        ConfigParameters(node, DemoConfig, "demo.")
    node.destroy_node()


def test_mpc_node_parameters_live(ctx):
    from flexmpc_ros.ros.controller_node import MpcNode

    node = MpcNode(context=ctx, start_parameter_services=False)
    try:
        assert node.describe_parameter("mpc.hp").read_only
        assert not node.describe_parameter("mpc.w_q").read_only
        hp = node.mpc.config.hp
        assert not node.set_parameters([Parameter("mpc.hp", value=hp + 1)])[0].successful
        assert not node.set_parameters([Parameter("mpc.w_dtau", value=-1.0)])[0].successful
        bad = node.set_parameters([Parameter("mpc.q_min_rad", value=2.0),
                                   ])[0]  # q_min >= q_max (inf) is fine, 2 < inf
        assert bad.successful
        node._take_updates()
        assert node.mpc.config.q_min_rad == 2.0
        w = node.mpc.config.w_q * 2
        assert node.set_parameters([Parameter("mpc.w_q", value=w)])[0].successful
        node._take_updates()
        assert node.mpc.config.w_q == w
        # a limit above the actuator's is capped, as Scenario.mpc_config does
        assert node.set_parameters([Parameter("mpc.tau_max_nm", value=50.0)])[0].successful
        node._take_updates()
        assert node.mpc.config.tau_max_nm == node.scenario.tau_max_nm
    finally:
        node.destroy_node()


def test_plant_node_refuses_bad_operation_at_start(ctx):
    from flexmpc_ros.ros.plant_node import PlantNode

    with pytest.raises(ValueError, match="on_missing_command"):
        PlantNode(context=ctx, start_parameter_services=False,
                  parameter_overrides=[Parameter("on_missing_command", value="explode")])
    with pytest.raises(ValueError, match="control_dt_s"):
        PlantNode(context=ctx, start_parameter_services=False,
                  parameter_overrides=[Parameter("control_dt_s", value=0.0015)])
    with pytest.raises(ValueError, match="sensor_fault"):
        PlantNode(context=ctx, start_parameter_services=False,
                  parameter_overrides=[Parameter("sensor_fault", value="nan_everything")])


def test_plant_sensor_fault_is_set_at_run_time_and_refused_when_unknown(ctx):
    from flexmpc_ros.ros.plant_node import PlantNode

    node = PlantNode(context=ctx, start_parameter_services=False)
    try:
        res = node.set_parameters([Parameter("sensor_fault", value="bogus")])[0]
        assert not res.successful and "sensor_fault" in res.reason
        assert node.set_parameters([Parameter("sensor_fault", value="nan_u10")])[0].successful
        node._on_watch()                      # takes the update
        sent = []
        node.pub_meas.publish = sent.append
        node._publish_measurement(1_000, 0)
        y = JointStateCodec(topics.MEASUREMENT_NAMES).decode(sent[-1]).position
        assert np.isfinite(y[0]) and np.isnan(y[1]) and node.n_sensor_fault == 1
        level, message, _values = node._status()
        assert level == 1 and "emulated sensor fault nan_u10" in message
    finally:
        node.destroy_node()


def test_pid_node_gains_change_at_run_time(ctx):
    from flexmpc_ros.ros.pid_node import PidNode

    node = PidNode(context=ctx, start_parameter_services=False)
    try:
        assert node.set_parameters([Parameter("pid.kp", value=12.5)])[0].successful
        res = node.set_parameters([Parameter("pid.u_min_nm", value=9.0)])[0]
        assert not res.successful and "u_min_nm" in res.reason
        node._take_updates()
        assert node.pid.config.kp == 12.5
    finally:
        node.destroy_node()


def test_params_file_values_round_trip_through_rcl(tmp_path):
    values = {"a": 1e-05, "b": math.inf, "c": -math.inf, "d": '{"k": [1, 2], "s": "x\'y"}',
              "e": 5.0, "f": 3, "g": True, "h": "5", "i": ""}
    f = launch.write_params_file(tmp_path / "p.yaml", {"probe": values})
    c = rclpy.Context()
    rclpy.init(context=c, args=["--ros-args", "--params-file", str(f)], domain_id=231,
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        node = Node("probe", context=c, start_parameter_services=False, enable_rosout=False)
        defaults = {"a": 0.0, "b": 0.0, "c": 0.0, "d": "", "e": 0.0, "f": 0, "g": False,
                    "h": "", "i": "x"}
        for k, v in values.items():
            node.declare_parameter(k, defaults[k])
            got = node.get_parameter(k).value
            assert got == v and type(got) is type(v), (k, got, v)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=c)


def test_qos_of_every_topic():
    for topic, d in topics.TOPIC_QOS.items():
        p = qos(topic)
        assert p.depth == d["depth"]
        assert qos_to_dict(p)["reliability"] == d["reliability"]
        assert qos_to_dict(p)["durability"] == d["durability"]
    assert qos(topics.REFERENCE).durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert qos(topics.CLOCK).reliability == ReliabilityPolicy.BEST_EFFORT
    assert qos(topics.MEASUREMENT, depth=500).depth == 500
    assert qos(topics.MEASUREMENT).history == HistoryPolicy.KEEP_LAST
    with pytest.raises(ValueError):
        qos_from_dict({"reliability": "unknown"})
    with pytest.raises(ValueError):
        qos_from_dict({"depth": -1})


def test_state_from_estimate_inverts_the_message():
    import numpy as np

    from flexmpc_ros.model.erls import ErlsModel
    from flexmpc_ros.recording import content
    from flexmpc_ros.sim.closedloop import build_blocks

    for dist in ("none", "input"):
        from flexmpc_ros.control.observer import ObserverConfig

        b = build_blocks(Scenario(observer=ObserverConfig(disturbance=dist)), with_plant=False)
        rng = np.random.default_rng(0)
        x = rng.standard_normal(b.observer.nstates)
        b.observer.reset(x)
        nominal = ErlsModel(b.scenario.model)
        msg = content.state_estimate(0, nominal, b.observer)
        back = state_from_estimate(msg["position"], msg["velocity"], nominal.ndof - 1)
        np.testing.assert_array_equal(back, x)


def test_perturbations_and_scenario_overrides():
    p = Perturbations(L1=0.8, torque_gain=1.3)
    assert dict(perturbations_of(p)) == {"L1": 0.8, "torque_gain": 1.3}
    with pytest.raises(ValueError, match="positive"):
        Perturbations(m=0.0)
    ov = launch.parse_param_overrides(
        ["plant:perturb.m=0.7", "controller:mpc.hp=60", "plant:command_timeout_s=0.5",
         "observer:observer.convergence_radius=0.9", "plant:control_dt_s=0.01"], "mpc")
    sc = launch.apply_scenario_overrides(Scenario(), ov)
    assert dict(sc.perturb) == {"m": 0.7}
    assert sc.mpc.hp == 60 and sc.observer.convergence_radius == 0.9
    assert sc.control_dt_s == 0.01
    plant = launch.node_parameters(sc, "plant", "lockstep", overrides=ov)
    assert plant["command_timeout_s"] == 0.5 and plant["perturb.m"] == 0.7
    assert plant["start"] == "trigger" and "use_sim_time" not in plant
    ctrl = launch.node_parameters(sc, "controller", "lockstep", overrides=ov)
    assert ctrl["mpc.hp"] == 60 and ctrl["use_sim_time"] is True
    assert "command_timeout_s" not in ctrl
    for bad, msg in (("plant:nope=1", "no parameter"), ("pid:pid.kp=1", "node must be"),
                     ("plant:duration_s=abc", "expected a number"), ("plant", "NODE:NAME")):
        with pytest.raises(ValueError, match=msg):
            launch.parse_param_overrides([bad], "mpc")
    with pytest.raises(ValueError, match="hc"):
        launch.apply_scenario_overrides(Scenario(), launch.parse_param_overrides(
            ["controller:mpc.hc=100"], "mpc"))


def test_expected_matches_counts_every_endpoint():
    e = launch.expected_matches("mpc", "lockstep")
    assert e["plant"]["pub /flexmpc/measurement"] == 2          # observer, recorder
    assert e["plant"]["pub /clock"] == 4                        # 3 sim-time nodes + recorder
    assert e["controller"]["pub /flexmpc/torque_command"] == 3  # plant, observer, recorder
    assert e["recorder"]["sub /diagnostics"] == 4
    assert e["controller"]["sub /flexmpc/reference"] == 1       # the launcher
    r = launch.expected_matches("pid", "realtime")
    assert "pub /clock" not in r["plant"] and "observer" not in r
    assert r["pid"]["pub /flexmpc/torque_command"] == 2         # plant, recorder
    with pytest.raises(launch.LaunchError):
        launch.graph_nodes("none")


def test_expected_matches_of_the_composed_layout():
    """Observer and controller in one process hand estimates and commands over in-process:
    no subscription of theirs to each other's topic, the recorder still gets both."""
    e = launch.expected_matches("mpc", "realtime", layout="composed")
    assert "sub /flexmpc/state_estimate" not in e["controller"]
    assert "sub /flexmpc/torque_command" not in e["observer"]
    assert e["observer"]["pub /flexmpc/state_estimate"] == 1    # the recorder
    assert e["controller"]["pub /flexmpc/torque_command"] == 2  # plant, recorder
    assert launch.graph_processes("mpc", "composed") == {
        "recorder": ("recorder",), launch.COMPOSED: ("observer", "controller"), "plant": ("plant",)}
    assert launch.graph_processes("pid", "composed") == {
        "recorder": ("recorder",), "pid": ("pid",), "plant": ("plant",)}
    with pytest.raises(launch.LaunchError, match="layout"):
        launch.graph_processes("mpc", "threads")


def test_cpu_plan_separates_the_plant_from_the_controller_side():
    names = launch.graph_processes("mpc", "composed")
    assert launch.cpu_plan(names, [0, 1]) == {"recorder": 0, launch.COMPOSED: 1, "plant": 0}
    assert launch.cpu_plan(names, [4, 2, 7]) == {"recorder": 7, launch.COMPOSED: 4, "plant": 2}
    two = launch.graph_processes("mpc", "processes")
    assert launch.cpu_plan(two, [0, 1])["observer"] == launch.cpu_plan(two, [0,
                                                                             1])["controller"] == 1
    assert launch.cpu_plan(names, [3]) == {}


def test_domain_leases_are_exclusive():
    a = launch.lease_domain(probe_s=0.0, candidates=range(200, 206))
    b = launch.lease_domain(probe_s=0.0, candidates=range(200, 206))
    try:
        assert a.domain_id != b.domain_id
        with pytest.raises(launch.LaunchError, match="in use"):
            launch.lease_domain(a.domain_id)
    finally:
        a.release()
        b.release()
    c = launch.lease_domain(a.domain_id)  # free again
    c.release()
    env = launch.child_env(17)
    assert env["ROS_DOMAIN_ID"] == "17" and env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    with pytest.raises(launch.LaunchError, match="0..232"):
        launch.lease_domain(500)


def test_pid_config_replace_keeps_validation():
    with pytest.raises(ValueError):
        replace(PidConfig(), u_min_nm=6.0)
