r"""Terminal cost of the MPC: the cost-to-go of an unconstrained infinite-horizon LQ tail.

Quasi-infinite horizon (``terminal_cost``, weight :math:`\lambda` = ``terminal_scale``): the
term :math:`\lambda\,(\xi(k+H_p) - \xi_{ref})^T P_f\,(\xi(k+H_p) - \xi_{ref})` of the MPC's
cost, with :math:`P_f` the cost-to-go of an unconstrained infinite-horizon LQ tail on the plant
part of the model (the observer's disturbance states ``d_*`` get none), from the DARE, minus the
stage cost of the last predicted state that the sum already counts (see
:func:`terminal_lqr_weight`); :math:`\xi_{ref}` is the rest state at the reference
(:func:`rest_state`: every state at rest, the crank output at :math:`r`). Two tails:

``"lqr"``
    :math:`\xi = x`, the tail's input the torque with weight ``terminal_r`` on
    :math:`\tau^2`, stage weight :math:`C_w^T W C_w` (:math:`W = \mathrm{diag}(w_q, w_{u10})`).
``"lqr_moves"`` (default)
    :math:`\xi = [x; \tau(k+H_p-1)]`, the tail's input the torque *move* with weight
    ``terminal_r`` on :math:`\Delta\tau^2`; the torque held at the end of the horizon is part
    of the terminal state, stage weight :math:`\mathrm{blkdiag}(C_w^T W C_w, w_\tau)`. With
    ``terminal_r = w_dtau`` this is the MPC's own cost continued to infinity (exact for the
    unconstrained problem with ``hc = hp``).

The tail ignores the constraints: with the MPC's own move weight it believes it can brake with
any torque, and the predicted approach is too fast. On the flexible four-bar (scenario S0,
``hp = 55``, default stage weights) the overshoot is 13 % without terminal cost, 9 % with the
exact ``"lqr_moves"`` tail (``terminal_r = w_dtau``), 3.7 to 7 % with ``"lqr"`` tails, and
1.9 % with ``"lqr_moves"`` and ``terminal_r = 200``: a large move weight makes the assumed tail
reverse the torque slowly, about as slowly as the torque limit forces the real one to.
Per step the terminal cost changes nothing: it adds a constant to the Hessian and terms in
``x_hat``, ``tau_prev`` and ``r`` to the gradient's precomputed map. With ``delay_steps = 1``
the tail ignores the delay.
"""
from __future__ import annotations

import numpy as np
import scipy.linalg

from flexmpc_ros.control.riccati import solve_control_riccati
from flexmpc_ros.model.linear import LinearSystem

#: Regularization of the terminal LQ state weight, relative to its largest diagonal entry in
#: the balanced coordinates of A (so that it is tiny for every state whatever its unit).
TERMINAL_STATE_REG = 1e-12


def plant_state_indices(sys: LinearSystem, n_plant_states: int = 0) -> np.ndarray:
    """Indices of the plant states of a (possibly disturbance-augmented) prediction model.

    Parameters
    ----------
    sys : LinearSystem
    n_plant_states : int
        ``> 0``: the first ``n_plant_states`` states. ``0``: every state whose name does not
        start with ``"d_"`` (the observer appends its disturbance states as ``d_<name>``).

    Returns
    -------
    ndarray of int, shape ``(n_plant,)``
    """
    n = sys.nstates
    if n_plant_states > 0:
        if n_plant_states > n:
            raise ValueError(f"n_plant_states must be <= nstates = {n}, got {n_plant_states}")
        return np.arange(n_plant_states)
    idx = np.array([i for i, name in enumerate(sys.state_names) if not name.startswith("d_")],
                   dtype=int)
    if idx.size == 0:
        raise ValueError(f"no plant state (every state name starts with 'd_'): {sys.state_names}")
    return idx


def rest_state(A, c, tol: float = 1e-9) -> np.ndarray:
    r"""Least-norm rest state with unit output: :math:`x = A x`, :math:`c x = 1`.

    The rest states are the null space of :math:`A - I`, found by an SVD of the *balanced*
    matrix :math:`D^{-1} (A - I) D` (``scipy.linalg.matrix_balance``; the plant's model mixes
    metres, radians and their rates, which hides the gap between zero and the small singular
    values of the elastic modes in the unbalanced matrix). Within that null space (orthonormal
    basis :math:`N` in the original coordinates) the least-norm :math:`x = N \alpha` with
    :math:`c N \alpha = 1` is returned; the rest state at a reference ``r`` is ``r`` times it.

    Parameters
    ----------
    A : ndarray, shape ``(n, n)``
        Discrete state matrix.
    c : ndarray, shape ``(n,)``
        Output row (the crank angle's row of ``C``).
    tol : float
        Singular values below ``tol`` times the largest (balanced) count as zero.

    Returns
    -------
    ndarray, shape ``(n,)``

    Raises
    ------
    ValueError
        If no rest state moves the output (no eigenvalue 1 whose eigenvector ``c`` sees).
    """
    n = A.shape[0]
    Ab, (d, _perm) = scipy.linalg.matrix_balance(A, permute=False, separate=True)
    _, sv, vt = np.linalg.svd(Ab - np.eye(n))
    rank = int(np.sum(sv > tol * max(float(sv[0]), 1e-300)))
    if rank == n:
        raise ValueError("the model has no rest state (A - I is regular): a terminal cost "
                         "around the reference needs an integrating output")
    N, _ = np.linalg.qr(d[:, None] * vt[rank:].T)         # back to x = D w, orthonormal
    cn = np.asarray(c, dtype=float) @ N
    nrm2 = float(cn @ cn)
    if not nrm2 > (1e-12 * np.linalg.norm(c)) ** 2:
        raise ValueError("no rest state of the model moves the reference output")
    return N @ (cn / nrm2)


def terminal_lqr_weight(A, B, Q0, r: float, reg: float = TERMINAL_STATE_REG):
    r"""Terminal weight of an infinite-horizon LQ tail: :math:`P - Q_0`.

    :math:`P` solves the control DARE

    .. math::
        P = A^T P A - A^T P B (r + B^T P B)^{-1} B^T P A + Q,\qquad
        Q = Q_0 + \epsilon\,\bar q\,D^{-2},

    with :math:`D` the balancing scaling of ``A`` (``scipy.linalg.matrix_balance``),
    :math:`\bar q` the largest diagonal entry of :math:`D Q_0 D` and :math:`\epsilon` =
    ``reg``: the tiny regularization makes :math:`Q > 0` in balanced units (so the DARE is
    solvable whatever the detectability of the weighted outputs) without changing :math:`P`
    noticeably. The equation is solved with
    :func:`flexmpc_ros.control.riccati.solve_control_riccati`, which scales the badly
    conditioned plant model (modes up to 6.7 kHz, ``cond(A)`` about 1e18 at 1 ms) before
    calling ``scipy.linalg.solve_discrete_are`` and checks the residual.

    :math:`x^T P x` is the LQ cost-to-go from :math:`x` *including* the stage cost
    :math:`x^T Q_0 x` of :math:`x` itself. The MPC's sum already counts the stage cost of the
    last predicted state, so the terminal weight is the rest,
    :math:`P - Q_0 = (A - BK)^T P (A - BK) + K^T r K + \epsilon\,\bar q\,D^{-2} \succeq 0`.

    Parameters
    ----------
    A : ndarray, shape ``(n, n)``
    B : ndarray, shape ``(n, 1)``
    Q0 : ndarray, shape ``(n, n)``
        Symmetric positive semi-definite stage weight of the state.
    r : float
        Input weight (> 0).
    reg : float
        Relative regularization :math:`\epsilon`.

    Returns
    -------
    Pf : ndarray, shape ``(n, n)``
        The terminal weight :math:`P - Q_0`, symmetric positive semi-definite.
    P : ndarray, shape ``(n, n)``
        The DARE solution.

    Raises
    ------
    ValueError
        If the Riccati equation has no accurate solution.
    """
    _, (d, _perm) = scipy.linalg.matrix_balance(A, permute=False, separate=True)
    qbar = float(np.max(np.diag(Q0) * d * d))
    Q = Q0 + np.diag(reg * (qbar if qbar > 0.0 else 1.0) / (d * d))
    try:
        P, _method = solve_control_riccati(A, B, Q, np.array([[float(r)]]))
    except ValueError as exc:
        raise ValueError(f"the terminal cost's control Riccati equation has no solution ({exc})"
                         ) from None
    P = 0.5 * (P + P.T)
    Pf = P - Q0
    return 0.5 * (Pf + Pf.T), P


class TerminalCost:
    r"""Model, stage weight and prediction maps of the terminal cost's state, and its weight.

    Parameters
    ----------
    sys : LinearSystem
        The prediction model (without the delay augmentation).
    config : MpcConfig
        ``terminal_cost`` (``"lqr"`` or ``"lqr_moves"``), ``n_plant_states``, output names.
    iq, iu : int
        Indices of the crank-angle and deflection outputs of ``sys``.
    Xs, Xu : ndarray, shapes ``(nz, ns)``, ``(nz, hc)``
        Terminal state of the prediction model, :math:`\hat z(k+H_p) = X_s s + X_u \Delta
        \mathcal U` (``z`` with the delay state, if any, already folded).
    T_last : ndarray, shape ``(ns + hc,)``
        The torque :math:`\tau(k+H_p-1)` held at the end of the horizon, same maps.

    Attributes
    ----------
    A, B : ndarray
        The tail's model.
    Cw : ndarray, shape ``(2, n_tail)``
        Rows of ``q`` and ``u10`` on the tail's state.
    x_ref : ndarray, shape ``(n_tail,)``
        Rest state for a unit reference.
    Xs, Xu : ndarray
        Prediction maps of the tail's state.
    ip : ndarray of int
        Indices of the plant states that get the terminal cost.
    Pf, P : ndarray or None
        Terminal weight and DARE solution of the weights last asked for (:meth:`weight`).
    """

    def __init__(self, sys: LinearSystem, config, iq: int, iu: int, Xs, Xu, T_last):
        cfg = config
        self.kind = cfg.terminal_cost
        ip = plant_state_indices(sys, cfg.n_plant_states)
        A, B = sys.A[np.ix_(ip, ip)], sys.B[ip]
        rows = [iq, iu]
        if np.any(sys.D[rows] != 0.0):
            raise ValueError(f"terminal_cost={cfg.terminal_cost!r} needs D = 0 on the outputs "
                             f"{cfg.q_output!r} and {cfg.u10_output!r}, got {sys.D[rows, 0]}")
        Cw = sys.C[np.ix_(rows, ip)]
        x_ref = rest_state(A, Cw[0])
        Xs, Xu = Xs[ip], Xu[ip]
        if cfg.terminal_cost == "lqr_moves":
            # tail state [x; tau(i-1)], input the move: x+ = A x + B tau(i-1) + B dtau
            npl = ip.size
            Av = np.eye(npl + 1)
            Av[:npl, :npl] = A
            Av[:npl, npl:] = B
            A, B = Av, np.vstack([B, [[1.0]]])
            Cw = np.hstack([Cw, np.zeros((2, 1))])
            x_ref = np.append(x_ref, 0.0)
            Xs = np.vstack([Xs, T_last[None, : Xs.shape[1]]])
            Xu = np.vstack([Xu, T_last[None, Xs.shape[1]:]])
        self.A, self.B, self.Cw, self.x_ref, self.ip = A, B, Cw, x_ref, ip
        self.Xs, self.Xu = np.ascontiguousarray(Xs), np.ascontiguousarray(Xu)
        self._key = None
        self.Pf = self.P = None

    def weight(self, config) -> np.ndarray:
        """The terminal weight for the weights of ``config`` (the DARE is solved when
        ``w_q``, ``w_u10``, ``w_tau`` or ``terminal_r`` change); read-only."""
        cfg = config
        key = (cfg.w_q, cfg.w_u10, cfg.w_tau, cfg.terminal_r)
        if self._key != key:
            Cw = self.Cw
            Q0 = cfg.w_q * np.outer(Cw[0], Cw[0]) + cfg.w_u10 * np.outer(Cw[1], Cw[1])
            if self.kind == "lqr_moves":
                Q0[-1, -1] += cfg.w_tau           # the held torque's stage weight
            Pf, P = terminal_lqr_weight(self.A, self.B, Q0, cfg.terminal_r)
            Pf.setflags(write=False)
            P.setflags(write=False)
            self._key, self.Pf, self.P = key, Pf, P
        return self.Pf
