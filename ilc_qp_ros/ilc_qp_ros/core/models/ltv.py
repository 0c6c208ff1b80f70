"""Linear time-varying (LTV) closed loops and their lifting: a coupled arm linearised along a trajectory.

A multi-joint arm's dynamics M(q) q'' + C(q, q') q' + g(q) = u are nonlinear; linearised
along the desired motion, the closed loop (each joint's digital controller, actuator lag and
the coupled links) is a linear system whose matrices change from sample to sample::

    x[k+1]    = A[k] x[k] + B[k] r[k]        k = 0 .. N-1
    [y; z][k] = C[k] x[k] + D[k] r[k]        k = 0 .. N

(x, r, y, z deviations from the nominal run; y the tracked joint angles, z the constrained
signals, e.g. the applied torques). The lifted model of one trial is the same
``lifting.LiftedModel`` as for a time-invariant loop (Eqs. 2-5, 24 with the Markov parameters
made time-varying), so every learning law accepts it unchanged:

    P[block (k, j)] = C[s] Phi(s, j+1) B[j]  (s = k + d > j),   D[s] (s = j),   0 (s < j)

with Phi(s, t) = A[s-1] ... A[t] (Phi(t, t) = I) and s = k + d the sample of row block k
(d the relative degree: 1 when C[k+1] B[k] != 0, rows y(1..p) as Eq. 3; z channels at their
offsets, 0 with feedthrough from r, else 1, as ``models.loops`` and ``lifting`` define them).
With constant matrices this is exactly ``lifting.lift`` of the time-invariant loop.

Shapes follow the time-major stacking of ``lifting``: r[k*m + j] is channel j at sample k.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from .statespace import ModelError, StateSpace, channel_names, frozen_array, sample_time

if TYPE_CHECKING:
    from ..lifting import LiftedModel

__all__ = ["LTVSystem", "lift_ltv"]


def _array3(value: Any, name: str, shape: tuple[int | None, int | None, int | None], meaning: str) -> np.ndarray:
    """A finite 3-D float array whose axes match ``shape`` (None = any); errors name the array."""
    a = np.asarray(value, dtype=float)
    want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
    if a.ndim != 3 or any(s is not None and a.shape[i] != s for i, s in enumerate(shape)):
        raise ModelError(f"LTVSystem.{name} has shape {a.shape}, expected {meaning} = {want}")
    if not np.all(np.isfinite(a)):
        raise ModelError(f"LTVSystem.{name} contains NaN or inf")
    return a


@dataclass(frozen=True, eq=False)
class LTVSystem:
    """A discrete linear time-varying system over N steps, outputs [y (ny); z (nz)].

    ``x[k+1] = A[k] x[k] + B[k] r[k]`` (k = 0..N-1), ``[y; z][k] = C[k] x[k] + D[k] r[k]``
    (k = 0..N; r[N] does not exist, so D[N] multiplies nothing).

    Attributes:
        A: (N, n, n); B: (N, n, m); C: (N+1, ny+nz, n); D: (N+1, ny+nz, m) or None (zeros).
        ny: tracked outputs (the first ny rows of C, D); the remaining rows are constrained.
        dt: sample period T (s).
        z_names: one name per constrained signal (default "z[i]").
        z_offsets: per z channel, 0 (rows z(0..p-1): feedthrough from r) or 1 (rows z(1..p));
            None: 0 where D[0..N-1] has a non-zero entry in that row, else 1.

    Arrays are stored as read-only float copies; a wrong shape raises ModelError naming the
    array, its shape and the expected one.  Build from a linearisation's arrays with
    :meth:`from_arrays`.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray  # None accepted: zeros, in __post_init__
    ny: int
    dt: float
    z_names: tuple[str, ...] = ()
    z_offsets: tuple[int, ...] | None = None

    def __post_init__(self) -> None:
        A = np.asarray(self.A, dtype=float)
        if A.ndim != 3 or A.shape[0] < 1 or A.shape[1] != A.shape[2]:
            raise ModelError(f"LTVSystem.A has shape {A.shape}, expected (N, n, n) with N >= 1")
        A = _array3(A, "A", (None, None, None), "(N, n, n)")
        N, n = A.shape[0], A.shape[1]
        B = _array3(self.B, "B", (N, n, None), "(N, n, m)")
        m = B.shape[2]
        if m == 0:
            raise ModelError("LTVSystem.B has no input column (m = 0)")
        C = _array3(self.C, "C", (N + 1, None, n), "(N+1, q, n)")
        q = C.shape[1]
        D = np.zeros((N + 1, q, m)) if self.D is None else _array3(self.D, "D", (N + 1, q, m), "(N+1, q, m)")
        ny = int(self.ny)
        if ny != self.ny or not 1 <= ny <= q:
            raise ModelError(f"LTVSystem.ny = {self.ny!r} must be an integer in 1..{q} (the rows of C)")
        nz = q - ny
        names = tuple(self.z_names) if self.z_names else channel_names("z", nz) if nz else ()
        if len(names) != nz:
            raise ModelError(f"LTVSystem: {len(names)} z_names for {nz} constrained outputs")
        Dz = D[:N, ny:, :]
        if self.z_offsets is None:
            offs = tuple(0 if np.any(Dz[:, i] != 0.0) else 1 for i in range(nz))
        else:
            offs = tuple(int(o) for o in self.z_offsets)
            if len(offs) != nz or any(o not in (0, 1) for o in offs):
                raise ModelError(f"LTVSystem: z_offsets {self.z_offsets} must be {nz} values in (0, 1)")
            for i, o in enumerate(offs):
                if o == 1 and np.any(Dz[:, i] != 0.0):
                    raise ModelError(f"LTVSystem: z channel {names[i]!r} has feedthrough from r, so its offset "
                                     "must be 0 (rows z(0..p-1))")
        for key, val in (("A", A), ("B", B), ("C", C), ("D", D)):
            object.__setattr__(self, key, frozen_array(val))
        object.__setattr__(self, "ny", ny)
        object.__setattr__(self, "dt", sample_time(self.dt, "LTVSystem.dt"))
        object.__setattr__(self, "z_names", names)
        object.__setattr__(self, "z_offsets", offs)

    @classmethod
    def from_arrays(cls, A: Any, B: Any, Cy: Any, Cz: Any = None, Dz: Any = None, dt: float | None = None, *,
                    z_names: tuple[str, ...] = ()) -> "LTVSystem":
        """From a linearisation along a trajectory (the multi-joint contract's arrays).

        Args:
            A: (N, nx, nx), B: (N, nx, m): x[k+1] = A[k] x[k] + B[k] dr[k].
            Cy: (N+1, ny, nx): dy[k] = Cy[k] x[k] (no feedthrough to the tracked output).
            Cz: (N+1, nz, nx) and Dz: (N+1, nz, m) (None: zeros): dz[k] = Cz[k] x[k] + Dz[k] dr[k];
                Cz None: no constrained signal.
            dt: sample period (s).
            z_names: names of the constrained signals (default "z[i]").
        """
        if dt is None:
            raise ModelError("LTVSystem.from_arrays: dt (the sample period, s) is required")
        A = np.asarray(A, dtype=float)
        B = np.asarray(B, dtype=float)
        if A.ndim != 3 or B.ndim != 3:
            raise ModelError(f"LTVSystem.from_arrays: A has shape {A.shape} and B {B.shape}, expected "
                             "(N, nx, nx) and (N, nx, m)")
        N, nx, m = A.shape[0], A.shape[1], B.shape[2]
        Cy = _array3(Cy, "Cy", (N + 1, None, nx), "(N+1, ny, nx)")
        if Cz is None:
            if Dz is not None:
                raise ModelError("LTVSystem.from_arrays: Dz given without Cz")
            Cz = np.zeros((N + 1, 0, nx))
        Cz = _array3(Cz, "Cz", (N + 1, None, nx), "(N+1, nz, nx)")
        nz = Cz.shape[1]
        Dz = np.zeros((N + 1, nz, m)) if Dz is None else _array3(Dz, "Dz", (N + 1, nz, m), "(N+1, nz, m)")
        ny = Cy.shape[1]
        C = np.concatenate([Cy, Cz], axis=1)
        D = np.concatenate([np.zeros((N + 1, ny, m)), Dz], axis=1)
        return cls(A, B, C, D, ny=ny, dt=dt, z_names=tuple(z_names))

    # ---- sizes ---------------------------------------------------------------------
    @property
    def N(self) -> int:
        """Steps: A[0..N-1], outputs at samples 0..N."""
        return self.A.shape[0]

    @property
    def n_states(self) -> int:
        return self.A.shape[1]

    @property
    def m(self) -> int:
        """Reference channels."""
        return self.B.shape[2]

    @property
    def nz(self) -> int:
        return self.C.shape[1] - self.ny

    def __repr__(self) -> str:
        return (f"LTVSystem(N={self.N}, n={self.n_states}, m={self.m}, ny={self.ny}, nz={self.nz}, "
                f"dt={self.dt})")

    # ---- use -----------------------------------------------------------------------
    def simulate(self, r: Any, x0: Any = None) -> tuple[np.ndarray, np.ndarray]:
        """Step the system: r (N', m) with N' <= N (samples past N' are zero), x0 (n,) or None.

        Returns (outputs (N+1, ny+nz) = C[k] x[k] + D[k] r[k], states (N+1, n)).
        """
        N, n, m = self.N, self.n_states, self.m
        rv = np.asarray(r, dtype=float)
        if rv.ndim == 1 and m == 1:
            rv = rv.reshape(-1, 1)
        if rv.ndim != 2 or rv.shape[1] != m or rv.shape[0] > N:
            raise ModelError(f"LTVSystem.simulate: r has shape {rv.shape}, expected (N' <= {N}, {m})")
        u = np.zeros((N + 1, m))
        u[: rv.shape[0]] = rv
        x = np.zeros((N + 1, n))
        if x0 is not None:
            x0v = np.asarray(x0, dtype=float).reshape(-1)
            if x0v.shape != (n,):
                raise ModelError(f"LTVSystem.simulate: x0 has shape {np.shape(x0)}, expected ({n},)")
            x[0] = x0v
        Bu = np.einsum("knm,km->kn", self.B, u[:N])
        for k in range(N):
            x[k + 1] = self.A[k] @ x[k] + Bu[k]
        out = np.einsum("kqn,kn->kq", self.C, x) + np.einsum("kqm,km->kq", self.D, u)
        return out, x

    def frozen(self, k: int) -> StateSpace:
        """The time-invariant system with the matrices of step k (A[k], B[k], C[k], D[k])."""
        if not 0 <= int(k) < self.N:
            raise ModelError(f"LTVSystem.frozen: step {k} outside 0..{self.N - 1}")
        k = int(k)
        return StateSpace(self.A[k], self.B[k], self.C[k], self.D[k], self.dt)

    def relative_degree(self, *, rtol: float | None = None) -> int:
        """Smallest d with a non-zero r(k) -> y(k+d) block at some step (0 with feedthrough to y).

        A block counts as zero when its entries are below ``rtol`` (default
        ``lifting.ZERO_RTOL``) times ||C[k+d]|| ||Phi(k+d, k+1) B[k]||, the size it could have
        (roundoff of a structurally zero product); then every lower-order block is zero at every
        step and the shifted lifting is exact.  Raises ModelError if r has no effect on y.
        """
        from ..lifting import ZERO_RTOL

        tol = ZERO_RTOL if rtol is None else float(rtol)
        ny, N = self.ny, self.N
        if np.any(self.D[:N, :ny] != 0.0):
            return 0
        X = self.B.copy()                           # X[k] = Phi(k+d, k+1) B[k], k = 0..N-d
        Cn = np.linalg.norm(self.C[:, :ny], axis=(1, 2))
        for d in range(1, min(N, self.n_states + 1) + 1):
            h = np.einsum("kqn,knm->kqm", self.C[d:, :ny], X)
            bound = tol * Cn[d:] * np.linalg.norm(X, axis=(1, 2))
            if np.any(np.max(np.abs(h), axis=(1, 2)) > bound):
                return d
            X = np.einsum("kab,kbm->kam", self.A[d:], X[:-1])
        raise ModelError("LTVSystem.relative_degree: the reference has no effect on y within the horizon")


def lift_ltv(system: LTVSystem, p: int, x0: Any = None, *, relative_degree: int | None = None,
             r_nominal: Any = None, y_nominal: Any = None, z_nominal: Any = None) -> "LiftedModel":
    """Lift an LTV system over one trial of p reference samples: the ``lifting.LiftedModel``.

    Args:
        system: the LTVSystem (N steps).
        p: reference samples r(0..p-1), 1 <= p <= N + 1 - max(d, z offsets).
        x0: (n,) state at k = 0 for the free responses (zeros if None).
        relative_degree: the y offset d (default ``system.relative_degree()``).
        r_nominal, y_nominal, z_nominal: a nominal run to linearise about (all or none):
            r_nominal (p, m) (or (p*m,)), y_nominal (N+1, ny) and z_nominal (N+1, nz) at samples
            0..N.  The model is then affine in the absolute reference:
            y = y_nominal + P (r - r_nominal) + (free response of x0), z likewise, i.e.
            y_free = y_nominal[rows] - P r_nominal + free response.
    Returns:
        LiftedModel with P (p*ny, p*m), Pz (p*nz, p*m) built from the time-varying Markov
        parameters C[s] Phi(s, j+1) B[j] (module docstring), y_free, z_free.

    Cost: one pass over the samples s; at each, Phi(s, j+1) B[j] for all j < s is one product
    (s*m, n) x (n, n) and the output rows one (s*m, n) x (n, q): O(p^2 n (n + q) m) flops in
    2p BLAS calls, with memory for P, Pz and two (p*m, n) buffers.
    """
    from ..lifting import LiftedModel, LiftingError

    p, d, z_offs = trial_layout(system, p, relative_degree, LiftingError, "lift_ltv")
    n, m, ny, nz = system.n_states, system.m, system.ny, system.nz
    o_max = max((d,) + z_offs)
    x0v = initial_state(x0, n, LiftingError)

    A, B, C, D = system.A, system.B, system.C, system.D
    S = p - 1 + o_max                                  # last output sample needed
    P = np.zeros((p * ny, p * m))
    Pz = np.zeros((p * nz, p * m))
    groups = [(o, np.flatnonzero(np.asarray(z_offs) == o)) for o in (0, 1)]
    groups = [(o, idx) for o, idx in groups if idx.size]
    # XT[j*m + l] = (Phi(s, j+1) B[j])[:, l] for j < s: row-major, so that the propagation
    # XT <- XT A[s]' and the output rows (XT C[s]')' work on contiguous leading rows
    XT = np.zeros((p * m, n))
    XTn = np.zeros((p * m, n))
    for s in range(S + 1):
        w = min(s, p) * m                              # columns of the r(j), j < s, that reach sample s
        out = XT[:w] @ C[s].T                          # (w, q): row j*m + l is the effect of r_l(j)
        k = s - d
        if 0 <= k < p:
            if w:
                P[k * ny:(k + 1) * ny, :w] = out[:, :ny].T
            if s < p:
                P[k * ny:(k + 1) * ny, s * m:(s + 1) * m] += D[s, :ny]
        for o, idx in groups:
            k = s - o
            if 0 <= k < p:
                rows = k * nz + idx
                if w:
                    Pz[rows, :w] = out[:, ny + idx].T
                if s < p and o == 0:
                    Pz[rows, s * m:(s + 1) * m] += D[s, ny + idx]
        if s < S:
            if w:
                np.matmul(XT[:w], A[s].T, out=XTn[:w])
                XT, XTn = XTn, XT
            if s < p:
                XT[s * m:(s + 1) * m] = B[s].T
    y_free, z_free = free_and_nominal(system, p, d, z_offs, x0v, lambda r: (P @ r, Pz @ r), r_nominal, y_nominal,
                                      z_nominal, error=LiftingError)
    return LiftedModel(p=p, m=m, ny=ny, nz=nz, P=P, Pz=Pz, y_free=y_free, z_free=z_free, z_names=system.z_names,
                       y_offset=d, z_offsets=z_offs, dt=system.dt, x0=x0v)



def trial_layout(system: Any, p: Any, relative_degree: int | None, error: type[Exception], what: str
                 ) -> tuple[int, int, tuple[int, ...]]:
    """(p, the y offset d, the z offsets) of a trial of ``system``, checked (``error`` names ``what``).

    The input checks of every model of a time-varying trial (``lift_ltv``, ``sparse_ltv``): an
    LTVSystem, p a positive integer with its samples inside the system's steps, d detected
    (``LTVSystem.relative_degree``) or given (>= 0), no feedthrough to y when d > 0.
    """
    if not isinstance(system, LTVSystem):
        raise error(f"{what}: expected an LTVSystem, got {type(system).__name__}")
    if isinstance(p, bool) or int(p) != p or p < 1:
        raise error(f"{what}: p must be a positive integer, got {p!r}")
    p = int(p)
    N, ny = system.N, system.ny
    if relative_degree is None:
        try:
            d = system.relative_degree()
        except ModelError as exc:
            raise error(f"{what}: {exc}") from None
    else:
        d = int(relative_degree)
        if d < 0:
            raise error(f"{what}: relative_degree must be >= 0, got {relative_degree}")
    offs = tuple(system.z_offsets or ())
    o_max = max((d,) + offs)
    if p > N + 1 - o_max or p > N:
        raise error(f"{what}: p = {p} needs samples up to {p - 1 + o_max} and steps r(0..{p - 1}); "
                    f"the system has N = {N} steps (p <= {min(N, N + 1 - o_max)})")
    if d > 0 and np.any(system.D[:p, :ny] != 0.0):
        raise error(f"{what}: relative_degree={d} but y has feedthrough from r (D != 0)")
    return p, d, offs

def free_and_nominal(system: LTVSystem, p: int, d: int, z_offsets: tuple[int, ...], x0: Any,
                     response: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], r_nominal: Any, y_nominal: Any,
                     z_nominal: Any, *, error: type[ValueError]) -> tuple[np.ndarray, np.ndarray]:
    """(y_free (p*ny,), z_free (p*nz,)) of a lifted LTV model, both formulations (``lift_ltv``).

    The response to x0 with r = 0, at the rows' samples (y: d..d+p-1, z channel i:
    o_i..o_i+p-1), plus, with a nominal run, its samples minus ``response(r_nominal)``
    (= (P r_nominal, Pz r_nominal)).  ``error`` is the exception raised for bad arguments.
    """
    N, n, m, ny, nz = system.N, system.n_states, system.m, system.ny, system.nz
    out, _ = system.simulate(np.zeros((0, m)), initial_state(x0, n, error))

    def rows(samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        zs = np.stack([samples[o:o + p, ny + i] for i, o in enumerate(z_offsets)], axis=1) if nz \
            else np.zeros((p, 0))
        return samples[d:d + p, :ny].reshape(-1), zs.reshape(-1)

    y_free, z_free = rows(out)
    if r_nominal is None and y_nominal is None and z_nominal is None:
        return y_free, z_free
    if r_nominal is None or y_nominal is None or (nz and z_nominal is None):
        raise error("give r_nominal, y_nominal and z_nominal together (the nominal run)")
    rn = np.asarray(r_nominal, dtype=float)
    if rn.size != p * m or not np.all(np.isfinite(rn)):
        raise error(f"r_nominal has shape {rn.shape}, expected ({p}, {m}) and finite")
    yn = np.asarray(y_nominal, dtype=float)
    if yn.shape != (N + 1, ny):
        raise error(f"y_nominal has shape {yn.shape}, expected ({N + 1}, {ny}) (samples 0..N)")
    zn = np.zeros((N + 1, nz)) if not nz else np.asarray(z_nominal, dtype=float)
    if zn.shape != (N + 1, nz):
        raise error(f"z_nominal has shape {zn.shape}, expected ({N + 1}, {nz}) (samples 0..N)")
    dy, dz = response(rn.reshape(-1))
    ny_rows, nz_rows = rows(np.concatenate([yn, zn], axis=1))
    return y_free + ny_rows - dy, z_free + nz_rows - dz


def initial_state(x0: Any, n: int, error: type[ValueError]) -> np.ndarray:
    """x0 as a finite (n,) vector (zeros if None), else ``error``."""
    x0v = np.zeros(n) if x0 is None else np.asarray(x0, dtype=float).reshape(-1)
    if x0v.shape != (n,) or not np.all(np.isfinite(x0v)):
        raise error(f"x0 has shape {np.shape(x0)}, expected ({n},) and finite")
    return x0v
