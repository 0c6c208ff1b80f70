"""Lifted (repetition-domain) models, Eqs. (2)-(5), (24), (27), (31), (36), (40).

One trial applies the reference samples r(0..p-1) (stacked time-major, r[k*m + l] is channel
l at sample k) to a :class:`~ilc_qp_ros.core.models.ClosedLoop` and records its outputs.
:func:`lift` turns the loop into::

    y = P r + y_free        (P: Toeplitz of Markov parameters, Eq. 5 / Eq. 24)
    z = Pz r + z_free       (the constrained signals; Eq. 27, 31, 40 or an actuator state)

with ``y_free`` / ``z_free`` the response to the reset state x(0) and to the repeating
disturbance (Eqs. 24, 36).

Sample alignment.  Every output channel has an *offset* o: its lifted rows are the samples
o, o+1, ..., o+p-1.  The coefficient of r(j) in sample s is the Markov parameter h_{s-j},
with h_0 = D and h_i = C A^(i-1) B (i >= 1), so the matrix is block lower-triangular Toeplitz
with h_o on the diagonal.  This is exact as long as h_0 .. h_{o-1} vanish.

* y: o = the relative degree d of r -> y.  Usually d = 1 (CB != 0): rows y(1..p), the
  one-step shift of Eq. (3).  If CB = 0 (e.g. a controller that loses a step, Dc = 0), d = 2:
  rows y(2..p+1) and CAB on the diagonal.  This is the shift of Section V.E (end): for a trial
  that applies r(0..N-1) and measures y(1..N), y(1) cannot be influenced and r(N-1) influences
  no measured sample; dropping both is ``lift(cl, p=N-1)``, which maps r(0..N-2) to y(2..N).
  Generally ``p = N - d + 1``; ``LiftedModel.y_offset`` records d.
* z: o = ``ClosedLoop.z_offsets[i]`` (1: z(1..p), strictly proper in r; 0: z(0..p-1),
  the signal has feedthrough from r, e.g. the plant input of Section IV).

Building P uses a strided view per channel pair (no (p, p, ...) index arrays), so the cost is
that of writing P itself; p = 10,000 SISO is one 800 MB float64 matrix.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from .models import ClosedLoop, LTVSystem, StateSpace

__all__ = [
    "LiftingError",
    "LiftedModel",
    "UnstableSampledZeroWarning",
    "markov_parameters",
    "toeplitz",
    "relative_degree",
    "lift",
    "sampled_zeros",
    "smallest_singular_value",
    "has_unstable_sampled_zero",
    "unstable_zero_channels",
    "warn_if_deletion_needed",
]

#: Markov parameters with max |entry| below this fraction of the largest one count as zero.
ZERO_RTOL = 1e-12


class LiftingError(ValueError):
    """Bad input to the lifting: horizon, initial state, disturbance or alignment."""


class UnstableSampledZeroWarning(UserWarning):
    """The sampled model has a zero outside the unit circle and error deletion is off (Section II.D)."""


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=float)
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class LiftedModel:
    """The lifted trial model ``y = P r + y_free``, ``z = Pz r + z_free``.

    Attributes:
        p: reference samples per trial, r(0..p-1).
        m: reference channels.
        ny, nz: tracked and constrained signals per sample.
        P: (p*ny, p*m); row k*ny + i is output i at sample k + y_offset (k + 1 normally), Eq. (5).
        Pz: (p*nz, p*m); row k*nz + i is constrained signal i at sample k + z_offsets[i].
        y_free: (p*ny,), z_free: (p*nz,): responses to x(0) and the repeating disturbance.
        z_names: names of the constrained signals.
        y_offset: relative degree d used for y (1 unless CB = 0).
        z_offsets: per constrained signal, 1 (rows z(1..p)) or 0 (rows z(0..p-1)).
        dt: sample period T (s).
        x0: (n,) closed-loop initial state used for the free responses.
    """

    p: int
    m: int
    ny: int
    nz: int
    P: np.ndarray = field(repr=False)
    Pz: np.ndarray = field(repr=False)
    y_free: np.ndarray = field(repr=False)
    z_free: np.ndarray = field(repr=False)
    z_names: tuple[str, ...] = ()
    y_offset: int = 1
    z_offsets: tuple[int, ...] = ()
    dt: float | None = None
    x0: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        p, m, ny, nz = self.p, self.m, self.ny, self.nz
        want = {"P": (p * ny, p * m), "Pz": (p * nz, p * m), "y_free": (p * ny,), "z_free": (p * nz,)}
        for name, shape in want.items():
            a = np.asarray(getattr(self, name), dtype=float)
            if a.shape != shape:
                raise LiftingError(f"LiftedModel.{name} has shape {a.shape}, expected {shape}")
            object.__setattr__(self, name, _frozen(a))
        if len(self.z_names) != nz:
            raise LiftingError(f"LiftedModel: {len(self.z_names)} z_names for nz={nz}")
        offs = tuple(self.z_offsets) if self.z_offsets else (1,) * nz
        if len(offs) != nz:
            raise LiftingError(f"LiftedModel: {len(offs)} z_offsets for nz={nz}")
        object.__setattr__(self, "z_offsets", offs)
        object.__setattr__(self, "z_names", tuple(self.z_names))
        if self.x0 is not None:
            object.__setattr__(self, "x0", _frozen(np.asarray(self.x0).reshape(-1)))

    def predict(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Model outputs for a stacked reference r (p*m,): (y (p*ny,), z (p*nz,))."""
        r = np.asarray(r, dtype=float).reshape(-1)
        if r.shape != (self.p * self.m,):
            raise LiftingError(f"predict: r has shape {r.shape}, expected ({self.p * self.m},)")
        return self.P @ r + self.y_free, self.Pz @ r + self.z_free

    def y_samples(self) -> np.ndarray:
        """Sample index of each block of rows of P: (p,) = y_offset .. y_offset + p - 1."""
        return np.arange(self.p) + self.y_offset

    def z_samples(self, name_or_index: str | int) -> np.ndarray:
        """Sample indices (p,) of the rows of constrained signal ``name_or_index``."""
        i = self._z_index(name_or_index)
        return np.arange(self.p) + self.z_offsets[i]

    def z_rows(self, name_or_index: str | int) -> np.ndarray:
        """Row indices (p,) of Pz / z_free belonging to one constrained signal."""
        i = self._z_index(name_or_index)
        return np.arange(self.p) * self.nz + i

    def _z_index(self, key: str | int) -> int:
        if isinstance(key, str):
            if key not in self.z_names:
                raise LiftingError(f"no constrained signal {key!r}; have {self.z_names}")
            return self.z_names.index(key)
        if not 0 <= int(key) < self.nz:
            raise LiftingError(f"constrained signal index {key} out of range 0..{self.nz - 1}")
        return int(key)


# ----------------------------------------------------------------------------- Markov / Toeplitz


def markov_parameters(sys: StateSpace, count: int, start: int = 0) -> np.ndarray:
    """Markov parameters h_start .. h_{start+count-1}, shape (count, q, m).

    h_0 = D, h_i = C A^(i-1) B for i >= 1 (the entries of Eq. 5: CB, CAB, ...).
    """
    if not isinstance(sys, StateSpace):
        raise LiftingError(f"markov_parameters: expected a StateSpace, got {type(sys).__name__}")
    count, start = int(count), int(start)
    if count < 0 or start < 0:
        raise LiftingError(f"markov_parameters: count={count} and start={start} must be >= 0")
    q, m, n = sys.n_outputs, sys.n_inputs, sys.n_states
    out = np.zeros((count, q, m))
    if count == 0:
        return out
    i0 = 0
    if start == 0:
        out[0] = sys.D
        i0 = 1
    first = max(start, 1)  # first index >= 1 to compute
    last = start + count - 1
    if last < first or n == 0:
        return out
    X = np.linalg.matrix_power(sys.A, first - 1) @ sys.B  # A^(first-1) B
    nseq = last - first + 1
    seq = np.empty((nseq, n, m))
    seq[0] = X
    for j in range(1, nseq):
        seq[j] = sys.A @ seq[j - 1]
    out[i0:] = np.einsum("qn,jnm->jqm", sys.C, seq, optimize=True)
    return out


def toeplitz(markov: np.ndarray) -> np.ndarray:
    """Block lower-triangular Toeplitz matrix of Eq. (5), time-major.

    Args:
        markov: (p, q, m); markov[0] goes on the block diagonal, markov[i] on the i-th block
            sub-diagonal (for Eq. 5 pass h_1 .. h_p = CB, CAB, ..., CA^(p-1)B).
    Returns:
        (p*q, p*m) with block (k, j) = markov[k - j] for k >= j, else 0.
    """
    H = np.asarray(markov, dtype=float)
    if H.ndim != 3:
        raise LiftingError(f"toeplitz: markov must have shape (p, q, m), got {H.shape}")
    p, q, m = H.shape
    out = np.empty((p, q, p, m))
    _toeplitz_into(out, H)
    return out.reshape(p * q, p * m)


def _toeplitz_into(out: np.ndarray, H: np.ndarray) -> None:
    """Write the block Toeplitz matrix of H (p, q, m) into ``out`` viewed as (p, q, p, m).

    Per channel pair, a strided (p, p) window view of [0 ... 0, h] is copied once: no index
    arrays and no temporary of the matrix's size.
    """
    p, q, m = H.shape
    if p == 0:
        return
    zeros = np.zeros(p - 1)
    for i in range(q):
        for l in range(m):
            v = np.concatenate([zeros, H[:, i, l]])
            # W[k, t] = v[k + t]; block (k, j) needs v[p-1 + k - j] = W[k, p-1-j]
            W = np.lib.stride_tricks.sliding_window_view(v, p)
            out[:, i, :, l] = W[:, ::-1]


def _zero_mask(sys: StateSpace, h: np.ndarray, rtol: float) -> np.ndarray:
    """(count,) bool: h_j counts as zero, i.e. max |h_j| <= rtol ||C|| ||A^(j-1) B|| (j >= 1).

    The bound is the size the product could have, so roundoff in a structurally zero
    C A^(j-1) B is recognised whatever the growth of A^j; for h_0 = D the bound is ||C|| ||B||.
    """
    count = h.shape[0]
    cn = np.linalg.norm(sys.C)
    bounds = np.empty(count)
    bounds[0] = cn * np.linalg.norm(sys.B)
    X = sys.B
    for j in range(1, count):
        bounds[j] = cn * np.linalg.norm(X)
        X = sys.A @ X
    return np.max(np.abs(h.reshape(count, -1)), axis=1) <= rtol * bounds


def relative_degree(sys: StateSpace, *, rtol: float = ZERO_RTOL) -> int:
    """Smallest d with h_d != 0 (h_0 = D, h_i = C A^(i-1) B); 1 means D = 0 and CB != 0.

    h_j counts as zero when max |h_j| <= rtol ||C|| ||A^(j-1) B|| (roundoff level); structurally
    zero blocks (e.g. a controller with Dc = 0) are exactly zero.  Raises LiftingError if the
    input has no effect on the output (h_0 .. h_{n} all zero, hence all).
    """
    n = sys.n_states
    h = markov_parameters(sys, n + 2)
    nonzero = np.flatnonzero(~_zero_mask(sys, h, rtol))
    if nonzero.size == 0:
        raise LiftingError("relative_degree: the input has no effect on the output "
                           "(all Markov parameters are zero)")
    return int(nonzero[0])


# ----------------------------------------------------------------------------- lift


def lift(cl: ClosedLoop, p: int, x0: np.ndarray | None = None, *,
         disturbance: np.ndarray | None = None, relative_degree: int | None = None) -> LiftedModel:
    """Lift a closed loop over one trial of p reference samples.

    Args:
        cl: the closed loop (inputs [r; disturbances], outputs [y; z]).
        p: reference samples per trial (r(0..p-1)), >= 1.
        x0: (n,) closed-loop state at k = 0 (zeros if None); with ``cl.r0_to_x0`` the state is
            x0 + r0_to_x0 @ r(0), folded into the first columns of P and Pz.
        disturbance: (N, n_disturbances) repeating disturbance samples 0..N-1 with
            N >= p + max offset (p + 1 normally: v(0..p) of Eq. 24).  Zeros if None.
        relative_degree: the y offset d to use; default detected (see module docstring).
    Returns:
        LiftedModel with P = Toeplitz(h_d .. h_{d+p-1}) of r -> y (Eq. 5/24), Pz the same for
        r -> z with each signal's offset (Eqs. 27, 31, 40), and the free responses
        (Eqs. 24, 36) computed by stepping the loop with r = 0.
    """
    if not isinstance(cl, ClosedLoop):
        raise LiftingError(f"lift: expected a ClosedLoop, got {type(cl).__name__}")
    if isinstance(p, bool) or int(p) != p or p < 1:
        raise LiftingError(f"lift: p must be a positive integer, got {p!r}")
    p = int(p)
    s = cl.system
    n, m, ny, nz, nd = s.n_states, cl.m, cl.ny, cl.nz, cl.n_disturbances
    if x0 is None:
        x0v = np.zeros(n)
    else:
        x0v = np.asarray(x0, dtype=float).reshape(-1)
        if x0v.shape != (n,):
            raise LiftingError(f"lift: x0 has shape {np.shape(x0)}, expected ({n},) "
                               f"(closed-loop states {cl.state_names or n})")
        if not np.all(np.isfinite(x0v)):
            raise LiftingError("lift: x0 contains NaN or inf")

    sr = cl.y_system
    if relative_degree is None:
        d = _relative_degree_of(sr)
    else:
        d = int(relative_degree)
        if d < 0:
            raise LiftingError(f"lift: relative_degree must be >= 0, got {relative_degree}")
    z_offs = tuple(cl.z_offsets)
    o_max = max((d,) + z_offs)

    # Markov parameters of r -> [y; z], h_0 .. h_{p + o_max - 1}
    h = markov_parameters(s.select(inputs=list(range(m))), p + o_max)
    hy, hz = h[:, :ny, :], h[:, ny:, :]
    if d > 0:
        nz_mask = ~_zero_mask(sr, hy[:d], ZERO_RTOL)
        if nz_mask.any():
            raise LiftingError(f"lift: relative_degree={d} but the Markov parameter h_{int(np.argmax(nz_mask))} "
                               "of r -> y is not zero; the shifted lifting would drop its effect")
    P = np.empty((p * ny, p * m))
    _toeplitz_into(P.reshape(p, ny, p, m), hy[d:d + p])
    Pz = np.empty((p * nz, p * m))
    if nz:
        Pz4 = Pz.reshape(p, nz, p, m)
        for i, o in enumerate(z_offs):
            if o == 1 and np.any(hz[0, i] != 0.0):
                raise LiftingError(f"lift: z channel {cl.z_names[i]!r} has feedthrough but offset 1")
            _toeplitz_into(Pz4[:, i:i + 1, :, :], hz[o:o + p, i:i + 1, :])

    # free responses: step the loop with r = 0 and the disturbance
    N = p + o_max
    w = np.zeros((N, m + nd))
    if disturbance is not None:
        if nd == 0:
            raise LiftingError("lift: a disturbance was given but the loop has no disturbance input")
        v = np.asarray(disturbance, dtype=float)
        if v.ndim == 1 and nd == 1:
            v = v.reshape(-1, 1)
        if v.ndim != 2 or v.shape[1] != nd or v.shape[0] < N:
            raise LiftingError(f"lift: disturbance has shape {v.shape}, expected (N >= {N}, {nd}) "
                               f"(samples 0..{N - 1})")
        w[:, m:] = v[:N]
    yall, _ = s.simulate(w, x0v)
    y_free = yall[d:d + p, :ny].reshape(-1)
    z_free = np.zeros(p * nz)
    if nz:
        zf = z_free.reshape(p, nz)
        for i, o in enumerate(z_offs):
            zf[:, i] = yall[o:o + p, ny + i]

    if cl.r0_to_x0 is not None:
        # x(0) = x0 + G r(0): the free response of G[:, l] adds to the column of r(0), channel l
        zero_in = np.zeros((N, m + nd))
        P4 = P.reshape(p, ny, p, m)
        Pz4 = Pz.reshape(p, nz, p, m)
        for l in range(m):
            g = cl.r0_to_x0[:, l]
            if not np.any(g):
                continue
            yg, _ = s.simulate(zero_in, g)
            P4[:, :, 0, l] += yg[d:d + p, :ny]
            for i, o in enumerate(z_offs):
                Pz4[:, i, 0, l] += yg[o:o + p, ny + i]

    return LiftedModel(p=p, m=m, ny=ny, nz=nz, P=P, Pz=Pz, y_free=y_free, z_free=z_free,
                       z_names=cl.z_names, y_offset=d, z_offsets=z_offs, dt=cl.dt, x0=x0v)


def _relative_degree_of(sr: StateSpace) -> int:
    try:
        return relative_degree(sr)
    except LiftingError as exc:
        raise LiftingError(f"lift: {exc}") from None


# ----------------------------------------------------------------------------- sampled zeros (Section II.D)


def sampled_zeros(model: StateSpace | ClosedLoop) -> np.ndarray:
    """Transmission (invariant) zeros of a square discrete system, sorted by decreasing modulus.

    For a ClosedLoop, the zeros of r -> y.  Computed as the finite generalised eigenvalues of
    the Rosenbrock pencil ([[A, B], [C, D]], [[I, 0], [0, 0]]).  Section II.D: a ZOH-sampled
    model of pole excess >= 3 gets a zero outside the unit circle at fast sampling (the
    reference scenario's w -> q has one near -3.31).
    """
    sys = model.y_system if isinstance(model, ClosedLoop) else model
    if not isinstance(sys, StateSpace):
        raise LiftingError(f"sampled_zeros: expected a StateSpace or ClosedLoop, got {type(model).__name__}")
    if sys.n_inputs != sys.n_outputs:
        raise LiftingError(f"sampled_zeros: needs a square system, got {sys.n_outputs} outputs x "
                           f"{sys.n_inputs} inputs (use smallest_singular_value on P instead)")
    n = sys.n_states
    if n == 0:
        return np.zeros(0, dtype=complex)
    M = np.block([[sys.A, sys.B], [sys.C, sys.D]])
    Nm = np.zeros_like(M)
    Nm[:n, :n] = np.eye(n)
    (alpha, beta) = scipy.linalg.eig(M, Nm, right=False, homogeneous_eigvals=True)
    big = np.maximum(np.abs(alpha), np.abs(beta))
    finite = np.abs(beta) > 1e-10 * np.where(big > 0, big, 1.0)
    z = alpha[finite] / beta[finite]
    return z[np.argsort(-np.abs(z), kind="stable")]


def smallest_singular_value(P: np.ndarray) -> float:
    """sigma_min of a lifted matrix (exact SVD, O(p^3)); for wide P_D the smallest of min(shape)."""
    P = np.asarray(P, dtype=float)
    if P.ndim != 2 or P.size == 0:
        raise LiftingError(f"smallest_singular_value: need a non-empty 2-D matrix, got shape {P.shape}")
    return float(scipy.linalg.svdvals(P)[-1])


def has_unstable_sampled_zero(model: StateSpace | ClosedLoop, *, tol: float = 1e-6) -> bool:
    """True if r -> y has a zero with modulus > 1 + tol (the inverse problem is unstable, Section II.D)."""
    z = sampled_zeros(model)
    return bool(np.any(np.abs(z) > 1.0 + tol))


def unstable_zero_channels(model: StateSpace | ClosedLoop | LTVSystem, *, samples: int = 5,
                           tol: float = 1e-6) -> tuple[bool, ...]:
    """Per output channel i: does the loop r_i -> y_i have a sampled zero outside the unit circle?

    The per-joint form of Section II.D: a joint whose own loop (its input to its output, the
    other inputs at zero) has such a zero needs error deletion on that joint
    (``deletion.Deletion.per_channel``).  Needs as many reference channels as outputs.  For
    an LTVSystem the frozen-time loops (A[k], B[k], C[k], D[k]) at ``samples`` instants spread
    over the steps are checked and a channel counts if any of them has such a zero (a
    time-varying system has no transfer function; along a smooth trajectory the frozen-time
    zeros move little).
    """
    if isinstance(model, LTVSystem):
        steps = np.unique(np.linspace(0, model.N - 1, max(1, int(samples))).round().astype(int))
        systems = [model.frozen(int(k)).select(outputs=list(range(model.ny))) for k in steps]
    else:
        systems = [model.y_system if isinstance(model, ClosedLoop) else model]
    m, ny = systems[0].n_inputs, systems[0].n_outputs
    if m != ny:
        raise LiftingError(f"unstable_zero_channels: needs one reference per output, got {m} inputs and {ny} outputs")
    return tuple(any(has_unstable_sampled_zero(s.select(inputs=[i], outputs=[i]), tol=tol) for s in systems)
                 for i in range(ny))


def warn_if_deletion_needed(model: StateSpace | ClosedLoop, deletion_enabled: bool, *,
                            stacklevel: int = 2) -> bool:
    """Warn (UnstableSampledZeroWarning) when r -> y has a zero outside the unit circle and no deletion.

    Returns True if such a zero exists.  With a zero at z0, |z0| > 1, P has a singular value of
    order |z0|^-p, and zero error at every sample needs a command growing like |z0|^k; the
    paper's remedy is to ask for zero error at every other sample only (Section II.D).
    """
    z = sampled_zeros(model)
    bad = z[np.abs(z) > 1.0 + 1e-6]
    if bad.size and not deletion_enabled:
        warnings.warn(
            f"the sampled model has zero(s) outside the unit circle at {np.round(bad, 4).tolist()}; "
            "zero error at every sample needs an exponentially growing, sign-alternating command. "
            "Enable error deletion (keep every other sample, Section II.D).",
            UnstableSampledZeroWarning, stacklevel=stacklevel)
    return bool(bad.size)
