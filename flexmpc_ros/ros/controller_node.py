"""controller_node: the constrained MPC on the ROS 2 graph.

Runs the :class:`~flexmpc_ros.control.mpc.MpcController` that ``build_blocks`` creates for the
scenario (predicting with the observer's augmented model, so ``observer.*`` must equal the
observer node's; the estimate's joint names are checked against it). For every state estimate
it computes ``mpc.step(x_hat, q_ref)`` and publishes the torque stamped with the estimate's
stamp, i.e. the stamp of the measurement it answers.

- subscribes ``/flexmpc/state_estimate`` and ``/flexmpc/reference`` (transient local);
- publishes ``/flexmpc/torque_command`` and ``/diagnostics`` (QP status, iterations, solve
  times, fallbacks, stale inputs).

The timing rules below are those of :class:`~flexmpc_ros.sim.loop.MpcStep`, which this node
calls with each decoded estimate; it publishes the command the step returns.

Bad input and solver trouble:

- an estimate with the wrong names/sizes, or (``realtime``) older than ``stale_after_s``, is
  answered with the safe command (``safe_command``: zero torque or hold the last command) and
  counted; the next good estimate resumes control from the torque last sent (the MPC's move
  limit ``dtau_max_nm`` then bounds the first step);
- non-finite estimates and failed solves are handled by the MPC itself (the shifted previous
  plan); after ``mpc.max_consecutive_failures`` failures in a row it ramps the torque to zero
  and the node reports ERROR until a solve succeeds;
- no reference yet: in ``lockstep`` the estimate waits for it (``reference_timeout_s``, then
  the safe command); in ``realtime`` the safe command is sent and the node reports WARN.

Move limit in ``realtime``: ``dtau_max_nm`` must bound the steps of the torque the plant
applies, not only of the commands sent. The estimate carries, as the effort of its first joint,
the torque the plant had in force when it measured (the observer relays it from the
measurement): the plan starts from it. When it is not our last command (that one came late and
may still be applied before this answer, or was skipped, or the watchdog applied zero), the
next torque is kept within ``dtau_max_nm`` of both (``MpcController.step``'s
``first_range_nm``), so that whichever of them is in force when it arrives, the step is within
the limit. After a gap in the estimates only the plant's torque counts (zero if none is
reported).
"""
from __future__ import annotations

import math
import sys
import time
from collections import Counter
from dataclasses import dataclass, field, replace

from rclpy.clock import Clock, ClockType
from sensor_msgs.msg import JointState

from ..config import validate_fields
from ..control.mpc import LIMIT_FIELDS, SOLVER_FIELDS, WEIGHT_FIELDS
from ..recording import content, topics
from ..recording.content import state_from_estimate
from ..sim.loop import SAFE_COMMANDS, MpcStep
from .codec import COMMAND_LAYOUT, CdrError, JointStateCodec
from .diagnostics import ERROR, OK, WARN, CounterReport, Diagnostics, endpoint_counts, publish_due
from .inputs import ReferenceInput
from .node import MODES, FlexNode, run_node, wall_ns
from .params import ConfigParameters, ScenarioParameters
from .qos import QOS_OVERRIDES, pub_qos, qos
from .statistics import RateMeter, Samples


@dataclass(frozen=True)
class ControllerNodeConfig:
    """Operation of the controller nodes (MPC and PID)."""

    mode: str = field(default="lockstep", metadata={
        "doc": "lockstep (answer every input, waiting for the reference) or realtime",
        "unit": "", "choices": MODES})
    stale_after_s: float = field(default=0.005, metadata={
        "doc": "realtime: an input older than this (stamp vs wall clock) gets the safe "
        "command, and after a gap in the inputs this long the next plan starts from zero "
        "torque; keep it at most the plant's watchdog time (default 5 ms), beyond which the "
        "plant applies zero torque and would drop the answer anyway", "unit": "s",
        "min": 1e-4, "max": 60.0})
    safe_command: str = field(default="zero", metadata={
        "doc": "command sent for a stale or invalid input: zero (torque) or hold (the last "
        "command)", "unit": "", "choices": SAFE_COMMANDS})
    reference_timeout_s: float = field(default=5.0, metadata={
        "doc": "lockstep: how long an input waits for the first reference", "unit": "s",
        "min": 1e-3, "max": 3600.0})
    diagnostics_period_s: float = field(default=0.2, metadata={
        "doc": "period of the /diagnostics status (wall time)", "unit": "s", "min": 0.01,
        "max": 60.0})

    def __post_init__(self):
        validate_fields(self)


class ControllerBase(FlexNode):
    """What the MPC and PID nodes share: reference, command publisher, diagnostics; the timing
    rules are their control step's (``self.controller_step``, :mod:`flexmpc_ros.sim.loop`)."""

    def _setup_common(self, input_topic: str, local_input: bool = False, command_sink=None):
        """Publisher, reference and input; ``local_input``: the input is handed over
        in-process (no subscription); ``command_sink(stamp, tau)`` gets every command right
        after it is published."""
        qo = QOS_OVERRIDES()
        self.pub_cmd = self.create_publisher(
            JointState, topics.node_topic(topics.TORQUE_COMMAND),
            pub_qos(topics.TORQUE_COMMAND), qos_overriding_options=qo)
        self._command_sink = command_sink
        self.reference = ReferenceInput(self, self._on_reference)
        self.sub_in = None if local_input else self.create_subscription(
            JointState, topics.node_topic(input_topic), self.take_input,
            qos(input_topic, mode=self.cfg.mode, control_reader=True), raw=True,
            qos_overriding_options=qo)
        self.input_topic = input_topic
        self.last_rx: float | None = None
        self.n_in = 0
        self.n_cmd = 0
        self.n_invalid = 0                  # not decodable, wrong names or sizes
        self.rate = RateMeter()
        self.step_time = Samples(5000)
        self._counters = CounterReport()
        self._timer = self.create_timer(0.01, self._on_timer,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _step_options(self) -> dict:
        """The control step's keyword arguments from the node's operation parameters."""
        c = self.cfg
        return {"realtime": self.realtime, "stale_after_s": c.stale_after_s,
                "safe_command": c.safe_command, "reference_timeout_s": c.reference_timeout_s}

    def _endpoints(self):
        subs = {topics.REFERENCE: self.reference.sub}
        if self.sub_in is not None:
            subs[self.input_topic] = self.sub_in
        return endpoint_counts({topics.TORQUE_COMMAND: self.pub_cmd}, subs)

    def _now_ns(self) -> int:
        """The time now: the stamps' clock in realtime; lockstep only measures the reference
        deadline with it."""
        return wall_ns() if self.realtime else time.monotonic_ns()

    # ------------------------------------------------------------------ flow
    def _on_reference(self) -> None:
        self.controller_step.reference_arrived()

    def take_input(self, data: bytes) -> None:
        """A serialized input (from the subscription, or handed over in-process)."""
        self._arrived(lambda: self._handle(data))
        if self.realtime and self.sub_in is not None:   # composed: the observer's slack
            publish_due()

    def _arrived(self, answer) -> None:
        """An input came: ``answer()`` handles it now, or once the reference is known."""
        self.last_rx = time.monotonic()
        self.n_in += 1
        self.controller_step.offer(answer, self.reference.q_ref_rad is not None, self._now_ns())

    def _on_timer(self) -> None:
        self._take_updates()
        if self.controller_step.pending is not None and self.controller_step.poll(
                self._now_ns()):
            self.get_logger().warning("no reference received: sent the safe command")

    def _take_updates(self) -> None:
        upd = self.node_params.take_update()
        if upd is not None:
            self.cfg = upd
            step = self.controller_step
            step.stale_after_s = upd.stale_after_s
            step.safe_command = upd.safe_command
            step.reference_timeout_s = upd.reference_timeout_s

    def _send(self, command) -> None:
        """Publish ``command`` (:class:`~flexmpc_ros.sim.loop.Command`), then hand it to the
        composed observer."""
        self.pub_cmd.publish(COMMAND_LAYOUT.pack(command.stamp_ns, command.tau_nm))
        if self._command_sink is not None:
            self._command_sink(command.stamp_ns, command.tau_nm)
        self.n_cmd += 1
        self.rate.tick()

    def _send_invalid(self, stamp: int) -> None:
        """An input that decoded but is not what this node takes: the safe command."""
        self.n_invalid += 1
        self._send(self.controller_step.safe(stamp, "invalid"))

    def _base_status(self) -> tuple[dict, tuple[int, str] | None]:
        st = self.step_time.stats(1e6)
        step = self.controller_step
        values = {
            "mode": self.cfg.mode,
            "inputs": self.n_in,
            "commands": self.n_cmd,
            "rate_hz": self.rate.rate_hz(),
            "invalid_inputs": self.n_invalid,
            "stale_inputs": step.n_stale,
            "safe_commands": step.n_safe,
            "resumes_after_gap": step.n_resumes,
            "no_reference": step.n_no_reference,
            "has_reference": self.reference.q_ref_rad is not None,
            "q_ref_rad": math.nan if self.reference.q_ref_rad is None else self.reference.q_ref_rad,
            "refused_references": self.reference.n_refused,
            "step_median_us": st["median"],
            "step_p99_us": st["p99"],
            "step_max_us": st["max"],
            "last_command_nm": step.last_command_nm,
        }
        age, any_rx = self.input_age_s(self.last_rx)
        values["input_age_s"] = age if any_rx else math.nan
        # lockstep inputs pause whenever the plant waits: staleness is a realtime notion
        if self.realtime and age > max(self.cfg.stale_after_s, 0.5):
            since = "" if any_rx else " (none since the start)"
            return values, (WARN, f"stale input: no {self.input_topic} for {age:.2f} s{since}")
        now = {k: values[k] for k in ("invalid_inputs", "stale_inputs", "safe_commands")}
        news = self._counters.news(now)
        if news is not None:
            return values, (WARN, news)
        if self.reference.q_ref_rad is None:
            return values, (WARN if self.n_in else OK, "waiting for the reference")
        return values, None


class MpcNode(ControllerBase):
    """The MPC controller node (module docstring).

    ``local_input`` and ``command_sink``: composed with the observer in one process
    (:mod:`flexmpc_ros.ros.composed`), the estimates come in through :meth:`take_input` and
    the commands also go to ``command_sink``.
    """

    def __init__(self, local_input: bool = False, command_sink=None, **kwargs):
        super().__init__("controller", **kwargs)
        from ..model.erls import ErlsModel
        from ..sim.closedloop import build_blocks

        self.node_params = ConfigParameters(
            self, ControllerNodeConfig, read_only=("mode", "diagnostics_period_s"))
        self.scenario_params = ScenarioParameters.for_node(self, "controller", "mpc")
        self.cfg = self.node_params.config
        self.realtime = self.cfg.mode == "realtime"
        self.scenario = self.scenario_params.scenario
        blocks = build_blocks(self.scenario, with_plant=False)
        self.mpc = blocks.mpc
        nominal = ErlsModel(self.scenario.model)
        self.est_names = content.state_estimate_names(nominal, blocks.observer)
        self.n_elastic = nominal.ndof - 1
        self.nx = blocks.observer.nstates
        self.est_codec = JointStateCodec(self.est_names)
        self.controller_step = MpcStep(self.mpc, **self._step_options())
        self._setup_common(topics.STATE_ESTIMATE, local_input, command_sink)
        self.status_counts: Counter[str] = Counter()
        self.iterations = Samples(5000)
        self.solve_time = Samples(5000)
        self.last_status = ""
        self.safe_stop = False
        self.diagnostics = Diagnostics(self, self._status, self.cfg.diagnostics_period_s,
                                       self._endpoints(), deferred=self.realtime)
        self.get_logger().info(
            f"{self.cfg.mode} MPC: Hp {self.mpc.config.hp}, Hc {self.mpc.config.hc}, Ts "
            f"{self.mpc.dt_s * 1e3:g} ms, {self.nx} states")

    def _take_updates(self) -> None:
        super()._take_updates()
        new = self.scenario_params.mpc.take_update()
        if new is None:
            return
        new = replace(self.scenario, mpc=new).mpc_config()  # capped to the actuator limit
        old = self.mpc.config
        changed = {f: getattr(new, f) for f in new.__dataclass_fields__
                   if getattr(new, f) != getattr(old, f)}
        w = {k: v for k, v in changed.items() if k in WEIGHT_FIELDS}
        lim = {k: v for k, v in changed.items() if k in LIMIT_FIELDS}
        sol = {k: v for k, v in changed.items() if k in SOLVER_FIELDS}
        if w:
            self.mpc.update_weights(**w)
        if lim:
            self.mpc.update_limits(**lim)
        if sol:
            self.mpc.update_solver_settings(**sol)

    def take_estimate(self, stamp: int, x, tau_plant: float) -> None:
        """An estimate handed over in-process by the observer composed with this node: the
        state ``x`` of the augmented model and the torque in force at the plant (no decoding,
        the observer made it)."""
        self._arrived(lambda: self._answer(stamp, x, tau_plant))

    def _handle(self, data: bytes) -> None:
        try:
            m = self.est_codec.decode(data)
        except CdrError:
            self._take_updates()
            self.n_invalid += 1
            return  # no stamp to answer
        if (m.names != self.est_names or m.position.shape[0] != len(self.est_names)
                or m.velocity.shape[0] != len(self.est_names)):
            self._take_updates()
            return self._send_invalid(m.stamp_ns)
        x = state_from_estimate(m.position, m.velocity, self.n_elastic)
        tau_plant = float(m.effort[0]) if m.effort.shape[0] else math.nan
        return self._answer(m.stamp_ns, x, tau_plant)

    def _answer(self, stamp: int, x, tau_plant: float) -> None:
        """Answer the estimate ``x`` stamped ``stamp`` (see the module docstring)."""
        self._take_updates()
        t0 = time.perf_counter()
        cmd = self.controller_step.answer(stamp, x, self.reference.q_ref_rad, tau_plant,
                                          self._now_ns())
        self._send(cmd)
        res = cmd.mpc
        if res is None:                      # the safe command
            return None
        self.step_time.add(time.perf_counter() - t0)
        self.iterations.add(res.iterations)
        self.solve_time.add(res.solve_time_s)
        self.status_counts[res.status] += 1
        self.last_status = res.status
        if res.safe_stop_required and not self.safe_stop:
            self.get_logger().error(
                f"{self.mpc.consecutive_failures} QP failures in a row ({res.status}): "
                "ramping the torque to zero")
        self.safe_stop = res.safe_stop_required
        return None

    def _status(self):
        values, override = self._base_status()
        it = self.iterations.stats()
        stime = self.solve_time.stats(1e6)
        values.update({
            "qp_status": self.last_status,
            "qp_iterations_median": it["median"],
            "qp_iterations_max": it["max"],
            "qp_solve_time_median_us": stime["median"],
            "qp_solve_time_p99_us": stime["p99"],
            "qp_solve_time_max_us": stime["max"],
            "plans_from_plant_torque": self.controller_step.n_plant_torque_plans,
            "fallbacks": self.mpc.n_fallbacks,
            "consecutive_failures": self.mpc.consecutive_failures,
            "invalid_estimates": self.mpc.n_invalid_inputs,
            "hp": self.mpc.config.hp,
            "hc": self.mpc.config.hc,
        })
        values.update({f"qp_status_count {k}": v for k, v in self.status_counts.items()})
        if self.safe_stop:
            return ERROR, (f"QP failed {self.mpc.consecutive_failures} times in a row "
                           f"({self.last_status}): torque ramping to zero"), values
        if override is not None:
            return override[0], override[1], values
        if self.mpc.consecutive_failures:
            return WARN, f"QP {self.last_status}: shifted plan applied", values
        if not self.n_cmd:
            return OK, "waiting for estimates", values
        return OK, f"QP {self.last_status}", values


def main(args=None) -> int:
    """Entry point of the ``controller_node`` executable."""
    return run_node(MpcNode, args)


if __name__ == "__main__":
    sys.exit(main())
