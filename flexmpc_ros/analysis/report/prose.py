"""The text of each study of the report (Markdown), from its numbers (:mod:`.numbers`).

The functions write no file and draw nothing; the figures they refer to are drawn by
:mod:`.figures` under the same names.
"""
from __future__ import annotations

from flexmpc_ros.analysis import studies
from flexmpc_ros.sim.metrics import PAPER_TABLE2, format_table, format_tables

from .markdown import fmt, img, md_table
from .numbers import PID_SETTLE_FACTOR, ROBUST_FIGURES, ROBUST_SETTLE_FACTOR, model_findings
from .presentation import OBSERVER_UNITS, T_OBSERVER_MAX_S


def model_markdown(data: dict) -> str:
    """Model accuracy: the pulse responses against their linearization, and why."""
    big, small = data["impulse"], data["small_impulse"]
    e, es = big["errors"], small["errors"]
    bd, sd = big["derived"], small["derived"]
    tau_nm, tau_small_nm = big["torque_nm"], small["torque_nm"]
    inertia = data["reflected_inertia"]
    change40 = data["inertia_change_0_to_40deg_pct"]
    speed_drop40 = data["coasting_speed_drop_at_40deg_pct"]
    u10_lim = big["u10_within_20pct_up_to_deg"]
    findings = model_findings(data)
    late_ms, small_ok, big_holds = (findings["late_ms"], findings["small_ok"],
                                    findings["big_holds"])

    def row(label, err, der):
        return [label, fmt(err["q_travel_final_deg"], "{:.3g}"),
                fmt(err["q_err_pct_max_within_40deg"], "{:.3f}"),
                fmt(der["q_err_pct_max_late_within_40deg"], "{:.3f}"),
                fmt(err["q_err_pct_final"], "{:.3f}"),
                fmt(der["q_err_pct_at_40deg"], "{:.3f}", "never got there"),
                fmt(err["u10_peak_mm"], "{:.4f}"), fmt(err["u10_err_pct_of_peak"], "{:.1f}")]

    md = [
        f"A {tau_nm:g} N m torque for {big['width_s'] * 1e3:g} ms on the crank from rest at "
        f"q0 = {big['q0_rad']:g} rad; the nonlinear ERLS model against its linearization at q0 "
        f"over {big['duration_s']:g} s, both sampled every 1 ms. q is the encoder (hub) angle; "
        "its error is |q_nl - q_lin| / |q_nl - q0|, relative to the angle travelled, from "
        f"10 ms on, and also from {late_ms:g} ms on: in the first tens of ms the hub's elastic "
        "vibration rides on a travel of a degree or two and dominates the ratio.\n",
        md_table(
            ["pulse", "travel at end (deg)", "q error max within 40 deg, from 10 ms (%)",
             f"same, from {late_ms:g} ms (%)", "q error at end (%)",
             "q error at 40 deg travelled (%)",
             "peak \\|u10_erls\\| (mm)", "max u10 error (% of peak)"],
            [row(f"{tau_nm:g} N m", e, bd), row(f"{tau_small_nm:g} N m", es, sd)]),
        "\n**Finding.** The paper reports the crank error below 0.1 % up to 40 deg and after "
        f"2 s. Our {tau_nm:g} N m response "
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
        f"this mechanism. With a small pulse ({tau_small_nm:g} N m, the crank travels "
        f"{es['q_travel_max_deg']:.2f} deg) the error from {late_ms:g} ms on is at most "
        f"{fmt(sd['q_err_pct_max_late'], '{:.3f}')} % and "
        f"{fmt(es['q_err_pct_final'], '{:.3f}')} % at the end"
        + (": within 0.1 %." if small_ok else ".")
        + f" The u10_erls error stays within 20 % of its peak up to {u10_lim:g} deg of travel "
        f"(paper: 40 deg) and reaches {e['u10_err_pct_of_peak']:.1f} % of the peak at most.\n",
        md_table(["q (deg)", "reflected inertia (kg m^2)", "change from 0 deg (%)"],
                 [[fmt(r["q_deg"], "{:.0f}"), fmt(r["inertia_kgm2"], "{:.5f}"),
                   fmt(r["change_pct"], "{:+.1f}")] for r in inertia]),
        "\nError against the angle travelled, per 5 deg of travel (5 N m pulse):\n",
        md_table(["travel (deg)", "q error max (%)", "u10 error max (% of peak)"],
                 [[f"{b['from_deg']}-{b['to_deg']}", fmt(b["q_err_pct_max"], "{:.3f}"),
                   fmt(b["u10_err_pct_of_peak_max"], "{:.1f}")] for b in e["by_travel"]]),
        "\n" + img("model_q.png", "Crank angle, nonlinear vs linearized, and the relative "
                   "error against time for both pulses (log scale)."),
        img("model_u10.png", "Mid-span deflection u10_erls and its linearization error."),
        img("model_travel.png", "Errors against the angle travelled from q0."),
        img("model_small.png", f"The {tau_small_nm:g} N m pulse: the linearization holds."),
    ]
    return "\n".join(md)


def observer_markdown(data: dict, t_end_s: float) -> str:
    """The observer study: its settings, each signal's convergence, and the late mismatch.

    ``t_end_s``: time of the run's last sample [s].
    """
    ob = data
    sig = data["signals"]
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
        md_table(
            ["signal", "amplitude", "error after the first update (%)",
             f"below 10 % and stays, first {short_ms:g} ms (ms)",
             f"max error {short_ms / 2:g}-{short_ms:g} ms (%)",
             f"below 10 % and stays to the end, {t_end_s:g} s (ms)",
             "max error, last 10 % of the run (%)"], rows),
        f"\nThe crank travels {ob['q_travel_deg']:.0f} deg during the run and the follower turns "
        f"by {ob['follower_turn_deg']:.1f} deg; as the mechanism leaves q0 the observer's linear "
        "model no longer matches the plant (Section 1). The measured u10_erls is tracked "
        "throughout, but the linear model maps it to the nodal u9, u10 and the hub wind-up with "
        "the follower angle th3 at q0, so the late error of the nodal u10 measures that "
        "mismatch, not the observer's convergence.\n",
        img("observer_states.png", "True (nonlinear plant) and estimated signals, first "
            f"{T_OBSERVER_MAX_S * 1e3:g} ms; the first estimate drawn is the prior after its "
            "correction by the first measurement."),
        img("observer_errors.png", "Estimation errors in % of each signal's amplitude."),
    ]
    return "\n".join(md)


def nominal_markdown(data: dict, q_ref_rad: float, t_max_s: float) -> str:
    """The nominal MPC run: scenario, Table 2 figures, crank error and axial peak
    (``t_max_s``: the right end of its figure's time axis)."""
    sc, qp = data["scenario"], data["qp"]
    md = [
        f"Scenario S0: plant at rest at q0 = 0, reference step to {q_ref_rad:g} rad at t = 0, "
        f"|tau| <= {sc['tau_max_nm']:g} N m, {sc['duration_s']:g} s; the "
        "MPC knows the nominal model linearized at q0 and sees q and u10_erls through the "
        f"observer. Horizons Hp = {sc.get('hp')}, Hc = {sc.get('hc')} "
        "(the defaults when this report ran).\n",
        format_table([("MPC @ 1 kHz", data["metrics"])], PAPER_TABLE2),
        f"\nCrank error at the end: {fmt(data['q_error_final_rad'], '{:.2e}')} rad; "
        "peak |u9_local| "
        f"(axial) {fmt(data['peak_u9_local_um'], '{:.2f}')} um"
        + (f"; QP: median {qp['iterations_median']:.0f} iterations, "
           f"{qp['fallbacks']} fallbacks" if qp else "") + ".\n",
        img("mpc_nominal.png", f"Nominal response, first {t_max_s:g} s."),
    ]
    return "\n".join(md)


def robustness_markdown(data: dict) -> str:
    """Each robustness case against the nominal, and the verdicts."""
    nom_settle = data["nominal"]["metrics"]["settle_0p02mm_ms"]
    all_stable, all_within = data["all_stable"], data["all_within_target"]
    rows, table_rows = [], [("nominal", data["nominal"]["metrics"])]
    for c in data["cases"].values():
        m = c["metrics"]
        ratio = c["settle_0p02_ratio_vs_nominal"]
        stable_txt = fmt(m["stable"]) + (f" (plant fault: {c['fault']})" if c["fault"] else "")
        rows.append([c["label"], stable_txt, fmt(m["settle_0p02mm_ms"], "{:.0f}", "not settled"),
                     fmt(ratio, "{:.2f}"), fmt(c["within_target"]),
                     fmt(m["overshoot_pct"], "{:.2f}")])
        table_rows.append((c["label"], m))
    md = [
        "The controller and observer keep the nominal model; the plant differs (factor = true "
        "plant / model). 'L1 = model / 1.3': the model overestimates L1 by 30 %; "
        "'L1 = 1.2 x model': underestimates it by 20 % (the paper's MPC goes unstable there). "
        "Torque gain: applied = gain x commanded; noise: white, "
        f"{studies.NOISE_STD_NM:g} N m std per 1 ms plant period, seed {studies.NOISE_SEED}. "
        "Target: stable in every case, settle to "
        f"0.02 mm within {ROBUST_SETTLE_FACTOR:g} x the nominal "
        f"({fmt(nom_settle, '{:.0f}', 'not settled')} ms).\n",
        md_table(["case", "stable", "settle < 0.02 mm (ms)", "vs nominal",
                  f"within {ROBUST_SETTLE_FACTOR:g}x", "overshoot (%)"], rows),
        f"\nAll stable: **{fmt(all_stable)}**; all within {ROBUST_SETTLE_FACTOR:g} x nominal: "
        f"**{fmt(all_within)}**.\n\n",
        format_table(table_rows),
        "",
    ]
    for (_, png, what, _fig) in ROBUST_FIGURES:
        md.append(img(png, f"Robustness to {what}; bottom: u10_erls zoomed, settling "
                      "thresholds dotted."))
    return "\n".join(md)


def _horizon_label(r: dict) -> str:
    sc = r["scenario"]
    return f"{r['label']} (Hp = {sc.get('hp')}, Hc = {sc.get('hc')})"


def tuning_markdown(fast: dict, slow: dict, hc_runs: list[dict], hp_runs: list[dict]) -> str:
    """Control frequency, control horizon and prediction horizon: ``fast``, ``slow``: the runs
    at 1 kHz (S0) and 100 Hz; ``hc_runs``, ``hp_runs``: the horizon runs
    (:func:`~.numbers.horizon_runs`)."""
    comb = ", ".join(f"{k} x{v:.3g}" for k, v in studies.COMBINED_PERTURB)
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
        "\n" + img("tuning_fc.png", "1 kHz vs 100 Hz."),
        "### Control horizon (Fig. 20)\n",
        format_table([(_horizon_label(r) if r is not fast else
                       f"Hc = {r['scenario']['hc']} (S0)", r["metrics"]) for r in hc_runs]),
        "\n" + img("tuning_hc.png", "Hc on the nominal plant; bottom: u10_erls zoomed."),
        "### Prediction horizon on the combined mismatch (Fig. 21)\n",
        f"Plant: {comb} (the model overestimates L1 by 10 %, m and E by 30 %; the actuator "
        "gives 30 % more torque). The paper's MPC (Hp = 55, Hc = 15) goes unstable and needs "
        "Hp = 155. Target: stable at Hp = 155 and at Hp = 55.\n",
        format_table([(f"Hp = {r['scenario']['hp']}, Hc = {r['scenario']['hc']}", r["metrics"])
                      for r in hp_runs]),
        "\n" + img("tuning_hp.png", "Hp on the combined-mismatch plant."),
    ]
    return "\n".join(md)


def table2_markdown(rows: list[tuple[str, dict]]) -> str:
    """Table 2: each row followed by the paper's figures."""
    return format_tables(rows, PAPER_TABLE2)


def pid_markdown(data: dict, table: str) -> str:
    """PID against MPC: Table 2 (``table``) and the settling ratio."""
    ratio = data["pid_vs_mpc_settle_0p02_ratio"]
    pid = data["rows"]["PID"]
    md = [
        "Scenario S0 with the PID (tuned, as in the paper, to move the crank about as fast as "
        "the MPC; it sees q only), the MPC at 1 kHz and at 100 Hz. Each row is followed by the "
        "paper's figures (its step amplitude is not stated).\n",
        table,
        f"\nPID settle-to-0.02 mm / MPC @ 1 kHz: {fmt(ratio, '{:.1f}')} x "
        f"(target >= {PID_SETTLE_FACTOR:g} x); PID overshoot "
        f"{fmt(pid['overshoot_pct'], '{:.1f}')} % (paper 34.74 %).\n",
        img("pid_vs_mpc.png", "PID and MPC: q, u10_erls, torque and u10_erls zoomed."),
    ]
    return "\n".join(md)
