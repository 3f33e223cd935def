"""Linear state-space systems and their zero-order-hold discretization."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg


def _as_2d(name: str, a, shape: tuple[int | None, int | None]) -> np.ndarray:
    arr = np.array(a, dtype=float, copy=True)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D array, got shape {arr.shape}")
    for axis, want in enumerate(shape):
        if want is not None and arr.shape[axis] != want:
            raise ValueError(f"{name} must have {want} along axis {axis}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} has non-finite entries")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True)
class LinearSystem:
    r"""A linear time-invariant system, continuous (``dt_s is None``) or discrete.

    .. math::
        \dot x = A x + B u,\quad y = C x + D u \qquad\text{or}\qquad
        x_{k+1} = A x_k + B u_k,\quad y_k = C x_k + D u_k

    Parameters
    ----------
    A : array, shape ``(nstates, nstates)``
    B : array, shape ``(nstates, ninputs)``
    C : array, shape ``(noutputs, nstates)``
    D : array, shape ``(noutputs, ninputs)``
    dt_s : float or None
        Sampling period [s]; ``None`` for a continuous-time system.
    state_names, input_names, output_names : tuple of str
        One name per state, input and output; look signals up by name, never by bare index.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt_s: float | None = None
    state_names: tuple[str, ...] = field(default=())
    input_names: tuple[str, ...] = field(default=())
    output_names: tuple[str, ...] = field(default=())

    def __post_init__(self):
        A = _as_2d("A", self.A, (None, None))
        n = A.shape[0]
        if A.shape != (n, n):
            raise ValueError(f"A must be square, got shape {A.shape}")
        B = _as_2d("B", self.B, (n, None))
        C = _as_2d("C", self.C, (None, n))
        D = _as_2d("D", self.D, (C.shape[0], B.shape[1]))
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B", B)
        object.__setattr__(self, "C", C)
        object.__setattr__(self, "D", D)
        if self.dt_s is not None and not (np.isfinite(self.dt_s) and self.dt_s > 0):
            raise ValueError(f"dt_s must be None or a positive number, got {self.dt_s!r}")
        for attr, count, prefix in (
            ("state_names", n, "x"),
            ("input_names", B.shape[1], "u"),
            ("output_names", C.shape[0], "y"),
        ):
            names = tuple(getattr(self, attr)) or tuple(f"{prefix}{i}" for i in range(count))
            if len(names) != count:
                raise ValueError(f"{attr} must have {count} entries, got {len(names)}")
            if len(set(names)) != count:
                raise ValueError(f"{attr} must be unique, got {names}")
            object.__setattr__(self, attr, names)

    @property
    def nstates(self) -> int:
        return self.A.shape[0]

    @property
    def ninputs(self) -> int:
        return self.B.shape[1]

    @property
    def noutputs(self) -> int:
        return self.C.shape[0]

    @property
    def is_discrete(self) -> bool:
        return self.dt_s is not None

    def state_index(self, name: str) -> int:
        """Index of the state called ``name`` (``ValueError`` if absent)."""
        try:
            return self.state_names.index(name)
        except ValueError:
            raise ValueError(f"no state named {name!r}; states are {self.state_names}") from None

    def output_index(self, name: str) -> int:
        """Index of the output called ``name`` (``ValueError`` if absent)."""
        try:
            return self.output_names.index(name)
        except ValueError:
            raise ValueError(f"no output named {name!r}; outputs are {self.output_names}") from None

    def discretize(self, dt_s: float) -> LinearSystem:
        r"""Zero-order-hold discretization at period ``dt_s``.

        .. math::
            \exp\left(\begin{bmatrix}A & B\\ 0 & 0\end{bmatrix} T_s\right)
            = \begin{bmatrix}A_d & B_d\\ 0 & I\end{bmatrix}
        """
        if self.is_discrete:
            raise ValueError("system is already discrete")
        if not (np.isfinite(dt_s) and dt_s > 0):
            raise ValueError(f"dt_s must be a positive number, got {dt_s!r}")
        n, m = self.nstates, self.ninputs
        blk = np.zeros((n + m, n + m))
        blk[:n, :n] = self.A
        blk[:n, n:] = self.B
        E = scipy.linalg.expm(blk * dt_s)
        return LinearSystem(
            E[:n, :n], E[:n, n:], self.C, self.D, float(dt_s),
            self.state_names, self.input_names, self.output_names,
        )
