r"""Discrete PID position controller for the crank, with output clamp and anti-windup.

The baseline of the paper's Section 9: a PID on the crank angle ``q`` that commands the crank
torque. It sees only the measured ``q``; the vibration is left to the structure's own damping.

One call of :meth:`PidController.step` is one control period of length ``dt_s`` (passed in, as
``control_toolbox``'s ``compute_command(error, dt_s)``). With the error :math:`e_k = r_k - y_k`
and the derivative signal :math:`s_k = -y_k` (``derivative_on="measurement"``, no derivative kick
on reference steps) or :math:`s_k = e_k` (``derivative_on="error"``):

.. math::
    P_k &= k_p e_k \\
    D_k &= \frac{T_f}{T_f + \Delta t} D_{k-1} + \frac{k_d}{T_f + \Delta t}(s_k - s_{k-1})
        \qquad\text{(backward Euler of } k_d s / (T_f s + 1)\text{)} \\
    I_k &= I_{k-1} + k_i e_k \Delta t \\
    v_k &= P_k + I_k + D_k, \qquad u_k = \min(\max(v_k, u_{min}), u_{max})

Anti-windup (named as in ros2_controllers):

``"none"``
    :math:`I` integrates always.
``"back_calculation"``
    after the clamp, :math:`I_k \mathrel{+}= k_b \Delta t\,(u_k - v_k)` (Åström and Hägglund),
    so the integrator is bled towards the value that just saturates the output. The correction
    acts from the next period on. Choose :math:`k_b \Delta t < 1`; a common choice is
    :math:`k_b = 1/\sqrt{T_i T_d}` with :math:`T_i = k_p/k_i`, :math:`T_d = k_d/k_p`.
``"conditional_integration"``
    the increment :math:`k_i e_k \Delta t` is skipped when the output computed with it would
    saturate *and* the error pushes further into that saturation.

On the first call after :meth:`PidController.reset` the previous derivative signal is taken
equal to the current one, so the derivative starts at zero.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from flexmpc_ros.config import config_field as _f
from flexmpc_ros.config import validate_fields

ANTIWINDUP_MODES = ("none", "back_calculation", "conditional_integration")
DERIVATIVE_MODES = ("measurement", "error")


@dataclass(frozen=True)
class PidConfig:
    """Gains, filter, clamp and anti-windup of :class:`PidController`.

    The default gains were chosen on the plant's model linearized at q0 = 0, scenario S0
    (step 0.5 rad, 1 kHz): there they give a stable loop with about 39 % overshoot, a 10-90 %
    rise of about 125 ms and peak torque about 1.6 N m, the paper's qualitative picture of
    Section 9. The derivative gain is small because the flexible modes bound it: a larger
    ``kd`` (0.2 N m s/rad and up) destabilizes the 124 Hz mode through the phase lag of the
    filter and the sample-and-hold, or the 500 Hz Nyquist band without a filter. The
    benchmark re-tunes the PID to the MPC's rise time as the paper did.
    """

    #: Named tunings (:func:`flexmpc_ros.config.preset`). ``"realtime_delay"``: for a loop with
    #: one period of transport delay (the realtime ROS 2 graph, where the plant applies a command
    #: from its next tick). With one period of delay the default tuning has almost no margin at
    #: the third mode (linearized loop: an unstable pair at 134 Hz, spectral radius 1.053, which
    #: drives the realtime plant to a dead point within 0.34 s); this one keeps every
    #: closed-loop pole inside the unit circle with zero or one period of delay (linear analysis
    #: at q0 = 0) and the rise time (137 ms against 134 ms), at the cost of damping: about 57 %
    #: overshoot instead of 35 % (docs/design.md, "PID in realtime").
    PRESETS: ClassVar[dict[str, dict]] = {"realtime_delay": dict(kp=2.0, kd=0.1, tf_s=0.04)}

    # defaults tuned on scenario S0 (nonlinear plant) to move the crank about as fast as the MPC,
    # as the paper did: rise 134 ms (MPC 141 ms), overshoot 34.7 %, |u10| < 0.02 mm after
    # 2.15 s (`flexmpc simulate --controller pid`). Much higher gains excite the 545 Hz hub
    # wind-up mode, above the 500 Hz Nyquist frequency, and lose stability (kp 10, kd 0.35).
    kp: float = _f(3.0, "proportional gain", "N m/rad", 0.0)
    ki: float = _f(0.3, "integral gain", "N m/(rad s)", 0.0)
    kd: float = _f(0.2, "derivative gain", "N m s/rad", 0.0)
    tf_s: float = _f(0.002, "time constant of the first-order filter on the derivative (0: "
                     "unfiltered backward difference); a few control periods keeps encoder "
                     "noise out", "s", 0.0)
    derivative_on: str = _f("measurement", "signal differentiated: 'measurement' (-q, no kick "
                            "on reference steps) or 'error' (q_ref - q)",
                            choices=DERIVATIVE_MODES)
    u_min_nm: float = _f(-5.0, "lower clamp of the torque command", "N m")
    u_max_nm: float = _f(5.0, "upper clamp of the torque command", "N m")
    antiwindup: str = _f("back_calculation", "anti-windup strategy: 'none', "
                         "'back_calculation' or 'conditional_integration'",
                         choices=ANTIWINDUP_MODES)
    kb_per_s: float = _f(2.4, "back-calculation gain (used by 'back_calculation' only); default "
                         "about 1/sqrt(Ti Td) = 1/sqrt(3 s * 0.06 s) for the default gains",
                         "1/s", 0.0)

    def __post_init__(self):
        validate_fields(self)
        if not self.u_min_nm < self.u_max_nm:
            raise ValueError(
                f"PidConfig needs u_min_nm < u_max_nm, got u_min_nm={self.u_min_nm!r}, "
                f"u_max_nm={self.u_max_nm!r}"
            )


class PidController:
    """PID on the crank angle with filtered derivative, output clamp and anti-windup.

    Parameters
    ----------
    config : PidConfig
        Gains, filter, clamp and anti-windup strategy.

    Attributes
    ----------
    integral_nm : float
        Integrator state :math:`I` [N m].
    derivative_nm : float
        Filtered derivative term :math:`D` [N m].
    last_output_nm : float
        The last (clamped) command [N m]; held on invalid input.
    last_unclamped_nm : float
        The last command before the clamp, :math:`v` [N m].
    last_step_invalid : bool
        True if the last call got a non-finite input or ``dt_s <= 0`` and held its output.
    n_invalid_inputs : int
        Number of such calls since construction or :meth:`reset`.
    """

    def __init__(self, config: PidConfig | None = None):
        if config is None:
            config = PidConfig()
        if not isinstance(config, PidConfig):
            raise ValueError(f"config must be a PidConfig, got {type(config).__name__}")
        self.config = config
        self.reset()

    def _clamp(self, v: float) -> float:
        return min(max(v, self.config.u_min_nm), self.config.u_max_nm)

    def reset(self) -> None:
        """Zero the integrator and the derivative filter; the held output becomes the clamp of 0."""
        self.integral_nm = 0.0
        self.derivative_nm = 0.0
        self._s_prev: float | None = None
        self.last_output_nm = self._clamp(0.0)
        self.last_unclamped_nm = 0.0
        self.last_step_invalid = False
        self.n_invalid_inputs = 0

    def step(self, q_ref_rad: float, q_meas_rad: float, dt_s: float) -> float:
        """Advance one control period and return the clamped torque command.

        Parameters
        ----------
        q_ref_rad : float
            Crank angle reference [rad].
        q_meas_rad : float
            Measured crank angle [rad].
        dt_s : float
            Length of this period [s], > 0.

        Returns
        -------
        float
            Torque command [N m] within ``[u_min_nm, u_max_nm]``. On a non-finite input or
            ``dt_s <= 0`` the previous command is returned unchanged, no state is updated,
            ``last_step_invalid`` is set and ``n_invalid_inputs`` counts it.
        """
        try:
            r, y, dt = float(q_ref_rad), float(q_meas_rad), float(dt_s)
        except (TypeError, ValueError):
            r = y = dt = math.nan
        if not (math.isfinite(r) and math.isfinite(y) and math.isfinite(dt) and dt > 0.0):
            self.last_step_invalid = True
            self.n_invalid_inputs += 1
            return self.last_output_nm
        self.last_step_invalid = False
        c = self.config

        e = r - y
        s = -y if c.derivative_on == "measurement" else e
        s_prev = s if self._s_prev is None else self._s_prev
        self.derivative_nm = (c.tf_s * self.derivative_nm + c.kd * (s - s_prev)) / (c.tf_s + dt)
        self._s_prev = s

        p = c.kp * e
        di = c.ki * e * dt
        v = p + self.integral_nm + di + self.derivative_nm
        if c.antiwindup == "conditional_integration":
            pushes_up = v > c.u_max_nm and di > 0.0
            pushes_down = v < c.u_min_nm and di < 0.0
            if pushes_up or pushes_down:
                v -= di
                di = 0.0
        self.integral_nm += di
        u = self._clamp(v)
        if c.antiwindup == "back_calculation":
            self.integral_nm += c.kb_per_s * dt * (u - v)

        self.last_unclamped_nm = v
        self.last_output_nm = u
        return u


def closed_loop_matrix(sysd, config: PidConfig, delay_steps: int = 0) -> np.ndarray:
    """State matrix of the linear closed loop of a discrete plant and this PID (no clamp).

    The PID of :class:`PidController` (``derivative_on="measurement"``, reference 0) on the
    first output of ``sysd``, its command reaching the plant ``delay_steps`` periods late.
    The loop is stable when every eigenvalue lies inside the unit circle.

    Parameters
    ----------
    sysd : LinearSystem
        Discrete plant (its ``dt_s`` is the PID's period), input 0 the torque.
    config : PidConfig
    delay_steps : int
        Whole periods between the PID's output and the plant's input (>= 0).

    Returns
    -------
    ndarray, shape ``(n + 3 + delay_steps, n + 3 + delay_steps)``
        States ``[x, D, I, s_prev, u_{k-1}, ..., u_{k-d}]``.
    """
    if not sysd.is_discrete:
        raise ValueError("closed_loop_matrix needs a discrete system")
    d = int(delay_steps)
    if d < 0:
        raise ValueError(f"delay_steps must be >= 0, got {delay_steps!r}")
    dt = float(sysd.dt_s)
    A, B, C = sysd.A, sysd.B[:, :1], sysd.C[:1]
    n = A.shape[0]
    c = config
    a, b = c.tf_s / (c.tf_s + dt), c.kd / (c.tf_s + dt)
    # controller z = [D, I, s_prev], s = -y: z_k = Ac z_{k-1} + Bc y_k, u_k = Cc z_{k-1} + Dc y_k
    Ac = np.array([[a, 0.0, -b], [0.0, 1.0, 0.0], [0.0, 0.0, 0.0]])
    Bc = np.array([[-b], [-c.ki * dt], [-1.0]])
    Cc = np.array([[a, 1.0, -b]])
    Dc = np.array([[-c.kp - c.ki * dt - b]])
    N = n + 3 + d
    M = np.zeros((N, N))
    M[n:n + 3, :n] = Bc @ C
    M[n:n + 3, n:n + 3] = Ac
    if d == 0:
        M[:n, :n] = A + B @ Dc @ C
        M[:n, n:n + 3] = B @ Cc
    else:
        M[:n, :n] = A
        M[:n, N - 1:N] = B                       # the oldest command acts on the plant
        M[n + 3, :n] = (Dc @ C)[0]
        M[n + 3, n:n + 3] = Cc[0]
        for j in range(1, d):
            M[n + 3 + j, n + 3 + j - 1] = 1.0
    return M
