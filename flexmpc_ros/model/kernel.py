r"""Compiled step of the plant emulator (numba).

:class:`CompiledStep` runs one call of :meth:`FrozenTangentIntegrator.step
<flexmpc_ros.model.integrator.FrozenTangentIntegrator.step>` (predictor, frozen ERLS
coefficients at the mid-interval point, corrector, Pade (3, 4) sub-steps) as one compiled
function, and also returns the plant's outputs at the new state: the encoder angle, the
mid-span displacements in the model's own coordinates (``u10_local``, ``u9_local``) and the two
vibration outputs ``u10_erls`` and ``u10_chord``. It
computes the same equations as the numpy path of :mod:`flexmpc_ros.model.integrator` and
:mod:`flexmpc_ros.model.erls`, which stays the reference (the tests hold the two equal to a
relative 1e-12 over a 2 s run); only the order of the floating-point operations differs.

What makes it fast, besides compilation:

* the configuration-dependent matrices ``M, K, G1, G2`` are sums of ``5 x 3`` constant basis
  matrices weighted by trigonometric functions of the link angles; the kernel sums, link by
  link, only the entries that link's elements touch, each with its 5 weights;
* ``[I_n 0; S^T]`` applied to the full-vector columns is written out (copy plus one row);
* the two complex ``ndof x ndof`` factorizations are a small LU with partial pivoting on
  ``|re| + |im|`` (the pivot rule of LAPACK's ``zgetrf``).

Numba's on-disk cache keeps the machine code between processes; :func:`warm_up` compiles (or
loads) it and is called when an emulator is built, so no compilation happens inside a control
loop. When anything is out of the ordinary (a dead point, a non-finite state, a singular
propagator matrix) the kernel returns a status instead of raising, and the caller repeats the
step on the numpy path, which raises the error with its full explanation.
"""
from __future__ import annotations

import math
import time

import numba
import numpy as np

from flexmpc_ros.model import kinematics

#: statuses returned by the kernel (anything but OK: repeat the step on the numpy path)
OK, OUT_OF_RANGE, NOT_FINITE, SINGULAR = 0, 1, 2, 3
#: the ERLS choice, for the range check of each (hub rotation zeroed: none but the dead point)
CHART_A, CHART_BY, CHART_BX = 0, 1, 2

#: floating-point licences: fused multiply-add, reassociation and reciprocals, but not the
#: assumption that no NaN or infinity occurs (the kernel tests for them)
_FASTMATH = {"contract", "reassoc", "arcp", "nsz"}

_loop_closure = numba.njit(cache=True, nogil=True)(kinematics.loop_closure)


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _angles(q, lengths, q_dead, chart, cos_by_min, ang):
    """Link angles at ``q`` into ``ang`` = [th(3), dth(3), ddth(3)]; returns a status."""
    if not math.isfinite(q):
        return OUT_OF_RANGE
    if abs(q) >= q_dead:
        return OUT_OF_RANGE
    if chart == CHART_BY and abs(math.cos(q)) < cos_by_min:
        return OUT_OF_RANGE
    if chart == CHART_BX and abs(math.sin(q)) < cos_by_min:
        return OUT_OF_RANGE
    st, th2, th3, dth2, dth3, ddth2, ddth3, _ = _loop_closure(
        q, lengths[0], lengths[1], lengths[2], lengths[3])
    if st != 0:
        return OUT_OF_RANGE
    ang[0], ang[1], ang[2] = q, th2, th3
    ang[3], ang[4], ang[5] = 1.0, dth2, dth3
    ang[6], ang[7], ang[8] = 0.0, ddth2, ddth3
    return OK


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _configuration(ang, lengths, link_off, ent_i, ent_j, coef, nodes_i, nodes_s, rot_rows,
                   rot_link, M, K, G1, G2, S, S2):
    """``M, K, G1, G2, S, S2`` at the link angles ``ang`` (as ErlsModel.configuration).

    ``coef[kind, b, e]`` is the weight of basis function ``b`` of entry ``e``'s link in the
    matrix of ``kind`` (M, K, A1, A2); the entries of link ``l`` are
    ``link_off[l]:link_off[l + 1]`` and sit at ``(ent_i[e], ent_j[e])`` (an entry shared by two
    links appears once for each).
    """
    M[:] = 0.0
    K[:] = 0.0
    G1[:] = 0.0
    G2[:] = 0.0
    for link in range(3):
        th = ang[link]
        c, sn = math.cos(th), math.sin(th)
        g0, g1, g2, g3, g4 = 1.0, c, sn, c * c - sn * sn, 2.0 * sn * c
        d1 = ang[3 + link]
        d2 = ang[6 + link]
        for e in range(link_off[link], link_off[link + 1]):
            vm = (g0 * coef[0, 0, e] + g1 * coef[0, 1, e] + g2 * coef[0, 2, e]
                  + g3 * coef[0, 3, e] + g4 * coef[0, 4, e])
            vk = (g0 * coef[1, 0, e] + g1 * coef[1, 1, e] + g2 * coef[1, 2, e]
                  + g3 * coef[1, 3, e] + g4 * coef[1, 4, e])
            va1 = (g0 * coef[2, 0, e] + g1 * coef[2, 1, e] + g2 * coef[2, 2, e]
                   + g3 * coef[2, 3, e] + g4 * coef[2, 4, e])
            va2 = (g0 * coef[3, 0, e] + g1 * coef[3, 1, e] + g2 * coef[3, 2, e]
                   + g3 * coef[3, 3, e] + g4 * coef[3, 4, e])
            i, j = ent_i[e], ent_j[e]
            M[i, j] += vm
            K[i, j] += vk
            G1[i, j] += d1 * va1
            G2[i, j] += d2 * va1 + d1 * d1 * va2
    L1 = lengths[0]
    c0, s0 = math.cos(ang[0]), math.sin(ang[0])
    for k in range(nodes_i.shape[0]):
        link = nodes_i[k, 0]
        ix, iy = nodes_i[k, 1], nodes_i[k, 2]
        th = ang[link]
        c, sn = math.cos(th), math.sin(th)
        d1, d2 = ang[3 + link], ang[6 + link]
        Ls = nodes_s[k] * lengths[link]
        vx, vy = -Ls * d1 * sn, Ls * d1 * c
        ax = Ls * (-d2 * sn - d1 * d1 * c)
        ay = Ls * (d2 * c - d1 * d1 * sn)
        if link == 1:      # the coupler's base is B
            vx += -L1 * s0
            vy += L1 * c0
            ax += -L1 * c0
            ay += -L1 * s0
        S[ix], S[iy], S2[ix], S2[iy] = vx, vy, ax, ay
    for k in range(rot_rows.shape[0]):
        S[rot_rows[k]] = ang[3 + rot_link[k]]
        S2[rot_rows[k]] = ang[6 + rot_link[k]]


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _frozen_coefficients(x_m, ddq_m, n, alpha, beta, J_m, M, K, G1, G2, S, S2,
                         Mb, Db, Kb, c, vec, cols):
    """Tangent second-order system at ``x_m`` (as ErlsModel.frozen_coefficients).

    ``vec`` (at least 5 rows of ``n + 1``) and ``cols`` (``n + 1`` by ``3 n + 3``) are work
    arrays.
    """
    nf = n + 1
    dq = x_m[n]
    MS, MS2, G1du, G1u, G2u = vec[0], vec[1], vec[2], vec[3], vec[4]
    for i in range(nf):
        a = 0.0
        b = 0.0
        for j in range(nf):
            a += M[i, j] * S[j]
            b += M[i, j] * S2[j]
        MS[i], MS2[i] = a, b
        a = 0.0
        b = 0.0
        d = 0.0
        for j in range(n):
            a += G1[i, j] * x_m[j]
            b += G1[i, j] * x_m[n + 1 + j]
            d += G2[i, j] * x_m[n + 1 + j]
        G1du[i], G1u[i], G2u[i] = a, b, d
    # the full-vector columns [M | MS + G1 u | 2q'G1 + aM | h_v | q'^2 G2 + q''G1 | c]
    ncol = 3 * n + 3
    for i in range(nf):
        for j in range(n):
            cols[i, j] = M[i, j]
            cols[i, n + 1 + j] = (2.0 * dq) * G1[i, j] + alpha * M[i, j]
            cols[i, 2 * n + 2 + j] = (dq * dq) * G2[i, j] + ddq_m * G1[i, j]
        cols[i, n] = MS[i] + G1u[i]
        cols[i, 2 * n + 1] = 2.0 * (dq * MS2[i] + G1du[i] + dq * G2u[i])
        cols[i, 3 * n + 2] = (-dq * (dq * MS2[i] + 2.0 * G1du[i] + 2.0 * dq * G2u[i])
                              - ddq_m * G1u[i])
    # rows: the free rows as they are, the q row as S^T times the full rows (into row n)
    for col in range(ncol):
        v = 0.0
        for i in range(nf):
            v += S[i] * cols[i, col]
        cols[n, col] = v
    for i in range(nf):
        for j in range(nf):
            Mb[i, j] = cols[i, j]
            Db[i, j] = cols[i, n + 1 + j]
        for j in range(n):
            Kb[i, j] = cols[i, 2 * n + 2 + j]
        Kb[i, n] = 0.0
        c[i] = cols[i, 3 * n + 2]
    for i in range(n):
        for j in range(n):
            Db[i, j] += beta * K[i, j]
            Kb[i, j] += K[i, j]
    Mb[n, n] += J_m


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _lu(A, piv):
    """In-place LU of the complex matrix ``A`` with partial pivoting; False if singular."""
    n = A.shape[0]
    for k in range(n):
        p = k
        best = abs(A[k, k].real) + abs(A[k, k].imag)
        for i in range(k + 1, n):
            v = abs(A[i, k].real) + abs(A[i, k].imag)
            if v > best:
                best, p = v, i
        if best == 0.0:
            return False
        piv[k] = p
        if p != k:
            for j in range(n):
                A[k, j], A[p, j] = A[p, j], A[k, j]
        inv = 1.0 / A[k, k]
        for i in range(k + 1, n):
            A[i, k] *= inv
            f = A[i, k]
            if f != 0:
                for j in range(k + 1, n):
                    A[i, j] -= f * A[k, j]
    return True


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _lu_solve(A, piv, b):
    """Solve ``A x = b`` in place with the factors of :func:`_lu`."""
    n = A.shape[0]
    for k in range(n):
        p = piv[k]
        if p != k:
            b[k], b[p] = b[p], b[k]
    for i in range(n):
        s = b[i]
        for j in range(i):
            s -= A[i, j] * b[j]
        b[i] = s
    for i in range(n - 1, -1, -1):
        s = b[i]
        for j in range(i + 1, n):
            s -= A[i, j] * b[j]
        b[i] = s / A[i, i]


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _frozen_pass(x, x_m, ddq_m, tau, H, n_sub, n, alpha, beta, J_m, eq, poles, residues,
                 lengths, q_dead, chart, cos_by_min, link_off, ent_i, ent_j, coef, nodes_i,
                 nodes_s, rot_rows, rot_link, x1, x_half, mats, vec, cols, lus, pivs, cvec):
    """One frozen-coefficient interval: end state into ``x1``, mid state into ``x_half``.

    The remaining arguments are work arrays (see :func:`_step`).
    """
    nd = n + 1
    ang = vec[15, :9]
    st = _angles(x_m[-1], lengths, q_dead, chart, cos_by_min, ang)
    if st != OK:
        return st
    M, K, G1, G2, Mb, Db, Kb = mats[0], mats[1], mats[2], mats[3], mats[4], mats[5], mats[6]
    S, S2, c, g, Mbv, gKz, xn, xc = vec[5], vec[6], vec[7], vec[8], vec[9], vec[10], \
        vec[11:13].ravel(), vec[13:15].ravel()
    S[:] = 0.0
    S2[:] = 0.0
    _configuration(ang, lengths, link_off, ent_i, ent_j, coef, nodes_i, nodes_s, rot_rows,
                   rot_link, M, K, G1, G2, S, S2)
    _frozen_coefficients(x_m, ddq_m, n, alpha, beta, J_m, M, K, G1, G2, S, S2, Mb, Db, Kb, c,
                         vec, cols)
    for i in range(nd):
        g[i] = tau * eq[i] - c[i]
    h = H / n_sub
    npole = poles.shape[0]
    csts = cvec[1, :npole]
    for t in range(npole):
        cst = h / poles[t]
        csts[t] = cst
        cst2 = cst * cst
        for i in range(nd):
            for j in range(nd):
                lus[t, i, j] = Mb[i, j] + cst * Db[i, j] + cst2 * Kb[i, j]
        if not _lu(lus[t], pivs[t]):
            return SINGULAR
    xc[:] = x
    rhs = cvec[0]
    for step in range(n_sub):
        for i in range(nd):
            a = 0.0
            b = 0.0
            for j in range(nd):
                a += Mb[i, j] * xc[j]
                b += Kb[i, j] * xc[nd + j]
            Mbv[i] = a
            gKz[i] = g[i] - b
        xn[:] = 0.0
        for t in range(npole):
            cst = csts[t]
            r2 = 2.0 * residues[t]
            for i in range(nd):
                rhs[i] = Mbv[i] + cst * gKz[i]
            _lu_solve(lus[t], pivs[t], rhs)
            for i in range(nd):
                yv = rhs[i]
                xn[i] += (r2 * yv).real
                xn[nd + i] += (r2 * (xc[nd + i] + cst * yv)).real
        xc[:] = xn
        if n_sub % 2 == 0:
            if step + 1 == n_sub // 2:
                x_half[:] = xc
        else:
            if step + 1 == n_sub // 2:
                x_half[:] = 0.5 * xc
            elif step + 1 == n_sub // 2 + 1:
                x_half += 0.5 * xc
    if n_sub == 1:
        x_half[:] = 0.5 * (x + xc)
    x1[:] = xc
    return OK


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _unpack(fc, ic):
    """Views of the constants packed by :class:`CompiledStep` into ``fc`` and ``ic``."""
    n, chart, i_ua, i_u9, i_u10, n_nodes, n_rot, n_ent, i_u5, i_u6 = (
        ic[0], ic[1], ic[2], ic[3], ic[4], ic[5], ic[6], ic[7], ic[8], ic[9])
    nd = n + 1
    o = 10
    link_off = ic[o:o + 4]
    o += 4
    ent_i = ic[o:o + n_ent]
    o += n_ent
    ent_j = ic[o:o + n_ent]
    o += n_ent
    nodes_i = ic[o:o + 3 * n_nodes].reshape((n_nodes, 3))
    o += 3 * n_nodes
    rot_rows = ic[o:o + n_rot]
    o += n_rot
    rot_link = ic[o:o + n_rot]
    alpha, beta, J_m, q_dead, cos_by_min = fc[0], fc[1], fc[2], fc[3], fc[4]
    lengths = fc[5:9]
    poles = np.empty(2, dtype=np.complex128)
    residues = np.empty(2, dtype=np.complex128)
    for t in range(2):
        poles[t] = complex(fc[9 + 2 * t], fc[10 + 2 * t])
        residues[t] = complex(fc[13 + 2 * t], fc[14 + 2 * t])
    o = 17
    eq = fc[o:o + nd]
    o += nd
    nodes_s = fc[o:o + n_nodes]
    o += n_nodes
    coef = fc[o:o + 20 * n_ent].reshape((4, 5, n_ent))
    return (n, chart, i_ua, i_u9, i_u10, i_u5, i_u6, link_off, ent_i, ent_j, nodes_i,
            rot_rows, rot_link, alpha, beta, J_m, q_dead, cos_by_min, lengths, poles, residues,
            eq, nodes_s, coef)


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _f(x, tau, fc, ic, out):
    """``x' = f(x, tau)`` of the ERLS equations into ``out`` (as ErlsModel.f); a status."""
    (n, chart, _i_ua, _i_u9, _i_u10, _i_u5, _i_u6, link_off, ent_i, ent_j, nodes_i, rot_rows,
     rot_link, alpha, beta, J_m, q_dead, cos_by_min, lengths, _poles, _residues, eq, nodes_s,
     coef) = _unpack(fc, ic)
    nd = n + 1
    ang = np.empty(9)
    st = _angles(x[2 * nd - 1], lengths, q_dead, chart, cos_by_min, ang)
    if st != OK:
        return st
    M = np.zeros((nd, nd))
    K = np.zeros((nd, nd))
    G1 = np.zeros((nd, nd))
    G2 = np.zeros((nd, nd))
    S = np.zeros(nd)
    S2 = np.zeros(nd)
    _configuration(ang, lengths, link_off, ent_i, ent_j, coef, nodes_i, nodes_s, rot_rows,
                   rot_link, M, K, G1, G2, S, S2)
    dq = x[n]
    uf = np.zeros(nd)
    duf = np.zeros(nd)
    uf[:n] = x[nd:nd + n]
    duf[:n] = x[:n]
    MS = M @ S
    G1u = G1 @ uf
    Mdu = M @ duf
    h = (M @ S2) * dq * dq + 2.0 * dq * (G1 @ duf) + dq * dq * (G2 @ uf)
    A = np.empty((nd, nd))
    A[:n, :n] = M[:n, :n]
    A[:n, n] = MS[:n] + G1u[:n]
    A[n, :n] = MS[:n]
    A[n, n] = S @ MS + S @ G1u + J_m
    r = h + alpha * Mdu
    full = r + beta * (K @ duf) + K @ uf
    b = np.empty(nd)
    b[:n] = -full[:n]
    b[n] = -(S @ r)
    for i in range(nd):
        b[i] += tau * eq[i]
    acc = np.linalg.solve(A, b)
    for i in range(nd):
        if not math.isfinite(acc[i]):
            return NOT_FINITE
    out[:nd] = acc
    out[nd:] = x[:nd]
    return OK


def work_sizes(nd):
    """Lengths of the float, complex and integer scratch arrays of :func:`_step`."""
    n_vec = max(nd, 9)
    nf = 5 * 2 * nd + 7 * nd * nd + 16 * n_vec + nd * (3 * nd) + 9
    return nf, 2 * nd * nd + 2 * nd, 2 * nd


@numba.njit(cache=True, nogil=True)
def _views(nd, work, cwork, iwork):
    """The named scratch arrays of :func:`_step`, as views into the three flat buffers."""
    n_vec = max(nd, 9)
    o = 0
    xc = work[o:o + 2 * nd]
    o += 2 * nd
    a = work[o:o + nd]
    o += 2 * nd
    x_m = work[o:o + 2 * nd]
    o += 2 * nd
    x1 = work[o:o + 2 * nd]
    o += 2 * nd
    x_half = work[o:o + 2 * nd]
    o += 2 * nd
    mats = work[o:o + 7 * nd * nd].reshape((7, nd, nd))
    o += 7 * nd * nd
    vec = work[o:o + 16 * n_vec].reshape((16, n_vec))
    o += 16 * n_vec
    cols = work[o:o + nd * 3 * nd].reshape((nd, 3 * nd))
    o += nd * 3 * nd
    ang = work[o:o + 9]
    lus = cwork[:2 * nd * nd].reshape((2, nd, nd))
    cvec = cwork[2 * nd * nd:2 * nd * nd + 2 * nd].reshape((2, nd))
    pivs = iwork[:2 * nd].reshape((2, nd))
    return xc, a, x_m, x1, x_half, mats, vec, cols, lus, pivs, cvec, ang


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _step(x, acc, io, tau, dt_s, n_frozen, n_sub, corrector, fc, ic, work, cwork, iwork):
    """One emulator step on the packed arrays of :class:`CompiledStep` (a status).

    ``x`` (``2 ndof``) and ``acc`` (``ndof``, the previous interval's mean acceleration) are
    read only. ``io`` receives ``[x_new (2 ndof) | acc_new (ndof) | y (5)]`` with the outputs
    ``y = [q_encoder, u10_local, u9_local, u10_erls, u10_chord]`` (only on ``OK``).
    ``work``, ``cwork`` and ``iwork`` are scratch (:func:`work_arrays`), reused between
    calls so that a step allocates nothing.
    """
    (n, chart, i_ua, i_u9, i_u10, i_u5, i_u6, link_off, ent_i, ent_j, nodes_i, rot_rows,
     rot_link, alpha, beta, J_m, q_dead, cos_by_min, lengths, poles, residues, eq, nodes_s,
     coef) = _unpack(fc, ic)
    nd = n + 1

    H = dt_s / n_frozen
    xc, a, x_m, x1, x_half, mats, vec, cols, lus, pivs, cvec, ang = _views(
        nd, work, cwork, iwork)
    xc[:] = x
    a[:] = acc
    n_eff = max(n_sub, 2) if corrector else n_sub
    for _ in range(n_frozen):
        for i in range(nd):
            x_m[i] = xc[i] + 0.5 * H * a[i]
            x_m[nd + i] = xc[nd + i] + 0.5 * H * xc[i] + 0.125 * H * H * a[i]
        for i in range(nd - 1):             # elastic coordinates: not extrapolated with a
            x_m[i] = xc[i]
            x_m[nd + i] = xc[nd + i] + 0.5 * H * xc[i]
        for _p in range(1 + corrector):
            st = _frozen_pass(xc, x_m, a[nd - 1], tau, H, n_eff, n, alpha, beta, J_m, eq,
                              poles, residues, lengths, q_dead, chart, cos_by_min, link_off,
                              ent_i, ent_j, coef, nodes_i, nodes_s, rot_rows, rot_link, x1,
                              x_half, mats, vec, cols, lus, pivs, cvec)
            if st != OK:
                return st
            x_m[:] = x_half
            for i in range(nd):
                a[i] = (x1[i] - xc[i]) / H
        for i in range(2 * nd):
            if not math.isfinite(x1[i]):
                return NOT_FINITE
        xc[:] = x1
    st = _angles(xc[-1], lengths, q_dead, chart, cos_by_min, ang)
    if st != OK:
        return st
    q = xc[-1]
    if i_ua >= 0:
        q += xc[nd + i_ua]
    # the vibration outputs (as ErlsModel.vibration_outputs): positions relative to D
    st, _t2, th3h, _d2, _d3, _dd2, _dd3, _ = _loop_closure(
        q, lengths[0], lengths[1], lengths[2], lengths[3])
    if st != 0:
        return OUT_OF_RANGE
    L3 = lengths[2]
    th3 = ang[2]
    c3, s3 = math.cos(th3), math.sin(th3)
    u9, u10 = xc[nd + i_u9], xc[nd + i_u10]
    cx, cy = L3 * c3 + xc[nd + i_u5], L3 * s3 + xc[nd + i_u6]
    mx, my = 0.5 * L3 * c3 + u9, 0.5 * L3 * s3 + u10
    ch, sh = math.cos(th3h), math.sin(th3h)
    io[:2 * nd] = xc
    io[2 * nd:3 * nd] = a
    io[3 * nd] = q
    io[3 * nd + 1] = -s3 * u9 + c3 * u10
    io[3 * nd + 2] = c3 * u9 + s3 * u10
    io[3 * nd + 3] = -sh * (mx - 0.5 * L3 * ch) + ch * (my - 0.5 * L3 * sh)
    io[3 * nd + 4] = (cx * my - cy * mx) / math.sqrt(cx * cx + cy * cy)
    return OK


class CompiledStep:
    """The constants of one :class:`~flexmpc_ros.model.erls.ErlsModel`, packed for the kernel.

    Two flat arrays (floats, integers) carry them, so that a call converts few arguments.
    ``step(x, tau, dt_s, n_frozen, n_sub, corrector, acc)`` returns ``(status, x_new, acc_new,
    y)`` with ``y = [q_encoder, u10_local, u9_local, u10_erls, u10_chord]`` at ``x_new``; on a
    status other than ``OK`` the other values are undefined and nothing was changed.
    """

    def __init__(self, model, poles: np.ndarray, residues: np.ndarray):
        from flexmpc_ros.model.erls import COS_BY_MIN

        nf = model.n_full
        basis = model._basis.reshape(4, 3, 5, nf, nf)    # kind (M, K, A1, A2), link, b
        link_off = [0]
        ent_i, ent_j, coef = [], [], []
        for link in range(3):
            touched = np.any(basis[:, link] != 0.0, axis=(0, 1))
            ii, jj = np.nonzero(touched)
            ent_i.append(ii)
            ent_j.append(jj)
            coef.append(basis[:, link][:, :, ii, jj])
            link_off.append(link_off[-1] + ii.size)
        nodes = np.array([(lk, ix, iy) for lk, _, ix, iy in model._node_rows], dtype=np.int64)
        p = model.params
        chart = {"A_rotation": CHART_A, "B_y": CHART_BY, "B_x": CHART_BX}[p.erls_zeroed]
        self._ic = np.concatenate([
            [model.n_elastic, chart, -1 if model.i_uA is None else model.i_uA,
             model.i_u9, model.i_u10, len(nodes), model._rot_rows.size, link_off[-1],
             model.mesh.index["u5"], model.mesh.index["u6"]],
            link_off, *ent_i, *ent_j, nodes.ravel(), model._rot_rows, model._rot_link,
        ]).astype(np.int64)
        poles = np.asarray(poles, dtype=complex)
        residues = np.asarray(residues, dtype=complex)
        if poles.shape != (2,) or residues.shape != (2,):
            raise ValueError("the kernel takes the two upper poles of the (3, 4) Pade form")
        self._fc = np.concatenate([
            [p.alpha, p.beta, p.J_m, math.inf if model._q_dead is None else model._q_dead,
             COS_BY_MIN], model._lengths,
            np.column_stack([poles.real, poles.imag]).ravel(),
            np.column_stack([residues.real, residues.imag]).ravel(),
            model.input_vector, [s for _, s, _, _ in model._node_rows],
            np.concatenate(coef, axis=2).ravel(),
        ]).astype(float)
        self._nd = model.ndof
        nf, nc, ni = work_sizes(model.ndof)
        self._work = np.zeros(nf)
        self._cwork = np.zeros(nc, dtype=np.complex128)
        self._iwork = np.zeros(ni, dtype=np.int64)
        # the kernel does not check bounds: the buffers must hold every view _step takes
        views = _views(model.ndof, self._work, self._cwork, self._iwork)
        if views[-1].size != 9 or views[8].shape != (2, model.ndof, model.ndof):
            raise RuntimeError("kernel scratch sizes (work_sizes) do not match its views")
        self._n_io = 3 * model.ndof + 5

    def f(self, x, tau):
        """``f(x, tau)`` compiled (the equations of ``ErlsModel.f``); ``DeadPointError`` or
        ``FloatingPointError`` where the model would raise."""
        out = np.empty(2 * self._nd)
        st = _f(np.asarray(x, dtype=float), float(tau), self._fc, self._ic, out)
        if st == OUT_OF_RANGE:
            from flexmpc_ros.model.kinematics import DeadPointError

            raise DeadPointError(f"q = {x[-1]!r} rad is outside the model's valid range")
        if st != OK:
            raise FloatingPointError("f is not finite")
        return out

    def step(self, x, tau, dt_s, n_frozen, n_sub, corrector, acc):
        nd = self._nd
        io = np.empty(self._n_io)                    # a new buffer: the results are its views
        st = _step(x, acc, io, float(tau), float(dt_s), int(n_frozen), int(n_sub),
                   bool(corrector), self._fc, self._ic, self._work, self._cwork, self._iwork)
        return st, io[:2 * nd], io[2 * nd:3 * nd], io[3 * nd:]


_WARM_S: float | None = None


def warm_up() -> float:
    """Compile (or load from numba's cache) the kernel once per process; returns seconds spent."""
    global _WARM_S
    if _WARM_S is None:
        from flexmpc_ros.model.erls import ErlsModel
        from flexmpc_ros.model.integrator import pade_poles

        t0 = time.perf_counter()
        model = ErlsModel()
        kern = CompiledStep(model, *pade_poles(3, 4))
        kern.step(np.zeros(model.nstates), 0.0, 1e-3, 1, 2, True, np.zeros(model.ndof))
        _WARM_S = time.perf_counter() - t0
    return _WARM_S
