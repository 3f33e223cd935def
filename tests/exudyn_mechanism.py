"""The flexible four-link mechanism modelled in Exudyn, independently of flexmpc_ros's ERLS model.

Each link is a chain of beam elements in absolute nodal coordinates, with geometrically exact
strains and no floating frame or small-rigid-motion assumption:

* ``"ancf"`` (default), ``ObjectANCFCable2D``: Euler-Bernoulli cable, nodes with position and
  slope vector (``NodePoint2DSlope1``), cubic position interpolation, consistent mass. The same
  kinematic assumptions as flexmpc_ros's elements (no shear, no rotary inertia) and the same
  polynomial order, so it converges as fast with the mesh.
* ``"ge2d"``, ``ObjectBeamGeometricallyExact2D``: Simo-Reissner (shear deformable) beam on
  ``NodeRigidBody2D`` nodes with a cross-section rotation, linear interpolation. A second,
  differently built check; it needs a much finer mesh for the same accuracy.

The motor torque acts on the crank's root: with the cable, through a ``MarkerBodyRigid`` at the
crank's first element's root (Exudyn takes the rotation there from the slope vector); with the
Reissner beam, on the root node's rotation. That root rotation is the hub angle q the encoder
reads (the hub has no inertia of its own, J_m = 0).

Joints: ``ObjectJointRevolute2D`` between node positions at A (ground - crank root), B (crank tip
- coupler root), C (coupler tip - follower tip) and D (ground - follower root); each link end
keeps its own slope or rotation. Damping: Exudyn's beams have strain-rate (Kelvin-Voigt)
damping, so ``beta`` enters as bending / axial (/ shear) damping ``beta * EI``, ``beta * EA``
(``beta * GA``): the stiffness-proportional Rayleigh term ``beta K`` in the small strains of
this mechanism. The mass-proportional ``alpha`` (on the velocities relative to the ERLS in
flexmpc_ros) has no counterpart here, so comparisons run with ``alpha = 0`` on both sides.

This module imports only numpy and exudyn, not flexmpc_ros: the initial geometry (the rigid
four-bar closure at q = 0) is computed here from the link lengths.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ExudynMechanism:
    """Physical parameters (the paper's Table 1, flexural inertia 1.1102e-10 m^4) and mesh."""

    E: float = 210e9
    J: float = 1.1102e-10
    A: float = 36e-6
    m: float = 0.272
    L1: float = 0.3728
    L2: float = 0.525
    L3: float = 0.632
    L4: float = 0.3595
    beta: float = 2.1e-5
    nu: float = 0.3                  # Poisson's ratio of steel, for the (very stiff) shear
    kappa_shear: float = 5.0 / 6.0   # shear correction of the rectangular section
    element: str = "ancf"            # "ancf" (ANCFCable2D) or "ge2d" (BeamGeometricallyExact2D)
    n_crank: int = 4
    n_coupler: int = 4
    n_follower: int = 8
    h_s: float = 1e-4                # time step of the implicit generalized-alpha solver
    rho_inf: float = 0.9             # its spectral radius at infinite frequency
    #: Newton's relative tolerance; Exudyn's default 1e-8 is below what these stiff beams
    #: (EA / element length ~ 1e8 N/m) resolve in double precision: Newton stalls near 1.5e-8
    #: and the solver keeps halving its step (a 1 s run takes minutes). Against 1e-8, 1e-6
    #: changes q by 0.08 % of its travel and the u10_chord RMS by 0.03 % (docs/exudyn_check.md)
    newton_rtol: float = 1e-6
    verbose: int = 0                 # Exudyn's verboseMode, and its statistics if > 0


def open_branch_angles(L1, L2, L3, L4, q):
    """Coupler and follower angles ``(th2, th3)`` of the rigid four-bar at crank angle ``q``,
    with C to the left of D -> B (above the X axis at q = 0)."""
    bx, by = L1 * math.cos(q) + L4, L1 * math.sin(q)
    d = math.hypot(bx, by)
    th3 = math.atan2(by, bx) + math.acos((d * d + L3 * L3 - L2 * L2) / (2.0 * d * L3))
    cx, cy = L3 * math.cos(th3) - bx, L3 * math.sin(th3) - by
    return math.atan2(cy, cx), th3


@dataclass
class ExudynRun:
    """Sampled outputs of one run: time [s], hub angle q [rad] and the follower's D, M, C."""

    t: np.ndarray
    q: np.ndarray
    D: np.ndarray       # (n, 2)
    M: np.ndarray
    C: np.ndarray
    wall_s: float

    @property
    def u10_chord(self) -> np.ndarray:
        """Signed distance of M from the line D -> C, positive to its left [m]."""
        dc, dm = self.C - self.D, self.M - self.D
        return (dc[:, 0] * dm[:, 1] - dc[:, 1] * dm[:, 0]) / np.hypot(dc[:, 0], dc[:, 1])


def simulate(mech: ExudynMechanism, torque, t_end_s: float, dt_sample_s: float = 1e-3):
    """Run the mechanism from rest at q = 0, undeformed, under the hub torque ``torque``.

    ``torque`` is an array of torques [N m] held for ``dt_sample_s`` each (zero after its end);
    outputs are sampled every ``dt_sample_s`` from t = 0.
    """
    import time

    import exudyn as exu
    from exudyn.itemInterface import (
        LoadTorqueVector,
        MarkerBodyPosition,
        MarkerBodyRigid,
        MarkerNodePosition,
        MarkerNodeRigid,
        NodePoint2DSlope1,
        NodeRigidBody2D,
        ObjectANCFCable2D,
        ObjectBeamGeometricallyExact2D,
        ObjectGround,
        ObjectJointRevolute2D,
        SensorNode,
    )

    p = mech
    if p.element not in ("ancf", "ge2d"):
        raise ValueError(f"element must be 'ancf' or 'ge2d', got {p.element!r}")
    if p.n_follower % 2:
        raise ValueError(f"n_follower must be even (a node at mid-span), got {p.n_follower}")
    torque = np.asarray(torque, dtype=float)
    ancf = p.element == "ancf"
    EI, EA = p.E * p.J, p.E * p.A
    GA = p.kappa_shear * p.E / (2.0 * (1.0 + p.nu)) * p.A
    rho_J = p.m / p.A * p.J          # rotary inertia of the section per length [kg m]
    th2, th3 = open_branch_angles(p.L1, p.L2, p.L3, p.L4, 0.0)
    A = np.array([0.0, 0.0])
    B = np.array([p.L1, 0.0])
    D = np.array([-p.L4, 0.0])
    C = D + p.L3 * np.array([math.cos(th3), math.sin(th3)])

    SC = exu.SystemContainer()
    mbs = SC.AddSystem()
    ground = mbs.AddObject(ObjectGround())

    def chain(start, end, angle, n):
        c, sn = math.cos(angle), math.sin(angle)
        nodes = []
        for k in range(n + 1):
            x, y = start + (end - start) * k / n
            nodes.append(mbs.AddNode(
                NodePoint2DSlope1(referenceCoordinates=[x, y, c, sn]) if ancf
                else NodeRigidBody2D(referenceCoordinates=[x, y, angle])))
        length = float(np.linalg.norm(end - start)) / n
        elements = []
        for a, b in zip(nodes[:-1], nodes[1:], strict=True):
            if ancf:
                el = ObjectANCFCable2D(
                    nodeNumbers=[a, b], length=length, massPerLength=p.m, bendingStiffness=EI,
                    axialStiffness=EA, bendingDamping=p.beta * EI, axialDamping=p.beta * EA)
            else:
                el = ObjectBeamGeometricallyExact2D(
                    nodeNumbers=[a, b], length=length, massPerLength=p.m,
                    crossSectionInertia=rho_J, bendingStiffness=EI, axialStiffness=EA,
                    shearStiffness=GA, bendingDamping=p.beta * EI, axialDamping=p.beta * EA,
                    shearDamping=p.beta * GA)
            elements.append(mbs.AddObject(el))
        return nodes, elements

    crank, crank_el = chain(A, B, 0.0, p.n_crank)
    coupler, _ = chain(B, C, th2, p.n_coupler)
    follower, _ = chain(D, C, th3, p.n_follower)

    def pin_to_ground(node, where):
        mg = mbs.AddMarker(MarkerBodyPosition(bodyNumber=ground, localPosition=[*where, 0.0]))
        mbs.AddObject(ObjectJointRevolute2D(
            markerNumbers=[mg, mbs.AddMarker(MarkerNodePosition(nodeNumber=node))]))

    def pin(n1, n2):
        mbs.AddObject(ObjectJointRevolute2D(markerNumbers=[
            mbs.AddMarker(MarkerNodePosition(nodeNumber=n1)),
            mbs.AddMarker(MarkerNodePosition(nodeNumber=n2))]))

    pin_to_ground(crank[0], A)
    pin(crank[-1], coupler[0])
    pin(coupler[-1], follower[-1])
    pin_to_ground(follower[0], D)

    n_tau = len(torque)

    def hub_torque(mbs_, t, load):
        # the torque held over the sample interval that ends at or after t
        k = int(math.floor((t - 1e-9) / dt_sample_s))
        tau = torque[k] if 0 <= k < n_tau else 0.0
        return [0.0, 0.0, tau]

    if ancf:   # the cable's local x runs from 0 at its first node
        hub = MarkerBodyRigid(bodyNumber=crank_el[0], localPosition=[0.0, 0.0, 0.0])
    else:
        hub = MarkerNodeRigid(nodeNumber=crank[0])
    mbs.AddLoad(LoadTorqueVector(markerNumber=mbs.AddMarker(hub), loadVector=[0.0, 0.0, 0.0],
                                 loadVectorUserFunction=hub_torque))
    pos = exu.OutputVariableType.Position
    coords = exu.OutputVariableType.Coordinates
    def sensor(node, kind):   # kept in memory, no files written
        return mbs.AddSensor(SensorNode(nodeNumber=node, outputVariableType=kind,
                                        storeInternal=True, writeToFile=False))

    sensors = {"hub": sensor(crank[0], coords), "D": sensor(follower[0], pos),
               "M": sensor(follower[p.n_follower // 2], pos), "C": sensor(follower[-1], pos)}
    mbs.Assemble()

    s = exu.SimulationSettings()
    s.timeIntegration.endTime = t_end_s
    s.timeIntegration.numberOfSteps = int(round(t_end_s / p.h_s))
    s.timeIntegration.generalizedAlpha.spectralRadius = p.rho_inf
    s.timeIntegration.newton.useModifiedNewton = True
    s.timeIntegration.newton.relativeTolerance = p.newton_rtol
    s.timeIntegration.verboseMode = p.verbose
    s.solution.file.write = False
    s.solution.sensors.writePeriod = dt_sample_s
    s.show.computationTime = False
    s.show.statistics = p.verbose > 0
    t0 = time.perf_counter()
    ok = mbs.SolveDynamic(s, solverType=exu.DynamicSolverType.GeneralizedAlpha)
    wall = time.perf_counter() - t0
    if not ok:
        raise RuntimeError("Exudyn's dynamic solver did not converge")
    data = {k: mbs.GetSensorStoredData(v) for k, v in sensors.items()}
    hub_c = data["hub"]
    if ancf:   # slope vector = reference (1, 0) + its coordinates
        q = np.unwrap(np.arctan2(hub_c[:, 4], 1.0 + hub_c[:, 3]))
    else:
        q = hub_c[:, 3]
    return ExudynRun(t=hub_c[:, 0], q=q, D=data["D"][:, 1:3], M=data["M"][:, 1:3],
                     C=data["C"][:, 1:3], wall_s=wall)
