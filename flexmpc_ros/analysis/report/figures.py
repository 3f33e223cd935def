"""The figures of the report: functions of arrays and labels, each writing PNG files into
``out`` and returning their names (drawn by :mod:`flexmpc_ros.analysis.plots`).

A run is drawn from its series ``(label, t_s, q_rad, u10_m, tau_nm)``
(:func:`~.numbers.series`).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from flexmpc_ros.analysis import studies
from flexmpc_ros.analysis.plots import plot_runs, plot_series

from .presentation import OBSERVER_UNITS, T_OBSERVER_MAX_S, ZOOM_U10_MM


def model_figures(out: Path, *, t_s, q_nl_rad, q_lin_rad, u10_nl_m, u10_lin_m, t_small_s,
                  q_small_nl_rad, q_small_lin_rad, u10_small_nl_m, u10_small_lin_m,
                  errors: dict, tau_nm: float, tau_small_nm: float, width_s: float,
                  travel_small_deg: float) -> list[str]:
    """Nonlinear against linearized responses to a large and a small torque pulse.

    ``errors``: the crank and deflection errors of :func:`~.numbers.model_series`.
    """
    t, tl, err = t_s, t_small_s, errors
    plot_series([
        {"ylabel": "q [deg]", "lines": [
            ("nonlinear", t, np.rad2deg(q_nl_rad)),
            {"label": "linearized at q0", "x": t, "y": np.rad2deg(q_lin_rad),
             "style": "--"}]},
        {"ylabel": "|q error| / travel [%]", "logy": True,
         "hlines": [(studies.Q_ERR_THRESHOLD_PCT, "0.1 %")],
         "lines": [(f"{tau_nm:g} N m", err["t_q_s"], err["q_err_pct"]),
                   (f"{tau_small_nm:g} N m", err["t_q_small_s"], err["q_err_small_pct"])]},
    ], out / "model_q.png",
        title=f"Crank angle after a {tau_nm:g} N m, {width_s * 1e3:g} ms pulse "
              f"(paper Fig. 4a-b)")
    plot_series([
        {"ylabel": "u10_erls [mm]", "lines": [
            ("nonlinear", t, 1e3 * u10_nl_m),
            {"label": "linearized at q0", "x": t, "y": 1e3 * u10_lin_m, "style": "--"}]},
        {"ylabel": "u10_erls error [mm]",
         "lines": [("nonlinear - linearized", t, 1e3 * err["du10_m"])]},
    ], out / "model_u10.png",
        title=f"Follower mid-span deflection after the {tau_nm:g} N m pulse (paper Fig. 6a-b)")
    plot_series([
        {"ylabel": "|q error| / travel [%]", "logy": True,
         "hlines": [(studies.Q_ERR_THRESHOLD_PCT, "0.1 % (paper: up to 40 deg)")],
         "lines": [(f"{tau_nm:g} N m", err["travel_deg"], err["q_err_pct"])]},
        {"ylabel": "|u10 error| / peak |u10| [%]",
         "hlines": [(20.0, "20 % (paper: up to 40 deg)")],
         "lines": [(f"{tau_nm:g} N m", err["travel_kept_deg"], err["u10_err_pct_of_peak"])]},
    ], out / "model_travel.png", xlabel="angle travelled from q0 [deg]",
        title="Linearization error against the angle travelled (paper Figs. 4c, 6c)")
    plot_series([
        {"ylabel": "q [mdeg]", "lines": [
            ("nonlinear", tl, 1e3 * np.rad2deg(q_small_nl_rad)),
            {"label": "linearized at q0", "x": tl, "y": 1e3 * np.rad2deg(q_small_lin_rad),
             "style": "--"}]},
        {"ylabel": "u10_erls [um]", "lines": [
            ("nonlinear", tl, 1e6 * u10_small_nl_m),
            {"label": "linearized at q0", "x": tl, "y": 1e6 * u10_small_lin_m,
             "style": "--"}]},
    ], out / "model_small.png",
        title=f"A {tau_small_nm:g} N m pulse: the crank stays within "
              f"{travel_small_deg:.2f} deg of q0")
    return ["model_q.png", "model_u10.png", "model_travel.png", "model_small.png"]


def observer_figures(out: Path, *, t_s, t_since_start_s, signals: dict, t0_s: float,
                     x0_scale: float) -> list[str]:
    """True and estimated signals over the first :data:`T_OBSERVER_MAX_S`, and the estimation
    errors.

    ``signals``: ``{name: (true, estimate, error in % of the amplitude)}`` in SI units (scaled
    for display by :data:`OBSERVER_UNITS`); ``t_s``: time of the run, ``t_since_start_s``:
    time since the observer started at ``t0_s``.
    """
    win = t_since_start_s <= T_OBSERVER_MAX_S + 1e-12
    state_panels, err_panels = [], []
    for name, (true, estimate, rel) in signals.items():
        _label, unit, k = OBSERVER_UNITS[name]
        state_panels.append({
            "ylabel": f"{name} [{unit}]", "xlim": (0.0, T_OBSERVER_MAX_S + t0_s),
            "lines": [("nonlinear plant", t_s[win], k * true[win]),
                      {"label": "observer", "x": t_s[win], "y": k * estimate[win],
                       "style": "--"}]})
        err_panels.append({
            "ylabel": f"{name} error\n[% of amplitude]", "logy": True,
            "hlines": [(100 * studies.OBSERVER_ERR_FRACTION, "10 %")],
            "lines": [(None, t_s, np.maximum(rel, 1e-6))]})
    plot_series(state_panels, out / "observer_states.png",
                title=f"Observer started at {x0_scale:g} x the true state at "
                      f"t = {t0_s * 1e3:g} ms (paper Figs. 7-10 a)")
    plot_series(err_panels, out / "observer_errors.png",
                title="Estimation error relative to each signal's amplitude "
                      "(paper Figs. 7-10 b)")
    return ["observer_states.png", "observer_errors.png"]


def nominal_figure(out: Path, *, t_s, q_rad, u9_m, u10_m, tau_nm, q_ref_rad: float,
                   t_max_s: float, hp, hc) -> list[str]:
    """The nominal MPC response: crank angle, its error, both deflections and the torque."""
    t, ref = t_s, q_ref_rad
    xl = (0.0, t_max_s)
    plot_series([
        {"ylabel": "q [rad]", "xlim": xl, "hlines": [(ref, "reference")],
         "lines": [("MPC @ 1 kHz", t, q_rad)]},
        {"ylabel": "|q_ref - q| [rad]", "logy": True, "xlim": xl,
         "lines": [(None, t, np.maximum(np.abs(ref - q_rad), 1e-9))]},
        {"ylabel": "u9_local (axial) [um]", "xlim": xl, "lines": [(None, t, 1e6 * u9_m)]},
        {"ylabel": "u10_erls [mm]", "xlim": xl, "lines": [(None, t, 1e3 * u10_m)]},
        {"ylabel": "torque [N m]", "xlim": xl,
         "lines": [{"label": None, "x": t, "y": tau_nm, "drawstyle": "steps-post"}]},
    ], out / "mpc_nominal.png",
        title=f"S0: {ref:g} rad step, MPC @ 1 kHz (Hp = {hp}, "
              f"Hc = {hc}), observer in the loop (paper Figs. 11-12)")
    return ["mpc_nominal.png"]


def runs_figures(out: Path, figures: list[tuple[str, str, list]], q_ref_rad: float,
                 t_max_s: float | None = None) -> list[str]:
    """One figure of closed-loop runs per ``(file, title, series)``, with u10_erls zoomed."""
    for png, title, drawn in figures:
        kw = {} if t_max_s is None else {"t_max_s": t_max_s}
        plot_runs(drawn, out / png, q_ref_rad=q_ref_rad, zoom_u10_mm=ZOOM_U10_MM, **kw,
                  title=title)
    return [png for png, _title, _drawn in figures]


def control_frequency_figure(out: Path, runs: list[tuple[str, np.ndarray, np.ndarray,
                                                          np.ndarray, np.ndarray]],
                             q_ref_rad: float, t_max_s: float) -> list[str]:
    """Runs at several control frequencies: ``runs`` of ``(label, t_s, q_rad, u10_m, u9_m)``;
    the crank angle, zoomed around the reference, and both deflections."""
    ref = q_ref_rad
    xl = (0.0, t_max_s)
    lines_q = [(lab, t, q) for lab, t, q, _u10, _u9 in runs]
    lines_u10 = [(lab, t, 1e3 * u10) for lab, t, _q, u10, _u9 in runs]
    lines_u9 = [(lab, t, 1e6 * u9) for lab, t, _q, _u10, u9 in runs]
    plot_series([
        {"ylabel": "q [rad]", "xlim": xl, "hlines": [(ref, "reference")], "lines": lines_q},
        {"ylabel": "q [rad] (zoom)", "xlim": xl, "ylim": (0.9 * ref, 1.1 * ref),
         "hlines": [ref], "lines": list(lines_q)},
        {"ylabel": "u10_erls [mm]", "xlim": xl, "lines": lines_u10},
        {"ylabel": "u9_local (axial) [um]", "xlim": xl, "lines": lines_u9},
    ], out / "tuning_fc.png", title="Control frequency 1 kHz vs 100 Hz (paper Fig. 19)")
    return ["tuning_fc.png"]
