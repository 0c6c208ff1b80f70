"""State-space models and the closed loops of the paper (Sections II, IV, V, VII).

Everything here is a :class:`StateSpace` (discrete, or continuous before
:func:`c2d_zoh`), SISO or MIMO, with the sample convention of the shared interface::

    x[k+1] = A x[k] + B u[k]
    y[k]   = C x[k] + D u[k]

Building blocks:

* controllers in the form of Eq. (19): :func:`proportional`, :func:`proportional_delay`,
  :func:`pd` / :func:`pd_delay` (Eq. 20), :func:`integral`, :func:`pid` (Eq. 21),
  :func:`compensator` (one zero, one pole), :func:`pd_from_continuous`;
* feedback filters H_f in the form of Eq. (30): :func:`unity_filter`,
  :func:`rate_feedback`, :func:`low_pass_filter`;
* plants: a discrete :class:`StateSpace`, or a :class:`Plant` that also names
  disturbance inputs and constrained plant signals (e.g. the output of an actuator lag,
  built by :func:`actuated_plant`, which discretises actuator and plant together under ZOH);
* observer/regulator gains: :func:`kalman_predictor_gain`, :func:`place_observer`,
  :func:`place_state_feedback`, :func:`lqr_gain`, :func:`dc_reference_gain`.

Closed loops (each one :class:`ClosedLoop`: inputs ``[r; disturbances]``, outputs
``[y; z]`` with y the tracked output and z every constrained signal):

* :func:`plant_input_loop` -- Section IV, the ILC drives the plant input directly;
* :func:`unity_feedback_loop` -- Eqs. (22)-(24), z = controller output (Eqs. 25-27);
* :func:`filtered_feedback_loop` -- Eqs. (30)-(31);
* :func:`observer_feedback_loop` -- Eqs. (32)-(40);
* :func:`reference_loop` -- the reference scenario of DESIGN.md section 4 (Section VII);
* :func:`with_rate_outputs` -- append the rate of constrained signals as further z.

Sample alignment of the constrained signals (used by :func:`ilc_qp_ros.core.lifting.lift`):
each z channel carries an *offset* in ``ClosedLoop.z_offsets``.  With the reference
samples r(0..p-1) of one trial,

* offset 1 (z has no direct feedthrough from r): the lifted rows are z(1..p), exactly the
  convention of y in Eq. (3).  z(0) is fixed by the reset state, z(p) is the value at the
  end of the trial (the actuator torque at t = pT in the reference scenario);
* offset 0 (z depends on r(k) within the same sample, e.g. u = Dc a + ... with Dc != 0,
  or the plant input itself in Section IV): the lifted rows are z(0..p-1), i.e. every
  sample of the signal that is actually applied during the trial (the lower-triangular
  Pc of Eq. 25 with Dc on its diagonal).

The default offset is chosen from the D matrix: 0 if the row of D for r is non-zero, else 1.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
import scipy.signal

__all__ = [
    "ModelError",
    "StateSpace",
    "Plant",
    "ClosedLoop",
    "c2d_zoh",
    "series",
    "first_order_lag",
    "actuated_plant",
    "proportional",
    "proportional_delay",
    "pd",
    "pd_delay",
    "pd_from_continuous",
    "integral",
    "pid",
    "compensator",
    "unity_filter",
    "rate_feedback",
    "low_pass_filter",
    "kalman_predictor_gain",
    "place_observer",
    "place_state_feedback",
    "lqr_gain",
    "dc_reference_gain",
    "plant_input_loop",
    "unity_feedback_loop",
    "filtered_feedback_loop",
    "observer_feedback_loop",
    "with_rate_outputs",
    "reference_loop",
    "REFERENCE_PARAMS",
    "link_plant",
]


class ModelError(ValueError):
    """A model is malformed: wrong shape, bad sample time, inconsistent blocks, bad parameter."""


# ----------------------------------------------------------------------------- helpers


def _freeze(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float, copy=True)
    a.flags.writeable = False
    return a


def _matrix(value: Any, name: str, shape: tuple[int | None, int | None] | None = None) -> np.ndarray:
    """A 2-D float array; scalars become 1x1. ``shape`` entries of None are free."""
    a = np.asarray(value, dtype=float)
    if a.ndim == 0:
        a = a.reshape(1, 1)
    if a.ndim != 2:
        raise ModelError(f"{name} must be a 2-D array (or a scalar), got shape {a.shape}")
    if shape is not None:
        for axis, want in enumerate(shape):
            if want is not None and a.shape[axis] != want:
                raise ModelError(f"{name} has shape {a.shape}, expected {tuple(shape)} (None = any)")
    if not np.all(np.isfinite(a)):
        raise ModelError(f"{name} contains NaN or inf")
    return a


def _gain(value: Any, name: str) -> np.ndarray:
    """A controller gain: a scalar (SISO) or a 2-D (n_out, n_in) matrix."""
    a = np.asarray(value, dtype=float)
    if a.ndim == 1:
        raise ModelError(f"{name} must be a scalar or a 2-D (outputs, inputs) matrix, got a 1-D array")
    return _matrix(a, name)


def _sample_time(T: Any, name: str = "T") -> float:
    try:
        t = float(T)
    except (TypeError, ValueError):
        raise ModelError(f"{name} must be a positive number (seconds), got {T!r}") from None
    if not math.isfinite(t) or t <= 0.0:
        raise ModelError(f"{name} must be a positive finite number (seconds), got {T!r}")
    return t


def _same_dt(*systems: "StateSpace", what: str) -> float:
    dts = [s.dt for s in systems]
    if any(d is None for d in dts):
        raise ModelError(f"{what}: every block must be discrete (dt set); use c2d_zoh on continuous models")
    d0 = dts[0]
    for d in dts[1:]:
        if not math.isclose(d, d0, rel_tol=1e-9, abs_tol=0.0):
            raise ModelError(f"{what}: blocks have different sample times {dts}")
    return float(d0)


def _names(base: str, n: int) -> tuple[str, ...]:
    return (base,) if n == 1 else tuple(f"{base}[{i}]" for i in range(n))


def _blocks(*rows: Sequence[np.ndarray]) -> np.ndarray:
    return np.block([list(r) for r in rows])


# ----------------------------------------------------------------------------- StateSpace


@dataclass(frozen=True, eq=False)
class StateSpace:
    """A linear time-invariant state-space model, SISO or MIMO.

    Discrete (``dt`` = sample period T in s): ``x[k+1] = A x[k] + B u[k]``,
    ``y[k] = C x[k] + D u[k]``.  Continuous (``dt`` None): ``x' = A x + B u``, ``y = C x + D u``.

    Attributes:
        A: (n, n); B: (n, m); C: (q, n); D: (q, m) (None -> zeros); dt: float | None.
        n may be 0 (a static gain): pass ``np.zeros((0, 0))``, ``np.zeros((0, m))``, ``np.zeros((q, 0))``.

    Arrays are stored as read-only float copies.  Scalars are accepted for 1x1 blocks; a 1-D
    B is a column (n, 1) and a 1-D C a row (1, n).
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray | None = None
    dt: float | None = None

    def __post_init__(self) -> None:
        A = _matrix(self.A, "A")
        if A.shape[0] != A.shape[1]:
            raise ModelError(f"A must be square, got shape {A.shape}")
        n = A.shape[0]
        B = np.asarray(self.B, dtype=float)
        if B.ndim == 1 and n > 0:
            B = B.reshape(n, 1) if B.shape[0] == n else B
        if B.ndim == 0 and n == 1:
            B = B.reshape(1, 1)
        B = _matrix(B, "B")
        if B.shape[0] != n:
            raise ModelError(f"B has {B.shape[0]} rows, A has {n} states (B shape {B.shape})")
        C = np.asarray(self.C, dtype=float)
        if C.ndim == 1 and n > 0:
            C = C.reshape(1, n) if C.shape[0] == n else C
        C = _matrix(C, "C")
        if C.shape[1] != n:
            raise ModelError(f"C has {C.shape[1]} columns, A has {n} states (C shape {C.shape})")
        q, m = C.shape[0], B.shape[1]
        D = np.zeros((q, m)) if self.D is None else _matrix(self.D, "D")
        if D.shape != (q, m):
            raise ModelError(f"D has shape {D.shape}, expected (outputs, inputs) = ({q}, {m})")
        if m == 0:
            raise ModelError("the system has no input (B has 0 columns)")
        if q == 0:
            raise ModelError("the system has no output (C has 0 rows)")
        dt = None if self.dt is None else _sample_time(self.dt, "dt")
        object.__setattr__(self, "A", _freeze(A))
        object.__setattr__(self, "B", _freeze(B))
        object.__setattr__(self, "C", _freeze(C))
        object.__setattr__(self, "D", _freeze(D))
        object.__setattr__(self, "dt", dt)

    @property
    def n_states(self) -> int:
        return self.A.shape[0]

    @property
    def n_inputs(self) -> int:
        return self.B.shape[1]

    @property
    def n_outputs(self) -> int:
        return self.C.shape[0]

    @property
    def is_discrete(self) -> bool:
        return self.dt is not None

    def __repr__(self) -> str:
        kind = f"dt={self.dt}" if self.is_discrete else "continuous"
        return f"StateSpace(n={self.n_states}, inputs={self.n_inputs}, outputs={self.n_outputs}, {kind})"

    def select(self, inputs: Sequence[int] | slice | None = None,
               outputs: Sequence[int] | slice | None = None) -> "StateSpace":
        """The subsystem from the chosen inputs to the chosen outputs (same states)."""
        ii = slice(None) if inputs is None else inputs
        oo = slice(None) if outputs is None else outputs
        return StateSpace(self.A, self.B[:, ii], self.C[oo, :], self.D[oo][:, ii], self.dt)

    def simulate(self, u: np.ndarray, x0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Step the discrete model.

        Args:
            u: (N, m) inputs u[0..N-1] ((N,) accepted when m == 1).
            x0: (n,) initial state (zeros if None).
        Returns:
            y: (N, q) with y[k] = C x[k] + D u[k];  x: (N+1, n) states x[0..N].
        """
        if not self.is_discrete:
            raise ModelError("simulate needs a discrete model (dt set); discretise with c2d_zoh")
        u = np.asarray(u, dtype=float)
        if u.ndim == 1 and self.n_inputs == 1:
            u = u.reshape(-1, 1)
        if u.ndim != 2 or u.shape[1] != self.n_inputs:
            raise ModelError(f"simulate: u has shape {u.shape}, expected (N, {self.n_inputs})")
        n, N = self.n_states, u.shape[0]
        x = np.zeros((N + 1, n))
        if x0 is not None:
            x0 = np.asarray(x0, dtype=float).reshape(-1)
            if x0.shape != (n,):
                raise ModelError(f"simulate: x0 has shape {x0.shape}, expected ({n},)")
            x[0] = x0
        if n:
            Bu = u @ self.B.T
            A_T = self.A.T
            for k in range(N):
                x[k + 1] = x[k] @ A_T + Bu[k]
        y = x[:N] @ self.C.T + u @ self.D.T
        return y, x


def c2d_zoh(sys: StateSpace, T: float) -> StateSpace:
    """Exact zero-order-hold discretisation at sample period ``T`` (s).

    ``expm([[A, B], [0, 0]] T) = [[Ad, Bd], [0, I]]``, so ``Ad = e^{AT}`` and
    ``Bd = int_0^T e^{As} ds B``; C and D are unchanged (Section II.D: a differential
    equation fed by a zero-order hold has an equivalent difference equation, exact at the
    sample times).
    """
    if not isinstance(sys, StateSpace):
        raise ModelError(f"c2d_zoh: expected a StateSpace, got {type(sys).__name__}")
    if sys.is_discrete:
        raise ModelError("c2d_zoh: the model is already discrete (dt is set)")
    T = _sample_time(T)
    n, m = sys.n_states, sys.n_inputs
    M = np.zeros((n + m, n + m))
    M[:n, :n] = sys.A
    M[:n, n:] = sys.B
    E = scipy.linalg.expm(M * T)
    return StateSpace(E[:n, :n], E[:n, n:], sys.C, sys.D, T)


def series(first: StateSpace, second: StateSpace) -> StateSpace:
    """``second`` driven by the output of ``first`` (u -> first -> second -> y).

    State order [x_first; x_second].  Both continuous, or both discrete with one dt.
    """
    if first.n_outputs != second.n_inputs:
        raise ModelError(
            f"series: first has {first.n_outputs} outputs but second has {second.n_inputs} inputs")
    if first.is_discrete != second.is_discrete:
        raise ModelError("series: cannot connect a continuous and a discrete model")
    dt = _same_dt(first, second, what="series") if first.is_discrete else None
    n1, n2 = first.n_states, second.n_states
    A = _blocks([first.A, np.zeros((n1, n2))], [second.B @ first.C, second.A])
    B = np.vstack([first.B, second.B @ first.D])
    C = np.hstack([second.D @ first.C, second.C])
    D = second.D @ first.D
    return StateSpace(A, B, C, D, dt)


# ----------------------------------------------------------------------------- plants


@dataclass(frozen=True, eq=False)
class Plant:
    """A discrete plant whose inputs and outputs are split by role.

    ``system`` inputs are ``[u (nu); d (nd)]`` -- u from the controller (or the ILC), d
    disturbances that repeat every trial; outputs are ``[y (ny); z (n_z)]`` -- y measured
    and tracked, z constrained plant signals (e.g. an actuator output, a state of the model).

    Eq. (18): the measured rows of D for u must be zero in feedback loops (a ZOH-sampled
    plant has no direct feedthrough).

    Attributes:
        system: discrete StateSpace.
        ny: number of measured outputs (the first ny rows); default all.
        nd: number of disturbance inputs (the last nd columns); default 0.
        z_names: names of the constrained plant outputs (rows ny..); default ``z[i]``.
        state_names: optional names of the states.
    """

    system: StateSpace
    ny: int | None = None
    nd: int = 0
    z_names: tuple[str, ...] = ()
    state_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.system, StateSpace) or not self.system.is_discrete:
            raise ModelError("Plant.system must be a discrete StateSpace (discretise with c2d_zoh)")
        q = self.system.n_outputs
        ny = q if self.ny is None else int(self.ny)
        if not 1 <= ny <= q:
            raise ModelError(f"Plant.ny={self.ny} must be in 1..{q} (the system has {q} outputs)")
        nd = int(self.nd)
        if not 0 <= nd < self.system.n_inputs:
            raise ModelError(f"Plant.nd={self.nd} must leave at least one control input "
                             f"(system has {self.system.n_inputs} inputs)")
        nz = q - ny
        names = tuple(self.z_names) if self.z_names else _names("z", nz) if nz else ()
        if len(names) != nz:
            raise ModelError(f"Plant.z_names has {len(names)} names for {nz} constrained outputs")
        if self.state_names and len(self.state_names) != self.system.n_states:
            raise ModelError(f"Plant.state_names has {len(self.state_names)} names for "
                             f"{self.system.n_states} states")
        object.__setattr__(self, "ny", ny)
        object.__setattr__(self, "nd", nd)
        object.__setattr__(self, "z_names", names)
        object.__setattr__(self, "state_names", tuple(self.state_names))

    @property
    def nu(self) -> int:
        return self.system.n_inputs - self.nd

    @property
    def nz(self) -> int:
        return self.system.n_outputs - self.ny

    @property
    def dt(self) -> float:
        return float(self.system.dt)  # type: ignore[arg-type]

    def parts(self) -> dict[str, np.ndarray]:
        """The blocks Ap, Bu, Bd, Cy, Dyu, Dyd, Cz, Dzu, Dzd."""
        s, ny, nu = self.system, self.ny, self.nu
        return dict(Ap=s.A, Bu=s.B[:, :nu], Bd=s.B[:, nu:], Cy=s.C[:ny], Dyu=s.D[:ny, :nu],
                    Dyd=s.D[:ny, nu:], Cz=s.C[ny:], Dzu=s.D[ny:, :nu], Dzd=s.D[ny:, nu:])


def _as_plant(plant: StateSpace | Plant) -> Plant:
    if isinstance(plant, Plant):
        return plant
    if isinstance(plant, StateSpace):
        return Plant(plant)
    raise ModelError(f"plant must be a StateSpace or a Plant, got {type(plant).__name__}")


def first_order_lag(tau: float, n: int = 1) -> StateSpace:
    """Continuous first-order lag ``tau u' = w - u`` (n identical channels), output u = state."""
    tau = _sample_time(tau, "tau")
    I = np.eye(int(n))
    return StateSpace(-I / tau, I / tau, I, None, None)


def actuated_plant(plant: StateSpace, actuator: StateSpace, T: float, *,
                   input_disturbance: bool = False,
                   z_names: Sequence[str] | None = None,
                   state_names: Sequence[str] = ()) -> Plant:
    """A continuous actuator in front of a continuous plant, discretised together under ZOH.

    The paper's Section VII: the digital controller output w is held by the D/A, an analog
    actuator (e.g. :func:`first_order_lag`) produces the limited signal u, and u drives the
    plant.  Both are discretised as one system at ``T``, so u at the sample times is exact
    and is a *state* of the sampled model (for a strictly proper actuator).

    State order ``[x_plant; x_actuator]``.  Inputs ``[w; d]`` (d = a torque-like disturbance
    added to the actuator output, present when ``input_disturbance``); outputs
    ``[y (plant outputs); u (actuator outputs)]`` -- y measured, u constrained.

    Args:
        plant: continuous, inputs = actuator outputs.
        actuator: continuous.
        T: sample period (s).
        input_disturbance: add disturbance inputs (one per actuator output) at the plant input.
        z_names: names of the actuator outputs (default ``u``).
    """
    if plant.is_discrete or actuator.is_discrete:
        raise ModelError("actuated_plant: plant and actuator must be continuous (dt None)")
    if actuator.n_outputs != plant.n_inputs:
        raise ModelError(f"actuated_plant: actuator has {actuator.n_outputs} outputs, plant has "
                         f"{plant.n_inputs} inputs")
    np_, na, nu = plant.n_states, actuator.n_states, plant.n_inputs
    nd = nu if input_disturbance else 0
    # u = Ca xa + Da w ; plant input = u + d
    A = _blocks([plant.A, plant.B @ actuator.C], [np.zeros((na, np_)), actuator.A])
    B = np.vstack([np.hstack([plant.B @ actuator.D, plant.B if nd else np.zeros((np_, 0))]),
                   np.hstack([actuator.B, np.zeros((na, nd))])])
    Cy = np.hstack([plant.C, plant.D @ actuator.C])
    Cu = np.hstack([np.zeros((nu, np_)), actuator.C])
    Dy = np.hstack([plant.D @ actuator.D, plant.D if nd else np.zeros((plant.n_outputs, 0))])
    Du = np.hstack([actuator.D, np.zeros((nu, nd))])
    cont = StateSpace(A, B, np.vstack([Cy, Cu]), np.vstack([Dy, Du]), None)
    names = tuple(z_names) if z_names is not None else _names("u", nu)
    return Plant(c2d_zoh(cont, T), ny=plant.n_outputs, nd=nd, z_names=names,
                 state_names=tuple(state_names))


# ----------------------------------------------------------------------------- controllers, Eq. (19)
# x_c(k+1) = Ac x_c(k) + Bc a(k),  u(k) = Cc x_c(k) + Dc a(k);  a = actuating signal (error).


def _static(K: np.ndarray, T: float) -> StateSpace:
    nu, ny = K.shape
    return StateSpace(np.zeros((0, 0)), np.zeros((0, ny)), np.zeros((nu, 0)), K, T)


def proportional(Kp: Any, T: float) -> StateSpace:
    """Proportional control u(k) = Kp a(k), no computation delay: Ac, Bc, Cc empty, Dc = Kp.

    Kp: scalar or (nu, ny) matrix.  Section V.E, controller (1).
    """
    return _static(_gain(Kp, "Kp"), _sample_time(T))


def proportional_delay(Kp: Any, T: float) -> StateSpace:
    """Proportional control with one step for computation, u(k) = Kp a(k-1).

    Dc = 0, Ac = 0, Bc = I, Cc = Kp (so Cc Bc = Kp).  Section V.E, controller (2).
    """
    K = _gain(Kp, "Kp")
    nu, ny = K.shape
    return StateSpace(np.zeros((ny, ny)), np.eye(ny), K, np.zeros((nu, ny)), _sample_time(T))


def pd(K1: Any, K2: Any, T: float) -> StateSpace:
    """PD without the computation delay, u(k) = K1 a(k) + K2 a(k-1).

    Ac = 0, Bc = I, Cc = K2, Dc = K1 (the alternative after Eq. 20).  See
    :func:`pd_from_continuous` for K1, K2 from Kp, Kd.
    """
    K1, K2 = _gain(K1, "K1"), _gain(K2, "K2")
    if K1.shape != K2.shape:
        raise ModelError(f"pd: K1 {K1.shape} and K2 {K2.shape} must have the same shape")
    ny = K1.shape[1]
    return StateSpace(np.zeros((ny, ny)), np.eye(ny), K2, K1, _sample_time(T))


def pd_delay(K1: Any, K2: Any, T: float) -> StateSpace:
    """PD with one step for computation, u(k) = K1 a(k-2) + K2 a(k-1), Eq. (20).

    x_c = [a(k-2); a(k-1)], Ac = [[0, I], [0, 0]], Bc = [0; I], Cc = [K1, K2], Dc = 0.
    """
    K1, K2 = _gain(K1, "K1"), _gain(K2, "K2")
    if K1.shape != K2.shape:
        raise ModelError(f"pd_delay: K1 {K1.shape} and K2 {K2.shape} must have the same shape")
    nu, ny = K1.shape
    Z, I = np.zeros((ny, ny)), np.eye(ny)
    return StateSpace(_blocks([Z, I], [Z, Z]), np.vstack([Z, I]), np.hstack([K1, K2]),
                      np.zeros((nu, ny)), _sample_time(T))


def pd_from_continuous(Kp: Any, Kd: Any, T: float, *, delay: bool) -> StateSpace:
    """u = Kp e + Kd de/dt with a backward-difference derivative (Section V.E (3)).

    delay=False: u(k) = Kp e(k) + Kd (e(k) - e(k-1))/T   -> :func:`pd` with K1 = Kp + Kd/T, K2 = -Kd/T.
    delay=True:  u(k) = Kp e(k-1) + Kd (e(k-1) - e(k-2))/T -> :func:`pd_delay` with
    K1 = -Kd/T, K2 = Kp + Kd/T (Eq. 20).
    """
    T = _sample_time(T)
    Kp_, Kd_ = _gain(Kp, "Kp"), _gain(Kd, "Kd")
    if Kp_.shape != Kd_.shape:
        raise ModelError(f"pd_from_continuous: Kp {Kp_.shape} and Kd {Kd_.shape} differ in shape")
    if delay:
        return pd_delay(-Kd_ / T, Kp_ + Kd_ / T, T)
    return pd(Kp_ + Kd_ / T, -Kd_ / T, T)


def integral(Ki: Any, T: float) -> StateSpace:
    """Integral control, u(k+1) = u(k) + Ki T a(k): Ac = Cc = I, Dc = 0, Bc = Ki T.

    Section V.E, controller (4).  Ki: scalar or (nu, ny); the state is u itself (nu states).
    """
    K = _gain(Ki, "Ki")
    T = _sample_time(T)
    nu, ny = K.shape
    return StateSpace(np.eye(nu), K * T, np.eye(nu), np.zeros((nu, ny)), T)


def pid(K1: Any, K2: Any, Ki: Any, T: float) -> StateSpace:
    """PID with one step for computation, Eq. (21).

    x_c = [a(k-2); a(k-1); s(k)] with s(k+1) = s(k) + T a(k);
    u(k) = K1 a(k-2) + K2 a(k-1) + Ki s(k);  Ac = [[0, I, 0], [0, 0, 0], [0, 0, I]],
    Bc = [0; I; T I], Cc = [K1, K2, Ki], Dc = 0.
    """
    K1, K2, Ki_ = _gain(K1, "K1"), _gain(K2, "K2"), _gain(Ki, "Ki")
    if not (K1.shape == K2.shape == Ki_.shape):
        raise ModelError(f"pid: K1 {K1.shape}, K2 {K2.shape}, Ki {Ki_.shape} must share a shape")
    T = _sample_time(T)
    nu, ny = K1.shape
    Z, I = np.zeros((ny, ny)), np.eye(ny)
    A = _blocks([Z, I, Z], [Z, Z, Z], [Z, Z, I])
    return StateSpace(A, np.vstack([Z, I, T * I]), np.hstack([K1, K2, Ki_]), np.zeros((nu, ny)), T)


def compensator(gain: float, zero: float, pole: float, T: float, n: int = 1) -> StateSpace:
    """A compensator with one zero and one pole, C(z) = gain (z - zero) / (z - pole).

    Section V.E, controller (6).  Realisation: Ac = pole, Bc = 1, Cc = gain (pole - zero),
    Dc = gain (since C(z) = gain + gain (pole - zero)/(z - pole)).  ``n`` identical channels
    (diagonal).  Put it after another controller with ``series(controller, compensator(...))``.
    """
    for name, v in (("gain", gain), ("zero", zero), ("pole", pole)):
        if not math.isfinite(float(v)):
            raise ModelError(f"compensator: {name} must be finite, got {v!r}")
    I = np.eye(int(n))
    return StateSpace(pole * I, I, gain * (pole - zero) * I, gain * I, _sample_time(T))


# ----------------------------------------------------------------------------- feedback filters, Eq. (30)
# x_f(k+1) = Af x_f(k) + Bf y(k),  f(k) = Cf x_f(k) + Df y(k)


def unity_filter(T: float, ny: int = 1) -> StateSpace:
    """H_f = 1 (no states, Df = I): unity feedback."""
    return _static(np.eye(int(ny)), _sample_time(T))


def rate_feedback(Kv: Any, T: float, ny: int = 1) -> StateSpace:
    """Rate feedback f(k) = y(k) + Kv (y(k) - y(k-1)) / T, Eq. (30).

    x_f(k) = y(k-1): Af = 0, Bf = I, Cf = -Kv/T, Df = I + Kv/T.  Kv (s): scalar or (ny, ny).
    A reset with y(-1) = y(0) means x_f(0) = y(0).
    """
    T = _sample_time(T)
    K = _gain(Kv, "Kv")
    if K.shape == (1, 1):
        K = K[0, 0] * np.eye(int(ny))
    if K.shape != (ny, ny):
        raise ModelError(f"rate_feedback: Kv has shape {K.shape}, expected ({ny}, {ny})")
    I = np.eye(ny)
    return StateSpace(np.zeros((ny, ny)), I, -K / T, I + K / T, T)


def low_pass_filter(tau_f: float, T: float, ny: int = 1) -> StateSpace:
    """First-order low-pass 1/(tau_f s + 1) under ZOH: f(k+1) = a f(k) + (1 - a) y(k), a = e^{-T/tau_f}.

    Af = a I, Bf = (1 - a) I, Cf = I, Df = 0 (one sample of delay, unit DC gain).
    """
    tau_f, T = _sample_time(tau_f, "tau_f"), _sample_time(T)
    a = math.exp(-T / tau_f)
    I = np.eye(int(ny))
    return StateSpace(a * I, (1.0 - a) * I, I, np.zeros((ny, ny)), T)


# ----------------------------------------------------------------------------- gains for Eqs. (32)-(33)


def kalman_predictor_gain(A: np.ndarray, C: np.ndarray, Qw: np.ndarray, Rv: np.ndarray,
                          G: np.ndarray | None = None) -> np.ndarray:
    """Steady-state Kalman gain K3 of the predictor form of Eq. (33).

    Model x(k+1) = A x + B u + G w, y = C x + v with cov(w) = Qw, cov(v) = Rv.
    P solves the filter DARE, K3 = A P C^T (C P C^T + Rv)^-1; then A - K3 C is stable.
    Returns K3 of shape (n, ny).
    """
    A, C = _matrix(A, "A"), _matrix(C, "C")
    n, ny = A.shape[0], C.shape[0]
    G = np.eye(n) if G is None else _matrix(G, "G", (n, None))
    Qw = _matrix(Qw, "Qw", (G.shape[1], G.shape[1]))
    Rv = _matrix(Rv, "Rv", (ny, ny))
    P = scipy.linalg.solve_discrete_are(A.T, C.T, G @ Qw @ G.T, Rv)
    return A @ P @ C.T @ np.linalg.inv(C @ P @ C.T + Rv)


def place_observer(A: np.ndarray, C: np.ndarray, poles: Sequence[complex]) -> np.ndarray:
    """Luenberger gain K3 (n, ny) with eig(A - K3 C) = poles (scipy.signal.place_poles)."""
    A, C = _matrix(A, "A"), _matrix(C, "C")
    return scipy.signal.place_poles(A.T, C.T, np.asarray(poles)).gain_matrix.T


def place_state_feedback(A: np.ndarray, B: np.ndarray, poles: Sequence[complex]) -> np.ndarray:
    """K1 (nu, n) of Eq. (32), u = K1 x_hat + ..., with eig(A + B K1) = poles (note the + sign)."""
    A, B = _matrix(A, "A"), _matrix(B, "B")
    return -scipy.signal.place_poles(A, B, np.asarray(poles)).gain_matrix


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Discrete LQ gain K1 (nu, n) of Eq. (32) (u = K1 x): K1 = -(R + B^T S B)^-1 B^T S A."""
    A, B = _matrix(A, "A"), _matrix(B, "B")
    S = scipy.linalg.solve_discrete_are(A, B, _matrix(Q, "Q"), _matrix(R, "R"))
    return -np.linalg.solve(R + B.T @ S @ B, B.T @ S @ A)


def dc_reference_gain(plant: StateSpace | Plant, K1: np.ndarray) -> np.ndarray:
    """K2 of Eq. (32) for unit DC gain from r to y: K2 = [Cy (I - Ap - Bu K1)^-1 Bu]^-1."""
    pl = _as_plant(plant)
    p = pl.parts()
    n = p["Ap"].shape[0]
    G = p["Cy"] @ np.linalg.solve(np.eye(n) - p["Ap"] - p["Bu"] @ _matrix(K1, "K1"), p["Bu"])
    if G.shape[0] != G.shape[1]:
        raise ModelError(f"dc_reference_gain: DC gain is {G.shape}, need a square plant")
    return np.linalg.inv(G)


# ----------------------------------------------------------------------------- ClosedLoop


@dataclass(frozen=True, eq=False)
class ClosedLoop:
    """One closed loop as one discrete system, ready for :func:`ilc_qp_ros.core.lifting.lift`.

    ``system`` inputs: ``[r (m); disturbances (n_disturbances)]``; outputs:
    ``[y (ny) tracked; z (nz) constrained]``.

    Attributes:
        system: discrete StateSpace.
        ny, nz: tracked and constrained output counts.
        z_names: one name per constrained signal.
        n_disturbances: trailing disturbance inputs (repeating every trial).
        z_offsets: per z channel, 1 -> lifted rows are z(1..p), 0 -> z(0..p-1) (see the
            module docstring).  None: 0 where the row of D for r is non-zero, else 1.
        disturbance_names, state_names: labels (optional).
        r0_to_x0: (n, m) or None. A reset whose state depends on the first reference
            sample (x(0) = x0 + r0_to_x0 @ r(0)), e.g. a PD controller reset with e(-1) = e(0).
        description: one line saying which loop this is.
    """

    system: StateSpace
    ny: int
    nz: int
    z_names: tuple[str, ...]
    n_disturbances: int = 0
    z_offsets: tuple[int, ...] | None = None
    disturbance_names: tuple[str, ...] = ()
    state_names: tuple[str, ...] = ()
    r0_to_x0: np.ndarray | None = field(default=None, repr=False)
    description: str = ""

    def __post_init__(self) -> None:
        s = self.system
        if not isinstance(s, StateSpace) or not s.is_discrete:
            raise ModelError("ClosedLoop.system must be a discrete StateSpace")
        ny, nz, nd = int(self.ny), int(self.nz), int(self.n_disturbances)
        if ny < 1 or nz < 0 or ny + nz != s.n_outputs:
            raise ModelError(f"ClosedLoop: ny={self.ny} + nz={self.nz} must equal the {s.n_outputs} "
                             "system outputs, with ny >= 1")
        if not 0 <= nd < s.n_inputs:
            raise ModelError(f"ClosedLoop: n_disturbances={nd} leaves no reference input "
                             f"({s.n_inputs} inputs)")
        names = tuple(self.z_names)
        if len(names) != nz:
            raise ModelError(f"ClosedLoop: {len(names)} z_names for {nz} constrained outputs")
        m = s.n_inputs - nd
        Dzr = s.D[ny:, :m]
        if self.z_offsets is None:
            offs = tuple(0 if np.any(Dzr[i] != 0.0) else 1 for i in range(nz))
        else:
            offs = tuple(int(o) for o in self.z_offsets)
            if len(offs) != nz or any(o not in (0, 1) for o in offs):
                raise ModelError(f"ClosedLoop: z_offsets {self.z_offsets} must be {nz} values in (0, 1)")
            for i, o in enumerate(offs):
                if o == 1 and np.any(Dzr[i] != 0.0):
                    raise ModelError(f"ClosedLoop: z channel {names[i]!r} has feedthrough from r, "
                                     "so its offset must be 0 (rows z(0..p-1))")
        if self.disturbance_names and len(self.disturbance_names) != nd:
            raise ModelError("ClosedLoop: disturbance_names must have n_disturbances entries")
        if self.state_names and len(self.state_names) != s.n_states:
            raise ModelError("ClosedLoop: state_names must have one name per state")
        G = None
        if self.r0_to_x0 is not None:
            G = _freeze(_matrix(self.r0_to_x0, "r0_to_x0", (s.n_states, m)))
        object.__setattr__(self, "ny", ny)
        object.__setattr__(self, "nz", nz)
        object.__setattr__(self, "n_disturbances", nd)
        object.__setattr__(self, "z_names", names)
        object.__setattr__(self, "z_offsets", offs)
        object.__setattr__(self, "disturbance_names", tuple(self.disturbance_names))
        object.__setattr__(self, "state_names", tuple(self.state_names))
        object.__setattr__(self, "r0_to_x0", G)

    @property
    def m(self) -> int:
        """Reference channels."""
        return self.system.n_inputs - self.n_disturbances

    @property
    def n_states(self) -> int:
        return self.system.n_states

    @property
    def dt(self) -> float:
        return float(self.system.dt)  # type: ignore[arg-type]

    @property
    def y_system(self) -> StateSpace:
        """The map r -> y."""
        return self.system.select(inputs=list(range(self.m)), outputs=list(range(self.ny)))

    @property
    def z_system(self) -> StateSpace:
        """The map r -> z (needs nz >= 1)."""
        if self.nz == 0:
            raise ModelError("ClosedLoop.z_system: the loop has no constrained output")
        return self.system.select(inputs=list(range(self.m)),
                                  outputs=list(range(self.ny, self.ny + self.nz)))

    def z_index(self, name: str) -> int:
        """Index of the constrained signal ``name`` among the z outputs."""
        try:
            return self.z_names.index(name)
        except ValueError:
            raise ModelError(f"no constrained signal {name!r}; have {self.z_names}") from None


def _state_names(prefix: str, n: int, given: Sequence[str] = ()) -> tuple[str, ...]:
    if given:
        return tuple(f"{prefix}.{g}" for g in given)
    return tuple(f"{prefix}[{i}]" for i in range(n))


def _check_no_feedthrough(pl: Plant, what: str) -> None:
    if np.any(pl.parts()["Dyu"] != 0.0):
        raise ModelError(f"{what}: the plant's measured outputs have direct feedthrough from u "
                         "(D != 0); a ZOH-sampled plant has none (Eq. 18) and the loop would be algebraic")


def plant_input_loop(plant: StateSpace | Plant, *, output_disturbance: bool = False,
                     constrain_input: bool = True, input_names: Sequence[str] | None = None) -> ClosedLoop:
    """Section IV: no feedback loop, the ILC adjusts the plant input u = r directly.

    System: x(k+1) = Ap x + Bu r + Bd d, y = Cy x + Dyd d (+ v).  Constrained signals:
    ``u`` (the plant input, C = 0, D = I) first, then the plant's own z outputs.

    Sample alignment: u(k) = r(k) is applied over [kT, (k+1)T) for k = 0..p-1, so the
    lifted rows of u are u(0..p-1) (offset 0) and ``Pz`` for u is the identity -- Eq. (17)
    written as Pz r <= u_max.  y keeps the one-step shift of Eq. (3): rows y(1..p) from
    r(0..p-1).  A plant z that is a state (e.g. an actuator lag output) has offset 1.

    Disturbance inputs: the plant's d, then (if ``output_disturbance``) v added to y (Eq. 1).
    """
    pl = _as_plant(plant)
    P = pl.parts()
    n, nu, nd, ny, nzp = pl.system.n_states, pl.nu, pl.nd, pl.ny, pl.nz
    nv = ny if output_disturbance else 0
    B = np.hstack([P["Bu"], P["Bd"], np.zeros((n, nv))])
    Cy, Dy = P["Cy"], np.hstack([P["Dyu"], P["Dyd"], np.eye(ny)[:, :nv]])
    C_rows, D_rows, names = [Cy], [Dy], []
    if constrain_input:
        C_rows.append(np.zeros((nu, n)))
        D_rows.append(np.hstack([np.eye(nu), np.zeros((nu, nd + nv))]))
        names += list(input_names) if input_names is not None else list(_names("u", nu))
    C_rows.append(P["Cz"])
    D_rows.append(np.hstack([P["Dzu"], P["Dzd"], np.zeros((nzp, nv))]))
    names += list(pl.z_names)
    sys = StateSpace(pl.system.A, B, np.vstack(C_rows), np.vstack(D_rows), pl.dt)
    return ClosedLoop(sys, ny=ny, nz=len(names), z_names=tuple(names), n_disturbances=nd + nv,
                      disturbance_names=_names("d", nd)[:nd] + (_names("v", nv) if nv else ()),
                      state_names=_state_names("plant", n, pl.state_names),
                      description="plant input loop (Section IV)")


def filtered_feedback_loop(plant: StateSpace | Plant, controller: StateSpace, hf: StateSpace, *,
                           output_disturbance: bool = False, constrain_controller_output: bool = True,
                           controller_output_names: Sequence[str] | None = None,
                           description: str = "filtered feedback loop (Eqs. 30-31)") -> ClosedLoop:
    """Classical control with a feedback filter H_f, Eqs. (30)-(31) (unity H_f: Eqs. 22-24).

    Blocks (all discrete, one T):
        plant (Eq. 18):      xp(k+1) = Ap xp + Bu u + Bd d,  y = Cy xp + Dyd d + v
        filter (Eq. 30):     xf(k+1) = Af xf + Bf y,          f = Cf xf + Df y
        controller (Eq. 19): xc(k+1) = Ac xc + Bc a,          u = Cc xc + Dc a,   a = r - f

    Closed-loop state ``[xc; xp; xf]`` (Eq. 23's [xc; xp] with the filter appended).
    Outputs ``[y; u; plant z]``: u is the controller/actuator signal with saturation limits
    (Eqs. 25-27, 31); it is omitted if ``constrain_controller_output`` is False (e.g. when the
    limited signal is an actuator lag output, a plant z).  Disturbances ``[d; v]`` with v the
    repeating output disturbance of Eq. (18)/(22) (present if ``output_disturbance``).

    Sample alignment: y rows y(1..p) (Eq. 3).  u rows: if Dc Df != 0, u(k) depends on r(k)
    and the rows are u(0..p-1), the samples applied during the trial (Pc of Eq. 25 with Dc on
    the diagonal); if the controller loses a step (Dc = 0) u is strictly proper in r and the
    rows are u(1..p).  Then also C_CL B_CL = 0 (Eq. 24 remark): lifting handles the relative
    degree 2 of y by the shift of Section V.E (see ``lifting.lift``).
    """
    pl = _as_plant(plant)
    _check_no_feedthrough(pl, "filtered_feedback_loop")
    for blk, name in ((controller, "controller"), (hf, "hf")):
        if not isinstance(blk, StateSpace):
            raise ModelError(f"{name} must be a StateSpace, got {type(blk).__name__}")
    T = _same_dt(pl.system, controller, hf, what="filtered_feedback_loop")
    P = pl.parts()
    ny, nu, nd, nzp = pl.ny, pl.nu, pl.nd, pl.nz
    if hf.n_inputs != ny:
        raise ModelError(f"hf has {hf.n_inputs} inputs, the plant has {ny} measured outputs")
    nf_out = hf.n_outputs
    if controller.n_inputs != nf_out:
        raise ModelError(f"controller has {controller.n_inputs} inputs, hf has {nf_out} outputs")
    if controller.n_outputs != nu:
        raise ModelError(f"controller has {controller.n_outputs} outputs, the plant has {nu} control inputs")
    m = nf_out
    nv = ny if output_disturbance else 0
    nxc, nxp, nxf = controller.n_states, pl.system.n_states, hf.n_states
    Ac, Bc, Cc, Dc = controller.A, controller.B, controller.C, controller.D
    Af, Bf, Cf, Df = hf.A, hf.B, hf.C, hf.D
    Cy, Dyd = P["Cy"], P["Dyd"]
    Zc = np.zeros
    # exogenous w = [r (m); d (nd); v (nv)]
    Iv = np.eye(ny)[:, :nv]
    # measured y = Cy xp + Dyd d + v  ->  My x + Ny w
    My = np.hstack([Zc((ny, nxc)), Cy, Zc((ny, nxf))])
    Ny = np.hstack([Zc((ny, m)), Dyd, Iv])
    # a = r - f = r - Cf xf - Df y
    Ma = -np.hstack([Zc((m, nxc)), Zc((m, nxp)), Cf]) - Df @ My
    Na = np.hstack([np.eye(m), Zc((m, nd + nv))]) - Df @ Ny
    # u = Cc xc + Dc a
    Mu = np.hstack([Cc, Zc((nu, nxp + nxf))]) + Dc @ Ma
    Nu = Dc @ Na
    A = np.vstack([
        np.hstack([Ac, Zc((nxc, nxp + nxf))]) + Bc @ Ma,
        np.hstack([Zc((nxp, nxc)), P["Ap"], Zc((nxp, nxf))]) + P["Bu"] @ Mu,
        np.hstack([Zc((nxf, nxc + nxp)), Af]) + Bf @ My,
    ])
    B = np.vstack([
        Bc @ Na,
        P["Bu"] @ Nu + np.hstack([Zc((nxp, m)), P["Bd"], Zc((nxp, nv))]),
        Bf @ Ny,
    ])
    C_rows, D_rows, names = [My], [Ny], []
    if constrain_controller_output:
        C_rows.append(Mu)
        D_rows.append(Nu)
        names += list(controller_output_names) if controller_output_names is not None else list(_names("u", nu))
    Mz = np.hstack([Zc((nzp, nxc)), P["Cz"], Zc((nzp, nxf))]) + P["Dzu"] @ Mu
    Nz = P["Dzu"] @ Nu + np.hstack([Zc((nzp, m)), P["Dzd"], Zc((nzp, nv))])
    C_rows.append(Mz)
    D_rows.append(Nz)
    names += list(pl.z_names)
    sys = StateSpace(A, B, np.vstack(C_rows), np.vstack(D_rows), T)
    states = (_state_names("controller", nxc) + _state_names("plant", nxp, pl.state_names)
              + _state_names("filter", nxf))
    return ClosedLoop(sys, ny=ny, nz=len(names), z_names=tuple(names), n_disturbances=nd + nv,
                      disturbance_names=(_names("d", nd) if nd else ()) + (_names("v", nv) if nv else ()),
                      state_names=states, description=description)


def unity_feedback_loop(plant: StateSpace | Plant, controller: StateSpace, *,
                        output_disturbance: bool = False, constrain_controller_output: bool = True,
                        controller_output_names: Sequence[str] | None = None) -> ClosedLoop:
    """Classical unity feedback, Eqs. (22)-(24); the constrained u is the controller output (Eqs. 25-27).

    State ``[xc; xp]`` and matrices exactly as Eq. (23)::

        A_CL = [[Ac, -Bc Cp], [Bp Cc, Ap - Bp Dc Cp]],  B_CL = [Bc; Bp Dc],  C_CL = [0, Cp]

    with the output disturbance v entering through -B_CL and directly in y (Eq. 22).  Dc = 0
    (a step lost for computation) is allowed: then C_CL B_CL = 0 and u has offset 1.  See
    :func:`filtered_feedback_loop` for the sample alignment.
    """
    pl = _as_plant(plant)
    if not isinstance(controller, StateSpace) or not controller.is_discrete:
        raise ModelError("unity_feedback_loop: controller must be a discrete StateSpace")
    return filtered_feedback_loop(pl, controller, unity_filter(controller.dt, pl.ny),
                                  output_disturbance=output_disturbance,
                                  constrain_controller_output=constrain_controller_output,
                                  controller_output_names=controller_output_names,
                                  description="unity feedback loop (Eqs. 22-24)")


def observer_feedback_loop(plant: StateSpace | Plant, K1: np.ndarray, K2: np.ndarray, K3: np.ndarray, *,
                           output_disturbance: bool = False, constrain_controller_output: bool = True,
                           controller_output_names: Sequence[str] | None = None) -> ClosedLoop:
    """State feedback through a steady-state Kalman filter or Luenberger observer, Eqs. (32)-(40).

        u(k) = K1 x_hat(k) + K2 r(k)                                     (32)
        x_hat(k+1) = Ap x_hat + Bu u + K3 (y(k) - Cy x_hat(k))           (33)

    Closed-loop state ``[xp; eps]``, eps = xp - x_hat (Eqs. 34-35)::

        A_CL = [[Ap + Bu K1, -Bu K1], [0, Ap - K3 Cy]],  B1 = [Bu K2; 0],  B2 = -[0; K3]

    Disturbances ``[d; v]``: plant disturbance inputs d (not known to the observer) and the
    output disturbance v (Eq. 34, present if ``output_disturbance``).  Outputs ``[y; u; plant z]``
    with u = [K1, -K1] x_CL + K2 r.

    Sample alignment: u(k) depends on r(k) through K2, so the rows of u are u(0..p-1) and the
    lifted map has K2 on its diagonal and K1 C_hat A_CL^(i-j-1) B1 below it (C_hat = [I, -I],
    Eq. 38).  Eq. (40) as printed puts K1 C_hat B1 + K2 on the diagonal, i.e. pairs x_hat(k+1)
    with r(k); the lifting here keeps every sample exact instead.
    """
    pl = _as_plant(plant)
    _check_no_feedthrough(pl, "observer_feedback_loop")
    P = pl.parts()
    n, nu, nd, ny, nzp = pl.system.n_states, pl.nu, pl.nd, pl.ny, pl.nz
    K1 = _matrix(K1, "K1", (nu, n))
    K2 = _matrix(K2, "K2", (nu, None))
    K3 = _matrix(K3, "K3", (n, ny))
    m = K2.shape[1]
    nv = ny if output_disturbance else 0
    Ap, Bu, Bd, Cy, Dyd = P["Ap"], P["Bu"], P["Bd"], P["Cy"], P["Dyd"]
    Z = np.zeros
    A = _blocks([Ap + Bu @ K1, -Bu @ K1], [Z((n, n)), Ap - K3 @ Cy])
    B = np.vstack([np.hstack([Bu @ K2, Bd, Z((n, nv))]),
                   np.hstack([Z((n, m)), Bd - K3 @ Dyd, -K3 if nv else Z((n, 0))])])
    Mu = np.hstack([K1, -K1])
    Nu = np.hstack([K2, Z((nu, nd + nv))])
    C_rows = [np.hstack([Cy, Z((ny, n))])]
    D_rows = [np.hstack([Z((ny, m)), Dyd, np.eye(ny)[:, :nv]])]
    names: list[str] = []
    if constrain_controller_output:
        C_rows.append(Mu)
        D_rows.append(Nu)
        names += list(controller_output_names) if controller_output_names is not None else list(_names("u", nu))
    C_rows.append(np.hstack([P["Cz"], Z((nzp, n))]) + P["Dzu"] @ Mu)
    D_rows.append(P["Dzu"] @ Nu + np.hstack([Z((nzp, m)), P["Dzd"], Z((nzp, nv))]))
    names += list(pl.z_names)
    sys = StateSpace(A, B, np.vstack(C_rows), np.vstack(D_rows), pl.dt)
    return ClosedLoop(sys, ny=ny, nz=len(names), z_names=tuple(names), n_disturbances=nd + nv,
                      disturbance_names=(_names("d", nd) if nd else ()) + (_names("v", nv) if nv else ()),
                      state_names=_state_names("plant", n, pl.state_names) + _state_names("estimation_error", n),
                      description="observer state feedback loop (Eqs. 32-40)")


def with_rate_outputs(cl: ClosedLoop, names: Sequence[str] | None = None) -> ClosedLoop:
    """Append the rate (z(k) - z(k-1)) / T of the chosen constrained signals as further z outputs.

    One delay state per chosen signal holds z(k-1) (appended after the loop's states; start it
    at z(-1), zero for a loop at rest).  Each rate output has the offset of its signal: for an
    offset-1 signal the rows are the rates at samples 1..p, which use z(0) from the reset state.
    Rate names are ``<name>_rate``.
    """
    chosen = list(cl.z_names) if names is None else list(names)
    idx = [cl.z_index(nm) for nm in chosen]
    s, T = cl.system, cl.dt
    ny, n = cl.ny, s.n_states
    k = len(idx)
    Cz, Dz = s.C[[ny + i for i in idx]], s.D[[ny + i for i in idx]]
    A = _blocks([s.A, np.zeros((n, k))], [Cz, np.zeros((k, k))])
    B = np.vstack([s.B, Dz])
    C = np.vstack([np.hstack([s.C, np.zeros((s.n_outputs, k))]), np.hstack([Cz, -np.eye(k)]) / T])
    D = np.vstack([s.D, Dz / T])
    offs = tuple(cl.z_offsets) + tuple(cl.z_offsets[i] for i in idx)
    return ClosedLoop(StateSpace(A, B, C, D, T), ny=ny, nz=cl.nz + k,
                      z_names=cl.z_names + tuple(f"{nm}_rate" for nm in chosen),
                      n_disturbances=cl.n_disturbances, z_offsets=offs,
                      disturbance_names=cl.disturbance_names,
                      state_names=(cl.state_names + tuple(f"{nm}_prev" for nm in chosen)) if cl.state_names else (),
                      r0_to_x0=None if cl.r0_to_x0 is None else np.vstack([cl.r0_to_x0, np.zeros((k, cl.m))]),
                      description=cl.description + " + rates")


# ----------------------------------------------------------------------------- reference scenario

#: DESIGN.md section 4 defaults (SI units): I kg m^2, b N m s/rad, tau s, Kp N m/rad, Kv s, T s.
REFERENCE_PARAMS: Mapping[str, float] = {"I": 10.0, "b": 1.0, "tau": 0.02, "Kp": 1000.0,
                                          "Kv": 0.14, "T": 0.01}


def _param(params: Mapping[str, Any], key: str, default: float, *, positive: bool) -> float:
    v = params.get(key, default)
    if isinstance(v, bool):
        raise ModelError(f"reference_loop: parameter {key!r} must be a number, got {v!r}")
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise ModelError(f"reference_loop: parameter {key!r} must be a number, got {v!r}") from None
    if not math.isfinite(x) or (x <= 0.0 if positive else x < 0.0):
        raise ModelError(f"reference_loop: parameter {key!r} must be {'> 0' if positive else '>= 0'} "
                         f"and finite, got {v!r}")
    return x


def link_plant(params: Mapping[str, Any] | None = None) -> Plant:
    """The sampled one-link robot with actuator lag of DESIGN.md section 4.

    Continuous ``I q'' + b q' = u`` (Eq. 46) and ``tau u' = w - u``, ZOH at T:
    states ``[q, qd, u]`` (rad, rad/s, N m), input w (N m), outputs ``[q; u]`` (y = q, z = u).
    """
    params = {} if params is None else params
    I = _param(params, "I", REFERENCE_PARAMS["I"], positive=True)
    b = _param(params, "b", REFERENCE_PARAMS["b"], positive=False)
    tau = _param(params, "tau", REFERENCE_PARAMS["tau"], positive=True)
    T = _param(params, "T", REFERENCE_PARAMS["T"], positive=True)
    link = StateSpace([[0.0, 1.0], [0.0, -b / I]], [[0.0], [1.0 / I]], [[1.0, 0.0]], None, None)
    return actuated_plant(link, first_order_lag(tau), T, z_names=("u",), state_names=("q", "qd", "u"))


def reference_loop(params: Mapping[str, Any] | None = None, *, constrain_command: bool = False) -> ClosedLoop:
    """The reference scenario of DESIGN.md section 4 (the paper's Section VII) from a plain dict.

    Keys (SI units; defaults in :data:`REFERENCE_PARAMS`): I (kg m^2), b (N m s/rad), tau (s),
    Kp (N m/rad), Kv (s), T (s).  Other keys are ignored (the dict may be the whole plant
    YAML), except ``controller``: "p_rate" (default, DESIGN.md), or the ``pd`` / ``pid`` forms
    of sim_plant, w(k) = Kp e(k) + Kd (e(k) - e(k-1))/T [+ Ki s(k), s(k) = s(k-1) + T e(k)],
    with e(-1) = e(0) and s(-1) = 0 (keys Kd, Ki).

    Loop (p_rate): plant ``I q'' + b q' = u``, actuator ``tau u' = w - u``, ZOH at T;
    ``w(k) = Kp (r(k) - f(k))``, ``f(k) = q(k) + Kv (q(k) - q(k-1)) / T`` with q(-1) = q(0).
    State ``[q, qd, u, q_prev]`` (x_f = q(k-1), so the reset x_f(0) = q(0) is 0 at rest).
    Outputs ``y = q`` (rad), ``z = [u]`` (actuator torque, N m, offset 1: rows u(1..p)); with
    ``constrain_command`` also the controller output ``w`` (offset 0: rows w(0..p-1)).
    """
    params = {} if params is None else params
    if not isinstance(params, Mapping):
        raise ModelError(f"reference_loop: params must be a mapping, got {type(params).__name__}")
    plant = link_plant(params)
    T = plant.dt
    Kp = _param(params, "Kp", REFERENCE_PARAMS["Kp"], positive=True)
    kind = params.get("controller", "p_rate")
    wname = ("w",) if constrain_command else None
    if kind == "p_rate":
        Kv = _param(params, "Kv", REFERENCE_PARAMS["Kv"], positive=False)
        cl = filtered_feedback_loop(plant, proportional(Kp, T), rate_feedback(Kv, T),
                                    constrain_controller_output=constrain_command,
                                    controller_output_names=wname,
                                    description="reference scenario: P control with rate feedback, "
                                                "actuator lag (DESIGN.md section 4)")
        return ClosedLoop(cl.system, cl.ny, cl.nz, cl.z_names, state_names=("q", "qd", "u", "q_prev"),
                          description=cl.description)
    if kind in ("pd", "pid"):
        Kd = _param(params, "Kd", 0.0, positive=False)
        Ki = _param(params, "Ki", 0.0, positive=False) if kind == "pid" else 0.0
        # x_c = [e(k-1), s(k-1)]: w = Kp e + Kd (e - e(k-1))/T + Ki (s(k-1) + T e)
        ctrl = StateSpace([[0.0, 0.0], [0.0, 1.0]], [[1.0], [T]], [[-Kd / T, Ki]],
                          [[Kp + Kd / T + Ki * T]], T)
        cl = filtered_feedback_loop(plant, ctrl, unity_filter(T),
                                    constrain_controller_output=constrain_command,
                                    controller_output_names=wname,
                                    description=f"reference scenario with {kind} control, actuator lag")
        G = np.zeros((cl.n_states, 1))
        G[0, 0] = 1.0  # e(-1) = e(0) = r(0) - q(0): the r(0) part (q(0) is in x0)
        return ClosedLoop(cl.system, cl.ny, cl.nz, cl.z_names,
                          state_names=("e_prev", "s_prev", "q", "qd", "u"), r0_to_x0=G,
                          description=cl.description)
    raise ModelError(f"reference_loop: unknown controller {kind!r}; expected 'p_rate', 'pd' or 'pid'")
