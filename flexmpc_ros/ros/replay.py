"""Replaying recordings onto the ROS 2 graph (as ``ros2 bag play``).

Every message of the recording (or of the chosen topics) is published again as raw CDR on its
topic, with the type and the QoS its publishers offered (``offered_qos_profiles`` of the
channel), at its original receive-time spacing divided by ``rate``. With ``clock=True`` the
recording's time is published on ``/clock`` (every 10 ms of recording time, and with every
replayed message; the recorded ``/clock`` is then not replayed), so that nodes with
``use_sim_time`` follow it. A recorded measurement stream can so drive an observer or a
controller node again.

The offline replay (no ROS) is :func:`flexmpc_ros.analysis.replay.replay_offline`, imported
here for the command line.
"""
from __future__ import annotations

import importlib
import math
import time
from collections.abc import Iterable

from ..analysis.replay import (  # noqa: F401  (the command line's entry points)
    REPLAY_PREFIX,
    THROUGH,
    ReplayError,
    replay_offline,
    scenario_from_metadata,
)
from ..recording.qos import qos_from_yaml
from ..recording.topics import CLOCK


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
    from .qos import qos, qos_from_dict

    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
        raise ReplayError(f"rate must be a positive number, got {rate!r}")
    wanted = None if topics is None else list(topics)
    msgs = list(iter_raw_messages(path, wanted))
    if clock:
        msgs = [m for m in msgs if m.topic != CLOCK]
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
        clock_pub = node.create_publisher(Clock, CLOCK, qos(CLOCK)) if clock else None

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
