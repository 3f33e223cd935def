"""Faults injected into one live realtime graph (flexmpc_ros.ros.inject): the controller killed
and restarted, the controller stopped for 200 ms, the observer killed and restarted, the plant
killed; and ``flexmpc run --inject``. Asserted on the recording and on /diagnostics."""
from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("rclpy")

from flexmpc_ros.recording import topics as T  # noqa: E402
from flexmpc_ros.recording.reader import read_run  # noqa: E402
from flexmpc_ros.ros import inject as I  # noqa: E402
from flexmpc_ros.ros import launcher as L  # noqa: E402
from flexmpc_ros.sim.closedloop import Scenario  # noqa: E402

pytestmark = pytest.mark.ros

TOL = {
    "watchdog_slack_periods": 3,   # periods after the watchdog time until zero torque
    "dtau_slack_nm": 1e-6,         # torque step at the resumption beyond dtau_max
    "recovery_max_s": 0.05,        # SIGCONT to command age <= 2 periods again (no backlog)
    "restart_recovery_max_s": 20.0,  # restart to control (python start, MPC build, discovery)
    "cpu_max_fraction": 0.5,       # of one core, with the plant dead
    "stop_min_missed": 150,        # of the 200 periods of a 200 ms SIGSTOP
    "garbage_min_refused": 30,     # of each kind, sent for 0.5 s (~1 per ms and kind)
    "garbage_max_zero_periods": 20,  # realtime jitter may trip the watchdog briefly
}
DT_S = 1e-3
WATCHDOG_S = 0.005     # the plant's default: five control periods
DTAU_MAX_NM = 1.0      # MPC move limit of the run (the default 5 N m equals tau_max)
FAULTS = [
    I.Fault("kill-controller", 0.5, 0.3),
    I.Fault("stop-controller-200ms", 4.0, 0.2),
    I.Fault("kill-observer", 4.8, 0.8),
    I.Fault("kill-plant", 9.3, 0.0),
]


def _by_case(reports):
    return {r["case"]: r for r in reports}


@pytest.fixture(scope="module")
def faulted(tmp_path_factory):
    """One realtime MPC run with every fault of FAULTS; the plant's kill ends it."""
    d = tmp_path_factory.mktemp("faults_live")
    sc = Scenario(controller="mpc", duration_s=10.0)
    sc = replace(sc, mpc=replace(sc.mpc_config(), dtau_max_nm=DTAU_MAX_NM))
    inj = I.FaultInjector(FAULTS, rt_priority=20, cpu_window_s=1.0)
    try:
        res = L.run_graph(sc, mode="realtime", bag=d / "run.mcap", on_started=inj,
                          rt_priority=20, log_dir=d / "logs")
        ended = f"plant finished: {res.plant_status.get('state')} {res.fault}"
    except L.LaunchError as exc:
        ended = str(exc)
    print("\nrun ended:", ended, [(e.case, e.error) for e in inj.events])
    assert "plant exited with status -9" in ended
    run = read_run(d / "run.mcap")
    reports = I.fault_report(run, inj, watchdog_s=WATCHDOG_S, dt_s=DT_S)
    print("\n" + I.format_report(reports))
    return inj, run, _by_case(reports)


def _events(inj):
    return {e.case: e for e in inj.events}


def _window(run, t0_ns, t1_ns):
    ap = run.joint(T.APPLIED_COMMAND)
    o = np.argsort(ap.stamp_ns)
    st, tau, age = ap.stamp_ns[o], ap.effort[o, 0], ap.position[o, 0]
    w = (st >= t0_ns) & (st < t1_ns)
    return st[w], tau[w], age[w]


def _rate_per_command(tau, age):
    """|torque step| / control periods between the measurements two successive applied
    commands answer (a command the plant never applied doubles a step of the applied torque)."""
    answered = np.arange(tau.size) - np.round(age / DT_S)
    ok = np.isfinite(answered)
    a, u = answered[ok], tau[ok]
    new = np.r_[True, np.diff(a) != 0]
    a, u = a[new], u[new]
    return np.abs(np.diff(u)) / np.maximum(np.diff(a), 1.0)


def _statuses(run, name, t0_ns, t1_ns):
    return [s for d in run.diagnostics if t0_ns <= d.log_time_ns <= t1_ns
            for s in d.statuses if s["name"].split("/")[-1].split(":")[0] == name]


def test_every_fault_ran(faulted):
    inj, run, rep = faulted
    assert [e.case for e in inj.events] == [f.case for f in FAULTS]
    assert all(e.error is None for e in inj.events), [e.error for e in inj.events]
    assert not run.truncated and run.diagnostics


def test_killed_controller_gives_zero_torque_then_resumes_within_dtau(faulted):
    inj, run, rep = faulted
    ev, r = _events(inj)["kill-controller"], rep["kill-controller"]
    st, tau, age = _window(run, ev.t_fault_ns, ev.t_end_ns)
    # down 0.3 s: the watchdog trips within its time and holds zero torque to the restart
    stale = np.flatnonzero(~(age <= WATCHDOG_S + 1e-12))
    assert stale.size > 250
    assert np.all(tau[stale] == 0.0)
    assert stale[0] <= WATCHDOG_S / DT_S + TOL["watchdog_slack_periods"]
    assert np.all(tau[stale[0]:] == 0.0)
    # the plant's ERROR status names the watchdog
    back_ns = ev.t_end_ns + int(r["recovery_s"] * 1e9)
    plant = _statuses(run, "plant", ev.t_fault_ns, back_ns)
    assert any(s["level"] == I.ERROR and "watchdog" in s["message"] for s in plant), plant
    # the restarted controller (same params) takes over again, its first steps rate limited
    assert r["recovery_s"] is not None and r["recovery_s"] < TOL["restart_recovery_max_s"]
    assert r["max_dtau_after_recovery_nm"] <= DTAU_MAX_NM + TOL["dtau_slack_nm"], r
    nxt = _events(inj)["stop-controller-200ms"].t_fault_ns
    _st, tau2, age2 = _window(run, ev.t_end_ns + int(r["recovery_s"] * 1e9), nxt)
    assert np.mean(age2 <= 2 * DT_S + 1e-12) > 0.9 and np.any(tau2 != 0.0)
    assert np.all(_rate_per_command(tau2, age2) <= DTAU_MAX_NM + TOL["dtau_slack_nm"])
    assert r["max_dtau_after_recovery_nm"] <= DTAU_MAX_NM + TOL["dtau_slack_nm"], r
    ctrl = _statuses(run, "controller", ev.t_ready_ns, nxt)
    assert ctrl and int(ctrl[-1]["values"]["commands"]) > 0


def test_stopped_controller_counted_watchdog_and_no_backlog(faulted):
    inj, run, rep = faulted
    ev, r = _events(inj)["stop-controller-200ms"], rep["stop-controller-200ms"]
    st, tau, age = _window(run, ev.t_fault_ns, ev.t_end_ns)
    stale = ~(age <= WATCHDOG_S + 1e-12)
    assert stale.sum() >= TOL["stop_min_missed"] - WATCHDOG_S / DT_S
    assert np.all(tau[stale] == 0.0)
    assert r["max_command_age_s"] >= 0.15
    # after SIGCONT: commands on time again within 50 ms, no queue of old answers
    assert r["recovery_s"] is not None and r["recovery_s"] <= TOL["recovery_max_s"], r
    # the plant counted the periods without a valid command and reported ERROR meanwhile
    before = _statuses(run, "plant", 0, ev.t_fault_ns)
    after = _statuses(run, "plant", ev.t_fault_ns, ev.t_end_ns + 300_000_000)
    n0 = int(before[-1]["values"]["watchdog_periods"])
    n1 = int(after[-1]["values"]["watchdog_periods"])
    assert n1 - n0 >= TOL["stop_min_missed"] - WATCHDOG_S / DT_S, (n0, n1)
    assert int(after[-1]["values"]["not_on_time_periods"]) > int(
        before[-1]["values"]["not_on_time_periods"])
    assert any(s["level"] == I.ERROR and "watchdog" in s["message"] for s in after)


def test_killed_observer_stale_estimates_then_recovery(faulted):
    inj, run, rep = faulted
    ev, r = _events(inj)["kill-observer"], rep["kill-observer"]
    st, tau, age = _window(run, ev.t_fault_ns, ev.t_end_ns)
    stale = np.flatnonzero(~(age <= WATCHDOG_S + 1e-12))
    # no estimates, no commands: the plant's watchdog holds zero torque
    assert stale.size > 700 and np.all(tau[stale[0]:] == 0.0)
    ctrl = _statuses(run, "controller", ev.t_fault_ns, ev.t_end_ns + 100_000_000)
    assert any(s["level"] == I.WARN and "stale input" in s["message"]
               and T.STATE_ESTIMATE in s["message"] for s in ctrl), ctrl
    assert r["recovery_s"] is not None and r["recovery_s"] < TOL["restart_recovery_max_s"]
    nxt = _events(inj)["kill-plant"].t_fault_ns
    _st, tau2, age2 = _window(run, ev.t_end_ns + int(r["recovery_s"] * 1e9), nxt)
    assert np.mean(age2 <= 2 * DT_S + 1e-12) > 0.9 and np.any(tau2 != 0.0)
    # the controller's own moves stay within dtau_max; the applied torque's step at the
    # resumption (from the watchdog's zero) is not bounded by it: the controller, alive all
    # along, continues from the last torque it sent (reported, not asserted)
    assert np.all(_rate_per_command(tau2, age2) <= DTAU_MAX_NM + TOL["dtau_slack_nm"])


def test_killed_plant_stale_inputs_reported_without_busy_loops(faulted):
    inj, run, rep = faulted
    ev = _events(inj)["kill-plant"]
    assert set(ev.cpu_fraction) == {"observer", "controller", "recorder"}
    for name in ("observer", "controller"):
        assert ev.cpu_fraction[name] < TOL["cpu_max_fraction"], ev.cpu_fraction
        st = ev.statuses[name]
        assert st["level"] == I.WARN and "stale input" in st["message"], st
    assert "measurement" in ev.statuses["observer"]["message"]
    assert T.STATE_ESTIMATE in ev.statuses["controller"]["message"]


def test_parse_inject_and_fault_validation():
    f = I.parse_inject("kill-controller@1.5", 4.0)
    assert (f.case, f.at_s) == ("kill-controller", 1.5)
    assert I.parse_inject("stop-controller-200ms", 4.0) == I.Fault(
        "stop-controller-200ms", 1.0, 0.2)
    for bad, msg in (("explode@1", "CASE one of"), ("kill-observer@x", "expected a time"),
                     ("kill-observer@9", r"in \[0, 4\) s"), ("kill-plant@1", "CASE one of")):
        with pytest.raises(ValueError, match=msg):
            I.parse_inject(bad, 4.0)
    with pytest.raises(ValueError, match="at_s"):
        I.Fault("kill-observer", float("nan"))


def test_cli_inject_garbage_commands_prints_the_figures(tmp_path):
    cli = subprocess.run(
        [sys.executable, "-m", "flexmpc_ros.cli", "run", "--mode", "realtime", "--duration",
         "1.5", "--inject", "garbage-commands@0.5", "--bag", str(tmp_path / "g.mcap")],
        capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0, cli.stderr
    out = cli.stdout
    assert "fault garbage-commands at 0.5" in out
    counts = {ln.split(":")[0].strip(): ln.split(":")[1].strip() for ln in out.splitlines()
              if ln.strip().startswith("plant refused_")}
    for reason in ("non_finite", "wrong_size", "wrong_name", "malformed"):
        assert int(counts[f"plant refused_{reason}"]) >= TOL["garbage_min_refused"], out
    # the controller's commands were still applied beside the garbage: (almost) no zero torque
    fig = {ln.split(":")[0].strip(): ln.split(":")[1].strip() for ln in out.splitlines()
           if ln.startswith("  ") and ":" in ln}
    assert int(fig["garbage_sent"]) >= 4 * TOL["garbage_min_refused"]
    assert int(fig["zero_torque_periods"]) <= TOL["garbage_max_zero_periods"], out
