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
  CSV or NPY file; :func:`from_config` -- any of these from a YAML-able dict.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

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


def _frozen(a: np.ndarray | None, n: int, name: str) -> np.ndarray | None:
    if a is None:
        return None
    a = np.array(a, dtype=float).reshape(-1)
    if a.size != n:
        raise TrajectoryConfigError(f"{name} must have {n} samples, got {a.size}")
    if not np.all(np.isfinite(a)):
        raise TrajectoryConfigError(f"{name} contains non-finite values")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class DesiredTrajectory:
    """A desired trajectory sampled at ``k = 0..p`` (arrays are read-only).

    Attributes:
        T: sample period, s.
        q: angle q(0..p), rad, shape (p+1,).
        qd: angular velocity, rad/s, (p+1,), or None when not known.
        u: actuator torque at the samples, N m, (p+1,), or None when not known.
        w: controller output (ZOH input) w(0..p-1), N m, (p,), or None: only trajectories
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
        q = np.array(self.q, dtype=float).reshape(-1)
        if q.size < 2:
            raise TrajectoryConfigError(f"q must have at least 2 samples, got {q.size}")
        n = q.size
        object.__setattr__(self, "q", _frozen(q, n, "q"))
        object.__setattr__(self, "qd", _frozen(self.qd, n, "qd"))
        object.__setattr__(self, "u", _frozen(self.u, n, "u"))
        object.__setattr__(self, "w", _frozen(self.w, n - 1, "w"))
        object.__setattr__(self, "info", MappingProxyType(dict(self.info)))

    @property
    def p(self) -> int:
        """Number of tracked samples (q has p+1 samples)."""
        return self.q.size - 1

    @property
    def k(self) -> np.ndarray:
        """Sample indices 0..p, shape (p+1,)."""
        return np.arange(self.p + 1)

    @property
    def t(self) -> np.ndarray:
        """Sample times k T, s, shape (p+1,)."""
        return self.k * self.T

    def y_desired(self) -> np.ndarray:
        """The tracked output y*(1..p) = q(1..p), rad, shape (p,)."""
        return self.q[1:].copy()

    def peak_torque(self) -> float:
        """max_k |u(k)| over the samples, N m (raises if u is unknown)."""
        if self.u is None:
            raise TrajectoryConfigError(f"trajectory of kind {self.kind!r} has no torque u")
        return float(np.max(np.abs(self.u)))

    def fraction_at_limit(self, u_max: float, rel_tol: float = AT_LIMIT_REL_TOL) -> float:
        """Fraction of the samples k = 1..p with |u(k)| >= (1 - rel_tol) u_max."""
        if self.u is None:
            raise TrajectoryConfigError(f"trajectory of kind {self.kind!r} has no torque u")
        u_max = _positive("u_max", u_max)
        return float(np.mean(np.abs(self.u[1:]) >= (1.0 - rel_tol) * u_max))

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


def _clarabel_solve(
    P: np.ndarray, c: np.ndarray, A_eq: np.ndarray, A_in: np.ndarray, b_in: np.ndarray
) -> tuple[np.ndarray, np.ndarray, Any]:
    """min 1/2 x'Px + c'x  s.t.  A_eq x = 0, A_in x <= b_in; returns (x, z, solution)."""
    import clarabel

    A = sp.csc_matrix(np.vstack([A_eq, A_in]))
    rhs = np.concatenate([np.zeros(A_eq.shape[0]), b_in])
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.max_iter = 200
    settings.tol_gap_abs = 1e-12
    settings.tol_gap_rel = 1e-12
    settings.tol_feas = 1e-12
    settings.tol_ktratio = 1e-10
    cones = [clarabel.ZeroConeT(A_eq.shape[0]), clarabel.NonnegativeConeT(A_in.shape[0])]
    solver = clarabel.DefaultSolver(sp.triu(sp.csc_matrix(P)).tocsc(), c, A, rhs, cones, settings)
    sol = solver.solve()
    if sol.status != clarabel.SolverStatus.Solved:
        raise TrajectorySolveError(f"clarabel status {sol.status} after {sol.iterations} iterations")
    return np.array(sol.x), np.array(sol.z), sol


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
    normalised cost; a status other than Solved raises :class:`TrajectorySolveError`.
    Against an exact active-set KKT solve, w agrees to about 1e-9 relative.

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
    v, _, sol = _clarabel_solve(P, c, A_eq, A_in, np.ones(2 * p))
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
        "status": str(sol.status),
        "iterations": int(sol.iterations),
        "solve_time_s": float(sol.solve_time),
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
