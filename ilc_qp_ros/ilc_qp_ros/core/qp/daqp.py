"""DAQP backend: a dual active-set method for dense problems (the condensed ILC QP).

DAQP (daqp >= 0.6, ``daqp.Model``) is of the kind the paper's Section VII calls a standard
constrained QP solver. It factorises H once, keeps the previous trial's active set as the
warm start, and is the fastest backend on the condensed problem up to a few hundred
variables (``bench/results.json``). Its iterations run on H's Cholesky factor, so when H is
badly conditioned (H = sI + P_D'P_D, s <= 1e-8 on the reference loop: condition number
>= 5e7) the answer it reports as optimal can be inaccurate (relative stationarity 1e-4 at
s = 1e-8, a step 1 % away from the exact one); such an answer is refined on its active set
by an exact KKT solve (``active_set.verify``) or refused, never returned as it is.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from .active_set import KKTSolver, LastActiveSet, verify
from .interface import ACCEPT_RTOL, REFUSED, QPData, QPResult, QPSetupError
from .registry import register_solver

__all__ = ["DAQPSolver", "DAQP_SETTINGS"]

#: DAQP settings. ``primal_tol`` acts on rows normalised to unit infinity norm (see
#: DAQPSolver). ``progress_tol``/``cycle_tol``: the reference QP is degenerate (the feasible
#: trajectory rides the limit, many active rows have near-zero multipliers) and
#: ill-conditioned; with the defaults (1e-14, 10) DAQP stops with "cycling" at p = 1000,
#: with these it converges.
DAQP_SETTINGS: dict[str, Any] = {
    "primal_tol": 1e-10,
    "dual_tol": 1e-12,
    "progress_tol": 1e-16,
    "cycle_tol": 50,
    "iter_limit": 20_000,
}

_INF = 1e30

_STATUS = {1: "solved", 2: "solved (soft constraints)", -1: "primal infeasible", -2: "cycling",
           -3: "unbounded", -4: "maximum iterations reached", -5: "nonconvex",
           -6: "overdetermined initial active set", -7: "time limit reached"}


class DAQPSolver:
    """DAQP (dual active set, dense) backend.

    Set-up: H is factorised once; general rows of A are scaled to unit infinity norm (so
    ``primal_tol`` is relative to each row's size); rows with a single nonzero (e.g. the
    step bounds |delta| <= b of Sec. VII) become DAQP's simple bounds; rows with l = u are
    equalities. Per trial only f, the bounds and the warm start change (``Model.update``,
    O(m n)); the previous active set is the warm start. A failed warm-started solve is
    repeated once from an empty active set before ok=False is returned. Every answer passes
    the acceptance rule or is refined (``info["refined"]``) or refused (status ``REFUSED``).

    Args:
        residual_tol: the acceptance tolerance (``interface.ACCEPT_RTOL``).
        refine: refine an inaccurate answer on its active set (else refuse it at once).
        last_active_set: solve each trial first on the rows active in the last accepted answer
            (``active_set.LastActiveSet``: one exact KKT solve with kept factors, accepted only
            when it passes the acceptance rule; DAQP is asked only when it does not). Needs
            ``refine`` (the same exact KKT solves).
        **settings: DAQP settings overriding :data:`DAQP_SETTINGS`.
    """

    name = "daqp"

    def __init__(self, residual_tol: float = ACCEPT_RTOL, refine: bool = True, last_active_set: bool = True,
                 **settings: Any) -> None:
        import daqp  # noqa: F401  (imported here so the package imports without daqp)

        known = set(DAQP_SETTINGS) | {"zero_tol", "pivot_tol", "eps_prox", "eta_prox", "sing_tol",
                                      "refactor_tol", "time_limit", "eq_reduction", "fval_bound"}
        unknown = set(settings) - known
        if unknown:
            raise QPSetupError(f"DAQPSolver: unknown settings {sorted(unknown)}")
        self.settings = {**DAQP_SETTINGS, **settings}
        self.residual_tol = float(residual_tol)
        self.refine = bool(refine)
        self.use_last_active_set = bool(last_active_set)
        self._model: Any = None
        self._data: QPData | None = None
        self._kkt: KKTSolver | None = None
        self._last: LastActiveSet | None = None
        self.setup_time_s = 0.0
        self.refinements = 0

    def setup(self, H: Any, A: Any, l: np.ndarray, u: np.ndarray) -> None:
        """Fix H (n, n) (positive definite) and A (m, n), dense or sparse; l, u (m,) initial bounds."""
        import daqp

        data, lv, uv = QPData.checked(H, A, l, u, dense=True)
        Hd, Ad = data.H, data.A
        n, m = data.n, data.m
        # simple bounds: rows with exactly one nonzero, the first such row of each variable
        nnz_row = np.count_nonzero(Ad, axis=1)
        bound_row = np.full(n, -1)
        bound_coef = np.ones(n)
        for i in np.flatnonzero(nnz_row == 1):
            j = int(np.flatnonzero(Ad[i])[0])
            if bound_row[j] < 0:
                bound_row[j] = i
                bound_coef[j] = Ad[i, j]
        is_bound = np.zeros(m, dtype=bool)
        is_bound[bound_row[bound_row >= 0]] = True
        general = np.flatnonzero(~is_bound)
        Ag = Ad[general]
        scale = np.max(np.abs(Ag), axis=1, initial=0.0)
        scale = np.where(scale == 0.0, 1.0, scale)  # an all-zero row: feasible iff l <= 0 <= u
        self._n, self._m = n, m
        self._bound_row, self._bound_coef = bound_row, bound_coef
        self._general, self._gscale = general, scale
        has = bound_row >= 0
        self._has_all = bool(np.all(has))
        self._has = has
        self._brows = bound_row[has]
        self._bc = bound_coef[has]
        self._bc_pos = bool(np.all(self._bc > 0))
        self._no_eq = np.zeros(n + general.size, dtype=np.int32)   # sense without equality rows
        self._Ag = np.ascontiguousarray(Ag / scale[:, None])
        self._l, self._u = lv, uv
        bu, bl, sense = self._bounds(lv, uv)
        t0 = time.perf_counter()
        model = daqp.Model()
        model.settings = dict(self.settings)
        flag, _ = model.setup(Hd, np.zeros(n), self._Ag, bu, bl, sense.copy())
        if flag < 0:
            raise QPSetupError(f"DAQP setup failed with exit flag {flag} (is H positive definite?)")
        self.setup_time_s = time.perf_counter() - t0
        self._model = model
        self._eq0 = sense == 5          # the equality rows DAQP was given (its sense array is its own)
        self._data = data
        self._kkt = KKTSolver(data) if self.refine else None
        self._last = LastActiveSet(self._kkt) if self._kkt is not None and self.use_last_active_set else None
        if self._last is not None:
            self._last.prepare()       # (H's Cholesky factor and the compiled acceptance check: not in a trial)

    def _bounds(self, l: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """DAQP's (bupper, blower, sense): n simple bounds first, then the scaled general rows."""
        rows, c = self._brows, self._bc
        lo_r, up_r = l[rows] / c, u[rows] / c
        if not self._bc_pos:
            lo_r, up_r = np.where(c > 0, lo_r, up_r), np.where(c > 0, up_r, lo_r)
        if self._has_all:
            lo_b, up_b = lo_r, up_r
        else:
            lo_b = np.full(self._n, -_INF)
            up_b = np.full(self._n, _INF)
            lo_b[self._has], up_b[self._has] = lo_r, up_r
        gen = self._general
        bl = np.concatenate([lo_b, l[gen] / self._gscale])
        bu = np.concatenate([up_b, u[gen] / self._gscale])
        np.maximum(bl, -_INF, out=bl)
        np.minimum(bl, _INF, out=bl)
        np.maximum(bu, -_INF, out=bu)
        np.minimum(bu, _INF, out=bu)
        eq = bl == bu
        if not eq.any():
            return bu, bl, self._no_eq
        sense = np.zeros(bu.size, dtype=np.int32)
        sense[eq & (np.abs(bu) < _INF)] = 5
        return bu, bl, sense

    def _duals(self, lam: np.ndarray) -> np.ndarray:
        """Map DAQP's multipliers (bounds, scaled general rows) to the rows of A."""
        n = self._n
        y = np.zeros(self._m)
        y[self._brows] = (lam[:n] if self._has_all else lam[:n][self._has]) / self._bc
        y[self._general] = lam[n:] / self._gscale
        return y

    def solve(self, g: np.ndarray, l: np.ndarray | None = None, u: np.ndarray | None = None) -> QPResult:
        """Update f = g (and the bounds), solve warm-started, accept, refine or refuse the answer."""
        if self._model is None or self._data is None:
            raise QPSetupError("DAQPSolver.solve called before setup")
        problem = self._data.trial(g, l, u, self._l, self._u)
        if isinstance(problem, QPResult):
            return problem
        t0 = time.perf_counter()
        if self._last is not None:
            got = self._last.solve(problem, self.residual_tol)
            if got is not None:
                self._l, self._u = problem.l, problem.u
                rows = self._last.rows
                return QPResult(got[0], got[1], "solved", True, iterations=1, solve_time_s=time.perf_counter() - t0,
                                message=f"the last trial's active set ({0 if rows is None else rows.size} rows): "
                                        "one exact KKT solve",
                                info={"exitflag": None, "retried_cold": False, "refined": False,
                                      "last_active_set": True},
                                problem=problem)
        gv = np.ascontiguousarray(problem.g)
        bu, bl, sense = self._bounds(problem.l, problem.u)
        if (sense is not self._no_eq or self._eq0.any()) and not np.array_equal(sense == 5, self._eq0):
            self._eq0 = sense == 5
            self._model.update(f=gv, bupper=bu, blower=bl, sense=sense.copy())
        else:
            self._model.update(f=gv, bupper=bu, blower=bl)
        x, _f, flag, info = self._model.solve()
        iters = int(info["iterations"])
        retried = False
        if flag != 1:
            # once more from an empty active set (the warm start may have been the trouble)
            self._model.update(f=gv, bupper=bu, blower=bl, sense=sense.copy())
            x, _f, flag, info = self._model.solve()
            iters += int(info["iterations"])
            retried = True
        self._l, self._u = problem.l, problem.u
        status = _STATUS.get(int(flag), f"exit flag {flag}")
        meta: dict[str, Any] = {"exitflag": int(flag), "retried_cold": retried, "refined": False,
                                "last_active_set": False}
        if flag != 1:
            return QPResult(None, None, status, False, iterations=iters, solve_time_s=time.perf_counter() - t0,
                            message=f"DAQP exit flag {flag} ({status}) after {iters} iterations"
                                    + (" (also from a cold start)" if retried else ""), info=meta, problem=problem)
        x = np.array(x, dtype=float, copy=True)
        y = self._duals(np.asarray(info["lam"], dtype=float))
        out = verify(problem, x, y, kkt=self._kkt, rtol=self.residual_tol)
        dt = time.perf_counter() - t0
        meta["refined"] = out.refined
        note = "; warm start failed, solved from a cold start" if retried else ""
        if not out.ok:
            return QPResult(None, None, REFUSED, False, iterations=iters + out.iterations, solve_time_s=dt,
                            message=f"DAQP's answer refused: {out.reason}{note}", info=meta, problem=problem)
        if out.refined:
            self.refinements += 1
        if self._last is not None:
            self._last.remember(out.y)
        how = f"; refined by {out.iterations} exact active-set solve(s)" if out.refined else ""
        return QPResult(out.x, out.y, "solved", True, iterations=iters + out.iterations, solve_time_s=dt,
                        message=f"{iters} iterations{how}{note}", info=meta, problem=problem)


register_solver("daqp", DAQPSolver)
