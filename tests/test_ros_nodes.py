"""Node logic in this process (no spinning, no processes): bad inputs give the defined safe
behaviour, lockstep waits for the right command, the reference gates the controllers."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")

from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from flexmpc_ros.model.erls import ErlsModel  # noqa: E402
from flexmpc_ros.recording import content, topics  # noqa: E402
from flexmpc_ros.ros.codec import JointStateCodec  # noqa: E402
from flexmpc_ros.sim.closedloop import ControlLoop, Scenario, build_blocks  # noqa: E402

TOL = {"exact": 0.0}
MEAS = JointStateCodec(topics.MEASUREMENT_NAMES)
CMD = JointStateCodec(topics.COMMAND_NAMES)


#: domain id of this module's rclpy context (the ``ctx`` fixture of conftest.py)
RCLPY_DOMAIN_ID = 232


def _capture(node, attr="pub_cmd"):
    """Replace a publisher's publish with a list of decoded messages."""
    out = []
    pub = getattr(node, attr)
    codec = JointStateCodec(("x",))
    pub.publish = lambda data: out.append(codec.decode(data))
    return out


def _reference(node, q_ref):
    msg = JointState()
    msg.name = list(topics.COMMAND_NAMES)
    msg.position = [q_ref]
    node.reference._on_msg(msg)


def test_observer_lockstep_waits_for_the_previous_command(ctx):
    from flexmpc_ros.ros.observer_node import ObserverNode

    node = ObserverNode(context=ctx, start_parameter_services=False)
    est = _capture(node, "pub_est")
    ref = build_blocks(Scenario(), with_plant=False)
    ys = [np.array([0.001 * k, 1e-5 * k, 3e-6 * k]) for k in range(4)]   # [q, erls, chord]
    us = [0.5, -0.25, 1.0]
    try:
        node._on_measurement(MEAS.encode(0, ys[0]))             # first: no command needed
        assert len(est) == 1
        node._on_measurement(MEAS.encode(1_000_000, ys[1]))     # needs the command of t0
        assert len(est) == 1 and node.observer_step.pending is not None         # waits
        node.take_command(CMD.encode(0, None, None, [us[0]]))     # now it can go
        assert len(est) == 2 and node.observer_step.pending is None
        node.take_command(CMD.encode(1_000_000, None, None, [us[1]]))
        node._on_measurement(MEAS.encode(2_000_000, ys[2]))     # command already there
        assert len(est) == 3
        # the same estimates as the in-process loop
        ref.observer.step(ys[0][:2], 0.0)          # the observer uses [q, u10_erls]
        ref.observer.step(ys[1][:2], us[0])
        ref.observer.step(ys[2][:2], us[1])
        nominal = ErlsModel(ref.scenario.model)
        want = content.state_estimate(2_000_000, nominal, ref.observer)
        np.testing.assert_array_equal(est[-1].position, want["position"])
        np.testing.assert_array_equal(est[-1].velocity, want["velocity"])
        assert est[-1].stamp_ns == 2_000_000
        # old or repeated measurements are dropped; NaN is predict-only, still finite
        node._on_measurement(MEAS.encode(1_000_000, ys[1]))
        assert node.observer_step.n_dropped == 1 and len(est) == 3
        node.take_command(CMD.encode(2_000_000, None, None, [0.0]))
        node._on_measurement(MEAS.encode(3_000_000, [math.nan, 0.0, 0.0]))
        assert len(est) == 4 and node.observer_step.n_invalid == 1
        assert node.observer.n_predict_only == 1
        assert np.all(np.isfinite(est[-1].position)) and np.all(np.isfinite(est[-1].velocity))
        # wrong names or sizes, undecodable bytes: refused, no step, no estimate
        x_before = node.observer.x_hat.copy()
        node.take_command(CMD.encode(3_000_000, None, None, [0.0]))
        node._on_measurement(JointStateCodec(("crank",)).encode(4_000_000, [1.0]))
        node._on_measurement(MEAS.encode(4_000_000, []))
        node._on_measurement(b"\x00\x01\x00\x00\x01")
        assert len(est) == 4 and node.n_refused == 3 and node.observer_step.n_invalid == 1
        assert node.observer.n_predict_only == 1
        np.testing.assert_array_equal(node.observer.x_hat, x_before)
        node._on_measurement(MEAS.encode(4_000_000, ys[3]))   # the real one still goes through
        assert len(est) == 5 and est[-1].stamp_ns == 4_000_000
        assert not np.array_equal(node.observer.x_hat, x_before)
        node.take_command(CMD.encode(5, None, None, [math.inf]))  # refused, counted
        assert node.n_bad_commands == 1
    finally:
        node.destroy_node()


def test_observer_sync_timeout_uses_the_newest_command(ctx):
    from flexmpc_ros.ros.observer_node import ObserverNode

    node = ObserverNode(context=ctx, start_parameter_services=False,
                        parameter_overrides=[Parameter("sync_timeout_s", value=0.01)])
    est = _capture(node, "pub_est")
    try:
        node._on_measurement(MEAS.encode(0, [0.0, 0.0, 0.0]))
        node._on_measurement(MEAS.encode(1_000_000, [0.0, 0.0, 0.0]))
        assert node.observer_step.pending is not None
        time.sleep(0.02)
        node._on_timer()
        assert node.observer_step.pending is None and len(est) == 2
        assert node.observer_step.n_sync_miss == 1
    finally:
        node.destroy_node()


@pytest.mark.parametrize("acquire", [True, False])
def test_realtime_observer_acquires_the_crank_angle_from_its_first_measurement(ctx, acquire):
    """Started beside a plant at rest at 0.3 rad (a restart): with ``acquire`` the estimate
    is at rest there at once; without it, the filter starts from q0 = 0 and its first
    correction of that 0.3 rad innovation shows as a large crank rate the MPC would act on."""
    from flexmpc_ros.ros.observer_node import ObserverNode

    node = ObserverNode(context=ctx, start_parameter_services=False, parameter_overrides=[
        Parameter("mode", value="realtime"), Parameter("input_delay_steps", value=1),
        Parameter("acquire", value=acquire)])
    est = _capture(node, "pub_est")
    try:
        q_at, dq_at = [], []
        for _ in range(3):
            node._on_measurement(MEAS.encode(time.time_ns(), [0.3, 0.0, 0.0]))
            q_at.append(est[-1].position[0])
            dq_at.append(est[-1].velocity[0])
        if acquire:
            assert np.all(np.abs(np.array(q_at) - 0.3) < 1e-3), q_at
            assert node.observer_step.acquired_q_rad == 0.3
            assert np.all(np.abs(dq_at) < 1e-6), dq_at
        else:
            # the first corrections pull q most of the way (0.284 rad measured) with a rate
            assert np.all(np.abs(np.array(q_at) - 0.3) < 0.05), q_at
            assert node.observer_step.acquired_q_rad is None and np.max(np.abs(dq_at)) > 1.0, dq_at
    finally:
        node.destroy_node()


def test_mpc_node_answers_like_the_inprocess_loop_and_guards_inputs(ctx):
    from flexmpc_ros.ros.controller_node import MpcNode

    node = MpcNode(context=ctx, start_parameter_services=False)
    cmds = _capture(node)
    blocks = build_blocks(Scenario(), with_plant=False)
    loop = ControlLoop(blocks)
    nominal = ErlsModel(blocks.scenario.model)
    est_codec = JointStateCodec(content.state_estimate_names(nominal, blocks.observer))
    try:
        y = np.array([0.0, 0.0, 0.0])
        loop.command(y, 0.5)  # steps the reference observer too
        msg = content.state_estimate(0, nominal, blocks.observer)
        data = est_codec.encode(0, msg["position"], msg["velocity"])
        node.take_input(data)                      # lockstep, no reference yet: waits
        assert cmds == [] and node.controller_step.pending is not None
        _reference(node, 0.5)                     # the reference releases it
        assert len(cmds) == 1 and cmds[0].stamp_ns == 0
        assert cmds[0].effort[0] == loop.u_prev   # bit for bit the in-process command
        # wrong names -> the safe command (zero), stamped with the estimate's stamp
        bad = JointStateCodec(("q",)).encode(1_000_000, [0.0], [0.0])
        node.take_input(bad)
        assert cmds[-1].effort[0] == 0.0 and cmds[-1].stamp_ns == 1_000_000
        assert node.n_invalid == 1 and node.controller_step.n_safe == 1
        # a non-finite estimate: the MPC's own fallback, finite and within the limit
        pos = np.array(msg["position"])
        pos[0] = math.nan
        pos[1] = math.nan
        node.take_input(est_codec.encode(2_000_000, pos, msg["velocity"]))
        tau = cmds[-1].effort[0]
        assert math.isfinite(tau) and abs(tau) <= node.mpc.config.tau_max_nm
        assert node.mpc.n_invalid_inputs == 1
        # a reference that is not [crank] with one finite position is refused
        m = JointState()
        m.name = ["crank"]
        m.position = [math.nan]
        node.reference._on_msg(m)
        assert node.reference.n_refused == 1 and node.reference.q_ref_rad == 0.5
    finally:
        node.destroy_node()


def test_realtime_controller_answers_stale_estimates_with_the_safe_command(ctx):
    from flexmpc_ros.ros.controller_node import MpcNode

    node = MpcNode(context=ctx, start_parameter_services=False, parameter_overrides=[
        Parameter("mode", value="realtime"), Parameter("safe_command", value="hold"),
        # 50 ms: a fresh estimate stays fresh while the test process is preempted
        Parameter("stale_after_s", value=0.05)])
    cmds = _capture(node)
    blocks = build_blocks(Scenario(), with_plant=False)
    nominal = ErlsModel(blocks.scenario.model)
    est_codec = JointStateCodec(content.state_estimate_names(nominal, blocks.observer))
    msg = content.state_estimate(0, nominal, blocks.observer)
    try:
        now = time.time_ns()
        node.take_input(est_codec.encode(now, msg["position"], msg["velocity"]))
        assert cmds[-1].effort[0] == 0.0                     # no reference yet: safe
        assert node.controller_step.n_safe == 1
        _reference(node, 0.5)
        node.take_input(est_codec.encode(time.time_ns(), msg["position"], msg["velocity"]))
        fresh = cmds[-1].effort[0]
        assert fresh != 0.0
        old = time.time_ns() - 200_000_000  # 200 ms old
        node.take_input(est_codec.encode(old, msg["position"], msg["velocity"]))
        assert node.controller_step.n_stale == 1 and cmds[-1].effort[0] == fresh  # "hold"
        assert cmds[-1].stamp_ns == old
    finally:
        node.destroy_node()


def test_realtime_mpc_plans_from_the_plants_torque_when_it_is_not_its_last_command(ctx):
    """The estimate relays the torque in force at the plant (effort of its first joint): the
    plan starts from it, and while our last command differs (late, skipped, or the watchdog's
    zero in force) the next torque is within dtau_max of both, whichever is in force when it
    arrives; more than 2 dtau_max apart (no such torque): within dtau_max of the plant's."""
    from flexmpc_ros.ros.controller_node import MpcNode

    node = MpcNode(context=ctx, start_parameter_services=False, parameter_overrides=[
        Parameter("mode", value="realtime"), Parameter("mpc.dtau_max_nm", value=1.0),
        # 50 ms: a pause of the test between two estimates is no gap
        Parameter("stale_after_s", value=0.05)])
    cmds = _capture(node)
    blocks = build_blocks(Scenario(), with_plant=False)
    nominal = ErlsModel(blocks.scenario.model)
    names = content.state_estimate_names(nominal, blocks.observer)
    est_codec = JointStateCodec(names)
    msg = content.state_estimate(0, nominal, blocks.observer)

    def estimate(tau_plant):
        effort = np.zeros(len(names))
        effort[0] = tau_plant
        node.take_input(est_codec.encode(time.time_ns(), msg["position"], msg["velocity"],
                                        effort))
        return cmds[-1].effort[0]

    try:
        _reference(node, 0.5)
        taus = [estimate(0.0)]
        for _ in range(2):                                    # the plant follows the commands
            taus.append(estimate(taus[-1]))
        assert np.all(np.abs(np.diff([0.0, *taus])) <= 1.0 + 1e-9) and taus[-1] > 2.0, taus
        assert node.controller_step.n_plant_torque_plans == 0
        t4 = estimate(0.0)                                     # the watchdog's zero at the plant
        assert 0.0 < t4 <= 1.0 + 1e-9, t4                      # from 0, not from taus[-1]
        assert node.controller_step.n_plant_torque_plans == 1
        t5 = estimate(0.5 * t4)            # behind: t4 may still come; within 1 of both
        assert abs(t5 - t4) <= 1.0 + 1e-9 and abs(t5 - 0.5 * t4) <= 1.0 + 1e-9, (t4, t5)
        assert t5 > t4 - 1e-9                                  # still driving up
        assert node.controller_step.n_plant_torque_plans == 2
        t6 = estimate(math.nan)                                # no torque relayed: as before
        assert abs(t6 - t5) <= 1.0 + 1e-9 and node.controller_step.n_plant_torque_plans == 2
        for _ in range(2):
            t6 = estimate(t6)
        assert t6 > 2.0 and node.controller_step.n_plant_torque_plans == 2, t6
        # a stale estimate gets the safe zero; it answers an old stamp, the plant keeps t6
        node.take_input(est_codec.encode(time.time_ns() - 200_000_000, msg["position"],
                                        msg["velocity"], np.zeros(len(names))))
        assert cmds[-1].effort[0] == 0.0 and node.controller_step.n_stale == 1
        t7 = estimate(t6)
        assert t7 > 1.0 and abs(t7 - t6) <= 1.0 + 1e-9, (t6, t7)        # from t6, not from 0
        assert node.controller_step.n_plant_torque_plans == 3
        t8 = estimate(t6)                                      # t7 late: within 1 of t6 and t7
        assert abs(t8 - t6) <= 1.0 + 1e-9 and abs(t8 - t7) <= 1.0 + 1e-9, (t6, t7, t8)
        assert node.controller_step.n_resumes == 0
        t8 = estimate(0.0)                     # the watchdog's zero again: room below 5 N m
        assert 0.0 < t8 <= 1.0 + 1e-9, t8
        # after a gap in the estimates our last command is too old to be applied: only the
        # plant's torque bounds the move (t8 + 1.5 reported: up to t8 + 2.5, not t8 + 1)
        time.sleep(0.12)
        t9 = estimate(t8 + 1.5)
        assert node.controller_step.n_resumes == 1
        assert t9 > t8 + 1.0 + 1e-6 and abs(t9 - (t8 + 1.5)) <= 1.0 + 1e-9, (t8, t9)
    finally:
        node.destroy_node()


def test_pid_node_matches_the_inprocess_pid_and_guards_inputs(ctx):
    from flexmpc_ros.ros.pid_node import PidNode

    node = PidNode(context=ctx, start_parameter_services=False)
    cmds = _capture(node)
    ref = build_blocks(Scenario(controller="pid"), with_plant=False).pid
    try:
        _reference(node, 0.5)
        for k, q in enumerate([0.0, 0.01, 0.03]):
            node.take_input(MEAS.encode(k * 1_000_000, [q, 0.0, 0.0]))
            assert cmds[-1].effort[0] == ref.step(0.5, q, 1e-3)
        node.take_input(JointStateCodec(("crank",)).encode(9, [0.1]))   # wrong names
        assert cmds[-1].effort[0] == 0.0 and node.n_invalid == 1
        node.take_input(MEAS.encode(10, [math.nan, 0.0, 0.0]))                # PID holds its output
        assert cmds[-1].effort[0] == ref.last_output_nm and node.pid.n_invalid_inputs == 1
    finally:
        node.destroy_node()


def test_deferred_statuses_go_out_in_the_slack_one_per_period_or_from_the_next_timer(ctx):
    from flexmpc_ros.ros import diagnostics as diag_mod
    from flexmpc_ros.ros.diagnostics import OK, Diagnostics, publish_due

    nodes = [rclpy.create_node(f"slack_{k}", context=ctx) for k in range(2)]
    try:
        diags = [Diagnostics(n, lambda: (OK, "ok", {}), period_s=60.0, deferred=True)
                 for n in nodes]
        assert not diag_mod._DUE
        for d in diags:                 # both periods come: marked due, nothing sent
            d._on_period()
        assert [d.published for d in diags] == [0, 0]
        publish_due()                   # one control period's slack: the first one only
        assert [d.published for d in diags] == [1, 0]
        publish_due()
        assert [d.published for d in diags] == [1, 1]
        publish_due()                   # nothing due
        assert [d.published for d in diags] == [1, 1]
        diags[0]._on_period()           # due, then a whole period without slack: the timer
        diags[0]._on_period()           # sends it itself
        assert diags[0].published == 2 and not diag_mod._DUE
        immediate = Diagnostics(nodes[1], lambda: (OK, "ok", {}), period_s=60.0)
        immediate._on_period()          # not deferred (lockstep): at once
        assert immediate.published == 1 and not diag_mod._DUE
    finally:
        diag_mod._DUE.clear()
        for n in nodes:
            n.destroy_node()


def _realtime_plant(ctx, first_command_s: float, control_dt_s: float = 1e-3):
    """A realtime plant started by trigger, with its measurements and states captured."""
    from flexmpc_ros.ros.plant_node import PlantNode

    node = PlantNode(context=ctx, start_parameter_services=False, parameter_overrides=[
        Parameter("mode", value="realtime"), Parameter("start", value="trigger"),
        Parameter("first_command_s", value=first_command_s),
        Parameter("control_dt_s", value=control_dt_s)])
    return node, _capture(node, "pub_meas"), _capture(node, "pub_state")


def test_realtime_plant_applies_a_command_from_the_next_control_instant(ctx):
    """At 100 Hz (10 plant ticks per control period) a command that arrives right after its
    measurement takes effect at the next control instant, one control period after the
    measurement, as the observer (input_delay_steps = 1) and the MPC (delay_steps = 1) are
    told; applied from the next tick instead, the MPC of the realtime graph at 100 Hz went
    unstable (overshoot 9.6 %)."""
    node, meas, states = _realtime_plant(ctx, first_command_s=0.0, control_dt_s=0.01)
    try:
        node._begin()
        node._on_tick()                                  # tick 0: a measurement
        assert len(meas) == 1 and states[0].effort[0] == 0.0
        node._on_command(CMD.encode(meas[0].stamp_ns, None, None, [2.0]))
        for _ in range(9):                               # ticks 1-9: the previous torque
            node._on_tick()
        assert len(meas) == 1 and [st.effort[0] for st in states] == [0.0] * 10
        node._on_command(CMD.encode(meas[0].stamp_ns - 1, None, None, [4.0]))   # older
        node._on_tick()                                  # tick 10: the next instant
        assert len(meas) == 2 and states[10].effort[0] == 2.0
        assert meas[1].effort[0] == 2.0                  # the torque in force it reports
        assert states[10].position[-1] == pytest.approx(0.01)   # the command's age
        assert node.n_not_on_time == 0 and node.n_late == 0
    finally:
        node.destroy_node()


def test_realtime_plant_holds_its_run_until_the_loop_keeps_up(ctx):
    """With ``first_command_s`` the realtime plant publishes its resting measurement each
    period without stepping; answers to older pre-run measurements (a controller side working
    off its queue) keep it waiting, the newest answer being the command in force; an answer to
    the newest measurement starts the run at the next tick, which applies it one period old;
    an answer to a pre-run measurement after that changes nothing."""
    node, meas, states = _realtime_plant(ctx, first_command_s=30.0)
    try:
        node._begin()
        for _ in range(3):
            node._on_tick()
        assert len(meas) == 3 and not states and node.i == 0 and node.prerun
        assert node._status()[1] == "waiting for the first command"
        node._on_command(CMD.encode(meas[0].stamp_ns, None, None, [1.5]))
        node._on_command(CMD.encode(meas[1].stamp_ns, None, None, [9.0]))    # clamped to 5
        node._on_tick()                                  # still behind: one more measurement
        assert node.prerun and len(meas) == 4 and not states and node.u == 5.0
        assert node.n_clamped == 1                       # the clamp is counted
        assert node._status()[1] == "waiting for the answer to the newest measurement"
        node._on_command(CMD.encode(meas[3].stamp_ns, None, None, [-2.0]))   # caught up
        node._on_command(CMD.encode(meas[2].stamp_ns, None, None, [3.0]))    # older: no
        assert node.n_prerun_answers == 3 and sum(node.counts.values()) == 0
        node._on_tick()                                  # tick 0 of the run
        assert not node.prerun and node.i == 1 and len(states) == 1 and len(meas) == 5
        assert states[0].effort[0] == -2.0                # the applied torque
        age = states[0].position[-1]                     # crank_command: the command's age
        assert age == pytest.approx(1e-3)
        node._on_command(CMD.encode(meas[3].stamp_ns, None, None, [4.0]))    # too late
        assert node.u == -2.0 and node.n_prerun_answers == 4
        assert node.n_watchdog_ticks == 0 and node.n_not_on_time == 0
    finally:
        node.destroy_node()


def test_realtime_plant_starts_with_the_newest_answer_when_the_loop_never_keeps_up(ctx):
    node, meas, states = _realtime_plant(ctx, first_command_s=0.01)
    try:
        node._begin()
        node._on_tick()
        node._on_tick()
        node._on_command(CMD.encode(meas[0].stamp_ns, None, None, [1.0]))    # one behind
        assert node.prerun and not states
        time.sleep(0.02)
        node._on_tick()                                  # the wait is over: the run starts
        assert not node.prerun and len(states) == 1 and states[0].effort[0] == 1.0
    finally:
        node.destroy_node()


def test_realtime_plant_starts_without_a_command_after_first_command_s(ctx):
    node, meas, states = _realtime_plant(ctx, first_command_s=0.01)
    try:
        node._begin()
        node._on_tick()
        assert node.prerun and not states and len(meas) == 1
        time.sleep(0.02)
        node._on_tick()                                  # the wait is over: the run starts
        assert not node.prerun and node.i == 1 and len(states) == 1
        assert node.u == 0.0
    finally:
        node.destroy_node()


def test_per_period_publishers_keep_a_short_reliable_history(ctx):
    """Every 1 kHz publisher keeps PUBLISHER_DEPTH messages for its reliable readers: more
    than the 10 ms a depth of 10 covers, so that a recorder whose middleware threads fall behind
    gets resends, and at most 100, because a reader's bulk acknowledgement removes that many
    messages from the writer's history with a linear search each (1000 of them stalled the
    writing process for about 3 ms every 0.92 s: docs/performance.md, "Acknowledgements")."""
    from rclpy.qos import HistoryPolicy, ReliabilityPolicy

    from flexmpc_ros.ros.controller_node import MpcNode
    from flexmpc_ros.ros.observer_node import ObserverNode
    from flexmpc_ros.ros.plant_node import PlantNode
    from flexmpc_ros.ros.qos import PUBLISHER_DEPTH

    assert 10 < PUBLISHER_DEPTH <= 100
    nodes = [PlantNode(context=ctx, start_parameter_services=False),
             ObserverNode(context=ctx, start_parameter_services=False),
             MpcNode(context=ctx, start_parameter_services=False)]
    try:
        pubs = [nodes[0].pub_meas, nodes[0].pub_state, nodes[1].pub_est, nodes[2].pub_cmd]
        for pub in pubs:
            q = pub.qos_profile
            want = (HistoryPolicy.KEEP_LAST, PUBLISHER_DEPTH, ReliabilityPolicy.RELIABLE)
            assert (q.history, q.depth, q.reliability) == want, pub.topic_name
    finally:
        for n in nodes:
            n.destroy_node()
