"""Clarabel backend: a primal-dual interior-point method with a sparse LDL' factorisation.

Feasible to its (tight) tolerances on every problem measured and linear in p on the banded
sparse formulation, but an interior point stops at a tolerance: on the ILC QP its step is
only accurate to about tol / s (lambda_min(H) = s), measured 1e-2 .. 1e2 relative on the
reference loop. Its answer is therefore refined on the active set it points at by an exact
KKT solve (``active_set.verify``), or refused. No warm start exists for an interior-point
method; the symbolic factorisation is reused across trials (Clarabel's data update of q
and b).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp

from .active_set import KKTSolver, verify
from .interface import ACCEPT_RTOL, REFUSED, QPData, QPResult, QPSetupError
from .registry import register_solver

__all__ = ["ClarabelSolver", "CLARABEL_SETTINGS"]

#: Clarabel settings: its default tolerances (1e-8); tighter ones end "AlmostSolved" on the
#: condensed reference QP (most trials at 1e-9, all at 1e-10) and are not needed, since the
#: answer is refined on its active set anyway.
CLARABEL_SETTINGS: dict[str, Any] = {
    "verbose": False,
    "max_iter": 200,
    "tol_gap_abs": 1e-8,
    "tol_gap_rel": 1e-8,
    "tol_feas": 1e-8,
    "presolve_enable": False,
    "chordal_decomposition_enable": False,
}


class ClarabelSolver:
    """Clarabel (interior point, sparse LDL') backend.

    The two-sided rows become Clarabel's conic form A_c x + s = b, s in K: equality rows
    (l = u) in the zero cone, each finite upper bound as a row A_i x <= u_i and each finite
    lower bound as -A_i x <= -l_i in the nonnegative cone; infinite bounds produce no row.
    This row pattern is fixed at ``setup``; per trial only q = g and b change. If a trial's
    bounds change the pattern (a bound becomes infinite or an equality opens up), the solver
    is rebuilt.

    Args:
        residual_tol: the acceptance tolerance (``interface.ACCEPT_RTOL``).
        refine: refine Clarabel's answer on its active set (else accept or refuse it as it is).
        **settings: Clarabel settings overriding :data:`CLARABEL_SETTINGS`.
    """

    name = "clarabel"

    def __init__(self, residual_tol: float = ACCEPT_RTOL, refine: bool = True, **settings: Any) -> None:
        import clarabel

        probe = clarabel.DefaultSettings()
        unknown = [k for k in settings if not hasattr(probe, k)]
        if unknown:
            raise QPSetupError(f"ClarabelSolver: unknown settings {sorted(unknown)}")
        self.settings = {**CLARABEL_SETTINGS, **settings}
        self.residual_tol = float(residual_tol)
        self.refine = bool(refine)
        self._solver: Any = None
        self._data: QPData | None = None
        self._kkt: KKTSolver | None = None
        self.setup_time_s = 0.0
        self.rebuilds = 0

    def setup(self, H: Any, A: Any, l: np.ndarray, u: np.ndarray) -> None:
        """Fix H (n, n) PSD and A (m, n), dense or sparse; l, u (m,) initial bounds (set the row pattern)."""
        data, lv, uv = QPData.checked(H, A, l, u)
        self._data = data
        self._Hu = sp.triu(data.H, format="csc")
        self._Hu.sort_indices()
        self._Acsr = sp.csr_matrix(data.A)  # sparse: checked without dense=True
        self._l, self._u = lv, uv
        t0 = time.perf_counter()
        self._build(lv, uv)
        self.setup_time_s = time.perf_counter() - t0
        self._kkt = KKTSolver(data) if self.refine else None

    @staticmethod
    def _pattern(l: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        eq = (l == u) & np.isfinite(u)
        up = ~eq & np.isfinite(u)
        lo = ~eq & np.isfinite(l)
        return np.flatnonzero(eq), np.flatnonzero(up), np.flatnonzero(lo)

    def _build(self, l: np.ndarray, u: np.ndarray) -> None:
        import clarabel

        assert self._data is not None
        eq, up, lo = self._pattern(l, u)
        self._rows = (eq, up, lo)
        A = self._Acsr
        Ac = sp.vstack([A[eq], A[up], -A[lo]], format="csc")
        Ac.sort_indices()
        b = self._rhs(l, u)
        cones = []
        if eq.size:
            cones.append(clarabel.ZeroConeT(int(eq.size)))
        if up.size + lo.size:
            cones.append(clarabel.NonnegativeConeT(int(up.size + lo.size)))
        if not cones:  # an unconstrained QP still needs one (empty) cone
            Ac = sp.csc_matrix((0, self._data.n))
            b = np.zeros(0)
            cones.append(clarabel.NonnegativeConeT(0))
        st = clarabel.DefaultSettings()
        for k, v in self.settings.items():
            setattr(st, k, v)
        self._solver = clarabel.DefaultSolver(self._Hu, np.zeros(self._data.n), Ac, b, cones, st)

    def _rhs(self, l: np.ndarray, u: np.ndarray) -> np.ndarray:
        eq, up, lo = self._rows
        return np.concatenate([u[eq], u[up], -l[lo]])

    def solve(self, g: np.ndarray, l: np.ndarray | None = None, u: np.ndarray | None = None) -> QPResult:
        """Update q = g and b, solve, map the duals to OSQP's convention, accept, refine or refuse."""
        import clarabel

        if self._solver is None or self._data is None:
            raise QPSetupError("ClarabelSolver.solve called before setup")
        problem = self._data.trial(g, l, u, self._l, self._u)
        if isinstance(problem, QPResult):
            return problem
        lv, uv = problem.l, problem.u
        t0 = time.perf_counter()
        same = all(np.array_equal(a, b) for a, b in zip(self._pattern(lv, uv), self._rows, strict=True))
        if not same:
            self._build(lv, uv)
            self.rebuilds += 1
        self._solver.update(q=problem.g, b=self._rhs(lv, uv))
        sol = self._solver.solve()
        self._l, self._u = lv, uv
        st = sol.status
        status = {clarabel.SolverStatus.Solved: "solved",
                  clarabel.SolverStatus.AlmostSolved: "solved inaccurate",
                  clarabel.SolverStatus.PrimalInfeasible: "primal infeasible",
                  clarabel.SolverStatus.DualInfeasible: "dual infeasible",
                  clarabel.SolverStatus.AlmostPrimalInfeasible: "primal infeasible inaccurate",
                  clarabel.SolverStatus.AlmostDualInfeasible: "dual infeasible inaccurate",
                  clarabel.SolverStatus.MaxIterations: "maximum iterations reached",
                  clarabel.SolverStatus.MaxTime: "time limit reached",
                  clarabel.SolverStatus.NumericalError: "numerical error",
                  clarabel.SolverStatus.InsufficientProgress: "insufficient progress"}.get(st, str(st))
        iters = int(sol.iterations)
        meta: dict[str, Any] = {"clarabel_status": str(st), "rebuilt": not same, "refined": False}
        if status != "solved":
            return QPResult(None, None, status, False, iterations=iters, solve_time_s=time.perf_counter() - t0,
                            message=f"Clarabel status {st} after {iters} iterations", info=meta, problem=problem)
        x = np.array(sol.x, dtype=float)
        z = np.array(sol.z, dtype=float)
        eq, up, lo = self._rows
        y = np.zeros(self._data.m)
        ne, nu = eq.size, up.size
        y[eq] += z[:ne]
        y[up] += z[ne:ne + nu]
        y[lo] -= z[ne + nu:]
        out = verify(problem, x, y, kkt=self._kkt, rtol=self.residual_tol)
        dt = time.perf_counter() - t0
        meta["refined"] = out.refined
        if not out.ok:
            return QPResult(None, None, REFUSED, False, iterations=iters + out.iterations, solve_time_s=dt,
                            message=f"Clarabel's answer refused: {out.reason}", info=meta, problem=problem)
        how = f"; refined by {out.iterations} exact active-set solve(s)" if out.refined else ""
        return QPResult(out.x, out.y, "solved", True, iterations=iters + out.iterations, solve_time_s=dt,
                        message=f"{iters} interior-point iterations{how}", info=meta, problem=problem)


register_solver("clarabel", ClarabelSolver)
