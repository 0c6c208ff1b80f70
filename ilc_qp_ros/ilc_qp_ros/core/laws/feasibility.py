"""Feasibility of a first reference: two ways of adjusting an infeasible initial command (Fig. 3).

An infeasible initial command (e.g. the desired trajectory of Fig. 3, whose torque exceeds
the limit) is adjusted before learning starts (``learner.IterativeLearner``,
``initial_command``):

* ``clipped_torque_reference`` -- the paper's (Sec. VII, Fig. 3): the torque the command
  would produce is clipped to the limits, and "using equation (31), the adjusted command
  producing these torques" is computed: the command -> torque map Pz = Pc(I - Pf P_CL) is
  causal (lower triangular), so this is one triangular solve (condensed formulation) or one
  banded solve of the dynamics (sparse formulation).
* ``project_feasible`` -- this project's: the reference closest to the desired one in the
  2-norm whose predicted torque meets the limits (one QP). This is the condensed
  formulation's projection; the sparse law has its own
  (``SparseQuadraticCostILC.project_feasible``).

On this project's infeasible scenario (torque 140 N m wanted, +/-115 N m allowed) the
paper's way changes the command by 0.171 rad RMS, the closest one by 0.022 rad; learning
from either settles at the same floor (``tests/core/test_initial_command.py``).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..qp import DEFAULT_SOLVER, QPSolver, make_solver
from .constraints import ConstraintSet, Limits
from .interface import FeasibleReference, LawInputError, UpdateStatus, check_vector
from .safety import DEFAULT_VIOLATION_RTOL

__all__ = ["INITIAL_COMMANDS", "check_model", "clipped_torque_reference", "project_feasible"]

#: How an infeasible first command is adjusted (``learner.IterativeLearner``): the first is the default.
INITIAL_COMMANDS = ("closest", "paper")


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


def constrained_floor(model: Any, limits: Limits, y_desired: np.ndarray, deletion: Any, *,
                      solver: str | QPSolver = "clarabel", ridge: float = 1e-10) -> tuple[float, np.ndarray]:
    """The constrained floor of a lifted model: (kept-sample RMS error, reference) of

        minimise |D (y* - P r - y_free)|^2  s.t.  lower <= Pz r + z_free <= upper (and the rate limits)

    over every reference r (Eqs. 13-14 with s -> 0: the smallest error any reference reaches with the
    constrained signals inside the limits at the sample times). One QP by a backend of ``core.qp``
    (default the interior-point one; every backend's answer is accepted by the relative KKT check or
    refined by an exact solve of its active set); ``ridge`` (relative to the largest diagonal of
    P_D' P_D) makes the Hessian positive definite where P_D has a null space. Raises LawInputError when
    the QP is not solved. ``deletion`` is a ``deletion.Deletion`` (its kept rows define D).
    """
    p, m, ny, nz = check_model(model)
    if nz == 0:
        raise LawInputError("constrained_floor: the model has no constrained signal (nz = 0)")
    y_d = check_vector(y_desired, p * ny, "y_desired")
    A = deletion.rows(np.asarray(model.P, dtype=float))
    b = deletion.apply(y_d - np.asarray(model.y_free, dtype=float))
    H = A.T @ A
    H = 0.5 * (H + H.T) + ridge * max(float(np.max(np.diag(H))), 1e-300) * np.eye(p * m)
    cons = ConstraintSet(np.asarray(model.Pz, dtype=float), p, nz, m, limits, dt=getattr(model, "dt", None),
                         include_step=False)
    l, u = cons.bounds(check_vector(model.z_free, p * nz, "model.z_free"))
    qp = make_solver(solver)
    qp.setup(H, cons.A, l, u)
    res = qp.solve(-(A.T @ b), l, u)
    if not res.ok or res.x is None:
        raise LawInputError(f"constrained_floor: QP not solved: {res.status} ({res.message})")
    r = np.asarray(res.x, dtype=float)
    e = deletion.apply(y_d - model.predict(r)[0]) if hasattr(model, "predict") else b - A @ r
    return float(np.sqrt(np.mean(np.asarray(e) ** 2))), r


def clipped_torque_reference(model: Any, limits: Limits, r_desired: np.ndarray, *, dt: float | None = None,
                             z_initial: np.ndarray | None = None,
                             violation_rtol: float = DEFAULT_VIOLATION_RTOL) -> FeasibleReference:
    """The paper's adjusted initial command (Sec. VII, Fig. 3): clip the torque, solve Eq. (31) for r.

    z_d = Pz r_desired + z_free is the torque r_desired would produce; z_c = z_d clipped to
    [lower, upper] sample by sample; r solves Pz r = z_c - z_free. Pz is square and lower
    (block) triangular with nonsingular diagonal blocks when the constrained signals are as
    many as the reference channels (nz = m) and respond to r(k) at their first sample, as
    the actuator torque of every loop of Sec. V does. If r_desired is feasible it is
    returned unchanged. Rate limits are not what the paper clips: a result that breaks one
    is returned with ok=False (use ``project_feasible``). ``limits.step_bound`` does not
    apply to an absolute reference.

    Model: a ``lifting.LiftedModel`` (dense Pz: a triangular solve) or a
    ``sparse.SparseLiftedModel`` (the banded dynamics and the torque rows as one square
    sparse system). Shapes: r_desired (p*m,).
    """
    p, m, nz = int(model.p), int(model.m), int(model.nz)
    if not isinstance(limits, Limits):
        raise LawInputError(f"clipped_torque_reference: limits must be a Limits, got {type(limits).__name__}")
    if nz != m:
        raise LawInputError(f"clipped_torque_reference: needs as many constrained signals as reference channels "
                            f"(Pz square), got nz = {nz}, m = {m}")
    r_d = check_vector(r_desired, p * m, "r_desired")
    z_free = check_vector(model.z_free, p * nz, "model.z_free")
    dt = dt if dt is not None else getattr(model, "dt", None)
    # the rows act on z itself (identity): the same limit and rate rows as the laws', for any formulation
    cons = ConstraintSet(sp.identity(p * nz, format="csr"), p, nz, m, limits, dt=dt, z_initial=z_initial,
                         include_step=False)
    zeros = np.zeros(cons.n_rows)

    def violation(z: np.ndarray) -> float:
        return float(np.max(cons.violation(zeros, *cons.bounds(z)), initial=0.0))

    sparse_model = hasattr(model, "E_dyn")
    Pz = None if sparse_model else np.asarray(model.Pz, dtype=float)

    def torque(r: np.ndarray) -> np.ndarray:
        return model.predict(r)[1] if Pz is None else Pz @ r + z_free

    z_d = torque(r_d)
    desired_viol = violation(z_d)
    if desired_viol <= violation_rtol:
        return FeasibleReference(True, UpdateStatus.OK, r_d.copy(), z_d, False, desired_viol, desired_viol,
                                 "desired reference is feasible")
    lo, up = (b[cons.blocks["limit"]] for b in cons.bounds(np.zeros(p * nz)))
    rhs = np.clip(z_d, lo, up) - z_free
    try:
        r = _solve_torque_map(model, rhs)
    except (np.linalg.LinAlgError, ValueError, RuntimeError) as exc:
        return FeasibleReference(False, UpdateStatus.SOLVER_FAILED, None, None, True, desired_viol, float("nan"),
                                 f"the command -> torque map cannot be solved for the command: {exc}")
    z = torque(r)
    viol = violation(z)
    if not np.all(np.isfinite(r)) or viol > violation_rtol:
        return FeasibleReference(False, UpdateStatus.LIMIT_VIOLATION, None, None, True, desired_viol, viol,
                                 f"the command producing the clipped torque still breaks a limit by {viol:.2e} "
                                 "(relative; a rate limit is not clipped; the closest feasible reference, "
                                 "project_feasible, keeps rate limits)")
    return FeasibleReference(True, UpdateStatus.OK, r, z, True, desired_viol, viol,
                             f"adjusted: the torque, {desired_viol:.3g} (relative) past a limit, clipped to the "
                             "limits and the command producing it solved for (Eq. 31)")


def _solve_torque_map(model: Any, rhs: np.ndarray) -> np.ndarray:
    """r with Pz r = rhs: a triangular solve (dense, lower triangular Pz), an LU solve (dense,
    block lower triangular: MIMO), or one sparse solve of [dynamics; torque rows] [r; states] =
    [0; rhs] (sparse formulation)."""
    if hasattr(model, "E_dyn"):
        M = sp.vstack([model.E_dyn, model.S_z], format="csc")
        if M.shape[0] != M.shape[1]:
            raise ValueError(f"the dynamics and torque rows form a {M.shape} system, not a square one")
        b = np.concatenate([np.zeros(model.E_dyn.shape[0]), rhs])
        return np.asarray(spla.spsolve(M, b), dtype=float)[: model.p * model.m]
    Pz = np.asarray(model.Pz, dtype=float)
    if not np.any(np.triu(Pz, 1)):
        if not np.all(np.diag(Pz) != 0):
            raise np.linalg.LinAlgError("Pz has a zero on its diagonal: the torque does not respond to r(k) "
                                        "at its first sample")
        return sla.solve_triangular(Pz, rhs, lower=True, check_finite=False)
    return sla.solve(Pz, rhs, check_finite=False)
