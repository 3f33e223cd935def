"""Figures of injected faults from a recording (``flexmpc run --inject``).

:func:`fault_report` turns a recording and the fault injector's events
(:class:`flexmpc_ros.ros.faults.FaultInjector`: its ``events``, ``t_start_ns`` and the
``/diagnostics`` statuses it received) into figures per fault: periods with zero torque,
maximum command age, recovery time, torque step at the resumption, diagnostics counts and
levels; :func:`format_report` prints them.
"""
from __future__ import annotations

import numpy as np

from ..recording import topics
from ..recording.messages import OK


def _diag_between(run, t0_ns: int, t1_ns: int) -> list[tuple[int, str, dict]]:
    out = []
    for d in run.diagnostics:
        if t0_ns <= d.log_time_ns <= t1_ns:
            for st in d.statuses:
                out.append((d.log_time_ns, st["name"].split("/")[-1].split(":")[0], st))
    return out


#: The plant's counters a fault's figures give (its last status in the window).
PLANT_COUNTERS = ("watchdog_periods", "not_on_time_periods", "missed_commands",
                  "late_commands", "refused_non_finite", "refused_wrong_size",
                  "refused_wrong_name", "refused_malformed", "refused_future", "refused_stale",
                  "refused_unknown_stamp", "overruns")


def fault_report(run, injector, watchdog_s: float = 0.005, dt_s: float = 1e-3,
                 on_time_window_s: float = 0.2) -> list[dict]:
    """Figures of each fault from the recording (``applied_command``, ``/diagnostics``).

    Per event, over the window from the fault to the next fault (or the run's end):
    ``zero_torque_periods`` (applied torque exactly 0), ``watchdog_periods`` (command age beyond
    ``watchdog_s``), ``max_command_age_s``, ``first_watchdog_after_fault_s``,
    ``recovery_s`` (from the end of the fault: restart, SIGCONT, end of garbage, to the first
    tick whose command age is <= 2 periods again), ``on_time_fraction_after`` (ticks with
    age <= 2 periods in ``on_time_window_s`` from then), ``dtau_at_resumption_nm``,
    ``max_dtau_after_recovery_nm`` (largest torque step per period from the tick before the
    first fresh command after the fault to the window's end), and from /diagnostics the
    levels and messages per node plus the plant's counters at the end of the window.
    """
    ap = run.joint(topics.APPLIED_COMMAND)
    o = np.argsort(ap.stamp_ns, kind="stable")
    st = ap.stamp_ns[o]
    tau = ap.effort[o, 0] if len(ap) else np.zeros(0)
    age = ap.position[o, 0] if len(ap) else np.zeros(0)
    end_ns = int(st[-1]) if st.size else 0
    out = []
    evs = injector.events
    for i, ev in enumerate(evs):
        last = i + 1 == len(evs)
        t1 = max(end_ns, ev.t_fault_ns) if last else evs[i + 1].t_fault_ns
        w = (st >= ev.t_fault_ns) & (st < t1)
        a, u, s = age[w], tau[w], st[w]
        rep: dict = {"case": ev.case, "t_fault_s": (ev.t_fault_ns - injector.t_start_ns) * 1e-9,
                     "periods": int(w.sum())}
        if ev.error:
            rep["error"] = ev.error
        if ev.notes:
            rep["notes"] = "; ".join(ev.notes)
        rep.update(_command_figures(ev, s, u, a, watchdog_s, dt_s, on_time_window_s))
        rep.update(_event_figures(run, ev, s, u, a, watchdog_s))
        # the last fault's window takes the plant's final status too (sent after its last tick)
        rep.update(_diagnostics_figures(run, injector, ev, t1 + 2_000_000_000 if last else t1))
        est = run.joint(topics.STATE_ESTIMATE) if topics.STATE_ESTIMATE in run.topics else None
        if est is not None and len(est):
            we = (est.stamp_ns >= ev.t_fault_ns) & (est.stamp_ns < t1)
            rep["estimates"] = int(we.sum())
            rep["estimates_finite"] = bool(np.all(np.isfinite(est.position[we])))
        out.append(rep)
    return out


def _command_figures(ev, s, u, a, watchdog_s: float, dt_s: float,
                     on_time_window_s: float) -> dict:
    """The applied commands over the fault's window: stamps ``s``, torques ``u``, command ages
    ``a``; zero torque, the watchdog, and the recovery after the fault's end."""
    rep: dict = {"zero_torque_periods": int(np.sum(u == 0.0))}
    stale = ~(a <= watchdog_s + 1e-12)
    rep["watchdog_periods"] = int(np.sum(stale))
    rep["max_command_age_s"] = float(np.nanmax(a)) if a.size and np.isfinite(a).any() else None
    first = np.flatnonzero(stale)
    rep["first_watchdog_after_fault_s"] = (float((s[first[0]] - ev.t_fault_ns) * 1e-9)
                                           if first.size else None)
    rep["first_zero_after_stale_periods"] = None
    if first.size:
        z = np.flatnonzero((u == 0.0) & (np.arange(u.size) >= first[0]))
        if z.size:
            rep["first_zero_after_stale_periods"] = int(z[0] - first[0])
    t_end = ev.t_end_ns or ev.t_fault_ns
    rep["recovery_s"] = None
    good = (a <= 2 * dt_s + 1e-12) & (s >= t_end)
    if first.size and ev.interrupts_node:
        # after the watchdog acted: a plant stalled by the kill (Fast DDS shared memory)
        # resumes with its last command, a few of its own ticks old, which is no recovery
        good &= np.arange(a.size) > first[0]
    if good.any():
        k0 = int(np.flatnonzero(good)[0])  # the first command on time after the fault
        rep["recovery_s"] = float((s[k0] - t_end) * 1e-9)
        nxt = s[k0:] < s[k0] + int(on_time_window_s * 1e9)
        rep["on_time_fraction_after"] = float(np.mean(a[k0:][nxt] <= 2 * dt_s + 1e-12))
        # the applied torque's steps, from the tick before the first fresh command on
        seg = u[max(k0 - 1, 0):]
        rep["max_dtau_after_recovery_nm"] = (float(np.max(np.abs(np.diff(seg))))
                                             if seg.size > 1 else 0.0)
        rep["dtau_at_resumption_nm"] = float(abs(u[k0] - u[k0 - 1])) if k0 else 0.0
    return rep


def _event_figures(run, ev, s, u, a, watchdog_s: float) -> dict:
    """What the injector measured while it applied the fault."""
    rep: dict = {}
    if ev.garbage_sent:
        rep["garbage_sent"] = ev.garbage_sent
        rep["garbage_subscribers"] = ev.garbage_subscribers
    if ev.cpu_fraction:
        rep["cpu_fraction"] = dict(ev.cpu_fraction)
    if ev.refusals:
        rep["refusals"] = dict(ev.refusals)
    if ev.retuned:
        rep.update(_retune_figures(run, ev, s, u, a, watchdog_s))
    if ev.recorder_exit is not None:
        rep["recorder_exit"] = ev.recorder_exit
        rep["recorder_exit_after_s"] = (ev.t_end_ns - ev.t_fault_ns) * 1e-9
    return rep


def _diagnostics_figures(run, injector, ev, t1_ns: int) -> dict:
    """From the ``/diagnostics`` statuses of the fault's window (up to ``t1_ns``): the worst
    level and the messages per node, the case's counters, and the plant's last counters.

    The statuses are those recorded and those the injector received (a busy recorder or node
    may miss or delay some); the counters also take the statuses up to 0.5 s after the fault's
    end (nodes report every 0.2 s: the next fault may start at once).
    """
    t_end = ev.t_end_ns or ev.t_fault_ns

    def diag_in(t0, t1_):
        return _diag_between(run, t0, t1_) + [
            (t, n, s_) for t, n, s_ in injector.diagnostics if t0 <= t <= t1_]

    diag = diag_in(ev.t_fault_ns, t1_ns)
    diag_counts = diag_in(ev.t_fault_ns, max(t1_ns, t_end + 500_000_000))
    levels: dict[str, dict] = {}
    for _t, n, sts in diag:
        d = levels.setdefault(n, {"max_level": 0, "messages": []})
        d["max_level"] = max(d["max_level"], int(sts["level"]))
        if sts["level"] > OK and sts["message"] not in d["messages"]:
            d["messages"].append(sts["message"])
    rep: dict = {"diagnostics": levels}
    before = sorted(diag_in(0, ev.t_fault_ns), key=lambda d: d[0])
    counts = {}
    for node, key in ev.counters:
        v1 = [float(s_["values"][key]) for _t, n, s_ in diag_counts
              if n == node and key in s_["values"]]
        if not v1:
            continue
        v0 = [float(s_["values"][key]) for _t, n, s_ in before
              if n == node and key in s_["values"]]
        counts[f"{node} {key}"] = int(max(v1) - (v0[-1] if v0 else 0.0))
    for node, key in ev.peak_counters:
        peak = [float(s_["values"][key]) for _t, n, s_ in diag_counts
                if n == node and key in s_["values"]]
        counts[f"{node} max {key}"] = int(max(peak)) if peak else 0
    if counts:
        rep["node_counts"] = counts
    plant_last = [s_["values"] for _t, n, s_ in sorted(diag, key=lambda d: d[0])
                  if n == "plant"]
    if plant_last:
        v = plant_last[-1]
        rep["plant_counts"] = {k: v[k] for k in PLANT_COUNTERS if k in v}
    return rep


def _retune_figures(run, ev, s, u, a, watchdog_s: float) -> dict:
    """``retune``: from the new reference to the fault's end, the largest applied torque and
    step, the crank's final distance to the new reference, and the ticks the watchdog took."""
    w = (s >= ev.retuned["t_reference_ns"]) & (s < ev.t_end_ns)
    uw = u[w]
    out = {"retune_limits": ", ".join(f"{k}={v:g}" for k, v in ev.retuned["values"].items()),
           "retune_q_ref_rad": ev.retuned["q_ref_rad"]}
    if uw.size:
        out["retune_max_abs_tau_nm"] = float(np.max(np.abs(uw)))
        out["retune_max_dtau_nm"] = float(np.max(np.abs(np.diff(uw)))) if uw.size > 1 else 0.0
        out["retune_watchdog_periods"] = int(np.sum(~(a[w] <= watchdog_s + 1e-12)))
    ps = run.joint(topics.PLANT_STATE) if topics.PLANT_STATE in run.topics else None
    if ps is not None and len(ps):
        before = ps.stamp_ns < ev.t_end_ns
        if before.any():
            k = int(np.argmax(np.where(before, ps.stamp_ns, -1)))
            out["retune_q_error_rad"] = float(ps.position[k, 0] - ev.retuned["q_ref_rad"])
    return out


def format_report(reports: list[dict]) -> str:
    """The figures of :func:`fault_report` as text lines."""
    lines = []
    for r in reports:
        lines.append(f"fault {r['case']} at {r['t_fault_s']:.3f} s"
                     + (f" (error: {r['error']})" if r.get("error") else "")
                     + (f" (note: {r['notes']})" if r.get("notes") else "") + ":")
        for k in ("periods", "zero_torque_periods", "watchdog_periods", "max_command_age_s",
                  "first_watchdog_after_fault_s", "recovery_s", "on_time_fraction_after",
                  "dtau_at_resumption_nm", "max_dtau_after_recovery_nm",
                  "garbage_sent", "garbage_subscribers", "retune_limits", "retune_q_ref_rad",
                  "retune_max_abs_tau_nm", "retune_max_dtau_nm", "retune_watchdog_periods",
                  "retune_q_error_rad", "recorder_exit", "recorder_exit_after_s"):
            if r.get(k) is not None:
                v = r[k]
                lines.append(f"  {k}: {v:.4g}" if isinstance(v, float) else f"  {k}: {v}")
        if r.get("recovery_s") is None:
            lines.append("  recovery_s: not recovered within the window")
        for k, v in r.get("cpu_fraction", {}).items():
            lines.append(f"  cpu {k}: {100 * v:.1f} % of a core")
        for k, v in r.get("plant_counts", {}).items():
            lines.append(f"  plant {k}: {v}")
        for k, v in r.get("node_counts", {}).items():
            lines.append(f"  {k}: +{v}" if "max" not in k else f"  {k}: {v}")
        for k, why in r.get("refusals", {}).items():
            lines.append(f"  refused {k}: {why}")
        if "estimates" in r:
            lines.append(f"  estimates: {r['estimates']} (all finite: {r['estimates_finite']})")
        names = ("OK", "WARN", "ERROR", "STALE")
        for n, d in r.get("diagnostics", {}).items():
            lvl = names[d["max_level"]] if d["max_level"] < 4 else str(d["max_level"])
            msgs = "; ".join(d["messages"][:3])
            lines.append(f"  /diagnostics {n}: worst {lvl}" + (f" ({msgs})" if msgs else ""))
    return "\n".join(lines)
