"""flexmpc_ros: constrained MPC of a flexible four-link mechanism over ROS 2.

The math (``params``, ``model``, ``control``, ``sim``) imports numpy/scipy/osqp only.
"""

__version__ = "0.1.0"
