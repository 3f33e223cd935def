"""flexmpc bench: the performance figures of spec/benchmarks.md, measured in one run."""
from __future__ import annotations

import platform
import sys
import time

import numpy as np

from flexmpc_ros.commands._common import emit_json

HELP = "measure plant speed and accuracy and the control step time (one run, medians)"


def add_arguments(p) -> None:
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--accuracy-horizon", type=float, default=0.5, metavar="S",
                   help="simulated time compared against the reference integration [s] "
                        "(the reference is slow: ~40 s per simulated second)")
    p.add_argument("--repeats", type=int, default=3, help="timing repeats (median reported)")
    p.add_argument("--graph", action="store_true",
                   help="also the ROS 2 figures: the middleware floor (a bare two-process relay), "
                        "then the realtime MPC graph for --graph-duration s (CPU per process per "
                        "1 ms period, latency as a ratio to the floor), then a lockstep run")
    p.add_argument("--graph-duration", type=float, default=10.0, metavar="S",
                   help="realtime graph run length with --graph (default 10 s)")
    p.add_argument("--load", type=int, default=0, metavar="N",
                   help="with --graph: N busy processes at normal priority beside the graph "
                        "(2 on this machine: one per core)")
    p.add_argument("--graph-only", action="store_true",
                   help="skip the in-process figures (plant, control step, accuracy)")


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def s0_torque_profile():
    """Torque applied by the MPC in scenario S0 (in-process), and the run itself."""
    from flexmpc_ros.sim.closedloop import Scenario, simulate

    res = simulate(Scenario())
    return res.tau_nm[:-1].copy(), res


def plant_speed(taus: np.ndarray, repeats: int) -> dict:
    """The emulator's step time on the S0 torque profile; the numpy reference path of the same
    integrator is timed over its first 300 steps in the same run, as the baseline."""
    from flexmpc_ros.model.plant import PlantEmulator

    walls = []
    for _ in range(repeats):
        plant = PlantEmulator()
        t0 = time.perf_counter()
        for tau in taus:
            plant.step(float(tau), 1e-3)
        walls.append(time.perf_counter() - t0)
    ref = PlantEmulator(backend="numpy")
    n_ref = min(300, len(taus))
    t0 = time.perf_counter()
    for tau in taus[:n_ref]:
        ref.step(float(tau), 1e-3)
    numpy_us = (time.perf_counter() - t0) / n_ref * 1e6
    sim_s = len(taus) * 1e-3
    med = float(np.median(walls))
    step_us = med / len(taus) * 1e6
    return {"plant_realtime_factor": sim_s / med, "plant_wall_s_median": med,
            "plant_wall_s_all": walls, "plant_sim_s": sim_s,
            "plant_step_us_median": step_us, "plant_step_numpy_us": numpy_us,
            "plant_speedup_vs_numpy": numpy_us / step_us}


def plant_accuracy(taus: np.ndarray, horizon_s: float) -> dict:
    from flexmpc_ros.model.erls import ErlsModel
    from flexmpc_ros.model.plant import PlantEmulator

    n = int(round(horizon_s / 1e-3))
    taus = taus[:n]
    plant = PlantEmulator()
    ys = [plant.true_outputs()]
    for tau in taus:
        plant.step(float(tau), 1e-3)
        ys.append(plant.true_outputs())
    ys = np.array(ys)
    model = ErlsModel()
    t0 = time.perf_counter()
    ref, cached = _cached_reference(model, taus, 1e-3)
    t_ref = time.perf_counter() - t0
    yr = np.array([model.outputs(x) for x in ref])
    # the reference's own error: its first periods again at 100 times tighter tolerances
    n_check = min(REFERENCE_CHECK_PERIODS, len(taus))
    from flexmpc_ros.model.integrator import reference_integrate

    tight = reference_integrate(model, np.zeros(model.nstates), taus[:n_check], 1e-3,
                                rtol=REFERENCE_RTOL * 1e-2, atol=REFERENCE_ATOL * 1e-2,
                                f=_compiled_f(model))
    return {
        "plant_error_q_rad": float(np.max(np.abs(ys[:, 0] - yr[:, 0]))),
        "plant_error_u10_rel": float(np.max(np.abs(ys[:, 1] - yr[:, 1]))
                                     / np.max(np.abs(yr[:, 1]))),
        "accuracy_horizon_s": n * 1e-3,
        "reference": f"scipy Radau IIA on the exact f (compiled), rtol {REFERENCE_RTOL:g}, "
                     f"atol {REFERENCE_ATOL:g}, restarted each 1 ms",
        "reference_self_error_q_rad": float(np.max(np.abs(tight[:, -1] - ref[:n_check + 1, -1]))),
        "reference_self_check_s": n_check * 1e-3,
        "reference_wall_s": t_ref,
        "reference_cached": cached,
    }


#: Tolerances of the accuracy reference. Radau at rtol 1e-8 agrees with rtol 1e-10 to about
#: 1e-14 rad on q (each run checks its first periods, ``reference_self_error_q_rad``), at a
#: third of the cost; either is eight orders below the figure it judges.
REFERENCE_RTOL, REFERENCE_ATOL = 1e-8, 1e-10
REFERENCE_CHECK_PERIODS = 20


def _compiled_f(model):
    from flexmpc_ros.model.integrator import pade_poles
    from flexmpc_ros.model.kernel import CompiledStep

    return CompiledStep(model, *pade_poles(3, 4)).f    # the same equations, compiled


def _cached_reference(model, taus: np.ndarray, dt_s: float):
    """:func:`reference_integrate` from rest, kept on disk between runs: ``(states, cached)``.

    The reference is a pure function of the model code, the parameters, the torques and its
    tolerances, so the cache key hashes exactly those: the source of the modules that define
    ``f`` and the integration, the parameters, the torque profile, the step and the
    tolerances. Any change to them computes it anew. ``FLEXMPC_CACHE_DIR`` (default
    ``~/.cache/flexmpc_ros``) holds the files.
    """
    import hashlib
    import inspect
    import os
    from pathlib import Path

    from flexmpc_ros.model import elements, erls, integrator, kernel, kinematics

    h = hashlib.sha256()
    for mod in (elements, erls, integrator, kernel, kinematics):
        h.update(inspect.getsource(mod).encode())
    h.update(repr(model.params).encode())
    h.update(np.ascontiguousarray(taus, dtype=float).tobytes())
    h.update(repr((float(dt_s), REFERENCE_RTOL, REFERENCE_ATOL)).encode())
    root = Path(os.environ.get("FLEXMPC_CACHE_DIR", Path.home() / ".cache" / "flexmpc_ros"))
    path = root / f"reference-{h.hexdigest()[:32]}.npy"
    if path.is_file():
        try:
            return np.load(path), True
        except (OSError, ValueError):
            pass                               # unreadable: compute it again
    from flexmpc_ros.model.integrator import reference_integrate

    ref = reference_integrate(model, np.zeros(model.nstates), taus, dt_s,
                              rtol=REFERENCE_RTOL, atol=REFERENCE_ATOL, f=_compiled_f(model))
    try:
        root.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npy")
        np.save(tmp, ref)
        tmp.replace(path)
    except OSError:
        pass                                   # a read-only home: no cache, same figures
    return ref, False


def control_step_times(repeats: int) -> dict:
    """Observer update + QP + bookkeeping per period in the S0 loop (``ControlLoop.command``)."""
    from flexmpc_ros.model.plant import PlantEmulator
    from flexmpc_ros.sim.closedloop import ControlLoop, Scenario, build_blocks

    samples = []
    qp = []
    for _ in range(repeats):
        sc = Scenario()
        blocks = build_blocks(sc)
        plant: PlantEmulator = blocks.plant
        loop = ControlLoop(blocks)
        for _k in range(sc.n_plant_steps):
            y = plant.measure()
            t0 = time.perf_counter()
            u = loop.command(y, sc.q_ref_rad)
            samples.append(time.perf_counter() - t0)
            qp.append(loop.last_mpc.solve_time_s)
            plant.step(u, 1e-3)
    s = np.array(samples) * 1e6
    q = np.array(qp) * 1e6
    return {"control_step_median_us": float(np.median(s)),
            "control_step_p99_us": float(np.percentile(s, 99)),
            "control_step_max_us": float(np.max(s)),
            "qp_solve_median_us": float(np.median(q)),
            "qp_solve_p99_us": float(np.percentile(q, 99)),
            "control_steps_timed": int(s.size)}


def run(args) -> int:
    if args.accuracy_horizon <= 0 or args.repeats < 1:
        print("flexmpc bench: error: --accuracy-horizon must be > 0 and --repeats >= 1",
              file=sys.stderr)
        return 2
    if args.load < 0 or not args.graph_duration > 0:
        print("flexmpc bench: error: --load must be >= 0 and --graph-duration > 0",
              file=sys.stderr)
        return 2
    t_start = time.perf_counter()
    out = {"machine": {"python": platform.python_version(), "platform": platform.platform(),
                       "cpus": __import__("os").cpu_count()}}
    if args.graph_only:
        return _graph_part(args, out, t_start)
    _log("S0 torque profile (in-process MPC run) ...")
    taus, _ = s0_torque_profile()
    _log("plant speed ...")
    out.update(plant_speed(taus, args.repeats))
    _log("control step ...")
    out.update(control_step_times(args.repeats))
    _log(f"plant accuracy against the reference over {args.accuracy_horizon} s (slow) ...")
    out.update(plant_accuracy(taus, args.accuracy_horizon))
    targets = {"plant_step_us_median": ("<=", 30.0), "plant_error_q_rad": ("<=", 1e-6),
               "plant_error_u10_rel": ("<=", 0.01), "control_step_median_us": ("<=", 60.0),
               "control_step_p99_us": ("<=", 250.0)}
    out["targets"] = {k: {"op": op, "value": v,
                          "met": bool(out[k] >= v if op == ">=" else out[k] <= v)}
                      for k, (op, v) in targets.items()}
    if args.graph:
        return _graph_part(args, out, t_start)
    return _emit(args, out, t_start)


def _graph_part(args, out: dict, t_start: float) -> int:
    from flexmpc_ros.ros.graphbench import graph_budget

    g = graph_budget(args.graph_duration, load=args.load, log=_log)
    out["graph"] = g
    for k, t in g["targets"].items():
        out.setdefault("targets", {})[f"graph.{k}"] = t
        out[f"graph.{k}"] = g.get(k)
    return _emit(args, out, t_start)


def _emit(args, out: dict, t_start: float) -> int:
    out["bench_wall_s"] = time.perf_counter() - t_start
    if args.json:
        emit_json(out)
        return 0
    for k, t in out.get("targets", {}).items():
        v = out.get(k)
        shown = f"{v:12.4g}" if isinstance(v, (int, float)) and v is not None else f"{v!s:>12}"
        print(f"{k:36s} {shown}   target {t['op']} {t['value']:g}   "
              f"{'met' if t['met'] else 'NOT met'}")
    if "plant_step_numpy_us" in out:
        print(f"plant step: {out['plant_step_us_median']:.1f} us compiled, "
              f"{out['plant_step_numpy_us']:.0f} us on the numpy path (same run): "
              f"{out['plant_speedup_vs_numpy']:.1f} x; reference "
              f"{'from the cache' if out.get('reference_cached') else 'computed'} in "
              f"{out.get('reference_wall_s', 0.0):.1f} s; its own error (first "
              f"{out.get('reference_self_check_s', 0.0) * 1e3:g} ms against 100 times tighter "
              f"tolerances) {out.get('reference_self_error_q_rad', float('nan')):.1e} rad")
    g = out.get("graph")
    if g:
        fl = g["floor"]
        print(f"floor (bare relay, best-effort readers, before / after the graph): round trip "
              f"median {fl['before']['rtt_median_us']:.0f} / {fl['after']['rtt_median_us']:.0f} "
              f"us (mean {fl['rtt_median_us']:.0f}), p99 {fl['rtt_p99_us']:.0f} us; CPU per 1 ms "
              "period: " + ", ".join(f"{k} {v:.3f} ms" for k, v in fl["cpu_cores"].items()))
        print("graph CPU per 1 ms period: "
              + ", ".join(f"{k} {v:.3f} ms" for k, v in g["cpu_cores"].items())
              + f"; total {g['graph_cpu_cores']:.3f} ms")
        print(f"graph latency median {g['latency_median_us']:.0f} us "
              f"({g['latency_ratio_to_floor']:.2f} x the floor's round trip), p99 "
              f"{g['latency_p99_us']:.0f} us; on time {g['on_time_fraction']:.4f}; lost "
              f"{g['messages_lost']}; node steps {g['node_step_times_us']}")
    print(f"bench took {out['bench_wall_s']:.1f} s")
    return 0
