"""The numbers of each study of the report, from the results of the studies' tasks.

Each ``*_numbers`` function returns the study's part of ``report.json`` (its ``figures`` are
added by :mod:`.sections`); each ``*_series`` function the arrays its figures draw. Neither
draws nor writes text.
"""
from __future__ import annotations

import math

import numpy as np

from flexmpc_ros.analysis import studies
from flexmpc_ros.sim.metrics import PAPER_TABLE2

from .schema import run_record

#: "A few milliseconds" of the observer target, made a number [ms].
OBSERVER_FEW_MS = 10.0
#: Robustness: settle-to-0.02 mm within this factor of the nominal (spec/benchmarks.md).
ROBUST_SETTLE_FACTOR = 2.0
#: PID: settle-to-0.02 mm at least this multiple of the MPC's (spec/benchmarks.md).
PID_SETTLE_FACTOR = 5.0
#: Columns of the paper's Table 2 (smaller is better in each).
TABLE2_KEYS = ("settle_1mm_ms", "settle_0p1mm_ms", "settle_0p02mm_ms", "overshoot_pct")
#: The robustness figures: parameter group, file, what varies, the paper's figure.
ROBUST_FIGURES = (
    ("robust_m", "robustness_m.png", "linear mass density m (paper Fig. 14)", 14),
    ("robust_L1", "robustness_L1.png", "crank length L1 (paper Fig. 15)", 15),
    ("robust_E", "robustness_E.png", "Young's modulus E (paper Fig. 16)", 16),
    ("robust_torque", "robustness_torque.png", "applied torque gain (paper Fig. 17)", 17),
    ("robust_noise", "robustness_noise.png", "torque gain and white torque noise "
     "(paper Fig. 18)", 18),
)


def series(r: dict):
    """``(label, t_s, q_rad, u10_m, tau_nm)`` of one closed-loop result."""
    return (r["label"], r["t_s"], r["q_rad"], r["u10_m"], r["tau_nm"])


def settle_ratio(settle_ms, nominal_ms) -> float | None:
    """``settle_ms / nominal_ms``; None if either is None or the nominal is 0 but not both."""
    if settle_ms is None or nominal_ms is None:
        return None
    if nominal_ms == 0.0:
        return 1.0 if settle_ms == 0.0 else None
    return float(settle_ms) / float(nominal_ms)


# ------------------------------------------------------------------ 1. model accuracy
def u10_within_20pct_deg(errors: dict) -> float:
    """Largest angle travelled up to which the u10 error stays within 20 % of its peak."""
    up_to = 0.0
    for b in errors["by_travel"]:
        if b["u10_err_pct_of_peak_max"] > 20.0:
            break
        up_to = float(b["to_deg"])
    return min(up_to, errors["q_travel_max_deg"])


def model_numbers(big: dict, small: dict) -> dict:
    """Model accuracy: the two pulse responses' errors and the reflected inertia."""
    e, es = big["errors"], small["errors"]
    inertia = studies.reflected_inertia_table()
    j0 = inertia[0]["inertia_kgm2"]
    j40 = next(r["inertia_kgm2"] for r in inertia if r["q_deg"] == 40.0)
    # after the pulse the crank coasts: 1/2 J(q) q'^2 is conserved (no elastic energy to speak
    # of), so q' falls as J grows while the linear model's q' stays constant
    return {
        "paper_figures": [4, 5, 6],
        "impulse": {
            "torque_nm": big["torque_nm"], "width_s": big["width_s"],
            "duration_s": big["duration_s"], "q0_rad": big["q0_rad"], "errors": e,
            "derived": big["derived"], "u10_within_20pct_up_to_deg": u10_within_20pct_deg(e),
        },
        "small_impulse": {
            "torque_nm": small["torque_nm"], "width_s": small["width_s"],
            "duration_s": small["duration_s"], "q0_rad": small["q0_rad"], "errors": es,
            "derived": small["derived"],
        },
        "reflected_inertia": inertia,
        "inertia_change_0_to_40deg_pct": 100 * (j40 / j0 - 1),
        "coasting_speed_drop_at_40deg_pct": 100 * (1 - math.sqrt(j0 / j40)),
        "paper": {"q_err_pct_within_40deg": 0.1, "u10_err_pct_up_to_40deg": 20.0},
    }


def model_findings(data: dict) -> dict:
    """Verdicts of the model study: ``late_ms`` (start of the late window [ms]),
    ``big_holds`` (the large pulse's late error within 0.1 % up to 40 deg) and ``small_ok``
    (the small pulse's late and final errors within 0.1 %)."""
    bd, sd = data["impulse"]["derived"], data["small_impulse"]["derived"]
    es = data["small_impulse"]["errors"]
    return {
        "late_ms": studies.Q_ERR_LATE_T_MIN_S * 1e3,
        "small_ok": all(v is not None and v <= studies.Q_ERR_THRESHOLD_PCT
                        for v in (sd["q_err_pct_max_late"], es["q_err_pct_final"])),
        "big_holds": (bd["q_err_pct_max_late_within_40deg"] is not None
                      and bd["q_err_pct_max_late_within_40deg"]
                      <= studies.Q_ERR_THRESHOLD_PCT),
    }


def model_series(big: dict, small: dict) -> dict:
    """The arrays of the model figures: the crank error against time and travel (both
    pulses), and the u10_erls error against time and travel (large pulse)."""
    t = big["t_s"]
    t_q, travel, q_err = studies.q_error_pct(t, big["q_nonlinear"], big["q_linear"])
    t_q_small, _, q_err_small = studies.q_error_pct(small["t_s"], small["q_nonlinear"],
                                                    small["q_linear"])
    du = big["u10_nonlinear"] - big["u10_linear"]
    peak = np.max(np.abs(big["u10_nonlinear"]))
    keep = t >= studies.Q_ERR_T_MIN_S
    travel_all = np.rad2deg(np.abs(big["q_nonlinear"] - big["q_nonlinear"][0]))
    return {
        "t_q_s": t_q, "travel_deg": travel, "q_err_pct": q_err,
        "t_q_small_s": t_q_small, "q_err_small_pct": q_err_small,
        "du10_m": du, "travel_kept_deg": travel_all[keep],
        "u10_err_pct_of_peak": 100 * np.abs(du[keep]) / peak,
    }


# ------------------------------------------------------------------ 2. observer
def observer_numbers(big: dict) -> dict:
    """The observer study: its settings and each signal's error figures."""
    ob = big["observer"]
    return {
        "paper_figures": [7, 8, 9, 10],
        "t0_s": ob["t0_s"],
        "x0_scale": ob["x0_scale"],
        "spectral_radius": ob["spectral_radius"],
        "observer_config": ob["config"],
        "short_window_s": ob["short_window_s"],
        "q_travel_deg": ob["q_travel_deg"],
        "follower_turn_deg": ob["follower_turn_deg"],
        "paper_u2_stands_in": "u1",
        "signals": {name: {k: v for k, v in s.items() if k not in ("true", "estimate")}
                    for name, s in ob["signals"].items()},
    }


def observer_series(big: dict) -> dict:
    """The arrays of the observer figures: time since the run's start ``t_s``, and per signal
    the true value, the estimate and the error in % of the signal's amplitude."""
    ob = big["observer"]
    t = ob["t_s"]
    out = {"t_s": t + ob["t0_s"], "t_since_start_s": t, "signals": {}}
    for name, s in ob["signals"].items():
        amp = s["amplitude"]
        rel = 100 * np.abs(s["estimate"] - s["true"]) / amp if amp > 0 else np.zeros_like(t)
        out["signals"][name] = (s["true"], s["estimate"], rel)
    return out


# ------------------------------------------------------------------ 3. nominal MPC
def nominal_numbers(r: dict) -> dict:
    """The nominal MPC run: its metrics, the crank error at the end and the axial peak."""
    t = r["t_s"]
    err = r["q_ref_rad"] - r["q_rad"]
    after = t >= 0.5 * t[-1]
    return {
        "paper_figures": [11, 12],
        "metrics": r["metrics"],
        "q_error_final_rad": float(err[-1]),
        "q_error_max_abs_second_half_rad": float(np.max(np.abs(err[after]))),
        "peak_u9_local_um": (float(np.nanmax(np.abs(r["u9_m"])) * 1e6)
                             if np.any(np.isfinite(r["u9_m"])) else None),
        "scenario": r["scenario"],
        "qp": r["qp"],
    }


# ------------------------------------------------------------------ 4. robustness
def robustness_cases(results: dict) -> dict:
    """The closed-loop results of the robustness groups, by task key."""
    return {k: r for k, r in results.items()
            if r.get("kind") == "closed_loop" and r["group"].startswith("robust_")}


def robustness_numbers(results: dict) -> dict:
    """Each robustness case against the nominal: stable, settling ratio, within the target."""
    nom = results["mpc_1khz"]
    nom_settle = nom["metrics"]["settle_0p02mm_ms"]
    record = {}
    for key, r in robustness_cases(results).items():
        m = r["metrics"]
        ratio = settle_ratio(m["settle_0p02mm_ms"], nom_settle)
        within = bool(m["stable"] and ratio is not None and ratio <= ROBUST_SETTLE_FACTOR)
        record[key] = {**run_record(r), "settle_0p02_ratio_vs_nominal": ratio,
                       "within_target": within}
    return {
        "paper_figures": [f[3] for f in ROBUST_FIGURES],
        "nominal": run_record(nom),
        "cases": record,
        "all_stable": all(c["metrics"]["stable"] for c in record.values()),
        "all_within_target": all(c["within_target"] for c in record.values()),
        "settle_factor_target": ROBUST_SETTLE_FACTOR,
    }


def robustness_series(results: dict) -> list[tuple[str, str, list]]:
    """Per robustness figure: its file, what varies, and the runs it draws (the nominal
    first; the noise figure also the torque gain alone)."""
    nom = results["mpc_1khz"]
    cases = robustness_cases(results)
    nominal_series = ("nominal", *series(nom)[1:])
    out = []
    for group, png, what, _ in ROBUST_FIGURES:
        drawn = [nominal_series]
        if group == "robust_noise":
            drawn += [series(results["torque_x1.3"])]
        drawn += [series(r) for r in cases.values() if r["group"] == group]
        out.append((png, what, drawn))
    return out


# ------------------------------------------------------------------ 5. tuning
def horizon_runs(results: dict) -> tuple[list[dict], list[dict]]:
    """The control-horizon runs (S0 among them, by Hc) and the prediction-horizon runs on the
    combined mismatch (by Hc, then Hp)."""
    fast = results["mpc_1khz"]
    hc_runs = [fast] + [r for r in results.values()
                        if r.get("kind") == "closed_loop" and r["group"] == "hc"]
    hc_runs.sort(key=lambda r: r["scenario"]["hc"])
    hp_runs = [r for r in results.values()
               if r.get("kind") == "closed_loop" and r["group"] == "hp"]
    hp_runs.sort(key=lambda r: (r["scenario"]["hc"], r["scenario"]["hp"]))
    return hc_runs, hp_runs


def tuning_numbers(results: dict) -> dict:
    """The control frequency, control horizon and prediction horizon runs."""
    fast, slow = results["mpc_1khz"], results["mpc_100hz"]
    hc_runs, hp_runs = horizon_runs(results)
    return {
        "paper_figures": [19, 20, 21],
        "fc": {"1000": run_record(fast), "100": run_record(slow)},
        "hc": {str(r["scenario"]["hc"]): run_record(r) for r in hc_runs},
        "hp": {f"hp{r['scenario']['hp']}_hc{r['scenario']['hc']}": run_record(r)
               for r in hp_runs},
        "combined_perturb": dict(studies.COMBINED_PERTURB),
    }


# ------------------------------------------------------------------ 6. PID vs MPC
def table2_rows(results: dict) -> list[tuple[str, dict]]:
    """The rows of Table 2, labelled as :data:`PAPER_TABLE2`."""
    return [("PID", results["pid"]["metrics"]),
            ("MPC @ 1 kHz", results["mpc_1khz"]["metrics"]),
            ("MPC @ 100 Hz", results["mpc_100hz"]["metrics"])]


def pid_runs(results: dict) -> list[dict]:
    """The runs of Table 2: PID, MPC at 1 kHz and at 100 Hz."""
    return [results["pid"], results["mpc_1khz"], results["mpc_100hz"]]


def pid_numbers(results: dict) -> dict:
    """Table 2 and the PID's settling time against the MPC's."""
    pid, mpc = results["pid"]["metrics"], results["mpc_1khz"]["metrics"]
    return {
        "paper_figures": [22],
        "paper_table": 2,
        "rows": {label: m for label, m in table2_rows(results)},
        "paper": PAPER_TABLE2,
        "runs": {r["label"]: run_record(r) for r in pid_runs(results)},
        "pid_vs_mpc_settle_0p02_ratio": settle_ratio(pid["settle_0p02mm_ms"],
                                                     mpc["settle_0p02mm_ms"]),
    }
