"""The Section VI laws with limits: contraction mapping (Eq. 43) and partial isometry (Eq. 44).

Steepest-descent-type laws delta = phi L e_D. Section VI of the paper imposes the limits by
"multiple QP problems for each iteration": one QP per time step k, in time order, each
starting from the result of the previous ones, its cost a function of the one variable
delta_k. The paper does not say which constraints each of these small QPs carries; two
readings are implemented (``form="sequential"`` and the core-only ``path_feasible=False``),
a third form keeps the fast one's step when the model says it is safe
(``form="sequential_checked"``), and ``form="one_qp"`` (this project's, not the paper's)
projects the unconstrained step onto the limits in one QP. See :class:`SequentialLaw`.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..deletion import Deletion
from ..qp import DEFAULT_SOLVER, QPResult, QPSolver, make_solver
from .condensed import CondensedLaw
from .constraints import Limits
from .feasibility import check_model
from .interface import LawInputError, UpdateResult, UpdateStatus, check_vector, resolve_deletion
from .safety import DEFAULT_SHRINK_MAX, DEFAULT_VIOLATION_RTOL

__all__ = ["FORMS", "ContractionMappingILC", "PartialIsometryILC", "SequentialLaw"]

#: The ways of imposing the limits (``SequentialLaw``); the first is the default, as in the node.
FORMS = ("one_qp", "sequential", "sequential_checked")


@dataclass
class _Pass:
    """One pass of p one-variable QPs: the step, or the refusal that ended it."""

    delta: np.ndarray | None
    message: str
    refusal: UpdateResult | None = None


class SequentialLaw(CondensedLaw):
    """Steepest-descent-type laws delta = phi L e_D with limits (Section VI).

    Unconstrained, the step is the target t = phi * L e_D (Eq. 43: L = P_D'; Eq. 44:
    L = V U'). With limits, the sequential forms solve one small QP per time step
    k = 0..p-1, in order, each starting from the result of the previous ones:

        minimise 1/2 |delta_k - t_k|^2 over delta_k (the m entries of time step k),
        the earlier entries fixed at their new values, the later ones still 0.

    For m = 1 this QP has one variable, and each constraint row i with a nonzero entry
    c_i = A[i, k] bounds it to an interval; the exact solution is t_k clipped to the
    intersection of the intervals (``_interval``). Which rows take part is what the paper
    leaves open:

      * always: the rows whose last nonzero entry is in column k. For the lower-triangular
        Pz these are the rows of sample k+1 -- the rows where column k has its first
        nonzero entry -- plus the rate row of sample k+1 and the step bound of delta_k. No
        later entry of delta changes them, so enforcing them exactly here makes every row
        hold at the end, whether or not the current trial was feasible.
      * the cautious reading (``form="sequential"``, ``path_feasible=True``, the default):
        also every later row in which column k appears, as "no worse than now": a row the
        current partial update satisfies must stay satisfied, one it violates may not get
        worse (if that empties the interval, only the first kind is used). Then, from a
        feasible trial, every partial update is feasible and each delta_k lies between 0
        and t_k, so delta = D t with D diagonal in [0, 1]: for Eq. 43 a descent direction
        for |e_D|^2, which decreases whenever phi < 2 / sigma_max(P_D)^2. The price: on
        the torque map every column has entries of both signs, so while the trajectory
        rides a limit any single-sample step pushes some later limited sample outward and
        is clipped to (nearly) zero. This project's reference scenario: 0.94 of the
        initial kept error after 15 and after 30 trials. For Eq. 44, D t need not be a
        descent direction: on 36 of 100 random stable systems the kept error grew in
        some trial of 30 (``tests/core/test_section_vi.py``).
      * the current-sample reading (``path_feasible=False``, core only): only the rows
        above. On this project's reference scenario it learns as fast as ``one_qp``
        (kept error after 30 trials 9.5e-4 (Eq. 43) and 5.2e-5 (Eq. 44) of the initial
        one; ``one_qp``: 1.1e-3 and 4.7e-5), but it is unsafe in general: keeping sample
        k+1 at a limit makes delta_{k+1} undo delta_k's effect on the later samples, i.e.
        it inverts the r -> z dynamics along an active stretch, and the step can grow
        exponentially along the trial. On 100 random stable systems the kept error grew
        on 58 (Eq. 43) and 62 (Eq. 44) of them and ended above its start on 21 and 22,
        by up to 1e13 (``tests/core/test_section_vi.py``). If its rows of one time step
        conflict (a step bound against a limit that earlier entries pushed out) the pass
        is redone cautiously.
      * ``form="sequential_checked"`` (this project's): the current-sample pass's step is
        kept when the model predicts that it keeps every limit (the safety check, as for
        every law) and does not increase the kept error, |e_D - P_D delta| <= |e_D|;
        otherwise the cautious pass's step, shortened by an exact line search on the same
        prediction (alpha = e_D'P_D delta / |P_D delta|^2 clipped to [0, 1]) when it
        would increase it, and only when the shortened step still keeps every limit (it
        does from a feasible trial: z_j + alpha dz lies between two feasible points). So
        on the exact model the kept error never grows and no limit is broken (100 random
        stable systems, both laws; the fast step kept in 55 % and 46 % of the trials),
        and where the fast step is safe it learns as fast (this project's reference
        scenario: kept every trial, the same numbers as the current-sample reading).
        At most two passes per update; its cost against ``one_qp``: README, "Choices made,
        and why".
        Checking each one-variable step of the fast pass against the later samples'
        limits instead, falling back to the cautious value when it fails, gives the
        cautious step exactly: the fast value t_k clipped to the interval of sample k+1,
        when it lies in the later rows' interval too, is t_k clipped to the intersection.

    For m > 1 the same rows define an m-variable QP per time step, solved by the QP backend.

    ``form="one_qp"`` instead projects t onto the whole feasible set in one QP
    (minimise 1/2 |delta - t|^2 subject to all rows). All forms equal t when no limit is active.
    """

    law_name = "SequentialLaw"

    def __init__(self, model: Any, L: np.ndarray, phi: float, *, deletion: Deletion, limits: Limits | None,
                 dt: float | None, z_initial: np.ndarray | None, form: str, solver: str | QPSolver,
                 violation_rtol: float, shrink_max_violation: float, path_feasible: bool = True,
                 row_rtol: float = 1e-12) -> None:
        super().__init__(model, deletion=deletion, limits=limits, dt=dt, z_initial=z_initial,
                         violation_rtol=violation_rtol, shrink_max_violation=shrink_max_violation, solver=solver)
        phi = float(phi)
        if not np.isfinite(phi) or phi <= 0:
            raise LawInputError(f"{self.law_name}: phi must be positive and finite, got {phi}")
        if form not in FORMS:
            raise LawInputError(f"{self.law_name}: form must be one of {', '.join(FORMS)}, got {form!r}")
        if not path_feasible and form != "sequential":
            raise LawInputError(f"{self.law_name}: path_feasible=False is a reading of form 'sequential', "
                                f"got form {form!r}")
        self.phi = phi
        self.L = L
        self.form = form
        self.path_feasible = bool(path_feasible)
        self._one: QPSolver | None = None
        self._block_solvers: dict[int, tuple[QPSolver, np.ndarray, np.ndarray]] = {}
        if self.constraints is not None:
            self._prepare_rows(row_rtol)
            if form == "one_qp":
                self._one = make_solver(solver)
                l0, u0 = self.constraints.bounds(np.zeros(self.p * self.nz))
                self._one.setup(np.eye(self.n_var), self.constraints.A, l0, u0)

    def _prepare_rows(self, row_rtol: float) -> None:
        """For each row: the time block of its last (relatively) nonzero column; -1 for empty rows."""
        assert self.constraints is not None
        A = np.abs(self.constraints.A_dense)
        rowmax = A.max(axis=1, initial=0.0)
        big = A > row_rtol * rowmax[:, None]
        big &= rowmax[:, None] > 0
        has = big.any(axis=1)
        last_col = np.where(has, A.shape[1] - 1 - np.argmax(big[:, ::-1], axis=1), -1)
        self._final_block = np.where(has, last_col // self.m, -1)
        self._empty_rows = np.flatnonzero(~has)
        order = np.argsort(self._final_block, kind="stable")
        bounds = np.searchsorted(self._final_block[order], np.arange(self.p + 1))
        self._final_rows = [order[bounds[k]:bounds[k + 1]] for k in range(self.p)]

    def target(self, error: np.ndarray) -> np.ndarray:
        """The unconstrained step phi * L e_D, (p*m,) (Eq. 43 / 44)."""
        e = check_vector(error, self.p * self.ny, "error")
        return self.phi * (self.L @ self.deletion.apply(e))

    def update(self, error: np.ndarray, z_measured: np.ndarray | None = None) -> UpdateResult:
        t0 = time.perf_counter()
        e, z = self._inputs(error, z_measured)
        t = self.phi * (self.L @ self.deletion.apply(e))
        if self.constraints is None:
            return self._finalise(t, z, t0, iterations=0, message="unconstrained")
        l, u = self.constraints.bounds(self._z_base(z))
        if self.form == "one_qp":
            assert self._one is not None
            one = self._one
            res = one.solve(-t, l, u)
            if not res.ok or res.x is None:
                return self._refused_qp(res, t0)
            return self._finalise(res.x, z, t0, iterations=res.iterations, qp=res, bounds=(l, u),
                                  message=f"one QP {res.status}", resolve=lambda l2, u2: one.solve(-t, l2, u2))
        if self.form == "sequential_checked":
            return self._checked(e, t, z, l, u, t0)
        out = self._pass(t, l, u, self.path_feasible)
        if out.delta is None and not self.path_feasible:
            # The final rows of one time step can conflict (e.g. a step bound against a limit
            # that earlier entries pushed out); the path-feasible pass never gets stuck from
            # a feasible trial, so try it before giving up.
            first = out
            out = self._pass(t, l, u, True)
            out.message = f"{out.message}; path-feasible pass after: {first.message}"
        return self._result(out, z, l, u, t0, self.p)

    def _result(self, out: _Pass, z: np.ndarray | None, l: np.ndarray, u: np.ndarray, t0: float,
                iterations: int) -> UpdateResult:
        if out.delta is None:
            assert out.refusal is not None
            out.refusal.message = out.message
            out.refusal.solve_time_s = time.perf_counter() - t0
            return out.refusal
        return self._finalise(out.delta, z, t0, iterations=iterations, bounds=(l, u), message=out.message)

    def _checked(self, e: np.ndarray, t: np.ndarray, z: np.ndarray | None, l: np.ndarray, u: np.ndarray,
                 t0: float) -> UpdateResult:
        """``form="sequential_checked"``: the fast pass's step if the model says it is safe, else the cautious one."""
        cons = self.constraints
        assert cons is not None
        e_D = self.deletion.apply(e)
        now = float(np.linalg.norm(e_D))
        fast = self._pass(t, l, u, False)
        why = fast.message
        if fast.delta is not None:
            viol = float(np.max(cons.violation(cons.A @ fast.delta, l, u), initial=0.0))
            after = float(np.linalg.norm(e_D - self.P_D @ fast.delta))
            if viol <= self.violation_rtol and after <= now:
                fast.message = (f"{fast.message}; fast pass kept (predicted kept error {after:.3g}, "
                                f"now {now:.3g})")
                return self._result(fast, z, l, u, t0, self.p)
            why = (f"breaks a limit by {viol:.1e} (relative)" if viol > self.violation_rtol else
                   f"would raise the kept error from {now:.3g} to {after:.3g} (model)")
        safe = self._pass(t, l, u, True)
        if safe.delta is not None:
            d = safe.delta
            Pd = self.P_D @ d
            after = float(np.linalg.norm(e_D - Pd))
            note = ""
            if after > now:
                alpha = float(np.clip(e_D @ Pd / (Pd @ Pd), 0.0, 1.0)) if Pd @ Pd > 0 else 0.0
                short = alpha * d
                if float(np.max(cons.violation(cons.A @ short, l, u), initial=0.0)) <= self.violation_rtol:
                    safe.delta = short
                    note = f"; shortened by alpha = {alpha:.6g} (exact line search on the predicted kept error)"
            safe.message = f"{safe.message}{note}; fast pass not kept: {why}"
        return self._result(safe, z, l, u, t0, 2 * self.p)

    def _pass(self, t: np.ndarray, l: np.ndarray, u: np.ndarray, path_feasible: bool) -> _Pass:
        """p one-variable (m-variable) QPs in time order (class docstring); the step or the refusal."""
        cons = self.constraints
        assert cons is not None
        A = cons.A_dense
        scale = cons.scale
        tol = self.violation_rtol * scale
        t0 = time.perf_counter()
        if self._empty_rows.size:
            bad = self._empty_rows[(l[self._empty_rows] > tol[self._empty_rows]) |
                                   (u[self._empty_rows] < -tol[self._empty_rows])]
            if bad.size:
                msg = (f"{bad.size} constraint rows are violated and no reference entry affects them "
                       f"(first: row {int(bad[0])})")
                return _Pass(None, msg, UpdateResult.refused(UpdateStatus.INFEASIBLE, msg, t0))
        m = self.m
        delta = np.zeros(self.n_var)
        Ax = np.zeros(cons.n_rows)
        fb = self._final_block
        relaxed = 0
        for k in range(self.p):
            cols = slice(k * m, (k + 1) * m)
            if m == 1:
                c = A[:, k]
                final = self._final_rows[k]
                lo_f, hi_f = self._interval(c[final], Ax[final], l[final], u[final])
                lo, hi = lo_f, hi_f
                if path_feasible:
                    later = np.flatnonzero((fb > k) & (c != 0))
                    lo_l, hi_l = self._interval(c[later], Ax[later], np.minimum(l[later], Ax[later]),
                                                np.maximum(u[later], Ax[later]))
                    lo, hi = max(lo_f, lo_l), min(hi_f, hi_l)
                if lo > hi:
                    relaxed += 1
                    lo, hi = lo_f, hi_f
                if lo > hi:
                    gap = (lo - hi) * np.max(np.abs(c[final]), initial=0.0) / np.max(scale[final], initial=1.0)
                    if gap > self.violation_rtol:
                        msg = (f"time step {k}: the limits of sample {k + 1} cannot be met "
                               f"(empty interval [{lo:.6g}, {hi:.6g}])")
                        return _Pass(None, msg, UpdateResult.refused(UpdateStatus.INFEASIBLE, msg, t0,
                                                                     iterations=k + 1))
                    d = 0.5 * (lo + hi)
                else:
                    d = min(max(t[k], lo), hi)
                delta[k] = d
                if d != 0.0:
                    Ax += c * d
            else:
                d_k, res = self._block_qp(k, t[cols], Ax, l, u, path_feasible)
                if d_k is None:
                    assert res is not None
                    msg = f"time step {k}: sub-QP {res.status}"
                    return _Pass(None, msg, UpdateResult.refused(UpdateStatus.of_failed_qp(res), msg, t0,
                                                                 iterations=k + 1, qp=res))
                delta[cols] = d_k
                Ax += A[:, cols] @ d_k
        msg = f"{self.p} sequential sub-problems" + (" (path-feasible)" if path_feasible else " (current sample)")
        if relaxed:
            msg += f"; {relaxed} relied on final rows only (current trial infeasible there)"
        return _Pass(delta, msg)

    @staticmethod
    def _interval(c: np.ndarray, a: np.ndarray, l: np.ndarray, u: np.ndarray) -> tuple[float, float]:
        """{d : l <= a + c d <= u for every row}, for c != 0 (rows with c == 0 are ignored)."""
        nz = c != 0
        if not nz.any():
            return -np.inf, np.inf
        c, a, l, u = c[nz], a[nz], l[nz], u[nz]
        with np.errstate(invalid="ignore"):
            b1 = (l - a) / c
            b2 = (u - a) / c
        lo = np.where(c > 0, b1, b2)
        hi = np.where(c > 0, b2, b1)
        return float(np.max(lo)), float(np.min(hi))

    def _block_qp(self, k: int, t_k: np.ndarray, Ax: np.ndarray, l: np.ndarray,
                  u: np.ndarray, path_feasible: bool) -> tuple[np.ndarray | None, QPResult | None]:
        """m-variable sub-problem of time step k (MIMO), via the QP backend, set up on first use.

        Returns (delta_k, the QPResult) or (None, the failed QPResult)."""
        m = self.m
        assert self.constraints is not None
        A = self.constraints.A_dense
        if k not in self._block_solvers:
            cols = slice(k * m, (k + 1) * m)
            Ak = A[:, cols]
            final = self._final_block == k
            later = (self._final_block > k) & np.any(Ak != 0, axis=1)
            rows = np.flatnonzero(final | later)
            solver = make_solver(self._solver_spec if isinstance(self._solver_spec, str) else DEFAULT_SOLVER)
            if rows.size:
                solver.setup(np.eye(m), Ak[rows], np.full(rows.size, -np.inf), np.full(rows.size, np.inf))
            self._block_solvers[k] = (solver, rows, final[rows])
        solver, rows, is_final = self._block_solvers[k]
        if rows.size == 0:
            return t_k.copy(), None
        a = Ax[rows]
        lk = l[rows] - a
        uk = u[rows] - a
        res = None
        if path_feasible and not is_final.all():
            res = solver.solve(-t_k, np.where(is_final, lk, np.minimum(lk, 0.0)),
                               np.where(is_final, uk, np.maximum(uk, 0.0)))
        if res is None or not res.ok:
            res = solver.solve(-t_k, np.where(is_final, lk, -np.inf), np.where(is_final, uk, np.inf))
        if not res.ok or res.x is None:
            return None, res
        return res.x, res


class ContractionMappingILC(SequentialLaw):
    """Euclidean-norm contraction mapping ILC, Eq. (43): delta = phi P_D' e_D, limits per Section VI.

    With deletion (Section II.D) P and e are replaced by P_D and e_D. The error norm
    contracts (unconstrained) for 0 < phi < 2 / sigma_max(P_D)^2. ``form``: one of
    :data:`FORMS` (default ``one_qp``, as the node's ``form`` parameter); ``path_feasible``:
    the reading of ``form="sequential"`` (see :class:`SequentialLaw`).
    """

    law_name = "ContractionMappingILC"

    def __init__(self, model: Any, *, phi: float, deletion: Deletion | str | None = None,
                 limits: Limits | None = None, dt: float | None = None, z_initial: np.ndarray | None = None,
                 form: str = FORMS[0], solver: str | QPSolver = DEFAULT_SOLVER, path_feasible: bool = True,
                 violation_rtol: float = DEFAULT_VIOLATION_RTOL,
                 shrink_max_violation: float = DEFAULT_SHRINK_MAX) -> None:
        check_model(model)
        dele = resolve_deletion(deletion, int(model.p), int(model.ny))
        P_D = dele.rows(np.asarray(model.P, dtype=float))
        super().__init__(model, P_D.T.copy(), phi, deletion=dele, limits=limits, dt=dt, z_initial=z_initial,
                         form=form, solver=solver, violation_rtol=violation_rtol,
                         shrink_max_violation=shrink_max_violation, path_feasible=path_feasible)
        self.sigma_max = float(np.linalg.norm(P_D, 2))
        if phi >= 2.0 / self.sigma_max ** 2:
            warnings.warn(f"ContractionMappingILC: phi={phi:.3g} >= 2/sigma_max^2 = {2 / self.sigma_max ** 2:.3g}; "
                          "the error norm will not contract", RuntimeWarning, stacklevel=2)


class PartialIsometryILC(SequentialLaw):
    """Partial isometry ILC, Eq. (44): delta = phi V U' e_D with P_D = U S V' (SVD once per design).

    Singular values below ``rank_rtol * sigma_max`` (default: numpy's rank tolerance,
    max(shape) * eps) are left out: their input directions would be pushed every trial at
    full rate while reducing the error by ~sigma, i.e. the command would drift without
    bound along the unstable-inverse direction of a sampled zero. The error contracts for
    0 < phi < 2 / sigma_max(P_D), the same in every retained direction. ``form`` and
    ``path_feasible`` as for :class:`ContractionMappingILC`.
    """

    law_name = "PartialIsometryILC"

    def __init__(self, model: Any, *, phi: float, deletion: Deletion | str | None = None,
                 limits: Limits | None = None, dt: float | None = None, z_initial: np.ndarray | None = None,
                 form: str = FORMS[0], solver: str | QPSolver = DEFAULT_SOLVER, path_feasible: bool = True,
                 rank_rtol: float | None = None,
                 violation_rtol: float = DEFAULT_VIOLATION_RTOL,
                 shrink_max_violation: float = DEFAULT_SHRINK_MAX) -> None:
        check_model(model)
        dele = resolve_deletion(deletion, int(model.p), int(model.ny))
        P_D = dele.rows(np.asarray(model.P, dtype=float))
        U, S, Vt = np.linalg.svd(P_D, full_matrices=False)
        tol = (max(P_D.shape) * np.finfo(float).eps if rank_rtol is None else float(rank_rtol)) * S[0]
        keep = S > tol
        self.singular_values = S
        self.rank = int(keep.sum())
        L = Vt[keep].T @ U[:, keep].T
        super().__init__(model, L, phi, deletion=dele, limits=limits, dt=dt, z_initial=z_initial,
                         form=form, solver=solver, violation_rtol=violation_rtol,
                         shrink_max_violation=shrink_max_violation, path_feasible=path_feasible)
        self.sigma_max = float(S[0])
        if phi >= 2.0 / self.sigma_max:
            warnings.warn(f"PartialIsometryILC: phi={phi:.3g} >= 2/sigma_max = {2 / self.sigma_max:.3g}; "
                          "the error norm will not contract", RuntimeWarning, stacklevel=2)
