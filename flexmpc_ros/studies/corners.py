"""The corner table of a grid study: every numeric axis at its lowest or highest value.

A robustness box is judged at its corners (issue 15: every corner stable and settled within
twice the controller's own nominal time). :func:`corner_table` writes them as a Markdown
table, one block per combination of the non-numeric axes (the controller), each corner's
settling time beside the ratio to the block's nominal point (every plant factor at 1).
"""
from __future__ import annotations

import itertools
import math

from flexmpc_ros.studies.spec import FACTORS, Study
from flexmpc_ros.studies.table import cell

#: A corner passes if it is stable and settles within this multiple of the nominal time.
NOMINAL_FACTOR = 2.0


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def corner_table(study: Study, rows: list[dict], value: str = "settle_0p02mm_ms",
                 factor: float = NOMINAL_FACTOR) -> str:
    """Markdown table of the corners of ``study``'s grid from its table ``rows``.

    Parameters
    ----------
    study : Study
        A grid study.
    rows : list of dict
        The study's table rows (:func:`flexmpc_ros.studies.table.rows`).
    value : str
        The time column judged [ms] (None: never settled).
    factor : float
        A corner passes if stable with ``value <= factor * nominal``.

    Returns
    -------
    str
        The table and, per block, a summary line (corners failing, the worst corner); empty
        if the study has no numeric grid axis.
    """
    if study.design != "grid":
        return ""
    numeric = [a for a in study.axes if all(_is_number(v) for v in a.values)]
    other = [a for a in study.axes if a not in numeric]
    if not numeric:
        return ""
    extremes = {a.name: (min(a.values), max(a.values)) for a in numeric}
    names = [a.name for a in numeric]
    head = ["block"] + names + ["stable", value, "x nominal", f"within {factor:g}x"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    summary = []
    for combo in itertools.product(*[a.values for a in other]):
        fixed = {a.name: cell(v) for a, v in zip(other, combo, strict=True)}
        block = ", ".join(f"{k} {v}" for k, v in fixed.items()) or "all"
        mine = [r for r in rows if all(r.get(k) == v for k, v in fixed.items())]
        nominal = [r for r in mine if all(r.get(n) == 1.0 for n in names if n in FACTORS)]
        t_nom = nominal[0].get(value) if nominal and nominal[0].get("stable") else None
        n_fail, worst = 0, None
        for corner in itertools.product(*[extremes[n] for n in names]):
            at = dict(zip(names, corner, strict=True))
            pick = [r for r in mine if all(r.get(n) == c for n, c in at.items())]
            if not pick:                  # a corner without a result counts as failing
                n_fail += 1
                lines.append("| " + " | ".join([block] + [f"{c:g}" for c in corner]
                                               + ["-", "no result", "-", "**no**"]) + " |")
                continue
            r = pick[0]
            t = r.get(value) if r.get("stable") else None
            ratio = (t / t_nom) if (t is not None and t_nom) else None
            ok = ratio is not None and ratio <= factor
            n_fail += not ok
            key = math.inf if t is None else t
            if worst is None or key > worst[0]:
                worst = (key, corner)
            lines.append("| " + " | ".join(
                [block] + [f"{c:g}" for c in corner]
                + ["yes" if r.get("stable") else "**no**", "-" if t is None else f"{t:.0f}",
                   "-" if ratio is None else f"{ratio:.2f}", "yes" if ok else "**no**"]) + " |")
        nom_txt = "unstable" if t_nom is None else f"{t_nom:.0f} ms"
        w_txt = "none" if worst is None else (
            ", ".join(f"{n} {c:g}" for n, c in zip(names, worst[1], strict=True))
            + (": not settled" if worst[0] == math.inf else f": {worst[0]:.0f} ms"))
        summary.append(f"- {block}: nominal {nom_txt}; {n_fail} of "
                       f"{2 ** len(names)} corners fail; worst corner {w_txt}")
    return "\n".join(lines + [""] + summary) + "\n"
