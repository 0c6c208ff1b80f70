"""sim_plant.arm: the n-link planar arm's mechanics, integration, parameters and linearisation.

Independent references: the mass matrix built here from each link's centre-of-mass Jacobian
(explicit forward kinematics), the Euler-Lagrange equations of that kinematic Lagrangian by
finite differences, energy conservation, scipy's DOP853 at rtol 1e-13 on the whole closed
loop (a controller written here), the one-link plant of sim_plant.physics, and direct
simulation of small reference changes (for the linearisation).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.integrate import solve_ivp

from sim_plant import ParameterError, PlantParams, simulate_trial
from sim_plant.arm import (
    ArmParams,
    ArmPlant,
    ArmStreamingPlant,
    Dynamics,
    arm_param_specs,
    check_arm_reference,
    ideal_reference,
    linearise,
    load_params,
    params_from_dict,
    simulate_arm,
)
from sim_plant.physics import InvalidReferenceError

from scenario import PLANT_CONFIG

TWO_LINK_YAML = PLANT_CONFIG / "two_link.yaml"


def three_links(**changes) -> ArmParams:
    """A three-link arm with uneven links, damping off by default (changes as keyword args)."""
    values = dict(links=3, joint_names=("a", "b", "c"), mass=(3.0, 2.0, 1.0), length=(1.0, 0.8, 0.5),
                  com=(0.5, 0.3, 0.25), inertia=(0.3, 0.1, 0.02), b=(0.0, 0.0, 0.0), tau=(0.02,) * 3,
                  u_max=(100.0,) * 3, u_min=(-100.0,) * 3, controller=("open_loop",) * 3, Kp=(1.0,) * 3,
                  Kv=(0.0,) * 3, Kd=(0.0,) * 3, Ki=(0.0,) * 3, q0=(0.3, -0.5, 1.0), qd0=(0.0,) * 3, u0=(0.0,) * 3)
    values.update(changes)
    return ArmParams(**values)


def smooth_reference(p: int, T: float, amplitudes, duration: float = 0.8) -> np.ndarray:
    """Minimum-jerk moves r_j(k) = a_j (10 s^3 - 15 s^4 + 6 s^5), s = min(kT/duration, 1), (p, n)."""
    s = np.minimum(np.arange(p) * T / duration, 1.0)
    return np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, amplitudes)


# ------------------------------------------------------------------ parameters


def test_two_link_yaml_is_the_scenario_and_sets_every_parameter():
    P = load_params(TWO_LINK_YAML)
    assert P == ArmParams()
    assert (P.links, P.joint_names, P.u_max, P.u_min, P.T, P.p) == (2, ("shoulder", "elbow"), (140.0, 40.0),
                                                                   (-140.0, -40.0), 0.01, 100)
    (wrapper,) = yaml.safe_load(TWO_LINK_YAML.read_text()).values()
    flat = wrapper["ros__parameters"]
    assert set(flat) == set(arm_param_specs())
    for name, spec in arm_param_specs().items():  # ROS refuses ints for doubles, in lists too
        if spec.type is tuple:
            assert all(type(v) is spec.item for v in flat[name]), name
        else:
            assert type(flat[name]) is spec.type, name


def test_a_plant_file_without_links_is_the_one_link_plant():
    assert params_from_dict({"I": 5.0}) == PlantParams(I=5.0)
    assert params_from_dict({"links": 0, "I": 5.0}) == PlantParams(I=5.0)
    assert isinstance(load_params(PLANT_CONFIG / "default.yaml"), PlantParams)
    assert params_from_dict({"links": 2}) == ArmParams()
    with pytest.raises(ParameterError, match="'links'"):
        params_from_dict({"links": "two"})


@pytest.mark.parametrize("name", [n for n, s in arm_param_specs().items() if s.type is tuple])
def test_a_list_of_the_wrong_length_names_the_parameter(name):
    P = ArmParams()
    value = getattr(P, name)[:1]
    with pytest.raises(ParameterError, match=f"parameter '{name}': has 1 entry, expected 2: one per joint") as exc:
        P.replace(**{name: list(value)})
    assert exc.value.name == name


@pytest.mark.parametrize("change,name,text", [
    ({"com": [0.5, 0.9]}, "com", "beyond the link's length"),
    ({"u0": [0.0, 50.0]}, "u0", "outside the limits"),
    ({"u_min": [-140.0, 40.0]}, "u_min", "must be below u_max"),
    ({"controller": ["p_rate", "pdx"]}, "controller", "entry 1 \\(elbow\\): must be one of"),
    ({"tau": [0.02, -1.0]}, "tau", "entry 1 \\(elbow\\)"),
    ({"mass": [20.0, 0.0]}, "mass", "entry 1"),
    ({"joint_names": ["a", "a"]}, "joint_names", "distinct"),
    ({"joint_names": ["a", " "]}, "joint_names", "empty"),
    ({"mass": [20, 10]}, None, None),  # YAML ints for floats are accepted
    ({"b": [1.0e6, 0.5]}, "substeps", "too long"),
    ({"foo": 1.0}, "foo", "unknown arm parameter"),
])
def test_parameter_checks_name_the_parameter(change, name, text):
    if name is None:
        assert ArmParams().replace(**change).mass == (20.0, 10.0)
        return
    with pytest.raises(ParameterError, match=text) as exc:
        ArmParams().replace(**change)
    assert exc.value.name == name


def test_reference_checks():
    assert check_arm_reference(np.zeros(10), 5, 2).shape == (5, 2)
    with pytest.raises(InvalidReferenceError, match="shape"):
        check_arm_reference(np.zeros((5, 3)), 5, 2)
    bad = np.zeros((5, 2))
    bad[3, 1] = np.nan
    with pytest.raises(InvalidReferenceError, match="sample 3, joint 1"):
        check_arm_reference(bad, 5, 2)


# ------------------------------------------------------------------ mechanics


def kinematic_mass_matrix(P: ArmParams, q: np.ndarray) -> np.ndarray:
    """M(q) = sum_i m_i J_i' J_i + I_i s_i s_i', J_i the centre-of-mass Jacobian of link i by
    the complex step on the explicit forward kinematics (exact to rounding), s_i = d(theta_i)/dq."""
    n = P.links

    def com(q):
        out, base, theta = [], np.zeros(2, dtype=complex), 0.0
        for i in range(n):
            theta += q[i]
            direction = np.array([np.sin(theta), -np.cos(theta)])
            out.append(base + P.com[i] * direction)
            base = base + P.length[i] * direction
        return np.array(out)

    h = 1e-30
    J = np.stack([com(q + 1j * h * e).imag / h for e in np.eye(n)], axis=-1)  # (link, xy, joint)
    M = np.zeros((n, n))
    for i in range(n):
        s = (np.arange(n) <= i).astype(float)
        M += P.mass[i] * J[i].T @ J[i] + P.inertia[i] * np.outer(s, s)
    return M


def test_mass_matrix_is_symmetric_positive_definite_and_matches_the_kinematics():
    rng = np.random.default_rng(1)
    for P in (ArmParams(), three_links()):
        dyn = Dynamics(P)
        for _ in range(20):
            q = rng.uniform(-np.pi, np.pi, P.links)
            M = dyn.mass_matrix(q)
            assert np.max(np.abs(M - M.T)) <= 1e-15 * np.max(np.abs(M))  # symmetric to rounding
            assert np.linalg.eigvalsh(M).min() > 0.0
            ref = kinematic_mass_matrix(P, q)
            assert np.max(np.abs(M - ref)) <= 1e-14 * np.max(np.abs(ref))


def test_dynamics_satisfy_the_euler_lagrange_equations_of_the_kinematic_lagrangian():
    """M q'' + dM/dt q' - d/dq (1/2 q' M q' - V) + B q' = u, with M from the kinematics and
    derivatives by central differences; q'' from Dynamics.accel."""
    rng = np.random.default_rng(2)
    P = three_links(gravity=9.81, b=(0.5, 0.2, 0.1))
    dyn = Dynamics(P)

    def potential(q):
        theta = np.cumsum(q)
        y, base = 0.0, 0.0
        for i in range(P.links):
            y += P.mass[i] * 9.81 * (base - P.com[i] * np.cos(theta[i]))
            base -= P.length[i] * np.cos(theta[i])
        return y

    h = 1e-5
    for _ in range(10):
        q, v, u = rng.uniform(-2, 2, 3), rng.uniform(-3, 3, 3), rng.uniform(-20, 20, 3)
        a = dyn.accel(q, v, u)
        M = kinematic_mass_matrix(P, q)
        dM = [(kinematic_mass_matrix(P, q + h * e) - kinematic_mass_matrix(P, q - h * e)) / (2 * h) for e in np.eye(3)]
        Mdot = sum(dM[k] * v[k] for k in range(3))
        dT = np.array([0.5 * v @ dM[k] @ v for k in range(3)])
        dV = np.array([(potential(q + h * e) - potential(q - h * e)) / (2 * h) for e in np.eye(3)])
        residual = M @ a + Mdot @ v - dT + dV + np.asarray(P.b) * v - u
        assert np.max(np.abs(residual)) <= 1e-6 * np.max(np.abs(u)), residual


@pytest.mark.parametrize("gravity", [0.0, 9.81])
def test_energy_is_conserved_without_damping_and_torque_to_the_integrators_order(gravity):
    """B = 0, u = 0 (open loop, r = 0): the energy drifts only by RK4's truncation, which falls
    16-fold per halving of the step (fourth order)."""
    drift = {}
    for substeps in (5, 10, 20):
        P = three_links(gravity=gravity, qd0=(2.0, -1.0, 3.0), substeps=substeps)
        res = simulate_arm(P, np.zeros((P.p, 3)))
        assert np.all(res.applied_torque == 0.0)
        E = Dynamics(P).energy(res.position, res.velocity)
        drift[substeps] = float(np.max(np.abs(E - E[0])) / np.abs(E[0]))
    assert drift[10] < 1e-9
    assert 10.0 < drift[5] / drift[10] < 25.0 and 10.0 < drift[10] / drift[20] < 25.0, drift


def closed_loop_by_dop853(P: ArmParams, r: np.ndarray) -> np.ndarray:
    """The p_rate closed loop of every joint, the mechanics by DOP853 at rtol 1e-13: q(0..p)."""
    dyn = Dynamics(P)
    tau, Kp, Kv = (np.asarray(getattr(P, k)) for k in ("tau", "Kp", "Kv"))
    q, v, u = np.zeros(P.links), np.zeros(P.links), np.zeros(P.links)
    y_prev = q.copy()
    out = [q]
    for k in range(P.p):
        w = Kp * (r[k] - (q + Kv * (q - y_prev) / P.T))
        y_prev, u0 = q, u

        def rhs(t, x, w=w, u0=u0):
            return np.concatenate([x[P.links:], dyn.accel(x[:P.links], x[P.links:], w + (u0 - w) * np.exp(-t / tau))])

        sol = solve_ivp(rhs, (0.0, P.T), np.concatenate([q, v]), method="DOP853", rtol=1e-13, atol=1e-14)
        q, v = sol.y[:P.links, -1], sol.y[P.links:, -1]
        u = w + (u0 - w) * np.exp(-P.T / tau)
        out.append(q)
    return np.array(out)


def test_rk4_trial_matches_an_adaptive_solver_at_fourth_order():
    P = ArmParams()
    r = smooth_reference(P.p, P.T, [0.5, -0.5])
    ref = closed_loop_by_dop853(P, r)
    err = {}
    for substeps in (5, 10):
        res = simulate_arm(P.replace(substeps=substeps), r)
        assert res.saturated_samples == 0
        err[substeps] = float(np.max(np.abs(res.position - ref)) / np.max(np.abs(ref)))
    assert err[10] < 1e-9
    assert 10.0 < err[5] / err[10] < 25.0, err


@pytest.mark.parametrize("gravity_torque", [0.0, 30.0])
def test_one_link_arm_is_the_one_joint_plant(gravity_torque):
    """Same RK4 with the same clamp splitting: the one-link arm is the one-joint plant (rk4) to rounding,
    saturation included; without gravity also the exact integrator to RK4's truncation."""
    m, lc, I_c, g = 8.0, 0.5, 8.0, gravity_torque / (8.0 * 0.5)
    one = PlantParams(I=I_c + m * lc**2, b=1.0, gravity_torque=gravity_torque, integrator="rk4")
    arm = ArmParams(links=1, joint_names=("joint1",), mass=(m,), length=(1.0,), com=(lc,), inertia=(I_c,),
                    gravity=g, b=(1.0,), tau=(one.tau,), u_max=(one.u_max,), u_min=(one.u_min,),
                    controller=(one.controller,), Kp=(one.Kp,), Kv=(one.Kv,), Kd=(0.0,), Ki=(0.0,), q0=(0.0,),
                    qd0=(0.0,), u0=(0.0,))
    r = smooth_reference(one.p, one.T, [2.8])[:, 0]  # the torque demand passes 115 N m: the clamp acts
    a, b = simulate_arm(arm, r[:, None]), simulate_trial(one, r)
    assert b.saturated_samples > 5
    np.testing.assert_array_equal(a.saturated[:, 0], b.saturated)
    for name in ("position", "velocity", "applied_torque", "demanded_torque"):
        x, y = getattr(a, name)[:, 0], getattr(b, name)
        assert np.max(np.abs(x - y)) <= 1e-12 * np.max(np.abs(y)), name
    if gravity_torque == 0.0:
        exact = simulate_trial(one.replace(integrator="exact"), r)
        assert np.max(np.abs(a.position[:, 0] - exact.position)) <= 1e-8 * np.max(np.abs(exact.position))


def test_each_joint_is_clamped_at_its_own_limit():
    P = ArmParams()
    res = simulate_arm(P, smooth_reference(P.p, P.T, [0.0, 1.2], 0.5))  # the elbow's demand passes 40 N m
    lo, hi = np.array(P.u_min), np.array(P.u_max)
    assert np.all(res.applied_torque >= lo) and np.all(res.applied_torque <= hi)
    assert res.saturated[:, 1].sum() > 5 and not res.saturated[:, 0].any()
    assert np.max(np.abs(res.demanded_torque[:, 1])) > hi[1] * 1.05
    assert np.max(np.abs(res.applied_torque[:, 1])) == hi[1]  # held at a limit (symmetric here)
    # without the clamp engaged applied and demanded torques coincide
    assert np.array_equal(res.applied_torque[:, 0], res.demanded_torque[:, 0])


def test_noise_stream_is_seeded_and_carries_over_trials():
    P = ArmParams(noise_std=1e-3, noise_seed=7)
    r = smooth_reference(P.p, P.T, [0.2, -0.2])
    a, b = ArmPlant(P), ArmPlant(P)
    first = [a.run_trial(r), a.run_trial(r)]
    again = b.run_trial(r)
    np.testing.assert_array_equal(first[0].measured, again.measured)
    assert not np.array_equal(first[0].measured, first[1].measured)
    assert a.trials_run == 2


def test_ideal_reference_reproduces_an_open_loop_run_under_every_controller():
    P = ArmParams(Kd=(50.0, 5.0), Ki=(100.0, 10.0))
    k = np.arange(P.p)
    w = np.stack([60.0 * np.sin(2 * np.pi * k / P.p), -20.0 * np.sin(4 * np.pi * k / P.p)], 1)
    run = simulate_arm(P.replace(controller=["open_loop"] * 2), w)
    for controllers in (["p_rate", "p_rate"], ["pd", "pid"]):
        Pc = P.replace(controller=controllers)
        again = simulate_arm(Pc, ideal_reference(Pc, run.position, w))
        assert np.max(np.abs(again.position - run.position)) <= 1e-12 * np.max(np.abs(run.position))
        assert np.max(np.abs(again.command - w)) <= 1e-11 * np.max(np.abs(w))


# ------------------------------------------------------------------ linearisation


@pytest.mark.parametrize("controllers,gravity", [(("p_rate", "p_rate"), 0.0), (("pd", "pid"), 9.81),
                                                 (("open_loop", "p_rate"), 9.81)])
def test_linearisation_predicts_small_changes_to_second_order(controllers, gravity):
    """y(r + eps dr) - y(r) - eps dy_model = O(eps^2): the relative error of the prediction falls
    tenfold per tenfold smaller eps, for joint angles and torques alike."""
    P = ArmParams(controller=controllers, gravity=gravity, Kd=(60.0, 4.0), Ki=(200.0, 20.0),
                  u_max=(1e4, 1e4), u_min=(-1e4, -1e4))  # the clamp is not what is linearised
    amp = [0.4, -0.4] if controllers[0] != "open_loop" else [40.0, -0.4]
    r = smooth_reference(P.p, P.T, amp)
    lin = linearise(P, r)
    nominal = simulate_arm(P, r)
    assert nominal.saturated_samples == 0
    np.testing.assert_allclose(lin.y_nom, nominal.position, rtol=0, atol=1e-12 * np.max(np.abs(nominal.position)))
    np.testing.assert_allclose(lin.z_nom, nominal.applied_torque, rtol=0,
                               atol=1e-12 * np.max(np.abs(nominal.applied_torque)))
    rng = np.random.default_rng(3)
    dr = np.cumsum(rng.standard_normal((P.p, 2)), axis=0) / np.sqrt(P.p) * np.abs(amp)
    dy, dz = lin.simulate(dr)
    rel = {}
    for eps in (1e-2, 1e-3, 1e-4):
        run = simulate_arm(P, r + eps * dr)
        assert run.saturated_samples == 0
        ey, ez = run.position - nominal.position, run.applied_torque - nominal.applied_torque
        rel[eps] = (float(np.max(np.abs(ey - eps * dy)) / np.max(np.abs(ey))),
                    float(np.max(np.abs(ez - eps * dz)) / np.max(np.abs(ez))))
    for i in range(2):
        assert rel[1e-4][i] < 1e-4, rel
        assert 5.0 < rel[1e-2][i] / rel[1e-3][i] < 20.0 and 5.0 < rel[1e-3][i] / rel[1e-4][i] < 20.0, rel


def test_linearisation_has_the_contracts_shapes():
    P = ArmParams(p=20, controller=("p_rate", "pid"), Ki=(0.0, 5.0))
    lin = linearise(P, np.zeros((20, 2)))
    nx = 3 * 2 + 2 + 1  # q, qd, u per joint, each controller's memory, the pid's sum
    assert lin.state_names == ("q[shoulder]", "q[elbow]", "qd[shoulder]", "qd[elbow]", "u[shoulder]", "u[elbow]",
                               "y_prev[shoulder]", "e_prev[elbow]", "e_sum[elbow]")
    shapes = {"A": (20, nx, nx), "B": (20, nx, 2), "Cy": (21, 2, nx), "Cz": (21, 2, nx), "Dz": (21, 2, 2),
              "x_nom": (21, nx), "y_nom": (21, 2), "z_nom": (21, 2)}
    for name, shape in shapes.items():
        a = getattr(lin, name)
        assert a.shape == shape and not a.flags.writeable, name
    assert lin.dt == P.T and not lin.Dz.any()
    assert dataclasses.is_dataclass(lin)
    with pytest.raises(dataclasses.FrozenInstanceError):
        lin.dt = 1.0  # type: ignore[misc]


# ------------------------------------------------------------------ the compiled loop against the per-sample loop

#: Outputs of the arm's former pure-Python per-sample loop (commit 4ae7dbc: per-joint actuator
#: and controller objects, numpy RK4), recorded before the compiled kernels replaced it: 16 trials
#: (the two-link scenario under its desired move and two saturating moves; every controller kind,
#: p_rate, pd, pid, open_loop, alone and mixed, with and without gravity, half of them with
#: measurement noise, on random references; a three-link arm with uneven actuators, a nonzero
#: initial state, 7 substeps and p = 150), each with the clamp instant of every interval, and four
#: linearisations (A, B, the nominal states).
PER_SAMPLE_LOOP = Path(__file__).parent / "data" / "arm_per_sample_loop.npz"


def _recorded():
    data = np.load(PER_SAMPLE_LOOP)
    return data, json.loads(str(data["trial/cases"]))


def _case_params(changes: dict) -> ArmParams:
    return ArmParams().replace(**changes) if changes else ArmParams()


def test_trials_are_the_per_sample_loops_to_rounding_clamp_instants_included():
    data, cases = _recorded()
    assert len(cases) == 16
    kinds = set()
    for case in cases:
        name, P = case["name"], _case_params(case["changes"])
        kinds |= set(P.controller)
        noise = data[f"trial/{name}/noise"] if case["noise"] else None
        res = simulate_arm(P, data[f"trial/{name}/reference"], noise=noise)
        for field in ("position", "velocity", "applied_torque", "demanded_torque", "command"):
            ref = data[f"trial/{name}/{field}"]
            assert np.max(np.abs(getattr(res, field) - ref)) <= 1e-12 * np.max(np.abs(ref)), (name, field)
        np.testing.assert_array_equal(res.saturated, data[f"trial/{name}/saturated"], err_msg=name)
        ref_tc = data[f"trial/{name}/clamp_time"]
        assert res.clamp_time is not None
        np.testing.assert_array_equal(np.isfinite(res.clamp_time), np.isfinite(ref_tc), err_msg=name)
        inside = np.isfinite(ref_tc)
        assert inside.sum() >= 7, name  # every case exercises the clamp
        assert np.max(np.abs(res.clamp_time[inside] - ref_tc[inside])) <= 1e-12 * P.T, name
        interior = inside & (ref_tc > 0.0) & (ref_tc < P.T)
        assert np.all(res.clamp_time[interior] > 0.0)
    assert kinds == {"p_rate", "pd", "pid", "open_loop"}


def test_linearisations_are_the_per_sample_loops_to_rounding():
    data, _ = _recorded()
    names = sorted({k.split("/")[1] for k in data.files if k.startswith("linearise/")})
    assert len(names) == 4
    for name in names:
        P = _case_params(json.loads(str(data[f"linearise/{name}/changes"])))
        lin = linearise(P, data[f"linearise/{name}/reference"])
        for field in ("A", "B", "x_nom"):
            ref = data[f"linearise/{name}/{field}"]
            assert np.max(np.abs(getattr(lin, field) - ref)) <= 1e-12 * np.max(np.abs(ref)), (name, field)


def test_clamp_instants_are_where_the_lag_meets_its_limit():
    """The interval's closed form u(s) = w + (u(k) - w) exp(-s / tau) equals the limit at the
    reported instant (a check independent of the recorded loop)."""
    P = ArmParams()
    res = simulate_arm(P, smooth_reference(P.p, P.T, [2.0, -2.0], 0.4))
    tc = res.clamp_time
    k, j = np.nonzero((tc > 0.0) & (tc < P.T))
    assert k.size >= 3  # (most clamped intervals start at the limit: instant 0)
    tau = np.asarray(P.tau)[j]
    w, u0 = res.command[k, j], res.applied_torque[k, j]
    at = w + (u0 - w) * np.exp(-tc[k, j] / tau)
    limit = np.where(w > 0.0, np.asarray(P.u_max)[j], np.asarray(P.u_min)[j])
    assert np.max(np.abs(at - limit) / np.abs(limit)) <= 1e-12
    np.testing.assert_array_equal(res.applied_torque[k + 1, j], limit)


def test_the_streaming_arm_gives_a_trials_samples_and_carries_its_state_on():
    """ArmStreamingPlant from the reset state under r(k) one sample at a time is simulate_arm (the same
    kernels; saturation included), and a second pass goes on from where the first ended."""
    P = ArmParams(controller=("pd", "pid"), Kd=(50.0, 5.0), Ki=(100.0, 10.0))
    r = smooth_reference(P.p, P.T, [1.5, -1.5], 0.4)
    trial = simulate_arm(P, r)
    assert trial.saturated_samples > 5
    robot = ArmStreamingPlant(P)
    y, v, u, sat = (np.array(a) for a in zip(*[robot.advance(r[k]) for k in range(P.p)], strict=True))
    np.testing.assert_array_equal(y, trial.measured[:-1])
    np.testing.assert_array_equal(v, trial.velocity[:-1])
    np.testing.assert_array_equal(u, trial.applied_torque[:-1])
    np.testing.assert_array_equal(sat, trial.saturated[1:].any(axis=1))
    assert robot.cycles == P.p and robot.saturated_cycles == int(trial.saturated[1:].any(axis=1).sum())
    assert robot.max_excess > 0.0
    np.testing.assert_array_equal(robot.state[0], trial.position[-1])
    y_next = robot.advance(r[-1])[0]
    np.testing.assert_array_equal(y_next, trial.position[-1])  # the state carried on, not reset
