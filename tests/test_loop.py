"""The control step's timing rules (sim/loop.py) without ROS: which command the observer predicts
with, the input delay, the lockstep waits, staleness, and the realtime gap and move-range policy
of the MPC."""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from flexmpc_ros.sim.closedloop import ControlLoop, Scenario, build_blocks, simulate
from flexmpc_ros.sim.loop import (
    ControllerStep,
    MpcStep,
    ObserverStep,
    PidStep,
    replay_measurements,
)

MS = 1_000_000          # one control period of 1 ms [ns]
TOL = {"exact": 0.0}


class FakeObserver:
    """Records the command each step predicts with; the state is [q, steps]."""

    def __init__(self):
        self._x = np.zeros(2)
        self.calls: list[tuple[str, float]] = []
        self.last_step_predict_only = False
        self.resets: list[np.ndarray] = []

    @property
    def x_hat(self):
        return self._x.copy()

    def reset(self, x0):
        self._x = np.array(x0, dtype=float)
        self.resets.append(self._x.copy())

    def step(self, y, u_prev):
        self.last_step_predict_only = not np.all(np.isfinite(y))
        self.calls.append(("predict" if self.last_step_predict_only else "step", u_prev))
        self._x[1] += 1
        return self._x.copy()

    def step_predict_only(self, u_prev):
        self.calls.append(("predict", u_prev))
        self._x[1] += 1
        return self._x.copy()


class FakeMpc:
    """Returns ``u_prev + 0.5`` (or ``last + 0.5``) and records the plan's start and range."""

    def __init__(self, dtau_max_nm=1.0):
        self.config = SimpleNamespace(dtau_max_nm=dtau_max_nm)
        self.calls = []
        self.last = 0.0

    def step(self, x_hat, q_ref_rad, u_prev_nm=None, first_range_nm=None):
        self.calls.append((u_prev_nm, first_range_nm))
        start = self.last if u_prev_nm is None else u_prev_nm
        self.last = start + 0.5
        return SimpleNamespace(tau_nm=self.last)


Y = np.array([0.0, 0.0])


def used(obs):
    return [u for _, u in obs.calls]


# ---------------------------------------------------------------------- observer side
def test_the_prediction_uses_the_command_of_the_previous_measurement_by_stamp():
    obs = FakeObserver()
    step = ObserverStep(obs)
    step.step(0, Y)
    step.step(1 * MS, Y)            # the command of t0 is not there: the last one used (0)
    step.note_command(1 * MS, 2.0)  # commands may come in any order: they are kept by stamp
    step.note_command(0, 1.0)
    est = step.step(2 * MS, Y)
    assert used(obs) == [0.0, 0.0, 2.0]
    assert est.u_prev_nm == 2.0 and est.stamp_ns == 2 * MS


def test_one_period_of_input_delay_predicts_with_the_command_two_measurements_back():
    obs = FakeObserver()
    step = ObserverStep(obs, input_delay_steps=1)
    for k in range(4):
        step.step(k * MS, Y)
        step.note_command(k * MS, float(k + 1))
    assert used(obs) == [0.0, 0.0, 1.0, 2.0]
    assert step.needed_stamp == 2 * MS


def test_a_missing_command_is_replaced_by_the_newest_one_before_it():
    obs = FakeObserver()
    step = ObserverStep(obs)
    step.step(0, Y)
    step.note_command(0, 1.0)
    step.step(1 * MS, Y)                          # command of t1 never comes
    step.step(2 * MS, Y)
    assert used(obs) == [0.0, 1.0, 1.0]
    assert not step.note_command(3 * MS, math.nan) and 3 * MS not in step.commands


def test_lockstep_measurement_waits_for_its_command_then_a_newer_one_or_the_timeout_releases_it():
    obs = FakeObserver()
    step = ObserverStep(obs, sync_timeout_s=0.5)
    out = []
    step.emit = out.append
    assert step.measurement(0, Y, 0.1, now_ns=0)
    assert len(out) == 1 and step.pending is None           # the first needs no command
    step.measurement(1 * MS, Y, 0.2, now_ns=10)
    assert len(out) == 1 and step.pending == 1 * MS and step.n_sync_wait == 1
    step.note_command(0, 1.5)                               # its command: stepped now
    assert len(out) == 2 and step.pending is None and out[-1].u_prev_nm == 1.5
    assert out[-1].tau_plant_nm == 0.2
    # waiting again; a newer measurement releases the old one with the best command known
    step.measurement(2 * MS, Y, math.nan, now_ns=20)
    assert step.pending == 2 * MS
    step.measurement(3 * MS, Y, math.nan, now_ns=30)
    assert [e.stamp_ns for e in out] == [0, 1 * MS, 2 * MS]
    assert step.n_sync_miss == 1 and step.pending == 3 * MS
    # the timeout, measured with the clock now_ns is on
    assert step.poll(30 + int(0.4e9)) is None and step.pending == 3 * MS
    assert step.poll(30 + int(0.6e9)) == 2 * MS
    assert step.pending is None and step.n_sync_miss == 2 and len(out) == 4


def test_measurements_not_newer_than_the_last_are_dropped():
    obs = FakeObserver()
    step = ObserverStep(obs, realtime=True)
    assert step.measurement(5 * MS, Y, math.nan, now_ns=5 * MS)
    assert not step.measurement(5 * MS, Y, math.nan, now_ns=5 * MS)
    assert not step.measurement(4 * MS, Y, math.nan, now_ns=5 * MS)
    assert step.n_dropped == 2 and step.n_estimates == 1
    # lockstep: also against a measurement still waiting for its command
    lock = ObserverStep(FakeObserver())
    lock.measurement(0, Y, math.nan, now_ns=0)
    lock.measurement(2 * MS, Y, math.nan, now_ns=0)
    assert lock.pending == 2 * MS
    assert not lock.measurement(1 * MS, Y, math.nan, now_ns=0) and lock.pending == 2 * MS


def test_realtime_stale_or_invalid_measurements_are_predict_only_and_nothing_waits():
    obs = FakeObserver()
    step = ObserverStep(obs, realtime=True, stale_after_s=0.01)
    step.measurement(0, Y, math.nan, now_ns=0)
    step.measurement(1 * MS, Y, math.nan, now_ns=1 * MS + 20 * MS)       # 20 ms old
    step.measurement(2 * MS, np.array([math.nan, 0.0]), math.nan, now_ns=2 * MS)
    assert step.pending is None and step.n_estimates == 3    # no command known, no wait
    assert [kind for kind, _ in obs.calls] == ["step", "predict", "predict"]
    assert step.n_stale == 1 and step.n_invalid == 2


def test_realtime_acquisition_starts_at_the_first_valid_measured_angle():
    obs = FakeObserver()
    step = ObserverStep(obs, realtime=True, acquire=True, q_index=0)
    step.measurement(0, np.array([math.nan, 0.0]), math.nan, now_ns=0)
    assert step.acquired_q_rad is None and obs.resets == []
    step.measurement(1 * MS, np.array([0.3, 0.0]), math.nan, now_ns=1 * MS)
    assert step.acquired_q_rad == 0.3 and obs.resets[0][0] == 0.3
    step.measurement(2 * MS, np.array([0.4, 0.0]), math.nan, now_ns=2 * MS)
    assert len(obs.resets) == 1                                 # once
    lock = ObserverStep(FakeObserver(), acquire=True, q_index=0)  # lockstep: never
    lock.step(0, np.array([0.3, 0.0]))
    assert lock.acquired_q_rad is None
    with pytest.raises(ValueError, match="q_index"):
        ObserverStep(FakeObserver(), acquire=True)
    with pytest.raises(ValueError, match="input_delay_steps"):
        ObserverStep(FakeObserver(), input_delay_steps=2)


# ---------------------------------------------------------------------- controller side
@pytest.mark.parametrize("safe, want", [("zero", 0.0), ("hold", 0.5)])
def test_stale_inputs_and_a_missing_reference_get_the_safe_command(safe, want):
    mpc = FakeMpc()
    step = MpcStep(mpc, realtime=True, stale_after_s=0.005, safe_command=safe)
    c = step.answer(0, None, None, math.nan, now_ns=0)
    assert c.safe == "no_reference" and c.tau_nm == 0.0 and step.n_no_reference == 1
    c = step.answer(1 * MS, None, 0.5, math.nan, now_ns=1 * MS)
    assert c.safe is None and c.tau_nm == 0.5
    c = step.answer(2 * MS, None, 0.5, math.nan, now_ns=2 * MS + 6 * MS)     # 6 ms old
    assert (c.safe, c.tau_nm, c.stamp_ns) == ("stale", want, 2 * MS)
    assert step.n_stale == 1 and step.n_safe == 2 and len(mpc.calls) == 1
    assert step.safe(3 * MS).safe == "invalid" and step.n_safe == 3


def test_lockstep_plans_from_the_mpcs_last_command_or_the_safe_command_sent_after_it():
    mpc = FakeMpc()
    step = MpcStep(mpc)
    step.answer(0, None, 0.5, 3.0, now_ns=0)            # the plant's torque is not used
    step.safe(1 * MS)
    step.answer(2 * MS, None, 0.5, 3.0, now_ns=10**12)  # lockstep: never stale
    assert mpc.calls == [(None, None), (0.0, None)]


def test_lockstep_input_waits_for_the_reference_or_its_timeout():
    step = ControllerStep(reference_timeout_s=1.0)
    answered = []
    step.offer(lambda: answered.append(1), has_reference=False, now_ns=0)
    step.offer(lambda: answered.append(2), has_reference=False, now_ns=int(0.8e9))
    assert answered == [] and step.pending is not None          # the newest input waits
    step.reference_arrived()
    assert answered == [2] and step.pending is None
    step.offer(lambda: answered.append(3), has_reference=False, now_ns=int(2e9))
    assert not step.poll(int(2.9e9)) and step.poll(int(3.1e9)) and answered == [2, 3]
    rt = ControllerStep(realtime=True)                      # realtime: answered at once
    rt.offer(lambda: answered.append(4), has_reference=False, now_ns=0)
    assert answered[-1] == 4 and rt.pending is None


def test_realtime_plan_starts_from_the_plants_torque_within_range_of_both():
    mpc = FakeMpc(dtau_max_nm=1.0)
    step = MpcStep(mpc, realtime=True, stale_after_s=0.005)
    t = 0
    step.answer(t, None, 0.5, 0.0, now_ns=t)            # plant at 0, our last 0
    assert mpc.calls[-1] == (0.0, None) and step.last_command_nm == 0.5
    t += MS
    step.answer(t, None, 0.5, 0.2, now_ns=t)            # plant at 0.2, our last 0.5
    assert mpc.calls[-1] == (0.2, pytest.approx((-0.5, 1.2)))
    assert step.n_plant_torque_plans == 1
    t += MS
    step.answer(t, None, 0.5, 0.7, now_ns=t)            # the plant applies our last (0.7)
    assert mpc.calls[-1] == (0.7, None) and step.n_plant_torque_plans == 1
    t += MS
    step.answer(t, None, 0.5, 3.5, now_ns=t)            # 2.3 apart: no torque near both
    assert mpc.calls[-1] == (3.5, None) and step.n_plant_torque_plans == 2
    t += MS
    step.answer(t, None, 0.5, math.nan, now_ns=t)       # none relayed: the MPC's own last
    assert mpc.calls[-1] == (None, None) and step.n_resumes == 0


@pytest.mark.parametrize("tau_plant, u_prev", [(1.5, 1.5), (math.nan, 0.0)])
def test_after_a_gap_the_plan_resumes_from_the_plants_torque_or_zero(tau_plant, u_prev):
    mpc = FakeMpc(dtau_max_nm=1.0)
    step = MpcStep(mpc, realtime=True, stale_after_s=0.005)
    step.answer(0, None, 0.5, 0.0, now_ns=0)
    step.answer(1 * MS, None, 0.5, 0.5, now_ns=1 * MS)
    t = 1 * MS + 100 * MS                             # 100 ms without an input
    step.answer(t, None, 0.5, tau_plant, now_ns=t)
    assert mpc.calls[-1] == (u_prev, None) and step.n_resumes == 1   # our last not counted
    step.answer(t + MS, None, 0.5, mpc.last, now_ns=t + MS)
    assert step.n_resumes == 1


def test_stale_inputs_do_not_count_as_inputs_for_the_gap():
    mpc = FakeMpc()
    step = MpcStep(mpc, realtime=True, stale_after_s=0.005)
    step.answer(0, None, 0.5, 0.0, now_ns=0)
    for k in range(1, 20):                            # 20 ms of stale inputs
        assert step.answer(k * MS, None, 0.5, 0.0, now_ns=k * MS + 10 * MS).safe == "stale"
    step.answer(20 * MS, None, 0.5, 0.0, now_ns=20 * MS)
    assert step.n_resumes == 1


# ---------------------------------------------------------------------- the real blocks
def test_control_loop_is_the_observer_then_the_mpc_step_bit_for_bit():
    sc = Scenario(duration_s=0.03)
    blocks, ref = build_blocks(sc), build_blocks(sc, with_plant=False)
    loop = ControlLoop(blocks)
    u_prev = 0.0
    for _ in range(30):
        y = blocks.plant.measure()
        u = loop.command(y, sc.q_ref_rad)
        x = ref.observer.step(y[[0, sc.measured_index]], u_prev)
        u_prev = ref.mpc.step(x, sc.q_ref_rad).tau_nm
        assert u == u_prev
        np.testing.assert_array_equal(blocks.observer.x_hat, ref.observer.x_hat)
        blocks.plant.step(u, 1e-3)


def test_pid_step_is_the_pid():
    sc = Scenario(controller="pid")
    a, b = build_blocks(sc, with_plant=False).pid, build_blocks(sc, with_plant=False).pid
    step = PidStep(a, sc.control_dt_s)
    for k, q in enumerate([0.0, 0.01, 0.05, math.nan, 0.1]):
        assert step.answer(k * MS, q, 0.5, k * MS).tau_nm == b.step(0.5, q, 1e-3)


def test_replaying_a_run_through_the_steps_reproduces_its_commands_and_estimates():
    sc = Scenario(duration_s=0.05)
    blocks = build_blocks(sc)
    loop = ControlLoop(blocks)
    stamps, ys, cmds, xs = [], [], {}, []
    for k in range(50):
        y = blocks.plant.measure()
        u = loop.command(y, sc.q_ref_rad)
        stamps.append(k * MS)
        ys.append(y[[0, sc.measured_index]])
        cmds[k * MS] = u
        xs.append(blocks.observer.x_hat)
        blocks.plant.step(u, 1e-3)
    again = build_blocks(sc, with_plant=False)
    est, new_cmd = replay_measurements(again, stamps, np.array(ys), cmds,
                                       lambda s: sc.q_ref_rad, "mpc")
    assert [c for _, c in new_cmd] == [cmds[s] for s in stamps]
    np.testing.assert_allclose(np.array([e.x_hat for e in est]), np.array(xs),
                               rtol=0, atol=TOL["exact"])


def test_a_command_delay_applies_each_answer_one_period_later_and_tells_observer_and_mpc():
    sc = Scenario(duration_s=1.0, command_delay_steps=1)
    assert sc.mpc_config().delay_steps == 1
    assert ControlLoop(build_blocks(sc, with_plant=False)).observer_step.input_delay_steps == 1
    r = simulate(sc)
    kc = sc.ticks_per_control
    assert r.tau_nm[0] == 0.0                          # nothing answered before the first period
    np.testing.assert_array_equal(r.tau_nm[kc:-1:kc], r.tau_cmd_nm[:-1])
    assert r.metrics["stable"] and r.metrics["settle_0p02mm_ms"] < 1000
    with pytest.raises(ValueError, match="command_delay_steps"):
        Scenario(command_delay_steps=2)


def test_simulate_stops_at_a_plant_fault_with_every_log_at_its_full_length():
    # a 2.95 rad step drives the crank into the linkage's dead point (near 2.85 rad)
    sc = Scenario(step_rad=2.95, duration_s=1.5)
    res = simulate(sc)
    assert res.fault is not None and "dead point" in res.fault
    assert res.metrics["stable"] is False
    N, K = sc.n_plant_steps, 1500
    n = int(np.isfinite(res.q_rad).sum())          # samples up to the last valid state
    assert 1 < n < N
    assert res.x.shape[0] == res.outputs.shape[0] == res.tau_nm.shape[0] == N + 1
    assert np.all(np.isfinite(res.x[:n])) and np.all(np.isnan(res.x[n:]))
    assert np.all(np.isnan(res.outputs[n:])) and len(res.charts) == n
    # the torque of the last valid period repeats once, nothing is applied after it
    assert res.tau_nm[n - 1] == res.tau_nm[n - 2] and np.all(res.tau_nm[n:] == 0.0)
    assert res.tau_cmd_nm.shape == res.t_ctrl_s.shape == res.qp_iterations.shape == (K,)
    # the command of the failing period was computed: n - 1 plant steps, n control periods
    assert res.x_hat.shape[0] == K and len(res.qp_status) == n
    assert np.all(res.x_hat[n:] == 0.0) and np.all(res.tau_cmd_nm[n:] == 0.0)
    assert res.tau_cmd_nm[n - 1] != 0.0 and res.qp_iterations.dtype.kind == "i"
