"""The paper's studies as a list of independent tasks, and the numbers derived from them.

``flexmpc reproduce`` runs :func:`plan` 's tasks (in worker processes, each a plain function of
picklable arguments, so any ``concurrent.futures`` executor will do) and hands the results to
:mod:`flexmpc_ros.analysis.report`. Every task returns plain arrays and dicts, never a plant or a
controller object.

Tasks (Boscariol et al., "Model Predictive Control of a Flexible Links Mechanism"):

- ``impulse_5nm``: 5 N m for 3 ms on the crank from rest at q0, nonlinear vs linearized
  (Section 4.1, Figs. 4-6), and the Kalman observer on that free response (Section 4.2,
  Figs. 7-10);
- ``impulse_small``: the same with 0.02 N m (the crank stays near q0);
- closed loops (Sections 6-9): scenario S0 with MPC at 1 kHz and 100 Hz and with the PID, the
  robustness plants, the horizons; see :func:`closed_loop_cases`.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np

from flexmpc_ros.control.observer import KalmanObserver, ObserverConfig
from flexmpc_ros.model.erls import FOLLOWER, ErlsModel
from flexmpc_ros.params import PlantParams
from flexmpc_ros.sim.closedloop import Scenario, controller_model, simulate
from flexmpc_ros.sim.studies import impulse_response

#: Closed-loop duration [s] of the full and the quick reproduction (S0 runs 4 s).
DURATION_S = {"full": 4.0, "quick": 1.5}
#: Impulse-response duration [s] (the paper's Section 4.1 shows 2 s).
IMPULSE_DURATION_S = {"full": 2.0, "quick": 1.5}
#: The paper's impulse and the small one for which the linearization holds [N m].
IMPULSE_TORQUE_NM = 5.0
SMALL_IMPULSE_TORQUE_NM = 0.02
IMPULSE_WIDTH_S = 3e-3
#: Observer started at this multiple of the true state (paper Section 4.2: 30 % too large,
#: sign flipped).
OBSERVER_X0_SCALE = -1.3
#: The observer starts at the end of the torque pulse (the free response that follows).
OBSERVER_T0_S = IMPULSE_WIDTH_S
#: Signals whose estimation error is reported: state coordinates of the model, plus the
#: measured output. The paper's u2 (B's Y) is the zeroed ERLS coordinate of the default model,
#: so u1 (B's X) stands in for it.
OBSERVER_SIGNALS = ("q", "u1", "u10", "u12", "u10_erls")
#: Error threshold, as a fraction of each signal's amplitude (paper Section 4.2).
OBSERVER_ERR_FRACTION = 0.10
#: Short window [s] of the observer's "falls below 10 % and stays" figure (paper Figs. 7-10
#: show the first tenths of a second).
OBSERVER_SHORT_WINDOW_S = 0.2
#: White torque noise of the noisy robustness case [N m] and its seed.
NOISE_STD_NM = 0.1
NOISE_SEED = 0
#: Combined mismatch of the paper's Fig. 21: the model overestimates L1 by 10 %, m and E by
#: 30 %; the actuator gives 30 % more torque than commanded.
COMBINED_PERTURB = (("E", 1 / 1.3), ("L1", 1 / 1.1), ("m", 1 / 1.3), ("torque_gain", 1.3))
#: Control horizons of the Hc study (paper Fig. 20) and prediction horizons of the Hp study
#: (Fig. 21; run with the default Hc and with the paper's Hc = 15).
HC_VALUES = (5, 15, 55)
HP_VALUES = (55, 155)
HP_STUDY_HC_VALUES = (None, 15)


@dataclass(frozen=True)
class Task:
    """One independent computation: ``fn(**kwargs)`` returns a dict of arrays and numbers.

    ``cost`` is a rough relative run time, used to start the longest tasks first.
    """

    key: str
    label: str
    fn: object
    kwargs: dict
    cost: float = 1.0


@dataclass(frozen=True)
class Case:
    """A closed-loop run of a study."""

    key: str
    label: str
    scenario: Scenario
    group: str


def _with_horizons(sc: Scenario, hp: int | None = None, hc: int | None = None) -> Scenario:
    """``sc`` with the MPC horizons set; an unset Hp grows to Hc if needed (Hc <= Hp)."""
    m = sc.mpc_config()
    hc_new = m.hc if hc is None else int(hc)
    hp_new = max(m.hp, hc_new) if hp is None else int(hp)
    return replace(sc, mpc=replace(m, hp=hp_new, hc=hc_new))


def closed_loop_cases(duration_s: float) -> list[Case]:
    """Every closed-loop run of the reproduction, each once (studies share the S0 runs).

    Groups: ``s0`` (MPC at 1 kHz and 100 Hz, PID), ``robust_m``, ``robust_E``, ``robust_L1``,
    ``robust_torque``, ``robust_noise``, ``hc``, ``hp``.
    """
    s0 = Scenario(duration_s=duration_s)
    cases = [
        Case("mpc_1khz", "MPC @ 1 kHz", s0, "s0"),
        Case("mpc_100hz", "MPC @ 100 Hz", replace(s0, control_dt_s=0.01), "s0"),
        Case("pid", "PID", replace(s0, controller="pid"), "s0"),
    ]
    robust = [
        ("m_x0.7", "m x0.7", (("m", 0.7),), "robust_m"),
        ("m_x1.3", "m x1.3", (("m", 1.3),), "robust_m"),
        ("E_x0.7", "E x0.7", (("E", 0.7),), "robust_E"),
        ("E_x1.3", "E x1.3", (("E", 1.3),), "robust_E"),
        ("L1_div1.3", "L1 = model / 1.3", (("L1", 1 / 1.3),), "robust_L1"),
        ("L1_x1.2", "L1 = 1.2 x model", (("L1", 1.2),), "robust_L1"),
        ("torque_x0.7", "torque x0.7", (("torque_gain", 0.7),), "robust_torque"),
        ("torque_x1.3", "torque x1.3", (("torque_gain", 1.3),), "robust_torque"),
    ]
    for key, label, pert, group in robust:
        cases.append(Case(key, label, replace(s0, perturb=pert), group))
    cases.append(Case(
        "torque_x1.3_noise", f"torque x1.3 + noise {NOISE_STD_NM:g} N m",
        replace(s0, perturb=(("torque_gain", 1.3),), torque_noise_std_nm=NOISE_STD_NM,
                seed=NOISE_SEED),
        "robust_noise",
    ))
    default_hc = s0.mpc_config().hc
    for hc in HC_VALUES:
        if hc == default_hc:
            continue  # the S0 run itself
        cases.append(Case(f"hc_{hc}", f"Hc = {hc}", _with_horizons(s0, hc=hc), "hc"))
    combined = replace(s0, perturb=COMBINED_PERTURB)
    for hc in HP_STUDY_HC_VALUES:
        for hp in HP_VALUES:
            hc_used = default_hc if hc is None else hc
            cases.append(Case(
                f"combined_hp{hp}_hc{hc_used}", f"combined, Hp = {hp}, Hc = {hc_used}",
                _with_horizons(combined, hp=hp, hc=hc_used), "hp",
            ))
    # drop duplicates (e.g. HP_STUDY_HC_VALUES naming the default Hc)
    seen, out = set(), []
    for c in cases:
        if c.key not in seen:
            seen.add(c.key)
            out.append(c)
    return out


def plan(quick: bool = False) -> list[Task]:
    """The reproduction's tasks, longest first."""
    mode = "quick" if quick else "full"
    dur, imp_dur = DURATION_S[mode], IMPULSE_DURATION_S[mode]
    tasks = [
        Task("impulse_5nm", f"impulse {IMPULSE_TORQUE_NM:g} N m + observer", run_impulse,
             {"torque_nm": IMPULSE_TORQUE_NM, "duration_s": imp_dur, "observer": True},
             cost=1.2 * imp_dur / 2),
        Task("impulse_small", f"impulse {SMALL_IMPULSE_TORQUE_NM:g} N m", run_impulse,
             {"torque_nm": SMALL_IMPULSE_TORQUE_NM, "duration_s": imp_dur, "observer": False},
             cost=imp_dur / 2),
    ]
    for c in closed_loop_cases(dur):
        sc = c.scenario
        cost = dur / 4
        if sc.controller == "mpc":
            m = sc.mpc_config()
            cost *= (1.0 + m.hp / 110 + m.hc / 20) / sc.ticks_per_control ** 0.5
        else:
            cost *= 0.7
        tasks.append(Task(c.key, c.label, run_closed_loop,
                          {"scenario": sc, "label": c.label, "group": c.group}, cost=cost))
    tasks.sort(key=lambda t: -t.cost)
    return tasks


# ------------------------------------------------------------------ workers
def run_closed_loop(scenario: Scenario, label: str = "", group: str = "") -> dict:
    """Simulate one closed loop; return its logged series (plant period) and metrics.

    Returns
    -------
    dict
        ``t_s``, ``q_rad``, ``u10_m`` (u10_erls), ``u10_chord_m``, ``u9_m`` (axial mid-span
        displacement in the
        follower's frame), ``tau_nm``: arrays of shape ``(N+1,)``; ``q_ref_rad``, ``metrics``,
        ``fault``, ``scenario`` (its description), ``qp`` (iteration and solve-time medians,
        fallbacks; MPC only), ``wall_s``.
    """
    t0 = time.perf_counter()
    res = simulate(scenario)
    u9 = res.outputs[:, 2]                  # u9_local of every sample
    qp = res.qp_statistics()
    desc = scenario.describe()
    desc.pop("observer", None)
    return {
        "kind": "closed_loop",
        "label": label,
        "group": group,
        "t_s": res.t_s,
        "q_rad": res.q_rad,
        "u10_m": res.u10_erls_m,
        "u10_chord_m": res.u10_chord_m,
        "u9_m": u9,
        "tau_nm": res.tau_nm,
        "q_ref_rad": scenario.q_ref_rad,
        "metrics": dict(res.metrics),
        "fault": res.fault,
        "scenario": desc,
        "qp": qp,
        "wall_s": time.perf_counter() - t0,
    }


def run_impulse(
    torque_nm: float,
    duration_s: float,
    observer: bool = False,
    width_s: float = IMPULSE_WIDTH_S,
    q0_rad: float = 0.0,
) -> dict:
    """Impulse response, nonlinear vs linearized, and optionally the observer on it.

    Returns
    -------
    dict
        ``t_s``, ``tau_nm``, ``q_nonlinear``, ``q_linear``, ``u10_nonlinear``,
        ``u10_linear`` (shape ``(N+1,)``), ``errors`` (:meth:`ImpulseResult.errors`),
        ``derived`` (:func:`impulse_numbers`), ``observer`` (:func:`observer_study`, or None),
        ``wall_s``.
    """
    t0 = time.perf_counter()
    params = PlantParams()
    res = impulse_response(params, torque_nm, width_s, duration_s, q0_rad)
    out = {
        "kind": "impulse",
        "torque_nm": float(torque_nm),
        "width_s": float(width_s),
        "duration_s": float(duration_s),
        "q0_rad": float(q0_rad),
        "t_s": res.t_s,
        "tau_nm": res.tau_nm,
        "q_nonlinear": res.q_nonlinear,
        "q_linear": res.q_linear,
        "u10_nonlinear": res.u10_nonlinear,
        "u10_linear": res.u10_linear,
        "errors": res.errors(),
        "derived": impulse_numbers(res.t_s, res.q_nonlinear, res.q_linear),
        "observer": None,
    }
    if observer:
        out["observer"] = observer_study(res.t_s, res.tau_nm, res.x_nonlinear, params, q0_rad)
    out["wall_s"] = time.perf_counter() - t0
    return out


# ------------------------------------------------------------------ derived numbers
#: The model-accuracy threshold of the paper's Fig. 4 [%] and the first time considered [s]
#: (before 10 ms the angle travelled is too small to divide by; as ImpulseResult.errors).
Q_ERR_THRESHOLD_PCT = 0.1
Q_ERR_T_MIN_S = 0.01
#: Start [s] of the "late" crank-error figure: the first tens of ms of the encoder angle carry
#: the hub's elastic vibration over a travel of a degree or two, which dominates the relative
#: error there.
Q_ERR_LATE_T_MIN_S = 0.1


def q_error_pct(t_s, q_nl, q_lin, t_min_s: float = Q_ERR_T_MIN_S):
    r"""Relative crank error :math:`100\,|q_{nl} - q_{lin}| / |q_{nl} - q_0|` [%], ``t >= t_min``.

    Returns
    -------
    t, travel_deg, err_pct : ndarray
        The kept samples: time [s], angle travelled [deg], error [%].
    """
    t = np.asarray(t_s, dtype=float)
    q_nl = np.asarray(q_nl, dtype=float)
    q_lin = np.asarray(q_lin, dtype=float)
    travel = np.abs(q_nl - q_nl[0])
    keep = (t >= t_min_s) & (travel > 0)
    err = 100 * np.abs(q_nl - q_lin)[keep] / travel[keep]
    return t[keep], np.rad2deg(travel[keep]), err


def impulse_numbers(t_s, q_nl, q_lin) -> dict:
    """The relative crank error of an impulse response at 40 deg of travel and late in the run.

    Returns
    -------
    dict
        ``q_err_pct_at_10ms``: the error at the first kept sample; ``q_err_pct_at_40deg``:
        the error when the crank first has travelled 40 deg (None: never);
        ``q_err_pct_max_late_within_40deg``: the largest error from
        :data:`Q_ERR_LATE_T_MIN_S` on while the crank is within 40 deg of q0 (None: no such
        sample); ``q_err_pct_max_late``: the same over the whole rest of the run.
    """
    t, travel_deg, err = q_error_pct(t_s, q_nl, q_lin)
    at40 = np.flatnonzero(travel_deg >= 40.0)
    late = t >= Q_ERR_LATE_T_MIN_S
    late40 = late & (travel_deg <= 40.0)
    return {
        "q_err_pct_at_10ms": float(err[0]) if err.size else None,
        "q_err_pct_at_40deg": float(err[at40[0]]) if at40.size else None,
        "q_err_pct_max_late_within_40deg": float(np.max(err[late40])) if np.any(late40)
        else None,
        "q_err_pct_max_late": float(np.max(err[late])) if np.any(late) else None,
    }


def reflected_inertia_table(angles_deg=(0, 10, 20, 30, 40, 50, 60)) -> list[dict]:
    """Rigid inertia seen at the crank :math:`S^T M S + J_m` at several crank angles.

    Returns
    -------
    list of dict
        ``q_deg``, ``inertia_kgm2`` and ``change_pct`` (relative to the first angle).
    """
    m = ErlsModel(PlantParams())
    ref = m.reflected_inertia(math.radians(angles_deg[0]))
    out = []
    for a in angles_deg:
        j = m.reflected_inertia(math.radians(a))
        out.append({"q_deg": float(a), "inertia_kgm2": j, "change_pct": 100 * (j / ref - 1)})
    return out


def settle_time_s(t_s, err, threshold: float) -> float | None:
    """Time from which ``|err| < threshold`` holds to the last sample (``t_s[0]``-based).

    Returns ``0.0`` if it holds from the first sample and ``None`` if the last sample is not
    below the threshold. Non-finite errors count as above it.
    """
    t = np.asarray(t_s, dtype=float)
    e = np.asarray(err, dtype=float)
    above = np.flatnonzero(~(np.abs(e) < threshold))
    if above.size == 0:
        return 0.0
    if above[-1] == e.size - 1:
        return None
    return float(t[above[-1] + 1] - t[0])


def observer_study(t_s, tau_nm, x_true, params: PlantParams, q0_rad: float = 0.0,
                   t0_s: float = OBSERVER_T0_S, x0_scale: float = OBSERVER_X0_SCALE,
                   vibration: str = "u10_erls") -> dict:
    r"""The Kalman observer of scenario S0 on the nonlinear plant's free response.

    The observer (nominal model linearized at ``q0``, ZOH at 1 ms, the S0 observer settings)
    starts at ``t0`` with the prior :math:`\hat x = s\,(x - x_0)`, :math:`s` = ``x0_scale``:
    the true nonlinear state mapped to the linear model's deviation state (same coordinate
    names; the ``q`` deviation is :math:`q - q_0`), disturbance states zero. It then runs on
    the measurements ``[q_encoder, u10_erls]`` of every sample with the torque of the sample
    before.

    Parameters
    ----------
    t_s : array, shape ``(N+1,)``
        Sample times of ``x_true`` [s], spaced 1 ms.
    tau_nm : array, shape ``(N+1,)``
        Torque applied over each sample period [N m].
    x_true : array, shape ``(N+1, nstates)``
        Nonlinear plant state ``[u', q', u, q]``.

    Returns
    -------
    dict
        ``t_s`` (from ``t0``, shape ``(K,)``), ``signals``: per name in
        :data:`OBSERVER_SIGNALS` a dict with ``true`` and ``estimate`` (arrays, deviation from
        rest for ``q``) and the figures ``amplitude`` (max of ``|true|``), ``err_pct_initial``
        (error of the first estimate, i.e. after the first correction of the prior),
        ``settle_10pct_ms`` (time after ``t0`` from which the error stays below 10 % of the
        amplitude to the end; None: not below at the end), ``settle_10pct_short_ms`` (the same
        within the first :data:`OBSERVER_SHORT_WINDOW_S`, or the whole run if shorter),
        ``err_pct_max_short_tail`` (largest error in the second half of that window) and
        ``err_pct_final`` (largest error over the last 10 % of the run); plus ``t0_s``,
        ``x0_scale``, ``spectral_radius`` of the error dynamics, the observer's ``config``,
        ``q_travel_deg`` and ``follower_turn_deg`` (change of the follower's angle over the
        run).
    """
    from dataclasses import asdict

    sc = Scenario(q0_rad=q0_rad, vibration_output=vibration)
    sys = controller_model(sc)
    model = ErlsModel(params)
    if tuple(sys.state_names) != tuple(model.state_names):
        raise ValueError(
            f"model and observer state names differ: {model.state_names} vs {sys.state_names}"
        )
    # the paper's figures show how fast the observer converges: use the fast setting
    # (ObserverConfig's default, error poles within |z| < 0.8); the closed loop runs the plain
    # Kalman filter (radius 1, closedloop.default_observer_config) because the fast one loses
    # robustness to the L1 and E mismatches
    obs = KalmanObserver(sys, ObserverConfig())
    t = np.asarray(t_s, dtype=float)
    x_true = np.asarray(x_true, dtype=float)
    dt = float(sys.dt_s)
    k0 = int(round((t0_s - t[0]) / dt))
    if not 0 <= k0 < t.size - 1:
        raise ValueError(f"t0_s must lie within the run, got {t0_s}")
    iq = sys.state_index("q")
    x_dev = x_true.copy()
    x_dev[:, iq] -= q0_rad
    n_aug, n = obs.augmented.nstates, sys.nstates
    prior = np.zeros(n_aug)
    prior[:n] = x0_scale * x_dev[k0]
    obs.reset(prior)
    K = t.size - k0
    xh = np.empty((K, n_aug))
    y_true = np.empty(K)
    for j, k in enumerate(range(k0, t.size)):
        y = model.outputs(x_true[k])[[0, sc.measured_index]]    # [q_encoder, vibration]
        y_true[j] = y[1]
        xh[j] = obs.step(y, tau_nm[k - 1] if k > 0 else 0.0)
    tk = t[k0:] - t[k0]
    y_hat = xh @ obs.augmented.C.T + 0.0  # D u is zero for the mid-span output
    iu = sys.output_index(vibration)
    short_s = min(OBSERVER_SHORT_WINDOW_S, float(tk[-1]))
    short = tk <= short_s + 1e-12
    tail = short & (tk >= 0.5 * short_s)
    final = tk >= 0.9 * tk[-1]
    signals = {}
    for name in OBSERVER_SIGNALS[:-1] + (vibration,):
        if name == vibration:                    # the measured vibration output
            true, est = y_true, y_hat[:, iu]
        else:
            i = sys.state_index(name)
            true, est = x_dev[k0:, i], xh[:, i]
        amp = float(np.max(np.abs(true)))
        err = est - true
        rel = 100 * np.abs(err) / amp if amp > 0 else np.full(err.shape, np.nan)
        thr = OBSERVER_ERR_FRACTION * amp
        s_all = settle_time_s(tk, err, thr)
        s_short = settle_time_s(tk[short], err[short], thr)
        signals[name] = {
            "true": true,
            "estimate": est,
            "amplitude": amp,
            "err_pct_initial": float(rel[0]),
            "settle_10pct_ms": None if s_all is None else s_all * 1e3,
            "settle_10pct_short_ms": None if s_short is None else s_short * 1e3,
            "err_pct_max_short_tail": float(np.max(rel[tail])),
            "err_pct_final": float(np.max(rel[final])),
        }
    return {
        "t_s": tk,
        "t0_s": float(t[k0]),
        "x0_scale": float(x0_scale),
        "signals": signals,
        "spectral_radius": float(obs.spectral_radius),
        "config": asdict(obs.config),
        "short_window_s": short_s,
        "q_travel_deg": float(np.rad2deg(np.max(np.abs(x_dev[k0:, iq])))),
        # the measured u10_erls depends on th3(q); the observer's model uses th3(q0), so as
        # the follower turns it splits the measured deflection between the nodal u9 and u10
        # with the wrong angle
        "follower_turn_deg": float(np.rad2deg(
            model.angles(float(x_true[-1, -1])).th[FOLLOWER]
            - model.angles(float(x_true[k0, -1])).th[FOLLOWER])),
    }
