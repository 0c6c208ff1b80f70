"""OSQP backend: ADMM (a first-order method), tuned for the ILC QP, osqp >= 1.0 API.

ADMM stops at a tolerance, and on the ILC QP a stationarity error e becomes a step error
of about e / lambda_min(H) = e / s; its answers are therefore always taken as a guess of
the active set and refined by an exact KKT solve (``active_set.verify``), also after
"solved inaccurate" or the iteration limit: a KKT point verified to rounding error is the
optimum of a convex QP, however ADMM got there. It is by far the slowest backend here
(``bench/results.json``) and is kept as an independent second opinion.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp

from .active_set import KKTSolver, verify
from .interface import ACCEPT_RTOL, REFUSED, QPData, QPResult, QPSetupError
from .registry import register_solver

__all__ = ["OSQPSolver", "OSQP_SETTINGS"]

# Settings chosen by measurement on the reference loop (p = 100, s = 1e-3..1e-6, 300 rows):
# ADMM to 1e-9 followed by polishing (a KKT solve on the guessed active set) gives a
# solution accurate to ~1e-12 relative in a few hundred iterations; adaptive rho is
# essential for this badly conditioned H (condition number ~ ||P||^2 / s).
OSQP_SETTINGS: dict[str, Any] = {
    "eps_abs": 1e-9,
    "eps_rel": 1e-9,
    "eps_prim_inf": 1e-10,
    "eps_dual_inf": 1e-10,
    "max_iter": 20_000,
    "polishing": True,
    "polish_refine_iter": 10,
    "delta": 1e-10,
    "adaptive_rho": True,
    "adaptive_rho_interval": 25,
    "scaling": 10,
    "check_termination": 25,
    "warm_starting": True,
    "verbose": False,
}

_OTHER_SETTINGS = {"rho", "sigma", "alpha", "time_limit", "scaled_termination", "adaptive_rho_tolerance",
                   "adaptive_rho_fraction", "rho_is_vec", "linsys_solver", "check_dualgap"}

#: OSQP statuses whose iterate is still a useful guess of the active set.
_USABLE = ("solved", "solved inaccurate", "maximum iterations reached")


def _clip_inf(v: np.ndarray) -> np.ndarray:
    """OSQP treats |bound| >= 1e30 as infinite; np.inf works too but keep it explicit."""
    return np.clip(v, -1e30, 1e30)


class OSQPSolver:
    """OSQP (ADMM) backend, tuned for the ILC QP (see ``OSQP_SETTINGS``).

    ``ok`` requires a finite answer that passes the acceptance rule, as returned or after
    the exact active-set refinement from OSQP's iterate (``info["refined"]``). After a failed
    solve the next one is cold-started (the warm start would be the failed iterate).

    Args:
        residual_tol: the acceptance tolerance (``interface.ACCEPT_RTOL``).
        normalise: solve the problem scaled to a unit-size answer (see ``solve``).
        refine: refine OSQP's answer on its active set (else accept or refuse it as it is).
        **settings: OSQP settings overriding :data:`OSQP_SETTINGS`.
    """

    name = "osqp"

    def __init__(self, residual_tol: float = ACCEPT_RTOL, normalise: bool = True, refine: bool = True,
                 **settings: Any) -> None:
        import osqp  # noqa: F401  (imported here so the package imports without osqp)

        unknown = set(settings) - set(OSQP_SETTINGS) - _OTHER_SETTINGS
        if unknown:
            raise QPSetupError(f"OSQPSolver: unknown settings {sorted(unknown)}")
        self.settings: dict[str, Any] = {**OSQP_SETTINGS, **settings}
        self.residual_tol = float(residual_tol)
        self.normalise = bool(normalise)
        self.refine = bool(refine)
        self._solver: Any = None
        self._data: QPData | None = None
        self._kkt: KKTSolver | None = None
        self._cold = True
        self.setup_time_s = 0.0

    @staticmethod
    def _normaliser(g: np.ndarray, l: np.ndarray, u: np.ndarray) -> float:
        """1 / (size of this problem's answer): max |g| and the step the bounds force (l > 0 or u < 0)."""
        forced = max(float(np.max(l, initial=0.0)), float(-np.min(u, initial=0.0)), 0.0)
        size = max(float(np.max(np.abs(g), initial=0.0)), forced)
        return 1.0 / size if size > 0 and np.isfinite(size) else 1.0

    def setup(self, H: Any, A: Any, l: np.ndarray, u: np.ndarray) -> None:
        """Fix H (n, n) and A (m, n) for the design; l, u (m,) are initial bounds."""
        import osqp

        data, lv, uv = QPData.checked(H, A, l, u)
        t0 = time.perf_counter()
        solver = osqp.OSQP()
        solver.setup(sp.triu(data.H, format="csc"), np.zeros(data.n), data.A, _clip_inf(lv), _clip_inf(uv),
                     **self.settings)
        self.setup_time_s = time.perf_counter() - t0
        self._solver, self._data, self._l, self._u = solver, data, lv, uv
        self._kkt = KKTSolver(data) if self.refine else None
        self._cold = True

    def solve(self, g: np.ndarray, l: np.ndarray | None = None, u: np.ndarray | None = None) -> QPResult:
        """Update q = g (and l, u when given), solve warm-started, accept, refine or refuse."""
        if self._solver is None or self._data is None:
            raise QPSetupError("OSQPSolver.solve called before setup")
        problem = self._data.trial(g, l, u, self._l, self._u)
        if isinstance(problem, QPResult):
            return problem
        n, m = self._data.n, self._data.m
        gv, lv, uv = problem.g, problem.l, problem.u
        t0 = time.perf_counter()
        # Scale invariance: x(c g, c l, c u) = c x(g, l, u) and y scales alike. As learning
        # converges g -> 0 while the bounds stay O(limit), so OSQP's absolute tolerance would
        # swamp the answer; solving the problem normalised to max(|g|, step forced by the
        # bounds) = 1 makes every tolerance relative to the size of this trial's step.
        c = self._normaliser(gv, lv, uv) if self.normalise else 1.0
        # OSQP warm-starts from its previous (normalised) iterate: trial to trial the
        # normalised problems are alike, so that is a good guess; after a failure start cold.
        self._solver.update(q=gv * c, l=_clip_inf(lv * c), u=_clip_inf(uv * c))
        if self._cold:
            self._solver.warm_start(x=np.zeros(n), y=np.zeros(m))
        res = self._solver.solve(raise_error=False)
        self._l, self._u = lv, uv
        info = res.info
        status = str(info.status)
        iters = int(info.iter)
        polish = {1: "polished", 0: "not polished", -1: "polish failed"}.get(int(info.status_polish), "polish ?")
        meta: dict[str, Any] = {"osqp_status": status, "status_polish": int(info.status_polish),
                                "rho_updates": int(info.rho_updates), "refined": False}
        if status not in _USABLE or res.x is None or res.y is None:
            self._cold = True
            return QPResult(None, None, status, False, iterations=iters, solve_time_s=time.perf_counter() - t0,
                            message=f"OSQP status '{status}' after {iters} iterations ({polish})", info=meta,
                            problem=problem)
        x = np.array(res.x, dtype=float, copy=True) / c
        y = np.array(res.y, dtype=float, copy=True) / c
        # An iterate OSQP calls solved is a good guess of the active set (the refinement may
        # move rows); for one it stopped on, only the active set it points at is tried (one
        # exact solve, which is returned only if it verifies).
        solved = status == "solved"
        out = verify(problem, x, y, kkt=self._kkt, rtol=self.residual_tol, max_iter=30 if solved else 1,
                     primal=solved)
        dt = time.perf_counter() - t0
        meta["refined"] = out.refined
        if not out.ok:
            self._cold = True
            why = out.reason if status == "solved" else f"OSQP status '{status}'; {out.reason}"
            return QPResult(None, None, status if status != "solved" else REFUSED, False,
                            iterations=iters + out.iterations, solve_time_s=dt,
                            message=f"OSQP's answer refused after {iters} iterations ({polish}): {why}",
                            info=meta, problem=problem)
        self._cold = False
        how = f", refined by {out.iterations} exact active-set solve(s)" if out.refined else ""
        origin = "" if status == "solved" else f" (recovered from OSQP '{status}' by the verified active-set solve)"
        return QPResult(out.x, out.y, "solved", True, iterations=iters + out.iterations, solve_time_s=dt,
                        message=f"{polish}{how}; {iters} iterations{origin}", info=meta, problem=problem)


register_solver("osqp", OSQPSolver)
