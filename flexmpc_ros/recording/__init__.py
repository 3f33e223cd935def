"""rosbag2-compatible MCAP recordings, without rclpy.

Modules: :mod:`.topics` (topic names, types, joint names, QoS presets as plain data),
:mod:`.messages` (message dicts), :mod:`.cdr` (CDR encoding), :mod:`.msgdefs` (``ros2msg``
definitions and type hashes), :mod:`.qos` (rosbag2's QoS YAML), :mod:`.bag` (:class:`BagWriter`),
:mod:`.reader` (:func:`read_run`, :func:`iter_raw_messages`).
"""
