"""``flexmpc inspect FILE.mcap``: summary and metrics of one recording.

Exit status: 0 on success (also for a truncated file, which is read up to its last complete
record and flagged); 2 for a missing file or bad arguments; 1 for a file that is not a readable
MCAP recording, or a plot that cannot be written.
"""
from __future__ import annotations

import json
import math
import sys

HELP = "metrics and a summary (topics, counts, duration, deadline figures) of one recording"


def add_zoom_argument(parser) -> None:
    """``--zoom-mm``, shared with ``flexmpc compare``."""
    parser.add_argument(
        "--zoom-mm",
        type=float,
        default=0.1,
        metavar="MM",
        help="half-range of the zoomed u10 panel of --plot [mm]; 0 for none (default 0.1)",
    )


def add_arguments(parser) -> None:
    parser.add_argument("file", metavar="FILE.mcap", help="recording to inspect")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    parser.add_argument("--plot", metavar="FILE.png", help="write q, u10 and torque against time")
    add_zoom_argument(parser)


def jsonable(obj):
    """Replace non-finite floats by None and numpy scalars/arrays by Python values."""
    from ..analysis.json_values import clean_json

    return clean_json(obj)


def load_run(path: str, prog: str):
    """Read a recording; returns ``(run, 0)`` or ``(None, exit_status)`` after a one-line error."""
    from ..recording.reader import RecordingError, read_run

    try:
        return read_run(path), 0
    except FileNotFoundError:
        print(f"{prog}: error: no such recording: {path} (expected an .mcap file)", file=sys.stderr)
        return None, 2
    except (RecordingError, OSError) as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return None, 1


def metrics_or_error(run):
    """``(metrics, None)`` or ``(None, reason)`` for a run without the needed series."""
    from ..analysis.runs import NoDataError, run_metrics

    try:
        return run_metrics(run), None
    except NoDataError as exc:
        return None, str(exc)
    except ValueError as exc:  # compute_metrics' own checks on the series
        return None, f"{run.path}: {exc}"


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _print_human(summary: dict, metrics: dict | None, error: str | None) -> None:
    out = sys.stdout
    print(f"file: {summary['file']}", file=out)
    print(f"  profile {summary['profile'] or '-'}, library {summary['library'] or '-'}", file=out)
    print(
        f"  duration {_fmt(summary['duration_s'])} s, {summary['message_count']} messages, "
        f"truncated: {_fmt(summary['truncated'])}, undecodable: {summary['decode_errors']}",
        file=out,
    )
    if summary["metadata"]:
        params = " ".join(f"{k}={json.dumps(v)}" for k, v in sorted(summary["metadata"].items()))
        print(f"  run: {params}", file=out)
    print(f"{'topic':28s} {'type':38s} {'count':>7s} {'rate Hz':>9s}  qos", file=out)
    for name, t in summary["topics"].items():
        q = t.get("qos")
        qos = (
            f"{q['reliability']}, {q['durability']}, {q['history']} {q['depth']}" if q else "-"
        )
        rate = "-" if t["rate_hz"] is None else f"{t['rate_hz']:.1f}"
        print(f"{name:28s} {t['type']:38s} {t['count']:7d} {rate:>9s}  {qos}", file=out)
    if summary["diagnostics"]:
        print("diagnostics (last values):", file=out)
        for name, d in sorted(summary["diagnostics"].items()):
            vals = ", ".join(f"{k}={v}" for k, v in d["last_values"].items())
            print(f"  {name} [{d['count']} reports, worst level {d['level_max']}]: {vals}",
                  file=out)
    if metrics is None:
        print(f"metrics: not available ({error})", file=out)
        return
    print(
        f"metrics (from {metrics['metrics_source']}, reference {metrics['q_ref_rad']:.6g} rad "
        f"at {metrics['t_step_s']:.6g} s):",
        file=out,
    )
    from ..sim.metrics import METRIC_KEYS

    keys = list(METRIC_KEYS) + [
        k
        for k in (
            "on_time_fraction", "latency_median_us", "latency_p99_us", "late_commands",
            "messages_lost", "plant_tick_gaps",
        )
        if k in metrics
    ]
    for k in keys:
        v = metrics.get(k)
        text = "not settled" if v is None and k.startswith("settle_") else _fmt(v)
        print(f"  {k:22s} {text}", file=out)


def run(args) -> int:
    prog = "flexmpc inspect"
    if args.zoom_mm is not None and not (args.zoom_mm >= 0 and math.isfinite(args.zoom_mm)):
        print(f"{prog}: error: --zoom-mm must be >= 0, got {args.zoom_mm}", file=sys.stderr)
        return 2
    if args.plot is not None and not str(args.plot).lower().endswith(".png"):
        print(f"{prog}: error: --plot expects a FILE.png, got {args.plot}", file=sys.stderr)
        return 2
    run_data, status = load_run(args.file, prog)
    if run_data is None:
        return status
    from ..analysis.runs import reference_step, response_series, run_label, run_summary

    summary = run_summary(run_data)
    metrics, error = metrics_or_error(run_data)
    if run_data.truncated:
        print(f"{prog}: warning: {args.file} is truncated; read up to its last complete record",
              file=sys.stderr)
    if args.plot is not None:
        try:
            s = response_series(run_data)
        except ValueError as exc:
            print(f"{prog}: error: cannot plot: {exc}", file=sys.stderr)
            return 1
        from ..analysis.plots import plot_runs

        try:
            q_ref, t_step = reference_step(run_data, s["t_s"])
        except ValueError:
            q_ref, t_step = None, float(s["t_s"][0])
        label = run_label(run_data)
        try:
            plot_runs(
                [(label, s["t_s"] - t_step, s["q_rad"], s["u10_m"], s["tau_nm"])],
                args.plot,
                title=f"{label}: {args.file}",
                q_ref_rad=q_ref,
                zoom_u10_mm=args.zoom_mm or None,
                xlabel="t - t_step [s]",
            )
        except OSError as exc:
            print(f"{prog}: error: cannot write {args.plot}: {exc}", file=sys.stderr)
            return 1
    if args.json:
        obj = {"summary": summary, "metrics": metrics, "metrics_error": error}
        if args.plot is not None:
            obj["plot"] = str(args.plot)
        print(json.dumps(jsonable(obj), allow_nan=False))
    else:
        _print_human(summary, metrics, error)
        if args.plot is not None:
            print(f"plot: {args.plot}")
    return 0
