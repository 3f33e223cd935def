"""The compiled plant kernel against the numpy reference path of the same integrator."""
import math

import numpy as np
import pytest

from flexmpc_ros.model import kernel
from flexmpc_ros.model.erls import ErlsModel
from flexmpc_ros.model.integrator import FrozenTangentIntegrator
from flexmpc_ros.model.plant import PlantEmulator, PlantFault
from flexmpc_ros.params import PlantParams

DT_S = 1e-3
#: the two paths compute the same equations in another order of floating-point operations;
#: over 2 s the state differs by ~1e-13 of its largest entry
REL = 1e-12


def _pd_torque(x, model, q_ref=0.5):
    """A crank PD law within the torque limit: swings the mechanism both ways and settles."""
    return float(np.clip(-3.0 * (x[-1] - q_ref) - 0.3 * x[model.ndof - 1], -5.0, 5.0))


def _run_both(params, n_steps, **integrator_kw):
    model = ErlsModel(params)
    comp = FrozenTangentIntegrator(model, backend="compiled", **integrator_kw)
    ref = FrozenTangentIntegrator(model, backend="numpy", **integrator_kw)
    xc = np.zeros(model.nstates)
    xr = xc.copy()
    XC, XR, YC = [], [], []
    for k in range(n_steps):
        tau = 5.0 if k < 3 else _pd_torque(xr, model)
        xc = comp.step(xc, tau, DT_S)
        xr = ref.step(xr, tau, DT_S)
        assert ref.last_outputs is None
        XC.append(xc)
        XR.append(xr)
        YC.append(comp.last_outputs)
    return model, np.array(XC), np.array(XR), np.array(YC)


@pytest.mark.parametrize("kw", [{}, {"corrector": False}, {"n_sub": 3}, {"n_frozen": 2}],
                         ids=["default", "no-corrector", "odd-substeps", "two-intervals"])
def test_compiled_step_equals_numpy_over_2_s(kw):
    n = 2000 if not kw else 400
    model, XC, XR, YC = _run_both(PlantParams(), n, **kw)
    scale = np.max(np.abs(XR))
    assert np.max(np.abs(XC - XR)) <= REL * scale
    # the crank really moved: a run at rest would prove nothing
    assert np.ptp(XR[:, -1]) > 0.3
    # the outputs the kernel returns are the model's outputs of the state it returns
    # ([q_encoder, u10_local, u9_local, u10_erls, u10_chord])
    Y = np.array([model.outputs(x) for x in XC])
    L = np.array([model.midspan_local(x)[::-1] for x in XC])
    expected = np.column_stack([Y[:, 0], L, Y[:, 1:]])
    np.testing.assert_allclose(YC[:, 0], Y[:, 0], rtol=0, atol=1e-14)
    for j in range(1, 5):
        np.testing.assert_allclose(YC[:, j], expected[:, j], rtol=0,
                                   atol=1e-12 * np.max(np.abs(expected[:, j])))


@pytest.mark.parametrize("params", [PlantParams(n_el_crank=2, n_el_coupler=2, n_el_follower=4),
                                    PlantParams(erls_zeroed="A_rotation", J_m=1e-3)],
                         ids=["refined-mesh", "hub-erls"])
def test_compiled_step_equals_numpy_on_other_models(params):
    """Finer meshes (stiffer modes) and the hub ERLS amplify roundoff more: over 0.2 s the
    two paths differ by up to ~2e-12 of the state's largest entry; a wrong term would show
    orders of magnitude above."""
    _, XC, XR, _ = _run_both(params, 200)
    assert np.max(np.abs(XC - XR)) <= 10 * REL * np.max(np.abs(XR))


def test_plant_emulator_uses_the_compiled_step_by_default():
    plant = PlantEmulator()
    assert plant.integrator.backend == "compiled"
    plant.step(1.0, DT_S)
    assert plant.integrator.last_outputs is not None
    u9, u10 = plant.midspan_local()
    assert (u9, u10) == pytest.approx(plant.model.midspan_local(plant.x), rel=1e-12, abs=1e-18)
    assert u10 == plant.integrator.last_outputs[1]
    assert plant.true_outputs()[1] == plant.integrator.last_outputs[3]      # u10_erls
    assert kernel.warm_up() >= 0.0            # compiled once, when the emulator was built


def test_out_of_range_falls_back_to_the_numpy_error():
    """Driven past the range, the compiled plant raises the numpy path's own fault."""
    plant = PlantEmulator()
    with pytest.raises(PlantFault, match="valid range"):
        for _ in range(3000):
            plant.step(5.0, DT_S)
    # the state is the last valid one, finite
    assert np.all(np.isfinite(plant.x))
    assert abs(math.cos(plant.x[-1])) >= 0.26 - 0.05


def test_non_finite_state_is_refused_by_the_compiled_path_too():
    model = ErlsModel()
    x = np.zeros(model.nstates)
    x[model.ndof] = np.nan
    with pytest.raises((FloatingPointError, ValueError)):
        FrozenTangentIntegrator(model, backend="compiled").step(x, 0.0, DT_S)


@pytest.mark.parametrize("params", [PlantParams(), PlantParams(erls_zeroed="A_rotation"),
                                    PlantParams(n_el_crank=2, n_el_coupler=2, n_el_follower=4)],
                         ids=["default", "hub-erls", "refined-mesh"])
def test_compiled_f_equals_the_model_f(params):
    """The compiled right-hand side the benchmark's reference integrates is ErlsModel.f."""
    from flexmpc_ros.model.integrator import pade_poles

    model = ErlsModel(params)
    kern = kernel.CompiledStep(model, *pade_poles(3, 4))
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = rng.standard_normal(model.nstates) * 1e-4
        x[-1] = rng.uniform(-1.0, 1.0)
        x[model.ndof - 1] = rng.uniform(-3.0, 3.0)
        tau = rng.uniform(-5.0, 5.0)
        want = model.f(x, tau)
        np.testing.assert_allclose(kern.f(x, tau), want, rtol=0,
                                   atol=1e-12 * np.max(np.abs(want)))
    x = np.zeros(model.nstates)
    x[-1] = 3.0                                    # beyond the dead point
    with pytest.raises(ValueError):
        kern.f(x, 0.0)


def test_bad_backend_is_refused():
    with pytest.raises(ValueError, match="backend"):
        FrozenTangentIntegrator(ErlsModel(), backend="fortran")
