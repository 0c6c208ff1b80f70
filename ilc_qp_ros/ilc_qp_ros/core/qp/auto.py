"""The ``auto`` backend, the default everywhere: a backend chosen by the problem, with a fallback.

Dense problems (H given as a dense array: the condensed QP) up to ``AUTO_DENSE_MAX_N``
variables go to DAQP, falling back to the active-set backend PDAS; sparse or larger ones
(the sparse formulation) go to PDAS, falling back to Clarabel. Both choices give exact
answers or none (every backend applies the acceptance rule); the thresholds come from
``bench/run.py`` (results in ``bench/results.json``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .interface import INVALID_BOUNDS, QPResult, QPSetupError, QPSolver
from .registry import make_solver, register_solver

__all__ = ["AutoSolver", "AUTO_DENSE_MAX_N"]

#: DAQP (dense active set) up to this many variables of a dense problem, PDAS above; beyond
#: it the condensed problem itself is the wrong choice (use the sparse formulation). The
#: measurements behind it: bench/results.json (README, "Speed: solvers, formulations, benchmark").
AUTO_DENSE_MAX_N = 2000


class AutoSolver:
    """Chooses a backend at ``setup`` and falls back to a second one when the first fails.

    The fallback is set up on the first failure (the same H, A) and the trial is solved
    again with it; ``info["backend"]`` says which backend produced the result, ``chosen``
    names the primary. ``primary`` / ``fallback`` (names or QPSolver instances) override the
    choice. A trial whose bounds cross (status "invalid bounds") is infeasible whatever the
    backend and is not handed to the fallback.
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
        self._fallback_now: str | QPSolver = ""
        self._data: tuple[Any, Any, np.ndarray, np.ndarray] | None = None
        self.fallbacks_used = 0

    def choose(self, n: int, dense: bool = True) -> tuple[str, str]:
        """(primary, fallback) backend names for n variables of a dense (or sparse) problem."""
        prim = "daqp" if dense and n <= self.dense_max_n else "pdas"
        return prim, ("pdas" if prim == "daqp" else "clarabel")

    def setup(self, H: Any, A: Any, l: np.ndarray, u: np.ndarray) -> None:
        """Choose (dense H: DAQP up to ``dense_max_n`` variables, else PDAS) and set the primary up."""
        prim, fb = self.choose(int(H.shape[0]), dense=isinstance(H, np.ndarray))
        primary = make_solver(self._primary_spec if self._primary_spec is not None else prim)
        self._fallback_now = self._fallback_spec if self._fallback_spec is not None else fb
        self.chosen = primary.name
        self._fallback_name = self._fallback_now if isinstance(self._fallback_now, str) else self._fallback_now.name
        primary.setup(H, A, l, u)
        self._primary = primary
        self._fallback = None
        self._data = (H, A, l, u)

    def solve(self, g: np.ndarray, l: np.ndarray | None = None, u: np.ndarray | None = None) -> QPResult:
        """The primary's answer, or the fallback's when the primary fails or refuses its answer."""
        if self._primary is None or self._data is None:
            raise QPSetupError("AutoSolver.solve called before setup")
        res = self._primary.solve(g, l, u)
        res.info["backend"] = self.chosen
        if res.ok or res.status == INVALID_BOUNDS:
            return res
        if self._fallback is None:
            H, A, l0, u0 = self._data
            self._fallback = make_solver(self._fallback_now)
            self._fallback.setup(H, A, l0 if l is None else l, u0 if u is None else u)
        res2 = self._fallback.solve(g, l, u)
        self.fallbacks_used += 1
        res2.info["backend"] = self._fallback_name
        res2.message = f"{self.chosen} failed ({res.status}: {res.message}); {self._fallback_name}: {res2.message}"
        res2.solve_time_s += res.solve_time_s
        res2.iterations += res.iterations
        return res2


register_solver("auto", AutoSolver)
