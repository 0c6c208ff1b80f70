"""PDAS backend: the exact, warm-started primal-dual active-set method, for large sparse QPs.

Per trial it runs ``active_set.pdas`` from the previous trial's final active set (the first
trial starts from the equality rows only, i.e. the unconstrained optimum); consecutive ILC
trials have nearly the same active set, so one or two KKT solves usually suffice, and the
first of them reuses the factors of the previous trial's last one when the active rows are
the same. Each new factorisation is one banded LU of the KKT matrix, O(p) on the sparse
formulation. When the block iteration stops making progress (a cold, heavily constrained
trial), its globalised phase (``proximal``: a proximal augmented Lagrangian with semismooth
Newton steps) leads it to the optimum. The answer satisfies the KKT conditions to rounding
error (no solver tolerance), so it agrees with DAQP's on the condensed problem to ~1e-9
even when H is badly conditioned.
"""

from __future__ import annotations

import time
from typing import Any, Callable

import numpy as np

from .active_set import PDAS_RTOL, KKTSolver, guess_active, pdas
from .interface import ACCEPT_RTOL, REFUSED, QPData, QPResult, QPSetupError, QPSolver
from .registry import make_solver, register_solver

__all__ = ["PDASSolver"]


class PDASSolver:
    """Exact warm-started active-set backend (sparse LU or banded LU of the KKT systems).

    If the iteration (with its globalised phase) does not converge -- on an infeasible QP, or
    within its iteration limits -- the ``seed`` backend (default Clarabel, whose answer is
    itself refined on its active set) solves the trial; ``seed_uses`` counts those
    fallbacks. Its answer is returned only when it passed the acceptance rule, else ok=False
    (``REFUSED`` or the seed's status). An unrefined answer is never returned.

    Args:
        seed: backend name (``registry.solver_names()``) or QPSolver used when the
            warm-started iteration fails.
        max_iter: active-set iterations per attempt. rtol: see ``active_set.pdas``.
        residual_tol: the acceptance tolerance (``interface.ACCEPT_RTOL``).
        banded: factorise the KKT systems as banded LU in a reverse Cuthill-McKee order fixed
            at set-up (``active_set.BandedKKT``; O(p) for the sparse ILC QP), else by sparse LU.
        kkt_factory: ``QPData -> KKTSolver``-like object that solves the KKT systems instead
            (e.g. ``stage_kkt.StageKKT`` for a time-staged QP); None: ``KKTSolver(data, banded)``.
    """

    name = "pdas"

    def __init__(self, seed: str | QPSolver = "clarabel", max_iter: int = 30, rtol: float = PDAS_RTOL,
                 residual_tol: float = ACCEPT_RTOL, banded: bool = True,
                 kkt_factory: Callable[[QPData], Any] | None = None) -> None:
        self._seed_spec = seed
        self._kkt_factory = kkt_factory
        self.banded = bool(banded)
        self._seed: QPSolver | None = None
        self.max_iter = int(max_iter)
        self.rtol = float(rtol)
        self.residual_tol = float(residual_tol)
        self._data: QPData | None = None
        self._kkt: KKTSolver | None = None
        self.setup_time_s = 0.0
        self.seed_uses = 0

    def setup(self, H: Any, A: Any, l: np.ndarray, u: np.ndarray) -> None:
        """Fix H (n, n) PSD and A (m, n), dense or sparse (kept as given); l, u (m,) initial bounds."""
        t0 = time.perf_counter()
        data, lv, uv = QPData.checked(H, A, l, u, dense=isinstance(H, np.ndarray) and isinstance(A, np.ndarray))
        self._data = data
        self._l, self._u = lv, uv
        self._up = np.zeros(data.m, dtype=bool)
        self._lo = np.zeros(data.m, dtype=bool)
        self._seed = None
        self._kkt = KKTSolver(data, banded=self.banded) if self._kkt_factory is None else self._kkt_factory(data)
        self.setup_time_s = time.perf_counter() - t0

    def _seed_solver(self) -> QPSolver:
        if self._seed is None:
            assert self._data is not None
            seed = make_solver(self._seed_spec)
            seed.setup(self._data.H, self._data.A, self._l, self._u)
            self._seed = seed
        return self._seed

    def solve(self, g: np.ndarray, l: np.ndarray | None = None, u: np.ndarray | None = None) -> QPResult:
        """Active-set iteration from the last trial's active set; the seed backend if it fails."""
        if self._data is None or self._kkt is None:
            raise QPSetupError("PDASSolver.solve called before setup")
        d = self._data
        problem = d.trial(g, l, u, self._l, self._u)
        if isinstance(problem, QPResult):
            return problem
        t0 = time.perf_counter()
        self._l, self._u = problem.l, problem.u
        out = pdas(d.H, problem.g, d.A, problem.l, problem.u, self._up, self._lo, max_iter=self.max_iter,
                   rtol=self.rtol, accept_rtol=self.residual_tol, kkt=self._kkt)
        meta: dict[str, Any] = {"pdas_iterations": out.iterations, "pdas_reason": out.reason, "seeded": False,
                                "factor_time_s": out.factor_time_s,
                                "refined": out.converged}
        if out.converged:
            self._up, self._lo = out.up, out.lo
            meta["active"] = int(np.count_nonzero((out.up | out.lo) & ~(problem.l == problem.u)))
            return QPResult(out.x, out.y, "solved", True, iterations=out.iterations,
                            solve_time_s=time.perf_counter() - t0, message=f"{out.iterations} active-set iterations",
                            info=meta, problem=problem)
        self.seed_uses += 1
        seed = self._seed_solver()
        res = seed.solve(problem.g, problem.l, problem.u)
        meta.update(seeded=True, seed=seed.name, refined=bool(res.ok and res.info.get("refined", True)))
        iters = out.iterations + res.iterations
        dt = time.perf_counter() - t0
        if res.ok and res.x is not None and res.y is not None:
            self._up, self._lo = guess_active(problem, res.x, res.y)
            meta["active"] = int(np.count_nonzero((self._up | self._lo) & ~(problem.l == problem.u)))
            return QPResult(res.x, res.y, "solved", True, iterations=iters, solve_time_s=dt,
                            message=f"warm-started active-set iteration failed ({out.reason}); "
                                    f"{seed.name}: {res.message}", info=meta, problem=problem)
        status = res.status if res.status != "solved" else REFUSED
        return QPResult(None, None, status, False, iterations=iters, solve_time_s=dt,
                        message=f"active-set iteration: {out.reason}; seed {seed.name}: {res.status} ({res.message})",
                        info=meta, problem=problem)


register_solver("pdas", PDASSolver)
