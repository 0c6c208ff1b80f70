"""sim_plant physics and parameters: closed forms, the ZOH model, the hard limit, determinism.

Independent references used here: closed-form solutions of I q'' + b q' = u for
constant and exponential torques, a zero-order-hold discretisation written here with
scipy.linalg.expm, and the desired-trajectory module of ilc_qp_ros (the ILC's model of the
link, written separately from the plant's dynamics).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.linalg
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_plant import (
    InvalidReferenceError,
    ParameterError,
    Plant,
    PlantParams,
    check_reference,
    load_yaml,
    param_specs,
    simulate_trial,
)

from scenario import PLANT_CONFIG

DEFAULT_YAML = PLANT_CONFIG / "default.yaml"
METHODS = ("exact", "rk4")
#: relative tolerance against closed forms: rounding for exact, O(h^4) for rk4 (h = T/10)
RTOL = {"exact": 1e-9, "rk4": 1e-6}


def min_jerk(amplitude: float, p: int, T: float, duration: float) -> np.ndarray:
    """r(k) = amplitude * (10 s^3 - 15 s^4 + 6 s^5), s = min(kT/duration, 1), k = 0..p-1."""
    s = np.minimum(np.arange(p) * T / duration, 1.0)
    return amplitude * (10 * s**3 - 15 * s**4 + 6 * s**5)


def zoh_closed_loop(P: PlantParams, r: np.ndarray) -> dict[str, np.ndarray]:
    """The linear discrete model, written independently of sim_plant.

    Continuous x = [q, qd, u]: q' = qd, qd' = (u - b qd)/I, u' = (w - u)/tau.
    ZOH over T via expm of the augmented matrix; controller recursions of the reference scenario.
    Returns q, qd, u at k = 0..p and w at k = 0..p-1.
    """
    A = np.array([[0, 1, 0], [0, -P.b / P.I, 1 / P.I], [0, 0, -1 / P.tau]], dtype=float)
    B = np.array([[0.0], [0.0], [1 / P.tau]])
    M = np.zeros((4, 4))
    M[:3, :3], M[:3, 3:] = A * P.T, B * P.T
    E = scipy.linalg.expm(M)
    Ad, Bd = E[:3, :3], E[:3, 3]
    x = np.array([P.q0, P.qd0, P.u0])
    xs, ws = [x], []
    e_prev, y_prev, s = None, None, 0.0
    for k in range(P.p):
        y = x[0]
        e = r[k] - y
        if P.controller == "p_rate":
            yp = y if y_prev is None else y_prev
            w = P.Kp * (r[k] - (y + P.Kv * (y - yp) / P.T))
        elif P.controller == "open_loop":
            w = r[k]
        else:
            ep = e if e_prev is None else e_prev
            s += P.T * e
            w = P.Kp * e + P.Kd * (e - ep) / P.T + (P.Ki * s if P.controller == "pid" else 0.0)
        y_prev, e_prev = y, e
        x = Ad @ x + Bd * w
        xs.append(x)
        ws.append(w)
    X = np.array(xs)
    return {"q": X[:, 0], "qd": X[:, 1], "u": X[:, 2], "w": np.array(ws)}


# ------------------------------------------------------------------ helpers and input checks


def test_check_reference_rejects_bad_input():
    assert check_reference(np.zeros((5, 1)), 5).shape == (5,)
    with pytest.raises(InvalidReferenceError, match="4 samples, expected p = 5"):
        check_reference(np.zeros(4), 5)
    with pytest.raises(InvalidReferenceError, match="non-finite.*sample 2"):
        check_reference([0, 0, np.nan, 0, np.inf], 5)
    with pytest.raises(InvalidReferenceError, match="shape"):
        check_reference(np.zeros((5, 2)), 5)
    with pytest.raises(InvalidReferenceError, match="numeric"):
        check_reference(["a"] * 5, 5)


def test_result_shapes_and_alignment():
    P = PlantParams(p=7)
    res = simulate_trial(P, np.full(7, 0.01), record_intersample=True)
    for name in ("t", "position", "measured", "velocity", "applied_torque", "demanded_torque",
                 "saturated"):
        assert getattr(res, name).shape == (8,), name
    assert res.command.shape == (7,) and res.reference.shape == (7,)
    np.testing.assert_allclose(res.t, np.arange(8) * P.T)
    assert res.intersample.t.shape == (7 * P.substeps + 1,)
    np.testing.assert_array_equal(res.intersample.position[:: P.substeps], res.position)
    # k = 0 is the reset state; w(0) acts on the first interval: r(0) = 0.01 from rest
    assert res.position[0] == 0.0 and res.command[0] == pytest.approx(P.Kp * 0.01)
    assert res.position[1] > 0.0


# ------------------------------------------------------------------ closed forms (open loop)


@pytest.mark.parametrize("method", METHODS)
def test_constant_torque_from_rest_matches_closed_form(method):
    U = 50.0
    P = PlantParams(controller="open_loop", u0=U, integrator=method, p=300)
    res = simulate_trial(P, np.full(P.p, U), record_intersample=True)
    fine = res.intersample
    a = P.b / P.I
    q = (U / P.b) * (fine.t - (1 - np.exp(-a * fine.t)) / a)
    qd = (U / P.b) * (1 - np.exp(-a * fine.t))
    np.testing.assert_allclose(fine.applied_torque, U, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fine.position, q, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(fine.velocity, qd, rtol=1e-9, atol=1e-12)
    assert not res.saturated.any()


def lag_step_closed_form(P: PlantParams, U: float, t: np.ndarray):
    """Response from rest to w = U through the lag: u = U (1 - e^{-t/tau})."""
    a, c = P.b / P.I, 1 / P.tau
    K = -U / (P.I * (a - c))
    u = U * (1 - np.exp(-c * t))
    qd = U / P.b * (1 - np.exp(-a * t)) + K * (np.exp(-c * t) - np.exp(-a * t))
    q = U / P.b * (t - (1 - np.exp(-a * t)) / a) + K * ((1 - np.exp(-c * t)) / c - (1 - np.exp(-a * t)) / a)
    return q, qd, u


@pytest.mark.parametrize("method", METHODS)
def test_lag_step_response_matches_closed_form(method):
    U = 100.0
    P = PlantParams(controller="open_loop", integrator=method, p=50)
    res = simulate_trial(P, np.full(P.p, U), record_intersample=True)
    fine = res.intersample
    q, qd, u = lag_step_closed_form(P, U, fine.t)
    np.testing.assert_allclose(fine.applied_torque, u, rtol=1e-12, atol=1e-11)
    np.testing.assert_allclose(res.demanded_torque, res.applied_torque, rtol=0, atol=0)
    np.testing.assert_allclose(fine.velocity, qd, rtol=RTOL[method], atol=1e-12)
    np.testing.assert_allclose(fine.position, q, rtol=RTOL[method], atol=RTOL[method] * np.max(q))


@pytest.mark.parametrize("method", METHODS)
def test_saturating_step_matches_piecewise_closed_form(method):
    """w = 500 N m from rest: u = min(500 (1 - e^{-t/tau}), 115), clamped from t* on."""
    U, P = 500.0, PlantParams(controller="open_loop", integrator=method, p=40)
    res = simulate_trial(P, np.full(P.p, U), record_intersample=True)
    fine = res.intersample
    t_star = P.tau * math.log(U / (U - P.u_max))
    np.testing.assert_allclose(fine.applied_torque, np.minimum(U * (1 - np.exp(-fine.t / P.tau)), P.u_max),
                               rtol=1e-12, atol=1e-11)
    np.testing.assert_allclose(res.demanded_torque, U * (1 - np.exp(-res.t / P.tau)), rtol=1e-12)
    # phase 1 up to t*, then constant torque u_max from (q*, qd*)
    q1, qd1, _ = lag_step_closed_form(P, U, fine.t)
    qs, qds, _ = (float(v[0]) for v in lag_step_closed_form(P, U, np.array([t_star])))
    a, s = P.b / P.I, fine.t - t_star
    q2 = qs + (P.u_max / P.b) * s + (qds - P.u_max / P.b) * (1 - np.exp(-a * s)) / a
    qd2 = P.u_max / P.b + (qds - P.u_max / P.b) * np.exp(-a * s)
    before = fine.t <= t_star
    np.testing.assert_allclose(np.where(before, q1, q2), fine.position, rtol=RTOL[method],
                               atol=RTOL[method] * np.max(q2))
    np.testing.assert_allclose(np.where(before, qd1, qd2), fine.velocity, rtol=RTOL[method], atol=1e-12)
    # the flag marks the interval ending at sample k; the clamp starts inside interval floor(t*/T)
    first = int(t_star // P.T) + 1
    assert not res.saturated[:first].any() and res.saturated[first:].all()


def test_no_windup_actuator_leaves_limit_as_soon_as_drive_reverses():
    """After 20 samples pushed to 500 N m the drive drops to 0: u leaves u_max at once.

    A wind-up actuator (clip of an unclamped lag) would stay at 115 N m while the shadow
    lag decays from ~500 N m; the clamped integrator starts down from 115 N m immediately.
    """
    P = PlantParams(controller="open_loop", p=40)
    r = np.where(np.arange(P.p) < 20, 500.0, 0.0)
    res = simulate_trial(P, r)
    a = math.exp(-P.T / P.tau)
    assert res.applied_torque[20] == P.u_max
    assert res.applied_torque[21] == pytest.approx(P.u_max * a, rel=1e-13)
    np.testing.assert_allclose(res.applied_torque[20:], P.u_max * a ** np.arange(21), rtol=1e-12)
    assert res.demanded_torque[21] > 250.0  # the shadow is still far above the limit
    assert not res.saturated[21:].any()


# ------------------------------------------------------------------ the ZOH-discretised model


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("controller,gains", [
    ("p_rate", {}),
    ("pd", {"Kd": 80.0}),
    ("pid", {"Kd": 80.0, "Ki": 300.0}),
])
def test_agrees_with_zoh_model_when_nothing_saturates(method, controller, gains):
    P = PlantParams(controller=controller, integrator=method, **gains)
    r = min_jerk(0.3, P.p, P.T, 0.8)
    res = simulate_trial(P, r)
    ref = zoh_closed_loop(P, r)
    assert not res.saturated.any() and res.peak_applied < P.u_max
    rel = np.max(np.abs(res.position - ref["q"])) / np.max(np.abs(ref["q"]))
    assert rel < 1e-6, rel
    if method == "exact":
        assert rel < 1e-11, rel
    np.testing.assert_allclose(res.applied_torque, ref["u"], rtol=0, atol=1e-7 * P.u_max)
    np.testing.assert_allclose(res.command, ref["w"], rtol=0, atol=1e-6 * np.max(np.abs(ref["w"])))
    np.testing.assert_array_equal(res.applied_torque, res.demanded_torque)


@settings(max_examples=25, deadline=None)
@given(
    amp=st.floats(-0.4, 0.4),
    dur=st.floats(0.3, 1.0),
    q0=st.floats(-1.0, 1.0),
    qd0=st.floats(-0.5, 0.5),
    b=st.floats(0.0, 20.0),
    tau=st.floats(0.005, 0.1),
)
def test_zoh_agreement_property(amp, dur, q0, qd0, b, tau):
    """Random smooth moves, initial states, damping and lags: exact agreement when unsaturated."""
    P = PlantParams(q0=q0, qd0=qd0, b=b, tau=tau, u_max=1e6, u_min=-1e6)
    r = q0 + min_jerk(amp, P.p, P.T, dur)
    res = simulate_trial(P, r)
    ref = zoh_closed_loop(P, r)
    scale = max(np.max(np.abs(ref["q"])), 1e-3)
    assert np.max(np.abs(res.position - ref["q"])) / scale < 1e-9


def test_rk4_converges_at_fourth_order_with_gravity_and_friction():
    base = PlantParams(gravity_torque=60.0, coulomb_friction=3.0, friction_velocity=0.05,
                       integrator="rk4", q0=0.3)
    r = 0.3 + min_jerk(2.0, base.p, base.T, 1.0)  # saturates too: exercises the split step
    fine = simulate_trial(base.replace(substeps=160), r).position
    errs = [np.max(np.abs(simulate_trial(base.replace(substeps=s), r).position - fine)) for s in (5, 10)]
    assert simulate_trial(base, r).saturated.any()
    assert errs[1] < 1e-7
    assert errs[0] / errs[1] > 10.0, errs  # ~16 for a fourth-order method


def test_gravity_small_oscillation_period():
    """b = 0, G = m g l = 40 N m, I = 10: q'' = -4 sin q, small amplitude -> q0 cos(2 t)."""
    P = PlantParams(controller="open_loop", b=0.0, gravity_torque=40.0, q0=1e-3, p=300)
    res = simulate_trial(P, np.zeros(P.p))
    np.testing.assert_allclose(res.position, 1e-3 * np.cos(2.0 * res.t), rtol=0, atol=1e-3 * 1e-5)


def test_coulomb_friction_steady_velocity():
    """Constant torque U against viscous b and Coulomb F_c: q' -> (U - F_c)/b."""
    P = PlantParams(controller="open_loop", I=1.0, b=1.0, coulomb_friction=2.0,
                    friction_velocity=0.01, u0=10.0, p=1500)
    res = simulate_trial(P, np.full(P.p, 10.0))
    assert P.method == "rk4"
    assert res.velocity[-1] == pytest.approx(8.0, rel=1e-6)


def test_intersample_clamp_hits_exact_limit_with_rk4():
    P = PlantParams(integrator="rk4")
    r = np.where(np.arange(P.p) < 50, 50.0, -50.0)
    res = simulate_trial(P, r, record_intersample=True)
    assert np.max(res.intersample.applied_torque) == P.u_max
    assert np.min(res.intersample.applied_torque) == P.u_min


# ------------------------------------------------------------------ the hard limit


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("limits", [(-115.0, 115.0), (-30.0, 80.0)])
def test_limit_holds_at_every_substep_when_demand_is_far_beyond(method, limits):
    lo, hi = limits
    P = PlantParams(u_min=lo, u_max=hi, integrator=method, substeps=20)
    t = np.arange(P.p) * P.T
    r = 50.0 * np.sign(np.sin(2 * np.pi * 3 * t))  # +-50 rad steps: demand ~ 5e4 N m
    res = simulate_trial(P, r, record_intersample=True)
    fine = res.intersample
    assert res.peak_demanded > 100 * max(abs(lo), abs(hi))
    assert np.all(fine.applied_torque <= hi) and np.all(fine.applied_torque >= lo)
    assert fine.applied_torque.max() == hi and fine.applied_torque.min() == lo
    assert res.saturated.sum() > P.p // 2


@settings(max_examples=30, deadline=None)
@given(
    r=st.lists(st.floats(-20.0, 20.0), min_size=30, max_size=30),
    method=st.sampled_from(METHODS),
    u0=st.floats(-115.0, 115.0),
)
def test_limit_property_and_intersample_monotonicity(r, method, u0):
    """Any reference: u within limits at every substep; on every interval the fine-grid u
    is monotone between u(k) and u(k+1) (so sample-time limits bound the interval)."""
    P = PlantParams(p=30, integrator=method, u0=u0, substeps=8)
    res = simulate_trial(P, np.array(r), record_intersample=True)
    u = res.intersample.applied_torque
    assert np.all((u >= P.u_min) & (u <= P.u_max))
    seg = u.reshape(-1)[:-1].reshape(P.p, P.substeps)
    seg = np.hstack([seg, res.applied_torque[1:, None]])
    d = np.diff(seg, axis=1)
    tol = 1e-9
    assert np.all((d >= -tol).all(axis=1) | (d <= tol).all(axis=1))  # monotone per interval
    lo = np.minimum(res.applied_torque[:-1], res.applied_torque[1:])
    hi = np.maximum(res.applied_torque[:-1], res.applied_torque[1:])
    assert np.all(seg.min(axis=1) >= lo - tol) and np.all(seg.max(axis=1) <= hi + tol)


def test_unsaturated_shadow_stays_within_sample_bounds_between_samples():
    """The shadow (unclamped lag) at the samples bounds it between samples: checking the
    limits at k = 1..p is enough for this actuator when nothing clamps."""
    P = PlantParams(u_max=1e6, u_min=-1e6)
    d = simulate_trial(P, min_jerk(2.35, P.p, P.T, 0.9), record_intersample=True)
    ud = d.intersample.demanded_torque
    assert np.max(np.abs(ud)) <= np.max(np.abs(d.demanded_torque)) + 1e-9
    np.testing.assert_array_equal(d.intersample.applied_torque, ud)


# ------------------------------------------------------------------ reset and determinism


def test_trials_are_deterministic_and_reset():
    P = PlantParams(q0=0.2, qd0=-0.1, u0=5.0)
    r = min_jerk(2.35, P.p, P.T, 1.0)
    plant = Plant(P)
    first = plant.run_trial(r)
    plant.run_trial(np.zeros(P.p))  # a different trial in between
    again = plant.run_trial(r)
    for f in dataclasses.fields(first):
        a, b = getattr(first, f.name), getattr(again, f.name)
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b, err_msg=f.name)
    assert first.position[0] == 0.2 and first.velocity[0] == -0.1 and first.applied_torque[0] == 5.0
    assert plant.trials_run == 3


def test_noise_is_seeded_and_fed_to_the_controller():
    P = PlantParams(noise_std=1e-3, noise_seed=42)
    r = min_jerk(0.3, P.p, P.T, 1.0)
    a, b = Plant(P), Plant(P)
    ra1, ra2, rb1 = a.run_trial(r), a.run_trial(r), b.run_trial(r)
    np.testing.assert_array_equal(ra1.measured, rb1.measured)  # same seed, same stream
    assert not np.array_equal(ra1.measured, ra2.measured)  # fresh noise every trial
    noise = ra1.measured - ra1.position
    assert 0.5e-3 < np.std(noise) < 2e-3
    again = simulate_trial(P, r, noise=noise)  # the controller saw y = q + noise
    np.testing.assert_allclose(again.position, ra1.position, rtol=0, atol=1e-15)
    assert np.max(np.abs(again.position - simulate_trial(P, r).position)) > 1e-6
    a.reset_noise()
    np.testing.assert_array_equal(a.run_trial(r).measured, ra1.measured)


# ------------------------------------------------------------------ the reference scenario


def test_reference_scenario_saturates_with_smooth_stand_in():
    """A smooth 2.35 rad rise in 1 s as the reference (no learning): the lag and the limit
    of the paper's Fig. 2 first iteration. Demanded > 115 N m, applied never beyond."""
    P = load_yaml(DEFAULT_YAML)
    res = simulate_trial(P, min_jerk(2.35, P.p, P.T, 1.0)[1:].tolist() + [2.35],
                         record_intersample=True)
    assert res.peak_demanded > 115.0
    assert np.max(np.abs(res.intersample.applied_torque)) <= 115.0
    assert res.saturated.any()


def test_reference_scenario_with_the_desired_trajectory():
    """Issue 4 done criterion, with the real desired trajectory (optimal rotation, Sec. VII).

    r = y*(1..p) (the commanded trajectory initialised by the desired one): the demanded
    torque exceeds 115 N m and the applied torque never does, at any instant. And r
    computed by inverting the controller reproduces the trajectory to rounding: the
    plant and the ILC's model of the link (written separately) agree.
    """
    trajectory = pytest.importorskip("ilc_qp_ros.core.trajectory")
    P = load_yaml(DEFAULT_YAML)
    d = trajectory.optimal_rotation(P.I, P.b, P.tau, P.T, P.p, P.u_max)
    res = simulate_trial(P, d.y_desired(), record_intersample=True)
    assert res.peak_demanded > 115.0
    assert np.max(np.abs(res.intersample.applied_torque)) <= 115.0
    assert res.saturated_samples >= 10
    assert res.position[-1] < d.q[-1] - 0.01  # lags behind the desired rotation

    ideal = simulate_trial(P, d.ideal_reference(P.Kp, P.Kv))
    np.testing.assert_allclose(ideal.position, d.q, rtol=0, atol=1e-9 * np.max(d.q))
    np.testing.assert_allclose(ideal.applied_torque, d.u, rtol=0, atol=1e-7)


# ------------------------------------------------------------------ parameters


def test_default_yaml_is_the_reference_scenario():
    P = load_yaml(DEFAULT_YAML)
    assert P == PlantParams()
    assert (P.I, P.b, P.tau, P.u_max, P.u_min, P.Kp, P.Kv, P.T, P.p) == (
        10.0, 1.0, 0.02, 115.0, -115.0, 1000.0, 0.14, 0.01, 100)
    body = yaml.safe_load(DEFAULT_YAML.read_text())
    (node, wrapper), = body.items()
    flat = wrapper["ros__parameters"]
    assert set(flat) == set(param_specs())
    for name, spec in param_specs().items():  # ROS refuses ints for double parameters
        assert type(flat[name]) is spec.type, name


def test_every_parameter_has_description_and_range():
    for name, spec in param_specs().items():
        assert len(spec.description) > 10, name
        if spec.type in (int, float):
            assert spec.low is not None and spec.high is not None and spec.low <= spec.default <= spec.high
        if spec.type is float and name not in ("q0", "qd0", "u0"):
            assert spec.unit or name in ("real_time_factor",), name


@pytest.mark.parametrize("change,name", [
    ({"I": 0.0}, "I"),
    ({"tau": -1.0}, "tau"),
    ({"u_min": 200.0}, "u_min"),
    ({"u0": 500.0}, "u0"),
    ({"controller": "lqr"}, "controller"),
    ({"p": 0}, "p"),
    ({"T": float("nan")}, "T"),
    ({"substeps": 2.5}, "substeps"),
    ({"Kp": True}, "Kp"),
    ({"integrator": "exact", "gravity_torque": 1.0}, "integrator"),
    ({"coulomb_friction": 10.0, "friction_velocity": 1e-6, "I": 1.0}, "substeps"),
    ({"joint_name": " "}, "joint_name"),
    ({"mass": 1.0}, "mass"),
])
def test_invalid_parameters_name_the_parameter(change, name):
    with pytest.raises(ParameterError) as info:
        PlantParams.from_dict(change)
    assert info.value.name == name
    assert f"'{name}'" in str(info.value)


def test_from_dict_formats():
    flat = {"I": 5, "p": 200.0, "controller": "pd"}
    P = PlantParams.from_dict(flat)
    assert P.I == 5.0 and isinstance(P.I, float) and P.p == 200 and isinstance(P.p, int)
    assert PlantParams.from_dict({"/**": {"ros__parameters": flat}}) == P
    assert PlantParams.from_dict({"sim_plant": {"ros__parameters": flat}}) == P
    assert PlantParams.from_dict({**flat, "other": 1}, ignore_unknown=True) == P
    assert PlantParams.from_dict(P.to_dict()) == P
    assert P.replace(b=2).b == 2.0
    with pytest.raises(ParameterError, match="flat mapping"):
        PlantParams.from_dict({"a": {"b": 1}, "c": 2})
    with pytest.raises(ParameterError):
        PlantParams(I=1)  # direct construction is strict about types


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 5), t=st.floats(1e-4, 0.1))
def test_the_plants_zoh_transition_equals_scipy_signal_cont2discrete(seed, n, t):
    """The plant's exact ZOH step (one scipy.linalg.expm, no scipy.signal import) is cont2discrete's."""
    import scipy.signal

    from sim_plant.physics import _zoh

    rng = np.random.default_rng(seed)
    A, B = rng.standard_normal((n, n)) * 20.0, rng.standard_normal(n)
    Phi, Gam = _zoh(A, B, t)
    Ad, Bd, *_ = scipy.signal.cont2discrete((A, B.reshape(n, 1), np.zeros((1, n)), np.zeros((1, 1))), t, method="zoh")
    assert np.max(np.abs(Phi - Ad)) <= 1e-13 * np.max(np.abs(Ad))
    assert np.max(np.abs(Gam - Bd[:, 0])) <= 1e-13 * np.max(np.abs(Bd))
