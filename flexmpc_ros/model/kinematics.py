r"""Rigid kinematics of the four-bar linkage (the ERLS of the mechanism).

Geometry (spec, Section 2): crank pivot A at the origin, follower pivot D at ``(-L4, 0)``;
q is the crank angle from +X, counter-clockwise. ``B = A + L1 e(q)``; the coupler B->C has
angle ``th2``, the follower D->C angle ``th3``; C is on the branch above the X axis at q = 0.

Loop closure and its derivatives with respect to q (primes are d/dq):

.. math::
    L_1 e(q) + L_2 e(\theta_2) = -L_4 e_x + L_3 e(\theta_3)

    \begin{bmatrix} L_2 e^\perp(\theta_2) & -L_3 e^\perp(\theta_3) \end{bmatrix}
    \begin{bmatrix}\theta_2' \\ \theta_3'\end{bmatrix} = -L_1 e^\perp(q)

    \begin{bmatrix} L_2 e^\perp(\theta_2) & -L_3 e^\perp(\theta_3) \end{bmatrix}
    \begin{bmatrix}\theta_2'' \\ \theta_3''\end{bmatrix}
      = L_1 e(q) + L_2 \theta_2'^2 e(\theta_2) - L_3 \theta_3'^2 e(\theta_3)

with ``e(a) = (cos a, sin a)`` and ``e_perp(a) = (-sin a, cos a)``. The 2x2 matrix has determinant
``L2 L3 sin(th2 - th3)``: it vanishes at the dead points (coupler and follower aligned).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

#: Smallest admissible |sin| of the coupler-follower (transmission) angle; closer to a dead
#: point than this (about 1.1 deg) the sensitivities blow up and we refuse to evaluate.
SIN_TRANSMISSION_MIN = 0.02


class DeadPointError(ValueError):
    """The linkage is at or near a dead point (or cannot be assembled) at this crank angle."""


@dataclass(frozen=True)
class LinkAngles:
    """Link angles and their first and second derivatives with respect to q.

    ``th[i]``, ``dth[i]``, ``ddth[i]`` for i = 0 (crank), 1 (coupler), 2 (follower) [rad, -, 1/rad].
    """

    th: tuple[float, float, float]
    dth: tuple[float, float, float]
    ddth: tuple[float, float, float]
    sin_transmission: float


#: Status codes of :func:`loop_closure` (shared with the compiled plant kernel).
CLOSED, NOT_FINITE, CANNOT_ASSEMBLE, NEAR_DEAD_POINT = 0, 1, 2, 3


def loop_closure(q: float, L1: float, L2: float, L3: float, L4: float):
    """The loop closure at crank angle ``q`` as plain floats, without raising.

    Returns ``(status, th2, th3, dth2, dth3, ddth2, ddth3, detail)``: ``status`` is one of
    ``CLOSED``, ``NOT_FINITE``, ``CANNOT_ASSEMBLE``, ``NEAR_DEAD_POINT``; ``detail`` is
    ``sin(th2 - th3)`` when the loop closes, ``|BD|`` when it cannot be assembled. Written with
    scalar ``math`` only, so that the compiled plant kernel (:mod:`flexmpc_ros.model.kernel`)
    compiles this very function.
    """
    if not math.isfinite(q):
        return NOT_FINITE, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    c1, s1 = math.cos(q), math.sin(q)
    # vector from D to B
    bx, by = L1 * c1 + L4, L1 * s1
    d2 = bx * bx + by * by
    d = math.sqrt(d2)
    cos_g = (d2 + L3 * L3 - L2 * L2) / (2.0 * d * L3) if d > 0 else 2.0
    if not -1.0 < cos_g < 1.0:
        return CANNOT_ASSEMBLE, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, d
    th3 = math.atan2(by, bx) + math.acos(cos_g)  # C to the left of D->B: the open branch
    c3, s3 = math.cos(th3), math.sin(th3)
    cx, cy = L3 * c3 - bx, L3 * s3 - by  # B->C
    th2 = math.atan2(cy, cx)
    c2, s2 = math.cos(th2), math.sin(th2)
    sin_mu = s2 * c3 - c2 * s3  # sin(th2 - th3)
    if abs(sin_mu) < SIN_TRANSMISSION_MIN:
        return NEAR_DEAD_POINT, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, sin_mu
    det = L2 * L3 * sin_mu
    # columns: a = L2 e_perp(th2), b = -L3 e_perp(th3); solve [a b] x = rhs by Cramer's rule
    ax, ay = -L2 * s2, L2 * c2
    bxx, byy = L3 * s3, -L3 * c3
    rx, ry = L1 * s1, -L1 * c1
    dth2, dth3 = (rx * byy - bxx * ry) / det, (ax * ry - ay * rx) / det
    rx = L1 * c1 + L2 * dth2 * dth2 * c2 - L3 * dth3 * dth3 * c3
    ry = L1 * s1 + L2 * dth2 * dth2 * s2 - L3 * dth3 * dth3 * s3
    ddth2, ddth3 = (rx * byy - bxx * ry) / det, (ax * ry - ay * rx) / det
    return CLOSED, th2, th3, dth2, dth3, ddth2, ddth3, sin_mu


def link_angles(q: float, L1: float, L2: float, L3: float, L4: float) -> LinkAngles:
    """Solve the loop closure at crank angle ``q`` [rad] on the open branch.

    Raises
    ------
    DeadPointError
        If the loop cannot close at ``q`` or the transmission angle is within
        ``SIN_TRANSMISSION_MIN`` of a dead point; also for a non-finite ``q``.
    """
    status, th2, th3, dth2, dth3, ddth2, ddth3, detail = loop_closure(q, L1, L2, L3, L4)
    if status == NOT_FINITE:
        raise DeadPointError(f"crank angle must be finite, got {q!r}")
    if status == CANNOT_ASSEMBLE:
        raise DeadPointError(
            f"the linkage cannot be assembled at q = {q:.6f} rad (|BD| = {detail:.6f} m with "
            f"L2 = {L2}, L3 = {L3})"
        )
    if status == NEAR_DEAD_POINT:
        raise DeadPointError(
            f"q = {q:.6f} rad is at or near a dead point of the linkage "
            f"(|sin(th2 - th3)| = {abs(detail):.4g} < {SIN_TRANSMISSION_MIN})"
        )
    return LinkAngles((q, th2, th3), (1.0, dth2, dth3), (0.0, ddth2, ddth3), detail)


def dead_point_angle(L1: float, L2: float, L3: float, L4: float) -> float | None:
    """Crank angle [rad, in (0, pi]] at which coupler and follower fold onto each other.

    ``None`` if the linkage never folds for q in [0, pi].
    """
    target = (L3 - L2) ** 2
    cq = (target - L1 * L1 - L4 * L4) / (2 * L1 * L4)
    if -1.0 <= cq <= 1.0:
        return math.acos(cq)
    return None
