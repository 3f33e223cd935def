"""The plant emulator: the nonlinear ERLS model with its actuator and sensors.

One :meth:`PlantEmulator.step` is one control period: the commanded torque is saturated,
scaled by the gain error, given its noise, clamped again to the actuator limit and held while
the model is integrated over ``dt_s``. The emulator never integrates a non-finite torque or
state and never applies more than ``tau_max_nm``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np

from flexmpc_ros.model.charts import ChartSwitch, chart_map
from flexmpc_ros.model.erls import VIBRATION_OUTPUTS, ErlsModel
from flexmpc_ros.model.integrator import FrozenTangentIntegrator
from flexmpc_ros.model.kinematics import DeadPointError
from flexmpc_ros.params import ActuatorSensorConfig, PlantParams


@dataclass(frozen=True)
class ChartSwitchRecord:
    """One change of ERLS chart: when, from which to which, and the mechanism's energy [J]
    written in each (the same state, so they agree to the order of the elastic rotations)."""

    t_s: float
    source: str
    target: str
    energy_source_j: float
    energy_target_j: float


class PlantSnapshot(NamedTuple):
    """The plant's true state at one instant with what describes it: the chart's model and
    the outputs ``[q_encoder, u10_local, u9_local, u10_erls, u10_chord]`` (the layout of
    :data:`OUTPUTS`). A named tuple: a closed loop takes one every plant period."""

    x: np.ndarray
    model: ErlsModel
    chart: str
    outputs: np.ndarray


#: The entries of :attr:`PlantSnapshot.outputs` (and of the compiled step's outputs).
OUTPUTS = ("q", "u10_local", "u9_local", "u10_erls", "u10_chord")
#: Where :meth:`PlantEmulator.measure`'s entries are in :data:`OUTPUTS`.
_MEASURED_ROWS = np.array([OUTPUTS.index(name) for name in ("q",) + VIBRATION_OUTPUTS])


class PlantFault(RuntimeError):
    """The emulated mechanism left its valid range (dead point, non-finite state)."""


class PlantEmulator:
    """Nonlinear plant with actuator and sensors, stepped one control period at a time.

    Parameters
    ----------
    params : PlantParams
        The *true* plant (perturbed parameters go here; the controller never sees them).
    actuator : ActuatorSensorConfig
        Torque limit, gain error, torque and sensor noise, seed.
    q0_rad : float
        Initial crank angle (at rest, undeformed).
    n_frozen, n_sub, corrector, backend
        Integrator settings (see :mod:`flexmpc_ros.model.integrator`): frozen-coefficient
        intervals per period, Pade sub-steps per interval, predictor-corrector on/off, the
        compiled kernel or the numpy reference path.
    switch_charts : bool
        With a crank-tip ERLS (``erls_zeroed`` ``'B_y'`` or ``'B_x'``): switch between the two
        where the current one nears its singularity (:mod:`flexmpc_ros.model.charts`), so the
        crank can travel its whole range. ``False``: stay in one chart (and fault at its edge).

    Attributes
    ----------
    x : ndarray, shape ``(nstates,)``
        True state ``[u', q', u, q]`` in the current chart :attr:`chart` (for analysis only;
        controllers use :meth:`measure`).
    chart : str
        The ERLS the state is written in now (``PlantParams.erls_zeroed`` at the start).
    model : ErlsModel
        The model of the current chart.
    n_chart_switches : int
    last_chart_switch : ChartSwitchRecord or None
    t_s : float
        Simulated time [s].
    last_tau_applied_nm : float
    n_invalid_commands : int
        Non-finite commands seen (each replaced by zero torque).
    """

    #: what :meth:`measure` returns: the encoder angle and the two vibration outputs
    output_names = ("q",) + VIBRATION_OUTPUTS

    def __init__(
        self,
        params: PlantParams | None = None,
        actuator: ActuatorSensorConfig | None = None,
        q0_rad: float = 0.0,
        n_frozen: int = 1,
        n_sub: int = 4,
        corrector: bool = True,
        backend: str = "compiled",
        switch_charts: bool = True,
    ):
        self.params = params or PlantParams()
        self.actuator = actuator or ActuatorSensorConfig()
        self._home = self.params.erls_zeroed
        charts = [self._home]
        self._switch = None
        if switch_charts and self._home in ("B_y", "B_x"):
            charts = ["B_y", "B_x"]
            self._switch = ChartSwitch()
        self.models = {c: ErlsModel(replace(self.params, erls_zeroed=c)) for c in charts}
        self.integrators = {
            c: FrozenTangentIntegrator(m, n_frozen=n_frozen, n_sub=n_sub, corrector=corrector,
                                       backend=backend)
            for c, m in self.models.items()
        }
        self.chart = self._home
        self.nstates = self.model.nstates
        self.q0_rad = float(q0_rad)
        self.reset()

    def reset(self, x0: np.ndarray | None = None, q0_rad: float | None = None) -> None:
        """Back to rest at ``q0_rad`` (or to the state ``x0``), time zero, noise re-seeded."""
        q0 = self.q0_rad if q0_rad is None else float(q0_rad)
        if x0 is None:
            x0 = np.zeros(self.nstates)
            x0[-1] = q0
        x0 = np.array(x0, dtype=float)
        if x0.shape != (self.nstates,):
            raise ValueError(f"x0 must have shape ({self.nstates},), got {x0.shape}")
        if not np.all(np.isfinite(x0)):
            raise ValueError("x0 has non-finite entries")
        self.chart = self._home
        if self._switch is not None and not np.any(x0[:-1]):   # at rest the charts share q
            self.chart = self._switch.target(self._home, float(x0[-1]))
        try:
            self.model.angles(x0[-1])
        except DeadPointError as exc:
            raise ValueError(f"invalid initial crank angle: {exc}") from exc
        self.x = x0
        self.t_s = 0.0
        for integ in self.integrators.values():
            integ.reset()
        self.n_chart_switches = 0
        self.last_chart_switch: ChartSwitchRecord | None = None
        seeds = np.random.SeedSequence(self.actuator.seed).spawn(2)
        self._rng_torque = np.random.default_rng(seeds[0])
        self._rng_sensor = np.random.default_rng(seeds[1])
        self.last_tau_applied_nm = 0.0
        self.n_invalid_commands = 0
        self.n_saturated = 0
        self._set_true_outputs(self._outputs_of(self.x))
        self._y = self._noisy(self._y_true)

    @property
    def model(self) -> ErlsModel:
        return self.models[self.chart]

    @property
    def integrator(self) -> FrozenTangentIntegrator:
        return self.integrators[self.chart]

    def _outputs_of(self, x: np.ndarray, model: ErlsModel | None = None) -> np.ndarray:
        """``[q_encoder, u10_local, u9_local, u10_erls, u10_chord]`` at ``x`` (numpy path),
        ``x`` in the chart of ``model`` (default: the current one)."""
        model = model or self.model
        q, erls, chord = model.outputs(x)
        u9l, u10l = model.midspan_local(x)
        return np.array([q, u10l, u9l, erls, chord])

    def _set_true_outputs(self, y5: np.ndarray) -> None:
        self._y_all = y5                  # the layout of the compiled step's outputs
        self._y_true = y5.take(_MEASURED_ROWS)
        self._y_true_of = self.x          # the state they belong to

    def _noisy(self, y: np.ndarray) -> np.ndarray:
        """``y`` plus the sensor noise (the noise stream advances only while a std is set), with
        q quantized to the encoder's counts if a resolution is set."""
        a = self.actuator
        if a.noise_q_std_rad != 0.0 or a.noise_u10_std_m != 0.0:
            noise = self._rng_sensor.standard_normal(3)
            y = y + noise * np.array([a.noise_q_std_rad, a.noise_u10_std_m, a.noise_u10_std_m])
        if a.encoder_counts_per_turn:
            # an incremental encoder reports whole counts: q to the nearest 2 pi / counts
            y = y.copy()
            step = 2.0 * math.pi / a.encoder_counts_per_turn
            y[0] = round(y[0] / step) * step
        return y

    def applied_torque(self, tau_cmd_nm: float) -> float:
        """The torque the actuator applies for a command (advances the torque-noise stream)."""
        a = self.actuator
        if not math.isfinite(tau_cmd_nm):
            self.n_invalid_commands += 1
            tau_cmd_nm = 0.0
        lim = a.tau_max_nm
        tau = min(max(tau_cmd_nm, -lim), lim)
        tau = a.torque_gain * tau
        if a.torque_noise_std_nm > 0:
            tau += a.torque_noise_std_nm * self._rng_torque.standard_normal()
        clamped = min(max(tau, -lim), lim)
        if clamped != tau or abs(tau_cmd_nm) > lim:
            self.n_saturated += 1
        return clamped

    def measure(self) -> np.ndarray:
        """Measured ``[q, u10_erls, u10_chord]`` now (with sensor noise), shape ``(3,)``."""
        return self._y.copy()

    def true_outputs(self) -> np.ndarray:
        """Noise-free ``[q, u10_erls, u10_chord]`` at the current time.

        The values the last step computed with the state (the compiled kernel's own, so that
        a noise-free measurement equals them exactly); recomputed if ``x`` was replaced.
        """
        if self._y_true_of is not self.x:
            self._set_true_outputs(self._outputs_of(self.x))
        return self._y_true.copy()

    def midspan_local(self) -> tuple[float, float]:
        """``(u9_local, u10_local)`` of the true state now (see ``ErlsModel.midspan_local``)."""
        if self._y_true_of is not self.x:
            self._set_true_outputs(self._outputs_of(self.x))
        return float(self._y_all[2]), float(self._y_all[1])

    def step(self, tau_cmd_nm: float, dt_s: float) -> np.ndarray:
        """Apply ``tau_cmd_nm`` for ``dt_s`` seconds; return the new measurement.

        Raises
        ------
        ValueError
            If ``dt_s`` is not a positive finite number.
        PlantFault
            If the mechanism reaches a dead point or the state becomes non-finite; the state
            is left at its last valid value.
        """
        if not (math.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"dt_s must be a positive number, got {dt_s!r}")
        tau = self.applied_torque(float(tau_cmd_nm))
        integ = self.integrator
        chart, model = self.chart, self.model
        try:
            x_new = integ.step(self.x, tau, dt_s)
            y = integ.last_outputs      # the compiled step checked the range and has them
            if y is None:
                model.angles(x_new[-1])
                y = self._outputs_of(x_new, model)
            x_src = x_new
            if self._switch is not None:
                chart = self._switch.target(chart, x_new[-1])
            if chart != self.chart:
                x_new, acc = self._in_chart(chart, x_new, self.x, dt_s)
                model = self.models[chart]
                y = self._outputs_of(x_new, model)
        except (DeadPointError, FloatingPointError, np.linalg.LinAlgError) as exc:
            raise PlantFault(f"plant left its valid range at t = {self.t_s:.4f} s: {exc}") from exc
        if chart != self.chart:
            src = self.model
            self.last_chart_switch = ChartSwitchRecord(
                self.t_s + dt_s, self.chart, chart,
                src.kinetic_energy(x_src) + src.elastic_energy(x_src),
                model.kinetic_energy(x_new) + model.elastic_energy(x_new))
            self.chart = chart
            self.integrator.set_history(acc)
            self.n_chart_switches += 1
        self.x = x_new
        self.t_s += dt_s
        self.last_tau_applied_nm = tau
        self._set_true_outputs(y)
        self._y = self._noisy(self._y_true)
        return self._y.copy()

    def _in_chart(self, target: str, x_end: np.ndarray, x_start: np.ndarray, dt_s: float):
        """The period's end state written in chart ``target``, and the new integrator's
        history there (the mean acceleration of the period: the change of the mapped
        velocities)."""
        src, dst = self.model, self.models[target]
        x_new = chart_map(src, dst, x_end)
        v_prev = chart_map(src, dst, x_start)[:dst.ndof]
        return x_new, (x_new[:dst.ndof] - v_prev) / dt_s

    def snapshot(self) -> PlantSnapshot:
        """The true state now, with its chart and outputs (for records and analysis)."""
        if self._y_true_of is not self.x:
            self._set_true_outputs(self._outputs_of(self.x))
        return PlantSnapshot(self.x, self.model, self.chart, self._y_all)

    def plant_state_names(self) -> tuple[str, ...]:
        """Names of the generalized coordinates: ``q`` then the elastic ones."""
        return ("q",) + self.model.mesh.names

    def positions_velocities(self) -> tuple[np.ndarray, np.ndarray]:
        """``[q, u...]`` and ``[q', u'...]`` of the true state."""
        du, dq, u, q = self.model.split(self.x)
        return np.concatenate([[q], u]), np.concatenate([[dq], du])
