r"""ERLS charts: the same deformed mechanism written with different zeroed coordinates.

An ERLS model describes every node by its place in a rigid four-bar at the crank angle ``q``
plus an elastic displacement (global components; rotations added to the link's angle). Which
elastic coordinate is held at zero fixes ``q``: with B's Y translation zeroed (``B_y``) the
rigid crank passes through the real tip's height, ``L1 sin q = y_B``, which leaves ``q``
undetermined where the crank is vertical; with B's X translation zeroed (``B_x``),
``L1 cos q = x_B``, undetermined where it is horizontal. Between them the two charts cover the
crank's whole travel, so the emulator switches from one to the other (:class:`ChartSwitch`).

The map between charts is exact: the absolute nodal vector

.. math:: P = r(q) + u_f, \qquad V = S(q)\,\dot q + \dot u_f

is the same physical configuration in every chart; the new chart's ``q`` solves
``r_z(q) = P_z`` for its zeroed entry ``z`` (Newton, from the old ``q``), then
``u_f = P - r(q)``, ``q' = V_z / S_z(q)`` and ``u_f' = V - S(q) q'``.
"""
from __future__ import annotations

import math

import numpy as np

from flexmpc_ros.model.erls import ErlsModel
from flexmpc_ros.model.kinematics import DeadPointError

#: Newton on the zeroed coordinate: tolerance [rad] and iteration limit
_NEWTON_TOL = 1e-14
_NEWTON_MAX = 50


def rigid_nodal_vector(model: ErlsModel, q: float) -> np.ndarray:
    """``r(q)`` on the full vector: node positions of the rigid linkage [m], link angles at
    the rotation entries [rad]."""
    ang = model.angles(q)
    L = model._lengths
    r = np.zeros(model.n_full)
    base = ((0.0, 0.0), (L[0] * math.cos(ang.th[0]), L[0] * math.sin(ang.th[0])), (-L[3], 0.0))
    for link, s, ix, iy in model._node_rows:
        th = ang.th[link]
        r[ix] = base[link][0] + s * L[link] * math.cos(th)
        r[iy] = base[link][1] + s * L[link] * math.sin(th)
    r[model._rot_rows] = np.asarray(ang.th)[model._rot_link]
    return r


def absolute(model: ErlsModel, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(P, V)``: absolute nodal positions and velocities of state ``x``, canonical order
    (``model.mesh.canonical_names``)."""
    du, dq, u, q = model.split(x)
    S, _ = model.sensitivities(model.angles(q))
    P = rigid_nodal_vector(model, q) + np.append(u, 0.0)
    V = S * dq + np.append(du, 0.0)
    out_p = np.empty(model.n_full)
    out_v = np.empty(model.n_full)
    out_p[model.mesh.canonical_order] = P
    out_v[model.mesh.canonical_order] = V
    return out_p, out_v


def from_absolute(model: ErlsModel, P: np.ndarray, V: np.ndarray, q_guess: float) -> np.ndarray:
    """The state of ``model``'s chart for the absolute configuration ``(P, V)`` (canonical
    order), found from ``q_guess``.

    Raises
    ------
    DeadPointError
        If the chart cannot represent the configuration (its zeroed coordinate is singular
        there, or Newton does not converge).
    """
    order = model.mesh.canonical_order
    Pf, Vf = P[order], V[order]
    z = model.n_full - 1                 # the zeroed entry is the last of the full vector
    q = float(q_guess)
    for _ in range(_NEWTON_MAX):
        S, _ = model.sensitivities(model.angles(q))
        if abs(S[z]) < 1e-9:
            raise DeadPointError(f"the chart of {model.mesh.zeroed_name} is singular at q = {q}")
        dq_step = (rigid_nodal_vector(model, q)[z] - Pf[z]) / S[z]
        q -= dq_step
        if abs(dq_step) < _NEWTON_TOL:
            break
    else:
        raise DeadPointError(f"no crank angle of the {model.mesh.zeroed_name} chart matches "
                             f"the configuration (from q = {q_guess})")
    S, _ = model.sensitivities(model.angles(q))
    uf = Pf - rigid_nodal_vector(model, q)
    dq = Vf[z] / S[z]
    duf = Vf - S * dq
    n = model.n_elastic
    x = np.empty(model.nstates)
    x[:n], x[n], x[n + 1:2 * n + 1], x[2 * n + 1] = duf[:n], dq, uf[:n], q
    return x


def chart_map(src: ErlsModel, dst: ErlsModel, x: np.ndarray) -> np.ndarray:
    """State ``x`` of ``src``'s chart written in ``dst``'s (same mesh and parameters)."""
    P, V = absolute(src, x)
    return from_absolute(dst, P, V, x[-1])


class ChartSwitch:
    """When the emulator leaves one of the crank-tip charts for the other.

    ``B_y`` is used where ``|cos q| >= cos_leave`` would still hold and ``B_x`` where
    ``|sin q|`` is large: the emulator leaves ``B_y`` once ``|cos q| < cos_leave`` and leaves
    ``B_x`` once ``|sin q| < sin_leave``. With both thresholds at 0.6 the charts overlap (a
    band of hysteresis: ``|cos q|`` between 0.6 and 0.8), so a crank that dithers at the
    border does not switch every period, and each chart stays far from its own singularity
    (``|cos q| = 0`` resp. ``|sin q| = 0``).
    """

    def __init__(self, cos_leave: float = 0.6, sin_leave: float = 0.6):
        if not (0.0 < cos_leave < 1.0 and 0.0 < sin_leave < 1.0
                and cos_leave ** 2 + sin_leave ** 2 < 1.0):
            raise ValueError("the charts must overlap: need cos_leave^2 + sin_leave^2 < 1, "
                             f"got {cos_leave}, {sin_leave}")
        self.cos_leave = cos_leave
        self.sin_leave = sin_leave

    def target(self, chart: str, q: float) -> str:
        """The chart to use next, given the current one and its crank angle ``q``."""
        if chart == "B_y" and abs(math.cos(q)) < self.cos_leave:
            return "B_x"
        if chart == "B_x" and abs(math.sin(q)) < self.sin_leave:
            return "B_y"
        return chart
