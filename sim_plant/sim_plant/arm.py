"""An n-link planar arm under per-joint digital control with saturating actuators (ROS-free).

The several-joint counterpart of :mod:`sim_plant.physics` (whose one-link plant stays the
default): the same actuator (first-order lag, clamped integrator, :class:`~sim_plant.physics._Interval`),
the same digital controllers (:class:`~sim_plant.physics._Controller`, one per joint) and
the same sample alignment, around coupled rigid-body mechanics::

    M(q) q'' + c(q, q') + g(q) + B q' = u            (c(q, q') = C(q, q') q')

Links. Link i (i = 1..n) has mass m_i, length l_i, its centre of mass at l_ci from its
joint along the link and inertia I_i about that centre; joint i turns link i relative to
link i - 1 (q_i, rad), so the absolute angle of link i is theta_i = q_1 + ... + q_i. With
L[i, a] = l_a (a < i), l_ci (a = i), 0 (a > i) the centre of mass of link i sits at
sum_a L[i, a] (sin theta_a, -cos theta_a), and the Lagrangian gives, in absolute angles::

    Mt[a, b] = W[a, b] cos(theta_a - theta_b) + I_a delta_ab,   W = L' diag(m) L
    ct[a]    = sum_b W[a, b] sin(theta_a - theta_b) theta_b'^2
    gt[a]    = g G_a sin(theta_a),                              G_a = sum_i m_i L[i, a]

and in joint angles (theta = S q, S lower-triangular ones) M = S' Mt S, c = S' ct,
g(q) = S' gt. Angles are measured from the direction of gravity, so with one link the
equation is the one-link plant's ``I q'' + b q' = u - m g l_c sin(q)`` (I = I_1 + m l_c^2).
``gravity`` = 0, the default, is a horizontal arm (gravity along the joint axes, doing no
work): the coupling is inertial only, and the rest position is an equilibrium for any q0.

Integration: classical RK4 on (q, q') with ``substeps`` fixed steps per sample, the torque
u(t) of every joint taken from the actuator's closed form on the interval (exact, the
clamp included); a substep that contains a joint's clamp instant is split there, so each
RK4 stage sees a smooth torque. A fixed-step method, not scipy's adaptive solver, for two
reasons: a trial is then a smooth, deterministic function of the reference, so that
:func:`linearise` (which differentiates exactly this map) predicts small changes to
O(eps^2) with nothing of an adaptive step-size choice in the residual; and the cost of a
trial is fixed (p * substeps * 4 evaluations of the dynamics). Against scipy's DOP853 at
rtol 1e-13 on the whole closed loop it converges at fourth order and agrees to 8e-11 of the
motion at the default 10 substeps per 10 ms sample (tests/core/test_arm.py); with B = 0 and
u = 0 the energy drifts by 5e-11 of itself over 1 s.

Linearisation (:func:`linearise`): the sampled closed loop x(k+1) = F_k(x(k), r(k)) of every
joint's controller, lag (without its clamp: the model the ILC uses, whose torques stay
inside the limits, where the clamp does nothing) and the mechanics, differentiated along
a nominal run by the complex step: F_k is evaluated once per sample on a batch of complex
perturbations of every state and reference component, so A[k] and B[k] are the exact
Jacobians of the RK4 map to rounding (no differencing error).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
from numpy.typing import ArrayLike

from ilc_qp_ros_msgs_py.fields import FieldSpec, check_value, coerce, param, specs_of

from .params import ParameterError, PlantParams, _unwrap, param_specs
from .physics import SATURATION_RTOL, InvalidReferenceError, Plant, TrialResult, _Controller, _Interval

__all__ = [
    "ArmLinearisation",
    "ArmParams",
    "ArmPlant",
    "ArmTrialResult",
    "Dynamics",
    "LINKS_SPEC",
    "arm_param_specs",
    "check_arm_reference",
    "ideal_reference",
    "linearise",
    "load_params",
    "params_from_dict",
    "simulate_arm",
]

_PLANT = param_specs()
_F64_MAX = 1e12


def _shared(name: str) -> Any:
    """A parameter the arm shares with the one-link plant, declared once there."""
    s = _PLANT[name]
    return param(s.default, s.description, s.unit, s.low, s.high, s.choices, s.read_only)


def _per_joint(name: str, default: tuple, description: str | None = None) -> Any:
    """A one-link plant parameter held once per joint (a list of n entries, range as there)."""
    s = _PLANT[name]
    return param(tuple(default), "per joint: " + (description or s.description), s.unit, s.low, s.high,
                 s.choices, s.read_only)


def _arm(default: Any, description: str, unit: str = "", low: Any = None, high: Any = None,
         read_only: bool = False) -> Any:
    return param(default, description, unit, low, high, (), read_only)


#: The node's ``links`` parameter: 0 runs the one-link plant (:class:`PlantParams`), n >= 1 this arm.
LINKS_SPEC = FieldSpec(
    name="links", field="links", type=int, default=0, low=0, high=64, read_only=True,
    description="0: the one-link robot of Eq. (46) (default.yaml's parameters); n >= 1: an n-link planar arm "
                "whose per-joint parameters are lists of n entries (two_link.yaml)")


@dataclass(frozen=True)
class ArmParams:
    """All parameters of the n-link arm; defaults are the two-link scenario (config/two_link.yaml).

    Per-joint parameters are tuples of ``links`` entries (YAML lists); a list of another
    length is refused naming the parameter. Units are SI: rad, s, N m, kg, m, kg m^2.
    """

    links: int = _arm(2, "number of links and joints n; every per-joint list has n entries", "", 1, 64,
                      read_only=True)
    joint_names: tuple[str, ...] = _arm(("shoulder", "elbow"), "per joint: name in sensor_msgs/JointState",
                                        read_only=True)
    # links
    mass: tuple[float, ...] = _arm((20.0, 10.0), "per link: mass", "kg", 1e-9, _F64_MAX)
    length: tuple[float, ...] = _arm((1.0, 0.8), "per link: length, joint to the next joint", "m", 1e-9, _F64_MAX)
    com: tuple[float, ...] = _arm((0.5, 0.4), "per link: distance from its joint to its centre of mass, along "
                                              "the link (0..length)", "m", 0.0, _F64_MAX)
    inertia: tuple[float, ...] = _arm((1.0 * 20.0 / 12.0, 0.64 * 10.0 / 12.0),
                                      "per link: moment of inertia about its centre of mass", "kg m^2",
                                      1e-9, _F64_MAX)
    gravity: float = _arm(0.0, "gravitational acceleration in the plane of motion (angles are measured from "
                               "its direction); 0 = a horizontal arm", "m/s^2", 0.0, 1e3)
    b: tuple[float, ...] = _per_joint("b", (1.0, 0.5))
    # actuators
    tau: tuple[float, ...] = _per_joint("tau", (0.02, 0.02))
    u_max: tuple[float, ...] = _per_joint("u_max", (140.0, 40.0))
    u_min: tuple[float, ...] = _per_joint("u_min", (-140.0, -40.0))
    # digital controllers
    controller: tuple[str, ...] = _per_joint("controller", ("p_rate", "p_rate"))
    Kp: tuple[float, ...] = _per_joint("Kp", (2700.0, 210.0))
    Kv: tuple[float, ...] = _per_joint("Kv", (0.14, 0.14))
    Kd: tuple[float, ...] = _per_joint("Kd", (0.0, 0.0))
    Ki: tuple[float, ...] = _per_joint("Ki", (0.0, 0.0))
    T: float = _shared("T")
    p: int = _shared("p")
    substeps: int = _shared("substeps")
    # state at the start of every trial
    q0: tuple[float, ...] = _per_joint("q0", (0.0, 0.0))
    qd0: tuple[float, ...] = _per_joint("qd0", (0.0, 0.0))
    u0: tuple[float, ...] = _per_joint("u0", (0.0, 0.0))
    # measurement and node behaviour, as the one-link plant's
    noise_std: float = _shared("noise_std")
    noise_seed: int = _shared("noise_seed")
    real_time_factor: float = _shared("real_time_factor")
    repeat_period: float = _shared("repeat_period")
    joint_states_rate: float = _shared("joint_states_rate")
    wait_for_observers: int = _shared("wait_for_observers")
    mode: str = param("trial", "trial: one whole trial per reference on ilc/reference, from the reset state, "
                               "and a trial record (the arm runs in trial mode only)", "", choices=("trial",))

    def __post_init__(self) -> None:
        self.validate()

    # ------------------------------------------------------------------ construction

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, base: "ArmParams | None" = None,
                  ignore_unknown: bool = False) -> "ArmParams":
        """Build from a flat mapping or a ROS params-file mapping (as :meth:`PlantParams.from_dict`)."""
        flat = _unwrap(data)
        specs = arm_param_specs()
        unknown = sorted(set(flat) - set(specs))
        if unknown and not ignore_unknown:
            raise ParameterError(unknown[0], f"unknown arm parameter (known: {sorted(specs)})")
        values = dataclasses.asdict(base) if base is not None else {}
        for key, value in flat.items():
            if key in specs:
                values[key] = coerce(specs[key], value, ParameterError)
        return cls(**values)

    def replace(self, **changes: Any) -> "ArmParams":
        """A validated copy with some fields changed (types coerced as in from_dict)."""
        return ArmParams.from_dict(changes, base=self)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    # ------------------------------------------------------------------ derived values

    @property
    def n(self) -> int:
        """Joints (= links)."""
        return self.links

    @property
    def duration(self) -> float:
        return self.p * self.T

    def joint(self, name: str) -> np.ndarray:
        """A per-joint parameter as a float array (n,)."""
        return np.asarray(getattr(self, name), dtype=float)

    # ------------------------------------------------------------------ validation

    def validate(self) -> None:
        """Check types, list lengths, per-entry ranges and cross-parameter conditions.

        Raises:
            ParameterError: naming the first offending parameter.
        """
        specs = arm_param_specs()
        for name, spec in specs.items():
            check_value(spec, getattr(self, name), ParameterError)
        n = self.links
        for name, spec in specs.items():
            if spec.type is not tuple:
                continue
            values = getattr(self, name)
            if len(values) != n:
                raise ParameterError(name, f"has {len(values)} entr{'y' if len(values) == 1 else 'ies'}, "
                                           f"expected {n}: one per joint (links = {n})")
            item = spec.item
            assert item is not None  # an array parameter has its element type
            one = dataclasses.replace(spec, type=item, item=None, default=values[0])
            for j, v in enumerate(values):
                def entry(_: str, why: str, j: int = j, name: str = name) -> ParameterError:
                    return ParameterError(name, f"entry {j} ({self._label(j)}): {why}")

                check_value(one, v, entry)
        names = [s.strip() for s in self.joint_names]
        if any(not s for s in names):
            raise ParameterError("joint_names", "must not hold an empty name")
        if len(set(names)) != n:
            raise ParameterError("joint_names", f"must be distinct, got {list(self.joint_names)}")
        for j in range(n):
            if not self.com[j] <= self.length[j]:
                raise ParameterError("com", f"entry {j} ({self._label(j)}): {self.com[j]} m lies beyond the "
                                            f"link's length {self.length[j]} m")
            if not self.u_min[j] < self.u_max[j]:
                raise ParameterError("u_min", f"entry {j} ({self._label(j)}): must be below u_max "
                                              f"({self.u_min[j]} >= {self.u_max[j]})")
            if not self.u_min[j] <= self.u0[j] <= self.u_max[j]:
                raise ParameterError("u0", f"entry {j} ({self._label(j)}): initial torque {self.u0[j]} is outside "
                                           f"the limits [{self.u_min[j]}, {self.u_max[j]}]")
        # RK4 is stable for h*|lambda| < ~2.78: keep margin on the fastest damping rate b_j / M_jj
        dyn = Dynamics(self)
        M, _ = dyn.terms(np.asarray(self.q0, float), np.zeros(n))
        rate = float(np.max(self.joint("b") / np.diag(M)))
        h = self.T / self.substeps
        if h * rate > 2.0:
            raise ParameterError("substeps", f"rk4 step T/substeps = {h:g} s is too long for the damping rate "
                                             f"{rate:g} 1/s (need h*rate <= 2); raise substeps to at least "
                                             f"{math.ceil(self.T * rate / 2.0)}")

    def _label(self, j: int) -> str:
        names = self.joint_names
        return names[j] if isinstance(names, tuple) and j < len(names) else f"joint {j + 1}"


def arm_param_specs() -> dict[str, FieldSpec]:
    """Metadata of every arm parameter, in declaration order, keyed by name."""
    return specs_of(ArmParams)


def params_from_dict(data: Mapping[str, Any], *, ignore_unknown: bool = False) -> PlantParams | ArmParams:
    """The plant a parameter mapping describes: :class:`ArmParams` when it sets ``links`` >= 1,
    else the one-link :class:`PlantParams` (``links`` absent or 0), as the node decides."""
    flat = _unwrap(data)
    links = flat.get("links", 0)
    if isinstance(links, bool) or not isinstance(links, int):
        raise ParameterError("links", f"must be int, got {type(links).__name__} {links!r}")
    if links == 0:
        return PlantParams.from_dict({k: v for k, v in flat.items() if k != "links"}, ignore_unknown=ignore_unknown)
    return ArmParams.from_dict(flat, ignore_unknown=ignore_unknown)


def load_params(path: str | Path, *, ignore_unknown: bool = False) -> PlantParams | ArmParams:
    """Load a plant parameter file (ROS params-file or flat): the arm or the one-link plant."""
    import yaml

    data = yaml.safe_load(Path(path).read_text())
    return params_from_dict(data or {}, ignore_unknown=ignore_unknown)


# ---------------------------------------------------------------------- rigid-body dynamics


class Dynamics:
    """M(q), c(q, q') + g(q) and the forward dynamics of the arm (module docstring).

    Every method takes arrays with any leading batch dimensions (..., n) and works on
    complex numbers too (for the complex-step linearisation).
    """

    def __init__(self, params: ArmParams) -> None:
        n = params.links
        m, length, lc, inertia = (np.asarray(getattr(params, k), dtype=float) for k in
                                  ("mass", "length", "com", "inertia"))
        L = np.tril(np.broadcast_to(length, (n, n)), -1) + np.diag(lc)
        self.n = n
        self.W = L.T @ (m[:, None] * L)
        self.I = np.diag(inertia)
        self.G = params.gravity * (m @ L)
        self.S = np.tril(np.ones((n, n)))
        self.b = np.asarray(params.b, dtype=float)

    def terms(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M(q) (..., n, n), c(q, q') + g(q) (..., n)) in joint coordinates."""
        th = np.cumsum(q, axis=-1)
        om = np.cumsum(v, axis=-1)
        d = th[..., :, None] - th[..., None, :]
        Mt = self.W * np.cos(d) + self.I
        ht = np.einsum("...ab,...b->...a", self.W * np.sin(d), om * om) + self.G * np.sin(th)
        M = self.S.T @ Mt @ self.S
        return M, np.einsum("ba,...b->...a", self.S, ht)

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q), (..., n, n), symmetric positive definite."""
        return self.terms(q, np.zeros_like(q))[0]

    def energy(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Kinetic plus potential energy 1/2 q'' M(q) q' - g sum_a G_a cos(theta_a), J."""
        M = self.mass_matrix(q)
        th = np.cumsum(q, axis=-1)
        return 0.5 * np.einsum("...a,...ab,...b->...", v, M, v) - np.sum(self.G * np.cos(th), axis=-1)

    def accel(self, q: np.ndarray, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        """q'' = M(q)^-1 (u - c(q, q') - g(q) - B q'), (..., n)."""
        M, h = self.terms(q, v)
        return np.linalg.solve(M, (u - h - self.b * v)[..., None])[..., 0]


def _rk4(accel: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray], torque: Callable[[float], np.ndarray],
         q: np.ndarray, v: np.ndarray, points: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """RK4 steps of q' = v, v' = accel(q, v, torque(s)) from points[0] to points[-1]."""
    for s0, s1 in zip(points[:-1], points[1:], strict=True):
        h = s1 - s0
        sm = s0 + 0.5 * h
        um = torque(sm)
        k1q, k1v = v, accel(q, v, torque(s0))
        k2q, k2v = v + 0.5 * h * k1v, accel(q + 0.5 * h * k1q, v + 0.5 * h * k1v, um)
        k3q, k3v = v + 0.5 * h * k2v, accel(q + 0.5 * h * k2q, v + 0.5 * h * k2v, um)
        k4q, k4v = v + h * k3v, accel(q + h * k3q, v + h * k3v, torque(s1))
        q = q + h / 6.0 * (k1q + 2.0 * k2q + 2.0 * k3q + k4q)
        v = v + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v)
    return q, v


def _grid(params: ArmParams | PlantParams) -> list[float]:
    """The substep grid of one interval, 0 .. T (as the one-link plant's rk4)."""
    h = params.T / params.substeps
    return [0.0] + [j * h for j in range(1, params.substeps)] + [params.T]


def _controllers(params: ArmParams) -> list[_Controller]:
    return [_Controller(params.controller[j], params.Kp[j], params.Kv[j], params.Kd[j], params.Ki[j], params.T)
            for j in range(params.links)]


# ---------------------------------------------------------------------- trial


@dataclass(frozen=True, eq=False)
class ArmTrialResult(TrialResult):
    """One trial of the arm; a :class:`~sim_plant.physics.TrialResult` with a joint axis
    (its fields, peaks and clamp count; ``intersample`` is None).

    Shapes: S = p + 1 samples k = 0..p, n joints. ``t`` (S,) s; ``reference`` (p, n);
    ``position``, ``measured``, ``velocity``, ``applied_torque``, ``demanded_torque`` (S, n);
    ``command`` (p, n) the controller outputs w(k); ``saturated`` (S, n) bool per joint
    (as the one-link plant's flags).
    """

    @property
    def joints(self) -> int:
        return int(self.reference.shape[1])


def check_arm_reference(reference: ArrayLike, p: int, n: int) -> np.ndarray:
    """r as a float (p, n) array (from (p, n) or time-major (p*n,)), or raise InvalidReferenceError."""
    try:
        r = np.asarray(reference, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidReferenceError(f"reference is not numeric: {exc}") from None
    if r.ndim == 1 and r.size == p * n:
        r = r.reshape(p, n)
    if r.shape != (p, n):
        raise InvalidReferenceError(f"reference must have shape ({p}, {n}) or ({p * n},), got {r.shape}")
    bad = ~np.isfinite(r)
    if bad.any():
        k, j = (int(i) for i in np.argwhere(bad)[0])
        raise InvalidReferenceError(f"reference holds {int(bad.sum())} non-finite value(s); first at sample {k}, "
                                    f"joint {j}: {r[k, j]!r}")
    return r.copy()


def simulate_arm(params: ArmParams, reference: ArrayLike, *, noise: ArrayLike | None = None) -> ArmTrialResult:
    """Run one trial of the arm from the reset state; a pure, deterministic function.

    Args:
        params: the arm. reference: r(0..p-1) per joint, (p, n) or time-major (p*n,), rad
            (N m for a joint under ``open_loop``). noise: position-measurement noise (p+1, n),
            rad, or None.

    Raises:
        InvalidReferenceError: wrong shape or non-finite reference.
    """
    P = params
    p, n, T = P.p, P.links, P.T
    r = check_arm_reference(reference, p, n)
    if noise is None:
        nz = np.zeros((p + 1, n))
    else:
        nz = np.asarray(noise, dtype=np.float64)
        if nz.shape != (p + 1, n) or not np.all(np.isfinite(nz)):
            raise ValueError(f"noise must be a finite array of shape ({p + 1}, {n}), got {nz.shape}")
    dyn = Dynamics(P)
    ctrls = _controllers(P)
    tau, lo, hi = P.joint("tau"), P.joint("u_min"), P.joint("u_max")
    a_T = np.exp(-T / tau)
    sat_scale = np.maximum(np.maximum(np.abs(lo), np.abs(hi)), 1.0)
    grid = _grid(P)
    out = {k: np.empty((p + 1, n)) for k in ("q", "v", "u", "ud")}
    w_out = np.empty((p, n))
    sat = np.zeros((p + 1, n), dtype=bool)
    q, v = P.joint("q0"), P.joint("qd0")
    u, ud = P.joint("u0"), P.joint("u0")
    for k in range(p):
        out["q"][k], out["v"][k], out["u"][k], out["ud"][k] = q, v, u, ud
        y = q + nz[k]
        w = np.array([c.output(float(r[k, j]), float(y[j])) for j, c in enumerate(ctrls)])
        w_out[k] = w
        ivs = [_Interval(float(w[j]), float(u[j]), T, float(tau[j]), float(lo[j]), float(hi[j])) for j in range(n)]
        clamps = sorted({iv.t_clamp for iv in ivs if 0.0 < iv.t_clamp < T})
        points = sorted(set(grid) | set(clamps)) if clamps else grid
        def torque(s: float, ivs: list[_Interval] = ivs) -> np.ndarray:
            return np.array([iv.u(s) for iv in ivs])

        q, v = _rk4(dyn.accel, torque, q, v, points)
        for j, iv in enumerate(ivs):
            sat[k + 1, j] = iv.limit is not None and iv.t_clamp < T and iv.excess > SATURATION_RTOL * sat_scale[j]
        u = np.array([iv.u_end for iv in ivs])
        ud = w + (ud - w) * a_T
    out["q"][p], out["v"][p], out["u"][p], out["ud"][p] = q, v, u, ud
    return ArmTrialResult(t=np.arange(p + 1) * T, reference=r, position=out["q"], measured=out["q"] + nz,
                          velocity=out["v"], applied_torque=out["u"], demanded_torque=out["ud"], command=w_out,
                          saturated=sat)


def ideal_reference(params: ArmParams, position: ArrayLike, command: ArrayLike) -> np.ndarray:
    """The reference (p, n) under which the arm's controllers put out ``command`` (p, n) while
    the joints follow ``position`` (p+1, n) (noise-free), so that a trial reproduces a run whose
    controller outputs were ``command`` (e.g. one simulated under ``open_loop``) exactly.

    Each controller is affine in r(k) given its memory and y(k): r(k) solves w(k) = ctrl(r, y(k))
    (its gain on r read off the controller itself, then the controller advanced with that r).
    """
    P = params
    q = np.asarray(position, dtype=float)
    w = np.asarray(command, dtype=float)
    if q.shape != (P.p + 1, P.links) or w.shape != (P.p, P.links):
        raise ValueError(f"position must be ({P.p + 1}, {P.links}) and command ({P.p}, {P.links}), "
                         f"got {q.shape} and {w.shape}")
    r = np.empty((P.p, P.links))
    for j, c in enumerate(_controllers(P)):
        for k in range(P.p):
            probe = [_Controller(c.kind, c.Kp, c.Kv, c.Kd, c.Ki, c.T) for _ in range(2)]
            for pr in probe:
                pr._prev, pr._sum = c._prev, c._sum
            w0 = probe[0].output(0.0, q[k, j])
            gain = probe[1].output(1.0, q[k, j]) - w0
            if gain == 0.0:
                raise ValueError(f"joint {P.joint_names[j]}: the controller does not act on the reference (Kp = 0)")
            r[k, j] = (w[k, j] - w0) / gain
            c.output(r[k, j], q[k, j])
    return r


class ArmPlant(Plant):
    """The arm across trials: parameters plus a seeded measurement-noise stream (as :class:`Plant`)."""

    def __init__(self, params: ArmParams | None = None) -> None:
        super().__init__(params if params is not None else ArmParams())  # type: ignore[arg-type]

    def run_trial(self, reference: ArrayLike, *,
                  record_intersample: bool = False) -> ArmTrialResult:
        """Reset the state, run r (p, n), return the :class:`ArmTrialResult` (no intersample record)."""
        if record_intersample:
            raise ValueError("the arm records no intersample values")
        P: ArmParams = self.params  # type: ignore[assignment]
        noise = None
        if P.noise_std > 0.0:
            noise = self._rng.normal(0.0, P.noise_std, size=(P.p + 1, P.links))
        result = simulate_arm(P, reference, noise=noise)
        self.trials_run += 1
        return result


# ---------------------------------------------------------------------- linearisation


@dataclass(frozen=True, eq=False)
class ArmLinearisation:
    """The sampled closed loop linearised along a nominal run (the multi-joint contract, item 2).

    Deviations from the nominal run: x[k+1] = A[k] x[k] + B[k] dr[k], dy[k] = Cy[k] x[k]
    (joint angles), dz[k] = Cz[k] x[k] + Dz[k] dr[k] (applied actuator torques; Dz = 0: the
    actuators lag), x[0] = 0 (the reset state does not depend on r).

    Attributes:
        A (p, nx, nx), B (p, nx, n), Cy (p+1, n, nx), Cz (p+1, n, nx), Dz (p+1, n, n).
        x_nom (p+1, nx), y_nom (p+1, n), z_nom (p+1, n): the nominal run from rest (without
        the clamp). dt: T, s. state_names: the nx state components, in order:
        q, qd, u per joint, then each controller's memory (y(k-1) for p_rate, e(k-1) for
        pd and pid, the error sum for pid).
    """

    A: np.ndarray
    B: np.ndarray
    Cy: np.ndarray
    Cz: np.ndarray
    Dz: np.ndarray
    x_nom: np.ndarray
    y_nom: np.ndarray
    z_nom: np.ndarray
    dt: float
    state_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        for name in ("A", "B", "Cy", "Cz", "Dz", "x_nom", "y_nom", "z_nom"):
            a = np.ascontiguousarray(getattr(self, name), dtype=float)
            a.flags.writeable = False
            object.__setattr__(self, name, a)

    @property
    def p(self) -> int:
        return int(self.A.shape[0])

    @property
    def nx(self) -> int:
        return int(self.A.shape[1])

    def simulate(self, dr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dy (p+1, n), dz (p+1, n)) of the linear model for a reference change dr (p, n)."""
        dr = np.asarray(dr, dtype=float).reshape(self.p, -1)
        x = np.zeros(self.nx)
        dy = np.empty((self.p + 1, self.Cy.shape[1]))
        dz = np.empty((self.p + 1, self.Cz.shape[1]))
        for k in range(self.p + 1):
            dy[k] = self.Cy[k] @ x
            dz[k] = self.Cz[k] @ x + (self.Dz[k] @ dr[k] if k < self.p else 0.0)
            if k < self.p:
                x = self.A[k] @ x + self.B[k] @ dr[k]
        return dy, dz


#: Size of the imaginary step of the complex-step derivative (any tiny value gives the same digits).
_COMPLEX_STEP = 1e-30


def _state_layout(params: ArmParams) -> tuple[tuple[str, ...], list[int | None], list[int | None]]:
    """State names and, per joint, the index of its controller's memory and error sum (None: none)."""
    n, names = params.links, params.joint_names
    labels = [f"q[{j}]" for j in names] + [f"qd[{j}]" for j in names] + [f"u[{j}]" for j in names]
    prev: list[int | None] = []
    total: list[int | None] = []
    for j, kind in enumerate(params.controller):
        if kind == "open_loop":
            prev.append(None)
        else:
            prev.append(len(labels))
            labels.append(f"{'y' if kind == 'p_rate' else 'e'}_prev[{names[j]}]")
    for j, kind in enumerate(params.controller):
        if kind == "pid":
            total.append(len(labels))
            labels.append(f"e_sum[{names[j]}]")
        else:
            total.append(None)
    del n
    return tuple(labels), prev, total


def linearise(params: ArmParams, r: np.ndarray) -> "ArmLinearisation":
    """The sampled closed loop of the arm linearised along the run of reference r (p, n).

    The nominal run is the loop without the actuators' clamps (module docstring); A[k], B[k]
    are the Jacobians of one sample period of it (controllers, lags, RK4 mechanics) at the
    nominal x(k), r(k), by the complex step (exact to rounding). Noise is not modelled.
    """
    P = params
    p, n, T = P.p, P.links, P.T
    r = check_arm_reference(r, p, n)
    names, prev, total = _state_layout(P)
    nx = len(names)
    dyn = Dynamics(P)
    ctrls = _controllers(P)
    tau = P.joint("tau").astype(complex)
    a_T = np.exp(-T / tau)
    grid = _grid(P)
    h = _COMPLEX_STEP
    N = nx + n
    E = np.zeros((N, nx + n), dtype=complex)
    E[np.arange(N), np.arange(N)] = 1j * h
    A = np.empty((p, nx, nx))
    B = np.empty((p, nx, n))
    x_nom = np.empty((p + 1, nx))
    x = np.zeros(nx)
    x[:n], x[n:2 * n], x[2 * n:3 * n] = P.joint("q0"), P.joint("qd0"), P.joint("u0")
    for j in range(n):  # what the controller holds at k = 0: y(-1) = y(0), e(-1) = e(0), sum 0
        if prev[j] is not None:
            x[prev[j]] = x[j] if P.controller[j] == "p_rate" else r[0, j] - x[j]
    x_nom[0] = x
    for k in range(p):
        Z = np.concatenate([x, r[k]]).astype(complex) + E  # (N, nx + n): one perturbed component per row
        X, R = Z[:, :nx], Z[:, nx:]
        q, v, u = X[:, :n], X[:, n:2 * n], X[:, 2 * n:3 * n]
        w = np.empty((N, n), dtype=complex)
        mem = X.copy()
        for j, c in enumerate(ctrls):
            c._prev = None if k == 0 or prev[j] is None else X[:, prev[j]]
            c._sum = 0.0 if total[j] is None else X[:, total[j]]
            w[:, j] = c.output(R[:, j], q[:, j])
            if prev[j] is not None:
                mem[:, prev[j]] = c._prev
            if total[j] is not None:
                mem[:, total[j]] = c._sum
        def lag(s: float, w: np.ndarray = w, u: np.ndarray = u) -> np.ndarray:  # the unclamped actuator
            return w + (u - w) * np.exp(-s / tau)

        qT, vT = _rk4(dyn.accel, lag, q, v, grid)
        uT = w + (u - w) * a_T
        Xn = np.concatenate([qT, vT, uT, mem[:, 3 * n:]], axis=1)
        A[k] = Xn[:nx].imag.T / h
        B[k] = Xn[nx:].imag.T / h
        x = Xn[0].real.copy()
        x_nom[k + 1] = x
    Cy = np.zeros((p + 1, n, nx))
    Cz = np.zeros((p + 1, n, nx))
    Cy[:, np.arange(n), np.arange(n)] = 1.0
    Cz[:, np.arange(n), 2 * n + np.arange(n)] = 1.0
    return ArmLinearisation(A=A, B=B, Cy=Cy, Cz=Cz, Dz=np.zeros((p + 1, n, n)), x_nom=x_nom,
                            y_nom=x_nom[:, :n].copy(), z_nom=x_nom[:, 2 * n:3 * n].copy(), dt=T,
                            state_names=names)
