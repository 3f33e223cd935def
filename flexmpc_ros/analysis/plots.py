"""Plots as functions of arrays and labels (PNG files, headless).

matplotlib is imported inside the functions and drawn through its Agg canvas on a bare
``Figure``, so importing this module is cheap and pyplot's global state is never touched.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

#: Settling thresholds drawn on the zoomed deflection panel [mm] (spec/interfaces.md, Metrics).
SETTLE_LINES_MM = (1.0, 0.1, 0.02)


def _figure(n_rows: int, n_cols: int = 1, *, width_in: float = 8.0, row_in: float = 2.4):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, max(2.0, row_in * n_rows)), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(n_rows, n_cols, sharex=True, squeeze=False)
    return fig, axes


def _save(fig, path) -> Path:
    p = Path(path)
    if p.suffix.lower() != ".png":
        raise ValueError(f"plot path must end with .png, got {str(path)!r}")
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=120)
    return p


def _as_1d(name: str, a, n: int | None = None) -> np.ndarray:
    arr = np.asarray(a, dtype=float).reshape(-1)
    if n is not None and arr.size != n:
        raise ValueError(f"{name} must have {n} samples (as its time axis), got {arr.size}")
    return arr


def plot_runs(
    series: Sequence[tuple],
    path,
    title: str = "",
    *,
    q_ref_rad: float | None = None,
    zoom_u10_mm: float | None = None,
    t_max_s: float | None = None,
    xlabel: str = "t [s]",
) -> Path:
    """Crank angle, follower deflection and torque of one or more runs against time.

    The layout of the paper's Fig. 22: q [rad] (with the reference), u10_local [mm], torque
    [N m], one line per run; optionally a fourth panel with u10_local on a zoomed scale and the
    settling thresholds (1, 0.1, 0.02 mm).

    Parameters
    ----------
    series : sequence of (label, t_s, q_rad, u10_m, tau_nm)
        Each array of shape ``(n,)`` with ``n`` the length of its ``t_s`` (runs may differ).
    path : str or Path
        PNG file to write.
    title : str
    q_ref_rad : float, optional
        Reference drawn dashed in the q panel.
    zoom_u10_mm : float, optional
        Half-range [mm] of the zoomed deflection panel; ``None``: no such panel.
    t_max_s : float, optional
        Right end of the time axis.
    xlabel : str
        Label of the time axis (e.g. ``"t - t_step [s]"`` for times relative to the step).

    Returns
    -------
    Path
        The written file.

    Raises
    ------
    ValueError
        On an empty ``series``, arrays of mismatched length, or a path not ending in ``.png``.
    """
    if not series:
        raise ValueError("plot_runs needs at least one series")
    rows = []
    for item in series:
        if len(item) != 5:
            raise ValueError(
                f"each series must be (label, t_s, q_rad, u10_m, tau_nm), got {len(item)} items"
            )
        label, t, q, u, tau = item
        t = _as_1d("t_s", t)
        rows.append((str(label), t, _as_1d("q_rad", q, t.size), _as_1d("u10_m", u, t.size),
                     _as_1d("tau_nm", tau, t.size)))
    if zoom_u10_mm is not None and not float(zoom_u10_mm) > 0:
        raise ValueError(f"zoom_u10_mm must be > 0, got {zoom_u10_mm!r}")
    if Path(path).suffix.lower() != ".png":
        raise ValueError(f"plot path must end with .png, got {str(path)!r}")
    n_panels = 4 if zoom_u10_mm is not None else 3
    fig, axes = _figure(n_panels)
    ax_q, ax_u, ax_tau = axes[0, 0], axes[1, 0], axes[2, 0]
    for label, t, q, u, tau in rows:
        (line,) = ax_q.plot(t, q, lw=1.2, label=label)
        ax_u.plot(t, u * 1e3, lw=1.0, color=line.get_color())
        ax_tau.plot(t, tau, lw=1.0, color=line.get_color(), drawstyle="steps-post")
        if zoom_u10_mm is not None:
            axes[3, 0].plot(t, u * 1e3, lw=1.0, color=line.get_color())
    if q_ref_rad is not None:
        ax_q.axhline(q_ref_rad, color="k", ls="--", lw=0.8, label="reference")
    ax_q.set_ylabel("q [rad]")
    ax_u.set_ylabel("u10 local [mm]")
    ax_tau.set_ylabel("torque [N m]")
    ax_q.legend(loc="lower right", fontsize="small")
    if zoom_u10_mm is not None:
        ax_z = axes[3, 0]
        z = float(zoom_u10_mm)
        for thr in SETTLE_LINES_MM:
            if thr <= z:
                for sgn in (1, -1):
                    ax_z.axhline(sgn * thr, color="0.5", ls=":", lw=0.8)
        ax_z.set_ylim(-z, z)
        ax_z.set_ylabel(f"u10 local [mm]\n(zoom ±{z:g})")
    for ax in axes[:, 0]:
        ax.grid(True, lw=0.4, alpha=0.6)
        if t_max_s is not None:
            ax.set_xlim(right=float(t_max_s))
    t0 = min(float(r[1][0]) for r in rows if r[1].size) if any(r[1].size for r in rows) else 0.0
    axes[0, 0].set_xlim(left=t0)
    axes[-1, 0].set_xlabel(xlabel)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_series(
    panels: Sequence[dict],
    path,
    title: str = "",
    *,
    xlabel: str = "t [s]",
    sharex: bool = True,
) -> Path:
    """Generic stacked panels of lines (for reports).

    Parameters
    ----------
    panels : sequence of dict
        One dict per panel with ``lines``: list of ``(label, x, y)`` or of dicts with keys
        ``label``, ``x``, ``y`` and optional ``style`` (e.g. ``"--"``), ``color``,
        ``drawstyle``; optional ``ylabel``, ``hlines`` (list of ``y`` or ``(y, label)``),
        ``ylim`` ``(lo, hi)``, ``logy`` (bool: |y| on a log axis), ``xlim``.
    path : str or Path
        PNG file to write.
    title, xlabel : str
    sharex : bool
        Share the x axis between panels.

    Returns
    -------
    Path
    """
    if not panels:
        raise ValueError("plot_series needs at least one panel")
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8.0, max(2.0, 2.4 * len(panels))), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(panels), 1, sharex=sharex, squeeze=False)[:, 0]
    for ax, panel in zip(axes, panels, strict=True):
        if not isinstance(panel, dict) or "lines" not in panel:
            raise ValueError(f"each panel must be a dict with 'lines', got {panel!r}")
        any_label = False
        for ln in panel["lines"]:
            if isinstance(ln, dict):
                label, x, y = ln.get("label"), ln["x"], ln["y"]
                style = ln.get("style", "-")
                kw = {k: ln[k] for k in ("color", "drawstyle") if k in ln}
            else:
                label, x, y = ln
                style, kw = "-", {}
            x = _as_1d("x", x)
            y = _as_1d("y", y, x.size)
            if panel.get("logy"):
                y = np.abs(y)
            ax.plot(x, y, style, lw=1.0, label=label, **kw)
            any_label = any_label or bool(label)
        for h in panel.get("hlines", ()):
            yv, hl = (h, None) if np.isscalar(h) else h
            ax.axhline(float(yv), color="0.4", ls=":", lw=0.8, label=hl)
            any_label = any_label or bool(hl)
        if panel.get("logy"):
            ax.set_yscale("log")
        if "ylim" in panel:
            ax.set_ylim(*panel["ylim"])
        if "xlim" in panel:
            ax.set_xlim(*panel["xlim"])
        ax.set_ylabel(panel.get("ylabel", ""))
        ax.grid(True, lw=0.4, alpha=0.6)
        if any_label:
            ax.legend(fontsize="small")
    axes[-1].set_xlabel(xlabel)
    if title:
        fig.suptitle(title)
    return _save(fig, path)
