"""Open-loop studies of the model (paper, Section 4.1): facts and the impulse response."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flexmpc_ros.model.erls import ErlsModel
from flexmpc_ros.model.integrator import FrozenTangentIntegrator
from flexmpc_ros.params import PlantParams


def model_facts(params: PlantParams, q0_rad: float = 0.0) -> dict:
    """DOF counts, reflected inertia and natural frequencies of the linearization at ``q0``."""
    m = ErlsModel(params)
    free = m.natural_frequencies(q0_rad)
    locked = m.natural_frequencies(q0_rad, locked=True)
    ang = m.angles(q0_rad)
    return {
        "q0_rad": q0_rad,
        "n_elastic": m.n_elastic,
        "n_rigid": 1,
        "n_states": m.nstates,
        "elastic_names": list(m.mesh.names),
        "erls_zeroed": params.erls_zeroed,
        "zeroed_coordinate": m.mesh.zeroed_name,
        "inertia_kgm2": m.reflected_inertia(q0_rad),
        "frequencies_hz": [float(f) for f in free[1:]],
        "rigid_mode_hz": float(free[0]),
        "frequencies_locked_hz": [float(f) for f in locked],
        "damping_ratios": [
            float(0.5 * (params.alpha / (2 * np.pi * f) + params.beta * 2 * np.pi * f))
            for f in free[1:]
        ],
        "link_angles_rad": list(ang.th),
        "mesh": [params.n_el_crank, params.n_el_coupler, params.n_el_follower],
    }


@dataclass
class ImpulseResult:
    t_s: np.ndarray
    tau_nm: np.ndarray
    q_nonlinear: np.ndarray
    q_linear: np.ndarray
    u10_nonlinear: np.ndarray
    u10_linear: np.ndarray
    x_nonlinear: np.ndarray

    def errors(self) -> dict:
        """Error figures (paper, Figs. 4 and 6).

        ``q_err_pct``: ``|q_nl - q_lin|`` relative to the largest angle travelled so far,
        ``max_{s <= t} |q_nl(s) - q0|``, in %; reported as its maximum while the crank is
        within 40 deg of q0, from 10 ms on (the hub angle first swings back and forth with the
        crank's wind-up, so the instantaneous travel passes through zero). ``u10`` errors are
        absolute and relative to the peak of ``|u10|``.
        """
        q0 = self.q_nonlinear[0]
        travel = np.maximum.accumulate(np.abs(self.q_nonlinear - q0))
        dq = np.abs(self.q_nonlinear - self.q_linear)
        du = np.abs(self.u10_nonlinear - self.u10_linear)
        peak_u = float(np.max(np.abs(self.u10_nonlinear)))
        within = (travel <= np.deg2rad(40.0)) & (self.t_s >= 0.01) & (travel > 0)
        rel = np.where(travel > 0, dq / np.where(travel > 0, travel, 1.0), 0.0) * 100
        deg40 = float(np.max(rel[within])) if np.any(within) else None
        # the error against the angle travelled, binned per 5 deg (paper Fig. 4c / 6c)
        bins = []
        for lo in range(0, 90, 5):
            sel = (travel >= np.deg2rad(lo)) & (travel < np.deg2rad(lo + 5)) & (self.t_s >= 0.01)
            if np.any(sel):
                bins.append({
                    "from_deg": lo, "to_deg": lo + 5,
                    "q_err_pct_max": float(np.max(rel[sel])),
                    "u10_err_pct_of_peak_max": float(np.max(du[sel]) / peak_u * 100),
                })
        return {
            "q_err_max_rad": float(np.max(dq)),
            "q_err_pct_max_within_40deg": deg40,
            "q_err_pct_final": float(rel[-1]),
            "q_travel_final_deg": float(np.rad2deg(travel[-1])),
            "q_travel_max_deg": float(np.rad2deg(np.max(travel))),
            "u10_peak_mm": peak_u * 1e3,
            "u10_err_max_mm": float(np.max(du) * 1e3),
            "u10_err_pct_of_peak": float(np.max(du) / peak_u * 100),
            "by_travel": bins,
        }


def impulse_response(
    params: PlantParams,
    torque_nm: float = 5.0,
    width_s: float = 3e-3,
    duration_s: float = 2.0,
    q0_rad: float = 0.0,
    dt_s: float = 1e-3,
    n_sub: int = 4,
) -> ImpulseResult:
    """Torque pulse on the crank from rest at ``q0``: nonlinear model vs its linearization.

    The nonlinear model is integrated by the emulator's integrator (``n_sub`` Pade sub-steps per
    ``dt_s``); the linear model by its exact zero-order-hold discretization at ``dt_s`` (the
    pulse is piecewise constant on that grid, so the linear response is exact at the samples).
    """
    n_pulse = int(round(width_s / dt_s))
    if n_pulse < 1 or abs(n_pulse * dt_s - width_s) > 1e-9:
        raise ValueError(f"width_s must be a positive multiple of dt_s = {dt_s}, got {width_s}")
    N = int(round(duration_s / dt_s))
    if N < 1:
        raise ValueError(f"duration_s must be at least dt_s, got {duration_s}")
    model = ErlsModel(params)
    lin = model.linearize(q0_rad).discretize(dt_s)
    tau = np.zeros(N + 1)
    tau[:n_pulse] = torque_nm
    integ = FrozenTangentIntegrator(model, n_sub=n_sub)  # corrector on (the emulator default)
    x = np.zeros(model.nstates)
    x[-1] = q0_rad
    xl = np.zeros(model.nstates)          # deviation from the rest point
    X = np.empty((N + 1, model.nstates))
    Y = np.empty((N + 1, 2))
    Yl = np.empty((N + 1, 2))
    X[0] = x
    Y[0] = model.outputs(x)[:2]            # [q_encoder, u10_erls]
    Yl[0] = lin.C @ xl + np.array([q0_rad, 0.0])
    for k in range(N):
        x = integ.step(x, tau[k], dt_s)
        xl = lin.A @ xl + lin.B[:, 0] * tau[k]
        X[k + 1] = x
        Y[k + 1] = model.outputs(x)[:2]
        Yl[k + 1] = lin.C @ xl + np.array([q0_rad, 0.0])
    t = np.arange(N + 1) * dt_s
    return ImpulseResult(t, tau, Y[:, 0], Yl[:, 0], Y[:, 1], Yl[:, 1], X)
