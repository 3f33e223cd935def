"""pid_node: the PID baseline on the ROS 2 graph.

Runs the :class:`~flexmpc_ros.control.pid.PidController` that ``build_blocks`` creates for the
scenario (clamped to the actuator limit). For every measurement it computes
``pid.step(q_ref, q_measured, control_dt_s)`` and publishes the torque stamped with the
measurement's stamp. It sees only the measured crank angle, as in the paper.

- subscribes ``/flexmpc/measurement`` and ``/flexmpc/reference`` (transient local);
- publishes ``/flexmpc/torque_command`` and ``/diagnostics``.

The timing rules are those of :class:`~flexmpc_ros.sim.loop.PidStep` (the node decodes, calls
it and publishes its command). Bad input: a measurement with wrong names or sizes, or
(``realtime``) older than ``stale_after_s``, gets the safe command (zero or hold,
``safe_command``) and is counted; a non-finite angle makes the PID hold its output (its own
guard, counted). Without a reference the input waits for it in ``lockstep``
(``reference_timeout_s``) and gets the safe command in ``realtime``. Every ``pid.*``
parameter can change at run time (validated by building a new ``PidConfig``, applied before
the next step; the integrator and filter states are kept).
"""
from __future__ import annotations

import sys
import time
from dataclasses import replace

from ..recording import topics
from ..sim.loop import PidStep
from .codec import CdrError, JointStateCodec
from .controller_node import ControllerBase, ControllerNodeConfig
from .diagnostics import OK, Diagnostics
from .node import run_node
from .params import ConfigParameters, ScenarioParameters


class PidNode(ControllerBase):
    """The PID controller node (module docstring)."""

    def __init__(self, **kwargs):
        super().__init__("pid", **kwargs)
        from ..sim.closedloop import build_blocks

        self.node_params = ConfigParameters(
            self, ControllerNodeConfig, read_only=("mode", "diagnostics_period_s"))
        self.scenario_params = ScenarioParameters.for_node(self, "pid", "pid")
        self.cfg = self.node_params.config
        self.realtime = self.cfg.mode == "realtime"
        self.scenario = self.scenario_params.scenario
        self.pid = build_blocks(self.scenario, with_plant=False).pid
        self.dt_s = float(self.scenario.control_dt_s)
        self.controller_step = PidStep(self.pid, self.dt_s, **self._step_options())
        self.meas_codec = JointStateCodec(topics.MEASUREMENT_NAMES)
        self._setup_common(topics.MEASUREMENT)
        self.diagnostics = Diagnostics(self, self._status, self.cfg.diagnostics_period_s,
                                       self._endpoints(), deferred=self.realtime)
        c = self.pid.config
        self.get_logger().info(
            f"{self.cfg.mode} PID: kp {c.kp:g}, ki {c.ki:g}, kd {c.kd:g}, Ts "
            f"{self.dt_s * 1e3:g} ms, clamp [{c.u_min_nm:g}, {c.u_max_nm:g}] N m")

    def _take_updates(self) -> None:
        super()._take_updates()
        new = self.scenario_params.pid.take_update()
        if new is not None:
            self.pid.config = replace(self.scenario, pid=new).pid_config()

    def _handle(self, data: bytes) -> None:
        self._take_updates()
        try:
            m = self.meas_codec.decode(data)
        except CdrError:
            self.n_invalid += 1
            return
        if (m.names != topics.MEASUREMENT_NAMES
                or m.position.shape[0] != len(topics.MEASUREMENT_NAMES)):
            return self._send_invalid(m.stamp_ns)
        t0 = time.perf_counter()
        cmd = self.controller_step.answer(m.stamp_ns, float(m.position[0]),
                                          self.reference.q_ref_rad, self._now_ns())
        self._send(cmd)
        if cmd.safe is None:
            self.step_time.add(time.perf_counter() - t0)
        return None

    def _status(self):
        values, override = self._base_status()
        c = self.pid.config
        values.update({
            "integral_nm": self.pid.integral_nm,
            "held_outputs": self.pid.n_invalid_inputs,
            "kp": c.kp, "ki": c.ki, "kd": c.kd,
        })
        if override is not None:
            return override[0], override[1], values
        if not self.n_cmd:
            return OK, "waiting for measurements", values
        return OK, "controlling", values


def main(args=None) -> int:
    """Entry point of the ``pid_node`` executable."""
    return run_node(PidNode, args)


if __name__ == "__main__":
    sys.exit(main())
