"""What the condensed laws share: the lifted model, the deletion, the constraint rows, the checks.

Model: a ``lifting.LiftedModel`` (or any object with its attributes p, m, ny, nz,
P (p*ny, p*m), Pz (p*nz, p*m), y_free (p*ny,), z_free (p*nz,)): the QP variable is the step
delta r itself, and the constraint rows are Pz, D Pz and the identity (``ConstraintSet``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..deletion import Deletion
from ..qp import DEFAULT_SOLVER, QPResult, QPSolver
from .constraints import ConstraintSet, Limits
from .feasibility import check_model, project_feasible
from .interface import FeasibleReference, LawInputError, UpdateResult, UpdateStatus, check_vector, resolve_deletion
from .safety import Resolve, SafetyCheck

__all__ = ["CondensedLaw"]


class CondensedLaw:
    """Shared validation, constraint set-up, projection (Fig. 3) and the safety check."""

    law_name = "law"

    def __init__(self, model: Any, *, deletion: Deletion | str | None, limits: Limits | None,
                 dt: float | None, z_initial: np.ndarray | None, violation_rtol: float,
                 shrink_max_violation: float, solver: str | QPSolver = DEFAULT_SOLVER) -> None:
        self.p, self.m, self.ny, self.nz = check_model(model)
        self.model = model
        self.P = np.asarray(model.P, dtype=float)
        self.Pz = np.asarray(model.Pz, dtype=float) if self.nz else np.zeros((0, self.p * self.m))
        self.deletion = resolve_deletion(deletion, self.p, self.ny)
        self.P_D = self.deletion.rows(self.P)
        if limits is not None and not isinstance(limits, Limits):
            raise LawInputError(f"limits must be a Limits or None, got {type(limits).__name__}")
        self.safety = SafetyCheck(violation_rtol, shrink_max_violation)
        self.violation_rtol = self.safety.violation_rtol
        self.shrink_max_violation = self.safety.shrink_max_violation
        self.limits = limits
        self.dt = dt if dt is not None else getattr(model, "dt", None)
        self._solver_spec = solver
        self.constraints: ConstraintSet | None = None
        if limits is not None:
            if self.nz == 0 and limits.step_bound is None:
                raise LawInputError("limits given but the model has no constrained signal (nz = 0)")
            self.constraints = ConstraintSet(self.Pz, self.p, self.nz, self.m, limits, dt=self.dt,
                                             z_initial=z_initial)
        self._needs_z = self.nz > 0 and limits is not None

    @property
    def n_var(self) -> int:
        return self.p * self.m

    def project_feasible(self, limits: Limits, r_desired: np.ndarray, *, dt: float | None = None,
                         z_initial: np.ndarray | None = None) -> FeasibleReference:
        """``feasibility.project_feasible`` on this law's model, with its QP backend when named."""
        solver = self._solver_spec if isinstance(self._solver_spec, str) else DEFAULT_SOLVER
        return project_feasible(self.model, limits, r_desired, dt=dt if dt is not None else self.dt,
                                z_initial=z_initial, solver=solver, violation_rtol=self.violation_rtol)

    def _inputs(self, error: np.ndarray, z_measured: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        e = check_vector(error, self.p * self.ny, "error")
        z = None
        if z_measured is not None:
            z = check_vector(z_measured, self.p * self.nz, "z_measured")
        elif self._needs_z:
            raise LawInputError(f"{self.law_name}: z_measured (p*nz,) is required when limits are set")
        return e, z

    def _z_base(self, z: np.ndarray | None) -> np.ndarray:
        return z if z is not None else np.zeros(self.p * self.nz)

    def _refused_qp(self, res: QPResult, started: float, what: str = "QP") -> UpdateResult:
        return UpdateResult.refused(UpdateStatus.of_failed_qp(res), f"{what} not solved: {res.status} ({res.message})",
                                    started, iterations=res.iterations, qp=res)

    def _finalise(self, delta: np.ndarray, z: np.ndarray | None, started: float, *, iterations: int,
                  qp: QPResult | None = None, message: str = "",
                  bounds: tuple[np.ndarray, np.ndarray] | None = None,
                  resolve: Resolve | None = None) -> UpdateResult:
        """The safety check (``laws.safety``) on the rows A delta, and the UpdateResult."""
        cons = self.constraints
        if cons is not None and bounds is None:
            bounds = cons.bounds(self._z_base(z))
        A = cons.A_dense if cons is not None else None
        return self.safety.result(delta, started=started, constraints=cons, bounds=bounds,
                                  rows=lambda v: A @ v, step_of=lambda v: v, z=z,
                                  z_change=lambda s: self.Pz @ s, iterations=iterations, qp=qp, message=message,
                                  resolve=resolve)
