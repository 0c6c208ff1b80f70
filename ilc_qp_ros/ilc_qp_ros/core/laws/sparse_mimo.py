"""The quadratic-cost law for many coupled joints over long trials: time-varying, sparse (Eqs. 14-17, 28-29).

The paper's remark that the MIMO generalisation is immediate, made concrete: the lifted
model of a multi-joint arm linearised along its trajectory is time-varying
(``models.LTVSystem``), the variables are the n joints' references at p samples, each joint
has its own torque and rate limits (``Limits`` with length-n arrays), its own weights (``s``
and ``q`` per joint) and its own error deletion (``Deletion.per_channel``: every other
sample of the joints whose loop has a sampled zero outside the unit circle). The QP is the
sparse formulation's (``SparseQuadraticCostILC`` on a ``sparse_ltv.SparseLTVModel``: the
states as variables, the block-bidiagonal dynamics as equality rows), solved by the staged
backend (``qp.stage_ipm``: a warm active set, else an interior point) whose linear systems are
compiled Riccati recursions over the samples (``qp.riccati``, ``qp.stage_kkt.StageKKT``):
O(p n_x^3) per factorisation instead of a banded LU's O(p (2 n_x + m)^3).

The step equals the condensed law's (``QuadraticCostILC`` on ``lift_ltv``) on the same
model, and the safety invariant holds per joint: no predicted torque past its own limit.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..qp import QPSolver
from ..qp.stage_ipm import StagedQPSolver
from ..qp.stage_kkt import StageKKT
from ..sparse_ltv import SparseLTVModel
from .interface import LawInputError
from .sparse_quadratic import SparseQuadraticCostILC

__all__ = ["SparseMIMOQuadraticILC", "stage_solver"]


def stage_solver(model: SparseLTVModel, **options: Any) -> StagedQPSolver:
    """The staged backend of ``model``'s stages (``qp.stage_ipm``; options: StagedQPSolver's)."""
    return StagedQPSolver(model.system.A[: model.K], model.system.B[: model.K], model.p, **options)


class SparseMIMOQuadraticILC(SparseQuadraticCostILC):
    """``SparseQuadraticCostILC`` on a time-varying multi-joint model, with the staged KKT solver.

    Args:
        model: a ``sparse_ltv.SparseLTVModel``.
        solver: None (default: :func:`stage_solver`), or any backend name / QPSolver.
        Everything else as ``SparseQuadraticCostILC`` (s, q per joint; Q, R; deletion; limits; ...).
    """

    law_name = "SparseMIMOQuadraticILC"

    def __init__(self, model: SparseLTVModel, *, solver: str | QPSolver | None = None, **kwargs: Any) -> None:
        if not isinstance(model, SparseLTVModel):
            raise LawInputError(f"{self.law_name}: expected a SparseLTVModel, got {type(model).__name__}")
        super().__init__(model, solver=stage_solver(model) if solver is None else solver, **kwargs)

    def _projection_law(self, limits: Any, dt: float | None, z_initial: np.ndarray | None) -> SparseQuadraticCostILC:
        """The projection's QP (Fig. 3) with the staged KKT solver too."""
        assert isinstance(self.model, SparseLTVModel)
        return SparseMIMOQuadraticILC(self.model, s=1.0, Q=0.0, deletion="none", limits=limits, dt=dt,
                                      z_initial=z_initial, violation_rtol=self.violation_rtol)

    @property
    def stage_kkt(self) -> StageKKT | None:
        """The staged KKT solver (None with another backend): its fast/general solve counts."""
        kkt = getattr(self.solver, "_kkt", None)
        return kkt if isinstance(kkt, StageKKT) else None
