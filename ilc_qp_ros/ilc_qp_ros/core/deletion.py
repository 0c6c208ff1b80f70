"""Error deletion (Section II.D of the paper).

A zero-order-hold model of a plant with pole excess three or more, sampled fast, has a
zero outside the unit circle. The lifted matrix P then has one singular value near zero
per such zero, and asking for zero error at every sample demands an exponentially growing,
sign-alternating command. The paper's cure: keep updating the command at every step, but
ask for zero error only at every other sample. With the paper's convention the kept
samples are y(2), y(4), ..., y(p): the first adjusted sample y(1) is dropped, and every
other one thereafter (Eq. 29's remark).

Stacking convention (shared with ``lifting.LiftedModel``): vectors and rows are
time-major, row ``k*ny + i`` is output ``i`` at sample ``k+1`` (k = 0..p-1).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import lapack

__all__ = [
    "Deletion",
    "SampledZeroWarning",
    "reciprocal_condition",
    "check_sampled_zero",
]


class SampledZeroWarning(UserWarning):
    """P has a tiny singular value (a sampled zero outside the unit circle) and no deletion is used."""


@dataclass(frozen=True)
class Deletion:
    """Which samples of the tracked output enter the learning cost.

    Attributes:
        p: samples per trial.
        ny: tracked outputs per sample.
        sample_mask: (p,) bool, True where sample k+1 is kept (applies to every output), or
            None when ``row_mask`` was given directly.
        row_mask: (p*ny,) bool over the time-major stacked rows; True = kept.

    Build with ``Deletion.every_other(p, ny)`` (the paper's choice), ``Deletion.none(p, ny)``
    (keep everything), ``Deletion.from_pattern(pattern, p, ny)`` (a (p,) per-sample or a
    (p*ny,) per-row boolean pattern).
    """

    p: int
    ny: int
    row_mask: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        if int(self.p) != self.p or self.p < 1:
            raise ValueError(f"Deletion: p must be a positive integer, got {self.p!r}")
        if int(self.ny) != self.ny or self.ny < 1:
            raise ValueError(f"Deletion: ny must be a positive integer, got {self.ny!r}")
        mask = np.asarray(self.row_mask)
        if mask.dtype != bool:
            raise ValueError(f"Deletion: row_mask must be boolean, got dtype {mask.dtype}")
        if mask.shape != (self.p * self.ny,):
            raise ValueError(
                f"Deletion: row_mask has shape {mask.shape}, expected ({self.p * self.ny},) = (p*ny,)"
            )
        if not mask.any():
            raise ValueError("Deletion: the pattern keeps no sample at all")
        mask = mask.copy()
        mask.flags.writeable = False
        object.__setattr__(self, "row_mask", mask)

    # ---- constructors -------------------------------------------------------------
    @classmethod
    def every_other(cls, p: int, ny: int = 1) -> "Deletion":
        """Keep y(2), y(4), ..., i.e. sample index k (0-based, sample k+1) kept iff k is odd.

        Section II.D / remark after Eq. (29): the first adjusted step is deleted, and every
        other row thereafter. For even p the last sample y(p) is kept; p/2 samples remain.
        """
        samples = (np.arange(p) % 2) == 1
        if not samples.any():
            raise ValueError(f"Deletion.every_other: p={p} leaves no kept sample (need p >= 2)")
        return cls(p=p, ny=ny, row_mask=np.repeat(samples, ny))

    @classmethod
    def per_channel(cls, delete: "np.ndarray | list[bool] | tuple[bool, ...]", p: int) -> "Deletion":
        """Every other sample (as :meth:`every_other`) for the channels flagged in ``delete``, all
        samples for the others: per-joint deletion, where only some joints' loops have a sampled
        zero outside the unit circle (``lifting.unstable_zero_channels``). ny = len(delete)."""
        flags = np.asarray(delete, dtype=bool).reshape(-1)
        if flags.size < 1:
            raise ValueError("Deletion.per_channel: give one flag per output channel")
        odd = (np.arange(p) % 2) == 1
        if flags.any() and not odd.any():
            raise ValueError(f"Deletion.per_channel: p={p} leaves no kept sample of a deleted channel (need p >= 2)")
        mask = np.where(flags[None, :], odd[:, None], True)
        return cls(p=p, ny=flags.size, row_mask=mask.reshape(-1))

    @property
    def channel_mask(self) -> np.ndarray:
        """(p, ny) bool: True where output channel i is kept at sample k+1."""
        return self.row_mask.reshape(self.p, self.ny)

    @classmethod
    def none(cls, p: int, ny: int = 1) -> "Deletion":
        """Keep every sample (no deletion)."""
        return cls(p=p, ny=ny, row_mask=np.ones(p * ny, dtype=bool))

    @classmethod
    def from_pattern(cls, pattern: np.ndarray, p: int, ny: int = 1) -> "Deletion":
        """From a boolean pattern: (p,) per sample (all outputs alike), (p*ny,) per row, or (p, ny)
        per sample and channel (e.g. a kept-sample mask per joint)."""
        pat = np.asarray(pattern)
        if pat.dtype != bool:
            if pat.size and np.isin(pat, (0, 1)).all():
                pat = pat.astype(bool)
            else:
                raise ValueError("Deletion.from_pattern: pattern must be boolean (or 0/1)")
        if pat.shape == (p,):
            return cls(p=p, ny=ny, row_mask=np.repeat(pat, ny))
        if pat.shape == (p * ny,):
            return cls(p=p, ny=ny, row_mask=pat)
        if pat.shape == (p, ny):
            return cls(p=p, ny=ny, row_mask=pat.reshape(-1))
        raise ValueError(
            f"Deletion.from_pattern: pattern has shape {pat.shape}, expected ({p},), ({p * ny},) or ({p}, {ny})"
        )

    # ---- queries --------------------------------------------------------------------
    @property
    def n_kept(self) -> int:
        """Number of kept rows (p/2 * ny for every_other with even p)."""
        return int(self.row_mask.sum())

    @property
    def kept_rows(self) -> np.ndarray:
        """Indices of the kept rows, ascending, shape (n_kept,)."""
        return np.flatnonzero(self.row_mask)

    @property
    def is_identity(self) -> bool:
        """True when every row is kept."""
        return bool(self.row_mask.all())

    def apply(self, e: np.ndarray) -> np.ndarray:
        """e_D: the kept entries of a stacked (p*ny,) vector, shape (n_kept,)."""
        e = np.asarray(e, dtype=float)
        if e.shape != self.row_mask.shape:
            raise ValueError(
                f"Deletion.apply: vector has shape {e.shape}, expected {self.row_mask.shape} = (p*ny,)"
            )
        return e[self.row_mask]

    def rows(self, P: np.ndarray) -> np.ndarray:
        """P_D: the kept rows of a (p*ny, n) matrix, shape (n_kept, n)."""
        P = np.asarray(P, dtype=float)
        if P.ndim != 2 or P.shape[0] != self.row_mask.shape[0]:
            raise ValueError(
                f"Deletion.rows: matrix has shape {P.shape}, expected ({self.row_mask.shape[0]}, n)"
            )
        return P[self.row_mask, :]

    def expand(self, e_d: np.ndarray, fill: float = np.nan) -> np.ndarray:
        """Inverse of ``apply`` for display: a (p*ny,) vector with ``fill`` at deleted rows."""
        e_d = np.asarray(e_d, dtype=float)
        if e_d.shape != (self.n_kept,):
            raise ValueError(f"Deletion.expand: vector has shape {e_d.shape}, expected ({self.n_kept},)")
        out = np.full(self.row_mask.shape, fill, dtype=float)
        out[self.row_mask] = e_d
        return out

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Deletion):
            return NotImplemented
        return (self.p, self.ny) == (other.p, other.ny) and bool(np.array_equal(self.row_mask, other.row_mask))

    def __hash__(self) -> int:
        return hash((self.p, self.ny, self.row_mask.tobytes()))


def reciprocal_condition(P: np.ndarray, *, max_svd_size: int = 3000) -> float | None:
    """Estimate sigma_min(P) / sigma_max(P) of a lifted matrix.

    Uses the singular values (exact) when min(P.shape) <= ``max_svd_size``; otherwise, for a
    square lower-triangular P, LAPACK's O(n^2) triangular condition estimate (1-norm, within a
    small factor of the 2-norm value). Returns None when neither applies.
    """
    P = np.asarray(P, dtype=float)
    if P.ndim != 2 or P.size == 0:
        raise ValueError(f"reciprocal_condition: need a non-empty 2-D matrix, got shape {P.shape}")
    if min(P.shape) <= max_svd_size:
        sv = np.linalg.svd(P, compute_uv=False)
        return float(sv[-1] / sv[0]) if sv[0] > 0 else 0.0
    if P.shape[0] == P.shape[1] and not np.triu(P, 1).any():
        rcond, info = lapack.dtrcon(np.asfortranarray(P), norm="1", uplo="L", diag="N")
        return float(rcond) if info == 0 else None
    return None


def check_sampled_zero(
    P: np.ndarray, deletion: Deletion | None, *, rcond_warn: float = 1e-10, stacklevel: int = 2
) -> float | None:
    """Warn (SampledZeroWarning) if P is near-singular and no deletion is used (Section II.D).

    A zero of the sampled model outside the unit circle shows up as one tiny singular value
    of P (about |zero|^-p relative). Returns the reciprocal condition estimate of P (or None
    if it could not be estimated cheaply). No warning when a deletion pattern drops rows.
    """
    rc = reciprocal_condition(P)
    if rc is not None and rc < rcond_warn and (deletion is None or deletion.is_identity):
        warnings.warn(
            f"P has sigma_min/sigma_max ~ {rc:.1e} < {rcond_warn:.0e}: the sampled model very likely has "
            "a zero outside the unit circle; zero error at every sample needs an exponentially growing "
            "command. Use Deletion.every_other (Section II.D).",
            SampledZeroWarning,
            stacklevel=stacklevel,
        )
    return rc
