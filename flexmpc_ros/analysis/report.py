"""The reproduction report: figures, numbers and Markdown from the results of the studies.

:func:`build_sections` turns the task results of :mod:`flexmpc_ros.analysis.studies` into one
:class:`Section` per study (its Markdown, its numbers and its PNG figures, drawn by
:mod:`flexmpc_ros.analysis.plots`); :func:`evaluate_targets` checks the figures against the
targets of spec/benchmarks.md; :func:`write_report` writes ``report.md`` and ``report.json``.

The JSON holds every number of the report under the study keys of :data:`STUDY_KEYS` (no time
series). A ``null`` appears only under the keys of :data:`NULLABLE_KEYS`, with the meaning given
there; every other number is finite.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from flexmpc_ros.analysis import studies as S
from flexmpc_ros.analysis.plots import plot_runs, plot_series
from flexmpc_ros.sim.metrics import PAPER_TABLE2, format_table, format_tables

#: Study keys of ``report.json["studies"]``, in report order.
STUDY_KEYS = ("model_accuracy", "observer", "nominal_mpc", "robustness", "tuning",
              "pid_vs_mpc")

#: Keys whose value may be ``null`` in report.json, and what ``null`` means there.
NULLABLE_KEYS = {
    "settle_1mm_ms": "|u10_erls| still at or above 1 mm at the end of the run",
    "settle_0p1mm_ms": "still at or above 0.1 mm at the end",
    "settle_0p02mm_ms": "still at or above 0.02 mm at the end",
    "overshoot_pct": "no finite crank angle",
    "rise_ms": "never reached 90 % of the step",
    "peak_u10_mm": "no finite deflection",
    "max_abs_torque_nm": "no finite torque",
    "settle_10pct_ms": "observer error not below 10 % of the amplitude at the end of the run",
    "settle_10pct_short_ms": "not below 10 % at the end of the short window",
    "q_err_pct_max_within_40deg": "the crank never within 40 deg of q0 after 10 ms",
    "q_err_pct_at_40deg": "the crank never travelled 40 deg",
    "q_err_pct_at_10ms": "no sample after 10 ms",
    "q_err_pct_max_late_within_40deg": "no sample after 100 ms within 40 deg of q0",
    "q_err_pct_max_late": "no sample after 100 ms",
    "settle_0p02_ratio_vs_nominal": "a settling time is null",
    "fault": "no plant fault",
    "qp": "not an MPC run",
    "solved_fraction": "no QP solved",
    "git_commit": "not run from a git checkout",
    "pid_vs_mpc_settle_0p02_ratio": "a settling time is null",
    "value": "a target's figure that is null (never settled / not reached)",
    "q_error_final_rad": "the run ended in a plant fault (no finite sample there)",
    "q_error_max_abs_second_half_rad": "the run ended in a plant fault",
    "peak_u9_local_um": "the run ended in a plant fault before any finite sample",
}

#: Keys under which any ``null`` is documented (anywhere below them).
NULLABLE_PARENTS = {
    "mpc": "an infinite limit of the MPC configuration (no such limit), e.g. q_max_rad",
    "value": "a target's figure that is null (never settled / not reached)",
}


def null_is_documented(path) -> bool:
    """True if a ``null`` at ``path`` (keys and list indices from the JSON root) is documented.

    A ``null`` is documented when its own key (the last string key of ``path``) is in
    :data:`NULLABLE_KEYS`, or a key above it is in :data:`NULLABLE_PARENTS`.
    """
    keys = [p for p in path if isinstance(p, str)]
    if not keys:
        return False
    return keys[-1] in NULLABLE_KEYS or any(k in NULLABLE_PARENTS for k in keys[:-1])

#: "A few milliseconds" of the observer target, made a number [ms].
OBSERVER_FEW_MS = 10.0
#: Robustness: settle-to-0.02 mm within this factor of the nominal (spec/benchmarks.md).
ROBUST_SETTLE_FACTOR = 2.0
#: PID: settle-to-0.02 mm at least this multiple of the MPC's (spec/benchmarks.md).
PID_SETTLE_FACTOR = 5.0
#: Columns of the paper's Table 2 (smaller is better in each).
TABLE2_KEYS = ("settle_1mm_ms", "settle_0p1mm_ms", "settle_0p02mm_ms", "overshoot_pct")
#: Half-range of the zoomed deflection panels [mm].
ZOOM_U10_MM = 0.2
#: Right end of the time axis of the nominal-response figures [s].
T_NOMINAL_MAX_S = 1.0
#: Right end of the time axis of the observer's state panels [s].
T_OBSERVER_MAX_S = 0.1
#: Observer signals: label, unit and scale from SI for the figures.
OBSERVER_UNITS = {
    "q": ("q - q0 (ERLS crank angle)", "deg", 180 / math.pi),
    "u1": ("u1 (B x; stands in for the paper's u2)", "um", 1e6),
    "u10": ("u10 (mid-span M y, nodal)", "mm", 1e3),
    "u12": ("u12 (follower rotation at D)", "mrad", 1e3),
    "u10_erls": ("u10_erls (measured output)", "mm", 1e3),
}


@dataclass
class Section:
    """One study of the report."""

    key: str
    title: str
    markdown: str
    data: dict
    figures: list[str] = field(default_factory=list)


# ------------------------------------------------------------------ formatting
def fmt(v, spec: str = "{:.3g}", none: str = "n/a") -> str:
    """``spec.format(v)`` for a finite number; ``none`` for None/NaN; str() otherwise."""
    if v is None:
        return none
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, (int, float, np.integer, np.floating)):
        return spec.format(v) if math.isfinite(float(v)) else none
    return str(v)


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _img(name: str, caption: str) -> str:
    return f"![{caption}]({name})\n\n*{caption}*\n"


def clean_json(v):
    """JSON-ready copy: numpy scalars and arrays to Python, NaN and inf to None."""
    if isinstance(v, dict):
        return {str(k): clean_json(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [clean_json(x) for x in v]
    if isinstance(v, np.ndarray):
        return clean_json(v.tolist())
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    return v


def _run_record(r: dict) -> dict:
    """The numbers of one closed-loop result (no series)."""
    return {
        "label": r["label"],
        "group": r["group"],
        "metrics": r["metrics"],
        "fault": r["fault"],
        "scenario": r["scenario"],
        "qp": r["qp"],
        "wall_s": r["wall_s"],
    }


def _series(r: dict):
    return (r["label"], r["t_s"], r["q_rad"], r["u10_m"], r["tau_nm"])


# ------------------------------------------------------------------ 1. model accuracy
def _u10_within_20pct_deg(errors: dict) -> float:
    """Largest angle travelled up to which the u10 error stays within 20 % of its peak."""
    up_to = 0.0
    for b in errors["by_travel"]:
        if b["u10_err_pct_of_peak_max"] > 20.0:
            break
        up_to = float(b["to_deg"])
    return min(up_to, errors["q_travel_max_deg"])


def section_model(big: dict, small: dict, out: Path) -> Section:
    e, es = big["errors"], small["errors"]
    inertia = S.reflected_inertia_table()
    j0 = inertia[0]["inertia_kgm2"]
    j40 = next(r["inertia_kgm2"] for r in inertia if r["q_deg"] == 40.0)
    change40 = 100 * (j40 / j0 - 1)
    # after the pulse the crank coasts: 1/2 J(q) q'^2 is conserved (no elastic energy to speak
    # of), so q' falls as J grows while the linear model's q' stays constant
    speed_drop40 = 100 * (1 - math.sqrt(j0 / j40))
    u10_lim = _u10_within_20pct_deg(e)
    figs = []
    t, tl = big["t_s"], small["t_s"]
    tq, trav, qerr = S.q_error_pct(t, big["q_nonlinear"], big["q_linear"])
    tqs, _, qerrs = S.q_error_pct(tl, small["q_nonlinear"], small["q_linear"])
    T = big["torque_nm"]
    Ts_ = small["torque_nm"]
    plot_series([
        {"ylabel": "q [deg]", "lines": [
            ("nonlinear", t, np.rad2deg(big["q_nonlinear"])),
            {"label": "linearized at q0", "x": t, "y": np.rad2deg(big["q_linear"]),
             "style": "--"}]},
        {"ylabel": "|q error| / travel [%]", "logy": True,
         "hlines": [(S.Q_ERR_THRESHOLD_PCT, "0.1 %")],
         "lines": [(f"{T:g} N m", tq, qerr), (f"{Ts_:g} N m", tqs, qerrs)]},
    ], out / "model_q.png",
        title=f"Crank angle after a {T:g} N m, {big['width_s'] * 1e3:g} ms pulse "
              f"(paper Fig. 4a-b)")
    figs.append("model_q.png")
    du = big["u10_nonlinear"] - big["u10_linear"]
    plot_series([
        {"ylabel": "u10_erls [mm]", "lines": [
            ("nonlinear", t, 1e3 * big["u10_nonlinear"]),
            {"label": "linearized at q0", "x": t, "y": 1e3 * big["u10_linear"], "style": "--"}]},
        {"ylabel": "u10_erls error [mm]", "lines": [("nonlinear - linearized", t, 1e3 * du)]},
    ], out / "model_u10.png",
        title=f"Follower mid-span deflection after the {T:g} N m pulse (paper Fig. 6a-b)")
    figs.append("model_u10.png")
    peak = np.max(np.abs(big["u10_nonlinear"]))
    keep = t >= S.Q_ERR_T_MIN_S
    trav_all = np.rad2deg(np.abs(big["q_nonlinear"] - big["q_nonlinear"][0]))
    plot_series([
        {"ylabel": "|q error| / travel [%]", "logy": True,
         "hlines": [(S.Q_ERR_THRESHOLD_PCT, "0.1 % (paper: up to 40 deg)")],
         "lines": [(f"{T:g} N m", trav, qerr)]},
        {"ylabel": "|u10 error| / peak |u10| [%]",
         "hlines": [(20.0, "20 % (paper: up to 40 deg)")],
         "lines": [(f"{T:g} N m", trav_all[keep], 100 * np.abs(du[keep]) / peak)]},
    ], out / "model_travel.png", xlabel="angle travelled from q0 [deg]",
        title="Linearization error against the angle travelled (paper Figs. 4c, 6c)")
    figs.append("model_travel.png")
    plot_series([
        {"ylabel": "q [mdeg]", "lines": [
            ("nonlinear", tl, 1e3 * np.rad2deg(small["q_nonlinear"])),
            {"label": "linearized at q0", "x": tl, "y": 1e3 * np.rad2deg(small["q_linear"]),
             "style": "--"}]},
        {"ylabel": "u10_erls [um]", "lines": [
            ("nonlinear", tl, 1e6 * small["u10_nonlinear"]),
            {"label": "linearized at q0", "x": tl, "y": 1e6 * small["u10_linear"],
             "style": "--"}]},
    ], out / "model_small.png",
        title=f"A {Ts_:g} N m pulse: the crank stays within "
              f"{es['q_travel_max_deg']:.2f} deg of q0")
    figs.append("model_small.png")

    def row(label, err, der):
        return [label, fmt(err["q_travel_final_deg"], "{:.3g}"),
                fmt(err["q_err_pct_max_within_40deg"], "{:.3f}"),
                fmt(der["q_err_pct_max_late_within_40deg"], "{:.3f}"),
                fmt(err["q_err_pct_final"], "{:.3f}"),
                fmt(der["q_err_pct_at_40deg"], "{:.3f}", "never got there"),
                fmt(err["u10_peak_mm"], "{:.4f}"), fmt(err["u10_err_pct_of_peak"], "{:.1f}")]

    late_ms = S.Q_ERR_LATE_T_MIN_S * 1e3
    bd, sd = big["derived"], small["derived"]
    small_ok = all(v is not None and v <= S.Q_ERR_THRESHOLD_PCT
                   for v in (sd["q_err_pct_max_late"], es["q_err_pct_final"]))
    big_holds = (bd["q_err_pct_max_late_within_40deg"] is not None
                 and bd["q_err_pct_max_late_within_40deg"] <= S.Q_ERR_THRESHOLD_PCT)
    md = [
        f"A {T:g} N m torque for {big['width_s'] * 1e3:g} ms on the crank from rest at "
        f"q0 = {big['q0_rad']:g} rad; the nonlinear ERLS model against its linearization at q0 "
        f"over {big['duration_s']:g} s, both sampled every 1 ms. q is the encoder (hub) angle; "
        "its error is |q_nl - q_lin| / |q_nl - q0|, relative to the angle travelled, from "
        f"10 ms on, and also from {late_ms:g} ms on: in the first tens of ms the hub's elastic "
        "vibration rides on a travel of a degree or two and dominates the ratio.\n",
        _md_table(
            ["pulse", "travel at end (deg)", "q error max within 40 deg, from 10 ms (%)",
             f"same, from {late_ms:g} ms (%)", "q error at end (%)",
             "q error at 40 deg travelled (%)",
             "peak \\|u10_erls\\| (mm)", "max u10 error (% of peak)"],
            [row(f"{T:g} N m", e, bd), row(f"{Ts_:g} N m", es, sd)]),
        "\n**Finding.** The paper reports the crank error below 0.1 % up to 40 deg and after "
        f"2 s. Our {T:g} N m response "
        + ("holds that from " + f"{late_ms:g} ms on" if big_holds else "does not")
        + f": its crank error is {fmt(bd['q_err_pct_at_40deg'], '{:.2f}')} % when the crank "
        f"has travelled 40 deg; from {late_ms:g} ms on it is at most "
        f"{fmt(bd['q_err_pct_max_late_within_40deg'], '{:.2f}')} % within 40 deg and "
        f"{fmt(e['q_err_pct_final'], '{:.2f}')} % at the end ({e['q_travel_final_deg']:.0f} "
        "deg). This is physics, not an integration error: the rigid inertia reflected to the "
        f"crank, S^T M S, changes by {change40:+.1f} % between 0 and 40 deg (table below). "
        "After the pulse the crank coasts with 1/2 J(q) q'^2 nearly constant, so its speed "
        f"falls by {speed_drop40:.1f} % by 40 deg, while a model linearized at q0 keeps J(q0) "
        "and a constant speed. No model linearized at one angle can hold 0.1 % over 40 deg of "
        f"this mechanism. With a small pulse ({Ts_:g} N m, the crank travels "
        f"{es['q_travel_max_deg']:.2f} deg) the error from {late_ms:g} ms on is at most "
        f"{fmt(sd['q_err_pct_max_late'], '{:.3f}')} % and "
        f"{fmt(es['q_err_pct_final'], '{:.3f}')} % at the end"
        + (": within 0.1 %." if small_ok else ".")
        + f" The u10_erls error stays within 20 % of its peak up to {u10_lim:g} deg of travel "
        f"(paper: 40 deg) and reaches {e['u10_err_pct_of_peak']:.1f} % of the peak at most.\n",
        _md_table(["q (deg)", "reflected inertia (kg m^2)", "change from 0 deg (%)"],
                  [[fmt(r["q_deg"], "{:.0f}"), fmt(r["inertia_kgm2"], "{:.5f}"),
                    fmt(r["change_pct"], "{:+.1f}")] for r in inertia]),
        "\nError against the angle travelled, per 5 deg of travel (5 N m pulse):\n",
        _md_table(["travel (deg)", "q error max (%)", "u10 error max (% of peak)"],
                  [[f"{b['from_deg']}-{b['to_deg']}", fmt(b["q_err_pct_max"], "{:.3f}"),
                    fmt(b["u10_err_pct_of_peak_max"], "{:.1f}")] for b in e["by_travel"]]),
        "\n" + _img("model_q.png", "Crank angle, nonlinear vs linearized, and the relative "
                    "error against time for both pulses (log scale)."),
        _img("model_u10.png", "Mid-span deflection u10_erls and its linearization error."),
        _img("model_travel.png", "Errors against the angle travelled from q0."),
        _img("model_small.png", f"The {Ts_:g} N m pulse: the linearization holds."),
    ]
    data = {
        "paper_figures": [4, 5, 6],
        "figures": figs,
        "impulse": {
            "torque_nm": T, "width_s": big["width_s"], "duration_s": big["duration_s"],
            "q0_rad": big["q0_rad"], "errors": e, "derived": big["derived"],
            "u10_within_20pct_up_to_deg": u10_lim,
        },
        "small_impulse": {
            "torque_nm": Ts_, "width_s": small["width_s"], "duration_s": small["duration_s"],
            "q0_rad": small["q0_rad"], "errors": es, "derived": small["derived"],
        },
        "reflected_inertia": inertia,
        "inertia_change_0_to_40deg_pct": change40,
        "coasting_speed_drop_at_40deg_pct": speed_drop40,
        "paper": {"q_err_pct_within_40deg": 0.1, "u10_err_pct_up_to_40deg": 20.0},
    }
    return Section("model_accuracy", "1. Model accuracy (paper Section 4.1, Figs. 4-6)",
                   "\n".join(md), data, figs)


# ------------------------------------------------------------------ 2. observer
def section_observer(big: dict, out: Path) -> Section:
    ob = big["observer"]
    t = ob["t_s"]
    sig = ob["signals"]
    t_abs = t + ob["t0_s"]
    win = t <= T_OBSERVER_MAX_S + 1e-12
    state_panels, err_panels = [], []
    for name, s in sig.items():
        label, unit, k = OBSERVER_UNITS[name]
        state_panels.append({
            "ylabel": f"{name} [{unit}]", "xlim": (0.0, T_OBSERVER_MAX_S + ob["t0_s"]),
            "lines": [("nonlinear plant", t_abs[win], k * s["true"][win]),
                      {"label": "observer", "x": t_abs[win], "y": k * s["estimate"][win],
                       "style": "--"}]})
        amp = s["amplitude"]
        rel = 100 * np.abs(s["estimate"] - s["true"]) / amp if amp > 0 else np.zeros_like(t)
        err_panels.append({
            "ylabel": f"{name} error\n[% of amplitude]", "logy": True,
            "hlines": [(100 * S.OBSERVER_ERR_FRACTION, "10 %")],
            "lines": [(None, t_abs, np.maximum(rel, 1e-6))]})
    plot_series(state_panels, out / "observer_states.png",
                title=f"Observer started at {ob['x0_scale']:g} x the true state at "
                      f"t = {ob['t0_s'] * 1e3:g} ms (paper Figs. 7-10 a)")
    plot_series(err_panels, out / "observer_errors.png",
                title="Estimation error relative to each signal's amplitude "
                      "(paper Figs. 7-10 b)")
    figs = ["observer_states.png", "observer_errors.png"]
    rows = []
    for name, s in sig.items():
        label, unit, k = OBSERVER_UNITS[name]
        rows.append([label, f"{fmt(k * s['amplitude'], '{:.4g}')} {unit}",
                     fmt(s["err_pct_initial"], "{:.0f}"),
                     fmt(s["settle_10pct_short_ms"], "{:.0f}", "not below"),
                     fmt(s["err_pct_max_short_tail"], "{:.2f}"),
                     fmt(s["settle_10pct_ms"], "{:.0f}", "not below at the end"),
                     fmt(s["err_pct_final"], "{:.1f}")])
    short_ms = ob["short_window_s"] * 1e3
    md = [
        "The nonlinear plant's free response after the 5 N m pulse of Section 1. A Kalman "
        "observer on the nominal model linearized at q0 (Ts = 1 ms, the observer settings of "
        "scenario S0, error poles within radius "
        f"{fmt(ob['spectral_radius'], '{:.3f}')}) sees only [q_encoder, u10_erls]; it starts at "
        f"t0 = {ob['t0_s'] * 1e3:g} ms (end of the pulse) with {ob['x0_scale']:g} times the true "
        "state (sign flipped, 30 % too large, as in the paper). The true nonlinear state maps "
        "to the linear model's deviation state by name (q deviation = q - q0). The paper's u2 "
        "(B's Y) is the coordinate the default ERLS holds at zero, so u1 (B's X) is shown in "
        "its place. Amplitude = max |signal| after t0; times after t0.\n",
        _md_table(
            ["signal", "amplitude", "error after the first update (%)",
             f"below 10 % and stays, first {short_ms:g} ms (ms)",
             f"max error {short_ms / 2:g}-{short_ms:g} ms (%)",
             f"below 10 % and stays to the end, {t_abs[-1]:g} s (ms)",
             "max error, last 10 % of the run (%)"], rows),
        f"\nThe crank travels {ob['q_travel_deg']:.0f} deg during the run and the follower turns "
        f"by {ob['follower_turn_deg']:.1f} deg; as the mechanism leaves q0 the observer's linear "
        "model no longer matches the plant (Section 1). The measured u10_erls is tracked "
        "throughout, but the linear model maps it to the nodal u9, u10 and the hub wind-up with "
        "the follower angle th3 at q0, so the late error of the nodal u10 measures that "
        "mismatch, not the observer's convergence.\n",
        _img("observer_states.png", "True (nonlinear plant) and estimated signals, first "
             f"{T_OBSERVER_MAX_S * 1e3:g} ms; the first estimate drawn is the prior after its "
             "correction by the first measurement."),
        _img("observer_errors.png", "Estimation errors in % of each signal's amplitude."),
    ]
    data = {
        "paper_figures": [7, 8, 9, 10],
        "figures": figs,
        "t0_s": ob["t0_s"],
        "x0_scale": ob["x0_scale"],
        "spectral_radius": ob["spectral_radius"],
        "observer_config": ob["config"],
        "short_window_s": ob["short_window_s"],
        "q_travel_deg": ob["q_travel_deg"],
        "follower_turn_deg": ob["follower_turn_deg"],
        "paper_u2_stands_in": "u1",
        "signals": {name: {k: v for k, v in s.items() if k not in ("true", "estimate")}
                    for name, s in sig.items()},
    }
    return Section("observer", "2. State observer (paper Section 4.2, Figs. 7-10)",
                   "\n".join(md), data, figs)


# ------------------------------------------------------------------ 3. nominal MPC
def section_nominal(r: dict, out: Path) -> Section:
    t = r["t_s"]
    m = r["metrics"]
    ref = r["q_ref_rad"]
    err = ref - r["q_rad"]
    tmax = min(T_NOMINAL_MAX_S, float(t[-1]))
    xl = (0.0, tmax)
    plot_series([
        {"ylabel": "q [rad]", "xlim": xl, "hlines": [(ref, "reference")],
         "lines": [("MPC @ 1 kHz", t, r["q_rad"])]},
        {"ylabel": "|q_ref - q| [rad]", "logy": True, "xlim": xl,
         "lines": [(None, t, np.maximum(np.abs(err), 1e-9))]},
        {"ylabel": "u9_local (axial) [um]", "xlim": xl, "lines": [(None, t, 1e6 * r["u9_m"])]},
        {"ylabel": "u10_erls [mm]", "xlim": xl, "lines": [(None, t, 1e3 * r["u10_m"])]},
        {"ylabel": "torque [N m]", "xlim": xl,
         "lines": [{"label": None, "x": t, "y": r["tau_nm"], "drawstyle": "steps-post"}]},
    ], out / "mpc_nominal.png",
        title=f"S0: {ref:g} rad step, MPC @ 1 kHz (Hp = {r['scenario'].get('hp')}, "
              f"Hc = {r['scenario'].get('hc')}), observer in the loop (paper Figs. 11-12)")
    figs = ["mpc_nominal.png"]
    after = t >= 0.5 * t[-1]
    numbers = {
        "metrics": m,
        "q_error_final_rad": float(err[-1]),
        "q_error_max_abs_second_half_rad": float(np.max(np.abs(err[after]))),
        "peak_u9_local_um": (float(np.nanmax(np.abs(r["u9_m"])) * 1e6)
                             if np.any(np.isfinite(r["u9_m"])) else None),
        "scenario": r["scenario"],
        "qp": r["qp"],
    }
    md = [
        f"Scenario S0: plant at rest at q0 = 0, reference step to {ref:g} rad at t = 0, "
        f"|tau| <= {r['scenario']['tau_max_nm']:g} N m, {r['scenario']['duration_s']:g} s; the "
        "MPC knows the nominal model linearized at q0 and sees q and u10_erls through the "
        f"observer. Horizons Hp = {r['scenario'].get('hp')}, Hc = {r['scenario'].get('hc')} "
        "(the defaults when this report ran).\n",
        format_table([("MPC @ 1 kHz", m)], PAPER_TABLE2),
        f"\nCrank error at the end: {fmt(numbers['q_error_final_rad'], '{:.2e}')} rad; "
        "peak |u9_local| "
        f"(axial) {fmt(numbers['peak_u9_local_um'], '{:.2f}')} um"
        + (f"; QP: median {r['qp']['iterations_median']:.0f} iterations, "
           f"{r['qp']['fallbacks']} fallbacks" if r["qp"] else "") + ".\n",
        _img("mpc_nominal.png", f"Nominal response, first {tmax:g} s."),
    ]
    data = {"paper_figures": [11, 12], "figures": figs, **numbers}
    return Section("nominal_mpc", "3. Nominal MPC (paper Section 6, Figs. 11-12)",
                   "\n".join(md), data, figs)


# ------------------------------------------------------------------ 4. robustness
def settle_ratio(settle_ms, nominal_ms) -> float | None:
    """``settle_ms / nominal_ms``; None if either is None or the nominal is 0 but not both."""
    if settle_ms is None or nominal_ms is None:
        return None
    if nominal_ms == 0.0:
        return 1.0 if settle_ms == 0.0 else None
    return float(settle_ms) / float(nominal_ms)


ROBUST_FIGURES = (
    ("robust_m", "robustness_m.png", "linear mass density m (paper Fig. 14)", 14),
    ("robust_L1", "robustness_L1.png", "crank length L1 (paper Fig. 15)", 15),
    ("robust_E", "robustness_E.png", "Young's modulus E (paper Fig. 16)", 16),
    ("robust_torque", "robustness_torque.png", "applied torque gain (paper Fig. 17)", 17),
    ("robust_noise", "robustness_noise.png", "torque gain and white torque noise "
     "(paper Fig. 18)", 18),
)


def section_robustness(results: dict, out: Path) -> Section:
    nom = results["mpc_1khz"]
    nom_settle = nom["metrics"]["settle_0p02mm_ms"]
    cases = {k: r for k, r in results.items()
             if r.get("kind") == "closed_loop" and r["group"].startswith("robust_")}
    figs = []
    nominal_series = ("nominal", *_series(nom)[1:])
    for group, png, what, _ in ROBUST_FIGURES:
        runs = [r for r in cases.values() if r["group"] == group]
        series = [nominal_series]
        if group == "robust_noise":
            series += [_series(results["torque_x1.3"])]
        series += [_series(r) for r in runs]
        plot_runs(series, out / png, title=f"Robustness to {what}",
                  q_ref_rad=nom["q_ref_rad"], zoom_u10_mm=ZOOM_U10_MM)
        figs.append(png)
    rows, table_rows, record = [], [("nominal", nom["metrics"])], {}
    for key, r in cases.items():
        m = r["metrics"]
        s = m["settle_0p02mm_ms"]
        ratio = settle_ratio(s, nom_settle)
        within = bool(m["stable"] and ratio is not None and ratio <= ROBUST_SETTLE_FACTOR)
        record[key] = {**_run_record(r), "settle_0p02_ratio_vs_nominal": ratio,
                       "within_target": within}
        stable_txt = fmt(m["stable"]) + (f" (plant fault: {r['fault']})" if r["fault"] else "")
        rows.append([r["label"], stable_txt, fmt(s, "{:.0f}", "not settled"),
                     fmt(ratio, "{:.2f}"), fmt(within), fmt(m["overshoot_pct"], "{:.2f}")])
        table_rows.append((r["label"], m))
    all_stable = all(c["metrics"]["stable"] for c in record.values())
    all_within = all(c["within_target"] for c in record.values())
    md = [
        "The controller and observer keep the nominal model; the plant differs (factor = true "
        "plant / model). 'L1 = model / 1.3': the model overestimates L1 by 30 %; "
        "'L1 = 1.2 x model': underestimates it by 20 % (the paper's MPC goes unstable there). "
        f"Torque gain: applied = gain x commanded; noise: white, {S.NOISE_STD_NM:g} N m std per "
        f"1 ms plant period, seed {S.NOISE_SEED}. Target: stable in every case, settle to "
        f"0.02 mm within {ROBUST_SETTLE_FACTOR:g} x the nominal "
        f"({fmt(nom_settle, '{:.0f}', 'not settled')} ms).\n",
        _md_table(["case", "stable", "settle < 0.02 mm (ms)", "vs nominal",
                   f"within {ROBUST_SETTLE_FACTOR:g}x", "overshoot (%)"], rows),
        f"\nAll stable: **{fmt(all_stable)}**; all within {ROBUST_SETTLE_FACTOR:g} x nominal: "
        f"**{fmt(all_within)}**.\n\n",
        format_table(table_rows),
        "",
    ]
    for (_, png, what, _fig) in ROBUST_FIGURES:
        md.append(_img(png, f"Robustness to {what}; bottom: u10_erls zoomed, settling "
                       "thresholds dotted."))
    data = {
        "paper_figures": [f[3] for f in ROBUST_FIGURES],
        "figures": figs,
        "nominal": _run_record(nom),
        "cases": record,
        "all_stable": all_stable,
        "all_within_target": all_within,
        "settle_factor_target": ROBUST_SETTLE_FACTOR,
    }
    return Section("robustness", "4. Robustness (paper Section 7, Figs. 14-18)",
                   "\n".join(md), data, figs)


# ------------------------------------------------------------------ 5. tuning
def _horizon_label(r: dict) -> str:
    sc = r["scenario"]
    return f"{r['label']} (Hp = {sc.get('hp')}, Hc = {sc.get('hc')})"


def section_tuning(results: dict, out: Path) -> Section:
    fast, slow = results["mpc_1khz"], results["mpc_100hz"]
    ref = fast["q_ref_rad"]
    figs = []
    lines_q, lines_z, lines_u10, lines_u9 = [], [], [], []
    for r, lab in ((fast, "fc = 1 kHz"), (slow, "fc = 100 Hz")):
        t = r["t_s"]
        lines_q.append((lab, t, r["q_rad"]))
        lines_z.append((lab, t, r["q_rad"]))
        lines_u10.append((lab, t, 1e3 * r["u10_m"]))
        lines_u9.append((lab, t, 1e6 * r["u9_m"]))
    tmax = min(T_NOMINAL_MAX_S, float(fast["t_s"][-1]))
    xl = (0.0, tmax)
    plot_series([
        {"ylabel": "q [rad]", "xlim": xl, "hlines": [(ref, "reference")], "lines": lines_q},
        {"ylabel": "q [rad] (zoom)", "xlim": xl, "ylim": (0.9 * ref, 1.1 * ref),
         "hlines": [ref], "lines": lines_z},
        {"ylabel": "u10_erls [mm]", "xlim": xl, "lines": lines_u10},
        {"ylabel": "u9_local (axial) [um]", "xlim": xl, "lines": lines_u9},
    ], out / "tuning_fc.png", title="Control frequency 1 kHz vs 100 Hz (paper Fig. 19)")
    figs.append("tuning_fc.png")
    hc_runs = [fast] + [r for r in results.values()
                        if r.get("kind") == "closed_loop" and r["group"] == "hc"]
    hc_runs.sort(key=lambda r: r["scenario"]["hc"])
    plot_runs([(f"Hc = {r['scenario']['hc']}", *_series(r)[1:]) for r in hc_runs],
              out / "tuning_hc.png", q_ref_rad=ref, zoom_u10_mm=ZOOM_U10_MM,
              t_max_s=tmax, title=f"Control horizon Hc, Hp = {fast['scenario']['hp']} "
                                  "(paper Fig. 20)")
    figs.append("tuning_hc.png")
    hp_runs = [r for r in results.values()
               if r.get("kind") == "closed_loop" and r["group"] == "hp"]
    hp_runs.sort(key=lambda r: (r["scenario"]["hc"], r["scenario"]["hp"]))
    plot_runs([(f"Hp = {r['scenario']['hp']}, Hc = {r['scenario']['hc']}", *_series(r)[1:])
               for r in hp_runs],
              out / "tuning_hp.png", q_ref_rad=ref, zoom_u10_mm=ZOOM_U10_MM,
              title="Prediction horizon Hp on the combined-mismatch plant (paper Fig. 21)")
    figs.append("tuning_hp.png")
    comb = ", ".join(f"{k} x{v:.3g}" for k, v in S.COMBINED_PERTURB)
    md = [
        "### Control frequency (Fig. 19)\n",
        "The 100 Hz controller holds each torque for ten 1 ms plant periods; its horizons are "
        f"the MPC defaults in steps (Hp = {slow['scenario'].get('hp')}, "
        f"Hc = {slow['scenario'].get('hc')}), i.e. "
        f"{slow['scenario'].get('hp', 0) * slow['scenario']['dt_s'] * 1e3:g} ms of prediction "
        "instead of "
        f"{fast['scenario'].get('hp', 0) * fast['scenario']['dt_s'] * 1e3:g} ms; the observer "
        "is rebuilt for Ts = 10 ms.\n",
        format_table([("MPC @ 1 kHz", fast["metrics"]), ("MPC @ 100 Hz", slow["metrics"])],
                     PAPER_TABLE2),
        "\n" + _img("tuning_fc.png", "1 kHz vs 100 Hz."),
        "### Control horizon (Fig. 20)\n",
        format_table([(_horizon_label(r) if r is not fast else
                       f"Hc = {r['scenario']['hc']} (S0)", r["metrics"]) for r in hc_runs]),
        "\n" + _img("tuning_hc.png", "Hc on the nominal plant; bottom: u10_erls zoomed."),
        "### Prediction horizon on the combined mismatch (Fig. 21)\n",
        f"Plant: {comb} (the model overestimates L1 by 10 %, m and E by 30 %; the actuator "
        "gives 30 % more torque). The paper's MPC (Hp = 55, Hc = 15) goes unstable and needs "
        "Hp = 155. Target: stable at Hp = 155 and at Hp = 55.\n",
        format_table([(f"Hp = {r['scenario']['hp']}, Hc = {r['scenario']['hc']}", r["metrics"])
                      for r in hp_runs]),
        "\n" + _img("tuning_hp.png", "Hp on the combined-mismatch plant."),
    ]
    data = {
        "paper_figures": [19, 20, 21],
        "figures": figs,
        "fc": {"1000": _run_record(fast), "100": _run_record(slow)},
        "hc": {str(r["scenario"]["hc"]): _run_record(r) for r in hc_runs},
        "hp": {f"hp{r['scenario']['hp']}_hc{r['scenario']['hc']}": _run_record(r)
               for r in hp_runs},
        "combined_perturb": dict(S.COMBINED_PERTURB),
    }
    return Section("tuning", "5. Tuning: fc, Hc, Hp (paper Section 8, Figs. 19-21)",
                   "\n".join(md), data, figs)


# ------------------------------------------------------------------ 6. PID vs MPC
def table2_rows(results: dict) -> list[tuple[str, dict]]:
    """The rows of Table 2, labelled as :data:`PAPER_TABLE2`."""
    return [("PID", results["pid"]["metrics"]),
            ("MPC @ 1 kHz", results["mpc_1khz"]["metrics"]),
            ("MPC @ 100 Hz", results["mpc_100hz"]["metrics"])]


def section_pid(results: dict, out: Path) -> Section:
    runs = [results["pid"], results["mpc_1khz"], results["mpc_100hz"]]
    plot_runs([_series(r) for r in runs], out / "pid_vs_mpc.png",
              q_ref_rad=runs[0]["q_ref_rad"], zoom_u10_mm=ZOOM_U10_MM,
              title="PID vs MPC on S0 (paper Fig. 22)")
    table = format_tables(table2_rows(results), PAPER_TABLE2)
    pid, mpc = results["pid"]["metrics"], results["mpc_1khz"]["metrics"]
    ratio = settle_ratio(pid["settle_0p02mm_ms"], mpc["settle_0p02mm_ms"])
    md = [
        "Scenario S0 with the PID (tuned, as in the paper, to move the crank about as fast as "
        "the MPC; it sees q only), the MPC at 1 kHz and at 100 Hz. Each row is followed by the "
        "paper's figures (its step amplitude is not stated).\n",
        table,
        f"\nPID settle-to-0.02 mm / MPC @ 1 kHz: {fmt(ratio, '{:.1f}')} x "
        f"(target >= {PID_SETTLE_FACTOR:g} x); PID overshoot "
        f"{fmt(pid['overshoot_pct'], '{:.1f}')} % (paper 34.74 %).\n",
        _img("pid_vs_mpc.png", "PID and MPC: q, u10_erls, torque and u10_erls zoomed."),
    ]
    data = {
        "paper_figures": [22],
        "paper_table": 2,
        "figures": ["pid_vs_mpc.png"],
        "rows": {label: m for label, m in table2_rows(results)},
        "paper": PAPER_TABLE2,
        "runs": {r["label"]: _run_record(r) for r in runs},
        "pid_vs_mpc_settle_0p02_ratio": ratio,
        "table_markdown": table,
    }
    return Section("pid_vs_mpc", "6. PID vs MPC (paper Section 9, Fig. 22, Table 2)",
                   "\n".join(md), data, ["pid_vs_mpc.png"])


# ------------------------------------------------------------------ assembly
def build_section(key: str, results: dict, out_dir) -> Section:
    """Draw the figures of study ``key`` (one of :data:`STUDY_KEYS`) and return its section.

    Parameters
    ----------
    key : str
        Study key.
    results : dict
        Task key -> result of :func:`flexmpc_ros.analysis.studies.plan` 's tasks (the
        section takes the ones it needs).
    out_dir : str or Path
        Directory of the PNG files (created).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if key == "model_accuracy":
        return section_model(results["impulse_5nm"], results["impulse_small"], out)
    if key == "observer":
        return section_observer(results["impulse_5nm"], out)
    if key == "nominal_mpc":
        return section_nominal(results["mpc_1khz"], out)
    if key == "robustness":
        return section_robustness(results, out)
    if key == "tuning":
        return section_tuning(results, out)
    if key == "pid_vs_mpc":
        return section_pid(results, out)
    raise ValueError(f"unknown study {key!r}; expected one of {STUDY_KEYS}")


#: The task results each study needs (so a worker gets only those).
SECTION_INPUTS = {
    "model_accuracy": ("impulse_5nm", "impulse_small"),
    "observer": ("impulse_5nm",),
    "nominal_mpc": ("mpc_1khz",),
    "robustness": None,  # all
    "tuning": None,
    "pid_vs_mpc": ("pid", "mpc_1khz", "mpc_100hz"),
}


def section_inputs(key: str, results: dict) -> dict:
    """The part of ``results`` that :func:`build_section` needs for study ``key``."""
    need = SECTION_INPUTS[key]
    return dict(results) if need is None else {k: results[k] for k in need}


def build_sections(results: dict, out_dir) -> list[Section]:
    """Every section in report order (:func:`build_section` for each of :data:`STUDY_KEYS`)."""
    return [build_section(k, results, out_dir) for k in STUDY_KEYS]


def _target(tid: str, target: str, measured: str, passed: bool, value=None) -> dict:
    return {"id": tid, "target": target, "measured": measured, "pass": bool(passed),
            "value": value}


def _vs_paper(m: dict, paper: dict) -> tuple[bool, str]:
    ok, parts = True, []
    for k in TABLE2_KEYS:
        v = m[k]
        good = v is not None and v <= paper[k]
        ok = ok and good
        parts.append(f"{k.replace('_ms', '').replace('_pct', '')} "
                     f"{fmt(v, '{:.4g}', 'not settled')} ({'<=' if good else '>'} "
                     f"{paper[k]:g})")
    return ok, "; ".join(parts)


def evaluate_targets(sections: list[Section]) -> list[dict]:
    """The targets of spec/benchmarks.md, each with the measured figure and a verdict."""
    d = {s.key: s.data for s in sections}
    out = []
    ma = d["model_accuracy"]
    v10 = ma["impulse"]["errors"]["q_err_pct_max_within_40deg"]
    v = ma["impulse"]["derived"]["q_err_pct_max_late_within_40deg"]
    late_ms = S.Q_ERR_LATE_T_MIN_S * 1e3
    out.append(_target("model_q_0p1pct_within_40deg",
                       "5 N m pulse: q within 0.1 % of the angle travelled up to 40 deg "
                       f"(verdict on the error from {late_ms:g} ms on)",
                       f"{fmt(v, '{:.3f}')} % from {late_ms:g} ms ({fmt(v10, '{:.3f}')} % "
                       "from 10 ms)", v is not None and v <= 0.1, v))
    bins40 = [b["u10_err_pct_of_peak_max"] for b in ma["impulse"]["errors"]["by_travel"]
              if b["to_deg"] <= 40]
    v = max(bins40) if bins40 else None
    out.append(_target("model_u10_20pct_within_40deg",
                       "5 N m pulse: u10_erls error within 20 % of its peak up to 40 deg "
                       "(the paper's figure)",
                       f"{fmt(v, '{:.1f}')} %", v is not None and v <= 20.0, v))
    v = ma["small_impulse"]["derived"]["q_err_pct_max_late"]
    out.append(_target("model_small_q_0p1pct",
                       f"{ma['small_impulse']['torque_nm']:g} N m pulse: q within 0.1 % "
                       f"(from {late_ms:g} ms on)", f"{fmt(v, '{:.3f}')} %",
                       v is not None and v <= 0.1, v))
    ob = d["observer"]["signals"]
    names = ("q", "u1", "u10", "u12")
    for key, what in (("settle_10pct_short_ms",
                       f"and stays over the first {d['observer']['short_window_s'] * 1e3:g} ms"),
                      ("settle_10pct_ms", "and stays to the end of the run")):
        vals = {n: ob[n][key] for n in names}
        ok = all(x is not None and x <= OBSERVER_FEW_MS for x in vals.values())
        out.append(_target(
            f"observer_{key}",
            f"observer error of q, u1 (for u2), u10, u12 below 10 % within "
            f"{OBSERVER_FEW_MS:g} ms {what}",
            ", ".join(f"{n} " + (f"{x:.0f} ms" if x is not None else "not below at the end")
                      for n, x in vals.items()),
            ok, vals))
    rows = d["pid_vs_mpc"]["rows"]
    for label in ("MPC @ 1 kHz", "MPC @ 100 Hz"):
        ok, txt = _vs_paper(rows[label], PAPER_TABLE2[label])
        out.append(_target(f"table2_{label.split('@')[1].strip().replace(' ', '')}",
                           f"{label}: every Table 2 column at least as good as the paper's",
                           txt, ok, {k: rows[label][k] for k in TABLE2_KEYS}))
    r = d["pid_vs_mpc"]["pid_vs_mpc_settle_0p02_ratio"]
    out.append(_target("pid_settle_5x",
                       f"PID settle-to-0.02 mm >= {PID_SETTLE_FACTOR:g} x the MPC's",
                       f"{fmt(r, '{:.2f}')} x (PID overshoot "
                       f"{fmt(rows['PID']['overshoot_pct'], '{:.1f}')} %)",
                       r is not None and r >= PID_SETTLE_FACTOR, r))
    rb = d["robustness"]
    unstable = [c["label"] for c in rb["cases"].values() if not c["metrics"]["stable"]]
    slow = [c["label"] for c in rb["cases"].values() if not c["within_target"]]
    out.append(_target("robust_stable", "robustness: stable in every case",
                       "all stable" if not unstable else "unstable: " + ", ".join(unstable),
                       not unstable, len(unstable)))
    out.append(_target("robust_settle_2x",
                       f"robustness: settle-to-0.02 mm within {ROBUST_SETTLE_FACTOR:g} x nominal",
                       "all within" if not slow else "outside: " + ", ".join(slow),
                       not slow, len(slow)))
    for key, rec in d["tuning"]["hp"].items():
        sc = rec["scenario"]
        out.append(_target(f"combined_{key}",
                           f"combined mismatch: stable at Hp = {sc['hp']}, Hc = {sc['hc']}",
                           f"stable {fmt(rec['metrics']['stable'])}, settle 0.02 mm "
                           + fmt(rec['metrics']['settle_0p02mm_ms'], '{:.0f} ms', 'not settled'),
                           rec["metrics"]["stable"], rec["metrics"]["stable"]))
    return out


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
                    f"{S.DURATION_S['quick']:g} s, impulse {S.IMPULSE_DURATION_S['quick']:g} s); "
                    "settling times and verdicts are not comparable with the paper's.\n")
    head.append(
        "\nAll simulations run the nonlinear ERLS plant in process (1 ms plant period), the "
        "controllers see only the measured q and u10_erls, and the MPC and observer know only "
        "the nominal model linearized at q0. Numbers: `report.json` (same keys as below). "
        "Times are ms after the reference step; 'not settled': still above the threshold at "
        "the end of the run.\n")
    head.append("\n## Targets (spec/benchmarks.md)\n\n")
    head.append(_md_table(["target", "measured", "met"],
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


def run_records(results: dict) -> dict:
    """Per task key: the numbers of each run (closed loops) or its timing (impulses)."""
    out = {}
    for key, r in results.items():
        if r.get("kind") == "closed_loop":
            out[key] = _run_record(r)
        else:
            out[key] = {"kind": r.get("kind"), "torque_nm": r.get("torque_nm"),
                        "duration_s": r.get("duration_s"), "wall_s": r.get("wall_s")}
    return out
