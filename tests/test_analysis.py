"""Analysis of recordings: metrics, realtime figures, labels, plots, `flexmpc inspect/compare`."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from flexmpc_ros.analysis.plots import plot_runs, plot_series
from flexmpc_ros.analysis.runs import (
    NoDataError,
    realtime_metrics,
    reference_step,
    response_series,
    run_label,
    run_metrics,
    run_summary,
)
from flexmpc_ros.cli import main
from flexmpc_ros.recording import messages, topics
from flexmpc_ros.recording.bag import BagWriter
from flexmpc_ros.recording.reader import read_run
from flexmpc_ros.sim.metrics import METRIC_KEYS, compute_metrics

TOL = {
    "rate_rel": 1e-9,  # message rates from exactly spaced stamps
    "fraction": 1e-12,  # on-time fraction from exact counts
}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
MS = 1_000_000  # ns


def _hand_made_response(n: int, dt_s: float, q_ref: float = 0.5):
    """An underdamped crank step with a decaying follower vibration and a torque pulse."""
    t = np.arange(n) * dt_s
    zeta, wn = 0.6, 25.0
    wd = wn * np.sqrt(1 - zeta**2)
    q = q_ref * (1 - np.exp(-zeta * wn * t) * (np.cos(wd * t)
                                                + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * t)))
    u10 = 3e-3 * np.exp(-4.0 * t) * np.sin(2 * np.pi * 12.0 * t)
    tau = np.clip(40.0 * (q_ref - q) - 2.0 * np.gradient(q, dt_s), -5.0, 5.0)
    return t, q, u10, tau


def write_inprocess_run(path: Path, *, n: int = 400, dt_s: float = 5e-3, metadata=None,
                        with_plant_state: bool = True) -> dict:
    t, q, u10, tau = _hand_made_response(n, dt_s)
    md = {"controller": "mpc", "fc_hz": 1.0 / dt_s, "mode": "inprocess", "hp": 55, "hc": 5,
          "step_rad": 0.5}
    md.update(metadata or {})
    with BagWriter(path) as bag:
        bag.add_run_metadata(md)
        bag.write(topics.REFERENCE, messages.joint_state(0, topics.COMMAND_NAMES, [0.5]), 0)
        for k in range(n):
            ns = int(round(t[k] * 1e9))
            bag.write(topics.MEASUREMENT,
                      messages.joint_state(ns, topics.MEASUREMENT_NAMES, [q[k], u10[k],
                                                                          0.5 * u10[k]]), ns)
            if with_plant_state:
                pos = np.zeros(len(topics.PLANT_STATE_NAMES))
                pos[0], pos[topics.PLANT_STATE_NAMES.index("u10_erls")] = q[k], u10[k]
                pos[topics.PLANT_STATE_NAMES.index("u10_chord")] = 0.5 * u10[k]
                eff = np.zeros(len(topics.PLANT_STATE_NAMES))
                eff[0] = tau[k]
                bag.write(topics.PLANT_STATE, messages.joint_state(ns, topics.PLANT_STATE_NAMES,
                                                                   pos, pos, eff), ns)
            bag.write(topics.TORQUE_COMMAND, messages.joint_state(ns, topics.COMMAND_NAMES,
                                                                  effort=[tau[k]]), ns)
            if k % 20 == 0:
                bag.write(topics.DIAGNOSTICS, messages.diagnostic_array(ns, [
                    {"name": "flexmpc/controller", "values": {"qp_iterations": 7}}]), ns)
    return {"t": t, "q": q, "u10": u10, "tau": tau, "metadata": md}


def write_realtime_run(path: Path, *, diag_values=None) -> dict:
    """200 plant ticks of 1 ms with known holes, a lost tick, late and slow commands.

    Written in the layout without the ``crank_command`` joint in plant_state: with an
    ``/flexmpc/applied_command`` topic of its own, which the reader also takes."""
    old_names = topics.PLANT_STATE_NAMES[:-1]
    n, t0 = 200, 10**9
    t, q, u10, tau = _hand_made_response(n, 1e-3)
    drop_all, drop_meas, drop_ps = {100}, {10, 20, 30}, {40}
    ages = np.full(n, 1e-3) + 0.2e-3 * np.sin(np.arange(n))  # jitter below half a tick
    ages[:2] = np.nan  # start-up: no command applied yet
    ages[50:55] = 3e-3  # commands three ticks old
    latency_us = []
    with BagWriter(path) as bag:
        bag.add_topic(topics.APPLIED_COMMAND, topics.JOINT_STATE)
        bag.add_run_metadata({"controller": "mpc", "fc_hz": 1000.0, "mode": "realtime"})
        bag.write(topics.REFERENCE, messages.joint_state(t0, topics.COMMAND_NAMES, [0.5]), t0)
        for k in range(n):
            if k in drop_all:
                continue
            ns = t0 + k * MS
            if k not in drop_meas:
                y = [q[k], u10[k], 0.5 * u10[k]]
                bag.write(topics.MEASUREMENT, messages.joint_state(ns, topics.MEASUREMENT_NAMES,
                                                                   y), ns + 50_000)
                lat = 1500 if k in (60, 61) else 300  # [us]
                latency_us.append(lat)
                bag.write(topics.TORQUE_COMMAND, messages.joint_state(ns, topics.COMMAND_NAMES,
                                                                      effort=[tau[k]]),
                          ns + lat * 1000)
            if k not in drop_ps:
                pos = np.zeros(len(old_names))
                pos[0], pos[old_names.index("u10_local")] = q[k], u10[k]
                eff = np.zeros(len(old_names))
                eff[0] = tau[k]
                bag.write(topics.PLANT_STATE, messages.joint_state(ns, old_names, pos, (), eff),
                          ns + 60_000)
            bag.write(topics.APPLIED_COMMAND,
                      messages.joint_state(ns, topics.COMMAND_NAMES, [ages[k]],
                                           effort=[tau[k]]), ns + 70_000)
        for name, values in (diag_values or {}).items():
            bag.write(topics.DIAGNOSTICS, messages.diagnostic_array(t0 + n * MS, [
                {"name": name, "values": values}]), t0 + n * MS)
    return {"latency_us": np.array(latency_us, float)}


# ---------------------------------------------------------------------------------------------
# metrics
# ---------------------------------------------------------------------------------------------
def test_run_metrics_equal_compute_metrics_on_the_recorded_arrays(tmp_path):
    p = tmp_path / "run.mcap"
    ref = write_inprocess_run(p)
    run = read_run(p)
    m = run_metrics(run)
    t_rec = np.round(ref["t"] * 1e9).astype(np.int64) / 1e9  # stamps are stored in ns
    direct = compute_metrics(t_rec, ref["q"], ref["u10"], ref["tau"], 0.5, 0.0)
    assert {k: m[k] for k in METRIC_KEYS} == direct
    assert m["metrics_source"] == "plant_state"
    assert (m["q_ref_rad"], m["t_step_s"], m["truncated"]) == (0.5, 0.0, False)
    assert (m["controller"], m["hp"], m["hc"]) == ("mpc", 55, 5)  # run parameters
    assert "on_time_fraction" not in m  # not a realtime run
    assert direct["overshoot_pct"] > 0 and direct["settle_1mm_ms"] is not None


def test_measurement_fallback_when_no_plant_state(tmp_path):
    p = tmp_path / "meas.mcap"
    ref = write_inprocess_run(p, with_plant_state=False)
    s = response_series(read_run(p))
    assert s["source"] == "measurement"
    np.testing.assert_array_equal(s["q_rad"], ref["q"])
    np.testing.assert_array_equal(s["tau_nm"], ref["tau"])  # commands at the same stamps


def test_realtime_figures_from_known_counts(tmp_path):
    p = tmp_path / "rt.mcap"
    built = write_realtime_run(p, diag_values={"flexmpc/recorder": {"messages_lost": 2}})
    m = run_metrics(read_run(p))
    # 199 ticks recorded, 2 start-up ticks excluded, 5 with 3-tick-old commands
    assert m["ticks_counted"] == 197 and m["startup_ticks_without_command"] == 2
    assert abs(m["on_time_fraction"] - 192 / 197) <= TOL["fraction"]
    assert m["latency_median_us"] == pytest.approx(np.median(built["latency_us"]), abs=1e-9)
    assert m["latency_p99_us"] == pytest.approx(np.percentile(built["latency_us"], 99), abs=1e-9)
    assert m["latency_max_us"] == pytest.approx(1500.0, abs=1e-9)
    assert (m["late_commands"], m["late_commands_source"]) == (2, "recorder_latency")
    # 3 measurements and 1 plant_state missing while their tick was recorded elsewhere
    assert (m["messages_lost_holes"], m["messages_lost_reported"]) == (4, 2)
    assert m["messages_lost"] == 4
    assert m["plant_tick_gaps"] == 1  # tick 100 missing on every topic
    assert m["plant_tick_s"] == pytest.approx(1e-3, abs=1e-12)


def test_realtime_on_time_at_a_control_period_of_ten_ticks(tmp_path):
    """At 100 Hz a command is in force from the control instant after its measurement's for a
    whole period: ages of 10 to 19 ms are on time, a period whose command came one period late
    (20 to 29 ms) is not."""
    p = tmp_path / "rt100.mcap"
    n, t0 = 100, 10**9
    ages = 1e-3 * (10 + np.arange(n) % 10) + 0.2e-3 * np.sin(np.arange(n))
    ages[:10] = np.nan                                   # start-up: no command applied yet
    ages[40:50] += 10e-3                                 # that period's command came late
    with BagWriter(p) as bag:
        bag.add_topic(topics.APPLIED_COMMAND, topics.JOINT_STATE)
        bag.add_run_metadata({"controller": "mpc", "fc_hz": 100.0, "mode": "realtime"})
        for k in range(n):
            ns = t0 + k * MS
            bag.write(topics.APPLIED_COMMAND, messages.joint_state(
                ns, topics.COMMAND_NAMES, [ages[k]], effort=[0.0]), ns + 70_000)
            if k % 10 == 0:
                bag.write(topics.TORQUE_COMMAND, messages.joint_state(
                    ns, topics.COMMAND_NAMES, effort=[0.0]),
                    ns + {20: 5 * MS, 30: 12 * MS}.get(k, 3 * MS // 10))   # 12 ms: too late
    m = realtime_metrics(read_run(p))
    assert m["control_period_s"] == pytest.approx(0.01) and m["plant_tick_s"] == pytest.approx(1e-3)
    assert m["ticks_counted"] == 90 and m["startup_ticks_without_command"] == 10
    assert abs(m["on_time_fraction"] - 80 / 90) <= TOL["fraction"]
    assert (m["late_commands"], m["late_commands_source"]) == (1, "recorder_latency")


def test_realtime_late_commands_prefer_plant_diagnostics(tmp_path):
    p = tmp_path / "rt2.mcap"
    write_realtime_run(p, diag_values={"flexmpc/plant": {"late_commands": 7}})
    m = run_metrics(read_run(p))
    assert (m["late_commands"], m["late_commands_source"]) == (7, "plant_diagnostics")
    assert m["messages_lost_reported"] is None and m["messages_lost"] == 4


def test_reference_step_time_and_fallbacks(tmp_path):
    p = tmp_path / "ref.mcap"
    with BagWriter(p) as bag:
        for ns, v in ((0, 0.0), (100 * MS, 0.3), (200 * MS, 0.3)):
            bag.write(topics.REFERENCE, messages.joint_state(ns, topics.COMMAND_NAMES, [v]), ns)
    assert reference_step(read_run(p)) == (0.3, 0.1)
    p2 = tmp_path / "md.mcap"
    with BagWriter(p2) as bag:
        bag.add_run_metadata({"step_rad": 0.25, "t_step_s": 0.05})
    assert reference_step(read_run(p2)) == (0.25, 0.05)
    p3 = tmp_path / "none.mcap"
    with BagWriter(p3) as bag:
        bag.write(topics.CLOCK, messages.clock(0), 0)
    with pytest.raises(NoDataError, match="step_rad"):
        reference_step(read_run(p3))
    with pytest.raises(NoDataError, match="at least 2 samples"):
        run_metrics(read_run(p3))


def test_labels_from_metadata(tmp_path):
    cases = [
        ({"controller": "mpc", "fc_hz": 1000.0}, "MPC @ 1 kHz"),
        ({"controller": "mpc", "dt_s": 0.01}, "MPC @ 100 Hz"),
        ({"controller": "pid"}, "PID"),
        ({"controller": "mpc", "fc_hz": 1000, "perturb": {"torque_gain": 1.3, "L1": 0.8}},
         "MPC @ 1 kHz [L1=0.8 torque_gain=1.3]"),
        ({}, "plain"),
    ]
    for md, expected in cases:
        p = tmp_path / "plain.mcap"
        with BagWriter(p) as bag:
            if md:
                bag.add_run_metadata(md)
        assert run_label(read_run(p)) == expected


def test_summary_counts_rates_and_diagnostics(tmp_path):
    p = tmp_path / "s.mcap"
    write_inprocess_run(p, n=401, dt_s=5e-3)
    s = run_summary(read_run(p))
    meas = s["topics"][topics.MEASUREMENT]
    assert meas["count"] == 401 and meas["type"] == topics.JOINT_STATE
    assert abs(meas["rate_hz"] - 200.0) <= TOL["rate_rel"] * 200.0
    assert meas["qos"] == {"reliability": "reliable", "durability": "volatile",
                           "history": "keep_last", "depth": 10}
    assert s["topics"][topics.REFERENCE]["qos"]["durability"] == "transient_local"
    assert s["duration_s"] == pytest.approx(2.0, abs=1e-12)
    assert s["diagnostics"]["flexmpc/controller"]["last_values"] == {"qp_iterations": "7"}
    assert s["message_count"] == 1 + 3 * 401 + 21


# ---------------------------------------------------------------------------------------------
# plots
# ---------------------------------------------------------------------------------------------
def test_plots_write_png_and_check_input(tmp_path):
    t, q, u10, tau = _hand_made_response(300, 5e-3)
    out = plot_runs([("a", t, q, u10, tau), ("b", t[:200], q[:200], -u10[:200], tau[:200])],
                    tmp_path / "runs.png", "two runs", q_ref_rad=0.5, zoom_u10_mm=0.1)
    assert out.read_bytes()[:8] == PNG_MAGIC
    with pytest.raises(ValueError, match="samples"):
        plot_runs([("a", t, q[:-1], u10, tau)], tmp_path / "x.png")
    with pytest.raises(ValueError, match=".png"):
        plot_runs([("a", t, q, u10, tau)], tmp_path / "x.jpg")
    with pytest.raises(ValueError, match="at least one"):
        plot_runs([], tmp_path / "x.png")
    gen = plot_series(
        [{"ylabel": "|u10| [m]", "lines": [("u10", t, u10)], "hlines": [(2e-5, "0.02 mm")],
          "logy": True},
         {"ylabel": "q", "lines": [{"label": "q", "x": t, "y": q, "style": "--"}]}],
        tmp_path / "series.png", "generic")
    assert gen.read_bytes()[:8] == PNG_MAGIC
    assert not (tmp_path / "x.png").exists()


# ---------------------------------------------------------------------------------------------
# command line
# ---------------------------------------------------------------------------------------------
def _run_cli(argv, capsys):
    rc = main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


def test_inspect_json_and_plot(tmp_path, capsys):
    p = tmp_path / "mpc.mcap"
    write_inprocess_run(p)
    png = tmp_path / "inspect.png"
    rc, out, err = _run_cli(["inspect", str(p), "--json", "--plot", str(png)], capsys)
    assert rc == 0
    obj = json.loads(out)  # exactly one JSON object and nothing else
    assert obj["metrics_error"] is None
    expected = run_metrics(read_run(p))
    assert {k: obj["metrics"][k] for k in METRIC_KEYS} == {k: expected[k] for k in METRIC_KEYS}
    assert obj["summary"]["topics"][topics.PLANT_STATE]["count"] == 400
    assert png.read_bytes()[:8] == PNG_MAGIC
    rc, out, _ = _run_cli(["inspect", str(p)], capsys)
    assert rc == 0 and "settle_0p02mm_ms" in out and topics.MEASUREMENT in out


def test_compare_table_json_and_plot(tmp_path, capsys):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    write_inprocess_run(a, dt_s=1e-3, n=600)
    write_inprocess_run(b, dt_s=1e-2, n=300)
    rc, out, _ = _run_cli(["compare", str(a), str(b)], capsys)
    assert rc == 0
    assert "| MPC @ 1 kHz |" in out and "| MPC @ 1 kHz (paper) | 119 |" in out
    assert "| MPC @ 100 Hz (paper) | 140 |" in out
    png = tmp_path / "cmp.png"
    rc, out, _ = _run_cli(["compare", str(a), str(b), "--json", "--plot", str(png),
                           "--labels", "fast", "slow"], capsys)
    assert rc == 0
    obj = json.loads(out)
    assert [r["label"] for r in obj["runs"]] == ["fast", "slow"]
    assert obj["runs"][1]["metrics"]["fc_hz"] == pytest.approx(100.0)
    assert png.read_bytes()[:8] == PNG_MAGIC


def test_cli_errors_and_truncated_input(tmp_path, capsys):
    rc, out, err = _run_cli(["inspect", str(tmp_path / "missing.mcap")], capsys)
    assert rc == 2 and out == "" and len(err.strip().splitlines()) == 1
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"garbage" * 10)
    rc, out, err = _run_cli(["inspect", str(bad), "--json"], capsys)
    assert rc == 1 and out == "" and "not an MCAP" in err
    p = tmp_path / "ok.mcap"
    write_inprocess_run(p)
    rc, _, err = _run_cli(["compare", str(p), str(p), "--labels", "one"], capsys)
    assert rc == 2 and "one label per file" in err
    rc, _, err = _run_cli(["inspect", str(p), "--plot", str(tmp_path / "x.svg")], capsys)
    assert rc == 2
    # a file cut short is still inspected, with a warning
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) - 100])
    rc, out, err = _run_cli(["inspect", str(cut), "--json"], capsys)
    assert rc == 0 and "truncated" in err
    assert json.loads(out)["summary"]["truncated"] is True
    # a recording without the series: compare prints what it can and fails
    empty = tmp_path / "empty.mcap"
    with BagWriter(empty) as bag:
        bag.write(topics.CLOCK, messages.clock(0), 0)
    rc, out, err = _run_cli(["compare", str(p), str(empty), "--json"], capsys)
    assert rc == 1
    obj = json.loads(out)
    assert obj["runs"][1]["metrics"] is None and "at least 2 samples" in obj["runs"][1][
        "metrics_error"]
