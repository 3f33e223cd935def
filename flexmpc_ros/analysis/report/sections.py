"""One :class:`~.schema.Section` per study: its numbers (:mod:`.numbers`), its figures
(:mod:`.figures`) and its text (:mod:`.prose`)."""
from __future__ import annotations

from pathlib import Path

from . import figures, numbers, prose
from .presentation import T_NOMINAL_MAX_S
from .schema import STUDY_KEYS, Section


def section_model(big: dict, small: dict, out: Path) -> Section:
    """1. Model accuracy, from the large (``big``) and the small pulse responses."""
    data = numbers.model_numbers(big, small)
    data["figures"] = figures.model_figures(
        out, t_s=big["t_s"], q_nl_rad=big["q_nonlinear"], q_lin_rad=big["q_linear"],
        u10_nl_m=big["u10_nonlinear"], u10_lin_m=big["u10_linear"], t_small_s=small["t_s"],
        q_small_nl_rad=small["q_nonlinear"], q_small_lin_rad=small["q_linear"],
        u10_small_nl_m=small["u10_nonlinear"], u10_small_lin_m=small["u10_linear"],
        errors=numbers.model_series(big, small), tau_nm=big["torque_nm"],
        tau_small_nm=small["torque_nm"], width_s=big["width_s"],
        travel_small_deg=small["errors"]["q_travel_max_deg"])
    return Section("model_accuracy", "1. Model accuracy (paper Section 4.1, Figs. 4-6)",
                   prose.model_markdown(data), data, data["figures"])


def section_observer(big: dict, out: Path) -> Section:
    """2. The observer, on the large pulse's free response."""
    data = numbers.observer_numbers(big)
    arrays = numbers.observer_series(big)
    data["figures"] = figures.observer_figures(
        out, t_s=arrays["t_s"], t_since_start_s=arrays["t_since_start_s"],
        signals=arrays["signals"], t0_s=data["t0_s"], x0_scale=data["x0_scale"])
    return Section("observer", "2. State observer (paper Section 4.2, Figs. 7-10)",
                   prose.observer_markdown(data, arrays["t_s"][-1]), data, data["figures"])


def section_nominal(r: dict, out: Path) -> Section:
    """3. The nominal MPC run ``r``."""
    data = numbers.nominal_numbers(r)
    t_max_s = min(T_NOMINAL_MAX_S, float(r["t_s"][-1]))
    data["figures"] = figures.nominal_figure(
        out, t_s=r["t_s"], q_rad=r["q_rad"], u9_m=r["u9_m"], u10_m=r["u10_m"],
        tau_nm=r["tau_nm"], q_ref_rad=r["q_ref_rad"], t_max_s=t_max_s,
        hp=r["scenario"].get("hp"), hc=r["scenario"].get("hc"))
    return Section("nominal_mpc", "3. Nominal MPC (paper Section 6, Figs. 11-12)",
                   prose.nominal_markdown(data, r["q_ref_rad"], t_max_s), data,
                   data["figures"])


def section_robustness(results: dict, out: Path) -> Section:
    """4. Robustness: the nominal MPC on perturbed plants."""
    data = numbers.robustness_numbers(results)
    data["figures"] = figures.runs_figures(
        out, [(png, f"Robustness to {what}", drawn)
              for png, what, drawn in numbers.robustness_series(results)],
        q_ref_rad=results["mpc_1khz"]["q_ref_rad"])
    return Section("robustness", "4. Robustness (paper Section 7, Figs. 14-18)",
                   prose.robustness_markdown(data), data, data["figures"])


def section_tuning(results: dict, out: Path) -> Section:
    """5. Tuning: control frequency, control horizon, prediction horizon."""
    fast, slow = results["mpc_1khz"], results["mpc_100hz"]
    ref = fast["q_ref_rad"]
    hc_runs, hp_runs = numbers.horizon_runs(results)
    t_max_s = min(T_NOMINAL_MAX_S, float(fast["t_s"][-1]))
    data = numbers.tuning_numbers(results)
    figs = figures.control_frequency_figure(
        out, [(lab, r["t_s"], r["q_rad"], r["u10_m"], r["u9_m"])
              for r, lab in ((fast, "fc = 1 kHz"), (slow, "fc = 100 Hz"))], ref, t_max_s)
    figs += figures.runs_figures(
        out, [("tuning_hc.png", f"Control horizon Hc, Hp = {fast['scenario']['hp']} "
                                "(paper Fig. 20)",
               [(f"Hc = {r['scenario']['hc']}", *numbers.series(r)[1:]) for r in hc_runs])],
        q_ref_rad=ref, t_max_s=t_max_s)
    figs += figures.runs_figures(
        out, [("tuning_hp.png",
               "Prediction horizon Hp on the combined-mismatch plant (paper Fig. 21)",
               [(f"Hp = {r['scenario']['hp']}, Hc = {r['scenario']['hc']}",
                 *numbers.series(r)[1:]) for r in hp_runs])],
        q_ref_rad=ref)
    data["figures"] = figs
    return Section("tuning", "5. Tuning: fc, Hc, Hp (paper Section 8, Figs. 19-21)",
                   prose.tuning_markdown(fast, slow, hc_runs, hp_runs), data, figs)


def section_pid(results: dict, out: Path) -> Section:
    """6. PID against MPC (Table 2)."""
    runs = numbers.pid_runs(results)
    data = numbers.pid_numbers(results)
    data["figures"] = figures.runs_figures(
        out, [("pid_vs_mpc.png", "PID vs MPC on S0 (paper Fig. 22)",
               [numbers.series(r) for r in runs])], q_ref_rad=runs[0]["q_ref_rad"])
    table = prose.table2_markdown(numbers.table2_rows(results))
    data["table_markdown"] = table
    return Section("pid_vs_mpc", "6. PID vs MPC (paper Section 9, Fig. 22, Table 2)",
                   prose.pid_markdown(data, table), data, ["pid_vs_mpc.png"])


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

