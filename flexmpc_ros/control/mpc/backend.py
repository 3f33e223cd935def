"""The OSQP solver behind the MPC.

The QP is set up once (:class:`OsqpBackend`); per step only the linear cost and the bounds
change (``OSQP.update(q=, l=, u=)``), the solver is warm-started from its previous solution,
and the status is checked after every solve. When the weights change, ``P`` and ``A`` keep
their sparsity patterns and are updated in place (``update(Px=, Ax=)``, one refactorization).

Setup, settings, matrix updates and warm starts go through OSQP's public Python API. The
per-step pair (vector update, solve) calls the solver object that the public ``OSQP`` wraps
(``OSQP._solver``, the compiled extension's ``OSQPSolver``) directly: the wrapper's
``update`` clips the bounds and keeps copies for derivatives, and its ``solve`` builds a
namespace of every info field, which together cost more than the warm-started solve itself
(the step's median goes from about 26 to 60 us). The wrapper's only transformation of the
data, clipping the bounds to ``+-OSQP_INFTY``, is done by the caller (:mod:`.qp` keeps every
bound within it). When the extension object lacks the methods used (another OSQP version),
the public calls are used instead; ``tests/test_mpc.py`` holds the two paths equal.
"""
from __future__ import annotations

import numpy as np
import osqp

#: OSQP treats bounds at or beyond this magnitude as infinite.
OSQP_INFTY = float(osqp.constant("OSQP_INFTY"))
#: OSQP statuses whose solution the controller applies.
SOLVED = (int(osqp.SolverStatus.OSQP_SOLVED), int(osqp.SolverStatus.OSQP_SOLVED_INACCURATE))
#: OSQP's error code for vectors it refuses (a lower bound above its upper bound).
DATA_VALIDATION_ERROR = int(osqp.SolverError.OSQP_DATA_VALIDATION_ERROR)
#: ``time_limit`` OSQP uses when none is wanted (it rejects 0).
NO_TIME_LIMIT_S = 1e10


def osqp_settings(cfg) -> dict:
    """OSQP's settings from an :class:`~flexmpc_ros.control.mpc.config.MpcConfig`."""
    return dict(
        verbose=False,
        eps_abs=cfg.eps_abs,
        eps_rel=cfg.eps_rel,
        max_iter=cfg.max_iter,
        time_limit=cfg.time_limit_s if cfg.time_limit_s > 0 else NO_TIME_LIMIT_S,
        check_termination=cfg.check_termination,
        rho=cfg.rho,
        alpha=cfg.alpha,
        scaling=cfg.osqp_scaling,
        adaptive_rho=cfg.adaptive_rho,
        adaptive_rho_interval=cfg.adaptive_rho_interval,
        polishing=cfg.polish,
        warm_starting=cfg.warm_start,
    )


class OsqpBackend:
    """One OSQP problem: setup, per-step vector updates and solves, in-place matrix updates.

    Parameters
    ----------
    P : scipy.sparse.csc_matrix, shape ``(nv, nv)``
        Upper triangle of the cost's Hessian.
    q : ndarray, shape ``(nv,)``
    A : scipy.sparse.csc_matrix, shape ``(m, nv)``
    l, u : ndarray, shape ``(m,)``
        Bounds, within ``+-OSQP_INFTY``.
    settings : dict
        OSQP settings (:func:`osqp_settings`).
    """

    #: the extension solver's methods and attributes the per-step path uses
    EXTENSION_API = ("update_data_vec", "solve", "info", "solution")

    def __init__(self, P, q, A, l, u, settings: dict, *, direct: bool = True):
        self.nv, self.m = A.shape[1], A.shape[0]
        self._solver = osqp.OSQP()
        self._solver.setup(P, q.copy(), A, l.copy(), u.copy(), **settings)
        ext = getattr(self._solver, "_solver", None) if direct else None
        #: the compiled solver the per-step calls go to, or None (public API only)
        self.direct = ext if all(hasattr(ext, a) for a in self.EXTENSION_API) else None

    def update_vectors(self, q: np.ndarray, l: np.ndarray, u: np.ndarray) -> int:
        """Set the linear cost and the bounds, each bound within ``+-OSQP_INFTY``; returns
        OSQP's error code (nonzero: the data was refused and the old data kept; the public
        ``update`` does not report it and returns 0)."""
        if self.direct is not None:
            return int(self.direct.update_data_vec(q=q, l=l, u=u))
        self._solver.update(q=q, l=l, u=u)
        return 0

    def solve(self) -> tuple[int, str, int, np.ndarray]:
        """Solve from the warm start: ``(status_val, status, iterations, x)``."""
        ext = self.direct
        if ext is not None:
            ext.solve()
            info = ext.info
            return info.status_val, info.status, info.iter, ext.solution.x
        res = self._solver.solve(raise_error=False)
        info = res.info
        return info.status_val, info.status, info.iter, res.x

    def update_matrices(self, Px: np.ndarray, Ax: np.ndarray) -> None:
        """New values of ``triu(P)`` and ``A`` on their setup patterns."""
        self._solver.update(Px=Px, Ax=Ax)

    def warm_start_primal(self, x: np.ndarray) -> None:
        """Warm start from the primal point ``x`` (the duals stay)."""
        self._solver.warm_start(x=x)

    def reset_warm_start(self) -> None:
        """Warm start from zero primal and dual variables."""
        self._solver.warm_start(x=np.zeros(self.nv), y=np.zeros(self.m))

    def update_settings(self, **settings) -> None:
        """Change OSQP settings that need no new setup (OSQP's names)."""
        self._solver.update_settings(**settings)
