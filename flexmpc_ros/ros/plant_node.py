"""plant_node: the nonlinear ERLS plant emulator on the ROS 2 graph.

Runs the very :class:`~flexmpc_ros.model.plant.PlantEmulator` that the in-process simulation
builds (``build_blocks`` of :mod:`flexmpc_ros.sim.closedloop`, from the same scenario
parameters), integrated in 1 ms plant periods. Every control period ``control_dt_s`` it
publishes the measurement; every plant period the true state and the torque it applied.

Topics (QoS from :mod:`flexmpc_ros.recording.topics`):

- publishes ``/flexmpc/measurement`` (every control period, stamp ``t_k``), ``/flexmpc/
  plant_state`` (every plant period ``t_i``: the state at ``t_i`` and, as its joint
  ``crank_command``, the command applied over ``[t_i, t_i+1)``; in lockstep one last
  plant_state at ``t_N``, as the in-process recording has), ``/clock`` (lockstep, every plant
  period), ``/diagnostics``;
- subscribes ``/flexmpc/torque_command``.

Modes (parameter ``mode``, read-only):

``lockstep``
    Simulated time. At a control instant the plant publishes ``/clock`` and the measurement
    stamped ``t_k`` and waits for the command stamped ``t_k``; then it steps. A command that
    does not come within ``command_timeout_s`` (wall time) is a *miss*: the plant applies zero
    torque or holds the last one (``on_missing_command``) and goes on. Results equal the
    in-process simulation whatever the machine's load.
``realtime``
    A 1 kHz wall-clock timer; each tick applies the command in force (zero-order hold),
    publishes (at control instants) the measurement stamped with the wall time at which its
    reading is taken (the tick's stamp; ``plant_state`` carries the same), and integrates one
    period. A valid command takes effect at the control instant after the
    measurement it answers (at 1 kHz the next tick): one control period of delay, which the
    observer (``input_delay_steps = 1``) and the MPC (``delay_steps = 1``) are told of. A
    command arriving after the instant that should have applied it is *late*. If the newest
    command answers a measurement older than ``watchdog_s`` (default five control periods),
    the watchdog applies zero torque (or holds, ``on_missing_command``) and reports ERROR.
    ``crank_command``'s position is the age of the measurement the applied command answers,
    counted in plant periods (``(i - j) * 1 ms``), so that timer jitter does not blur "one
    period old"; its velocity is that command's measurement-to-command latency as the plant
    saw it (wall time of its receipt minus its stamp, s), which, unlike the recorder's receive
    time, does not depend on how busy the recorder is.

Start (parameter ``start``): ``auto`` begins once the measurement has a matched subscriber and
the command a matched publisher; ``trigger`` waits for a call of the ``std_srvs/Trigger``
service ``~/start`` (``/plant/start``), which ``flexmpc run`` makes once it has seen every node
of the graph connected. After ``duration_s`` of simulated time the plant publishes its final
diagnostics, waits until its messages are acknowledged (``linger_s`` at most) and exits 0.

Commands are validated before use, and refused (counted per reason, reported): malformed CDR,
wrong joint names, wrong array size, non-finite torque, a stamp later than the newest
measurement (future), a stamp the plant never published, or older than ``max_command_age_s``
(stale), or not newer than the command in force. Accepted torques are clamped to
``|tau_max_nm|`` (counted); the emulator clamps again after its gain error and noise.
"""
from __future__ import annotations

import math
import struct
import sys
import time
from collections import OrderedDict
from dataclasses import dataclass, field, replace

import numpy as np
from rclpy.clock import Clock as RclClock
from rclpy.clock import ClockType
from rclpy.duration import Duration
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from ..config import validate_fields
from ..recording import content, topics
from .codec import (
    CDR_LE,
    COMMAND_LAYOUT,
    MEASUREMENT_LAYOUT,
    CdrError,
    JointStateCodec,
    split_stamp,
)
from .diagnostics import ERROR, OK, WARN, CounterReport, Diagnostics, endpoint_counts, publish_due
from .node import MODES, FlexNode, run_node, wall_ns
from .params import ConfigParameters, ScenarioParameters
from .qos import QOS_OVERRIDES, pub_qos, qos
from .statistics import RateMeter, Samples

START_MODES = ("auto", "trigger")
MISSING_POLICIES = ("zero", "hold")
#: emulated sensor faults: the published measurement's q, u10 or both read NaN
SENSOR_FAULTS = ("none", "nan_q", "nan_u10", "nan_both")
#: Exit status after the emulated mechanism left its valid range (dead point): the run ended
#: early for physical reasons (as ``flexmpc simulate``, which then exits 1).
EXIT_PLANT_FAULT = 3
REFUSAL_REASONS = ("malformed", "wrong_name", "wrong_size", "non_finite", "future",
                   "unknown_stamp", "stale")
_CLOCK = struct.Struct("<iI")


def _choice(name: str, value: str, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ValueError(f"{name} must be one of {allowed}, got {value!r}")


def _positive(obj, names) -> None:
    for n in names:
        v = getattr(obj, n)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (
            math.isfinite(v) and v > 0
        ):
            raise ValueError(f"{type(obj).__name__}.{n} must be a positive number, got {v!r}")


@dataclass(frozen=True)
class PlantNodeConfig:
    """Operation of :class:`PlantNode` (the physics comes from the scenario parameters)."""

    mode: str = field(default="lockstep", metadata={
        "doc": "lockstep (simulated time, waits for each command) or realtime (1 kHz wall "
        "clock, zero-order hold)", "unit": ""})
    start: str = field(default="auto", metadata={
        "doc": "auto (once measurement and command are matched) or trigger (std_srvs/Trigger "
        "~/start)", "unit": ""})
    command_timeout_s: float = field(default=1.0, metadata={
        "doc": "lockstep: wall time to wait for the command of a control instant before "
        "counting a miss", "unit": "s", "min": 1e-4, "max": 3600.0})
    on_missing_command: str = field(default="zero", metadata={
        "doc": "torque after a miss (lockstep) or a watchdog trip (realtime): zero or hold",
        "unit": ""})
    watchdog_s: float = field(default=0.0, metadata={
        "doc": "realtime: apply the missing-command policy when the newest command answers a "
        "measurement older than this (0: five control periods)", "unit": "s", "min": 0.0,
        "max": 60.0})
    max_command_age_s: float = field(default=0.05, metadata={
        "doc": "realtime: refuse commands answering measurements older than this (stale)",
        "unit": "s", "min": 1e-3, "max": 60.0})
    first_command_s: float = field(default=0.0, metadata={
        "doc": "realtime: before the run, publish the resting measurement every control "
        "period until a valid command answers the newest one (the controller side keeps up), "
        "for at most this long; the run (tick 0, which applies that command) starts at the "
        "next control instant. 0: the run starts at once, with zero torque until the first "
        "command", "unit": "s", "min": 0.0, "max": 60.0})
    linger_s: float = field(default=0.5, metadata={
        "doc": "at the end, wait at most this long for subscribers to acknowledge the last "
        "messages (reliable QoS)", "unit": "s", "min": 0.0, "max": 60.0})
    diagnostics_period_s: float = field(default=0.2, metadata={
        "doc": "period of the /diagnostics status (wall time)", "unit": "s", "min": 0.01,
        "max": 60.0})
    sensor_fault: str = field(default="none", metadata={
        "doc": "emulated sensor dropout, settable at run time for fault injection: none, "
        "nan_q, nan_u10 or nan_both (those channels of /flexmpc/measurement read NaN)",
        "unit": ""})
    integrator: str = field(default="auto", metadata={
        "doc": "accurate (predictor-corrector, the in-process default), fast (no corrector: "
        "half the CPU, q error ~4e-4 rad instead of ~3e-5) or auto (accurate in lockstep, fast "
        "in realtime, where the step must fit the wall clock)", "unit": ""})

    def __post_init__(self):
        validate_fields(self)
        _choice("PlantNodeConfig.mode", self.mode, MODES)
        _choice("PlantNodeConfig.integrator", self.integrator, ("auto", "accurate", "fast"))
        _choice("PlantNodeConfig.start", self.start, START_MODES)
        _choice("PlantNodeConfig.on_missing_command", self.on_missing_command, MISSING_POLICIES)
        _choice("PlantNodeConfig.sensor_fault", self.sensor_fault, SENSOR_FAULTS)
        _positive(self, ("command_timeout_s", "max_command_age_s", "diagnostics_period_s"))
        if not (math.isfinite(self.watchdog_s) and self.watchdog_s >= 0):
            raise ValueError(f"PlantNodeConfig.watchdog_s must be >= 0, got {self.watchdog_s!r}")
        if not (math.isfinite(self.first_command_s) and self.first_command_s >= 0):
            raise ValueError(f"PlantNodeConfig.first_command_s must be >= 0, got "
                             f"{self.first_command_s!r}")
        if not (math.isfinite(self.linger_s) and self.linger_s >= 0):
            raise ValueError(f"PlantNodeConfig.linger_s must be >= 0, got {self.linger_s!r}")


class PlantNode(FlexNode):
    """The plant emulator node (module docstring)."""

    def __init__(self, **kwargs):
        super().__init__("plant", **kwargs)
        from ..sim.closedloop import PLANT_DT_S, build_blocks

        self.node_params = ConfigParameters(
            self, PlantNodeConfig,
            read_only=("mode", "start", "diagnostics_period_s", "integrator"))
        self.scenario_params = ScenarioParameters.for_node(self, "plant", "none")
        cfg = self.node_params.config
        self.cfg = cfg
        self.scenario = self.scenario_params.scenario
        self.realtime = cfg.mode == "realtime"
        blocks = build_blocks(replace(self.scenario, controller="none"))
        self.plant = blocks.plant
        fast = cfg.integrator == "fast" or (cfg.integrator == "auto" and self.realtime)
        for integ in self.plant.integrators.values():     # every chart's
            integ.corrector = not fast
        self.model = self.plant.model
        self.dt_s = PLANT_DT_S
        self.dt_ns = int(round(PLANT_DT_S * 1e9))
        self.n_ticks = self.scenario.n_plant_steps
        self.kc = self.scenario.ticks_per_control
        self.tau_max = float(self.scenario.tau_max_nm)

        self.state_layout = content.PlantStateLayout(self.model)
        self.state_codec = JointStateCodec(self.state_layout.names)
        self.cmd_codec = JointStateCodec(topics.COMMAND_NAMES)
        qo = QOS_OVERRIDES()
        md = cfg.mode
        self.pub_meas = self.create_publisher(
            JointState, topics.node_topic(topics.MEASUREMENT), pub_qos(topics.MEASUREMENT),
            qos_overriding_options=qo)
        self.pub_state = self.create_publisher(
            JointState, topics.node_topic(topics.PLANT_STATE), pub_qos(topics.PLANT_STATE),
            qos_overriding_options=qo)
        self.pub_clock = self.create_publisher(Clock, topics.node_topic(topics.CLOCK),
                                               qos(topics.CLOCK)) \
            if not self.realtime else None
        self.sub_cmd = self.create_subscription(
            JointState, topics.node_topic(topics.TORQUE_COMMAND), self._on_command,
            qos(topics.TORQUE_COMMAND, mode=md, control_reader=True),
            raw=True, qos_overriding_options=qo)
        pubs = {topics.MEASUREMENT: self.pub_meas, topics.PLANT_STATE: self.pub_state}
        if self.pub_clock is not None:
            pubs[topics.CLOCK] = self.pub_clock

        # run state
        self.state = "waiting_start"
        self.i = 0                          # next plant tick
        self.u = 0.0                        # torque command held
        self.cmd_tick: int | None = None    # tick of the measurement the held command answers
        self.cmd_stamp_ns: int | None = None
        self.cmd_latency_s = math.nan       # realtime: receipt time - stamp of the held command
        self._next_cmd = None               # realtime: (tau, tick, stamp) from the next instant
        self.last_cmd_stamp_s = math.nan    # lockstep: for the applied command's age
        self.waiting_stamp: int | None = None
        self.wait_deadline = 0.0
        self.stamp_tick: OrderedDict[int, int] = OrderedDict()
        self.last_meas_stamp: int | None = None
        self.n_sensor_fault = 0             # measurements published with the emulated fault
        self.last_meas_tick: int | None = None
        self.last_tau_applied = 0.0
        self.fault: str | None = None
        self.t_start_wall: float | None = None
        self.t_end_wall: float | None = None
        self.prev_tick_wall: float | None = None
        self.counts = {r: 0 for r in REFUSAL_REASONS}
        self.n_received = 0
        self.n_accepted = 0
        self.n_clamped = 0
        self.n_late = 0
        self.n_missed = 0
        self.n_watchdog_ticks = 0
        self.n_overruns = 0
        self.n_not_on_time = 0
        self.prerun = False                 # realtime: waiting for the loop to close
        self.n_prerun_periods = 0
        self.n_prerun_answers = 0           # answers to pre-run measurements after the first
        self._prerun_caught_up = False      # a command answered the newest pre-run measurement
        self._prerun_deadline = 0.0
        self.watchdog_active = False
        self.latency = Samples(5000)
        self.rate = RateMeter()
        self._counters = CounterReport()

        self.diagnostics = Diagnostics(
            self, self._status, cfg.diagnostics_period_s,
            endpoint_counts(pubs, {topics.TORQUE_COMMAND: self.sub_cmd}),
            stamp_ns=None if self.realtime else self._sim_now_ns, deferred=self.realtime)
        self._steady = RclClock(clock_type=ClockType.STEADY_TIME)
        self._watch_timer = self.create_timer(0.01, self._on_watch, clock=self._steady)
        self._tick_timer = None
        if cfg.start == "trigger":
            self._start_srv = self.create_service(Trigger, "~/start", self._on_start)
        self.get_logger().info(
            f"{cfg.mode} plant, {self.n_ticks} periods of {self.dt_s * 1e3:g} ms, "
            f"measurement every {self.kc} period(s); start: {cfg.start}")

    def _sim_now_ns(self) -> int:
        """Lockstep: the simulated time [ns] of the next plant tick (what /clock last said)."""
        return self.i * self.dt_ns

    # ------------------------------------------------------------------ start
    def _on_start(self, _request, response):
        if self.state != "waiting_start":
            response.success = False
            response.message = f"plant is {self.state}"
            return response
        self._begin()
        response.success = True
        response.message = f"started {self.cfg.mode} run of {self.n_ticks} periods"
        return response

    def _begin(self) -> None:
        self.state = "running"
        self.t_start_wall = time.perf_counter()
        self.get_logger().info("started")
        if self.realtime:
            wait = self.cfg.first_command_s
            self.prerun = wait > 0
            self._prerun_deadline = self.t_start_wall + wait
            self._tick_timer = self.create_timer(self.dt_s, self._on_tick, clock=self._steady)
        else:
            self._advance_lockstep()

    @property
    def watchdog_s(self) -> float:
        """The watchdog time in force: the parameter, or five control periods if it is 0."""
        w = self.cfg.watchdog_s
        return w if w > 0 else 5 * self.kc * self.dt_s

    def _on_watch(self) -> None:
        """Steady 100 Hz housekeeping: auto start, lockstep timeouts, parameter updates."""
        upd = self.node_params.take_update()
        if upd is not None:
            self.cfg = upd
        if self.state == "waiting_start":
            if (self.cfg.start == "auto" and self.pub_meas.get_subscription_count() > 0
                    and self.sub_cmd.get_publisher_count() > 0):
                self._begin()
            return
        if (self.state == "running" and not self.realtime and self.waiting_stamp is not None
                and time.perf_counter() > self.wait_deadline):
            self.n_missed += 1
            self.get_logger().warning(
                f"no command for t = {self.waiting_stamp / 1e9:.3f} s within "
                f"{self.cfg.command_timeout_s:g} s: applying {self.cfg.on_missing_command}")
            if self.cfg.on_missing_command == "zero":
                self.u = 0.0
            self.waiting_stamp = None
            self._step_and_publish(self.i * self.dt_ns)
            self._advance_lockstep()

    # ------------------------------------------------------------------ commands
    def _refuse(self, reason: str) -> None:
        self.counts[reason] += 1

    def _limited(self, tau: float) -> float:
        """An accepted command within the torque limit (a clamp is counted)."""
        if abs(tau) > self.tau_max:
            self.n_clamped += 1
            return math.copysign(self.tau_max, tau)
        return tau

    def _on_command(self, data: bytes) -> None:
        self.n_received += 1
        recv_ns = wall_ns()
        v = COMMAND_LAYOUT.unpack(data)      # the controllers' layout, parsed without numpy
        if v is None:
            try:
                m = self.cmd_codec.decode(data)
            except (CdrError, IndexError):
                return self._refuse("malformed")
            if m.names != topics.COMMAND_NAMES:
                return self._refuse("wrong_name")
            if m.effort.shape[0] != 1:
                return self._refuse("wrong_size")
            v = (m.stamp_ns, float(m.effort[0]))
        stamp, tau = v
        if not math.isfinite(tau):
            return self._refuse("non_finite")
        if self.last_meas_stamp is None or stamp > self.last_meas_stamp:
            return self._refuse("future")
        tick = self.stamp_tick.get(stamp)
        if tick is None:
            oldest = next(iter(self.stamp_tick), None)
            return self._refuse("stale" if oldest is None or stamp < oldest else "unknown_stamp")
        if tick < 0 and self.cmd_tick is not None:
            # another answer to a pre-run measurement: before the run the newest is the
            # command tick 0 applies; once the run has started it comes too late
            self.n_prerun_answers += 1
            if self.prerun and stamp > self.cmd_stamp_ns:
                self.u = self._limited(tau)
                self.cmd_stamp_ns = stamp
                self._prerun_caught_up = self._prerun_caught_up or stamp == self.last_meas_stamp
            return None
        if tick < 0:
            self._prerun_caught_up = stamp == self.last_meas_stamp
        if self.cmd_tick is not None and tick <= self.cmd_tick:
            return self._refuse("stale")
        if self._next_cmd is not None and tick < self._next_cmd[1]:
            return self._refuse("stale")
        if self.realtime:
            if (self.last_meas_tick - tick) * self.dt_s > self.cfg.max_command_age_s + 1e-12:
                return self._refuse("stale")
        elif stamp != self.waiting_stamp:  # lockstep: only the instant waited for moves it
            return self._refuse("stale")
        tau = self._limited(tau)
        if self.realtime:
            self.n_accepted += 1
            self.cmd_latency_s = (recv_ns - stamp) * 1e-9
            self.latency.add(self.cmd_latency_s)
            if self.i > tick + self.kc:  # the tick that should have applied it is past
                self.n_late += 1
            if tick < 0:                 # before the run: in force at tick 0
                self.u, self.cmd_tick, self.cmd_stamp_ns = tau, tick, stamp
            else:                        # from the next control instant (_on_tick)
                self._next_cmd = (tau, tick, stamp)
            return None
        self.n_accepted += 1
        self.u = tau
        self.cmd_tick = tick
        self.cmd_stamp_ns = stamp
        self.last_cmd_stamp_s = stamp * 1e-9
        self.waiting_stamp = None
        self._step_and_publish(stamp)
        self._advance_lockstep()
        return None

    # ------------------------------------------------------------------ publishing
    def _publish_measurement(self, stamp_ns: int | None, tick: int) -> int:
        """Publish the sensors' reading of tick ``tick`` stamped ``stamp_ns`` (None: the wall
        clock once the reading is taken, as the floor's ping stamps its message just before
        packing it); returns the stamp."""
        y = self.plant.measure()
        fault = self.cfg.sensor_fault
        if fault != "none":
            self.n_sensor_fault += 1
            if fault in ("nan_q", "nan_both"):
                y[0] = math.nan
            if fault in ("nan_u10", "nan_both"):
                y[1:] = math.nan
        # effort: the torque in force at the crank now (the held command or the watchdog's),
        # none at the follower; the controller's move limit acts on it (controller_node)
        values = (*y.tolist(), self.u, 0.0, 0.0)
        if stamp_ns is None:
            stamp_ns = wall_ns()
        self.pub_meas.publish(MEASUREMENT_LAYOUT.pack(stamp_ns, *values))
        self.stamp_tick[stamp_ns] = tick
        if len(self.stamp_tick) > 4096:
            self.stamp_tick.popitem(last=False)
        self.last_meas_stamp = stamp_ns
        self.last_meas_tick = tick
        return stamp_ns

    def _publish_clock(self, stamp_ns: int) -> None:
        sec, nsec = split_stamp(stamp_ns)
        self.pub_clock.publish(CDR_LE + _CLOCK.pack(sec, nsec))

    def _publish_state(self, stamp_ns: int, snap, tau_applied: float,
                       age_s: float = math.nan, latency_s: float = math.nan,
                       applied: bool = True) -> None:
        """The plant snapshot at the tick ``stamp_ns`` and the command applied from it (its
        age and, in realtime, its latency at the plant); ``applied=False`` for the final
        state."""
        pos, vel, eff = self.state_layout.arrays(snap, tau_applied, age_s, latency_s, applied)
        self.pub_state.publish(self.state_codec.encode(stamp_ns, pos, vel, eff))

    def _step(self) -> tuple[np.ndarray, float] | None:
        """One plant period with the held command; None after a plant fault."""
        from ..model.plant import PlantFault

        start = self.plant.snapshot()
        try:
            self.plant.step(self.u, self.dt_s)
        except PlantFault as exc:
            self.fault = str(exc)
            self.get_logger().error(f"plant fault: {exc}")
            return None
        self.last_tau_applied = self.plant.last_tau_applied_nm
        return start, self.last_tau_applied

    def _step_and_publish(self, stamp_ns: int) -> None:
        """Lockstep: integrate tick ``self.i`` and publish its state and applied torque."""
        out = self._step()
        if out is None:
            self._finish()
            return
        start, tau = out
        age = stamp_ns * 1e-9 - self.last_cmd_stamp_s
        tick = self.i
        self.i += 1
        self.rate.tick()
        # the next measurement is on the critical path: publish it before the records
        if self.i < self.n_ticks:
            t_next = self.i * self.dt_ns
            self._publish_clock(t_next)
            if self.i % self.kc == 0:
                self._publish_measurement(t_next, self.i)
        self._publish_state(tick * self.dt_ns, start, tau, age)

    def _advance_lockstep(self) -> None:
        """Step through the ticks that need no command, up to the next control instant."""
        while self.state == "running":
            if self.i >= self.n_ticks:
                self._publish_state(self.i * self.dt_ns, self.plant.snapshot(),
                                    self.last_tau_applied, applied=False)
                self._finish()
                return
            stamp = self.i * self.dt_ns
            if self.i % self.kc == 0:
                if self.i == 0:
                    self._publish_clock(stamp)
                    self._publish_measurement(stamp, 0)
                self.waiting_stamp = stamp
                self.wait_deadline = time.perf_counter() + self.cfg.command_timeout_s
                return
            self._step_and_publish(stamp)

    def _prerun_tick(self) -> bool:
        """Realtime, before the run: the resting measurement every control period, stamped as
        answered before tick 0, until a command answers the newest of them within its period
        or ``first_command_s`` passes. True: the run starts at this tick.

        The controller side's first answer can take tens of milliseconds (its first
        measurement, its first solve); a run whose clock started with the plant would begin
        its step response that much late and count the wait in its settling time. Its first
        answers then work off the measurements queued meanwhile, and a run started by the
        first of them would get its first periods' commands late; so the run starts once an
        answer to the newest measurement has come, the controller side keeping up. At rest with zero
        torque the plant does not move, so holding its clock until the loop is closed changes
        nothing but the time origin."""
        k = self.n_prerun_periods
        if k % self.kc == 0:
            late = time.perf_counter() > self._prerun_deadline
            if (self.cmd_tick is not None and self._prerun_caught_up) or late:
                self.prerun = False
                if self.cmd_tick is None:
                    self.get_logger().warning(
                        f"no command within {self.cfg.first_command_s:g} s: starting the run "
                        f"with {self.cfg.on_missing_command} torque")
                elif not self._prerun_caught_up:
                    self.get_logger().warning(
                        f"no command answered the newest measurement within "
                        f"{self.cfg.first_command_s:g} s: starting the run with the newest "
                        "answer")
                self.t_start_wall = time.perf_counter()
                return True
            # mapped to tick -kc: its answer is in force at tick 0 with the age of one period
            self._publish_measurement(None, -self.kc)
        self.n_prerun_periods += 1
        return False

    def _on_tick(self) -> None:
        """Realtime: one plant period on the wall clock."""
        if self.state != "running":
            return
        if self.prerun and not self._prerun_tick():
            return
        now = time.perf_counter()
        if self.prev_tick_wall is not None and now - self.prev_tick_wall > 1.5 * self.dt_s:
            self.n_overruns += 1
        self.prev_tick_wall = now
        i = self.i
        if i % self.kc == 0 and self._next_cmd is not None:
            # a command takes effect at a control instant, one control period after the
            # measurement it answers (the delay the observer and the MPC are told of)
            self.u, self.cmd_tick, self.cmd_stamp_ns = self._next_cmd
            self._next_cmd = None
        # the command in force, or the watchdog's
        age = math.nan
        if self.cmd_tick is not None:
            age = (i - self.cmd_tick) * self.dt_s
        stale = self.cmd_tick is None or age > self.watchdog_s + 1e-12
        if stale and i > 0:
            self.n_watchdog_ticks += 1
            if not self.watchdog_active:
                self.watchdog_active = True
                self.get_logger().error(
                    f"no valid command for {self.watchdog_s * 1e3:g} ms: applying "
                    f"{self.cfg.on_missing_command} torque")
                self.diagnostics.publish()
            if self.cfg.on_missing_command == "zero":
                self.u = 0.0
        elif self.watchdog_active and not stale:
            self.watchdog_active = False
            self.get_logger().info("commands are back")
        if i % self.kc == 0:
            if i > 0 and not (age <= self.kc * self.dt_s + 1e-12):
                self.n_not_on_time += 1
            stamp = self._publish_measurement(None, i)    # the tick's stamp
        else:
            stamp = wall_ns()
        out = self._step()
        if out is None:
            self._finish()
            return
        start, tau = out
        self.i += 1
        self.rate.tick(now)
        self._publish_state(stamp, start, tau, age,
                            self.cmd_latency_s if self.cmd_tick is not None else math.nan)
        publish_due()           # in the slack before the command comes and the next tick
        if self.i >= self.n_ticks:
            # no extra final state here: its stamp would be no tick's, and a recording's
            # per-tick topics are checked for holes by their common stamps
            self._finish()

    # ------------------------------------------------------------------ end
    def _finish(self) -> None:
        if self.state in ("finished", "fault"):
            return
        self.state = "fault" if self.fault else "finished"
        if self.fault and not self.stop_requested:
            self.exit_code = EXIT_PLANT_FAULT
        self.t_end_wall = time.perf_counter()
        if self._tick_timer is not None:
            self._tick_timer.cancel()
        self.waiting_stamp = None
        self.diagnostics.publish()
        self.get_logger().info(self._summary())
        t0 = time.perf_counter()
        deadline = Duration(seconds=self.cfg.linger_s)
        pubs = {topics.MEASUREMENT: self.pub_meas, topics.PLANT_STATE: self.pub_state}
        not_acked = [t for t, pub in pubs.items() if not pub.wait_for_all_acked(deadline)]
        if not self.diagnostics.wait_delivered(self.cfg.linger_s):
            not_acked.append(topics.DIAGNOSTICS)
        self.get_logger().info(
            f"last messages acknowledged after {time.perf_counter() - t0:.3f} s" if not not_acked
            else f"not acknowledged within {self.cfg.linger_s:g} s on {not_acked}")
        self.finished = True

    def request_stop(self) -> None:
        self.stop_requested = True
        if self.state == "running":
            self.get_logger().warning(f"stopped by a signal at tick {self.i}")
            self.fault = self.fault or f"stopped by a signal at t = {self.i * self.dt_s:.3f} s"
            self._finish()
        self.finished = True

    def _wall_s(self) -> float:
        if self.t_start_wall is None:
            return 0.0
        end = self.t_end_wall if self.t_end_wall is not None else time.perf_counter()
        return end - self.t_start_wall

    def _summary(self) -> str:
        wall = self._wall_s()
        rate = self.i / wall if wall > 0 else 0.0
        refused = sum(self.counts.values())
        return (f"{self.state}: {self.i} periods in {wall:.3f} s wall ({rate:.0f} per s); "
                f"commands {self.n_accepted} accepted, {refused} refused, {self.n_late} late, "
                f"{self.n_missed} missed; watchdog {self.n_watchdog_ticks} periods")

    def _status(self):
        wall = self._wall_s()
        lat = self.latency.stats(1e6)
        values = {
            "mode": self.cfg.mode,
            "state": self.state,
            "steps": self.i,
            "n_steps_total": self.n_ticks,
            "sim_time_s": self.i * self.dt_s,
            "wall_s": wall,
            "steps_per_wall_s": self.i / wall if wall > 0 else 0.0,
            "rate_hz": self.rate.rate_hz(),
            "commands_received": self.n_received,
            "commands_accepted": self.n_accepted,
            "clamped_commands": self.n_clamped,
            "late_commands": self.n_late,
            "missed_commands": self.n_missed,
            "not_on_time_periods": self.n_not_on_time,
            "watchdog_periods": self.n_watchdog_ticks,
            "overruns": self.n_overruns,
            "invalid_commands": self.plant.n_invalid_commands,
            "saturated_periods": self.plant.n_saturated,
            "latency_median_us": lat["median"],
            "latency_p99_us": lat["p99"],
            "latency_max_us": lat["max"],
            "sensor_fault": self.cfg.sensor_fault,
            "sensor_fault_measurements": self.n_sensor_fault,
            "prerun_periods": self.n_prerun_periods,
            "prerun_answers": self.n_prerun_answers,
        }
        values.update({f"refused_{r}": n for r, n in self.counts.items()})
        if self.fault:
            values["fault"] = self.fault
        if self.fault and not self.stop_requested:
            return ERROR, f"plant fault: {self.fault}", values
        if self.watchdog_active:
            return ERROR, (f"watchdog: no valid command for more than "
                           f"{self.watchdog_s * 1e3:g} ms, applying "
                           f"{self.cfg.on_missing_command} torque"), values
        if self.cfg.sensor_fault != "none":
            return WARN, f"emulated sensor fault {self.cfg.sensor_fault}", values
        now = {k: values[k] for k in ("missed_commands", "late_commands")}
        now["refused"] = sum(self.counts.values())
        news = self._counters.news(now)
        if news is not None:
            return WARN, news, values
        if self.state == "waiting_start":
            return OK, f"waiting for start ({self.cfg.start})", values
        if self.prerun:
            return OK, ("waiting for the first command" if self.cmd_tick is None
                        else "waiting for the answer to the newest measurement"), values
        return OK, self.state, values


def main(args=None) -> int:
    """Entry point of the ``plant_node`` executable."""
    return run_node(PlantNode, args)


if __name__ == "__main__":
    sys.exit(main())
