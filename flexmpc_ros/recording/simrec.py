"""Recording an in-process simulation with the topics and schemas of a ROS 2 run."""
from __future__ import annotations

import math

from flexmpc_ros.recording import content, messages, topics
from flexmpc_ros.recording.bag import BagWriter

#: In-process runs publish /diagnostics at this period of simulated time [s].
DIAGNOSTICS_PERIOD_S = 0.1


def _ns(t_s: float) -> int:
    return int(round(t_s * 1e9))


class SimRecorder:
    """Writes :func:`flexmpc_ros.sim.closedloop.simulate` to MCAP.

    Stamps, ``publish_time`` and ``log_time`` are all the simulated time (there is no
    transport: a message is sent and received when it is made), the file's time base
    ``simulated``, so a lockstep ROS 2 recording of the same scenario has the same content.
    """

    def __init__(self, path, mode: str = "inprocess"):
        self.path = path
        self.mode = mode
        self.bag = BagWriter(path, time_base="simulated")
        self._last_cmd_stamp_s = math.nan
        self._next_diag_s = 0.0
        self._model = None
        self._nominal = None

    def start(self, scenario, blocks) -> None:
        meta = scenario.describe()
        meta["mode"] = self.mode
        self.bag.add_run_metadata(meta)
        self._model = blocks.plant.model
        self._state_layout = content.PlantStateLayout(self._model)
        if blocks.observer is not None:
            from flexmpc_ros.model.erls import ErlsModel

            self._nominal = ErlsModel(scenario.model)
            self._est_layout = content.StateEstimateLayout(self._nominal, blocks.observer)
        self.bag.write(topics.REFERENCE, content.reference(0, scenario.q_ref_rad), 0)

    def control(self, t_s: float, y, u: float, blocks, mpc_result) -> None:
        ns = _ns(t_s)
        self.bag.write(topics.MEASUREMENT, content.measurement(ns, y), ns)
        if blocks.observer is not None:
            est = content.state_estimate(ns, self._nominal, blocks.observer, self._est_layout)
            self.bag.write(topics.STATE_ESTIMATE, est, ns)
        self.bag.write(topics.TORQUE_COMMAND, content.command(ns, u), ns)
        self._last_cmd_stamp_s = t_s
        if t_s + 1e-12 >= self._next_diag_s:
            self._next_diag_s += DIAGNOSTICS_PERIOD_S
            self.bag.write(topics.DIAGNOSTICS, self._diagnostics(ns, blocks, mpc_result), ns)

    def plant(self, t_s: float, start, tau_applied: float) -> None:
        """One plant period that started at ``t_s`` from the snapshot ``start``."""
        ns = _ns(t_s)
        age = t_s - self._last_cmd_stamp_s
        self.bag.write(topics.PLANT_STATE,
                       content.plant_state(ns, start, tau_applied, self._state_layout, age), ns)

    def finish(self, result, final=None) -> None:
        """Close the recording; ``final``: the plant's snapshot after the last period, which
        completes the plant_state series (none after a fault)."""
        if result.fault is None and final is not None:
            ns = _ns(result.t_s[-1])
            self.bag.write(topics.PLANT_STATE,
                           content.plant_state(ns, final, result.tau_nm[-1], self._state_layout,
                                               applied=False), ns)
        self.bag.close()

    def _diagnostics(self, ns: int, blocks, res) -> dict:
        statuses = []
        if res is not None:
            level = messages.OK if not res.fallback else messages.WARN
            statuses.append(messages.diagnostic_status(
                "controller_node: mpc", level, f"QP {res.status}", values={
                    "qp_status": res.status, "qp_iterations": str(res.iterations),
                    "qp_solve_time_us": f"{res.solve_time_s * 1e6:.1f}",
                    "fallbacks": str(blocks.mpc.n_fallbacks),
                }))
        plant = blocks.plant
        statuses.append(messages.diagnostic_status(
            "plant_node", messages.OK, "in-process", values={
                "invalid_commands": str(plant.n_invalid_commands),
                "saturated_periods": str(plant.n_saturated),
            }))
        return messages.diagnostic_array(ns, statuses)
