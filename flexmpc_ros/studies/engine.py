"""Running a study's missing points on ``dask.distributed``.

:class:`DaskSession` (and :func:`dask_client`) gives a client of an embedded
:class:`distributed.LocalCluster` (one single-threaded worker process per core: the closed
loop is Python and numba code that holds the GIL between kernel calls) or of an existing
cluster at ``tcp://HOST:PORT``.
:func:`run_points` submits every point the store lacks, under the task key
``flexmpc-point-<key>``, and stores each result on the client as it arrives, so results reach
the disk of the machine that runs the sweep whatever the cluster's file systems. Dask
recomputes the tasks of a worker that dies (up to ``distributed.scheduler.allowed-failures``
times per task); a client that dies leaves the stored results, and the next run submits the
rest.
"""
from __future__ import annotations

import logging
import os
import sys
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass

from flexmpc_ros.studies.evaluate import evaluate, warm_up
from flexmpc_ros.studies.points import Point
from flexmpc_ros.studies.store import ResultStore

#: Seconds to wait for an existing scheduler to answer.
CONNECT_TIMEOUT_S = 20.0
#: Dask task key of a point.
TASK_PREFIX = "flexmpc-point-"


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
    (closing a LocalCluster mostly waits for its worker processes to end).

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


def _progress(total: int, initial: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="pt", file=sys.stderr,
                disable=not enabled, dynamic_ncols=True, smoothing=0.1)


def run_points(points: list[Point], store: ResultStore, client, *, desc: str = "sweep",
               progress: bool = True, on_result=None) -> RunStats:
    """Compute the points of ``points`` missing from ``store`` on ``client``'s cluster.

    The workers present are warmed up first (:func:`~flexmpc_ros.studies.evaluate.warm_up`,
    in parallel; ``RunStats.warm_up_s``, not part of ``wall_s``), so that the progress bar's
    rate and time left are those of the points. Each result is added to ``store`` as its task
    finishes (then ``on_result(point, row)``
    is called, if given). A point whose simulation raises stops the run with
    :class:`PointFailed` naming it, after the other tasks are cancelled; what completed stays
    stored.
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
    by_key = {TASK_PREFIX + p.key: p for p in missing}
    futures = [client.submit(evaluate, p.scenario, key=TASK_PREFIX + p.key, pure=False)
               for p in missing]
    try:
        for fut in as_completed(futures):
            p = by_key[fut.key]
            if fut.status == "error":
                exc = fut.exception()
                raise PointFailed(f"{p.origin} (key {p.key}) failed: {exc!r}") from exc
            row = fut.result()
            store.add(p.key, row)
            fut.release()
            bar.update(1)
            if on_result is not None:
                on_result(p, row)
    except BaseException:
        client.cancel(futures)
        raise
    finally:
        bar.close()
    return RunStats(len(points), n_before, len(missing), time.perf_counter() - t0, n_workers,
                    info.get("address", ""), t_warm)
