"""The report's files: ``report.md`` (targets, then one part per study) and ``report.json``."""
from __future__ import annotations

import json
from pathlib import Path

from flexmpc_ros.analysis import studies

from .markdown import md_table
from .schema import NULLABLE_KEYS, Section, clean_json


def render_markdown(sections: list[Section], targets: list[dict], meta: dict) -> str:
    """The whole report.md."""
    head = [
        "# flexmpc reproduce: Boscariol et al., MPC of a flexible four-link mechanism\n\n",
        f"Command: `{meta['command']}`  \n"
        f"Run: {meta['started_utc']} UTC, {meta['wall_s']:.1f} s wall time with "
        f"{meta['jobs']} worker process(es), {meta['n_tasks']} simulations "
        f"({meta['task_cpu_s']:.1f} s of simulation in total)  \n"
        f"Versions: " + ", ".join(f"{k} {v}" for k, v in meta["versions"].items()) + "\n",
    ]
    if meta.get("quick"):
        head.append("\n**Quick mode**: runs shortened (closed loops "
                    f"{studies.DURATION_S['quick']:g} s, impulse "
                    f"{studies.IMPULSE_DURATION_S['quick']:g} s); "
                    "settling times and verdicts are not comparable with the paper's.\n")
    head.append(
        "\nAll simulations run the nonlinear ERLS plant in process (1 ms plant period), the "
        "controllers see only the measured q and u10_erls, and the MPC and observer know only "
        "the nominal model linearized at q0. Numbers: `report.json` (same keys as below). "
        "Times are ms after the reference step; 'not settled': still above the threshold at "
        "the end of the run.\n")
    head.append("\n## Targets (spec/benchmarks.md)\n\n")
    head.append(md_table(["target", "measured", "met"],
                         [[t["target"], t["measured"], "yes" if t["pass"] else "**no**"]
                           for t in targets]))
    body = []
    for s in sections:
        body.append(f"\n## {s.title}\n\n{s.markdown}")
    return "".join(head) + "\n".join(body)


def write_report(sections: list[Section], targets: list[dict], meta: dict, runs: dict,
                 out_dir) -> tuple[Path, Path, dict]:
    """Write ``report.md`` and ``report.json`` into ``out_dir``.

    Returns
    -------
    (Path, Path, dict)
        The two files and the JSON document.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc = clean_json({
        **meta,
        "studies": {s.key: s.data for s in sections},
        "targets": targets,
        "runs": runs,
        "nullable_keys": NULLABLE_KEYS,
    })
    md_path, json_path = out / "report.md", out / "report.json"
    md_path.write_text(render_markdown(sections, targets, meta))
    json_path.write_text(json.dumps(doc, indent=1, sort_keys=True, allow_nan=False) + "\n")
    return md_path, json_path, doc

