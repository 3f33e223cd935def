r"""Time integration of the ERLS equations.

:class:`FrozenTangentIntegrator` is the emulator's fixed-step scheme. Over each interval of
length ``H`` (one control period by default) it

1. predicts the mid-interval state ``x_m`` from the current state and the mean acceleration of
   the previous interval (second order needs ``q_m`` only to ``O(H^2)``);
2. evaluates every configuration-dependent matrix once, at ``q_m``, and replaces the velocity
   products by their tangents at ``x_m`` (:meth:`ErlsModel.frozen_coefficients`), giving the
   linear constant-coefficient system ``Mb z'' + Db z' + Kb z = tau e_q - c``;
3. propagates that system over ``H`` in ``n_sub`` steps of ``h = H / n_sub`` with the (3, 4)
   Pade approximant of its exponential, evaluated by partial fractions:

.. math::
    x_{k+1} = R(hZ)\,[x_k; 1],\qquad R(z) = \sum_i \frac{r_i}{1 - z / z_i}

with ``Z = [[-Mb^-1 Db, -Mb^-1 Kb, Mb^-1 g], [I, 0, 0], [0, 0, 0]]``. Each term needs one solve
of size ``ndof`` with ``Mb + c Db + c^2 Kb`` (``c = h / z_i``): the four poles form two conjugate
pairs, so two complex LU factorizations per interval serve all sub-steps.

Why this scheme:

* The axial and local modes reach several kHz, so an explicit scheme needs steps of tens of
  microseconds, and a full evaluation of the ERLS matrices costs tens of microseconds in numpy.
  Freezing the slowly varying configuration (the ERLS crank moves ~1e-2 rad per ms) puts the
  expensive part once per interval.
* R is of order 7: at h = 0.5 ms the 39/59 Hz modes (``|z| < 0.2``) are propagated with a
  relative error below 1e-10 per step and the 545 Hz hub mode (``|z| = 1.7``) to ~1e-4, so
  their very light damping is not falsified, while R is
  L-stable (``|R(z)| -> 0``): the unresolved, physically well-damped kHz modes that every torque
  step excites decay instead of ringing. The trapezoidal rule (A- but not L-stable) keeps them
  ringing at the step's Nyquist frequency and corrupts the velocities the tangents use.
* Freezing at the midpoint is second order in ``H``; this is the error that remains. It is
  measured against :func:`reference_integrate` (Radau / DOP853 at tight tolerance on the exact
  ``f``) in the tests and in ``flexmpc bench``.
"""
from __future__ import annotations

from math import factorial

import numpy as np
from scipy.linalg.lapack import zgetrf, zgetrs

from flexmpc_ros.model.erls import ErlsModel


def pade_poles(m: int = 3, n: int = 4) -> tuple[np.ndarray, np.ndarray]:
    r"""Poles ``z_i`` and residues ``r_i`` of the (m, n) Pade approximant of ``exp(z)``.

    ``R(z) = sum_i r_i / (1 - z / z_i)`` (needs ``m < n`` and simple, non-real poles). Only the
    upper pole of each conjugate pair is returned; for real arguments the caller takes twice the
    real part of each term.
    """
    if not m < n:
        raise ValueError(f"need m < n for a proper partial-fraction form, got ({m}, {n})")
    mn = factorial(m + n)
    P = [factorial(m + n - j) * factorial(m) / (mn * factorial(j) * factorial(m - j))
         for j in range(m + 1)]
    Q = [(-1) ** j * factorial(m + n - j) * factorial(n) / (mn * factorial(j) * factorial(n - j))
         for j in range(n + 1)]
    poles = np.roots(Q[::-1])
    if np.any(np.abs(poles.imag) <= 1e-12):
        raise ValueError("real poles are not supported by this partial-fraction form")
    a = np.polyval(P[::-1], poles) / np.polyval(np.polyder(Q[::-1]), poles)
    keep = poles.imag > 0
    return poles[keep], (-a / poles)[keep]


class FrozenTangentIntegrator:
    """Fixed-step integrator of :class:`ErlsModel` (see the module docstring).

    Parameters
    ----------
    model : ErlsModel
    n_frozen : int
        Frozen-coefficient intervals per call of :meth:`step`.
    n_sub : int
        Pade sub-steps per frozen interval.
    propagator : {"pade34", "expm"}
        ``"expm"`` (scipy's matrix exponential, slow) is kept for checking the Pade form.
    backend : {"compiled", "numpy"}
        ``"compiled"`` runs the Pade form as one numba kernel (:mod:`flexmpc_ros.model.kernel`,
        compiled or loaded from cache here, at construction); ``"numpy"`` is the reference
        implementation below. The ``expm`` propagator always runs on numpy.

    Attributes
    ----------
    last_outputs : ndarray, shape ``(5,)`` or None
        ``[q_encoder, u10_local, u9_local, u10_erls, u10_chord]`` at the state the last
        compiled step returned
        (None after a numpy step): the kernel has them at no extra cost.
    """

    def __init__(self, model: ErlsModel, n_frozen: int = 1, n_sub: int = 4,
                 propagator: str = "pade34", corrector: bool = True, backend: str = "compiled"):
        if int(n_frozen) < 1 or int(n_sub) < 1:
            raise ValueError(f"n_frozen and n_sub must be >= 1, got {n_frozen}, {n_sub}")
        if propagator not in ("pade34", "expm"):
            raise ValueError(f"propagator must be 'pade34' or 'expm', got {propagator!r}")
        if backend not in ("compiled", "numpy"):
            raise ValueError(f"backend must be 'compiled' or 'numpy', got {backend!r}")
        self.model = model
        self.n_frozen = int(n_frozen)
        self.n_sub = int(n_sub)
        self.propagator = propagator
        self.ddq_tangent = True
        self.corrector = bool(corrector)
        self._poles, self._residues = pade_poles(3, 4)
        nd = model.ndof
        self._acc = np.zeros(nd)
        self._eq = model.input_vector
        self.backend = backend
        self.last_outputs = None
        self._kernel = None
        if backend == "compiled":
            from flexmpc_ros.model.kernel import CompiledStep, warm_up

            warm_up()
            self._kernel = CompiledStep(model, self._poles, self._residues)

    def reset(self) -> None:
        """Forget the acceleration history (call whenever the state is set from outside).

        The predictor uses the acceleration averaged over the previous interval, not the
        instantaneous one, which at a torque jump is dominated by kHz local modes.
        """
        self._acc = np.zeros(self.model.ndof)

    def set_history(self, acc: np.ndarray) -> None:
        """Set the previous interval's mean acceleration (after the state was rewritten in
        another chart, :mod:`flexmpc_ros.model.charts`)."""
        acc = np.asarray(acc, dtype=float)
        if acc.shape != (self.model.ndof,) or not np.all(np.isfinite(acc)):
            raise ValueError(f"acc must be {self.model.ndof} finite numbers")
        self._acc = acc.copy()

    def step(self, x: np.ndarray, tau: float, dt_s: float) -> np.ndarray:
        """Advance ``x`` by ``dt_s`` with the torque ``tau`` held; returns the new state."""
        self.last_outputs = None
        if self._kernel is not None and self.propagator == "pade34" and self.ddq_tangent:
            status, x_new, acc, y = self._kernel.step(
                np.ascontiguousarray(x, dtype=float), tau, dt_s, self.n_frozen, self.n_sub,
                self.corrector, self._acc)
            if status == 0:
                self._acc = acc
                self.last_outputs = y
                return x_new
            # out of the ordinary: the numpy path repeats the step and raises its own error
        H = dt_s / self.n_frozen
        x = np.array(x, dtype=float)
        for _ in range(self.n_frozen):
            x = self._interval(x, tau, H)
        return x

    def _interval(self, x: np.ndarray, tau: float, H: float) -> np.ndarray:
        model = self.model
        nd = model.ndof
        v0 = x[:nd]
        z0 = x[nd:]
        a = self._acc
        x_m = np.empty_like(x)
        x_m[:nd] = v0 + 0.5 * H * a
        x_m[nd:] = z0 + 0.5 * H * v0 + 0.125 * H * H * a
        x_m[: nd - 1] = v0[:-1]                       # elastic velocities: too oscillatory
        x_m[nd: 2 * nd - 1] = z0[:-1] + 0.5 * H * v0[:-1]  # to extrapolate with a
        for _ in range(1 + self.corrector):
            x1, x_half = self._frozen_pass(x, x_m, a[-1], tau, H)
            # corrector: the tangent point becomes the computed mid-interval state
            x_m = x_half
            a = (x1[:nd] - v0) / H
        if not np.all(np.isfinite(x1)):
            raise FloatingPointError("the integration produced a non-finite state")
        self._acc = a
        return x1

    def _frozen_pass(self, x, x_m, ddq_m, tau, H):
        """Integrate the system frozen at ``x_m`` over ``H``; return the end and mid states."""
        model = self.model
        cfg = model.configuration(x_m[-1])
        Mb, Db, Kb, c = model.frozen_coefficients(x_m, cfg, ddq_m if self.ddq_tangent else 0.0)
        g = tau * self._eq - c
        n_sub = max(self.n_sub, 2) if self.corrector else self.n_sub
        h = H / n_sub
        if self.propagator == "expm":
            P = expm_propagator(Mb, Db, Kb, g, h)
            states = [x]
            for _ in range(n_sub):
                states.append(P[:, :-1] @ states[-1] + P[:, -1])
        else:
            states = self._pade_substeps(Mb, Db, Kb, g, h, x, n_sub)
        half = states[n_sub // 2] if n_sub % 2 == 0 else 0.5 * (states[n_sub // 2]
                                                                + states[n_sub // 2 + 1])
        return states[-1], half

    def _pade_substeps(self, Mb, Db, Kb, g, h, x, n_sub):
        r"""``n_sub`` steps ``x <- R(hZ) x`` by partial fractions; returns all the states.

        With ``c = h / z_i`` the term ``(I - hZ/z_i)^{-1} [v; z; 1]`` is
        ``y_v = (Mb + c Db + c^2 Kb)^{-1} (Mb v - c Kb z + c g)``, ``y_z = z + c y_v``.
        """
        nd = Mb.shape[0]
        terms = []
        for zi, ri in zip(self._poles, self._residues, strict=True):
            cst = h / zi
            lu, piv, info = zgetrf(Mb + cst * Db + (cst * cst) * Kb)
            if info != 0:
                raise FloatingPointError(f"singular propagator matrix (LAPACK info {info})")
            terms.append((cst, 2.0 * ri, lu, piv))
        states = [x]
        for _ in range(n_sub):
            v, z = x[:nd], x[nd:]
            Mbv = Mb @ v
            gKz = g - Kb @ z
            xn = np.zeros_like(x)
            for cst, r2, lu, piv in terms:
                yv, _ = zgetrs(lu, piv, Mbv + cst * gKz)
                xn[:nd] += (r2 * yv).real
                xn[nd:] += (r2 * (z + cst * yv)).real
            x = xn
            states.append(x)
        return states


def expm_propagator(Mb, Db, Kb, g, h):
    """Exact propagator rows ``[Phi | gamma]`` of the frozen system over ``h`` (scipy expm)."""
    import scipy.linalg

    nd = Mb.shape[0]
    X = np.linalg.solve(Mb, np.column_stack([Db, Kb, g]))
    Z = np.zeros((2 * nd + 1, 2 * nd + 1))
    Z[:nd, :nd] = -X[:, :nd]
    Z[:nd, nd:2 * nd] = -X[:, nd:2 * nd]
    Z[:nd, -1] = X[:, -1]
    Z[nd:2 * nd, :nd] = np.eye(nd)
    return scipy.linalg.expm(Z * h)[:-1]


def reference_integrate(
    model: ErlsModel,
    x0: np.ndarray,
    taus: np.ndarray,
    dt_s: float,
    rtol: float = 1e-10,
    atol: float = 1e-12,
    f=None,
) -> np.ndarray:
    """Tight-tolerance reference: Radau IIA (scipy) on the exact ``f``, period by period.

    Parameters
    ----------
    taus : ndarray, shape ``(N,)``
        Torque held over each period [N m].
    f : callable, optional
        ``f(x, tau)``; default ``model.f``. The compiled one of the same equations
        (``CompiledStep(model, ...).f``, tested equal to ``model.f``) is about 20 times faster.

    Returns
    -------
    ndarray, shape ``(N + 1, nstates)``
        The state at every period boundary, starting with ``x0``.
    """
    from scipy.integrate import solve_ivp

    n = model.nstates
    out = np.empty((len(taus) + 1, n))
    out[0] = x0
    x = np.asarray(x0, dtype=float)
    f = model.f if f is None else f
    scale = np.ones(n)
    scale[: model.ndof] = 1.0
    for k, tau in enumerate(taus):
        tau = float(tau)
        sol = solve_ivp(
            lambda t, y, tau=tau: f(y, tau), (0.0, dt_s), x, method="Radau",
            rtol=rtol, atol=atol * scale,
        )
        if not sol.success:
            raise RuntimeError(f"reference integration failed at period {k}: {sol.message}")
        x = sol.y[:, -1]
        out[k + 1] = x
    return out
