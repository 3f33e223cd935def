"""flexmpc reproduce: the paper's studies end to end into a Markdown report, PNGs and JSON."""
from __future__ import annotations

import os
import shlex
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

HELP = ("re-run the paper's studies (model accuracy, observer, nominal MPC, robustness, tuning, "
        "PID comparison) into DIR/report.md, DIR/report.json and DIR/*.png")

DEFAULT_OUT = "out/reproduce"
#: Width of the progress bar [characters].
BAR_WIDTH = 30


def add_arguments(p) -> None:
    p.add_argument("--out", default=DEFAULT_OUT, metavar="DIR",
                   help=f"output directory (default {DEFAULT_OUT})")
    p.add_argument("--quick", action="store_true",
                   help="shortened runs (1.5 s) for a smoke test; not comparable with the paper")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="worker processes of a Dask LocalCluster (default: the number of CPUs; "
                        "1: in this process)")
    p.add_argument("--json", action="store_true",
                   help="print the report's JSON on stdout (human text goes to stderr)")
    p.set_defaults(_parser=p)


class ProgressBar:
    """A text progress bar on a stream: redrawn in place on a terminal, one line per update
    otherwise (logs, pipes)."""

    def __init__(self, total: int, stream=None, width: int = BAR_WIDTH):
        self.total = max(int(total), 1)
        self.done = 0
        self.stream = sys.stderr if stream is None else stream
        self.width = width
        self.t0 = time.perf_counter()
        isatty = getattr(self.stream, "isatty", None)
        self.tty = bool(isatty and isatty())

    def _line(self, label: str) -> str:
        frac = self.done / self.total
        n = int(round(frac * self.width))
        el = time.perf_counter() - self.t0
        return (f"[{'#' * n}{'.' * (self.width - n)}] {self.done:2d}/{self.total} "
                f"{el:5.1f} s  {label}")

    def update(self, label: str = "") -> None:
        self.done = min(self.done + 1, self.total)
        if self.tty:
            self.stream.write("\r" + self._line(label)[:120].ljust(120))
        else:
            self.stream.write(self._line(label) + "\n")
        self.stream.flush()

    def close(self, label: str = "") -> None:
        if self.tty:
            self.stream.write("\n")
        if label:
            self.stream.write(label + "\n")
        self.stream.flush()


def run_jobs(jobs, executor=None, progress: ProgressBar | None = None) -> dict:
    """Run ``jobs``, a list of ``(key, label, fn, kwargs)``; return key -> ``fn(**kwargs)``.

    With ``executor`` None they run in this process, in order; otherwise they are submitted
    to it and collected as they finish. A failing job raises ``RuntimeError`` naming it
    (chained to the job's exception), after the jobs not yet started have been cancelled.
    """
    results = {}
    if executor is None:
        for key, label, fn, kwargs in jobs:
            try:
                results[key] = fn(**kwargs)
            except Exception as exc:
                raise RuntimeError(f"reproduce: {key!r} failed: {exc!r}") from exc
            if progress:
                progress.update(label)
        return results
    from concurrent.futures import as_completed

    # the keyword arguments travel as one dict: a Dask executor's submit() takes some keywords
    # (key=, pure=, ...) for itself
    futs = {executor.submit(_call, fn, kwargs): (key, label) for key, label, fn, kwargs in jobs}
    try:
        for f in as_completed(futs):
            key, label = futs[f]
            exc = f.exception()
            if exc is not None:
                raise RuntimeError(f"reproduce: {key!r} failed: {exc!r}") from exc
            results[key] = f.result()
            if progress:
                progress.update(label)
    except BaseException:
        for f in futs:
            f.cancel()
        raise
    return results


def _call(fn, kwargs: dict):
    return fn(**kwargs)


def _versions() -> dict:
    import platform
    from importlib import metadata

    import flexmpc_ros

    out = {"python": platform.python_version(), "flexmpc_ros": flexmpc_ros.__version__}
    for pkg in ("numpy", "scipy", "osqp", "matplotlib"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    out["platform"] = platform.platform()
    return out


def _git_commit() -> str | None:
    """The checkout's HEAD commit (read only), or None outside a git checkout."""
    root = Path(__file__).resolve().parents[2]
    try:
        r = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                           text=True, timeout=5, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    s = r.stdout.strip()
    return s if r.returncode == 0 and len(s) == 40 else None


def _section_jobs(report, results: dict, out: Path) -> list:
    return [(k, f"report: {k}", report.build_section,
             {"key": k, "results": report.section_inputs(k, results), "out_dir": out})
            for k in report.STUDY_KEYS]


def run(args) -> int:
    from flexmpc_ros.analysis import report, studies
    from flexmpc_ros.sim.metrics import PAPER_TABLE2, format_tables

    parser = args._parser
    jobs = (os.cpu_count() or 1) if args.jobs is None else args.jobs
    if not (isinstance(jobs, int) and 1 <= jobs <= 256):
        parser.error(f"--jobs must be an integer in [1, 256], got {args.jobs}")
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        print(f"flexmpc reproduce: cannot write to {out}: {exc}", file=sys.stderr)
        return 1
    argv = ["flexmpc", "reproduce", "--out", str(args.out), "--jobs", str(jobs)]
    if args.quick:
        argv.append("--quick")
    if args.json:
        argv.append("--json")
    started = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M:%S")
    t0 = time.perf_counter()
    tasks = studies.plan(quick=args.quick)
    bar = ProgressBar(len(tasks) + len(report.STUDY_KEYS))
    sim_jobs = [(t.key, t.label, t.fn, t.kwargs) for t in tasks]
    if jobs == 1:
        results = run_jobs(sim_jobs, None, bar)
        t_sim = time.perf_counter() - t0
        done = run_jobs(_section_jobs(report, results, out), None, bar)
    else:
        # the study engine's cluster (flexmpc_ros.studies.engine): a LocalCluster of `jobs`
        # worker processes, used through its concurrent.futures interface
        from flexmpc_ros.studies.engine import dask_client

        with dask_client(n_workers=jobs) as client:
            ex = client.get_executor()
            results = run_jobs(sim_jobs, ex, bar)
            t_sim = time.perf_counter() - t0
            done = run_jobs(_section_jobs(report, results, out), ex, bar)
    sections = [done[k] for k in report.STUDY_KEYS]
    targets = report.evaluate_targets(sections)
    wall = time.perf_counter() - t0
    meta = {
        "command": shlex.join(argv),
        "argv": argv,
        "quick": bool(args.quick),
        "jobs": jobs,
        "started_utc": started,
        "wall_s": wall,
        "simulation_wall_s": t_sim,
        "task_cpu_s": float(sum(r.get("wall_s", 0.0) for r in results.values())),
        "n_tasks": len(tasks),
        "versions": _versions(),
        "git_commit": _git_commit(),
        "cwd": os.getcwd(),
    }
    md_path, json_path, doc = report.write_report(sections, targets, meta,
                                                  report.run_records(results), out)
    bar.close(f"{len(tasks)} simulations in {t_sim:.1f} s, report in {wall:.1f} s")
    table = format_tables(report.table2_rows(results), PAPER_TABLE2)
    n_pass = sum(t["pass"] for t in targets)
    human = [
        "Table 2 (S0" + (", quick: shortened runs" if args.quick else "") + "):",
        table,
        f"targets met: {n_pass}/{len(targets)}"
        + "".join(f"\n  not met: {t['target']}: {t['measured']}" for t in targets
                  if not t["pass"]),
        f"wrote {md_path}, {json_path} and {sum(len(s.figures) for s in sections)} figures "
        f"in {out}",
    ]
    if args.json:
        import json

        print("\n".join(human), file=sys.stderr)
        json.dump(doc, sys.stdout, sort_keys=True, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print("\n".join(human))
    return 0
