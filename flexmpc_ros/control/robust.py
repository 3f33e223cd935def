r"""Robustness tools: the linear closed loop on a mismatched plant, and model reductions.

**Linear closed loop.** Near rest the MPC applies its unconstrained law
(:meth:`~flexmpc_ros.control.mpc.MpcController.unconstrained_gain`) to the Kalman observer's
estimate; :func:`closed_loop_matrix` closes that loop around the linearization of a *true*
plant (another mesh, other parameters, a torque gain) and :func:`closed_loop_radius` returns
its spectral radius. On the four-bar this linear test, about the final rest angle of the step,
predicts which plants of the robustness box the nonlinear closed loop keeps stable (docs/
robustness.md), at a few milliseconds per plant instead of seconds of simulation, so a tuning
can be screened over the whole box before it is simulated.

**Model reductions.** Modal roll-off of the controller's model: the high modes kept as states
but cut from the input and the outputs (:func:`roll_off_high_modes`), and extra damping of
chosen modes (:func:`add_modal_damping`).

The controller's linear model (the paper's 1/1/2 mesh) carries elastic modes up to several
kHz. Those above the first few are the least accurate (a crank 20 % longer moves the 124 Hz
mode to 89 Hz) and, lightly damped, they are the ones an observer and an MPC that trust the
model drive unstable when the plant differs. :func:`roll_off_high_modes` removes them from the
model's input-output behaviour while keeping its coordinates and state names (the MPC, the
observer's start state and the recordings address states by name):

.. math::
    A_r = A,\qquad B_r = \Pi B,\qquad C_r = C \Pi,\qquad
    D_r = D + C (I - \Pi) (I - A)^{-1} (I - \Pi) B \quad (\text{static correction})

with :math:`\Pi` the spectral projector of :math:`A` onto the invariant subspace of the kept
modes, along that of the removed ones (:func:`spectral_projector`). :math:`\Pi` commutes
with :math:`A`, so the removed modes, started at zero, stay at zero: the reduced model is a
modal truncation written in the original coordinates. The static correction (optional) keeps
the removed modes' quasi-static share of the outputs (residualization of their DC gain; for a
discrete model the DC gain of :math:`x_{k+1} = A x_k + B u_k` is :math:`(I - A)^{-1} B`).

A discrete model's mode is classed by the natural frequency of its continuous equivalent,
:math:`|\log z| / (2\pi T_s)` with the principal logarithm; a mode above the Nyquist
frequency aliases to a lower angle, but the well-damped kHz modes of this plant keep a
modulus of :math:`\log z` above 400 Hz at 1 ms, well above any useful cut-off (the
function refuses a cut-off at or above a quarter of the sampling frequency).
"""
from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from flexmpc_ros.model.linear import LinearSystem


def mode_frequencies_hz(sys: LinearSystem) -> np.ndarray:
    """Natural frequency [Hz] of every eigenvalue of ``sys.A`` (continuous: :math:`|\\lambda|
    / 2\\pi`; discrete: :math:`|\\log z| / (2\\pi T_s)`), shape ``(nstates,)``."""
    lam = np.linalg.eigvals(sys.A)
    return _natural_hz(lam, sys.dt_s)


def _natural_hz(lam: np.ndarray, dt_s: float | None) -> np.ndarray:
    lam = np.asarray(lam, dtype=complex)
    if dt_s is None:
        return np.abs(lam) / (2 * math.pi)
    with np.errstate(divide="ignore"):
        s = np.log(np.where(lam == 0, 1e-300, lam)) / dt_s
    return np.abs(s) / (2 * math.pi)


def spectral_projector(A: np.ndarray, keep) -> np.ndarray:
    r"""Projector onto the invariant subspace of the eigenvalues ``keep`` selects, along the
    invariant subspace of the others.

    From the ordered real Schur form :math:`A = U \begin{bmatrix} T_{11} & T_{12} \\ 0 &
    T_{22}\end{bmatrix} U^T` (kept eigenvalues in :math:`T_{11}`) and the solution :math:`Y` of
    the Sylvester equation :math:`T_{11} Y - Y T_{22} = -T_{12}`,

    .. math::
        \Pi = U \begin{bmatrix} I & -Y \\ 0 & 0 \end{bmatrix} U^T,\qquad
        \Pi^2 = \Pi,\quad \Pi A = A \Pi .

    The Schur form handles defective eigenvalues (the rigid mode's double integrator).

    Parameters
    ----------
    A : ndarray, shape ``(n, n)``
    keep : callable
        ``keep(re, im) -> bool`` for an eigenvalue ``re + 1j im`` (scipy's ``sort`` callable).

    Returns
    -------
    ndarray, shape ``(n, n)``

    Raises
    ------
    ValueError
        If the kept and removed eigenvalues are not separated (the Sylvester equation is
        singular or ill-conditioned).
    """
    A = np.asarray(A, dtype=float)
    n = A.shape[0]
    T, U, k = scipy.linalg.schur(A, output="real", sort=keep)
    if k in (0, n):
        return np.eye(n) if k == n else np.zeros((n, n))
    T11, T12, T22 = T[:k, :k], T[:k, k:], T[k:, k:]
    Y = scipy.linalg.solve_sylvester(T11, -T22, -T12)
    if not np.all(np.isfinite(Y)):
        raise ValueError("the kept and removed eigenvalues are not separated")
    Pt = np.zeros((n, n))
    Pt[:k, :k] = np.eye(k)
    Pt[:k, k:] = -Y
    return U @ Pt @ U.T


def roll_off_high_modes(sys: LinearSystem, f_cut_hz: float,
                        static_correction: bool = True) -> tuple[LinearSystem, np.ndarray]:
    r"""``sys`` with every mode above ``f_cut_hz`` cut from its input and outputs.

    Parameters
    ----------
    sys : LinearSystem
        Continuous or discrete model.
    f_cut_hz : float
        Modes of natural frequency below this are kept (the rigid mode always is) [Hz]; for a
        discrete model it must lie below a quarter of the sampling frequency.
    static_correction : bool
        Add the removed modes' DC gain to ``D`` (the outputs' quasi-static response to the
        input stays exact).

    Returns
    -------
    reduced : LinearSystem
        Same ``A``, ``dt_s`` and names; ``B``, ``C``, ``D`` as in the module's equation.
    Pi : ndarray, shape ``(nstates, nstates)``
        The spectral projector onto the kept modes.

    Raises
    ------
    ValueError
        If ``f_cut_hz`` is not positive, or not below a quarter of the sampling frequency.
    """
    if not (math.isfinite(f_cut_hz) and f_cut_hz > 0):
        raise ValueError(f"f_cut_hz must be a positive number, got {f_cut_hz!r}")
    if sys.is_discrete and not f_cut_hz < 0.25 / sys.dt_s:
        raise ValueError(f"f_cut_hz must be below a quarter of the sampling frequency "
                         f"({0.25 / sys.dt_s:g} Hz), got {f_cut_hz!r}")
    dt = sys.dt_s

    def keep(re, im):
        return bool(_natural_hz(np.array([re + 1j * im]), dt)[0] < f_cut_hz)

    Pi = spectral_projector(sys.A, keep)
    n = sys.nstates
    B, C, D = Pi @ sys.B, sys.C @ Pi, sys.D.copy()
    if static_correction:
        Q = np.eye(n) - Pi
        # DC gain of the removed part: (I - A)^-1 (discrete) or -A^-1 (continuous) on the
        # removed subspace, where A is invertible (no rigid or integrating mode is removed).
        M = (np.eye(n) - sys.A) if sys.is_discrete else -sys.A
        # solve on the removed subspace: (M Q + Pi) z = Q B gives z = M^-1 Q B there
        z = np.linalg.solve(M @ Q + Pi, Q @ sys.B)
        D = D + sys.C @ Q @ z
    reduced = LinearSystem(sys.A, B, C, D, dt, sys.state_names, sys.input_names,
                           sys.output_names)
    return reduced, Pi


def add_modal_damping(sys: LinearSystem, zeta_add: float, f_min_hz: float = 0.0,
                      f_max_hz: float = math.inf) -> LinearSystem:
    r"""``sys`` with the damping ratio of every elastic mode in ``[f_min_hz, f_max_hz)`` raised
    by ``zeta_add``.

    A mode's eigenvalues :math:`\lambda` move to :math:`\lambda - \zeta_{add}\,\omega_n`
    (continuous; :math:`\omega_n = |\lambda|`), its discrete ones :math:`z` to :math:`z\,
    e^{-\zeta_{add}\omega_n T_s}`: with :math:`\Pi` the spectral projector onto the selected
    modes and :math:`\Omega` the map that multiplies each by its own shift,

    .. math::
        A' = A - \zeta_{add} \sum_k \omega_k \Pi_k \quad\text{or}\quad
        A' = A \Bigl(I - \Pi + \sum_k e^{-\zeta_{add}\omega_k T_s} \Pi_k\Bigr),

    which leaves the eigenvectors, ``B``, ``C`` and ``D`` as they are. A model whose modes are
    more damped than the plant's has a broader resonance: its observer and its predictions
    tolerate a shifted plant frequency at the price of less active damping. The rigid mode
    (zero frequency) is never changed.

    Raises
    ------
    ValueError
        If ``zeta_add`` is negative or the band is empty.
    """
    if not (math.isfinite(zeta_add) and zeta_add >= 0):
        raise ValueError(f"zeta_add must be a non-negative number, got {zeta_add!r}")
    if not f_max_hz > f_min_hz:
        raise ValueError(f"f_max_hz must exceed f_min_hz = {f_min_hz}, got {f_max_hz!r}")
    if zeta_add == 0:
        return sys
    dt = sys.dt_s
    lam = np.linalg.eigvals(sys.A)
    f = _natural_hz(lam, dt)
    # distinct mode frequencies in the band (a complex pair shares one), the rigid mode excluded
    sel = sorted({round(float(x), 6) for x in f if f_min_hz <= x < f_max_hz and x > 1e-6})
    n = sys.nstates
    if not sel:
        return sys
    shift = np.zeros((n, n))
    for fk in sel:
        def keep(re, im, fk=fk):
            x = _natural_hz(np.array([re + 1j * im]), dt)[0]
            return bool(abs(x - fk) <= 1e-6 * max(fk, 1.0))
        Pk = spectral_projector(sys.A, keep)
        wk = 2 * math.pi * fk
        shift += (wk if dt is None else (math.exp(-zeta_add * wk * dt) - 1.0)) * Pk
    A = sys.A - zeta_add * shift if dt is None else sys.A @ (np.eye(n) + shift)
    return LinearSystem(A, sys.B, sys.C, sys.D, dt, sys.state_names, sys.input_names,
                        sys.output_names)


def closed_loop_matrix(observer, mpc, plant: LinearSystem, torque_gain: float = 1.0
                       ) -> np.ndarray:
    r"""State matrix of the linear closed loop: true plant, Kalman observer, unconstrained MPC.

    One control period with the timing of :class:`~flexmpc_ros.sim.closedloop.ControlLoop`
    (measure at :math:`t_k`, correct with the command held over the previous period, apply
    the new command over :math:`[t_k, t_{k+1})`):

    .. math::
        \hat x_k &= (I - L C)(A \hat x_{k-1} + B \tau_{k-1}) - L D \tau_{k-1}
                    + L C_p x_k \\
        \tau_k &= \tau_{k-1} + k_x^T \hat x_k + k_\tau \tau_{k-1} \\
        x_{k+1} &= A_p x_k + g B_p \tau_k

    with :math:`(A, B, C, D, L)` the observer's augmented model and gain, :math:`(k_x,
    k_\tau)` the MPC's :meth:`~flexmpc_ros.control.mpc.MpcController.unconstrained_gain`,
    :math:`(A_p, B_p, C_p)` the true plant and :math:`g` the actuator's torque gain. The
    reference enters only as an input, so it does not change the matrix.

    Parameters
    ----------
    observer : KalmanObserver
    mpc : MpcController
        Built on ``observer.augmented``.
    plant : LinearSystem
        Discrete true plant at the observer's period, outputs in the observer's order
        (``q`` and the same vibration output), no feedthrough.
    torque_gain : float
        Actuator gain of the true plant.

    Returns
    -------
    ndarray, shape ``(n_p + n_o + 1, n_p + n_o + 1)``
        The map of ``[x_k, x_hat_{k-1}, tau_{k-1}]`` to the next period's.

    Raises
    ------
    ValueError
        If the plant's period, outputs or feedthrough do not fit.
    """
    aug = observer.augmented
    if plant.dt_s is None or abs(plant.dt_s - aug.dt_s) > 1e-12:
        raise ValueError(f"plant must be discrete at the observer's period {aug.dt_s}, "
                         f"got dt_s={plant.dt_s}")
    if plant.output_names != aug.output_names:
        raise ValueError(f"plant outputs must be {aug.output_names}, got {plant.output_names}")
    if np.any(plant.D != 0):
        raise ValueError("plant must have no feedthrough (D = 0)")
    A, B, C, D, L = aug.A, aug.B, aug.C, aug.D, observer.gain
    k_s, _ = mpc.unconstrained_gain()
    kx, ku = k_s[:-1], k_s[-1]
    Ap, Bp, Cp = plant.A, plant.B[:, 0], plant.C
    n_p, n_o = Ap.shape[0], A.shape[0]
    ILC = np.eye(n_o) - L @ C
    Mx = L @ Cp                                  # x_hat_k from x_k
    Mh = ILC @ A                                 # ... from x_hat_{k-1}
    Mt = (ILC @ B - L @ D)[:, 0]                 # ... from tau_{k-1}
    tx, th, tt = kx @ Mx, kx @ Mh, kx @ Mt + 1.0 + ku
    N = n_p + n_o + 1
    Z = np.zeros((N, N))
    Z[:n_p, :n_p] = Ap + torque_gain * np.outer(Bp, tx)        # plant row block
    Z[:n_p, n_p:-1] = torque_gain * np.outer(Bp, th)
    Z[:n_p, -1] = torque_gain * Bp * tt
    Z[n_p:-1, :n_p] = Mx                                        # observer row block
    Z[n_p:-1, n_p:-1] = Mh
    Z[n_p:-1, -1] = Mt
    Z[-1, :n_p], Z[-1, n_p:-1], Z[-1, -1] = tx, th, tt          # held torque
    return Z


def closed_loop_radius(observer, mpc, plant: LinearSystem, torque_gain: float = 1.0
                       ) -> tuple[float, float]:
    r"""Spectral radius of :func:`closed_loop_matrix` and the frequency of its eigenvalue.

    Returns
    -------
    rho : float
        Largest eigenvalue magnitude (below 1: the linear closed loop is stable).
    f_hz : float
        :math:`|\arg z| / (2 \pi T_s)` of that eigenvalue [Hz].
    """
    ev = np.linalg.eigvals(closed_loop_matrix(observer, mpc, plant, torque_gain))
    i = int(np.argmax(np.abs(ev)))
    return float(abs(ev[i])), float(abs(np.angle(ev[i])) / (2 * math.pi * plant.dt_s))
