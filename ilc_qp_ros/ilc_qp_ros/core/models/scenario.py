"""The reference scenario: the link plant and its loop from plant-format parameters.

The one-link robot of Eq. (46) behind a first-order actuator lag, sampled with a ZOH
(:func:`link_plant`), under the digital controller of the paper's Section VII
(:func:`reference_loop`), with the defaults :data:`REFERENCE_PARAMS`.  The parameters are
those of the simulated plant's YAML, so one dict configures the plant and the ILC's model.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from .controllers import proportional, rate_feedback, unity_filter
from .loops import ClosedLoop, filtered_feedback_loop
from .plant import Plant, actuated_plant, first_order_lag
from .statespace import ModelError, StateSpace

__all__ = ["REFERENCE_PARAMS", "link_plant", "reference_loop"]


#: Defaults of the reference scenario (SI units): I kg m^2, b N m s/rad, tau s, Kp N m/rad, Kv s, T s.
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
    """The sampled one-link robot with actuator lag of the reference scenario (Section VII).

    Continuous ``I q'' + b q' = u`` (Eq. 46) and ``tau u' = w - u``, ZOH at T:
    states ``[q, qd, u]`` (rad, rad/s, N m), input w (N m), outputs ``[q; u]`` (y = q, z = u).
    The one model of the link in the ILC: the closed loops here and the desired-trajectory
    design (:func:`ilc_qp_ros.core.trajectory.optimal_rotation`) both use it.

    Keys of ``params`` (defaults in :data:`REFERENCE_PARAMS`): I (kg m^2, > 0), b
    (N m s/rad, >= 0), tau (s, > 0), T (s, > 0); other keys are ignored.
    """
    params = {} if params is None else params
    I = _param(params, "I", REFERENCE_PARAMS["I"], positive=True)
    b = _param(params, "b", REFERENCE_PARAMS["b"], positive=False)
    tau = _param(params, "tau", REFERENCE_PARAMS["tau"], positive=True)
    T = _param(params, "T", REFERENCE_PARAMS["T"], positive=True)
    link = StateSpace([[0.0, 1.0], [0.0, -b / I]], [[0.0], [1.0 / I]], [[1.0, 0.0]], None, None)
    return actuated_plant(link, first_order_lag(tau), T, z_names=("u",), state_names=("q", "qd", "u"))


def reference_loop(params: Mapping[str, Any] | None = None, *, constrain_command: bool = False) -> ClosedLoop:
    """The reference scenario (the paper's Section VII) from a plain dict.

    Keys (SI units; defaults in :data:`REFERENCE_PARAMS`): I (kg m^2), b (N m s/rad), tau (s),
    Kp (N m/rad), Kv (s), T (s).  Other keys are ignored (the dict may be the whole plant
    YAML), except ``controller``: "p_rate" (default), or the ``pd`` / ``pid`` forms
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
                                                "actuator lag")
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
