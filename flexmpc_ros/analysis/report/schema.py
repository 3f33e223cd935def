"""The contract of ``report.json``: its study keys, where a ``null`` may appear and what it
means, and the JSON-ready numbers of each run.

The JSON holds every number of the report under the study keys of :data:`STUDY_KEYS` (no time
series). A ``null`` appears only under the keys of :data:`NULLABLE_KEYS`, with the meaning given
there; every other number is finite.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from flexmpc_ros.analysis.json_values import clean_json
from flexmpc_ros.sim.metrics import CHORD_PREFIX

__all__ = ["NULLABLE_KEYS", "NULLABLE_PARENTS", "STUDY_KEYS", "Section", "clean_json",
           "null_is_documented", "run_record", "run_records"]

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
    "closed_form_fraction": "no QP solved",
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
    last = keys[-1].removeprefix(CHORD_PREFIX)      # the chord block's figures: same meaning
    return last in NULLABLE_KEYS or any(k in NULLABLE_PARENTS for k in keys[:-1])


@dataclass
class Section:
    """One study of the report."""

    key: str
    title: str
    markdown: str
    data: dict
    figures: list[str] = field(default_factory=list)


def run_record(r: dict) -> dict:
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



def run_records(results: dict) -> dict:
    """Per task key: the numbers of each run (closed loops) or its timing (impulses)."""
    out = {}
    for key, r in results.items():
        if r.get("kind") == "closed_loop":
            out[key] = run_record(r)
        else:
            out[key] = {"kind": r.get("kind"), "torque_nm": r.get("torque_nm"),
                        "duration_s": r.get("duration_s"), "wall_s": r.get("wall_s")}
    return out
