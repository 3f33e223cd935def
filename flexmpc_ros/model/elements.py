r"""The planar Euler-Bernoulli beam element in its own frame.

Local nodal vector ``[a_i, t_i, phi_i, a_j, t_j, phi_j]``: axial and transverse displacement and
rotation at each end. Axial shape functions are linear, transverse ones cubic Hermite:

.. math::
    N(\xi) = \begin{bmatrix} 1-\xi & 0 & 0 & \xi & 0 & 0 \\
              0 & H_1 & L H_2 & 0 & H_3 & L H_4 \end{bmatrix},\quad \xi = x / L

The constant matrices the ERLS terms need (``Jr`` is the 90 deg rotation ``[[0,-1],[1,0]]``):

.. math::
    M_{loc} = \int_0^L \rho N^T N\,dx, \qquad G_{loc} = \int_0^L \rho N^T J_r N\,dx

and the frame stiffness ``K_loc`` (EA/L axial, EJ/L^3 bending). The integrals are evaluated by
Gauss-Legendre quadrature that is exact for these polynomials; the tests check them against the
textbook closed forms.
"""
from __future__ import annotations

import numpy as np

_JR = np.array([[0.0, -1.0], [1.0, 0.0]])
_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(5)  # exact to degree 9


def shape_functions(xi: float, L: float) -> np.ndarray:
    """Shape function matrix ``N(xi)``, shape ``(2, 6)``, at ``xi = x / L`` in [0, 1]."""
    h1 = 1 - 3 * xi**2 + 2 * xi**3
    h2 = xi - 2 * xi**2 + xi**3
    h3 = 3 * xi**2 - 2 * xi**3
    h4 = -(xi**2) + xi**3
    return np.array(
        [[1 - xi, 0.0, 0.0, xi, 0.0, 0.0], [0.0, h1, L * h2, 0.0, h3, L * h4]]
    )


def _integrate(L: float, rho: float, inner) -> np.ndarray:
    out = np.zeros((6, 6))
    for x, w in zip(_GAUSS_X, _GAUSS_W, strict=True):
        xi = 0.5 * (x + 1.0)
        N = shape_functions(xi, L)
        out += (0.5 * w * L * rho) * inner(N)
    return out


def local_mass(L: float, m: float) -> np.ndarray:
    """Consistent mass matrix ``M_loc``, shape ``(6, 6)`` [kg, kg m, kg m^2]."""
    return _integrate(L, m, lambda N: N.T @ N)


def local_gyro(L: float, m: float) -> np.ndarray:
    """``G_loc = Int m N^T Jr N dx``, shape ``(6, 6)``, antisymmetric."""
    return _integrate(L, m, lambda N: N.T @ _JR @ N)


def local_stiffness(L: float, EA: float, EJ: float) -> np.ndarray:
    """Frame element stiffness ``K_loc``, shape ``(6, 6)``."""
    k = np.zeros((6, 6))
    a = EA / L
    k[np.ix_([0, 3], [0, 3])] = a * np.array([[1.0, -1.0], [-1.0, 1.0]])
    b = EJ / L**3
    kb = b * np.array(
        [
            [12.0, 6 * L, -12.0, 6 * L],
            [6 * L, 4 * L**2, -6 * L, 2 * L**2],
            [-12.0, -6 * L, 12.0, -6 * L],
            [6 * L, 2 * L**2, -6 * L, 4 * L**2],
        ]
    )
    idx = [1, 2, 4, 5]
    k[np.ix_(idx, idx)] = kb
    return k


def transform(theta: float) -> np.ndarray:
    """Global-to-local transform ``T(theta)`` of a nodal vector, shape ``(6, 6)``."""
    c, s = np.cos(theta), np.sin(theta)
    r = np.array([[c, s], [-s, c]])
    T = np.zeros((6, 6))
    T[0:2, 0:2] = r
    T[2, 2] = 1.0
    T[3:5, 3:5] = r
    T[5, 5] = 1.0
    return T


#: ``dT/dtheta = E T``: ``E = blockdiag(Jr^T, 0, Jr^T, 0)``.
E_ROT = np.zeros((6, 6))
E_ROT[0:2, 0:2] = _JR.T
E_ROT[3:5, 3:5] = _JR.T
#: ``d2T/dtheta2 = -P T``: ``P`` selects the translations.
P_TRANS = np.diag([1.0, 1.0, 0.0, 1.0, 1.0, 0.0])


def erls_local_matrices(L: float, m: float, EA: float, EJ: float) -> dict[str, np.ndarray]:
    r"""The four constant local matrices of one element, each ``(6, 6)``.

    With ``W = R N T``, ``W_th = dW/dth``:

    * ``M``:  :math:`\int\rho W^TW = T^T M_{loc} T`
    * ``A1``: :math:`\int\rho W^TW_\theta = T^T (G_{loc} + M_{loc}E) T`
    * ``A2``: :math:`\int\rho W^TW_{\theta\theta} = T^T(-M_{loc} + 2G_{loc}E - M_{loc}P)T`
    * ``K``:  :math:`T^T K_{loc} T`

    This returns the bracketed local matrices; the caller applies ``T(theta)``.
    """
    Ml = local_mass(L, m)
    Gl = local_gyro(L, m)
    return {
        "M": Ml,
        "A1": Gl + Ml @ E_ROT,
        "A2": -Ml + 2.0 * Gl @ E_ROT - Ml @ P_TRANS,
        "K": local_stiffness(L, EA, EJ),
    }
