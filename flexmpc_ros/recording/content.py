"""What each topic carries, built from the math objects (shared by the in-process recorder and
the ROS 2 nodes, so both write the same messages).

Joint naming: ``q`` is always the crank angle at the motor (what the encoder reads, the paper's
q); ``q_erls`` is the ERLS generalized coordinate (the crank's chord angle with the default
``erls_zeroed='B_y'``, identical to ``q`` with ``'A_rotation'``); the elastic coordinates keep
the model's names (``u1``, ``u3`` ... ``uA``); ``u9_local`` / ``u10_local`` are the follower
mid-span displacements in the follower's frame.
"""
from __future__ import annotations

import numpy as np

from flexmpc_ros.recording import messages, topics


def measurement(stamp_ns: int, y) -> dict:
    """``/flexmpc/measurement``: position ``[q, u10_local]``."""
    return messages.joint_state(stamp_ns, topics.MEASUREMENT_NAMES, position=y)


def command(stamp_ns: int, tau_nm: float) -> dict:
    """``/flexmpc/torque_command``: effort ``[tau]``; stamp = the measurement answered."""
    return messages.joint_state(stamp_ns, topics.COMMAND_NAMES, effort=[tau_nm])


def reference(stamp_ns: int, q_ref_rad: float) -> dict:
    """``/flexmpc/reference``: position ``[q_ref]``."""
    return messages.joint_state(stamp_ns, topics.COMMAND_NAMES, position=[q_ref_rad])


def applied_command(stamp_ns: int, tau_applied_nm: float, age_s: float) -> dict:
    """``/flexmpc/applied_command``: effort ``[tau applied]``, position ``[age of the answered
    measurement, s]`` (NaN when no command has been applied yet)."""
    return messages.joint_state(
        stamp_ns, topics.COMMAND_NAMES, position=[age_s], effort=[tau_applied_nm]
    )


def plant_state_names(model) -> tuple[str, ...]:
    """Joint names of ``/flexmpc/plant_state`` for an :class:`ErlsModel`."""
    return ("q", "q_erls") + tuple(model.mesh.names) + ("u9_local", "u10_local")


def plant_state(stamp_ns: int, model, x, tau_applied_nm: float) -> dict:
    """``/flexmpc/plant_state``: the true state ``x`` of the plant model at ``stamp_ns``, with
    the torque applied from that instant as the effort of ``q``."""
    du, dq, u, q = model.split(x)
    q_enc = model.hub_angle(x)
    dq_enc = dq + (du[model.i_uA] if model.i_uA is not None else 0.0)
    pos = np.concatenate([[q_enc, q], u, [model.u_local(x, "u9"), model.u_local(x, "u10")]])
    vel = np.concatenate([[dq_enc, dq], du, [0.0, 0.0]])
    eff = np.zeros(pos.size)
    eff[0] = tau_applied_nm
    return messages.joint_state(stamp_ns, plant_state_names(model), pos, vel, eff)


def state_estimate_names(model, observer) -> tuple[str, ...]:
    """Joint names of ``/flexmpc/state_estimate``."""
    return ("q", "q_erls") + tuple(model.mesh.names) + tuple(observer.disturbance_names)


def state_estimate(stamp_ns: int, model, observer) -> dict:
    """``/flexmpc/state_estimate`` from the observer's ``x_hat`` (augmented model)."""
    xh = observer.x_hat
    nd = model.ndof
    ns = model.nstates
    x = xh[:ns]
    q_enc = model.hub_angle(x) if np.all(np.isfinite(x)) else float("nan")
    dq_enc = x[nd - 1] + (x[model.i_uA] if model.i_uA is not None else 0.0)
    d = xh[ns:]
    pos = np.concatenate([[q_enc, x[-1]], x[nd:-1], d])
    vel = np.concatenate([[dq_enc, x[nd - 1]], x[: nd - 1], np.zeros(d.size)])
    return messages.joint_state(stamp_ns, state_estimate_names(model, observer), pos, vel)
