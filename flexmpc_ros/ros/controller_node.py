"""controller_node: the constrained MPC on the ROS 2 graph.

Runs the :class:`~flexmpc_ros.control.mpc.MpcController` that ``build_blocks`` creates for the
scenario (predicting with the observer's augmented model, so ``observer.*`` must equal the
observer node's; the estimate's joint names are checked against it). For every state estimate
it computes ``mpc.step(x_hat, q_ref)`` and publishes the torque stamped with the estimate's
stamp, i.e. the stamp of the measurement it answers.

- subscribes ``/flexmpc/state_estimate`` and ``/flexmpc/reference`` (transient local);
- publishes ``/flexmpc/torque_command`` and ``/diagnostics`` (QP status, iterations, solve
  times, fallbacks, stale inputs).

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

from ..control.mpc import LIMIT_FIELDS, SOLVER_FIELDS, WEIGHT_FIELDS
from ..recording import content
from ..recording import topics as T
from . import common
from .codec import CdrError, JointStateCodec
from .common import (
    ERROR,
    MODES,
    OK,
    WARN,
    Diagnostics,
    FlexNode,
    RateMeter,
    ReferenceInput,
    Samples,
    endpoint_counts,
    pub_qos,
    qos,
    run_node,
    state_from_estimate,
    wall_ns,
)
from .params import NODE_SCALARS, ConfigParameters, ScenarioParameters

SAFE_COMMANDS = ("zero", "hold")


@dataclass(frozen=True)
class ControllerNodeConfig:
    """Operation of the controller nodes (MPC and PID)."""

    mode: str = field(default="lockstep", metadata={
        "doc": "lockstep (answer every input, waiting for the reference) or realtime",
        "unit": ""})
    stale_after_s: float = field(default=0.005, metadata={
        "doc": "realtime: an input older than this (stamp vs wall clock) gets the safe "
        "command, and after a gap in the inputs this long the next plan starts from zero "
        "torque; keep it at most the plant's watchdog time (default 5 ms), beyond which the "
        "plant applies zero torque and would drop the answer anyway", "unit": "s",
        "min": 1e-4, "max": 60.0})
    safe_command: str = field(default="zero", metadata={
        "doc": "command sent for a stale or invalid input: zero (torque) or hold (the last "
        "command)", "unit": ""})
    reference_timeout_s: float = field(default=5.0, metadata={
        "doc": "lockstep: how long an input waits for the first reference", "unit": "s",
        "min": 1e-3, "max": 3600.0})
    diagnostics_period_s: float = field(default=0.2, metadata={
        "doc": "period of the /diagnostics status (wall time)", "unit": "s", "min": 0.01,
        "max": 60.0})

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.safe_command not in SAFE_COMMANDS:
            raise ValueError(
                f"safe_command must be one of {SAFE_COMMANDS}, got {self.safe_command!r}")
        for n in ("stale_after_s", "reference_timeout_s", "diagnostics_period_s"):
            v = getattr(self, n)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{n} must be a positive number, got {v!r}")


class ControllerBase(FlexNode):
    """What the MPC and PID nodes share: reference, safe command, parking, diagnostics."""

    def _setup_common(self, input_topic: str, local_input: bool = False, command_sink=None):
        """Publisher, reference and input; ``local_input``: the input is handed over
        in-process (no subscription); ``command_sink(stamp, tau)`` gets every command right
        after it is published."""
        self.cmd_codec = JointStateCodec(T.COMMAND_NAMES)
        qo = common.QOS_OVERRIDES()
        self.pub_cmd = self.create_publisher(
            JointState, T.node_topic(T.TORQUE_COMMAND), pub_qos(T.TORQUE_COMMAND),
            qos_overriding_options=qo)
        self._command_sink = command_sink
        self.reference = ReferenceInput(self, self._on_reference)
        self.sub_in = None if local_input else self.create_subscription(
            JointState, T.node_topic(input_topic), self.take_input,
            qos(input_topic, mode=self.cfg.mode, control_reader=True), raw=True,
            qos_overriding_options=qo)
        self.input_topic = input_topic
        self.pending = None                 # an input waiting for the reference: a callable
        self.pending_deadline = 0.0
        self.last_cmd = 0.0
        self.safe_sent = False
        self.last_rx: float | None = None
        self.n_in = 0
        self.n_cmd = 0
        self.n_invalid = 0
        self.n_stale = 0
        self.n_safe = 0
        self.n_no_reference = 0
        self.rate = RateMeter()
        self.step_time = Samples(5000)
        self._last_report: dict[str, int] = {}
        self._timer = self.create_timer(0.01, self._on_timer,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _endpoints(self):
        subs = {T.REFERENCE: self.reference.sub}
        if self.sub_in is not None:
            subs[self.input_topic] = self.sub_in
        return endpoint_counts({T.TORQUE_COMMAND: self.pub_cmd}, subs)

    # ------------------------------------------------------------------ flow
    def _on_reference(self) -> None:
        if self.pending is not None:
            answer, self.pending = self.pending, None
            answer()

    def take_input(self, data: bytes) -> None:
        """A serialized input (from the subscription, or handed over in-process)."""
        self._arrived(lambda: self._handle(data))

    def _arrived(self, answer) -> None:
        """An input came: ``answer()`` handles it now, or once the reference is known."""
        self.last_rx = time.monotonic()
        self.n_in += 1
        if self.reference.q_ref_rad is None and not self.realtime:
            if self.pending is None:
                self.pending_deadline = time.monotonic() + self.cfg.reference_timeout_s
            self.pending = answer  # answer the newest input once the reference is known
            return
        answer()

    def _on_timer(self) -> None:
        self._take_updates()
        if self.pending is not None and time.monotonic() > self.pending_deadline:
            answer, self.pending = self.pending, None
            self.get_logger().warning("no reference received: sending the safe command")
            answer()

    def _take_updates(self) -> None:
        upd = self.node_params.take_update()
        if upd is not None:
            self.cfg = upd

    def _publish(self, stamp: int, tau: float) -> None:
        self.pub_cmd.publish(self.cmd_codec.encode(stamp, None, None, [tau]))
        if self._command_sink is not None:
            self._command_sink(stamp, tau)
        self.last_cmd = tau
        self.n_cmd += 1
        self.rate.tick()

    def _send_safe(self, stamp: int) -> None:
        tau = 0.0 if self.cfg.safe_command == "zero" else self.last_cmd
        self.n_safe += 1
        self.safe_sent = True
        self._publish(stamp, tau)

    _last_input_ns: int | None = None
    n_resumes: int = 0

    def _is_stale(self, stamp: int) -> bool:
        return self.realtime and (wall_ns() - stamp) * 1e-9 > self.cfg.stale_after_s

    def _base_status(self) -> tuple[dict, tuple[int, str] | None]:
        st = self.step_time.stats(1e6)
        values = {
            "mode": self.cfg.mode,
            "inputs": self.n_in,
            "commands": self.n_cmd,
            "rate_hz": self.rate.rate_hz(),
            "invalid_inputs": self.n_invalid,
            "stale_inputs": self.n_stale,
            "safe_commands": self.n_safe,
            "resumes_after_gap": self.n_resumes,
            "no_reference": self.n_no_reference,
            "has_reference": self.reference.q_ref_rad is not None,
            "q_ref_rad": math.nan if self.reference.q_ref_rad is None else self.reference.q_ref_rad,
            "refused_references": self.reference.n_refused,
            "step_median_us": st["median"],
            "step_p99_us": st["p99"],
            "step_max_us": st["max"],
            "last_command_nm": self.last_cmd,
        }
        age, any_rx = self.input_age_s(self.last_rx)
        values["input_age_s"] = age if any_rx else math.nan
        # lockstep inputs pause whenever the plant waits: staleness is a realtime notion
        if self.realtime and age > max(self.cfg.stale_after_s, 0.5):
            since = "" if any_rx else " (none since the start)"
            return values, (WARN, f"stale input: no {self.input_topic} for {age:.2f} s{since}")
        now = {k: values[k] for k in ("invalid_inputs", "stale_inputs", "safe_commands")}
        news = {k: v - self._last_report.get(k, 0) for k, v in now.items()}
        self._last_report = now
        if any(v > 0 for v in news.values()):
            parts = [f"{v} {k.replace('_', ' ')}" for k, v in news.items() if v > 0]
            return values, (WARN, "since last report: " + ", ".join(parts))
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
        self.scenario_params = ScenarioParameters(
            self, "mpc", NODE_SCALARS["controller"], model=True, observer=True, mpc=True)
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
        self._setup_common(T.STATE_ESTIMATE, local_input, command_sink)
        self.n_plant_torque_plans = 0         # plans from the torque the plant reports
        self.status_counts: Counter[str] = Counter()
        self.iterations = Samples(5000)
        self.solve_time = Samples(5000)
        self.last_status = ""
        self.safe_stop = False
        self.diagnostics = Diagnostics(self, self._status, self.cfg.diagnostics_period_s,
                                       self._endpoints())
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
        stamp = m.stamp_ns
        if (m.names != self.est_names or m.position.shape[0] != len(self.est_names)
                or m.velocity.shape[0] != len(self.est_names)):
            self._take_updates()
            self.n_invalid += 1
            return self._send_safe(stamp)
        x = state_from_estimate(m.position, m.velocity, self.n_elastic)
        tau_plant = float(m.effort[0]) if m.effort.shape[0] else math.nan
        return self._answer(stamp, x, tau_plant)

    def _answer(self, stamp: int, x, tau_plant: float) -> None:
        """Answer the estimate ``x`` stamped ``stamp`` (see the module docstring)."""
        self._take_updates()
        if self._is_stale(stamp):
            self.n_stale += 1
            return self._send_safe(stamp)
        q_ref = self.reference.q_ref_rad
        if q_ref is None:
            self.n_no_reference += 1
            return self._send_safe(stamp)
        t0 = time.perf_counter()
        u_prev = self.last_cmd if self.safe_sent else None
        first_range = None
        now = wall_ns()
        if self.realtime:
            # the torque in force at the plant when it measured (relayed by the observer), and
            # our last command, which may still be applied before this answer: the next torque
            # must be within dtau_max of both. After a gap only the plant's torque counts (our
            # last command is too old to be applied); none reported: the watchdog's zero
            gap = (self._last_input_ns is not None
                   and (now - self._last_input_ns) * 1e-9 > self.cfg.stale_after_s)
            dmax = self.mpc.config.dtau_max_nm
            if math.isfinite(tau_plant):
                u_prev = tau_plant
                if abs(tau_plant - self.last_cmd) > 1e-9:
                    self.n_plant_torque_plans += 1
                    if not gap and abs(tau_plant - self.last_cmd) <= 2 * dmax:
                        lo, hi = sorted((tau_plant, self.last_cmd))
                        first_range = (hi - dmax, lo + dmax)
            elif gap:
                u_prev = 0.0
            self.n_resumes += int(gap)
            self._last_input_ns = now
        res = self.mpc.step(x, q_ref, u_prev, first_range)
        self.safe_sent = False
        self._publish(stamp, res.tau_nm)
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
            "plans_from_plant_torque": self.n_plant_torque_plans,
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
