"""The lifted trial model without dense matrices, for long trials (the sparse formulation).

The condensed QP of Eqs. (16)-(17) / (28)-(29) has the step delta r as its only variable;
its Hessian H = sI + P_D'P_D and the constraint rows Pz (Eqs. 27, 31, 40) are dense
p x p matrices: O(p^2) memory and O(p^3) set-up. The sparse formulation keeps the closed
loop's trajectory as variables instead, linked by its difference equation:

    variables   v = [dr (p*m); dx(1), ..., dx(K) (K*n)]       (trial-to-trial changes)
    dynamics    dx(t+1) = A dx(t) + B dr(t),  t = 0..K-1,     dx(0) = G dr(0)
                (dr(t) = 0 for t >= p; G = ClosedLoop.r0_to_x0, usually 0)
    outputs     dy(row k) = C_y dx(k+d) + D_y dr(k+d)          (the rows of P, Eq. 5/24)
                dz(row k) = C_z dx(k+o) + D_z dr(k+o)          (the rows of Pz, per signal offset o)

Eliminating dx gives back exactly the lifted matrices (dy = P dr, dz = Pz dr). Every matrix
here is scipy.sparse with O(p) nonzeros (no dense p x p array is ever formed). The law on
this formulation is ``laws.SparseQuadraticCostILC``.

The QP's variables (:class:`QPRows`). The states above are the model's own (``response``
and ``adjoint`` use them); the QP uses a smaller equivalent: the *filtered reference*
w = a(q)^-1 dr, with a(q) = det(qI - A) the loop's characteristic polynomial. Every
transfer function of the loop from dr is b(q)/a(q) with the same a, so

    dr(t) = a(q) w(t) = sum_j a_j w(t-j),    dy, dz(t) = b(q) w(t) = sum_j b_j w(t-j)

(b_j = sum_i a_i h_(j-i), h the Markov parameters D, CB, CAB, ...), with w(t) = 0 for
t < 0 and, after the trial (dr(t) = 0, t = p..K), w(t) = -sum_(j>=1) a_j w(t-j) substituted.
Every row has at most n + 1 nonzeros: p*m variables and no equality rows instead of
p*m + K*n variables and K*n dynamics rows, so an exact KKT solve of the QP is about seven
times smaller for the 4-state reference loop. The map is exact for x(0) = 0 (no ``r0_to_x0``); it is checked
against the state-space response at set-up and not used (the states are) when it does not
reproduce it to ``FILTERED_RTOL`` (an ill-conditioned characteristic polynomial). Its rows
are badly scaled for interior-point and first-order methods (a z row is a high-gain
difference of w: Clarabel stops with "insufficient progress" on it), so the law uses it for
the exact active-set backends only and gives the others the states.

Shapes follow lifting.LiftedModel: vectors are time-major (row k*ny + i is output i at
sample k + d; row k*nz + i is constrained signal i at sample k + o_i).

* :class:`SparseTrialModel` -- the banded structure: ``response`` (= P dr, Pz dr by one
  banded solve), ``adjoint`` (= P' w, Pz' w), ``free_response``, the state rows
  (``E_dyn``, ``S_y``, ``S_z``) and the QP's rows (``qp_rows``: ``filtered_rows`` or ``state_rows``);
* :class:`SparseLiftedModel` -- a SparseTrialModel with the free response from x(0): the
  counterpart of ``lifting.LiftedModel`` (``predict(r) = (P r + y_free, Pz r + z_free)``).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from . import lifting
from .models import ClosedLoop, all_pole_filter

__all__ = ["FILTERED_RTOL", "QPRows", "SparseFormulationError", "SparseLiftedModel", "SparseTrialModel"]

#: The filtered-reference rows are used only when they reproduce the state-space response of
#: a test input to this relative accuracy (measured: 3e-12 on the reference loop, p = 10^3..10^5).
FILTERED_RTOL = 1e-10


class SparseFormulationError(ValueError):
    """Bad input to the sparse formulation's model (loop, p, shapes)."""


@dataclass(frozen=True)
class QPRows:
    """The rows a sparse QP is built from, in its variable v (see the module docstring).

    kind: "filtered" (v = w, the filtered reference) or "states" (v = [dr; dx]).
    n_var: variables. E: (n_eq, n_var) equality rows (E v = 0). S_y: (p*ny, n_var),
    S_z: (p*nz, n_var), S_r: (p*m, n_var): dy = S_y v, dz = S_z v, dr = S_r v.
    check: relative error of the rows against the state-space response at set-up.
    """

    kind: str
    n_var: int
    E: sp.csr_matrix
    S_y: sp.csr_matrix
    S_z: sp.csr_matrix
    S_r: sp.csr_matrix
    check: float = 0.0


class SparseTrialModel:
    """A closed loop over one trial of p reference samples, kept as banded sparse matrices.

    The counterpart of ``lifting.lift(cl, p)`` without the dense Toeplitz matrices:
    ``response(dr)`` returns (P dr, Pz dr) and ``adjoint(wy, wz)`` returns P' wy + Pz' wz,
    both in O(p) by one banded triangular solve of the block-bidiagonal dynamics matrix
    (LAPACK dtbtrs: it is already triangular, nothing to factorise).

    Args:
        loop: a ``models.ClosedLoop`` (inputs [r; disturbances], outputs [y; z]).
        p: reference samples per trial (>= 1).
        relative_degree: the y offset d (default: detected as ``lifting.lift`` does).

    Attributes:
        p, m, ny, nz, n (closed-loop states), K (state samples kept as variables),
        y_offset (d), z_offsets, z_names, dt.
        n_r = p*m, n_x = K*n, n_var = n_r + n_x.
        E_dyn: (K*n, n_var) the dynamics rows [-Er, Ex] (E_dyn v = 0).
        S_y: (p*ny, n_var) and S_z: (p*nz, n_var) output rows (dy = S_y v, dz = S_z v).
    """

    def __init__(self, loop: Any, p: int, *, relative_degree: int | None = None) -> None:
        if not isinstance(loop, ClosedLoop):
            raise SparseFormulationError(f"SparseTrialModel: expected a ClosedLoop, got {type(loop).__name__}")
        if isinstance(p, bool) or int(p) != p or p < 1:
            raise SparseFormulationError(f"SparseTrialModel: p must be a positive integer, got {p!r}")
        p = int(p)
        s = loop.system
        n, m, ny, nz = s.n_states, loop.m, loop.ny, loop.nz
        A, B = s.A, s.B[:, :m]
        C, D = s.C, s.D[:, :m]
        if relative_degree is None:
            try:
                d = lifting.relative_degree(loop.y_system)
            except lifting.LiftingError as exc:
                raise SparseFormulationError(f"SparseTrialModel: {exc}") from None
        else:
            d = int(relative_degree)
        if d < 0:
            raise SparseFormulationError(f"relative_degree must be >= 0, got {relative_degree}")
        if d > 0 and np.any(D[:ny] != 0.0):
            raise SparseFormulationError(f"relative_degree={d} but y has direct feedthrough from r (D_y != 0)")
        offs = tuple(loop.z_offsets)
        self.loop = loop
        self.p, self.m, self.ny, self.nz, self.n = p, m, ny, nz, n
        self.y_offset, self.z_offsets, self.z_names = d, offs, tuple(loop.z_names)
        self.dt = loop.dt
        K = max((p - 1 + d,) + tuple(p - 1 + o for o in offs))
        self.K = K
        self.n_r, self.n_x = p * m, K * n
        self.n_var = self.n_r + self.n_x
        G = loop.r0_to_x0
        self._G = None if G is None or not np.any(G) else np.asarray(G, dtype=float)

        # dynamics: x(t) - A x(t-1) - B r(t-1) = 0 for t = 1..K; x(0) = G r(0)
        Er = sp.kron(sp.eye(K, p), B, format="csr") if K else sp.csr_matrix((0, p * m))
        if self._G is not None and K:
            Er = Er + sp.kron(_unit(K, p, 0, 0), A @ self._G, format="csr")
        self.Er = Er.tocsr()
        # Ex is lower triangular with a unit diagonal and 2n-1 subdiagonals: its solves are
        # LAPACK banded triangular solves (dtbtrs), no factorisation (and none of its memory);
        # only its band is kept (Ex itself is rebuilt for E_dyn, which the filtered QP does not use)
        self._band = self._lower_band(self.Ex, 2 * n - 1) if K else None
        # the output rows, split into their dr and dx parts (S_y, S_z, E_dyn are built from
        # them when asked for: the QP in the states needs them, the filtered one does not)
        Sy = self._output_rows(C[:ny], D[:ny], d)
        if nz:
            per = [self._output_rows(C[ny + i:ny + i + 1], D[ny + i:ny + i + 1], offs[i]) for i in range(nz)]
            stacked = sp.vstack(per, format="csr")            # channel-major rows i*p + k
            perm = (np.arange(p)[:, None] + p * np.arange(nz)[None, :]).reshape(-1)
            Sz = stacked[perm]                                 # time-major rows k*nz + i
        else:
            Sz = sp.csr_matrix((0, self.n_var))
        self._Syr, self._Syx = Sy[:, :self.n_r].tocsr(), Sy[:, self.n_r:].tocsr()
        self._Szr, self._Szx = Sz[:, :self.n_r].tocsr(), Sz[:, self.n_r:].tocsr()

    @property
    def Ex(self) -> sp.csc_matrix:
        """(K*n, K*n) the state part of the dynamics rows: x(t) - A x(t-1) (built when asked for)."""
        K, n = self.K, self.n
        if not K:
            return sp.csc_matrix((0, 0))
        A = self.loop.system.A
        return (sp.identity(K * n, format="csr") - sp.kron(sp.eye(K, k=-1), A, format="csr")).tocsc()

    @functools.cached_property
    def E_dyn(self) -> sp.csr_matrix:
        """(K*n, n_var) the dynamics rows [-Er, Ex] (E_dyn v = 0)."""
        return sp.hstack([-self.Er, self.Ex], format="csr")

    @functools.cached_property
    def S_y(self) -> sp.csr_matrix:
        """(p*ny, n_var) output rows: dy = S_y v."""
        return sp.hstack([self._Syr, self._Syx], format="csr")

    @functools.cached_property
    def S_z(self) -> sp.csr_matrix:
        """(p*nz, n_var) constrained-signal rows: dz = S_z v."""
        return sp.hstack([self._Szr, self._Szx], format="csr")

    @staticmethod
    def _lower_band(M: sp.spmatrix, kd: int) -> np.ndarray:
        """M (lower triangular, bandwidth kd) in LAPACK's lower band storage: ab[i - j, j] = M[i, j]."""
        coo = M.tocoo()
        ab = np.zeros((kd + 1, M.shape[0]), order="F")
        ab[coo.row - coo.col, coo.col] = coo.data
        return ab

    def _solve_ex(self, rhs: np.ndarray, transpose: bool = False) -> np.ndarray:
        from scipy.linalg import lapack

        x, info = lapack.dtbtrs(self._band, rhs.reshape(-1, 1), uplo="L", trans="T" if transpose else "N")
        if info != 0:
            raise SparseFormulationError(f"dynamics solve failed (LAPACK dtbtrs info {info})")
        return x.reshape(-1)

    def _output_rows(self, Co: np.ndarray, Do: np.ndarray, o: int) -> sp.csr_matrix:
        """Rows k = 0..p-1 of C_o x(k+o) + D_o r(k+o) as a (p*q, n_var) sparse matrix."""
        p, K, m = self.p, self.K, self.m
        Sr = sp.kron(sp.eye(p, p, k=o), Do, format="csr") if np.any(Do) else sp.csr_matrix((p * Co.shape[0], p * m))
        if o == 0 and self._G is not None:
            Sr = Sr + sp.kron(_unit(p, p, 0, 0), Co @ self._G, format="csr")
        Sx = sp.kron(sp.eye(p, K, k=o - 1), Co, format="csr") if K else sp.csr_matrix((p * Co.shape[0], 0))
        return sp.hstack([Sr, Sx], format="csr")

    # ---- the QP's rows ----------------------------------------------------------------
    def qp_rows(self, filtered: bool = True) -> QPRows:
        """The rows of the sparse QP: the filtered reference when asked for and exact, else the states."""
        rows = self.filtered_rows if filtered else None
        return rows if rows is not None else self.state_rows

    @functools.cached_property
    def state_rows(self) -> QPRows:
        """The QP's rows in the state variables v = [dr; dx(1..K)]."""
        step = sp.hstack([sp.identity(self.n_r, format="csr"), sp.csr_matrix((self.n_r, self.n_x))], format="csr")
        return QPRows("states", self.n_var, self.E_dyn, self.S_y, self.S_z, step)

    @functools.cached_property
    def filtered_rows(self) -> QPRows | None:
        """The QP's rows in the filtered reference w = a(q)^-1 dr, or None where they do not apply
        (a reset that depends on r(0)) or do not reproduce the state-space response."""
        if self._G is not None or self.n == 0:
            return None
        s = self.loop.system
        p, m, n, K = self.p, self.m, self.n, self.K
        q = self.ny + self.nz
        A, B, C, D = s.A, s.B[:, :m], s.C, s.D[:, :m]
        a = np.real(np.poly(A))                           # a_0 = 1
        h = [D]
        M = B
        for _ in range(n):
            h.append(C @ M)
            M = A @ M
        b = [sum(a[i] * h[j - i] for i in range(j + 1)) for j in range(n + 1)]   # (q, m) each
        N = K + 1                                          # w(0..K)
        R = sp.csr_matrix((N * m, N * m))
        Y = sp.csr_matrix((N * q, N * m))
        for j in range(n + 1):
            shift = sp.eye(N, N, k=-j, format="csr")
            R = R + sp.kron(shift, a[j] * np.eye(m), format="csr")
            if np.any(b[j]):
                Y = Y + sp.kron(shift, b[j], format="csr")
        rows_y = ((np.arange(p)[:, None] + self.y_offset) * q + np.arange(self.ny)[None, :]).reshape(-1)
        rows_z = ((np.arange(p)[:, None] + np.asarray(self.z_offsets, dtype=int)[None, :]) * q
                  + self.ny + np.arange(self.nz)[None, :]).reshape(-1)
        # w(t) for t = p..K follows from a(q) w(t) = 0: substituted, so that the variables are
        # w(0..p-1) only and the QP has no equality rows
        # (the rows after the trial only involve the last n samples: a small dense recursion)
        tail = max(0, p - n)
        last = np.zeros((N * m, (p - tail) * m))          # w(t) in terms of w(tail..p-1)
        last[tail * m: p * m] = np.eye((p - tail) * m)
        for t in range(p, N):
            for j in range(1, n + 1):
                if t - j >= tail:
                    last[t * m:(t + 1) * m] -= a[j] * last[(t - j) * m:(t - j + 1) * m]
        extra = sp.csr_matrix(last[p * m:])
        extra = sp.hstack([sp.csr_matrix(((N - p) * m, tail * m)), extra], format="csr")
        sub = sp.vstack([sp.identity(p * m, format="csr"), extra], format="csr")
        Y = Y.tocsr()
        R = R.tocsr()
        rows = QPRows("filtered", p * m, sp.csr_matrix((0, p * m)), (Y[rows_y] @ sub).tocsr(),
                      (Y[rows_z] @ sub).tocsr() if self.nz else sp.csr_matrix((0, p * m)),
                      R[: p * m, : p * m].tocsr())
        # the check: a test input through both maps (w from dr by the recursion a(q) w = dr)
        dr = np.cos(0.37 * np.arange(p * m)) + np.sin(1.3 * np.arange(p * m) ** 1.1)
        w = all_pole_filter(a, dr.reshape(p, m)).reshape(-1)
        dy, dz = self.response(dr)
        err = float(np.max(np.abs(rows.S_r @ w - dr))) / float(np.max(np.abs(dr)))
        for got, ref in ((rows.S_y @ w, dy), (rows.S_z @ w, dz)):
            if ref.size:
                err = max(err, float(np.max(np.abs(got - ref))) / max(float(np.max(np.abs(ref))), 1e-300))
        if not err <= FILTERED_RTOL:
            return None
        return QPRows(rows.kind, rows.n_var, rows.E, rows.S_y, rows.S_z, rows.S_r, err)

    # ---- maps ------------------------------------------------------------------------
    def states(self, dr: np.ndarray) -> np.ndarray:
        """dx(1..K) stacked (K*n,) for a reference change dr (p*m,): one banded solve."""
        dr = self._vec(dr, self.n_r, "dr")
        if self._band is None:
            return np.zeros(0)
        return self._solve_ex(self.Er @ dr)

    def response(self, dr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P dr (p*ny,), Pz dr (p*nz,)), the changes of y and z (Eqs. 6, 27/31/40), O(p)."""
        dr = self._vec(dr, self.n_r, "dr")
        X = self.states(dr)
        return self._Syr @ dr + self._Syx @ X, self._Szr @ dr + self._Szx @ X

    def adjoint(self, wy: np.ndarray | None = None, wz: np.ndarray | None = None) -> np.ndarray:
        """P' wy + Pz' wz, (p*m,), by the transposed banded solve (adjoint recursion), O(p)."""
        out = np.zeros(self.n_r)
        ux = np.zeros(self.n_x)
        if wy is not None:
            wy = self._vec(wy, self.p * self.ny, "wy")
            out += self._Syr.T @ wy
            ux += self._Syx.T @ wy
        if wz is not None:
            wz = self._vec(wz, self.p * self.nz, "wz")
            out += self._Szr.T @ wz
            ux += self._Szx.T @ wz
        if self._band is not None and np.any(ux):
            out += self.Er.T @ self._solve_ex(ux, transpose=True)
        return out

    def free_response(self, x0: np.ndarray | None = None,
                      disturbance: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(y_free (p*ny,), z_free (p*nz,)): the outputs with r = 0 (Eq. 24/36), by simulation."""
        s = self.loop.system
        nd = self.loop.n_disturbances
        N = self.K + 1
        w = np.zeros((N, self.m + nd))
        if disturbance is not None:
            v = np.asarray(disturbance, dtype=float)
            if v.ndim == 1 and nd == 1:
                v = v.reshape(-1, 1)
            if nd == 0 or v.ndim != 2 or v.shape[1] != nd or v.shape[0] < N:
                raise SparseFormulationError(f"disturbance has shape {v.shape}, expected (N >= {N}, {nd})")
            w[:, self.m:] = v[:N]
        yall, _ = s.simulate(w, None if x0 is None else np.asarray(x0, dtype=float))
        d, ny = self.y_offset, self.ny
        y_free = yall[d:d + self.p, :ny].reshape(-1)
        z_free = np.zeros((self.p, self.nz))
        for i, o in enumerate(self.z_offsets):
            z_free[:, i] = yall[o:o + self.p, ny + i]
        return y_free, z_free.reshape(-1)

    def _vec(self, v: Any, n: int, name: str) -> np.ndarray:
        a = np.asarray(v, dtype=float).reshape(-1)
        if a.shape != (n,):
            raise SparseFormulationError(f"{name} has shape {np.shape(v)}, expected ({n},)")
        return a

    @property
    def nnz(self) -> int:
        """Nonzeros of the structure matrices (dynamics and output rows)."""
        return int(self.E_dyn.nnz + self.S_y.nnz + self.S_z.nnz)


class SparseLiftedModel(SparseTrialModel):
    """A SparseTrialModel with the free response from x(0): the lifted model's interface without P, Pz.

    Attributes (besides SparseTrialModel's): y_free (p*ny,), z_free (p*nz,) the free
    responses from x0 (Eq. 24).
    """

    def __init__(self, loop: Any, p: int, x0: np.ndarray | None = None, *, relative_degree: int | None = None) -> None:
        super().__init__(loop, p, relative_degree=relative_degree)
        self.y_free, self.z_free = self.free_response(x0)

    @classmethod
    def build(cls, loop: Any, p: int, x0: np.ndarray | None = None) -> "SparseLiftedModel":
        return cls(loop, p, x0)

    def predict(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P r + y_free, Pz r + z_free) for r (p*m,), by one banded solve, O(p)."""
        dy, dz = self.response(r)
        return dy + self.y_free, dz + self.z_free


def _unit(rows: int, cols: int, i: int, j: int) -> sp.csr_matrix:
    return sp.csr_matrix(([1.0], ([i], [j])), shape=(rows, cols))
