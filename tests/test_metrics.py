"""Closed-loop metrics on hand-made signals with known answers, and the Table 2 layout."""
import json
import math

import numpy as np
import pytest
import scipy.optimize

from flexmpc_ros.sim.metrics import (
    METRIC_KEYS,
    PAPER_TABLE2,
    compute_metrics,
    format_table,
)

TOL = {
    "exact": 1e-9,  # figures read off samples or exact linear interpolation [ms or %]
    "sampled_ms": 1e-9,  # settle time equal to a sample time [ms]
    "rise_ms": 1e-3,  # interpolated crossing of a smooth response, dt = 0.1 ms [ms]
}


def _second_order(zeta, wn, t, q_ref=1.0):
    root = math.sqrt(1 - zeta**2)
    wd = wn * root
    return q_ref * (1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / root * np.sin(wd * t)))


def _metrics(t, q, u10=None, tau=None, q_ref=1.0, t_step=0.0):
    u10 = np.zeros_like(t) if u10 is None else u10
    tau = np.zeros_like(t) if tau is None else tau
    return compute_metrics(t, q, u10, tau, q_ref, t_step)


def test_keys_types_and_json():
    t = np.linspace(0, 1, 101)
    m = _metrics(t, np.minimum(t * 10, 1.0))
    assert tuple(m) == METRIC_KEYS
    json.dumps(m)  # only Python floats, bools and None
    assert isinstance(m["stable"], bool)


def test_settle_times_on_hand_made_samples():
    t = np.arange(8) * 1e-3
    u10 = np.array([0.0, 2e-3, -0.5e-3, 1.5e-4, -5e-5, 2e-5, 1e-5, 0.0])
    m = _metrics(t, np.ones_like(t), u10)
    assert m["settle_1mm_ms"] == pytest.approx(1.0, abs=TOL["sampled_ms"])
    assert m["settle_0p1mm_ms"] == pytest.approx(3.0, abs=TOL["sampled_ms"])
    # 2e-5 is "at or above" the 0.02 mm threshold
    assert m["settle_0p02mm_ms"] == pytest.approx(5.0, abs=TOL["sampled_ms"])
    assert m["peak_u10_mm"] == pytest.approx(2.0)


def test_settle_times_of_decaying_sinusoid_match_exact_crossings():
    # u10 = A exp(-s t) sin(w t): the metric is the last sample at or before the last time
    # |u10| crosses the threshold downwards; that time is found independently by root finding.
    A, s, w, dt = 3e-3, 1.7, 2 * math.pi * 39.0, 1e-4
    t = np.arange(0, 4.0, dt)
    u10 = A * np.exp(-s * t) * np.sin(w * t)
    m = _metrics(t, np.ones_like(t), u10)
    thresholds = {"settle_1mm_ms": 1e-3, "settle_0p1mm_ms": 1e-4, "settle_0p02mm_ms": 2e-5}
    for key, thr in thresholds.items():
        f = lambda x, thr=thr: abs(A * math.exp(-s * x) * math.sin(w * x)) - thr  # noqa: E731
        grid = np.arange(0, 4.0, 1e-5)
        vals = np.abs(A * np.exp(-s * grid) * np.sin(w * grid)) - thr
        k = np.flatnonzero((vals[:-1] >= 0) & (vals[1:] < 0))[-1]
        t_cross = scipy.optimize.brentq(f, grid[k], grid[k + 1], xtol=1e-14)
        expected_ms = math.floor(t_cross / dt) * dt * 1e3
        assert m[key] == pytest.approx(expected_ms, abs=TOL["sampled_ms"]), key


def test_settle_zero_when_never_above_and_none_when_never_settles():
    t = np.linspace(0, 1, 1001)
    small = 1e-5 * np.sin(50 * t)
    m = _metrics(t, np.ones_like(t), small)
    assert m["settle_1mm_ms"] == 0.0 and m["settle_0p1mm_ms"] == 0.0
    assert m["settle_0p02mm_ms"] == 0.0
    growing = 1e-5 * np.exp(5 * t) * np.cos(2 * math.pi * 40 * t)
    m = _metrics(t, np.ones_like(t), growing)
    assert m["settle_0p1mm_ms"] is None and m["settle_0p02mm_ms"] is None
    assert m["stable"] is False
    constant = np.full_like(t, 2e-3)
    m = _metrics(t, np.ones_like(t), constant)
    assert m["settle_1mm_ms"] is None


def test_step_with_known_overshoot_and_rise():
    zeta, wn = 0.2, 30.0
    wd = wn * math.sqrt(1 - zeta**2)
    t_peak = math.pi / wd
    dt = t_peak / 400  # the peak falls on a sample
    t = np.arange(0, 3.0, dt)
    q = _second_order(zeta, wn, t, q_ref=0.5)
    m = _metrics(t, q, q_ref=0.5)
    overshoot_exact = 100 * math.exp(-math.pi * zeta / math.sqrt(1 - zeta**2))
    assert m["overshoot_pct"] == pytest.approx(overshoot_exact, abs=1e-9)

    def crossing(level):
        return scipy.optimize.brentq(
            lambda x: _second_order(zeta, wn, np.array([x]), 0.5)[0] - level * 0.5, 0, t_peak
        )

    rise_exact_ms = (crossing(0.9) - crossing(0.1)) * 1e3
    assert m["rise_ms"] == pytest.approx(rise_exact_ms, abs=TOL["rise_ms"])


def test_rise_of_linear_ramp_is_exact_between_coarse_samples():
    # q ramps 0 -> 1 over 100 ms; 10 % at 10 ms, 90 % at 90 ms, both between samples 25 ms
    # apart: linear interpolation is exact on a piecewise-linear signal -> rise 80 ms.
    t = np.linspace(0, 0.5, 21)
    q = np.clip(t / 0.1, 0, 1)
    m = _metrics(t, q)
    assert m["rise_ms"] == pytest.approx(80.0, abs=TOL["exact"])
    assert m["overshoot_pct"] == 0.0


def test_negative_step_and_late_step_with_offset_start():
    # q at rest at 0.3 until t = 0.2 s, then a ramp down to the reference -0.1 with an
    # undershoot to -0.14 (10 % of the 0.4 rad step).
    t = np.round(np.arange(0, 1.0 + 1e-12, 1e-3), 12)
    q = np.full_like(t, 0.3)
    after = t >= 0.2
    q[after] = np.interp(t[after], [0.2, 0.3, 0.35, 0.5, 1.0], [0.3, -0.1, -0.14, -0.1, -0.1])
    tau = np.where(t < 0.2, 7.0, 1.5)  # before the step: ignored
    m = compute_metrics(t, q, np.zeros_like(t), tau, -0.1, 0.2)
    assert m["overshoot_pct"] == pytest.approx(10.0, abs=TOL["exact"])
    assert m["rise_ms"] == pytest.approx(80.0, abs=TOL["exact"])
    assert m["max_abs_torque_nm"] == pytest.approx(1.5)
    assert m["stable"] is True


def test_rise_none_when_never_reaching_90_percent():
    t = np.linspace(0, 1, 201)
    m = _metrics(t, 0.85 * (1 - np.exp(-10 * t)))
    assert m["rise_ms"] is None
    assert m["overshoot_pct"] == 0.0
    assert m["stable"] is False  # 15 % short of the reference


def test_zero_step():
    t = np.linspace(0, 1, 201)
    m = _metrics(t, np.full_like(t, 0.2), q_ref=0.2)
    assert m["overshoot_pct"] == 0.0 and m["rise_ms"] is None and m["stable"] is True


def test_stable_verdict():
    t = np.arange(0, 4.0, 1e-3)
    q = _second_order(0.5, 20.0, t)
    decaying = 2e-3 * np.exp(-2 * t) * np.sin(2 * math.pi * 39 * t)
    assert _metrics(t, q, decaying)["stable"] is True
    # offset of 5 % of the step at the end
    assert _metrics(t, 0.95 * q, decaying)["stable"] is False
    # |u10| small but growing over the last 10 %
    growing = 1e-5 * np.exp(1.0 * t) * np.sin(2 * math.pi * 39 * t)
    assert np.max(np.abs(growing)) < 1e-3
    assert _metrics(t, q, growing)["stable"] is False
    # a stationary noisy response inside the finest settling band (sensor noise, encoder
    # counts) is not growing, whichever half of the window has the larger peak
    noisy = 8e-6 * np.random.default_rng(3).standard_normal(t.size)
    noisy[t > 3.9] *= 1.6
    assert np.max(np.abs(noisy[t > 3.9])) > 1.1 * np.max(np.abs(noisy[(t > 3.6) & (t < 3.8)]))
    assert _metrics(t, q, noisy)["stable"] is True
    # the same growth above the band is
    assert _metrics(t, q, 10 * noisy)["stable"] is False
    # vibration above 1 mm at the end
    assert _metrics(t, q, 2e-3 * np.sin(2 * math.pi * 39 * t))["stable"] is False


@pytest.mark.parametrize("which", ["q", "u10", "tau"])
def test_nan_makes_run_unstable(which):
    t = np.arange(0, 2.0, 1e-3)
    sig = {"q": _second_order(0.5, 20.0, t), "u10": np.zeros_like(t), "tau": np.zeros_like(t)}
    sig[which][500] = math.nan
    m = compute_metrics(t, sig["q"], sig["u10"], sig["tau"], 1.0)
    assert m["stable"] is False
    assert math.isfinite(m["peak_u10_mm"]) and math.isfinite(m["max_abs_torque_nm"])
    assert math.isfinite(m["overshoot_pct"])


def test_nan_deflection_counts_as_not_settled():
    t = np.arange(0, 1.0, 1e-3)
    u10 = np.zeros_like(t)
    u10[700] = math.nan
    m = _metrics(t, np.ones_like(t), u10)
    assert m["settle_0p02mm_ms"] == pytest.approx(700.0, abs=1e-6)
    u10[-1] = math.nan
    assert _metrics(t, np.ones_like(t), u10)["settle_1mm_ms"] is None


@pytest.mark.parametrize(
    "bad",
    [
        dict(t_s=[0.0]),
        dict(q_rad=np.zeros(4)),
        dict(t_s=[0.0, 0.2, 0.1, 0.3, 0.4]),
        dict(t_s=[0.0, 0.1, math.nan, 0.3, 0.4]),
        dict(t_step_s=0.4),
        dict(t_step_s=-0.1),
        dict(q_ref_rad=math.inf),
        dict(u10_m=np.zeros((5, 1))),
    ],
)
def test_bad_input_raises(bad):
    args = dict(
        t_s=np.linspace(0, 0.4, 5), q_rad=np.zeros(5), u10_m=np.zeros(5),
        tau_nm=np.zeros(5), q_ref_rad=1.0, t_step_s=0.0,
    )
    args.update(bad)
    with pytest.raises(ValueError):
        compute_metrics(**args)


def test_paper_table2_values():
    # Boscariol et al., Table 2 (Section 9.1)
    assert PAPER_TABLE2["PID"] == {
        "settle_1mm_ms": 244.0, "settle_0p1mm_ms": 1860.0, "settle_0p02mm_ms": 3215.0,
        "overshoot_pct": 34.74,
    }
    assert PAPER_TABLE2["MPC @ 1 kHz"]["settle_0p02mm_ms"] == 480.0
    assert PAPER_TABLE2["MPC @ 100 Hz"]["overshoot_pct"] == 0.7


def test_format_table_layout():
    mine = {
        "settle_1mm_ms": 101.2, "settle_0p1mm_ms": 250.0, "settle_0p02mm_ms": None,
        "overshoot_pct": 1.234, "rise_ms": None, "peak_u10_mm": 3.21, "max_abs_torque_nm": 5.0,
        "stable": True,
    }
    text = format_table([("MPC @ 1 kHz", mine), ("odd|label", mine)], PAPER_TABLE2)
    lines = text.rstrip("\n").split("\n")
    assert len(lines) == 2 + 3  # header, rule, row, its paper row, unmatched row
    n_cols = 8
    for line in lines:
        cells = line.replace("\\|", "").strip("|").split("|")
        assert len(cells) == n_cols, line
    assert lines[0].startswith("| controller |") and "< 0.02 mm" in lines[0]
    assert lines[2] == (
        "| MPC @ 1 kHz | 101 | 250 | not settled | 1.23 | n/a | 3.210 | 5.00 |"
    )
    assert lines[3] == "| MPC @ 1 kHz (paper) | 119 | 294 | 480 | 2.54 | - | - | - |"
    assert lines[4].startswith("| odd\\|label |")
    assert format_table([("PID", mine)]).count("\n") == 3  # no paper row without paper
