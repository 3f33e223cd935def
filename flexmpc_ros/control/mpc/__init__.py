r"""Constrained linear MPC of the crank torque (paper, Section 5), solved with OSQP.

The controller predicts with a discrete :class:`~flexmpc_ros.model.linear.LinearSystem`
(the observer's augmented model, eq. 16-18) and optimizes the torque *moves*
:math:`\Delta\tau(k+j) = \tau(k+j) - \tau(k+j-1)`, :math:`j = 0 \dots H_c-1`; after the control
horizon the torque is held. The modules follow the algorithm:

``config``
    :class:`MpcConfig`: horizons, weights, limits, terminal cost, OSQP settings, presets.
``prediction``
    The stacked predictions :math:`\mathcal{Y} = \Psi\,\hat x + \Upsilon\,\tau(k-1) +
    \Theta\,\Delta\mathcal{U}` (Maciejowski, eq. 25), with the one-period delay model.
``terminal``
    The terminal cost: the cost-to-go of an unconstrained infinite-horizon LQ tail.
``qp``
    The quadratic program (cost, soft and hard constraints, decision-vector layout), the
    per-step vector kernels and its closed form when no constraint is active.
``backend``
    The OSQP problem: set up once, vectors updated each step, warm-started, status checked.
``controller``
    :class:`MpcController`: the step (the QP's unconstrained minimizer when it meets every
    constraint, OSQP otherwise) and its fallback (a failed solve, a rejected update or a
    non-finite result applies the next move of the last successful plan, clamped to the
    limits).
"""
from flexmpc_ros.control.mpc.backend import OSQP_INFTY
from flexmpc_ros.control.mpc.config import (
    LIMIT_FIELDS,
    QP_VARIABLES,
    SOLVER_FIELDS,
    TERMINAL_COSTS,
    WEIGHT_FIELDS,
    MpcConfig,
)
from flexmpc_ros.control.mpc.controller import CLOSED_FORM_STATUS, MpcController, MpcResult
from flexmpc_ros.control.mpc.prediction import prediction_maps, prediction_matrices
from flexmpc_ros.control.mpc.terminal import (
    TERMINAL_STATE_REG,
    plant_state_indices,
    rest_state,
    terminal_lqr_weight,
)

__all__ = [
    "CLOSED_FORM_STATUS",
    "LIMIT_FIELDS",
    "OSQP_INFTY",
    "QP_VARIABLES",
    "SOLVER_FIELDS",
    "TERMINAL_COSTS",
    "TERMINAL_STATE_REG",
    "WEIGHT_FIELDS",
    "MpcConfig",
    "MpcController",
    "MpcResult",
    "plant_state_indices",
    "prediction_maps",
    "prediction_matrices",
    "rest_state",
    "terminal_lqr_weight",
]
