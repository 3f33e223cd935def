"""`flexmpc reproduce`: the whole report in quick mode, its JSON contract, and its helpers."""
from __future__ import annotations

import contextlib
import io
import json
import math

import numpy as np
import pytest

from flexmpc_ros.analysis import report, studies
from flexmpc_ros.cli import main
from flexmpc_ros.commands.reproduce import ProgressBar, run_jobs
from flexmpc_ros.params import PlantParams
from flexmpc_ros.sim.metrics import CHORD_KEYS, CHORD_PREFIX, METRIC_KEYS, PAPER_TABLE2

TOL = {
    "exact": 1e-12,  # numbers copied from one place of the report to another
    "inertia_change_pct": 1.0,  # reflected inertia 0 -> 40 deg: about +26 % (the brief, erls)
    "small_pulse_q_pct": 0.1,  # the 0.02 N m pulse keeps q within 0.1 % (paper Fig. 4 level)
    "observer_exact_start_pct": 1.0,  # started at the true state: error stays near zero
}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

#: Per study, the keys report.json must hold.
STUDY_REQUIRED = {
    "model_accuracy": ("impulse", "small_impulse", "reflected_inertia",
                       "inertia_change_0_to_40deg_pct", "paper_figures", "figures"),
    "observer": ("signals", "t0_s", "x0_scale", "spectral_radius", "paper_u2_stands_in",
                 "figures"),
    "nominal_mpc": ("metrics", "q_error_final_rad", "peak_u9_local_um", "scenario", "figures"),
    "robustness": ("nominal", "cases", "all_stable", "all_within_target", "figures"),
    "tuning": ("fc", "hc", "hp", "combined_perturb", "figures"),
    "pid_vs_mpc": ("rows", "paper", "runs", "table_markdown", "figures"),
}
ROBUST_CASES = ("m_x0.7", "m_x1.3", "E_x0.7", "E_x1.3", "L1_div1.3", "L1_x1.2", "torque_x0.7",
                "torque_x1.3", "torque_x1.3_noise")


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory):
    """One quick reproduction for the whole module: (exit status, out dir, stdout, stderr)."""
    out = tmp_path_factory.mktemp("reproduce")
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        rc = main(["reproduce", "--quick", "--out", str(out), "--jobs", "2"])
    return rc, out, stdout.getvalue(), stderr.getvalue()


def _walk(v, path=()):
    if isinstance(v, dict):
        for k, x in v.items():
            yield from _walk(x, path + (k,))
    elif isinstance(v, list):
        for i, x in enumerate(v):
            yield from _walk(x, path + (i,))
    else:
        yield path, v


def test_quick_report_files(quick_report):
    rc, out, _, _ = quick_report
    assert rc == 0
    md = (out / "report.md").read_text()
    for key in report.STUDY_KEYS:
        assert key in json.loads((out / "report.json").read_text())["studies"]
    for title in ("Model accuracy", "State observer", "Nominal MPC", "Robustness", "Tuning",
                  "PID vs MPC", "Targets"):
        assert title in md
    doc = json.loads((out / "report.json").read_text())
    pngs = [f for s in doc["studies"].values() for f in s["figures"]]
    assert len(pngs) == len(set(pngs)) >= 16
    for name in pngs:
        data = (out / name).read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 10_000, name
        assert f"]({name})" in md  # every figure is shown in the report
    assert sorted(p.name for p in out.glob("*.png")) == sorted(pngs)


def test_quick_report_json_contract(quick_report):
    _, out, _, _ = quick_report
    doc = json.loads((out / "report.json").read_text())
    assert doc["quick"] is True and doc["jobs"] == 2
    assert doc["argv"][:2] == ["flexmpc", "reproduce"] and "--quick" in doc["argv"]
    for pkg in ("python", "numpy", "scipy", "osqp", "matplotlib", "flexmpc_ros"):
        assert isinstance(doc["versions"][pkg], str) and doc["versions"][pkg]
    for key, required in STUDY_REQUIRED.items():
        missing = [k for k in required if k not in doc["studies"][key]]
        assert not missing, (key, missing)
    n_numbers = 0
    for path, v in _walk(doc):
        if v is None:
            assert report.null_is_documented(path), f"undocumented null at {path}"
        elif isinstance(v, float):
            n_numbers += 1
            assert math.isfinite(v), path
    assert n_numbers > 300
    # every run's metrics has every metric key
    keys = set(METRIC_KEYS) | {CHORD_PREFIX + k for k in CHORD_KEYS}
    for key, run in doc["runs"].items():
        if "metrics" in run:
            assert set(run["metrics"]) == keys, key
    rb = doc["studies"]["robustness"]
    assert set(rb["cases"]) == set(ROBUST_CASES)
    assert rb["all_stable"] == all(c["metrics"]["stable"] for c in rb["cases"].values())
    obs = doc["studies"]["observer"]["signals"]
    assert set(obs) == set(studies.OBSERVER_SIGNALS)
    tun = doc["studies"]["tuning"]
    assert set(tun["hc"]) == {str(h) for h in studies.HC_VALUES}
    assert {r["scenario"]["hp"] for r in tun["hp"].values()} == set(studies.HP_VALUES)
    assert tun["fc"]["100"]["scenario"]["dt_s"] == pytest.approx(0.01, abs=TOL["exact"])
    assert {t["id"] for t in doc["targets"]} >= {"robust_stable", "pid_settle_5x",
                                                 "table2_1kHz", "table2_100Hz"}


def test_quick_report_numbers_agree(quick_report):
    """The same figure in two places of the JSON, and the physics the report states."""
    _, out, _, _ = quick_report
    doc = json.loads((out / "report.json").read_text())
    st = doc["studies"]
    rows = st["pid_vs_mpc"]["rows"]
    assert set(rows) == set(PAPER_TABLE2)
    assert rows["MPC @ 1 kHz"] == doc["runs"]["mpc_1khz"]["metrics"]
    assert rows["PID"] == doc["runs"]["pid"]["metrics"]
    assert st["nominal_mpc"]["metrics"] == doc["runs"]["mpc_1khz"]["metrics"]
    nom = doc["runs"]["mpc_1khz"]["metrics"]["settle_0p02mm_ms"]
    for key, case in st["robustness"]["cases"].items():
        assert case["metrics"] == doc["runs"][key]["metrics"]
        s = case["metrics"]["settle_0p02mm_ms"]
        if s is not None and nom:
            assert case["settle_0p02_ratio_vs_nominal"] == pytest.approx(s / nom,
                                                                         rel=TOL["exact"])
    ma = st["model_accuracy"]
    assert ma["inertia_change_0_to_40deg_pct"] == pytest.approx(
        26.0, abs=TOL["inertia_change_pct"])
    small, big = ma["small_impulse"], ma["impulse"]
    assert small["derived"]["q_err_pct_max_late"] < TOL["small_pulse_q_pct"]
    assert small["errors"]["q_err_pct_final"] < TOL["small_pulse_q_pct"]
    # the 5 N m pulse's crank error: far above 0.1 % once the crank has travelled (the finding)
    assert big["errors"]["q_err_pct_final"] > 10 * TOL["small_pulse_q_pct"]
    assert big["derived"]["q_err_pct_at_40deg"] > 10 * TOL["small_pulse_q_pct"]
    md = (out / "report.md").read_text()
    assert f"{ma['inertia_change_0_to_40deg_pct']:+.1f} %" in md


def test_table2_printed_and_progress(quick_report):
    _, out, stdout, stderr = quick_report
    doc = json.loads((out / "report.json").read_text())
    table = doc["studies"]["pid_vs_mpc"]["table_markdown"]
    for label in PAPER_TABLE2:
        assert f"| {label} |" in table and f"| {label} (paper) |" in table
    assert table in (out / "report.md").read_text()
    assert table in stdout  # the command prints Table 2
    n = doc["n_tasks"] + len(report.STUDY_KEYS)
    assert f"{n}/{n}" in stderr and "[" + "#" * 30 + "]" in stderr  # the progress bar


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize("jobs", ["0", "-3", "x", "1.5"])
def test_bad_jobs_exit_2(jobs, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "--quick", "--out", str(tmp_path), "--jobs", jobs])
    assert exc.value.code == 2
    assert "--jobs" in capsys.readouterr().err


def test_unwritable_out_returns_1(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    rc = main(["reproduce", "--quick", "--out", str(blocker / "sub"), "--jobs", "1"])
    assert rc == 1
    assert "cannot write" in capsys.readouterr().err


def test_failing_job_is_named():
    def boom():
        raise ValueError("bad")

    with pytest.raises(RuntimeError, match="'a' failed"):
        run_jobs([("a", "A", boom, {})])


def test_failing_job_in_pool_is_named():
    from concurrent.futures import ThreadPoolExecutor

    def boom():
        raise ValueError("bad")

    with ThreadPoolExecutor(1) as ex, pytest.raises(RuntimeError, match="'boom_job'"):
        run_jobs([("boom_job", "A", boom, {})], ex)


# ------------------------------------------------------------------ helpers
def test_progress_bar_lines():
    buf = io.StringIO()  # not a terminal: one line per update
    bar = ProgressBar(4, stream=buf, width=8)
    for k in range(5):  # one update too many stays at 4/4
        bar.update(f"job {k}")
    bar.close("done")
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith("[##......]  1/4")
    assert lines[3].startswith("[########]  4/4")
    assert lines[4].startswith("[########]  4/4") and lines[-1] == "done"


def test_settle_time_closed_form():
    t = np.arange(6) * 0.1
    assert studies.settle_time_s(t, [5, 3, 0.5, 0.2, 0.1, 0.0], 1.0) == pytest.approx(0.2)
    assert studies.settle_time_s(t, [0.5, 0.5, 2, 0.5, 0.5, 0.5], 1.0) == pytest.approx(0.3)
    assert studies.settle_time_s(t, np.zeros(6), 1.0) == 0.0
    assert studies.settle_time_s(t, [0, 0, 0, 0, 0, 2], 1.0) is None
    assert studies.settle_time_s(t, [0, np.nan, 0, 0, 0, 0], 1.0) == pytest.approx(0.2)


def test_settle_ratio_and_null_rules():
    assert report.settle_ratio(300.0, 150.0) == 2.0
    assert report.settle_ratio(None, 150.0) is None and report.settle_ratio(10.0, None) is None
    assert report.settle_ratio(0.0, 0.0) == 1.0 and report.settle_ratio(5.0, 0.0) is None
    assert report.null_is_documented(("runs", "pid", "metrics", "settle_0p02mm_ms"))
    assert report.null_is_documented(("runs", "mpc_1khz", "scenario", "mpc", "q_max_rad"))
    assert not report.null_is_documented(("runs", "pid", "metrics", "stable"))
    assert not report.null_is_documented(())


def test_clean_json_maps_nonfinite_to_null():
    out = report.clean_json({"a": np.float64("nan"), "b": [np.inf, np.int64(3)],
                             "c": np.bool_(True), "d": np.array([1.5, -np.inf])})
    assert out == {"a": None, "b": [None, 3], "c": True, "d": [1.5, None]}
    json.dumps(out, allow_nan=False)


def test_q_error_pct_and_crossing():
    t = np.arange(101) * 1e-3
    q_nl = 0.1 * t
    q_lin = q_nl * 1.002  # 0.2 % relative error everywhere
    tk, trav, err = studies.q_error_pct(t, q_nl, q_lin)
    assert tk[0] == pytest.approx(studies.Q_ERR_T_MIN_S)
    assert np.allclose(err, 0.2, rtol=1e-9)
    assert np.allclose(trav, np.rad2deg(q_nl[t >= studies.Q_ERR_T_MIN_S]))
    d = studies.impulse_numbers(t, q_nl, q_lin)
    assert d["q_err_pct_at_10ms"] == pytest.approx(0.2, rel=1e-9)
    assert d["q_err_pct_max_late"] == pytest.approx(0.2, rel=1e-9)
    assert d["q_err_pct_at_40deg"] is None  # 0.1 rad/s for 0.1 s: 0.57 deg
    q_fast = np.deg2rad(810.0) * t  # 40 deg between 49 and 50 ms
    d = studies.impulse_numbers(t, q_fast, q_fast * (1 + 1e-3 * t / t[-1]))
    assert d["q_err_pct_at_40deg"] == pytest.approx(0.1 * 0.05 / 0.1, rel=1e-9)


def test_observer_started_at_the_true_state_stays_close():
    """Invariance: a prior equal to the true state (scale 1) leaves only the linearization
    error, far below the -1.3 start's initial error. Measured on u10_chord, whose map from the
    state is linear to 1e-8 here; u10_erls is not (its second-order term in the hub wind-up
    is about 1 % of its peak), and the observer's linear output map turns that into errors of
    the nodal states (docs/model.md)."""
    from flexmpc_ros.sim.studies import impulse_response

    res = impulse_response(PlantParams(), 5.0, 3e-3, 0.05, 0.0)
    exact = studies.observer_study(res.t_s, res.tau_nm, res.x_nonlinear, PlantParams(),
                                   x0_scale=1.0, vibration="u10_chord")
    flipped = studies.observer_study(res.t_s, res.tau_nm, res.x_nonlinear, PlantParams(),
                               vibration="u10_chord")
    for name in ("u1", "u12"):
        e = exact["signals"][name]
        assert e["err_pct_initial"] < TOL["observer_exact_start_pct"], name
        assert flipped["signals"][name]["err_pct_initial"] > 10 * e["err_pct_initial"], name
    with pytest.raises(ValueError, match="t0_s"):
        studies.observer_study(res.t_s, res.tau_nm, res.x_nonlinear, PlantParams(), t0_s=1.0)


def test_plan_has_every_case_once():
    tasks = studies.plan(quick=True)
    keys = [t.key for t in tasks]
    assert len(keys) == len(set(keys))
    assert {"impulse_5nm", "impulse_small", "mpc_1khz", "mpc_100hz", "pid"} <= set(keys)
    assert set(ROBUST_CASES) <= set(keys)
    costs = [t.cost for t in tasks]
    assert costs == sorted(costs, reverse=True)
    for t in tasks:
        if t.fn is studies.run_closed_loop:
            assert t.kwargs["scenario"].duration_s == studies.DURATION_S["quick"]


def test_json_mode_prints_only_the_document(tmp_path, monkeypatch, capsys):
    """--json: the report's JSON is the only thing on stdout; Table 2 goes to stderr.

    Runs in this process (--jobs 1) with the quick runs shortened further and the figures
    only counted, not drawn (drawing is checked on the full quick report above), to keep it
    cheap.
    """
    monkeypatch.setitem(studies.DURATION_S, "quick", 0.3)
    monkeypatch.setitem(studies.IMPULSE_DURATION_S, "quick", 0.3)
    drawn = []
    monkeypatch.setattr(report.figures, "plot_series",
                        lambda panels, path, **kw: drawn.append(path))
    monkeypatch.setattr(report.figures, "plot_runs", lambda series, path, **kw: drawn.append(path))
    rc = main(["reproduce", "--quick", "--out", str(tmp_path), "--jobs", "1", "--json"])
    assert rc == 0
    cap = capsys.readouterr()
    doc = json.loads(cap.out)
    assert doc == json.loads((tmp_path / "report.json").read_text())
    assert doc["runs"]["mpc_1khz"]["scenario"]["duration_s"] == 0.3
    assert "| MPC @ 1 kHz (paper) |" in cap.err
    assert sorted(p.name for p in drawn) == sorted(
        f for st in doc["studies"].values() for f in st["figures"])
    for path, v in _walk(doc):
        assert v is not None or report.null_is_documented(path), path
