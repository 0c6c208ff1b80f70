"""Controllers, feedback filters and observer/regulator gains of the closed loops.

* Controllers in the form of Eq. (19), ``x_c(k+1) = Ac x_c + Bc a``, ``u = Cc x_c + Dc a``
  with a the actuating signal (error): :func:`proportional`, :func:`proportional_delay`,
  :func:`pd` / :func:`pd_delay` (Eq. 20), :func:`pd_from_continuous`, :func:`integral`,
  :func:`pid` (Eq. 21), :func:`compensator` (one zero, one pole; Section V.E).
* Feedback filters H_f in the form of Eq. (30): :func:`unity_filter`, :func:`rate_feedback`,
  :func:`low_pass_filter`.
* Gains of the observer loop, Eqs. (32)-(33): :func:`kalman_predictor_gain`,
  :func:`place_observer`, :func:`place_state_feedback`, :func:`lqr_gain`,
  :func:`dc_reference_gain`.

Every block is a discrete :class:`~.statespace.StateSpace` at the sample period T.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import scipy.linalg

from .plant import Plant, as_plant
from .statespace import ModelError, StateSpace, as_gain, as_matrix, block_matrix, sample_time

__all__ = [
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
]


# ----------------------------------------------------------------------------- controllers, Eq. (19)
# x_c(k+1) = Ac x_c(k) + Bc a(k),  u(k) = Cc x_c(k) + Dc a(k);  a = actuating signal (error).


def _static(K: np.ndarray, T: float) -> StateSpace:
    nu, ny = K.shape
    return StateSpace(np.zeros((0, 0)), np.zeros((0, ny)), np.zeros((nu, 0)), K, T)


def proportional(Kp: Any, T: float) -> StateSpace:
    """Proportional control u(k) = Kp a(k), no computation delay: Ac, Bc, Cc empty, Dc = Kp.

    Kp: scalar or (nu, ny) matrix.  Section V.E, controller (1).
    """
    return _static(as_gain(Kp, "Kp"), sample_time(T))


def proportional_delay(Kp: Any, T: float) -> StateSpace:
    """Proportional control with one step for computation, u(k) = Kp a(k-1).

    Dc = 0, Ac = 0, Bc = I, Cc = Kp (so Cc Bc = Kp).  Section V.E, controller (2).
    """
    K = as_gain(Kp, "Kp")
    nu, ny = K.shape
    return StateSpace(np.zeros((ny, ny)), np.eye(ny), K, np.zeros((nu, ny)), sample_time(T))


def pd(K1: Any, K2: Any, T: float) -> StateSpace:
    """PD without the computation delay, u(k) = K1 a(k) + K2 a(k-1).

    Ac = 0, Bc = I, Cc = K2, Dc = K1 (the alternative after Eq. 20).  See
    :func:`pd_from_continuous` for K1, K2 from Kp, Kd.
    """
    K1, K2 = as_gain(K1, "K1"), as_gain(K2, "K2")
    if K1.shape != K2.shape:
        raise ModelError(f"pd: K1 {K1.shape} and K2 {K2.shape} must have the same shape")
    ny = K1.shape[1]
    return StateSpace(np.zeros((ny, ny)), np.eye(ny), K2, K1, sample_time(T))


def pd_delay(K1: Any, K2: Any, T: float) -> StateSpace:
    """PD with one step for computation, u(k) = K1 a(k-2) + K2 a(k-1), Eq. (20).

    x_c = [a(k-2); a(k-1)], Ac = [[0, I], [0, 0]], Bc = [0; I], Cc = [K1, K2], Dc = 0.
    """
    K1, K2 = as_gain(K1, "K1"), as_gain(K2, "K2")
    if K1.shape != K2.shape:
        raise ModelError(f"pd_delay: K1 {K1.shape} and K2 {K2.shape} must have the same shape")
    nu, ny = K1.shape
    Z, I = np.zeros((ny, ny)), np.eye(ny)
    return StateSpace(block_matrix([Z, I], [Z, Z]), np.vstack([Z, I]), np.hstack([K1, K2]),
                      np.zeros((nu, ny)), sample_time(T))


def pd_from_continuous(Kp: Any, Kd: Any, T: float, *, delay: bool) -> StateSpace:
    """u = Kp e + Kd de/dt with a backward-difference derivative (Section V.E (3)).

    delay=False: u(k) = Kp e(k) + Kd (e(k) - e(k-1))/T   -> :func:`pd` with K1 = Kp + Kd/T, K2 = -Kd/T.
    delay=True:  u(k) = Kp e(k-1) + Kd (e(k-1) - e(k-2))/T -> :func:`pd_delay` with
    K1 = -Kd/T, K2 = Kp + Kd/T (Eq. 20).
    """
    T = sample_time(T)
    Kp_, Kd_ = as_gain(Kp, "Kp"), as_gain(Kd, "Kd")
    if Kp_.shape != Kd_.shape:
        raise ModelError(f"pd_from_continuous: Kp {Kp_.shape} and Kd {Kd_.shape} differ in shape")
    if delay:
        return pd_delay(-Kd_ / T, Kp_ + Kd_ / T, T)
    return pd(Kp_ + Kd_ / T, -Kd_ / T, T)


def integral(Ki: Any, T: float) -> StateSpace:
    """Integral control, u(k+1) = u(k) + Ki T a(k): Ac = Cc = I, Dc = 0, Bc = Ki T.

    Section V.E, controller (4).  Ki: scalar or (nu, ny); the state is u itself (nu states).
    """
    K = as_gain(Ki, "Ki")
    T = sample_time(T)
    nu, ny = K.shape
    return StateSpace(np.eye(nu), K * T, np.eye(nu), np.zeros((nu, ny)), T)


def pid(K1: Any, K2: Any, Ki: Any, T: float) -> StateSpace:
    """PID with one step for computation, Eq. (21).

    x_c = [a(k-2); a(k-1); s(k)] with s(k+1) = s(k) + T a(k);
    u(k) = K1 a(k-2) + K2 a(k-1) + Ki s(k);  Ac = [[0, I, 0], [0, 0, 0], [0, 0, I]],
    Bc = [0; I; T I], Cc = [K1, K2, Ki], Dc = 0.
    """
    K1, K2, Ki_ = as_gain(K1, "K1"), as_gain(K2, "K2"), as_gain(Ki, "Ki")
    if not (K1.shape == K2.shape == Ki_.shape):
        raise ModelError(f"pid: K1 {K1.shape}, K2 {K2.shape}, Ki {Ki_.shape} must share a shape")
    T = sample_time(T)
    nu, ny = K1.shape
    Z, I = np.zeros((ny, ny)), np.eye(ny)
    A = block_matrix([Z, I, Z], [Z, Z, Z], [Z, Z, I])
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
    return StateSpace(pole * I, I, gain * (pole - zero) * I, gain * I, sample_time(T))


# ----------------------------------------------------------------------------- feedback filters, Eq. (30)
# x_f(k+1) = Af x_f(k) + Bf y(k),  f(k) = Cf x_f(k) + Df y(k)


def unity_filter(T: float, ny: int = 1) -> StateSpace:
    """H_f = 1 (no states, Df = I): unity feedback."""
    return _static(np.eye(int(ny)), sample_time(T))


def rate_feedback(Kv: Any, T: float, ny: int = 1) -> StateSpace:
    """Rate feedback f(k) = y(k) + Kv (y(k) - y(k-1)) / T, Eq. (30).

    x_f(k) = y(k-1): Af = 0, Bf = I, Cf = -Kv/T, Df = I + Kv/T.  Kv (s): scalar or (ny, ny).
    A reset with y(-1) = y(0) means x_f(0) = y(0).
    """
    T = sample_time(T)
    K = as_gain(Kv, "Kv")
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
    tau_f, T = sample_time(tau_f, "tau_f"), sample_time(T)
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
    A, C = as_matrix(A, "A"), as_matrix(C, "C")
    n, ny = A.shape[0], C.shape[0]
    G = np.eye(n) if G is None else as_matrix(G, "G", (n, None))
    Qw = as_matrix(Qw, "Qw", (G.shape[1], G.shape[1]))
    Rv = as_matrix(Rv, "Rv", (ny, ny))
    P = scipy.linalg.solve_discrete_are(A.T, C.T, G @ Qw @ G.T, Rv)
    return A @ P @ C.T @ np.linalg.inv(C @ P @ C.T + Rv)


def place_observer(A: np.ndarray, C: np.ndarray, poles: Sequence[complex]) -> np.ndarray:
    """Luenberger gain K3 (n, ny) with eig(A - K3 C) = poles (scipy.signal.place_poles)."""
    import scipy.signal  # here only: the package is large (about 45 MB) and pole placement rare

    A, C = as_matrix(A, "A"), as_matrix(C, "C")
    return scipy.signal.place_poles(A.T, C.T, np.asarray(poles)).gain_matrix.T


def place_state_feedback(A: np.ndarray, B: np.ndarray, poles: Sequence[complex]) -> np.ndarray:
    """K1 (nu, n) of Eq. (32), u = K1 x_hat + ..., with eig(A + B K1) = poles (note the + sign)."""
    import scipy.signal  # here only: the package is large (about 45 MB) and pole placement rare

    A, B = as_matrix(A, "A"), as_matrix(B, "B")
    return -scipy.signal.place_poles(A, B, np.asarray(poles)).gain_matrix


def lqr_gain(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Discrete LQ gain K1 (nu, n) of Eq. (32) (u = K1 x): K1 = -(R + B^T S B)^-1 B^T S A."""
    A, B = as_matrix(A, "A"), as_matrix(B, "B")
    S = scipy.linalg.solve_discrete_are(A, B, as_matrix(Q, "Q"), as_matrix(R, "R"))
    return -np.linalg.solve(R + B.T @ S @ B, B.T @ S @ A)


def dc_reference_gain(plant: StateSpace | Plant, K1: np.ndarray) -> np.ndarray:
    """K2 of Eq. (32) for unit DC gain from r to y: K2 = [Cy (I - Ap - Bu K1)^-1 Bu]^-1."""
    pl = as_plant(plant)
    p = pl.parts()
    n = p["Ap"].shape[0]
    G = p["Cy"] @ np.linalg.solve(np.eye(n) - p["Ap"] - p["Bu"] @ as_matrix(K1, "K1"), p["Bu"])
    if G.shape[0] != G.shape[1]:
        raise ModelError(f"dc_reference_gain: DC gain is {G.shape}, need a square plant")
    return np.linalg.inv(G)
