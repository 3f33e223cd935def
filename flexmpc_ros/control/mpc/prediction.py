r"""Prediction matrices of the MPC: stacked outputs and torques as affine maps of the moves.

With the stacked outputs written as in Maciejowski (eq. 25),

.. math::
    \mathcal{Y}(k) = \Psi\,\hat x(k|k) + \Upsilon\,\tau(k-1) + \Theta\,\Delta\mathcal{U}(k),

where :math:`\Delta\tau(k+j) = \tau(k+j) - \tau(k+j-1)`, :math:`j = 0 \dots H_c-1`, and the
torque is held after the control horizon.

Delay (``delay_steps = 1``): the torque computed from the measurement of period :math:`k` is
applied one period later, so during period :math:`k` the plant still runs on
:math:`\tau(k-1)`. The prediction model is then augmented with the torque being applied,

.. math::
    \begin{bmatrix} x \\ \tau_{app} \end{bmatrix}_{k+1} =
    \begin{bmatrix} A & B \\ 0 & 0 \end{bmatrix}
    \begin{bmatrix} x \\ \tau_{app} \end{bmatrix}_k +
    \begin{bmatrix} 0 \\ 1 \end{bmatrix} \tau_k,\qquad
    y_k = \begin{bmatrix} C & D \end{bmatrix}
          \begin{bmatrix} x \\ \tau_{app} \end{bmatrix}_k ,

with :math:`\tau_{app}(k) = \tau(k-1)` (the previous command, known to the controller).
"""
from __future__ import annotations

import numpy as np

from flexmpc_ros.model.linear import LinearSystem


def prediction_matrices(Ad, Bd, Cd, Dd, hp: int, hc: int):
    r"""Stacked output and input predictions as affine maps of ``[z, tau_prev, dU]``.

    Parameters
    ----------
    Ad, Bd, Cd, Dd : ndarray
        Discrete model, shapes ``(nz, nz)``, ``(nz, 1)``, ``(p, nz)``, ``(p, 1)``.
    hp, hc : int
        Prediction and control horizons.

    Returns
    -------
    Y : ndarray, shape ``(hp, p, nz + 1 + hc)``
        :math:`\hat y(k+i) = Y_{i-1} [z; \tau(k-1); \Delta\mathcal U]`, ``i = 1..hp``
        (so ``Y[..., :nz]`` is :math:`\Psi`, ``Y[..., nz]`` is :math:`\Upsilon`,
        ``Y[..., nz+1:]`` is :math:`\Theta`).
    T : ndarray, shape ``(hp, nz + 1 + hc)``
        :math:`\tau(k+i) = T_i [z; \tau(k-1); \Delta\mathcal U]`, ``i = 0..hp-1``.
    X : ndarray, shape ``(nz, nz + 1 + hc)``
        The terminal state :math:`\hat z(k+H_p) = X [z; \tau(k-1); \Delta\mathcal U]`.
    """
    nz = Ad.shape[0]
    nv = nz + 1 + hc
    T = np.zeros((hp + 1, nv))
    T[:, nz] = 1.0
    for i in range(hp + 1):
        T[i, nz + 1: nz + 2 + min(i, hc - 1)] = 1.0
    S = np.zeros((nz, nv))
    S[:, :nz] = np.eye(nz)
    Y = np.empty((hp, Cd.shape[0], nv))
    for i in range(hp):
        S = Ad @ S + Bd @ T[i: i + 1]
        Y[i] = Cd @ S + Dd @ T[i + 1: i + 2]
    return Y, T[:hp], S



def prediction_maps(sys: LinearSystem, hp: int, hc: int, delay_steps: int = 0):
    r"""Prediction maps of outputs, torques and the terminal state in ``[s, dU]``.

    ``s = [x_hat, tau_prev]`` (``ns = nstates + 1`` entries); with ``delay_steps = 1`` the
    model is augmented with the torque being applied (module docstring), whose column is then
    folded into ``tau_prev``'s.

    Parameters
    ----------
    sys : LinearSystem
        Discrete prediction model, one input.
    hp, hc : int
        Prediction and control horizons.
    delay_steps : {0, 1}

    Returns
    -------
    Y : ndarray, shape ``(hp, noutputs, ns + hc)``
    T : ndarray, shape ``(hp, ns + hc)``
    X : ndarray, shape ``(nstates + delay_steps, ns + hc)``
        As in :func:`prediction_matrices`, on ``[s, dU]``.
    """
    n = sys.nstates
    if delay_steps == 1:
        nz = n + 1
        Ad = np.zeros((nz, nz))
        Ad[:n, :n] = sys.A
        Ad[:n, n:] = sys.B
        Bd = np.zeros((nz, 1))
        Bd[n, 0] = 1.0
        Cd = np.hstack([sys.C, sys.D])
        Dd = np.zeros((sys.noutputs, 1))
    else:
        nz = n
        Ad, Bd, Cd, Dd = sys.A, sys.B, sys.C, sys.D
    Y, T, X = prediction_matrices(Ad, Bd, Cd, Dd, hp, hc)
    if delay_steps == 1:
        # the augmented state tau_app(k) equals tau(k-1): fold its column into tau_prev's
        Y[..., nz] += Y[..., n]
        T[:, nz] += T[:, n]
        X[:, nz] += X[:, n]
        Y = np.delete(Y, n, axis=-1)
        T = np.delete(T, n, axis=1)
        X = np.delete(X, n, axis=1)
    return Y, T, X


class PredictionMaps:
    """The prediction maps the QP is built from, split into ``s = [x_hat, tau_prev]`` and
    ``dU`` parts.

    Parameters
    ----------
    Y, T : ndarray
        From :func:`prediction_maps`.
    iq, iu : int
        Indices of the crank-angle and deflection outputs.

    Attributes
    ----------
    nx : int
        Number of states of the model (``ns = nx + 1``).
    Fy, Ty : ndarray, shapes ``(hp * noutputs, ns)``, ``(hp * noutputs, hc)``
        All predicted outputs, stacked by prediction step.
    Fq, Tq, Fu, Tu : ndarray, shapes ``(hp, ns)``, ``(hp, hc)``
        The crank angle's and the deflection's.
    Ft, Tt : ndarray, shapes ``(hp, ns)``, ``(hp, hc)``
        The torques :math:`\\tau(k+i)`, ``i = 0..hp-1``.
    """

    def __init__(self, Y: np.ndarray, T: np.ndarray, nx: int, iq: int, iu: int):
        hp, noutputs = Y.shape[:2]
        ns = nx + 1
        self.nx = nx
        self.Fy = np.ascontiguousarray(Y[..., :ns].reshape(hp * noutputs, ns))
        self.Ty = np.ascontiguousarray(Y[..., ns:].reshape(hp * noutputs, -1))
        self.Fq, self.Tq = Y[:, iq, :ns], Y[:, iq, ns:]
        self.Fu, self.Tu = Y[:, iu, :ns], Y[:, iu, ns:]
        self.Ft, self.Tt = T[:, :ns], T[:, ns:]
