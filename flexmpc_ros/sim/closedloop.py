r"""The in-process closed loop: plant, observer and controller stepped as in the block diagram.

The same objects run inside the ROS 2 nodes (:func:`build_blocks`), stepped by the same
control steps (:mod:`flexmpc_ros.sim.loop`). One control period k (length
``Ts = ticks_per_control * plant_dt_s``)::

    y_k      = plant.measure()                      # [q, u10_erls, u10_chord] at t_k
    xhat     = observer.step(y_k[[0, v]], u_{k-1})  # MPC only; v: the vibration output used
    u_k      = mpc.step(xhat, r).tau_nm  or  pid.step(r, y_k[0], Ts)
    plant.step(u_k, plant_dt_s)  x ticks_per_control   (zero-order hold)

The plant is always integrated in 1 ms periods (so a 100 Hz controller holds its torque over ten
plant periods) and its true state is logged every plant period.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace

import numpy as np

from flexmpc_ros.config import preset
from flexmpc_ros.control.mpc import CLOSED_FORM_STATUS, MpcConfig, MpcController
from flexmpc_ros.control.observer import KalmanObserver, ObserverConfig
from flexmpc_ros.control.pid import PidConfig, PidController
from flexmpc_ros.model.erls import VIBRATION_OUTPUTS, ErlsModel
from flexmpc_ros.model.plant import PlantEmulator
from flexmpc_ros.params import PERTURBABLE, ActuatorSensorConfig, PlantParams
from flexmpc_ros.sim.loop import MpcStep, ObserverStep, PidStep
from flexmpc_ros.sim.metrics import chord_metrics, compute_metrics

CONTROLLERS = ("mpc", "pid", "none")
#: Plant integration period [s]; controllers run at a multiple of it.
PLANT_DT_S = 1e-3


def default_mpc_config(dt_s: float = 1e-3) -> MpcConfig:
    """The MPC tuning for scenario S0 at control period ``dt_s``: the preset ``"s0_100hz"``
    for periods of 5 ms or more, else ``"s0_1khz"`` (:attr:`MpcConfig.PRESETS`)."""
    return preset(MpcConfig, "s0_100hz" if dt_s >= 5e-3 else "s0_1khz")


def default_observer_config(dt_s: float = 1e-3) -> ObserverConfig:
    """Observer tuning for the closed loop: the preset ``"closed_loop"``, the plain
    steady-state Kalman filter (:attr:`ObserverConfig.PRESETS`)."""
    return preset(ObserverConfig, "closed_loop")


def default_pid_config() -> PidConfig:
    """PID tuned, as in the paper, to move the crank about as fast as the MPC (the defaults)."""
    return PidConfig()


def realtime_pid_config() -> PidConfig:
    """PID for a loop with one period of transport delay (the realtime ROS 2 graph): the
    preset ``"realtime_delay"`` (:attr:`PidConfig.PRESETS`)."""
    return preset(PidConfig, "realtime_delay")


@dataclass(frozen=True)
class Scenario:
    """One closed-loop experiment; defaults are the benchmark's scenario S0."""

    controller: str = "mpc"
    step_rad: float = 0.5
    duration_s: float = 4.0
    control_dt_s: float = 1e-3
    q0_rad: float = 0.0
    perturb: tuple[tuple[str, float], ...] = ()
    torque_noise_std_nm: float = 0.0
    noise_q_std_rad: float = 0.0
    noise_u10_std_m: float = 0.0
    #: Encoder resolution of the measured q (0: not quantized); see ActuatorSensorConfig.
    encoder_counts_per_turn: int = 0
    #: Periods between a measurement and the period its command is applied in (0 or 1). With 1
    #: the loop runs as the realtime graph does: the plant holds the previous command through
    #: the period in which the new one is computed, the observer predicts with the command in
    #: force, and the MPC is told (``delay_steps = 1``).
    command_delay_steps: int = 0
    tau_max_nm: float = 5.0
    seed: int = 0
    model: PlantParams = field(default_factory=PlantParams)
    mpc: MpcConfig | None = None
    observer: ObserverConfig | None = None
    pid: PidConfig | None = None
    observer_x0_scale: float | None = None
    #: the vibration output the observer and the MPC use (spec model.md Section 3a)
    vibration_output: str = "u10_erls"
    #: Finite elements per link of the true plant (crank, coupler, follower); None: the
    #: model's mesh. The controller always knows ``model``'s mesh, so a finer plant mesh adds
    #: the unmodelled higher modes.
    plant_mesh: tuple[int, int, int] | None = None

    def __post_init__(self):
        if self.controller not in CONTROLLERS:
            raise ValueError(f"controller must be one of {CONTROLLERS}, got {self.controller!r}")
        if self.vibration_output not in VIBRATION_OUTPUTS:
            raise ValueError(f"vibration_output must be one of {VIBRATION_OUTPUTS}, "
                             f"got {self.vibration_output!r}")
        ticks = self.control_dt_s / PLANT_DT_S
        if not (self.control_dt_s > 0 and abs(ticks - round(ticks)) < 1e-9 and round(ticks) >= 1):
            raise ValueError(
                f"control_dt_s must be a positive multiple of {PLANT_DT_S} s, "
                f"got {self.control_dt_s}"
            )
        if not (self.duration_s > 0):
            raise ValueError(f"duration_s must be positive, got {self.duration_s}")
        if self.command_delay_steps not in (0, 1):
            raise ValueError(f"command_delay_steps must be 0 or 1, got "
                             f"{self.command_delay_steps!r}")
        for name, factor in self.perturb:
            if name not in PERTURBABLE + ("torque_gain",):
                raise ValueError(
                    f"cannot perturb {name!r}; choose from {PERTURBABLE + ('torque_gain',)}"
                )
            if not factor > 0:
                raise ValueError(f"perturbation factor for {name} must be positive, got {factor}")
        if self.plant_mesh is not None:
            self.plant_params()  # PlantParams validates the element counts

    @property
    def measured_index(self) -> int:
        """Index of :attr:`vibration_output` in the plant's measurement ``[q, u10_erls,
        u10_chord]``."""
        return 1 + VIBRATION_OUTPUTS.index(self.vibration_output)

    @property
    def ticks_per_control(self) -> int:
        return int(round(self.control_dt_s / PLANT_DT_S))

    @property
    def n_plant_steps(self) -> int:
        return int(round(self.duration_s / PLANT_DT_S))

    @property
    def q_ref_rad(self) -> float:
        return self.q0_rad + self.step_rad

    def plant_params(self) -> PlantParams:
        """The true plant: the nominal model with the perturbations applied."""
        factors = {k: v for k, v in self.perturb if k != "torque_gain"}
        params = self.model.scaled(**factors) if factors else self.model
        if self.plant_mesh is not None:
            if len(self.plant_mesh) != 3:
                raise ValueError(f"plant_mesh must be (crank, coupler, follower) element counts, "
                                 f"got {self.plant_mesh!r}")
            crank, coupler, follower = (int(n) for n in self.plant_mesh)
            params = replace(params, n_el_crank=crank, n_el_coupler=coupler,
                             n_el_follower=follower)
        return params

    def actuator(self) -> ActuatorSensorConfig:
        gain = dict(self.perturb).get("torque_gain", 1.0)
        return ActuatorSensorConfig(
            tau_max_nm=self.tau_max_nm, torque_gain=gain,
            torque_noise_std_nm=self.torque_noise_std_nm, noise_q_std_rad=self.noise_q_std_rad,
            noise_u10_std_m=self.noise_u10_std_m,
            encoder_counts_per_turn=self.encoder_counts_per_turn, seed=self.seed,
        )

    def mpc_config(self) -> MpcConfig:
        cfg = self.mpc or default_mpc_config(self.control_dt_s)
        if cfg.tau_max_nm > self.tau_max_nm:
            cfg = replace(cfg, tau_max_nm=self.tau_max_nm)
        if cfg.u10_output != self.vibration_output:
            cfg = replace(cfg, u10_output=self.vibration_output)
        if self.command_delay_steps and cfg.delay_steps != self.command_delay_steps:
            cfg = replace(cfg, delay_steps=self.command_delay_steps)
        return cfg

    def observer_config(self) -> ObserverConfig:
        return self.observer or default_observer_config(self.control_dt_s)

    def pid_config(self) -> PidConfig:
        cfg = self.pid or default_pid_config()
        lim = self.tau_max_nm
        if cfg.u_max_nm > lim or cfg.u_min_nm < -lim:
            cfg = replace(cfg, u_min_nm=max(cfg.u_min_nm, -lim), u_max_nm=min(cfg.u_max_nm, lim))
        return cfg

    def describe(self) -> dict:
        """Flat, JSON-friendly description (recorded as the run's metadata)."""
        d = {
            "controller": self.controller,
            "step_rad": self.step_rad,
            "q0_rad": self.q0_rad,
            "duration_s": self.duration_s,
            "dt_s": self.control_dt_s,
            "fc_hz": round(1.0 / self.control_dt_s, 6),
            "t_step_s": 0.0,
            "perturb": dict(self.perturb),
            "torque_noise_std_nm": self.torque_noise_std_nm,
            "seed": self.seed,
            "tau_max_nm": self.tau_max_nm,
            "vibration_output": self.vibration_output,
        }
        if self.plant_mesh is not None:
            d["plant_mesh"] = list(self.plant_mesh)
        if self.encoder_counts_per_turn:
            d["encoder_counts_per_turn"] = self.encoder_counts_per_turn
        if self.command_delay_steps:
            d["command_delay_steps"] = self.command_delay_steps
        if self.controller == "mpc":
            m = self.mpc_config()
            d.update(hp=m.hp, hc=m.hc, mpc=asdict(m), observer=asdict(self.observer_config()))
        elif self.controller == "pid":
            d.update(pid=asdict(self.pid_config()))
        return d


@dataclass
class Blocks:
    """The objects of one closed loop (shared by the in-process loop and the ROS nodes)."""

    scenario: Scenario
    plant: PlantEmulator
    model_sys: object | None = None      # the controller's discrete LinearSystem
    observer: KalmanObserver | None = None
    mpc: MpcController | None = None
    pid: PidController | None = None


def controller_model(scenario: Scenario):
    """The nominal model the controller knows: linearized at q0, ZOH at the control period."""
    return ErlsModel(scenario.model).linearize(
        scenario.q0_rad, scenario.vibration_output).discretize(scenario.control_dt_s)


def build_blocks(scenario: Scenario, with_plant: bool = True) -> Blocks:
    """Create plant, observer and controller for ``scenario``."""
    plant = PlantEmulator(scenario.plant_params(), scenario.actuator(), scenario.q0_rad) \
        if with_plant else None
    blocks = Blocks(scenario, plant)
    if scenario.controller == "mpc":
        sys = controller_model(scenario)
        obs = KalmanObserver(sys, scenario.observer_config())
        x0 = np.zeros(obs.augmented.nstates)
        x0[sys.state_index("q")] = scenario.q0_rad
        obs.reset(x0)
        blocks.model_sys = sys
        blocks.observer = obs
        blocks.mpc = MpcController(obs.augmented, scenario.mpc_config())
    elif scenario.controller == "pid":
        blocks.pid = PidController(scenario.pid_config())
    return blocks


@dataclass
class SimResult:
    """Logged signals of one run (every plant period unless noted) and its metrics."""

    scenario: Scenario
    t_s: np.ndarray            # (N+1,) plant time
    q_rad: np.ndarray          # true crank angle at the motor (encoder, noise free)
    u10_erls_m: np.ndarray     # true mid-span deflection, the paper's quantity
    u10_chord_m: np.ndarray    # true mid-span deflection from the follower's chord
    tau_nm: np.ndarray         # (N+1,) torque applied over [t_k, t_k+1) (last entry repeats)
    x: np.ndarray              # (N+1, nstates) true state, in the chart of ``charts[k]``
    t_ctrl_s: np.ndarray       # (K,) control instants
    y_meas: np.ndarray         # (K, 3) measurements [q, u10_erls, u10_chord]
    tau_cmd_nm: np.ndarray     # (K,) commands
    x_hat: np.ndarray | None   # (K, n_aug) observer estimates (MPC)
    qp_status: list = field(default_factory=list)
    qp_iterations: np.ndarray | None = None
    qp_solve_time_s: np.ndarray | None = None
    n_fallbacks: int = 0
    fault: str | None = None
    metrics: dict = field(default_factory=dict)
    outputs: np.ndarray | None = None   # (N+1, 5) PlantSnapshot.outputs of every sample
    charts: list = field(default_factory=list)   # the ERLS chart of each sample

    def qp_statistics(self) -> dict | None:
        """The QP's figures over every control period: iteration median and maximum,
        solve-time median and p99 [us], fallbacks, and the fractions of periods solved and
        solved in closed form; None without an MPC period."""
        its = self.qp_iterations
        if its is None or not len(its):
            return None
        n = len(self.qp_status)
        return {
            "iterations_median": float(np.median(its)),
            "iterations_max": int(np.max(its)),
            "solve_time_median_us": float(np.median(self.qp_solve_time_s) * 1e6),
            "solve_time_p99_us": float(np.percentile(self.qp_solve_time_s, 99) * 1e6),
            "fallbacks": int(self.n_fallbacks),
            "solved_fraction": sum("solved" in str(s).lower() for s in self.qp_status) / n,
            "closed_form_fraction": self.qp_status.count(CLOSED_FORM_STATUS) / n,
        }

    def summary(self) -> dict:
        out = dict(self.metrics)
        out.update(self.scenario.describe())
        out.pop("mpc", None)
        out.pop("observer", None)
        out.pop("pid", None)
        qp = self.qp_statistics()
        if qp is not None:
            for k in ("iterations_median", "solve_time_median_us", "fallbacks"):
                out[f"qp_{k}"] = qp[k]
        out["fault"] = self.fault
        return out


class ControlLoop:
    """One controller period at a time in process: the control steps of :mod:`.loop`.

    The observer predicts with the command of the previous period (no input delay) and the
    controller answers every measurement (lockstep rules), the same steps the ROS 2 nodes run.
    """

    def __init__(self, blocks: Blocks):
        self.blocks = blocks
        sc = blocks.scenario
        self.u_prev = 0.0
        self.last_mpc = None
        self.last_x_hat = None            # the observer's estimate of the last period (MPC)
        self._rows = [0, sc.measured_index]
        self._k = 0                       # the period, as the stamp of its measurement
        self.observer_step = ObserverStep(
            blocks.observer, input_delay_steps=sc.command_delay_steps) if blocks.observer else None
        if sc.controller == "mpc":
            self.controller_step = MpcStep(blocks.mpc)
        elif sc.controller == "pid":
            self.controller_step = PidStep(blocks.pid, sc.control_dt_s)
        else:
            self.controller_step = None

    def command(self, y: np.ndarray, q_ref: float) -> float:
        """The torque answering the plant's measurement ``y = [q, u10_erls, u10_chord]``
        (updates the observer with ``q`` and the scenario's vibration output)."""
        k = self._k
        self._k += 1
        step = self.controller_step
        if isinstance(step, MpcStep):
            est = self.observer_step.step(k, y[self._rows])
            self.last_x_hat = est.x_hat
            cmd = step.answer(k, est.x_hat, q_ref, math.nan, k)
            self.last_mpc = cmd.mpc
            self.observer_step.note_command(k, cmd.tau_nm)
            u = cmd.tau_nm
        elif step is not None:
            u = step.answer(k, float(y[0]), q_ref, k).tau_nm
        else:
            u = 0.0
        self.u_prev = u
        return u


def _padded(values: list, n: int, width: int | None = None, fill: float = 0.0) -> np.ndarray:
    """``values`` as an array of ``n`` rows (of ``width`` entries), ``fill`` after its end."""
    out = np.full(n if width is None else (n, width), fill)
    if values:
        out[: len(values)] = values
    return out


def simulate(scenario: Scenario, recorder=None) -> SimResult:
    """Run ``scenario`` in process; optionally write every topic to ``recorder``.

    ``recorder`` is a :class:`flexmpc_ros.recording.simrec.SimRecorder` (anything with its
    ``start``/``control``/``plant``/``finish`` methods); the math never imports it.
    """
    from flexmpc_ros.model.plant import PlantFault

    blocks = build_blocks(scenario)
    plant = blocks.plant
    loop = ControlLoop(blocks)
    N = scenario.n_plant_steps
    kc = scenario.ticks_per_control
    K = (N + kc - 1) // kc
    q_ref = scenario.q_ref_rad
    # The logs are lists of the values themselves (each step's state and outputs are new
    # arrays, never changed afterwards), made arrays once at the end: cheaper per period than
    # writing rows of preallocated arrays.
    snap = plant.snapshot()
    x_log, out_log, charts, tau_log = [snap.x], [snap.outputs], [snap.chart], []
    t_ctrl, y_meas, cmds, xh, its, solve_t, status = [], [], [], [], [], [], []
    fault = None
    u = 0.0                 # the torque commanded to the plant this period
    u_next = 0.0            # with a command delay: the newest answer, applied from next period
    delayed = scenario.command_delay_steps == 1
    if recorder is not None:
        recorder.start(scenario, blocks)
    for i in range(N):
        if i % kc == 0:
            y = plant.measure()
            answer = loop.command(y, q_ref)
            if delayed:
                u, u_next = u_next, answer
            else:
                u = answer
            t_ctrl.append(plant.t_s)
            y_meas.append(y)
            cmds.append(answer)
            if blocks.observer is not None:
                xh.append(loop.last_x_hat)
                res = loop.last_mpc
                its.append(res.iterations)
                solve_t.append(res.solve_time_s)
                status.append(res.status)
            if recorder is not None:
                recorder.control(plant.t_s, y, answer, blocks, loop.last_mpc)
        start = snap
        try:
            plant.step(u, PLANT_DT_S)
        except PlantFault as exc:
            fault = str(exc)
            break
        tau = plant.last_tau_applied_nm
        tau_log.append(tau)
        snap = plant.snapshot()
        x_log.append(snap.x)
        out_log.append(snap.outputs)
        charts.append(snap.chart)
        if recorder is not None:
            recorder.plant(i * PLANT_DT_S, start, tau)
    n_done = len(tau_log)       # plant steps done (fewer than N after a fault)
    xs = _padded(x_log, N + 1, plant.nstates, np.nan)
    outs = _padded(out_log, N + 1, 5, np.nan)     # PlantSnapshot.outputs of every sample
    taus = _padded(tau_log, N + 1)
    taus[n_done] = taus[n_done - 1] if n_done > 0 else 0.0
    t_ctrl, y_meas, cmds = _padded(t_ctrl, K), _padded(y_meas, K, 3), _padded(cmds, K)
    if blocks.observer is not None:
        xh = _padded(xh, K, blocks.observer.augmented.nstates)
        its, solve_t = _padded(its, K).astype(int), _padded(solve_t, K)
    else:
        xh = its = solve_t = None
    t = np.arange(N + 1) * PLANT_DT_S
    q, u10, chord = outs[:, 0], outs[:, 3], outs[:, 4]
    result = SimResult(
        scenario, t, q, u10, chord, taus, xs, t_ctrl, y_meas, cmds, xh, status, its, solve_t,
        blocks.mpc.n_fallbacks if blocks.mpc else 0, fault, outputs=outs, charts=charts,
    )
    result.metrics = compute_metrics(t, q, u10, taus, q_ref, 0.0)
    result.metrics.update(chord_metrics(t, q, chord, taus, q_ref, 0.0))
    if fault is not None:
        result.metrics["stable"] = False
    if recorder is not None:
        recorder.finish(result, snap)
    return result


def scenario_from_dict(d: dict) -> Scenario:
    """Inverse of the fields of :meth:`Scenario.describe` for the plain ones (tests, replay)."""
    names = {f.name for f in fields(Scenario)}
    kw = {k: v for k, v in d.items() if k in names and k not in ("mpc", "observer", "pid", "model")}
    if "perturb" in kw and isinstance(kw["perturb"], dict):
        kw["perturb"] = tuple(sorted(kw["perturb"].items()))
    return Scenario(**kw)



def realtime_graph_scenario(scenario: Scenario, keep_mpc_delay: bool = False,
                            keep_pid: bool = False) -> Scenario:
    """The scenario as the realtime ROS 2 graph runs it.

    The realtime plant applies a command from the control instant after its measurement's:
    one control period of transport delay.
    The MPC is told so (``delay_steps = 1``), and a PID left at its default tuning, unstable
    with that delay, gets the delay-robust one (:func:`realtime_pid_config`).

    Parameters
    ----------
    scenario : Scenario
    keep_mpc_delay : bool
        The user set ``mpc.delay_steps``: the MPC is left as it is.
    keep_pid : bool
        The user set a ``pid.*`` value: the PID is left as it is.

    Returns
    -------
    Scenario
    """
    if scenario.controller == "mpc" and not keep_mpc_delay:
        return replace(scenario, mpc=replace(scenario.mpc or scenario.mpc_config(),
                                             delay_steps=1))
    if scenario.controller == "pid" and scenario.pid is None and not keep_pid:
        return replace(scenario, pid=realtime_pid_config())
    return scenario
