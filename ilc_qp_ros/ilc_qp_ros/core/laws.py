"""ILC learning laws with actuator limits (Sections II.C, IV, V and VI of the paper).

All laws share one interface: ``update(error, z_measured) -> UpdateResult``. ``error`` is
e_j = y* - y_j, shape (p*ny,), and ``z_measured`` the constrained signals of trial j (e.g.
the actuator torque), shape (p*nz,), both time-major (row k*n + i is signal i at sample k+1).
The returned ``step`` is delta_{j+1} r (shape (p*m,)) to add to the reference of trial j.

Model: any object with the ``lifting.LiftedModel`` attributes p, m, ny, nz, P (p*ny, p*m),
Pz (p*nz, p*m), y_free (p*ny,), z_free (p*nz,). Trial-to-trial the model says
e_{j+1} = e_j - P delta (Eq. 6) and z_{j+1} = z_j + Pz delta (Eqs. 17, 27, 29, 31, 40).

Constraints (Eqs. 17, 29), all as rows of one fixed matrix A acting on delta:
  * limits:  lower - z_j <= Pz delta <= upper - z_j                 (p*nz rows)
  * rates:   dt*rate_lower <= z_{j+1}(k+1) - z_{j+1}(k) <= dt*rate_upper, z(0) = z_initial,
             i.e. D Pz delta within shifted bounds, D the first difference  (p*nz rows)
  * steps:   |delta| <= step_bound ("for technical reasons", Sec. VII)    (p*m rows)
Only the bounds change from trial to trial; A (and H) are built once per design.

Safety invariant: a returned step (ok=True) never makes the model-predicted constrained
signal z_j + Pz delta, its rate, or the step itself break a limit by more than
``violation_rtol`` (default 1e-9) times that limit's magnitude (max(|lower|, |upper|) of the
signal; 1 for a limit of magnitude 0). A failed, infeasible or inaccurate solve returns
ok=False, an error status and step=None. A solution that breaks a limit by a tiny amount
(at most ``shrink_max_violation``, default 1e-6 relative) is scaled by the largest alpha in
[0, 1] that satisfies every row exactly (a ratio test; valid when delta = 0 is feasible),
and reported with status "ok_shrunk" and alpha.
"""

from __future__ import annotations

import enum
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import scipy.sparse as sp
from scipy.linalg import LinAlgError, cho_factor, cho_solve

from .deletion import Deletion, check_sampled_zero
from .qp import QPResult, QPSolver, make_solver

__all__ = [
    "Limits",
    "UpdateStatus",
    "UpdateResult",
    "LearningLaw",
    "LawInputError",
    "ConstraintSet",
    "QuadraticCostILC",
    "ContractionMappingILC",
    "PartialIsometryILC",
    "FeasibleReference",
    "project_feasible",
    "DEFAULT_VIOLATION_RTOL",
]

DEFAULT_VIOLATION_RTOL = 1e-9
DEFAULT_SHRINK_MAX = 1e-6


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


@dataclass(frozen=True)
class Limits:
    """Limits on the constrained signals z (e.g. actuator torque, N m) of every sample.

    Attributes:
        lower, upper: (nz,) per signal (broadcast over the p samples), or (p*nz,) per sample
            and signal (time-major). Scalars are accepted for nz = 1. May be -inf / +inf.
        rate_lower, rate_upper: limits on (z(k+1) - z(k)) / dt, per second, same shapes, or
            None (no rate limit). Giving one of them alone means the other side is unbounded.
        step_bound: bound on |delta r| per entry (units of r, e.g. rad), or None.
    """

    lower: Any
    upper: Any
    rate_lower: Any = None
    rate_upper: Any = None
    step_bound: float | None = None

    def __post_init__(self) -> None:
        lo = _vec(self.lower, "Limits.lower", allow_inf=True)
        up = _vec(self.upper, "Limits.upper", allow_inf=True)
        if lo.shape != up.shape:
            raise LawInputError(f"Limits: lower has shape {lo.shape}, upper {up.shape}")
        if np.any(lo > up):
            raise LawInputError("Limits: lower > upper for some signal")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", up)
        if self.rate_lower is not None or self.rate_upper is not None:
            rl = np.full(lo.shape, -np.inf) if self.rate_lower is None else _vec(self.rate_lower, "Limits.rate_lower", allow_inf=True)
            ru = np.full(lo.shape, np.inf) if self.rate_upper is None else _vec(self.rate_upper, "Limits.rate_upper", allow_inf=True)
            if rl.shape != lo.shape or ru.shape != lo.shape:
                raise LawInputError(f"Limits: rate limits must have the shape of lower {lo.shape}")
            if np.any(rl > ru):
                raise LawInputError("Limits: rate_lower > rate_upper for some signal")
            object.__setattr__(self, "rate_lower", rl)
            object.__setattr__(self, "rate_upper", ru)
        if self.step_bound is not None:
            sb = float(self.step_bound)
            if not np.isfinite(sb) or sb <= 0:
                raise LawInputError(f"Limits: step_bound must be a positive finite number, got {self.step_bound!r}")
            object.__setattr__(self, "step_bound", sb)

    @classmethod
    def symmetric(cls, bound: float | np.ndarray, *, rate: float | np.ndarray | None = None,
                  step_bound: float | None = None) -> "Limits":
        """|z| <= bound (and |dz/dt| <= rate if given)."""
        b = np.abs(np.asarray(bound, dtype=float))
        r = None if rate is None else np.abs(np.asarray(rate, dtype=float))
        return cls(lower=-b, upper=b, rate_lower=None if r is None else -r, rate_upper=r, step_bound=step_bound)

    @property
    def has_rate(self) -> bool:
        return self.rate_lower is not None

    def without_step_bound(self) -> "Limits":
        return Limits(self.lower, self.upper, self.rate_lower, self.rate_upper, None)


@dataclass
class UpdateResult:
    """One learning update.

    Attributes:
        ok: True when ``step`` is safe to apply (see the module's safety invariant).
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


class LearningLaw(Protocol):
    """What every law offers: ``update(error (p*ny,), z_measured (p*nz,) | None)``."""

    model: Any
    deletion: Deletion
    limits: Limits | None

    def update(self, error: np.ndarray, z_measured: np.ndarray | None = None) -> UpdateResult: ...


# --------------------------------------------------------------------------- helpers
def _vec(v: Any, name: str, *, allow_inf: bool = False) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(v, dtype=float))
    if arr.ndim != 1:
        raise LawInputError(f"{name} must be a scalar or a 1-D array, got shape {arr.shape}")
    if np.isnan(arr).any() or (not allow_inf and not np.all(np.isfinite(arr))):
        raise LawInputError(f"{name} has non-finite entries")
    return arr


def _check_vector(v: Any, n: int, name: str, error: type[ValueError] = LawInputError) -> np.ndarray:
    """``v`` as a finite float vector of shape (n,), else ``error`` naming ``name``."""
    arr = np.asarray(v, dtype=float)
    if arr.shape != (n,):
        raise error(f"{name} has shape {arr.shape}, expected ({n},)")
    if not np.all(np.isfinite(arr)):
        raise error(f"{name} has non-finite entries")
    return arr


def _check_model(model: Any) -> tuple[int, int, int, int]:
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


def _resolve_deletion(deletion: Deletion | str | None, p: int, ny: int) -> Deletion:
    if deletion is None or deletion == "none":
        return Deletion.none(p, ny)
    if deletion == "every_other":
        return Deletion.every_other(p, ny)
    if isinstance(deletion, Deletion):
        if (deletion.p, deletion.ny) != (p, ny):
            raise LawInputError(f"deletion is for p={deletion.p}, ny={deletion.ny}; the model has p={p}, ny={ny}")
        return deletion
    raise LawInputError(f"deletion must be a Deletion, 'every_other', 'none' or None, got {deletion!r}")


def _weight(W: Any, n_full: int, n: int, mask: np.ndarray | None, name: str) -> np.ndarray:
    """A symmetric positive definite weight as a dense (n, n) matrix from scalar / diagonal / matrix."""
    arr = np.asarray(W, dtype=float)
    if arr.ndim == 0:
        arr = np.full(n, float(arr))
    if arr.ndim == 1:
        if mask is not None and arr.shape == (n_full,) and n_full != n:
            arr = arr[mask]
        if arr.shape != (n,):
            raise LawInputError(f"{name} diagonal has shape {arr.shape}, expected ({n},)")
        arr = np.diag(arr)
    elif arr.ndim == 2:
        if mask is not None and arr.shape == (n_full, n_full) and n_full != n:
            arr = arr[np.ix_(mask, mask)]
        if arr.shape != (n, n):
            raise LawInputError(f"{name} has shape {arr.shape}, expected ({n}, {n})")
    else:
        raise LawInputError(f"{name} must be a scalar, a vector or a matrix")
    if not np.all(np.isfinite(arr)) or not np.allclose(arr, arr.T, rtol=1e-12, atol=0):
        raise LawInputError(f"{name} must be finite and symmetric")
    return 0.5 * (arr + arr.T)


# --------------------------------------------------------------------------- constraints
class ConstraintSet:
    """The fixed constraint matrix A and the per-trial bounds of Eqs. (17), (29).

    Rows (in this order, ``blocks`` maps names to slices): "limit" p*nz rows Pz;
    "rate" p*nz rows D Pz (D = first difference, units of z per sample, i.e. dt * rate);
    "step" p*m identity rows. ``bounds(z_base)`` gives (l, u) for the variable delta when
    the constrained signal is z_base + Pz delta; with z_base = z_free and delta = r the same
    rows describe absolute references (``project_feasible``).
    """

    def __init__(self, Pz: np.ndarray, p: int, nz: int, m: int, limits: Limits, *,
                 dt: float | None = None, z_initial: np.ndarray | None = None,
                 include_step: bool = True) -> None:
        self.p, self.nz, self.m = p, nz, m
        n = p * m
        lo = self._per_row(limits.lower, "lower")
        up = self._per_row(limits.upper, "upper")
        self._z_lo, self._z_up = lo, up
        mats: list[sp.spmatrix] = [sp.csr_matrix(Pz)]
        lows, ups = [lo], [up]
        scales = [self._scale(lo, up)]
        blocks: dict[str, slice] = {"limit": slice(0, p * nz)}
        row = p * nz
        self.dt = None
        self.z_initial = np.zeros(nz)
        self._D: sp.csr_matrix | None = None
        if limits.has_rate:
            if dt is None or not np.isfinite(dt) or dt <= 0:
                raise LawInputError("rate limits need the sample time dt > 0 (seconds)")
            self.dt = float(dt)
            if z_initial is not None:
                self.z_initial = _check_vector(np.atleast_1d(np.asarray(z_initial, float)), nz, "z_initial")
            D = sp.eye(p * nz, format="csr") - sp.eye(p * nz, k=-nz, format="csr")
            self._D = D.tocsr()
            rl = self._per_row(limits.rate_lower, "rate_lower") * self.dt
            ru = self._per_row(limits.rate_upper, "rate_upper") * self.dt
            mats.append(sp.csr_matrix(self._D @ Pz))
            lows.append(rl)
            ups.append(ru)
            scales.append(self._scale(rl, ru))
            blocks["rate"] = slice(row, row + p * nz)
            row += p * nz
        if include_step and limits.step_bound is not None:
            sb = limits.step_bound
            mats.append(sp.eye(n, format="csr"))
            lows.append(np.full(n, -sb))
            ups.append(np.full(n, sb))
            scales.append(np.full(n, sb))
            blocks["step"] = slice(row, row + n)
            row += n
        self.blocks = blocks
        self.A = sp.vstack(mats, format="csc")
        self.A_dense = self.A.toarray()
        self._lo_abs = np.concatenate(lows)
        self._up_abs = np.concatenate(ups)
        self.scale = np.concatenate(scales)
        self.n_rows = row

    def _per_row(self, v: np.ndarray, name: str) -> np.ndarray:
        p, nz = self.p, self.nz
        if v.shape == (nz,):
            return np.tile(v, p)
        if v.shape == (p * nz,):
            return v.copy()
        raise LawInputError(f"Limits.{name} has shape {v.shape}; the model needs ({nz},) or ({p * nz},)")

    @staticmethod
    def _scale(lo: np.ndarray, up: np.ndarray) -> np.ndarray:
        mag = np.maximum(np.where(np.isfinite(lo), np.abs(lo), 0.0), np.where(np.isfinite(up), np.abs(up), 0.0))
        return np.where(mag > 0, mag, 1.0)

    def offsets(self, z_base: np.ndarray) -> np.ndarray:
        """Row values at delta = 0 given z_base: (z_base; D z_base - [z(0); 0..]; 0)."""
        parts = [z_base]
        if self._D is not None:
            rate0 = self._D @ z_base
            rate0[: self.nz] -= self.z_initial
            parts.append(rate0)
        if "step" in self.blocks:
            parts.append(np.zeros(self.p * self.m))
        return np.concatenate(parts)

    def bounds(self, z_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(l, u) with l <= A delta <= u  <=>  every limit holds for z_base + Pz delta (Eq. 29)."""
        off = self.offsets(z_base)
        return self._lo_abs - off, self._up_abs - off

    def violation(self, Ax: np.ndarray, l: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Per-row violation relative to the limit magnitude (0 where satisfied)."""
        return np.maximum(np.maximum(l - Ax, Ax - u), 0.0) / self.scale

    def active(self, Ax: np.ndarray, l: np.ndarray, u: np.ndarray, rtol: float = 1e-7) -> np.ndarray:
        tol = rtol * self.scale
        return (np.abs(Ax - u) <= tol) | (np.abs(Ax - l) <= tol)

    @staticmethod
    def ratio_test(Ax: np.ndarray, l: np.ndarray, u: np.ndarray) -> float | None:
        """Largest alpha in [0, 1] with l <= alpha A x <= u, or None if delta = 0 is infeasible."""
        if np.any(l > 0) or np.any(u < 0):
            return None
        alpha = 1.0
        over = Ax > u
        if over.any():
            alpha = min(alpha, float(np.min(u[over] / Ax[over])))
        under = Ax < l
        if under.any():
            alpha = min(alpha, float(np.min(l[under] / Ax[under])))
        return max(alpha, 0.0)


# --------------------------------------------------------------------------- base class
class _LawBase:
    """Shared validation, constraint set-up and the safety invariant."""

    law_name = "law"

    def __init__(self, model: Any, *, deletion: Deletion | str | None, limits: Limits | None,
                 dt: float | None, z_initial: np.ndarray | None, violation_rtol: float,
                 shrink_max_violation: float) -> None:
        self.p, self.m, self.ny, self.nz = _check_model(model)
        self.model = model
        self.P = np.asarray(model.P, dtype=float)
        self.Pz = np.asarray(model.Pz, dtype=float) if self.nz else np.zeros((0, self.p * self.m))
        self.deletion = _resolve_deletion(deletion, self.p, self.ny)
        self.P_D = self.deletion.rows(self.P)
        if limits is not None and not isinstance(limits, Limits):
            raise LawInputError(f"limits must be a Limits or None, got {type(limits).__name__}")
        if not (0 < violation_rtol < 1e-3):
            raise LawInputError(f"violation_rtol must be in (0, 1e-3), got {violation_rtol}")
        self.limits = limits
        self.violation_rtol = float(violation_rtol)
        self.shrink_max_violation = float(max(shrink_max_violation, violation_rtol))
        self.constraints: ConstraintSet | None = None
        if limits is not None:
            if self.nz == 0 and limits.step_bound is None:
                raise LawInputError("limits given but the model has no constrained signal (nz = 0)")
            dt = dt if dt is not None else getattr(model, "dt", None)
            self.constraints = ConstraintSet(self.Pz, self.p, self.nz, self.m, limits, dt=dt, z_initial=z_initial)
        self._needs_z = self.nz > 0 and limits is not None

    @property
    def n_var(self) -> int:
        return self.p * self.m

    def _inputs(self, error: np.ndarray, z_measured: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        e = _check_vector(error, self.p * self.ny, "error")
        z = None
        if z_measured is not None:
            z = _check_vector(z_measured, self.p * self.nz, "z_measured")
        elif self._needs_z:
            raise LawInputError(f"{self.law_name}: z_measured (p*nz,) is required when limits are set")
        return e, z

    def _z_base(self, z: np.ndarray | None) -> np.ndarray:
        return z if z is not None else np.zeros(self.p * self.nz)

    def _fail(self, status: UpdateStatus, message: str, t0: float, *, iterations: int = 0,
              qp: QPResult | None = None, max_violation: float = float("nan")) -> UpdateResult:
        return UpdateResult(ok=False, status=status, step=None, z_predicted=None, iterations=iterations,
                            solve_time_s=time.perf_counter() - t0, message=message, qp=qp,
                            max_violation=max_violation)

    def _finalise(self, delta: np.ndarray, z: np.ndarray | None, t0: float, *, iterations: int,
                  qp: QPResult | None = None, message: str = "",
                  bounds: tuple[np.ndarray, np.ndarray] | None = None,
                  resolve: Any = None) -> UpdateResult:
        """Check the safety invariant, apply the safety nets, build the result.

        Safety nets for a candidate that breaks a limit by more than ``violation_rtol`` but at
        most ``shrink_max_violation`` (relative): (1) if ``resolve`` is given (QP laws), solve
        once more with every bound tightened by twice the observed violation (a back-off that
        also works when delta = 0 is infeasible); (2) otherwise, or if that still fails, scale
        the step by the ratio test (needs delta = 0 feasible).
        """
        if not np.all(np.isfinite(delta)):
            return self._fail(UpdateStatus.SOLVER_FAILED, "non-finite step", t0, iterations=iterations, qp=qp)
        alpha = 1.0
        active = np.zeros(0, dtype=bool)
        viol_max = 0.0
        status = UpdateStatus.OK
        cons = self.constraints
        if cons is not None:
            l, u = bounds if bounds is not None else cons.bounds(self._z_base(z))
            Ax = cons.A @ delta
            viol_max = float(np.max(cons.violation(Ax, l, u), initial=0.0))
            if self.violation_rtol < viol_max <= self.shrink_max_violation and resolve is not None:
                margin = np.minimum(2.0 * viol_max * cons.scale, 0.25 * np.maximum(u - l, 0.0))
                margin = np.where(np.isfinite(margin), margin, 0.0)
                res2 = resolve(l + margin, u - margin)
                if res2.ok and res2.x is not None:
                    Ax2 = cons.A @ res2.x
                    v2 = float(np.max(cons.violation(Ax2, l, u), initial=0.0))
                    if v2 <= self.violation_rtol:
                        delta, Ax, qp = res2.x, Ax2, res2
                        iterations += res2.iterations
                        message = (message + "; " if message else "") + (
                            f"re-solved with bounds tightened by {2 * viol_max:.1e} (relative) to remove a "
                            f"{viol_max:.1e} violation")
                        viol_max = v2
                        status = UpdateStatus.OK_SHRUNK
            if viol_max > self.violation_rtol:
                shrink = cons.ratio_test(Ax, l, u) if viol_max <= self.shrink_max_violation else None
                if shrink is None:
                    why = ("exceeds the shrink threshold" if viol_max > self.shrink_max_violation
                           else "delta = 0 is itself infeasible, so no scaling can help")
                    return self._fail(UpdateStatus.LIMIT_VIOLATION,
                                      f"candidate step breaks a limit by {viol_max:.2e} (relative) and {why}",
                                      t0, iterations=iterations, qp=qp, max_violation=viol_max)
                alpha = shrink
                delta = alpha * delta
                Ax = cons.A @ delta
                new_viol = float(np.max(cons.violation(Ax, l, u), initial=0.0))
                if new_viol > self.violation_rtol:
                    return self._fail(UpdateStatus.LIMIT_VIOLATION,
                                      f"step still breaks a limit by {new_viol:.2e} after scaling by {alpha:.12f}",
                                      t0, iterations=iterations, qp=qp, max_violation=new_viol)
                message = (message + "; " if message else "") + (
                    f"scaled by alpha={alpha:.12f} to remove a {viol_max:.1e} relative violation")
                viol_max = new_viol
                status = UpdateStatus.OK_SHRUNK
            active = cons.active(Ax, l, u)
        z_pred = None if z is None else z + self.Pz @ delta
        return UpdateResult(ok=True, status=status, step=delta, z_predicted=z_pred, iterations=iterations,
                            solve_time_s=time.perf_counter() - t0, active=active, message=message,
                            alpha=alpha, max_violation=viol_max, qp=qp)


# --------------------------------------------------------------------------- quadratic cost
class QuadraticCostILC(_LawBase):
    """Quadratic-cost ILC: Eq. (11) unconstrained, Eqs. (14)-(17), (28)-(29) with limits.

    The step minimises J = 1/2 e_D'Q e_D (next trial) + 1/2 delta' R delta, i.e. the QP
        H = P_D' Q P_D + R  (= sI + P_D'P_D with the gain s, Eq. 16),  g = -P_D' Q e_D,j
    subject to the ``ConstraintSet`` rows. Without limits the closed form
    delta = H^-1 P_D' Q e_D (Eq. 11 with deletion) is used, through a Cholesky factorisation
    computed once per design.

    Args:
        model: a LiftedModel (see module docstring).
        s: scalar gain of Eq. (14) (R = sI, Q = I). Give either s or R.
        Q: weight on the kept errors: scalar, (n_kept,) diagonal, (n_kept, n_kept), or the
            (p*ny,)/(p*ny, p*ny) full-size version (rows then deleted). Default I.
        R: weight on the step: scalar, (p*m,) diagonal or (p*m, p*m).
        deletion: Deletion, "every_other", "none" or None (= none; warns if P is near-singular).
        limits: Limits or None (None: unconstrained closed form).
        dt: sample time, s (needed for rate limits; default ``model.dt`` if the model has one).
        z_initial: z(0), (nz,), for the first rate row (default zeros).
        solver: a QPSolver or a ``make_solver`` name.
    """

    law_name = "QuadraticCostILC"

    def __init__(self, model: Any, *, s: float | None = None, Q: Any = None, R: Any = None,
                 deletion: Deletion | str | None = None, limits: Limits | None = None,
                 dt: float | None = None, z_initial: np.ndarray | None = None,
                 solver: str | QPSolver = "osqp", violation_rtol: float = DEFAULT_VIOLATION_RTOL,
                 shrink_max_violation: float = DEFAULT_SHRINK_MAX, warn_sampled_zero: bool = True) -> None:
        super().__init__(model, deletion=deletion, limits=limits, dt=dt, z_initial=z_initial,
                         violation_rtol=violation_rtol, shrink_max_violation=shrink_max_violation)
        if (s is None) == (R is None):
            raise LawInputError("QuadraticCostILC: give exactly one of s (R = sI) and R")
        n, nk = self.n_var, self.deletion.n_kept
        if s is not None:
            s = float(s)
            if not np.isfinite(s) or s < 0:
                raise LawInputError(f"QuadraticCostILC: s must be finite and >= 0, got {s}")
            Rm = s * np.eye(n)
        else:
            Rm = _weight(R, n, n, None, "R")
        Qm = np.eye(nk) if Q is None else _weight(Q, self.p * self.ny, nk, self.deletion.row_mask, "Q")
        self.s = s
        self.Q, self.R = Qm, Rm
        self.G = self.P_D.T @ Qm                      # g = -G e_D
        self.H = self.G @ self.P_D + Rm
        self.H = 0.5 * (self.H + self.H.T)
        if warn_sampled_zero:
            check_sampled_zero(self.P, self.deletion, stacklevel=3)
        self._cho = None
        self._solver: QPSolver | None = None
        if self.constraints is None:
            try:
                self._cho = cho_factor(self.H, lower=True, check_finite=False)
            except LinAlgError:
                raise LawInputError("QuadraticCostILC: H = P_D'QP_D + R is not positive definite "
                                    "(increase s or R)") from None
        else:
            self._solver = make_solver(solver)
            l0, u0 = self.constraints.bounds(np.zeros(self.p * self.nz))
            self._solver.setup(self.H, self.constraints.A, l0, u0)

    def unconstrained_step(self, error: np.ndarray) -> np.ndarray:
        """Eq. (11) with deletion: (P_D'QP_D + R)^-1 P_D'Q e_D, (p*m,)."""
        e = _check_vector(error, self.p * self.ny, "error")
        rhs = self.G @ self.deletion.apply(e)
        if self._cho is None:
            self._cho = cho_factor(self.H, lower=True, check_finite=False)
        return cho_solve(self._cho, rhs, check_finite=False)

    def update(self, error: np.ndarray, z_measured: np.ndarray | None = None) -> UpdateResult:
        """One trial's update: closed form (no limits) or one QP (Eqs. 16-17, 28-29)."""
        t0 = time.perf_counter()
        e, z = self._inputs(error, z_measured)
        if self.constraints is None:
            return self._finalise(self.unconstrained_step(e), z, t0, iterations=0, message="closed form, Eq. (11)")
        g = -self.G @ self.deletion.apply(e)
        l, u = self.constraints.bounds(self._z_base(z))
        assert self._solver is not None
        res = self._solver.solve(g, l, u)
        if not res.ok or res.x is None:
            status = UpdateStatus.INFEASIBLE if ("infeasible" in res.status or res.status == "invalid bounds") \
                else UpdateStatus.SOLVER_FAILED
            return self._fail(status, f"QP not solved: {res.status} ({res.message})", t0,
                              iterations=res.iterations, qp=res)
        return self._finalise(res.x, z, t0, iterations=res.iterations, qp=res, bounds=(l, u),
                              message=f"QP {res.status}: {res.message}",
                              resolve=lambda l2, u2: self._solver.solve(g, l2, u2))


# --------------------------------------------------------------------------- Section VI laws
class _SequentialLaw(_LawBase):
    """Steepest-descent-type laws delta = phi L e_D with limits by p small QPs (Section VI).

    Unconstrained, the step is the target t = phi * L e_D (Eq. 43: L = P_D'; Eq. 44:
    L = V U'). With limits, ``form="sequential"`` (the paper's) solves one small QP per time
    step k = 0..p-1, in order, each starting from the result of the previous ones:

        minimise 1/2 |delta_k - t_k|^2 over delta_k (the m entries of time step k),
        the earlier entries fixed at their new values, the later ones still 0.

    For m = 1 this QP has one variable, and each constraint row i with a nonzero entry
    c_i = A[i, k] bounds it to an interval; the exact solution is t_k clipped to the
    intersection of the intervals (``_interval``). Which rows take part:

      * always: the rows whose last nonzero entry is in column k. For the lower-triangular
        Pz these are the rows of sample k+1 -- the rows where column k has its first
        nonzero entry -- plus the rate row of sample k+1 and the step bound of delta_k. No
        later entry of delta changes them, so enforcing them exactly here makes every row
        hold at the end, whether or not the current trial was feasible.
      * with ``path_feasible=True`` (the default, and the literal reading of Section VI: the
        one-variable QP carries every constraint its variable appears in, the other
        entries at their current values) also the later rows in which column k appears, as
        "no worse than now": a row the current partial update satisfies must stay
        satisfied, one it violates may not get worse (if that empties the interval, only
        the first kind is used). Then, from a feasible trial, every partial update is
        feasible and each delta_k lies between 0 and t_k, so delta = D t with D diagonal in
        [0, 1]: a descent direction for |e_D|^2, which decreases whenever
        phi < 2 / sigma_max(P_D)^2 (Eq. 43; for Eq. 44 with phi < 1 / sigma_max(P_D) the
        same argument bounds |P D t|). The price: slow learning while the trajectory rides
        a limit (reference loop: 0.94 of the initial error after 30 trials).
      * ``path_feasible=False`` enforces only the final rows. On the reference loop it
        learns as fast as the one-QP form (1e-3 after 30 trials), but it is unsafe in
        general: keeping sample k+1 at a limit makes delta_{k+1} undo delta_k's effect on
        the later samples, i.e. it inverts the r -> z dynamics along an active stretch, and
        when those have a zero outside the unit circle the step grows exponentially along
        the trial (seen on random systems). If its final rows conflict (e.g. a step bound
        against a limit that earlier entries pushed out) the pass is redone path-feasibly.

    For m > 1 the same rows define an m-variable QP per time step, solved by the QP backend.

    ``form="one_qp"`` instead projects t onto the whole feasible set in one QP
    (minimise 1/2 |delta - t|^2 subject to all rows). Both equal t when no limit is active.
    """

    law_name = "SequentialLaw"

    def __init__(self, model: Any, L: np.ndarray, phi: float, *, deletion: Deletion, limits: Limits | None,
                 dt: float | None, z_initial: np.ndarray | None, form: str, solver: str | QPSolver,
                 violation_rtol: float, shrink_max_violation: float, path_feasible: bool = True,
                 row_rtol: float = 1e-12) -> None:
        super().__init__(model, deletion=deletion, limits=limits, dt=dt, z_initial=z_initial,
                         violation_rtol=violation_rtol, shrink_max_violation=shrink_max_violation)
        phi = float(phi)
        if not np.isfinite(phi) or phi <= 0:
            raise LawInputError(f"{self.law_name}: phi must be positive and finite, got {phi}")
        if form not in ("sequential", "one_qp"):
            raise LawInputError(f"{self.law_name}: form must be 'sequential' or 'one_qp', got {form!r}")
        self.phi = phi
        self.L = L
        self.form = form
        self.path_feasible = bool(path_feasible)
        self._solver_spec = solver
        self._one: QPSolver | None = None
        self._block_solvers: dict[int, tuple[QPSolver, np.ndarray, np.ndarray]] = {}
        if self.constraints is not None:
            self._prepare_rows(row_rtol)
            if form == "one_qp":
                self._one = make_solver(solver)
                l0, u0 = self.constraints.bounds(np.zeros(self.p * self.nz))
                self._one.setup(sp.identity(self.n_var, format="csc"), self.constraints.A, l0, u0)

    def _prepare_rows(self, row_rtol: float) -> None:
        """For each row: the time block of its last (relatively) nonzero column; -1 for empty rows."""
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
        e = _check_vector(error, self.p * self.ny, "error")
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
            res = self._one.solve(-t, l, u)
            if not res.ok or res.x is None:
                status = UpdateStatus.INFEASIBLE if ("infeasible" in res.status or res.status == "invalid bounds") \
                    else UpdateStatus.SOLVER_FAILED
                return self._fail(status, f"QP not solved: {res.status} ({res.message})", t0,
                                  iterations=res.iterations, qp=res)
            return self._finalise(res.x, z, t0, iterations=res.iterations, qp=res, bounds=(l, u),
                                  message=f"one QP {res.status}",
                                  resolve=lambda l2, u2: self._one.solve(-t, l2, u2))
        res = self._sequential(t, z, l, u, t0, self.path_feasible)
        if not res.ok and res.status == UpdateStatus.INFEASIBLE and not self.path_feasible:
            # The final rows of one time step can conflict (e.g. a step bound against a limit
            # that earlier entries pushed out); the path-feasible pass never gets stuck from
            # a feasible trial, so try it before giving up.
            retry = self._sequential(t, z, l, u, t0, True)
            retry.message = f"{retry.message}; path-feasible pass after: {res.message}"
            return retry
        return res

    def _sequential(self, t: np.ndarray, z: np.ndarray | None, l: np.ndarray, u: np.ndarray,
                    t0: float, path_feasible: bool) -> UpdateResult:
        cons = self.constraints
        A = cons.A_dense
        scale = cons.scale
        tol = self.violation_rtol * scale
        if self._empty_rows.size:
            bad = self._empty_rows[(l[self._empty_rows] > tol[self._empty_rows]) |
                                   (u[self._empty_rows] < -tol[self._empty_rows])]
            if bad.size:
                return self._fail(UpdateStatus.INFEASIBLE,
                                  f"{bad.size} constraint rows are violated and no reference entry affects them "
                                  f"(first: row {int(bad[0])})", t0)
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
                        return self._fail(UpdateStatus.INFEASIBLE,
                                          f"time step {k}: the limits of sample {k + 1} cannot be met "
                                          f"(empty interval [{lo:.6g}, {hi:.6g}])", t0, iterations=k + 1)
                    d = 0.5 * (lo + hi)
                else:
                    d = min(max(t[k], lo), hi)
                delta[k] = d
                if d != 0.0:
                    Ax += c * d
            else:
                d, ok, why = self._block_qp(k, t[cols], Ax, l, u, path_feasible)
                if not ok:
                    return self._fail(UpdateStatus.INFEASIBLE if "infeasible" in why else UpdateStatus.SOLVER_FAILED,
                                      f"time step {k}: {why}", t0, iterations=k + 1)
                delta[cols] = d
                Ax += A[:, cols] @ d
        msg = f"{self.p} sequential sub-problems" + (" (path-feasible)" if path_feasible else "")
        if relaxed:
            msg += f"; {relaxed} relied on final rows only (current trial infeasible there)"
        return self._finalise(delta, z, t0, iterations=self.p, bounds=(l, u), message=msg)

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
                  u: np.ndarray, path_feasible: bool) -> tuple[np.ndarray, bool, str]:
        """m-variable sub-problem of time step k (MIMO), via the QP backend, set up on first use."""
        m = self.m
        A = self.constraints.A_dense
        if k not in self._block_solvers:
            cols = slice(k * m, (k + 1) * m)
            Ak = A[:, cols]
            final = self._final_block == k
            later = (self._final_block > k) & np.any(Ak != 0, axis=1)
            rows = np.flatnonzero(final | later)
            solver = make_solver(self._solver_spec if isinstance(self._solver_spec, str) else "osqp")
            if rows.size:
                solver.setup(np.eye(m), Ak[rows], np.full(rows.size, -np.inf), np.full(rows.size, np.inf))
            self._block_solvers[k] = (solver, rows, final[rows])
        solver, rows, is_final = self._block_solvers[k]
        if rows.size == 0:
            return t_k.copy(), True, ""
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
            return t_k, False, f"sub-QP {res.status}"
        return res.x, True, ""


class ContractionMappingILC(_SequentialLaw):
    """Euclidean-norm contraction mapping ILC, Eq. (43): delta = phi P_D' e_D, limits per Section VI.

    With deletion (Section II.D) P and e are replaced by P_D and e_D. The error norm
    contracts (unconstrained) for 0 < phi < 2 / sigma_max(P_D)^2.
    """

    law_name = "ContractionMappingILC"

    def __init__(self, model: Any, *, phi: float, deletion: Deletion | str | None = None,
                 limits: Limits | None = None, dt: float | None = None, z_initial: np.ndarray | None = None,
                 form: str = "sequential", solver: str | QPSolver = "osqp", path_feasible: bool = True,
                 violation_rtol: float = DEFAULT_VIOLATION_RTOL,
                 shrink_max_violation: float = DEFAULT_SHRINK_MAX) -> None:
        _check_model(model)
        dele = _resolve_deletion(deletion, int(model.p), int(model.ny))
        P_D = dele.rows(np.asarray(model.P, dtype=float))
        super().__init__(model, P_D.T.copy(), phi, deletion=dele, limits=limits, dt=dt, z_initial=z_initial,
                         form=form, solver=solver, violation_rtol=violation_rtol,
                         shrink_max_violation=shrink_max_violation, path_feasible=path_feasible)
        self.sigma_max = float(np.linalg.norm(P_D, 2))
        if phi >= 2.0 / self.sigma_max ** 2:
            warnings.warn(f"ContractionMappingILC: phi={phi:.3g} >= 2/sigma_max^2 = {2 / self.sigma_max ** 2:.3g}; "
                          "the error norm will not contract", RuntimeWarning, stacklevel=2)


class PartialIsometryILC(_SequentialLaw):
    """Partial isometry ILC, Eq. (44): delta = phi V U' e_D with P_D = U S V' (SVD once per design).

    Singular values below ``rank_rtol * sigma_max`` (default: numpy's rank tolerance,
    max(shape) * eps) are left out: their input directions would be pushed every trial at
    full rate while reducing the error by ~sigma, i.e. the command would drift without
    bound along the unstable-inverse direction of a sampled zero. The error contracts for
    0 < phi < 2 / sigma_max(P_D), the same in every retained direction.
    """

    law_name = "PartialIsometryILC"

    def __init__(self, model: Any, *, phi: float, deletion: Deletion | str | None = None,
                 limits: Limits | None = None, dt: float | None = None, z_initial: np.ndarray | None = None,
                 form: str = "sequential", solver: str | QPSolver = "osqp", path_feasible: bool = True,
                 rank_rtol: float | None = None,
                 violation_rtol: float = DEFAULT_VIOLATION_RTOL,
                 shrink_max_violation: float = DEFAULT_SHRINK_MAX) -> None:
        _check_model(model)
        dele = _resolve_deletion(deletion, int(model.p), int(model.ny))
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


# --------------------------------------------------------------------------- feasibility
@dataclass
class FeasibleReference:
    """Result of ``project_feasible``.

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


def project_feasible(model: Any, limits: Limits, r_desired: np.ndarray, *, dt: float | None = None,
                     z_initial: np.ndarray | None = None, solver: str | QPSolver = "osqp",
                     violation_rtol: float = DEFAULT_VIOLATION_RTOL) -> FeasibleReference:
    """Closest reference (2-norm) to r_desired whose predicted z = Pz r + z_free meets the limits.

    Figs. 3-4: an infeasible initial command (e.g. the desired trajectory) is adjusted before
    learning starts. One QP: minimise 1/2 |r - r_desired|^2 s.t. lower <= Pz r + z_free <= upper
    (and the rate limits); ``limits.step_bound`` does not apply to an absolute reference.
    Shapes: r_desired (p*m,); returns a FeasibleReference.
    """
    p, m, ny, nz = _check_model(model)
    if not isinstance(limits, Limits):
        raise LawInputError(f"project_feasible: limits must be a Limits, got {type(limits).__name__}")
    if nz == 0:
        raise LawInputError("project_feasible: the model has no constrained signal (nz = 0)")
    r_d = _check_vector(r_desired, p * m, "r_desired")
    z_free = _check_vector(model.z_free, p * nz, "model.z_free")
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
    qp.setup(sp.identity(p * m, format="csc"), cons.A, ld, ud)
    res = qp.solve(np.zeros(p * m), ld, ud)
    if not res.ok or res.x is None:
        status = UpdateStatus.INFEASIBLE if "infeasible" in res.status else UpdateStatus.SOLVER_FAILED
        return FeasibleReference(False, status, None, None, True, desired_viol, float("nan"),
                                 f"projection QP not solved: {res.status} ({res.message})", res)
    r = r_d + res.x
    viol = float(np.max(cons.violation(cons.A @ r, l, u), initial=0.0))
    if viol > violation_rtol:
        return FeasibleReference(False, UpdateStatus.LIMIT_VIOLATION, None, None, True, desired_viol, viol,
                                 f"projected reference still breaks a limit by {viol:.2e} (relative)", res)
    return FeasibleReference(True, UpdateStatus.OK, r, z_free + Pz @ r, True, desired_viol, viol,
                             f"adjusted: desired reference broke a limit by {desired_viol:.3g} (relative)", res)
