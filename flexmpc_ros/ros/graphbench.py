"""The realtime graph's budget, measured against the middleware's floor in the same run.

:func:`graph_budget` runs, one after the other on this machine:

1. the floor (:func:`flexmpc_ros.ros.floor.measure_floor`): a bare two-process rclpy relay at
   1 kHz on the transport and QoS of the realtime control path;
2. the realtime MPC graph (:func:`flexmpc_ros.ros.launch.run_graph`) for ``duration_s``,
   optionally with ``load`` busy processes at normal priority beside it (one per core: what a
   robot computer running other work looks like);
3. the floor again;
4. a short lockstep MPC run, for its plant steps per wall second.

and reports per process the CPU per 1 ms period (cores x 1 ms), the per-node step times the
nodes report on ``/diagnostics`` (observer update, MPC step, QP solve), the deadline figures
of the recording, and the graph's measurement-to-command latency as a ratio to the floor's
round trip.

The floor is measured on both sides of the graph because a shared host changes speed over
tens of seconds: a ratio to a floor taken only before the graph says as much about the
host's phase as about the graph. The ratio's reference is the mean of the two medians. Both
floors run without the ``load``: the reference is the middleware on the idle machine.
"""
from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: targets of spec/benchmarks.md for the realtime MPC graph at 1 kHz
TARGETS = {
    "graph_cpu_cores": ("<=", 1.0),
    "graph_cpu_cores_max_process": ("<=", 0.35),
    "latency_ratio_to_floor": ("<=", 1.3),
    "latency_p99_us": ("<=", 1000.0),
    "messages_lost": ("<=", 0),
    "lockstep_steps_per_wall_s": (">=", 800.0),
}
ON_TIME_TARGET = {0: 0.995, 1: 0.99}      # idle / with load


@contextlib.contextmanager
def busy_load(n: int):
    """``n`` busy-looping processes at normal priority for the duration of the block."""
    procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"],
                              stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL) for _ in range(n)]
    try:
        yield procs
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()


def _last_statuses(run) -> dict[str, dict]:
    """The last status of each node in the recording's /diagnostics."""
    out: dict[str, dict] = {}
    for sample in run.diagnostics:
        for st in sample.statuses:
            out[st["name"]] = st["values"]
    return out


def _node_step_times(run) -> dict:
    """Step times the nodes reported last on /diagnostics [us]."""
    keys = ("step_median_us", "step_p99_us", "qp_solve_time_median_us", "qp_solve_time_p99_us")
    out = {}
    for name, values in _last_statuses(run).items():
        got = {k: float(values[k]) for k in keys if k in values}
        if got:
            out[name] = got
    return out


def bracketing_floor(before: dict, after: dict) -> dict:
    """The floor measured before and after the graph, as one: the mean of the two runs'
    round-trip medians, p99s and CPU per process; the two runs under ``before`` and
    ``after``."""
    keys = ("rtt_median_us", "rtt_p99_us")
    out = {k: 0.5 * (before[k] + after[k]) for k in keys}
    out["cpu_cores"] = {k: 0.5 * (before["cpu_cores"][k] + after["cpu_cores"][k])
                        for k in before["cpu_cores"]}
    out["n"] = before["n"] + after["n"]
    for k in ("reliability", "depth"):
        out[k] = before[k]
    out["before"], out["after"] = before, after
    return out


def graph_budget(duration_s: float = 10.0, load: int = 0, floor_s: float = 5.0,
                 rt_priority: int = 20, layout: str = "composed", log=print) -> dict:
    from ..analysis.runs import run_metrics
    from ..recording.reader import read_run
    from ..sim.closedloop import Scenario
    from .floor import measure_floor
    from .launch import run_graph

    out: dict = {"load_processes": load, "layout": layout, "rt_priority": rt_priority}
    with tempfile.TemporaryDirectory(prefix="flexmpc_bench_") as tmp:
        bag = Path(tmp) / "graph.mcap"
        log(f"middleware floor: two-process relay at 1 kHz for {floor_s:g} s ...")
        before = measure_floor(floor_s, reliability="best_effort", rt_priority=rt_priority)
        log(f"realtime MPC graph for {duration_s:g} s"
            + (f" beside {load} busy processes" if load else "") + " ...")
        with busy_load(load) if load else contextlib.nullcontext():
            res = run_graph(Scenario(controller="mpc", duration_s=duration_s), mode="realtime",
                            bag=bag, rt_priority=rt_priority, layout=layout)
        log(f"middleware floor again for {floor_s:g} s ...")
        after = measure_floor(floor_s, reliability="best_effort", rt_priority=rt_priority)
        out["floor"] = floor = bracketing_floor(before, after)
        run = read_run(str(bag))
        m = run_metrics(run)
        log("lockstep MPC graph for 2 s ...")
        lres = run_graph(Scenario(controller="mpc", duration_s=2.0), mode="lockstep",
                         bag=Path(tmp) / "lockstep.mcap", layout=layout)
    cores = res.cpu_cores
    out.update({
        "connect_s": res.connect_s,
        "cpu_cores": cores,             # = ms of CPU per 1 ms period
        "graph_cpu_cores": sum(cores.values()),
        "graph_cpu_cores_max_process": max(cores.values()) if cores else None,
        "floor_cpu_cores": floor["cpu_cores"],
        "node_step_times_us": _node_step_times(run),
        "lockstep_steps_per_wall_s": lres.steps_per_wall_s,
    })
    for k in ("on_time_fraction", "latency_median_us", "latency_p99_us", "messages_lost",
              "late_commands", "stable", "settle_0p02mm_ms", "settle_0p1mm_ms",
              "settle_1mm_ms", "overshoot_pct"):
        out[k] = m.get(k)
    rtt = floor.get("rtt_median_us")
    out["latency_ratio_to_floor"] = (m["latency_median_us"] / rtt
                                     if rtt and m.get("latency_median_us") else None)
    targets = dict(TARGETS)
    targets["on_time_fraction"] = (">=", ON_TIME_TARGET[1 if load else 0])
    out["targets"] = {}
    for k, (op, v) in targets.items():
        got = out.get(k)
        met = got is not None and (got >= v if op == ">=" else got <= v)
        out["targets"][k] = {"op": op, "value": v, "met": bool(met)}
    out["machine"] = {"cpus": os.cpu_count(), "loadavg_1min": os.getloadavg()[0]}
    out["wall_time"] = time.strftime("%Y-%m-%dT%H:%M:%S")
    return out
