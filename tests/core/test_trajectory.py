"""Tests of core/trajectory.py: the desired trajectories of the reference scenario.

Independent checks: the plant's matrices are written out here and discretised with
scipy.signal.cont2discrete, lifted by simulating unit pulses (not through core.lifting),
and the QP optimum is certified by an active-set KKT solve in numpy and cross-checked with
a second solver (OSQP, polished).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from ilc_qp_ros.core.trajectory import (
    DEFAULT_SMOOTHING,
    DesiredTrajectory,
    TrajectoryConfigError,
    from_config,
    min_jerk,
    optimal_rotation,
    scaled,
)

# Reference scenario (Section VII).
I, B_DAMP, TAU, T, P = 10.0, 1.0, 0.02, 0.01, 100
U_MAX, KP, KV = 115.0, 1000.0, 0.14
PLANT = {"I": I, "b": B_DAMP, "tau": TAU, "T": T, "p": P, "Kp": KP, "Kv": KV}


def zoh(I_: float, b_: float, tau_: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Independent exact ZOH discretisation of x = [q, qd, u], input w."""
    Ac = np.array([[0.0, 1.0, 0.0], [0.0, -b_ / I_, 1.0 / I_], [0.0, 0.0, -1.0 / tau_]])
    Bc = np.array([[0.0], [0.0], [1.0 / tau_]])
    Ad, Bd, *_ = scipy.signal.cont2discrete((Ac, Bc, np.eye(3), np.zeros((3, 1))), dt, method="zoh")
    return Ad, Bd[:, 0]


def step(A: np.ndarray, Bv: np.ndarray, w: np.ndarray, x0=None) -> np.ndarray:
    x = np.zeros((len(w) + 1, 3))
    if x0 is not None:
        x[0] = x0
    for k, wk in enumerate(w):
        x[k + 1] = A @ x[k] + Bv * wk
    return x


def lifted(I_: float, b_: float, tau_: float, T_: float, p: int):
    """(Gq, Gqd, Gu), each (p, p): x(k) for k = 1..p from unit pulses in w(j)."""
    A, Bv = zoh(I_, b_, tau_, T_)
    G = np.zeros((p, 3, p))
    for j in range(p):
        e = np.zeros(p)
        e[j] = 1.0
        G[:, :, j] = step(A, Bv, e)[1:]
    return G[:, 0, :], G[:, 1, :], G[:, 2, :]


def objective(w: np.ndarray, Gq, Gu, s: float) -> float:
    u = np.concatenate(([0.0], Gu @ w))
    du = np.diff(u)
    return float((Gq @ w)[-1] - s * du @ du)


def qp_data(p: int, s: float, u_max: float, model=(I, B_DAMP, TAU, T)):
    Gq, Gqd, Gu = lifted(*model, p)
    Du = Gu - np.vstack([np.zeros((1, p)), Gu[:-1]])
    H = 2.0 * s * Du.T @ Du  # minimise 1/2 w'Hw + c'w
    c = -Gq[-1]
    A_eq = np.vstack([Gqd[-1], Gu[-1]])
    return Gq, Gqd, Gu, H, c, A_eq


def kkt_certificate(traj: DesiredTrajectory, p: int, s: float, bound: float, model=(I, B_DAMP, TAU, T)):
    """Independent optimum by a small primal-dual active-set method, started from the
    samples where traj sits at the limit.

    Each pass solves the QP with the working set of torque bounds as equalities (a KKT
    linear solve); a violated bound is added, a negative multiplier dropped.  On exit
    lam >= 0 and every bound holds, so w_kkt is the unique (H > 0) global optimum by the
    KKT conditions of a convex QP.  Returns (w_kkt, lam, Gu, active).
    """
    Gq, Gqd, Gu, H, c, A_eq = qp_data(p, s, bound, model)
    u = traj.u[1:]
    # bounds on u(1..p-1); u(p) = 0 is an equality.  Signed rows: sign * u(k) <= bound.
    rows = np.vstack([Gu[:-1], -Gu[:-1]])
    u_signed = np.concatenate([u[:-1], -u[:-1]])
    active = list(np.flatnonzero(u_signed >= bound * (1 - 1e-6)))
    for _ in range(50):
        A = np.vstack([A_eq, rows[active]])
        n_c = A.shape[0]
        K = np.block([[H, A.T], [A, np.zeros((n_c, n_c))]])
        rhs = np.concatenate([-c, np.zeros(2), bound * np.ones(len(active))])
        sol = np.linalg.solve(K, rhs)
        w, lam = sol[:p], sol[p + 2 :]
        viol = rows @ w - bound
        viol[active] = -np.inf
        if lam.size and lam.min() < -1e-12 * max(1.0, np.abs(lam).max()):
            active.pop(int(np.argmin(lam)))
        elif viol.max() > 1e-12 * bound:
            active.append(int(np.argmax(viol)))
        else:
            return w, lam, Gu, np.array(active)
    raise AssertionError("active-set certificate did not converge")


def kkt_condition(p: int, s: float, bound: float, active: np.ndarray, model=(I, B_DAMP, TAU, T)) -> float:
    """2-norm condition number of the KKT matrix of the certificate's final working set: two
    exact solvers of the same QP agree to about eps times it (measured: 0.2-0.6 of it)."""
    _, _, Gu, H, _, A_eq = qp_data(p, s, bound, model)
    rows = np.vstack([Gu[:-1], -Gu[:-1]])
    A = np.vstack([A_eq, rows[np.asarray(active, dtype=int)]])
    K = np.block([[H, A.T], [A, np.zeros((A.shape[0], A.shape[0]))]])
    return float(np.linalg.cond(K))


@pytest.fixture(scope="module")
def ref() -> DesiredTrajectory:
    return optimal_rotation(I, B_DAMP, TAU, T, P, U_MAX)


@pytest.fixture(scope="module")
def infeasible(ref) -> DesiredTrajectory:
    return scaled(ref, 140.0 / U_MAX)


# ------------------------------------------------------------------ shapes and constraints


def test_shapes_and_metadata(ref):
    assert ref.p == P
    assert ref.t.shape == ref.q.shape == ref.qd.shape == ref.u.shape == (P + 1,)
    assert ref.w.shape == (P,)
    np.testing.assert_array_equal(ref.k, np.arange(P + 1))
    np.testing.assert_allclose(ref.t, np.arange(P + 1) * T, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(ref.y_desired(), ref.q[1:])
    assert ref.y_desired().shape == (P,)
    assert ref.info["status"] == "Solved"
    assert ref.info["smoothing"] == DEFAULT_SMOOTHING
    with pytest.raises(ValueError):
        ref.q[3] = 1.0  # read-only


def test_starts_and_ends_at_rest(ref):
    assert ref.q[0] == ref.qd[0] == ref.u[0] == 0.0
    assert abs(ref.qd[-1]) <= 1e-10 * np.max(np.abs(ref.qd))
    assert abs(ref.u[-1]) <= 1e-10 * U_MAX


def test_sample_torque_within_limits(ref):
    assert np.max(np.abs(ref.u)) <= U_MAX * (1 + 1e-9)


def test_margin_lowers_the_bound():
    tr = optimal_rotation(I, B_DAMP, TAU, T, P, U_MAX, margin=5.0)
    assert np.max(np.abs(tr.u)) <= 110.0 * (1 + 1e-9)
    assert np.max(np.abs(tr.u)) >= 110.0 * (1 - 1e-9)  # still rides the (lowered) limit


@pytest.mark.parametrize("which", ["ref", "infeasible"])
def test_intersample_torque_is_monotone_and_bounded(which, request):
    """Claim of the optimal_rotation docstring: over each period u(t) moves monotonically
    from u(k) to u(k+1), so |u(t)| <= max(|u(k)|, |u(k+1)|)."""
    traj = request.getfixturevalue(which)
    n = 40
    A, Bv = zoh(I, B_DAMP, TAU, T / n)
    x = np.zeros(3)
    worst = 0.0
    for k in range(P):
        fine = step(A, Bv, np.full(n, traj.w[k]), x0=x)
        uk = fine[:, 2]
        np.testing.assert_allclose(uk[[0, -1]], traj.u[[k, k + 1]], rtol=0, atol=1e-9 * U_MAX)
        d = np.diff(uk)
        assert np.all(d >= -1e-12 * U_MAX) or np.all(d <= 1e-12 * U_MAX), k
        excess = np.max(np.abs(uk)) - max(abs(traj.u[k]), abs(traj.u[k + 1]))
        worst = max(worst, excess)
        x = fine[-1]
    assert worst <= 1e-9 * U_MAX
    peak = traj.peak_torque()
    assert peak == pytest.approx(U_MAX if which == "ref" else 140.0, rel=1e-9)


# ------------------------------------------------------------------ model consistency


def test_discrete_model_with_w_reproduces_states(ref):
    A, Bv = zoh(I, B_DAMP, TAU, T)
    x = step(A, Bv, ref.w)
    np.testing.assert_allclose(x[:, 0], ref.q, rtol=0, atol=1e-12 * np.max(np.abs(ref.q)))
    np.testing.assert_allclose(x[:, 1], ref.qd, rtol=0, atol=1e-12 * np.max(np.abs(ref.qd)))
    np.testing.assert_allclose(x[:, 2], ref.u, rtol=0, atol=1e-12 * U_MAX)
    # and the module's model (the link plant of core.models, states [q, qd, u]) agrees with
    # the independent discretisation
    assert ref.model.state_names == ("q", "qd", "u")
    Am, Bm = ref.model.system.A, ref.model.system.B[:, 0]
    np.testing.assert_allclose(Am, A, rtol=0, atol=1e-14)
    np.testing.assert_allclose(Bm, Bv, rtol=0, atol=1e-14)


def closed_loop_q(r: np.ndarray, Kp: float, Kv: float) -> np.ndarray:
    """The reference loop, stepped sample by sample from rest."""
    A, Bv = zoh(I, B_DAMP, TAU, T)
    x = np.zeros(3)
    q_prev = 0.0  # q(-1) = q(0)
    q = [x[0]]
    for k in range(len(r)):
        f = x[0] + Kv * (x[0] - q_prev) / T
        w = Kp * (r[k] - f)
        q_prev = x[0]
        x = A @ x + Bv * w
        q.append(x[0])
    return np.array(q)


@pytest.mark.parametrize("which", ["ref", "infeasible"])
def test_ideal_reference_through_closed_loop_reproduces_q(which, request):
    traj = request.getfixturevalue(which)
    r = traj.ideal_reference(KP, KV)
    assert r.shape == (P,)
    q = closed_loop_q(r, KP, KV)
    np.testing.assert_allclose(q, traj.q, rtol=0, atol=1e-9)


def test_ideal_reference_needs_w():
    mj = min_jerk(1.0, T, P, I=I, b=B_DAMP)
    with pytest.raises(ValueError, match="w"):
        mj.ideal_reference(KP, KV)


# ------------------------------------------------------------------ optimality


def test_kkt_certificate(ref):
    w_kkt, lam, Gu, active = kkt_certificate(ref, P, DEFAULT_SMOOTHING, U_MAX)
    assert len(active) >= 30
    assert np.all(lam > 0), lam.min()  # strictly complementary here
    assert np.max(np.abs(Gu @ w_kkt)) <= U_MAX * (1 + 1e-12)
    np.testing.assert_allclose(ref.w, w_kkt, rtol=0, atol=1e-9 * np.max(np.abs(w_kkt)))  # seen 4e-12


def test_second_solver_agrees(ref):
    import osqp

    Gq, Gqd, Gu, H, c, A_eq = qp_data(P, DEFAULT_SMOOTHING, U_MAX)
    # variable v = w / U_MAX for conditioning
    A = np.vstack([A_eq, Gu])
    lo = np.concatenate([[0.0, 0.0], -np.ones(P)])
    hi = np.concatenate([[0.0, 0.0], np.ones(P)])
    m = osqp.OSQP()
    m.setup(sp.csc_matrix(H * U_MAX), c, sp.csc_matrix(A), lo, hi, verbose=False,
            eps_abs=1e-10, eps_rel=1e-10, polishing=True, max_iter=100000)
    res = m.solve(raise_error=False)
    assert res.info.status == "solved"
    w = U_MAX * res.x
    np.testing.assert_allclose(ref.w, w, rtol=0, atol=1e-6 * np.max(np.abs(w)))
    assert objective(ref.w, Gq, Gu, DEFAULT_SMOOTHING) == pytest.approx(
        objective(w, Gq, Gu, DEFAULT_SMOOTHING), abs=1e-9
    )


def bang_bang_alternative(Gq, Gqd, Gu, A_eq) -> np.ndarray:
    """A feasible trapezoidal (bang-bang-like) torque: +limit, ramp, -limit, back to 0."""
    a = np.exp(-T / TAU)
    u = np.zeros(P + 1)
    ramp = 10
    u[1 : ramp + 1] = np.linspace(U_MAX / ramp, U_MAX, ramp)
    u[ramp + 1 : 40] = U_MAX
    u[40:60] = np.linspace(U_MAX, -U_MAX, 20)
    u[60 : P - ramp] = -U_MAX
    u[P - ramp : P + 1] = np.linspace(-U_MAX, 0.0, ramp + 1)
    w = (u[1:] - a * u[:-1]) / (1 - a)  # u(k+1) = a u(k) + (1 - a) w(k)
    w = w - np.linalg.pinv(A_eq) @ (A_eq @ w)  # enforce qd(p) = u(p) = 0
    return w * min(1.0, U_MAX / np.max(np.abs(Gu @ w)))  # scale into the limits


def test_beats_feasible_alternatives(ref):
    Gq, Gqd, Gu, H, c, A_eq = qp_data(P, DEFAULT_SMOOTHING, U_MAX)
    j_opt = objective(ref.w, Gq, Gu, DEFAULT_SMOOTHING)
    assert j_opt == pytest.approx(ref.info["objective"], abs=1e-12)
    alt = bang_bang_alternative(Gq, Gqd, Gu, A_eq)
    assert np.max(np.abs(Gu @ alt)) <= U_MAX * (1 + 1e-9)
    assert np.max(np.abs(A_eq @ alt)) <= 1e-9
    assert objective(alt, Gq, Gu, DEFAULT_SMOOTHING) < j_opt - 1e-3
    for f in (0.5, 0.9, 0.99):
        assert objective(f * ref.w, Gq, Gu, DEFAULT_SMOOTHING) < j_opt
    # scaled up by 1 % the torque limit is violated, so the optimum sits on the boundary
    assert np.max(np.abs(Gu @ (1.01 * ref.w))) > U_MAX


def test_smoothing_zero_approaches_bang_bang():
    tr = optimal_rotation(I, B_DAMP, TAU, T, P, U_MAX, smoothing=0.0)
    assert tr.fraction_at_limit(U_MAX) >= 0.95
    # pure bang-bang bound for a frictionless double integrator, 1 s at 11.5 rad/s^2
    assert 2.7 < tr.q[-1] < 11.5 / 4
    assert tr.q[-1] > optimal_rotation(I, B_DAMP, TAU, T, P, U_MAX).q[-1]


# ------------------------------------------------------------------ the scenario numbers


def test_default_scenario_numbers(ref):
    """The reference scenario: rides the limit for roughly a third, about 2.35 rad."""
    frac = ref.fraction_at_limit(U_MAX)
    assert 0.30 <= frac <= 0.40, frac  # 0.38 (36 samples strictly active + 2 within 0.5 %)
    assert 2.30 <= ref.q[-1] <= 2.40, ref.q[-1]  # 2.353 rad
    assert ref.q[-1] == ref.info["rotation"]
    # one positive plateau, then one negative plateau
    at = np.flatnonzero(np.abs(ref.u[1:]) >= 0.995 * U_MAX)
    pos, neg = at[ref.u[1:][at] > 0], at[ref.u[1:][at] < 0]
    assert len(pos) and len(neg) and pos.max() < neg.min()


def test_infeasible_peak_is_140(ref, infeasible):
    assert infeasible.peak_torque() == pytest.approx(140.0, abs=1.0)
    assert infeasible.peak_torque() == pytest.approx(140.0, rel=1e-9)
    assert infeasible.info["scale"] == pytest.approx(140.0 / U_MAX)
    np.testing.assert_allclose(infeasible.q, ref.q * 140.0 / U_MAX, rtol=1e-15)
    assert np.sum(np.abs(infeasible.u) > U_MAX) >= 30  # violates the limit, as intended


# ------------------------------------------------------------------ properties


@settings(max_examples=12, deadline=None)
@given(
    u_max=st.floats(20.0, 400.0),
    smoothing_rel=st.floats(0.05, 3.0),
    p=st.integers(20, 100),
)
def test_property_constraints_and_kkt(u_max, smoothing_rel, p):
    s = DEFAULT_SMOOTHING * smoothing_rel * 115.0 / u_max  # same shape family as u_max varies
    tr = optimal_rotation(I, B_DAMP, TAU, T, p, u_max, smoothing=s)
    assert tr.info["status"] == "Solved"
    assert tr.info["polish"] == "exact"
    assert np.max(np.abs(tr.u)) <= u_max * (1 + 1e-9)
    assert abs(tr.u[-1]) <= 1e-9 * u_max
    assert abs(tr.qd[-1]) <= 1e-9 * max(1.0, np.max(np.abs(tr.qd)))
    w_kkt, lam, Gu, active = kkt_certificate(tr, p, s, u_max)
    assert np.max(np.abs(Gu @ w_kkt)) <= u_max * (1 + 1e-9)
    # Clarabel at 1e-12 alone was 1e-9 relative in w, 1.35e-8 the worst hypothesis found (u_max = 20,
    # smoothing_rel = 2.02, p = 96); its exact active-set polish agrees with this independent solve to the
    # conditioning of the KKT system: measured 0.25-0.62 eps cond(K) (u_max 20, p 96: 1.3e-12 of 4.5e-12;
    # u_max 243, smoothing_rel 0.18, p 97: 1.08e-10 of 1.72e-10, cond(K) 7.8e5, which a fixed 1e-10 refused).
    tol = max(1e-12, 4.0 * np.finfo(float).eps * kkt_condition(p, s, u_max, active))
    np.testing.assert_allclose(tr.w, w_kkt, rtol=0, atol=tol * np.max(np.abs(w_kkt)))
    Gq = lifted(I, B_DAMP, TAU, T, p)[0]
    j_kkt = objective(w_kkt, Gq, Gu, s)
    assert objective(tr.w, Gq, Gu, s) == pytest.approx(j_kkt, rel=1e-9)


@settings(max_examples=8, deadline=None)
@given(c=st.floats(0.2, 5.0))
def test_property_inertia_scaling(c):
    """I, b, u_max times c and smoothing / c^2 give the same angle (w scales by c)."""
    base = optimal_rotation(I, B_DAMP, TAU, T, 60, U_MAX)
    tr = optimal_rotation(c * I, c * B_DAMP, TAU, T, 60, c * U_MAX, smoothing=DEFAULT_SMOOTHING / c**2)
    np.testing.assert_allclose(tr.q, base.q, rtol=0, atol=1e-7)
    np.testing.assert_allclose(tr.w, c * base.w, rtol=0, atol=1e-6 * c * U_MAX)


# ------------------------------------------------------------------ other kinds


def test_min_jerk():
    tr = min_jerk(1.5, T, P, I=I, b=B_DAMP)
    assert tr.q[0] == 0.0 and tr.q[-1] == pytest.approx(1.5, abs=1e-15)
    assert tr.qd[0] == 0.0 and abs(tr.qd[-1]) < 1e-12
    assert tr.w is None
    # u = I q'' + b q': compare with central differences of the analytic velocity
    qdd_fd = (tr.qd[2:] - tr.qd[:-2]) / (2 * T)
    np.testing.assert_allclose(tr.u[1:-1], I * qdd_fd + B_DAMP * tr.qd[1:-1], atol=1e-2 * np.max(np.abs(tr.u)))
    # velocity integrates to the angle
    assert np.trapezoid(tr.qd, dx=T) == pytest.approx(1.5, rel=1e-4)
    held = min_jerk(1.0, T, P, duration=0.5)
    assert held.u is None
    np.testing.assert_allclose(held.q[50:], 1.0, atol=1e-15)
    with pytest.raises(ValueError, match="duration"):
        min_jerk(1.0, T, P, duration=2.0)


def test_from_config_optimal_rotation_feasible_and_infeasible(ref, infeasible):
    feas = from_config({"kind": "optimal_rotation", "u_max": U_MAX}, plant=PLANT)
    np.testing.assert_allclose(feas.q, ref.q, rtol=0, atol=1e-12)
    inf = from_config({"kind": "optimal_rotation", "u_max": U_MAX, "peak_torque": 140.0,
                       "plant": PLANT})
    np.testing.assert_allclose(inf.q, infeasible.q, rtol=1e-10)  # 140/peak vs 140/115
    assert inf.peak_torque() == pytest.approx(140.0, rel=1e-12)
    flat = from_config({"kind": "optimal_rotation", "u_max": U_MAX, "smoothing": DEFAULT_SMOOTHING,
                        "margin": 0.0, "I": I, "b": B_DAMP, "tau": TAU, "T": T, "p": P})
    np.testing.assert_allclose(flat.q, ref.q, rtol=0, atol=1e-12)


def test_from_config_min_jerk_and_file(tmp_path):
    mj = from_config({"kind": "min_jerk", "amplitude": 2.0, "peak_torque": 100.0}, plant=PLANT)
    assert mj.peak_torque() == pytest.approx(100.0)
    q = np.linspace(0.0, 1.0, P + 1) ** 2
    np.save(tmp_path / "q.npy", q)
    a = from_config({"kind": "file", "path": "q.npy"}, plant=PLANT, base_dir=tmp_path)
    np.testing.assert_array_equal(a.q, q)
    (tmp_path / "q.csv").write_text("# desired angle\nt,q\n"
                                    + "".join(f"{k * T},{float(v)!r}\n" for k, v in enumerate(q)))
    c = from_config({"kind": "file", "path": str(tmp_path / "q.csv"), "column": "q", "T": T})
    np.testing.assert_array_equal(c.q, q)
    assert c.p == P and c.w is None and c.u is None
    np.testing.assert_array_equal(c.y_desired(), q[1:])


@pytest.mark.parametrize(
    "cfg, plant, key",
    [
        ({"kind": "spline"}, PLANT, "kind"),
        ({"u_max": 115.0}, PLANT, "kind"),
        ({"kind": "optimal_rotation", "u_max": 115.0, "smoothng": 1e-4}, PLANT, "smoothng"),
        ({"kind": "optimal_rotation"}, PLANT, "u_max"),
        ({"kind": "optimal_rotation", "u_max": 115.0}, {"I": 10.0}, "b"),
        ({"kind": "optimal_rotation", "u_max": -1.0}, PLANT, "u_max"),
        ({"kind": "optimal_rotation", "u_max": 115.0, "margin": 120.0}, PLANT, "margin"),
        ({"kind": "optimal_rotation", "u_max": 115.0, "smoothing": "small"}, PLANT, "smoothing"),
        ({"kind": "optimal_rotation", "u_max": 115.0, "T": 0.02}, PLANT, "T"),
        ({"kind": "optimal_rotation", "u_max": 115.0, "p": 2.5}, {k: v for k, v in PLANT.items() if k != "p"}, "p"),
        ({"kind": "optimal_rotation", "u_max": 115.0, "peak_torque": 0.0}, PLANT, "peak_torque"),
        ({"kind": "min_jerk", "amplitude": 1.0, "peak_torque": 100.0}, {"T": T, "p": P}, "peak_torque"),
        ({"kind": "min_jerk"}, PLANT, "amplitude"),
        ({"kind": "file", "path": "/nonexistent/q.npy"}, PLANT, "path"),
    ],
)
def test_from_config_errors_name_the_key(cfg, plant, key):
    with pytest.raises(ValueError, match=rf"(^{key}\b|'{key}')"):
        from_config(cfg, plant=plant)


def test_file_length_must_match_p(tmp_path):
    np.save(tmp_path / "q.npy", np.zeros(P))
    with pytest.raises(TrajectoryConfigError, match="p"):
        from_config({"kind": "file", "path": str(tmp_path / "q.npy")}, plant=PLANT)


def test_scaled_rejects_non_finite(ref):
    with pytest.raises(ValueError, match="factor"):
        scaled(ref, float("nan"))


def test_link_model_validates():
    with pytest.raises(TrajectoryConfigError, match="tau"):
        optimal_rotation(I, B_DAMP, 0.0, T, P, U_MAX)


SCENARIOS_YAML = """
# Desired trajectories of the reference scenario.
# Plant keys I, b, tau, T, p come from the plant parameters (or may be given here).
feasible:
  kind: optimal_rotation
  u_max: 115.0          # N m, the limit the optimal torque rides
  smoothing: 1.3e-4     # rad/(N m)^2, penalty on torque changes
infeasible:
  kind: optimal_rotation
  u_max: 115.0
  smoothing: 1.3e-4
  peak_torque: 140.0    # N m: the same shape scaled to this torque peak
"""


def test_yaml_scenarios(ref, infeasible):
    yaml = pytest.importorskip("yaml")
    cfg = yaml.safe_load(SCENARIOS_YAML)
    feas = from_config(cfg["feasible"], plant=PLANT)
    inf = from_config(cfg["infeasible"], plant=PLANT)
    np.testing.assert_allclose(feas.q, ref.q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(inf.q, infeasible.q, rtol=1e-10)
    with pytest.raises(ValueError, match="smoothing.*1.0e-4"):
        from_config(yaml.safe_load("{kind: optimal_rotation, u_max: 115.0, smoothing: 1e-4}"), plant=PLANT)
