"""Text helpers of the report: numbers, Markdown tables and figure references."""
from __future__ import annotations

import math

import numpy as np


def fmt(v, spec: str = "{:.3g}", none: str = "n/a") -> str:
    """``spec.format(v)`` for a finite number; ``none`` for None/NaN; str() otherwise."""
    if v is None:
        return none
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float, np.integer, np.floating)):
        return spec.format(v) if math.isfinite(float(v)) else none
    return str(v)


def md_table(header: list[str], rows: list[list[str]]) -> str:
    """A Markdown table (``|`` in a cell escaped)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def img(name: str, caption: str) -> str:
    """A figure with its caption below it."""
    return f"![{caption}]({name})\n\n*{caption}*\n"

