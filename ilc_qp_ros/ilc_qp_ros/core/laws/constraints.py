"""Actuator limits and their constraint rows (Eqs. 17, 29 of the paper), for both formulations.

Constraints, all as rows of one fixed matrix A acting on the QP variable:
  * limits:  lower - z_j <= dz <= upper - z_j                           (p*nz rows)
  * rates:   dt*rate_lower <= z_{j+1}(k+1) - z_{j+1}(k) <= dt*rate_upper, z(0) = z_initial,
             i.e. D dz within shifted bounds, D the first difference       (p*nz rows)
  * steps:   |delta r| <= step_bound ("for technical reasons", Sec. VII)   (p*m rows)
where dz = Pz delta r in the condensed formulation (the variable is delta r) and dz = S_z v
in the sparse one (v: the filtered reference or the trajectory's states; dr = S_r v). Only the bounds
change from trial to trial; A is built once per design.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from .interface import LawInputError, check_vector

__all__ = ["ConstraintSet", "Limits"]

_minr = np.minimum.reduce


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.flags.writeable = False
    return a


def _limit_vector(v: Any, name: str) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(v, dtype=float))
    if arr.ndim != 1:
        raise LawInputError(f"{name} must be a scalar or a 1-D array, got shape {arr.shape}")
    if np.isnan(arr).any():
        raise LawInputError(f"{name} has non-finite entries")
    return arr


@dataclass(frozen=True)
class Limits:
    """Limits on the constrained signals z (e.g. actuator torque, N m) of every sample.

    Attributes:
        lower, upper: (nz,) per signal (broadcast over the p samples), or (p*nz,) per sample
            and signal (time-major). Scalars are accepted for nz = 1. May be -inf / +inf.
        rate_lower, rate_upper: limits on (z(k+1) - z(k)) / dt, per second, same shapes, or
            None (no rate limit). Giving one of them alone means the other side is unbounded.
        step_bound: bound on |delta r| per entry (units of r, e.g. rad): a scalar, (m,) per
            reference channel (e.g. per joint), or (p*m,) per sample and channel; or None.

    Per-joint limits of a multi-joint arm: nz = m = joints, lower/upper (and the rates, and the
    step bound) of length n, each joint's own limit applied at every sample of that joint.
    """

    lower: Any
    upper: Any
    rate_lower: Any = None
    rate_upper: Any = None
    step_bound: float | np.ndarray | None = None

    def __post_init__(self) -> None:
        lo = _limit_vector(self.lower, "Limits.lower")
        up = _limit_vector(self.upper, "Limits.upper")
        if lo.shape != up.shape:
            raise LawInputError(f"Limits: lower has shape {lo.shape}, upper {up.shape}")
        if np.any(lo > up):
            raise LawInputError("Limits: lower > upper for some signal")
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", up)
        if self.rate_lower is not None or self.rate_upper is not None:
            rl = (np.full(lo.shape, -np.inf) if self.rate_lower is None
                  else _limit_vector(self.rate_lower, "Limits.rate_lower"))
            ru = (np.full(lo.shape, np.inf) if self.rate_upper is None
                  else _limit_vector(self.rate_upper, "Limits.rate_upper"))
            if rl.shape != lo.shape or ru.shape != lo.shape:
                raise LawInputError(f"Limits: rate limits must have the shape of lower {lo.shape}")
            if np.any(rl > ru):
                raise LawInputError("Limits: rate_lower > rate_upper for some signal")
            object.__setattr__(self, "rate_lower", rl)
            object.__setattr__(self, "rate_upper", ru)
        if self.step_bound is not None:
            sb = np.asarray(self.step_bound, dtype=float)
            if sb.ndim > 1 or sb.size == 0 or not np.all(np.isfinite(sb)) or np.any(sb <= 0):
                raise LawInputError(f"Limits: step_bound must be a positive finite number or a 1-D array of them, "
                                    f"got {self.step_bound!r}")
            object.__setattr__(self, "step_bound", float(sb) if sb.ndim == 0 else _frozen(sb))

    @classmethod
    def symmetric(cls, bound: float | np.ndarray, *, rate: float | np.ndarray | None = None,
                  step_bound: float | np.ndarray | None = None) -> "Limits":
        """|z| <= bound (and |dz/dt| <= rate if given)."""
        b = np.abs(np.asarray(bound, dtype=float))
        r = None if rate is None else np.abs(np.asarray(rate, dtype=float))
        return cls(lower=-b, upper=b, rate_lower=None if r is None else -r, rate_upper=r, step_bound=step_bound)

    @property
    def has_rate(self) -> bool:
        return self.rate_lower is not None

    def without_step_bound(self) -> "Limits":
        return Limits(self.lower, self.upper, self.rate_lower, self.rate_upper, None)


class ConstraintSet:
    """The fixed constraint matrix A and the per-trial bounds of Eqs. (17), (29).

    Rows (in this order, ``blocks`` maps names to slices): "limit" p*nz rows ``z_rows``
    (dz = z_rows v: Pz in the condensed formulation, S_z in the sparse one); "rate" p*nz
    rows D z_rows (D = first difference, units of z per sample, i.e. dt * rate); "step" p*m
    rows ``step_rows`` (delta r = step_rows v; the identity when v is delta r).
    ``bounds(z_base)`` gives (l, u) for the variable when the constrained signal is
    z_base + dz; with z_base = z_free and the variable r the same rows describe absolute
    references (``project_feasible``). ``scale`` is each row's limit magnitude
    (max(|lower|, |upper|); 1 for a limit of magnitude 0), the unit of the safety invariant.

    Args:
        z_rows: (p*nz, n) dense or sparse. p, nz, m: trial length, constrained signals,
            reference channels. limits: the Limits. dt: sample time (needed for rate limits).
        z_initial: z(0), (nz,), for the first rate row (default zeros).
        include_step: add the step rows (an absolute reference has no step bound).
        step_rows: (p*m, n), default the identity (n = p*m).
    """

    def __init__(self, z_rows: Any, p: int, nz: int, m: int, limits: Limits, *,
                 dt: float | None = None, z_initial: np.ndarray | None = None,
                 include_step: bool = True, step_rows: Any = None) -> None:
        self.p, self.nz, self.m = p, nz, m
        Z = sp.csr_matrix(z_rows, dtype=float)
        n_var = Z.shape[1]
        mats: list[sp.spmatrix] = []
        lows: list[np.ndarray] = []
        ups: list[np.ndarray] = []
        scales: list[np.ndarray] = []
        blocks: dict[str, slice] = {}
        row = 0
        self.dt: float | None = None
        self.z_initial = np.zeros(nz)
        self._D: sp.csr_matrix | None = None
        if nz:
            lo = self._per_row(limits.lower, "lower")
            up = self._per_row(limits.upper, "upper")
            mats.append(Z)
            lows.append(lo)
            ups.append(up)
            scales.append(self._scale(lo, up))
            blocks["limit"] = slice(0, p * nz)
            row = p * nz
            if limits.has_rate:
                if dt is None or not np.isfinite(dt) or dt <= 0:
                    raise LawInputError("rate limits need the sample time dt > 0 (seconds)")
                self.dt = float(dt)
                if z_initial is not None:
                    self.z_initial = check_vector(np.atleast_1d(np.asarray(z_initial, float)), nz, "z_initial")
                self._D = (sp.eye(p * nz, format="csr") - sp.eye(p * nz, k=-nz, format="csr")).tocsr()
                rl = self._per_row(limits.rate_lower, "rate_lower") * self.dt
                ru = self._per_row(limits.rate_upper, "rate_upper") * self.dt
                mats.append(sp.csr_matrix(self._D @ Z))
                lows.append(rl)
                ups.append(ru)
                scales.append(self._scale(rl, ru))
                blocks["rate"] = slice(row, row + p * nz)
                row += p * nz
        if include_step and limits.step_bound is not None:
            n = p * m
            sb = self._step_per_row(limits.step_bound)
            S = sp.eye(n, format="csr") if step_rows is None else sp.csr_matrix(step_rows, dtype=float)
            mats.append(S)
            lows.append(-sb)
            ups.append(sb.copy())
            scales.append(sb.copy())
            blocks["step"] = slice(row, row + n)
            row += n
        self.blocks = blocks
        self.A = sp.vstack(mats, format="csc") if mats else sp.csc_matrix((0, n_var))
        self._lo_abs = np.concatenate(lows) if lows else np.zeros(0)
        self._up_abs = np.concatenate(ups) if ups else np.zeros(0)
        self.scale = np.concatenate(scales) if scales else np.zeros(0)
        self._inv_scale = 1.0 / self.scale
        self.n_rows = row

    @property
    def D(self) -> sp.csr_matrix | None:
        """The first difference (p*nz, p*nz) of the rate rows (rate rows = D dz), or None without rates."""
        return self._D

    @functools.cached_property
    def A_dense(self) -> np.ndarray:
        """A as a dense array (condensed formulation only: the sparse one has n = O(p) columns)."""
        return self.A.toarray()

    def _per_row(self, v: np.ndarray, name: str) -> np.ndarray:
        p, nz = self.p, self.nz
        if v.shape == (nz,):
            return np.tile(v, p)
        if v.shape == (p * nz,):
            return v.copy()
        raise LawInputError(f"Limits.{name} has shape {v.shape}; the model needs ({nz},) or ({p * nz},)")

    def _step_per_row(self, sb: float | np.ndarray) -> np.ndarray:
        p, m = self.p, self.m
        v = np.asarray(sb, dtype=float)
        if v.ndim == 0:
            return np.full(p * m, float(v))
        if v.shape == (m,):
            return np.tile(v, p)
        if v.shape == (p * m,):
            return v.copy()
        raise LawInputError(f"Limits.step_bound has shape {v.shape}; the model needs a scalar, ({m},) or ({p * m},)")

    @staticmethod
    def _scale(lo: np.ndarray, up: np.ndarray) -> np.ndarray:
        mag = np.maximum(np.where(np.isfinite(lo), np.abs(lo), 0.0), np.where(np.isfinite(up), np.abs(up), 0.0))
        return np.where(mag > 0, mag, 1.0)

    def offsets(self, z_base: np.ndarray) -> np.ndarray:
        """Row values at a zero variable given z_base: (z_base; D z_base - [z(0); 0..]; 0)."""
        parts = []
        if "limit" in self.blocks:
            parts.append(z_base)
        if self._D is not None:
            rate0 = self._D @ z_base
            rate0[: self.nz] -= self.z_initial
            parts.append(rate0)
        if "step" in self.blocks:
            parts.append(np.zeros(self.p * self.m))
        return np.concatenate(parts) if parts else np.zeros(0)

    def bounds(self, z_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(l, u) with l <= A v <= u  <=>  every limit holds for z_base + dz (Eq. 29)."""
        # (lower - offsets, upper - offsets, with the step rows' zero offsets not subtracted)
        l, u = self._lo_abs.copy(), self._up_abs.copy()
        if "limit" in self.blocks:
            lim = self.blocks["limit"]
            l[lim] -= z_base
            u[lim] -= z_base
        if self._D is not None:
            rate0 = self._D @ z_base
            rate0[: self.nz] -= self.z_initial
            rate = self.blocks["rate"]
            l[rate] -= rate0
            u[rate] -= rate0
        return l, u

    def row_values(self, dz: np.ndarray, step: np.ndarray) -> np.ndarray:
        """The rows (dz; D dz; step) from a change dz of z and a step, e.g. by an independent
        forward solve of the dynamics instead of the product A v."""
        parts = []
        if "limit" in self.blocks:
            parts.append(dz)
        if self._D is not None:
            parts.append(self._D @ dz)
        if "step" in self.blocks:
            parts.append(step)
        return np.concatenate(parts) if parts else np.zeros(0)

    def check(self, Ax: np.ndarray, l: np.ndarray, u: np.ndarray, rtol: float = 1e-7) -> tuple[float, np.ndarray]:
        """(largest ``violation``, ``active`` rows) from one pass over the gaps to both bounds.

        ``active`` here marks the rows within ``rtol`` of the limit magnitude of a bound or
        beyond it, which equals :meth:`active` whenever the violation is below ``rtol``.
        """
        up_gap = u - Ax
        up_gap *= self._inv_scale
        lo_gap = Ax - l
        lo_gap *= self._inv_scale
        worst = -min(float(_minr(up_gap, initial=np.inf)), float(_minr(lo_gap, initial=np.inf)))
        active = up_gap <= rtol
        active |= lo_gap <= rtol
        return max(worst, 0.0), active

    def violation(self, Ax: np.ndarray, l: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Per-row violation relative to the limit magnitude (0 where satisfied)."""
        return np.maximum(np.maximum(l - Ax, Ax - u), 0.0) / self.scale

    def active(self, Ax: np.ndarray, l: np.ndarray, u: np.ndarray, rtol: float = 1e-7) -> np.ndarray:
        """Rows within ``rtol`` of the limit magnitude of a bound."""
        tol = rtol * self.scale
        return (np.abs(Ax - u) <= tol) | (np.abs(Ax - l) <= tol)

    @staticmethod
    def ratio_test(Ax: np.ndarray, l: np.ndarray, u: np.ndarray) -> float | None:
        """Largest alpha in [0, 1] with l <= alpha A x <= u, or None if a zero variable is infeasible."""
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
