"""Exact active-set solves: the refinement every backend's answer goes through when it is not exact.

For a guessed active set W (rows at their upper or lower bound, equality rows always), the
equality-constrained QP of Eqs. (12)-(13) is one linear KKT system,

    [H  A_W'] [x  ]   [-g  ]
    [A_W  0 ] [y_W] = [ b_W ]       (b_W: the bound each active row is held at),

solved here directly (LU with partial pivoting and iterative refinement). The primal-dual
active-set method (:func:`pdas`) moves rows the new x violates into W and rows whose
multiplier has the wrong sign out of it, until neither happens: then x is feasible, every
multiplier has the right sign and stationarity holds to rounding error -- the optimum,
whatever the conditioning of H. When its block changes stop making progress (a cold start
on a heavily constrained QP, degenerate rows), its globalised phase takes over
(``proximal``: a proximal augmented Lagrangian whose iterates give the block iteration new
starting sets; a degenerate optimum is reduced to independent rows with sign-correct
multipliers by nonnegative least squares; if that has not converged after
``GLOBAL_PRIMAL_AFTER`` outer iterations, the primal active-set method finishes from the
feasible point nearest its iterate on the segment from a feasible start). :func:`verify`, the refinement of another
backend's answer, uses the block iteration alone and then the primal active-set method
(:func:`primal_active_set`: one row in or out per KKT solve, from a feasible point). Why it
matters here: the ILC Hessian H = sI + P_D'P_D has lambda_min(H) = s (P_D has only p/2
rows), so a stationarity error e of an iterative
solver becomes a step error of about e / s; an interior-point answer accurate to 1e-8 is
1e-2 away from the step at s = 1e-6.

:class:`KKTSolver` picks the factorisation once per design: dense LU for dense problems
(the condensed QP), a banded LU in a fixed reverse Cuthill-McKee order for the time-banded
sparse QP (:class:`BandedKKT`, O(p)), a general sparse LU otherwise.
:func:`verify` is the acceptance step of every backend: accept an answer that passes the
acceptance rule (``interface.KKTResidual.inaccuracy``), otherwise refine it from its own
active set, otherwise refuse it.
"""

from __future__ import annotations

import functools
import math
import time
import warnings
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.linalg import blas, lapack
from threadpoolctl import ThreadpoolController

from .interface import ACCEPT_RTOL, QPData, QPProblem, warm_inaccuracy_on_rows

__all__ = [
    "PDAS_RTOL",
    "BandedKKT",
    "KKTSolver",
    "LastActiveSet",
    "PDASOutcome",
    "Verified",
    "guess_active",
    "pdas",
    "primal_active_set",
    "refine_active_set",
    "verify",
]

#: Feasibility and multiplier-sign tolerance of the active-set iteration, relative to each
#: row's size (||A_i||_1 |x|_inf + |l_i| + |u_i|) and to max |y|: a tenth of the acceptance
#: tolerance, so that a converged answer passes the acceptance rule.
PDAS_RTOL = 0.1 * ACCEPT_RTOL

#: KKTSolver uses dense LU for dense problems up to this many unknowns (n + |W|).
DENSE_KKT_MAX = 6000

#: At most this many working-set changes (one KKT solve each) of the primal active-set
#: method in ``verify``, so that a refinement ends in bounded time (then the answer is refused).
PRIMAL_MAX_CHANGES = 500


@dataclass
class PDASOutcome:
    """Result of :func:`pdas`: x, y (None unless converged), the final active masks, iterations."""

    x: np.ndarray | None
    y: np.ndarray | None
    up: np.ndarray
    lo: np.ndarray
    iterations: int
    converged: bool
    reason: str
    factor_time_s: float = 0.0
    best: tuple[np.ndarray, np.ndarray] | None = None   # the (x, y) iterate with the fewest wrong rows


# --------------------------------------------------------------------------- KKT systems
class BandedKKT:
    """KKT matrices [H A_W'; A_W 0] of one design, factorised as banded LU in a fixed order.

    The reverse Cuthill-McKee order of the full KKT pattern (all rows of A) is computed once;
    a subset W of rows keeps that order and at most that bandwidth. For the time-structured
    problems of the sparse formulation the bandwidth is a few dozen whatever p, so one LAPACK
    banded LU (dgbtrf, partial pivoting) costs O(p), with no fill beyond the band -- unlike a
    general sparse LU, whose fill-reducing order grows slightly superlinearly here.
    ``usable`` is False when the order gives a wide band (then use the sparse LU).
    """

    def __init__(self, Hs: sp.spmatrix, As: sp.spmatrix, max_band: int = 200) -> None:
        from scipy.sparse.csgraph import reverse_cuthill_mckee

        n, m = Hs.shape[0], As.shape[0]
        K = sp.bmat([[Hs, As.T], [As, None]], format="csr")
        self.n, self.m = n, m
        perm = reverse_cuthill_mckee(K, symmetric_mode=True)
        pos = np.empty(n + m, dtype=np.int32)
        pos[perm] = np.arange(n + m, dtype=np.int32)
        coo = K.tocoo()
        self._pos = pos
        band = int(np.max(np.abs(pos[coo.row] - pos[coo.col]), initial=0))
        self.usable = band <= max_band
        # the entries of H and of A, kept apart: a subset W of rows takes A's entries of rows W
        # (and their transposes); the residual of a solve uses H and A themselves (as given:
        # no copies of them)
        self._H = Hs
        self._A = As if As.format == "csr" else sp.csr_matrix(As)
        hc = self._H.tocoo()
        ac = self._A.tocoo()
        self._hr, self._hc, self._hv = hc.row.astype(np.int32), hc.col.astype(np.int32), hc.data
        self._ar, self._ac, self._av = ac.row.astype(np.int32), ac.col.astype(np.int32), ac.data
        self._last: tuple[Any, ...] | None = None

    def _apply(self, W: np.ndarray, s: np.ndarray) -> np.ndarray:
        """[H A_W'; A_W 0] s, from H and A (no assembled matrix)."""
        n = self.n
        x = s[:n]
        yW = np.zeros(self.m)
        yW[W] = s[n:]
        return np.concatenate([self._H @ x + self._A.T @ yW, (self._A @ x)[W]])

    def solve(self, W: np.ndarray, rhs: np.ndarray, delta: float = 0.0) -> np.ndarray | None:
        """Solve the KKT system of rows W for rhs (n + |W|,) with iterative refinement; None if singular.

        ``delta`` > 0 factorises the matrix with -delta I in the multiplier block instead (for
        dependent active rows, where the exact one is singular) and refines against the exact
        matrix; the result is returned only if it solves the exact system. The factors of the
        last exact matrix are kept: the next trial's first KKT system usually has the same
        active rows (then it costs no factorisation at all).
        """
        n, m = self.n, self.m
        key = W.tobytes()
        cached = self._last if (not delta and self._last is not None and self._last[0] == key) else None
        if cached is not None:
            _, lub, piv, kl, order = cached
        else:
            self._last = None     # (its factors are not kept beside the new ones)
            keep = np.zeros(n + m, dtype=bool)
            keep[:n] = True
            keep[n + W] = True
            order_keep = np.zeros(n + m, dtype=bool)
            order_keep[self._pos[keep]] = True
            rank = np.cumsum(order_keep, dtype=np.int32) - 1
            newpos = rank[self._pos]                  # valid where keep
            inW = np.zeros(m, dtype=bool)
            inW[W] = True
            sel = inW[self._ar]
            ar, ac, av = self._ar[sel], self._ac[sel], self._av[sel]
            pm, pv = newpos[n + ar], newpos[ac]
            r = np.concatenate([newpos[self._hr], pm, pv])
            c = np.concatenate([newpos[self._hc], pv, pm])
            v = np.concatenate([self._hv, av, av])
            N = n + W.size
            kl = int(np.max(np.abs(r - c), initial=0))
            ab = np.zeros((3 * kl + 1, N), order="F")
            ab[2 * kl + r - c, c] = v
            if delta:
                ab[2 * kl, newpos[n + W]] -= delta
            lub, piv, info = lapack.dgbtrf(ab, kl, kl, overwrite_ab=True)
            if info != 0:
                return None
            order = newpos[np.concatenate([np.arange(n), n + W])]   # KKT unknown -> band position
            if not delta:
                self._last = (key, lub, piv, kl, order)
        b = np.empty(order.size)
        b[order] = rhs
        z, info = lapack.dgbtrs(lub, kl, kl, b, piv)
        if info != 0:
            return None
        x = z[order]
        for _ in range(10 if delta else 1):
            res = np.empty(order.size)
            res[order] = rhs - self._apply(W, x)
            dz, _ = lapack.dgbtrs(lub, kl, kl, res, piv)
            x = x + dz[order]
        if not np.all(np.isfinite(x)):
            return None
        size = (float(np.max(np.abs(rhs), initial=0.0)) + 1e-300) \
            * (1 + float(np.max(np.abs(self._hv), initial=0.0)) + float(np.max(np.abs(self._av), initial=0.0)))
        if delta and np.max(np.abs(self._apply(W, x) - rhs)) > 1e-8 * size:
            return None
        return x


@functools.cache
def _blas() -> ThreadpoolController:
    return ThreadpoolController()


class SchurKKT:
    """Exact solves of [H A_W'; A_W 0] for row subsets W of a dense design, through H's Cholesky factor.

    H = L L' is factorised once; the columns V_i = L^-1 A_i' are computed once per row (when
    the row is first in a W) and kept. For rows W the Schur complement S = A_W H^-1 A_W' =
    V_W' V_W (|W| x |W|, O(|W|^2 n)) gets a Cholesky factor, kept for the last W: a new
    active set costs O(|W|^2 n) instead of the O((n + |W|)^3) LU of the whole KKT matrix
    (p = 100, 33 rows: 0.25 ms for the whole trial against 0.47 ms with the LU, load 2), a
    solve with kept factors two triangular solves with L and two products with V_W.
    :meth:`solve` returns the residual against the exact KKT matrix with the solution (after
    ``refine`` steps of iterative refinement; :meth:`refine` adds one), which the caller
    checks (the acceptance rule): accuracy is verified, not assumed. Rows whose Schur
    complement is not numerically positive definite (dependent rows) are refused (None).
    """

    def __init__(self, H: np.ndarray, A: np.ndarray) -> None:
        self._H, self._A = H, A
        self._L = np.asfortranarray(np.linalg.cholesky(H))
        self._V = np.empty((H.shape[0], A.shape[0]), order="F")
        self._have = np.zeros(A.shape[0], dtype=bool)
        self._last: tuple[bytes, np.ndarray, np.ndarray, np.ndarray] | None = None   # (W's bytes, V_W, chol S, K)

    def kept(self, W: np.ndarray) -> bool:
        """Factors are kept for exactly these rows."""
        return self._last is not None and self._last[0] == W.tobytes()

    def _factors(self, W: np.ndarray) -> tuple[bytes, np.ndarray, np.ndarray, np.ndarray] | None:
        key = W.tobytes()
        if self._last is not None and self._last[0] == key:
            return self._last
        self._last = None
        new = W[~self._have[W]]
        # one BLAS thread: these products are small, and a second thread on a busy machine made
        # a 0.3 ms build take 5-15 ms (the thread hand-over), against ~20 us for the limit itself
        with _blas().limit(limits=1, user_api="blas"):
            if new.size:
                self._V[:, new] = blas.dtrsm(1.0, self._L, self._A[new].T, lower=1)
                self._have[new] = True
            VW = np.ascontiguousarray(self._V[:, W])
            c, info = lapack.dpotrf(VW.T @ VW, lower=1, clean=1)
        if info != 0:
            return None              # dependent rows: S is singular
        n, k = self._H.shape[0], W.size
        K = np.zeros((n + k, n + k))          # [H A_W'; A_W 0] itself, for the residual in one product
        K[:n, :n] = self._H
        K[n:, :n] = self._A[W]
        K[:n, n:] = K[n:, :n].T
        self._last = (key, VW, c, K)
        return self._last

    def solve(self, W: np.ndarray, rhs: np.ndarray, refine: int = 1) -> tuple[np.ndarray, np.ndarray] | None:
        """(s, K s - rhs) for the KKT system of rows W (rhs (n + |W|,)) after ``refine`` steps of
        iterative refinement, or None (dependent rows, a non-finite solution)."""
        f = self._factors(W)
        if f is None:
            return None
        sol = self._apply(f, rhs)
        res = self._residual(f, sol, rhs)
        for _ in range(refine):
            sol, res = self._refined(f, sol, res, rhs)
        return (sol, res) if math.isfinite(float(np.add.reduce(sol))) else None

    def refine(self, W: np.ndarray, rhs: np.ndarray, sol: np.ndarray, res: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray] | None:
        """One more step of iterative refinement of a :meth:`solve` answer (sol, res) for the same W, rhs."""
        f = self._factors(W)
        if f is None:
            return None
        sol, res = self._refined(f, sol, res, rhs)
        return (sol, res) if math.isfinite(float(np.add.reduce(sol))) else None

    def _refined(self, f: tuple[bytes, np.ndarray, np.ndarray, np.ndarray], sol: np.ndarray, res: np.ndarray,
                 rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sol = sol - self._apply(f, res)
        return sol, self._residual(f, sol, rhs)

    def _apply(self, f: tuple[bytes, np.ndarray, np.ndarray, np.ndarray], rhs: np.ndarray) -> np.ndarray:
        """K^-1 rhs through the factors: y = S^-1 (V_W' L^-1 r1 - r2), x = L^-T (L^-1 r1 - V_W y)."""
        _, VW, c, _ = f
        n = self._L.shape[0]
        w = blas.dtrsv(self._L, rhs[:n], lower=1)
        t = VW.T @ w
        t -= rhs[n:]
        out = np.empty(rhs.size)
        if rhs.size > n:               # (no rows: x = H^-1 r1)
            out[n:] = lapack.dpotrs(c, t, lower=1)[0]
            w -= VW @ out[n:]
        out[:n] = blas.dtrsv(self._L, w, lower=1, trans=1)
        return out

    def _residual(self, f: tuple[bytes, np.ndarray, np.ndarray, np.ndarray], sol: np.ndarray,
                  rhs: np.ndarray) -> np.ndarray:
        """K sol - rhs, K = [H A_W'; A_W 0]."""
        res = f[3] @ sol
        res -= rhs
        return res


def _regularised(solve_reg: Callable[[np.ndarray], np.ndarray], K_apply: Callable[[np.ndarray], np.ndarray],
                 rhs: np.ndarray, steps: int = 10) -> np.ndarray | None:
    """Iterative refinement of a solve with the -delta I regularised matrix against the exact K."""
    sol = solve_reg(rhs)
    for _ in range(steps):
        sol = sol + solve_reg(rhs - K_apply(sol))
    return sol if np.all(np.isfinite(sol)) else None


class KKTSolver:
    """Solves [H A_W'; A_W 0] s = rhs for row subsets W of one design's A (chosen once per design).

    Dense problems (the condensed QP) use a dense LU with partial pivoting; sparse ones a
    banded LU when the design's KKT pattern has a narrow band (:class:`BandedKKT`), else a
    sparse LU (COLAMD order). Every solve gets iterative refinement. Dependent active rows
    (e.g. a torque row, its neighbour and the rate row between them, all at their limits)
    make the matrix singular; then the matrix with -delta I in the multiplier block is
    factorised instead and the solution refined against the exact one (it converges to a
    solution whenever the active rows are consistent, with least-norm-like multipliers).
    """

    def __init__(self, data: QPData, *, banded: bool = True) -> None:
        self.data = data
        n, m = data.n, data.m
        if data.dense:
            self.dense = n <= DENSE_KKT_MAX
        else:  # a sparse matrix that is mostly full (the condensed QP handed over as sparse)
            nnz = sp.csc_matrix(data.H).nnz + sp.csc_matrix(data.A).nnz
            self.dense = n <= DENSE_KKT_MAX and nnz > 0.2 * (n * n + m * n)
        if self.dense:
            self._H = np.asarray(data.H if data.dense else sp.csc_matrix(data.H).toarray(), dtype=float)
            self._A = np.asarray(data.A if data.dense else sp.csc_matrix(data.A).toarray(), dtype=float)
        else:
            self._Hs = sp.csc_matrix(data.H)
            self._As = sp.csr_matrix(data.A)
        self._banded = BandedKKT(self._Hs, self._As) if (banded and not self.dense) else None
        self._delta_scale = max(1.0, float(np.max(data.a_row, initial=0.0))) ** 2
        self._newton: Any = None
        self._dense_last: tuple[Any, ...] | None = None   # (W's bytes, K, LU factors, pivots, max |K|)
        self._schur: SchurKKT | bool | None = None

    def newton(self) -> Any:
        """The design's ``proximal.NewtonMatrix`` (the globalised phase's linear systems), built once.

        Dense (a dense Cholesky) whenever the KKT systems are (a mostly full design handed over
        as sparse, e.g. the condensed QP with its ``ConstraintSet`` rows), else banded.
        """
        if self._newton is None:
            from .proximal import NewtonMatrix

            self._newton = NewtonMatrix(self._H, self._A) if self.dense else NewtonMatrix(self._Hs, self._As)
        return self._newton

    def solve(self, W: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
        """Solution of the KKT system of rows W (n + |W| unknowns), or None if it cannot be solved."""
        if self.dense:
            return self._solve_dense(W, rhs)
        if self._banded is not None and self._banded.usable:
            # a singular banded LU (dependent active rows) goes straight to the regularised
            # matrix: SuperLU would only fail on it too, printing BLAS errors on the way
            sol = self._banded.solve(W, rhs)
            if sol is not None:
                return sol
            if W.size:
                sol = self._banded.solve(W, rhs, delta=1e-10 * self._delta_scale)
                return sol if sol is not None else self._solve_sparse(W, rhs, direct=False)
        return self._solve_sparse(W, rhs)

    def schur(self) -> "SchurKKT | None":
        """The design's :class:`SchurKKT` (dense designs with H positive definite), built once; else None."""
        if self._schur is None:
            self._schur = False
            if self.dense:
                try:
                    self._schur = SchurKKT(self._H, self._A)
                except np.linalg.LinAlgError:
                    pass
        return self._schur if isinstance(self._schur, SchurKKT) else None

    def _solve_dense(self, W: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
        """Dense LU with partial pivoting (LAPACK getrf/getrs) and one step of iterative refinement.

        The factors of the last nonsingular matrix are kept (up to ``LAST_SET_MAX_UNKNOWNS``
        unknowns; larger ones are not held beyond the solve): the next trial's first KKT system
        usually has the same rows W (then it costs two triangular solves and one product).
        """
        n, k = self._H.shape[0], W.size
        rnorm = float(np.max(np.abs(rhs), initial=0.0)) + 1e-300
        if k <= n:
            key = W.tobytes()
            last = self._dense_last
            if last is not None and last[0] == key:
                _, K, lu, piv, kmax = last
            else:
                self._dense_last = None
                K = self._kkt_matrix(W)
                lu, piv, info = lapack.dgetrf(K)
                kmax = float(np.abs(K).max())
                if info != 0 or not np.all(np.abs(np.diag(lu)) > 0):
                    lu = None
                elif n + k <= LAST_SET_MAX_UNKNOWNS:
                    self._dense_last = (key, K, lu, piv, kmax)
            if lu is not None:
                sol = lapack.dgetrs(lu, piv, rhs)[0]
                sol += lapack.dgetrs(lu, piv, rhs - K @ sol)[0]
                if np.all(np.isfinite(sol)) and np.max(np.abs(K @ sol - rhs)) <= 1e-8 * rnorm * (1 + kmax):
                    return sol
        else:
            K = self._kkt_matrix(W)
        if k == 0:
            return None
        Kd = K.copy()
        Kd[n:, n:] -= 1e-10 * self._delta_scale * np.eye(k)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", sla.LinAlgWarning)
            lu_d = sla.lu_factor(Kd, check_finite=False)
        return _regularised(lambda b: sla.lu_solve(lu_d, b, check_finite=False), lambda s: K @ s, rhs)

    def _kkt_matrix(self, W: np.ndarray) -> np.ndarray:
        """[H A_W'; A_W 0], dense."""
        n, k = self._H.shape[0], W.size
        AW = self._A[W]
        K = np.zeros((n + k, n + k))
        K[:n, :n] = self._H
        K[:n, n:] = AW.T
        K[n:, :n] = AW
        return K

    def _solve_sparse(self, W: np.ndarray, rhs: np.ndarray, direct: bool = True) -> np.ndarray | None:
        Hs, AW = self._Hs, self._As[W]
        K = sp.bmat([[Hs, AW.T], [AW, None]], format="csc") if AW.shape[0] else Hs
        k, n = AW.shape
        rnorm = float(np.max(np.abs(rhs), initial=0.0)) + 1e-300
        if direct and k <= n:  # more active rows than variables: certainly singular, do not ask SuperLU
            lu = _splu(K)
            if lu is not None:
                sol = lu.solve(rhs)
                sol += lu.solve(rhs - K @ sol)
                if np.all(np.isfinite(sol)) and np.max(np.abs(K @ sol - rhs)) <= 1e-8 * rnorm * (1 + abs(K).max()):
                    return sol
        if k == 0:
            return None
        delta = 1e-10 * self._delta_scale
        Kd = (K - sp.block_diag([sp.csc_matrix(Hs.shape), delta * sp.identity(k)], format="csc")).tocsc()
        lu = _splu(Kd)
        return None if lu is None else _regularised(lu.solve, lambda s: K @ s, rhs)


def _splu(K: sp.csc_matrix) -> Any:
    """SuperLU factors of K (COLAMD order, partial pivoting), or None when K is singular.

    SuperLU reports only some singular matrices itself; a factor with a zero on U's diagonal
    is refused here, before a triangular solve with it (which BLAS reports as an error).
    """
    try:
        lu = spla.splu(K, permc_spec="COLAMD", diag_pivot_thresh=1.0)
    except RuntimeError:  # exactly singular
        return None
    return lu if np.all(lu.U.diagonal() != 0.0) else None


# --------------------------------------------------------------------------- the iteration
def pdas(H: Any, g: np.ndarray, A: Any, l: np.ndarray, u: np.ndarray, up: np.ndarray, lo: np.ndarray, *,
         max_iter: int = 30, rtol: float = PDAS_RTOL, accept_rtol: float = ACCEPT_RTOL,
         kkt: KKTSolver | None = None) -> PDASOutcome:
    """Primal-dual active-set method for min 1/2 x'Hx + g'x s.t. l <= Ax <= u (Eqs. 12-13).

    Each iteration solves the equality-constrained QP of the current active set W exactly
    (``kkt``), then moves the rows the new x violates into W and the rows whose multiplier
    has the wrong sign out of it (the primal-dual active-set rule: row i is upper-active iff
    y_i + c (A_i x - u_i) > 0, with c -> 0 on W and the complement). It stops when no row
    moves: then x is feasible, every active multiplier has the right sign and stationarity
    holds to rounding error -- the exact optimum, whatever the conditioning of H; the answer
    is returned only if it passes the acceptance rule at ``accept_rtol``. Started from the
    previous trial's active set it usually needs one or two iterations in ILC (consecutive
    trials have nearly the same active set).

    Args:
        H (n, n), A (m, n): dense or sparse; g (n,); l, u (m,) (may be +/-inf; l = u: equality).
        up, lo: (m,) bool initial guess of the rows active at their upper / lower bound.
        max_iter: iterations before giving up (also stops on a repeated active set: cycling).
        rtol: feasibility and dual-sign tolerance, relative to each row's size
            (||A_i||_1 |x|_inf + |l_i| + |u_i|) and to max |y|.
        accept_rtol: the acceptance tolerance the converged answer must pass.
        kkt: the design's KKTSolver for (H, A) (built here when not given).
    """
    kkt, problem = _prepared(H, g, A, l, u, kkt)
    return _pdas(kkt, problem, up, lo, max_iter=max_iter, rtol=rtol, accept_rtol=accept_rtol)


def _prepared(H: Any, g: np.ndarray, A: Any, l: np.ndarray, u: np.ndarray,
              kkt: KKTSolver | None) -> tuple[KKTSolver, QPProblem]:
    if kkt is None:
        kkt = KKTSolver(QPData(H if isinstance(H, np.ndarray) else sp.csc_matrix(H, dtype=float),
                               A if isinstance(A, np.ndarray) else sp.csr_matrix(A, dtype=float)))
    elif kkt.data.H is not H or kkt.data.A is not A:
        raise ValueError("pdas: kkt was built for other matrices than H, A")
    return kkt, QPProblem(kkt.data, np.asarray(g, dtype=float), np.asarray(l, dtype=float),
                          np.asarray(u, dtype=float))


def _pdas(kkt: KKTSolver, problem: QPProblem, up: np.ndarray, lo: np.ndarray, *, max_iter: int,
          rtol: float, accept_rtol: float, globalise: bool = True) -> PDASOutcome:
    """Block iteration from (up, lo); when it stops making progress, the globalised phase."""
    out = _block(kkt, problem, up, lo, max_iter=max_iter, rtol=rtol, accept_rtol=accept_rtol,
                 single_changes=not globalise)
    if out.converged or not globalise or out.best is None:
        return out
    return _globalised(kkt, problem, out, rtol=rtol, accept_rtol=accept_rtol)


#: The block iteration hands over to the globalised phase after this many iterations without
#: fewer wrong rows than its best (or on a repeated active set).
BLOCK_PATIENCE = 3

#: Outer iterations of the proximal augmented Lagrangian (each followed by block iterations
#: from the active set it identifies) before the solve is given up.
GLOBAL_MAX_OUTER = 60

#: Initial penalty of every row, relative to max ||H_i||_1 / ||A_i||_2^2 (raised per row by 10
#: when its violation does not fall by a quarter). On 200 cold trials of bench/stress.py: with
#: 1e2, 2 trials ended in the seed backend (the outer iteration too slow to identify the
#: active set in 60 iterations); with 1e3 none; 1e4 and 1e6 were worse (harder inner problems).
GLOBAL_RHO0 = 1e3

#: The globalised phase reduces a degenerate set by nonnegative least squares (dense) up to
#: this many variables.
NNLS_MAX_N = 2000

#: Block iterations after each outer iteration of the globalised phase.
GLOBAL_BLOCK_ITER = 4

#: Inner-problem budgets (``proximal_step``'s Newton steps) without reaching the tolerance
#: before the multipliers are updated anyway.
GLOBAL_UNSOLVED_BUDGETS = 2

#: The globalised phase tries the primal active-set method (once, for at most 3 m + 50
#: working-set changes) after this many outer iterations without convergence. Measured on
#: the first 40 cold trials of bench/stress.py: 5-47 outer iterations, 35 of 40 within 20; on
#: the reference QP with a 0.1 rad step bound (tests/core/test_qp_accuracy.py), condensed, the
#: outer iteration did not converge in 60 at s <= 1e-6 while the primal method from there did.
GLOBAL_PRIMAL_AFTER = 20


def _block(kkt: KKTSolver, problem: QPProblem, up: np.ndarray, lo: np.ndarray, *, max_iter: int,
           rtol: float, accept_rtol: float, patience: int = BLOCK_PATIENCE,
           single_changes: bool = False) -> PDASOutcome:
    """The block iteration; after ``patience`` iterations without progress it stops, or with
    ``single_changes`` goes on changing one row per iteration (the Judice-Pires safeguard:
    Murty's fixed-order rule, finite when H is positive definite on the rows' span)."""
    d, g, l, u = problem.data, problem.g, problem.l, problem.u
    n, m = d.n, d.m
    fin_u, fin_l, eq, bmag, up, lo = _rows(problem, up, lo)
    seen: set[bytes] = set()
    tf = 0.0
    best, stall = m + 1, 0
    best_xy: tuple[np.ndarray, np.ndarray] | None = None
    for it in range(1, max_iter + 1):
        key = np.packbits(up).tobytes() + np.packbits(lo).tobytes()
        if key in seen and single_changes and stall < patience:
            stall = patience  # a repeated set: switch to single changes (below)
        elif key in seen:
            return PDASOutcome(None, None, up, lo, it - 1, False, "cycling (active set repeated)", tf, best_xy)
        seen.add(key)
        W = np.flatnonzero(up | lo)
        t0 = time.perf_counter()
        rhs = np.concatenate([-g, np.where(up[W], u[W], l[W])])
        sol = kkt.solve(W, rhs)
        tf += time.perf_counter() - t0
        if sol is None:
            return PDASOutcome(None, None, up, lo, it, False, "singular KKT system (dependent active rows)", tf,
                               best_xy)
        x = sol[:n]
        y = np.zeros(m)
        y[W] = sol[n:]
        Ax = np.asarray(d.A @ x).reshape(-1)
        tol = rtol * (d.a_row * float(np.max(np.abs(x), initial=0.0)) + bmag) + 1e-300
        over = fin_u & ~eq & (Ax - u > tol)
        under = fin_l & ~eq & (l - Ax > tol)
        ytol = rtol * float(np.max(np.abs(y), initial=0.0)) + 1e-300
        wrong_up = up & ~eq & (y < -ytol)
        wrong_lo = lo & (y > ytol)
        if not (over.any() or under.any() or wrong_up.any() or wrong_lo.any()):
            why = problem.residuals(x, y).inaccuracy(accept_rtol)
            if why:
                return PDASOutcome(None, None, up, lo, it, False, f"KKT solve inaccurate ({why})", tf, (x, y))
            return PDASOutcome(x, y, up, lo, it, True, "converged", tf)
        bad = over | under | wrong_up | wrong_lo
        count = int(np.count_nonzero(bad))
        if count < best:
            best, stall, best_xy = count, 0, (x, y)
        else:
            stall += 1
            if stall >= patience and not single_changes:
                return PDASOutcome(None, None, up, lo, it, False,
                                   f"no progress in {patience} iterations ({best} rows wrong)", tf, best_xy)
        if stall >= patience:
            i = int(np.flatnonzero(bad)[-1])
            keep = np.zeros(m, dtype=bool)
            keep[i] = True
            over, under, wrong_up, wrong_lo = over & keep, under & keep, wrong_up & keep, wrong_lo & keep
        up = (up & ~wrong_up) | over
        lo = ((lo & ~wrong_lo) | under) & ~up
    return PDASOutcome(None, None, up, lo, max_iter, False, f"no convergence in {max_iter} iterations", tf, best_xy)


def _globalised(kkt: KKTSolver, problem: QPProblem, block: PDASOutcome, *, rtol: float,
                accept_rtol: float) -> PDASOutcome:
    """The proximal augmented Lagrangian (``proximal``) from the block phase's best iterate; after
    each outer iteration, block iterations from the active set it identifies (exact answer);
    after ``GLOBAL_PRIMAL_AFTER`` of them, once, the primal active-set method."""
    from .proximal import proximal_step

    d, g, l, u = problem.data, problem.g, problem.l, problem.u
    assert block.best is not None
    # from the feasible point x = 0 when there is one (delta = 0 from a feasible trial), else
    # from the block phase's best iterate; multipliers from 0 (a wrong active set's can be off
    # by orders of magnitude)
    start = _feasible_start(problem, np.zeros(d.n))
    x = start.copy() if start is not None else block.best[0].copy()
    y = np.zeros(d.m)
    iters, tf = block.iterations, block.factor_time_s
    newton = kkt.newton()
    hmax = max(float(np.max(d.h_row, initial=0.0)), 1e-300)
    a2 = np.maximum(d.a_row2, 1e-300)
    rho = GLOBAL_RHO0 * hmax / a2
    rho_max = 1e12 * hmax / a2
    sigma = 1e-12 * hmax
    viol_old: np.ndarray | None = None
    last = block
    solved_outer = unsolved = 0
    for outer in range(1, GLOBAL_MAX_OUTER + 1):
        t0 = time.perf_counter()
        tol = max(1e-9, 1e-4 * 0.1 ** solved_outer)
        x, y_new, steps, solved = proximal_step(d.H, g, d.A, l, u, x, y, rho, sigma, newton, grad_rtol=tol)
        tf += time.perf_counter() - t0
        iters += steps
        last = _block(kkt, problem, y_new > 0, y_new < 0, max_iter=GLOBAL_BLOCK_ITER, rtol=rtol,
                      accept_rtol=accept_rtol, patience=1)
        iters += last.iterations
        tf += last.factor_time_s
        if not last.converged and d.n <= NNLS_MAX_N:
            # degenerate optimum (more rows at their bounds than the step has freedom, or
            # dependent ones): the rows near their bounds at x, reduced to a set with
            # multipliers of the right signs by nonnegative least squares
            guess = _sign_correct_set(problem, x)
            if guess is not None:
                last = _block(kkt, problem, guess[0], guess[1], max_iter=GLOBAL_BLOCK_ITER, rtol=rtol,
                              accept_rtol=accept_rtol, patience=1)
                iters += last.iterations
                tf += last.factor_time_s
        if not last.converged and outer == GLOBAL_PRIMAL_AFTER:
            # slow progress (the inner problems of a dense, degenerate QP can stay unsolved; the
            # block iteration cycles among rows at their bounds with multipliers near zero): the
            # primal active-set method (its working set stays independent: no cycling among
            # dependent rows) from the feasible point nearest x on the segment from a feasible
            # start, with the rows the multipliers point at as its first working set
            start = _feasible_start(problem, x)
            if start is not None:
                start = _toward(problem, start, x)
                last = _primal(kkt, problem, start, y_new > 0, y_new < 0, max_iter=3 * d.m + 50,
                               rtol=rtol, accept_rtol=accept_rtol)
                iters += last.iterations
                tf += last.factor_time_s
        if last.converged:
            last.iterations, last.factor_time_s = iters, tf
            last.reason = f"converged (globalised: {outer} augmented-Lagrangian iterations)"
            return last
        if not solved:
            unsolved += 1
            if unsolved < GLOBAL_UNSOLVED_BUDGETS:
                continue      # the inner problem goes on from x with the same multipliers
        unsolved = 0          # (after two budgets without reaching the tolerance: update anyway)
        solved_outer += 1
        Ax = np.asarray(d.A @ x).reshape(-1)
        viol = np.abs(Ax - np.clip(Ax, l, u))
        if viol_old is not None:
            slow = viol > 0.25 * viol_old
            rho = np.where(slow, np.minimum(10.0 * rho, rho_max), rho)
        viol_old = viol
        y = y_new
    return PDASOutcome(None, None, last.up, last.lo, iters, False,
                       f"{block.reason}; globalised phase: no convergence in {GLOBAL_MAX_OUTER} outer iterations", tf)


def _sign_correct_set(problem: QPProblem, x: np.ndarray, near_rtol: float = 1e-7
                      ) -> tuple[np.ndarray, np.ndarray] | None:
    """Rows at their bounds at x (to ``near_rtol`` of their size) reduced to a subset whose
    multipliers have the right signs, by nonnegative least squares on stationarity:
    min |A_S' y + H x + g| with y_i >= 0 at an upper bound, <= 0 at a lower one. Lawson and
    Hanson's method returns a solution on linearly independent rows (Caratheodory), which is
    what an exact KKT solve needs. (up, lo) masks, or None when no row is near a bound."""
    from scipy.optimize import nnls

    d, g, l, u = problem.data, problem.g, problem.l, problem.u
    Ax = np.asarray(d.A @ x).reshape(-1)
    size = d.a_row * float(np.max(np.abs(x), initial=0.0)) + problem.bound_size + 1e-300
    eq = np.isfinite(u) & (l == u)
    near_u = np.isfinite(u) & (np.abs(u - Ax) <= near_rtol * size)
    near_l = np.isfinite(l) & (np.abs(Ax - l) <= near_rtol * size) & ~near_u
    S = np.flatnonzero(near_u | near_l)
    if S.size == 0:
        return None
    sign = np.where(near_u[S], 1.0, -1.0)
    rows_S: Any = d.A[S]
    AS = rows_S.toarray() if sp.issparse(rows_S) else np.asarray(rows_S)
    rhs = -(np.asarray(d.H @ x).reshape(-1) + g)
    eqS = eq[S]
    # equality rows take either sign: a column for each
    cols = np.vstack([(AS * sign[:, None]), -AS[eqS]]).T
    try:
        coef, _ = nnls(cols, rhs, maxiter=50 * cols.shape[1])
    except RuntimeError:
        return None
    k = S.size
    yS = coef[:k] * sign
    yS[np.flatnonzero(eqS)] -= coef[k:]
    up = np.zeros(d.m, dtype=bool)
    lo = np.zeros(d.m, dtype=bool)
    on = yS != 0
    up[S[on & (yS > 0)]] = True
    lo[S[on & (yS < 0)]] = True
    up |= eq
    return up, lo & ~up


def guess_active(problem: QPProblem, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The active rows an approximate answer (x, y) points at: (up, lo) masks.

    Row i counts as active at the side its multiplier points at when it is closer to that
    bound, relative to the row's size, than its multiplier is to zero, relative to max |y|
    (a scale-free form of OSQP's polishing rule u_i - A_i x < y_i, which compares a slack
    with a multiplier and fails when the multipliers are tiny, as here). Equality rows are
    always active.
    """
    d, l, u = problem.data, problem.l, problem.u
    Ax = np.asarray(d.A @ x).reshape(-1)
    fin_u, fin_l = np.isfinite(u), np.isfinite(l)
    size = d.a_row * float(np.max(np.abs(x), initial=0.0)) + _bmag(problem) + 1e-300
    yn = float(np.max(np.abs(y), initial=0.0)) + 1e-300
    w = np.abs(y) / yn
    slack_up = np.where(fin_u, np.where(fin_u, u, 0.0) - Ax, np.inf) / size
    slack_lo = np.where(fin_l, Ax - np.where(fin_l, l, 0.0), np.inf) / size
    up = fin_u & (((y > 0) & (slack_up < w)) | (l == u))
    lo = ~up & fin_l & (y < 0) & (slack_lo < w)
    return up, lo


def refine_active_set(H: Any, g: np.ndarray, A: Any, l: np.ndarray, u: np.ndarray, x: np.ndarray,
                      y: np.ndarray, *, max_iter: int = 30, rtol: float = PDAS_RTOL,
                      accept_rtol: float = ACCEPT_RTOL, kkt: KKTSolver | None = None) -> PDASOutcome:
    """:func:`pdas` started from the active set of an approximate answer (x, y) (:func:`guess_active`)."""
    kkt, problem = _prepared(H, g, A, l, u, kkt)
    up, lo = guess_active(problem, x, y)
    return _pdas(kkt, problem, up, lo, max_iter=max_iter, rtol=rtol, accept_rtol=accept_rtol)


def primal_active_set(H: Any, g: np.ndarray, A: Any, l: np.ndarray, u: np.ndarray, x0: np.ndarray,
                      up: np.ndarray | None = None, lo: np.ndarray | None = None, *, max_iter: int | None = None,
                      rtol: float = PDAS_RTOL, accept_rtol: float = ACCEPT_RTOL,
                      kkt: KKTSolver | None = None) -> PDASOutcome:
    """The primal active-set method (Nocedal & Wright, Alg. 16.3) from a feasible x0: slow, but sure.

    Each iteration solves the equality-constrained QP of the working set W exactly and
    moves from x towards its solution as far as the rows outside W allow (ratio test); a
    row that stops the move joins W. At the solution of W's QP the row with the most
    wrong-signed multiplier leaves W; when none is wrong, x is the optimum. From an x0 on
    the rows of its first working set, the objective never increases and W stays linearly
    independent (a blocking row is not in the span of W's rows, since the move lies in their
    null space), so unlike :func:`pdas` it does not cycle among dependent rows; it needs one
    KKT solve per change of W instead of one per block of changes. A first working set that
    x0 is only near (the rows an interior-point answer points at) is reached along a
    feasible segment (each such row lies between its value at x0 and its bound) and saves
    most of the changes. Used when :func:`pdas` does not converge.

    Args:
        x0: a feasible start (rows violated by rounding are accepted: a move further into
            them is blocked at once). up, lo: rows of W at the start (default: none).
        max_iter: KKT solves before giving up (default 3 m + 50).
        Other arguments as :func:`pdas`.
    """
    kkt, problem = _prepared(H, g, A, l, u, kkt)
    m = problem.data.m
    up = np.zeros(m, dtype=bool) if up is None else up
    lo = np.zeros(m, dtype=bool) if lo is None else lo
    return _primal(kkt, problem, np.asarray(x0, dtype=float), up, lo,
                   max_iter=3 * m + 50 if max_iter is None else max_iter, rtol=rtol, accept_rtol=accept_rtol)


def _primal(kkt: KKTSolver, problem: QPProblem, x0: np.ndarray, up: np.ndarray, lo: np.ndarray, *,
            max_iter: int, rtol: float, accept_rtol: float) -> PDASOutcome:
    d, g, l, u = problem.data, problem.g, problem.l, problem.u
    n, m = d.n, d.m
    fin_u, fin_l, eq, bmag, up, lo = _rows(problem, up, lo)
    x = x0.copy()
    Ax = np.asarray(d.A @ x).reshape(-1)
    tf = 0.0
    for it in range(1, max_iter + 1):
        W = np.flatnonzero(up | lo)
        t0 = time.perf_counter()
        sol = kkt.solve(W, np.concatenate([-g, np.where(up[W], u[W], l[W])]))
        tf += time.perf_counter() - t0
        if sol is None:
            return PDASOutcome(None, None, up, lo, it, False, "singular KKT system (dependent working rows)", tf)
        xW = sol[:n]
        AxW = np.asarray(d.A @ xW).reshape(-1)
        tol = rtol * (d.a_row * max(float(np.max(np.abs(x), initial=0.0)), float(np.max(np.abs(xW), initial=0.0)))
                      + bmag) + 1e-300
        free = ~(up | lo)
        over = free & fin_u & (AxW - u > tol)
        under = free & fin_l & (l - AxW > tol)
        if not (over.any() or under.any()):
            x, Ax = xW, AxW
            y = np.zeros(m)
            y[W] = sol[n:]
            ytol = rtol * float(np.max(np.abs(y), initial=0.0)) + 1e-300
            wrong = np.where(up & ~eq, -y, 0.0) + np.where(lo, y, 0.0)
            if not np.any(wrong > ytol):
                why = problem.residuals(x, y).inaccuracy(accept_rtol)
                if why:
                    return PDASOutcome(None, None, up, lo, it, False, f"KKT solve inaccurate ({why})", tf)
                return PDASOutcome(x, y, up, lo, it, True, "converged", tf)
            i = int(np.argmax(wrong))
            up[i] = lo[i] = False
            continue
        # move towards xW until the first row outside W blocks (a row already violated by
        # rounding blocks at once)
        with np.errstate(divide="ignore", invalid="ignore"):
            a_over = np.where(over, (np.where(fin_u, u, 0.0) - Ax) / (AxW - Ax), np.inf)
            a_under = np.where(under, (np.where(fin_l, l, 0.0) - Ax) / (AxW - Ax), np.inf)
        a_over = np.where(np.isnan(a_over), 0.0, a_over)
        a_under = np.where(np.isnan(a_under), 0.0, a_under)
        i_o, i_u = int(np.argmin(a_over)), int(np.argmin(a_under))
        if a_over[i_o] <= a_under[i_u]:
            alpha, i, side_up = a_over[i_o], i_o, True
        else:
            alpha, i, side_up = a_under[i_u], i_u, False
        alpha = min(max(float(alpha), 0.0), 1.0)
        x = x + alpha * (xW - x)
        Ax = Ax + alpha * (AxW - Ax)
        if side_up:
            up[i] = True
        else:
            lo[i] = True
    return PDASOutcome(None, None, up, lo, max_iter, False, f"no convergence in {max_iter} working-set changes", tf)


@dataclass
class Verified:
    """Outcome of :func:`verify`: the accepted (x, y) or None, and how it was obtained."""

    x: np.ndarray | None
    y: np.ndarray | None
    refined: bool
    iterations: int
    reason: str

    @property
    def ok(self) -> bool:
        return self.x is not None


def verify(problem: QPProblem, x: np.ndarray, y: np.ndarray, *, kkt: KKTSolver | None,
           rtol: float = ACCEPT_RTOL, max_iter: int = 30, primal: bool = True) -> Verified:
    """Accept (x, y) if it passes the acceptance rule; else refine it; else refuse it.

    Refinement: :func:`pdas` from the active set (x, y) points at; if that does not converge
    (it can cycle among degenerate rows: a trajectory that rides the limit has many active
    rows with multipliers near zero) and ``primal``, :func:`primal_active_set` from x (when x
    is feasible to 1e-9 relative) or from 0 (when that is feasible), with the guessed rows as
    its first working set, for at most ``PRIMAL_MAX_CHANGES`` working-set changes (measured:
    2-60 on the reference QP at p = 100, 72 on the p = 400 sparse one). ``kkt`` None: no
    refinement (the answer is accepted or refused as it is). A refused answer has
    x = y = None and ``reason`` says why.
    """
    if math.isfinite(float(np.add.reduce(x)) + float(np.add.reduce(y))) or (
            np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        why = problem.residuals(x, y).inaccuracy(rtol)
        if not why:
            return Verified(x, y, False, 0, "")
    else:
        why = "non-finite answer"
    if kkt is None:
        return Verified(None, None, False, 0, why)
    x0, y0 = np.nan_to_num(x), np.nan_to_num(y)
    if kkt.data is not problem.data:
        raise ValueError("verify: kkt was built for another QP than problem")
    up, lo = guess_active(problem, x0, y0)
    prtol = PDAS_RTOL  # feasibility and signs stay tight whatever the acceptance tolerance
    out = _pdas(kkt, problem, up, lo, max_iter=max_iter, rtol=prtol, accept_rtol=rtol, globalise=False)
    iters = out.iterations
    if not out.converged and primal:
        start = _feasible_start(problem, x0)
        if start is not None:
            first = out.reason
            out = _primal(kkt, problem, start, up, lo, max_iter=PRIMAL_MAX_CHANGES, rtol=prtol, accept_rtol=rtol)
            iters += out.iterations
            if not out.converged:
                out.reason = f"{first}; primal active-set method: {out.reason}"
    if out.converged:
        return Verified(out.x, out.y, True, iters, "")
    return Verified(None, None, False, iters, f"{why}; active-set refinement: {out.reason}")


#: ``LastActiveSet`` factorises the Schur complement of new rows W at once when |W|^2 n is at
#: most this (p = 100: 33 rows, 1.1e5), otherwise only once the rows have settled (the same in
#: the last two accepted answers).
LAST_SET_EAGER_WORK = 2e7

#: ``LastActiveSet`` is not used above this many unknowns (n + |W|), and ``KKTSolver`` keeps
#: the dense LU factors of its last KKT matrix up to it. At p = 1,000 (1,330 unknowns) a solve
#: with kept Schur factors took 6.9 ms (one BLAS thread; 28 ms with two on a loaded machine)
#: and a new set's factors 0.1-0.4 s, against DAQP's warm-started 10 ms trial.
LAST_SET_MAX_UNKNOWNS = 1000


class LastActiveSet:
    """The rows with a nonzero multiplier in the last accepted answer of one design, tried first.

    Consecutive ILC trials mostly have the same active set (after the first few trials one
    or two rows change, most trials none). :meth:`solve` solves the equality-constrained QP
    of those rows held at this trial's bounds -- one exact KKT solve, with the factors the
    ``KKTSolver`` kept from the last time -- and returns it only when it passes the
    acceptance rule; it is then the exact optimum of this trial's QP (feasible, multipliers
    of the right signs, stationary: the KKT conditions of a convex QP). Otherwise None, and
    the backend solves as it would have. Dense problems only (a sparse design's backend,
    ``pdas``, warm-starts from the last active set itself).
    """

    def __init__(self, kkt: KKTSolver) -> None:
        self.kkt = kkt
        self._rows: np.ndarray | None = None
        self._upper = np.zeros(0, dtype=bool)
        self._lower = np.zeros(0, dtype=np.intp)
        self._settled = False
        self.answered = 0          # trials answered here

    def prepare(self) -> None:
        """Do the once-per-design work now (H's Cholesky factor, the compiled acceptance check, the
        BLAS thread control) rather than in the first trial that needs it."""
        if self.kkt.schur() is not None:
            warm_inaccuracy_on_rows()
            _blas()            # (finding the BLAS libraries takes milliseconds, once per process)

    @property
    def rows(self) -> np.ndarray | None:
        """The rows tried first (indices into A), or None."""
        return self._rows

    def remember(self, y: np.ndarray | None) -> None:
        """Keep the rows with y_i != 0 of an accepted answer (None: forget)."""
        if y is None:
            self._rows, self._settled = None, False
            return
        rows = np.flatnonzero(y)
        upper = y[rows] > 0
        self._settled = (self._rows is not None and np.array_equal(rows, self._rows)
                         and np.array_equal(upper, self._upper))
        self._rows, self._upper = rows, upper
        self._lower = np.flatnonzero(~upper)     # positions (in rows) held at their lower bound

    def _usable(self, rows: np.ndarray) -> bool:
        """Factors kept for these rows, or worth computing now (module constants above)."""
        schur = self.kkt.schur()
        if schur is None:
            return False
        if schur.kept(rows):
            return True
        n = self.kkt.data.n
        if n + rows.size > LAST_SET_MAX_UNKNOWNS:
            return False
        return float(rows.size) ** 2 * n <= LAST_SET_EAGER_WORK or self._settled

    def solve(self, problem: QPProblem, rtol: float = ACCEPT_RTOL) -> tuple[np.ndarray, np.ndarray] | None:
        """(x, y) from the kept rows if it passes the acceptance rule at ``rtol``, else None.

        The rule is applied from the KKT system's own residual (its first block is H x + g + A' y)
        and one product A x (``QPProblem.inaccuracy_on_rows``): with the factors kept, a trial
        costs one solve through them (:class:`SchurKKT`), one residual and one A x; only when
        that answer fails the rule, one step of iterative refinement and the rule once more.
        """
        rows = self._rows
        if rows is None or problem.data is not self.kkt.data or not self._usable(rows):
            return None
        d = problem.data
        n = d.n
        rhs = np.empty(n + rows.size)
        np.negative(problem.g, out=rhs[:n])
        b = rhs[n:]
        np.take(problem.u, rows, out=b)
        if self._lower.size:
            b[self._lower] = problem.l[rows[self._lower]]
        if not math.isfinite(float(np.add.reduce(b))):
            return None        # a kept row lost its bound
        schur = self.kkt.schur()
        got = None if schur is None else schur.solve(rows, rhs, refine=0)
        for attempt in range(2):       # unrefined first (it mostly passes), then one refinement step
            if got is None:
                return None
            sol, res = got
            x = sol[:n]
            y_rows = sol[n:]
            Ax = d.A @ x
            if not problem.inaccuracy_on_rows(x, rows, y_rows, res[:n], Ax, rtol):
                break
            if attempt == 1:
                return None
            assert schur is not None
            got = schur.refine(rows, rhs, sol, res)
        y = np.zeros(d.m)
        y[rows] = y_rows
        self.answered += 1
        return x, y


def _feasible_start(problem: QPProblem, x: np.ndarray, rtol: float = 1e-9) -> np.ndarray | None:
    """x if it is feasible to ``rtol`` relative (an interior-point or active-set answer), else 0 if
    that is feasible (delta = 0 from a feasible trial), else None."""
    d = problem.data
    for cand in (x, np.zeros(d.n)):
        Ax = np.asarray(d.A @ cand).reshape(-1)
        size = d.a_row * float(np.max(np.abs(cand), initial=0.0)) + _bmag(problem) + 1e-300
        if np.all(np.maximum(problem.l - Ax, Ax - problem.u) <= rtol * size):
            return cand
    return None


def _toward(problem: QPProblem, x0: np.ndarray, x: np.ndarray) -> np.ndarray:
    """The point of the segment from the feasible x0 towards x farthest from x0 that is still
    feasible (x itself when it is feasible): the feasible set is convex."""
    d, l, u = problem.data, problem.l, problem.u
    a0 = np.asarray(d.A @ x0).reshape(-1)
    da = np.asarray(d.A @ (x - x0)).reshape(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        room = np.where(da > 0, (u - a0) / da, np.where(da < 0, (l - a0) / da, np.inf))
    alpha = float(np.clip(np.min(np.where(np.isnan(room), np.inf, room), initial=1.0), 0.0, 1.0))
    return x0 + alpha * (x - x0)


def _bmag(problem: QPProblem) -> np.ndarray:
    """|l_i| + |u_i| over the finite bounds: the bound part of each row's size."""
    return problem.bound_size


def _rows(problem: QPProblem, up: np.ndarray, lo: np.ndarray) -> tuple[np.ndarray, ...]:
    """(finite upper, finite lower, equality rows, |l| + |u|, up, lo): a starting working set made
    consistent (equality rows in it at their upper side, a row on one side only, finite bounds)."""
    l, u = problem.l, problem.u
    fin_u, fin_l = np.isfinite(u), np.isfinite(l)
    eq = fin_u & (l == u)
    up = (np.asarray(up, dtype=bool) | eq) & fin_u
    lo = np.asarray(lo, dtype=bool) & ~up & fin_l
    return fin_u, fin_l, eq, _bmag(problem), up, lo
