"""Continuous-time one-link robot under a digital controller with a saturating actuator.

ROS-free (numpy and scipy). This is the stand-in for hardware: it integrates the
continuous-time dynamics between samples; the ILC only has a discrete model. The dynamics
are written here on their own (this package does not use ilc_qp_ros), so the plant is an
independent check of the ILC's models; the matrix exponentials come from scipy.

Plant (the paper's Eq. (46), with optional nonlinear terms, both off by default)::

    I q'' + b q' = u - G sin(q) - F_c tanh(q' / v_s)

with G = ``gravity_torque`` (m g l, a disturbance that repeats every trial) and
F_c = ``coulomb_friction`` (sign function smoothed over v_s = ``friction_velocity``).

Actuator: a first-order lag ``tau u' = w - u`` whose output u is a *clamped
integrator* on [u_min, u_max]: while u sits at a limit and the drive w - u pushes
further out, u' = 0; as soon as the drive reverses, u leaves the limit. There is no
hidden wind-up state. Because the controller output w is held constant over each
sample interval (zero-order hold), the lag solution on [kT, (k+1)T) is::

    u(t) = clip(w(k) + (u(k) - w(k)) exp(-(t - kT)/tau), u_min, u_max)

exactly: the unclamped exponential is monotone, so once it reaches a limit it
stays beyond it for the rest of the interval. Consequently, with nothing clamping,
u moves monotonically from u(k) to u(k+1) between samples, so **limits on u at the
sample times imply the same limits at every instant in between** (the sample-time
torque constraints of Eqs. (29)/(31) are enough for this actuator).

Digital controller, period T, from the measured position y(k) = q(kT) + noise(k):

* ``p_rate`` (the reference scenario): f(k) = y(k) + Kv (y(k) - y(k-1))/T with
  y(-1) = y(0); w(k) = Kp (r(k) - f(k)).
* ``pd``: e(k) = r(k) - y(k), e(-1) = e(0); w(k) = Kp e(k) + Kd (e(k) - e(k-1))/T.
* ``pid``: as ``pd`` plus Ki s(k) with s(k) = s(k-1) + T e(k), s(-1) = 0 (backward
  rectangle; the controller does not see the actuator limit, so s can wind up, as
  on hardware whose drive clamps internally).
* ``open_loop``: w(k) = r(k), the reference read as a torque in N m (for
  identification and tests; no feedback).

Sample alignment: r(k), k = 0..p-1, is applied (through w(k)) over [kT, (k+1)T).
Every sampled signal is returned at k = 0..p (k = 0 is the reset state, k = p the
end of the trial); the controller output w(k) exists for k = 0..p-1.

Demanded torque: the output of an *unclamped shadow* of the actuator lag,
``tau u_d' = w - u_d``, u_d(0) = u(0), driven by the same controller output w as
the real actuator. It is the torque the actuator would have produced had it no
limit, given the controller's actual command history. u_d = u until the clamp
first engages; afterwards u_d - u decays as exp(-t/tau) once the drive comes back
inside the limits. (The raw w is also returned; it jumps with every proportional
kick and is not itself a torque the actuator ever produces.) So "u_d exceeds
115 N m while u never does" means the controller asked the actuator for more
torque than it has, at the same point of the lag where the ILC constrains u.

Integration: ``exact`` uses the matrix exponential of the linear [q, q', u]
system over each interval, split at the instant the clamp engages (computed in
closed form from the lag), so it is exact to rounding at any step; ``rk4`` is
fixed-step RK4 on (q, q') with ``substeps`` steps per sample (the substep that
contains the clamp instant is split there), with u(t) taken from the closed form
above, so the limit holds exactly at every instant for both methods.
"""

from __future__ import annotations

import functools
import math
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike
from threadpoolctl import ThreadpoolController

from .params import PlantParams

__all__ = [
    "IntersampleRecord",
    "InvalidReferenceError",
    "Plant",
    "StreamingPlant",
    "TrialResult",
    "check_reference",
    "simulate_trial",
]


#: A sample counts as saturated when the clamp removes more than this fraction of the
#: limit magnitude from the torque (the clamp itself always acts, however small the excess).
SATURATION_RTOL = 1e-9


class InvalidReferenceError(ValueError):
    """A reference trajectory has the wrong shape or non-finite values."""


# ---------------------------------------------------------------------- results


@dataclass(frozen=True, eq=False)
class IntersampleRecord:
    """The continuous-time solution on the substep grid t = j T/substeps, j = 0..p*substeps.

    Attributes (all shape ``(p*substeps + 1,)``):
        t: s. position: rad. velocity: rad/s. applied_torque: N m (the clamped
        actuator output u). demanded_torque: N m (the unclamped shadow u_d).
    """

    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    applied_torque: np.ndarray
    demanded_torque: np.ndarray


@dataclass(frozen=True, eq=False)
class TrialResult:
    """One trial of the plant.

    Shapes: ``S = p + 1`` samples k = 0..p, ``p`` control intervals k = 0..p-1.

    Attributes:
        t: ``(S,)`` s, t[k] = k T (trial time; k = 0 is the reset state).
        reference: ``(p,)`` rad (N m with ``open_loop``), r(k), applied over [kT, (k+1)T).
        position: ``(S,)`` rad, true q(kT).
        measured: ``(S,)`` rad, y(k) = q(kT) + noise(k), what the controller used
            and what a sensor reports (equal to ``position`` without noise).
        velocity: ``(S,)`` rad/s, q'(kT).
        applied_torque: ``(S,)`` N m, actuator output u(kT), always within limits.
        demanded_torque: ``(S,)`` N m, unclamped shadow lag u_d(kT) (module doc).
        command: ``(p,)`` N m, controller output w(k), held over [kT, (k+1)T).
        saturated: ``(S,)`` bool; saturated[k] (k >= 1) is True when the clamp was
            engaged at some instant of the interval ((k-1)T, kT] that ends at
            sample k and took off more than SATURATION_RTOL of the limit (roundoff
            at a limit the torque rides exactly is not saturation); saturated[0] is
            False (no interval precedes the reset).
        intersample: the substep-grid solution, if requested.
    """

    t: np.ndarray
    reference: np.ndarray
    position: np.ndarray
    measured: np.ndarray
    velocity: np.ndarray
    applied_torque: np.ndarray
    demanded_torque: np.ndarray
    command: np.ndarray
    saturated: np.ndarray
    intersample: IntersampleRecord | None = None

    @property
    def p(self) -> int:
        """Reference samples (control intervals) in the trial."""
        return int(self.reference.shape[0])

    @property
    def peak_applied(self) -> float:
        """max |u(kT)|, N m."""
        return float(np.max(np.abs(self.applied_torque)))

    @property
    def peak_demanded(self) -> float:
        """max |u_d(kT)|, N m."""
        return float(np.max(np.abs(self.demanded_torque)))

    @property
    def saturated_samples(self) -> int:
        """Number of sample intervals in which the clamp engaged."""
        return int(np.count_nonzero(self.saturated))


# ---------------------------------------------------------------------- maths helpers


@functools.cache
def _blas() -> ThreadpoolController:
    return ThreadpoolController()


def _one_blas_thread() -> AbstractContextManager[Any]:
    """A context in which BLAS/LAPACK run on one thread, for the matrix exponentials below.

    They are 3x3 and 4x4 (one per clamp instant and intersample point, so up to thousands
    per trial): OpenBLAS's threads only add overhead to them, most when the cores are busy
    (README, "Dependencies").
    """
    return _blas().limit(limits=1, user_api="blas")


def _zoh(A: np.ndarray, B: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Phi = e^{A t}, Gamma = int_0^t e^{A s} ds B (exact zero-order-hold transition).

    One matrix exponential, ``expm([[A, B], [0, 0]] t) = [[Phi, Gamma], [0, 1]]`` (what
    scipy.signal.cont2discrete's "zoh" computes, without importing scipy.signal: about 45 MB
    and 0.6 s per process).
    """
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = np.asarray(A, dtype=float) * t, np.asarray(B, dtype=float).reshape(n) * t
    with _one_blas_thread():
        E = scipy.linalg.expm(M)
    return E[:n, :n], E[:n, n]


def check_reference(reference: ArrayLike, p: int) -> np.ndarray:
    """Return r as a float ``(p,)`` array, or raise :class:`InvalidReferenceError`.

    Accepts shape ``(p,)`` or ``(p, 1)``; values in rad, all finite.
    """
    try:
        r = np.asarray(reference, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidReferenceError(f"reference is not numeric: {exc}") from None
    if r.ndim == 2 and r.shape[1] == 1:
        r = r[:, 0]
    if r.ndim != 1:
        raise InvalidReferenceError(f"reference must have shape ({p},), got {r.shape}")
    if r.shape[0] != p:
        raise InvalidReferenceError(f"reference has {r.shape[0]} samples, expected p = {p}")
    bad = ~np.isfinite(r)
    if bad.any():
        k = int(np.flatnonzero(bad)[0])
        raise InvalidReferenceError(
            f"reference holds {int(bad.sum())} non-finite value(s); first at sample {k}: {r[k]!r}")
    return r.copy()


# ---------------------------------------------------------------------- controller


class _Controller:
    """The digital controller of one joint; call :meth:`output` once per sample k = 0, 1, ...

    Pure arithmetic on r and y. (The arm's compiled loop holds the same law per joint,
    ``sim_plant.arm._control``; the one-link arm is checked against this plant to rounding.)"""

    def __init__(self, kind: str, Kp: float, Kv: float, Kd: float, Ki: float, T: float) -> None:
        self.kind = kind
        self.Kp, self.Kv, self.Kd, self.Ki, self.T = Kp, Kv, Kd, Ki, T
        self._prev: Any = None  # y(k-1) for p_rate, e(k-1) for pd/pid
        self._sum: Any = 0.0

    @classmethod
    def of(cls, params: PlantParams) -> "_Controller":
        """The controller of the one-link plant's parameters."""
        return cls(params.controller, params.Kp, params.Kv, params.Kd, params.Ki, params.T)

    def output(self, r: Any, y: Any) -> Any:
        if self.kind == "open_loop":
            return r
        if self.kind == "p_rate":
            prev = y if self._prev is None else self._prev
            self._prev = y
            f = y + self.Kv * (y - prev) / self.T
            return self.Kp * (r - f)
        e = r - y
        prev = e if self._prev is None else self._prev
        self._prev = e
        w = self.Kp * e + self.Kd * (e - prev) / self.T
        if self.kind == "pid":
            self._sum += self.T * e
            w += self.Ki * self._sum
        return w


# ---------------------------------------------------------------------- integrators


class _Interval:
    """The closed-form actuator on one sample interval: u(s), s in [0, T], and its clamp."""

    __slots__ = ("w", "u0", "tau", "lo", "hi", "t_clamp", "limit", "u_end", "excess")

    def __init__(self, w: float, u0: float, T: float, tau: float, lo: float, hi: float) -> None:
        self.w, self.u0, self.tau, self.lo, self.hi = w, u0, tau, lo, hi
        free_end = w + (u0 - w) * math.exp(-T / tau)
        #: how far the unclamped lag would end beyond the limit, N m (0 when it does not)
        self.excess = max(free_end - hi, lo - free_end, 0.0)
        self.limit: float | None
        if free_end > hi:
            self.limit = hi
        elif free_end < lo:
            self.limit = lo
        else:
            self.limit = None
        if self.limit is None:
            self.t_clamp = math.inf
            self.u_end = free_end
        else:
            # w beyond the limit, u0 within it: the exponential reaches it at t_clamp.
            ratio = (w - u0) / (w - self.limit)
            self.t_clamp = min(max(tau * math.log(ratio), 0.0), T) if ratio > 1.0 else 0.0
            self.u_end = self.limit

    def u(self, s: float) -> float:
        if s >= self.t_clamp and self.limit is not None:  # t_clamp is inf without a limit
            return self.limit
        v = self.w + (self.u0 - self.w) * math.exp(-s / self.tau)
        return min(max(v, self.lo), self.hi)


class _Exact:
    """Exact transition of x = [q, q', u] for linear mechanics (I q'' + b q' = u)."""

    def __init__(self, params: PlantParams) -> None:
        I, b, tau = params.I, params.b, params.tau
        self.A = np.array([[0.0, 1.0, 0.0], [0.0, -b / I, 1.0 / I], [0.0, 0.0, -1.0 / tau]])
        self.B = np.array([0.0, 0.0, 1.0 / tau])
        self.Ac = self.A.copy()
        self.Ac[2, 2] = 0.0  # clamped: u' = 0, u held at the limit
        self._free: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._held: dict[float, np.ndarray] = {}

    def free(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        hit = self._free.get(t)
        if hit is None:
            hit = self._free[t] = _zoh(self.A, self.B, t)
            if len(self._free) > 4096:
                self._free.clear()
        return hit

    def held(self, t: float) -> np.ndarray:
        hit = self._held.get(t)
        if hit is None:
            with _one_blas_thread():
                hit = self._held[t] = scipy.linalg.expm(self.Ac * t)
            if len(self._held) > 4096:
                self._held.clear()
        return hit

    def at(self, x0: np.ndarray, iv: _Interval, s: float, x_clamp: np.ndarray | None) -> np.ndarray:
        """State at time s into the interval (x_clamp: state at the clamp instant)."""
        if s <= iv.t_clamp:
            Phi, Gam = self.free(s)
            x = Phi @ x0 + Gam * iv.w
            x[2] = iv.u(s)
            return x
        assert x_clamp is not None
        x = self.held(s - iv.t_clamp) @ x_clamp
        x[2] = iv.limit
        return x


def _rk4_segment(f: Callable[[float, float, float], float], iv: _Interval,
                 q: float, v: float, s0: float, s1: float) -> tuple[float, float]:
    """One RK4 step of (q' = v, v' = f(u(s), q, v)) from s0 to s1 inside an interval."""
    h = s1 - s0
    sm = s0 + 0.5 * h
    u0, um, u1 = iv.u(s0), iv.u(sm), iv.u(s1)
    k1q, k1v = v, f(u0, q, v)
    k2q, k2v = v + 0.5 * h * k1v, f(um, q + 0.5 * h * k1q, v + 0.5 * h * k1v)
    k3q, k3v = v + 0.5 * h * k2v, f(um, q + 0.5 * h * k2q, v + 0.5 * h * k2v)
    k4q, k4v = v + h * k3v, f(u1, q + h * k3q, v + h * k3v)
    return (q + h / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q),
            v + h / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v))


class _Dynamics:
    """One sample interval of the plant under a held controller output: the one home of the
    continuous-time solution, used by every trial (:func:`simulate_trial`) and by the
    streaming loop (:class:`StreamingPlant`)."""

    def __init__(self, params: PlantParams) -> None:
        P = self.P = params
        self.exact = _Exact(P) if P.method == "exact" else None
        self.a_T = math.exp(-P.T / P.tau)
        self.sat_scale = max(abs(P.u_max), abs(P.u_min), 1.0)
        h = P.T / P.substeps
        self.grid = [j * h for j in range(1, P.substeps)] + [P.T]
        I, b, G, Fc, vs = P.I, P.b, P.gravity_torque, P.coulomb_friction, P.friction_velocity

        def accel(uu: float, qq: float, vv: float) -> float:
            return (uu - b * vv - G * math.sin(qq) - Fc * math.tanh(vv / vs)) / I

        self.accel = accel

    def interval(self, q: float, v: float, u: float, ud: float, w: float,
                 fine: dict[str, np.ndarray] | None = None, j1: int = 0) -> tuple[float, float, float, float, bool]:
        """State (q, q', u, u_d) one period T after (q, v, u, ud) under controller output w held,
        and whether the clamp took off more than roundoff in the interval. ``fine``: the substep
        grid's arrays, filled from index ``j1`` on (the interval's interior points). Afterwards
        ``excess`` holds how far (N m) the unclamped lag would have ended beyond the limit."""
        P, T = self.P, self.P.T
        iv = _Interval(w, u, T, P.tau, P.u_min, P.u_max)
        # Flag the sample only when the clamp takes off more than roundoff: a trajectory that
        # rides the limit exactly (as the constrained ILC's does) ends on it to ~1e-13 N m.
        sat = iv.limit is not None and iv.t_clamp < T and iv.excess > SATURATION_RTOL * self.sat_scale
        self.excess = iv.excess if iv.limit is not None and iv.t_clamp < T else 0.0
        if self.exact is not None:
            exact = self.exact
            x0 = np.array([q, v, u])
            x_clamp = exact.at(x0, iv, iv.t_clamp, None) if iv.limit is not None else None
            if fine is not None:
                for j, s in enumerate(self.grid[:-1], start=j1):
                    xs = exact.at(x0, iv, s, x_clamp)
                    fine["q"][j], fine["v"][j], fine["u"][j] = xs
                    fine["ud"][j] = w + (ud - w) * math.exp(-s / P.tau)
            x = exact.at(x0, iv, T, x_clamp)
            q, v = float(x[0]), float(x[1])
        else:
            s0 = 0.0
            for j, s1 in enumerate(self.grid, start=j1):
                if s0 < iv.t_clamp < s1:  # split the substep at the clamp instant
                    q, v = _rk4_segment(self.accel, iv, q, v, s0, iv.t_clamp)
                    q, v = _rk4_segment(self.accel, iv, q, v, iv.t_clamp, s1)
                else:
                    q, v = _rk4_segment(self.accel, iv, q, v, s0, s1)
                s0 = s1
                if fine is not None and s1 < T:
                    fine["q"][j], fine["v"][j], fine["u"][j] = q, v, iv.u(s1)
                    fine["ud"][j] = w + (ud - w) * math.exp(-s1 / P.tau)
        return q, v, iv.u_end, w + (ud - w) * self.a_T, sat


# ---------------------------------------------------------------------- trial


def simulate_trial(params: PlantParams, reference: ArrayLike, *,
                   noise: ArrayLike | None = None,
                   record_intersample: bool = False) -> TrialResult:
    """Run one trial from the reset state; a pure, deterministic function.

    Implements the sampled closed loop of the reference scenario around the
    continuous-time plant of Eq. (46) (module docstring for every definition).

    Args:
        params: the plant parameters (``p`` fixes the reference length).
        reference: r(0..p-1), rad, shape ``(p,)``.
        noise: position-measurement noise at k = 0..p, rad, shape ``(p+1,)``
            (None: no noise; :class:`Plant` draws it from ``noise_std``/``noise_seed``).
        record_intersample: also return the solution on the substep grid.

    Returns:
        :class:`TrialResult`.

    Raises:
        InvalidReferenceError: wrong shape or non-finite reference.
    """
    P = params
    p, T, S = P.p, P.T, P.substeps
    r = check_reference(reference, p)
    if noise is None:
        n = np.zeros(p + 1)
    else:
        n = np.asarray(noise, dtype=np.float64)
        if n.shape != (p + 1,) or not np.all(np.isfinite(n)):
            raise ValueError(f"noise must be a finite array of shape ({p + 1},), got {n.shape}")

    q_out = np.empty(p + 1)
    v_out = np.empty(p + 1)
    u_out = np.empty(p + 1)
    ud_out = np.empty(p + 1)
    w_out = np.empty(p)
    sat = np.zeros(p + 1, dtype=bool)
    fine = None
    if record_intersample:
        fine = {k: np.empty(p * S + 1) for k in ("q", "v", "u", "ud")}

    ctrl = _Controller.of(P)
    dyn = _Dynamics(P)
    q, v, u, ud = P.q0, P.qd0, P.u0, P.u0
    for k in range(p):
        q_out[k], v_out[k], u_out[k], ud_out[k] = q, v, u, ud
        if fine is not None:
            j0 = k * S
            fine["q"][j0], fine["v"][j0], fine["u"][j0], fine["ud"][j0] = q, v, u, ud
        w = ctrl.output(r[k], q + n[k])
        w_out[k] = w
        q, v, u, ud, sat[k + 1] = dyn.interval(q, v, u, ud, w, fine, k * S + 1)

    q_out[p], v_out[p], u_out[p], ud_out[p] = q, v, u, ud
    intersample = None
    if fine is not None:
        fine["q"][-1], fine["v"][-1], fine["u"][-1], fine["ud"][-1] = q, v, u, ud
        intersample = IntersampleRecord(np.arange(p * S + 1) * (T / S), fine["q"], fine["v"],
                                        fine["u"], fine["ud"])
    return TrialResult(
        t=np.arange(p + 1) * T, reference=r, position=q_out, measured=q_out + n,
        velocity=v_out, applied_torque=u_out, demanded_torque=ud_out, command=w_out,
        saturated=sat, intersample=intersample)


class Plant:
    """The plant across trials: parameters plus a seeded measurement-noise stream.

    Every trial resets the physical state to (q0, qd0, u0); only the noise
    generator carries over, so a sequence of trials is reproducible from
    ``noise_seed`` (call :meth:`reset_noise` to restart it).
    """

    def __init__(self, params: PlantParams | None = None) -> None:
        self._params = params if params is not None else PlantParams()
        self._rng = np.random.default_rng(self._params.noise_seed)
        self.trials_run = 0

    @property
    def params(self) -> PlantParams:
        return self._params

    @params.setter
    def params(self, params: PlantParams) -> None:
        """Replace the parameters (effective from the next trial); a new seed restarts the noise."""
        reseed = params.noise_seed != self._params.noise_seed
        self._params = params
        if reseed:
            self.reset_noise()

    def reset_noise(self) -> None:
        """Restart the noise stream from ``noise_seed``."""
        self._rng = np.random.default_rng(self._params.noise_seed)

    def run_trial(self, reference: ArrayLike, *, record_intersample: bool = False) -> TrialResult:
        """Reset the state, run r(0..p-1) (rad), return the :class:`TrialResult`."""
        P = self._params
        noise = None
        if P.noise_std > 0.0:
            noise = self._rng.normal(0.0, P.noise_std, size=P.p + 1)
        result = simulate_trial(P, reference, noise=noise, record_intersample=record_intersample)
        self.trials_run += 1
        return result


class StreamingPlant:
    """The plant as a robot that takes one position command per sample period, its state carried on.

    What a robot under a forward position controller does, sample by sample: at every
    instant t_k = k T it measures y(k) = q(t_k) + noise(k), its digital controller turns the
    command in force and y(k) into w(k), and the link moves under w(k) held over
    [t_k, t_{k+1}). Unlike :class:`Plant`, nothing is reset between trials: the link, the
    actuator and the controller keep their state (only a motion brings the link back), so
    k = 0 of a trial is whatever state the robot is in then. Started from
    (q0, qd0, u0) at rest, with the controller's memory y(-1) = y(0), exactly as a trial of
    :func:`simulate_trial` starts: a trial run from that state gives the same samples.

    Attributes:
        cycles: sample periods advanced. saturated_cycles: those in which the actuator's
            clamp took off more than roundoff (as ``TrialResult.saturated``). max_excess: the
            most the clamp took off in any period, N m (how far past its limit the
            controller asked the actuator to go).
    """

    def __init__(self, params: PlantParams | None = None) -> None:
        self._params = params if params is not None else PlantParams()
        P = self._params
        self._dyn = _Dynamics(P)
        self._ctrl = _Controller.of(P)
        self._rng = np.random.default_rng(P.noise_seed)
        self.q, self.v, self.u, self.ud = P.q0, P.qd0, P.u0, P.u0
        self.cycles = 0
        self.saturated_cycles = 0
        self.max_excess = 0.0

    @property
    def params(self) -> PlantParams:
        return self._params

    @params.setter
    def params(self, params: PlantParams) -> None:
        """New parameters from the next sample period on; the state and the controller's memory stay."""
        memory = (self._ctrl._prev, self._ctrl._sum) if self._ctrl.kind == params.controller else (None, 0.0)
        reseed = params.noise_seed != self._params.noise_seed
        self._params = params
        self._dyn = _Dynamics(params)
        self._ctrl = _Controller.of(params)
        self._ctrl._prev, self._ctrl._sum = memory
        if reseed:
            self._rng = np.random.default_rng(params.noise_seed)

    def advance(self, command: float) -> tuple[float, float, float, bool]:
        """One sample period: measure at t_k, hold ``command`` (rad) over [t_k, t_{k+1}).

        Returns:
            (y(k), q'(t_k), u(t_k), saturated): the sample of the instant t_k (measured
            position, velocity, applied torque) and whether the clamp acted in the period
            that follows.
        """
        P = self._params
        y = self.q + (float(self._rng.normal(0.0, P.noise_std)) if P.noise_std > 0.0 else 0.0)
        sample = (y, self.v, self.u)
        w = self._ctrl.output(float(command), y)
        self.q, self.v, self.u, self.ud, sat = self._dyn.interval(self.q, self.v, self.u, self.ud, w)
        self.cycles += 1
        self.saturated_cycles += bool(sat)
        self.max_excess = max(self.max_excess, self._dyn.excess)
        return (*sample, bool(sat))
