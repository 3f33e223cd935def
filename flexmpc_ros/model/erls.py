r"""Nonlinear ERLS finite-element model of the flexible four-link mechanism.

Equations of motion (paper eq. 4-6 with the centrifugal term ``M_C``; spec Section 4). With the
ERLS nodal vector ``r(q)``, ``r' = S q'``, ``r'' = S q'' + S2 q'^2`` (``S2 = dS/dq``) and, per
link ``l`` with angle ``th_l(q)``,

.. math::
    M = \sum_e T_e^T M_{loc} T_e,\quad K = \sum_e T_e^T K_{loc} T_e,\quad
    M_G = \dot q\,G_1,\quad M_C = \dot q^2 G_2 + \ddot q\,G_1

    G_1 = \sum_l \theta_l' A_{1,l},\qquad G_2 = \sum_l (\theta_l'^2 A_{2,l} + \theta_l'' A_{1,l})

the inertia force on the full elastic vector ``u_f = [u, 0]`` (the crank rotation at A is zero) is

.. math::
    f_{in} = M (S\ddot q + S_2\dot q^2 + \ddot u_f) + 2 M_G \dot u_f + M_C u_f

and the equations are, on the free elastic rows and on the q row,

.. math::
    f_{in} + (\alpha M + \beta K)\dot u_f + K u_f = e_A \tau, \qquad
    S^T (f_{in} + \alpha M \dot u_f) + J_m \ddot q = \tau

where ``e_A`` selects the row of the hub rotation ``uA`` when it is elastic (the motor torque
does virtual work on the hub angle ``q + uA``) and is zero when ``uA`` is the zeroed coordinate.

The ``q''``-proportional part of ``M_C u`` is kept on the left-hand side, so this is the explicit
ODE ``x' = f(x, tau)`` with ``x = [u', q', u, q]``.

Speed: ``T^T X T`` is a trigonometric polynomial of degree two in the element angle, so every
configuration-dependent matrix is an exact linear combination of ``5 x 3`` constant matrices
(basis ``1, cos th, sin th, cos 2th, sin 2th`` per link), precomputed once.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from flexmpc_ros.model.elements import erls_local_matrices, transform
from flexmpc_ros.model.kinematics import DeadPointError, LinkAngles, dead_point_angle, link_angles
from flexmpc_ros.model.linear import LinearSystem
from flexmpc_ros.params import PlantParams

CRANK, COUPLER, FOLLOWER = 0, 1, 2
LINK_NAMES = ("crank", "coupler", "follower")
_FIXED = -1
#: With ``erls_zeroed='B_y'``: smallest admissible |cos q| (the crank within ~75 deg of +-X).
COS_BY_MIN = 0.26
#: The two vibration outputs of the follower mid-span (spec Section 3a): ``u10_erls`` (the
#: paper's quantity, the controllers' default) and ``u10_chord`` (what a sensor on the link sees).
VIBRATION_OUTPUTS = ("u10_erls", "u10_chord")


@dataclass(frozen=True)
class _Node:
    link: int        # link the node's position is computed on
    s: float         # fraction along that link from its base (A, B or D)
    x: int           # full-vector index of the X translation (or _FIXED)
    y: int


@dataclass(frozen=True)
class _Element:
    link: int
    length: float
    dofs: tuple[int, int, int, int, int, int]   # full-vector indices (or _FIXED)


class Mesh:
    """DOF layout for a mesh of ``n1 / n2 / n3`` elements on crank / coupler / follower.

    Coordinates are named as the spec's ``u1..u12`` for any mesh, ``uA`` for the crank rotation
    at the hub A; extra nodes of a finer mesh append ``x, y, rotation`` triples (``u13...``),
    crank first, then coupler, then follower. One of them is held at zero to define the ERLS
    (``PlantParams.erls_zeroed``): ``uA`` (the spec's choice) or ``u2`` (B's Y, the default,
    see docs/model.md). The full vector lists the free coordinates in that order, then the
    zeroed one.
    """

    def __init__(self, p: PlantParams):
        n1, n2, n3 = p.n_el_crank, p.n_el_coupler, p.n_el_follower
        labels = [
            "B x", "B y", "crank rotation at B", "coupler rotation at B",
            "C x", "C y", "coupler rotation at C", "follower rotation at C",
            "M x (follower mid-span)", "M y (follower mid-span)", "rotation at M",
            "follower rotation at D",
        ]
        nxt = 12

        def new_node(label: str) -> tuple[int, int, int]:
            nonlocal nxt
            idx = (nxt, nxt + 1, nxt + 2)
            labels.extend([f"{label} x", f"{label} y", f"{label} rotation"])
            nxt += 3
            return idx

        crank_int = [new_node(f"crank node {k}") for k in range(1, n1)]
        coupler_int = [new_node(f"coupler node {k}") for k in range(1, n2)]
        half = n3 // 2
        follower_int = {k: new_node(f"follower node {k}") for k in range(1, n3) if k != half}
        rot_a = nxt
        labels.append("crank rotation at A (hub)")
        names = [f"u{i + 1}" for i in range(nxt)] + ["uA"]
        # the zeroed coordinate goes last in the full vector; the others keep their order
        zeroed = {"A_rotation": rot_a, "B_y": 1, "B_x": 0}[p.erls_zeroed]
        order = [i for i in range(nxt + 1) if i != zeroed] + [zeroed]
        where = {canon: full for full, canon in enumerate(order)}
        #: every coordinate's name in the mesh's own order (the same for every ERLS choice)
        self.canonical_names = tuple(names)
        #: ``canonical_order[k]``: the canonical index of full-vector entry ``k``
        self.canonical_order = np.array(order)
        self.n_elastic = nxt
        self.n_full = nxt + 1
        self.zeroed_name = names[zeroed]
        self.labels = tuple(labels[i] for i in order[:-1])
        self.names = tuple(names[i] for i in order[:-1])
        self.index = {name: i for i, name in enumerate(self.names)}

        def remap(t):
            return tuple(where[i] if i != _FIXED else _FIXED for i in t)

        crank_int = [remap(t) for t in crank_int]
        coupler_int = [remap(t) for t in coupler_int]
        follower_int = {k: remap(t) for k, t in follower_int.items()}
        B_c, C_c, M_c = remap((0, 1, 2)), remap((4, 5, 6)), remap((8, 9, 10))
        B_cp = remap((0, 1, 3))
        C_f = remap((4, 5, 7))
        A_c = (_FIXED, _FIXED, where[rot_a])
        D_f = (_FIXED, _FIXED, where[11])

        nodes: list[_Node] = []
        elements: list[_Element] = []

        def chain(link, length, n, start, end, interior):
            # start/end: (x, y, rot_of_this_link_at_that_end); interior: list of (x, y, rot)
            pts = [start] + list(interior) + [end]
            for k in range(n):
                a, b = pts[k], pts[k + 1]
                elements.append(_Element(link, length / n, (a[0], a[1], a[2], b[0], b[1], b[2])))
            for k, pt in enumerate(pts):
                if pt[0] != _FIXED:
                    nodes.append(_Node(link, k / n, pt[0], pt[1]))

        chain(CRANK, p.L1, n1, A_c, B_c, crank_int)
        chain(COUPLER, p.L2, n2, B_cp, C_c, coupler_int)
        fol_interior = [follower_int[k] if k != half else M_c for k in range(1, n3)]
        chain(FOLLOWER, p.L3, n3, D_f, C_f, fol_interior)
        # shared joints appear on two links; keep each translation once (B, C on the crank and
        # coupler resp. the coupler: their positions agree by loop closure)
        seen: set[int] = set()
        self.nodes: list[_Node] = []
        for nd in nodes:
            if nd.x not in seen:
                seen.add(nd.x)
                self.nodes.append(nd)
        self.elements = elements
        # rotation entries of the full vector and the link each belongs to
        self.rotations: dict[int, int] = {}
        for el in elements:
            for r in (el.dofs[2], el.dofs[5]):
                self.rotations[r] = el.link


@dataclass(frozen=True)
class Configuration:
    """Configuration-dependent quantities at one crank angle (full-vector indexing).

    ``M, K, G1, G2`` have shape ``(n_full, n_full)``; ``S, S2`` shape ``(n_full,)``. ``G1`` and
    ``G2`` already contain the factors ``th_l'`` (resp. ``th_l'^2``, ``th_l''``).
    """

    q: float
    angles: LinkAngles
    M: np.ndarray
    K: np.ndarray
    G1: np.ndarray
    G2: np.ndarray
    S: np.ndarray
    S2: np.ndarray


class ErlsModel:
    """The nonlinear ERLS model: ``f(x, tau)``, its pieces and its linearization.

    Parameters
    ----------
    params : PlantParams
        Physical parameters and mesh.

    Attributes
    ----------
    n_elastic : int
        Number of free elastic coordinates (12 for the paper's mesh).
    nstates : int
        ``2 * (n_elastic + 1)``; state ``x = [u' (n_elastic), q', u (n_elastic), q]``.
    state_names : tuple of str
        ``du1..duN, dq, u1..uN, q``.
    """

    def __init__(self, params: PlantParams | None = None):
        self.params = p = params or PlantParams()
        self.mesh = mesh = Mesh(p)
        self.n_elastic = n = mesh.n_elastic
        self.n_full = nf = mesh.n_full
        self.ndof = n + 1
        self.nstates = 2 * (n + 1)
        self.state_names = (
            tuple(f"d{name}" for name in mesh.names) + ("dq",) + mesh.names + ("q",)
        )
        self._lengths = (p.L1, p.L2, p.L3, p.L4)
        # --- constant basis matrices: X_l(th) = sum_b g_b(th) BX[l, b]
        kinds = ("M", "K", "A1", "A2")
        basis = {k: np.zeros((3, 5, nf, nf)) for k in kinds}
        thetas = 2 * np.pi * np.arange(5) / 5
        # g(th) = [1, cos, sin, cos2, sin2] at the sample angles -> invertible 5x5
        G = np.stack([np.ones(5), np.cos(thetas), np.sin(thetas),
                      np.cos(2 * thetas), np.sin(2 * thetas)], axis=1)
        Ginv = np.linalg.inv(G)
        for el in mesh.elements:
            loc = erls_local_matrices(el.length, p.m, p.EA, p.EJ)
            idx = np.array(el.dofs)
            keep = idx != _FIXED
            ii = idx[keep]
            for k in kinds:
                samples = np.zeros((5, nf, nf))
                for j, th in enumerate(thetas):
                    T = transform(th)
                    Xg = T.T @ loc[k] @ T
                    samples[j][np.ix_(ii, ii)] = Xg[np.ix_(keep, keep)]
                basis[k][el.link] += np.einsum("bj,jmn->bmn", Ginv, samples)
        # stack for one matmul: rows [M(15), K(15), A1(15), A2(15)]
        self._basis = np.concatenate(
            [basis[k].reshape(15, nf * nf) for k in kinds], axis=0
        )  # (60, nf*nf)
        # --- node sensitivities: each translation is base_l(q) + s * L_l * e(th_l)
        self._node_rows = [(nd.link, nd.s, nd.x, nd.y) for nd in mesh.nodes]
        self._rot_rows = np.array(sorted(mesh.rotations))
        self._rot_link = np.array([mesh.rotations[r] for r in self._rot_rows])
        self._zero_by = p.erls_zeroed == "B_y"
        self._zero_bx = p.erls_zeroed == "B_x"
        #: the crank swings within |q| < this (link_angles itself is 2 pi-periodic)
        self._q_dead = dead_point_angle(p.L1, p.L2, p.L3, p.L4)
        #: generalized force of a unit motor torque on z = [u, q]: the torque acts on the hub
        #: rotation q + uA, so it enters the q row and, when uA is elastic, the uA row
        self.input_vector = np.zeros(n + 1)
        self.input_vector[n] = 1.0
        #: index in z = [u, q] of the hub rotation uA, or None when uA is the zeroed coordinate
        self.i_uA = mesh.index.get("uA")
        if self.i_uA is not None:
            self.input_vector[self.i_uA] = 1.0
        self.i_u9 = mesh.index["u9"]
        self.i_u10 = mesh.index["u10"]
        self.i_q = n  # q within z = [u, q]
        self._weights = np.zeros((4, 60))
        # work arrays of frozen_coefficients
        self._frozen_vectors = np.zeros((nf, 4))
        self._row_op = np.zeros((n + 1, nf))
        self._row_op[:n, :n] = np.eye(n)
        self._cols_work = np.zeros((nf, 3 * n + 3))

    # ------------------------------------------------------------------ kinematics
    def angles(self, q: float) -> LinkAngles:
        """Link angles and their q-derivatives (``DeadPointError`` near dead points).

        With ``erls_zeroed='B_y'`` the ERLS is also singular where the crank is vertical (B's Y
        no longer fixes q); |cos q| below ``COS_BY_MIN`` is refused as well.
        """
        if self._q_dead is not None and math.isfinite(q) and abs(q) >= self._q_dead:
            raise DeadPointError(
                f"q = {q:.6f} rad is beyond the crank's travel (|q| < {self._q_dead:.6f} rad, "
                f"the dead point)"
            )
        if self._zero_bx and math.isfinite(q) and abs(math.sin(q)) < COS_BY_MIN:
            raise DeadPointError(
                f"q = {q:.6f} rad: with erls_zeroed='B_x' the ERLS coordinate is singular where "
                f"the crank is horizontal (|sin q| = {abs(math.sin(q)):.3f} < {COS_BY_MIN})"
            )
        if self._zero_by and math.isfinite(q) and abs(math.cos(q)) < COS_BY_MIN:
            raise DeadPointError(
                f"q = {q:.6f} rad: with erls_zeroed='B_y' the ERLS coordinate is singular where "
                f"the crank is vertical (|cos q| = {abs(math.cos(q)):.3f} < {COS_BY_MIN}); use "
                f"erls_zeroed='A_rotation' for motions beyond about 75 deg"
            )
        return link_angles(q, *self._lengths)

    def sensitivities(self, ang: LinkAngles) -> tuple[np.ndarray, np.ndarray]:
        """``S = dr/dq`` and ``S2 = d2r/dq2`` on the full vector, each ``(n_full,)``."""
        L1, L2, L3, _ = self._lengths
        th, d1, d2 = ang.th, ang.dth, ang.ddth
        S = np.zeros(self.n_full)
        S2 = np.zeros(self.n_full)
        e = [(math.cos(t), math.sin(t)) for t in th]
        # base points: crank and follower bases are fixed; the coupler's base is B
        lengths = (L1, L2, L3)
        dB = (-L1 * e[0][1], L1 * e[0][0])
        ddB = (-L1 * e[0][0], -L1 * e[0][1])
        for link, s, ix, iy in self._node_rows:
            c, sn = e[link]
            Ls = s * lengths[link]
            # d/dq (Ls e(th)) = Ls th' e_perp ; d2/dq2 = Ls (th'' e_perp - th'^2 e)
            vx, vy = -Ls * d1[link] * sn, Ls * d1[link] * c
            ax = Ls * (-d2[link] * sn - d1[link] ** 2 * c)
            ay = Ls * (d2[link] * c - d1[link] ** 2 * sn)
            if link == COUPLER:
                vx, vy, ax, ay = vx + dB[0], vy + dB[1], ax + ddB[0], ay + ddB[1]
            S[ix], S[iy], S2[ix], S2[iy] = vx, vy, ax, ay
        d1a, d2a = np.array(d1), np.array(d2)
        S[self._rot_rows] = d1a[self._rot_link]
        S2[self._rot_rows] = d2a[self._rot_link]
        return S, S2

    def configuration(self, q: float) -> Configuration:
        """Evaluate every configuration-dependent matrix at crank angle ``q`` [rad]."""
        ang = self.angles(q)
        gl = []
        for t in ang.th:                             # basis functions of each link's angle
            c, sn = math.cos(t), math.sin(t)
            gl.extend((1.0, c, sn, c * c - sn * sn, 2.0 * sn * c))
        g = np.array(gl)
        d1 = np.repeat(ang.dth, 5)
        w = self._weights                            # rows: M, K, G1, G2 (zeros elsewhere)
        w[0, 0:15] = g                               # M  = sum_l X_l(th_l)
        w[1, 15:30] = g                              # K
        w[2, 30:45] = g * d1                         # G1 = sum th' A1
        w[3, 30:45] = g * np.repeat(ang.ddth, 5)     # G2 = sum th'' A1 + th'^2 A2
        w[3, 45:60] = g * d1 * d1
        nf = self.n_full
        mats = (w @ self._basis).reshape(4, nf, nf)
        S, S2 = self.sensitivities(ang)
        return Configuration(q, ang, mats[0], mats[1], mats[2], mats[3], S, S2)

    # ------------------------------------------------------------------ dynamics
    def split(self, x: np.ndarray):
        """``(du, dq, u, q)`` views of a state vector."""
        n = self.n_elastic
        return x[:n], x[n], x[n + 1: 2 * n + 1], x[2 * n + 1]

    def mass_and_force(self, x: np.ndarray, tau: float, cfg: Configuration | None = None):
        """Left-hand matrix and right-hand side of the ERLS equations at ``x``.

        Returns
        -------
        A : ndarray, shape ``(n_elastic + 1, n_elastic + 1)``
            Acts on ``[u'', q'']``.
        b : ndarray, shape ``(n_elastic + 1,)``
        """
        p = self.params
        n = self.n_elastic
        du, dq, u, q = self.split(x)
        if cfg is None:
            cfg = self.configuration(q)
        M, K, G1, G2, S, S2 = cfg.M, cfg.K, cfg.G1, cfg.G2, cfg.S, cfg.S2
        uf = np.append(u, 0.0)
        duf = np.append(du, 0.0)
        MS = M @ S
        G1u = G1 @ uf
        Mdu = M @ duf
        h = (M @ S2) * dq * dq + 2.0 * dq * (G1 @ duf) + dq * dq * (G2 @ uf)
        A = np.empty((n + 1, n + 1))
        A[:n, :n] = M[:n, :n]
        A[:n, n] = MS[:n] + G1u[:n]
        A[n, :n] = MS[:n]
        A[n, n] = S @ MS + S @ G1u + p.J_m
        b = np.empty(n + 1)
        b[:n] = -(h + p.alpha * Mdu + p.beta * (K @ duf) + K @ uf)[:n]
        b[n] = -S @ (h + p.alpha * Mdu)
        b += tau * self.input_vector  # the motor torque works on the hub angle q + uA
        return A, b

    def f(self, x: np.ndarray, tau: float) -> np.ndarray:
        """State derivative ``x' = f(x, tau)``, shape ``(nstates,)``."""
        A, b = self.mass_and_force(x, tau)
        acc = np.linalg.solve(A, b)
        n1 = self.n_elastic + 1
        return np.concatenate([acc, x[:n1]])

    def frozen_coefficients(self, x_m: np.ndarray, cfg: Configuration, ddq_m: float = 0.0):
        r"""Second-order system tangent to the ERLS equations at the point ``x_m``.

        With ``z = [u, q]`` the equations are replaced, over a short interval around ``x_m``, by

        .. math:: M_b \ddot z + D_b \dot z + K_b z + c = \tau e_q

        where every configuration-dependent matrix is frozen at ``q_m`` and the velocity
        products (``q'^2``, ``q' u'``, ``q'^2 u``) are replaced by their tangents at
        ``(q'_m, u'_m, u_m)``, and ``q'' G1 u`` by its tangent at ``(q''_m, u_m)``
        (``ddq_m``: the predicted crank acceleration).
        Full-vector expressions ``X`` enter the free rows as ``X[:n]`` and the q row as
        ``S^T X``; the stiffness-proportional damping and ``K`` only enter the free rows
        (``S^T K = 0``: rigid motion does no strain work).

        Returns ``(Mb, Db, Kb, c)``; shapes ``(ndof, ndof)`` x3 and ``(ndof,)``.
        """
        p = self.params
        n = self.n_elastic
        M, K, G1, G2, S, S2 = cfg.M, cfg.K, cfg.G1, cfg.G2, cfg.S, cfg.S2
        dq = x_m[n]
        V = self._frozen_vectors
        V[:, 0] = S
        V[:, 1] = S2
        V[:n, 2] = x_m[:n]               # u'_m (the zeroed coordinate stays 0)
        V[:n, 3] = x_m[n + 1: 2 * n + 1]  # u_m
        MV = M @ V[:, :2]                # M S, M S2
        G1V = G1 @ V[:, 2:]              # G1 u'_m, G1 u_m
        G2u = G2 @ V[:, 3]
        MS = MV[:, 0]
        # inertia ~ M S q'' + M u'' + G1 u_m q'' + h_v q' + (2 q' G1) u' + (q'^2 G2 + q''_m G1) u
        #           + c_full - q''_m G1 u_m
        h_v = 2.0 * (dq * MV[:, 1] + G1V[:, 0] + dq * G2u)
        c_full = -dq * (dq * MV[:, 1] + 2.0 * G1V[:, 0] + 2.0 * dq * G2u)
        R = self._row_op                 # [I_n 0; S^T]: full rows -> (free rows, q row)
        R[n] = S
        cols = self._cols_work           # (n_full, 2n + 3): [M | 2q'G1 + aM | q'^2 G2 | ...]
        cols[:, :n] = M[:, :n]
        cols[:, n] = MS + G1V[:, 1]
        cols[:, n + 1: 2 * n + 1] = (2.0 * dq) * G1[:, :n] + p.alpha * M[:, :n]
        cols[:, 2 * n + 1] = h_v
        cols[:, 2 * n + 2:3 * n + 2] = (dq * dq) * G2[:, :n] + ddq_m * G1[:, :n]
        cols[:, 3 * n + 2] = c_full - ddq_m * G1V[:, 1]
        out = R @ cols
        Mb = out[:, : n + 1]
        Db = out[:, n + 1: 2 * n + 2].copy()
        Kb = np.zeros((n + 1, n + 1))
        Kb[:, :n] = out[:, 2 * n + 2: 3 * n + 2]
        Db[:n, :n] += p.beta * K[:n, :n]
        Kb[:n, :n] += K[:n, :n]
        Mb[n, n] += p.J_m
        return Mb, Db, Kb, out[:, 3 * n + 2].copy()

    # ------------------------------------------------------------------ outputs
    def midspan_local(self, x: np.ndarray) -> tuple[float, float]:
        """``(u9_local, u10_local)``: the follower mid-span displacement in the follower's
        frame [m], axial ``cos(th3) u9 + sin(th3) u10`` and transverse ``-sin(th3) u9 +
        cos(th3) u10``."""
        _, _, u, q = self.split(x)
        th3 = self.angles(q).th[FOLLOWER]
        c, s = math.cos(th3), math.sin(th3)
        u9, u10 = u[self.i_u9], u[self.i_u10]
        return c * u9 + s * u10, -s * u9 + c * u10

    def u_local(self, x: np.ndarray, name: str = "u10") -> float:
        """Displacement of the follower mid-span in the follower's frame [m].

        ``name="u10"``: transverse, ``-sin(th3) u9 + cos(th3) u10``; ``name="u9"``: axial.
        """
        if name not in ("u9", "u10"):
            raise ValueError(f"name must be 'u9' or 'u10', got {name!r}")
        u9l, u10l = self.midspan_local(x)
        return u10l if name == "u10" else u9l

    def hub_angle(self, x: np.ndarray) -> float:
        """Crank angle at the motor, what the encoder reads: ``q + uA`` [rad]."""
        q = x[-1]
        if self.i_uA is not None:
            q = q + x[self.ndof + self.i_uA]
        return float(q)

    def vibration_outputs(self, x: np.ndarray) -> tuple[float, float]:
        """``(u10_erls, u10_chord)`` of the deformed mechanism at ``x`` [m] (spec Section 3a).

        Both are defined from the physical configuration, so they do not depend on the
        coordinate this model holds at zero: the absolute position of a node is its place in
        this model's rigid linkage at ``q`` plus its elastic translation.

        * ``u10_erls``: the rigid linkage whose crank angle is the hub angle ``q_h`` (the
          encoder's), its follower angle ``th3(q_h)`` and mid-span point ``M_e``; the transverse
          component, in the frame of ``th3(q_h)``, of ``M - M_e``.
        * ``u10_chord``: the signed distance of ``M`` from the line through the follower's
          deformed ends ``D`` and ``C``, positive to the left of ``D -> C``.
        """
        _, _, u, q = self.split(x)
        L3 = self._lengths[2]
        th3 = self.angles(q).th[FOLLOWER]
        c3, s3 = math.cos(th3), math.sin(th3)
        i = self.mesh.index
        # positions relative to the follower pivot D
        cx, cy = L3 * c3 + u[i["u5"]], L3 * s3 + u[i["u6"]]
        mx, my = 0.5 * L3 * c3 + u[i["u9"]], 0.5 * L3 * s3 + u[i["u10"]]
        chord = (cx * my - cy * mx) / math.hypot(cx, cy)
        th3_h = link_angles(self.hub_angle(x), *self._lengths).th[FOLLOWER]
        ch, sh = math.cos(th3_h), math.sin(th3_h)
        erls = -sh * (mx - 0.5 * L3 * ch) + ch * (my - 0.5 * L3 * sh)
        return erls, chord

    def outputs(self, x: np.ndarray) -> np.ndarray:
        """Measured outputs ``[q_encoder, u10_erls, u10_chord]``, shape ``(3,)``."""
        return np.array([self.hub_angle(x), *self.vibration_outputs(x)])

    def kinetic_energy(self, x: np.ndarray, cfg: Configuration | None = None) -> float:
        r"""Kinetic energy :math:`\tfrac12 v^T M v + \tfrac12 J_m \dot q^2`, ``v = S q' + u_f'``."""
        du, dq, _, q = self.split(x)
        cfg = cfg or self.configuration(q)
        v = cfg.S * dq + np.append(du, 0.0)
        return 0.5 * v @ cfg.M @ v + 0.5 * self.params.J_m * dq * dq

    def elastic_energy(self, x: np.ndarray, cfg: Configuration | None = None) -> float:
        """Strain energy ``0.5 u^T K u`` [J]."""
        _, _, u, q = self.split(x)
        cfg = cfg or self.configuration(q)
        uf = np.append(u, 0.0)
        return 0.5 * uf @ cfg.K @ uf

    # ------------------------------------------------------------------ linearization
    def rest_matrices(self, q0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        r"""``Mbar, Dbar, Kbar`` of the linearization at rest at ``q0`` (spec Section 5).

        .. math::
            \bar M = \begin{bmatrix}M & MS\\ S^TM & S^TMS + J_m\end{bmatrix},\;
            \bar D = \begin{bmatrix}\alpha M + \beta K & 0\\ \alpha S^T M & 0\end{bmatrix},\;
            \bar K = \begin{bmatrix}K & 0\\ 0 & 0\end{bmatrix}
        """
        cfg = self.configuration(q0)
        p = self.params
        n = self.n_elastic
        M, K, S = cfg.M, cfg.K, cfg.S
        MS = M @ S
        Mbar = np.empty((n + 1, n + 1))
        Mbar[:n, :n] = M[:n, :n]
        Mbar[:n, n] = MS[:n]
        Mbar[n, :n] = MS[:n]
        Mbar[n, n] = S @ MS + p.J_m
        Dbar = np.zeros((n + 1, n + 1))
        Dbar[:n, :n] = p.alpha * M[:n, :n] + p.beta * K[:n, :n]
        Dbar[n, :n] = p.alpha * MS[:n]
        Kbar = np.zeros((n + 1, n + 1))
        Kbar[:n, :n] = K[:n, :n]
        return Mbar, Dbar, Kbar

    def output_matrix(self, q0: float, names=("q",) + VIBRATION_OUTPUTS) -> np.ndarray:
        """``C`` of the named outputs at rest at ``q0``, shape ``(len(names), nstates)``.

        At rest every velocity term and every product of displacements vanishes, leaving, with
        ``n3 = (-sin th3, cos th3)`` at ``q0``:

        * ``q`` (encoder): ``q + uA``;
        * ``u10_erls``: ``n3 . u_M - (L3 / 2) th3' uA`` (the hub-angle ERLS's mid-span point
          moves by ``(L3 / 2) th3' e_perp(th3)`` per radian of ``uA``);
        * ``u10_chord``: ``n3 . (u_M - u_C / 2)`` (M at the middle of D-C);
        * ``u10_local``: ``n3 . u_M`` (this model's own coordinates).
        """
        ang = self.angles(q0)
        th3 = ang.th[FOLLOWER]
        n3 = (-math.sin(th3), math.cos(th3))
        off = self.ndof
        i = self.mesh.index
        C = np.zeros((len(names), self.nstates))
        for row, name in enumerate(names):
            if name == "q":
                C[row, off + self.i_q] = 1.0
                if self.i_uA is not None:
                    C[row, off + self.i_uA] = 1.0
                continue
            if name not in VIBRATION_OUTPUTS + ("u10_local",):
                raise ValueError(f"unknown output {name!r}; outputs are "
                                 f"{('q',) + VIBRATION_OUTPUTS + ('u10_local',)}")
            C[row, off + self.i_u9] = n3[0]
            C[row, off + self.i_u10] = n3[1]
            if name == "u10_erls" and self.i_uA is not None:
                C[row, off + self.i_uA] = -0.5 * self._lengths[2] * ang.dth[FOLLOWER]
            elif name == "u10_chord":
                C[row, off + i["u5"]] = -0.5 * n3[0]
                C[row, off + i["u6"]] = -0.5 * n3[1]
        return C

    def linearize(self, q0: float = 0.0, vibration: str = "u10_erls") -> LinearSystem:
        """Continuous linear model about rest at ``q0`` (paper eq. 13-14).

        Outputs ``[q, vibration]`` (q: the encoder angle; ``vibration`` one of
        :data:`VIBRATION_OUTPUTS` or ``"u10_local"``).

        ``x' = F_lin x + G_lin tau``, ``y = H_lin x``.
        """
        names = ("q", vibration)
        C = self.output_matrix(q0, names)
        Mbar, Dbar, Kbar = self.rest_matrices(q0)
        nd = self.ndof
        Minv = np.linalg.inv(Mbar)
        A = np.zeros((2 * nd, 2 * nd))
        A[:nd, :nd] = -Minv @ Dbar
        A[:nd, nd:] = -Minv @ Kbar
        A[nd:, :nd] = np.eye(nd)
        B = np.zeros((2 * nd, 1))
        B[:nd, 0] = Minv @ self.input_vector
        return LinearSystem(
            A, B, C, np.zeros((2, 1)), None, self.state_names, ("tau",), names,
        )

    def reflected_inertia(self, q0: float = 0.0) -> float:
        """Rigid inertia seen at the crank, ``S^T M S + J_m`` [kg m^2]."""
        Mbar, _, _ = self.rest_matrices(q0)
        return float(Mbar[-1, -1])

    def natural_frequencies(self, q0: float = 0.0, locked: bool = False) -> np.ndarray:
        """Undamped natural frequencies [Hz] of the linearization at ``q0``, ascending.

        ``locked=False``: crank free (the first entry is the rigid mode, 0 Hz);
        ``locked=True``: motor shaft held, i.e. the hub angle ``q + uA`` fixed.
        """
        import scipy.linalg

        Mbar, _, Kbar = self.rest_matrices(q0)
        if locked:
            # z = T r with r the elastic coordinates and q = -uA (hub fixed), or q = 0
            n = self.n_elastic
            T = np.zeros((n + 1, n))
            T[:n, :n] = np.eye(n)
            if self.i_uA is not None:
                T[n, self.i_uA] = -1.0
            Mbar, Kbar = T.T @ Mbar @ T, T.T @ Kbar @ T
        w2 = scipy.linalg.eigh(Kbar, Mbar, eigvals_only=True)
        return np.sqrt(np.clip(w2, 0.0, None)) / (2 * np.pi)
