"""The node base of every flexmpc node and the process entry point.

- :class:`FlexNode` is a node the :func:`run_node` loop can stop.
- :func:`run_node` is the Jazzy ``main`` pattern (init, EventsExecutor, spin, interrupt
  handling, destroy, try_shutdown). SIGINT and SIGTERM both shut the context down; the loop
  then leaves the executor and the node's ``close()`` runs. ``EventsExecutor.spin()`` of this
  rclpy (7.1) does not return after a signal (it spins at full CPU), so the loop runs
  ``spin_until_future_complete(done, timeout_sec=0.1)``.
"""
from __future__ import annotations

import contextlib
import gc
import inspect
import os
import sys
import time
from collections.abc import Callable

import rclpy
from rclpy.duration import Duration
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.task import Future

#: Exit status of a node whose parameters were refused at start or which failed to set up.
EXIT_START_FAILURE = 1

#: Operating modes of the graph: lockstep (simulated time) and realtime (1 kHz wall clock).
MODES = ("lockstep", "realtime")


def with_message_info(fn: Callable[[object, dict], None]):
    """A subscription callback that gets the message and its message info (a dict with
    ``source_timestamp``, ``received_timestamp`` [ns], ...), under any executor.

    rclpy passes the message info to a callback whose signature takes two arguments.
    ``SingleThreadedExecutor`` then calls ``callback(msg, info)``; the ``EventsExecutor`` of
    rclpy 7.1 (Jazzy) calls ``callback((msg, info))``, one tuple. The wrapper takes both forms.
    """
    def call(*args):
        if len(args) == 1:
            args = args[0]
        fn(args[0], args[1])

    call.__signature__ = inspect.Signature([
        inspect.Parameter("msg", inspect.Parameter.POSITIONAL_ONLY),
        inspect.Parameter("info", inspect.Parameter.POSITIONAL_ONLY),
    ])
    return call


def wall_ns() -> int:
    """System (ROS wall) time [ns], the clock of realtime stamps."""
    return time.time_ns()


# ---------------------------------------------------------------------- entry point
class FlexNode(Node):
    """A node the :func:`run_node` loop can stop.

    ``finished`` ends the loop, ``exit_code`` is the process status, :meth:`request_stop` is
    called on SIGINT/SIGTERM (default: finish at once; the recorder first drains its queues),
    :meth:`close` releases resources after the loop (the context is still valid, so a node may
    publish a last status there).
    """

    exit_code: int = 0
    stop_requested: bool = False
    _done: Future | None = None

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.t_created = time.monotonic()

    def input_age_s(self, last_rx: float | None) -> tuple[float, bool]:
        """Seconds since the last input (``last_rx``, monotonic) or, if none came yet, since
        the node was created; and whether one came."""
        if last_rx is None:
            return time.monotonic() - self.t_created, False
        return time.monotonic() - last_rx, True

    @property
    def done_future(self) -> Future:
        """Completed when the node is finished (the executor then returns at once)."""
        if self._done is None:
            self._done = Future()
        return self._done

    @property
    def finished(self) -> bool:
        return self._done is not None and self._done.done()

    @finished.setter
    def finished(self, value: bool) -> None:
        if value and not self.done_future.done():
            self.done_future.set_result(True)

    def request_stop(self) -> None:
        """A stop signal arrived: finish (override to drain first)."""
        self.stop_requested = True
        self.finished = True

    def close(self) -> None:
        """Release resources (files, a last diagnostics message)."""


def run_node(factory: Callable[[], FlexNode | tuple[FlexNode, ...]],
             args: list[str] | None = None) -> int:
    """Run one node, or several nodes composed in one process, until they finish or
    SIGINT/SIGTERM arrives.

    Parameters
    ----------
    factory : callable
        Builds the node, or a tuple of nodes that share this process and its executor (after
        ``rclpy.init``). A ``ValueError`` or ``OSError`` raised there is a start failure: its
        message goes to stderr and the exit status is :data:`EXIT_START_FAILURE`.
    args : list of str, optional
        Command-line arguments (``--ros-args ...``); default ``sys.argv``.

    Returns
    -------
    int
        Exit status: the first nonzero ``exit_code`` of the nodes (0 unless one failed).

    Notes
    -----
    The process installs its own SIGINT/SIGTERM handlers (rclpy's are disabled with
    ``SignalHandlerOptions.NO``): the first signal calls ``request_stop()`` of every node and
    the loop runs on until all of them say ``finished`` (so the recorder can take what is still
    queued); a second signal stops at once. The handler runs in the main thread, at most 0.1 s
    after the signal (the executor returns to Python at least that often).
    """
    import signal

    from rclpy.experimental import EventsExecutor
    from rclpy.signals import SignalHandlerOptions

    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    except Exception as exc:  # noqa: BLE001 - rcl rejects the --ros-args: say why, exit nonzero
        print(f"{_prog()}: cannot start: {exc}", file=sys.stderr, flush=True)
        return EXIT_START_FAILURE
    nodes: tuple[FlexNode, ...] = ()
    hits = {"n": 0}

    def on_signal(signum, _frame):
        hits["n"] += 1
        if not nodes or hits["n"] > 1:
            raise KeyboardInterrupt
        for n in nodes:
            n.request_stop()

    def exit_code() -> int:
        return next((n.exit_code for n in nodes if n.exit_code), 0)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    rc = 0
    try:
        try:
            made = factory()
            nodes = made if isinstance(made, tuple) else (made,)
        except (ValueError, OSError) as exc:
            print(f"{_prog()}: cannot start: {exc}", file=sys.stderr, flush=True)
            return EXIT_START_FAILURE
        executor = EventsExecutor()
        for n in nodes:
            executor.add_node(n)
        # what exists now lives as long as the nodes: keep it out of the collector's scans
        # (shorter pauses in the 1 kHz loop)
        gc.freeze()
        while rclpy.ok():
            pending = [n for n in nodes if not n.finished]
            if not pending:
                break
            # the executor's own loop (cheaper per event than spin_once from Python); the
            # timeout hands control back so that a signal handler can run
            executor.spin_until_future_complete(pending[0].done_future, timeout_sec=0.1)
        rc = exit_code()
    except (KeyboardInterrupt, ExternalShutdownException):
        rc = exit_code()
    finally:
        try:
            _wait_for_acks(nodes)
            for n in nodes:
                try:
                    n.close()
                finally:
                    n.destroy_node()
        finally:
            rclpy.try_shutdown()
            for s, h in old.items():
                signal.signal(s, h)
    return rc


#: How long a process that stops waits, over all its publishers, for its reliable readers to
#: acknowledge what it published [s].
ACK_WAIT_S = 1.0


def _wait_for_acks(nodes) -> None:
    """Before a node's writers go away, let its reliable readers take what they still lack.

    A reader that fell behind (the recorder on a loaded machine) is repaired by resends from the
    writer's history; once the process exits that history is gone and the tail of the run would
    be lost from the recording without any reader noticing. Bounded by :data:`ACK_WAIT_S` in
    all, so a dead reader cannot hold a stop up.
    """
    deadline = time.monotonic() + ACK_WAIT_S
    for n in nodes:
        for pub in list(n.publishers):
            left = deadline - time.monotonic()
            if left <= 0:
                return
            with contextlib.suppress(Exception):
                pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))


def close_node(executor, node, context) -> None:
    """Take ``node`` out of ``executor``, shut the executor down, destroy the node (each step
    best effort) and shut ``context`` down.

    The executor holds the node: without shutting it down the participant (and its
    publishers) outlive the context, and later runs on the domain still see them.
    """
    with contextlib.suppress(Exception):
        executor.remove_node(node)
    with contextlib.suppress(Exception):
        executor.shutdown()
    with contextlib.suppress(Exception):
        node.destroy_node()
    rclpy.try_shutdown(context=context)


def _prog() -> str:
    return os.path.basename(sys.argv[0]) if sys.argv and sys.argv[0] else "flexmpc node"
