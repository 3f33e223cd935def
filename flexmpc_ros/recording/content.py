"""What each topic carries, built from the math objects (shared by the in-process recorder and
the ROS 2 nodes, so both write the same messages).

Joint naming: ``q`` is always the crank angle at the motor (what the encoder reads, the paper's
q); ``q_erls`` is the ERLS generalized coordinate (the crank's chord angle with the default
``erls_zeroed='B_y'``, identical to ``q`` with ``'A_rotation'``); the elastic coordinates keep
the model's names (``u1``, ``u3`` ... ``uA``); ``u9_local`` / ``u10_local`` are the follower
mid-span displacements in the follower's frame.
"""
from __future__ import annotations

import math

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


def plant_state_names(model) -> tuple[str, ...]:
    """Joint names of ``/flexmpc/plant_state`` for an :class:`ErlsModel` (the last one is the
    applied command, :data:`flexmpc_ros.recording.topics.COMMAND_JOINT`)."""
    return (("q", "q_erls") + tuple(model.mesh.names) + ("u9_local", "u10_local")
            + (topics.COMMAND_JOINT,))


class PlantStateLayout:
    """Where each entry of ``/flexmpc/plant_state`` comes from in the plant's state ``x``.

    Index arrays computed once, so that a 1 kHz publisher builds the arrays with a gather
    instead of per-entry Python.
    """

    def __init__(self, model):
        n = model.n_elastic
        self.model = model
        self.names = plant_state_names(model)
        self._pos = np.r_[2 * n + 1, 2 * n + 1, n + 1:2 * n + 1]     # q, q, u
        self._vel = np.r_[n, n, 0:n]                                 # dq, dq, du
        iua = model.i_uA
        self._ua = None if iua is None else (n + 1 + iua, iua)       # uA and its rate
        self._size = n + 5

    def arrays(self, x, tau_applied_nm: float, midspan_local=None, age_s: float = math.nan,
               latency_s: float = math.nan, applied: bool = True):
        """``(position, velocity, effort)`` at ``x``; ``midspan_local`` = ``(u9_local,
        u10_local)`` if the caller has them (else computed from ``x``); ``age_s`` and
        ``latency_s`` of the applied command (NaN: none applied yet, or not measured).
        ``applied=False``: no period follows this state (the end of a run), the command joint
        is all NaN."""
        pos = np.empty(self._size)
        vel = np.zeros(self._size)
        eff = np.zeros(self._size)
        k = self._size - 3
        pos[:k] = x[self._pos]
        vel[:k] = x[self._vel]
        if self._ua is not None:
            pos[0] += x[self._ua[0]]
            vel[0] += x[self._ua[1]]
        pos[k:k + 2] = self.model.midspan_local(x) if midspan_local is None else midspan_local
        pos[-1] = age_s
        vel[-1] = latency_s
        eff[0] = eff[-1] = tau_applied_nm
        if not applied:
            pos[-1] = vel[-1] = eff[-1] = math.nan
        return pos, vel, eff


def plant_state(stamp_ns: int, model, x, tau_applied_nm: float, layout=None,
                age_s: float = math.nan, applied: bool = True) -> dict:
    """``/flexmpc/plant_state``: the true state ``x`` of the plant model at ``stamp_ns``, with
    the torque applied from that instant as the effort of ``q``, and the applied command
    (``age_s`` of the measurement it answers) as the ``crank_command`` joint."""
    layout = layout or PlantStateLayout(model)
    pos, vel, eff = layout.arrays(x, tau_applied_nm, age_s=age_s, applied=applied)
    return messages.joint_state(stamp_ns, layout.names, pos, vel, eff)


def state_estimate_names(model, observer) -> tuple[str, ...]:
    """Joint names of ``/flexmpc/state_estimate``."""
    return ("q", "q_erls") + tuple(model.mesh.names) + tuple(observer.disturbance_names)


class StateEstimateLayout:
    """Where each entry of ``/flexmpc/state_estimate`` comes from in the observer's ``x_hat``
    (plant states, then the disturbance states); index arrays computed once."""

    def __init__(self, model, observer):
        nd = model.ndof
        ns = model.nstates
        n_d = observer.nstates - ns
        self.names = state_estimate_names(model, observer)
        self._pos = np.r_[ns - 1, ns - 1, nd:ns - 1, ns:ns + n_d]     # q, q, u, d
        self._vel = np.r_[nd - 1, nd - 1, 0:nd - 1]                  # dq, dq, du
        iua = model.i_uA
        self._ua = None if iua is None else (nd + iua, iua)
        self._ns = ns
        self._size = len(self.names)

    def arrays(self, x_hat):
        """``(position, velocity)`` of the estimate ``x_hat``; the encoder angle is NaN when
        the plant part of the estimate is not finite."""
        pos = x_hat[self._pos]
        vel = np.zeros(self._size)
        vel[:self._vel.size] = x_hat[self._vel]
        if self._ua is not None:
            pos[0] += x_hat[self._ua[0]]
            vel[0] += x_hat[self._ua[1]]
        if not np.isfinite(x_hat[:self._ns].sum()):
            pos[0] = float("nan")
        return pos, vel


def state_estimate(stamp_ns: int, model, observer, layout=None) -> dict:
    """``/flexmpc/state_estimate`` from the observer's ``x_hat`` (augmented model)."""
    layout = layout or StateEstimateLayout(model, observer)
    pos, vel = layout.arrays(observer.x_hat)
    return messages.joint_state(stamp_ns, layout.names, pos, vel)
