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

Shapes follow lifting.LiftedModel: vectors are time-major (row k*ny + i is output i at
sample k + d; row k*nz + i is constrained signal i at sample k + o_i).

* :class:`SparseTrialModel` -- the banded structure: ``response`` (= P dr, Pz dr by one
  banded solve), ``adjoint`` (= P' w, Pz' w), ``free_response``, and the variable's rows
  (``E_dyn``, ``S_y``, ``S_z``);
* :class:`SparseLiftedModel` -- a SparseTrialModel with the free response from x(0): the
  counterpart of ``lifting.LiftedModel`` (``predict(r) = (P r + y_free, Pz r + z_free)``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from . import lifting
from .models import ClosedLoop

__all__ = ["SparseFormulationError", "SparseLiftedModel", "SparseTrialModel"]


class SparseFormulationError(ValueError):
    """Bad input to the sparse formulation's model (loop, p, shapes)."""


class SparseTrialModel:
    """A closed loop over one trial of p reference samples, kept as banded sparse matrices.

    The counterpart of ``lifting.lift(cl, p)`` without the dense Toeplitz matrices:
    ``response(dr)`` returns (P dr, Pz dr) and ``adjoint(wy, wz)`` returns P' wy + Pz' wz,
    both in O(p) by one banded triangular solve (SuperLU of the block-bidiagonal dynamics
    matrix, factorised once).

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
        Ex = ((sp.identity(K * n, format="csr") - sp.kron(sp.eye(K, k=-1), A, format="csr")) if K
              else sp.csr_matrix((0, 0)))
        Er = sp.kron(sp.eye(K, p), B, format="csr") if K else sp.csr_matrix((0, p * m))
        if self._G is not None and K:
            Er = Er + sp.kron(_unit(K, p, 0, 0), A @ self._G, format="csr")
        self.Ex = Ex.tocsc()
        self.Er = Er.tocsr()
        self.E_dyn = sp.hstack([-self.Er, self.Ex], format="csr")
        self._lu = spla.splu(self.Ex, permc_spec="NATURAL", diag_pivot_thresh=0.0) if K else None

        self.S_y = self._output_rows(C[:ny], D[:ny], d)
        if nz:
            per = [self._output_rows(C[ny + i:ny + i + 1], D[ny + i:ny + i + 1], offs[i]) for i in range(nz)]
            stacked = sp.vstack(per, format="csr")            # channel-major rows i*p + k
            perm = (np.arange(p)[:, None] + p * np.arange(nz)[None, :]).reshape(-1)
            self.S_z = stacked[perm]                           # time-major rows k*nz + i
        else:
            self.S_z = sp.csr_matrix((0, self.n_var))
        self._Syr, self._Syx = self.S_y[:, :self.n_r].tocsr(), self.S_y[:, self.n_r:].tocsr()
        self._Szr, self._Szx = self.S_z[:, :self.n_r].tocsr(), self.S_z[:, self.n_r:].tocsr()

    def _output_rows(self, Co: np.ndarray, Do: np.ndarray, o: int) -> sp.csr_matrix:
        """Rows k = 0..p-1 of C_o x(k+o) + D_o r(k+o) as a (p*q, n_var) sparse matrix."""
        p, K, m = self.p, self.K, self.m
        Sr = sp.kron(sp.eye(p, p, k=o), Do, format="csr") if np.any(Do) else sp.csr_matrix((p * Co.shape[0], p * m))
        if o == 0 and self._G is not None:
            Sr = Sr + sp.kron(_unit(p, p, 0, 0), Co @ self._G, format="csr")
        Sx = sp.kron(sp.eye(p, K, k=o - 1), Co, format="csr") if K else sp.csr_matrix((p * Co.shape[0], 0))
        return sp.hstack([Sr, Sx], format="csr")

    # ---- maps ------------------------------------------------------------------------
    def states(self, dr: np.ndarray) -> np.ndarray:
        """dx(1..K) stacked (K*n,) for a reference change dr (p*m,): one banded solve."""
        dr = self._vec(dr, self.n_r, "dr")
        if self._lu is None:
            return np.zeros(0)
        return self._lu.solve(self.Er @ dr)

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
        if self._lu is not None and np.any(ux):
            out += self.Er.T @ self._lu.solve(ux, trans="T")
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
