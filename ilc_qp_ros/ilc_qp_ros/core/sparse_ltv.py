"""The sparse (non-condensed) trial model of a linear time-varying loop, for many joints and long trials.

The time-varying counterpart of ``sparse.SparseTrialModel``: a ``models.LTVSystem`` (a
multi-joint arm linearised along its trajectory) over one trial, with the trajectory's
states as variables linked by the time-varying difference equation:

    variables   v = [dr (p*m); dx(1), ..., dx(K) (K*n)]          (trial-to-trial changes)
    dynamics    dx(t+1) = A[t] dx(t) + B[t] dr(t),  t = 0..K-1,  dx(0) = 0
                (dr(t) = 0 for t >= p)
    outputs     dy(row k) = C_y[k+d] dx(k+d) + D_y[k+d] dr(k+d)    (the rows of P, Eq. 5/24)
                dz(row k*nz + i) = C_z[s, i] dx(s) + D_z[s, i] dr(s),  s = k + o_i  (Pz)

Eliminating dx gives back exactly ``lift_ltv``'s matrices (dy = P dr, dz = Pz dr); no dense
p x p array is formed: the dynamics rows are block-bidiagonal with n x n blocks A[t], the
output rows block-diagonal, O(p n^2) nonzeros.  The dynamics solves (``states``,
``response``, ``adjoint``) are LAPACK banded triangular solves of the unit lower triangular
matrix Ex (O(p n^2), nothing to factorise).

Shapes follow ``lifting.LiftedModel``: vectors are time-major (row k*ny + i is output i at
sample k + d; row k*nz + i is constrained signal i at sample k + o_i).  The law on this
model is ``laws.sparse_mimo.SparseMIMOQuadraticILC``.
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
import scipy.sparse as sp
from scipy.linalg import lapack

from .models import LTVSystem
from .models.ltv import free_and_nominal, trial_layout
from .sparse import QPRows, SparseTrialModel

__all__ = ["SparseLTVFormulationError", "SparseLTVModel"]


class SparseLTVFormulationError(ValueError):
    """Bad input to the sparse LTV model (system, p, shapes)."""


def _block_coo(row0: np.ndarray, col0: np.ndarray, blocks: np.ndarray) -> tuple[np.ndarray, ...]:
    """COO triplets of dense blocks ``blocks[b]`` (nb, br, bc) placed at (row0[b], col0[b])."""
    nb, br, bc = blocks.shape
    r = (row0[:, None, None] + np.arange(br)[None, :, None]) + np.zeros((1, 1, bc), dtype=np.int64)
    c = (col0[:, None, None] + np.arange(bc)[None, None, :]) + np.zeros((1, br, 1), dtype=np.int64)
    return r.reshape(-1), c.reshape(-1), blocks.reshape(-1)


class SparseLTVModel:
    """An LTV system over one trial of p reference samples, kept as banded sparse matrices.

    The counterpart of ``lift_ltv(system, p, x0)`` without the dense matrices: ``response(dr)``
    returns (P dr, Pz dr), ``adjoint(wy, wz)`` returns P' wy + Pz' wz, ``predict(r)`` the
    model outputs with the free response, all in O(p n^2).

    Args:
        system: the ``models.LTVSystem``.
        p: reference samples per trial, as for ``lift_ltv``.
        x0: (n,) state at k = 0 for the free response (zeros if None).
        relative_degree: the y offset d (default detected, as ``lift_ltv``).
        r_nominal, y_nominal, z_nominal: a nominal run to linearise about (``lift_ltv``).

    Attributes:
        p, m, ny, nz, n (states), K (state samples kept as variables), y_offset (d),
        z_offsets, z_names, dt; n_r = p*m, n_x = K*n, n_var = n_r + n_x;
        y_free (p*ny,), z_free (p*nz,);
        Er (K*n, p*m), Ex (K*n, K*n): the dynamics Ex dx = Er dr;
        E_dyn (K*n, n_var) = [-Er, Ex] (E_dyn v = 0); S_y (p*ny, n_var), S_z (p*nz, n_var):
        dy = S_y v, dz = S_z v.
    """

    def __init__(self, system: LTVSystem, p: int, x0: Any = None, *, relative_degree: int | None = None,
                 r_nominal: Any = None, y_nominal: Any = None, z_nominal: Any = None) -> None:
        p, d, offs = trial_layout(system, p, relative_degree, SparseLTVFormulationError, "SparseLTVModel")
        n, m, ny, nz = system.n_states, system.m, system.ny, system.nz
        self.system = system
        self.p, self.m, self.ny, self.nz, self.n = p, m, ny, nz, n
        self.y_offset, self.z_offsets, self.z_names = d, offs, system.z_names
        self.dt = system.dt
        K = max((p - 1 + d,) + tuple(p - 1 + o for o in offs))
        self.K = K
        self.n_r, self.n_x = p * m, K * n
        self.n_var = self.n_r + self.n_x
        A, B, C, D = system.A, system.B, system.C, system.D

        # dynamics: x(t) - A[t-1] x(t-1) - B[t-1] r(t-1) = 0, t = 1..K (row block t-1)
        eye = np.broadcast_to(np.eye(n), (K, n, n))
        r1, c1, v1 = _block_coo(np.arange(K) * n, np.arange(K) * n, eye)
        r2, c2, v2 = _block_coo(np.arange(1, K) * n, np.arange(K - 1) * n, -A[1:K])
        self.Ex = sp.csr_matrix((np.concatenate([v1, v2]), (np.concatenate([r1, r2]), np.concatenate([c1, c2]))),
                                shape=(K * n, K * n))
        nb = min(K, p)
        rb, cb, vb = _block_coo(np.arange(nb) * n, np.arange(nb) * m, B[:nb])
        self.Er = sp.csr_matrix((vb, (rb, cb)), shape=(K * n, p * m))
        # Ex in LAPACK lower band storage (unit lower triangular, 2n-1 subdiagonals)
        coo = self.Ex.tocoo()
        self._band = np.zeros((2 * n, K * n), order="F")
        self._band[coo.row - coo.col, coo.col] = coo.data

        Syr, Syx = self._output_rows(C[:, :ny], D[:, :ny], np.full(ny, d))
        Szr, Szx = self._output_rows(C[:, ny:], D[:, ny:], np.asarray(offs, dtype=np.int64))
        self._Syr, self._Syx, self._Szr, self._Szx = Syr, Syx, Szr, Szx
        self.S_y = sp.hstack([Syr, Syx], format="csr")
        self.S_z = sp.hstack([Szr, Szx], format="csr") if nz else sp.csr_matrix((0, self.n_var))
        self.E_dyn = sp.hstack([-self.Er, self.Ex], format="csr")
        self._rows: QPRows | None = None
        self.y_free, self.z_free = free_and_nominal(system, p, d, offs, x0, self.response, r_nominal, y_nominal,
                                                    z_nominal, error=SparseLTVFormulationError)

    def qp_rows(self, filtered: bool = True) -> QPRows:
        """The rows of the sparse QP, in the state variables v = [dr; dx(1..K)] whatever ``filtered``
        says: the filtered reference of ``sparse.SparseTrialModel`` (w = a(q)^-1 dr, one characteristic
        polynomial for every sample) has no time-varying counterpart."""
        if self._rows is None:
            step = sp.hstack([sp.identity(self.n_r, format="csr"), sp.csr_matrix((self.n_r, self.n_x))], format="csr")
            self._rows = QPRows("states", self.n_var, self.E_dyn, self.S_y, self.S_z, step)
        return self._rows

    def _output_rows(self, Co: np.ndarray, Do: np.ndarray, offsets: np.ndarray) -> tuple[sp.csr_matrix, ...]:
        """(dr part (p*q, p*m), dx part (p*q, K*n)) of rows k*q + i = Co[s, i] x(s) + Do[s, i] r(s), s = k + o_i."""
        p, K, n, m = self.p, self.K, self.n, self.m
        q = Co.shape[1]
        if q == 0:
            return sp.csr_matrix((0, p * m)), sp.csr_matrix((0, K * n))
        k = np.repeat(np.arange(p), q)
        i = np.tile(np.arange(q), p)
        s = k + offsets[i]                                    # sample of each row
        rows = k * q + i
        has_x = s >= 1                                        # x(0) = 0 is not a variable
        rx, cx, vx = _block_coo(rows[has_x], (s[has_x] - 1) * n, Co[s[has_x], i[has_x]][:, None, :])
        Sx = sp.csr_matrix((vx, (rx, cx)), shape=(p * q, K * n))
        has_r = s < p
        has_r[has_r] = np.any(Do[s[has_r], i[has_r]] != 0.0, axis=1)
        rr, cr, vr = _block_coo(rows[has_r], s[has_r] * m, Do[s[has_r], i[has_r]][:, None, :])
        Sr = sp.csr_matrix((vr, (rr, cr)), shape=(p * q, p * m))
        Sx.eliminate_zeros()
        Sr.eliminate_zeros()
        return Sr, Sx

    # ---- maps ------------------------------------------------------------------------
    def _solve_ex(self, rhs: np.ndarray, transpose: bool = False) -> np.ndarray:
        x, info = lapack.dtbtrs(self._band, rhs.reshape(-1, 1), uplo="L", trans="T" if transpose else "N",
                                diag="U")
        if info != 0:
            raise SparseLTVFormulationError(f"dynamics solve failed (LAPACK dtbtrs info {info})")
        return x.reshape(-1)

    # the banded maps are the time-invariant model's, which read the same attributes (Er, the band of
    # Ex, the dr and dx parts of the output rows): one home for the dynamics solves
    def states(self, dr: np.ndarray) -> np.ndarray:
        """dx(1..K) stacked (K*n,) for a reference change dr (p*m,): one banded triangular solve."""
        return SparseTrialModel.states(cast(SparseTrialModel, self), dr)

    def response(self, dr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P dr (p*ny,), Pz dr (p*nz,)), the changes of y and z (Eq. 6), O(p n^2)."""
        return SparseTrialModel.response(cast(SparseTrialModel, self), dr)

    def adjoint(self, wy: np.ndarray | None = None, wz: np.ndarray | None = None) -> np.ndarray:
        """P' wy + Pz' wz, (p*m,), by the transposed banded solve (the adjoint recursion), O(p n^2)."""
        return SparseTrialModel.adjoint(cast(SparseTrialModel, self), wy, wz)

    def predict(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P r + y_free, Pz r + z_free) for r (p*m,), O(p n^2)."""
        dy, dz = self.response(r)
        return dy + self.y_free, dz + self.z_free

    def _vec(self, v: Any, n: int, name: str) -> np.ndarray:
        a = np.asarray(v, dtype=float).reshape(-1)
        if a.shape != (n,):
            raise SparseLTVFormulationError(f"{name} has shape {np.shape(v)}, expected ({n},)")
        return a

    @property
    def nnz(self) -> int:
        """Nonzeros of the structure matrices (dynamics and output rows)."""
        return int(self.E_dyn.nnz + self.S_y.nnz + self.S_z.nnz)
