"""Feasibility of a reference: the closest reference whose predicted torque meets the limits (Fig. 3).

An infeasible initial command (e.g. the desired trajectory of Fig. 3, whose torque exceeds
the limit) is adjusted before learning starts. This is the condensed formulation's
projection; the sparse law has its own (``SparseQuadraticCostILC.project_feasible``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..qp import DEFAULT_SOLVER, QPSolver, make_solver
from .constraints import ConstraintSet, Limits
from .interface import FeasibleReference, LawInputError, UpdateStatus, check_vector
from .safety import DEFAULT_VIOLATION_RTOL

__all__ = ["check_model", "project_feasible"]


def check_model(model: Any) -> tuple[int, int, int, int]:
    """(p, m, ny, nz) of a LiftedModel-like model (P (p*ny, p*m), Pz (p*nz, p*m), finite)."""
    try:
        p, m, ny, nz = int(model.p), int(model.m), int(model.ny), int(model.nz)
        P, Pz = np.asarray(model.P), np.asarray(model.Pz)
    except AttributeError as exc:
        raise LawInputError(f"model lacks a LiftedModel attribute: {exc}") from None
    if P.shape != (p * ny, p * m):
        raise LawInputError(f"model.P has shape {P.shape}, expected ({p * ny}, {p * m}) = (p*ny, p*m)")
    if nz and Pz.shape != (p * nz, p * m):
        raise LawInputError(f"model.Pz has shape {Pz.shape}, expected ({p * nz}, {p * m}) = (p*nz, p*m)")
    if not np.all(np.isfinite(P)) or (nz and not np.all(np.isfinite(Pz))):
        raise LawInputError("model.P or model.Pz has non-finite entries")
    return p, m, ny, nz


def project_feasible(model: Any, limits: Limits, r_desired: np.ndarray, *, dt: float | None = None,
                     z_initial: np.ndarray | None = None, solver: str | QPSolver = DEFAULT_SOLVER,
                     violation_rtol: float = DEFAULT_VIOLATION_RTOL) -> FeasibleReference:
    """Closest reference (2-norm) to r_desired whose predicted z = Pz r + z_free meets the limits.

    One QP: minimise 1/2 |r - r_desired|^2 s.t. lower <= Pz r + z_free <= upper (and the
    rate limits); ``limits.step_bound`` does not apply to an absolute reference. If
    r_desired is already feasible it is returned unchanged, without a QP.
    Shapes: model a LiftedModel (p, m, nz, Pz, z_free); r_desired (p*m,).
    """
    p, m, _ny, nz = check_model(model)
    if not isinstance(limits, Limits):
        raise LawInputError(f"project_feasible: limits must be a Limits, got {type(limits).__name__}")
    if nz == 0:
        raise LawInputError("project_feasible: the model has no constrained signal (nz = 0)")
    r_d = check_vector(r_desired, p * m, "r_desired")
    z_free = check_vector(model.z_free, p * nz, "model.z_free")
    Pz = np.asarray(model.Pz, dtype=float)
    dt = dt if dt is not None else getattr(model, "dt", None)
    cons = ConstraintSet(Pz, p, nz, m, limits, dt=dt, z_initial=z_initial, include_step=False)
    l, u = cons.bounds(z_free)
    Ax_d = cons.A @ r_d
    desired_viol = float(np.max(cons.violation(Ax_d, l, u), initial=0.0))
    if desired_viol <= violation_rtol:
        return FeasibleReference(True, UpdateStatus.OK, r_d.copy(), z_free + Pz @ r_d, False, desired_viol,
                                 desired_viol, "desired reference is feasible")
    # Solve for the correction d = r - r_desired: smaller numbers, same answer.
    qp = make_solver(solver)
    ld, ud = l - Ax_d, u - Ax_d
    qp.setup(np.eye(p * m), cons.A, ld, ud)
    res = qp.solve(np.zeros(p * m), ld, ud)
    if not res.ok or res.x is None:
        return FeasibleReference(False, UpdateStatus.of_failed_qp(res), None, None, True, desired_viol, float("nan"),
                                 f"projection QP not solved: {res.status} ({res.message})", res)
    r = r_d + res.x
    viol = float(np.max(cons.violation(cons.A @ r, l, u), initial=0.0))
    if viol > violation_rtol:
        return FeasibleReference(False, UpdateStatus.LIMIT_VIOLATION, None, None, True, desired_viol, viol,
                                 f"projected reference still breaks a limit by {viol:.2e} (relative)", res)
    return FeasibleReference(True, UpdateStatus.OK, r, z_free + Pz @ r, True, desired_viol, viol,
                             f"adjusted: desired reference broke a limit by {desired_viol:.3g} (relative)", res)
