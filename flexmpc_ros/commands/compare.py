"""``flexmpc compare FILE.mcap ...``: metrics of several recordings side by side (paper, Table 2).

Each file gets a label from its metadata (``MPC @ 1 kHz``, ``MPC @ 100 Hz``, ``PID``, see
:func:`flexmpc_ros.analysis.runs.run_label`) unless ``--labels`` names them; a row whose label is
one of the paper's is followed by the paper's figures.

Exit status: 0 on success; 2 for a missing file or bad arguments; 1 for a file that is not a
readable MCAP recording, a recording without the series the metrics need (the other rows are
still printed), or a plot that cannot be written.
"""
from __future__ import annotations

import json
import sys

from .inspect import add_zoom_argument, jsonable, load_run, metrics_or_error

HELP = "the metrics of several recordings side by side (paper's Table 2) and an overlay plot"


def add_arguments(parser) -> None:
    parser.add_argument("files", nargs="+", metavar="FILE.mcap", help="recordings to compare")
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    parser.add_argument("--plot", metavar="FILE.png", help="overlay of q, u10 and torque")
    parser.add_argument("--labels", nargs="+", metavar="LABEL", help="one row label per file")
    add_zoom_argument(parser)
    parser.add_argument(
        "--no-paper", action="store_true", help="do not add the paper's rows to the table"
    )


def run(args) -> int:
    prog = "flexmpc compare"
    if args.labels is not None and len(args.labels) != len(args.files):
        print(
            f"{prog}: error: --labels needs one label per file ({len(args.files)}), "
            f"got {len(args.labels)}",
            file=sys.stderr,
        )
        return 2
    if args.plot is not None and not str(args.plot).lower().endswith(".png"):
        print(f"{prog}: error: --plot expects a FILE.png, got {args.plot}", file=sys.stderr)
        return 2
    if not (args.zoom_mm >= 0):
        print(f"{prog}: error: --zoom-mm must be >= 0, got {args.zoom_mm}", file=sys.stderr)
        return 2
    runs = []
    for path in args.files:
        r, status = load_run(path, prog)
        if r is None:
            return status
        runs.append(r)

    from ..analysis.runs import reference_step, response_series, run_label, unique_labels
    from ..sim.metrics import PAPER_TABLE2, format_tables

    labels = list(args.labels) if args.labels else [run_label(r) for r in runs]
    labels = unique_labels(labels, [r.path for r in runs])
    rows, entries, failed = [], [], False
    for label, r in zip(labels, runs, strict=True):
        metrics, error = metrics_or_error(r)
        if metrics is None:
            failed = True
            print(f"{prog}: error: {error}", file=sys.stderr)
        if r.truncated:
            print(f"{prog}: warning: {r.path} is truncated", file=sys.stderr)
        rows.append((label, metrics or {}))
        entries.append({"file": r.path, "label": label, "metrics": metrics,
                        "metrics_error": error})
    paper = None if args.no_paper else PAPER_TABLE2

    if args.plot is not None:
        from ..analysis.plots import plot_runs

        series, q_refs = [], []
        for label, r in zip(labels, runs, strict=True):
            try:
                s = response_series(r)
            except ValueError:
                continue
            try:
                q_ref, t_step = reference_step(r, s["t_s"])
                q_refs.append(q_ref)
            except ValueError:
                t_step = float(s["t_s"][0])
            # times after each run's step, so runs on different clocks overlay
            series.append((label, s["t_s"] - t_step, s["q_rad"], s["u10_m"], s["tau_nm"]))
        if not series:
            print(f"{prog}: error: no recording has a q/u10 series to plot", file=sys.stderr)
            return 1
        q_ref = q_refs[0] if q_refs and all(q == q_refs[0] for q in q_refs) else None
        try:
            plot_runs(series, args.plot, title=" vs ".join(x[0] for x in series),
                      q_ref_rad=q_ref, zoom_u10_mm=args.zoom_mm or None,
                      xlabel="t - t_step [s]")
        except OSError as exc:
            print(f"{prog}: error: cannot write {args.plot}: {exc}", file=sys.stderr)
            return 1

    if args.json:
        obj = {"runs": entries, "paper": paper}
        if args.plot is not None:
            obj["plot"] = str(args.plot)
        print(json.dumps(jsonable(obj), allow_nan=False))
    else:
        sys.stdout.write(format_tables(rows, paper=paper))
        for e in entries:
            print(f"  {e['label']}: {e['file']}")
        if args.plot is not None:
            print(f"plot: {args.plot}")
    return 1 if failed else 0
