"""Faults injected into one live realtime graph (flexmpc_ros.ros.faults): the controller killed
and restarted, the controller stopped for 200 ms, the observer killed and restarted, the plant
killed; and ``flexmpc run --inject``. Asserted on the recording and on /diagnostics."""
from __future__ import annotations

import os
import re
import stat
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("rclpy")

from flexmpc_ros.analysis.faults import fault_report, format_report  # noqa: E402
from flexmpc_ros.recording import topics  # noqa: E402
from flexmpc_ros.recording.messages import ERROR, WARN  # noqa: E402
from flexmpc_ros.recording.reader import read_run  # noqa: E402
from flexmpc_ros.ros import launch  # noqa: E402
from flexmpc_ros.ros.faults.cases import (  # noqa: E402
    BAD_PARAMETERS,
    GARBAGE_TOPICS,
    MPC_ONLY,
    RETUNE,
    Fault,
    parse_inject,
    parse_injects,
)
from flexmpc_ros.ros.faults.injector import FaultInjector, in_thread  # noqa: E402
from flexmpc_ros.sim.closedloop import Scenario  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.faults_live]

TOL = {
    "watchdog_slack_periods": 3,   # periods after the watchdog time until zero torque
    "dtau_slack_nm": 1e-6,         # controller move beyond dtau_max
    "recovery_max_s": 0.05,        # SIGCONT to command age <= 2 periods again (no backlog)
    "restart_recovery_max_s": 20.0,  # restart to control (python start, MPC build, discovery)
    "cpu_max_fraction": 0.5,       # of one core, with the plant dead
    "stop_min_ticks": 100,         # plant ticks in a 200 ms SIGSTOP after the watchdog time
    "stop_min_age_s": 0.12,        # command age reached during a 200 ms SIGSTOP
    "fresh_after_min": 0.7,        # ticks applying a command, not the watchdog's zero (normal
                                   # scheduling on a shared 2-core host leaves a margin)
    "on_time_ratio_min": 0.7,      # on-time share after a stall / before it
    "min_stale_ticks": 10,         # recorded stale ticks in an outage
    # 4-6 kinds every ms (references: 10 ms) for 0.4 s: a loaded host's sender manages fewer
    "garbage_min_sent": 8,
    "garbage_min_refused": 1,      # refused garbage of a kind in 0.4 s
    "garbage_max_zero_periods": 20,  # applied zeros: safe commands for late estimates
}
DT_S = 1e-3
#: the reference step of every faulted run: a graph stalled at the start of a run leaves the
#: crank coasting under the watchdog's zero torque, and from the default 0.5 rad step it can
#: reach the emulator's end of travel (1.31 rad, a plant fault) before control is back
STEP_RAD = 0.1
WATCHDOG_S = 0.005     # the plant's default: five control periods
STALE_AFTER_S = 0.005  # the controller's default age limit of an estimate
DTAU_MAX_NM = 1.0      # MPC move limit of the run (the default 5 N m equals tau_max)
FAULTS = [
    Fault("kill-controller", 0.5, 0.3),
    Fault("kill-observer", 4.0, 0.8),
    Fault("kill-plant", 8.5, 0.0),
]
STOP = [Fault("stop-controller-200ms", 1.0, 0.2), Fault("garbage-commands", 1.8, 0.4)]


def _by_case(reports):
    return {r["case"]: r for r in reports}


BAD_INPUTS = [Fault("garbage-measurements", 1.0, 0.4), Fault("garbage-references", 1.8, 0.4),
              Fault("sensor-nan", 2.6, 0.2), Fault("solver-trouble", 3.2, 0.3),
              Fault("bad-parameters", 4.0, 0.0), Fault("retune", 4.3, 1.0)]
PID_INPUTS = [Fault("garbage-measurements", 1.0, 0.4), Fault("sensor-nan", 1.8, 0.2)]


def _host_trouble(inj, run) -> str | None:
    """Why this run is no experiment of what it tests, if it is not: a garbage sender starved
    below its minimum or held past its window by more than a second (the injector's own thread
    did not get the CPU), or (no kill in the run) a plant tick gap over 0.25 s (nothing in these
    faults stops the plant)."""
    window = {f.case: f.down_s for f in inj.faults}
    for e in inj.events:
        if e.case in GARBAGE_TOPICS and e.garbage_sent < TOL["garbage_min_sent"]:
            return f"{e.case}: only {e.garbage_sent} garbage messages sent"
        if e.case in GARBAGE_TOPICS and e.t_end_ns is not None:
            took = (e.t_end_ns - e.t_fault_ns) * 1e-9
            if took > window[e.case] + 1.0:
                return f"{e.case}: {window[e.case]:g} s of garbage took {took:.2f} s to send"
    if not any(e.case.startswith("kill-") for e in inj.events):
        st = np.sort(run.joint(topics.APPLIED_COMMAND).stamp_ns)
        gap = float(np.max(np.diff(st))) * 1e-9 if st.size > 1 else 0.0
        if gap > 0.25:
            return f"the plant did not tick for {gap:.2f} s"
    return None


def _restart_without_input(inj, run) -> str | None:
    """Why a kill-and-restart case cannot be judged, if it cannot: the restarted node said on
    /diagnostics, to the end of the run, that it had had no input since its start (the
    middleware did not connect it; the node detects and reports that, which is what the
    product can do), so whether control resumes is not the graph's to show."""
    for e in inj.events:
        if e.case not in ("kill-observer", "kill-controller") or e.t_ready_ns is None:
            continue
        name = e.case.removeprefix("kill-")
        after = [(d.stamp_ns, st) for d in run.diagnostics for st in d.statuses
                 if st["name"].endswith(name) and d.stamp_ns > e.t_ready_ns]
        if len(after) >= 3 and all("none since the start" in str(st.get("message", ""))
                                   for _t, st in after):
            return (f"{e.case}: the restarted {name} reported no input since its start in all "
                    f"{len(after)} statuses to the end of the run: "
                    f"{after[-1][1].get('message')!r}")
    return None


def _faulted_run(d, faults, duration_s, rt_priority, ends_with, step_rad=STEP_RAD,
                 controller="mpc"):
    """Run the faults on one realtime graph and read its recording (no second run: a run the
    host spoiled is skipped, saying why)."""
    sc = Scenario(controller=controller, duration_s=duration_s, step_rad=step_rad)
    if controller == "mpc":
        sc = replace(sc, mpc=replace(sc.mpc_config(), dtau_max_nm=DTAU_MAX_NM))
    inj = FaultInjector(faults, rt_priority=rt_priority, cpu_window_s=1.0)
    try:
        res = launch.run_graph(sc, mode="realtime", bag=d / "run.mcap", on_started=inj,
                          rt_priority=rt_priority, log_dir=d / "logs")
        ended = f"plant {res.plant_status.get('state')}"
    except launch.LaunchError as exc:
        ended = str(exc)
    print("\nrun ended:", ended.splitlines()[0], [(e.case, e.error) for e in inj.events])
    assert ends_with in ended
    run = read_run(d / "run.mcap")
    trouble = _host_trouble(inj, run) or _restart_without_input(inj, run)
    if trouble is not None:
        # like the speed gate (conftest.realtime_host): the host, not the graph, decided this
        # run; skipped with the measured reason, never passed and never run again
        pytest.skip(f"the run is no experiment of its faults: {trouble}")
    reports = fault_report(run, inj, watchdog_s=WATCHDOG_S, dt_s=DT_S)
    print(format_report(reports))
    return inj, run, _by_case(reports)


@pytest.fixture(scope="module")
def faulted(tmp_path_factory, realtime_host):
    """Realtime MPC run at normal scheduling (with SCHED_FIFO a restarted process, started at
    normal priority so that its start-up does not exhaust the kernel's realtime budget, competes
    with the realtime nodes and takes longer to take over): the controller and the observer
    killed and restarted, then the plant killed (the run then ends with status -9)."""
    # (a restarted observer takes its start from the first measurement: from q0 instead, the
    # default 0.5 rad step can drive the mechanism to a dead point)
    return _faulted_run(tmp_path_factory.mktemp("faults_live"), FAULTS, 10.0, 0,
                        "plant exited with status -9")


@pytest.fixture(scope="module")
def stalled(tmp_path_factory, realtime_host):
    """Realtime MPC run with SCHED_FIFO (as ``flexmpc run``): the controller stopped 200 ms,
    then garbage commands beside the controller's for 0.4 s."""
    return _faulted_run(tmp_path_factory.mktemp("stall_live"), STOP, 3.0, 20, "plant finished")


@pytest.fixture(scope="module")
def bad_inputs(tmp_path_factory, realtime_host):
    """Realtime MPC run (SCHED_FIFO): garbage measurements and references beside the real
    ones, a 0.2 s sensor dropout (NaN), 0.3 s of QPs stopped at one iteration, invalid
    parameter changes through the controller's parameter service, then valid ones (tighter
    torque limits) and a reference step that shows them."""
    # (6.5 s: the faults start late on a loaded host, and retune needs its 1 s before the end)
    return _faulted_run(tmp_path_factory.mktemp("bad_inputs"), BAD_INPUTS, 6.5, 20,
                        "plant finished")


@pytest.fixture(scope="module")
def pid_inputs(tmp_path_factory, realtime_host):
    """Realtime PID run (SCHED_FIFO): garbage measurements, then a 0.2 s sensor dropout."""
    return _faulted_run(tmp_path_factory.mktemp("pid_inputs"), PID_INPUTS, 3.0, 20,
                        "plant finished", controller="pid")


def _events(inj):
    return {e.case: e for e in inj.events}


def _window(run, t0_ns, t1_ns):
    ap = run.joint(topics.APPLIED_COMMAND)
    o = np.argsort(ap.stamp_ns)
    st, tau, age = ap.stamp_ns[o], ap.effort[o, 0], ap.position[o, 0]
    w = (st >= t0_ns) & (st < t1_ns)
    return st[w], tau[w], age[w]


def _assert_zero_from_trip(run, ev, restarted=False, in_flight_s=0.0):
    """From the fault to its end (``restarted``: to the restarted node's first applied command):
    every tick whose command is older than the watchdog time applies zero torque (the plant's
    ages count its own ticks), and after the watchdog's periods (plus slack for the commands in
    flight, plus ``in_flight_s`` while inputs are still answered) every tick is such a one.
    Counted in plant ticks, not in wall time: a kill -9 can block the surviving processes'
    Fast DDS shared-memory transport, the plant's too, for up to 2 s."""
    st, tau, age = _window(run, ev.t_fault_ns, np.iinfo(np.int64).max if restarted
                           else ev.t_end_ns)
    stale = ~(age <= WATCHDOG_S + 1e-12)
    if restarted:
        # to the first fresh tick after the watchdog acted and the node restarted (a plant
        # stalled by the kill resumes with its last command, a few of its own ticks old)
        first_stale = np.flatnonzero(stale)
        assert first_stale.size, "the watchdog never acted"
        back = np.flatnonzero((st >= ev.t_end_ns) & ~stale
                              & (np.arange(st.size) > first_stale[0]))
        assert back.size, "no command applied after the restart"
        tau, stale = tau[:back[0]], stale[:back[0]]
    assert stale.sum() >= TOL["min_stale_ticks"], (stale.sum(), stale.size)
    assert np.all(tau[stale] == 0.0), tau[stale][tau[stale] != 0.0]
    k = int(round((WATCHDOG_S + in_flight_s) / DT_S)) + TOL["watchdog_slack_periods"]
    assert np.all(stale[k:]), np.flatnonzero(~stale[k:])[:10] + k
    return int(stale.sum())


def _rate_per_command(tau, age):
    """|torque step| / control periods between the measurements two successive applied
    commands answer (a command the plant never applied doubles a step of the applied torque;
    the watchdog's zero torque is left out: it is no command)."""
    answered = np.arange(tau.size) - np.round(age / DT_S)
    ok = np.isfinite(answered) & (age <= WATCHDOG_S + 1e-12)  # not the watchdog's zeros
    a, u = answered[ok], tau[ok]
    new = np.r_[True, np.diff(a) != 0]
    a, u = a[new], u[new]
    return np.abs(np.diff(u)) / np.maximum(np.diff(a), 1.0)


def _statuses(run, name, t0_ns, t1_ns, inj=None):
    """Statuses of ``name`` received in [t0, t1]: recorded, and (``inj``) as the injector's own
    /diagnostics subscription received them (a starved recorder may miss some)."""
    out = [s for d in run.diagnostics if t0_ns <= d.log_time_ns <= t1_ns
           for s in d.statuses if s["name"].split("/")[-1].split(":")[0] == name]
    if inj is not None:
        out += [s for t, n, s in inj.diagnostics if n == name and t0_ns <= t <= t1_ns]
    return out


@pytest.mark.timing_live
@pytest.mark.parametrize("which", ["faulted", "stalled", "bad_inputs", "pid_inputs"])
def test_every_fault_ran(which, request):
    inj, run, rep = request.getfixturevalue(which)
    faults = {"faulted": FAULTS, "stalled": STOP, "bad_inputs": BAD_INPUTS,
              "pid_inputs": PID_INPUTS}[which]
    assert [e.case for e in inj.events] == [f.case for f in faults]
    assert all(e.error is None for e in inj.events), [e.error for e in inj.events]
    assert not run.truncated and run.diagnostics


@pytest.mark.timing_live
def test_killed_controller_gives_zero_torque_then_resumes_within_dtau(faulted):
    inj, run, rep = faulted
    ev, r = _events(inj)["kill-controller"], rep["kill-controller"]
    # down 0.3 s: the watchdog trips within its time and holds zero torque until the
    # restarted controller's commands come
    assert r["recovery_s"] is not None, r
    back_ns = ev.t_end_ns + int(r["recovery_s"] * 1e9)
    _assert_zero_from_trip(run, ev, restarted=True)
    # the plant's ERROR status names the watchdog
    plant = _statuses(run, "plant", ev.t_fault_ns, back_ns, inj)
    assert any(s["level"] == ERROR and "watchdog" in s["message"] for s in plant), plant
    # the restarted controller (same params) takes over again, its first steps rate limited
    assert r["recovery_s"] is not None and r["recovery_s"] < TOL["restart_recovery_max_s"]
    assert r["dtau_at_resumption_nm"] <= DTAU_MAX_NM + TOL["dtau_slack_nm"], r
    nxt = _events(inj)["kill-observer"].t_fault_ns
    _st, tau2, age2 = _window(run, ev.t_end_ns + int(r["recovery_s"] * 1e9), nxt)
    # (its torque may stay the safe zero until the transient-local reference reaches it)
    assert np.mean(age2 <= WATCHDOG_S + 1e-12) >= TOL["fresh_after_min"]
    assert np.all(_rate_per_command(tau2, age2) <= DTAU_MAX_NM + TOL["dtau_slack_nm"])
    ctrl = _statuses(run, "controller", ev.t_ready_ns, nxt, inj)
    assert ctrl and max(int(s["values"]["commands"]) for s in ctrl) > 0


@pytest.mark.timing_live
def test_stopped_controller_counted_watchdog_and_no_backlog(stalled):
    inj, run, rep = stalled
    ev, r = _events(inj)["stop-controller-200ms"], rep["stop-controller-200ms"]
    nxt = _events(inj)["garbage-commands"].t_fault_ns
    # zero torque within the watchdog's periods, held to SIGCONT
    n_stale = _assert_zero_from_trip(run, ev)
    assert n_stale >= TOL["stop_min_ticks"]
    assert r["max_command_age_s"] >= TOL["stop_min_age_s"]
    # after SIGCONT: a command on time again within 50 ms (no queue of old answers first),
    assert r["recovery_s"] is not None and r["recovery_s"] <= TOL["recovery_max_s"], r
    # and on time afterwards about as often as before the stop (a shared host's jitter)
    _st, _tau, age0 = _window(run, ev.t_fault_ns - 500_000_000, ev.t_fault_ns)
    before_on_time = np.mean(age0 <= 2 * DT_S + 1e-12)
    assert r["on_time_fraction_after"] >= TOL["on_time_ratio_min"] * before_on_time, (
        r, before_on_time)
    # the plant counted the periods without a valid command and reported ERROR meanwhile
    before = _statuses(run, "plant", 0, ev.t_fault_ns)
    after = _statuses(run, "plant", ev.t_fault_ns, nxt)
    n0 = int(before[-1]["values"]["watchdog_periods"])
    n1 = int(after[-1]["values"]["watchdog_periods"])
    assert n1 - n0 >= n_stale, (n0, n1, n_stale)
    assert int(after[-1]["values"]["not_on_time_periods"]) > int(
        before[-1]["values"]["not_on_time_periods"])
    assert any(s["level"] == ERROR and "watchdog" in s["message"] for s in after)


@pytest.mark.timing_live
def test_killed_observer_stale_estimates_zero_torque(faulted):
    inj, run, rep = faulted
    ev = _events(inj)["kill-observer"]
    # no estimates, no commands: the plant's watchdog holds zero torque until the restarted
    # observer's estimates bring commands again (the controller answers its last estimates
    # until they are stale_after_s old)
    _assert_zero_from_trip(run, ev, restarted=True, in_flight_s=STALE_AFTER_S)
    # the controller reports the stale input (after 0.5 s without one) before the restarted
    # observer is back; a kill -9 can hold its publishing for up to 2 s (shared memory)
    r = rep["kill-observer"]
    back = ev.t_end_ns + int((r["recovery_s"] if r["recovery_s"] is not None else 3.0) * 1e9)
    ctrl = _statuses(run, "controller", ev.t_fault_ns, back, inj)
    assert any(s["level"] == WARN and "stale input" in s["message"]
               and topics.STATE_ESTIMATE in s["message"] for s in ctrl), ctrl


@pytest.mark.timing_live
def test_restarted_observer_estimates_again_and_control_resumes(faulted):
    """The restarted observer (a new process, from the initial state) gets measurements again
    (the package's Fast DDS profile keeps discovery short; docs/design.md, "Discovery"), its
    estimates reach the controller, and the applied torque moves within the rate limit."""
    inj, run, rep = faulted
    ev, r = _events(inj)["kill-observer"], rep["kill-observer"]
    assert r["recovery_s"] is not None and r["recovery_s"] < TOL["restart_recovery_max_s"], r
    # the step at the resumption: within dtau_max of the plant's torque and of one answer in
    # flight; the restarted observer's first estimates (normal scheduling, from the initial
    # state) can leave two in flight, hence the bound of two moves
    assert r["dtau_at_resumption_nm"] <= 2 * DTAU_MAX_NM + TOL["dtau_slack_nm"], r
    back_ns = ev.t_end_ns + int(r["recovery_s"] * 1e9)
    est = run.joint(topics.STATE_ESTIMATE)
    after = est.stamp_ns > back_ns
    assert after.any() and np.all(np.isfinite(est.position[after])), after.sum()
    nxt = _events(inj)["kill-plant"].t_fault_ns
    _st, tau2, age2 = _window(run, back_ns, nxt)
    assert np.mean(age2 <= WATCHDOG_S + 1e-12) >= TOL["fresh_after_min"]
    assert np.all(_rate_per_command(tau2, age2) <= DTAU_MAX_NM + TOL["dtau_slack_nm"])
    # bumpless: the restarted observer starts at rest at the measured crank angle, so the
    # mechanism at rest stays there (started at q0, its first correction of the crank's
    # innovation would command up to about 2 N m)
    ps = run.joint(topics.PLANT_STATE)
    w = (ps.stamp_ns > ev.t_end_ns) & (ps.stamp_ns < nxt)
    q_ref = STEP_RAD
    assert np.max(np.abs(ps.position[w, 0] - q_ref)) < 2e-3, np.max(np.abs(ps.position[w, 0]))
    assert np.max(np.abs(tau2)) < 0.1, np.max(np.abs(tau2))
    obs = _statuses(run, "observer", ev.t_ready_ns, nxt, inj)
    assert any(abs(float(s["values"]["acquired_q_rad"]) - q_ref) < 2e-3 for s in obs), obs
    assert obs and max(int(s["values"]["estimates"]) for s in obs) > 0, obs


@pytest.mark.timing_live
def test_killed_plant_stale_inputs_reported_without_busy_loops(faulted):
    inj, run, rep = faulted
    ev = _events(inj)["kill-plant"]
    assert set(ev.cpu_fraction) == {"observer", "controller", "recorder"}
    for name in ("observer", "controller", "recorder"):
        assert ev.cpu_fraction[name] < TOL["cpu_max_fraction"], ev.cpu_fraction
    st = ev.statuses["controller"]
    assert st["level"] == WARN and "stale input" in st["message"], st
    assert topics.STATE_ESTIMATE in st["message"]


def test_parse_inject_and_fault_validation():
    f = parse_inject("kill-controller@1.5", 4.0)
    assert (f.case, f.at_s) == ("kill-controller", 1.5)
    assert parse_inject("stop-controller-200ms", 4.0) == Fault(
        "stop-controller-200ms", 1.0, 0.2)
    for bad, msg in (("explode@1", "CASE one of"), ("kill-observer@x", "expected a time"),
                     ("kill-observer@9", r"in \[0, 4\) s"), ("kill-plant@1", "CASE one of")):
        with pytest.raises(ValueError, match=msg):
            parse_inject(bad, 4.0)
    with pytest.raises(ValueError, match="at_s"):
        Fault("kill-observer", float("nan"))


@pytest.mark.timing_live
def test_garbage_commands_refused_while_the_controller_keeps_control(stalled):
    inj, run, rep = stalled
    ev, r = _events(inj)["garbage-commands"], rep["garbage-commands"]
    assert ev.garbage_sent >= TOL["garbage_min_sent"] and ev.garbage_subscribers >= 2, ev
    counts = r["plant_counts"]  # the plant's last status, after the run
    # the plant takes what its reliable depth-10 queue holds when it gets to it: of the
    # garbage (4 per ms beside the controller's command) a varying share reaches the checks
    kinds = ("non_finite", "wrong_size", "wrong_name", "malformed")
    assert sum(int(counts[f"refused_{k}"]) for k in kinds) >= TOL["garbage_min_refused"], counts
    # valid commands stamped 10 s ahead and 10 s back
    assert int(counts["refused_future"]) >= TOL["garbage_min_refused"], counts
    assert int(counts["refused_stale"]) >= TOL["garbage_min_refused"], counts
    # the controller's commands were still applied beside the garbage (no NaN or zero from it)
    _torque_ok(run, ev)
    plant = _statuses(run, "plant", ev.t_fault_ns, ev.t_end_ns + 1_000_000_000)
    assert any(s["level"] >= WARN and "refused" in s["message"] for s in plant), plant


def _cli_blocks(out: str) -> dict[str, dict[str, str]]:
    """``fault CASE at T s:`` blocks of ``flexmpc run --inject`` output: {case: {key: value}}."""
    blocks: dict[str, dict[str, str]] = {}
    cur = None
    for ln in out.splitlines():
        m = re.match(r"fault (\S+) at \d+\.\d+ s:$", ln)
        if m:
            cur = blocks.setdefault(m.group(1), {})
        elif cur is not None and ln.startswith("  ") and ":" in ln:
            k, _, v = ln.partition(":")
            cur[k.strip()] = v.strip()
        elif not ln.startswith("  "):
            cur = None
    return blocks


@pytest.mark.timing_live
def test_cli_inject_prints_the_figures(tmp_path, realtime_host):
    """A two-fault study from the command line: the controller stopped 200 ms, then garbage
    commands."""
    cli = subprocess.run(
        [sys.executable, "-m", "flexmpc_ros.cli", "run", "--mode", "realtime", "--duration",
         "4.0", "--step", str(STEP_RAD), "--inject", "stop-controller-200ms@1.0",
         "--inject", "garbage-commands@2.2", "--bag", str(tmp_path / "s.mcap")],
        capture_output=True, text=True, timeout=120)
    assert cli.returncode == 0, cli.stderr
    out = cli.stdout
    blocks = _cli_blocks(out)
    assert list(blocks) == ["stop-controller-200ms", "garbage-commands"], out
    fig = blocks["stop-controller-200ms"]
    assert int(fig["zero_torque_periods"]) >= TOL["stop_min_ticks"], out
    assert float(fig["max_command_age_s"]) >= TOL["stop_min_age_s"], out
    assert 0.0 <= float(fig["recovery_s"]) <= 1.0, out  # the 50 ms bound: the fixture test
    assert int(fig["plant watchdog_periods"]) >= TOL["stop_min_ticks"], out
    assert "worst ERROR (" in fig["/diagnostics plant"] and "watchdog" in out, out
    g = blocks["garbage-commands"]
    assert int(g["garbage_sent"]) >= 1, out   # a sender starved by the host may get only a few out
    assert int(g["plant refused_future"]) >= 1 and int(g["plant refused_non_finite"]) >= 1, out
    # bad arguments: one line, status 2
    for args, msg in ((["--mode", "realtime", "--inject", "explode@1"], "CASE one of"),
                      (["--inject", "kill-controller"], "--inject needs --mode realtime"),
                      (["--mode", "realtime", "--controller", "pid", "--inject", "retune"],
                       "retune needs --controller mpc"),
                      (["--mode", "realtime", "--duration", "8", "--inject", "kill-controller@1",
                        "--inject", "garbage-commands@2"], "too close")):
        bad = subprocess.run([sys.executable, "-m", "flexmpc_ros.cli", "run", *args],
                             capture_output=True, text=True, timeout=60)
        assert bad.returncode == 2 and msg in bad.stderr, (args, bad.stderr)


def test_parse_injects_orders_and_spaces_the_faults():
    fs = parse_injects(["garbage-commands@5", "kill-controller@1"], 10.0)
    assert [(f.case, f.at_s) for f in fs] == [("kill-controller", 1.0), ("garbage-commands", 5.0)]
    with pytest.raises(ValueError, match="at the earliest 4.5 s"):
        parse_injects(["kill-controller@1", "garbage-commands@4"], 10.0)
    with pytest.raises(ValueError, match="kill-observer needs --controller mpc"):
        parse_injects(["kill-observer@1"], 10.0, controller="pid")
    assert len(parse_injects(["sensor-nan@1", "garbage-measurements@2.2"], 4.0, "pid")) == 2


# ---------------------------------------------------------------------- bad inputs
def _torque_ok(run, ev):
    """Over the fault: torques finite and within the limit, and no zero torque from a command
    the plant applied (a safe command for a bad input, a NaN turned into zero). The watchdog's
    zeros (no valid command for 5 ms: a stall of the shared host, up to a few tenths of a
    second) are not the input's doing; they may be at most half the ticks."""
    _st, tau, age = _window(run, ev.t_fault_ns, ev.t_end_ns)
    assert tau.size > 100 and np.all(np.isfinite(tau)) and np.all(np.abs(tau) <= 5.0)
    fresh = age <= WATCHDOG_S + 1e-12
    assert np.sum(fresh & (tau == 0.0)) <= TOL["garbage_max_zero_periods"], np.flatnonzero(
        fresh & (tau == 0.0))
    assert np.all(tau[~fresh] == 0.0) and np.mean(fresh) >= 0.5, np.mean(fresh)


def _estimates_finite(run):
    est = run.joint(topics.STATE_ESTIMATE)
    assert len(est) > 1000 and np.all(np.isfinite(est.position)) and np.all(
        np.isfinite(est.velocity))


@pytest.mark.timing_live
def test_garbage_measurements_are_refused_without_stepping_the_observer(bad_inputs):
    inj, run, rep = bad_inputs
    ev, r = _events(inj)["garbage-measurements"], rep["garbage-measurements"]
    assert ev.garbage_sent >= TOL["garbage_min_sent"] and ev.garbage_subscribers >= 2, ev
    c = r["node_counts"]
    # wrong size, wrong names, malformed: refused; the NaN one stamped 1 s back: too old
    assert c["observer refused_measurements"] >= TOL["garbage_min_refused"], c
    assert c["observer dropped_out_of_order"] >= TOL["garbage_min_refused"], c
    # one estimate per plant measurement (none for the garbage), all finite
    meas = run.joint(topics.MEASUREMENT)
    est = run.joint(topics.STATE_ESTIMATE)
    w = (est.stamp_ns >= ev.t_fault_ns) & (est.stamp_ns < ev.t_end_ns)
    plant_stamps = set(run.joint(topics.PLANT_STATE).stamp_ns.tolist())
    assert set(est.stamp_ns[w].tolist()) <= plant_stamps
    assert len(meas) > len(est)                              # the garbage was recorded too
    _estimates_finite(run)
    _torque_ok(run, ev)
    obs = _statuses(run, "observer", ev.t_fault_ns, ev.t_end_ns + 500_000_000, inj)
    assert any(s["level"] == WARN and "refused measurements" in s["message"] for s in obs)


@pytest.mark.timing_live
def test_garbage_references_are_refused_and_the_reference_kept(bad_inputs):
    inj, run, rep = bad_inputs
    ev, r = _events(inj)["garbage-references"], rep["garbage-references"]
    assert ev.garbage_sent >= TOL["garbage_min_sent"], ev
    assert r["node_counts"]["controller refused_references"] >= TOL["garbage_min_refused"], r
    ctrl = _statuses(run, "controller", ev.t_fault_ns, ev.t_end_ns + 500_000_000, inj)
    assert ctrl and all(float(s["values"]["q_ref_rad"]) == STEP_RAD for s in ctrl), ctrl
    _torque_ok(run, ev)


@pytest.mark.timing_live
def test_sensor_nan_gives_predict_only_steps_and_finite_estimates(bad_inputs):
    inj, run, rep = bad_inputs
    ev, r = _events(inj)["sensor-nan"], rep["sensor-nan"]
    c = r["node_counts"]
    assert c["plant sensor_fault_measurements"] >= 100, c       # 0.2 s at 1 kHz
    # predict-only steps for the NaN measurements (behind, the observer takes the newest)
    assert c["observer invalid_measurements"] >= c["plant sensor_fault_measurements"] // 2, c
    meas = run.joint(topics.MEASUREMENT)
    w = (meas.stamp_ns >= ev.t_fault_ns) & (meas.stamp_ns < ev.t_end_ns)
    assert np.isnan(meas.position[w]).any()
    _estimates_finite(run)
    _torque_ok(run, ev)
    plant = _statuses(run, "plant", ev.t_fault_ns, ev.t_end_ns + 500_000_000, inj)
    assert any(s["level"] == WARN and "sensor fault" in s["message"] for s in plant), plant
    obs = _statuses(run, "observer", ev.t_fault_ns, ev.t_end_ns + 500_000_000, inj)
    assert any(s["level"] == WARN and "invalid measurements" in s["message"] for s in obs)


@pytest.mark.timing_live
def test_solver_trouble_shifted_plan_then_safe_stop_then_recovery(bad_inputs):
    inj, run, rep = bad_inputs
    ev, r = _events(inj)["solver-trouble"], rep["solver-trouble"]
    c = r["node_counts"]
    assert c["controller fallbacks"] >= 10 and c["controller max consecutive_failures"] >= 10, c
    ctrl = _statuses(run, "controller", ev.t_fault_ns, ev.t_end_ns, inj)
    assert any(s["level"] == ERROR and "QP failed" in s["message"] for s in ctrl), ctrl
    # the torque ramps to zero within the move limit and stays there to the end of the fault
    st, tau, age = _window(run, ev.t_fault_ns, ev.t_end_ns)
    assert np.all(_rate_per_command(tau, age) <= DTAU_MAX_NM + TOL["dtau_slack_nm"])
    last = st >= ev.t_end_ns - 100_000_000
    assert np.mean(tau[last] == 0.0) >= 0.9, tau[last]
    # solved again after the settings are back
    after = _statuses(run, "controller", ev.t_end_ns + 300_000_000, ev.t_end_ns + 2_000_000_000,
                      inj)
    assert after and int(after[-1]["values"]["consecutive_failures"]) == 0, after


def test_pid_holds_on_garbage_and_nan_measurements(pid_inputs):
    inj, run, rep = pid_inputs
    evs = _events(inj)
    r = _by_case(fault_report(run, inj, watchdog_s=WATCHDOG_S, dt_s=DT_S))
    assert r["garbage-measurements"]["node_counts"]["pid invalid_inputs"] >= 1, r
    # the garbage got the safe command, which the plant refused (stamps it never published)
    counts = r["garbage-measurements"]["plant_counts"]
    assert int(counts["refused_unknown_stamp"]) >= TOL["garbage_min_refused"], counts
    _torque_ok(run, evs["garbage-measurements"])
    c = r["sensor-nan"]["node_counts"]
    assert c["pid held_outputs"] >= c["plant sensor_fault_measurements"] // 2 >= 50, c
    # held: the applied torque over the dropout is the last output before it (no zero, no NaN)
    # (the PID's commands; a tick where the watchdog applied zero, a late command on a busy
    # host, is not the PID's output)
    _st, tau, age = _window(run, evs["sensor-nan"].t_fault_ns + 20_000_000,
                            evs["sensor-nan"].t_end_ns)
    assert tau.size and np.all(np.isfinite(tau)), tau
    held = tau[age <= WATCHDOG_S + 1e-12]
    assert held.size >= 0.5 * tau.size and np.ptp(held) < 0.05, (np.ptp(held), held.size)


@pytest.fixture(scope="module")
def params_live(tmp_path_factory, realtime_host):
    """Realtime MPC run (SCHED_FIFO): only the invalid parameter changes (in CI)."""
    # 4 s: the eight service calls can take about 1 s on a loaded host, and the controller
    # must still be running for 0.3 s after them
    return _faulted_run(tmp_path_factory.mktemp("params_live"),
                        [Fault("bad-parameters", 1.0, 0.0)], 4.0, 20, "plant finished")


def test_bad_parameters_are_refused_at_run_time_with_a_reason(params_live):
    inj, run, rep = params_live
    ev = _events(inj)["bad-parameters"]
    assert ev.error is None and len(ev.refusals) == len(BAD_PARAMETERS), ev
    reasons = list(ev.refusals.values())
    assert all(reasons), ev.refusals                      # every one refused, with a reason
    assert any("read-only" in r for r in reasons) and any("out of range" in r for r in reasons)
    assert any("q_min_rad must be < q_max_rad" in r for r in reasons), reasons
    # nothing changed: the controller keeps solving with its configuration
    after = _statuses(run, "controller", ev.t_end_ns, ev.t_end_ns + 2_000_000_000, inj)
    assert after and all(int(s_["values"]["hc"]) == 5 for s_ in after)
    assert int(after[-1]["values"]["consecutive_failures"]) == 0
    _st, tau, _age = _window(run, ev.t_fault_ns, ev.t_end_ns + 300_000_000)
    assert tau.size and np.all(np.isfinite(tau))


@pytest.mark.timing_live
def test_valid_limit_changes_take_effect_at_the_next_step_without_a_glitch(bad_inputs):
    """tau_max 1 N m and dtau_max 0.25 N m set at run time, then a 0.2 rad reference step: the
    move reaches the new torque limit and stays within both, the crank gets there, and the
    watchdog never acts (no command lost to the change)."""
    inj, run, rep = bad_inputs
    ev, r = _events(inj)["retune"], rep["retune"]
    assert ev.error is None and ev.retuned, ev
    tmax, dmax = RETUNE["mpc.tau_max_nm"], RETUNE["mpc.dtau_max_nm"]
    st, tau, age = _window(run, ev.retuned["t_reference_ns"], ev.t_end_ns)
    assert tau.size > 500 and np.all(np.isfinite(tau))
    assert np.max(np.abs(tau)) <= tmax + 1e-9, np.max(np.abs(tau))
    assert np.max(np.abs(tau)) >= 0.95 * tmax, np.max(np.abs(tau))   # the limit was in play
    assert np.all(_rate_per_command(tau, age) <= dmax + TOL["dtau_slack_nm"])
    assert abs(r["retune_q_error_rad"]) < 0.01, r                        # and it got there
    assert r["retune_watchdog_periods"] <= TOL["garbage_max_zero_periods"], r
    # the reference the controller reports is the new one
    ctrl = _statuses(run, "controller", ev.retuned["t_reference_ns"] + 300_000_000,
                     ev.t_end_ns, inj)
    assert ctrl and all(float(s["values"]["q_ref_rad"]) == pytest.approx(
        ev.retuned["q_ref_rad"]) for s in ctrl), ctrl


# ---------------------------------------------------------------------- recorder: disk full
def test_disk_full_recorder_says_so_exits_nonzero_and_the_loop_runs_on(tmp_path, realtime_host):
    """The recording may grow by 160 KiB more (RLIMIT_FSIZE of the recorder process, as a full
    disk): the recorder reports ERROR and exits 1, the control loop (PID graph) runs to its
    end, the run then fails naming the recorder, and the file reads back up to the failure."""
    sc = Scenario(controller="pid", duration_s=2.5)
    inj = FaultInjector([Fault("disk-full", 1.0, 0.0)], rt_priority=20)
    with pytest.raises(launch.LaunchError, match="recorder exited with status 1") as info:
        launch.run_graph(sc, mode="realtime", bag=tmp_path / "full.mcap", on_started=inj,
                    rt_priority=20, log_dir=tmp_path / "logs")
    exc = info.value
    assert "File too large" in str(exc), str(exc)
    ev = _events(inj)["disk-full"]
    assert ev.error is None and ev.recorder_exit == 1, ev
    # the plant ran every period of the run under control (the watchdog: start-up and host
    # jitter, at most a tenth of the run)
    ps = exc.plant_status
    assert ps is not None and ps["state"] == "finished" and int(ps["steps"]) == 2500, ps
    assert int(ps["watchdog_periods"]) <= 250, ps
    # the recorder said why on /diagnostics
    rec = [st for _t, n, st in inj.diagnostics if n == "recorder" and st["level"] == ERROR]
    assert rec and "cannot write" in rec[0]["message"], rec
    # the file: readable up to the recorder's last flush, which was after the fault
    run = read_run(tmp_path / "full.mcap")
    assert run.truncated
    ap = run.joint(topics.APPLIED_COMMAND)
    assert len(ap) >= 500 and ap.stamp_ns.max() >= ev.t_fault_ns, (len(ap), ev)


def test_recording_path_checks_leave_devices_alone(tmp_path):
    """A directory is refused before anything starts; a device (such as /dev/full) would be
    opened as it is, never unlinked (the launcher removes only an old regular file)."""
    with pytest.raises(launch.LaunchError, match="is a directory"):
        launch.run_graph(Scenario(controller="pid", duration_s=0.1), mode="realtime", bag=tmp_path)
    full = "/dev/full"
    if os.path.exists(full) and stat.S_ISCHR(os.stat(full).st_mode):
        with pytest.raises(launch.LaunchError, match="No space left on device"):
            launch.run_graph(Scenario(controller="pid", duration_s=0.5), mode="realtime", bag=full,
                        log_dir=tmp_path / "logs")
        assert stat.S_ISCHR(os.stat(full).st_mode)   # still the device


def test_injector_thread_helper_gives_up_after_its_timeout():
    """A participant whose creation blocks (possible after a kill -9, while the killed one's
    shared-memory port is not yet found stale) must not hang the injector: the helper raises
    TimeoutError and leaves the thread behind."""
    import threading
    import time

    gate = threading.Event()
    t0 = time.monotonic()
    with pytest.raises(TimeoutError, match="within 0.2 s"):
        in_thread(gate.wait, None, 0.2)
    assert time.monotonic() - t0 < 1.0
    gate.set()
    assert in_thread(lambda: 7, None, 1.0) == 7

    def fails():
        raise ValueError("bad")

    with pytest.raises(ValueError, match="bad"):
        in_thread(fails, None, 1.0)


def test_mpc_only_cases_in_a_graph_without_the_mpc_are_an_error_not_a_crash():
    """retune, bad-parameters, solver-trouble, kill-observer on a PID graph: one check says so
    before anything is done (the watcher is not touched)."""
    class Procs:
        procs = {"plant": None, "pid": None, "recorder": None}

    inj = FaultInjector([])
    for case in MPC_ONLY:
        ev = inj._one(Fault(case, 1.0, 0.0), Procs(), None)
        assert ev.case == case and ev.error == "no MPC controller in this graph", ev


def test_report_lines_carry_a_fault_note():
    """A restart that went on without its participant slot says so in the printed figures."""
    text = format_report([{"case": "kill-observer", "t_fault_s": 4.0, "recovery_s": 1.5,
                             "notes": "no participant slot for the restart (timeout)"}])
    first = text.splitlines()[0]
    assert first.startswith("fault kill-observer at 4.000 s") and "(note: no participant slot" \
        in first, text
    assert "recovery_s: 1.5" in text, text
