"""Identification of the lifted trial maps from the ILC's own trials (Eqs. 4-6, 24-27, 31, 40).

The laws consume one trial's lifted model (``lifting.LiftedModel``)::

    y = P r + y_free,      z = Pz r + z_free

For a causal linear time-invariant loop reset to the same state before every trial, P and
Pz are block lower-triangular Toeplitz matrices of Markov parameters (Eq. 5; Eqs. 27, 31,
40 for the command -> actuator map), so p Markov parameters per channel pair determine
them.  One exception is kept in the structure: a controller whose reset state depends on
the first reference sample (the PD/PID reset e(-1) = e(0), ``ClosedLoop.r0_to_x0``) alters
the column of r(0) only.  Each tracked or constrained signal o (a *channel*) is therefore
modelled, over its p lifted rows, as::

    d_o = sum_l [ T_L(r_l) h_ol + r_l(0) E_L c_ol ] + f_o + v,       v ~ N(0, sigma_o^2 I)

with h_ol the first L Markov parameters of input l -> channel o (h_ol[0] on the diagonal),
c_ol the first L rows of the extra column-0 response, f_o the free response (the response
to x(0) and the repeating disturbance of Eqs. 24, 36, and, for a plant that is not linear,
the offset of its linearisation along the trials), T_L(x) the (p, L) Toeplitz of x and
E_L the first L columns of the identity.  L = p keeps every Markov parameter; a shorter L
assumes the impulse responses have decayed within L samples.

Estimator: regularised (Bayesian) least squares on these parameters, the kernel-based
identification of FIR models (Pillonetto, Chen, Ljung): the prior of h_ol and c_ol is the
"tuned/correlated" (TC) kernel K(i, j) = beta lambda^max(i, j) (a decaying, smooth impulse
response) around a prior mean, the nominal model's maps when there is one and zero when
there is none; f_o has a weak prior around the nominal free response (or the measured
reset value).  beta, lambda and sigma_o are fitted by maximising the marginal likelihood
of the identification trials (empirical Bayes) on the trial contrasts, in which the free
response cancels; this is Eq. (6) -- the change of the output between two trials is P times
the change of the reference -- used as the identification equation.  Why this estimator
rather than an ARX or a subspace state-space fit, with the measurements behind the choice:
``bench/identification.py`` and the README.

Recursion and forgetting: the posterior is kept in square-root information form (one
upper-triangular R per channel with R'R the information matrix, by Householder QR:
noise-free data would make a covariance-form Kalman filter lose positive definiteness).
Each learning trial is one more measurement.  The forgetting rule is a random walk of the
parameters from trial to trial, applied only when a change detector finds that trial j
disagrees with the posterior (in some channel, its innovation whitened by the predictive
covariance Phi Sigma Phi' + sigma^2 I beyond the ``CHANGE_QUANTILE`` quantile of chi-square),
or when some channel's fitted noise level exceeds ``LINEAR_SIGMA`` of its scale (a
nonlinearity taken as noise widens the test until it sees nothing); a linear plant's estimate
then sharpens with every trial.  Its step grows with how far the trial moved the operating
point: before trial j's data enter, the covariance grows by

    Q_j = map_drift (c_j / margin)^2 * (prior covariance of h, c)  (+)  (free_drift d_oj)^2 I  (of f_o)

with d_oj = max |P_o (r_j - r_{j-1})| the change the model predicted for channel o and c_j
that of the torque, relative to the torque margin: the Markov parameters may move by
sqrt(map_drift) of their prior spread for a change as large as the margin, the free
response by free_drift times the predicted change.  This is the Kalman-filter form of
forgetting (bounded covariance, no wind-up; unlike exponential forgetting of the data it
does not pull the directions learning no longer excites back to the prior mean), and tying
it to the change is what a plant that is not linear needs: its linearisation (mostly the
free response: gravity, friction) moves with the trajectory, by a lot in the first
learning trials and not at all once the steps vanish, where the old data then average
the noise instead of being forgotten.

MIMO: shapes follow ``LiftedModel`` (time-major stacks, m reference channels, ny tracked
and nz constrained signals); every channel has its own posterior over (2 m L + p)
parameters and its own hyperparameters, with one (beta, lambda) shared by its m input
blocks (inputs in different units would need one beta per block).  The realisation for
the sampled zeros is the block Ho-Kalman (ERA) one, and the zeros are the transmission
zeros of the square r -> y map (``lifting.sampled_zeros``).

Nothing here imports ROS.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence, TypeVar

import numpy as np
import scipy.linalg as sla
import scipy.optimize
import scipy.special
from threadpoolctl import ThreadpoolController

from .lifting import LiftedModel, sampled_zeros, toeplitz
from .models import StateSpace, all_pole_filter

__all__ = [
    "ChannelPosterior",
    "Hyperparameters",
    "IdentificationError",
    "LiftedIdentifier",
    "MapStructure",
    "Realization",
    "TrialData",
    "clamped_rows",
    "fit_hyperparameters",
    "lifted_from_markov",
    "markov_of",
    "probe_shapes",
    "realize",
    "rows_before_first",
    "one_blas_thread",
    "tc_kernel",
]

#: Grid of TC-kernel decay rates lambda searched by the marginal likelihood.
LAMBDA_GRID = (0.3, 0.5, 0.6, 0.7, 0.75, 0.8, 0.85, 0.88, 0.9, 0.92, 0.94, 0.95, 0.96, 0.97, 0.98, 0.985,
               0.99, 0.995)
#: Smallest noise level, relative to the channel's data scale (the data of a noise-free
#: simulation are exact to about 1e-13; the floor keeps the information matrix finite).
SIGMA_FLOOR = 1e-9
#: The change detector of the forgetting rule: a trial whose innovation (whitened by the posterior's predictive
#: covariance) exceeds this quantile of chi-square moves the parameters (random-walk drift); otherwise none.
CHANGE_QUANTILE = 0.999
#: A channel whose fitted noise level exceeds this fraction of its data scale is not fitted by a linear loop to
#: the detector's precision (a nonlinearity such as Coulomb friction taken as noise, or a noisy sensor): the
#: change detector, whose test that noise level widens, is then not used, and every refinement drifts.
LINEAR_SIGMA = 1e-3
#: Rows per contrast used by the marginal likelihood (evenly spread): its cost is cubic in the rows.
ML_ROWS = 240


_F = TypeVar("_F", bound=Callable[..., Any])


@functools.cache
def _blas() -> ThreadpoolController:
    return ThreadpoolController()


def chi2_quantile(q: float, dof: int) -> float:
    """The ``q`` quantile of chi-square with ``dof`` degrees of freedom: scipy.stats.chi2.ppf(q, dof)
    as scipy.special.chdtri(dof, 1 - q) (the tests compare the two), without importing scipy.stats
    (about 22 MB per process)."""
    return float(scipy.special.chdtri(dof, 1.0 - q))


def one_blas_thread(fn: _F) -> _F:
    """Run ``fn`` with BLAS/LAPACK on one thread: the matrices here are a few hundred rows, where
    OpenBLAS's threads only add overhead, and on a loaded 2-core machine they made a 400 x 301
    QR 15x slower (0.23 s against 0.014 s on one thread, measured)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with _blas().limit(limits=1, user_api="blas"):
            return fn(*args, **kwargs)

    return wrapper  # type: ignore[return-value]


class IdentificationError(ValueError):
    """Identification data or settings are unusable (shapes, too few trials, non-finite values)."""


# ----------------------------------------------------------------------------- data


@dataclass(frozen=True, eq=False)
class TrialData:
    """One trial as the identifier uses it (time-major stacks, as ``LiftedModel``).

    Attributes:
        r: (p*m,) the reference that ran.
        y: (p*ny,) the tracked output at its lifted rows (samples y_offset .. y_offset + p - 1).
        z: (p*nz,) the measured constrained signal (the applied torque) at its lifted rows.
        valid: (p,) bool, rows (samples) the linear model describes: those before the
            first sample the actuator clamped (causality: a clamp alters that sample and
            every later one, never an earlier one).
        clamped: (p,) bool, the rows whose own sample was clamped (there the measured torque
            is at the limit: the unclamped one is at least as far out).
    """

    r: np.ndarray
    y: np.ndarray
    z: np.ndarray
    valid: np.ndarray
    clamped: np.ndarray | None = None

    @property
    def n_valid(self) -> int:
        return int(np.count_nonzero(self.valid))


def clamped_rows(p: int, offset: int, saturated: np.ndarray | None, applied: np.ndarray,
                 limits: tuple[float, float] | None, *, at_limit_rtol: float = 1e-6) -> np.ndarray:
    """(p,) bool: the lifted rows whose sample the actuator clamped.

    ``saturated``: the record's flags at samples 0..p ((p+1,) or (p+1, n)), or None when the
    record has none (a robot's): then a sample whose applied torque ``applied`` ((p+1, n))
    is within ``at_limit_rtol`` of a limit magnitude of ``limits`` (or beyond) counts as
    clamped. The lifted row of sample k is k - offset. A clamp changes its sample and every
    later one (causality), so the rows the linear model describes are those before the
    first clamped one (``TrialData.valid``).
    """
    a = np.asarray(applied, dtype=float).reshape(p + 1, -1)
    flags: np.ndarray
    if saturated is not None:
        flags = np.any(np.asarray(saturated, dtype=bool).reshape(p + 1, -1), axis=1)
    elif limits is not None:
        lo, hi = limits
        tol = at_limit_rtol * max(abs(lo), abs(hi), 1.0)
        flags = np.any((a >= hi - tol) | (a <= lo + tol), axis=1)
    else:
        flags = np.zeros(p + 1, dtype=bool)
    rows = np.zeros(p, dtype=bool)
    k = np.arange(p) + int(offset)
    inside = k <= p
    rows[inside] = flags[k[inside]]
    if offset > 0:  # a clamp in an interval before the first lifted row still changes every row
        rows[0] |= bool(flags[:offset].any())
    return rows


def rows_before_first(clamped: np.ndarray) -> np.ndarray:
    """(p,) bool: the rows before the first clamped one (what the linear model describes)."""
    valid = np.ones(clamped.shape, dtype=bool)
    hit = np.flatnonzero(clamped)
    if hit.size:
        valid[int(hit[0]):] = False
    return valid


# ----------------------------------------------------------------------------- structure


def tc_kernel(n: int, beta: float, lam: float) -> np.ndarray:
    """The TC kernel K(i, j) = beta lam^max(i, j), i, j = 0..n-1 (the prior covariance of a decaying response)."""
    i = np.arange(n)
    return beta * lam ** np.maximum.outer(i, i)


def _tc_factors(n: int, beta: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """(R, U): R upper bidiagonal with R'R = K^-1 and U upper triangular with U U' = K, K the TC kernel.

    K(i, j) = beta lam^max(i, j) is the covariance of the backward random walk
    x_i = x_{i+1} + w_i with Var w_i = beta lam^i (1 - lam) and Var x_{n-1} = beta lam^(n-1),
    so both factors are explicit (no Cholesky of a matrix whose eigenvalues span lam^n).
    """
    i = np.arange(n)
    var = beta * lam**i * (1.0 - lam)
    var[-1] = beta * lam ** (n - 1)
    sd = np.sqrt(var)
    R = np.diag(1.0 / sd)
    R[i[:-1], i[:-1] + 1] = -1.0 / sd[:-1]
    U = np.triu(np.ones((n, n))) * sd[None, :]
    return R, U


@dataclass(frozen=True)
class MapStructure:
    """The parameter layout of one channel: [h_1..h_m (L each), c_1..c_m (L each), f (p)].

    Attributes:
        p: lifted rows (reference samples) per trial. m: reference channels.
        L: Markov parameters (and column-0 rows) estimated per input, 1 <= L <= p.
    """

    p: int
    m: int
    L: int

    def __post_init__(self) -> None:
        if self.p < 2 or self.m < 1 or not 1 <= self.L <= self.p:
            raise IdentificationError(f"MapStructure: need p >= 2, m >= 1, 1 <= L <= p; got p={self.p}, "
                                      f"m={self.m}, L={self.L}")

    @property
    def n_map(self) -> int:
        """Parameters of the maps (h and c) per channel: 2 m L."""
        return 2 * self.m * self.L

    @property
    def n(self) -> int:
        """Parameters per channel: 2 m L + p."""
        return self.n_map + self.p

    def regressor(self, r: np.ndarray) -> np.ndarray:
        """Phi(r), (p, n): d_o = Phi(r) theta_o (module docstring)."""
        p, m, L = self.p, self.m, self.L
        rr = np.asarray(r, dtype=float).reshape(p, m)
        Phi = np.zeros((p, self.n))
        for l in range(m):
            Phi[:, l * L:(l + 1) * L] = sla.toeplitz(rr[:, l], np.zeros(L))
            Phi[np.arange(L), m * L + l * L + np.arange(L)] = rr[0, l]
        Phi[:, self.n_map:] = np.eye(p)
        return Phi

    def split(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(h (m, L), c (m, L), f (p,)) of one channel's parameter vector."""
        m, L = self.m, self.L
        t = np.asarray(theta, dtype=float)
        return t[:m * L].reshape(m, L), t[m * L:2 * m * L].reshape(m, L), t[2 * m * L:]

    def join(self, h: np.ndarray, c: np.ndarray, f: np.ndarray) -> np.ndarray:
        return np.concatenate([np.asarray(h, float).reshape(-1), np.asarray(c, float).reshape(-1),
                               np.asarray(f, float).reshape(-1)])


def markov_of(P: np.ndarray, p: int, q: int, m: int, L: int) -> tuple[np.ndarray, np.ndarray]:
    """(h (q, m, L), c (q, m, L)) of a lifted (p*q, p*m) map in the structure of ``MapStructure``.

    h from the column of r(1) (rows 1..L: h[0..L-1], the last one 0 when L = p, where only
    h + c of column 0 is defined), c = column 0 - h.  Exact for a Toeplitz map with a
    different column 0 whose responses vanish after L samples.
    """
    P4 = np.asarray(P, dtype=float).reshape(p, q, p, m)
    h = np.zeros((q, m, L))
    c = np.zeros((q, m, L))
    n1 = min(L, p - 1)
    for i in range(q):
        for l in range(m):
            h[i, l, :n1] = P4[1:1 + n1, i, 1, l]
            c[i, l] = P4[:L, i, 0, l] - h[i, l]
    return h, c


def lifted_from_markov(h: np.ndarray, c: np.ndarray, p: int) -> np.ndarray:
    """The (p*q, p*m) lifted map of Markov parameters h (q, m, L) and column-0 rows c (q, m, L)."""
    q, m, L = h.shape
    H = np.zeros((p, q, m))
    H[:L] = np.moveaxis(h, 2, 0)
    P = toeplitz(H)
    P4 = P.reshape(p, q, p, m)
    P4[:L, :, 0, :] += np.moveaxis(c, 2, 0)
    return P


# ----------------------------------------------------------------------------- posterior (square-root information)


@dataclass
class Hyperparameters:
    """Kernel scale beta, decay lambda and noise level sigma of one channel (units of the channel)."""

    beta: float
    lam: float
    sigma: float
    log_ml: float = math.nan


class ChannelPosterior:
    """Gaussian posterior of one channel's parameters in square-root information form.

    R (n, n) upper triangular, R'R = the information matrix, R theta_mean = zeta.

    Args:
        structure: the layout. mean: (n,) prior mean. hyper: the channel's hyperparameters.
        free_sd: prior standard deviation of each free-response row.
    """

    def __init__(self, structure: MapStructure, mean: np.ndarray, hyper: Hyperparameters, free_sd: float) -> None:
        s = structure
        self.structure = s
        self.hyper = hyper
        self.free_sd = float(free_sd)
        Rk, Uk = _tc_factors(s.L, hyper.beta, hyper.lam)
        blocks_R = [Rk] * (2 * s.m) + [np.eye(s.p) / self.free_sd]
        blocks_U = [Uk] * (2 * s.m) + [np.eye(s.p) * self.free_sd]
        self.R = sla.block_diag(*blocks_R)
        self.zeta = self.R @ np.asarray(mean, dtype=float)
        #: a square root of the prior covariance (U U' = prior covariance), for the drift
        self.prior_sqrt = sla.block_diag(*blocks_U)

    def mean(self) -> np.ndarray:
        return sla.solve_triangular(self.R, self.zeta, check_finite=False)

    def measure(self, Phi: np.ndarray, d: np.ndarray) -> None:
        """Add the rows d = Phi theta + v, v ~ N(0, sigma^2 I) (one Householder QR)."""
        if Phi.shape[0] == 0:
            return
        n = self.structure.n
        sig = self.hyper.sigma
        A = np.vstack([np.column_stack([self.R, self.zeta]), np.column_stack([Phi / sig, d / sig])])
        Rn = sla.qr(A, mode="r", check_finite=False)[0]
        self.R, self.zeta = Rn[:n, :n], Rn[:n, n]

    def drift(self, map_var: float, free_sd: float) -> None:
        """The random walk between trials, covariance += Q (module docstring), in square-root form.

        Q = map_var * (prior covariance of h, c) (+) free_sd^2 I (free response, units of the channel).
        With w ~ N(0, I) and theta+ = theta + Lq w, the joint information of (w, theta+) is
        [[I, 0], [-R Lq, R]] with right-hand side [0, zeta]; one QR leaves the marginal of theta+.
        """
        if map_var <= 0 and free_sd <= 0:
            return
        s = self.structure
        n = s.n
        scale = np.concatenate([np.full(s.n_map, math.sqrt(max(map_var, 0.0))),
                                np.full(s.p, max(free_sd, 0.0) / self.free_sd)])
        Lq = self.prior_sqrt * scale[:, None]
        keep = scale > 0
        Lq = Lq[:, keep] if not keep.all() else Lq
        k = Lq.shape[1]
        top = np.hstack([np.eye(k), np.zeros((k, n)), np.zeros((k, 1))])
        bottom = np.hstack([-self.R @ Lq, self.R, self.zeta[:, None]])
        Rn = sla.qr(np.vstack([top, bottom]), mode="r", check_finite=False)[0]
        self.R, self.zeta = Rn[k:k + n, k:k + n], Rn[k:k + n, k + n]

    def consistent(self, Phi: np.ndarray, d: np.ndarray) -> bool:
        """Whether rows d agree with the posterior's prediction: the innovation d - Phi theta_mean,
        whitened by its covariance S = Phi Sigma Phi' + sigma^2 I, has a squared norm within the
        CHANGE_QUANTILE quantile of chi-square with as many degrees of freedom as rows."""
        if Phi.shape[0] == 0:
            return True
        innov = d - Phi @ self.mean()
        X = sla.solve_triangular(self.R, Phi.T, trans="T", check_finite=False)
        S = X.T @ X + self.hyper.sigma**2 * np.eye(Phi.shape[0])
        try:
            c = sla.cho_factor(S, check_finite=False)
        except np.linalg.LinAlgError:
            return False
        stat = float(innov @ sla.cho_solve(c, innov, check_finite=False))
        return bool(np.isfinite(stat) and stat <= chi2_quantile(CHANGE_QUANTILE, Phi.shape[0]))

    def predictive_sd(self, Phi: np.ndarray) -> np.ndarray:
        """Standard deviation of Phi theta under the posterior, per row (parameter uncertainty only)."""
        X = sla.solve_triangular(self.R, Phi.T, trans="T", check_finite=False)  # R^-T Phi'
        return np.sqrt(np.sum(X**2, axis=0))


# ----------------------------------------------------------------------------- hyperparameters


def _contrasts(n: int) -> np.ndarray:
    """(n-1, n): an orthonormal basis of the vectors orthogonal to ones (trial contrasts)."""
    Q, _ = np.linalg.qr(np.hstack([np.ones((n, 1)), np.eye(n)[:, :n - 1]]))
    return Q[:, 1:].T


def fit_hyperparameters(structure: MapStructure, trials: Sequence[TrialData], channel_data: Sequence[np.ndarray],
                        mean: np.ndarray, scale: float) -> Hyperparameters:
    """beta, lambda, sigma of one channel by maximum marginal likelihood on the trial contrasts.

    Contrasts sum_t C_it d_t of the trials (C orthonormal, orthogonal to ones) remove the
    common free response f, leaving C d = (C Phi)_maps theta_maps + v' with v' ~ N(0,
    sigma^2 I) (Eq. 6).  For each lambda of ``LAMBDA_GRID``: with M = A K_lambda A' = U W U'
    (A the contrast regressor) and gamma = sigma^2 / beta, the likelihood profiled over
    beta is N log(beta_hat) + sum log(w + gamma), beta_hat = sum (U'res)^2 / (w + gamma) / N,
    minimised over log gamma.  Only rows valid in every trial are used (at most
    ``ML_ROWS`` per contrast, evenly spread).

    Args:
        channel_data: per trial, the channel's (p,) data. mean: (n,) prior mean.
        scale: the channel's data scale (for the noise floor SIGMA_FLOOR * scale).
    """
    s = structure
    n_tr = len(trials)
    if n_tr < 2:
        raise IdentificationError("fit_hyperparameters: needs at least 2 trials")
    valid = np.logical_and.reduce([t.valid for t in trials])
    rows = np.flatnonzero(valid)
    if rows.size < 2:
        raise IdentificationError("fit_hyperparameters: fewer than 2 rows are valid in every trial")
    if rows.size > ML_ROWS:
        rows = rows[np.unique(np.round(np.linspace(0, rows.size - 1, ML_ROWS)).astype(int))]
    C = _contrasts(n_tr)
    Phis = [s.regressor(t.r)[rows, :s.n_map] for t in trials]
    ds = [np.asarray(d, float)[rows] for d in channel_data]
    A = np.vstack([sum(C[i, t] * Phis[t] for t in range(n_tr)) for i in range(n_tr - 1)])
    d = np.concatenate([sum(C[i, t] * ds[t] for t in range(n_tr)) for i in range(n_tr - 1)])
    res = d - A @ np.asarray(mean, float)[:s.n_map]
    N = res.size
    floor2 = (SIGMA_FLOOR * max(scale, 1e-300)) ** 2
    best: Hyperparameters | None = None
    for lam in LAMBDA_GRID:
        K = tc_kernel(s.L, 1.0, lam)
        AK = np.hstack([A[:, b * s.L:(b + 1) * s.L] @ K for b in range(2 * s.m)])
        M = AK @ A.T
        w, U = np.linalg.eigh(0.5 * (M + M.T))
        w = np.maximum(w, 0.0)
        a2 = (U.T @ res) ** 2
        wmax = max(float(w.max()), 1e-300)

        def objective(lg: float, a2: np.ndarray = a2, w: np.ndarray = w) -> float:
            g = math.exp(lg)
            beta = float(np.sum(a2 / (w + g))) / N
            return N * math.log(max(beta, 1e-300)) + float(np.sum(np.log(w + g)))

        out = scipy.optimize.minimize_scalar(objective, bounds=(math.log(1e-16 * wmax), math.log(1e4 * wmax)),
                                             method="bounded", options={"xatol": 1e-3})
        g = math.exp(float(out.x))
        beta = max(float(np.sum(a2 / (w + g))) / N, 1e-300)
        sigma = math.sqrt(max(g * beta, floor2))
        cand = Hyperparameters(beta=beta, lam=float(lam), sigma=sigma, log_ml=-0.5 * float(out.fun))
        if best is None or cand.log_ml > best.log_ml:
            best = cand
    assert best is not None
    return best


# ----------------------------------------------------------------------------- the identifier


class LiftedIdentifier:
    """The lifted maps P, Pz and free responses of one loop, estimated from trials.

    Usage: ``add`` the identification trials, ``fit`` (hyperparameters by marginal
    likelihood, then every trial into the posterior), then per learning trial ``refine``
    (drift, then the trial's valid rows); ``model()`` is the posterior mean as a
    ``LiftedModel``.

    Args:
        p, m, ny, nz: as ``LiftedModel``.
        prior: the nominal lifted model (prior mean of every map and free response), or None.
        reset: (ny + nz,) the signals at the reset sample (prior mean of the free responses
            without a nominal model: a plant that is not moved stays where it was reset).
        markov_length: L (module docstring); default p.
        y_offset, z_offsets, z_names, dt: carried into the model.
        map_drift, free_drift: the forgetting rule (module docstring).
    """

    def __init__(self, p: int, m: int, ny: int, nz: int, *, prior: LiftedModel | None = None,
                 reset: np.ndarray | None = None, markov_length: int | None = None, y_offset: int = 1,
                 z_offsets: tuple[int, ...] | None = None, z_names: tuple[str, ...] | None = None,
                 dt: float | None = None, map_drift: float = 1e-2, free_drift: float = 0.5) -> None:
        self.structure = MapStructure(int(p), int(m), int(markov_length or p))
        self.p, self.m, self.ny, self.nz = int(p), int(m), int(ny), int(nz)
        if prior is not None and (prior.p, prior.m, prior.ny, prior.nz) != (self.p, self.m, self.ny, self.nz):
            raise IdentificationError(f"prior model has (p, m, ny, nz) = {(prior.p, prior.m, prior.ny, prior.nz)}, "
                                      f"expected {(self.p, self.m, self.ny, self.nz)}")
        self.prior = prior
        self.reset = np.zeros(ny + nz) if reset is None else np.asarray(reset, float).reshape(ny + nz)
        self.y_offset = int(prior.y_offset if prior is not None else y_offset)
        self.z_offsets = tuple(prior.z_offsets if prior is not None else (z_offsets or (1,) * nz))
        self.z_names = tuple(prior.z_names if prior is not None else (z_names or tuple(f"z{i}" for i in range(nz))))
        self.dt = prior.dt if prior is not None and prior.dt is not None else dt
        if not (map_drift >= 0 and free_drift >= 0):
            raise IdentificationError(f"map_drift and free_drift must be >= 0, got {map_drift}, {free_drift}")
        self.map_drift, self.free_drift = float(map_drift), float(free_drift)
        self.trials: list[TrialData] = []
        self.channels: list[ChannelPosterior] = []
        self.refinements = 0
        self.drifts = 0  # refinements whose trial the change detector found inconsistent (drift applied)

    # ---- data
    @property
    def n_channels(self) -> int:
        return self.ny + self.nz

    def channel_data(self, trial: TrialData, o: int) -> np.ndarray:
        """The (p,) data of channel o (tracked outputs first, then constrained signals)."""
        if o < self.ny:
            return np.asarray(trial.y, float).reshape(self.p, self.ny)[:, o]
        return np.asarray(trial.z, float).reshape(self.p, self.nz)[:, o - self.ny]

    def check(self, r: np.ndarray, y: np.ndarray, z: np.ndarray, clamped: np.ndarray | None = None) -> TrialData:
        """A TrialData from arrays and the clamped rows (``clamped_rows``); raises IdentificationError on a
        wrong shape or a non-finite value."""
        p, m, ny, nz = self.p, self.m, self.ny, self.nz
        arrays = {"r": (r, p * m), "y": (y, p * ny), "z": (z, p * nz)}
        out = {}
        for name, (a, n) in arrays.items():
            v = np.asarray(a, dtype=float).reshape(-1)
            if v.shape != (n,):
                raise IdentificationError(f"trial {name} has {v.size} values, expected {n}")
            if not np.all(np.isfinite(v)):
                k = int(np.flatnonzero(~np.isfinite(v))[0])
                raise IdentificationError(f"trial {name} holds a non-finite value at row {k}")
            out[name] = v
        cl = np.zeros(p, dtype=bool) if clamped is None else np.asarray(clamped, dtype=bool).reshape(p).copy()
        return TrialData(out["r"], out["y"], out["z"], rows_before_first(cl), cl)

    def add(self, trial: TrialData) -> None:
        """An identification trial (used by the next ``fit``)."""
        self.trials.append(trial)

    def prior_mean(self, o: int) -> np.ndarray:
        """(n,) prior mean of channel o's parameters."""
        s = self.structure
        if self.prior is None:
            h = np.zeros((s.m, s.L))
            c = np.zeros((s.m, s.L))
            f = np.full(s.p, self.reset[o])
        elif o < self.ny:
            H, C = markov_of(self.prior.P, s.p, self.ny, s.m, s.L)
            h, c = H[o], C[o]
            f = self.prior.y_free.reshape(s.p, self.ny)[:, o]
        else:
            i = o - self.ny
            H, C = markov_of(self.prior.Pz, s.p, self.nz, s.m, s.L)
            h, c = H[i], C[i]
            f = self.prior.z_free.reshape(s.p, self.nz)[:, i]
        return s.join(h, c, f)

    def data_scale(self, o: int) -> float:
        """The channel's scale: the largest change from its reset value in the identification trials."""
        vals = [np.max(np.abs(self.channel_data(t, o)[t.valid] - self.reset[o]), initial=0.0) for t in self.trials]
        return max(max(vals, default=0.0), 1e-12)

    # ---- estimation
    @one_blas_thread
    def fit(self) -> list[Hyperparameters]:
        """Hyperparameters (marginal likelihood) and the posterior from every identification trial."""
        if len(self.trials) < 2:
            raise IdentificationError(f"fit: needs at least 2 identification trials, have {len(self.trials)}")
        if not np.logical_and.reduce([t.valid for t in self.trials]).any():
            raise IdentificationError("fit: no row is valid in every identification trial")
        s = self.structure
        self.channels = []
        hypers = []
        for o in range(self.n_channels):
            mean = self.prior_mean(o)
            scale = self.data_scale(o)
            hyper = fit_hyperparameters(s, self.trials, [self.channel_data(t, o) for t in self.trials], mean, scale)
            post = ChannelPosterior(s, mean, hyper, free_sd=10.0 * scale)
            for t in self.trials:
                post.measure(s.regressor(t.r)[t.valid], self.channel_data(t, o)[t.valid])
            self.channels.append(post)
            hypers.append(hyper)
        self.refinements = self.drifts = 0
        return hypers

    @property
    def fitted(self) -> bool:
        return bool(self.channels)

    @property
    def linear(self) -> bool:
        """Whether every channel's fitted noise level is within ``LINEAR_SIGMA`` of its scale: the identification
        trials fit a linear loop to the change detector's precision (False: a nonlinearity taken as noise)."""
        return self.fitted and all(post.hyper.sigma <= LINEAR_SIGMA * self.data_scale(o)
                                   for o, post in enumerate(self.channels))

    @one_blas_thread
    def refine(self, trial: TrialData, change: np.ndarray | None = None, margin: float | None = None) -> None:
        """One learning trial: the random-walk drift (the forgetting rule), then its valid rows.

        Args:
            change: (ny + nz,) per channel, how far the model predicted this trial to move the
                channel from the last one (max |P (r_j - r_{j-1})|). The free response may then
                move by ``free_drift`` times it, the maps by sqrt(map_drift) times the torque's
                change relative to ``margin`` of their prior spread (module docstring). None:
                a unit change (as far as the whole margin).
            margin: the torque margin the torque change is measured against (default: the change
                itself, i.e. a unit relative change).
        """
        if not self.fitted:
            raise IdentificationError("refine before fit")
        Phi = self.structure.regressor(trial.r)[trial.valid]
        if change is None:
            rel = 1.0
            free = [self.free_drift * self.data_scale(o) for o in range(self.n_channels)]
        else:
            ch = np.abs(np.asarray(change, dtype=float).reshape(self.n_channels))
            top = float(np.max(ch[self.ny:])) if self.nz else 0.0
            rel = top / margin if margin else (1.0 if top > 0 else 0.0)
            free = [self.free_drift * float(c) for c in ch]
        data = [self.channel_data(trial, o)[trial.valid] for o in range(self.n_channels)]
        rough = not self.linear
        moved = rough or not all(post.consistent(Phi, d) for post, d in zip(self.channels, data, strict=True))
        for o, post in enumerate(self.channels):
            if moved:
                post.drift(self.map_drift * rel**2, free[o])
            post.measure(Phi, data[o])
        self.refinements += 1
        self.drifts += int(moved)

    @one_blas_thread
    def measure(self, trial: TrialData) -> None:
        """A further trial into the posterior as it is, without drift (a batch of trials of one plant)."""
        if not self.fitted:
            raise IdentificationError("measure before fit")
        Phi = self.structure.regressor(trial.r)[trial.valid]
        for o, post in enumerate(self.channels):
            post.measure(Phi, self.channel_data(trial, o)[trial.valid])

    def copy(self) -> "LiftedIdentifier":
        """A deep copy (the last trusted model is kept this way)."""
        import copy

        return copy.deepcopy(self)

    # ---- the model
    def parameters(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Per channel the posterior mean split into (h (m, L), c (m, L), f (p,))."""
        return [self.structure.split(post.mean()) for post in self.channels]

    @one_blas_thread
    def model(self) -> LiftedModel:
        """The posterior mean as a LiftedModel (P, Pz, y_free, z_free)."""
        if not self.fitted:
            raise IdentificationError("model before fit")
        s, ny, nz = self.structure, self.ny, self.nz
        params = self.parameters()
        hy = np.stack([params[o][0] for o in range(ny)])
        cy = np.stack([params[o][1] for o in range(ny)])
        y_free = np.column_stack([params[o][2] for o in range(ny)]).reshape(-1)
        P = lifted_from_markov(hy, cy, s.p)
        if nz:
            hz = np.stack([params[ny + i][0] for i in range(nz)])
            cz = np.stack([params[ny + i][1] for i in range(nz)])
            Pz = lifted_from_markov(hz, cz, s.p)
            z_free = np.column_stack([params[ny + i][2] for i in range(nz)]).reshape(-1)
        else:
            Pz, z_free = np.zeros((0, s.p * s.m)), np.zeros(0)
        return LiftedModel(p=s.p, m=s.m, ny=ny, nz=nz, P=P, Pz=Pz, y_free=y_free, z_free=z_free,
                           z_names=self.z_names, y_offset=self.y_offset, z_offsets=self.z_offsets, dt=self.dt)

    @one_blas_thread
    def predictive_sd(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(p*ny,), (p*nz,) standard deviations of the predicted y and z for r (parameters and noise)."""
        Phi = self.structure.regressor(r)
        sd = [np.sqrt(post.predictive_sd(Phi) ** 2 + post.hyper.sigma**2) for post in self.channels]
        sy = np.column_stack(sd[:self.ny]).reshape(-1)
        sz = np.column_stack(sd[self.ny:]).reshape(-1) if self.nz else np.zeros(0)
        return sy, sz

    @one_blas_thread
    def change_spread(self, delta: np.ndarray) -> tuple[float, float]:
        """(y, z): the largest posterior standard deviation of the predicted change P delta (tracked
        outputs) and Pz delta (constrained signals), over rows and channels (parameter uncertainty of the
        maps only: the free response cancels in a change, Eq. 6)."""
        if not self.fitted:
            raise IdentificationError("change_spread before fit")
        s = self.structure
        Phi = s.regressor(delta)
        Phi[:, s.n_map:] = 0.0
        sd = [float(np.max(post.predictive_sd(Phi))) for post in self.channels]
        return max(sd[:self.ny]), (max(sd[self.ny:]) if self.nz else 0.0)

    def markov_y(self) -> np.ndarray:
        """(L', ny, m) the identified Markov parameters of r -> y (h[0] = the diagonal).

        With L = p the last one is left out: it only appears with the column-0 part in the
        lifted map (``markov_of``), so it is not identified on its own (L' = L - 1; else L' = L).
        """
        params = self.parameters()
        h = np.moveaxis(np.stack([params[o][0] for o in range(self.ny)]), 2, 0)
        return h[:-1] if self.structure.L == self.structure.p else h

    def hyperparameters(self) -> list[Hyperparameters]:
        return [post.hyper for post in self.channels]

    def markov_y_spread(self) -> float:
        """The largest posterior standard deviation of the Markov parameters of ``markov_y``, relative to
        the largest of them in magnitude (how accurately the data determine the r -> y response)."""
        s = self.structure
        n_h = s.L - 1 if s.L == s.p else s.L
        idx = np.concatenate([l * s.L + np.arange(n_h) for l in range(s.m)])
        worst = 0.0
        for o in range(self.ny):
            post = self.channels[o]
            Rinv = sla.solve_triangular(post.R, np.eye(s.n), check_finite=False)
            sd = np.sqrt(np.sum(Rinv[idx] ** 2, axis=1))
            h = post.mean()[idx]
            worst = max(worst, float(np.max(sd)) / max(float(np.max(np.abs(h))), 1e-300))
        return worst

    @one_blas_thread
    def realization(self, max_order: int = 12) -> "Realization":
        """The ERA realisation (``realize``) of ``markov_y`` to the accuracy the posterior supports.

        Its tolerance is a third of ``markov_y_spread`` (within [1e-6, 1e-2]): an order that matches
        the identified Markov parameters more closely than their spread fits the noise and adds
        spurious zeros; one that matches them less closely misses a real zero.
        """
        if not self.fitted:
            raise IdentificationError("realization before fit")
        rtol = float(min(max(self.markov_y_spread() / 3.0, 1e-6), 1e-2))
        return realize(self.markov_y(), self.dt, rtol=rtol, max_order=max_order)


# ----------------------------------------------------------------------------- realisation and zeros


@dataclass
class Realization:
    """A state-space realisation (Ho-Kalman / ERA) of identified Markov parameters.

    Attributes:
        system: discrete StateSpace (A, B, C, D = 0) with C A^k B = markov[k].
        order: its state dimension. hankel_sv: the Hankel singular values (relative to the largest).
        fit: largest relative misfit of its Markov parameters to the identified ones.
        zeros: transmission zeros (square maps; empty otherwise), by decreasing modulus.
    """

    system: StateSpace
    order: int
    hankel_sv: np.ndarray
    fit: float
    zeros: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=complex))

    @property
    def outside(self) -> np.ndarray:
        """The zeros outside the unit circle (by more than 1e-3 in modulus)."""
        return self.zeros[np.abs(self.zeros) > 1.0 + 1e-3]


@one_blas_thread
def realize(markov: np.ndarray, dt: float | None = None, *, rtol: float = 1e-4, max_order: int = 12) -> Realization:
    """The lowest-order ERA realisation whose Markov parameters reproduce ``markov`` within ``rtol``.

    Args:
        markov: (L, q, m); markov[k] the coefficient of r(j) in the lifted row j + k (so the
            realisation's C A^k B; y is strictly proper with the one-step shift of Eq. 3).
        rtol: the misfit accepted, relative to the largest Markov parameter (an identified
            response cannot be matched exactly; orders beyond its accuracy only add spurious zeros).
        max_order: the largest order tried.
    """
    H = np.asarray(markov, dtype=float)
    if H.ndim != 3 or H.shape[0] < 3:
        raise IdentificationError(f"realize: markov must have shape (L >= 3, q, m), got {H.shape}")
    L, q, m = H.shape
    rows = (L - 1) // 2
    cols = L - 1 - rows
    H0 = np.block([[H[i + j] for j in range(cols)] for i in range(rows)])
    H1 = np.block([[H[i + j + 1] for j in range(cols)] for i in range(rows)])
    U, s, Vt = np.linalg.svd(H0)
    smax = float(s[0]) if s.size and s[0] > 0 else 1.0
    scale = float(np.max(np.abs(H))) or 1.0
    best = None
    for n in range(1, min(max_order, int(np.count_nonzero(s > 1e-14 * smax))) + 1):
        Us, ss, Vs = U[:, :n], s[:n], Vt[:n]
        Si = np.diag(ss ** -0.5)
        A = Si @ Us.T @ H1 @ Vs.T @ Si
        B = (np.diag(ss**0.5) @ Vs)[:, :m]
        C = (Us @ np.diag(ss**0.5))[:q, :]
        mk = np.empty_like(H)
        X = B
        for k in range(L):
            mk[k] = C @ X
            X = A @ X
        misfit = float(np.max(np.abs(mk - H))) / scale
        if not math.isfinite(misfit):
            continue
        if best is None or misfit < best[4]:
            best = (n, A, B, C, misfit)
        if misfit <= rtol:
            best = (n, A, B, C, misfit)
            break
    if best is None:
        raise IdentificationError("realize: no realisation reproduces the Markov parameters")
    n, A, B, C, misfit = best
    sys = StateSpace(A, B, C, np.zeros((q, m)), dt)
    zeros = sampled_zeros(sys) if q == m else np.zeros(0, dtype=complex)
    return Realization(sys, n, s / smax, misfit, zeros)


# ----------------------------------------------------------------------------- probing


def probe_shapes(base: np.ndarray, p: int, m: int, count: int, *, excitation: float, seed: int = 0,
                 pole: float = 0.5) -> list[np.ndarray]:
    """``count`` probing shapes base + excitation * max|base| * delta_k, (p*m,) each.

    delta_k: seeded Gaussian sequences, one per reference channel, through the first-order
    low-pass (1 - pole) / (1 - pole z^-1) and scaled to a peak of 1; independent
    sequences, so that with the base trial's free response the maps and the column-0 part
    are separable (two differences of the reference are needed for h and c). The base is
    the first command of learning, so a plant that is not linear is probed along the motion
    it will learn.
    """
    b = np.asarray(base, dtype=float).reshape(p, m)
    amp = excitation * max(float(np.max(np.abs(b))), 1e-12)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(count):
        g = rng.standard_normal((p, m))
        g = (1.0 - pole) * all_pole_filter([1.0, -pole], g)
        g /= np.maximum(np.max(np.abs(g), axis=0), 1e-300)
        out.append((b + amp * g).reshape(-1))
    return out
