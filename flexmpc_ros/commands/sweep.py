"""flexmpc sweep: a study file's closed loops on a Dask cluster, into a table and maps."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

HELP = ("run a study (a base scenario and axes of plant factors, mesh, tuning, seeds) on Dask; "
        "resumable; writes a table (Parquet/CSV) and heatmaps")

DEFAULT_OUT = "out/sweep"
#: The value of the summary plot.
SUMMARY_VALUE = "settle_0p02mm_ms"
VALUE_LABELS = {
    "settle_1mm_ms": "settling to |u10| < 1 mm [ms]",
    "settle_0p1mm_ms": "settling to |u10| < 0.1 mm [ms]",
    "settle_0p02mm_ms": "settling to |u10| < 0.02 mm [ms]",
    "overshoot_pct": "overshoot [%]",
    "rise_ms": "rise time 10-90 % [ms]",
    "peak_u10_mm": "peak |u10| [mm]",
    "max_abs_torque_nm": "max |tau| [N m]",
}


def add_arguments(p) -> None:
    p.add_argument("study", nargs="?", metavar="STUDY",
                   help="a study file (YAML), or the name of a shipped study (see --list)")
    p.add_argument("--list", action="store_true", help="list the shipped studies and exit")
    p.add_argument("--out", metavar="DIR", default=None,
                   help=f"output directory: results store, table, plots (default "
                        f"{DEFAULT_OUT}/<study name>); a rerun computes only missing points")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT", default=None,
                   help="run on this existing Dask scheduler (default: an embedded "
                        "LocalCluster)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes of the embedded LocalCluster (default: one per CPU)")
    p.add_argument("--format", choices=("parquet", "csv"), default="parquet",
                   help="table format (default parquet)")
    p.add_argument("--no-plots", action="store_true", help="write the table only")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print one JSON object (the run)")
    p.set_defaults(_parser=p)


def _resolve(study: str) -> Path:
    from flexmpc_ros.studies import shipped_studies

    p = Path(study)
    if p.exists() or p.suffix in (".yaml", ".yml") or "/" in study:
        return p
    shipped = shipped_studies()
    if study in shipped:
        return shipped[study]
    return p


def _fmt(v) -> str:
    """A slice value for a title or file name: numbers in %g, a mesh as ``4x4x8``, anything
    else (a controller name) as it is."""
    from flexmpc_ros.studies.table import cell

    v = cell(v)
    return f"{v:g}" if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v)


def _plots(study, rows, out: Path) -> list[str]:
    from flexmpc_ros.analysis.maps import heatmap_grid, plot_heatmap, plot_summary

    files = []
    axes = {a.name: a for a in study.axes}
    for h in study.plots:
        at = dict(h.at)
        grid = heatmap_grid(rows, h.x, h.y, h.value, at, axes[h.x].values, axes[h.y].values)
        rest = [a for a in axes if a not in (h.x, h.y)]
        free = [a for a in rest if a not in at]
        parts = [f"{k} = {_fmt(v)}" for k, v in at.items()]
        if free:
            parts.append(f"worst case over {', '.join(free)}")
        name = f"heatmap_{h.value}_{h.x}_{h.y}" + "".join(f"_{k}{_fmt(v)}" for k, v in at.items())
        files.append(plot_heatmap(
            grid, out / f"{name}.png", xlabel=f"{h.x} (true plant / model)" if h.x != "mesh"
            else h.x, ylabel=f"{h.y} (true plant / model)", value_label=VALUE_LABELS.get(
                h.value, h.value),
            title=f"{study.name}: " + ("; ".join(parts) if parts else f"{h.x} x {h.y}"),
        ).name)
    files.append(plot_summary(
        rows, list(study.axis_names), SUMMARY_VALUE, out / f"summary_{SUMMARY_VALUE}.png",
        value_label=VALUE_LABELS[SUMMARY_VALUE], title=f"{study.name}: every point",
        by_name=study.design == "cases",
    ).name)
    return files


def run(args) -> int:
    from flexmpc_ros.studies import shipped_studies
    from flexmpc_ros.studies.points import expand
    from flexmpc_ros.studies.spec import StudyError, load_study

    parser = args._parser
    if args.list:
        for name, path in shipped_studies().items():
            print(f"{name}\t{path}")
        return 0
    if not args.study:
        parser.error("a STUDY (file or shipped name) is required, or --list")
    if args.workers is not None and not 1 <= args.workers <= 1024:
        parser.error(f"--workers must be in [1, 1024], got {args.workers}")
    if args.workers is not None and args.scheduler:
        parser.error("--workers sizes the embedded cluster; it cannot go with --scheduler")
    try:
        study = load_study(_resolve(args.study))
        points = expand(study)
    except StudyError as exc:
        print(f"flexmpc sweep: {exc}", file=sys.stderr)
        return 2
    return _run(args, study, points)


def _run(args, study, points) -> int:
    from flexmpc_ros.studies.engine import DaskSession, PointFailed, run_points
    from flexmpc_ros.studies.store import ResultStore
    from flexmpc_ros.studies.table import write_table

    out = Path(args.out) if args.out else Path(DEFAULT_OUT) / study.name
    try:
        store = ResultStore(out)
    except (OSError, ValueError) as exc:
        print(f"flexmpc sweep: results store in {out}: {exc}", file=sys.stderr)
        return 1
    t0 = time.perf_counter()
    closing = None      # the cluster closes while the table and the plots are written
    try:
        with store:
            n_missing = sum(p.key not in store for p in points)
            print(f"study {study.name}: {len(points)} points, {len(points) - n_missing} "
                  f"stored, {n_missing} to compute", file=sys.stderr)
            stats = None
            if n_missing:
                try:
                    session = DaskSession(args.scheduler, args.workers)
                except ConnectionError as exc:
                    print(f"flexmpc sweep: {exc}", file=sys.stderr)
                    return 1
                try:
                    stats = run_points(points, store, session.client, desc=study.name,
                                       progress=not args.no_progress)
                except PointFailed as exc:
                    print(f"flexmpc sweep: {exc}", file=sys.stderr)
                    return 1
                finally:
                    closing = session.close_behind()
            results = dict(store.rows)
        table = write_table(points, results, out / f"table.{args.format}", args.format)
        from flexmpc_ros.studies.table import rows as table_rows

        _, rows = table_rows(points, results)
        plots = [] if args.no_plots else _plots(study, rows, out)
        from flexmpc_ros.studies.corners import corner_table

        corners = corner_table(study, rows)
        if corners:
            (out / "corners.md").write_text(corners)
    finally:
        if closing is not None:
            closing.join()
    n_unstable = sum(not r["stable"] for r in rows)
    doc = {
        "study": study.name,
        "source": study.source,
        "out": str(out),
        "n_points": len(points),
        "n_stored_before": len(points) - n_missing,
        "n_computed": stats.n_computed if stats else 0,
        "warm_up_s": stats.warm_up_s if stats else 0.0,
        "compute_wall_s": stats.wall_s if stats else 0.0,
        "points_per_s": stats.rate_per_s if stats else None,
        "n_workers": stats.n_workers if stats else None,
        "scheduler": stats.scheduler if stats else None,
        "cpu_s_per_point_mean": (sum(r["cpu_s"] for r in rows) / len(rows)) if rows else None,
        "n_unstable": n_unstable,
        "table": str(table),
        "plots": plots,
        "wall_s": time.perf_counter() - t0,
    }
    (out / "run.json").write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    if args.json:
        json.dump(doc, sys.stdout, sort_keys=True)
        sys.stdout.write("\n")
    else:
        rate = (f", {doc['points_per_s']:.2f} points/s on {doc['n_workers']} workers"
                if stats else "")
        warm = f" after {doc['warm_up_s']:.1f} s of worker warm-up" if stats else ""
        print(f"{study.name}: {len(rows)} points ({doc['n_computed']} computed in "
              f"{doc['compute_wall_s']:.1f} s{rate}{warm}), {n_unstable} unstable; "
              f"mean CPU per point {doc['cpu_s_per_point_mean']:.3f} s")
        print(f"table: {table}")
        if plots:
            print(f"plots: {', '.join(str(out / p) for p in plots)}")
    return 0
