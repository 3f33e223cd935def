"""Replaying recordings: onto the ROS 2 graph (as ``ros2 bag play``), or offline through blocks.

Online (:func:`replay_online`): every message of the recording (or of the chosen topics) is
published again as raw CDR on its topic, with the type and the QoS its publishers offered
(``offered_qos_profiles`` of the channel), at its original receive-time spacing divided by
``rate``. With ``clock=True`` the recording's time is published on ``/clock`` (every 10 ms
of recording time, and with every replayed message; the recorded ``/clock`` is then not
replayed), so that nodes with ``use_sim_time`` follow it. A recorded measurement stream can so
drive an observer or a controller node again.

Offline (:func:`replay_offline`): no ROS. The recording's measurements are fed, in order,
through the block named by ``through``, built from the recording's own run metadata exactly as
``build_blocks`` builds it:

``observer``
    ``x_hat_k = observer.step(y_k, u_{k-1})`` with ``u_{k-1}`` the *recorded* command that
    answered the previous measurement; writes ``/flexmpc/replay/state_estimate``.
``mpc``
    the observer as above, then ``mpc.step(x_hat_k, r_k, u_prev=u_{k-1})`` (the recorded command
    was what the plant got); writes ``/flexmpc/replay/state_estimate`` and
    ``/flexmpc/replay/torque_command``.
``pid``
    ``pid.step(r_k, q_k, Ts)``; writes ``/flexmpc/replay/torque_command``.

The output file holds every original message unchanged (same channels, types, QoS, times) plus
the new topics, whose messages carry the stamp of the measurement they answer, so the new and
the recorded estimates/commands can be compared sample by sample (the returned summary does:
largest differences).
"""
from __future__ import annotations

import dataclasses
import importlib
import math
import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ..recording import content
from ..recording import topics as T
from ..recording.qos import qos_from_yaml

REPLAY_PREFIX = "/flexmpc/replay"
THROUGH = ("observer", "mpc", "pid")


class ReplayError(RuntimeError):
    """The recording cannot be replayed as asked (missing topics, unknown types ...)."""


# ---------------------------------------------------------------------- scenario of a bag
def scenario_from_metadata(md: dict):
    """The Scenario a recording was made with (its ``flexmpc_run`` metadata).

    The plain fields come from :func:`flexmpc_ros.sim.closedloop.scenario_from_dict`; the
    control period from ``dt_s``; the MPC, observer and PID configurations from their recorded
    dicts (unknown keys ignored, missing ones default). The model is the nominal one.

    Raises
    ------
    ReplayError
        If the metadata does not describe a valid scenario.
    """
    from ..control.mpc import MpcConfig
    from ..control.observer import ObserverConfig
    from ..control.pid import PidConfig
    from ..sim.closedloop import scenario_from_dict

    def config(cls, d):
        if not isinstance(d, dict):
            return None
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in names})

    try:
        sc = scenario_from_dict(md)
        kw = {}
        if isinstance(md.get("dt_s"), (int, float)):
            kw["control_dt_s"] = float(md["dt_s"])
        for key, cls in (("mpc", MpcConfig), ("observer", ObserverConfig), ("pid", PidConfig)):
            cfg = config(cls, md.get(key))
            if cfg is not None:
                kw[key] = cfg
        return dataclasses.replace(sc, **kw)
    except (TypeError, ValueError) as exc:
        raise ReplayError(f"the recording's metadata is not a valid scenario: {exc}") from None


# ---------------------------------------------------------------------- offline
def replay_offline(path, through: str, out, *, controller_configs=None) -> dict:
    """Feed a recording's measurements through ``through`` in-process and write ``out``.

    Parameters
    ----------
    path : path
        Recording with ``/flexmpc/measurement`` (and ``/flexmpc/torque_command`` for the
        observer's input) and the ``flexmpc_run`` metadata.
    through : {"observer", "mpc", "pid"}
    out : path
        Output recording (originals plus ``/flexmpc/replay/...``).
    controller_configs : dict, optional
        ``{"mpc": MpcConfig, "observer": ObserverConfig, "pid": PidConfig}`` replacing the
        recorded ones (what-if studies on recorded data).

    Returns
    -------
    dict
        ``through``, ``out``, ``measurements`` (count), ``outputs`` (per topic count), and
        ``max_abs_diff_*`` between the new and the recorded estimate/command at equal stamps
        (NaN when the recording has none to compare with).

    Raises
    ------
    ReplayError
        For an unknown block or a recording without the needed topics.
    """
    from ..model.erls import ErlsModel
    from ..recording.bag import BagWriter
    from ..recording.reader import iter_raw_messages, read_run
    from ..sim.closedloop import build_blocks

    if through not in THROUGH:
        raise ReplayError(f"--through must be one of {THROUGH}, got {through!r}")
    run = read_run(path)
    meas = run.joint(T.MEASUREMENT)
    if len(meas) == 0:
        raise ReplayError(f"{path} has no {T.MEASUREMENT} messages to replay")
    sc = scenario_from_metadata(run.metadata)
    sc = dataclasses.replace(sc, controller="pid" if through == "pid" else "mpc")
    for key, cfg in (controller_configs or {}).items():
        sc = dataclasses.replace(sc, **{key: cfg})
    blocks = build_blocks(sc, with_plant=False)
    dt_s = float(sc.control_dt_s)

    order = np.argsort(meas.stamp_ns, kind="stable")
    m_stamp = meas.stamp_ns[order]
    i_q = meas.index("crank") if meas.has("crank") else 0
    # the vibration output the scenario's observer uses (recordings before the two outputs
    # carry one, follower_midspan)
    name = T.MEASUREMENT_NAMES[sc.measured_index]
    if not meas.has(name):
        name = "follower_midspan"
    i_u = meas.index(name) if meas.has(name) else 1
    y_all = np.column_stack([meas.position[order, i_q], meas.position[order, i_u]])

    cmd = run.joint(T.TORQUE_COMMAND)
    cmd_by_stamp: dict[int, float] = {}
    if len(cmd):
        ic = cmd.index("crank") if cmd.has("crank") else 0
        for s, tau in zip(cmd.stamp_ns.tolist(), cmd.effort[:, ic].tolist(), strict=True):
            cmd_by_stamp.setdefault(int(s), float(tau))
    if through in ("observer", "mpc") and not cmd_by_stamp:
        raise ReplayError(
            f"{path} has no {T.TORQUE_COMMAND}: the observer needs the applied commands")

    ref = run.joint(T.REFERENCE)
    ref_t = ref_v = None
    if len(ref):
        ir = ref.index("crank") if ref.has("crank") else 0
        o = np.argsort(ref.stamp_ns, kind="stable")
        ref_t, ref_v = ref.stamp_ns[o], ref.position[o, ir]
    q_ref_default = sc.q_ref_rad

    def q_ref_at(stamp: int) -> float:
        if ref_t is None:
            return q_ref_default
        j = int(np.searchsorted(ref_t, stamp, side="right")) - 1
        return float(ref_v[max(j, 0)])

    est_names = None
    if blocks.observer is not None:
        nominal = ErlsModel(sc.model)
        est_names = content.state_estimate_names(nominal, blocks.observer)
    new_est: list[tuple[int, dict]] = []
    new_cmd: list[tuple[int, float]] = []
    prev_stamp = None
    for k in range(m_stamp.shape[0]):
        stamp = int(m_stamp[k])
        y = y_all[k]
        u_prev = 0.0 if prev_stamp is None else cmd_by_stamp.get(prev_stamp, math.nan)
        if through == "pid":
            new_cmd.append((stamp, blocks.pid.step(q_ref_at(stamp), float(y[0]), dt_s)))
        else:
            if not math.isfinite(u_prev):  # the recording lacks that command: predict only
                blocks.observer.step_predict_only(new_cmd[-1][1] if new_cmd else 0.0)
            else:
                blocks.observer.step(y, u_prev)
            new_est.append((stamp, content.state_estimate(stamp, nominal, blocks.observer)))
            if through == "mpc":
                up = u_prev if math.isfinite(u_prev) else None
                res = blocks.mpc.step(blocks.observer.x_hat, q_ref_at(stamp), up)
                new_cmd.append((stamp, res.tau_nm))
        prev_stamp = stamp

    # ---- write originals plus outputs
    out = Path(out)
    summary: dict = {"through": through, "source": str(path), "out": str(out),
                     "measurements": int(m_stamp.shape[0]), "outputs": {}}
    with BagWriter(out) as bag:
        md = dict(run.metadata)
        md.update({"replay_through": through, "replay_source": str(path)})
        bag.add_run_metadata(md)
        for name, data in run.all_metadata.items():
            if name != "flexmpc_run":
                bag.add_metadata(name, data)
        registered: set[str] = set()
        for m in iter_raw_messages(path):
            if m.topic not in registered:
                try:
                    qos = qos_from_yaml(m.offered_qos_profiles) or None
                except ValueError:
                    qos = None
                bag.add_topic(m.topic, m.type_name, qos)
                registered.add(m.topic)
            bag.write_raw(m.topic, m.data, m.log_time_ns, m.publish_time_ns)
        if new_est:
            topic = f"{REPLAY_PREFIX}/state_estimate"
            bag.add_topic(topic, T.JOINT_STATE, T.default_qos(T.STATE_ESTIMATE))
            for stamp, msg in new_est:
                bag.write(topic, msg, stamp, stamp)
            summary["outputs"][topic] = len(new_est)
        if new_cmd:
            topic = f"{REPLAY_PREFIX}/torque_command"
            bag.add_topic(topic, T.JOINT_STATE, T.default_qos(T.TORQUE_COMMAND))
            for stamp, tau in new_cmd:
                bag.write(topic, content.command(stamp, tau), stamp, stamp)
            summary["outputs"][topic] = len(new_cmd)

    # ---- agreement with the recorded outputs
    summary["max_abs_diff_command_nm"] = math.nan
    if new_cmd and cmd_by_stamp:
        d = [abs(tau - cmd_by_stamp[s]) for s, tau in new_cmd if s in cmd_by_stamp]
        summary["max_abs_diff_command_nm"] = float(max(d)) if d else math.nan
        summary["compared_commands"] = len(d)
    summary["max_abs_diff_estimate"] = math.nan
    est = run.joint(T.STATE_ESTIMATE)
    if new_est and len(est) and est_names is not None and est.names == tuple(est_names):
        rec = {int(s): (p, v) for s, p, v in zip(est.stamp_ns.tolist(), est.position,
                                                 est.velocity, strict=True)}
        diffs = []
        for s, msg in new_est:
            if s in rec:
                p, v = rec[s]
                diffs.append(max(float(np.max(np.abs(msg["position"] - p))),
                                 float(np.max(np.abs(msg["velocity"] - v)))))
        summary["max_abs_diff_estimate"] = float(max(diffs)) if diffs else math.nan
        summary["compared_estimates"] = len(diffs)
    return summary


# ---------------------------------------------------------------------- online
def _msg_class(type_name: str):
    pkg, _, name = type_name.replace("/msg/", "/").partition("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.msg"), name)
    except (ImportError, AttributeError):
        raise ReplayError(f"message type {type_name} is not installed") from None


def replay_online(path, *, rate: float = 1.0, topics: Iterable[str] | None = None,
                  clock: bool = False, delay_s: float = 0.5, domain_id: int | None = None,
                  wait_for_subscribers: float = 0.0, log=None) -> dict:
    """Publish a recording onto the ROS 2 graph with its original timing.

    Parameters
    ----------
    path : path
    rate : float
        Playback speed factor (> 0; 2 plays twice as fast).
    topics : iterable of str, optional
        Only these topics (default all).
    clock : bool
        Publish the recording's time on ``/clock`` (and skip a recorded ``/clock``).
    delay_s : float
        Wait this long after creating the publishers (discovery) before the first message.
    domain_id : int, optional
        ROS domain id (default: the environment's ``ROS_DOMAIN_ID``).
    wait_for_subscribers : float
        If > 0, wait up to this long until every publisher has a subscriber.

    Returns
    -------
    dict
        ``messages`` (published), ``per_topic`` counts, ``wall_s``, ``bag_span_s``,
        ``max_lag_ms`` (how late a message went out against its schedule).
    """
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rosgraph_msgs.msg import Clock

    from ..recording.reader import iter_raw_messages
    from .codec import CDR_LE, split_stamp
    from .common import qos, qos_from_dict

    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
        raise ReplayError(f"rate must be a positive number, got {rate!r}")
    wanted = None if topics is None else list(topics)
    msgs = list(iter_raw_messages(path, wanted))
    if clock:
        msgs = [m for m in msgs if m.topic != T.CLOCK]
    if not msgs:
        raise ReplayError(f"{path} has no messages" + (f" on {wanted}" if wanted else ""))
    msgs.sort(key=lambda m: m.log_time_ns)

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain_id,
               signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    import struct

    clk_struct = struct.Struct("<iI")
    try:
        node = rclpy.create_node("flexmpc_replay", context=ctx, start_parameter_services=False)
        ex = EventsExecutor(context=ctx)
        ex.add_node(node)
        pubs = {}
        for m in msgs:
            if m.topic in pubs:
                continue
            try:
                profiles = qos_from_yaml(m.offered_qos_profiles)
            except ValueError:
                profiles = []
            q = qos_from_dict(profiles[0]) if profiles else qos(m.topic)
            pubs[m.topic] = node.create_publisher(_msg_class(m.type_name), m.topic, q)
        clock_pub = node.create_publisher(Clock, T.CLOCK, qos(T.CLOCK)) if clock else None

        def spin_until(t_wall: float) -> None:
            while True:
                left = t_wall - time.perf_counter()
                if left <= 0:
                    return
                ex.spin_once(timeout_sec=min(left, 0.005) if left > 0.002 else 0.0)
                if left <= 0.002:
                    while time.perf_counter() < t_wall:
                        pass
                    return

        t_created = time.perf_counter()
        while time.perf_counter() - t_created < delay_s:
            ex.spin_once(timeout_sec=0.01)
        while wait_for_subscribers > 0 and time.perf_counter() - t_created < wait_for_subscribers:
            if all(p.get_subscription_count() > 0 for p in pubs.values()):
                break
            ex.spin_once(timeout_sec=0.01)
        t0_bag = msgs[0].log_time_ns
        t0 = time.perf_counter()
        counts: dict[str, int] = {}
        max_lag = 0.0
        next_clock = t0_bag
        for m in msgs:
            due = t0 + (m.log_time_ns - t0_bag) * 1e-9 / rate
            if clock_pub is not None:
                while next_clock < m.log_time_ns:  # /clock every 10 ms of recording time
                    spin_until(t0 + (next_clock - t0_bag) * 1e-9 / rate)
                    sec, nsec = split_stamp(next_clock)
                    clock_pub.publish(CDR_LE + clk_struct.pack(sec, nsec))
                    next_clock += 10_000_000
            spin_until(due)
            if clock_pub is not None:
                sec, nsec = split_stamp(m.log_time_ns)
                clock_pub.publish(CDR_LE + clk_struct.pack(sec, nsec))
            pubs[m.topic].publish(m.data)
            max_lag = max(max_lag, time.perf_counter() - due)
            counts[m.topic] = counts.get(m.topic, 0) + 1
        wall = time.perf_counter() - t0
        for p in pubs.values():  # give reliable subscribers a moment for the last messages
            p.wait_for_all_acked(rclpy.duration.Duration(seconds=0.2))
        ex.remove_node(node)
        ex.shutdown()
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    return {
        "messages": int(sum(counts.values())), "per_topic": counts, "wall_s": wall,
        "bag_span_s": (msgs[-1].log_time_ns - t0_bag) * 1e-9, "rate": rate,
        "max_lag_ms": max_lag * 1e3, "clock": clock,
    }
