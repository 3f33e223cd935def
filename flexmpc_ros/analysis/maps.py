"""Pictures of a study's table: heatmaps over two axes, and a summary of every point.

:func:`heatmap_grid` reduces the table's rows to a grid over two axes (at fixed values of some
other axes, the worst case over the rest: the largest value, "not reached" worse than any
value, unstable if any point is); :func:`plot_heatmap` draws it with the unstable cells
marked; :func:`plot_summary` draws one value of every point against each varied parameter
(or per case).
"""
from __future__ import annotations

import math
import textwrap
from dataclasses import dataclass

import numpy as np

from flexmpc_ros.analysis.plots import _save
from flexmpc_ros.studies.table import cell

#: Cell colours of the marked regions.
UNSTABLE_COLOR = "#b2182b"
UNREACHED_COLOR = "#bdbdbd"


@dataclass
class Grid:
    """A value over two axes: ``value[j, i]`` at ``x[i]``, ``y[j]`` (NaN: no point or not
    reached), ``unstable[j, i]``, ``unreached[j, i]`` (stable, value never reached, e.g. not
    settled within the run), ``count[j, i]`` points reduced into the cell."""

    x: list
    y: list
    value: np.ndarray
    unstable: np.ndarray
    unreached: np.ndarray
    count: np.ndarray


def _figure(n_cols: int, width_in: float, height_in: float):
    """A bare Agg figure of ``n_cols`` panels with independent axes."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, fig.subplots(1, n_cols, squeeze=False)


def _num(v):
    if v is None or v == "":
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _same(table_value, v) -> bool:
    """A table cell equals a slice value: numbers as numbers, anything else in the table's
    form (:func:`flexmpc_ros.studies.table.cell`: a mesh ``[4, 4, 8]`` is ``"4x4x8"``)."""
    v = cell(v)
    a, b = _num(table_value), _num(v)
    if a is not None or b is not None:
        return a == b
    return str(table_value) == str(v)


def _stable(v) -> bool:
    return v is True or str(v).lower() == "true"


def heatmap_grid(rows: list[dict], x: str, y: str, value: str, at: dict | None = None,
                 x_values=None, y_values=None) -> Grid:
    """Reduce ``rows`` (the study's table) to a :class:`Grid` of ``value`` over ``x``, ``y``.

    Only rows whose columns equal ``at`` are used; of several rows in one cell, the worst is
    kept (unstable, else not reached, else the largest value).
    """
    at = at or {}
    sel = [r for r in rows if all(_same(r.get(k), v) for k, v in at.items())]
    xs = list(x_values) if x_values is not None else sorted({_num(r[x]) for r in sel})
    ys = list(y_values) if y_values is not None else sorted({_num(r[y]) for r in sel})
    shape = (len(ys), len(xs))
    val = np.full(shape, np.nan)
    unstable = np.zeros(shape, bool)
    unreached = np.zeros(shape, bool)
    count = np.zeros(shape, int)
    xi = {_num(v): i for i, v in enumerate(xs)}
    yi = {_num(v): j for j, v in enumerate(ys)}
    for r in sel:
        i, j = xi.get(_num(r[x])), yi.get(_num(r[y]))
        if i is None or j is None:
            continue
        count[j, i] += 1
        v = _num(r.get(value))
        if not _stable(r.get("stable")):
            unstable[j, i] = True
        elif v is None:
            unreached[j, i] = True
        elif not (val[j, i] >= v):
            val[j, i] = v
    unreached &= ~unstable
    val[unstable | unreached] = np.nan
    return Grid(xs, ys, val, unstable, unreached, count)


def _fmt(v) -> str:
    return f"{v:.3g}" if isinstance(v, (int, float)) else str(v)


def plot_heatmap(grid: Grid, path, *, xlabel: str, ylabel: str, value_label: str,
                 title: str = "", cmap: str = "viridis"):
    """Draw ``grid`` as a heatmap with the unstable cells (and the never-reached ones)
    marked; return the PNG's path."""
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    ny, nx = grid.value.shape
    if ny == 0 or nx == 0:
        raise ValueError(f"heatmap {title!r}: no points on the grid")
    fig, axes = _figure(1, min(9.0, max(5.0, 0.55 * nx + 2.5)), min(7.0, max(3.5, 0.45 * ny + 1.5)))
    ax = axes[0, 0]
    finite = grid.value[np.isfinite(grid.value)]
    vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    im = ax.imshow(np.ma.masked_invalid(grid.value), origin="lower", cmap=cmap, aspect="auto",
                   vmin=vmin, vmax=vmax if vmax > vmin else vmin + 1.0)
    for mask, color in ((grid.unstable, UNSTABLE_COLOR), (grid.unreached, UNREACHED_COLOR)):
        ax.imshow(np.ma.masked_where(~mask, np.ones(mask.shape)), origin="lower",
                  cmap=ListedColormap([color]), aspect="auto", vmin=0, vmax=1)
    for j, i in zip(*np.nonzero(grid.unstable), strict=True):
        ax.text(i, j, "x", ha="center", va="center", color="white", fontsize=9,
                fontweight="bold")
    if nx * ny <= 144:
        for j in range(ny):
            for i in range(nx):
                v = grid.value[j, i]
                if np.isfinite(v):
                    light = (v - vmin) / (vmax - vmin or 1.0) > 0.6
                    ax.text(i, j, f"{v:.0f}", ha="center", va="center", fontsize=7,
                            color="black" if light else "white")
    step_x, step_y = max(1, math.ceil(nx / 10)), max(1, math.ceil(ny / 10))  # <= 10 labels
    ax.set_xticks(range(0, nx, step_x), [_fmt(v) for v in grid.x[::step_x]])
    ax.set_yticks(range(0, ny, step_y), [_fmt(v) for v in grid.y[::step_y]])
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:                   # wrapped to the figure's width (about 11 characters per inch)
        width = int(fig.get_figwidth() * 11)
        ax.set_title(textwrap.fill(title, width), fontsize=9)
    fig.colorbar(im, ax=ax, label=value_label)
    handles = []
    if grid.unstable.any():
        handles.append(Patch(color=UNSTABLE_COLOR, label="unstable"))
    if grid.unreached.any():
        handles.append(Patch(color=UNREACHED_COLOR, label="stable, not reached in the run"))
    if handles:
        ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2,
                  fontsize=8, frameon=False)
    return _save(fig, path)


def plot_summary(rows: list[dict], params: list[str], value: str, path, *, value_label: str,
                 title: str = "", by_name: bool = False):
    """``value`` of every point: against each parameter of ``params`` (one panel each), or,
    with ``by_name``, one bar per point labelled by its name; unstable points marked."""
    if not rows:
        raise ValueError("summary plot: no rows")
    vals = [_num(r.get(value)) for r in rows]
    stable = [_stable(r.get("stable")) for r in rows]
    top = max([v for v in vals if v is not None] or [1.0])
    if by_name:
        fig, axes = _figure(1, 8.0, max(3.0, 0.32 * len(rows) + 1.2))
        ax = axes[0, 0]
        names = [str(r.get("name") or r.get("point")) for r in rows]
        ypos = np.arange(len(rows))
        widths = [v if v is not None else top * 1.05 for v in vals]
        colors = ["C0" if s and v is not None else (UNREACHED_COLOR if s else UNSTABLE_COLOR)
                  for v, s in zip(vals, stable, strict=True)]
        ax.barh(ypos, widths, color=colors)
        for k, (v, s) in enumerate(zip(vals, stable, strict=True)):
            label = f"{v:.0f}" if v is not None and s else ("unstable" if not s
                                                            else "not reached")
            ax.text(widths[k], k, " " + label, va="center", fontsize=8)
        ax.set_yticks(ypos, names)
        ax.invert_yaxis()
        ax.set_xlim(0, top * 1.3)
        ax.set_xlabel(value_label)
    else:
        n = max(1, len(params))
        fig, axes = _figure(n, max(5.0, 3.2 * n), 3.2)
        for ax, p in zip(axes[0], params, strict=False):
            xs = [_num(r.get(p)) for r in rows]
            ok = [(x, v) for x, v, s in zip(xs, vals, stable, strict=True)
                  if s and v is not None and x is not None]
            bad = [x for x, s in zip(xs, stable, strict=True) if not s and x is not None]
            if ok:
                ax.plot(*zip(*ok, strict=True), "o", ms=3, alpha=0.6, color="C0", label="stable")
            if bad:
                ax.plot(bad, [top * 1.08] * len(bad), "x", color=UNSTABLE_COLOR,
                        label="unstable")
            ax.set_xlabel(p)
            ax.set_ylabel(value_label)
            ax.grid(alpha=0.3)
        for ax in axes[0]:                      # the first panel with points carries the legend
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=8)
                break
    if title:
        fig.suptitle(title, fontsize=9)
    return _save(fig, path)
