r"""Discrete algebraic Riccati equations of the Kalman filter and, by duality, of the LQ regulator.

The observer's gain and the MPC's terminal cost both solve their DARE here, scaled first and
with the residual checked (the plant's model has ``cond(A)`` about 1e18 at 1 ms).
"""
from __future__ import annotations

import hashlib
from collections import OrderedDict

import numpy as np
import scipy.linalg

#: Solutions kept per process, keyed by the exact bytes of ``(A, C, Q, R, tol)``. The DARE of
#: the 26-state model takes tens of milliseconds, and a study builds the same controller (the
#: nominal model, not the perturbed plant) for every point a worker runs.
CACHE_SIZE = 8
_cache: OrderedDict[bytes, tuple[np.ndarray, str]] = OrderedDict()


def _key(*arrays, tol: float) -> bytes:
    h = hashlib.sha1(repr(float(tol)).encode())
    for a in arrays:
        a = np.ascontiguousarray(a, dtype=float)
        h.update(repr(a.shape).encode())
        h.update(a.tobytes())
    return h.digest()


def _riccati_residual(A, C, Q, R, P) -> float:
    S = C @ P @ C.T + R
    res = A @ P @ A.T - A @ P @ C.T @ np.linalg.solve(S, C @ P @ A.T) + Q - P
    return float(np.linalg.norm(res) / max(np.linalg.norm(P), np.linalg.norm(Q), 1e-300))


def _doubling(A, C, Q, R, max_iter=60):
    """Structured doubling algorithm for the filter DARE (no inverse of A needed)."""
    n = A.shape[0]
    I = np.eye(n)
    Ak, Gk, Hk = A.T.copy(), C.T @ np.linalg.solve(R, C), Q.copy()
    for _ in range(max_iter):
        W = I + Gk @ Hk
        WA, WG = np.linalg.solve(W, Ak), np.linalg.solve(W, Gk)
        H_new = Hk + Ak.T @ Hk @ WA
        Gk = Gk + Ak @ WG @ Ak.T
        Ak = Ak @ WA
        H_new, Gk = 0.5 * (H_new + H_new.T), 0.5 * (Gk + Gk.T)
        if not np.all(np.isfinite(H_new)):
            break
        done = np.linalg.norm(H_new - Hk) <= 1e-13 * np.linalg.norm(H_new)
        Hk = H_new
        if done:
            break
    return Hk


def solve_filter_riccati(A, C, Q, R, tol=1e-6) -> tuple[np.ndarray, str]:
    r"""Steady a-priori covariance of the Kalman filter: the solution of the DARE.

    .. math::
        P = A P A^T - A P C^T (C P C^T + R)^{-1} C P A^T + Q

    The plant's discrete model is badly scaled (states in m and rad next to velocities,
    elastic modes up to several kHz that a 1 ms ZOH turns into eigenvalues near 1e-8, so
    ``cond(A)`` is about 1e18). The problem is therefore first scaled, :math:`x = T z` with
    :math:`T = \operatorname{diag}(\sqrt{Q_{ii}})` and the outputs by :math:`R^{-1/2}`, and
    solved with :func:`scipy.linalg.solve_discrete_are`; if that fails or its relative
    residual exceeds ``tol``, a structured doubling iteration (which needs no inverse of
    :math:`A`) is used instead.

    Parameters
    ----------
    A : ndarray, shape ``(n, n)``
    C : ndarray, shape ``(p, n)``
    Q : ndarray, shape ``(n, n)``, symmetric positive semi-definite
    R : ndarray, shape ``(p, p)``, diagonal positive definite
    tol : float
        Largest accepted relative residual of the scaled equation (Frobenius norm, relative
        to the larger of the solution's and :math:`Q`'s).

    Returns
    -------
    P : ndarray, shape ``(n, n)``
    method : str
        ``"scipy"`` or ``"doubling"``.

    Raises
    ------
    ValueError
        If neither method gives a finite solution with a residual below ``tol``.

    Notes
    -----
    The last :data:`CACHE_SIZE` solutions are kept; equal inputs (byte for byte) return a copy
    of the stored solution.
    """
    key = _key(A, C, Q, R, tol=tol)
    hit = _cache.get(key)
    if hit is not None:
        _cache.move_to_end(key)
        return hit[0].copy(), hit[1]
    P, method = _solve_filter_riccati(A, C, Q, R, tol)
    _cache[key] = (P.copy(), method)
    while len(_cache) > CACHE_SIZE:
        _cache.popitem(last=False)
    return P, method


def _solve_filter_riccati(A, C, Q, R, tol):
    d = np.sqrt(np.clip(np.diag(Q), 0.0, None))
    t = np.where(d > 0.0, d, 1.0)
    r = np.sqrt(np.diag(R))
    As = A * (t[None, :] / t[:, None])
    Cs = C * t[None, :] / r[:, None]
    Qs = Q / np.outer(t, t)
    unscale = np.outer(t, t)
    residuals = []
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for method in ("scipy", "doubling"):
            result = _try_riccati(method, As, Cs, Qs, tol, residuals)
            if result is not None:
                return result * unscale, method
    raise ValueError(
        "no solution of the Kalman filter Riccati equation within relative residual "
        f"{tol:.0e} ({'; '.join(residuals)}); the model may not be detectable with this noise "
        "setting"
    )


def _try_riccati(method, As, Cs, Qs, tol, residuals):
    """One solver on the scaled problem (unit R); the solution or None (reason appended)."""
    eye = np.eye(Cs.shape[0])
    try:
        if method == "scipy":
            Ps = scipy.linalg.solve_discrete_are(As.T, Cs.T, Qs, eye)
        else:
            Ps = _doubling(As, Cs, Qs, eye)
    except (np.linalg.LinAlgError, ValueError) as exc:
        residuals.append(f"{method}: {exc}")
        return None
    Ps = 0.5 * (Ps + Ps.T)
    if not np.all(np.isfinite(Ps)):
        residuals.append(f"{method}: not finite")
        return None
    res = _riccati_residual(As, Cs, Qs, eye, Ps)
    if not res <= tol:
        residuals.append(f"{method}: relative residual {res:.2e}")
        return None
    return Ps


def solve_control_riccati(A, B, Q, R, tol=1e-6) -> tuple[np.ndarray, str]:
    r"""Cost-to-go of the infinite-horizon LQ regulator: the solution of the control DARE.

    .. math::
        P = A^T P A - A^T P B (R + B^T P B)^{-1} B^T P A + Q

    solved by duality as the filter equation of ``(A^T, B^T)`` with
    :func:`solve_filter_riccati` (same scaling, fallback, residual check, parameters, returns
    and errors, with ``B`` of shape ``(n, m)`` in place of ``C^T`` and ``R`` of shape
    ``(m, m)``).
    """
    return solve_filter_riccati(A.T, B.T, Q, R, tol)
