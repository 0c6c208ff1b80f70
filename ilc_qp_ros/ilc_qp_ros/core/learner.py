"""The stateful side of ILC: desired output, current reference, trial index (Eq. 7 over trials).

``IterativeLearner`` wraps a learning law (``laws``). Per trial j the user runs the
reference r_j, measures y_j (and the constrained signals z_j), and calls ``update``; the
learner forms e_j = y* - y_j, asks the law for delta_{j+1} r, and returns
r_{j+1} = r_j + delta_{j+1} r. On a failed update it keeps r_j (the last good reference)
and returns None, so the next trial repeats it.

Shapes (time-major, see lifting.LiftedModel): y* and y (p*ny,), z (p*nz,), r (p*m,).
"""

from __future__ import annotations

import numpy as np

from .deletion import Deletion
from .laws import (
    DEFAULT_VIOLATION_RTOL,
    INITIAL_COMMANDS,
    FeasibleReference,
    LawInputError,
    LearningLaw,
    UpdateResult,
    check_vector,
    clipped_torque_reference,
)

__all__ = ["IterativeLearner", "TrialState"]


class TrialState:
    """What every learner keeps between trials: y*, the reference in force r_j and j, and the deletion
    whose kept samples measure the error (``IterativeLearner``, ``identified_learner.IdentifiedLearner``)."""

    p: int
    m: int
    ny: int
    y_desired: np.ndarray
    deletion: Deletion
    j: int
    _r: np.ndarray

    @property
    def reference(self) -> np.ndarray:
        """The current reference r_j, (p*m,) (a copy)."""
        return self._r.copy()

    def error(self, y_measured: np.ndarray) -> np.ndarray:
        """e = y* - y, (p*ny,)."""
        return self.y_desired - check_vector(y_measured, self.p * self.ny, "y_measured")

    def rms_kept(self, e: np.ndarray) -> float:
        """RMS of the error at the samples the deletion keeps."""
        return float(np.sqrt(np.mean(self.deletion.apply(e) ** 2)))

    def restore(self, reference: np.ndarray, j: int) -> None:
        """Resume from a saved state (or a divergence stop's best reference): set r_j (p*m,) and j."""
        self._r = check_vector(reference, self.p * self.m, "reference").copy()
        self.j = int(j)


class IterativeLearner(TrialState):
    """Holds the design (model, law, deletion, limits), y*, the current reference and j.

    Args:
        law: a ``laws.LearningLaw`` (QuadraticCostILC, SparseQuadraticCostILC,
            ContractionMappingILC, PartialIsometryILC); its ``model``, ``deletion`` and
            ``limits`` are the design. Predictions are the model's (``TrialModel.predict``),
            and the law projects the first reference in its own formulation.
        y_desired: y*(1..p), (p*ny,).
        r_initial: the first reference, (p*m,). Default: the desired output history itself
            (r(k) = y*(k+1), needs m == ny), as the paper does ("one first applies some input
            history, perhaps equal to the desired output history").
        project_initial: adjust an infeasible initial reference (Fig. 3) when the law has limits.
        initial_command: how (``laws.INITIAL_COMMANDS``): "closest" (default) = the feasible
            reference closest to it in the 2-norm (``LearningLaw.project_feasible``, one QP in
            the law's formulation); "paper" = its torque clipped to the limits and the command
            producing that torque (``laws.clipped_torque_reference``, Eq. 31; Sec. VII).
        dt, z_initial: passed to the adjustment (rate limits).
    """

    def __init__(self, law: LearningLaw, y_desired: np.ndarray, *, r_initial: np.ndarray | None = None,
                 project_initial: bool = True, initial_command: str = INITIAL_COMMANDS[0],
                 dt: float | None = None, z_initial: np.ndarray | None = None) -> None:
        self.law = law
        self.model = law.model
        self.deletion = law.deletion
        self.limits = law.limits
        p, m, ny, nz = int(self.model.p), int(self.model.m), int(self.model.ny), int(self.model.nz)
        self.p, self.m, self.ny, self.nz = p, m, ny, nz
        self.y_desired = check_vector(y_desired, p * ny, "y_desired")
        if r_initial is None:
            if m != ny:
                raise LawInputError(f"r_initial is required when the reference has m={m} channels "
                                    f"and the tracked output ny={ny}")
            r0 = self.y_desired.copy()
        else:
            r0 = check_vector(r_initial, p * m, "r_initial").copy()
        self._r_desired_initial = r0
        if initial_command not in INITIAL_COMMANDS:
            raise LawInputError(f"initial_command must be one of {', '.join(INITIAL_COMMANDS)}, "
                                f"got {initial_command!r}")
        self.initial_command = initial_command
        self.projection: FeasibleReference | None = None
        if project_initial and self.limits is not None and nz > 0:
            if initial_command == "paper":
                rtol = getattr(law, "violation_rtol", DEFAULT_VIOLATION_RTOL)
                self.projection = clipped_torque_reference(self.model, self.limits, r0, dt=dt, z_initial=z_initial,
                                                           violation_rtol=rtol)
            else:
                self.projection = law.project_feasible(self.limits, r0, dt=dt, z_initial=z_initial)
            if not self.projection.ok or self.projection.r is None:
                raise LawInputError(f"no feasible initial reference: {self.projection.message}")
            r0 = self.projection.r
        self._r = r0.copy()
        self.j = 0                       # index of the current reference r_j (successful updates)
        self.trials_seen = 0             # update() calls, failed ones included
        self.failures = 0
        self.last_error: np.ndarray | None = None
        self.last_result: UpdateResult | None = None

    # ---- state -------------------------------------------------------------------
    def initial_reference(self) -> np.ndarray:
        """r_0: the desired output history, adjusted to be feasible when it is not (Fig. 3)."""
        return (self.projection.r if self.projection is not None and self.projection.r is not None
                else self._r_desired_initial).copy()

    def predict(self, r: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Model prediction (y, z) = (P r + y_free, Pz r + z_free) for r (default r_j)."""
        rr = self._r if r is None else check_vector(r, self.p * self.m, "r")
        return self.model.predict(rr)

    # ---- the trial update ---------------------------------------------------------
    def update(self, y_measured: np.ndarray, z_measured: np.ndarray | None = None
               ) -> tuple[np.ndarray | None, UpdateResult]:
        """Learn from trial j: returns (r_{j+1}, result), or (None, result) on failure.

        ``z_measured`` (p*nz,) should be the unsaturated (demanded) constrained signal the
        linear model describes; if None, the model's prediction for r_j is used.
        """
        e = self.error(y_measured)
        if z_measured is None and self.nz > 0:
            z: np.ndarray | None = self.predict()[1]
        else:
            z = None if z_measured is None else check_vector(z_measured, self.p * self.nz, "z_measured")
        result = self._learn(e, z)
        if not result.ok or result.step is None:
            return None, result
        self._r = self._r + result.step
        self.j += 1
        return self._r.copy(), result

    def _learn(self, e: np.ndarray, z: np.ndarray | None) -> UpdateResult:
        """The law's step for trial j's error e and torque base z, with the trial's bookkeeping
        (trials seen, last error and result, failures)."""
        self.trials_seen += 1
        self.last_error = e
        result = self.law.update(e, z)
        self.last_result = result
        if not result.ok or result.step is None:
            self.failures += 1
        return result
