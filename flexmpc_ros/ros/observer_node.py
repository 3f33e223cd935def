"""observer_node: the Kalman observer on the ROS 2 graph.

Runs the :class:`~flexmpc_ros.control.observer.KalmanObserver` that ``build_blocks`` creates for
the scenario (the nominal model linearized at ``q0_rad``, discretized at ``control_dt_s``,
reset to rest at q0). For every measurement ``y_k`` it steps
``observer.step(y_k, u_{k-1-d})`` and publishes the estimate with the measurement's stamp.

- subscribes ``/flexmpc/measurement`` and ``/flexmpc/torque_command`` (the commands, kept by
  stamp: the command stamped ``t_j`` is the torque that answered ``y_j``);
- publishes ``/flexmpc/state_estimate`` (:func:`flexmpc_ros.recording.content.state_estimate`)
  and ``/diagnostics``.

The timing rules below are those of :class:`~flexmpc_ros.sim.loop.ObserverStep`, which this
node calls with each decoded message (and publishes what it emits).

Input of the prediction: the command that answered the measurement ``1 + input_delay_steps``
before this one (the first measurement predicts with zero torque). In ``lockstep`` the plant
applies each command in its own period (``input_delay_steps = 0``); if the command has not
arrived yet when the next measurement does (two topics, no ordering between them), the
measurement waits for it up to ``sync_timeout_s`` (then the newest command known is used and a
sync miss counted). In ``realtime`` the plant applies a command from the next control instant
on, so ``input_delay_steps = 1`` matches it; nothing waits there.

Start (``realtime``, ``acquire``): the first valid measurement sets the prior's crank angle, so
that an observer started beside a running plant (a restart after a crash) does not begin at q0
with an error the MPC would act on.

Bad input: a message that does not decode, or has the wrong names or sizes, is refused
(counted, WARN) and does not step the observer: it is no sample of the plant's sensors, and
stepping on it would run the observer's clock ahead of the plant's (a stray publisher at the
plant's rate would double it). A measurement with non-finite values (a sensor dropout) gives a
predict-only step (counted, WARN); in ``realtime`` so does one older than ``stale_after_s``
(its stamp against the wall clock). Measurements not newer than the last one are dropped
(counted). The estimate never becomes non-finite (the observer guards its update).
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, field

import numpy as np
from rclpy.clock import Clock, ClockType
from sensor_msgs.msg import JointState

from ..config import validate_fields
from ..recording import content, topics
from ..sim.loop import ObserverStep
from .codec import MEASUREMENT_LAYOUT, CdrError, JointStateCodec
from .diagnostics import OK, WARN, CounterReport, Diagnostics, endpoint_counts, publish_due
from .node import MODES, FlexNode, run_node, wall_ns
from .params import ConfigParameters, ScenarioParameters
from .qos import QOS_OVERRIDES, pub_qos, qos
from .statistics import RateMeter, Samples


@dataclass(frozen=True)
class ObserverNodeConfig:
    """Operation of :class:`ObserverNode` (the filter's tuning is ``observer.*``)."""

    mode: str = field(default="lockstep", metadata={
        "doc": "lockstep (wait for the command of the previous period) or realtime",
        "unit": "", "choices": MODES})
    input_delay_steps: int = field(default=0, metadata={
        "doc": "periods between a measurement and the period its command is applied in "
        "(0 lockstep, 1 realtime)", "unit": "steps", "min": 0, "max": 1})
    sync_timeout_s: float = field(default=1.0, metadata={
        "doc": "lockstep: how long a measurement waits for the previous period's command",
        "unit": "s", "min": 1e-4, "max": 3600.0})
    stale_after_s: float = field(default=0.01, metadata={
        "doc": "realtime: a measurement older than this (stamp vs wall clock) is not used "
        "(predict only); no measurement for this long is reported stale", "unit": "s",
        "min": 1e-4, "max": 60.0})
    diagnostics_period_s: float = field(default=0.2, metadata={
        "doc": "period of the /diagnostics status (wall time)", "unit": "s", "min": 0.01,
        "max": 60.0})
    acquire: bool = field(default=True, metadata={
        "doc": "realtime: the first valid measurement sets the estimate's crank angle (at "
        "rest) before the first step, so that an observer started beside a running plant (a "
        "restart) begins where the plant is", "unit": ""})

    def __post_init__(self):
        validate_fields(self)


class ObserverNode(FlexNode):
    """Kalman observer node (module docstring).

    Parameters
    ----------
    estimate_sink : callable, optional
        Composed with the controller in one process (:mod:`flexmpc_ros.ros.composed`): each
        estimate is handed to ``estimate_sink(stamp, x_hat, tau_plant)`` before it is
        published, so the controller answers without a middleware hop.
    local_commands : bool
        Composed: the controller hands its commands to :meth:`note_command`; no
        ``/flexmpc/torque_command`` subscription.
    """

    def __init__(self, estimate_sink=None, local_commands: bool = False, **kwargs):
        super().__init__("observer", **kwargs)
        self._sink = estimate_sink
        from ..model.erls import ErlsModel
        from ..sim.closedloop import build_blocks

        self.node_params = ConfigParameters(
            self, ObserverNodeConfig, read_only=("mode", "diagnostics_period_s"))
        self.scenario_params = ScenarioParameters.for_node(self, "observer", "mpc")
        self.cfg = self.node_params.config
        self.realtime = self.cfg.mode == "realtime"
        scenario = self.scenario_params.scenario
        blocks = build_blocks(scenario, with_plant=False)
        self.observer = blocks.observer
        self.observer_step = ObserverStep(
            self.observer, realtime=self.realtime, q_index=blocks.model_sys.state_index("q"),
            emit=self._publish)
        self._configure(self.cfg)
        self._rows = [0, scenario.measured_index]      # of the plant's measurement
        self.nominal = ErlsModel(scenario.model)
        self.est_layout = content.StateEstimateLayout(self.nominal, self.observer)
        self.est_names = self.est_layout.names
        self.meas_codec = JointStateCodec(topics.MEASUREMENT_NAMES)
        # fields of MEASUREMENT_LAYOUT.unpack: the stamp, the positions, then the efforts
        self._u_field = 1 + self._rows[1]     # the vibration output used
        self._tau_field = 1 + len(topics.MEASUREMENT_NAMES)   # the torque in force
        self.cmd_codec = JointStateCodec(topics.COMMAND_NAMES)
        self.est_codec = JointStateCodec(self.est_names)

        qo = QOS_OVERRIDES()
        self.pub_est = self.create_publisher(
            JointState, topics.node_topic(topics.STATE_ESTIMATE),
            pub_qos(topics.STATE_ESTIMATE), qos_overriding_options=qo)
        self.sub_meas = self.create_subscription(
            JointState, topics.node_topic(topics.MEASUREMENT), self._on_measurement,
            qos(topics.MEASUREMENT, mode=self.cfg.mode, control_reader=True), raw=True,
            qos_overriding_options=qo)
        self.sub_cmd = None if local_commands else self.create_subscription(
            JointState, topics.node_topic(topics.TORQUE_COMMAND), self.take_command,
            qos(topics.TORQUE_COMMAND, mode=self.cfg.mode, control_reader=True), raw=True,
            qos_overriding_options=qo)

        self.last_rx = None
        self.n_refused = 0                  # not decodable, wrong names or sizes: no step
        self.n_bad_commands = 0
        self._effort = np.zeros(len(self.est_names))  # [torque in force at the plant, 0 ...]
        self._t_step = 0.0                  # perf_counter at the input being stepped
        self._acquired_logged = False
        self.rate = RateMeter()
        self.step_time = Samples(2000)
        self._counters = CounterReport()
        subs = {topics.MEASUREMENT: self.sub_meas}
        if self.sub_cmd is not None:
            subs[topics.TORQUE_COMMAND] = self.sub_cmd
        self.diagnostics = Diagnostics(
            self, self._status, self.cfg.diagnostics_period_s,
            endpoint_counts({topics.STATE_ESTIMATE: self.pub_est}, subs), deferred=self.realtime)
        self._timer = self.create_timer(0.01, self._on_timer,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(
            f"{self.cfg.mode} observer, {self.observer.nstates} states, period "
            f"{scenario.control_dt_s * 1e3:g} ms")

    def _configure(self, cfg: ObserverNodeConfig) -> None:
        """Apply the node's operation parameters to its observer step."""
        step = self.observer_step
        step.input_delay_steps = cfg.input_delay_steps
        step.sync_timeout_s = cfg.sync_timeout_s
        step.stale_after_s = cfg.stale_after_s
        step.acquire = cfg.acquire

    def _now_ns(self) -> int:
        """The time of arrival: the stamps' clock in realtime; lockstep only measures the
        sync deadline with it."""
        return wall_ns() if self.realtime else time.monotonic_ns()

    # ------------------------------------------------------------------ inputs
    def take_command(self, data: bytes) -> None:
        """A serialized torque command from the ``/flexmpc/torque_command`` subscription."""
        try:
            m = self.cmd_codec.decode(data)
        except CdrError:
            self.n_bad_commands += 1
            return
        if m.names != topics.COMMAND_NAMES or m.effort.shape[0] != 1:
            self.n_bad_commands += 1
            return
        self.note_command(m.stamp_ns, float(m.effort[0]))

    def note_command(self, stamp: int, tau: float) -> None:
        """The torque ``tau`` commanded for the measurement stamped ``stamp`` (from the topic,
        or handed over by the controller composed with this node)."""
        if self.observer_step.pending is not None:
            self._t_step = time.perf_counter()      # the command may release a measurement
        if not self.observer_step.note_command(stamp, tau):
            self.n_bad_commands += 1

    def _on_measurement(self, data: bytes) -> None:
        v = MEASUREMENT_LAYOUT.unpack(data)   # the plant's layout, parsed without numpy
        if v is None:
            parsed = self._parse_measurement(data)
            if parsed is None:
                return
            stamp, y, tau = parsed
        else:
            stamp, y, tau = v[0], np.array((v[1], v[self._u_field])), v[self._tau_field]
        self.last_rx = time.monotonic()
        self._t_step = time.perf_counter()
        self.observer_step.measurement(stamp, y, tau, self._now_ns())
        if self.realtime:       # the period's work is done (composed: the command too)
            publish_due()

    def _parse_measurement(self, data: bytes):
        """``(stamp_ns, y, tau_plant_nm)`` of a measurement in any other layout; None (and
        counted) if it is not one: not decodable, other names, or not a position per name."""
        try:
            m = self.meas_codec.decode(data)
        except CdrError:
            self.n_refused += 1
            return None  # no stamp to answer with
        if (m.names != topics.MEASUREMENT_NAMES
                or m.position.shape[0] != len(topics.MEASUREMENT_NAMES)):
            self.n_refused += 1
            return None
        y = np.array(m.position[self._rows], dtype=float)    # [q, the vibration output used]
        tau = (float(m.effort[0]) if m.effort.shape[0] == len(topics.MEASUREMENT_NAMES)
               else math.nan)
        return m.stamp_ns, y, tau

    def _on_timer(self) -> None:
        upd = self.node_params.take_update()
        if upd is not None:
            self.cfg = upd
            self._configure(upd)
        if self.observer_step.pending is None:
            return
        self._t_step = time.perf_counter()
        need = self.observer_step.poll(self._now_ns())
        if need is not None:
            self.get_logger().warning(
                f"no command stamped {need} ns within {self.cfg.sync_timeout_s:g} s: "
                "predicting with the newest one")

    # ------------------------------------------------------------------ output
    def _publish(self, est) -> None:
        """Publish the estimate ``est`` (:class:`~flexmpc_ros.sim.loop.Estimate`) with the
        torque in force at the plant as the effort of its first joint; composed, the
        controller gets it first."""
        acquired = self.observer_step.acquired_q_rad
        if acquired is not None and not self._acquired_logged:
            self._acquired_logged = True
            self.get_logger().info(f"estimate acquired at q = {acquired:.6g} rad")
        if self._sink is not None:
            self._sink(est.stamp_ns, est.x_hat, est.tau_plant_nm)
        pos, vel = self.est_layout.arrays(est.x_hat)
        self._effort[0] = est.tau_plant_nm
        self.pub_est.publish(self.est_codec.encode(est.stamp_ns, pos, vel, self._effort))
        now = time.perf_counter()
        self.step_time.add(now - self._t_step)     # since the input, or the last estimate
        self._t_step = now
        self.rate.tick()

    # ------------------------------------------------------------------ diagnostics
    def _status(self):
        st = self.step_time.stats(1e6)
        step = self.observer_step
        values = {
            "mode": self.cfg.mode,
            "estimates": step.n_estimates,
            "acquired_q_rad": math.nan if step.acquired_q_rad is None else step.acquired_q_rad,
            "rate_hz": self.rate.rate_hz(),
            "predict_only": self.observer.n_predict_only,
            "invalid_measurements": step.n_invalid,
            "stale_measurements": step.n_stale,
            "dropped_out_of_order": step.n_dropped,
            "refused_measurements": self.n_refused,
            "sync_waits": step.n_sync_wait,
            "sync_misses": step.n_sync_miss,
            "invalid_commands": self.n_bad_commands,
            "step_median_us": st["median"],
            "step_p99_us": st["p99"],
            "spectral_radius": float(self.observer.spectral_radius),
        }
        age, any_rx = self.input_age_s(self.last_rx)
        values["measurement_age_s"] = age if any_rx else math.nan
        # lockstep measurements pause whenever the plant waits: staleness is a realtime notion
        if self.realtime and age > max(self.cfg.stale_after_s, 0.5):
            since = "" if any_rx else " (none since the start)"
            return WARN, f"stale input: no measurement for {age:.2f} s{since}", values
        now = {k: values[k] for k in ("invalid_measurements", "stale_measurements",
                                      "refused_measurements", "dropped_out_of_order",
                                      "sync_misses", "invalid_commands")}
        news = self._counters.news(now)
        if news is not None:
            return WARN, news, values
        if not step.n_estimates:
            return OK, "waiting for measurements", values
        return OK, "estimating", values


def main(args=None) -> int:
    """Entry point of the ``observer_node`` executable."""
    return run_node(ObserverNode, args)


if __name__ == "__main__":
    sys.exit(main())
