"""The planar beam element: mass, gyroscopic and stiffness matrices against closed forms and
against polynomial integration written here (independent of the module's Gauss rule), rigid-body
modes, the transform and its derivatives, and the ERLS local matrices A1, A2."""
import math

import numpy as np
import pytest
from numpy.polynomial import Polynomial as Poly
from textbook import textbook_mass, textbook_stiffness

from flexmpc_ros.model.elements import (
    E_ROT,
    P_TRANS,
    erls_local_matrices,
    local_gyro,
    local_mass,
    local_stiffness,
    shape_functions,
    transform,
)

TOL = {
    # closed forms vs the module (5-point Gauss, exact for degree 9): only roundoff, relative to
    # the largest entry
    "exact_rel": 1e-13,
    # K_loc times a rigid motion: roundoff of EJ/L^3 * L^2 terms, relative to |K| |r|
    "rigid_rel": 1e-14,
    # identities between unit-size quantities (T T^T = I, det T, N times a rigid motion):
    # a few ulp
    "unit_roundoff": 1e-14,
    # dT/dth and d2T/dth2 vs central differences (h = 1e-5: truncation ~h^2 / 6, roundoff
    # eps / h^2 ~ 2e-6 for the second difference)
    "fd_first": 1e-9,
    "fd_second": 1e-5,
    # K_loc from the strain energy integrated as numpy polynomials: the coefficients of
    # Hermite''(x) carry roundoff of order eps * 1/L^3 relative to the entries
    "poly_stiffness_rel": 1e-12,
}

# a few element lengths [m] and the plant's mass per length [kg/m]
LENGTHS = [0.3728, 0.2625, 0.158, 1.0]
RHO = 0.272
EA, EJ = 210e9 * 36e-6, 210e9 * 1.1102e-10




def hand_gyro(L, m):
    r"""``G = Int m N^T Jr N dx`` derived by hand.

    ``Jr N = [-N_t; N_a]``, so ``N^T Jr N = N_t^T N_a - N_a^T N_t = C^T - C`` with
    ``C_ij = Int N_a,i N_t,j dx``. With ``xi = x / L``: ``Int (1-xi) H1 = 7/20``,
    ``Int xi H1 = 3/20``, ``Int (1-xi) H2 = 1/20``, ``Int xi H2 = 1/30``, ``Int (1-xi) H3 = 3/20``,
    ``Int xi H3 = 7/20``, ``Int (1-xi) H4 = -1/30``, ``Int xi H4 = -1/20``.
    """
    C = np.zeros((6, 6))
    C[0, [1, 2, 4, 5]] = [7 * L / 20, L * L / 20, 3 * L / 20, -L * L / 30]
    C[3, [1, 2, 4, 5]] = [3 * L / 20, L * L / 30, 7 * L / 20, -L * L / 20]
    return m * (C.T - C)


def shape_polys(L):
    """Rows of N as numpy polynomials in x [m] on [0, L] (independent of the module)."""
    xi = Poly([0.0, 1.0 / L])
    one = Poly([1.0])
    zero = Poly([0.0])
    h1 = one - 3 * xi**2 + 2 * xi**3
    h2 = xi - 2 * xi**2 + xi**3
    h3 = 3 * xi**2 - 2 * xi**3
    h4 = -(xi**2) + xi**3
    Na = [one - xi, zero, zero, xi, zero, zero]
    Nt = [zero, h1, L * h2, zero, h3, L * h4]
    return Na, Nt


def poly_integral(p, L):
    P = p.integ()
    return P(L) - P(0.0)


def relmax(a, b):
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


@pytest.mark.parametrize("L", LENGTHS)
def test_mass_matrix_closed_form(L):
    M = local_mass(L, RHO)
    assert relmax(M, textbook_mass(L, RHO)) < TOL["exact_rel"]
    # and by polynomial integration of N^T N
    Na, Nt = shape_polys(L)
    Mp = np.array([[RHO * poly_integral(Na[i] * Na[j] + Nt[i] * Nt[j], L) for j in range(6)]
                   for i in range(6)])
    assert relmax(M, Mp) < TOL["exact_rel"]


@pytest.mark.parametrize("L", LENGTHS)
def test_gyro_matrix_antisymmetric_and_closed_form(L):
    G = local_gyro(L, RHO)
    assert np.max(np.abs(G + G.T)) <= TOL["exact_rel"] * np.max(np.abs(G))
    assert relmax(G, hand_gyro(L, RHO)) < TOL["exact_rel"]
    Na, Nt = shape_polys(L)
    Gp = np.array([[RHO * poly_integral(Nt[i] * Na[j] - Na[i] * Nt[j], L) for j in range(6)]
                   for i in range(6)])
    assert relmax(G, Gp) < TOL["exact_rel"]
    # axial-axial and transverse-transverse blocks vanish
    ax, tr = [0, 3], [1, 2, 4, 5]
    assert np.max(np.abs(G[np.ix_(ax, ax)])) <= TOL["exact_rel"] * np.max(np.abs(G))
    assert np.max(np.abs(G[np.ix_(tr, tr)])) <= TOL["exact_rel"] * np.max(np.abs(G))


@pytest.mark.parametrize("L", LENGTHS)
def test_stiffness_matrix_frame_element(L):
    K = local_stiffness(L, EA, EJ)
    assert relmax(K, textbook_stiffness(L, EA, EJ)) < TOL["exact_rel"]
    # from the strain energy: EA Int Na'^T Na' + EJ Int Nt''^T Nt''
    Na, Nt = shape_polys(L)
    Kp = np.array([[poly_integral(EA * Na[i].deriv() * Na[j].deriv()
                                  + EJ * Nt[i].deriv(2) * Nt[j].deriv(2), L) for j in range(6)]
                   for i in range(6)])
    assert relmax(K, Kp) < TOL["poly_stiffness_rel"]


@pytest.mark.parametrize("L", LENGTHS)
def test_rigid_body_modes(L):
    K = local_stiffness(L, EA, EJ)
    M = local_mass(L, RHO)
    axial = np.array([1.0, 0, 0, 1.0, 0, 0])
    transverse = np.array([0, 1.0, 0, 0, 1.0, 0])
    rotation = np.array([0, 0, 1.0, 0, L, 1.0])  # small rotation about node i
    for r in (axial, transverse, rotation):
        assert np.max(np.abs(K @ r)) <= TOL["rigid_rel"] * np.max(np.abs(K)) * np.max(np.abs(r))
    # the consistent mass gives the exact rigid kinetic energy: m L, m L, m L^3 / 3
    assert axial @ M @ axial == pytest.approx(RHO * L, rel=TOL["exact_rel"])
    assert transverse @ M @ transverse == pytest.approx(RHO * L, rel=TOL["exact_rel"])
    assert rotation @ M @ rotation == pytest.approx(RHO * L**3 / 3, rel=TOL["exact_rel"])
    # the shape functions reproduce the rigid motions exactly
    for xi in np.linspace(0, 1, 7):
        N = shape_functions(xi, L)
        np.testing.assert_allclose(N @ axial, [1.0, 0.0], atol=TOL["unit_roundoff"])
        np.testing.assert_allclose(N @ transverse, [0.0, 1.0], atol=TOL["unit_roundoff"])
        np.testing.assert_allclose(N @ rotation, [0.0, xi * L], atol=TOL["unit_roundoff"])


@pytest.mark.parametrize("th", [0.0, 0.4, -1.3, 2.7, math.pi])
def test_transform_orthogonal_and_its_derivatives(th):
    T = transform(th)
    assert np.max(np.abs(T @ T.T - np.eye(6))) < TOL["unit_roundoff"]
    assert np.linalg.det(T) == pytest.approx(1.0, abs=TOL["unit_roundoff"])
    # a global vector along the element axis has local components (1, 0)
    g = np.array([math.cos(th), math.sin(th), 0.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose((T @ g)[:2], [1.0, 0.0], atol=TOL["unit_roundoff"])
    h = 1e-5
    dT = (transform(th + h) - transform(th - h)) / (2 * h)
    assert np.max(np.abs(dT - E_ROT @ T)) < TOL["fd_first"]
    d2T = (transform(th + h) - 2 * T + transform(th - h)) / (h * h)
    assert np.max(np.abs(d2T + P_TRANS @ T)) < TOL["fd_second"]


def W_and_derivatives(th, xi, L):
    """``W = R(th) N(xi) T(th)`` and its first two theta-derivatives, each (2, 6).

    Written with explicit derivatives of the rotation matrices (not with ``E_ROT``/``P_TRANS``).
    """
    c, s = math.cos(th), math.sin(th)
    R = np.array([[c, -s], [s, c]])
    dR = np.array([[-s, -c], [c, -s]])
    r = np.array([[c, s], [-s, c]])  # global-to-local rotation of a translation
    dr = np.array([[-s, c], [-c, -s]])
    T, dT, d2T = np.zeros((6, 6)), np.zeros((6, 6)), np.zeros((6, 6))
    for k in (0, 3):
        T[k:k + 2, k:k + 2], dT[k:k + 2, k:k + 2], d2T[k:k + 2, k:k + 2] = r, dr, -r
        T[k + 2, k + 2] = 1.0
    N = shape_functions(xi, L)
    W0 = R @ N @ T
    W1 = dR @ N @ T + R @ N @ dT
    W2 = -R @ N @ T + 2 * dR @ N @ dT + R @ N @ d2T
    return W0, W1, W2


@pytest.mark.parametrize("L", LENGTHS[:2])
@pytest.mark.parametrize("th", [0.3, -2.0])
def test_erls_local_matrices_vs_direct_integration(L, th):
    # Int rho W^T W, W^T W_th, W^T W_thth by an 8-point Gauss rule of our own (exact to degree 15)
    loc = erls_local_matrices(L, RHO, EA, EJ)
    T = transform(th)
    gx, gw = np.polynomial.legendre.leggauss(8)
    I0, I1, I2 = np.zeros((6, 6)), np.zeros((6, 6)), np.zeros((6, 6))
    for x, w in zip(gx, gw, strict=True):
        W0, W1, W2 = W_and_derivatives(th, 0.5 * (x + 1), L)
        c = 0.5 * w * L * RHO
        I0 += c * W0.T @ W0
        I1 += c * W0.T @ W1
        I2 += c * W0.T @ W2
    assert relmax(T.T @ loc["M"] @ T, I0) < TOL["exact_rel"]
    assert relmax(T.T @ loc["A1"] @ T, I1) < TOL["exact_rel"]
    assert relmax(T.T @ loc["A2"] @ T, I2) < TOL["exact_rel"]
    np.testing.assert_array_equal(loc["K"], local_stiffness(L, EA, EJ))
