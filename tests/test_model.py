"""Assembly and linearization of the ERLS model against a conventional absolute-coordinate FE
model written here, the spec's reference figures, mesh convergence, and the rigid limit against
a rigid four-bar model from Lagrange's equations."""
import math

import numpy as np
import pytest
import scipy.linalg
from scipy.integrate import solve_ivp
from textbook import textbook_mass, textbook_stiffness

from flexmpc_ros.model.charts import chart_map
from flexmpc_ros.model.erls import ErlsModel
from flexmpc_ros.model.kinematics import link_angles
from flexmpc_ros.model.linear import LinearSystem
from flexmpc_ros.model.plant import PlantEmulator
from flexmpc_ros.params import ActuatorSensorConfig, PlantParams

TOL = {
    # ERLS-linearized vs conventional FE frequencies: the same physics in other coordinates;
    # measured 2e-12 (eigh roundoff on a matrix pencil with kHz axial modes)
    "freq_rel": 1e-6,
    # rigid mode of the conventional free mechanism, relative to the first elastic frequency:
    # eigh of a singular K (measured < 1e-6)
    "rigid_mode_rel": 1e-5,
    # M, K of the ERLS model vs the conventional global matrices, entry-wise (roundoff of the
    # trigonometric-basis assembly), relative to the largest entry
    "matrix_rel": 1e-12,
    # K S = 0, relative to |K| |S| (the axial EA/L ~ 2e7 N/m terms cancel to roundoff)
    "KS_rel": 1e-12,
    # ZOH outputs of the ERLS linearization vs the conventional FE model driven by the hub
    # torque (0.2 s, undamped): same physics, measured 1e-10 relative to the peak
    "io_rel": 1e-7,
    # spec Section 5 reference figures (rounded there to two digits): 0.026 kg m^2, 39 and 59 Hz
    "spec_inertia_rel": 0.02,
    "spec_freq_rel": 0.02,
    # modal damping ratio at 39 Hz vs the Rayleigh formula 0.5 (alpha / w + beta w) (the q
    # column of Dbar is zero, so it is not exactly Rayleigh: measured 1e-4 relative)
    "zeta_rel": 0.01,
    # the spec's "zeta ~ 0.003 at 39 Hz" (one digit): measured 0.00277
    "spec_zeta_rel": 0.1,
    # |lambda| of the damped 39 Hz pair vs the undamped eigh frequency (identical for a
    # second-order mode; the damping coupling is 1e-6 here)
    "eig_freq_rel": 1e-3,
    # mesh convergence: 4/4/8 vs 8/8/16 measured 0.002 % (first) and 0.024 % (second mode);
    # the paper's 1/1/2 mesh is 11 % off on the second, a wrong element would not converge
    "mesh_rel": 1e-3,
    # Hermite cubics: frequency error ~ h^4, so halving h divides the error by ~16 (measured
    # 15.7 and 15.0); any lower-order error (wrong mass or stiffness term) gives ~4 or less
    "mesh_rate_min": 10.0,
    "mesh_rate_max": 24.0,
    # reflected inertia S^T M S vs the rigid-body I(q): the consistent mass reproduces rigid
    # motion exactly, so only roundoff remains
    "inertia_rel": 1e-12,
    # rigid limit (E x 1000): encoder angle vs the rigid four-bar, relative to the travel.
    # Measured 3.9e-6 / 1.4e-5 (B_y, 0.5 / 2 N m) and 6.2e-5 (A_rotation); the nominal
    # stiffness is 4.5e-3 (B_y) away, so the bound is 16x above the worst rigid-limit figure
    # and separates the rigid from the elastic mechanism
    "rigid_limit_rel": 1e-3,
    # Jacobian of f at rest vs the linearization (central differences, scaled steps)
    "jacobian_rel": 1e-5,
}

P = PlantParams()


def e(a):
    return np.array([math.cos(a), math.sin(a)])


def e_perp(a):
    return np.array([-math.sin(a), math.cos(a)])


# ---------------------------------------------------------------- conventional FE model


def local_to_global(th):
    c, s = math.cos(th), math.sin(th)
    T = np.eye(6)
    T[0:2, 0:2] = T[3:5, 3:5] = [[c, s], [-s, c]]
    return T


class ConventionalFE:
    """Absolute-coordinate FE model of the mechanism at configuration ``q0``.

    Nodal displacements in the global frame, named as the spec (``u1..u12``, ``uA`` the crank's
    rotation at A, ``u13...`` the triples of a finer mesh). Translations of A and D fixed; joints
    B and C share translations; each link end has its own rotation.
    """

    def __init__(self, p: PlantParams, q0: float):
        self.p = p
        self.th = link_angles(q0, p.L1, p.L2, p.L3, p.L4).th
        n1, n2, n3 = p.n_el_crank, p.n_el_coupler, p.n_el_follower
        names = [f"u{i}" for i in range(1, 13)] + ["uA"]
        k = 13
        inner = {"crank": [], "coupler": [], "follower": {}}
        for link, n in (("crank", n1), ("coupler", n2)):
            for _ in range(1, n):
                inner[link].append((f"u{k}", f"u{k + 1}", f"u{k + 2}"))
                names += [f"u{k}", f"u{k + 1}", f"u{k + 2}"]
                k += 3
        for j in range(1, n3):
            if j == n3 // 2:
                inner["follower"][j] = ("u9", "u10", "u11")
            else:
                inner["follower"][j] = (f"u{k}", f"u{k + 1}", f"u{k + 2}")
                names += [f"u{k}", f"u{k + 1}", f"u{k + 2}"]
                k += 3
        self.names = names
        idx = {nm: i for i, nm in enumerate(names)}
        n = len(names)
        self.M = np.zeros((n, n))
        self.K = np.zeros((n, n))
        chains = [
            (0, p.L1, n1, (None, None, "uA"), ("u1", "u2", "u3"), inner["crank"]),
            (1, p.L2, n2, ("u1", "u2", "u4"), ("u5", "u6", "u7"), inner["coupler"]),
            (2, p.L3, n3, (None, None, "u12"), ("u5", "u6", "u8"),
             [inner["follower"][j] for j in range(1, n3)]),
        ]
        for link, L, ne, start, end, mid in chains:
            pts = [start] + list(mid) + [end]
            le = L / ne
            T = local_to_global(self.th[link])
            Me = T.T @ textbook_mass(le, p.m) @ T
            Ke = T.T @ textbook_stiffness(le, p.EA, p.EJ) @ T
            for j in range(ne):
                dofs = list(pts[j]) + list(pts[j + 1])
                keep = [i for i, d in enumerate(dofs) if d is not None]
                g = [idx[dofs[i]] for i in keep]
                self.M[np.ix_(g, g)] += Me[np.ix_(keep, keep)]
                self.K[np.ix_(g, g)] += Ke[np.ix_(keep, keep)]
        self.idx = idx

    def frequencies(self, locked: bool) -> np.ndarray:
        keep = [i for i, nm in enumerate(self.names) if not (locked and nm == "uA")]
        w2 = scipy.linalg.eigh(self.K[np.ix_(keep, keep)], self.M[np.ix_(keep, keep)],
                               eigvals_only=True)
        return np.sqrt(np.clip(w2, 0.0, None)) / (2 * math.pi)

    def hub_torque_system(self, zeroed: str, q0: float) -> LinearSystem:
        """Undamped ``M d'' + K d = e_A tau``; outputs the hub angle and the ERLS u10_local.

        The ERLS angle is fixed by the zeroed coordinate: ``d_zeroed = S_zeroed q_erls`` (the
        elastic part of it is zero), ``S_zeroed = L1 cos q0`` for B's Y, 1 for the hub rotation;
        then ``u_M = d_M - S_M q_erls`` with ``S_M = (L3 / 2) th3' e_perp(th3)``.
        """
        p = self.p
        n = len(self.names)
        iA = self.idx["uA"]
        Minv = np.linalg.inv(self.M)
        A = np.zeros((2 * n, 2 * n))
        A[:n, n:] = np.eye(n)
        A[n:, :n] = -Minv @ self.K
        B = np.zeros((2 * n, 1))
        B[n:, 0] = Minv[:, iA]
        q_row = np.zeros(n)
        if zeroed == "B_y":
            q_row[self.idx["u2"]] = 1.0 / (p.L1 * math.cos(q0))
        else:
            q_row[iA] = 1.0
        ang = link_angles(q0, p.L1, p.L2, p.L3, p.L4)
        S_M = 0.5 * p.L3 * ang.dth[2] * e_perp(ang.th[2])
        uMx = -S_M[0] * q_row
        uMy = -S_M[1] * q_row
        uMx[self.idx["u9"]] += 1.0
        uMy[self.idx["u10"]] += 1.0
        C = np.zeros((2, 2 * n))
        C[0, iA] = 1.0
        th3 = ang.th[2]
        C[1, :n] = -math.sin(th3) * uMx + math.cos(th3) * uMy
        return LinearSystem(A, B, C, np.zeros((2, 1)))


CASES = [(mesh, q0, z) for mesh in [(1, 1, 2), (2, 2, 4)] for q0 in (0.0, 0.3)
         for z in ("B_y", "A_rotation")]


def params_for(mesh, zeroed, **kw):
    return PlantParams(n_el_crank=mesh[0], n_el_coupler=mesh[1], n_el_follower=mesh[2],
                       erls_zeroed=zeroed, **kw)


@pytest.mark.parametrize("mesh,q0,zeroed", CASES)
def test_frequencies_equal_conventional_fe(mesh, q0, zeroed):
    p = params_for(mesh, zeroed)
    model = ErlsModel(p)
    conv = ConventionalFE(p, q0)
    for locked in (False, True):
        f_erls = model.natural_frequencies(q0, locked=locked)
        f_conv = conv.frequencies(locked)
        assert f_erls.shape == f_conv.shape
        if not locked:
            assert f_conv[0] < TOL["rigid_mode_rel"] * f_conv[1]
            assert f_erls[0] < TOL["rigid_mode_rel"] * f_erls[1]
            f_erls, f_conv = f_erls[1:], f_conv[1:]
        np.testing.assert_allclose(f_erls, f_conv, rtol=TOL["freq_rel"])


@pytest.mark.parametrize("mesh,q0,zeroed", CASES)
def test_mass_and_stiffness_are_the_global_fe_matrices(mesh, q0, zeroed):
    # ERLS M(q), K(q) act on global nodal displacements: the conventional matrices, reordered
    p = params_for(mesh, zeroed)
    model = ErlsModel(p)
    conv = ConventionalFE(p, q0)
    full = list(model.mesh.names) + [model.mesh.zeroed_name]
    perm = [conv.idx[nm] for nm in full]
    cfg = model.configuration(q0)
    Mc = conv.M[np.ix_(perm, perm)]
    Kc = conv.K[np.ix_(perm, perm)]
    assert np.max(np.abs(cfg.M - Mc)) <= TOL["matrix_rel"] * np.max(np.abs(Mc))
    assert np.max(np.abs(cfg.K - Kc)) <= TOL["matrix_rel"] * np.max(np.abs(Kc))
    # rigid motion has no strain
    KS = cfg.K @ cfg.S
    assert np.max(np.abs(KS)) <= TOL["KS_rel"] * np.max(np.abs(cfg.K)) * np.max(np.abs(cfg.S))


def _zoh_response(sys: LinearSystem, taus, dt_s):
    d = sys.discretize(dt_s)
    x = np.zeros(d.nstates)
    out = []
    for tau in taus:
        x = d.A @ x + d.B[:, 0] * tau
        out.append(d.C @ x)
    return np.array(out)


def _io_case(mesh, q0, zeroed):
    p = params_for(mesh, zeroed, alpha=0.0, beta=0.0)
    taus = np.r_[0.02 * np.ones(3), np.zeros(200)]
    y_erls = _zoh_response(ErlsModel(p).linearize(q0, "u10_local"), taus, 1e-3)
    y_conv = _zoh_response(ConventionalFE(p, q0).hub_torque_system(zeroed, q0), taus, 1e-3)
    for j in range(2):
        err = np.max(np.abs(y_erls[:, j] - y_conv[:, j])) / np.max(np.abs(y_conv[:, j]))
        assert err < TOL["io_rel"], f"output {j}: relative error {err:.3g}"


IO_CASES = [((1, 1, 2), 0.0), ((2, 2, 4), 0.3)]


@pytest.mark.parametrize("mesh,q0", IO_CASES)
def test_hub_torque_response_equals_conventional_fe_hub_angle_erls(mesh, q0):
    _io_case(mesh, q0, "A_rotation")


@pytest.mark.parametrize("mesh,q0", IO_CASES)
def test_hub_torque_response_equals_conventional_fe_chord_angle_erls(mesh, q0):
    _io_case(mesh, q0, "B_y")


@pytest.mark.parametrize("vibration", ["u10_erls", "u10_chord"])
@pytest.mark.parametrize("mesh,q0", IO_CASES)
def test_vibration_outputs_do_not_depend_on_the_zeroed_coordinate(mesh, q0, vibration):
    """u10_erls and u10_chord are defined by the physical motion: the linear responses of the
    two ERLS choices agree, while their u10_local (the model's own coordinate) differ."""
    taus = np.r_[0.02 * np.ones(3), np.zeros(200)]
    ys = {z: _zoh_response(ErlsModel(params_for(mesh, z, alpha=0.0, beta=0.0))
                           .linearize(q0, vibration), taus, 1e-3)[:, 1]
          for z in ("A_rotation", "B_y")}
    err = np.max(np.abs(ys["B_y"] - ys["A_rotation"])) / np.max(np.abs(ys["A_rotation"]))
    assert err < TOL["io_rel"], f"{vibration}: relative difference {err:.3g}"
    loc = {z: _zoh_response(ErlsModel(params_for(mesh, z, alpha=0.0, beta=0.0))
                            .linearize(q0, "u10_local"), taus, 1e-3)[:, 1]
           for z in ("A_rotation", "B_y")}
    assert np.max(np.abs(loc["B_y"] - loc["A_rotation"])) > 0.5 * np.max(np.abs(loc["B_y"]))


@pytest.mark.parametrize("src,dst", [("A_rotation", "B_y"), ("B_y", "B_x"), ("B_x", "A_rotation")])
def test_vibration_outputs_of_the_nonlinear_model_agree_across_charts(src, dst):
    """The same deformed, moving mechanism written in two ERLS charts (charts.chart_map) has
    the same encoder angle, u10_erls and u10_chord, and its energy to first order in the
    elastic rotations; the hub-angle chart's u10_local is its u10_erls. Mapping there and back
    returns the state."""
    ms, md = (ErlsModel(PlantParams(erls_zeroed=z)) for z in (src, dst))
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.uniform(0.3, 1.2)
        xs = np.zeros(ms.nstates)
        xs[-1] = q
        xs[ms.ndof:-1] = 1e-3 * rng.standard_normal(ms.n_elastic)
        xs[:ms.ndof] = 1e-1 * rng.standard_normal(ms.ndof)
        xd = chart_map(ms, md, xs)
        np.testing.assert_allclose(md.outputs(xd), ms.outputs(xs), rtol=0, atol=1e-12)
        np.testing.assert_allclose(chart_map(md, ms, xd), xs, rtol=0, atol=1e-12)
        e_s = ms.kinetic_energy(xs) + ms.elastic_energy(xs)
        e_d = md.kinetic_energy(xd) + md.elastic_energy(xd)
        # each chart's mass matrix uses its own rigid link angles, so the energies agree to
        # the order of the angle between the charts' rigid cranks
        assert abs(e_d - e_s) <= 2.0 * abs(xd[-1] - xs[-1]) * e_s
    ma = ErlsModel(PlantParams(erls_zeroed="A_rotation"))
    xa = np.zeros(ma.nstates)
    xa[ma.ndof:-1] = 1e-3 * rng.standard_normal(ma.n_elastic)
    assert ma.outputs(xa)[1] == pytest.approx(ma.u_local(xa, "u10"), abs=1e-15)


# ---------------------------------------------------------------- spec reference figures
@pytest.mark.parametrize("zeroed", ["B_y", "A_rotation"])
def test_spec_reference_check(zeroed):
    p = PlantParams(erls_zeroed=zeroed)  # 1/1/2 mesh, J = 1.1102e-10, J_m = 0
    assert p.J == 1.1102e-10 and p.J_m == 0.0
    model = ErlsModel(p)
    assert model.n_elastic == 12 and model.nstates == 26
    assert model.reflected_inertia(0.0) == pytest.approx(0.026, rel=TOL["spec_inertia_rel"])
    f = model.natural_frequencies(0.0)
    assert f[1] == pytest.approx(39.0, rel=TOL["spec_freq_rel"])
    assert f[2] == pytest.approx(59.0, rel=TOL["spec_freq_rel"])
    # light Rayleigh damping: zeta ~ 0.003 at 39 Hz, from the eigenvalues of F_lin
    lam = np.linalg.eigvals(model.linearize(0.0).A)
    lam = lam[lam.imag > 1.0]
    lam1 = lam[np.argmin(np.abs(lam))]
    w1 = abs(lam1)
    zeta = -lam1.real / w1
    assert w1 / (2 * math.pi) == pytest.approx(f[1], rel=TOL["eig_freq_rel"])
    rayleigh = 0.5 * (p.alpha / w1 + p.beta * w1)
    assert zeta == pytest.approx(rayleigh, rel=TOL["zeta_rel"])
    assert zeta == pytest.approx(0.003, rel=TOL["spec_zeta_rel"])


def test_mesh_convergence():
    f = {}
    for n in (2, 4, 8):
        f[n] = ErlsModel(params_for((n, n, 2 * n), "B_y")).natural_frequencies(0.0)[1:3]
    assert np.all(np.abs(f[4] - f[8]) <= TOL["mesh_rel"] * f[8])
    rate = np.abs(f[2] - f[4]) / np.abs(f[4] - f[8])
    assert np.all(rate > TOL["mesh_rate_min"]) and np.all(rate < TOL["mesh_rate_max"]), rate
    # refinement lowers the frequencies (a consistent-mass conforming mesh converges from above)
    assert np.all(f[2] > f[4]) and np.all(f[4] > f[8])


# ---------------------------------------------------------------- linearization vs f
@pytest.mark.parametrize("zeroed", ["B_y", "A_rotation"])
def test_linearization_is_the_jacobian_of_f_at_rest(zeroed):
    q0 = 0.3
    model = ErlsModel(PlantParams(erls_zeroed=zeroed))
    lin = model.linearize(q0)
    x0 = np.zeros(model.nstates)
    x0[-1] = q0
    n = model.nstates
    # step sizes: 1e-6 of a typical scale (velocities 1 /s, displacements 1e-3 m / rad)
    scale = np.r_[np.ones(model.ndof), 1e-3 * np.ones(model.ndof)]
    J = np.empty((n, n))
    for i in range(n):
        h = 1e-6 * scale[i]
        xp, xm = x0.copy(), x0.copy()
        xp[i] += h
        xm[i] -= h
        J[:, i] = (model.f(xp, 0.0) - model.f(xm, 0.0)) / (2 * h)
    Bfd = (model.f(x0, 1e-3) - model.f(x0, -1e-3)) / 2e-3
    colscale = np.max(np.abs(lin.A), axis=0) + 1e-30
    assert np.all(np.max(np.abs(J - lin.A), axis=0) <= TOL["jacobian_rel"] * colscale)
    assert np.max(np.abs(Bfd - lin.B[:, 0])) <= TOL["jacobian_rel"] * np.max(np.abs(lin.B))
    # the rigid mode is a double integrator: nothing depends on q at rest
    assert np.max(np.abs(lin.A[:, model.nstates - 1])) == 0.0
    assert lin.output_names == ("q", "u10_erls") and lin.state_names == model.state_names


# ---------------------------------------------------------------- rigid limit
def rigid_inertia(q, p: PlantParams):
    """``I(q)`` of the rigid four-bar: ``T = I(q) q'^2 / 2`` (uniform bars, crank from A)."""
    a = link_angles(q, p.L1, p.L2, p.L3, p.L4)
    th2 = a.th[1]
    d2, d3 = a.dth[1], a.dth[2]
    Bp = p.L1 * e_perp(q)                      # dB/dq
    m = p.m
    crank = m * p.L1**3 / 3
    coupler = m * p.L2 * (Bp @ Bp) + m * p.L2**2 * d2 * (Bp @ e_perp(th2)) + m * p.L2**3 / 3 * d2**2
    follower = m * p.L3**3 / 3 * d3**2
    return crank + coupler + follower + p.J_m


def rigid_response(p: PlantParams, taus, dt_s):
    """Crank angle of the rigid four-bar, ``I q'' + I'(q) q'^2 / 2 = tau``, at period ends."""
    h = 1e-6

    def rhs(t, y, tau):
        q, v = y
        dI = (rigid_inertia(q + h, p) - rigid_inertia(q - h, p)) / (2 * h)
        return [v, (tau - 0.5 * dI * v * v) / rigid_inertia(q, p)]

    y = np.zeros(2)
    out = [0.0]
    for tau in taus:
        sol = solve_ivp(rhs, (0.0, dt_s), y, args=(float(tau),), method="DOP853",
                        rtol=1e-12, atol=1e-14)
        assert sol.success
        y = sol.y[:, -1]
        out.append(y[0])
    return np.array(out)


@pytest.mark.parametrize("zeroed", ["B_y", "A_rotation"])
def test_reflected_inertia_equals_rigid_inertia(zeroed):
    model = ErlsModel(PlantParams(erls_zeroed=zeroed))
    for q in (-1.0, -0.3, 0.0, 0.5, 1.2):
        assert model.reflected_inertia(q) == pytest.approx(rigid_inertia(q, model.params),
                                                           rel=TOL["inertia_rel"])
    # the hub inertia adds
    pj = PlantParams(erls_zeroed=zeroed, J_m=1e-3)
    assert ErlsModel(pj).reflected_inertia(0.5) == pytest.approx(rigid_inertia(0.5, pj),
                                                                 rel=TOL["inertia_rel"])


def _plant_vs_rigid(p: PlantParams, amp_nm: float) -> float:
    dt = 1e-3
    taus = np.r_[amp_nm * np.ones(50), -amp_nm * np.ones(50), np.zeros(100)]
    plant = PlantEmulator(p, ActuatorSensorConfig(tau_max_nm=10.0))
    q = [plant.measure()[0]]
    for tau in taus:
        q.append(plant.step(tau, dt)[0])
    q_rigid = rigid_response(p, taus, dt)
    return float(np.max(np.abs(np.array(q) - q_rigid)) / np.max(np.abs(q_rigid)))


@pytest.mark.parametrize("zeroed", ["B_y", "A_rotation"])
@pytest.mark.parametrize("amp_nm", [0.5, 2.0])
def test_rigid_limit_matches_rigid_four_bar(zeroed, amp_nm):
    p = PlantParams(E=210e9 * 1000, erls_zeroed=zeroed)
    assert _plant_vs_rigid(p, amp_nm) < TOL["rigid_limit_rel"]


def test_nominal_stiffness_is_not_rigid():
    # the same comparison separates the flexible plant: the bound above has teeth
    assert _plant_vs_rigid(PlantParams(), 0.5) > 2 * TOL["rigid_limit_rel"]
