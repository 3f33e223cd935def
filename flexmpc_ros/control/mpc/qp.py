r"""The MPC's quadratic program: cost, constraint rows and bounds in OSQP's form.

The quadratic program solved every period is

.. math::
    \min_{\Delta\mathcal U,\ \sigma_q,\ \sigma_u}\ &\sum_{i=1}^{H_p}
        w_q\,(r - \hat q(k+i))^2 + w_{u10}\,\hat u_{10}(k+i)^2
        + \sum_{j=0}^{H_c-1} w_{\Delta\tau}\,\Delta\tau(k+j)^2
        + \sum_{i=0}^{H_p-1} w_\tau\,\tau(k+i)^2
        + \lambda\,(\xi(k+H_p) - \xi_{ref})^T P_f\,(\xi(k+H_p) - \xi_{ref}) \\
        &+ \rho_{1,q}\,\sigma_q + \rho_{2,q}\,\sigma_q^2
         + \rho_{1,u}\,\sigma_u + \rho_{2,u}\,\sigma_u^2 \\
    \text{s.t.}\ & |\tau(k+j)| \le \tau_{max},\quad |\Delta\tau(k+j)| \le \Delta\tau_{max}
        \quad (j < H_c,\ \text{hard}) \\
    & q_{min} - \sigma_q \le \hat q(k+i) \le q_{max} + \sigma_q,\quad
      |\hat u_{10}(k+i)| \le u_{10,max} + \sigma_u \quad (i = 1\dots H_p,\ \text{soft}) \\
    & \sigma_q \ge 0,\ \sigma_u \ge 0

(terminal cost: :mod:`flexmpc_ros.control.mpc.terminal`).

The soft constraints share one slack per signal (the largest violation over the horizon) with an
exact :math:`\ell_1` penalty plus a small quadratic, so the QP is always feasible and the
constraints are met exactly whenever they can be (provided the :math:`\ell_1` weight exceeds the
constraint's multiplier). The only hard constraints act on the torque, and they are always
compatible (see :meth:`MpcController.step` for the case of a previous torque outside the limits).

The problem is posed in the moves, but OSQP (ADMM, a first-order method) is sensitive to
conditioning, and the move columns of :math:`\Theta` are nearly collinear (a move one period
later has almost the same effect over a 55-period horizon). The solver therefore works by default
on the torque *levels* :math:`\tau(k+j) = \tau(k-1) + \sum_{l \le j}\Delta\tau(k+l)`
(``qp_variables="levels"``): the same minimizer, a Hessian about ten times better conditioned, the
torque limits as plain bounds and the move limits as differences. The cost is normalized, every
constraint row has unit norm, and each slack is scaled so that its penalty gradient is no larger
than the tracking cost's (OSQP's adaptive step otherwise stalls on one huge dual variable).
Soft limits cost iterations: expect tens to hundreds more while one is active (more with a
larger :math:`\ell_1` weight), and most when a limit is pressed on over the whole horizon
(every row active at once); ``soft_stride`` thins the constrained steps.

Layout: the moves in the solver's variables ``v`` are ``dU = M v + m tau_prev`` --
``levels`` (default) ``M`` = first differences, ``m = -e_0``; ``moves`` ``M = I``;
``whitened`` ``M = R^-1`` with ``2cH = R^T R`` (an identity Hessian, but ill-conditioned move
bounds). Terms in ``tau_prev`` are folded into the maps of ``s = [x_hat, tau_prev]``.

Decision vector ``theta`` (``nv = hc + [q limits] + [u10 limit]`` entries)::

    theta = [ v_0 ... v_{hc-1} | th_q            | th_u            ]
              torques [N m]      q slack / k_q     u10 slack / k_u    (a slack only if
              (levels)           [rad / rad]       [m / m]            its limit is finite)

Constraint rows (each then divided by its norm; ``L`` lower-triangular ones, ``a = 1 + L m``,
``Psi_q s`` etc. include the folded ``tau_prev`` terms)::

    rows          A block                   bounds (lower .. upper)
    tau   (hc)    [L M, 0]                  -tau_max - a tau_prev .. tau_max - a tau_prev
    box   (hc)    [M, 0]                    -dtau_max - m tau_prev .. dtau_max - m tau_prev
    slack (0-2)   [0, I]                    0 .. inf
    q_hi  (nr)    [Theta_q M, -k_q, 0]      -inf .. q_max - Psi_q s
    q_lo  (nr)    [Theta_q M, +k_q, 0]      q_min - Psi_q s .. inf
    u_hi  (nr)    [Theta_u M, 0, -k_u]      -inf .. u10_max - Psi_u s
    u_lo  (nr)    [Theta_u M, 0, +k_u]      -u10_max - Psi_u s .. inf

with ``nr = ceil(hp / soft_stride)`` constrained prediction steps. ``P`` and ``A`` keep their
sparsity patterns when the weights change; a step writes only ``q``, ``l``, ``u``
(:func:`assemble_qp_vectors`).
"""
from __future__ import annotations

import math

import numba
import numpy as np
import scipy.linalg
import scipy.sparse as sp

from flexmpc_ros.control.mpc.backend import OSQP_INFTY
from flexmpc_ros.control.mpc.config import MpcConfig
from flexmpc_ros.control.mpc.prediction import PredictionMaps
from flexmpc_ros.control.mpc.terminal import TerminalCost


@numba.njit(cache=True, nogil=True)
def assemble_qp_vectors(Gz, z, kb, u0, l0, FsE, lsE, usE, soft0, u_prev, qv_head, lo, up):
    """The QP's linear cost and bounds of one step, in place (compiled: a dozen small numpy
    operations cost more in call overhead than in arithmetic).

    ``qv_head = Gz z``; the input and move box rows ``lo, up[:2 hc] = kb u_prev + (l0, u0)``;
    the soft-constraint rows ``lo, up[soft0:] = (lsE, usE) - FsE z[:ns]``. Returns False, and
    leaves the vectors as they were, if ``z`` is not finite (one sum: a sum that overflows
    counts as non-finite, the safe side)."""
    total = 0.0
    for j in range(z.shape[0]):
        total += z[j]
    if not math.isfinite(total):
        return False
    for i in range(Gz.shape[0]):
        s = 0.0
        for j in range(Gz.shape[1]):
            s += Gz[i, j] * z[j]
        qv_head[i] = s
    for i in range(kb.shape[0]):
        b = kb[i] * u_prev
        lo[i] = b + l0[i]
        up[i] = b + u0[i]
    for i in range(FsE.shape[0]):
        s = 0.0
        for j in range(FsE.shape[1]):
            s += FsE[i, j] * z[j]
        lo[soft0 + i] = lsE[i] - s
        up[soft0 + i] = usE[i] - s
    return True


@numba.njit(cache=True, nogil=True)
def plan_moves(M, sol, z, v0):
    """The plan's torque moves ``M v`` of the QP solution ``sol`` (``v = sol[:hc]``, ``hc =
    M.shape[1]``), with ``v`` written into the work vector ``z[v0:v0 + hc]``; None, and ``z``
    left as it was, if ``sol`` is not finite (one sum, as in :func:`assemble_qp_vectors`)."""
    total = 0.0
    for j in range(sol.shape[0]):
        total += sol[j]
    if not math.isfinite(total):
        return None
    hc = M.shape[1]
    du = np.empty(M.shape[0])
    for i in range(M.shape[0]):
        s = 0.0
        for j in range(hc):
            s += M[i, j] * sol[j]
        du[i] = s
    for j in range(hc):
        z[v0 + j] = sol[j]
    return du


@numba.njit(cache=True, nogil=True)
def unconstrained_solution(P_moves_inv, qv_head, A_moves, lo, up, sol):
    """The QP's minimizer if no constraint is active: ``sol = [-P_mm^-1 q_m, 0 (slacks)]``
    (in place), and True if it meets every row, ``lo <= A_moves v <= up``; False if a row is
    violated or a value is not finite (``sol`` holds the minimizer all the same: the
    controller warm-starts OSQP from it).

    Then it is the QP's exact solution: the cost is strictly convex in the torque variables,
    the slacks are not coupled to them in ``P``, and at zero slack the slacks' cost gradient
    (their l1 weights) is non-negative, so the point meets the optimality conditions with every
    multiplier zero but those of the slacks' bounds."""
    hc = P_moves_inv.shape[0]
    for i in range(hc):
        s = 0.0
        for j in range(hc):
            s -= P_moves_inv[i, j] * qv_head[j]
        sol[i] = s
    for i in range(hc, sol.shape[0]):
        sol[i] = 0.0
    for r in range(A_moves.shape[0]):
        s = 0.0
        for j in range(hc):
            s += A_moves[r, j] * sol[j]
        if not (lo[r] <= s <= up[r]):       # also False for NaN
            return False
    return True


class CondensedQp:
    """Cost, constraint rows and bound constants of the QP for one configuration.

    Parameters
    ----------
    cfg : MpcConfig
    maps : PredictionMaps
        Prediction maps of the outputs and torques in ``[s, dU]``.
    terminal : TerminalCost or None
    z : ndarray, shape ``(ns + hc + 1,)``
        The controller's work vector ``[x_hat, tau_prev, v, r]`` (read only, to compile the
        per-step kernels here rather than in a period).

    Attributes
    ----------
    qv, l, u : ndarray
        OSQP's linear cost and bounds, rewritten in place each step.
    nv, n_rows : int
        Number of variables and constraint rows.
    """

    def __init__(self, cfg: MpcConfig, maps: PredictionMaps, terminal: TerminalCost | None,
                 z: np.ndarray):
        hc, hp, nx = cfg.hc, cfg.hp, maps.nx
        ns = nx + 1
        self.hc, self.hp = hc, hp
        Tq, Tu, Tt = maps.Tq, maps.Tu, maps.Tt
        H = (cfg.w_q * Tq.T @ Tq + cfg.w_u10 * Tu.T @ Tu + cfg.w_tau * Tt.T @ Tt
             + cfg.w_dtau * np.eye(hc))
        G = cfg.w_q * Tq.T @ maps.Fq + cfg.w_u10 * Tu.T @ maps.Fu + cfg.w_tau * Tt.T @ maps.Ft
        g_r = -cfg.w_q * Tq.sum(axis=0)
        term = terminal
        if term is not None:
            # (x_N - x_ref r)^T Pf (x_N - x_ref r) with x_N = Xs s + Xu dU: a constant Hessian
            # term and a gradient linear in s and r, i.e. the same per-step product as without
            XuP = cfg.terminal_scale * (term.Xu.T @ term.weight(cfg))
            H = H + XuP @ term.Xu
            H = 0.5 * (H + H.T)
            G = G + XuP @ term.Xs
            g_r = g_r - XuP @ term.x_ref
        self.H = H
        self.G, self.g_r = G, g_r        # gradient 2 (G s + g_r r) of the unnormalized cost
        # normalize the cost (largest Hessian diagonal 1): tolerances then mean the same
        # whatever the overall scale of the weights; the minimizer is unchanged
        c = 1.0 / float(np.max(np.diag(2.0 * H)))
        Hn = 2.0 * c * H
        L = np.tril(np.ones((hc, hc)))                   # tau(k+j) = tau_prev + (L dU)_j
        m = np.zeros(hc)
        if cfg.qp_variables == "levels":                 # v = torques tau(k..k+hc-1)
            M = np.eye(hc) - np.eye(hc, k=-1)
            m[0] = -1.0
            M_mask = M != 0
        elif cfg.qp_variables == "whitened":             # v = R dU, Hn = R^T R
            M = scipy.linalg.solve_triangular(np.linalg.cholesky(Hn).T, np.eye(hc))
            M_mask = np.triu(np.ones((hc, hc), bool))
        else:                                            # v = dU
            M = np.eye(hc)
            M_mask = M != 0
        self.M, self.m_prev = M, m
        Pm = M.T @ Hn @ M
        # linear cost M^T (2c (G s + g_r r) + Hn m tau_prev) as one product with
        # z = [x, tau_prev, v, r] (zero columns for v)
        Gz = np.zeros((hc, ns + hc + 1))
        Gz[:, :ns] = M.T @ (2.0 * c * G)
        Gz[:, nx] += M.T @ (Hn @ m)
        grw = M.T @ (2.0 * c * g_r)
        Gz[:, -1] = grw
        self.Gz = Gz
        # predicted outputs [Psi, Upsilon + Theta m, Theta M] @ z[:ns + hc]
        Fy = maps.Fy.copy()
        Fy[:, nx] += maps.Ty @ m
        self.Yz = np.ascontiguousarray(np.hstack([Fy, maps.Ty @ M]))

        has_q = math.isfinite(cfg.q_min_rad) or math.isfinite(cfg.q_max_rad)
        has_u = math.isfinite(cfg.u10_max_m)
        self.has_q, self.has_u = has_q, has_u
        ns_slack = int(has_q) + int(has_u)
        nv = hc + ns_slack
        self.nv = nv
        self.jq = hc if has_q else -1
        self.ju = hc + int(has_q) if has_u else -1
        # slack scaling sigma = kappa * theta: quadratic term in theta at most 1 (as the
        # moves') and exact-penalty gradient l1 * kappa no larger than the cost gradient of a
        # 1 rad reference error, so that no dual variable dwarfs the others (OSQP's adaptive
        # rho stalls on a huge lone linear cost)
        g0 = max(float(np.linalg.norm(grw)), 1e-12)
        l1q, l2q = c * cfg.soft_q_l1, c * cfg.soft_q_l2          # normalized penalties
        l1u, l2u = c * cfg.soft_u10_l1, c * cfg.soft_u10_l2
        self.sq_scale = min(1.0 / math.sqrt(2.0 * l2q), g0 / l1q if l1q > 0 else math.inf)
        self.su_scale = min(1.0 / math.sqrt(2.0 * l2u), g0 / l1u if l1u > 0 else math.inf)

        zs = np.zeros((hc, ns_slack))
        LM = L @ M
        blocks = [np.hstack([LM, zs]), np.hstack([M, zs]),
                  np.hstack([np.zeros((ns_slack, hc)), np.eye(ns_slack)])]
        LM_mask = np.ones((hc, hc), bool) if cfg.qp_variables == "whitened" else LM != 0
        masks = [np.hstack([LM_mask, zs.astype(bool)]),
                 np.hstack([M_mask, zs.astype(bool)]), blocks[2] != 0]
        soft_F, soft_lo, soft_hi = [], [], []
        idx = np.arange(hp - 1, -1, -cfg.soft_stride)[::-1]    # constrained steps (last kept)
        nr = idx.size
        ninf, pinf = np.full(nr, -np.inf), np.full(nr, np.inf)
        for present, j, T, F, scale, lo_lim, hi_lim in (
            (has_q, self.jq, Tq, maps.Fq, self.sq_scale, cfg.q_min_rad, cfg.q_max_rad),
            (has_u, self.ju, Tu, maps.Fu, self.su_scale, -cfg.u10_max_m, cfg.u10_max_m),
        ):
            if not present:
                continue
            TM = T[idx] @ M
            Fm = F[idx].copy()
            Fm[:, nx] += T[idx] @ m
            for sign, lo_b, hi_b in ((-1.0, ninf, np.full(nr, hi_lim)),
                                     (1.0, np.full(nr, lo_lim), pinf)):
                blk = np.zeros((nr, nv))
                blk[:, :hc] = TM
                blk[:, j] = sign * scale
                msk = np.zeros((nr, nv), bool)
                msk[:, :hc] = True
                msk[:, j] = True
                blocks.append(blk)
                masks.append(msk)
                soft_F.append(Fm)
                soft_lo.append(lo_b)
                soft_hi.append(hi_b)
        A = np.vstack(blocks)
        mask = np.vstack(masks)
        E = 1.0 / np.maximum(np.linalg.norm(A, axis=1), 1e-300)
        self.A = E[:, None] * A
        self.A_mask = mask
        self.n_rows = A.shape[0]
        self.soft0 = 2 * hc + ns_slack

        # bounds of the tau and box rows, affine in tau_prev: l = l0 + kl tau_prev, u likewise
        tmax, dmax = cfg.tau_max_nm, cfg.dtau_max_nm
        a_tau = 1.0 + L @ m                    # tau rows: tau_j = (L M v)_j + a_tau_j tau_prev
        e2 = E[: 2 * hc]
        self.l0 = e2 * np.concatenate([np.full(hc, -tmax), np.full(hc, -dmax)])
        self.u0 = e2 * np.concatenate([np.full(hc, tmax), np.full(hc, dmax)])
        self.kb = -e2 * np.concatenate([a_tau, m])
        self.E_box0, self.m0 = float(E[hc]), float(m[0])

        def scaled(e, b):
            out = e * np.where(np.isfinite(b), b, 0.0)
            return np.where(np.isposinf(b), OSQP_INFTY, np.where(np.isneginf(b), -OSQP_INFTY, out))

        self.l = np.zeros(self.n_rows)
        self.u = np.zeros(self.n_rows)
        self.l[2 * hc: self.soft0] = 0.0
        self.u[2 * hc: self.soft0] = OSQP_INFTY
        Es = E[self.soft0:]
        if soft_F:
            self.FsE = np.ascontiguousarray(Es[:, None] * np.vstack(soft_F))
            self.lsE = scaled(Es, np.concatenate(soft_lo))
            self.usE = scaled(Es, np.concatenate(soft_hi))
        else:
            self.FsE = np.zeros((0, ns))
            self.lsE = self.usE = np.zeros(0)
        self.qv = np.zeros(nv)
        self.qv_head = self.qv[:hc]                 # contiguous view: the cost's moves part
        # compile (or load from numba's cache) the vector assembly now, not in a period
        assemble_qp_vectors(self.Gz, z, self.kb, self.u0, self.l0, self.FsE,
                             self.lsE, self.usE, self.soft0, 0.0, np.zeros(hc),
                             np.zeros(self.n_rows), np.zeros(self.n_rows))
        plan_moves(self.M, np.zeros(nv), z.copy(), ns)
        Pd = np.zeros((nv, nv))
        Pd[:hc, :hc] = Pm
        if has_q:
            self.qv[self.jq] = l1q * self.sq_scale
            Pd[self.jq, self.jq] = 2.0 * l2q * self.sq_scale ** 2
        if has_u:
            self.qv[self.ju] = l1u * self.su_scale
            Pd[self.ju, self.ju] = 2.0 * l2u * self.su_scale ** 2
        self.P_dense = Pd
        self.tau_max = tmax
        self.dtau_max = dmax
        # the closed form used when no constraint is active (unconstrained_solution): the
        # inverse of the torque variables' Hessian block and their columns of A; None if that
        # block is not positive definite (then every step goes to OSQP)
        try:
            np.linalg.cholesky(Pm)
            self.P_moves_inv = np.ascontiguousarray(np.linalg.inv(Pm))
        except np.linalg.LinAlgError:
            self.P_moves_inv = None
        self.A_moves = np.ascontiguousarray(self.A[:, :hc])
        self.sol_closed_form = np.zeros(nv)
        unconstrained_solution(np.eye(hc), np.zeros(hc), self.A_moves, np.zeros(self.n_rows),
                               np.zeros(self.n_rows), np.zeros(nv))  # compiled now

    def P_csc(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CSC data, row indices and column pointers of triu(P) on its fixed pattern."""
        hc, nv = self.hc, self.nv
        mask = np.zeros((nv, nv), bool)
        mask[:hc, :hc] = np.triu(np.ones((hc, hc), bool))
        mask[np.arange(hc, nv), np.arange(hc, nv)] = True
        cols, rows = np.nonzero(mask.T)
        indptr = np.searchsorted(cols, np.arange(nv + 1))
        return self.P_dense[rows, cols], rows, indptr

    def A_csc(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """CSC data, row indices and column pointers of ``A`` on its fixed pattern."""
        cols, rows = np.nonzero(self.A_mask.T)               # column-major, rows sorted
        indptr = np.searchsorted(cols, np.arange(self.nv + 1))
        return self.A[rows, cols], rows, indptr

    def P_matrix(self) -> sp.csc_matrix:
        """``triu(P)`` as a sparse matrix."""
        return sp.csc_matrix(self.P_csc(), shape=(self.nv, self.nv))

    def A_matrix(self) -> sp.csc_matrix:
        """The constraint matrix ``A`` as a sparse matrix."""
        return sp.csc_matrix(self.A_csc(), shape=(self.n_rows, self.nv))
