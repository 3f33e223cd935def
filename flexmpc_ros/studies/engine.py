"""Running a study's missing points on ``dask.distributed``.

:class:`DaskSession` (and :func:`dask_client`) gives a client of an embedded
:class:`distributed.LocalCluster` (one single-threaded worker process per core: the closed
loop is Python and numba code that holds the GIL between kernel calls) or of an existing
cluster at ``tcp://HOST:PORT``. :func:`run_points` submits every point the store lacks and
stores each result on the client as its task returns, so results reach the disk of the
machine that runs the sweep whatever the cluster's file systems. Short points go several to a
task (:func:`group_points`): Dask's own work per task, most of it on the client's process
where the embedded scheduler runs, would otherwise take a share of the cores comparable to a
short point's. Dask recomputes the tasks of a worker that dies (up to
``distributed.scheduler.allowed-failures`` times per task); a client that dies leaves the
stored results, and the next run submits the rest.
"""
from __future__ import annotations

import hashlib
import logging
import os
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass

from flexmpc_ros.studies.evaluate import PointError, evaluate_all, warm_up
from flexmpc_ros.studies.points import Point
from flexmpc_ros.studies.store import ResultStore

#: Seconds to wait for an existing scheduler to answer.
CONNECT_TIMEOUT_S = 20.0
#: Dask task key of a task of points: the prefix, then a hash of the points' keys.
TASK_PREFIX = "flexmpc-points-"
#: Simulated time a task of short points adds up to [s]: about 0.35 s of a worker's CPU at
#: 1 kHz (S0's 1 s point takes about 0.09 s), against Dask's few milliseconds per task.
TASK_SIMULATED_S = 4.0
#: Tasks per worker a study is split into at least, so that its last tasks still spread over
#: the workers (one point per task when a study has fewer points than that).
MIN_TASKS_PER_WORKER = 8


class PointFailed(RuntimeError):
    """A point's simulation raised; the message names the point."""


@dataclass
class RunStats:
    """What one run of a study did."""

    n_points: int
    n_stored_before: int
    n_computed: int
    wall_s: float
    n_workers: int
    scheduler: str
    warm_up_s: float = 0.0

    @property
    def rate_per_s(self) -> float:
        return self.n_computed / self.wall_s if self.wall_s > 0 else 0.0


class DaskSession:
    """A ``distributed.Client``: of ``scheduler`` (``tcp://HOST:PORT``) if given, else of a
    new LocalCluster of ``n_workers`` processes (default: one per CPU) that the session owns
    and closes.

    :meth:`close_behind` closes it in a thread, for a caller with other work to do meanwhile
    (closing a LocalCluster waits about 0.3 s for its processes to end, using no CPU).

    Raises
    ------
    ConnectionError
        The scheduler did not answer within :data:`CONNECT_TIMEOUT_S`.
    """

    def __init__(self, scheduler: str | None = None, n_workers: int | None = None):
        from distributed import Client, LocalCluster

        self.cluster = None
        if scheduler is not None:
            try:
                self.client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
            except OSError as exc:
                raise ConnectionError(f"--scheduler {scheduler}: cannot connect: {exc}") \
                    from exc
            return
        n = n_workers or os.cpu_count() or 1
        self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                    dashboard_address=None, silence_logs=logging.ERROR)
        try:
            self.client = Client(self.cluster)
        except BaseException:
            self.cluster.close()
            raise

    def close(self) -> None:
        """Close the client, then the cluster if the session started it."""
        try:
            self.client.close()
        finally:
            if self.cluster is not None:
                self.cluster.close()

    def close_behind(self) -> threading.Thread:
        """Start :meth:`close` in a thread and return it (join it before the process ends)."""
        t = threading.Thread(target=self.close, name="dask-session-close")
        t.start()
        return t

    def __enter__(self) -> DaskSession:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@contextmanager
def dask_client(scheduler: str | None = None, n_workers: int | None = None):
    """The client of a :class:`DaskSession`, closed on exit."""
    with DaskSession(scheduler, n_workers) as session:
        yield session.client


def group_points(points: list[Point], n_workers: int) -> list[list[Point]]:
    """``points`` in order, in groups of one task each: consecutive points up to
    :data:`TASK_SIMULATED_S` of simulated time together (a longer point alone), and no more
    per group than leaves :data:`MIN_TASKS_PER_WORKER` tasks per worker."""
    cap = max(1, len(points) // (MIN_TASKS_PER_WORKER * max(1, n_workers)))
    groups: list[list[Point]] = []
    total = 0.0
    for p in points:
        d = float(p.scenario.duration_s)
        if groups and len(groups[-1]) < cap and total + d <= TASK_SIMULATED_S:
            groups[-1].append(p)
            total += d
        else:
            groups.append([p])
            total = d
    return groups


def _task_key(group: list[Point]) -> str:
    h = hashlib.sha256("\n".join(p.key for p in group).encode()).hexdigest()[:24]
    return f"{TASK_PREFIX}{h}"


def _progress(total: int, initial: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="pt", file=sys.stderr,
                disable=not enabled, dynamic_ncols=True, smoothing=0.1)


def run_points(points: list[Point], store: ResultStore, client, *, desc: str = "sweep",
               progress: bool = True, on_result=None) -> RunStats:
    """Compute the points of ``points`` missing from ``store`` on ``client``'s cluster.

    The workers present are warmed up first (:func:`~flexmpc_ros.studies.evaluate.warm_up`,
    in parallel; ``RunStats.warm_up_s``, not part of ``wall_s``), so that the progress bar's
    rate and time left are those of the points. The missing points go to the cluster in
    tasks of :func:`group_points`; each point's result is added to ``store`` as its task
    returns (then ``on_result(point, row)`` is called, if given). A point whose simulation
    raises stops the run with :class:`PointFailed` naming it, after the other tasks are
    cancelled; what completed stays stored.
    """
    from distributed import as_completed

    missing = [p for p in points if p.key not in store]
    n_before = len(points) - len(missing)
    t_warm = time.perf_counter()
    if missing:
        client.run(warm_up, on_error="ignore")  # a worker lost here is Dask's to replace
    t_warm = time.perf_counter() - t_warm
    t0 = time.perf_counter()
    info = client.scheduler_info()
    n_workers = len(info.get("workers", {}))
    bar = _progress(len(points), n_before, desc, progress)
    groups = {_task_key(g): g for g in group_points(missing, n_workers)}
    futures = [client.submit(evaluate_all, [p.scenario for p in g], key=key, pure=False)
               for key, g in groups.items()]
    try:
        for fut in as_completed(futures):
            group = groups[fut.key]
            if fut.status == "error":
                exc = fut.exception()
                if isinstance(exc, PointError):
                    p = group[exc.index]
                    raise PointFailed(f"{p.origin} (key {p.key}) failed: {exc.message}") \
                        from exc
                raise PointFailed(f"the task of {group[0].origin} and {len(group) - 1} more "
                                  f"points failed: {exc!r}") from exc
            rows = fut.result()
            fut.release()
            for p, row in zip(group, rows, strict=True):
                store.add(p.key, row)
                if on_result is not None:
                    on_result(p, row)
            bar.update(len(group))
    except BaseException:
        client.cancel(futures)
        raise
    finally:
        bar.close()
    return RunStats(len(points), n_before, len(missing), time.perf_counter() - t0, n_workers,
                    info.get("address", ""), t_warm)
