"""More QP backends behind the ``qp.QPSolver`` interface (Section III of the paper).

Every backend solves the QP of Eqs. (12)-(13) in the two-sided form of ``core/qp.py``,

    minimise  1/2 x' H x + g' x   subject to   l <= A x <= u,

is set up once per design (H and A fixed) and solved once per trial with a new g, l, u.
Duals follow OSQP's convention (y_i > 0: upper bound of row i active; H x + g + A' y = 0).

* :class:`DAQPSolver` -- DAQP, a dual active-set method for dense problems (the "standard
  constrained QP solver" of Section VII is of this kind). It factorises H once, keeps the
  previous trial's active set as a warm start, and returns exact vertex solutions (the
  active rows hold to roundoff). Best for the condensed problem up to a few hundred
  variables (measured in ``bench/run.py``); on the badly conditioned, degenerate
  reference-loop QP at p = 1000 it can stop with "cycling", which is reported (ok=False),
  never returned as a step.
* :class:`ClarabelSolver` -- Clarabel, a primal-dual interior-point method with a sparse
  LDL' factorisation. Accurate to its (tight) tolerances on every problem we measured and
  linear in p on the banded non-condensed formulation of ``core/sparse.py``. No warm start
  exists for an interior-point method; the symbolic factorisation is reused across trials
  (Clarabel's data update of q and b).
* :class:`AutoSolver` -- chooses one of the above by problem size and falls back to a
  second backend when the first one fails (see ``AUTO_*`` constants for the thresholds,
  chosen from the benchmark).

All three return ``ok=True`` only when the solver reports an optimum AND the residuals
recomputed here (primal violation, stationarity) are within the stated tolerance.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .qp import QPResult, QPSetupError, QPSolver, _as_matrix, _as_vector, trial_inputs

__all__ = [
    "DAQPSolver",
    "ClarabelSolver",
    "AutoSolver",
    "DAQP_SETTINGS",
    "CLARABEL_SETTINGS",
    "AUTO_DENSE_MAX_N",
    "PDASSolver",
    "PDASOutcome",
    "BandedKKT",
    "pdas",
    "refine_active_set",
    "guess_active",
]

#: DAQP settings. ``primal_tol`` acts on rows normalised to unit infinity norm (see
#: DAQPSolver), so an active torque row of the reference loop (row norm ~400) is met to
#: ~4e-8 N m, 3e-10 of the 115 N m limit. ``progress_tol``/``cycle_tol``: the reference
#: QP is degenerate (the feasible trajectory rides the limit, many active rows have
#: near-zero multipliers) and ill-conditioned (H = sI + P_D'P_D, s ~ 1e-6); with the
#: defaults (1e-14, 10) DAQP stops with "cycling" at p = 1000, with these it converges.
DAQP_SETTINGS: dict[str, Any] = {
    "primal_tol": 1e-10,
    "dual_tol": 1e-12,
    "progress_tol": 1e-16,
    "cycle_tol": 50,
    "iter_limit": 20_000,
}

#: Clarabel settings: its default tolerances (1e-8). Measured on the reference QP (p = 100,
#: s = 1e-6): at 1e-9 most trials and at 1e-10 all trials end "AlmostSolved" on the condensed
#: problem. Either way the step is only accurate to about tol / s (lambda_min(H) = s): for
#: an exact step use PDASSolver, which refines an interior-point answer on its active set.
CLARABEL_SETTINGS: dict[str, Any] = {
    "verbose": False,
    "max_iter": 200,
    "tol_gap_abs": 1e-8,
    "tol_gap_rel": 1e-8,
    "tol_feas": 1e-8,
    "presolve_enable": False,
    "chordal_decomposition_enable": False,
}

#: AutoSolver: DAQP (dense active set) up to this many variables, PDAS above. Measured on
#: the condensed reference QP (bench/run.py): p = 100 DAQP 0.26 ms median; p = 1000 DAQP
#: 8 ms median / 114 ms p90 against 215 ms / 1650 ms for PDAS on the same dense problem.
#: Above ~2000 the condensed problem itself is the wrong choice (use core/sparse.py).
AUTO_DENSE_MAX_N = 2000

_INF = 1e30


def _dense(M: Any, name: str) -> np.ndarray:
    arr = M.toarray() if sp.issparse(M) else np.asarray(M, dtype=float)
    if arr.ndim != 2:
        raise QPSetupError(f"{name} must be a 2-D matrix, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise QPSetupError(f"{name} has non-finite entries")
    return np.array(arr, dtype=float, order="C", copy=True)


def _check_setup(H: Any, A: Any, l: Any, u: Any) -> tuple[int, int, np.ndarray, np.ndarray]:
    n = H.shape[0]
    if H.shape != (n, n):
        raise QPSetupError(f"H must be square, got shape {H.shape}")
    if A.shape[1] != n:
        raise QPSetupError(f"A has {A.shape[1]} columns, H is {n} x {n}")
    m = A.shape[0]
    lv = _as_vector(l, m, "l", allow_inf=True)
    uv = _as_vector(u, m, "u", allow_inf=True)
    if np.any(lv > uv):
        raise QPSetupError("l > u in setup bounds")
    return n, m, lv, uv


def _residuals(H: Any, A: Any, g: np.ndarray, l: np.ndarray, u: np.ndarray, x: np.ndarray,
               y: np.ndarray) -> tuple[float, float, float, float]:
    """(primal violation, stationarity, primal scale, dual scale), all inf-norms."""
    Hx = np.asarray(H @ x).reshape(-1)
    Ax = np.asarray(A @ x).reshape(-1)
    Aty = np.asarray(A.T @ y).reshape(-1)
    prim = float(max(np.max(np.maximum(l - Ax, Ax - u), initial=0.0), 0.0))
    dual = float(np.max(np.abs(Hx + g + Aty), initial=0.0))
    pscale = max(1.0, float(np.max(np.abs(Ax), initial=0.0)))
    dscale = max(1.0, float(np.max(np.abs(Hx), initial=0.0)), float(np.max(np.abs(g), initial=0.0)),
                 float(np.max(np.abs(Aty), initial=0.0)))
    return prim, dual, pscale, dscale


# --------------------------------------------------------------------------- DAQP
_DAQP_STATUS = {1: "solved", 2: "solved (soft constraints)", -1: "primal infeasible", -2: "cycling",
                -3: "unbounded", -4: "maximum iterations reached", -5: "nonconvex",
                -6: "overdetermined initial active set", -7: "time limit reached"}


class DAQPSolver:
    """DAQP (dual active set, dense) backend, daqp >= 0.6 ``daqp.Model`` API.

    Set-up: H is factorised once; general rows of A are scaled to unit infinity norm (so
    ``primal_tol`` is relative to each row's size); rows with a single nonzero (e.g. the
    step bounds |delta| <= b of Sec. VII) become DAQP's simple bounds; rows with l = u are
    equalities. Per trial only f, the bounds and the warm start change (``Model.update``,
    O(m n)); the previous active set is the warm start. A failed warm-started solve is
    repeated once from an empty active set before ``ok=False`` is returned.

    Args:
        residual_tol: relative tolerance for the recomputed residuals: the primal violation
            must be <= residual_tol * max(1, |A x|), the stationarity <= residual_tol * scale.
        **settings: DAQP settings overriding :data:`DAQP_SETTINGS`.
    """

    name = "daqp"

    def __init__(self, residual_tol: float = 1e-8, **settings: Any) -> None:
        import daqp  # noqa: F401

        known = set(DAQP_SETTINGS) | {"zero_tol", "pivot_tol", "eps_prox", "eta_prox", "sing_tol",
                                      "refactor_tol", "time_limit", "eq_reduction", "fval_bound"}
        unknown = set(settings) - known
        if unknown:
            raise QPSetupError(f"DAQPSolver: unknown settings {sorted(unknown)}")
        self.settings = {**DAQP_SETTINGS, **settings}
        self.residual_tol = float(residual_tol)
        self._model: Any = None
        self.setup_time_s = 0.0

    def setup(self, H: Any, A: Any, l: np.ndarray, u: np.ndarray) -> None:
        """Fix H (n, n) (positive definite) and A (m, n), dense or sparse; l, u (m,) initial bounds."""
        import daqp

        Hd = _dense(H, "H")
        Ad = _dense(A, "A")
        n, m, lv, uv = _check_setup(Hd, Ad, l, u)
        if np.max(np.abs(Hd - Hd.T), initial=0.0) > 1e-10 * max(1.0, np.max(np.abs(Hd), initial=0.0)):
            raise QPSetupError("H is not symmetric")
        Hd = 0.5 * (Hd + Hd.T)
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
        if np.any(scale == 0.0):
            # an all-zero row: keep it with unit scale (it is feasible iff l <= 0 <= u)
            scale = np.where(scale == 0.0, 1.0, scale)
        self._n, self._m = n, m
        self._H, self._A = Hd, Ad
        self._bound_row, self._bound_coef = bound_row, bound_coef
        self._general, self._gscale = general, scale
        self._Ag = np.ascontiguousarray(Ag / scale[:, None])
        self._l, self._u = lv, uv
        bu, bl, sense = self._bounds(lv, uv)
        t0 = time.perf_counter()
        model = daqp.Model()
        model.settings = dict(self.settings)
        flag, _ = model.setup(Hd, np.zeros(n), self._Ag, bu, bl, sense)
        if flag < 0:
            raise QPSetupError(f"DAQP setup failed with exit flag {flag} (is H positive definite?)")
        self.setup_time_s = time.perf_counter() - t0
        self._model = model
        self._sense0 = sense

    def _bounds(self, l: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """DAQP's (bupper, blower, sense): n simple bounds first, then the scaled general rows."""
        n = self._n
        lo_b = np.full(n, -_INF)
        up_b = np.full(n, _INF)
        has = self._bound_row >= 0
        rows = self._bound_row[has]
        c = self._bound_coef[has]
        lo_r, up_r = l[rows] / c, u[rows] / c
        lo_b[has] = np.where(c > 0, lo_r, up_r)
        up_b[has] = np.where(c > 0, up_r, lo_r)
        gl = l[self._general] / self._gscale
        gu = u[self._general] / self._gscale
        bl = np.clip(np.concatenate([lo_b, gl]), -_INF, _INF)
        bu = np.clip(np.concatenate([up_b, gu]), -_INF, _INF)
        sense = np.zeros(bu.size, dtype=np.int32)
        sense[(bl == bu) & (np.abs(bu) < _INF)] = 5
        return bu, bl, sense

    def _duals(self, lam: np.ndarray) -> np.ndarray:
        """Map DAQP's multipliers (bounds, scaled general rows) to the rows of A."""
        n = self._n
        y = np.zeros(self._m)
        has = self._bound_row >= 0
        y[self._bound_row[has]] = lam[:n][has] / self._bound_coef[has]
        y[self._general] = lam[n:] / self._gscale
        return y

    def solve(self, g: np.ndarray, l: np.ndarray | None = None, u: np.ndarray | None = None) -> QPResult:
        """Update f = g (and the bounds), solve warm-started, check exit flag and residuals."""
        if self._model is None:
            raise QPSetupError("DAQPSolver.solve called before setup")
        n, m = self._n, self._m
        gv, lv, uv, bad = trial_inputs(g, l, u, n, m, self._l, self._u)
        if bad is not None:
            return bad
        gv = np.ascontiguousarray(gv)
        bu, bl, sense = self._bounds(lv, uv)
        t0 = time.perf_counter()
        eq_changed = not np.array_equal(sense == 5, self._sense0 == 5)
        if eq_changed:
            self._sense0 = sense
            self._model.update(f=gv, bupper=bu, blower=bl, sense=sense)
        else:
            self._model.update(f=gv, bupper=bu, blower=bl)
        x, _f, flag, info = self._model.solve()
        iters = int(info["iterations"])
        retried = False
        if flag != 1:
            # once more from an empty active set (the warm start may have been the trouble)
            self._model.update(f=gv, bupper=bu, blower=bl, sense=sense)
            x, _f, flag, info = self._model.solve()
            iters += int(info["iterations"])
            retried = True
        dt = time.perf_counter() - t0
        self._l, self._u = lv, uv
        status = _DAQP_STATUS.get(int(flag), f"exit flag {flag}")
        meta = {"exitflag": int(flag), "retried_cold": retried}
        if flag != 1:
            return QPResult(None, None, status, False, iterations=iters, solve_time_s=dt,
                            message=f"DAQP exit flag {flag} ({status}) after {iters} iterations"
                                    + (" (also from a cold start)" if retried else ""), info=meta)
        x = np.array(x, dtype=float, copy=True)
        y = self._duals(np.asarray(info["lam"], dtype=float))
        prim, dual, pscale, dscale = _residuals(self._H, self._A, gv, lv, uv, x, y)
        ok = bool(np.all(np.isfinite(x)) and prim <= self.residual_tol * pscale and dual <= self.residual_tol * dscale)
        msg = f"{iters} iterations" + ("; warm start failed, solved from a cold start" if retried else "")
        if not ok:
            msg = (f"DAQP said solved but recomputed residuals exceed tolerance: primal {prim:.2e}, "
                   f"dual {dual:.2e} (tol {self.residual_tol:.0e} relative)")
        return QPResult(x if ok else None, y if ok else None, status if ok else "residual check failed", ok,
                        iterations=iters, solve_time_s=dt, primal_residual=prim, dual_residual=dual,
                        message=msg, info=meta)


# --------------------------------------------------------------------------- Clarabel
class ClarabelSolver:
    """Clarabel (interior point, sparse LDL') backend.

    The two-sided rows become Clarabel's conic form A_c x + s = b, s in K: equality rows
    (l = u) in the zero cone, each finite upper bound as a row A_i x <= u_i and each finite
    lower bound as -A_i x <= -l_i in the nonnegative cone; infinite bounds produce no row.
    This row pattern is fixed at ``setup``; per trial only q = g and b change (Clarabel's
    data update keeps the factorisation's symbolic analysis). If a trial's bounds change
    the pattern (a bound becomes infinite or an equality opens up), the solver is rebuilt.

    Args:
        residual_tol: as for DAQPSolver (recomputed relative residual bound for ok).
        **settings: Clarabel settings overriding :data:`CLARABEL_SETTINGS`.
    """

    name = "clarabel"

    def __init__(self, residual_tol: float = 1e-7, **settings: Any) -> None:
        import clarabel

        probe = clarabel.DefaultSettings()
        unknown = [k for k in settings if not hasattr(probe, k)]
        if unknown:
            raise QPSetupError(f"ClarabelSolver: unknown settings {sorted(unknown)}")
        self.settings = {**CLARABEL_SETTINGS, **settings}
        self.residual_tol = float(residual_tol)
        self._solver: Any = None
        self._H: sp.csc_matrix | None = None
        self.setup_time_s = 0.0
        self.rebuilds = 0

    def setup(self, H: Any, A: Any, l: np.ndarray, u: np.ndarray) -> None:
        """Fix H (n, n) PSD and A (m, n), dense or sparse; l, u (m,) initial bounds (set the row pattern)."""
        Hm = _as_matrix(H, "H")
        Am = _as_matrix(A, "A")
        n, m, lv, uv = _check_setup(Hm, Am, l, u)
        if Hm.nnz and abs(Hm - Hm.T).max() > 1e-10 * max(1.0, abs(Hm).max()):
            raise QPSetupError("H is not symmetric")
        self._n, self._m = n, m
        self._H, self._A = Hm, Am
        self._Atr = Am.T.tocsr()
        self._Hu = sp.triu(Hm, format="csc")
        self._Hu.sort_indices()
        self._l, self._u = lv, uv
        t0 = time.perf_counter()
        self._build(lv, uv)
        self.setup_time_s = time.perf_counter() - t0

    def _pattern(self, l: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        eq = (l == u) & np.isfinite(u)
        up = ~eq & np.isfinite(u)
        lo = ~eq & np.isfinite(l)
        return np.flatnonzero(eq), np.flatnonzero(up), np.flatnonzero(lo)

    def _build(self, l: np.ndarray, u: np.ndarray) -> None:
        import clarabel

        eq, up, lo = self._pattern(l, u)
        self._rows = (eq, up, lo)
        A = self._A.tocsr()
        Ac = sp.vstack([A[eq], A[up], -A[lo]], format="csc")
        Ac.sort_indices()
        b = self._rhs(l, u)
        cones = []
        if eq.size:
            cones.append(clarabel.ZeroConeT(int(eq.size)))
        if up.size + lo.size:
            cones.append(clarabel.NonnegativeConeT(int(up.size + lo.size)))
        if not cones:  # an unconstrained QP still needs one (empty) cone
            Ac = sp.csc_matrix((0, self._n))
            b = np.zeros(0)
            cones.append(clarabel.NonnegativeConeT(0))
        st = clarabel.DefaultSettings()
        for k, v in self.settings.items():
            setattr(st, k, v)
        self._solver = clarabel.DefaultSolver(self._Hu, np.zeros(self._n), Ac, b, cones, st)

    def _rhs(self, l: np.ndarray, u: np.ndarray) -> np.ndarray:
        eq, up, lo = self._rows
        return np.concatenate([u[eq], u[up], -l[lo]])

    def solve(self, g: np.ndarray, l: np.ndarray | None = None, u: np.ndarray | None = None) -> QPResult:
        """Update q = g and b, solve, map the duals to OSQP's convention, check residuals."""
        import clarabel

        if self._solver is None:
            raise QPSetupError("ClarabelSolver.solve called before setup")
        n, m = self._n, self._m
        gv, lv, uv, bad = trial_inputs(g, l, u, n, m, self._l, self._u)
        if bad is not None:
            return bad
        t0 = time.perf_counter()
        same = all(np.array_equal(a, b) for a, b in zip(self._pattern(lv, uv), self._rows))
        if not same:
            self._build(lv, uv)
            self.rebuilds += 1
        self._solver.update(q=gv, b=self._rhs(lv, uv))
        sol = self._solver.solve()
        dt = time.perf_counter() - t0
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
        meta = {"clarabel_status": str(st), "solve_time_clarabel": float(sol.solve_time), "rebuilt": not same}
        if status != "solved":
            return QPResult(None, None, status, False, iterations=iters, solve_time_s=dt,
                            message=f"Clarabel status {st} after {iters} iterations", info=meta)
        x = np.array(sol.x, dtype=float)
        z = np.array(sol.z, dtype=float)
        eq, up, lo = self._rows
        y = np.zeros(m)
        ne, nu = eq.size, up.size
        y[eq] += z[:ne]
        y[up] += z[ne:ne + nu]
        y[lo] -= z[ne + nu:]
        prim, dual, pscale, dscale = _residuals(self._H, self._A, gv, lv, uv, x, y)
        ok = bool(np.all(np.isfinite(x)) and prim <= self.residual_tol * pscale and dual <= self.residual_tol * dscale)
        msg = f"{iters} interior-point iterations"
        if not ok:
            msg = (f"Clarabel said solved but recomputed residuals exceed tolerance: primal {prim:.2e}, "
                   f"dual {dual:.2e} (tol {self.residual_tol:.0e} relative)")
        return QPResult(x if ok else None, y if ok else None, status if ok else "residual check failed", ok,
                        iterations=iters, solve_time_s=dt, primal_residual=prim, dual_residual=dual,
                        message=msg, info=meta)


# --------------------------------------------------------------------------- auto
class AutoSolver:
    """Chooses a backend by problem size at ``setup`` and falls back when it fails.

    n <= ``dense_max_n`` (default :data:`AUTO_DENSE_MAX_N`, from the benchmark): DAQP, falling
    back to the active-set backend PDAS; larger: PDAS (exact, warm-started, sparse LU),
    falling back to Clarabel. The fallback is set up on the first failure (the same H, A)
    and the trial is solved again with it; ``info["backend"]`` says which backend produced
    the result, ``chosen`` names the primary. ``primary`` / ``fallback`` (names or QPSolver
    instances) override the choice.

    For long trials (p in the thousands) the condensed problem itself is the bottleneck
    (dense p x p H and A); use the non-condensed formulation of ``core/sparse.py``.
    """

    name = "auto"

    def __init__(self, dense_max_n: int = AUTO_DENSE_MAX_N, primary: str | QPSolver | None = None,
                 fallback: str | QPSolver | None = None) -> None:
        self.dense_max_n = int(dense_max_n)
        self._primary_spec = primary
        self._fallback_spec = fallback
        self.chosen = ""
        self._fallback_name = ""
        self._primary: QPSolver | None = None
        self._fallback: QPSolver | None = None
        self._data: tuple[Any, Any, np.ndarray, np.ndarray] | None = None
        self.fallbacks_used = 0

    @staticmethod
    def _make(spec: str | QPSolver) -> QPSolver:
        if not isinstance(spec, str):
            return spec
        from .qp import OSQPSolver

        table = {"daqp": DAQPSolver, "clarabel": ClarabelSolver, "osqp": OSQPSolver, "pdas": PDASSolver}
        if spec not in table:
            raise QPSetupError(f"AutoSolver: unknown backend {spec!r}; known: {sorted(table)}")
        return table[spec]()

    def choose(self, n: int) -> tuple[str, str]:
        """(primary, fallback) backend names for n variables."""
        prim = "daqp" if n <= self.dense_max_n else "pdas"
        fb = "pdas" if prim == "daqp" else "clarabel"
        return prim, fb

    def setup(self, H: Any, A: Any, l: np.ndarray, u: np.ndarray) -> None:
        prim, fb = self.choose(H.shape[0])
        primary = self._make(self._primary_spec if self._primary_spec is not None else prim)
        self._fallback_spec_now = self._fallback_spec if self._fallback_spec is not None else fb
        self.chosen = primary.name
        self._fallback_name = (self._fallback_spec_now if isinstance(self._fallback_spec_now, str)
                               else self._fallback_spec_now.name)
        primary.setup(H, A, l, u)
        self._primary = primary
        self._fallback = None
        self._data = (H, A, l, u)

    def solve(self, g: np.ndarray, l: np.ndarray | None = None, u: np.ndarray | None = None) -> QPResult:
        if self._primary is None or self._data is None:
            raise QPSetupError("AutoSolver.solve called before setup")
        res = self._primary.solve(g, l, u)
        res.info["backend"] = self.chosen
        if res.ok or res.status == "invalid bounds":
            return res
        if self._fallback is None:
            H, A, l0, u0 = self._data
            self._fallback = self._make(self._fallback_spec_now)
            self._fallback.setup(H, A, l0 if l is None else l, u0 if u is None else u)
        res2 = self._fallback.solve(g, l, u)
        self.fallbacks_used += 1
        res2.info["backend"] = self._fallback_name
        res2.message = f"{self.chosen} failed ({res.status}: {res.message}); {self._fallback_name}: {res2.message}"
        res2.solve_time_s += res.solve_time_s
        res2.iterations += res.iterations
        return res2


# --------------------------------------------------------------------------- active-set refinement
class PDASOutcome:
    """Result of :func:`pdas`: x, y (None unless converged), the final active masks, iterations."""

    __slots__ = ("x", "y", "up", "lo", "iterations", "converged", "reason", "factor_time_s")

    def __init__(self, x: np.ndarray | None, y: np.ndarray | None, up: np.ndarray, lo: np.ndarray,
                 iterations: int, converged: bool, reason: str, factor_time_s: float) -> None:
        self.x, self.y, self.up, self.lo = x, y, up, lo
        self.iterations, self.converged, self.reason = iterations, converged, reason
        self.factor_time_s = factor_time_s


class BandedKKT:
    """KKT matrices [H A_W'; A_W 0] of one design, factorised as banded LU in a fixed order.

    The reverse Cuthill-McKee order of the full KKT pattern (all rows of A) is computed once;
    a subset W of rows keeps that order and at most that bandwidth. For the time-structured
    problems of ``core/sparse.py`` the bandwidth is a few dozen whatever p, so one LAPACK
    banded LU (dgbtrf, partial pivoting) costs O(p), with no fill beyond the band -- unlike a
    general sparse LU, whose fill-reducing order grows slightly superlinearly here.
    ``usable`` is False when the order gives a wide band (then use the sparse LU).
    """

    def __init__(self, Hs: sp.csc_matrix, As: sp.csr_matrix, max_band: int = 200) -> None:
        from scipy.sparse.csgraph import reverse_cuthill_mckee

        n, m = Hs.shape[0], As.shape[0]
        K = sp.bmat([[Hs, As.T], [As, None]], format="csr")
        self.n, self.m = n, m
        perm = reverse_cuthill_mckee(K, symmetric_mode=True)
        pos = np.empty(n + m, dtype=np.int64)
        pos[perm] = np.arange(n + m)
        coo = K.tocoo()
        self._r, self._c, self._v = coo.row, coo.col, coo.data
        self._pos = pos
        band = int(np.max(np.abs(pos[coo.row] - pos[coo.col]), initial=0))
        self.usable = band <= max_band

    def solve(self, W: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
        """Solve the KKT system of rows W for rhs (n + |W|,), with one refinement step."""
        from scipy.linalg import lapack

        n, m = self.n, self.m
        keep = np.zeros(n + m, dtype=bool)
        keep[:n] = True
        keep[n + W] = True
        order_keep = np.zeros(n + m, dtype=bool)
        order_keep[self._pos[keep]] = True
        newpos_in_order = np.cumsum(order_keep) - 1
        newpos = np.full(n + m, -1, dtype=np.int64)
        newpos[keep] = newpos_in_order[self._pos[keep]]
        sel = keep[self._r] & keep[self._c]
        r, c, v = newpos[self._r[sel]], newpos[self._c[sel]], self._v[sel]
        N = n + W.size
        kl = int(np.max(np.abs(r - c), initial=0))
        ab = np.zeros((3 * kl + 1, N), order="F")
        ab[2 * kl + r - c, c] = v
        lub, piv, info = lapack.dgbtrf(ab, kl, kl, overwrite_ab=True)
        if info != 0:
            return None
        # rhs in the local order: index i of (vars, W) -> newpos
        idx = np.concatenate([np.arange(n), n + W])
        b = np.empty(N)
        b[newpos[idx]] = rhs
        x, info = lapack.dgbtrs(lub, kl, kl, b, piv)
        if info != 0:
            return None
        Kloc = sp.csr_matrix((v, (r, c)), shape=(N, N))
        dx, _ = lapack.dgbtrs(lub, kl, kl, b - Kloc @ x, piv)
        x = x + dx
        out = x[newpos[idx]]
        return out if np.all(np.isfinite(out)) else None


def _kkt_solve(Hs: sp.csc_matrix, AW: sp.csr_matrix, rhs: np.ndarray) -> np.ndarray | None:
    """Solve [H A_W'; A_W 0] s = rhs by sparse LU (COLAMD order, partial pivoting) + refinement.

    Dependent active rows (e.g. a torque row, its neighbour and the rate row between them,
    all at their limits) make the matrix singular; then the -delta I regularised matrix is
    factorised instead and the solution refined against the exact one (it converges to a
    solution whenever the active rows are consistent, with least-norm-like multipliers).
    """
    K = sp.bmat([[Hs, AW.T], [AW, None]], format="csc") if AW.shape[0] else Hs
    k, n = AW.shape
    rnorm = float(np.max(np.abs(rhs), initial=0.0)) + 1e-300
    if k <= n:  # more active rows than variables: certainly singular, do not ask SuperLU
        try:
            lu = spla.splu(K, permc_spec="COLAMD", diag_pivot_thresh=1.0)
            sol = lu.solve(rhs)
            sol += lu.solve(rhs - K @ sol)
            if np.all(np.isfinite(sol)) and np.max(np.abs(K @ sol - rhs)) <= 1e-8 * rnorm * (1 + abs(K).max()):
                return sol
        except RuntimeError:  # exactly singular
            pass
    if k == 0:
        return None
    delta = 1e-10 * max(1.0, float(abs(AW).max())) ** 2
    Kd = (K - sp.block_diag([sp.csc_matrix(Hs.shape), delta * sp.identity(k)], format="csc")).tocsc()
    try:
        lu = spla.splu(Kd, permc_spec="COLAMD", diag_pivot_thresh=1.0)
        sol = lu.solve(rhs)
        for _ in range(10):
            sol += lu.solve(rhs - K @ sol)
    except RuntimeError:
        return None
    return sol if np.all(np.isfinite(sol)) else None  # pdas checks the KKT conditions itself


def pdas(H: Any, g: np.ndarray, A: Any, l: np.ndarray, u: np.ndarray, up: np.ndarray, lo: np.ndarray, *,
         max_iter: int = 30, rtol: float = 1e-11, kkt: BandedKKT | None = None) -> PDASOutcome:
    """Primal-dual active-set method for min 1/2 x'Hx + g'x s.t. l <= Ax <= u (Eqs. 12-13).

    Each iteration solves the equality-constrained QP of the current active set W exactly,
    [H A_W'; A_W 0] [x; y_W] = [-g; b_W] (sparse LU, so O(nnz) on the banded problems of
    ``core/sparse.py``), then moves the rows the new x violates into W and the rows whose
    multiplier has the wrong sign out of it (the primal-dual active-set rule: row i is
    upper-active iff y_i + c (A_i x - u_i) > 0, with c -> 0 on W and the complement). It stops
    when no row moves: then x is feasible, every active multiplier has the right sign and
    stationarity holds to rounding error -- the exact optimum, whatever the conditioning
    of H. Started from the previous trial's active set it usually needs one or two
    iterations in ILC (consecutive trials have nearly the same active set).

    Args:
        H (n, n), A (m, n): dense or sparse; g (n,); l, u (m,) (may be +/-inf; l = u: equality).
        up, lo: (m,) bool initial guess of the rows active at their upper / lower bound.
        max_iter: iterations before giving up (also stops on a repeated active set: cycling).
        rtol: feasibility and dual-sign tolerance, relative to each row's size
            (|A_i|_1 |x|_inf + |bounds|) and to max |y|.
        kkt: a BandedKKT of (H, A) to factorise with (else, or when it fails, sparse LU).
    """
    Hs = sp.csc_matrix(H, dtype=float)
    As = sp.csr_matrix(A, dtype=float)
    n, m = Hs.shape[0], As.shape[0]
    g = np.asarray(g, dtype=float)
    fin_u, fin_l = np.isfinite(u), np.isfinite(l)
    eq = fin_u & (l == u)
    row_norm = np.asarray(abs(As).sum(axis=1)).reshape(-1)
    bmag = np.where(fin_u, np.abs(np.where(fin_u, u, 0.0)), 0.0) + np.where(fin_l, np.abs(np.where(fin_l, l, 0.0)), 0.0)
    up = (np.asarray(up, dtype=bool) | eq) & fin_u
    lo = np.asarray(lo, dtype=bool) & ~up & fin_l
    seen: set[bytes] = set()
    tf = 0.0
    best, stall = m + 1, 0
    for it in range(1, max_iter + 1):
        key = np.packbits(up).tobytes() + np.packbits(lo).tobytes()
        if key in seen and stall < 3:
            stall = 3  # a repeated set: switch to single changes (below)
        elif key in seen:
            return PDASOutcome(None, None, up, lo, it - 1, False, "cycling (active set repeated)", tf)
        seen.add(key)
        W = np.flatnonzero(up | lo)
        t0 = time.perf_counter()
        rhs = np.concatenate([-g, np.where(up[W], u[W], l[W])])
        sol = kkt.solve(W, rhs) if kkt is not None and kkt.usable else None
        if sol is None:
            sol = _kkt_solve(Hs, As[W], rhs)
        tf += time.perf_counter() - t0
        if sol is None:
            return PDASOutcome(None, None, up, lo, it, False, "singular KKT system (dependent active rows)", tf)
        x = sol[:n]
        y = np.zeros(m)
        y[W] = sol[n:]
        Ax = As @ x
        tol = rtol * (row_norm * float(np.max(np.abs(x), initial=0.0)) + bmag) + 1e-300
        over = fin_u & ~eq & (Ax - u > tol)
        under = fin_l & ~eq & (l - Ax > tol)
        ytol = rtol * float(np.max(np.abs(y), initial=0.0)) + 1e-300
        wrong_up = up & ~eq & (y < -ytol)
        wrong_lo = lo & (y > ytol)
        if not (over.any() or under.any() or wrong_up.any() or wrong_lo.any()):
            Hx, Aty = Hs @ x, As.T @ y
            scale = max(float(np.max(np.abs(g), initial=0.0)), float(np.max(np.abs(Hx), initial=0.0)),
                        float(np.max(np.abs(Aty), initial=0.0)), 1e-300)
            if float(np.max(np.abs(Hx + g + Aty), initial=0.0)) > 1e-9 * scale:
                return PDASOutcome(None, None, up, lo, it, False, "KKT solve inaccurate", tf)
            return PDASOutcome(x, y, up, lo, it, True, "converged", tf)
        bad = over | under | wrong_up | wrong_lo
        count = int(np.count_nonzero(bad))
        if count < best:
            best, stall = count, 0
        else:
            stall += 1
        if stall >= 3:
            # Judice-Pires safeguard: block changes stopped reducing the number of wrong rows,
            # so change one row only (the last wrong one, Murty's fixed-order rule, which is
            # finite when H is positive definite on the rows' span)
            i = int(np.flatnonzero(bad)[-1])
            keep = np.zeros(m, dtype=bool)
            keep[i] = True
            over, under, wrong_up, wrong_lo = over & keep, under & keep, wrong_up & keep, wrong_lo & keep
        up = (up & ~wrong_up) | over
        lo = ((lo & ~wrong_lo) | under) & ~up
    return PDASOutcome(None, None, up, lo, max_iter, False, f"no convergence in {max_iter} iterations", tf)


def guess_active(A: Any, l: np.ndarray, u: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Active rows read off an approximate (x, y) (OSQP's polishing rule): (up, lo) masks."""
    Ax = np.asarray(A @ x).reshape(-1)
    fin_u, fin_l = np.isfinite(u), np.isfinite(l)
    up = fin_u & ((u - Ax < y) | (l == u))
    lo = ~up & fin_l & (Ax - l < -y)
    return up, lo


def refine_active_set(H: Any, g: np.ndarray, A: Any, l: np.ndarray, u: np.ndarray, x: np.ndarray,
                      y: np.ndarray, *, max_iter: int = 30, rtol: float = 1e-11,
                      kkt: BandedKKT | None = None) -> PDASOutcome:
    """:func:`pdas` started from the active set of an approximate answer (x, y).

    Why: the ILC Hessian H = sI + P_D'P_D has lambda_min = s (P_D has only p/2 rows), so a
    stationarity error e of an iterative solver becomes a step error of about e / s; with
    s = 1e-6 an interior-point answer accurate to 1e-8 can be off by 1e-2 in the step.
    """
    up, lo = guess_active(A, l, u, x, y)
    return pdas(H, g, A, l, u, up, lo, max_iter=max_iter, rtol=rtol, kkt=kkt)


class PDASSolver:
    """Exact warm-started active-set backend for large sparse QPs (``core/sparse.py``).

    Per trial: :func:`pdas` from the previous trial's final active set (the first trial
    starts from the equality rows only, i.e. the unconstrained optimum). If it does not
    converge, the ``seed`` backend (default Clarabel) solves the QP and :func:`pdas` restarts
    from that answer's active set; if that fails too, the seed's own answer is returned when
    it passed its checks (``info["refined"] = False``), else ok=False.

    Each iteration costs one sparse LU of the KKT matrix, O(p) for the banded formulation.
    The answer satisfies the KKT conditions to rounding error (no solver tolerance), so
    it agrees with DAQP's on the condensed problem to ~1e-9 even when H is badly conditioned.

    Args:
        seed: backend name or QPSolver used when the warm-started iteration fails.
        max_iter: PDAS iterations per attempt. rtol: see :func:`pdas`.
        banded: factorise the KKT systems as banded LU in a reverse Cuthill-McKee order fixed
            at set-up (:class:`BandedKKT`; O(p) for the sparse ILC QP), else by sparse LU.
    """

    name = "pdas"

    def __init__(self, seed: str | QPSolver = "clarabel", max_iter: int = 30, rtol: float = 1e-11,
                 banded: bool = True) -> None:
        self._seed_spec = seed
        self.banded = bool(banded)
        self._seed: QPSolver | None = None
        self.max_iter = int(max_iter)
        self.rtol = float(rtol)
        self._H: sp.csc_matrix | None = None
        self.setup_time_s = 0.0
        self.seed_uses = 0

    def setup(self, H: Any, A: Any, l: np.ndarray, u: np.ndarray) -> None:
        t0 = time.perf_counter()
        Hm = _as_matrix(H, "H")
        Am = _as_matrix(A, "A")
        n, m, lv, uv = _check_setup(Hm, Am, l, u)
        if Hm.nnz and abs(Hm - Hm.T).max() > 1e-10 * max(1.0, abs(Hm).max()):
            raise QPSetupError("H is not symmetric")
        self._n, self._m = n, m
        self._H, self._A = Hm, Am.tocsr()
        self._l, self._u = lv, uv
        self._up = np.zeros(m, dtype=bool)
        self._lo = np.zeros(m, dtype=bool)
        self._seed = None
        self._kkt = BandedKKT(Hm.tocsc(), self._A) if self.banded else None
        self.setup_time_s = time.perf_counter() - t0

    def _seed_solver(self) -> QPSolver:
        if self._seed is None:
            spec = self._seed_spec
            if isinstance(spec, str):
                from .qp import OSQPSolver

                spec = {"clarabel": ClarabelSolver, "osqp": OSQPSolver, "daqp": DAQPSolver}[spec]()
            spec.setup(self._H, self._A, self._l, self._u)
            self._seed = spec
        return self._seed

    def solve(self, g: np.ndarray, l: np.ndarray | None = None, u: np.ndarray | None = None) -> QPResult:
        if self._H is None:
            raise QPSetupError("PDASSolver.solve called before setup")
        n, m = self._n, self._m
        gv, lv, uv, bad = trial_inputs(g, l, u, n, m, self._l, self._u)
        if bad is not None:
            return bad
        t0 = time.perf_counter()
        self._l, self._u = lv, uv
        out = pdas(self._H, gv, self._A, lv, uv, self._up, self._lo, max_iter=self.max_iter, rtol=self.rtol,
                   kkt=self._kkt)
        iters, seeded, seed_res = out.iterations, False, None
        tf = out.factor_time_s
        if not out.converged:
            seeded = True
            self.seed_uses += 1
            seed_res = self._seed_solver().solve(gv, lv, uv)
            if seed_res.x is not None and seed_res.y is not None:
                out2 = refine_active_set(self._H, gv, self._A, lv, uv, seed_res.x, seed_res.y,
                                         max_iter=self.max_iter, rtol=self.rtol, kkt=self._kkt)
                iters += out2.iterations
                tf += out2.factor_time_s
                if out2.converged:
                    out = out2
        dt = time.perf_counter() - t0
        meta = {"pdas_iterations": iters, "seeded": seeded, "factor_time_s": tf, "refined": out.converged,
                "active": int(np.count_nonzero((out.up | out.lo) & ~(lv == uv)))}
        if out.converged:
            self._up, self._lo = out.up, out.lo
            prim, dual, _, _ = _residuals(self._H, self._A, gv, lv, uv, out.x, out.y)
            msg = f"{iters} active-set iterations" + (f" (seeded by {self._seed_solver().name})" if seeded else "")
            return QPResult(out.x, out.y, "solved", True, iterations=iters, solve_time_s=dt,
                            primal_residual=prim, dual_residual=dual, message=msg, info=meta)
        if seed_res is not None and seed_res.ok:
            self._up, self._lo = guess_active(self._A, lv, uv, seed_res.x, seed_res.y)
            seed_res.solve_time_s = dt
            seed_res.iterations += iters
            seed_res.message = f"active-set refinement failed ({out.reason}); unrefined {seed_res.message}"
            seed_res.info.update(meta)
            return seed_res
        status = seed_res.status if seed_res is not None else "solver failed"
        return QPResult(None, None, status, False, iterations=iters, solve_time_s=dt,
                        message=f"active-set iteration: {out.reason}; seed: "
                                f"{seed_res.message if seed_res is not None else 'none'}", info=meta)
