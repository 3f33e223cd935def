"""Closed-loop figures of a crank step response, and the paper's Table 2 layout.

:func:`compute_metrics` turns sampled series into the metrics of spec/interfaces.md (JSON keys,
times in ms after the reference step, ``None`` where never reached); :func:`format_table` prints
several runs side by side as the paper's Table 2 (Boscariol et al., Section 9.1).
"""
from __future__ import annotations

import math

import numpy as np

#: The keys of :func:`compute_metrics`'s result, in table order (spec/interfaces.md, Metrics).
METRIC_KEYS = (
    "settle_1mm_ms",
    "settle_0p1mm_ms",
    "settle_0p02mm_ms",
    "overshoot_pct",
    "rise_ms",
    "peak_u10_mm",
    "max_abs_torque_nm",
    "stable",
)

#: Settling thresholds on |u10| [m], one per ``settle_*`` key.
SETTLE_THRESHOLDS_M = {
    "settle_1mm_ms": 1e-3,
    "settle_0p1mm_ms": 1e-4,
    "settle_0p02mm_ms": 2e-5,
}

# Parameters of the ``stable`` verdict (documented in compute_metrics).
STABLE_WINDOW_FRACTION = 0.10  # last 10 % of the run
STABLE_Q_BAND_FRACTION = 0.02  # |q - q_ref| within 2 % of the step
STABLE_Q_BAND_ZERO_STEP_RAD = 1e-3  # band used when the step is zero
STABLE_U10_MAX_M = 1e-3  # |u10| below 1 mm
STABLE_GROWTH_FACTOR = 1.10  # second half may exceed the first half's peak by 10 % ...
# ... plus the finest settling band (0.02 mm): a deflection that stays inside it is settled by
# every metric of Table 2, and sensor noise or an encoder's quantization keep a stationary
# response of that order whose peaks vary from half to half; a growing mode leaves it quickly
STABLE_GROWTH_FLOOR_M = 2e-5

# The paper's Table 2 (Boscariol, Gasparetto, Zanotto, "Model Predictive Control of a Flexible
# Links Mechanism", Section 9.1, Table 2 "Comparison of vibration damping times and %
# overshoot"; /work/shared/paper/000_73323fe6e4e72659.txt). The paper gives no rise time,
# peak deflection or torque.
PAPER_TABLE2: dict[str, dict[str, float]] = {
    "PID": {
        "settle_1mm_ms": 244.0,
        "settle_0p1mm_ms": 1860.0,
        "settle_0p02mm_ms": 3215.0,
        "overshoot_pct": 34.74,
    },
    "MPC @ 1 kHz": {
        "settle_1mm_ms": 119.0,
        "settle_0p1mm_ms": 294.0,
        "settle_0p02mm_ms": 480.0,
        "overshoot_pct": 2.54,
    },
    "MPC @ 100 Hz": {
        "settle_1mm_ms": 140.0,
        "settle_0p1mm_ms": 1530.0,
        "settle_0p02mm_ms": 2645.0,
        "overshoot_pct": 0.7,
    },
}


def _series(name: str, a, n: int | None) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D, got shape {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise ValueError(f"{name} must have {n} samples (as t_s), got {arr.shape[0]}")
    return arr


def _first_crossing_s(t: np.ndarray, p: np.ndarray, level: float) -> float | None:
    """First time ``p`` reaches ``level`` (upwards), interpolated linearly between samples."""
    hit = np.flatnonzero(p >= level)
    if hit.size == 0:
        return None
    k = int(hit[0])
    if k == 0:
        return float(t[0])
    p0, p1 = p[k - 1], p[k]
    if not (math.isfinite(p0) and p0 < level):
        return float(t[k])
    return float(t[k - 1] + (level - p0) / (p1 - p0) * (t[k] - t[k - 1]))


def compute_metrics(
    t_s,
    q_rad,
    u10_m,
    tau_nm,
    q_ref_rad: float,
    t_step_s: float = 0.0,
) -> dict:
    r"""Metrics of one step response (spec/interfaces.md, Metrics).

    Every figure looks at the samples at or after the step, :math:`t \ge t_{step}`, only.

    Parameters
    ----------
    t_s : array, shape ``(n,)``
        Sample times [s], finite and strictly increasing, ``n >= 2``.
    q_rad : array, shape ``(n,)``
        Crank angle [rad].
    u10_m : array, shape ``(n,)``
        Vibration output of the follower mid-span [m]: ``u10_erls`` for the paper's Table 2,
        ``u10_chord`` for the second block (:func:`chord_metrics`).
    tau_nm : array, shape ``(n,)``
        Crank torque (applied or commanded) [N m].
    q_ref_rad : float
        Reference after the step [rad].
    t_step_s : float
        Time of the reference step [s], within ``[t_s[0], t_s[-1])``.

    Returns
    -------
    dict
        Exactly the keys of :data:`METRIC_KEYS`, with Python ``float``, ``bool`` or ``None``:

        ``settle_1mm_ms``, ``settle_0p1mm_ms``, ``settle_0p02mm_ms``
            :math:`(t_j - t_{step})` in ms for the *last* sample :math:`j` with
            :math:`|u_{10}| \ge` 1 mm, 0.1 mm, 0.02 mm. ``0.0`` if no sample after the step is
            at or above the threshold; ``None`` if the final sample still is (never settled).
            A non-finite deflection counts as at or above every threshold.
        ``overshoot_pct``
            :math:`100 \max_j (q_j - q_{ref}) / (q_{ref} - q_0)`, at least 0, with
            :math:`q_0` the angle at the step (linear interpolation at :math:`t_{step}`). Works
            for steps of either sign. ``0.0`` for a zero step; ``None`` if no finite ``q``.
        ``rise_ms``
            Time from 10 % to 90 % of the step, each crossing time found by linear
            interpolation between the two samples around it (the progress
            :math:`(q - q_0)/(q_{ref} - q_0)` starts at 0 at :math:`t_{step}`). ``None`` if the
            response never reaches 90 % or the step is zero.
        ``peak_u10_mm``
            :math:`\max_j |u_{10,j}|` in mm over the finite samples (``None`` if none).
        ``max_abs_torque_nm``
            :math:`\max_j |\tau_j|` over the finite samples (``None`` if none).
        ``stable``
            True when all of the following hold:

            1. every sample of ``q_rad``, ``u10_m`` and ``tau_nm`` is finite (the whole
               run, before the step too);
            2. in the window :math:`W`, the last 10 % of the run after the step,
               :math:`t \ge t_{end} - 0.1\,(t_{end} - t_{step})` (at least the last two
               samples), :math:`\max_W |q - q_{ref}| \le 0.02\,|q_{ref} - q_0|`
               (:math:`10^{-3}` rad if the step is zero);
            3. :math:`\max_W |u_{10}| < 1` mm;
            4. the deflection is not growing: with :math:`W` split at its middle time into
               :math:`W_1` and :math:`W_2`,
               :math:`\max_{W_2} |u_{10}| \le 1.1 \max_{W_1} |u_{10}| + 0.02` mm.

    Raises
    ------
    ValueError
        On series of different lengths or not 1-D, fewer than two samples, non-finite or not
        strictly increasing ``t_s``, non-finite ``q_ref_rad`` or ``t_step_s``, or
        ``t_step_s`` outside ``[t_s[0], t_s[-1])``.
    """
    t = _series("t_s", t_s, None)
    n = t.shape[0]
    if n < 2:
        raise ValueError(f"t_s must have at least 2 samples, got {n}")
    q = _series("q_rad", q_rad, n)
    u10 = _series("u10_m", u10_m, n)
    tau = _series("tau_nm", tau_nm, n)
    if not np.all(np.isfinite(t)):
        raise ValueError("t_s must be finite")
    if not np.all(np.diff(t) > 0):
        raise ValueError("t_s must be strictly increasing")
    q_ref = float(q_ref_rad)
    t_step = float(t_step_s)
    if not math.isfinite(q_ref):
        raise ValueError(f"q_ref_rad must be finite, got {q_ref_rad!r}")
    if not (math.isfinite(t_step) and t[0] <= t_step < t[-1]):
        raise ValueError(
            f"t_step_s must lie in [{t[0]!r}, {t[-1]!r}) (the sample times), got {t_step_s!r}"
        )

    after = t >= t_step
    ta, qa, ua, taua = t[after], q[after], u10[after], tau[after]
    k = int(np.searchsorted(t, t_step, side="right")) - 1  # t[k] <= t_step < t[k + 1]
    if t[k] == t_step:
        q0 = float(q[k])
    else:
        q0 = float(q[k] + (t_step - t[k]) / (t[k + 1] - t[k]) * (q[k + 1] - q[k]))
    step = q_ref - q0

    out: dict = {}
    abs_u = np.where(np.isfinite(ua), np.abs(ua), np.inf)
    for key, thr in SETTLE_THRESHOLDS_M.items():
        above = np.flatnonzero(abs_u >= thr)
        if above.size == 0:
            out[key] = 0.0
        elif above[-1] == abs_u.size - 1:
            out[key] = None
        else:
            out[key] = float((ta[above[-1]] - t_step) * 1e3)

    finite_q = np.isfinite(qa)
    if not math.isfinite(step) or not np.any(finite_q):
        out["overshoot_pct"] = None
        out["rise_ms"] = None
    elif step == 0.0:
        out["overshoot_pct"] = 0.0
        out["rise_ms"] = None
    else:
        progress = (qa - q0) / step
        over = float(np.max(progress[finite_q])) - 1.0
        out["overshoot_pct"] = float(max(0.0, 100.0 * over))
        tp, pp = ta, progress
        if ta[0] > t_step:
            tp = np.concatenate(([t_step], ta))
            pp = np.concatenate(([0.0], progress))
        t10 = _first_crossing_s(tp, pp, 0.1)
        t90 = _first_crossing_s(tp, pp, 0.9)
        out["rise_ms"] = None if (t10 is None or t90 is None) else float((t90 - t10) * 1e3)

    fu = np.abs(ua[np.isfinite(ua)])
    out["peak_u10_mm"] = float(fu.max() * 1e3) if fu.size else None
    ft = np.abs(taua[np.isfinite(taua)])
    out["max_abs_torque_nm"] = float(ft.max()) if ft.size else None

    out["stable"] = _stable(t, q, u10, tau, q_ref, step, t_step)
    return {k: out[k] for k in METRIC_KEYS}


#: The metrics that depend on the vibration output, reported a second time on ``u10_chord``
#: under the keys ``chord_<key>`` (:func:`chord_metrics`).
CHORD_KEYS = ("settle_1mm_ms", "settle_0p1mm_ms", "settle_0p02mm_ms", "peak_u10_mm")
CHORD_PREFIX = "chord_"


def chord_metrics(t_s, q_rad, u10_chord_m, tau_nm, q_ref_rad: float,
                  t_step_s: float = 0.0) -> dict:
    """The :data:`CHORD_KEYS` metrics of the chord deflection, keyed ``chord_<key>``."""
    m = compute_metrics(t_s, q_rad, u10_chord_m, tau_nm, q_ref_rad, t_step_s)
    return {CHORD_PREFIX + k: m[k] for k in CHORD_KEYS}


def chord_view(metrics: dict) -> dict:
    """``metrics`` with its ``chord_<key>`` figures under the plain keys (for a table of the
    chord block); keys without a chord figure are left out."""
    return {k: metrics[CHORD_PREFIX + k] for k in CHORD_KEYS if CHORD_PREFIX + k in metrics}


def _stable(t, q, u10, tau, q_ref, step, t_step) -> bool:
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(u10)) and np.all(np.isfinite(tau))):
        return False
    t_end = t[-1]
    t_win = t_end - STABLE_WINDOW_FRACTION * (t_end - t_step)
    win = t >= t_win
    win[-2:] = True
    band = STABLE_Q_BAND_FRACTION * abs(step) if step != 0.0 else STABLE_Q_BAND_ZERO_STEP_RAD
    if np.max(np.abs(q[win] - q_ref)) > band:
        return False
    uw, tw = np.abs(u10[win]), t[win]
    if np.max(uw) >= STABLE_U10_MAX_M:
        return False
    t_mid = 0.5 * (tw[0] + tw[-1])
    first, second = uw[tw < t_mid], uw[tw >= t_mid]
    if first.size == 0:
        return True
    return bool(np.max(second) <= STABLE_GROWTH_FACTOR * np.max(first) + STABLE_GROWTH_FLOOR_M)


TABLE_COLUMNS = (
    ("settle_1mm_ms", "\\|u10\\| < 1 mm (ms)", "{:.0f}"),
    ("settle_0p1mm_ms", "< 0.1 mm (ms)", "{:.0f}"),
    ("settle_0p02mm_ms", "< 0.02 mm (ms)", "{:.0f}"),
    ("overshoot_pct", "overshoot (%)", "{:.2f}"),
    ("rise_ms", "rise 10-90 % (ms)", "{:.1f}"),
    ("peak_u10_mm", "peak \\|u10\\| (mm)", "{:.3f}"),
    ("max_abs_torque_nm", "max \\|tau\\| (N m)", "{:.2f}"),
)


def _cell(metrics: dict, key: str, fmt: str) -> str:
    if key not in metrics:
        return "-"
    v = metrics[key]
    if v is None:
        return "not settled" if key.startswith("settle_") else "n/a"
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return str(v)
    if not math.isfinite(v):
        return "n/a"
    return fmt.format(v)


def _escape(label: str) -> str:
    return str(label).replace("|", "\\|")


def format_table(rows: list[tuple[str, dict]], paper: dict | None = None,
                 block: str = "erls") -> str:
    """Markdown table of several runs in the layout of the paper's Table 2.

    Parameters
    ----------
    rows : list of (str, dict)
        ``(controller label, metrics)`` with metrics as returned by :func:`compute_metrics`
        (extra keys are ignored, missing ones print ``-``).
    paper : dict or None
        ``{controller label: metrics}`` of published figures, e.g. :data:`PAPER_TABLE2`. A row
        whose label is a key of ``paper`` is followed by a row ``"<label> (paper)"`` with those
        figures; figures the paper does not give print ``-``.

    block : {"erls", "chord"}
        ``"erls"``: the metrics as they are (on u10_erls, the paper's quantity); ``"chord"``:
        the :data:`CHORD_KEYS` columns from the ``chord_*`` figures, without the paper's rows.

    Returns
    -------
    str
        The table, one line per row, ending with a newline. ``None`` settling times print as
        ``not settled``, other ``None`` figures as ``n/a``.
    """
    if block not in ("erls", "chord"):
        raise ValueError(f"block must be 'erls' or 'chord', got {block!r}")
    columns = TABLE_COLUMNS if block == "erls" else tuple(
        c for c in TABLE_COLUMNS if c[0] in CHORD_KEYS)
    header = ["controller"] + [title for _, title, _ in columns]
    lines = [
        "| " + " | ".join(header) + " |",
        "|" + "|".join(["---"] + ["---:"] * len(columns)) + "|",
    ]
    if block == "chord":
        paper = None
    for label, metrics in rows:
        if not isinstance(metrics, dict):
            raise ValueError(f"metrics of row {label!r} must be a dict, got {type(metrics)}")
        if block == "chord":
            metrics = chord_view(metrics)
        entries = [(str(label), metrics)]
        if paper is not None and label in paper:
            entries.append((f"{label} (paper)", paper[label]))
        for name, m in entries:
            cells = [_escape(name)] + [_cell(m, key, fmt) for key, _, fmt in columns]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def format_tables(rows: list[tuple[str, dict]], paper: dict | None = None) -> str:
    """Table 2 on ``u10_erls`` (with the paper's rows), then, if any row has them, the chord
    block on ``u10_chord``; each under a one-line heading."""
    out = "On u10_erls (the paper's quantity):\n\n" + format_table(rows, paper)
    if any(chord_view(m) for _, m in rows if isinstance(m, dict)):
        out += "\nOn u10_chord (deflection from the follower's chord):\n\n" + format_table(
            rows, block="chord")
    return out
