"""The QP interface every backend implements, its results, its errors and its acceptance rule.

Every QP of the project has the form of Eqs. (12)-(13) of the paper, written as one
two-sided inequality:

    minimise  1/2 x' H x + g' x   subject to   l <= A x <= u        (Eqs. 12, 13)

(an equality row has l = u; a one-sided row uses -inf or +inf). In iterative learning
control H and A are fixed by the design and only g, l, u change from trial to trial, so a
backend is set up once (``QPSolver.setup``) and solved once per trial (``QPSolver.solve``),
warm-started from the previous trial's answer.

Dual convention (OSQP's): y_i > 0 when the upper bound of row i is active, y_i < 0 when the
lower bound is, and the KKT stationarity condition is H x + g + A' y = 0.

Accuracy (the one acceptance rule, :meth:`KKTResidual.inaccuracy`). An answer (x, y) is
accepted only when each of its KKT residuals is at rounding level *relative to the terms it
is made of*, row by row:

* stationarity  |H x + g + A' y|_i  <=  rtol (||H_i||_1 |x|_inf + |g_i| + ||A_:i||_1 |y|_inf),
* primal        violation of row i  <=  rtol (||A_i||_1 |x|_inf + |l_i| + |u_i|)   (finite bounds),
* complementarity: a row with a multiplier is at its bound, |y_i|/|y|_inf * slack_i <= rtol * (the same row scale),
* dual sign     |y_i| / |y|_inf <= rtol where y_i pushes against an infinite bound.

This is a componentwise backward error (Oettli-Prager): an accepted (x, y) is the exact
optimum of a QP whose data differ from the given ones by ``rtol`` relative, entry by entry,
so its step is as accurate as the data allow whatever the conditioning. A norm-wise test
(||H x + g + A' y|| <= tol max(1, ...)) is not: on the reference-loop QP, H = sI + P_D'P_D
with s = 1e-8 has condition number 5e7 and multipliers of order 1e-16, and an answer with
norm-wise relative stationarity 1e-4 was 1 % away from the exact step.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
import scipy.sparse as sp

__all__ = [
    "ACCEPT_RTOL",
    "INFEASIBLE_STATUSES",
    "INVALID_BOUNDS",
    "KKTResidual",
    "QPData",
    "QPProblem",
    "QPResult",
    "QPSetupError",
    "QPSolver",
    "REFUSED",
    "as_matrix",
    "as_vector",
    "kkt_residual",
]

#: Largest accepted relative KKT residual, each measure (see the module docstring). An exact
#: active-set solve reaches 1e-16 .. 1e-14 on the reference-loop QP at s = 1e-4 .. 1e-10.
ACCEPT_RTOL = 1e-14

#: Status of an answer the acceptance rule refused (after refinement, when the backend refines).
REFUSED = "residual check failed"

#: Status of a trial whose bounds cross (l > u somewhere): infeasible by construction.
INVALID_BOUNDS = "invalid bounds"

#: The statuses that mean "this QP has no feasible point" (the one infeasibility rule, used by
#: every law through ``QPResult.infeasible``).
INFEASIBLE_STATUSES = frozenset({"primal infeasible", "primal infeasible inaccurate", INVALID_BOUNDS})


class QPSetupError(ValueError):
    """Bad QP data (shapes, non-finite entries, l > u at set-up, a solve before setup)."""


# --------------------------------------------------------------------------- input checks
def as_matrix(M: Any, name: str, *, dense: bool = False) -> np.ndarray | sp.csc_matrix:
    """M as a finite 2-D float matrix: a C-ordered ndarray if ``dense``, else scipy.sparse CSC."""
    if sp.issparse(M):
        out: np.ndarray | sp.csc_matrix = M.toarray() if dense else sp.csc_matrix(M, dtype=float)
    else:
        arr = np.asarray(M, dtype=float)
        if arr.ndim != 2:
            raise QPSetupError(f"{name} must be a 2-D matrix, got shape {arr.shape}")
        out = np.array(arr, dtype=float, order="C", copy=True) if dense else sp.csc_matrix(arr)
    values = out if isinstance(out, np.ndarray) else out.data
    if not np.all(np.isfinite(values)):
        raise QPSetupError(f"{name} has non-finite entries")
    return np.asarray(out, dtype=float) if dense else out


def as_vector(v: Any, n: int, name: str, *, allow_inf: bool = False) -> np.ndarray:
    """v as a float vector of shape (n,) (a scalar is broadcast); NaN never, +/-inf only if allowed."""
    return _vector(v, n, name, allow_inf)[0]


_F64 = np.dtype(np.float64)


def _vector(v: Any, n: int, name: str, allow_inf: bool) -> tuple[np.ndarray, bool]:
    """(as_vector's vector, whether every entry is finite)."""
    if type(v) is np.ndarray and v.dtype == _F64 and v.shape == (n,):
        arr = v     # (the common case, a float vector of the right shape: no conversion, no copy)
    else:
        arr = np.asarray(v, dtype=float).reshape(-1) if np.ndim(v) else np.full(n, float(v))
        if arr.shape != (n,):
            raise QPSetupError(f"{name} has shape {arr.shape}, expected ({n},)")
    # a finite sum proves every entry finite (one reduction); otherwise look entry by entry
    if math.isfinite(float(np.add.reduce(arr))):
        return arr, True
    if allow_inf:
        if np.isnan(arr).any():
            raise QPSetupError(f"{name} contains NaN")
    elif not np.all(np.isfinite(arr)):
        raise QPSetupError(f"{name} has non-finite entries")
    return arr, bool(np.all(np.isfinite(arr)))


def _abs_sum(M: Any, axis: int) -> np.ndarray:
    return np.asarray(abs(M).sum(axis=axis), dtype=float).reshape(-1)


def _sq_sum_rows(M: Any) -> np.ndarray:
    """||M_i||_2^2 per row."""
    sq = M.multiply(M) if sp.issparse(M) else np.square(M)
    return np.asarray(sq.sum(axis=1), dtype=float).reshape(-1)


def _finite_abs(v: np.ndarray) -> np.ndarray:
    return np.where(np.isfinite(v), np.abs(v), 0.0)


# --------------------------------------------------------------------------- data
class QPData:
    """The fixed part of one QP, H (n, n) and A (m, n), with the norms its residuals are scaled by.

    Built once at ``setup`` by :meth:`QPData.checked`; H and A are kept in the form the backend
    uses (dense ndarray or scipy.sparse). ``h_row`` = ||H_i||_1, ``a_row`` = ||A_i||_1 and
    ``a_col`` = ||A_:j||_1 are the row/column sizes of the acceptance rule; ``a_row2`` = ||A_i||_2^2.
    """

    def __init__(self, H: np.ndarray | sp.spmatrix, A: np.ndarray | sp.spmatrix) -> None:
        self.H, self.A = H, A
        self.n, self.m = int(H.shape[0]), int(A.shape[0])
        self.h_row = _abs_sum(H, 1)
        self.a_row = _abs_sum(A, 1)
        self.a_col = _abs_sum(A, 0)
        self.a_row2 = _sq_sum_rows(A)

    @property
    def dense(self) -> bool:
        return isinstance(self.H, np.ndarray)

    @classmethod
    def checked(cls, H: Any, A: Any, l: Any, u: Any, *, dense: bool = False
                ) -> tuple["QPData", np.ndarray, np.ndarray]:
        """Validate set-up data (square symmetric H, A with n columns, l <= u) -> (data, l, u)."""
        Hm = as_matrix(H, "H", dense=dense)
        n = Hm.shape[0]
        if Hm.shape != (n, n):
            raise QPSetupError(f"H must be square, got shape {Hm.shape}")
        asym = abs(Hm - Hm.T).max() if n else 0.0
        if asym > 1e-10 * max(1.0, float(abs(Hm).max()) if n else 1.0):
            raise QPSetupError("H is not symmetric")
        if asym:   # (an exactly symmetric H is kept as given: no copy of a large sparse H)
            Hm = 0.5 * (Hm + Hm.T)
        Am = as_matrix(A, "A", dense=dense)
        if Am.shape[1] != n:
            raise QPSetupError(f"A has {Am.shape[1]} columns, H is {n} x {n}")
        if not dense:
            Hm, Am = sp.csc_matrix(Hm), sp.csc_matrix(Am)
        m = Am.shape[0]
        lv = as_vector(l, m, "l", allow_inf=True)
        uv = as_vector(u, m, "u", allow_inf=True)
        if np.any(lv > uv):
            raise QPSetupError("l > u in setup bounds")
        return cls(Hm, Am), lv, uv

    def trial(self, g: Any, l: Any, u: Any, l_last: np.ndarray, u_last: np.ndarray
              ) -> "QPProblem | QPResult":
        """One trial's problem from g (n,) and l, u (m,) or None (keep the last ones).

        Returns a not-ok QPResult (status ``INVALID_BOUNDS``) when l > u somewhere: the QP is
        infeasible by construction and no backend is asked.
        """
        gv = as_vector(g, self.n, "g")
        lv, lfin = (l_last, None) if l is None else _vector(l, self.m, "l", True)
        uv, ufin = (u_last, None) if u is None else _vector(u, self.m, "u", True)
        if (lv > uv).any():
            bad = int(np.argmax(lv - uv))
            return QPResult(None, None, INVALID_BOUNDS, False,
                            message=f"l > u at row {bad} ({lv[bad]:.6g} > {uv[bad]:.6g}): infeasible by construction")
        return QPProblem(self, gv, lv, uv, (lfin and ufin) if lfin is not None and ufin is not None else None)


@dataclass(frozen=True)
class QPProblem:
    """One trial's QP: the fixed data and this trial's g (n,), l, u (m,)."""

    data: QPData
    g: np.ndarray
    l: np.ndarray
    u: np.ndarray
    finite: bool | None = None    # every bound finite, when known

    @functools.cached_property
    def bounds_finite(self) -> bool:
        """Every bound is finite (then the residuals need no masks)."""
        if self.finite is not None:
            return self.finite
        return math.isfinite(float(np.add.reduce(self.l)) + float(np.add.reduce(self.u)))

    @functools.cached_property
    def bound_size(self) -> np.ndarray:
        """|l_i| + |u_i| over the finite bounds: the bound part of each row's size."""
        if self.bounds_finite:
            return np.abs(self.l) + np.abs(self.u)
        return _finite_abs(self.l) + _finite_abs(self.u)

    def residuals(self, x: np.ndarray, y: np.ndarray) -> "KKTResidual":
        """The KKT residuals of (x, y) for this QP (the one place they are computed)."""
        return _residuals(self, np.asarray(x, dtype=float), np.asarray(y, dtype=float))

    def inaccuracy_on_rows(self, x: np.ndarray, rows: np.ndarray, y_rows: np.ndarray, stationarity: np.ndarray,
                           Ax: np.ndarray, rtol: float = ACCEPT_RTOL) -> str:
        """``residuals(x, y).inaccuracy(rtol)`` for a y that is zero outside ``rows``, from parts already at hand.

        ``stationarity`` is H x + g + A' y (n,) (an exact KKT solve has it as the first block of
        its residual), ``Ax`` is A x (m,). The same rule with the same row scales, computed in
        fewer operations: complementarity only on ``rows`` (every other product |y_i| slack_i is
        0), no dual-sign measure when every bound is finite (it is 0 then). With an infinite
        bound it is ``residuals`` itself.
        """
        if not self.bounds_finite:
            y = np.zeros(self.data.m)
            y[rows] = y_rows
            return self.residuals(x, y).inaccuracy(rtol)
        return _inaccuracy_on_rows(self, x, rows, y_rows, stationarity, Ax, rtol)


# --------------------------------------------------------------------------- residuals
@dataclass(frozen=True)
class KKTResidual:
    """Optimality measures of a candidate (x, y) for the QP of Eqs. (12)-(13).

    Absolute measures (inf-norms):
        stationarity: ||H x + g + A' y||.
        primal: largest violation of l <= A x <= u (0 when feasible).
        complementarity: largest |y_i| * slack_i over the side y_i points at.
        dual_sign: largest |y_i| pushing against an infinite bound.
        scale: max(1, ||H x||, ||g||, ||A' y||).
    Relative measures (the acceptance rule; see the module docstring):
        rel_stationarity, rel_primal, rel_complementarity, rel_dual_sign.
    """

    stationarity: float
    primal: float
    complementarity: float
    dual_sign: float
    scale: float
    rel_stationarity: float = 0.0
    rel_primal: float = 0.0
    rel_complementarity: float = 0.0
    rel_dual_sign: float = 0.0

    @property
    def max(self) -> float:
        """The largest of the absolute measures."""
        return max(self.stationarity, self.primal, self.complementarity, self.dual_sign)

    @property
    def relative(self) -> float:
        """The largest of the relative measures."""
        return max(self.rel_stationarity, self.rel_primal, self.rel_complementarity, self.rel_dual_sign)

    def inaccuracy(self, rtol: float = ACCEPT_RTOL) -> str:
        """'' when every relative measure is at most ``rtol`` (accept), else which ones are not.

        Primal feasibility is always required to ``min(rtol, ACCEPT_RTOL)``: a looser ``rtol``
        loosens the optimality conditions only, never the limits.
        """
        prim_tol = min(rtol, ACCEPT_RTOL)
        bad = [f"{name} {value:.1e} (> {tol:.0e})" for name, value, tol in (
            ("stationarity", self.rel_stationarity, rtol), ("primal", self.rel_primal, prim_tol),
            ("complementarity", self.rel_complementarity, rtol), ("dual sign", self.rel_dual_sign, rtol))
            if not value <= tol]
        return "" if not bad else "relative KKT residuals too large: " + ", ".join(bad)


_maxr = np.maximum.reduce
_TINY = 1e-300


def _amax(v: np.ndarray) -> float:
    """max(v) (0 for an empty v): the ufunc's reduction, without ndarray.max's Python wrapper."""
    return float(_maxr(v, initial=0.0))


def _residuals(problem: QPProblem, x: np.ndarray, y: np.ndarray) -> KKTResidual:
    # (the per-update cost at small n is numpy's per-call overhead, so each measure is made in
    # as few calls as possible, in place where a temporary is not needed afterwards)
    d, g, l, u = problem.data, problem.g, problem.l, problem.u
    A = d.A
    Hx = np.asarray(d.H @ x, dtype=float).reshape(-1)
    Ax = np.asarray(A @ x, dtype=float).reshape(-1)
    Aty = np.asarray(A.T @ y, dtype=float).reshape(-1)
    ay = np.abs(y)
    xn = float(_maxr(np.abs(x), initial=0.0))
    yn = float(_maxr(ay, initial=0.0))
    abs_g = np.abs(g)
    scale = max(1.0, float(_maxr(np.abs(Hx), initial=0.0)), float(_maxr(abs_g, initial=0.0)),
                float(_maxr(np.abs(Aty), initial=0.0)))
    r = Hx + g
    r += Aty
    np.abs(r, out=r)
    # r_i / den_i; a zero row of zero data has r_i = 0 (then 0 / tiny = 0)
    den = d.h_row * xn
    den += abs_g
    den += d.a_col * yn
    den += _TINY
    stat = _amax(r)
    r /= den
    rel_s = _amax(r)
    den_p = d.a_row * xn
    den_p += problem.bound_size
    if problem.bounds_finite:
        lo_gap, up_gap = Ax - l, u - Ax
        # violation: max(-min(lo_gap, up_gap), 0); |y_i| times the slack on the side y_i points at
        worst = np.minimum(lo_gap, up_gap)
        np.negative(worst, out=worst)
        prim = _amax(worst)
        comp = np.where(y > 0, up_gap, lo_gap)
        np.abs(comp, out=comp)
        comp *= ay
        worst /= den_p + _TINY
        rel_p = _amax(worst)
        top = 0.0
    else:
        with np.errstate(invalid="ignore"):
            viol = np.maximum(np.maximum(l - Ax, Ax - u), 0.0)
        up_fin, lo_fin = np.isfinite(u), np.isfinite(l)
        y_up, y_lo = np.maximum(y, 0.0), np.maximum(-y, 0.0)
        slack_up = np.where(up_fin, np.abs(np.where(up_fin, u, 0.0) - Ax), 0.0)
        slack_lo = np.where(lo_fin, np.abs(Ax - np.where(lo_fin, l, 0.0)), 0.0)
        comp = np.maximum(np.where(up_fin, y_up * slack_up, 0.0), np.where(lo_fin, y_lo * slack_lo, 0.0))
        sign = np.maximum(np.where(up_fin, 0.0, y_up), np.where(lo_fin, 0.0, y_lo))
        prim = _amax(viol)
        rel_p = _amax(viol / (den_p + _TINY))
        top = _amax(sign)
    comp_max = _amax(comp)
    den_p *= yn
    den_p += _TINY
    comp /= den_p
    rel_c = _amax(comp)
    return KKTResidual(
        stationarity=stat, primal=prim, complementarity=comp_max, dual_sign=top, scale=scale,
        rel_stationarity=rel_s, rel_primal=rel_p, rel_complementarity=rel_c,
        rel_dual_sign=top / yn if yn > 0 else 0.0)


def _rel_on_rows_py(x: np.ndarray, rows: np.ndarray, y_rows: np.ndarray, stat: np.ndarray, Ax: np.ndarray,
                    g: np.ndarray, l: np.ndarray, u: np.ndarray, h_row: np.ndarray, a_col: np.ndarray,
                    a_row: np.ndarray) -> tuple[float, float, float]:
    """(rel_stationarity, rel_primal, rel_complementarity) of ``_residuals`` for a y zero outside ``rows``
    and finite bounds, in one pass (compiled by numba: ``_rel_on_rows``). A NaN measure stays NaN."""
    xn = 0.0
    for i in range(x.size):
        xn = max(xn, abs(x[i]))
    yn = 0.0
    for k in range(y_rows.size):
        yn = max(yn, abs(y_rows[k]))
    rel_s = 0.0
    for i in range(x.size):
        v = abs(stat[i]) / (h_row[i] * xn + abs(g[i]) + a_col[i] * yn + 1e-300)
        if v > rel_s or v != v:
            rel_s = v if rel_s == rel_s else rel_s
    rel_p = 0.0
    for i in range(Ax.size):
        v = max(l[i] - Ax[i], Ax[i] - u[i]) / (a_row[i] * xn + abs(l[i]) + abs(u[i]) + 1e-300)
        if v > rel_p or v != v:
            rel_p = v if rel_p == rel_p else rel_p
    rel_c = 0.0
    for k in range(rows.size):
        i = rows[k]
        gap = u[i] - Ax[i] if y_rows[k] > 0 else Ax[i] - l[i]
        v = abs(gap) * abs(y_rows[k]) / ((a_row[i] * xn + abs(l[i]) + abs(u[i]) + 1e-300) * yn + 1e-300)
        if v > rel_c or v != v:
            rel_c = v if rel_c == rel_c else rel_c
    return rel_s, rel_p, rel_c


@functools.cache
def _rel_on_rows() -> Any:
    """``_rel_on_rows_py`` compiled (numba, cached on disk: the first compile takes about a second)."""
    import numba

    return numba.njit(cache=True, nogil=True)(_rel_on_rows_py)


def warm_inaccuracy_on_rows() -> None:
    """Compile (or load from numba's cache) the kernel of ``QPProblem.inaccuracy_on_rows`` now."""
    one, row = np.ones(1), np.zeros(1, dtype=np.intp)
    _rel_on_rows()(one, row, one, one, one, one, one, one, one, one, one)


def _inaccuracy_on_rows(problem: QPProblem, x: np.ndarray, rows: np.ndarray, y_rows: np.ndarray,
                        stationarity: np.ndarray, Ax: np.ndarray, rtol: float) -> str:
    # (the measures of _residuals, every bound finite, y zero outside rows; see inaccuracy_on_rows)
    d = problem.data
    rel_s, rel_p, rel_c = _rel_on_rows()(x, rows, y_rows, stationarity, Ax, problem.g, problem.l, problem.u,
                                         d.h_row, d.a_col, d.a_row)
    if rel_s <= rtol and rel_p <= min(rtol, ACCEPT_RTOL) and rel_c <= rtol:
        return ""
    return KKTResidual(0.0, 0.0, 0.0, 0.0, 1.0, rel_stationarity=rel_s, rel_primal=rel_p,
                       rel_complementarity=rel_c).inaccuracy(rtol)


def kkt_residual(H: Any, g: np.ndarray, A: Any, l: np.ndarray, u: np.ndarray, x: np.ndarray,
                 y: np.ndarray) -> KKTResidual:
    """KKT residuals of (x, y) for min 1/2 x'Hx + g'x s.t. l <= A x <= u (Eqs. 12-13).

    Shapes: H (n, n), g (n,), A (m, n), l, u (m,) (entries may be +/-inf), x (n,), y (m,);
    dense or scipy.sparse matrices. OSQP's dual sign convention (y > 0: upper bound active).
    """
    data = QPData(H, A)
    return QPProblem(data, np.asarray(g, dtype=float), np.asarray(l, dtype=float),
                     np.asarray(u, dtype=float)).residuals(x, y)


# --------------------------------------------------------------------------- result
@dataclass
class QPResult:
    """Outcome of one QP solve.

    Attributes:
        x: (n,) primal solution, or None when there is none worth using.
        y: (m,) duals (sign convention in the module docstring), or None.
        status: "solved", or why not: "primal infeasible", "invalid bounds", "residual check failed",
            "maximum iterations reached", "cycling", ... (``infeasible`` tells the kinds apart).
        ok: True only if the backend found an optimum AND it passed the acceptance rule
            (``residuals().inaccuracy() == ''``).
        iterations: solver iterations (including any active-set refinement).
        solve_time_s: wall time of the solve call, seconds.
        message: human-readable detail (why not ok, how the answer was obtained).
        info: backend-specific detail (e.g. "backend", "refined").
        problem: the QP that was solved (for ``residuals``).
    """

    x: np.ndarray | None
    y: np.ndarray | None
    status: str
    ok: bool
    iterations: int = 0
    solve_time_s: float = 0.0
    message: str = ""
    info: dict[str, Any] = field(default_factory=dict, repr=False)
    problem: QPProblem | None = field(default=None, repr=False)
    _kkt: KKTResidual | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def infeasible(self) -> bool:
        """The QP has no feasible point (the one infeasibility rule: ``INFEASIBLE_STATUSES``)."""
        return self.status in INFEASIBLE_STATUSES

    def residuals(self) -> KKTResidual | None:
        """KKT residuals of (x, y) for the solved QP, computed once; None without x, y or problem."""
        if self._kkt is None and self.x is not None and self.y is not None and self.problem is not None:
            self._kkt = self.problem.residuals(self.x, self.y)
        return self._kkt

    @property
    def primal_residual(self) -> float:
        """Largest violation of l <= A x <= u (absolute, units of A x); NaN without an answer."""
        k = self.residuals()
        return float("nan") if k is None else k.primal

    @property
    def dual_residual(self) -> float:
        """||H x + g + A' y||_inf (absolute); NaN without an answer."""
        k = self.residuals()
        return float("nan") if k is None else k.stationarity


# --------------------------------------------------------------------------- interface
@runtime_checkable
class QPSolver(Protocol):
    """A QP backend: set up once per design, solved once per trial.

    ``setup(H, A, l, u)`` fixes H (n, n) symmetric positive semidefinite and A (m, n), dense or
    scipy.sparse, with initial bounds; ``solve(g, l=None, u=None)`` updates the linear term and
    (when given) the bounds, solves warm-started from the previous trial and returns a
    QPResult. Implementations never raise for an infeasible, failed or inaccurate solve: they
    return ok=False with a status and no x.
    """

    name: str

    def setup(self, H: Any, A: Any, l: np.ndarray, u: np.ndarray) -> None: ...

    def solve(self, g: np.ndarray, l: np.ndarray | None = None, u: np.ndarray | None = None) -> QPResult: ...
