"""QP solving for constrained ILC (Section III of the paper): one interface, several backends.

* ``interface``  -- ``QPSolver`` (set up once with H, A, l, u; solved per trial with new g, l,
  u, warm-started), ``QPResult`` (with ``residuals()`` and the one infeasibility rule),
  ``KKTResidual`` (with the one acceptance rule), errors.
* ``active_set`` -- exact KKT solves on an active set and the primal-dual active-set method:
  the refinement every backend's inaccurate answer goes through (or it is refused); the
  method itself is ``active_set.pdas`` (the name ``core.qp.pdas`` is the backend module).
* one module per backend: ``daqp`` (dense active set), ``osqp`` (ADMM), ``clarabel``
  (interior point), ``pdas`` (exact sparse active set), ``auto`` (chooses; the default).
* ``stage_kkt``  -- ``StageKKT``: the KKT systems of a time-staged QP (the multi-joint sparse
  formulation) by a Riccati recursion, a drop-in for ``active_set.KKTSolver`` in PDAS;
  ``riccati`` its compiled (numba) kernels; ``stage_ipm`` the staged backend on both.
* ``registry``   -- the one name -> backend table (``make_solver``, ``solver_names``).
"""

from .active_set import BandedKKT, KKTSolver, PDASOutcome, guess_active, refine_active_set
from .auto import AUTO_DENSE_MAX_N, AutoSolver
from .clarabel import CLARABEL_SETTINGS, ClarabelSolver
from .daqp import DAQP_SETTINGS, DAQPSolver
from .interface import (
    ACCEPT_RTOL,
    INFEASIBLE_STATUSES,
    INVALID_BOUNDS,
    REFUSED,
    KKTResidual,
    QPData,
    QPProblem,
    QPResult,
    QPSetupError,
    QPSolver,
    kkt_residual,
)
from .osqp import OSQP_SETTINGS, OSQPSolver
from .pdas import PDASSolver
from .registry import DEFAULT_SOLVER, SOLVERS, make_solver, register_solver, solver_names
from .stage_kkt import StageKKT

__all__ = [
    "ACCEPT_RTOL", "AUTO_DENSE_MAX_N", "CLARABEL_SETTINGS", "DAQP_SETTINGS", "DEFAULT_SOLVER", "INFEASIBLE_STATUSES",
    "INVALID_BOUNDS", "OSQP_SETTINGS", "REFUSED", "SOLVERS",
    "AutoSolver", "BandedKKT", "ClarabelSolver", "DAQPSolver", "KKTResidual", "KKTSolver", "OSQPSolver",
    "PDASOutcome", "PDASSolver", "QPData", "QPProblem", "QPResult", "QPSetupError", "QPSolver", "StageKKT",
    "guess_active", "kkt_residual", "make_solver", "refine_active_set", "register_solver", "solver_names",
]
