"""What each topic carries, built from the math objects (shared by the in-process recorder and
the ROS 2 nodes, so both write the same messages).

Joint naming: ``q`` is always the crank angle at the motor (what the encoder reads, the paper's
q); ``q_erls`` is the ERLS generalized coordinate of the chart in use (``erls_chart``, an index
into :data:`flexmpc_ros.params.ERLS_CHOICES`: the crank's chord angle with ``B_y`` or ``B_x``,
identical to ``q`` with ``A_rotation``); the elastic coordinates keep the mesh's names (``u1`` ...
``uA``, the chart's zeroed one 0); ``u9_local`` / ``u10_local`` are the follower mid-span
displacements in the chart's follower frame, ``u10_erls`` / ``u10_chord`` the two vibration
outputs (docs/model.md).
"""
from __future__ import annotations

import math

import numpy as np

from flexmpc_ros.params import ERLS_CHOICES
from flexmpc_ros.recording import messages, topics


def measurement(stamp_ns: int, y) -> dict:
    """``/flexmpc/measurement``: position ``[q, u10_erls, u10_chord]``."""
    return messages.joint_state(stamp_ns, topics.MEASUREMENT_NAMES, position=y)


def command(stamp_ns: int, tau_nm: float) -> dict:
    """``/flexmpc/torque_command``: effort ``[tau]``; stamp = the measurement answered."""
    return messages.joint_state(stamp_ns, topics.COMMAND_NAMES, effort=[tau_nm])


def reference(stamp_ns: int, q_ref_rad: float) -> dict:
    """``/flexmpc/reference``: position ``[q_ref]``."""
    return messages.joint_state(stamp_ns, topics.COMMAND_NAMES, position=[q_ref_rad])


def plant_state_names(model) -> tuple[str, ...]:
    """Joint names of ``/flexmpc/plant_state`` for an :class:`ErlsModel`'s mesh: the encoder
    angle, the ERLS angle, every elastic coordinate of the mesh (the chart's zeroed one is 0),
    the mid-span outputs, the chart in use, and the applied command
    (:data:`flexmpc_ros.recording.topics.COMMAND_JOINT`)."""
    return (("q", "q_erls") + tuple(model.mesh.canonical_names) + topics.PLANT_OUTPUT_NAMES
            + (topics.CHART_JOINT, topics.COMMAND_JOINT))


class PlantStateLayout:
    """Where each entry of ``/flexmpc/plant_state`` comes from in a plant snapshot.

    Index arrays are computed once per chart, so that a 1 kHz publisher builds the arrays with
    a gather instead of per-entry Python.
    """

    def __init__(self, model):
        self.names = plant_state_names(model)
        self._nf = model.n_full
        self._size = len(self.names)
        self._charts: dict[str, tuple] = {}

    def _indices(self, model):
        key = model.params.erls_zeroed
        if key not in self._charts:
            if model.n_full != self._nf:
                raise ValueError("the snapshot's mesh differs from the layout's")
            n = model.n_elastic
            slots = 2 + model.mesh.canonical_order[:n]        # where each free coordinate goes
            iua = model.i_uA
            self._charts[key] = (slots, n, None if iua is None else (n + 1 + iua, iua),
                                 float(ERLS_CHOICES.index(key)))
        return self._charts[key]

    def arrays(self, snap, tau_applied_nm: float, age_s: float = math.nan,
               latency_s: float = math.nan, applied: bool = True):
        """``(position, velocity, effort)`` of the snapshot ``snap``
        (:class:`flexmpc_ros.model.plant.PlantSnapshot`); ``age_s`` and ``latency_s`` of the
        applied command (NaN: none applied yet, or not measured). ``applied=False``: no period
        follows this state (the end of a run), the command joint is all NaN."""
        slots, n, ua, chart = self._indices(snap.model)
        x = snap.x
        pos = np.zeros(self._size)
        vel = np.zeros(self._size)
        eff = np.zeros(self._size)
        pos[0] = pos[1] = x[2 * n + 1]
        vel[0] = vel[1] = x[n]
        pos[slots] = x[n + 1:2 * n + 1]
        vel[slots] = x[:n]
        if ua is not None:
            pos[0] += x[ua[0]]
            vel[0] += x[ua[1]]
        k = 2 + self._nf
        y = snap.outputs                       # [q, u10_local, u9_local, u10_erls, u10_chord]
        pos[k], pos[k + 1], pos[k + 2], pos[k + 3] = y[2], y[1], y[3], y[4]
        pos[k + 4] = chart
        pos[-1] = age_s
        vel[-1] = latency_s
        eff[0] = eff[-1] = tau_applied_nm
        if not applied:
            pos[-1] = vel[-1] = eff[-1] = math.nan
        return pos, vel, eff


def plant_state(stamp_ns: int, snap, tau_applied_nm: float, layout=None,
                age_s: float = math.nan, applied: bool = True) -> dict:
    """``/flexmpc/plant_state``: the true state of the plant snapshot ``snap`` at ``stamp_ns``,
    with the torque applied from that instant as the effort of ``q``, and the applied command
    (``age_s`` of the measurement it answers) as the ``crank_command`` joint."""
    layout = layout or PlantStateLayout(snap.model)
    pos, vel, eff = layout.arrays(snap, tau_applied_nm, age_s=age_s, applied=applied)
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
    """``/flexmpc/state_estimate`` from the observer's ``x_hat`` (augmented model); inverse:
    :func:`state_from_estimate`."""
    layout = layout or StateEstimateLayout(model, observer)
    pos, vel = layout.arrays(observer.x_hat)
    return messages.joint_state(stamp_ns, layout.names, pos, vel)


def state_from_estimate(position, velocity, n_elastic: int) -> np.ndarray:
    """The observer's augmented ``x_hat`` from a ``/flexmpc/state_estimate`` message.

    Inverse of :func:`state_estimate`: the message holds
    ``position = [q_enc, q, u(n_el), d...]`` and ``velocity = [dq_enc, dq, du(n_el), 0...]``;
    the state is ``[du(n_el), dq, u(n_el), q, d...]``.

    Parameters
    ----------
    position, velocity : array, shape ``(2 + n_elastic + n_d,)``
    n_elastic : int

    Returns
    -------
    ndarray, shape ``(2 * n_elastic + 2 + n_d,)``
    """
    pos = np.asarray(position, dtype=float)
    vel = np.asarray(velocity, dtype=float)
    ne = int(n_elastic)
    d = pos[2 + ne:]
    return np.concatenate([vel[2:2 + ne], vel[1:2], pos[2:2 + ne], pos[1:2], d])
