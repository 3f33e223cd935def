"""observer_controller: ``observer_node`` and ``controller_node`` composed in one process.

The two stay separate rclpy nodes (own names, parameters, diagnostics; the observer still
publishes ``/flexmpc/state_estimate`` for the recorder and anyone else), sharing one process
and one executor. What they would send each other through the middleware they hand over
directly: each estimate (the state vector the controller would decode from the message) goes
to the controller before it is published, and each command to the observer right after it is
published. That saves a process (its executor, timers and middleware threads) and one hop on
the control path, so that measurement -> command costs one round trip through the middleware
plus the computation: the layout the launcher uses by default (``flexmpc run --layout
composed``). The timing rules stay those of the two nodes' control steps
(:mod:`flexmpc_ros.sim.loop`).

Parameters: one file for both, with a section per node (``/**/observer``, ``/**/controller``).
"""
from __future__ import annotations

import sys

from .controller_node import MpcNode
from .node import run_node
from .observer_node import ObserverNode


def compose():
    """The observer and the MPC nodes, wired to each other in-process."""
    box = {}
    observer = ObserverNode(
        estimate_sink=lambda stamp, x, tau: box["controller"].take_estimate(stamp, x, tau),
        local_commands=True)
    try:
        controller = MpcNode(local_input=True, command_sink=observer.note_command)
    except BaseException:
        observer.destroy_node()
        raise
    box["controller"] = controller
    return observer, controller


def main(args=None) -> int:
    """Entry point of the ``observer_controller`` executable."""
    return run_node(compose, args)


if __name__ == "__main__":
    sys.exit(main())
