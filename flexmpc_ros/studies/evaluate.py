"""One study point: the in-process closed loop, reduced to one row of the study's table.

:func:`evaluate` runs on a Dask worker; it takes the scenario and returns plain numbers, so
what travels back to the client is a few hundred bytes, not the logged series.
"""
from __future__ import annotations

import os
import socket
import time

import numpy as np

from flexmpc_ros.sim.closedloop import Scenario, simulate
from flexmpc_ros.sim.metrics import CHORD_KEYS, CHORD_PREFIX, METRIC_KEYS

#: The chord block's metrics (:func:`flexmpc_ros.sim.metrics.chord_metrics`).
CHORD_COLUMNS = tuple(CHORD_PREFIX + k for k in CHORD_KEYS)
#: The row's QP columns: :meth:`SimResult.qp_statistics` with a ``qp_`` prefix.
QP_COLUMNS = ("qp_iterations_median", "qp_iterations_max", "qp_solve_time_median_us",
              "qp_solve_time_p99_us", "qp_fallbacks", "qp_solved_fraction",
              "qp_closed_form_fraction")
#: The result columns of a row, in table order (inputs come before them).
RESULT_COLUMNS = METRIC_KEYS + CHORD_COLUMNS + (
    "fault",
    "max_abs_tau_cmd_nm",
) + QP_COLUMNS + (
    "cpu_s",
    "wall_s",
    "worker",
)


def evaluate(scenario: Scenario) -> dict:
    """Simulate ``scenario``; return the row of :data:`RESULT_COLUMNS`.

    The metrics are :func:`flexmpc_ros.sim.metrics.compute_metrics`' (Table 2 and the
    stability verdict; a plant fault counts as unstable) and the chord deflection's block
    (``chord_*``); the QP figures are over every control period (None for the PID and the
    open loop); ``cpu_s`` and ``wall_s`` are this process's CPU and wall time for the point;
    ``worker`` is ``host:pid``.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    res = simulate(scenario)
    row = {k: res.metrics.get(k) for k in METRIC_KEYS + CHORD_COLUMNS}
    for k, v in row.items():
        if isinstance(v, (float, np.floating)):
            row[k] = float(v) if np.isfinite(v) else None
    row["stable"] = bool(row["stable"])
    row["fault"] = res.fault
    row["max_abs_tau_cmd_nm"] = float(np.max(np.abs(res.tau_cmd_nm))) if res.tau_cmd_nm.size \
        else 0.0
    qp = res.qp_statistics()
    for k in QP_COLUMNS:
        row[k] = None if qp is None else qp[k.removeprefix("qp_")]
    row["cpu_s"] = time.process_time() - c0
    row["wall_s"] = time.perf_counter() - t0
    row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    return row


def warm_up() -> float:
    """Load what a point needs (modules, the compiled plant's cached machine code, OSQP) with
    a 2 ms closed loop; return the seconds it took. Run on every worker before the points, so
    the first point of each worker costs what the others do."""
    t0 = time.perf_counter()
    simulate(Scenario(duration_s=2e-3))
    return time.perf_counter() - t0
