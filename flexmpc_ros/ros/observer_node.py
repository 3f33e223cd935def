"""observer_node: the Kalman observer on the ROS 2 graph.

Runs the :class:`~flexmpc_ros.control.observer.KalmanObserver` that ``build_blocks`` creates for
the scenario (the nominal model linearized at ``q0_rad``, discretized at ``control_dt_s``,
reset to rest at q0). For every measurement ``y_k`` it steps
``observer.step(y_k, u_{k-1-d})`` and publishes the estimate with the measurement's stamp.

- subscribes ``/flexmpc/measurement`` and ``/flexmpc/torque_command`` (the commands, kept by
  stamp: the command stamped ``t_j`` is the torque that answered ``y_j``);
- publishes ``/flexmpc/state_estimate`` (:func:`flexmpc_ros.recording.content.state_estimate`)
  and ``/diagnostics``.

Input of the prediction: the command that answered the measurement ``1 + input_delay_steps``
before this one (the first measurement predicts with zero torque). In ``lockstep`` the plant
applies each command in its own period (``input_delay_steps = 0``); if the command has not
arrived yet when the next measurement does (two topics, no ordering between them), the
measurement waits for it up to ``sync_timeout_s`` (then the newest command known is used and a
sync miss counted). In ``realtime`` the plant applies a command from its next tick on, so
``input_delay_steps = 1`` matches it; nothing waits there.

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
from collections import OrderedDict, deque
from dataclasses import dataclass, field

import numpy as np
from rclpy.clock import Clock, ClockType
from sensor_msgs.msg import JointState

from ..recording import content
from ..recording import topics as T
from . import common
from .codec import CdrError, JointStateCodec
from .common import (
    MODES,
    OK,
    WARN,
    Diagnostics,
    FlexNode,
    RateMeter,
    Samples,
    endpoint_counts,
    pub_qos,
    qos,
    run_node,
    wall_ns,
)
from .params import NODE_SCALARS, ConfigParameters, ScenarioParameters


@dataclass(frozen=True)
class ObserverNodeConfig:
    """Operation of :class:`ObserverNode` (the filter's tuning is ``observer.*``)."""

    mode: str = field(default="lockstep", metadata={
        "doc": "lockstep (wait for the command of the previous period) or realtime",
        "unit": ""})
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
        if self.mode not in MODES:
            raise ValueError(f"ObserverNodeConfig.mode must be one of {MODES}, got {self.mode!r}")
        for n in ("sync_timeout_s", "stale_after_s", "diagnostics_period_s"):
            v = getattr(self, n)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"ObserverNodeConfig.{n} must be a positive number, got {v!r}")
        if self.input_delay_steps not in (0, 1):
            raise ValueError("ObserverNodeConfig.input_delay_steps must be 0 or 1, got "
                             f"{self.input_delay_steps}")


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
        self.scenario_params = ScenarioParameters(
            self, "mpc", NODE_SCALARS["observer"], model=True, observer=True)
        self.cfg = self.node_params.config
        self.realtime = self.cfg.mode == "realtime"
        scenario = self.scenario_params.scenario
        blocks = build_blocks(scenario, with_plant=False)
        self.observer = blocks.observer
        self._x0 = np.array(self.observer.x_hat)            # the prior: rest at q0
        self._i_q = blocks.model_sys.state_index("q")
        self._rows = [0, scenario.measured_index]      # of the plant's measurement
        self.acquired_q: float | None = None
        self.nominal = ErlsModel(scenario.model)
        self.est_layout = content.StateEstimateLayout(self.nominal, self.observer)
        self.est_names = self.est_layout.names
        self.meas_codec = JointStateCodec(T.MEASUREMENT_NAMES)
        self.cmd_codec = JointStateCodec(T.COMMAND_NAMES)
        self.est_codec = JointStateCodec(self.est_names)

        qo = common.QOS_OVERRIDES()
        self.pub_est = self.create_publisher(
            JointState, T.node_topic(T.STATE_ESTIMATE), pub_qos(T.STATE_ESTIMATE),
            qos_overriding_options=qo)
        self.sub_meas = self.create_subscription(
            JointState, T.node_topic(T.MEASUREMENT), self._on_measurement,
            qos(T.MEASUREMENT, mode=self.cfg.mode, control_reader=True), raw=True,
            qos_overriding_options=qo)
        self.sub_cmd = None if local_commands else self.create_subscription(
            JointState, T.node_topic(T.TORQUE_COMMAND), self.take_command,
            qos(T.TORQUE_COMMAND, mode=self.cfg.mode, control_reader=True), raw=True,
            qos_overriding_options=qo)

        self.commands: OrderedDict[int, float] = OrderedDict()
        self.stamps: deque[int] = deque(maxlen=4)   # stamps of the processed measurements
        self.u_prev = 0.0
        self.pending: tuple[int, np.ndarray | None, float] | None = None
        self.pending_deadline = 0.0
        self.last_rx = None
        self.n_meas = 0
        self.n_invalid = 0
        self.n_stale = 0
        self.n_dropped = 0
        self.n_refused = 0                  # not decodable, wrong names or sizes: no step
        self._effort = np.zeros(len(self.est_names))  # [torque in force at the plant, 0 ...]
        self.n_sync_wait = 0
        self.n_sync_miss = 0
        self.n_bad_commands = 0
        self.rate = RateMeter()
        self.step_time = Samples(2000)
        self._last_report: dict[str, int] = {}
        subs = {T.MEASUREMENT: self.sub_meas}
        if self.sub_cmd is not None:
            subs[T.TORQUE_COMMAND] = self.sub_cmd
        self.diagnostics = Diagnostics(
            self, self._status, self.cfg.diagnostics_period_s,
            endpoint_counts({T.STATE_ESTIMATE: self.pub_est}, subs))
        self._timer = self.create_timer(0.01, self._on_timer,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(
            f"{self.cfg.mode} observer, {self.observer.nstates} states, period "
            f"{scenario.control_dt_s * 1e3:g} ms")

    # ------------------------------------------------------------------ inputs
    def take_command(self, data: bytes) -> None:
        """A serialized torque command from the ``/flexmpc/torque_command`` subscription."""
        try:
            m = self.cmd_codec.decode(data)
        except CdrError:
            self.n_bad_commands += 1
            return
        if m.names != T.COMMAND_NAMES or m.effort.shape[0] != 1:
            self.n_bad_commands += 1
            return
        self.note_command(m.stamp_ns, float(m.effort[0]))

    def note_command(self, stamp: int, tau: float) -> None:
        """The torque ``tau`` commanded for the measurement stamped ``stamp`` (from the topic,
        or handed over by the controller composed with this node)."""
        if not math.isfinite(tau):
            self.n_bad_commands += 1
            return
        self.commands[stamp] = tau
        while len(self.commands) > 64:
            self.commands.popitem(last=False)
        if self.pending is not None and self._needed_stamp() == stamp:
            self.pending, pending = None, self.pending
            self._process(*pending)

    def _on_measurement(self, data: bytes) -> None:
        try:
            m = self.meas_codec.decode(data)
        except CdrError:
            self.n_refused += 1
            return  # no stamp to answer with
        if m.names != T.MEASUREMENT_NAMES or m.position.shape[0] != len(T.MEASUREMENT_NAMES):
            self.n_refused += 1
            return
        self.last_rx = time.monotonic()
        stamp = m.stamp_ns
        last = self.pending[0] if self.pending is not None else (
            self.stamps[-1] if self.stamps else None)
        if last is not None and stamp <= last:
            self.n_dropped += 1
            return
        y = np.array(m.position[self._rows], dtype=float)    # [q, the vibration output used]
        tau = float(m.effort[0]) if m.effort.shape[0] == len(T.MEASUREMENT_NAMES) else math.nan
        if self.realtime and (wall_ns() - stamp) * 1e-9 > self.cfg.stale_after_s:
            self.n_stale += 1
            y = None
        if self.pending is not None:  # a newer measurement: stop waiting for the old one
            self.n_sync_miss += 1
            self.pending, pending = None, self.pending
            self._process(*pending)
        need = self._needed_stamp()
        if not self.realtime and need is not None and need not in self.commands:
            self.n_sync_wait += 1
            self.pending = (stamp, y, tau)
            self.pending_deadline = time.monotonic() + self.cfg.sync_timeout_s
            return
        self._process(stamp, y, tau)

    def _needed_stamp(self) -> int | None:
        """Stamp of the command held over the period before the next measurement."""
        d = self.cfg.input_delay_steps
        if len(self.stamps) < 1 + d:
            return None
        return self.stamps[-1 - d]

    def _on_timer(self) -> None:
        upd = self.node_params.take_update()
        if upd is not None:
            self.cfg = upd
        if self.pending is not None and time.monotonic() > self.pending_deadline:
            self.n_sync_miss += 1
            self.pending, pending = None, self.pending
            self.get_logger().warning(
                f"no command stamped {self._needed_stamp()} ns within "
                f"{self.cfg.sync_timeout_s:g} s: predicting with the newest one")
            self._process(*pending)

    # ------------------------------------------------------------------ step
    def _process(self, stamp: int, y: np.ndarray | None, tau_plant: float = math.nan) -> None:
        """One observer step on the measurement stamped ``stamp`` (``y`` None: predict only);
        publish the estimate with ``tau_plant`` (the torque in force at the plant when it
        measured) as the effort of its first joint."""
        need = self._needed_stamp()
        if need is not None:
            u = self.commands.get(need)
            if u is None:  # not there: the newest command known before it, else the last one
                older = [s for s in self.commands if s <= need]
                u = self.commands[older[-1]] if older else self.u_prev
            self.u_prev = u
        t0 = time.perf_counter()
        if (self.realtime and self.cfg.acquire and self.acquired_q is None and y is not None
                and np.all(np.isfinite(y))):
            # start where the plant is: at rest at the measured crank angle (the encoder reads
            # q + uA; uA is zero at rest), then the first step corrects that prior
            x0 = self._x0.copy()
            x0[self._i_q] = float(y[0])
            self.observer.reset(x0)
            self.acquired_q = float(y[0])
            self.get_logger().info(f"estimate acquired at q = {self.acquired_q:.6g} rad")
        if y is None:
            self.n_invalid += 1
            self.observer.step_predict_only(self.u_prev)
        else:
            self.observer.step(y, self.u_prev)
            if self.observer.last_step_predict_only:
                self.n_invalid += 1
        x_hat = self.observer.x_hat
        if self._sink is not None:
            self._sink(stamp, x_hat, tau_plant)    # the controller answers first, then the topic
        pos, vel = self.est_layout.arrays(x_hat)
        self._effort[0] = tau_plant
        self.pub_est.publish(self.est_codec.encode(stamp, pos, vel, self._effort))
        self.step_time.add(time.perf_counter() - t0)
        self.stamps.append(stamp)
        self.n_meas += 1
        self.rate.tick()

    # ------------------------------------------------------------------ diagnostics
    def _status(self):
        st = self.step_time.stats(1e6)
        values = {
            "mode": self.cfg.mode,
            "estimates": self.n_meas,
            "acquired_q_rad": math.nan if self.acquired_q is None else self.acquired_q,
            "rate_hz": self.rate.rate_hz(),
            "predict_only": self.observer.n_predict_only,
            "invalid_measurements": self.n_invalid,
            "stale_measurements": self.n_stale,
            "dropped_out_of_order": self.n_dropped,
            "refused_measurements": self.n_refused,
            "sync_waits": self.n_sync_wait,
            "sync_misses": self.n_sync_miss,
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
        news = {k: v - self._last_report.get(k, 0) for k, v in now.items()}
        self._last_report = now
        if any(v > 0 for v in news.values()):
            parts = [f"{v} {k.replace('_', ' ')}" for k, v in news.items() if v > 0]
            return WARN, "since last report: " + ", ".join(parts), values
        if not self.n_meas:
            return OK, "waiting for measurements", values
        return OK, "estimating", values


def main(args=None) -> int:
    """Entry point of the ``observer_node`` executable."""
    return run_node(ObserverNode, args)


if __name__ == "__main__":
    sys.exit(main())
