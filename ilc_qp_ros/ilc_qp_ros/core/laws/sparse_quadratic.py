"""The quadratic-cost law on the sparse (non-condensed) formulation, for long trials (Eqs. 14-17, 28-29).

The same law as ``quadratic.QuadraticCostILC`` -- the same interface, statuses, constraint
rows (``ConstraintSet``) and safety check (``laws.safety``) -- with a banded variable v
instead of the step alone (``sparse.SparseLiftedModel.qp_rows``: the filtered reference
w = a(q)^-1 dr, or the trajectory's states):

    minimise    1/2 (e_D - dy_D)' Q (e_D - dy_D) + 1/2 dr' R dr        (Eqs. 14, 28)
    subject to  E v = 0 (banded equality rows: the dynamics, or dr = 0 after the trial)
                and the ConstraintSet rows on dz = S_z v and dr = S_r v  (Eqs. 17, 29)
    with        dy = S_y v

Eliminating v's extra freedom gives back exactly the condensed QP (dy = P dr, dz = Pz dr),
so the step is the same; so are the multipliers of the limit, rate and step rows. Every
matrix is scipy.sparse with O(p) nonzeros; set-up is O(p); per trial only the linear term
g = -S_D' Q e_D and the bounds change. The safety check uses the rows of an independent
forward solve of the state-space dynamics, not the QP's rows.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import scipy.sparse as sp

from ..deletion import Deletion
from ..models import ClosedLoop
from ..qp import DEFAULT_SOLVER, KKTResidual, QPSolver, kkt_residual, make_solver
from ..sparse import SparseLiftedModel
from ..sparse_ltv import SparseLTVModel
from .constraints import ConstraintSet, Limits
from .interface import FeasibleReference, LawInputError, UpdateResult, UpdateStatus, check_vector, resolve_deletion
from .quadratic import step_and_error_weights, weight_matrix
from .safety import DEFAULT_SHRINK_MAX, DEFAULT_VIOLATION_RTOL, SafetyCheck

__all__ = ["FILTERED_BACKENDS", "SparseQuadraticCostILC"]

#: Backends that get the QP in the filtered reference (``sparse.QPRows``): exact active-set
#: solves, whose KKT systems it makes about seven times smaller.
FILTERED_BACKENDS = frozenset({"auto", "pdas"})


class SparseQuadraticCostILC:
    """Quadratic-cost ILC with limits in the non-condensed form: a ``LearningLaw``.

    Set up once per design (the loop, p, weights, deletion, limits); ``update`` once per
    trial. The step equals ``QuadraticCostILC``'s on the same loop (tests/core/test_sparse.py).

    Args:
        model: a SparseLiftedModel, a ``sparse_ltv.SparseLTVModel`` (time-varying, many joints), or
            a ClosedLoop together with ``p`` (free response from 0).
        p: trial length when ``model`` is a ClosedLoop.
        s: gain of Eq. (14) (R = sI, Q = I): a scalar or (m,) per reference channel. Give either s or R.
        q: weight of the error per output channel: a scalar or (ny,). Or Q.
        Q: weight of the kept errors: scalar, diagonal ((n_kept,) or (p*ny,) before deletion)
            or scipy.sparse. Default 1.
        R: weight of the step: scalar, (p*m,) diagonal or scipy.sparse.
        deletion: Deletion, "every_other", "none" or None (= none), Section II.D.
        limits: Limits, or None (then only the dynamics rows remain).
        dt: sample time, s (rate limits; default the loop's).
        z_initial: z(0), (nz,), for the first rate row (default 0).
        solver: a backend name or QPSolver (default "auto": the exact warm-started active-set
            backend PDAS, Clarabel as its fallback). Options via ``solver_options``.
        violation_rtol, shrink_max_violation: the safety invariant (``laws.safety``).
    """

    law_name = "SparseQuadraticCostILC"

    def __init__(self, model: SparseLiftedModel | SparseLTVModel | ClosedLoop, p: int | None = None, *,
                 s: float | np.ndarray | None = None, Q: Any = None, R: Any = None,
                 q: float | np.ndarray | None = None, deletion: Deletion | str | None = None,
                 limits: Limits | None = None,
                 dt: float | None = None, z_initial: np.ndarray | None = None,
                 solver: str | QPSolver = DEFAULT_SOLVER, solver_options: dict[str, Any] | None = None,
                 violation_rtol: float = DEFAULT_VIOLATION_RTOL,
                 shrink_max_violation: float = DEFAULT_SHRINK_MAX) -> None:
        t0 = time.perf_counter()
        if not isinstance(model, (SparseLiftedModel, SparseLTVModel)):
            if p is None:
                raise LawInputError("give p together with a ClosedLoop")
            model = SparseLiftedModel(model, p)
        elif p is not None and int(p) != model.p:
            raise LawInputError(f"p={p} but the model has p={model.p}")
        if limits is not None and not isinstance(limits, Limits):
            raise LawInputError(f"limits must be a Limits or None, got {type(limits).__name__}")
        self.model = mdl = model
        p, m, ny, nz = mdl.p, mdl.m, mdl.ny, mdl.nz
        self.p, self.m, self.ny, self.nz = p, m, ny, nz
        self.deletion = resolve_deletion(deletion, p, ny)
        r_arg, q_arg = step_and_error_weights(p, m, ny, s=s, R=R, q=q, Q=Q, what=self.law_name)
        nk, mask = self.deletion.n_kept, self.deletion.row_mask
        self.Qw = weight_matrix(q_arg, p * ny, nk, mask, "Q", sparse=True)
        self.Rw = weight_matrix(r_arg, p * m, p * m, None, "R", sparse=True)
        self.safety = SafetyCheck(violation_rtol, shrink_max_violation)
        self.violation_rtol = self.safety.violation_rtol
        self.limits = limits
        self.dt = mdl.dt if dt is None else float(dt)
        self._solver_spec = solver
        self._solver_options = dict(solver_options or {})

        kept = self.deletion.kept_rows
        self.solver = make_solver(solver, **self._solver_options)
        # the filtered reference for the exact active-set backends, the states for the others
        # (sparse.py: the filtered rows are badly scaled for interior-point and ADMM methods)
        self.rows = rows = mdl.qp_rows(filtered=self.solver.name in FILTERED_BACKENDS)
        self.S_r = rows.S_r                                   # dr = S_r v
        self.S_D = rows.S_y[kept].tocsr()                     # dy_D = S_D v
        self._SDQ_T = (self.Qw @ self.S_D).T.tocsr()          # g = -(Q S_D)' e_D
        H = (self.S_D.T @ self.Qw @ self.S_D + self.S_r.T @ self.Rw @ self.S_r).tocsc()
        self.H = ((H + H.T) * 0.5).tocsc()

        self.constraints: ConstraintSet | None = None
        if limits is not None:
            if nz == 0 and limits.step_bound is None:
                raise LawInputError("limits given but the loop has no constrained signal (nz = 0)")
            self.constraints = ConstraintSet(rows.S_z, p, nz, m, limits, dt=self.dt, z_initial=z_initial,
                                             step_rows=rows.S_r)
        cons = self.constraints
        self.blocks = cons.blocks if cons is not None else {}
        self.n_ineq = cons.n_rows if cons is not None else 0
        self.A_ineq = cons.A if cons is not None else sp.csr_matrix((0, rows.n_var))
        self.scale = cons.scale if cons is not None else np.zeros(0)
        self.n_eq = rows.E.shape[0]
        self.A = sp.vstack([rows.E, self.A_ineq], format="csc") if self.n_eq else self.A_ineq.tocsc()

        l0, u0 = self.bounds(np.zeros(p * nz))
        ts = time.perf_counter()
        self.solver.setup(self.H, self.A, l0, u0)
        self.solver_setup_time_s = time.perf_counter() - ts
        self.setup_time_s = time.perf_counter() - t0

    # ---- per-trial data --------------------------------------------------------------
    def linear_term(self, error: np.ndarray) -> np.ndarray:
        """g = -S_D' Q e_D, (n_var,) (the condensed g = -P_D' Q e_D after elimination)."""
        e = check_vector(error, self.p * self.ny, "error")
        return -(self._SDQ_T @ self.deletion.apply(e))

    def bounds(self, z_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(l, u) of all rows (dynamics rows = 0, then the inequality rows) for z_j = z_base."""
        zeros = np.zeros(self.n_eq)
        if self.constraints is None:
            return zeros, zeros.copy()
        li, ui = self.constraints.bounds(z_base)
        return np.concatenate([zeros, li]), np.concatenate([zeros, ui])

    def ineq_values(self, dr: np.ndarray) -> np.ndarray:
        """The inequality rows (dz; D dz; dr) for a step dr, by an independent forward solve."""
        if self.constraints is None:
            return np.zeros(0)
        _, dz = self.model.response(dr)
        return self.constraints.row_values(dz, dr)

    # ---- the update ------------------------------------------------------------------
    def update(self, error: np.ndarray, z_measured: np.ndarray | None = None) -> UpdateResult:
        """One trial's step delta r (p*m,) from e_j (p*ny,) and z_j (p*nz,) (required with limits on z)."""
        t0 = time.perf_counter()
        p, nz = self.p, self.nz
        e = check_vector(error, p * self.ny, "error")
        if z_measured is None:
            if "limit" in self.blocks:
                raise LawInputError(f"{self.law_name}: z_measured (p*nz,) is required when limits are set")
            z = None
        else:
            z = check_vector(z_measured, p * nz, "z_measured")
        g = self.linear_term(e)
        l, u = self.bounds(z if z is not None else np.zeros(p * nz))
        res = self.solver.solve(g, l, u)
        if not res.ok or res.x is None:
            return UpdateResult.refused(UpdateStatus.of_failed_qp(res), f"QP not solved: {res.status} ({res.message})",
                                        t0, iterations=res.iterations, qp=res)
        n_eq = self.n_eq
        bounds = (l[n_eq:], u[n_eq:]) if self.constraints is not None else None

        def resolve(l2: np.ndarray, u2: np.ndarray) -> Any:
            return self.solver.solve(g, np.concatenate([l[:n_eq], l2]), np.concatenate([u[:n_eq], u2]))

        return self.safety.result(res.x, started=t0, constraints=self.constraints, bounds=bounds,
                                  rows=lambda v: self.ineq_values(self.S_r @ v), step_of=lambda v: self.S_r @ v,
                                  z=z, z_change=lambda s: self.model.response(s)[1], iterations=res.iterations,
                                  qp=res, message=f"QP {res.status}: {res.message}", resolve=resolve)

    # ---- feasibility (Fig. 3) ----------------------------------------------------------
    def project_feasible(self, limits: Limits, r_desired: np.ndarray, *, dt: float | None = None,
                         z_initial: np.ndarray | None = None) -> FeasibleReference:
        """Closest r (2-norm) to r_desired with lower <= Pz r + z_free <= upper (Fig. 3), sparse.

        If r_desired is feasible it is returned unchanged (no QP). Otherwise one sparse QP:
        minimise 1/2 |d|^2 s.t. the limits (and rate limits) on z_d + Pz d, z_d = Pz r_d + z_free,
        with the banded dynamics as equality rows; r = r_d + d. ``step_bound`` does not apply.
        """
        mdl = self.model
        r_d = check_vector(np.asarray(r_desired, dtype=float).reshape(-1), mdl.p * mdl.m, "r_desired")
        proj = self._projection_law(limits.without_step_bound(), dt if dt is not None else self.dt, z_initial)
        _, z_d = mdl.predict(r_d)
        cons = proj.constraints
        assert cons is not None
        li, ui = cons.bounds(z_d)
        desired_viol = float(np.max(cons.violation(np.zeros(cons.n_rows), li, ui), initial=0.0))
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

    def _projection_law(self, limits: Limits, dt: float | None,
                        z_initial: np.ndarray | None) -> "SparseQuadraticCostILC":
        """The law whose step is the projection's correction: R = I, Q = 0, no deletion, this backend's kind."""
        solver = self._solver_spec if isinstance(self._solver_spec, str) else DEFAULT_SOLVER
        return SparseQuadraticCostILC(self.model, s=1.0, Q=0.0, deletion="none", limits=limits, dt=dt,
                                      z_initial=z_initial, solver=solver, violation_rtol=self.violation_rtol)

    # ---- accuracy --------------------------------------------------------------------
    def kkt(self, error: np.ndarray, z_measured: np.ndarray | None, x: np.ndarray, y: np.ndarray) -> KKTResidual:
        """``qp.kkt_residual`` of the sparse QP at (x, y) for this trial's data."""
        z = np.zeros(self.p * self.nz) if z_measured is None else z_measured
        l, u = self.bounds(z)
        return kkt_residual(self.H, self.linear_term(error), self.A, l, u, x, y)

    def condensed_stationarity(self, error: np.ndarray, dr: np.ndarray, y_ineq: np.ndarray) -> tuple[float, float]:
        """(||grad||_inf, scale) of the condensed Lagrangian at (dr, y_ineq), matrix-free.

        grad = R dr + P_D' Q (P_D dr - e_D) + Pz' y_lim + (D Pz)' y_rate + y_step: the
        stationarity condition of the condensed QP (Eqs. 16, 28) with the multipliers of the
        inequality rows, which are the same in both formulations. scale = max(1, the largest
        of the two terms' inf-norms).
        """
        e = check_vector(error, self.p * self.ny, "error")
        dr = check_vector(dr, self.model.n_r, "dr")
        y_ineq = check_vector(y_ineq, self.n_ineq, "y_ineq")
        dy, _ = self.model.response(dr)
        kept = self.deletion.kept_rows
        wy = np.zeros(self.p * self.ny)
        wy[kept] = self.Qw @ (dy[kept] - e[kept])
        wz = np.zeros(self.p * self.nz)
        y_step = np.zeros(self.model.n_r)
        if "limit" in self.blocks:
            wz += y_ineq[self.blocks["limit"]]
        if "rate" in self.blocks and self.constraints is not None and self.constraints.D is not None:
            wz += self.constraints.D.T @ y_ineq[self.blocks["rate"]]
        if "step" in self.blocks:
            y_step = y_ineq[self.blocks["step"]]
        cost_grad = self.Rw @ dr + self.model.adjoint(wy, None)
        cons_grad = self.model.adjoint(None, wz) + y_step if self.nz else y_step
        grad = cost_grad + cons_grad
        scale = max(1.0, float(np.max(np.abs(cost_grad), initial=0.0)), float(np.max(np.abs(cons_grad), initial=0.0)))
        return float(np.max(np.abs(grad), initial=0.0)), scale
