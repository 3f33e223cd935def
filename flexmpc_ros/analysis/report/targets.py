"""The targets of spec/benchmarks.md, each with the measured figure and a verdict."""
from __future__ import annotations

from flexmpc_ros.analysis import studies
from flexmpc_ros.sim.metrics import PAPER_TABLE2

from .markdown import fmt
from .numbers import OBSERVER_FEW_MS, PID_SETTLE_FACTOR, ROBUST_SETTLE_FACTOR, TABLE2_KEYS
from .schema import Section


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
    late_ms = studies.Q_ERR_LATE_T_MIN_S * 1e3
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

