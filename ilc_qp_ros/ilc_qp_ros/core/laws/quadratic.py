"""The quadratic-cost law, condensed formulation: Eq. (11) unconstrained, Eqs. (14)-(17), (28)-(29).

The step minimises J = 1/2 e_D'Q e_D (next trial) + 1/2 delta' R delta, i.e. the QP
    H = P_D' Q P_D + R  (= sI + P_D'P_D with the gain s, Eq. 16),  g = -P_D' Q e_D,j
subject to the ``ConstraintSet`` rows. The sparse formulation of the same law is
``sparse_quadratic.SparseQuadraticCostILC``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.linalg import LinAlgError, cho_factor, cho_solve

from ..deletion import Deletion, check_sampled_zero
from ..qp import DEFAULT_SOLVER, QPSolver, make_solver
from .condensed import CondensedLaw
from .constraints import Limits
from .interface import LawInputError, UpdateResult, check_vector
from .safety import DEFAULT_SHRINK_MAX, DEFAULT_VIOLATION_RTOL

__all__ = ["QuadraticCostILC", "channel_weight", "weight_matrix"]


def weight_matrix(W: Any, n_full: int, n: int, mask: np.ndarray | None, name: str, *,
                  sparse: bool = False) -> np.ndarray | sp.csr_matrix:
    """A symmetric weight (Q or R of Eq. 14) as an (n, n) matrix from a scalar, a diagonal or a matrix.

    A diagonal of length ``n_full`` (or an (n_full, n_full) matrix) is reduced to the ``mask``
    rows first (the kept samples of a deletion). ``sparse``: return scipy.sparse and refuse a
    dense matrix (it would defeat the sparse formulation); else a dense array.
    """
    if sp.issparse(W):
        M = sp.csr_matrix(W, dtype=float)
        if mask is not None and M.shape == (n_full, n_full) and n_full != n:
            M = M[mask][:, mask]
        if M.shape != (n, n):
            raise LawInputError(f"{name} has shape {M.shape}, expected ({n}, {n})")
        if not np.all(np.isfinite(M.data)) or (M.nnz and abs(M - M.T).max() > 1e-12 * abs(M).max()):
            raise LawInputError(f"{name} must be finite and symmetric")
        return M if sparse else M.toarray()
    arr = np.asarray(W, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.ndim == 1:
        if mask is not None and arr.shape == (n_full,) and n_full != n:
            arr = arr[mask]
        if arr.shape != (n,):
            raise LawInputError(f"{name} diagonal has shape {arr.shape}, expected ({n},)")
        if not np.all(np.isfinite(arr)) or np.any(arr < 0):
            raise LawInputError(f"{name} must be finite and >= 0")
        return sp.diags(arr, format="csr") if sparse else np.diag(arr)
    if arr.ndim != 2:
        raise LawInputError(f"{name} must be a scalar, a vector or a matrix")
    if sparse:
        raise LawInputError(f"{name}: give a scalar, a diagonal vector or a scipy.sparse matrix "
                            "(a dense matrix would defeat the sparse formulation)")
    if mask is not None and arr.shape == (n_full, n_full) and n_full != n:
        arr = arr[np.ix_(mask, mask)]
    if arr.shape != (n, n):
        raise LawInputError(f"{name} has shape {arr.shape}, expected ({n}, {n})")
    if not np.all(np.isfinite(arr)) or not np.allclose(arr, arr.T, rtol=1e-12, atol=0):
        raise LawInputError(f"{name} must be finite and symmetric")
    return 0.5 * (arr + arr.T)


def channel_weight(w: Any, channels: int, p: int, name: str) -> float | np.ndarray:
    """A weight given per channel (e.g. per joint): a scalar (returned as a float) or (channels,),
    returned as its (p*channels,) time-major diagonal (channel i at every sample)."""
    arr = np.asarray(w, dtype=float)
    if arr.ndim == 0:
        v = float(arr)
        if not np.isfinite(v) or v < 0:
            raise LawInputError(f"{name} must be finite and >= 0, got {w!r}")
        return v
    if arr.shape != (channels,):
        raise LawInputError(f"{name} has shape {arr.shape}, expected a scalar or ({channels},) (one per channel)")
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise LawInputError(f"{name} must be finite and >= 0, got {arr.tolist()}")
    return np.tile(arr, p)


def step_and_error_weights(p: int, m: int, ny: int, *, s: Any, R: Any, q: Any, Q: Any,
                           what: str) -> tuple[Any, Any]:
    """(R-like, Q-like) arguments for ``weight_matrix`` from the laws' s / R and q / Q (Eq. 14).

    s: gain of R = sI, a scalar or (m,) per reference channel (R = diag of s per channel);
    q: weight of the error, a scalar or (ny,) per output channel (Q = diag, before deletion).
    Exactly one of s and R; at most one of q and Q (default Q = I).
    """
    if (s is None) == (R is None):
        raise LawInputError(f"{what}: give exactly one of s (R = sI) and R")
    if q is not None and Q is not None:
        raise LawInputError(f"{what}: give at most one of q (per output) and Q")
    r_arg = channel_weight(s, m, p, "s") if s is not None else R
    q_arg = channel_weight(q, ny, p, "q") if q is not None else (1.0 if Q is None else Q)
    return r_arg, q_arg


class QuadraticCostILC(CondensedLaw):
    """Quadratic-cost ILC: Eq. (11) unconstrained, Eqs. (14)-(17), (28)-(29) with limits.

    Without limits the closed form delta = H^-1 P_D' Q e_D (Eq. 11 with deletion) is used,
    through a Cholesky factorisation computed once per design; with limits one QP per trial
    (H and the rows set up once, only g and the bounds change).

    Args:
        model: a LiftedModel (see ``condensed``).
        s: gain of Eq. (14) (R = sI): a scalar, or (m,) per reference channel (per joint).
            Give either s or R.
        q: weight of the error per output channel (per joint): a scalar or (ny,). Or Q.
        Q: weight on the kept errors: scalar, (n_kept,) diagonal, (n_kept, n_kept), or the
            (p*ny,)/(p*ny, p*ny) full-size version (rows then deleted). Default I.
        R: weight on the step: scalar, (p*m,) diagonal or (p*m, p*m).
        deletion: Deletion, "every_other", "none" or None (= none; warns if P is near-singular).
        limits: Limits or None (None: unconstrained closed form).
        dt: sample time, s (needed for rate limits; default ``model.dt`` if the model has one).
        z_initial: z(0), (nz,), for the first rate row (default zeros).
        solver: a QPSolver or a backend name (``core.qp.solver_names()``; default "auto").
        violation_rtol, shrink_max_violation: the safety invariant (``laws.safety``).
    """

    law_name = "QuadraticCostILC"

    def __init__(self, model: Any, *, s: float | np.ndarray | None = None, Q: Any = None, R: Any = None,
                 q: float | np.ndarray | None = None,
                 deletion: Deletion | str | None = None, limits: Limits | None = None,
                 dt: float | None = None, z_initial: np.ndarray | None = None,
                 solver: str | QPSolver = DEFAULT_SOLVER, violation_rtol: float = DEFAULT_VIOLATION_RTOL,
                 shrink_max_violation: float = DEFAULT_SHRINK_MAX, warn_sampled_zero: bool = True) -> None:
        super().__init__(model, deletion=deletion, limits=limits, dt=dt, z_initial=z_initial,
                         violation_rtol=violation_rtol, shrink_max_violation=shrink_max_violation, solver=solver)
        n, nk = self.n_var, self.deletion.n_kept
        r_arg, q_arg = step_and_error_weights(self.p, self.m, self.ny, s=s, R=R, q=q, Q=Q, what="QuadraticCostILC")
        Rm = r_arg * np.eye(n) if isinstance(r_arg, float) else np.asarray(weight_matrix(r_arg, n, n, None, "R"))
        Qm = np.asarray(weight_matrix(q_arg, self.p * self.ny, nk, self.deletion.row_mask, "Q"))
        self.s = s if s is None or np.ndim(s) else float(s)
        self.Q, self.R = Qm, Rm
        self.G = self.P_D.T @ Qm                      # g = -G e_D
        self._minus_G = -self.G
        self._kept = np.flatnonzero(self.deletion.row_mask)    # e_D = e[kept]
        self.H = self.G @ self.P_D + Rm
        self.H = 0.5 * (self.H + self.H.T)
        if warn_sampled_zero:
            check_sampled_zero(self.P, self.deletion, stacklevel=3)
        self._cho = None
        self._solver: QPSolver | None = None
        if self.constraints is None:
            try:
                self._cho = cho_factor(self.H, lower=True, check_finite=False)
            except LinAlgError:
                raise LawInputError("QuadraticCostILC: H = P_D'QP_D + R is not positive definite "
                                    "(increase s or R)") from None
        else:
            self._solver = make_solver(solver)
            l0, u0 = self.constraints.bounds(np.zeros(self.p * self.nz))
            self._solver.setup(self.H, self.constraints.A, l0, u0)

    def unconstrained_step(self, error: np.ndarray) -> np.ndarray:
        """Eq. (11) with deletion: (P_D'QP_D + R)^-1 P_D'Q e_D, (p*m,)."""
        e = check_vector(error, self.p * self.ny, "error")
        rhs = self.G @ self.deletion.apply(e)
        if self._cho is None:
            self._cho = cho_factor(self.H, lower=True, check_finite=False)
        return cho_solve(self._cho, rhs, check_finite=False)

    def update(self, error: np.ndarray, z_measured: np.ndarray | None = None) -> UpdateResult:
        """One trial's update: closed form (no limits) or one QP (Eqs. 16-17, 28-29)."""
        t0 = time.perf_counter()
        e, z = self._inputs(error, z_measured)
        if self.constraints is None:
            return self._finalise(self.unconstrained_step(e), z, t0, iterations=0, message="closed form, Eq. (11)")
        g = self._minus_G @ e[self._kept]      # (e is checked: Deletion.apply's checks once more are not needed)
        l, u = self.constraints.bounds(self._z_base(z))
        solver = self._solver
        assert solver is not None
        res = solver.solve(g, l, u)
        if not res.ok or res.x is None:
            return self._refused_qp(res, t0)
        return self._finalise(res.x, z, t0, iterations=res.iterations, qp=res, bounds=(l, u),
                              message=f"QP {res.status}: {res.message}",
                              resolve=lambda l2, u2: solver.solve(g, l2, u2))
