"""The quadratic-cost ILC law on the sparse (non-condensed) formulation, for long trials.

``SparseQuadraticCostILC`` offers what ``learner.IterativeLearner`` needs of a law (the
``LearningLaw`` interface of ``laws.py``: ``model`` with p, m, ny, nz; ``deletion``;
``limits``; ``update(error, z) -> UpdateResult`` with the same status strings) on top of
``sparse.SparseQuadraticCostQP`` (Eqs. 14-17, 28-29 with the trajectory's states as
variables). Nothing here forms a dense p x p matrix: the model is a
``sparse.SparseTrialModel`` (banded dynamics), and predictions are one banded solve.

``SparseLiftedModel`` stands in for ``lifting.LiftedModel`` without P and Pz: it has
``predict(r) -> (P r + y_free, Pz r + z_free)``, which the learner calls when present.
``SparseQuadraticCostILC.project_feasible`` is the sparse counterpart of ``laws.project_feasible`` (Fig. 3).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .laws import DEFAULT_VIOLATION_RTOL, FeasibleReference, LawInputError, Limits, UpdateResult, UpdateStatus
from .sparse import SparseQuadraticCostQP, SparseTrialModel

__all__ = ["SparseLiftedModel", "SparseQuadraticCostILC"]


@dataclass
class SparseLiftedModel:
    """The lifted model's interface without dense matrices (shapes as lifting.LiftedModel).

    Attributes:
        trial: the banded model. p, m, ny, nz, dt, y_offset, z_names: as LiftedModel.
        y_free: (p*ny,), z_free: (p*nz,) free responses from x(0) (Eq. 24).
    """

    trial: SparseTrialModel
    y_free: np.ndarray
    z_free: np.ndarray

    @classmethod
    def build(cls, loop: Any, p: int, x0: np.ndarray | None = None) -> "SparseLiftedModel":
        trial = SparseTrialModel(loop, p)
        y_free, z_free = trial.free_response(x0)
        return cls(trial, y_free, z_free)

    p = property(lambda self: self.trial.p)
    m = property(lambda self: self.trial.m)
    ny = property(lambda self: self.trial.ny)
    nz = property(lambda self: self.trial.nz)
    dt = property(lambda self: self.trial.dt)
    y_offset = property(lambda self: self.trial.y_offset)
    z_names = property(lambda self: self.trial.z_names)

    def predict(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P r + y_free, Pz r + z_free) for r (p*m,), by one banded solve, O(p)."""
        dy, dz = self.trial.response(r)
        return dy + self.y_free, dz + self.z_free


class SparseQuadraticCostILC:
    """Quadratic-cost ILC (Eqs. 14-17, 28-29) on the sparse formulation, a LearningLaw.

    Args:
        model: a SparseLiftedModel. s: R = s I (Eq. 14). Q: scalar or (n_kept,) diagonal.
        deletion: "every_other", "none" or a Deletion. limits: Limits or None.
        dt: sample time, s (rate limits). solver: "pdas" (default), "clarabel", "osqp".
    """

    law_name = "quadratic_cost (sparse)"

    def __init__(self, model: SparseLiftedModel, *, s: float, Q: Any = None, deletion: Any = "every_other",
                 limits: Limits | None = None, dt: float | None = None, solver: str = "pdas",
                 violation_rtol: float = DEFAULT_VIOLATION_RTOL) -> None:
        if limits is not None and not isinstance(limits, Limits):
            raise LawInputError(f"limits must be a Limits or None, got {type(limits).__name__}")
        self.model = model
        self.limits = limits
        self.solver_name = solver
        self.dt = dt
        self.qp = SparseQuadraticCostQP(model.trial, s=s, Q=Q, deletion=deletion, limits=limits, dt=dt,
                                        solver=solver, violation_rtol=violation_rtol)
        self.deletion = self.qp.deletion
        self.p, self.m, self.ny, self.nz = model.p, model.m, model.ny, model.nz

    def update(self, error: np.ndarray, z_measured: np.ndarray | None = None) -> UpdateResult:
        """One trial's step delta r (p*m,) from e_j (p*ny,) and z_j (p*nz,), as QuadraticCostILC."""
        try:
            st = self.qp.update(error, z_measured)
        except ValueError as exc:
            raise LawInputError(str(exc)) from None
        active = np.zeros(self.qp.n_ineq, dtype=bool)
        if st.ok and st.step is not None and self.qp.n_ineq:
            l, u = self.qp.bounds(np.zeros(self.p * self.nz) if z_measured is None else np.asarray(z_measured, float))
            vals = self.qp.ineq_values(st.step)
            li, ui = l[self.qp.n_eq:], u[self.qp.n_eq:]
            tol = 1e-7 * self.qp.scale
            active = (vals - li <= tol) | (ui - vals <= tol)
        return UpdateResult(ok=st.ok, status=UpdateStatus(st.status), step=st.step, z_predicted=st.z_predicted,
                            iterations=st.iterations, solve_time_s=st.total_time_s, active=active,
                            message=st.message, alpha=st.alpha,
                            max_violation=0.0 if np.isnan(st.max_violation) else st.max_violation, qp=st.qp)

    def project_feasible(self, limits: Limits, r_desired: np.ndarray, *, dt: float | None = None,
                        z_initial: np.ndarray | None = None) -> FeasibleReference:
        """Closest r (2-norm) to r_desired with lower <= Pz r + z_free <= upper (Fig. 3), sparse.

        If r_desired is feasible it is returned unchanged (no QP). Otherwise one sparse QP:
        minimise 1/2 |d|^2 s.t. the limits (and rate limits) on z_d + Pz d, z_d = Pz r_d + z_free,
        with the banded dynamics as equality rows; r = r_d + d. ``step_bound`` does not apply.
        """
        mdl = self.model
        r_d = np.asarray(r_desired, dtype=float).reshape(-1)
        if r_d.shape != (mdl.p * mdl.m,):
            raise LawInputError(f"r_desired has shape {np.shape(r_desired)}, expected ({mdl.p * mdl.m},)")
        plain = limits.without_step_bound()
        proj = SparseQuadraticCostQP(mdl.trial, s=1.0, Q=0.0, deletion="none", limits=plain,
                                     dt=dt if dt is not None else self.dt, z_initial=z_initial,
                                     solver=self.solver_name)
        _, z_d = mdl.predict(r_d)
        zeros = np.zeros(mdl.p * mdl.nz)
        l, u = proj.bounds(z_d)
        li, ui = l[proj.n_eq:], u[proj.n_eq:]
        vals0 = proj.ineq_values(zeros)
        desired_viol = proj._violation(vals0, li, ui)
        if desired_viol <= proj.violation_rtol:
            return FeasibleReference(True, UpdateStatus.OK, r_d.copy(), z_d, False, desired_viol, desired_viol,
                                     "desired reference is feasible")
        st = proj.update(np.zeros(mdl.p * mdl.ny), z_d)
        if not st.ok or st.step is None:
            return FeasibleReference(False, UpdateStatus(st.status), None, None, True, desired_viol,
                                     st.max_violation, f"projection QP: {st.message}", st.qp)
        r = r_d + st.step
        return FeasibleReference(True, UpdateStatus.OK, r, mdl.predict(r)[1], True, desired_viol, st.max_violation,
                                 f"adjusted: desired reference broke a limit by {desired_viol:.3g} (relative)", st.qp)
