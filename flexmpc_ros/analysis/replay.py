"""Replaying recordings offline: the recorded measurements through the control blocks, no ROS.

The recording's measurements are fed, in stamp order, through the block named by ``through``,
built from the recording's own run metadata exactly as ``build_blocks`` builds it, and stepped
by the control steps of :mod:`flexmpc_ros.sim.loop`
(:func:`~flexmpc_ros.sim.loop.replay_measurements`):

``observer``
    ``x_hat_k = observer.step(y_k, u_{k-1})`` with ``u_{k-1}`` the *recorded* command that
    answered the previous measurement; writes ``/flexmpc/replay/state_estimate``.
``mpc``
    the observer as above, then ``mpc.step(x_hat_k, r_k, u_prev=u_{k-1})`` (the recorded command
    was what the plant got); writes ``/flexmpc/replay/state_estimate`` and
    ``/flexmpc/replay/torque_command``.
``pid``
    ``pid.step(r_k, q_k, Ts)``; writes ``/flexmpc/replay/torque_command``.

A command missing from the recording is replaced as the observer node replaces one that does
not arrive: by the newest recorded command before it.

The output file holds every original message unchanged (same channels, types, QoS, times) plus
the new topics, whose messages carry the stamp of the measurement they answer, so the new and
the recorded estimates/commands can be compared sample by sample (the returned summary does:
largest differences).
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from ..recording import content, messages, topics
from ..recording.qos import qos_from_yaml

REPLAY_PREFIX = "/flexmpc/replay"
THROUGH = ("observer", "mpc", "pid")


class ReplayError(RuntimeError):
    """The recording cannot be replayed as asked (missing topics, unknown types ...)."""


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
    from ..sim.loop import replay_measurements

    if through not in THROUGH:
        raise ReplayError(f"--through must be one of {THROUGH}, got {through!r}")
    run = read_run(path)
    meas = run.joint(topics.MEASUREMENT)
    if len(meas) == 0:
        raise ReplayError(f"{path} has no {topics.MEASUREMENT} messages to replay")
    sc = scenario_from_metadata(run.metadata)
    sc = dataclasses.replace(sc, controller="pid" if through == "pid" else "mpc")
    for key, cfg in (controller_configs or {}).items():
        sc = dataclasses.replace(sc, **{key: cfg})
    blocks = build_blocks(sc, with_plant=False)

    order = np.argsort(meas.stamp_ns, kind="stable")
    m_stamp = meas.stamp_ns[order]
    i_q = meas.index("crank") if meas.has("crank") else 0
    # the vibration output the scenario's observer uses (a recording with one vibration
    # output names it follower_midspan)
    name = topics.MEASUREMENT_NAMES[sc.measured_index]
    if not meas.has(name):
        name = "follower_midspan"
    i_u = meas.index(name) if meas.has(name) else 1
    y_all = np.column_stack([meas.position[order, i_q], meas.position[order, i_u]])

    cmd = run.joint(topics.TORQUE_COMMAND)
    cmd_by_stamp: dict[int, float] = {}
    if len(cmd):
        ic = cmd.index("crank") if cmd.has("crank") else 0
        for s, tau in zip(cmd.stamp_ns.tolist(), cmd.effort[:, ic].tolist(), strict=True):
            cmd_by_stamp.setdefault(int(s), float(tau))
    if through in ("observer", "mpc") and not cmd_by_stamp:
        raise ReplayError(
            f"{path} has no {topics.TORQUE_COMMAND}: the observer needs the applied commands")

    ref = run.joint(topics.REFERENCE)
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
    new_est: list[tuple[int, dict]] = []
    estimates, new_cmd = replay_measurements(
        blocks, m_stamp.tolist(), y_all, cmd_by_stamp, q_ref_at, through)
    if blocks.observer is not None:
        layout = content.StateEstimateLayout(ErlsModel(sc.model), blocks.observer)
        est_names = layout.names
        for est in estimates:
            pos, vel = layout.arrays(est.x_hat)
            new_est.append((est.stamp_ns,
                            messages.joint_state(est.stamp_ns, layout.names, pos, vel)))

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
            bag.add_topic(topic, topics.JOINT_STATE, topics.default_qos(topics.STATE_ESTIMATE))
            for stamp, msg in new_est:
                bag.write(topic, msg, stamp, stamp)
            summary["outputs"][topic] = len(new_est)
        if new_cmd:
            topic = f"{REPLAY_PREFIX}/torque_command"
            bag.add_topic(topic, topics.JOINT_STATE, topics.default_qos(topics.TORQUE_COMMAND))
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
    est = run.joint(topics.STATE_ESTIMATE)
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
