"""An n-link planar arm under per-joint digital control with saturating actuators (ROS-free).

The several-joint counterpart of :mod:`sim_plant.physics` (whose one-link plant stays the
default): the same actuator (first-order lag, clamped integrator, closed form on each interval
with its exact clamp instant), the same digital controllers (one per joint) and the same
sample alignment, around coupled rigid-body mechanics::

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
a nominal run in forward mode: each period's RK4 run carries the derivatives of its state
along every state and reference component with it, so A[k] and B[k] are the exact Jacobians
of the RK4 map to rounding (no differencing error; they agree to 1e-16 with a complex-step
differentiation of the same map).

Speed: the loop is compiled (numba, the kernels below; one implementation for the trials, the
linearisation and :class:`Dynamics`). At 2 joints x p = 100 x 10 substeps a trial takes 3-8 ms
and a linearisation 4-15 ms on this project's 2-core machine with a load of 3-4 (the former
per-sample Python loop: 0.3-0.9 s and 0.5-0.9 s; ``tests/core/test_arm.py`` checks that the two
agree to rounding). The first use after an installation compiles the kernels into numba's
cache: 6-13 s for the trial's, 5-9 s for the linearisation's at that load; later processes load
them in about 20 ms.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numba
import numpy as np
from numpy.typing import ArrayLike

from ilc_qp_ros_msgs_py.fields import FieldSpec, check_value, coerce, param, specs_of

from .params import ParameterError, PlantParams, _unwrap, param_specs
from .physics import SATURATION_RTOL, InvalidReferenceError, Plant, TrialResult

__all__ = [
    "ArmLinearisation",
    "ArmParams",
    "ArmPlant",
    "ArmStreamingPlant",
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
    mode: str = _shared("mode")
    command_controller: str = _shared("command_controller")
    trajectory_controller: str = _shared("trajectory_controller")
    publish_clock: bool = _shared("publish_clock")
    lockstep: bool = _shared("lockstep")
    lockstep_timeout: float = _shared("lockstep_timeout")
    command_latency: float = _shared("command_latency")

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

    Every method takes arrays with any leading batch dimensions (..., n); they evaluate the
    compiled kernels that every trial and linearisation runs (:func:`_terms_into`, :func:`_accel_into`).
    """

    def __init__(self, params: ArmParams) -> None:
        n = params.links
        m, length, lc, inertia = (np.asarray(getattr(params, k), dtype=float) for k in
                                  ("mass", "length", "com", "inertia"))
        L = np.tril(np.broadcast_to(length, (n, n)), -1) + np.diag(lc)
        self.n = n
        self.W = np.ascontiguousarray(L.T @ (m[:, None] * L))
        self.inertia = inertia
        self.G = params.gravity * (m @ L)
        self.b = np.asarray(params.b, dtype=float)

    def _batch(self, *arrays: np.ndarray) -> tuple[tuple[int, ...], list[np.ndarray]]:
        dtype = np.result_type(*arrays, float)
        shape = np.broadcast_shapes(*(np.shape(a) for a in arrays))
        return shape[:-1], [np.ascontiguousarray(np.broadcast_to(a, shape), dtype=dtype).reshape(-1, self.n)
                            for a in arrays]

    def terms(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M(q) (..., n, n), c(q, q') + g(q) (..., n)) in joint coordinates."""
        lead, (qb, vb) = self._batch(q, v)
        M = np.empty((qb.shape[0], self.n + 2, self.n), dtype=qb.dtype)
        h = np.empty_like(qb)
        for i in range(qb.shape[0]):
            _terms_into(self.W, self.inertia, self.G, qb[i], vb[i], M[i], h[i])
        return M[:, :self.n].reshape(*lead, self.n, self.n), h.reshape(*lead, self.n)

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
        lead, (qb, vb, ub) = self._batch(q, v, u)
        out = np.empty_like(qb)
        work = np.empty((self.n + 2, self.n), dtype=qb.dtype)
        for i in range(qb.shape[0]):
            _accel_into(self.W, self.inertia, self.G, self.b, qb[i], vb[i], ub[i], work, out[i])
        return out.reshape(*lead, self.n)


def _loop_arrays(params: ArmParams) -> dict[str, Any]:
    """The arm's parameters as the kernels take them (their argument names)."""
    P = params
    dyn = Dynamics(P)
    tau, lo, hi = P.joint("tau"), P.joint("u_min"), P.joint("u_max")
    return dict(W=dyn.W, Id=dyn.inertia, G=dyn.G, b=dyn.b, tau=tau, a_T=np.exp(-P.T / tau), lo=lo, hi=hi,
                sat_tol=SATURATION_RTOL * np.maximum(np.maximum(np.abs(lo), np.abs(hi)), 1.0), T=float(P.T),
                substeps=int(P.substeps), kind=np.array([_KINDS.index(c) for c in P.controller], dtype=np.int64),
                Kp=P.joint("Kp"), Kv=P.joint("Kv"), Kd=P.joint("Kd"), Ki=P.joint("Ki"))


# ---------------------------------------------------------------------- compiled kernels
#
# The one implementation of the arm's sampled loop: the rigid-body dynamics, the controllers,
# the actuators' closed form with the clamp, RK4 (the trials and, differentiated, the
# linearisation run these). Compiled by numba with ``cache=True``: once per installation
# (module docstring), then loaded from the cache. Scalar loops over preallocated buffers and
# elementwise stores: slice and tuple stores into arrays compiled several times slower.

#: Controller kinds, as the kernels number them.
_KINDS = ("open_loop", "p_rate", "pd", "pid")


@numba.njit(cache=True)
def _terms_into(W, Id, G, q, v, M, h):
    """M(q) into M[:n] and c(q, q') + g(q) into h (n,), in joint coordinates (module docstring);
    M (n + 2, n): its last two rows are work (the absolute angles and rates)."""
    n = q.size
    th, om = M[n], M[n + 1]
    th[0] = q[0]
    om[0] = v[0]
    for a in range(1, n):
        th[a] = th[a - 1] + q[a]
        om[a] = om[a - 1] + v[a]
    for a in range(n):
        acc = G[a] * np.sin(th[a])
        for c in range(n):
            d = th[a] - th[c]
            M[a, c] = W[a, c] * np.cos(d)
            acc += W[a, c] * np.sin(d) * (om[c] * om[c])
        M[a, a] += Id[a]
        h[a] = acc
    # M = S' Mt S and h = S' ht with S lower-triangular ones: suffix sums over columns, then rows
    for a in range(n):
        for c in range(n - 2, -1, -1):
            M[a, c] += M[a, c + 1]
    for a in range(n - 2, -1, -1):
        h[a] += h[a + 1]
        for c in range(n):
            M[a, c] += M[a + 1, c]


@numba.njit(cache=True)
def _factor(M):
    """LU factors of M[:n] in place, without pivoting (M is symmetric positive definite): U on and
    above the diagonal, the multipliers below it."""
    n = M.shape[1]
    for c in range(n):
        for a in range(c + 1, n):
            f = M[a, c] / M[c, c]
            M[a, c] = f
            for e in range(c + 1, n):
                M[a, e] -= f * M[c, e]


@numba.njit(cache=True)
def _solve_factored(M, x):
    """x = M^-1 x in place, M[:n] as :func:`_factor` left it."""
    n = M.shape[1]
    for c in range(n):
        for a in range(c + 1, n):
            x[a] -= M[a, c] * x[c]
    for a in range(n - 1, -1, -1):
        s = x[a]
        for e in range(a + 1, n):
            s -= M[a, e] * x[e]
        x[a] = s / M[a, a]


@numba.njit(cache=True)
def _accel_into(W, Id, G, b, q, v, u, M, x):
    """q'' = M(q)^-1 (u - c - g - B q') into x; M (n + 2, n): work, left holding the LU factors of
    M(q) (:func:`_factor`) and the absolute angles and rates (rows n, n + 1)."""
    n = q.size
    _terms_into(W, Id, G, q, v, M, x)
    for a in range(n):
        x[a] = u[a] - x[a] - b[a] * v[a]
    _factor(M)
    _solve_factored(M, x)


@numba.njit(cache=True)
def _rk4_step(W, Id, G, b, q, v, hs, ua, um, ub, wk, M):
    """One classical RK4 step of q' = v, v' = accel(q, v, u(s)), length hs, on q and v in place;
    ua, um, ub: the torques at its start, middle and end; wk (8, n), M (n + 2, n): work (the stages'
    slopes of q' in rows 0-3, of q in rows 4-6 (the first is v), the stage's q in row 7).
    The four stages run through one loop (one call site of the dynamics: a quarter of the code)."""
    n = q.size
    qs = wk[7]
    for st in range(4):
        c = 0.0 if st == 0 else (0.5 * hs if st < 3 else hs)
        kq = v if st == 0 else wk[3 + st]
        for a in range(n):
            if st > 0:
                kq[a] = v[a] + c * wk[st - 1, a]
                qs[a] = q[a] + c * (v[a] if st == 1 else wk[2 + st, a])
            else:
                qs[a] = q[a]
        _accel_into(W, Id, G, b, qs, kq, ua if st == 0 else (um if st < 3 else ub), M, wk[st])
    for a in range(n):
        q[a] = q[a] + hs / 6.0 * (v[a] + 2.0 * wk[4, a] + 2.0 * wk[5, a] + wk[6, a])
        v[a] = v[a] + hs / 6.0 * (wk[0, a] + 2.0 * wk[1, a] + 2.0 * wk[2, a] + wk[3, a])


@numba.njit(cache=True)
def _control(kind, Kp, Kv, Kd, Ki, T, r, y, prev, total, first):
    """One joint's digital controller at one sample: (w, its memory, its error sum) from r, y and
    the memory (y(k-1) for p_rate, e(k-1) for pd and pid; at the first sample ``first``: none,
    taken as y(k), e(k)) and error sum (pid) of the previous sample."""
    if kind == 0:  # open_loop
        return r, prev, total
    if kind == 1:  # p_rate: w = Kp (r - f), f = y + Kv (y(k) - y(k-1)) / T
        pv = y if first else prev
        return Kp * (r - (y + Kv * (y - pv) / T)), y, total
    e = r - y  # pd, pid: w = Kp e + Kd (e(k) - e(k-1)) / T (+ Ki T sum e)
    pv = e if first else prev
    w = Kp * e + Kd * (e - pv) / T
    if kind == 3:
        total = total + T * e
        w = w + Ki * total
    return w, e, total


@numba.njit(cache=True)
def _interval(W, Id, G, b, tau, a_T, lo, hi, sat_tol, T, substeps,
              x, w, saturated, t_clamp, excess, wk, M):
    """One sample period under the controller outputs w held, on x (4, n) = (q, q', u, u_d) in place.

    Each actuator's lag in closed form: it reaches its limit at t_clamp[j] (0: it starts there;
    inf: it stays within) and is held there; the RK4 grid of ``substeps`` steps is split at every
    clamp instant inside the period, so each step sees a smooth torque. Fills ``saturated[j]``
    (the clamp took off more than ``sat_tol[j]`` N m by the period's end), t_clamp and
    ``excess[j]`` (how far the unclamped lag would end beyond the limit, N m; 0 within).
    wk (13, n), M (n + 2, n): work."""
    n = w.size
    q, v, u, ud = x[0], x[1], x[2], x[3]
    u_end, limit = wk[8], wk[9]
    cuts = np.empty(substeps + n)
    hstep = T / substeps
    for i in range(substeps):
        cuts[i] = i * hstep
    m = substeps
    for j in range(n):
        free_end = w[j] + (u[j] - w[j]) * a_T[j]
        excess[j] = max(free_end - hi[j], lo[j] - free_end, 0.0)
        t_clamp[j] = np.inf
        u_end[j] = free_end
        limit[j] = np.nan
        if free_end > hi[j] or free_end < lo[j]:
            limit[j] = hi[j] if free_end > hi[j] else lo[j]
            ratio = (w[j] - u[j]) / (w[j] - limit[j])
            t_clamp[j] = min(max(tau[j] * np.log(ratio), 0.0), T) if ratio > 1.0 else 0.0
            u_end[j] = limit[j]
            if 0.0 < t_clamp[j] < T:  # insert it into the sorted cut points
                i = m
                while cuts[i - 1] > t_clamp[j]:
                    cuts[i] = cuts[i - 1]
                    i -= 1
                cuts[i] = t_clamp[j]
                m += 1
        saturated[j] = t_clamp[j] < T and excess[j] > sat_tol[j]
    s0 = 0.0
    for i in range(1, m + 1):
        s1 = cuts[i] if i < m else T
        if s1 == s0:
            continue
        hs = s1 - s0
        for part in range(3):  # the torques at the step's start, middle and end
            s = s0 if part == 0 else (s0 + 0.5 * hs if part == 1 else s1)
            for j in range(n):
                if s >= t_clamp[j]:
                    wk[10 + part, j] = limit[j]
                else:
                    wk[10 + part, j] = min(max(w[j] + (u[j] - w[j]) * np.exp(-s / tau[j]), lo[j]), hi[j])
        _rk4_step(W, Id, G, b, q, v, hs, wk[10], wk[11], wk[12], wk, M)
        s0 = s1
    for j in range(n):
        u[j] = u_end[j]
        ud[j] = w[j] + (ud[j] - w[j]) * a_T[j]


@numba.njit(cache=True)
def _trial(W, Id, G, b, tau, a_T, lo, hi, sat_tol, T, substeps, kind, Kp, Kv, Kd, Ki,
           x0, r, noise):
    """A whole trial from the reset state x0 (4, n) = (q0, qd0, u0, u0) (simulate_arm): the states
    (p+1, 4, n), w (p, n), saturated (p+1, n), clamp instants (p, n)."""
    p, n = r.shape
    X = np.empty((p + 1, 4, n))
    Wk = np.empty((p, n))
    sat = np.zeros((p + 1, n), dtype=np.bool_)
    tc = np.empty((p, n))
    excess = np.empty(n)
    x = x0.copy()
    mem = np.zeros((2, n))  # each controller's memory and error sum
    wk = np.empty((13, n))
    M = np.empty((n + 2, n))
    for k in range(p + 1):
        for i in range(4):  # (elementwise copies and stores: slice assignments compile several times slower)
            for j in range(n):
                X[k, i, j] = x[i, j]
        if k == p:
            break
        for j in range(n):
            wj, pv, tv = _control(kind[j], Kp[j], Kv[j], Kd[j], Ki[j], T, r[k, j], x[0, j] + noise[k, j], mem[0, j],
                                  mem[1, j], k == 0)
            Wk[k, j] = wj
            mem[0, j] = pv
            mem[1, j] = tv
        _interval(W, Id, G, b, tau, a_T, lo, hi, sat_tol, T, substeps, x, Wk[k], sat[k + 1], tc[k], excess, wk, M)
    return X, Wk, sat, tc


@numba.njit(cache=True)
def _accel_tangent(W, Id, G, b, q, v, u, dq, dv, du, M, x, tw, dx):
    """q'' (into x, by :func:`_accel_into`) and its derivatives along N directions (into dx (N, n)),
    given those of q, v, u (dq, dv, du (N, n)): forward-mode differentiation of the same arithmetic,
    so x is the trial's value and dx exact to rounding. M (n + 2, n), tw (N, n + 2, n): work."""
    n, N = q.size, dq.shape[0]
    _accel_into(W, Id, G, b, q, v, u, M, x)
    th, om = M[n], M[n + 1]
    # the derivatives of Mt and ht (module docstring), in absolute angles, then of M = S' Mt S
    # and h = S' ht (suffix sums, as _terms_into)
    for i in range(N):
        dth, dom = tw[i, n], tw[i, n + 1]
        dth[0] = dq[i, 0]
        dom[0] = dv[i, 0]
        for a in range(1, n):
            dth[a] = dth[a - 1] + dq[i, a]
            dom[a] = dom[a - 1] + dv[i, a]
    for a in range(n):
        ga = G[a] * np.cos(th[a])
        for i in range(N):
            dx[i, a] = ga * tw[i, n, a]
        for c in range(n):
            d = th[a] - th[c]
            cs, sn = np.cos(d), np.sin(d)
            for i in range(N):
                dd = tw[i, n, a] - tw[i, n, c]
                tw[i, a, c] = -W[a, c] * sn * dd
                dx[i, a] += W[a, c] * (cs * dd * (om[c] * om[c]) + sn * (2.0 * om[c] * tw[i, n + 1, c]))
    for i in range(N):
        for a in range(n):
            for c in range(n - 2, -1, -1):
                tw[i, a, c] += tw[i, a, c + 1]
        for a in range(n - 2, -1, -1):
            dx[i, a] += dx[i, a + 1]
            for c in range(n):
                tw[i, a, c] += tw[i, a + 1, c]
        # d(q'') = M^-1 (du - dh - B dv - dM q'')
        for a in range(n):
            s = du[i, a] - dx[i, a] - b[a] * dv[i, a]
            for e in range(n):
                s -= tw[i, a, e] * x[e]
            dx[i, a] = s
        _solve_factored(M, dx[i])


@numba.njit(cache=True)
def _linearise(W, Id, G, b, tau, a_T, T, substeps, kind, Kp, Kv, Kd, Ki, prev_at, total_at, x0, r):
    """Jacobians A (p, nx, nx), B (p, nx, n) of the unclamped sampled loop along r and the nominal
    states (p+1, nx) (linearise): each period's RK4 run carries, with the nominal state, its
    derivatives along every state and reference component (N = nx + n directions; forward mode:
    the controllers, the lags and RK4's combinations are linear, so their derivatives are the same
    arithmetic on the tangents; the dynamics' by :func:`_accel_tangent`)."""
    p, n = r.shape
    nx = x0.size
    N = nx + n
    A = np.empty((p, nx, nx))
    B = np.empty((p, nx, n))
    X = np.empty((p + 1, nx))
    for c in range(nx):
        X[0, c] = x0[c]
    hstep = T / substeps
    q, v, w, u0 = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    dq, dv, dw, du0 = np.empty((N, n)), np.empty((N, n)), np.empty((N, n)), np.empty((N, n))
    dx = np.empty((N, nx))  # the period's end state's derivatives, per direction
    wk = np.empty((8, n))  # the nominal stages (as _rk4_step) and
    dwk = np.empty((8, N, n))  # their derivatives
    ut = np.empty((3, n))  # the torques at a step's start, middle and end, and
    dut = np.empty((3, N, n))  # their derivatives
    M = np.empty((n + 2, n))
    tw = np.empty((N, n + 2, n))
    for k in range(p):
        first = k == 0
        for i in range(N):  # the seeds: direction i is state (i < nx) or reference (i >= nx) component i
            for c in range(nx):
                dx[i, c] = 1.0 if c == i else 0.0
        for j in range(n):
            q[j] = X[k, j]
            v[j] = X[k, n + j]
            u0[j] = X[k, 2 * n + j]
            pj, tj = prev_at[j], total_at[j]
            wj, pv, tv = _control(kind[j], Kp[j], Kv[j], Kd[j], Ki[j], T, r[k, j], q[j],
                                  X[k, pj] if pj >= 0 else 0.0, X[k, tj] if tj >= 0 else 0.0, first)
            w[j] = wj
            if pj >= 0:
                X[k + 1, pj] = pv
            if tj >= 0:
                X[k + 1, tj] = tv
            for i in range(N):
                dwj, dpv, dtv = _control(kind[j], Kp[j], Kv[j], Kd[j], Ki[j], T, 1.0 if i == nx + j else 0.0,
                                         dx[i, j], dx[i, pj] if pj >= 0 else 0.0, dx[i, tj] if tj >= 0 else 0.0,
                                         first)
                dw[i, j] = dwj
                if pj >= 0:
                    dx[i, pj] = dpv
                if tj >= 0:
                    dx[i, tj] = dtv
                dq[i, j] = dx[i, j]
                dv[i, j] = dx[i, n + j]
                du0[i, j] = dx[i, 2 * n + j]
        for s in range(substeps):  # RK4 under the lag without its clamp
            s0 = s * hstep
            s1 = T if s == substeps - 1 else (s + 1) * hstep
            hs = s1 - s0
            for part in range(3):
                t = s0 if part == 0 else (s0 + 0.5 * hs if part == 1 else s1)
                for j in range(n):
                    e = np.exp(-t / tau[j])
                    ut[part, j] = w[j] + (u0[j] - w[j]) * e
                    for i in range(N):
                        dut[part, i, j] = dw[i, j] + (du0[i, j] - dw[i, j]) * e
            qs, dqs = wk[7], dwk[7]
            for st in range(4):  # (stage 0's q' is v, copied to row 3, which stage 3's slope overwrites later)
                c = 0.5 * hs if st < 3 else hs
                kq, dkq = wk[3 + st], dwk[3 + st]
                for a in range(n):
                    if st > 0:
                        kq[a] = v[a] + c * wk[st - 1, a]
                        qs[a] = q[a] + c * wk[2 + st, a]
                    else:
                        kq[a] = v[a]
                        qs[a] = q[a]
                    for i in range(N):
                        if st > 0:
                            dkq[i, a] = dv[i, a] + c * dwk[st - 1, i, a]
                            dqs[i, a] = dq[i, a] + c * dwk[2 + st, i, a]
                        else:
                            dkq[i, a] = dv[i, a]
                            dqs[i, a] = dq[i, a]
                part = 0 if st == 0 else (1 if st < 3 else 2)
                _accel_tangent(W, Id, G, b, qs, kq, ut[part], dqs, dkq, dut[part], M, wk[st], tw, dwk[st])
            for a in range(n):
                q[a] = q[a] + hs / 6.0 * (v[a] + 2.0 * wk[4, a] + 2.0 * wk[5, a] + wk[6, a])
                v[a] = v[a] + hs / 6.0 * (wk[0, a] + 2.0 * wk[1, a] + 2.0 * wk[2, a] + wk[3, a])
                for i in range(N):
                    dq[i, a] = dq[i, a] + hs / 6.0 * (dv[i, a] + 2.0 * dwk[4, i, a] + 2.0 * dwk[5, i, a]
                                                      + dwk[6, i, a])
                    dv[i, a] = dv[i, a] + hs / 6.0 * (dwk[0, i, a] + 2.0 * dwk[1, i, a] + 2.0 * dwk[2, i, a]
                                                      + dwk[3, i, a])
        for j in range(n):
            X[k + 1, j] = q[j]
            X[k + 1, n + j] = v[j]
            X[k + 1, 2 * n + j] = w[j] + (u0[j] - w[j]) * a_T[j]
            for i in range(N):
                dx[i, j] = dq[i, j]
                dx[i, n + j] = dv[i, j]
                dx[i, 2 * n + j] = dw[i, j] + (du0[i, j] - dw[i, j]) * a_T[j]
        for i in range(N):
            for c in range(nx):
                if i < nx:
                    A[k, c, i] = dx[i, c]
                else:
                    B[k, c, i - nx] = dx[i, c]
    return A, B, X


# ---------------------------------------------------------------------- trial


@dataclass(frozen=True, eq=False)
class ArmTrialResult(TrialResult):
    """One trial of the arm; a :class:`~sim_plant.physics.TrialResult` with a joint axis
    (its fields, peaks and clamp count; ``intersample`` is None).

    Shapes: S = p + 1 samples k = 0..p, n joints. ``t`` (S,) s; ``reference`` (p, n);
    ``position``, ``measured``, ``velocity``, ``applied_torque``, ``demanded_torque`` (S, n);
    ``command`` (p, n) the controller outputs w(k); ``saturated`` (S, n) bool per joint
    (as the one-link plant's flags); ``clamp_time`` (p, n) s: the instant within interval k
    (after kT) at which joint j's actuator reached its limit (0: it started the interval
    there), inf where the lag stayed within its limits over the interval.
    """

    clamp_time: np.ndarray | None = None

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
    a = _loop_arrays(P)
    x0 = np.stack([P.joint("q0"), P.joint("qd0"), P.joint("u0"), P.joint("u0")])
    X, w, sat, tc = _trial(a["W"], a["Id"], a["G"], a["b"], a["tau"], a["a_T"], a["lo"], a["hi"], a["sat_tol"], T,
                           a["substeps"], a["kind"], a["Kp"], a["Kv"], a["Kd"], a["Ki"], x0, r, nz)
    q = X[:, 0].copy()
    return ArmTrialResult(t=np.arange(p + 1) * T, reference=r, position=q, measured=q + nz, velocity=X[:, 1].copy(),
                          applied_torque=X[:, 2].copy(), demanded_torque=X[:, 3].copy(), command=w, saturated=sat,
                          clamp_time=tc)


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
    a = _loop_arrays(P)
    r = np.empty((P.p, P.links))
    for j in range(P.links):
        gains = (int(a["kind"][j]), float(a["Kp"][j]), float(a["Kv"][j]), float(a["Kd"][j]), float(a["Ki"][j]), P.T)
        prev, total = 0.0, 0.0
        for k in range(P.p):
            w0 = _control(*gains, 0.0, q[k, j], prev, total, k == 0)[0]
            gain = _control(*gains, 1.0, q[k, j], prev, total, k == 0)[0] - w0
            if gain == 0.0:
                raise ValueError(f"joint {P.joint_names[j]}: the controller does not act on the reference (Kp = 0)")
            r[k, j] = (w[k, j] - w0) / gain
            _, prev, total = _control(*gains, r[k, j], q[k, j], prev, total, k == 0)
    return r


class ArmStreamingPlant:
    """The arm as a robot that takes one position command per joint and sample period, its state
    carried on (the arm's :class:`~sim_plant.physics.StreamingPlant`, same interface, with a joint axis).

    At every instant t_k each joint measures y_j(k) = q_j(t_k) + noise, its controller turns the
    command in force and y_j(k) into w_j(k), and the arm moves over [t_k, t_{k+1}) under the held
    w(k): the period of :func:`simulate_arm` (the same kernels), nothing reset between trials.
    Started from (q0, qd0, u0) at rest with each controller's memory empty, as a trial starts, so
    a trial run from that state gives simulate_arm's samples.

    Attributes:
        cycles, saturated_cycles (periods in which any joint's clamp took off more than roundoff),
        max_excess (the most any joint's clamp took off, N m), as StreamingPlant's.
    """

    def __init__(self, params: ArmParams | None = None) -> None:
        P = self._params = params if params is not None else ArmParams()
        self._a = _loop_arrays(P)
        self._rng = np.random.default_rng(P.noise_seed)
        n = P.links
        self._x = np.stack([P.joint("q0"), P.joint("qd0"), P.joint("u0"), P.joint("u0")])
        self._mem = np.zeros((2, n))
        self._first = np.ones(n, dtype=bool)  # per joint: the controller's memory is empty
        self._w, self._sat, self._tc, self._excess = np.empty(n), np.zeros(n, dtype=bool), np.empty(n), np.empty(n)
        self._wk, self._M = np.empty((13, n)), np.empty((n + 2, n))
        self.cycles = 0
        self.saturated_cycles = 0
        self.max_excess = 0.0

    @property
    def params(self) -> ArmParams:
        return self._params

    @params.setter
    def params(self, params: ArmParams) -> None:
        """New parameters from the next sample period on; the state stays, and each controller's
        memory while its kind does."""
        for j, (old, new) in enumerate(zip(self._params.controller, params.controller, strict=True)):
            if old != new:
                self._mem[:, j] = 0.0
                self._first[j] = True
        if params.noise_seed != self._params.noise_seed:
            self._rng = np.random.default_rng(params.noise_seed)
        self._params = params
        self._a = _loop_arrays(params)

    @property
    def state(self) -> np.ndarray:
        """(q, q', u, u_d) per joint, (4, n): the state at the next instant (a copy)."""
        return self._x.copy()

    def advance(self, command: ArrayLike) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """One sample period: measure at t_k, hold ``command`` (n,) (rad; N m under open_loop) over
        [t_k, t_{k+1}). Returns (y(k), q'(t_k), u(t_k), saturated): the sample of t_k and whether
        any joint's clamp acted in the period that follows."""
        P, a, x = self._params, self._a, self._x
        n = P.links
        c = np.asarray(command, dtype=np.float64).reshape(n)
        y = x[0] + (self._rng.normal(0.0, P.noise_std, size=n) if P.noise_std > 0.0 else 0.0)
        sample = (y.copy(), x[1].copy(), x[2].copy())
        for j in range(n):
            self._w[j], self._mem[0, j], self._mem[1, j] = _control(
                int(a["kind"][j]), float(a["Kp"][j]), float(a["Kv"][j]), float(a["Kd"][j]), float(a["Ki"][j]),
                a["T"], float(c[j]), float(y[j]), float(self._mem[0, j]), float(self._mem[1, j]), bool(self._first[j]))
        self._first[:] = False
        _interval(a["W"], a["Id"], a["G"], a["b"], a["tau"], a["a_T"], a["lo"], a["hi"], a["sat_tol"], a["T"],
                  a["substeps"], x, self._w, self._sat, self._tc, self._excess, self._wk, self._M)
        sat = bool(self._sat.any())
        self.cycles += 1
        self.saturated_cycles += sat
        clamped = np.isfinite(self._tc) & (self._tc < a["T"])
        if clamped.any():
            self.max_excess = max(self.max_excess, float(np.max(self._excess[clamped])))
        return (*sample, sat)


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
    nominal x(k), r(k), in forward mode (exact to rounding). Noise is not modelled.
    """
    P = params
    p, n, T = P.p, P.links, P.T
    r = check_arm_reference(r, p, n)
    names, prev, total = _state_layout(P)
    nx = len(names)
    x0 = np.zeros(nx)
    x0[:n], x0[n:2 * n], x0[2 * n:3 * n] = P.joint("q0"), P.joint("qd0"), P.joint("u0")
    for j in range(n):  # what the controller holds at k = 0: y(-1) = y(0), e(-1) = e(0), sum 0
        if prev[j] is not None:
            x0[prev[j]] = x0[j] if P.controller[j] == "p_rate" else r[0, j] - x0[j]
    a = _loop_arrays(P)
    index = {name: np.array([-1 if i is None else i for i in at], dtype=np.int64)
             for name, at in (("prev", prev), ("total", total))}
    A, B, x_nom = _linearise(a["W"], a["Id"], a["G"], a["b"], a["tau"], a["a_T"], T, a["substeps"], a["kind"],
                             a["Kp"], a["Kv"], a["Kd"], a["Ki"], index["prev"], index["total"], x0, r)
    Cy = np.zeros((p + 1, n, nx))
    Cz = np.zeros((p + 1, n, nx))
    Cy[:, np.arange(n), np.arange(n)] = 1.0
    Cz[:, np.arange(n), 2 * n + np.arange(n)] = 1.0
    return ArmLinearisation(A=A, B=B, Cy=Cy, Cz=Cz, Dz=np.zeros((p + 1, n, n)), x_nom=x_nom,
                            y_nom=x_nom[:, :n].copy(), z_nom=x_nom[:, 2 * n:3 * n].copy(), dt=T,
                            state_names=names)
