"""Leasing a ROS domain id: a file lock per domain (or per namespace in it) and a probe.

Two runs on this machine never share a domain: each holds an exclusive ``flock`` on
``<tmp>/flexmpc_ros_domains/<id>.lock`` while it runs, and a free candidate is also probed for
foreign nodes (localhost discovery) before it is taken.
"""
from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path

from .environment import discovery_env
from .errors import LaunchError


class DomainLease:
    """An exclusively held ROS domain id (file lock), released by :meth:`release`."""

    def __init__(self, domain_id: int, fd: int | None):
        self.domain_id = domain_id
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                fcntl.flock(self._fd, fcntl.LOCK_UN)
                os.close(self._fd)
            self._fd = None

    def __enter__(self) -> DomainLease:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def _lock_dir() -> Path:
    d = Path(tempfile.gettempdir()) / "flexmpc_ros_domains"
    d.mkdir(parents=True, exist_ok=True)
    return d


def _lock_name(domain_id: int, namespace: str = "") -> str:
    """``<id>.lock`` for a whole domain, ``<id>_rig2.lock`` for namespace ``/rig2`` in it."""
    return f"{domain_id}{namespace.replace('/', '_')}.lock"


def _try_lock(domain_id: int, namespace: str = "") -> int | None:
    fd = os.open(_lock_dir() / _lock_name(domain_id, namespace), os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        os.close(fd)
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return None
        raise
    return fd


def lease_domain(domain_id: int | None = None, candidates: Iterable[int] = range(1, 101),
                 probe_s: float = 0.3, namespace: str = "") -> DomainLease:
    """Lease a domain id: the given one (locked, no probe), or the first free candidate.

    A candidate is free when its lock file can be locked and, with the lock held, no node is
    seen on it within ``probe_s`` (localhost discovery). A given id with a ``namespace`` locks
    only that namespace of the domain: graphs in other namespaces share the domain without
    crossing (their topics, clock and statuses are all under their namespace), so two
    ``flexmpc run --domain-id N --namespace ...`` of different namespaces run side by side.

    Raises
    ------
    LaunchError
        If the given id is out of range or in use by another run, or no candidate is free.
    """
    if domain_id is not None:
        if not (isinstance(domain_id, int) and 0 <= domain_id <= 232):
            raise LaunchError(f"domain id must be an integer in 0..232, got {domain_id!r}")
        fd = _try_lock(domain_id, namespace)
        if fd is None:
            where = f"namespace {namespace} of domain id" if namespace else "domain id"
            raise LaunchError(f"{where} {domain_id} is in use by another flexmpc run")
        return DomainLease(domain_id, fd)
    own = os.environ.get("ROS_DOMAIN_ID", "0")
    for cand in candidates:
        if str(cand) == own:
            continue
        fd = _try_lock(cand)
        if fd is None:
            continue
        if probe_s > 0 and _nodes_visible(cand, probe_s):
            os.close(fd)
            continue
        return DomainLease(cand, fd)
    raise LaunchError("no free ROS domain id found (all of 1..100 are in use)")


def _nodes_visible(domain_id: int, probe_s: float) -> bool:
    import rclpy

    with discovery_env("localhost"):
        ctx = rclpy.Context()
        rclpy.init(context=ctx, domain_id=domain_id,
                   signal_handler_options=rclpy.signals.SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node("flexmpc_domain_probe", context=ctx,
                                 enable_rosout=False, start_parameter_services=False)
        try:
            deadline = time.monotonic() + probe_s
            while time.monotonic() < deadline:
                others = [n for n, _ in node.get_node_names_and_namespaces()
                          if n != "flexmpc_domain_probe"]
                if others:
                    return True
                time.sleep(0.05)
            return False
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
