"""Robustness tools: spectral projector, modal roll-off and damping, the MPC's unconstrained
law, and the linear closed loop (separation principle; agreement with the nonlinear loop)."""
import itertools
import math

import numpy as np
import pytest
import scipy.linalg

from flexmpc_ros.control.mpc import MpcConfig, MpcController
from flexmpc_ros.control.observer import KalmanObserver, ObserverConfig
from flexmpc_ros.control.robust import (
    add_modal_damping,
    closed_loop_matrix,
    closed_loop_radius,
    mode_frequencies_hz,
    roll_off_high_modes,
    spectral_projector,
)
from flexmpc_ros.model.linear import LinearSystem
from flexmpc_ros.sim.closedloop import Scenario, build_blocks, controller_model
from flexmpc_ros.sim.robustness import (
    BOX,
    BOX_PRESET,
    CORNER_PRESET,
    NOMINAL_PRESET,
    PRESETS,
    RIG_PRESET,
    box_corners,
    linear_radius,
    preset_configs,
)

TOL = {
    "exact": 1e-10,      # algebraic identities (projector, commutation), relative
    "eig": 1e-7,         # eigenvalues compared as sets, absolute on |z| <= 1
    "qp": 1e-5,          # OSQP at tight tolerance against the closed-form unconstrained law
    "modal": 1e-6,       # modal maps after the roll-off (unit entries; the 300 Hz mode's
                         # stiffness 3.6e6 in A enters the Sylvester equation)
}

DT_S = 1e-3


def modal_chain(freqs_hz=(10.0, 40.0, 300.0), zeta=0.01, dt_s=None, seed=0):
    """A rigid mode and damped oscillators in modal form, hidden by a random similarity
    transform; outputs ``q`` (the rigid coordinate) and ``u10_local`` (a mix of the modes)."""
    blocks = [np.array([[0.0, 1.0], [0.0, 0.0]])]
    for f in freqs_hz:
        w = 2 * math.pi * f
        blocks.append(np.array([[0.0, 1.0], [-w * w, -2 * zeta * w]]))
    Am = scipy.linalg.block_diag(*blocks)
    n = Am.shape[0]
    Bm = np.zeros((n, 1))
    Bm[1::2, 0] = 1.0
    Cm = np.zeros((2, n))
    Cm[0, 0] = 1.0
    Cm[1, 2::2] = 1.0
    T = np.random.default_rng(seed).normal(size=(n, n)) + 3 * np.eye(n)
    Ti = np.linalg.inv(T)
    sys = LinearSystem(T @ Am @ Ti, T @ Bm, Cm @ Ti, np.zeros((2, 1)), None,
                       tuple(f"x{i}" for i in range(n)), ("tau",), ("q", "u10_local"))
    return (sys.discretize(dt_s) if dt_s else sys), (Am, Bm, Cm, T)


def test_spectral_projector_is_idempotent_commutes_and_has_the_kept_rank():
    sys, _ = modal_chain()
    Pi = spectral_projector(sys.A, lambda re, im: abs(complex(re, im)) < 2 * math.pi * 100)
    scale = np.linalg.norm(Pi)
    assert np.linalg.norm(Pi @ Pi - Pi) <= TOL["exact"] * scale
    assert np.linalg.norm(Pi @ sys.A - sys.A @ Pi) <= TOL["exact"] * scale * np.linalg.norm(sys.A)
    assert np.linalg.matrix_rank(Pi, tol=1e-8 * scale) == 6   # rigid mode (2) + 10 Hz + 40 Hz


def test_roll_off_keeps_the_low_modes_and_removes_the_high_one_exactly():
    """In modal coordinates the reduced model's input and output maps are those of the modes
    below the cut and zero for the 300 Hz mode (a closed-form modal truncation)."""
    sys, (Am, Bm, Cm, T) = modal_chain()
    red, Pi = roll_off_high_modes(sys, 100.0, static_correction=False)
    Ti = np.linalg.inv(T)
    Bz, Cz = Ti @ red.B, red.C @ T
    keep = np.r_[0:6]
    np.testing.assert_allclose(Bz[keep], Bm[keep], atol=TOL["modal"])
    np.testing.assert_allclose(Bz[6:], 0.0, atol=TOL["modal"])
    np.testing.assert_allclose(Cz[:, keep], Cm[:, keep], atol=TOL["modal"])
    np.testing.assert_allclose(Cz[:, 6:], 0.0, atol=TOL["modal"])
    np.testing.assert_array_equal(red.A, sys.A)
    assert red.state_names == sys.state_names


def test_roll_off_static_correction_restores_the_dc_gain_of_the_removed_mode():
    sys, _ = modal_chain(freqs_hz=(10.0, 300.0), dt_s=DT_S)
    red, _ = roll_off_high_modes(sys, 100.0, static_correction=True)
    w = 2 * math.pi * 300.0
    # the 300 Hz oscillator x'' + 2 zeta w x' + w^2 x = u adds 1/w^2 to u10's static gain
    np.testing.assert_allclose(red.D[1, 0], 1.0 / w**2, rtol=1e-6)
    assert red.D[0, 0] == pytest.approx(0.0, abs=1e-12)


def test_roll_off_rejects_a_cut_above_a_quarter_of_the_sampling_frequency():
    sys, _ = modal_chain(dt_s=DT_S)
    with pytest.raises(ValueError, match="quarter"):
        roll_off_high_modes(sys, 300.0)
    with pytest.raises(ValueError, match="positive"):
        roll_off_high_modes(sys, -1.0)


@pytest.mark.parametrize("dt_s", [None, DT_S])
def test_added_modal_damping_moves_the_chosen_eigenvalues_only(dt_s):
    sys, _ = modal_chain(dt_s=dt_s)
    zeta_add = 0.05
    damped = add_modal_damping(sys, zeta_add, 20.0, 100.0)     # only the 40 Hz mode
    ev0 = np.linalg.eigvals(sys.A)
    ev1 = np.linalg.eigvals(damped.A)
    f0 = mode_frequencies_hz(sys)
    wn = 2 * math.pi * 40.0           # |lambda| of the 40 Hz mode
    expected = []
    for lam, f in zip(ev0, f0, strict=True):
        if 20.0 <= f < 100.0:
            lam = lam - zeta_add * wn if dt_s is None else lam * math.exp(-zeta_add * wn * dt_s)
        expected.append(lam)
    expected = np.array(expected)
    # the rigid mode's defective double eigenvalue (0 or 1) is computed only to the square
    # root of the rounding error; it is compared through the elastic ones around it
    rigid = 0.0 if dt_s is None else 1.0
    elastic = ev1[np.abs(ev1 - rigid) > 1e-3]
    assert elastic.size == ev1.size - 2
    for lam in elastic:
        assert np.min(np.abs(expected - lam)) <= TOL["eig"] * max(1.0, abs(lam)), lam
    np.testing.assert_array_equal(damped.B, sys.B)
    np.testing.assert_array_equal(damped.C, sys.C)


def plant_model():
    return controller_model(Scenario())


def test_unconstrained_gain_is_the_qp_solution_near_rest():
    sys = plant_model()
    obs = KalmanObserver(sys, ObserverConfig(convergence_radius=1.0))
    cfg = MpcConfig(hp=55, hc=5, w_u10=1.5e3, w_dtau=0.15, terminal_r=400.0,
                    eps_abs=1e-10, eps_rel=1e-10, max_iter=200000, polish=True)
    mpc = MpcController(obs.augmented, cfg)
    k_s, k_r = mpc.unconstrained_gain()
    rng = np.random.default_rng(3)
    x = 1e-4 * rng.normal(size=obs.augmented.nstates)
    r = 1e-3
    mpc.reset(0.0)
    tau = mpc.step(x, r).tau_nm
    expected = 0.0 + k_s @ np.append(x, 0.0) + k_r * r
    assert abs(expected) < cfg.tau_max_nm
    assert tau == pytest.approx(expected, rel=TOL["qp"], abs=TOL["qp"] * abs(expected))


def test_closed_loop_on_the_model_itself_has_the_separated_eigenvalues():
    """Plant = model: the eigenvalues are those of the state-feedback loop and of the
    current estimator's error dynamics (I - L C) A (separation principle)."""
    sys = plant_model()
    obs = KalmanObserver(sys, ObserverConfig(convergence_radius=1.0))
    mpc = MpcController(obs.augmented, MpcConfig(hp=55, hc=5, w_u10=1.5e3, w_dtau=0.15,
                                                 terminal_r=400.0))
    Z = closed_loop_matrix(obs, mpc, sys)
    k_s, _ = mpc.unconstrained_gain()
    kx, ku = k_s[:-1], k_s[-1]
    A, B = sys.A, sys.B
    n = sys.nstates
    F = np.zeros((n + 1, n + 1))
    F[:n, :n] = A + B @ kx[None, :]
    F[:n, n] = B[:, 0] * (1 + ku)
    F[n, :n], F[n, n] = kx, 1 + ku
    E = (np.eye(n) - obs.gain @ sys.C) @ A
    expected = np.concatenate([np.linalg.eigvals(F), np.linalg.eigvals(E)])
    got = np.linalg.eigvals(Z)
    for lam in expected:
        assert np.min(np.abs(got - lam)) <= 1e-6, lam
    rho, _ = closed_loop_radius(obs, mpc, sys)
    assert rho == pytest.approx(max(abs(expected)), abs=1e-6)


def test_closed_loop_matrix_rejects_a_plant_at_another_period():
    sys = plant_model()
    obs = KalmanObserver(sys, ObserverConfig(convergence_radius=1.0))
    mpc = MpcController(obs.augmented, MpcConfig())
    other = controller_model(Scenario(control_dt_s=2e-3))
    with pytest.raises(ValueError, match="period"):
        closed_loop_matrix(obs, mpc, other)


def test_box_corners_cover_every_combination():
    corners = box_corners()
    assert len(corners) == 2 ** len(BOX)
    assert len(set(corners)) == len(corners)
    assert (("E", 0.7), ("L1", 1.2), ("m", 1.3), ("torque_gain", 0.7)) in corners


def test_linear_radius_flags_the_crank_20_percent_longer_for_the_nominal_tuning():
    """The nominal S0 MPC: stable on its own model, unstable on the plant with L1 x 1.2 (both
    as the nonlinear loop finds them, docs/robustness.md)."""
    nominal = Scenario()
    rho_nom, _ = linear_radius(nominal)
    rho_l1, _ = linear_radius(Scenario(perturb=(("L1", 1.2),)))
    assert rho_nom < 1.0 < rho_l1


def grid_points(levels=3):
    """The ``levels^4`` plants of a grid through :data:`BOX` (3: corners, midpoints, centre)."""
    axes = [(name, np.linspace(lo, hi, levels)) for name, lo, hi in BOX]
    return [tuple(sorted((n, float(v)) for (n, _), v in zip(axes, c, strict=True)))
            for c in itertools.product(*[a[1] for a in axes])]


@pytest.mark.parametrize("preset, study, plants", [
    (CORNER_PRESET, "robust_box_corner_tuning", "corners"),
    (BOX_PRESET, "robust_box_box_tuning", "grid"),
    (RIG_PRESET, "robust_box_rig_tuning", "grid"),
])
def test_preset_is_linearly_stable_where_it_was_chosen_and_its_study_spells_it(preset, study,
                                                                               plants):
    mpc_cfg, obs_cfg = preset_configs(preset)
    sc = Scenario(mpc=mpc_cfg, observer=obs_cfg)
    blocks = build_blocks(sc, with_plant=False)
    for p in box_corners() if plants == "corners" else grid_points():
        rho, _ = linear_radius(Scenario(mpc=mpc_cfg, observer=obs_cfg, perturb=p),
                               blocks=blocks)
        assert rho < 1.0, p
    # the shipped study's base is this preset, field by field
    import yaml

    from flexmpc_ros.studies import shipped_studies

    doc = yaml.safe_load(shipped_studies()[study].read_text())
    base = doc["base"]
    for prefix, cfg in (("mpc", mpc_cfg), ("observer", obs_cfg)):
        for k, v in base[prefix].items():
            assert getattr(cfg, k) == pytest.approx(v), (prefix, k)
    preset_fields = dict(PRESETS[preset].mpc) | dict(PRESETS[preset].observer)
    assert set(preset_fields) == set(base["mpc"]) | set(base["observer"])


def test_unknown_preset_and_wrong_period_are_errors():
    with pytest.raises(ValueError, match="preset must be one of"):
        preset_configs("fast")
    with pytest.raises(ValueError, match="tuned for dt_s"):
        preset_configs(BOX_PRESET, dt_s=1e-2)
    assert preset_configs(NOMINAL_PRESET, dt_s=1e-2)[0].w_dtau == 0.01


def test_linear_radius_finds_the_corner_presets_failure_inside_the_box():
    """The corner preset holds the corners but not a shorter crank with E x 1.3 at the
    nominal mass (the nonlinear loop diverges there too, docs/robustness.md)."""
    mpc_cfg, obs_cfg = preset_configs(CORNER_PRESET)
    inside = (("E", 1.3), ("L1", 0.8), ("m", 1.0), ("torque_gain", 1.0))
    rho, f_hz = linear_radius(Scenario(mpc=mpc_cfg, observer=obs_cfg, perturb=inside))
    assert rho > 1.0
    assert 150.0 < f_hz < 300.0


def test_shipped_box_studies_cover_the_box_for_mpc_and_pid():
    from flexmpc_ros.commands.sweep import _fmt
    from flexmpc_ros.studies import shipped_studies
    from flexmpc_ros.studies.points import expand
    from flexmpc_ros.studies.spec import load_study

    box = load_study(shipped_studies()["robust_box"])
    axes = {a.name: a.values for a in box.axes}
    assert axes["controller"] == ("mpc", "pid")
    for name, lo, hi in BOX:
        assert (min(axes[name]), max(axes[name])) == (lo, hi)
    assert len(expand(box)) == 2 * 3**4
    assert len(expand(load_study(shipped_studies()["robust_box_corner_tuning"]))) == 3**4
    # a heatmap sliced at a controller is titled and named by its value
    assert _fmt("mpc") == "mpc" and _fmt(1.0) == "1" and _fmt(0.7) == "0.7"


def test_corner_table_judges_each_corner_against_its_blocks_nominal_point():
    from flexmpc_ros.studies.corners import corner_table
    from flexmpc_ros.studies.spec import parse_study

    study = parse_study({"study": "t", "grid": {"controller": ["mpc"], "L1": [0.8, 1.0, 1.2],
                                                "E": [0.7, 1.3]}})
    rows = [{"controller": "mpc", "L1": 1.0, "E": 1.0, "stable": True, "settle_0p02mm_ms": 300.0}]
    settle = {(0.8, 0.7): 500.0, (0.8, 1.3): 700.0, (1.2, 0.7): None, (1.2, 1.3): 200.0}
    for (l1, e), t in settle.items():
        rows.append({"controller": "mpc", "L1": l1, "E": e, "stable": t is not None,
                     "settle_0p02mm_ms": t})
    text = corner_table(study, rows)
    assert "| controller mpc | 0.8 | 0.7 | yes | 500 | 1.67 | yes |" in text
    assert "| controller mpc | 0.8 | 1.3 | yes | 700 | 2.33 | **no** |" in text
    assert "| controller mpc | 1.2 | 0.7 | **no** | - | - | **no** |" in text
    assert "2 of 4 corners fail; worst corner L1 1.2, E 0.7: not settled" in text


def test_conditions_studies_spell_the_rigs_conditions_and_their_tunings():
    import yaml

    from flexmpc_ros.control.pid import PidConfig
    from flexmpc_ros.studies import shipped_studies
    from flexmpc_ros.studies.points import expand
    from flexmpc_ros.studies.spec import load_study

    files = shipped_studies()
    docs = {name: yaml.safe_load(files[name].read_text()) for name in (
        "robust_box_conditions", "robust_box_conditions_pid", "robust_box_conditions_box_tuning",
        "robust_box_conditions_rig_tuning")}
    for name, doc in docs.items():
        base = doc["base"]
        assert (base["command_delay_steps"], base["encoder_counts_per_turn"],
                base["noise_u10_std_m"]) == (1, 2**16, 1e-6), name
        points = expand(load_study(files[name]))
        assert len(points) == (2 if "mesh" in doc["grid"] else 1) * 3**4, name
        sc = points[0].scenario
        assert sc.plant_mesh in ((4, 4, 8), (8, 8, 16)) and sc.command_delay_steps == 1
    for tuning in ("box", "rig"):        # the same tuning as the study without the conditions
        free = yaml.safe_load(files[f"robust_box_{tuning}_tuning"].read_text())["base"]
        for group in ("mpc", "observer"):
            assert docs[f"robust_box_conditions_{tuning}_tuning"]["base"][group] == free[group]
    assert docs["robust_box_conditions_pid"]["base"]["pid"] == PidConfig.PRESETS["realtime_delay"]


def test_corner_table_and_heatmaps_take_a_mesh_axis_as_the_table_holds_it():
    from flexmpc_ros.analysis.maps import heatmap_grid
    from flexmpc_ros.commands.sweep import _fmt
    from flexmpc_ros.studies.corners import corner_table
    from flexmpc_ros.studies.spec import parse_study

    study = parse_study({"study": "t", "grid": {"mesh": [[4, 4, 8], [8, 8, 16]],
                                                "L1": [0.8, 1.0, 1.2]}})
    rows = [{"mesh": mesh, "L1": l1, "stable": True, "settle_0p02mm_ms": t}
            for mesh, times in (("4x4x8", (400.0, 300.0, 500.0)), ("8x8x16", (900.0, 300.0)))
            for l1, t in zip((0.8, 1.0, 1.2), times, strict=False)]
    text = corner_table(study, rows)
    assert "| mesh 4x4x8 | 0.8 | yes | 400 | 1.33 | yes |" in text
    assert "- mesh 4x4x8: nominal 300 ms; 0 of 2 corners fail" in text
    # the 8/8/16 block lacks its L1 1.2 corner: it is listed and counted as failing
    assert "| mesh 8x8x16 | 1.2 | - | no result | - | **no** |" in text
    assert "- mesh 8x8x16: nominal 300 ms; 2 of 2 corners fail" in text
    grid = heatmap_grid(rows, "L1", "mesh", "settle_0p02mm_ms", {"mesh": [8, 8, 16]},
                        (0.8, 1.0, 1.2), ("8x8x16",))
    assert grid.count.tolist() == [[1, 1, 0]] and grid.value[0, 0] == 900.0
    assert _fmt((4, 4, 8)) == "4x4x8"


def _scenario_of(argv):
    from flexmpc_ros.cli import build_parser
    from flexmpc_ros.commands.simulate import scenario_from_args

    args = build_parser(only=argv[0]).parse_args(argv)
    return scenario_from_args(args, args._parser)


@pytest.mark.parametrize("command", ["simulate", "run"])
def test_tuning_option_sets_the_presets_mpc_and_observer_for_simulate_and_the_graph(command):
    from flexmpc_ros.ros.launch.topology import node_parameters

    mpc_cfg, obs_cfg = preset_configs(RIG_PRESET)
    sc = _scenario_of([command, "--tuning", RIG_PRESET])
    assert (sc.mpc, sc.observer) == (mpc_cfg, obs_cfg)
    # --hp and --hc apply on top of the preset
    sc = _scenario_of([command, "--tuning", RIG_PRESET, "--hp", "155"])
    assert (sc.mpc.hp, sc.mpc.w_u10, sc.observer) == (155, mpc_cfg.w_u10, obs_cfg)
    # what the launcher hands the ROS 2 nodes
    ctrl = node_parameters(sc, "controller", "lockstep")
    obs = node_parameters(sc, "observer", "realtime")
    assert ctrl["mpc.w_u10"] == mpc_cfg.w_u10 and ctrl["mpc.hp"] == 155
    assert obs["observer.convergence_radius"] == obs_cfg.convergence_radius
    assert obs["observer.u10_noise_std_m"] == obs_cfg.u10_noise_std_m


@pytest.mark.parametrize("argv, message", [
    (["--tuning", "fast"], "--tuning must be one of nominal, box_stable, rig_stable"),
    (["--tuning", RIG_PRESET, "--controller", "pid"], "--controller is pid"),
    (["--tuning", RIG_PRESET, "--fc", "100"], "tuned for dt_s = 0.001"),
])
def test_tuning_option_refuses_an_unknown_preset_the_pid_and_another_period(argv, message,
                                                                           capsys):
    with pytest.raises(SystemExit) as exc:
        _scenario_of(["simulate", *argv])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_tuning_option_help_names_every_preset():
    from flexmpc_ros.cli import build_parser

    text = " ".join(build_parser(only="simulate")._subparsers._group_actions[0]
                    .choices["simulate"].format_help().split())
    for name in PRESETS:
        assert name in text.split("--tuning", 1)[1], name
