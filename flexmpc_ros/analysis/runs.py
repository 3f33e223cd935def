"""Metrics and summaries of recorded runs (:class:`~flexmpc_ros.recording.reader.RunData`).

Step-response metrics come from :func:`flexmpc_ros.sim.metrics.compute_metrics` on the true
plant state (``/flexmpc/plant_state``: ``q``, the vibration outputs ``u10_erls`` (Table 2) and
``u10_chord`` (the ``chord_*`` block) and the applied torque, the effort of ``q``); a recording
without it (e.g. of real hardware) falls back to the measurements and the commanded torque.
Recordings from before the two outputs carry ``u10_local`` only, which is read as the u10.
The reference value and step time come from ``/flexmpc/reference`` (its last value, and the
stamp at which it last changed), else from the run metadata (``step_rad`` or ``q_ref_rad``,
``t_step_s``).

Realtime runs (metadata ``mode == "realtime"``) add, with the plant tick ``h`` (median spacing
of the ``/flexmpc/applied_command`` stamps) and the control period ``Ts`` (metadata ``dt_s``,
else ``1 / fc_hz``, else ``h``):

``on_time_fraction``
    Fraction of plant ticks whose applied command answers the measurement of the control
    instant before the current period's: a command takes effect at the control instant after
    its measurement's and holds for a period, so its age runs from ``Ts`` to ``2 Ts - h``;
    on time is ``age_s <= 2 Ts - h + on_time_tol_ticks * h`` (``age_s`` = the applied_command's
    position; at 1 kHz ``age_s <= h + on_time_tol_ticks * h``; default tolerance half a tick,
    so "one period" survives wall-clock jitter). NaN ages (no command yet) count as not on
    time, except the ticks before the first command ever applied (start-up), which are not
    counted.
``latency_median_us``, ``latency_p99_us``
    ``log_time - header.stamp`` of ``/flexmpc/torque_command``: from the plant's measurement
    tick (the command carries its stamp) to the recorder's receipt of the command [us].
``late_commands``
    The plant's own count (last ``late_commands`` value in a ``/diagnostics`` status whose name
    contains ``plant``) when present; otherwise the number of torque commands whose latency
    exceeds one control period (they reached the recorder after the control instant that
    should have applied them). ``late_commands_source`` says which.
``messages_lost``
    ``max(holes, reported)``: ``holes`` = over the per-tick topics (measurement, plant_state,
    applied_command), the ticks seen on any of them but missing on that one; ``reported`` = the
    largest ``messages_lost`` value in a ``/diagnostics`` status whose name contains
    ``recorder`` (0 if none). ``plant_tick_gaps`` separately counts ticks missing on all of them
    (stamp gaps over 1.5 ticks), which is a plant overrun or a recorder stall.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..recording.messages import NS_PER_S
from ..recording.reader import RunData
from ..recording.topics import (
    APPLIED_COMMAND,
    MEASUREMENT,
    PLANT_STATE,
    REFERENCE,
    TORQUE_COMMAND,
)
from ..sim.metrics import chord_metrics, compute_metrics

#: topics published once per plant tick (the measurement only every control period)
PER_TICK_TOPICS = (PLANT_STATE, APPLIED_COMMAND)


class NoDataError(ValueError):
    """The recording lacks the series needed for the metrics."""


def _sorted_unique(t_ns: np.ndarray, *cols: np.ndarray):
    order = np.argsort(t_ns, kind="stable")
    t_sorted = t_ns[order]
    keep = np.ones(t_sorted.shape[0], dtype=bool)
    keep[1:] = np.diff(t_sorted) > 0  # first message of each stamp
    return (t_sorted[keep], *(c[order][keep] for c in cols))


def _zoh(t_query_ns: np.ndarray, t_ns: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Zero-order hold of (t_ns, values) at t_query_ns; NaN before the first sample."""
    idx = np.searchsorted(t_ns, t_query_ns, side="right") - 1
    out = np.full(t_query_ns.shape[0], np.nan)
    ok = idx >= 0
    out[ok] = values[idx[ok]]
    return out


def response_series(run: RunData) -> dict:
    """The step-response series of a run: stamps, q, u10 (the paper's u10_erls), u10_chord,
    torque, and their source.

    Returns
    -------
    dict
        ``t_ns`` (int64, ``(n,)``, strictly increasing), ``t_s``, ``q_rad``, ``u10_m``,
        ``u10_chord_m`` (NaN where not recorded), ``tau_nm`` (``(n,)``) and ``source``
        (``"plant_state"`` or ``"measurement"``).

    Raises
    ------
    NoDataError
        If neither plant_state (with ``q`` and a u10) nor measurement has two samples.
    """
    ps = run.joint(PLANT_STATE)
    u10_name = next((n for n in ("u10_erls", "u10_local") if ps.has(n)), None)
    if len(ps) >= 2 and ps.has("q") and u10_name is not None:
        chord = ps.column("u10_chord") if ps.has("u10_chord") else np.full(len(ps), np.nan)
        t_ns, q, u10, chord, tau = _sorted_unique(
            ps.stamp_ns, ps.column("q"), ps.column(u10_name), chord, ps.column("q", "effort")
        )
        source = "plant_state"
        if not np.any(np.isfinite(tau)):  # no effort recorded: use the applied commands
            tau = _command_torque(run, t_ns, APPLIED_COMMAND)
    else:
        ms = run.joint(MEASUREMENT)
        if len(ms) < 2 or ms.position.shape[1] < 2:
            raise NoDataError(
                f"{run.path}: no {PLANT_STATE} (with q, u10_local) or {MEASUREMENT} "
                "series with at least 2 samples"
            )
        i_q = ms.index("crank") if ms.has("crank") else 0
        i_u = ms.index("follower_midspan") if ms.has("follower_midspan") else 1
        chord = (ms.position[:, ms.index("follower_midspan_chord")]
                 if ms.has("follower_midspan_chord") else np.full(len(ms), np.nan))
        t_ns, q, u10, chord = _sorted_unique(ms.stamp_ns, ms.position[:, i_q],
                                             ms.position[:, i_u], chord)
        tau = _command_torque(run, t_ns, TORQUE_COMMAND)
        source = "measurement"
    return {
        "t_ns": t_ns,
        "t_s": t_ns.astype(np.float64) / NS_PER_S,
        "q_rad": q,
        "u10_m": u10,
        "u10_chord_m": chord,
        "tau_nm": tau,
        "source": source,
    }


def _command_torque(run: RunData, t_ns: np.ndarray, topic: str) -> np.ndarray:
    cmd = run.joint(topic)
    if len(cmd) == 0:
        return np.zeros(t_ns.shape[0])
    i = cmd.index("crank") if cmd.has("crank") else 0
    tc, tau = _sorted_unique(cmd.stamp_ns, cmd.effort[:, i])
    out = _zoh(t_ns, tc, tau)
    return np.where(np.isnan(out), 0.0, out)  # no command yet: zero torque


def reference_step(run: RunData, t_s: np.ndarray | None = None) -> tuple[float, float]:
    """``(q_ref_rad, t_step_s)`` of the run (see the module docstring).

    ``t_step_s`` is clamped to the first sample time when the reference precedes the data.

    Raises
    ------
    NoDataError
        If neither the reference topic nor the metadata gives the reference.
    """
    ref = run.joint(REFERENCE)
    q_ref = t_step = None
    if len(ref):
        i = ref.index("crank") if ref.has("crank") else 0
        t_ns, vals = _sorted_unique(ref.stamp_ns, ref.position[:, i])
        ok = np.isfinite(vals)
        t_ns, vals = t_ns[ok], vals[ok]
        if vals.size:
            q_ref = float(vals[-1])
            changed = np.flatnonzero(vals != q_ref)
            k = int(changed[-1]) + 1 if changed.size else 0
            t_step = float(t_ns[k]) / NS_PER_S
    if q_ref is None:
        md = run.metadata
        for key in ("q_ref_rad", "step_rad"):
            v = md.get(key)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                q_ref = float(v)
                break
        v = md.get("t_step_s", 0.0)
        t_step = float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else 0.0
    if q_ref is None:
        raise NoDataError(
            f"{run.path}: no {REFERENCE} messages and no 'step_rad'/'q_ref_rad' in the run metadata"
        )
    if t_s is not None and t_s.size:
        t_step = max(t_step, float(t_s[0]))
    return q_ref, t_step


def run_parameters(run: RunData) -> dict:
    """The run's parameters (the ``flexmpc_run`` metadata)."""
    return dict(run.metadata)


def control_period_s(run: RunData) -> float | None:
    """Control period [s] from the metadata (``dt_s``, else ``1 / fc_hz``), or None."""
    md = run.metadata
    for key in ("dt_s", "ts_s"):
        v = md.get(key)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0:
            return float(v)
    v = md.get("fc_hz")
    if isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0:
        return 1.0 / float(v)
    return None


def _median_spacing_s(t_ns: np.ndarray) -> float | None:
    if t_ns.size < 2:
        return None
    d = np.diff(np.unique(t_ns))
    d = d[d > 0]
    return float(np.median(d)) / NS_PER_S if d.size else None


def _diag_values(run: RunData, name_part: str, key: str) -> list[float]:
    out = []
    for sample in run.diagnostics:
        for st in sample.statuses:
            if name_part in st["name"] and key in st["values"]:
                try:
                    out.append(float(st["values"][key]))
                except ValueError:
                    continue
    return out


def realtime_metrics(run: RunData, *, on_time_tol_ticks: float = 0.5) -> dict:
    """Deadline figures of a realtime run (definitions in the module docstring)."""
    if not on_time_tol_ticks >= 0.0:
        raise ValueError(f"on_time_tol_ticks must be >= 0, got {on_time_tol_ticks!r}")
    applied = run.joint(APPLIED_COMMAND)
    meas = run.joint(MEASUREMENT)
    tick_s = _median_spacing_s(applied.stamp_ns) or _median_spacing_s(meas.stamp_ns)
    ts_s = control_period_s(run) or tick_s
    out: dict = {"plant_tick_s": tick_s, "control_period_s": ts_s}

    # on-time fraction
    if len(applied) and tick_s is not None:
        i = applied.index("crank") if applied.has("crank") else 0
        _, age = _sorted_unique(applied.stamp_ns, applied.position[:, i])
        finite = np.flatnonzero(np.isfinite(age))
        if finite.size:
            counted = age[finite[0]:]
            limit = 2.0 * ts_s - tick_s + on_time_tol_ticks * tick_s
            on_time = np.isfinite(counted) & (counted <= limit)
            out["on_time_fraction"] = float(np.mean(on_time))
            out["ticks_counted"] = int(counted.size)
            out["startup_ticks_without_command"] = int(finite[0])
        else:
            out["on_time_fraction"] = 0.0
            out["ticks_counted"] = int(age.size)
            out["startup_ticks_without_command"] = int(age.size)
    else:
        out["on_time_fraction"] = None

    # latency measurement -> command: at the plant (applied_command velocity = receipt at the
    # plant minus the answered measurement's stamp, once per new command) when recorded, else
    # as seen by the recorder (its receive time; inflated whenever the recorder falls behind)
    cmd = run.joint(TORQUE_COMMAND)
    lat_us = None
    if len(applied) and applied.velocity.size and np.any(np.isfinite(applied.velocity)):
        i = applied.index("crank") if applied.has("crank") else 0
        age = applied.position[:, i]
        lat = applied.velocity[:, i]
        new = np.isfinite(lat) & np.isfinite(age)
        new[1:] &= np.diff(np.nan_to_num(applied.stamp_ns - age * 1e9)) != 0
        if np.any(new):
            lat_us = lat[new] * 1e6
            out["latency_source"] = "plant"
    if lat_us is None and len(cmd):
        lat_us = (cmd.log_time_ns - cmd.stamp_ns).astype(np.float64) / 1e3
        out["latency_source"] = "recorder"
    if lat_us is not None:
        out["latency_median_us"] = float(np.median(lat_us))
        out["latency_p99_us"] = float(np.percentile(lat_us, 99.0))
        out["latency_max_us"] = float(np.max(lat_us))
        late_recorder = (
            int(np.count_nonzero(lat_us > ts_s * 1e6)) if ts_s is not None else None
        )
    else:
        out["latency_median_us"] = out["latency_p99_us"] = out["latency_max_us"] = None
        late_recorder = None
    if len(cmd):
        rec = (cmd.log_time_ns - cmd.stamp_ns).astype(np.float64) / 1e3
        out["latency_recorder_median_us"] = float(np.median(rec))
        out["latency_recorder_p99_us"] = float(np.percentile(rec, 99.0))
    plant_late = _diag_values(run, "plant", "late_commands")
    if plant_late:
        out["late_commands"] = int(plant_late[-1])
        out["late_commands_source"] = "plant_diagnostics"
    else:
        out["late_commands"] = late_recorder
        out["late_commands_source"] = "recorder_latency"

    out.update(lost_messages(run, tick_s, ts_s))
    return out


def lost_messages(run: RunData, tick_s: float | None, ts_s: float | None,
                  gaps_are_losses: bool = False) -> dict:
    """``messages_lost`` (``_holes``, ``_reported``) and ``plant_tick_gaps`` of a recording
    (definitions in the module docstring). ``gaps_are_losses``: a lockstep plant cannot
    overrun, so ticks missing on every per-tick topic were lost by the recorder (each counted
    once per per-tick topic)."""
    out: dict = {}
    meas = run.joint(MEASUREMENT)
    # the topics recorded as such (a newer recording's applied command is in plant_state)
    present = [run.joints[t] for t in PER_TICK_TOPICS if len(run.joints.get(t, ()))]
    holes = 0
    gaps = 0
    if present:
        stamps = [np.unique(s.stamp_ns) for s in present]
        union = np.unique(np.concatenate(stamps))
        holes = int(sum(union.size - s.size for s in stamps))
        if tick_s is not None and union.size > 1:
            d = np.diff(union).astype(np.float64) / NS_PER_S
            big = d > 1.5 * tick_s
            gaps = int(np.sum(np.round(d[big] / tick_s) - 1))
    # measurements come once per control period: the per-tick stamps on the control grid
    # (anchored at the first measurement) must each have one
    if present and len(meas) and ts_s:
        m_st = np.unique(meas.stamp_ns)
        rel = (union - m_st[0]).astype(np.float64) / NS_PER_S / ts_s
        on_grid = union[(rel >= 0) & (np.abs(rel - np.round(rel)) < 1e-6)]
        holes += int(np.setdiff1d(on_grid, m_st).size)
    if gaps_are_losses:
        holes += gaps * len(present)
    reported = _diag_values(run, "recorder", "messages_lost")
    out["messages_lost"] = int(max(holes, max(reported) if reported else 0))
    out["messages_lost_holes"] = holes
    out["messages_lost_reported"] = int(max(reported)) if reported else None
    out["plant_tick_gaps"] = gaps
    return out


def recording_shortfall(run: RunData, plant_status: dict, mode: str) -> dict[str, int]:
    """Per-tick messages the plant published but the recording lacks, by topic.

    ``plant_status`` is the plant's last status as the launcher received it (its ``steps``
    and ``state``); a plant that finished published one ``plant_state`` per period, plus the
    final one in lockstep, and one measurement per control period. A recording that ends
    early (the recorder stopped before it had taken the tail) has no hole between stamps for
    :func:`lost_messages` to see: this counts it against what was sent. Empty when the plant
    did not finish or nothing is missing.
    """
    if plant_status.get("state") != "finished":
        return {}
    try:
        steps = int(plant_status["steps"])
    except (KeyError, TypeError, ValueError):
        return {}
    want = {PLANT_STATE: steps + (1 if mode == "lockstep" else 0)}
    ts_s = control_period_s(run)
    tick_s = _median_spacing_s(run.joint(PLANT_STATE).stamp_ns)
    if ts_s and tick_s:
        want[MEASUREMENT] = int(math.ceil(steps / max(1, round(ts_s / tick_s)) - 1e-9))
    out = {}
    for topic, n in want.items():
        got = run.topics[topic].count if topic in run.topics else 0
        if got < n:
            out[topic] = n - got
    return out


def run_metrics(run: RunData, *, on_time_tol_ticks: float = 0.5) -> dict:
    """Metrics of a recorded run (spec/interfaces.md, Metrics), plus its parameters.

    Returns
    -------
    dict
        :func:`~flexmpc_ros.sim.metrics.compute_metrics`'s keys, ``q_ref_rad``, ``t_step_s``,
        ``metrics_source``, ``truncated``, the run parameters (metadata keys that do not clash),
        and for realtime runs the keys of :func:`realtime_metrics`.

    Raises
    ------
    NoDataError
        If the recording lacks the response series or the reference.
    """
    s = response_series(run)
    q_ref, t_step = reference_step(run, s["t_s"])
    if t_step >= s["t_s"][-1]:
        raise NoDataError(
            f"{run.path}: the reference step at {t_step:.6g} s is not before the last sample "
            f"({s['t_s'][-1]:.6g} s)"
        )
    out = compute_metrics(s["t_s"], s["q_rad"], s["u10_m"], s["tau_nm"], q_ref, t_step)
    if np.any(np.isfinite(s["u10_chord_m"])):
        out.update(chord_metrics(s["t_s"], s["q_rad"], s["u10_chord_m"], s["tau_nm"], q_ref,
                                 t_step))
    out.update({
        "q_ref_rad": q_ref,
        "t_step_s": t_step,
        "metrics_source": s["source"],
        "truncated": run.truncated,
    })
    if run.metadata.get("mode") == "realtime":
        out.update(realtime_metrics(run, on_time_tol_ticks=on_time_tol_ticks))
    elif run.metadata.get("transport") == "ros2":
        # lockstep over ROS 2: the loop waits for every command, the recorder does not
        tick_s = _median_spacing_s(run.joint(PLANT_STATE).stamp_ns)
        out.update(lost_messages(run, tick_s, control_period_s(run) or tick_s,
                                 gaps_are_losses=True))
    for k, v in run_parameters(run).items():
        out.setdefault(k, v)
    return out


def run_summary(run: RunData) -> dict:
    """Topics, counts, rates, duration and the last diagnostic values of a recording."""
    topics = {}
    for name, info in sorted(run.topics.items()):
        first, last = info.first_log_time_ns, info.last_log_time_ns
        span = (last - first) / NS_PER_S if first is not None and last is not None else None
        rate = (info.count - 1) / span if span and info.count > 1 else None
        entry = {
            "type": info.type_name,
            "count": info.count,
            "rate_hz": rate,
            "first_s": None if first is None else first / NS_PER_S,
            "last_s": None if last is None else last / NS_PER_S,
            "type_hash": info.type_hash,
        }
        if info.recorded_as and info.recorded_as != name:  # a graph in a namespace
            entry["recorded_as"] = info.recorded_as
        if isinstance(info.qos, list) and info.qos:
            q = info.qos[0]
            entry["qos"] = {k: q.get(k) for k in ("reliability", "durability", "history", "depth")}
        topics[name] = entry
    start, end = run.start_time_ns, run.end_time_ns
    diags: dict[str, dict] = {}
    for sample in run.diagnostics:
        for st in sample.statuses:
            d = diags.setdefault(st["name"], {"count": 0, "level_max": 0, "last_values": {}})
            d["count"] += 1
            d["level_max"] = max(d["level_max"], st["level"])
            d["last_message"] = st["message"]
            d["last_values"] = dict(st["values"])
    return {
        "file": run.path,
        "profile": run.profile,
        "library": run.library,
        "truncated": run.truncated,
        "decode_errors": run.decode_errors,
        "message_count": run.message_count,
        "start_time_s": None if start is None else start / NS_PER_S,
        "end_time_s": None if end is None else end / NS_PER_S,
        "duration_s": None if start is None else (end - start) / NS_PER_S,
        "topics": topics,
        "metadata": dict(run.metadata),
        "diagnostics": diags,
    }


def run_label(run: RunData) -> str:
    """A row label from the metadata: ``MPC @ 1 kHz``, ``MPC @ 100 Hz``, ``PID`` (paper style).

    Perturbed runs get their perturbations appended (``MPC @ 1 kHz [L1=0.8]``); without a
    ``controller`` entry the label is the file name without extension.
    """
    md = run.metadata
    controller = md.get("controller")
    if not isinstance(controller, str):
        return Path(run.path).stem
    c = controller.lower()
    if c == "mpc":
        ts = control_period_s(run)
        if ts is None:
            label = "MPC"
        else:
            fc = 1.0 / ts
            label = f"MPC @ {fc / 1000:g} kHz" if fc >= 1000 else f"MPC @ {fc:g} Hz"
    elif c == "pid":
        label = "PID"
    elif c == "none":
        label = "open loop"
    else:
        label = controller
    perturb = md.get("perturb")
    if isinstance(perturb, dict) and perturb:
        label += " [" + " ".join(f"{k}={v:g}" if isinstance(v, (int, float)) else f"{k}={v}"
                                 for k, v in sorted(perturb.items())) + "]"
    return label


def unique_labels(labels: list[str], paths: list[str]) -> list[str]:
    """Make repeated labels unique by appending the file name."""
    out = []
    for lab, p in zip(labels, paths, strict=True):
        out.append(f"{lab} ({Path(p).name})" if labels.count(lab) > 1 else lab)
    return out
