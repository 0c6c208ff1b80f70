"""ILC learning laws with actuator limits (Sections II.C, IV, V and VI of the paper), one module per concept.

* ``interface``   -- the law interface: ``LearningLaw``, ``TrialModel``, ``UpdateStatus``,
  ``UpdateResult``, ``FeasibleReference``, ``LawInputError``;
* ``constraints`` -- ``Limits`` and their rows ``ConstraintSet`` (Eqs. 17, 29), both formulations;
* ``safety``      -- the safety invariant and its check, shared by both formulations;
* ``feasibility`` -- an infeasible first command made feasible (Fig. 3): ``clipped_torque_reference``
  (the paper's: clip the torque, solve Eq. 31 for the command), ``project_feasible`` (the closest);
* ``condensed``   -- what the condensed laws share (dense lifted model);
* ``quadratic``   -- ``QuadraticCostILC`` (Eqs. 11, 14-17, 28-29), condensed;
* ``sparse_quadratic`` -- ``SparseQuadraticCostILC``, the same law on the sparse formulation;
* ``sparse_mimo`` -- ``SparseMIMOQuadraticILC``, that law on a time-varying multi-joint model with
  the staged (Riccati) KKT solver;
* ``section_vi``  -- ``ContractionMappingILC`` (Eq. 43), ``PartialIsometryILC`` (Eq. 44), their ``FORMS``.
"""

from .condensed import CondensedLaw
from .constraints import ConstraintSet, Limits
from .feasibility import INITIAL_COMMANDS, clipped_torque_reference, constrained_floor, project_feasible
from .interface import (
    FeasibleReference,
    LawInputError,
    LearningLaw,
    TrialModel,
    UpdateResult,
    UpdateStatus,
    check_vector,
    resolve_deletion,
)
from .quadratic import QuadraticCostILC
from .safety import DEFAULT_SHRINK_MAX, DEFAULT_VIOLATION_RTOL, SafetyCheck
from .section_vi import FORMS, ContractionMappingILC, PartialIsometryILC, SequentialLaw
from .sparse_mimo import SparseMIMOQuadraticILC
from .sparse_quadratic import SparseQuadraticCostILC

__all__ = [
    "DEFAULT_SHRINK_MAX", "DEFAULT_VIOLATION_RTOL", "FORMS", "INITIAL_COMMANDS",
    "CondensedLaw", "ConstraintSet", "ContractionMappingILC", "FeasibleReference", "LawInputError", "LearningLaw",
    "Limits", "PartialIsometryILC", "QuadraticCostILC", "SafetyCheck", "SequentialLaw", "SparseMIMOQuadraticILC",
    "SparseQuadraticCostILC",
    "TrialModel", "UpdateResult", "UpdateStatus", "check_vector", "clipped_torque_reference", "constrained_floor",
    "project_feasible",
    "resolve_deletion",
]
