"""Fault injection into a running graph (``flexmpc run --inject CASE[@T_S]``).

A :class:`FaultInjector` is given to :func:`flexmpc_ros.ros.launch.run_graph` as
``on_started``; it gets the :class:`~flexmpc_ros.ros.launch.ProcessSet` right after the plant
started and runs its faults in order, each at its time after the start (wall clock), blocking
the launcher's run loop meanwhile (so a killed node is replaced before the launcher looks):

- ``kill-controller`` / ``kill-observer``: SIGKILL to the node's process group; after
  ``down_s`` the same command line (same parameter file) is started again, at normal
  priority, and given its SCHED_FIFO priority once it reports on ``/diagnostics``;
- ``stop-controller-200ms``: SIGSTOP to the controller, SIGCONT 200 ms later;
- ``garbage-commands``: for ``down_s``, invalid commands on ``/flexmpc/torque_command`` at
  1 kHz (non-finite, wrong size, wrong joint name, malformed CDR), beside the controller's;
- ``garbage-measurements``: the same on ``/flexmpc/measurement`` beside the plant's (wrong
  size, wrong names, malformed CDR, and a NaN measurement stamped 1 s in the past);
- ``garbage-references``: for ``down_s``, invalid references on ``/flexmpc/reference`` at
  100 Hz (NaN, infinite, wrong name, two positions);
- ``sensor-nan``: the plant's ``sensor_fault`` parameter set to ``nan_both`` for ``down_s``
  (its measurements read NaN: a sensor dropout), through its parameter service;
- ``solver-trouble``: the controller's ``mpc.max_iter`` set to 1, ``mpc.warm_start`` to
  false and ``mpc.eps_abs``, ``mpc.eps_rel`` to 1e-15 and 0 for ``down_s`` (every QP stops
  unsolved: "maximum iterations reached"), then back;
- ``bad-parameters``: invalid run-time changes sent to the controller's parameter service one
  by one (a negative weight, a horizon, the mode, a non-finite limit, a wrong type, a soft
  limit with min > max): each must be refused with a reason, and the run goes on;
- ``retune``: valid limits of the MPC set at run time, then a reference step: the new limits
  must bound the move; the old values are set again after ``down_s``;
- ``disk-full``: the recorder's file may grow by 160 KiB more (RLIMIT_FSIZE): the recorder must
  say so and exit nonzero while the rest of the graph runs on;
- ``kill-plant`` (programmatic only: the run then fails): SIGKILL to the plant, then the CPU
  use of the observer and controller over ``cpu_window_s`` is measured from
  ``/proc/<pid>/stat`` and their ``/diagnostics`` statuses are kept.

The cases are one registry of case objects (:mod:`.cases`), the injector's participants are
in :mod:`.watcher`, the hook in :mod:`.injector`; :mod:`flexmpc_ros.analysis.faults` turns a
recording and the injector's events into figures (periods with zero torque, maximum command
age, recovery time, torque step at the resumption, diagnostics counts and levels).

Importing this package needs no rclpy.
"""
