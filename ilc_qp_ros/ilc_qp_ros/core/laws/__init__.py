"""ILC learning laws with actuator limits (Sections II.C, IV, V and VI of the paper), one module per concept.

* ``interface``   -- the law interface: ``LearningLaw``, ``TrialModel``, ``UpdateStatus``,
  ``UpdateResult``, ``FeasibleReference``, ``LawInputError``;
* ``constraints`` -- ``Limits`` and their rows ``ConstraintSet`` (Eqs. 17, 29), both formulations;
* ``safety``      -- the safety invariant and its check, shared by both formulations;
* ``feasibility`` -- ``project_feasible``: the closest feasible reference (Fig. 3);
* ``condensed``   -- what the condensed laws share (dense lifted model);
* ``quadratic``   -- ``QuadraticCostILC`` (Eqs. 11, 14-17, 28-29), condensed;
* ``sparse_quadratic`` -- ``SparseQuadraticCostILC``, the same law on the sparse formulation;
* ``section_vi``  -- ``ContractionMappingILC`` (Eq. 43), ``PartialIsometryILC`` (Eq. 44).
"""

from .condensed import CondensedLaw
from .constraints import ConstraintSet, Limits
from .feasibility import project_feasible
from .interface import (FeasibleReference, LawInputError, LearningLaw, TrialModel, UpdateResult, UpdateStatus,
                        check_vector, resolve_deletion)
from .quadratic import QuadraticCostILC
from .safety import DEFAULT_SHRINK_MAX, DEFAULT_VIOLATION_RTOL, SafetyCheck
from .section_vi import ContractionMappingILC, PartialIsometryILC, SequentialLaw
from .sparse_quadratic import SparseQuadraticCostILC

__all__ = [
    "DEFAULT_SHRINK_MAX", "DEFAULT_VIOLATION_RTOL",
    "CondensedLaw", "ConstraintSet", "ContractionMappingILC", "FeasibleReference", "LawInputError", "LearningLaw",
    "Limits", "PartialIsometryILC", "QuadraticCostILC", "SafetyCheck", "SequentialLaw", "SparseQuadraticCostILC",
    "TrialModel", "UpdateResult", "UpdateStatus", "check_vector", "project_feasible", "resolve_deletion",
]
