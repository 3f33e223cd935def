"""Start the flexmpc graph as processes, run one scenario, stop everything, read the recording.

There is no ``ros2 launch`` here, so :func:`~.supervisor.run_graph` does its job:

1. **Isolation.** A ROS domain id is leased (given, or the first free one from 1..100): an
   exclusive ``flock`` on ``<tmp>/flexmpc_ros_domains/<id>.lock`` (so two runs on this machine
   never share one) and a probe that no foreign node is visible on it. Every process gets
   ``ROS_DOMAIN_ID`` and ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (``discovery="subnet"``
   leaves the range to the middleware default).
2. **Start.** Each node runs as ``python -m flexmpc_ros.ros.<node>`` in its own process group
   (``start_new_session``; and ``PR_SET_PDEATHSIG``, so a launcher killed with SIGKILL still
   takes them along), with its parameters in a YAML file (``--params-file``). Order: recorder,
   observer and controller (or the PID), plant. All parameters of the scenario go to every node
   that uses them, from one :class:`~flexmpc_ros.sim.closedloop.Scenario`, so the graph runs the
   same blocks as ``flexmpc simulate``.
3. **Connected.** A small launcher node publishes the reference (transient local) and reads
   ``/diagnostics``: every node reports, per topic, how many endpoints its publishers and
   subscriptions have *matched*. The graph is connected when each count equals what the graph
   table (:func:`~.topology.expected_matches`) says and the controller has the reference.
   Until then the plant does not step: it runs with ``start:=trigger`` and waits for the
   ``std_srvs/Trigger`` service ``/plant/start``, which the launcher calls once the graph is
   connected. A node that exits early fails the run with the tail of its stderr; a graph not
   connected within ``connect_timeout_s`` fails it naming the nodes and the endpoints still
   missing.
4. **Realtime scheduling.** In realtime mode, once connected, every thread of the node
   processes can be given a SCHED_FIFO priority (``rt_priority``: plant +2, observer/controller
   +1, recorder +0; ``flexmpc run`` does so by default where permitted), as a realtime
   deployment would; on this shared 2-core machine that is what keeps the 1 kHz loop on time.
5. **Run and stop.** The plant exits by itself after the scenario's duration (status 0); then
   observer/controller/PID get SIGINT, the recorder last (it drains its queues and closes the
   file). Each process that does not exit within its grace time gets SIGTERM, then SIGKILL. Every
   process started is stopped on every path (``try/finally``).
6. **Metrics** come from the recording (:func:`flexmpc_ros.analysis.runs.run_metrics`).

The modules: :mod:`.domain` (the lease), :mod:`.environment` (DDS environment and profile,
namespace arguments), :mod:`.processes` (start, SCHED_FIFO, CPU binding, stop),
:mod:`.topology` (nodes, layouts, expected endpoints, parameters per node),
:mod:`.params_file` (the ``--params-file`` YAML), :mod:`.params_cli` (``--param``),
:mod:`.launcher_node` (the launcher's node), :mod:`.supervisor` (:func:`run_graph`).
"""
from __future__ import annotations

from .domain import DomainLease, lease_domain
from .environment import FASTDDS_PROFILE, child_env, discovery_env, namespace_arguments
from .errors import LaunchError
from .params_cli import apply_scenario_overrides, declared_parameters, parse_param_overrides
from .params_file import write_params_file, yaml_value
from .processes import (
    RT_OFFSETS,
    NodeProcess,
    ProcessSet,
    cpu_plan,
    pin_cpus,
    set_realtime_priority,
)
from .supervisor import RunResult, run_graph
from .topology import (
    COMPOSED,
    LAYOUTS,
    MODULES,
    NODES,
    expected_matches,
    graph_nodes,
    graph_processes,
    node_parameters,
)

__all__ = [
    "COMPOSED", "FASTDDS_PROFILE", "LAYOUTS", "MODULES", "NODES", "RT_OFFSETS", "DomainLease",
    "LaunchError", "NodeProcess", "ProcessSet", "RunResult", "apply_scenario_overrides",
    "child_env", "cpu_plan", "declared_parameters", "discovery_env", "expected_matches",
    "graph_nodes", "graph_processes", "lease_domain", "namespace_arguments", "node_parameters",
    "parse_param_overrides", "pin_cpus", "run_graph", "set_realtime_priority",
    "write_params_file", "yaml_value",
]
