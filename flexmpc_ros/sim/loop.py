r"""The control step: the timing rules of one control period, shared by every loop.

The in-process loop (:class:`~flexmpc_ros.sim.closedloop.ControlLoop`), the observer, MPC and
PID nodes and the offline replay all run these objects; the nodes only decode a message, call
a step and encode what it returns. Nothing here reads a clock: the time of arrival is passed
in as ``now_ns``, on the clock of the stamps (the wall clock in realtime; in lockstep, where
stamps are the plant's time, only deadlines are measured with it, so any monotonic clock
does).

One control period k, the measurement ``y_k`` stamped ``t_k``::

    ObserverStep.step(t_k, y_k)            x_hat(k|k) = observer.step(y_k, u(t_{k-1-d}))
    MpcStep.answer(t_k, x_hat, r, ...)     u(t_k) = mpc.step(x_hat, r, u_prev, first_range)
    PidStep.answer(t_k, q_k, r, ...)       u(t_k) = pid.step(r, q_k, dt_s)
    ObserverStep.note_command(t_k, u(t_k)) the command answering y_k, kept by its stamp

``d`` is the input delay in periods (0: the plant applies the answer to ``y_k`` within period
k, as in process and in lockstep; 1: from the next control instant, as in realtime).
"""
from __future__ import annotations

import math
from collections import OrderedDict, deque
from collections.abc import Callable
from typing import NamedTuple

import numpy as np

#: What a controller sends for an input it cannot answer: zero torque or the last command.
SAFE_COMMANDS = ("zero", "hold")


def _older_than(stamp_ns: int, now_ns: int, limit_s: float) -> bool:
    return (now_ns - stamp_ns) * 1e-9 > limit_s


class Estimate(NamedTuple):
    """One observer step's result."""

    stamp_ns: int           # of the measurement it corrects with
    x_hat: np.ndarray       # (nstates,) estimate of the observer's augmented model
    tau_plant_nm: float     # the torque in force at the plant when it measured (NaN: unknown)
    u_prev_nm: float        # the command the prediction used


class ObserverStep:
    r"""The observer side of a control period: which command the prediction uses.

    Commands are kept by stamp: the command stamped ``t_j`` answered the measurement ``y_j``.
    A step on the measurement after ``y_j`` predicts with the command of the measurement
    ``1 + input_delay_steps`` before it (:attr:`needed_stamp`); if that one is not known, with
    the newest known command stamped before it, else with the command used last (zero at the
    start).

    :meth:`measurement` adds the arrival rules: stamps not newer than the last are dropped;
    in realtime a measurement older than ``stale_after_s`` is not used (predict only); in
    lockstep a measurement whose command has not arrived yet waits for it, until the command
    comes (:meth:`note_command`), a newer measurement comes, or ``sync_timeout_s`` passes
    (:meth:`poll`), and is then stepped with the best command known.

    Parameters
    ----------
    observer : KalmanObserver
    realtime : bool
    input_delay_steps : int
        0 or 1 (see the module docstring).
    sync_timeout_s, stale_after_s : float
        Lockstep wait for a command; realtime age limit of a measurement [s].
    acquire : bool
        Realtime: the first valid measurement resets the estimate to rest at its crank angle
        (``q_index`` is the crank angle's state) before the first correction, so that an
        observer started beside a running plant begins where the plant is.
    q_index : int, optional
        Index of the crank angle in the observer's state (needed for ``acquire``).
    emit : callable, optional
        ``emit(estimate)`` is called with every :class:`Estimate` as soon as it is computed
        (also for a measurement released later by a command or a timeout).
    history : int or None
        Commands kept (None: all).
    """

    def __init__(self, observer, *, realtime: bool = False, input_delay_steps: int = 0,
                 sync_timeout_s: float = 1.0, stale_after_s: float = 0.01,
                 acquire: bool = False, q_index: int | None = None,
                 emit: Callable[[Estimate], None] | None = None, history: int | None = 64):
        if input_delay_steps not in (0, 1):
            raise ValueError(f"input_delay_steps must be 0 or 1, got {input_delay_steps!r}")
        if acquire and q_index is None:
            raise ValueError("acquire needs q_index, the crank angle's state index")
        self.observer = observer
        self.realtime = bool(realtime)
        self.input_delay_steps = input_delay_steps
        self.sync_timeout_s = sync_timeout_s
        self.stale_after_s = stale_after_s
        self.acquire = acquire
        self.emit = emit
        self._q_index = q_index
        self._x0 = np.array(observer.x_hat)                   # the prior
        self._history = history
        self.commands: OrderedDict[int, float] = OrderedDict()
        self.stamps: deque[int] = deque(maxlen=4)            # of the stepped measurements
        self.u_prev_nm = 0.0
        self.acquired_q_rad: float | None = None
        self._pending: tuple[int, np.ndarray | None, float] | None = None
        self._pending_deadline_ns = 0
        self.n_estimates = 0
        self.n_invalid = 0          # predict-only steps: no usable measurement
        self.n_stale = 0
        self.n_dropped = 0          # not newer than the last measurement
        self.n_sync_wait = 0
        self.n_sync_miss = 0

    # ------------------------------------------------------------------ state
    @property
    def needed_stamp(self) -> int | None:
        """Stamp of the command held over the period before the next measurement (None: none
        needed yet, the prediction uses zero)."""
        d = self.input_delay_steps
        if len(self.stamps) < 1 + d:
            return None
        return self.stamps[-1 - d]

    @property
    def pending(self) -> int | None:
        """Stamp of the measurement waiting for its command (lockstep), or None."""
        return None if self._pending is None else self._pending[0]

    # ------------------------------------------------------------------ inputs
    def note_command(self, stamp_ns: int, tau_nm: float) -> bool:
        """Keep the command ``tau_nm`` that answered the measurement stamped ``stamp_ns``; a
        measurement waiting for it is stepped now. A non-finite command is refused (False)."""
        if not math.isfinite(tau_nm):
            return False
        self.commands[stamp_ns] = tau_nm
        if self._history is not None:
            while len(self.commands) > self._history:
                self.commands.popitem(last=False)
        if self._pending is not None and self.needed_stamp == stamp_ns:
            self._release()
        return True

    def measurement(self, stamp_ns: int, y: np.ndarray, tau_plant_nm: float,
                    now_ns: int) -> bool:
        """A measurement arrived at ``now_ns``: step now, wait for its command, or drop it.

        Parameters
        ----------
        stamp_ns : int
        y : ndarray
            The observer's outputs (non-finite entries: predict only).
        tau_plant_nm : float
            The torque in force at the plant when it measured, carried into the estimate.
        now_ns : int

        Returns
        -------
        bool
            False if the measurement was dropped (not newer than the last one).
        """
        last = self._pending[0] if self._pending is not None else (
            self.stamps[-1] if self.stamps else None)
        if last is not None and stamp_ns <= last:
            self.n_dropped += 1
            return False
        if self.realtime and _older_than(stamp_ns, now_ns, self.stale_after_s):
            self.n_stale += 1
            y = None
        if self._pending is not None:       # a newer measurement: stop waiting for the old one
            self.n_sync_miss += 1
            self._release()
        need = self.needed_stamp
        if not self.realtime and need is not None and need not in self.commands:
            self.n_sync_wait += 1
            self._pending = (stamp_ns, y, tau_plant_nm)
            self._pending_deadline_ns = now_ns + int(self.sync_timeout_s * 1e9)
            return True
        self.step(stamp_ns, y, tau_plant_nm)
        return True

    def poll(self, now_ns: int) -> int | None:
        """Step a measurement that waited past ``sync_timeout_s`` with the best command known;
        return the stamp of the command it waited for (None: nothing timed out)."""
        if self._pending is None or now_ns <= self._pending_deadline_ns:
            return None
        self.n_sync_miss += 1
        need = self.needed_stamp
        self._release()
        return need

    def _release(self) -> None:
        pending, self._pending = self._pending, None
        self.step(*pending)

    # ------------------------------------------------------------------ step
    def step(self, stamp_ns: int, y: np.ndarray | None,
             tau_plant_nm: float = math.nan) -> Estimate:
        """One observer step on the measurement stamped ``stamp_ns`` (``y`` None: predict
        only), with the command :attr:`needed_stamp` names."""
        need = self.needed_stamp
        if need is not None:
            u = self.commands.get(need)
            if u is None:  # not there: the newest command known before it, else the last one
                older = [s for s in self.commands if s <= need]
                u = self.commands[older[-1]] if older else self.u_prev_nm
            self.u_prev_nm = u
        if (self.realtime and self.acquire and self.acquired_q_rad is None and y is not None
                and np.all(np.isfinite(y))):
            # at rest at the measured crank angle (the encoder reads q + uA, and uA is zero at
            # rest); the step then corrects that prior
            x0 = self._x0.copy()
            x0[self._q_index] = float(y[0])
            self.observer.reset(x0)
            self.acquired_q_rad = float(y[0])
        if y is None:
            self.n_invalid += 1
            x_hat = self.observer.step_predict_only(self.u_prev_nm)
        else:
            x_hat = self.observer.step(y, self.u_prev_nm)
            if self.observer.last_step_predict_only:
                self.n_invalid += 1
        est = Estimate(stamp_ns, x_hat, tau_plant_nm, self.u_prev_nm)
        if self.emit is not None:
            self.emit(est)
        self.stamps.append(stamp_ns)
        self.n_estimates += 1
        return est


class Command(NamedTuple):
    """A controller step's answer to the input stamped ``stamp_ns``."""

    stamp_ns: int
    tau_nm: float
    safe: str | None = None     # why the safe command was sent ("stale", "no_reference",
                                # "invalid"); None: the control law's answer
    mpc: object | None = None   # the MpcResult of an MPC answer


class ControllerStep:
    """The controller side of a control period, common to the MPC and the PID.

    - An input older than ``stale_after_s`` (realtime), one without a reference, or one the
      caller found invalid gets the safe command (``safe_command``: zero, or hold the last
      command), stamped like the input.
    - Lockstep: an input that comes before the first reference waits for it
      (:meth:`offer`), up to ``reference_timeout_s`` (:meth:`poll`); in realtime it is
      answered at once (with the safe command).

    Parameters
    ----------
    realtime : bool
    stale_after_s : float
        Realtime age limit of an input, and the gap in the inputs after which the next MPC plan
        starts from the plant's torque only [s].
    safe_command : {"zero", "hold"}
    reference_timeout_s : float
        Lockstep wait for the first reference [s].
    """

    def __init__(self, *, realtime: bool = False, stale_after_s: float = 0.005,
                 safe_command: str = "zero", reference_timeout_s: float = 5.0):
        if safe_command not in SAFE_COMMANDS:
            raise ValueError(f"safe_command must be one of {SAFE_COMMANDS}, "
                             f"got {safe_command!r}")
        self.realtime = bool(realtime)
        self.stale_after_s = stale_after_s
        self.safe_command = safe_command
        self.reference_timeout_s = reference_timeout_s
        self.last_command_nm = 0.0
        self.safe_sent = False          # the last command was the safe one
        self._pending: Callable[[], None] | None = None
        self._pending_deadline_ns = 0
        self.n_stale = 0
        self.n_safe = 0
        self.n_no_reference = 0
        self.n_resumes = 0              # answers after a gap in the inputs (MPC, realtime)

    @property
    def pending(self) -> Callable[[], None] | None:
        """The answer of an input waiting for the reference (lockstep), or None."""
        return self._pending

    # ------------------------------------------------------------------ arrival
    def offer(self, answer: Callable[[], None], has_reference: bool, now_ns: int) -> None:
        """An input arrived: ``answer()`` now, or (lockstep, no reference yet) once the
        reference comes; a newer input replaces a waiting one."""
        if not has_reference and not self.realtime:
            if self._pending is None:
                self._pending_deadline_ns = now_ns + int(self.reference_timeout_s * 1e9)
            self._pending = answer
            return
        answer()

    def reference_arrived(self) -> None:
        """The reference is known: answer the waiting input."""
        if self._pending is not None:
            answer, self._pending = self._pending, None
            answer()

    def poll(self, now_ns: int) -> bool:
        """Answer an input that waited past ``reference_timeout_s`` (it gets the safe
        command); True if one did."""
        if self._pending is None or now_ns <= self._pending_deadline_ns:
            return False
        answer, self._pending = self._pending, None
        answer()
        return True

    # ------------------------------------------------------------------ answers
    def safe(self, stamp_ns: int, reason: str = "invalid") -> Command:
        """The safe command for the input stamped ``stamp_ns``."""
        tau = 0.0 if self.safe_command == "zero" else self.last_command_nm
        self.n_safe += 1
        self.safe_sent = True
        self.last_command_nm = tau
        return Command(stamp_ns, tau, reason)

    def _refuse(self, stamp_ns: int, q_ref_rad: float | None, now_ns: int) -> Command | None:
        """The safe command if the input is stale or there is no reference, else None."""
        if self.realtime and _older_than(stamp_ns, now_ns, self.stale_after_s):
            self.n_stale += 1
            return self.safe(stamp_ns, "stale")
        if q_ref_rad is None:
            self.n_no_reference += 1
            return self.safe(stamp_ns, "no_reference")
        return None


class MpcStep(ControllerStep):
    r"""The MPC's control step: the plan's starting torque and its first move's range.

    Lockstep (and in process): the plan starts from the last command (the MPC's own, or the
    safe command if that was sent last). Realtime: from the torque the plant reports in force
    when it measured (``tau_plant_nm``, relayed in the estimate; NaN: as in lockstep); when
    that is not the last command (which came late and may still be applied before this
    answer, was skipped, or the watchdog's zero is in force) the next torque must be within
    ``dtau_max_nm`` of both, so the first move's range is

    .. math:: [\max(\tau_p, \tau_c) - \Delta_{max},\ \min(\tau_p, \tau_c) + \Delta_{max}]

    if they are at most :math:`2 \Delta_{max}` apart. After a gap in the inputs longer than
    ``stale_after_s`` the last command is too old to be applied: only the plant's torque
    counts, or zero (the watchdog's) if none is reported; counted in ``n_resumes``.

    Parameters
    ----------
    mpc : MpcController
    **kwargs
        Of :class:`ControllerStep`.
    """

    def __init__(self, mpc, **kwargs):
        super().__init__(**kwargs)
        self.mpc = mpc
        self._last_input_ns: int | None = None
        self.n_plant_torque_plans = 0     # plans from a plant torque that is not our last

    def plan_start(self, tau_plant_nm: float, now_ns: int):
        """``(u_prev_nm, first_range_nm)`` for ``MpcController.step`` (None: its defaults)."""
        u_prev = self.last_command_nm if self.safe_sent else None
        first_range = None
        if not self.realtime:
            return u_prev, first_range
        gap = (self._last_input_ns is not None
               and (now_ns - self._last_input_ns) * 1e-9 > self.stale_after_s)
        dmax = self.mpc.config.dtau_max_nm
        last = self.last_command_nm
        if math.isfinite(tau_plant_nm):
            u_prev = tau_plant_nm
            if abs(tau_plant_nm - last) > 1e-9:
                self.n_plant_torque_plans += 1
                if not gap and abs(tau_plant_nm - last) <= 2 * dmax:
                    lo, hi = sorted((tau_plant_nm, last))
                    first_range = (hi - dmax, lo + dmax)
        elif gap:
            u_prev = 0.0
        self.n_resumes += int(gap)
        self._last_input_ns = now_ns
        return u_prev, first_range

    def answer(self, stamp_ns: int, x_hat, q_ref_rad: float | None, tau_plant_nm: float,
               now_ns: int) -> Command:
        """The command answering the estimate ``x_hat`` stamped ``stamp_ns``."""
        refused = self._refuse(stamp_ns, q_ref_rad, now_ns)
        if refused is not None:
            return refused
        u_prev, first_range = self.plan_start(tau_plant_nm, now_ns)
        res = self.mpc.step(x_hat, q_ref_rad, u_prev, first_range)
        self.safe_sent = False
        self.last_command_nm = res.tau_nm
        return Command(stamp_ns, res.tau_nm, None, res)


class PidStep(ControllerStep):
    """The PID's control step: ``pid.step(q_ref, q_measured, dt_s)`` on every usable input.

    Parameters
    ----------
    pid : PidController
    dt_s : float
        The control period [s].
    **kwargs
        Of :class:`ControllerStep`.
    """

    def __init__(self, pid, dt_s: float, **kwargs):
        super().__init__(**kwargs)
        self.pid = pid
        self.dt_s = float(dt_s)

    def answer(self, stamp_ns: int, q_meas_rad: float, q_ref_rad: float | None,
               now_ns: int) -> Command:
        """The command answering the crank angle ``q_meas_rad`` measured at ``stamp_ns``."""
        refused = self._refuse(stamp_ns, q_ref_rad, now_ns)
        if refused is not None:
            return refused
        tau = self.pid.step(q_ref_rad, q_meas_rad, self.dt_s)
        self.last_command_nm = tau
        return Command(stamp_ns, tau)


def replay_measurements(blocks, stamps_ns, y, commands, q_ref_at, through: str):
    """Feed recorded measurements through the blocks, in stamp order.

    The observer predicts with the *recorded* command that answered the previous measurement
    (:class:`ObserverStep` with no input delay, every recorded command known); the MPC plans
    from that command (it is what the plant got); the PID sees the crank angle.

    Parameters
    ----------
    blocks : Blocks
        From ``build_blocks`` (observer and MPC, or PID).
    stamps_ns : sequence of int
        Measurement stamps, increasing.
    y : ndarray, shape ``(n, 2)``
        ``[q, vibration output]`` of each measurement.
    commands : dict
        Recorded commands by stamp (needed by the observer).
    q_ref_at : callable
        ``q_ref_at(stamp_ns)``: the reference in force.
    through : {"observer", "mpc", "pid"}

    Returns
    -------
    estimates : list of Estimate
    commands : list of (stamp_ns, tau_nm)
    """
    estimates: list[Estimate] = []
    new_cmd: list[tuple[int, float]] = []
    if through == "pid":
        pid = PidStep(blocks.pid, blocks.scenario.control_dt_s)
        for k, stamp in enumerate(stamps_ns):
            c = pid.answer(int(stamp), float(y[k][0]), q_ref_at(int(stamp)), int(stamp))
            new_cmd.append((int(stamp), c.tau_nm))
        return estimates, new_cmd
    obs = ObserverStep(blocks.observer, history=None)
    for s in sorted(commands):
        obs.note_command(s, commands[s])
    for k, stamp in enumerate(stamps_ns):
        est = obs.step(int(stamp), y[k])
        estimates.append(est)
        if through == "mpc":
            res = blocks.mpc.step(est.x_hat, q_ref_at(int(stamp)), est.u_prev_nm)
            new_cmd.append((int(stamp), res.tau_nm))
    return estimates, new_cmd
