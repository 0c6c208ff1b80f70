"""The safety invariant of every law with limits, checked the same way in both formulations.

Safety invariant: a returned step (ok=True) never makes the model-predicted constrained
signal z_j + dz, its rate, or the step itself break a limit by more than ``violation_rtol``
(default 1e-9) times that limit's magnitude (``ConstraintSet.scale``). A failed,
infeasible or inaccurate solve returns ok=False, an error status and step=None.

The check is made on row values computed independently of the solver (the condensed
formulation: A delta; the sparse one: an independent forward solve of the dynamics). A
candidate that breaks a limit by a tiny amount (at most ``shrink_max_violation``, default
1e-6 relative) is repaired: (1) when the law can re-solve (QP laws), once more with every
bound tightened by twice the observed violation (a back-off that also works when a zero
step is infeasible); (2) otherwise, or if that still fails, scaled by the largest alpha in
[0, 1] that satisfies every row exactly (a ratio test; valid when a zero step is
feasible). Either way the status is "ok_shrunk".
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from ..qp import QPResult
from .constraints import ConstraintSet
from .interface import LawInputError, UpdateResult, UpdateStatus, all_finite

__all__ = ["DEFAULT_SHRINK_MAX", "DEFAULT_VIOLATION_RTOL", "SafetyCheck"]

DEFAULT_VIOLATION_RTOL = 1e-9
DEFAULT_SHRINK_MAX = 1e-6

#: ``rows(v)``: the constraint rows' values (A v) for a candidate variable v, computed
#: independently of the solver. ``step(v)``: the step delta r within v.
RowsOf = Callable[[np.ndarray], np.ndarray]
#: ``resolve(l, u)``: the law's QP solved again with bounds (l, u); returns the QPResult.
Resolve = Callable[[np.ndarray, np.ndarray], QPResult]


class SafetyCheck:
    """Checks a candidate step against the limits and repairs tiny violations (module docstring).

    Args:
        violation_rtol: largest accepted violation, relative to the limit's magnitude, in (0, 1e-3).
        shrink_max_violation: largest violation that is repaired rather than refused.
    """

    def __init__(self, violation_rtol: float = DEFAULT_VIOLATION_RTOL,
                 shrink_max_violation: float = DEFAULT_SHRINK_MAX) -> None:
        if not (0 < violation_rtol < 1e-3):
            raise LawInputError(f"violation_rtol must be in (0, 1e-3), got {violation_rtol}")
        self.violation_rtol = float(violation_rtol)
        self.shrink_max_violation = float(max(shrink_max_violation, violation_rtol))

    def result(self, v: np.ndarray, *, started: float, constraints: ConstraintSet | None,
               bounds: tuple[np.ndarray, np.ndarray] | None, rows: RowsOf,
               step_of: Callable[[np.ndarray], np.ndarray], z: np.ndarray | None,
               z_change: Callable[[np.ndarray], np.ndarray], iterations: int, qp: QPResult | None = None,
               message: str = "", resolve: Resolve | None = None) -> UpdateResult:
        """The UpdateResult for candidate variable v (the step is ``step_of(v)``).

        ``rows`` gives the constraint rows' values of a candidate; ``z_change(step)`` the change
        of z (used when there are no constraints); ``bounds`` this trial's (l, u).
        """
        if not all_finite(v):
            return UpdateResult.refused(UpdateStatus.SOLVER_FAILED, "non-finite step", started,
                                        iterations=iterations, qp=qp)
        alpha = 1.0
        status = UpdateStatus.OK
        viol_max = 0.0
        active = np.zeros(0, dtype=bool)
        dz: np.ndarray | None = None
        if constraints is not None:
            assert bounds is not None
            l, u = bounds
            Ax = rows(v)
            viol_max, active = constraints.check(Ax, l, u)
            if self.violation_rtol < viol_max <= self.shrink_max_violation and resolve is not None:
                margin = np.minimum(2.0 * viol_max * constraints.scale, 0.25 * np.maximum(u - l, 0.0))
                margin = np.where(np.isfinite(margin), margin, 0.0)
                res2 = resolve(l + margin, u - margin)
                if res2.ok and res2.x is not None:
                    Ax2 = rows(res2.x)
                    v2 = float(np.max(constraints.violation(Ax2, l, u), initial=0.0))
                    if v2 <= self.violation_rtol:
                        v, Ax, qp = res2.x, Ax2, res2
                        iterations += res2.iterations
                        message = (message + "; " if message else "") + (
                            f"re-solved with bounds tightened by {2 * viol_max:.1e} (relative) to remove a "
                            f"{viol_max:.1e} violation")
                        viol_max = v2
                        status = UpdateStatus.OK_SHRUNK
            if viol_max > self.violation_rtol:
                shrink = constraints.ratio_test(Ax, l, u) if viol_max <= self.shrink_max_violation else None
                if shrink is None:
                    why = ("exceeds the shrink threshold" if viol_max > self.shrink_max_violation
                           else "a zero step is itself infeasible, so no scaling can help")
                    return UpdateResult.refused(UpdateStatus.LIMIT_VIOLATION,
                                                f"candidate step breaks a limit by {viol_max:.2e} (relative) and {why}",
                                                started, iterations=iterations, qp=qp, max_violation=viol_max)
                alpha = shrink
                v = alpha * v
                Ax = alpha * Ax
                new_viol = float(np.max(constraints.violation(Ax, l, u), initial=0.0))
                if new_viol > self.violation_rtol:
                    return UpdateResult.refused(UpdateStatus.LIMIT_VIOLATION,
                                                f"step still breaks a limit by {new_viol:.2e} after scaling by "
                                                f"{alpha:.12f}", started, iterations=iterations, qp=qp,
                                                max_violation=new_viol)
                message = (message + "; " if message else "") + (
                    f"scaled by alpha={alpha:.12f} to remove a {viol_max:.1e} relative violation")
                viol_max = new_viol
                status = UpdateStatus.OK_SHRUNK
            if status != UpdateStatus.OK:
                active = constraints.active(Ax, l, u)
            if "limit" in constraints.blocks:
                dz = Ax[constraints.blocks["limit"]]
        step = step_of(v)
        z_pred = None
        if z is not None and z.size:
            z_pred = z + (dz if dz is not None else z_change(step))
        return UpdateResult(ok=True, status=status, step=step, z_predicted=z_pred, iterations=iterations,
                            solve_time_s=time.perf_counter() - started, active=active, message=message,
                            alpha=alpha, max_violation=viol_max, qp=qp)
