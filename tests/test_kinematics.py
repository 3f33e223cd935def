"""Rigid four-bar kinematics (the ERLS): loop closure, derivatives against finite differences,
node sensitivities S, S2 against positions computed here from the link angles, dead points
and the chord-angle singularity of ``erls_zeroed='B_y'``."""
import math

import numpy as np
import pytest

from flexmpc_ros.model.erls import COS_BY_MIN, ErlsModel
from flexmpc_ros.model.kinematics import (
    SIN_TRANSMISSION_MIN,
    DeadPointError,
    dead_point_angle,
    link_angles,
)
from flexmpc_ros.params import PlantParams

TOL = {
    # loop closure residual [m]: link lengths ~0.5 m, double precision trig and acos -> 1e-15 m;
    # 1e-12 leaves room for the acos near the fold and still catches any wrong branch/sign
    "closure_m": 1e-12,
    # analytic th', th'' vs central differences with h = 1e-6 rad: truncation h^2 |th'''| / 6
    # (|th'''| < 1e4 up to q = 2.8) ~2e-9 plus roundoff eps / h ~ 2e-10, relative to max(1, |d|)
    "fd_first_rel": 1e-6,
    # th'' from differences of the analytic th' (same h); and the second difference of th with
    # h = 1e-4 (roundoff eps / h^2 ~ 2e-8): relative to max(1, |d|)
    "fd_second_rel": 1e-6,
    "fd_second_pos_rel": 1e-5,
    # S = dr/dq and S2 = d2r/dq2 vs differences of node positions [m/rad, m/rad^2], relative to
    # the largest entry: the same error budget as above
    "S_rel": 1e-7,
    "S2_rel": 1e-5,
    # largest jump of a link angle between sweep samples 0.05 rad apart (|th'| < 7 on the sweep):
    # a switch to the crossed branch jumps by ~1 rad or more
    "branch_jump_rad": 0.5,
    # spec: "the crank can reach |q| < 163.3 deg only" (rounded to 0.1 deg)
    "spec_dead_point_deg": 0.05,
    # |BD| at the fold vs L3 - L2: roundoff of acos and cos
    "fold_rel": 1e-12,
}

P = PlantParams()
LENGTHS = (P.L1, P.L2, P.L3, P.L4)
D_POS = np.array([-P.L4, 0.0])
SWEEP = np.linspace(-2.8, 2.8, 113)


def e(a):
    return np.array([math.cos(a), math.sin(a)])


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


# ---------------------------------------------------------------- loop closure and branch
def test_loop_closure_over_the_sweep():
    worst = 0.0
    for q in SWEEP:
        a = link_angles(q, *LENGTHS)
        assert a.th[0] == q
        B = P.L1 * e(q)
        lhs = B + P.L2 * e(a.th[1])
        rhs = D_POS + P.L3 * e(a.th[2])
        worst = max(worst, float(np.max(np.abs(lhs - rhs))))
    assert worst < TOL["closure_m"]


def test_open_branch_and_continuity():
    # q = 0: C above the X axis (spec, Section 2)
    a0 = link_angles(0.0, *LENGTHS)
    C0 = D_POS + P.L3 * e(a0.th[2])
    assert C0[1] > 0.0
    prev = None
    for q in SWEEP:
        th = np.array(link_angles(q, *LENGTHS).th[1:])
        if prev is not None:
            jump = np.max(np.abs([wrap(d) for d in th - prev]))
            assert jump < TOL["branch_jump_rad"], f"branch switch near q = {q}"
        prev = th


def test_dead_point_angle_is_the_fold():
    dp = dead_point_angle(*LENGTHS)
    # spec: the crank reaches |q| < 163.3 deg only
    assert math.degrees(dp) == pytest.approx(163.3, abs=TOL["spec_dead_point_deg"])
    # at the fold |BD| = L3 - L2 (coupler folded back onto the follower)
    B = P.L1 * e(dp)
    assert np.linalg.norm(B - D_POS) == pytest.approx(P.L3 - P.L2, rel=TOL["fold_rel"])
    # a crank-rocker whose crank turns fully never folds
    assert dead_point_angle(0.1, 0.5, 0.5, 0.4) is None


# ---------------------------------------------------------------- derivatives
@pytest.mark.parametrize("q", SWEEP[::4])
def test_first_and_second_derivatives_vs_finite_differences(q):
    h = 1e-6
    a = link_angles(q, *LENGTHS)
    ap = link_angles(q + h, *LENGTHS)
    am = link_angles(q - h, *LENGTHS)
    for i in (1, 2):
        fd1 = wrap(ap.th[i] - am.th[i]) / (2 * h)
        assert abs(fd1 - a.dth[i]) <= TOL["fd_first_rel"] * max(1.0, abs(a.dth[i]))
        fd2 = (ap.dth[i] - am.dth[i]) / (2 * h)
        assert abs(fd2 - a.ddth[i]) <= TOL["fd_second_rel"] * max(1.0, abs(a.ddth[i]))
        H = 1e-4
        aP, aM = link_angles(q + H, *LENGTHS), link_angles(q - H, *LENGTHS)
        fd2p = (wrap(aP.th[i] - a.th[i]) - wrap(a.th[i] - aM.th[i])) / (H * H)
        assert abs(fd2p - a.ddth[i]) <= TOL["fd_second_pos_rel"] * max(1.0, abs(a.ddth[i]))
    assert a.dth[0] == 1.0 and a.ddth[0] == 0.0


# ---------------------------------------------------------------- ERLS sensitivities
def node_positions(p: PlantParams, q: float) -> dict[str, float]:
    """Rigid (ERLS) value of every nodal coordinate, by name, written from the mesh contract.

    Translations: ``u1, u2`` B; ``u5, u6`` C; ``u9, u10`` the follower mid-span M; a finer mesh
    appends ``x, y, rotation`` triples from ``u13`` on: crank nodes, coupler nodes, follower
    nodes (mid-span excluded). Rotation entries carry the link angle; ``uA`` is the crank's.
    """
    a = link_angles(q, p.L1, p.L2, p.L3, p.L4)
    th1, th2, th3 = a.th
    A = np.zeros(2)
    D = np.array([-p.L4, 0.0])
    B = A + p.L1 * e(th1)
    C = B + p.L2 * e(th2)
    Mid = D + 0.5 * p.L3 * e(th3)
    out = {"u1": B[0], "u2": B[1], "u3": th1, "u4": th2, "u5": C[0], "u6": C[1], "u7": th2,
           "u8": th3, "u9": Mid[0], "u10": Mid[1], "u11": th3, "u12": th3, "uA": th1}
    k = 13
    n1, n2, n3 = p.n_el_crank, p.n_el_coupler, p.n_el_follower
    extra = [(A, p.L1, th1, j / n1) for j in range(1, n1)]
    extra += [(B, p.L2, th2, j / n2) for j in range(1, n2)]
    extra += [(D, p.L3, th3, j / n3) for j in range(1, n3) if j != n3 // 2]
    for base, length, th, s in extra:
        pt = base + s * length * e(th)
        out[f"u{k}"], out[f"u{k + 1}"], out[f"u{k + 2}"] = pt[0], pt[1], th
        k += 3
    return out


MESHES = [(1, 1, 2), (2, 2, 4)]


@pytest.mark.parametrize("mesh", MESHES)
@pytest.mark.parametrize("zeroed", ["B_y", "A_rotation"])
@pytest.mark.parametrize("q", [-1.0, -0.3, 0.0, 0.4, 1.0])
def test_sensitivities_vs_finite_differences_of_node_positions(mesh, zeroed, q):
    p = PlantParams(n_el_crank=mesh[0], n_el_coupler=mesh[1], n_el_follower=mesh[2],
                    erls_zeroed=zeroed)
    model = ErlsModel(p)
    full_names = list(model.mesh.names) + [model.mesh.zeroed_name]
    assert len(full_names) == model.n_full
    S, S2 = model.sensitivities(model.angles(q))
    h, H = 1e-6, 1e-4
    r0, rp, rm = node_positions(p, q), node_positions(p, q + h), node_positions(p, q - h)
    rP, rM = node_positions(p, q + H), node_positions(p, q - H)
    assert set(r0) == set(full_names)
    fd1 = np.array([(rp[n] - rm[n]) / (2 * h) for n in full_names])
    fd2 = np.array([(rP[n] - 2 * r0[n] + rM[n]) / (H * H) for n in full_names])
    assert np.max(np.abs(S - fd1)) <= TOL["S_rel"] * np.max(np.abs(S))
    assert np.max(np.abs(S2 - fd2)) <= TOL["S2_rel"] * np.max(np.abs(S2))


# ---------------------------------------------------------------- dead points and bad input
def test_dead_point_raises_at_and_near_the_fold():
    dp = dead_point_angle(*LENGTHS)
    for q in (dp, -dp, dp - 1e-6, dp - 1e-4, dp - 1e-3, -(dp - 1e-4), dp + 1e-6):
        with pytest.raises(DeadPointError):
            link_angles(q, *LENGTHS)
    # the ERLS model refuses the same configurations (no NaN matrices)
    model = ErlsModel(PlantParams(erls_zeroed="A_rotation"))
    with pytest.raises(DeadPointError):
        model.configuration(dp - 1e-4)


def test_no_nan_anywhere_around_the_fold():
    dp = dead_point_angle(*LENGTHS)
    n_ok = n_refused = 0
    for q in np.linspace(dp - 0.2, dp + 0.2, 401):
        try:
            a = link_angles(q, *LENGTHS)
        except DeadPointError:
            n_refused += 1
            continue
        n_ok += 1
        assert abs(a.sin_transmission) >= SIN_TRANSMISSION_MIN
        assert np.all(np.isfinite(a.th + a.dth + a.ddth))
    assert n_ok > 0 and n_refused > 0


@pytest.mark.parametrize("q", [math.pi, 3.0, -3.0, 2.9])
def test_non_assemblable_angle_raises(q):
    with pytest.raises(DeadPointError):
        link_angles(q, *LENGTHS)


@pytest.mark.parametrize("q", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_angle_raises(q):
    with pytest.raises(DeadPointError, match="finite"):
        link_angles(q, *LENGTHS)
    with pytest.raises(DeadPointError):
        ErlsModel(PlantParams(erls_zeroed="A_rotation")).configuration(q)


def test_dead_point_error_is_a_value_error():
    assert issubclass(DeadPointError, ValueError)


def test_chord_angle_erls_refuses_a_vertical_crank():
    model = ErlsModel(PlantParams(erls_zeroed="B_y"))
    q_lim = math.acos(COS_BY_MIN)
    for q in (math.pi / 2, -math.pi / 2, q_lim + 1e-3, -(q_lim + 1e-3), math.pi - q_lim - 1e-3):
        with pytest.raises(DeadPointError, match="B_y"):
            model.angles(q)
        with pytest.raises(DeadPointError):
            model.configuration(q)
    # just inside the admissible range it works, and the hub-angle ERLS has no such limit
    model.configuration(q_lim - 1e-3)
    ErlsModel(PlantParams(erls_zeroed="A_rotation")).configuration(math.pi / 2)
