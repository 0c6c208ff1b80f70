"""Desired trajectories for the reference scenario (the paper's Section VII).

The plant is the one-link robot of Eq. (46), ``I q'' + b q' = u``, driven through a
first-order actuator lag ``tau u' = w - u``; the controller output ``w`` is held by a
zero-order hold over each sample period ``T``.  The state is ``x = [q, qd, u]``
(rad, rad/s, N m) and the input is ``w`` (N m).  The model is the ILC's one model of the
link, :func:`ilc_qp_ros.core.models.link_plant`, and its lifted (Toeplitz) form comes from
:mod:`ilc_qp_ros.core.lifting`.

Trajectories are sampled at ``k = 0..p``; the ILC tracks ``q(1..p)``
(:meth:`DesiredTrajectory.y_desired`).

Kinds:

* :func:`optimal_rotation` -- Section VII's optimal-control problem (maximise the rotation
  in the given time, from rest, ending with zero velocity and torque; the feasible desired
  trajectory of the paper's Fig. 2) with this project's penalty on torque changes, which
  the paper does not have: with the default the torque ramps from 0 to the limit over the
  first 12 samples and back to 0 over the last 12 (:data:`DEFAULT_SMOOTHING`); solved as
  one QP in ``w(0..p-1)``;
* :func:`scaled` -- the same shape scaled, e.g. to a torque peak of 140 N m (the paper's
  Figs. 3-4 use an infeasible trajectory "similar in shape" that "would require a maximum
  torque of about 140");
* :func:`min_jerk` -- a smooth point-to-point move; :func:`from_file` -- samples from a
  CSV or NPY file; :func:`from_config` -- any of these from a YAML-able dict;
* :func:`optimal_move` -- the several-joint generalisation of the optimal rotation for a
  nonlinear arm (from rest to rest, as far as the torque limits allow along a direction in
  joint space), by sequential QPs on the arm's linearisation; :func:`from_arm_file` reads
  such a move (every joint's q and torque) back from the CSV that :func:`write_arm_file` writes.

A trajectory of n >= 2 joints holds its samples as (p+1, n) arrays (one column per joint);
``y_desired`` stacks them time-major, as the lifted models do.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Callable, Sequence

import numpy as np
import scipy.sparse as sp

from .lifting import markov_parameters, toeplitz
from .models import Plant, StateSpace, link_plant

__all__ = [
    "DEFAULT_SMOOTHING",
    "AT_LIMIT_REL_TOL",
    "TrajectoryConfigError",
    "TrajectorySolveError",
    "DesiredTrajectory",
    "optimal_rotation",
    "scaled",
    "min_jerk",
    "from_file",
    "from_config",
    "optimal_move",
    "write_arm_file",
    "from_arm_file",
]

DEFAULT_SMOOTHING: float = 1.3e-4
"""Default torque-change penalty of :func:`optimal_rotation`, rad/(N m)^2 (this project's;
the paper's Section VII problem has none and states no numbers).

With this project's reference scenario (I = 10, b = 1, tau = 0.02, T = 0.01, p = 100,
u_max = 115 N m) it gives a rotation of 2.353 rad with the sample torque within 0.5 %
of the limit at 38 of the 100 samples (36 of them exactly at the limit, in two plateaus:
+115 N m over samples 12-30, -115 N m over samples 72-88). The torque ramps from 0 to the
limit over samples 0-12 (114.4 N m at sample 11) and back to 0 over samples 88-100.
Without the penalty (0) the optimum is bang-bang: the torque at the limit from sample 1
on, switching sign in one sample, a rotation of 2.816 rad."""

AT_LIMIT_REL_TOL: float = 0.005
"""A sample torque counts as "at the limit" when ``|u(k)| >= (1 - AT_LIMIT_REL_TOL) u_max``."""


class TrajectoryConfigError(ValueError):
    """Bad trajectory parameters or configuration; the message names the offending key."""


class TrajectorySolveError(RuntimeError):
    """The QP solver did not report an optimal solution."""


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        hint = ""
        if isinstance(value, str):
            try:
                float(value)
                hint = " (YAML 1.1 reads 1e-4 as a string: write 1.0e-4)"
            except ValueError:
                pass
        raise TrajectoryConfigError(f"{name} must be a number, got {value!r}{hint}")
    return float(value)


def _positive(name: str, value: Any) -> float:
    v = _number(name, value)
    if not math.isfinite(v) or v <= 0.0:
        raise TrajectoryConfigError(f"{name} must be finite and > 0, got {value!r}")
    return v


def _nonneg(name: str, value: Any) -> float:
    v = _number(name, value)
    if not math.isfinite(v) or v < 0.0:
        raise TrajectoryConfigError(f"{name} must be finite and >= 0, got {value!r}")
    return v


def _finite(name: str, value: Any) -> float:
    v = _number(name, value)
    if not math.isfinite(v):
        raise TrajectoryConfigError(f"{name} must be finite, got {value!r}")
    return v


def _samples(name: str, value: Any, minimum: int = 3) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TrajectoryConfigError(f"{name} must be an integer, got {value!r}")
    if int(value) < minimum:
        raise TrajectoryConfigError(f"{name} must be >= {minimum}, got {value!r}")
    return int(value)


# --------------------------------------------------------------------------- model


def _link_model(I: float, b: float, tau: float, T: float) -> Plant:
    """The link plant of :func:`~ilc_qp_ros.core.models.link_plant`, parameters checked here
    so that an error names the trajectory key (TrajectoryConfigError)."""
    params = {name: _positive(name, value) for name, value in (("I", I), ("b", b), ("tau", tau), ("T", T))}
    return link_plant(params)


def _lifted_states(plant: Plant, p: int) -> np.ndarray:
    """Lifted map from rest: ``G`` (p, n, p) with ``x(k) = G[k-1] @ w``, k = 1..p.

    The Toeplitz matrix of Eq. (5) of the state map (C = I): ``G[k-1, :, j] = A^(k-1-j) B``
    for ``j < k``, zero otherwise.
    """
    s = plant.system
    n = s.n_states
    states = StateSpace(s.A, s.B[:, :plant.nu], np.eye(n), None, s.dt)
    return toeplitz(markov_parameters(states, p, start=1)).reshape(p, n, p)


# --------------------------------------------------------------------------- trajectory


def _frozen(a: np.ndarray | None, shape: tuple[int, ...], name: str) -> np.ndarray | None:
    if a is None:
        return None
    a = np.array(a, dtype=float)
    size = int(np.prod(shape))
    if a.size != size:
        raise TrajectoryConfigError(f"{name} must have {shape[0]} samples"
                                    + (f" of {shape[1]} joints" if len(shape) > 1 else "") + f", got {a.size} values")
    a = a.reshape(shape)
    if not np.all(np.isfinite(a)):
        raise TrajectoryConfigError(f"{name} contains non-finite values")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class DesiredTrajectory:
    """A desired trajectory sampled at ``k = 0..p`` (arrays are read-only).

    Attributes:
        T: sample period, s.
        q: angle q(0..p), rad, shape (p+1,), or (p+1, n) for n joints (one column each).
        qd: angular velocity, rad/s, shaped as q, or None when not known.
        u: actuator torque at the samples, N m, shaped as q, or None when not known.
        w: controller output (ZOH input) w(0..p-1), N m, (p,) or (p, n), or None: only trajectories
            generated through the model have one (an arbitrary q cannot be inverted
            exactly: the sampled model w -> q has a zero outside the unit circle).
        kind: how it was made ("optimal_rotation", "min_jerk", "file", ...).
        model: the model that generated q from w (the link plant of
            :func:`ilc_qp_ros.core.models.link_plant`), or None.
        info: read-only metadata (solver status, objective, u_max, smoothing, scale, ...).
    """

    T: float
    q: np.ndarray
    qd: np.ndarray | None = None
    u: np.ndarray | None = None
    w: np.ndarray | None = None
    kind: str = "custom"
    model: Plant | None = None
    info: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "T", _positive("T", self.T))
        q = np.array(self.q, dtype=float)
        if q.ndim != 2:
            q = q.reshape(-1)
        if q.shape[0] < 2:
            raise TrajectoryConfigError(f"q must have at least 2 samples, got {q.shape[0]}")
        shape = q.shape
        object.__setattr__(self, "q", _frozen(q, shape, "q"))
        object.__setattr__(self, "qd", _frozen(self.qd, shape, "qd"))
        object.__setattr__(self, "u", _frozen(self.u, shape, "u"))
        object.__setattr__(self, "w", _frozen(self.w, (shape[0] - 1,) + shape[1:], "w"))
        object.__setattr__(self, "info", MappingProxyType(dict(self.info)))

    @property
    def p(self) -> int:
        """Number of tracked samples (q has p+1 samples)."""
        return self.q.shape[0] - 1

    @property
    def joints(self) -> int:
        """Joints n (1 for a one-dimensional q)."""
        return 1 if self.q.ndim == 1 else self.q.shape[1]

    @property
    def k(self) -> np.ndarray:
        """Sample indices 0..p, shape (p+1,)."""
        return np.arange(self.p + 1)

    @property
    def t(self) -> np.ndarray:
        """Sample times k T, s, shape (p+1,)."""
        return self.k * self.T

    def y_desired(self) -> np.ndarray:
        """The tracked output y*(1..p) = q(1..p), rad, shape (p,), or time-major (p*n,) for n joints."""
        return self.q[1:].reshape(-1).copy()

    def peak_torque(self) -> float:
        """max_k |u(k)| over the samples, N m (raises if u is unknown)."""
        if self.u is None:
            raise TrajectoryConfigError(f"trajectory of kind {self.kind!r} has no torque u")
        return float(np.max(np.abs(self.u)))

    def fraction_at_limit(self, u_max: float | Sequence[float], rel_tol: float = AT_LIMIT_REL_TOL) -> float:
        """Fraction of the samples k = 1..p with |u(k)| >= (1 - rel_tol) u_max (u_max per joint
        for n joints; the fraction is over samples and joints)."""
        if self.u is None:
            raise TrajectoryConfigError(f"trajectory of kind {self.kind!r} has no torque u")
        bound = np.array([_positive("u_max", v) for v in np.atleast_1d(np.asarray(u_max, dtype=float))])
        return float(np.mean(np.abs(self.u[1:]) >= (1.0 - rel_tol) * (bound if self.joints > 1 else bound[0])))

    def ideal_reference(self, Kp: float, Kv: float) -> np.ndarray:
        """Reference r(0..p-1), rad, shape (p,), that reproduces this trajectory exactly.

        Inverts this project's reference controller (proportional control with rate
        feedback, the structure of the paper's Fig. 1),
        ``w(k) = Kp (r(k) - f(k))``, ``f(k) = q(k) + Kv (q(k) - q(k-1)) / T`` with
        ``q(-1) = q(0)``:  ``r(k) = w(k) / Kp + f(k)``.  Since every w sequence is then
        reachable by the closed loop, the trajectory is feasible for it.

        Kp in N m/rad (> 0), Kv in s (>= 0).  Needs ``w`` (model-generated kinds only).
        """
        Kp = _positive("Kp", Kp)
        Kv = _nonneg("Kv", Kv)
        if self.w is None:
            raise TrajectoryConfigError(
                f"trajectory of kind {self.kind!r} has no controller output w; "
                "ideal_reference needs a model-generated trajectory"
            )
        q = self.q[:-1]
        q_prev = np.concatenate(([self.q[0]], self.q[:-2]))
        f = q + Kv * (q - q_prev) / self.T
        return self.w / Kp + f


# --------------------------------------------------------------------------- optimal rotation


def _solve_qp(P: np.ndarray, c: np.ndarray, A_eq: np.ndarray, b_eq: np.ndarray, A_in: np.ndarray,
              b_in: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
    """min 1/2 x'Px + c'x  s.t.  A_eq x = b_eq, A_in x <= b_in: Clarabel (interior point,
    tolerances 1e-12), then the exact active-set solve of the rows its answer points at
    (:func:`~ilc_qp_ros.core.qp.active_set.refine_active_set`, the primal-dual active-set
    method: the answer it returns satisfies the KKT conditions to rounding error and the
    acceptance rule). Returns x and the solve's info: status, iterations, solve_time_s
    (Clarabel's), polish ("exact" or why the interior point's answer was kept). Raises
    :class:`TrajectorySolveError` unless Clarabel's status is Solved, or AlmostSolved and the
    exact solve succeeded."""
    import clarabel

    from .qp.active_set import refine_active_set

    A = np.vstack([A_eq, A_in])
    rhs = np.concatenate([b_eq, b_in])
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.max_iter = 200
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = 1e-12
    settings.tol_ktratio = 1e-10
    cones = [clarabel.ZeroConeT(A_eq.shape[0]), clarabel.NonnegativeConeT(A_in.shape[0])]
    sol = clarabel.DefaultSolver(sp.triu(sp.csc_matrix(P)).tocsc(), c, sp.csc_matrix(A), rhs, cones,
                                 settings).solve()
    if sol.status not in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved):
        raise TrajectorySolveError(f"clarabel status {sol.status} after {sol.iterations} iterations")
    x = np.array(sol.x)
    info: dict[str, Any] = {"status": str(sol.status), "iterations": int(sol.iterations),
                            "solve_time_s": float(sol.solve_time)}
    lower = np.concatenate([b_eq, np.full(A_in.shape[0], -np.inf)])
    exact = refine_active_set(P, c, A, lower, rhs, x, np.array(sol.z))
    if exact.converged and exact.x is not None:
        x = exact.x
        info["polish"] = "exact"
    elif sol.status == clarabel.SolverStatus.Solved:
        info["polish"] = f"kept the interior point's answer: {exact.reason}"
    else:
        raise TrajectorySolveError(f"clarabel status {sol.status} and no exact active-set solve: {exact.reason}")
    return x, info


def optimal_rotation(
    I: float,
    b: float,
    tau: float,
    T: float,
    p: int,
    u_max: float,
    smoothing: float = DEFAULT_SMOOTHING,
    margin: float = 0.0,
) -> DesiredTrajectory:
    """Section VII's optimal-control problem with a torque-change penalty (feasible desired trajectory, Fig. 2).

    Over w(0..p-1) (N m), from rest ``x(0) = [0, 0, 0]`` and with the model of Eq. (46)
    plus the actuator lag (:func:`~ilc_qp_ros.core.models.link_plant`)::

        maximise   q(p) - smoothing * sum_{k=0}^{p-1} (u(k+1) - u(k))^2
        subject to qd(p) = 0,  u(p) = 0,  |u(k)| <= u_max - margin,  k = 1..p

    The paper's problem is the one with smoothing = 0 ("maximizing rotation angle in a
    given time, fixing initial angle, velocity and torque, and final velocity and torque
    to zero"); its optimum is bang-bang. The penalty is this project's: it makes the
    torque ramp in and out (:data:`DEFAULT_SMOOTHING`) instead of jumping to the limit.

    Every sampled quantity is linear in w (the lifted state map, Eq. 5), so this is a convex
    QP with a positive-definite Hessian (unique optimum).  It is solved with Clarabel
    (interior point, tolerances 1e-12) in the scaled variable w/(u_max - margin) with a
    normalised cost, then exactly by the active-set solve of the torque rows Clarabel's
    answer points at (:func:`_solve_qp`; ``info["polish"]`` says "exact"); a Clarabel status
    other than Solved raises :class:`TrajectorySolveError`. Clarabel's answer alone agreed
    with an independent exact KKT solve to about 1e-9 relative in w (1.4e-8 the worst of the
    randomised test); the polished w agrees to the conditioning of the KKT system (2e-12, test bound 1e-10).

    Between samples the torque also stays within the limit: over [kT, (k+1)T) the lag
    with a held w gives ``u(t) = w(k) + (u(k) - w(k)) exp(-(t - kT)/tau)``, monotone from
    u(k) towards w(k) and passing through u(k+1), so |u(t)| <= max(|u(k)|, |u(k+1)|)
    (checked by fine-grid simulation in tests/core/test_trajectory.py).

    Args:
        I: inertia, kg m^2.  b: viscous damping, N m s/rad.  tau: actuator lag, s.
        T: sample period, s.  p: number of samples (trial length p T).
        u_max: torque limit, N m.  smoothing: torque-change penalty, rad/(N m)^2
            (default :data:`DEFAULT_SMOOTHING`).  margin: N m subtracted from u_max.

    Returns:
        DesiredTrajectory of kind "optimal_rotation" with q, qd, u (p+1,), w (p,) and info
        keys u_max, margin, smoothing, objective (rad), rotation (rad), status,
        iterations, solve_time_s (Clarabel's), wall_time_s (build + solve), scale = 1.
    """
    t0 = time.perf_counter()
    model = _link_model(I, b, tau, T)
    p = _samples("p", p)
    u_max = _positive("u_max", u_max)
    smoothing = _nonneg("smoothing", smoothing)
    margin = _nonneg("margin", margin)
    bound = u_max - margin
    if bound <= 0.0:
        raise TrajectoryConfigError(f"margin ({margin}) must be smaller than u_max ({u_max})")

    G = _lifted_states(model, p)
    iq, iqd, iu = (model.state_names.index(name) for name in ("q", "qd", "u"))
    Gq, Gqd, Gu = G[:, iq, :], G[:, iqd, :], G[:, iu, :]
    # Variable v = w / bound, so the torque bounds read |Gu v| <= 1.  The objective
    # -q(p) + s ||D u||^2 becomes bound (-Gq[-1] v + s bound ||Du v||^2); it is divided by
    # bound * max|Gq[-1]| so that max|c| = 1 (this makes the interior-point solution about
    # 1000x more accurate in w on nearly degenerate cases).
    Du = Gu - np.vstack([np.zeros((1, p)), Gu[:-1]])  # rows: u(k+1) - u(k), k = 0..p-1
    c_scale = float(np.max(np.abs(Gq[-1])))
    P = (2.0 * smoothing * bound / c_scale) * (Du.T @ Du)
    c = -Gq[-1] / c_scale
    A_eq = np.vstack([Gqd[-1], Gu[-1]])
    A_in = np.vstack([Gu, -Gu])
    v, solve = _solve_qp(P, c, A_eq, np.zeros(2), A_in, np.ones(2 * p))
    w = bound * v

    x = np.zeros((p + 1, model.system.n_states))
    x[1:] = G @ w
    du = np.diff(x[:, iu])
    objective = float(x[-1, iq] - smoothing * du @ du)
    info = {
        "u_max": u_max,
        "margin": margin,
        "smoothing": smoothing,
        "objective": objective,
        "rotation": float(x[-1, iq]),
        **solve,
        "wall_time_s": time.perf_counter() - t0,
        "scale": 1.0,
    }
    return DesiredTrajectory(
        T=model.dt, q=x[:, iq], qd=x[:, iqd], u=x[:, iu], w=w,
        kind="optimal_rotation", model=model, info=info,
    )


def scaled(traj: DesiredTrajectory, factor: float) -> DesiredTrajectory:
    """The same shape times ``factor`` (q, qd, u, w all scaled; the model is linear and
    starts from zero, so the scaled w still generates the scaled q exactly).

    With factor = 140/115 the optimal rotation's torque peaks at 140 N m: this project's
    infeasible desired trajectory for the paper's Figs. 3-4 (the paper's is "similar in
    shape" and "would require a maximum torque of about 140").  info["scale"] accumulates the factor.
    """
    factor = _finite("factor", factor)

    def mul(a: np.ndarray | None) -> np.ndarray | None:
        return None if a is None else factor * a

    info = dict(traj.info)
    info["scale"] = float(info.get("scale", 1.0)) * factor
    return DesiredTrajectory(
        T=traj.T, q=factor * traj.q, qd=mul(traj.qd), u=mul(traj.u), w=mul(traj.w),
        kind=traj.kind, model=traj.model, info=info,
    )


# --------------------------------------------------------------------------- several joints

#: Anderson acceleration of the sequential QPs of :func:`optimal_move`: earlier iterates mixed in.
ANDERSON_DEPTH = 3


def _ltv_state_map(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """G (p+1, nx, p*m) with dx(k) = G[k] dw from dx(0) = 0: the lifted state map of an LTV
    system x(k+1) = A[k] x(k) + B[k] w(k) (the time-varying Eq. 5 with C = I)."""
    p, nx, m = B.shape
    G = np.zeros((p + 1, nx, p * m))
    for k in range(p):
        G[k + 1] = A[k] @ G[k]
        G[k + 1][:, k * m:(k + 1) * m] += B[k]
    return G


def optimal_move(
    linearise: Callable[[np.ndarray], Any],
    *,
    p: int,
    T: float,
    u_max: Sequence[float] | np.ndarray,
    u_min: Sequence[float] | np.ndarray | None = None,
    direction: Sequence[float] | np.ndarray,
    q_index: Sequence[int],
    qd_index: Sequence[int],
    u_index: Sequence[int],
    smoothing: float = DEFAULT_SMOOTHING,
    margin: float = 0.0,
    tol: float = 1e-9,
    max_iterations: int = 100,
) -> DesiredTrajectory:
    """:func:`optimal_rotation` for an arm of n joints: as far as the torque limits allow along ``direction``.

    Over the controller outputs w(0..p-1) (N m per joint, the arm driven open loop)::

        maximise   alpha - smoothing * sum_j sum_{k=0}^{p-1} (u_j(k+1) - u_j(k))^2
        subject to q(p) = q(0) + alpha d,  qd(p) = 0,  u(p) = 0,
                   u_min_j + margin <= u_j(k) <= u_max_j - margin,  k = 1..p,

    from the arm's rest state (d = ``direction`` scaled to max |d_j| = 1; alpha in rad).
    With one joint and d = 1 this is the one-link problem of :func:`optimal_rotation`. The
    arm's mechanics are nonlinear, so the problem is solved by sequential QPs: each
    linearises the arm along the current w (``linearise``, which differentiates the arm's
    own sampled map), solves the QP above for the change of w on that linear model with
    Clarabel (tolerances 1e-12, then exactly by the active-set solve of its active rows; the
    torque rows are exact, the lag being linear; the end conditions are linearised), and the
    iterates are mixed by Anderson acceleration (depth :data:`ANDERSON_DEPTH`; the plain
    iteration converges only linearly, at about 0.6 per step on the two-link scenario). It
    stops when the largest change of w is below ``tol`` times the largest limit; the result
    is the run of the last QP's w (not a mixed one), so every sample torque meets the limits
    to the QP's tolerance and the end conditions hold to the linearisation's accuracy at
    that step.

    Args:
        linearise: w (p, n) -> an object with ``A`` (p, nx, nx), ``B`` (p, nx, n) and
            ``x_nom`` (p+1, nx): the arm's sampled open-loop map linearised along its run
            from rest under w (``sim_plant.arm.linearise`` with every controller ``open_loop``).
        p: samples. T: sample period, s. u_max, u_min: per-joint limits, N m (u_min default
            -u_max). direction: d (n,), the direction of the move in joint space.
        q_index, qd_index, u_index: the joints' angle, velocity and torque components of x.
        smoothing: torque-change penalty, rad/(N m)^2 (:data:`DEFAULT_SMOOTHING`).
        margin: N m kept off every limit. tol, max_iterations: stopping rule.

    Returns:
        DesiredTrajectory of kind "optimal_move": q, qd, u (p+1, n), w (p, n); info keys
        direction, alpha (rad), u_max, u_min, margin, smoothing, iterations, step (the last
        change of w, N m), end_velocity (max |qd(p)|, rad/s), status, wall_time_s.

    Raises:
        TrajectorySolveError: a QP was not solved, or no convergence in ``max_iterations``.
    """
    t0 = time.perf_counter()
    p = _samples("p", p)
    T = _positive("T", T)
    hi = np.array([_finite("u_max", v) for v in u_max])
    n = hi.size
    lo = -hi if u_min is None else np.array([_finite("u_min", v) for v in u_min])
    d = np.array([_finite("direction", v) for v in direction])
    if lo.shape != (n,) or d.shape != (n,) or not all(len(ix) == n for ix in (q_index, qd_index, u_index)):
        raise TrajectoryConfigError(f"u_min, direction and the state indices need {n} entries (one per joint)")
    if not np.any(d):
        raise TrajectoryConfigError("direction must not be zero")
    d = d / np.max(np.abs(d))
    smoothing = _nonneg("smoothing", smoothing)
    margin = _nonneg("margin", margin)
    lo_b, hi_b = lo + margin, hi - margin
    if np.any(lo_b >= 0.0) or np.any(hi_b <= 0.0):
        raise TrajectoryConfigError("the limits less the margin must contain 0 N m for every joint")
    iq, iqd, iu = (np.asarray(ix, dtype=int) for ix in (q_index, qd_index, u_index))
    N = p * n
    scale = np.tile(np.maximum(np.abs(lo_b), np.abs(hi_b)), p)  # QP variable: dw / scale (and alpha)
    w = np.zeros((p, n))
    mixed_x: list[np.ndarray] = []
    mixed_g: list[np.ndarray] = []
    status, alpha, step = "not converged", math.nan, math.inf
    for it in range(1, max_iterations + 1):
        lin = linearise(w)
        x = np.asarray(lin.x_nom, dtype=float)
        G = _ltv_state_map(np.asarray(lin.A, dtype=float), np.asarray(lin.B, dtype=float)) * scale
        Gu = G[1:, iu, :].reshape(N, N)        # rows k*n + j: u_j(k+1)
        un = x[1:, iu].reshape(-1)
        Du = Gu - np.vstack([np.zeros((n, N)), Gu[:-n]])   # u(k+1) - u(k), k = 0..p-1
        dun = un - np.concatenate([x[0, iu], un[:-n]])
        H = np.zeros((N + 1, N + 1))
        H[:N, :N] = 2.0 * smoothing * (Du.T @ Du)
        c = np.zeros(N + 1)
        c[:N] = 2.0 * smoothing * (Du.T @ dun)
        c[N] = -1.0
        A_eq = np.zeros((3 * n, N + 1))
        A_eq[:n, :N], A_eq[n:2 * n, :N], A_eq[2 * n:, :N] = G[p][iqd], G[p][iu], G[p][iq]
        A_eq[2 * n:, N] = -d
        b_eq = -np.concatenate([x[p, iqd], x[p, iu], x[p, iq] - x[0, iq]])
        A_in = np.hstack([np.vstack([Gu, -Gu]), np.zeros((2 * N, 1))])
        b_in = np.concatenate([np.tile(hi_b, p) - un, un - np.tile(lo_b, p)])
        try:
            v, _ = _solve_qp(H, c, A_eq, b_eq, A_in, b_in)
        except TrajectorySolveError as exc:
            raise TrajectorySolveError(f"optimal_move, iteration {it}: {exc}") from None
        dw = (scale * v[:N]).reshape(p, n)
        alpha = float(v[N])
        step = float(np.max(np.abs(dw)))
        target = (w + dw).reshape(-1)
        if step <= tol * float(np.max(scale)):
            w = target.reshape(p, n)
            status = "converged"
            break
        mixed_x.append(w.reshape(-1).copy())
        mixed_g.append(target)
        del mixed_x[:-ANDERSON_DEPTH - 1], mixed_g[:-ANDERSON_DEPTH - 1]
        if len(mixed_x) > 1:  # Anderson: the affine mix of the last QP targets with the smallest residual
            F = np.array(mixed_g) - np.array(mixed_x)
            gamma = np.linalg.lstsq(np.diff(F, axis=0).T, F[-1], rcond=None)[0]
            target = mixed_g[-1] - gamma @ np.diff(np.array(mixed_g), axis=0)
        w = target.reshape(p, n)
    if status != "converged":
        raise TrajectorySolveError(f"optimal_move: no convergence in {max_iterations} iterations "
                                   f"(last change of w {step:.3g} N m)")
    x = np.asarray(linearise(w).x_nom, dtype=float)
    info = {"direction": d.tolist(), "alpha": alpha, "u_max": hi.tolist(), "u_min": lo.tolist(), "margin": margin,
            "smoothing": smoothing, "iterations": it, "step": step,
            "end_velocity": float(np.max(np.abs(x[p, iqd]))), "status": status,
            "wall_time_s": time.perf_counter() - t0, "scale": 1.0}
    return DesiredTrajectory(T=T, q=x[:, iq], qd=x[:, iqd], u=x[:, iu], w=w, kind="optimal_move", info=info)


#: Column names of an arm trajectory file (:func:`write_arm_file`): q, qd, u per joint.
ARM_FILE_SIGNALS = ("q", "qd", "u")


def write_arm_file(traj: DesiredTrajectory, path: str | Path, joint_names: Sequence[str], comment: str = "") -> Path:
    """Write a several-joint trajectory as CSV: comment lines, a header ``k,q[j],...,qd[j],...,u[j],...``
    and one row per sample k = 0..p, every value with 17 significant digits (read back exactly)."""
    if traj.q.ndim != 2 or traj.qd is None or traj.u is None or len(joint_names) != traj.joints:
        raise TrajectoryConfigError("write_arm_file needs q, qd and u of every named joint")
    head = ["k"] + [f"{s}[{j}]" for s in ARM_FILE_SIGNALS for j in joint_names]
    lines = [f"# {ln}" for ln in comment.splitlines()] + [f"# sample period T = {traj.T!r} s", ",".join(head)]
    data = np.hstack([traj.q, traj.qd, traj.u])
    lines += [",".join([str(k)] + [repr(float(v)) for v in row]) for k, row in enumerate(data)]
    path = Path(path)
    path.write_text("\n".join(lines) + "\n")
    return path


def from_arm_file(path: str | Path, T: float, joint_names: Sequence[str], p: int | None = None) -> DesiredTrajectory:
    """A several-joint trajectory from the CSV of :func:`write_arm_file`: the columns of the named joints'
    q and, where present, qd and u (columns ``q[<joint>]``, ...; any order, others ignored)."""
    path = Path(path)
    T = _positive("T", T)
    if not path.is_file():
        raise TrajectoryConfigError(f"path: no such file {path}")
    header = _header(path)
    missing = [j for j in joint_names if f"q[{j}]" not in header]
    if missing:
        raise TrajectoryConfigError(f"column: {path} has no column q[{missing[0]}] (header {header})")
    arrays: dict[str, np.ndarray | None] = {
        s: np.stack([_read_samples(path, f"{s}[{j}]") for j in joint_names], axis=1)
        if all(f"{s}[{j}]" in header for j in joint_names) else None for s in ARM_FILE_SIGNALS}
    q = arrays["q"]
    assert q is not None
    if p is not None and _samples("p", p, minimum=1) + 1 != q.shape[0]:
        raise TrajectoryConfigError(f"p: {path} holds {q.shape[0]} samples q(0..p), expected p+1 = {p + 1}")
    for s, a in arrays.items():
        if a is not None and not np.all(np.isfinite(a)):
            raise TrajectoryConfigError(f"path: {path} holds non-finite {s} samples")
    return DesiredTrajectory(T=T, q=q, qd=arrays["qd"], u=arrays["u"], kind="file",
                             info={"path": str(path), "scale": 1.0})


def _header(path: Path) -> list[str]:
    for ln in path.read_text().splitlines():
        ln = ln.strip()
        if ln and not ln.startswith("#"):
            return [tok.strip() for tok in ln.split(",")]
    return []


# --------------------------------------------------------------------------- other kinds


def min_jerk(
    amplitude: float,
    T: float,
    p: int,
    duration: float | None = None,
    q0: float = 0.0,
    I: float | None = None,
    b: float | None = None,
) -> DesiredTrajectory:
    """Minimum-jerk point-to-point move ``q = q0 + amplitude (10 s^3 - 15 s^4 + 6 s^5)``,
    ``s = min(t / duration, 1)``, held after ``duration`` (s, default p T, at most p T).

    qd is analytic (rad/s).  When I and b are given, u = I q'' + b q' (N m) is the torque
    the move needs in continuous time (the lag does not change it); otherwise u is None.
    w is None (no exact ZOH input exists for an arbitrary q; see DesiredTrajectory).
    """
    amplitude = _finite("amplitude", amplitude)
    T = _positive("T", T)
    p = _samples("p", p, minimum=1)
    q0 = _finite("q0", q0)
    D = p * T if duration is None else _positive("duration", duration)
    if D > p * T * (1.0 + 1e-12):
        raise TrajectoryConfigError(f"duration ({D} s) must not exceed p*T ({p * T} s)")
    s = np.minimum(np.arange(p + 1) * T / D, 1.0)
    q = q0 + amplitude * (10 * s**3 - 15 * s**4 + 6 * s**5)
    qd = amplitude / D * (30 * s**2 - 60 * s**3 + 30 * s**4)
    u = None
    if (I is None) != (b is None):
        raise TrajectoryConfigError("give both I and b for the torque, or neither")
    if I is not None:
        qdd = amplitude / D**2 * (60 * s - 180 * s**2 + 120 * s**3) * (s < 1.0)
        u = _positive("I", I) * qdd + _positive("b", b) * qd
    info = {"amplitude": amplitude, "duration": D, "scale": 1.0}
    return DesiredTrajectory(T=T, q=q, qd=qd, u=u, kind="min_jerk", info=info)


def _read_samples(path: Path, column: int | str) -> np.ndarray:
    if path.suffix.lower() == ".npy":
        data = np.load(path, allow_pickle=False)
        if data.ndim == 1:
            if column not in (0, "0"):
                raise TrajectoryConfigError(f"column: {path} holds one column, got {column!r}")
            return data.astype(float)
        if data.ndim != 2 or not isinstance(column, int):
            raise TrajectoryConfigError(f"column: use an integer column of a 1-D/2-D array in {path}")
        if not 0 <= column < data.shape[1]:
            raise TrajectoryConfigError(f"column: {column} out of range for {path} ({data.shape[1]} columns)")
        return data[:, column].astype(float)
    lines = [ln.strip() for ln in path.read_text().splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith("#")]
    if not lines:
        raise TrajectoryConfigError(f"path: {path} holds no samples")
    header: list[str] | None = None
    try:
        [float(tok) for tok in lines[0].split(",")]
    except ValueError:
        header = [tok.strip() for tok in lines[0].split(",")]
        lines = lines[1:]
    if isinstance(column, str):
        if header is None or column not in header:
            raise TrajectoryConfigError(f"column: {column!r} not in the header of {path} ({header})")
        col = header.index(column)
    else:
        col = column
    try:
        rows = [[float(tok) for tok in ln.split(",")] for ln in lines]
    except ValueError as exc:
        raise TrajectoryConfigError(f"path: {path} has a non-numeric sample ({exc})") from None
    if any(not 0 <= col < len(r) for r in rows):
        raise TrajectoryConfigError(f"column: {column!r} out of range in {path}")
    return np.array([r[col] for r in rows])


def from_file(path: str | Path, T: float, p: int | None = None, column: int | str = 0) -> DesiredTrajectory:
    """q(0..p) (rad) from a .npy array or a comma-separated text file.

    The file holds p+1 samples q(0..p) (one column, or pick one by index or by header
    name with ``column``; lines starting with '#' are comments).  If p is given the
    length must match.  qd, u and w are None.
    """
    path = Path(path)
    T = _positive("T", T)
    if not isinstance(column, (int, str)) or isinstance(column, bool):
        raise TrajectoryConfigError(f"column must be an integer or a header name, got {column!r}")
    if not path.is_file():
        raise TrajectoryConfigError(f"path: no such file {path}")
    q = _read_samples(path, column)
    if q.size < 2:
        raise TrajectoryConfigError(f"path: {path} must hold at least 2 samples, got {q.size}")
    if p is not None and _samples("p", p, minimum=1) + 1 != q.size:
        raise TrajectoryConfigError(f"p: {path} holds {q.size} samples q(0..p), expected p+1 = {p + 1}")
    if not np.all(np.isfinite(q)):
        raise TrajectoryConfigError(f"path: {path} contains non-finite samples")
    return DesiredTrajectory(T=T, q=q, kind="file", info={"path": str(path), "scale": 1.0})


# --------------------------------------------------------------------------- config

_PLANT_KEYS = ("I", "b", "tau", "T", "p", "u_max")
_KIND_KEYS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # kind: (required, optional) -- plant keys may come from the plant dict instead
    "optimal_rotation": (("I", "b", "tau", "T", "p", "u_max"), ("smoothing", "margin", "peak_torque")),
    "min_jerk": (("amplitude", "T", "p"), ("duration", "q0", "I", "b", "peak_torque")),
    "file": (("path", "T"), ("p", "column")),
}


def from_config(
    cfg: Mapping[str, Any],
    plant: Mapping[str, Any] | None = None,
    base_dir: str | Path | None = None,
) -> DesiredTrajectory:
    """Build a desired trajectory from a YAML-able dict.

    ``cfg["kind"]`` is one of ``optimal_rotation`` (keys u_max, smoothing, margin,
    peak_torque), ``min_jerk`` (amplitude, duration, q0, peak_torque) or ``file`` (path,
    column).  Plant keys I, b, tau, T, p (and u_max) may sit in ``cfg``, in
    ``cfg["plant"]`` or in the separate ``plant`` dict (other keys of a plant dict are
    ignored, so a shared plant YAML can be passed as is); a key given twice with
    different values is an error.  ``peak_torque`` (N m) scales the result with
    :func:`scaled` so that max_k |u(k)| equals it.  A relative ``path`` is resolved
    against ``base_dir`` (default: the working directory).

    Raises TrajectoryConfigError (a ValueError) naming the missing, unknown or bad key.
    """
    if not isinstance(cfg, Mapping):
        raise TrajectoryConfigError(f"trajectory config must be a mapping, got {type(cfg).__name__}")
    kind = cfg.get("kind")
    if kind not in _KIND_KEYS:
        raise TrajectoryConfigError(f"kind: must be one of {sorted(_KIND_KEYS)}, got {kind!r}")
    required, optional = _KIND_KEYS[kind]

    merged: dict[str, Any] = {}
    sources: list[tuple[str, Mapping[str, Any]]] = []
    for label, src in (("plant", plant), ("cfg.plant", cfg.get("plant"))):
        if src is None:
            continue
        if not isinstance(src, Mapping):
            raise TrajectoryConfigError(f"{label} must be a mapping, got {type(src).__name__}")
        sources.append((label, {k: v for k, v in src.items() if k in _PLANT_KEYS}))
    own = {k: v for k, v in cfg.items() if k not in ("kind", "plant")}
    unknown = sorted(set(own) - set(required) - set(optional))
    if unknown:
        raise TrajectoryConfigError(
            f"unknown key {unknown[0]!r} for kind {kind!r}; allowed: {sorted(set(required) | set(optional))}"
        )
    sources.append(("cfg", own))
    for label, src in sources:
        for key, val in src.items():
            if key in merged and merged[key] != val:
                raise TrajectoryConfigError(f"{key}: conflicting values {merged[key]!r} and {val!r} ({label})")
            merged[key] = val
    missing = [k for k in required if k not in merged]
    if missing:
        raise TrajectoryConfigError(f"missing key {missing[0]!r} for kind {kind!r}")

    if kind == "optimal_rotation":
        traj = optimal_rotation(
            merged["I"], merged["b"], merged["tau"], merged["T"], merged["p"], merged["u_max"],
            smoothing=merged.get("smoothing", DEFAULT_SMOOTHING), margin=merged.get("margin", 0.0),
        )
    elif kind == "min_jerk":
        traj = min_jerk(
            merged["amplitude"], merged["T"], merged["p"], duration=merged.get("duration"),
            q0=merged.get("q0", 0.0), I=merged.get("I"), b=merged.get("b"),
        )
    else:
        path = merged["path"]
        if not isinstance(path, (str, Path)):
            raise TrajectoryConfigError(f"path must be a string, got {path!r}")
        path = Path(path)
        if not path.is_absolute() and base_dir is not None:
            path = Path(base_dir) / path
        traj = from_file(path, merged["T"], p=merged.get("p"), column=merged.get("column", 0))

    if "peak_torque" in merged:
        target = _positive("peak_torque", merged["peak_torque"])
        if traj.u is None:
            raise TrajectoryConfigError(f"peak_torque: kind {kind!r} without I and b has no torque to scale")
        peak = traj.peak_torque()
        if peak == 0.0:
            raise TrajectoryConfigError("peak_torque: the trajectory has zero torque")
        traj = scaled(traj, target / peak)
    return traj
