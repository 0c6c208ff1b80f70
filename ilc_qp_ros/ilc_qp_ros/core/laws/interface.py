"""What every learning law takes and returns (Sections II.C, IV, V and VI of the paper).

All laws share one interface (:class:`LearningLaw`): ``update(error, z_measured) ->
UpdateResult``. ``error`` is e_j = y* - y_j, shape (p*ny,), and ``z_measured`` the
constrained signals of trial j (e.g. the actuator torque), shape (p*nz,), both time-major
(row k*n + i is signal i at sample k+1). The returned ``step`` is delta_{j+1} r (shape
(p*m,)) to add to the reference of trial j. Trial to trial the model says
e_{j+1} = e_j - P delta (Eq. 6) and z_{j+1} = z_j + Pz delta (Eqs. 17, 27, 29, 31, 40).

Two formulations implement it: the condensed one (dense lifted matrices P, Pz of a
``lifting.LiftedModel``; ``QuadraticCostILC`` and the Section VI laws) and the sparse one
(banded rows: the filtered reference or the trajectory's states as variables; ``SparseQuadraticCostILC`` on a
``sparse.SparseLiftedModel``). Both models offer :class:`TrialModel`.
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from ..deletion import Deletion
from ..qp import QPResult

if TYPE_CHECKING:
    from .constraints import Limits

__all__ = [
    "FeasibleReference",
    "LawInputError",
    "LearningLaw",
    "TrialModel",
    "UpdateResult",
    "UpdateStatus",
    "all_finite",
    "check_vector",
    "resolve_deletion",
]


class LawInputError(ValueError):
    """A learning-law argument has the wrong shape, is non-finite, or is inconsistent."""


class UpdateStatus(str, enum.Enum):
    """Outcome of one update. Compares equal to its string value."""

    OK = "ok"
    OK_SHRUNK = "ok_shrunk"
    INFEASIBLE = "infeasible"
    SOLVER_FAILED = "solver_failed"
    LIMIT_VIOLATION = "limit_violation"

    def __str__(self) -> str:
        return self.value

    @classmethod
    def of_failed_qp(cls, res: QPResult) -> "UpdateStatus":
        """INFEASIBLE when the QP has no feasible point (``QPResult.infeasible``), else SOLVER_FAILED."""
        return cls.INFEASIBLE if res.infeasible else cls.SOLVER_FAILED


@dataclass
class UpdateResult:
    """One learning update.

    Attributes:
        ok: True when ``step`` is safe to apply (see ``laws.safety``: the safety invariant).
        status: an UpdateStatus value ("ok", "ok_shrunk", "infeasible", "solver_failed",
            "limit_violation").
        step: delta_{j+1} r, (p*m,), or None when not ok.
        z_predicted: z_j + Pz step, (p*nz,), or None (no z given, or not ok).
        iterations: solver iterations (QP laws) or sub-problems solved (sequential laws).
        solve_time_s: wall time of the update, seconds.
        active: (n_rows,) bool over the rows of ``ConstraintSet`` (limits, rates, steps,
            in that order; see ``ConstraintSet.blocks``); empty when there are no limits.
        message: human-readable detail.
        alpha: the scaling applied by the safety net (1.0 = none).
        max_violation: largest violation of any limit by the returned (or, if rejected, by the
            candidate) step, relative to that limit's magnitude.
        qp: the raw QPResult of the (last) solve, if any.
    """

    ok: bool
    status: str
    step: np.ndarray | None
    z_predicted: np.ndarray | None
    iterations: int = 0
    solve_time_s: float = 0.0
    active: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))
    message: str = ""
    alpha: float = 1.0
    max_violation: float = 0.0
    qp: QPResult | None = None

    @classmethod
    def refused(cls, status: UpdateStatus, message: str, started: float, *, iterations: int = 0,
                qp: QPResult | None = None, max_violation: float = float("nan")) -> "UpdateResult":
        """A failed update: no step; ``started`` is the update's time.perf_counter() start."""
        return cls(ok=False, status=status, step=None, z_predicted=None, iterations=iterations,
                   solve_time_s=time.perf_counter() - started, message=message, qp=qp, max_violation=max_violation)


@dataclass
class FeasibleReference:
    """Result of a projection of a reference onto the limits (Fig. 3; ``project_feasible``).

    Attributes:
        ok: a feasible reference was found (or the desired one already was).
        status: UpdateStatus value.
        r: (p*m,) the feasible reference closest to r_desired in the 2-norm, or None.
        z_predicted: (p*nz,) Pz r + z_free, or None.
        adjusted: False when r_desired was already feasible (r is then r_desired).
        desired_violation: largest relative limit violation of r_desired.
        max_violation: largest relative violation of the returned r.
        message, qp: detail and the raw QP result (None when no QP was needed).
    """

    ok: bool
    status: str
    r: np.ndarray | None
    z_predicted: np.ndarray | None
    adjusted: bool
    desired_violation: float
    max_violation: float = 0.0
    message: str = ""
    qp: QPResult | None = None


@runtime_checkable
class TrialModel(Protocol):
    """The lifted model of one trial as the laws and the learner use it.

    p reference samples of m channels, ny tracked and nz constrained signals per sample;
    ``predict(r)`` gives (y (p*ny,), z (p*nz,)) = (P r + y_free, Pz r + z_free) (Eqs. 5, 24).
    ``lifting.LiftedModel`` (dense P, Pz) and ``sparse.SparseLiftedModel`` (banded) offer it.
    """

    p: int
    m: int
    ny: int
    nz: int

    def predict(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@runtime_checkable
class LearningLaw(Protocol):
    """What every law offers the learner (``learner.IterativeLearner``).

    ``update(error (p*ny,), z_measured (p*nz,) | None) -> UpdateResult``;
    ``project_feasible(limits, r_desired (p*m,), dt=, z_initial=) -> FeasibleReference``: the
    closest reference whose predicted z meets the limits (Fig. 3), in the law's formulation.
    """

    # read-only to the learner, so a law may hold a more specific model (a SparseLiftedModel)
    @property
    def model(self) -> TrialModel: ...

    deletion: Deletion
    limits: "Limits | None"

    def update(self, error: np.ndarray, z_measured: np.ndarray | None = None) -> UpdateResult: ...

    def project_feasible(self, limits: "Limits", r_desired: np.ndarray, *, dt: float | None = None,
                         z_initial: np.ndarray | None = None) -> FeasibleReference: ...


# --------------------------------------------------------------------------- checks
def check_vector(v: Any, n: int, name: str, error: type[ValueError] = LawInputError) -> np.ndarray:
    """``v`` as a finite float vector of shape (n,), else ``error`` naming ``name``."""
    arr = np.asarray(v, dtype=float)
    if arr.shape != (n,):
        raise error(f"{name} has shape {arr.shape}, expected ({n},)")
    if not all_finite(arr):
        raise error(f"{name} has non-finite entries")
    return arr


def all_finite(a: np.ndarray) -> bool:
    """Every entry finite: one reduction (a finite sum proves it), entry by entry only otherwise."""
    return math.isfinite(float(np.add.reduce(a, axis=None))) or bool(np.all(np.isfinite(a)))


def resolve_deletion(deletion: Deletion | str | None, p: int, ny: int) -> Deletion:
    """A Deletion (Section II.D) from a Deletion, "every_other", "none" or None (= none)."""
    if deletion is None or deletion == "none":
        return Deletion.none(p, ny)
    if deletion == "every_other":
        return Deletion.every_other(p, ny)
    if isinstance(deletion, Deletion):
        if (deletion.p, deletion.ny) != (p, ny):
            raise LawInputError(f"deletion is for p={deletion.p}, ny={deletion.ny}; the model has p={p}, ny={ny}")
        return deletion
    raise LawInputError(f"deletion must be a Deletion, 'every_other', 'none' or None, got {deletion!r}")
