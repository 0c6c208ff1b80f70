"""Linear state-space models: :class:`StateSpace`, ZOH discretisation, series connection, and
:func:`all_pole_filter` (a difference equation a(q) y = x run along time).

The sample convention shared by every model of the package (discrete, dt = T)::

    x[k+1] = A x[k] + B u[k]
    y[k]   = C x[k] + D u[k]

and ``x' = A x + B u``, ``y = C x + D u`` before :func:`c2d_zoh` (dt None).  Also the
:class:`ModelError` of the package and the argument checks its modules share.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import scipy.linalg

__all__ = ["ModelError", "StateSpace", "all_pole_filter", "c2d_zoh", "series", "zoh_transition"]


class ModelError(ValueError):
    """A model is malformed: wrong shape, bad sample time, inconsistent blocks, bad parameter."""


# ----------------------------------------------------------------------------- checks
# Shared by the model modules (not part of the package's public API).


def frozen_array(a: np.ndarray) -> np.ndarray:
    """A read-only float copy of ``a``."""
    a = np.array(a, dtype=float, copy=True)
    a.flags.writeable = False
    return a


def as_matrix(value: Any, name: str, shape: tuple[int | None, int | None] | None = None) -> np.ndarray:
    """A 2-D float array; scalars become 1x1. ``shape`` entries of None are free."""
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        a = a.reshape(1, 1)
    if a.ndim != 2:
        raise ModelError(f"{name} must be a 2-D array (or a scalar), got shape {a.shape}")
    if shape is not None:
        for axis, want in enumerate(shape):
            if want is not None and a.shape[axis] != want:
                raise ModelError(f"{name} has shape {a.shape}, expected {tuple(shape)} (None = any)")
    if not np.all(np.isfinite(a)):
        raise ModelError(f"{name} contains NaN or inf")
    return a


def as_gain(value: Any, name: str) -> np.ndarray:
    """A controller gain: a scalar (SISO) or a 2-D (n_out, n_in) matrix."""
    a = np.asarray(value, dtype=float)
    if a.ndim == 1:
        raise ModelError(f"{name} must be a scalar or a 2-D (outputs, inputs) matrix, got a 1-D array")
    return as_matrix(a, name)


def sample_time(T: Any, name: str = "T") -> float:
    """``T`` as a positive finite float (a sample period or time constant in s)."""
    try:
        t = float(T)
    except (TypeError, ValueError):
        raise ModelError(f"{name} must be a positive number (seconds), got {T!r}") from None
    if not math.isfinite(t) or t <= 0.0:
        raise ModelError(f"{name} must be a positive finite number (seconds), got {T!r}")
    return t


def same_dt(*systems: "StateSpace", what: str) -> float:
    """The common sample period of discrete ``systems`` (``what`` names the caller in errors)."""
    dts = [s.dt for s in systems if s.dt is not None]
    if len(dts) != len(systems):
        raise ModelError(f"{what}: every block must be discrete (dt set); use c2d_zoh on continuous models")
    d0 = dts[0]
    for d in dts[1:]:
        if not math.isclose(d, d0, rel_tol=1e-9, abs_tol=0.0):
            raise ModelError(f"{what}: blocks have different sample times {dts}")
    return float(d0)


def channel_names(base: str, n: int) -> tuple[str, ...]:
    """``(base,)`` for one channel, else ``base[0] .. base[n-1]``."""
    return (base,) if n == 1 else tuple(f"{base}[{i}]" for i in range(n))


def block_matrix(*rows: Sequence[np.ndarray]) -> np.ndarray:
    """``np.block`` of the given rows of blocks."""
    return np.block([list(r) for r in rows])


# ----------------------------------------------------------------------------- StateSpace


@dataclass(frozen=True, eq=False)
class StateSpace:
    """A linear time-invariant state-space model, SISO or MIMO.

    Discrete (``dt`` = sample period T in s): ``x[k+1] = A x[k] + B u[k]``,
    ``y[k] = C x[k] + D u[k]``.  Continuous (``dt`` None): ``x' = A x + B u``, ``y = C x + D u``.

    Attributes:
        A: (n, n); B: (n, m); C: (q, n); D: (q, m) (None -> zeros); dt: float | None.
        n may be 0 (a static gain): pass ``np.zeros((0, 0))``, ``np.zeros((0, m))``, ``np.zeros((q, 0))``.

    Arrays are stored as read-only float copies.  Scalars are accepted for 1x1 blocks; a 1-D
    B is a column (n, 1) and a 1-D C a row (1, n).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray = None  # type: ignore[assignment]  # None -> zeros, in __post_init__
    dt: float | None = None

    if TYPE_CHECKING:  # what the constructor takes: array-likes (scalars, lists), None for D
        def __init__(self, A: Any, B: Any, C: Any, D: Any = None, dt: float | None = None) -> None: ...

    def __post_init__(self) -> None:
        A = as_matrix(self.A, "A")
        if A.shape[0] != A.shape[1]:
            raise ModelError(f"A must be square, got shape {A.shape}")
        n = A.shape[0]
        B = np.asarray(self.B, dtype=float)
        if B.ndim == 1 and n > 0:
            B = B.reshape(n, 1) if B.shape[0] == n else B
        if B.ndim == 0 and n == 1:
            B = B.reshape(1, 1)
        B = as_matrix(B, "B")
        if B.shape[0] != n:
            raise ModelError(f"B has {B.shape[0]} rows, A has {n} states (B shape {B.shape})")
        C = np.asarray(self.C, dtype=float)
        if C.ndim == 1 and n > 0:
            C = C.reshape(1, n) if C.shape[0] == n else C
        C = as_matrix(C, "C")
        if C.shape[1] != n:
            raise ModelError(f"C has {C.shape[1]} columns, A has {n} states (C shape {C.shape})")
        q, m = C.shape[0], B.shape[1]
        D = np.zeros((q, m)) if self.D is None else as_matrix(self.D, "D")
        if D.shape != (q, m):
            raise ModelError(f"D has shape {D.shape}, expected (outputs, inputs) = ({q}, {m})")
        if m == 0:
            raise ModelError("the system has no input (B has 0 columns)")
        if q == 0:
            raise ModelError("the system has no output (C has 0 rows)")
        dt = None if self.dt is None else sample_time(self.dt, "dt")
        object.__setattr__(self, "A", frozen_array(A))
        object.__setattr__(self, "B", frozen_array(B))
        object.__setattr__(self, "C", frozen_array(C))
        object.__setattr__(self, "D", frozen_array(D))
        object.__setattr__(self, "dt", dt)

    @property
    def n_states(self) -> int:
        return self.A.shape[0]

    @property
    def n_inputs(self) -> int:
        return self.B.shape[1]

    @property
    def n_outputs(self) -> int:
        return self.C.shape[0]

    @property
    def is_discrete(self) -> bool:
        return self.dt is not None

    def __repr__(self) -> str:
        kind = f"dt={self.dt}" if self.is_discrete else "continuous"
        return f"StateSpace(n={self.n_states}, inputs={self.n_inputs}, outputs={self.n_outputs}, {kind})"

    def select(self, inputs: Sequence[int] | slice | None = None,
               outputs: Sequence[int] | slice | None = None) -> "StateSpace":
        """The subsystem from the chosen inputs to the chosen outputs (same states)."""
        ii = slice(None) if inputs is None else inputs
        oo = slice(None) if outputs is None else outputs
        return StateSpace(self.A, self.B[:, ii], self.C[oo, :], self.D[oo][:, ii], self.dt)

    def simulate(self, u: np.ndarray, x0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Step the discrete model.

        Args:
            u: (N, m) inputs u[0..N-1] ((N,) accepted when m == 1).
            x0: (n,) initial state (zeros if None).
        Returns:
            y: (N, q) with y[k] = C x[k] + D u[k];  x: (N+1, n) states x[0..N].
        """
        if not self.is_discrete:
            raise ModelError("simulate needs a discrete model (dt set); discretise with c2d_zoh")
        u = np.asarray(u, dtype=float)
        if u.ndim == 1 and self.n_inputs == 1:
            u = u.reshape(-1, 1)
        if u.ndim != 2 or u.shape[1] != self.n_inputs:
            raise ModelError(f"simulate: u has shape {u.shape}, expected (N, {self.n_inputs})")
        n, N = self.n_states, u.shape[0]
        x = np.zeros((N + 1, n))
        if x0 is not None:
            x0 = np.asarray(x0, dtype=float).reshape(-1)
            if x0.shape != (n,):
                raise ModelError(f"simulate: x0 has shape {x0.shape}, expected ({n},)")
            x[0] = x0
        if n:
            Bu = u @ self.B.T
            A_T = self.A.T
            for k in range(N):
                x[k + 1] = x[k] @ A_T + Bu[k]
        y = x[:N] @ self.C.T + u @ self.D.T
        return y, x


def c2d_zoh(sys: StateSpace, T: float) -> StateSpace:
    """Exact zero-order-hold discretisation at sample period ``T`` (s).

    ``expm([[A, B], [0, 0]] T) = [[Ad, Bd], [0, I]]`` (scipy.linalg.expm), so ``Ad = e^{AT}``
    and ``Bd = int_0^T e^{As} ds B``; C and D are unchanged (Section II.D: a differential
    equation fed by a zero-order hold has an equivalent difference equation, exact at the
    sample times). What ``scipy.signal.cont2discrete(..., method="zoh")`` computes (the tests
    compare the two), without importing scipy.signal (about 45 MB and 0.6 s per process).
    """
    if not isinstance(sys, StateSpace):
        raise ModelError(f"c2d_zoh: expected a StateSpace, got {type(sys).__name__}")
    if sys.is_discrete:
        raise ModelError("c2d_zoh: the model is already discrete (dt is set)")
    T = sample_time(T)
    Ad, Bd = zoh_transition(sys.A, sys.B, T)
    return StateSpace(Ad, Bd, sys.C, sys.D, T)


def zoh_transition(A: np.ndarray, B: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray]:
    """``(e^{AT}, int_0^T e^{As} ds B)`` from one matrix exponential of ``[[A, B], [0, 0]] T``."""
    A, B = np.asarray(A, dtype=float), np.asarray(B, dtype=float)
    n, m = A.shape[0], B.shape[1]
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A * T, B * T
    E = scipy.linalg.expm(M)
    return E[:n, :n], E[:n, n:]


def all_pole_filter(a: Sequence[float] | np.ndarray, x: np.ndarray) -> np.ndarray:
    """``y`` with ``a[0] y[k] + a[1] y[k-1] + ... + a[n] y[k-n] = x[k]`` along axis 0, y = 0 before k = 0.

    What ``scipy.signal.lfilter([1], a, x, axis=0)`` computes (the tests compare the two), as
    one banded lower-triangular solve (scipy.linalg.solve_banded), without importing
    scipy.signal.
    """
    a = np.asarray(a, dtype=float).reshape(-1)
    x = np.asarray(x, dtype=float)
    N, n = x.shape[0], a.size - 1
    if N == 0:
        return x.copy()
    ab = np.zeros((n + 1, N))
    for j in range(n + 1):
        ab[j, : N - j] = a[j]
    return scipy.linalg.solve_banded((n, 0), ab, x)


def series(first: StateSpace, second: StateSpace) -> StateSpace:
    """``second`` driven by the output of ``first`` (u -> first -> second -> y).

    State order [x_first; x_second].  Both continuous, or both discrete with one dt.
    """
    if first.n_outputs != second.n_inputs:
        raise ModelError(
            f"series: first has {first.n_outputs} outputs but second has {second.n_inputs} inputs")
    if first.is_discrete != second.is_discrete:
        raise ModelError("series: cannot connect a continuous and a discrete model")
    dt = same_dt(first, second, what="series") if first.is_discrete else None
    n1, n2 = first.n_states, second.n_states
    A = block_matrix([first.A, np.zeros((n1, n2))], [second.B @ first.C, second.A])
    B = np.vstack([first.B, second.B @ first.D])
    C = np.hstack([second.D @ first.C, second.C])
    D = second.D @ first.D
    return StateSpace(A, B, C, D, dt)
