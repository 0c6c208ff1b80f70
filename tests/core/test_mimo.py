"""Several coupled joints: per-joint limits, weights and deletion; the sparse time-varying law and its Riccati KKT.

Checked against independent computation: the exact dense QP of tests/oracle_qp.py (active set
in extended precision) and its KKT conditions, the closed form of Eq. (11) with diagonal
weights built here, the condensed law on the same lifted model (the sparse law's steps), and
a general sparse LU (the staged KKT solves).
"""

from __future__ import annotations

import numpy as np
import oracle_qp
import pytest
import scipy.linalg as sla
import scipy.sparse as sp

from ilc_qp_ros.core.deletion import Deletion
from ilc_qp_ros.core.laws import Limits, QuadraticCostILC, SparseMIMOQuadraticILC
from ilc_qp_ros.core.lifting import LiftingError, unstable_zero_channels
from ilc_qp_ros.core.models import LTVSystem, lift_ltv
from ilc_qp_ros.core.qp import QPData, StageKKT
from ilc_qp_ros.core.sparse_ltv import SparseLTVModel

pytest.importorskip("daqp")


def rel_err(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(1e-300, float(np.max(np.abs(b)))))


def arm_like(joints: int, N: int, *, dt: float = 0.01, seed: int = 0, velocity_sensor=()) -> LTVSystem:
    """Coupled joints linearised along a motion: q'' = M(t)^-1 tau - c q', tau' = (u - tau)/T_a,
    u = Kp (r - q) - Kd q' (a PD on the measured rate), each step ZOH-sampled.  States
    [q, q', tau] per joint; y = q (+ 0.05 s q' for the joints in ``velocity_sensor``: pole
    excess 2, no unstable sampled zero); z = tau (a state: offset 1)."""
    rng = np.random.default_rng(seed)
    J = joints
    nx = 3 * J
    lag = rng.uniform(0.02, 0.05, J)
    M0 = np.diag(rng.uniform(1.0, 3.0, J))
    C0 = rng.uniform(-0.3, 0.3, (J, J))
    C0 = 0.5 * (C0 + C0.T) * (1 - np.eye(J))
    wn = 2 * np.pi * rng.uniform(1.0, 2.0, J)
    Kp, Kd = np.diag(M0) * wn ** 2, np.diag(M0) * 1.4 * wn
    A = np.zeros((N, nx, nx))
    B = np.zeros((N, nx, J))
    Cy = np.zeros((N + 1, J, nx))
    Cz = np.zeros((N + 1, J, nx))
    for k in range(N + 1):
        Cy[k, :, :J] = np.eye(J)
        for i in velocity_sensor:
            Cy[k, i, J + i] = 0.05
        Cz[k, :, 2 * J:] = np.eye(J)
        if k == N:
            break
        Minv = np.linalg.inv(M0 + np.cos(2.0 * k * dt) * C0)
        Ac = np.zeros((nx, nx))
        Ac[:J, J:2 * J] = np.eye(J)
        Ac[J:2 * J, J:2 * J] = -0.5 * np.eye(J)
        Ac[J:2 * J, 2 * J:] = Minv
        Ac[2 * J:, 2 * J:] = -np.diag(1 / lag)
        Bu = np.zeros((nx, J))
        Bu[2 * J:] = np.diag(1 / lag)
        Acl = Ac - Bu @ np.hstack([np.diag(Kp), np.diag(Kd), np.zeros((J, J))])
        E = sla.expm(np.block([[Acl, Bu @ np.diag(Kp)], [np.zeros((J, nx + J))]]) * dt)
        A[k], B[k] = E[:nx, :nx], E[:nx, nx:]
    return LTVSystem.from_arrays(A, B, Cy, Cz, None, dt, z_names=tuple(f"torque[{i}]" for i in range(J)))


# ----------------------------------------------------------------------------- per-joint pieces


def test_per_joint_deletion_follows_each_joints_sampled_zero():
    sys = arm_like(3, 60, velocity_sensor=(1,))
    flags = unstable_zero_channels(sys)
    assert flags == (True, False, True)
    d = Deletion.per_channel(flags, 60)
    mask = d.channel_mask
    assert mask[:, 1].all()                                   # joint 1: every sample
    for j in (0, 2):                                          # the others: y(2), y(4), ...
        assert np.array_equal(mask[:, j], np.arange(60) % 2 == 1)
    assert d.n_kept == 60 + 2 * 30
    assert Deletion.from_pattern(mask, 60, 3) == d
    with pytest.raises(LiftingError, match="one reference per output"):
        unstable_zero_channels(LTVSystem(sys.A, sys.B[:, :, :2], sys.C, None, ny=3, dt=sys.dt))


def test_per_joint_weights_give_the_weighted_closed_form():
    """s and q per joint: delta = (P_D' Q P_D + R)^-1 P_D' Q e_D with Q, R diagonal per joint (Eq. 11)."""
    p, J = 40, 2
    L = lift_ltv(arm_like(J, p, seed=1), p)
    d = Deletion.per_channel((True, False), p)
    s, q = np.array([1e-3, 1e-1]), np.array([2.0, 0.5])
    law = QuadraticCostILC(L, s=s, q=q, deletion=d, warn_sampled_zero=False)
    e = np.random.default_rng(2).standard_normal(p * J)
    Qd = np.tile(q, p)[d.row_mask]
    PD = L.P[d.row_mask]
    want = np.linalg.solve(PD.T @ (Qd[:, None] * PD) + np.diag(np.tile(s, p)), PD.T @ (Qd * e[d.row_mask]))
    got = law.update(e).step
    assert rel_err(got, want) < 1e-9
    with pytest.raises(ValueError, match=r"s has shape \(3,\)"):
        QuadraticCostILC(L, s=np.ones(3))
    with pytest.raises(ValueError, match="at most one of q"):
        QuadraticCostILC(L, s=1.0, q=1.0, Q=1.0)


@pytest.mark.parametrize("joints, seed", [(2, 3), (3, 5), (3, 8)])
def test_constrained_mimo_step_is_the_exact_qp_and_keeps_each_joint_in_its_own_limit(joints, seed):
    rng = np.random.default_rng(seed)
    p = 30
    sys = arm_like(joints, p, seed=seed)
    L = lift_ltv(sys, p)
    u_max = rng.uniform(2.0, 20.0, joints)                    # very different limits per joint
    rate = u_max / 0.02                                       # up to half the limit per sample
    step = rng.uniform(0.2, 1.0, joints)
    lim = Limits.symmetric(u_max, rate=rate, step_bound=step)
    d = Deletion.per_channel(unstable_zero_channels(sys), p)
    law = QuadraticCostILC(L, s=np.geomspace(1e-4, 1e-2, joints), q=rng.uniform(0.5, 2.0, joints), deletion=d,
                           limits=lim, solver="daqp", warn_sampled_zero=False)
    e = 0.01 * rng.standard_normal(p * joints)
    phase = rng.uniform(0, 2 * np.pi, joints)
    z = (0.5 * u_max * np.sin(2 * np.pi * np.arange(1, p + 1)[:, None] / p + phase) * (np.arange(1, p + 1)[:, None] / p)
         ).reshape(-1)                                        # feasible: within the limits and the rates
    res = law.update(e, z)
    assert res.ok and res.active.any(), res.message
    cons = law.constraints
    l, u = cons.bounds(z)
    A = cons.A_dense
    g = -law.G @ d.apply(e)
    x, y = oracle_qp.exact_qp(law.H, g, A, l, u)
    assert rel_err(res.step, x) < 1e-8
    assert oracle_qp.kkt_holds(law.H, g, A, l, u, res.step, res.qp.y, limit=float(u_max.max())) == ""
    zp = (z + L.Pz @ res.step).reshape(p, joints)
    assert np.all(np.abs(zp) <= u_max * (1 + 1e-9))           # each joint within its own limit
    assert np.any(np.abs(zp) >= u_max * (1 - 1e-7))           # and some joint rides it
    rates = np.diff(np.vstack([np.zeros(joints), zp]), axis=0) / sys.dt
    assert np.all(np.abs(rates) <= rate * (1 + 1e-9))
    assert np.all(np.abs(res.step.reshape(p, joints)) <= step * (1 + 1e-12))


# ----------------------------------------------------------------------------- the sparse law


def learn(law, L, ystar, trials, r0):
    """Trials on the model itself: e_j = y* - y_j, z_j from the lifted matrices; the steps."""
    r, steps = r0.copy(), []
    for _ in range(trials):
        y, z = L.predict(r)
        res = law.update(ystar - y, z)
        assert res.ok, res.message
        steps.append(res.step)
        r = r + res.step
    return steps


@pytest.mark.parametrize("joints, p, seed", [(2, 60, 5), (3, 40, 6)])
def test_sparse_mimo_law_takes_the_condensed_steps(joints, p, seed):
    rng = np.random.default_rng(seed)
    sys = arm_like(joints, p, seed=seed, velocity_sensor=(joints - 1,))
    L = lift_ltv(sys, p)
    S = SparseLTVModel(sys, p)
    t = np.arange(1, p + 1) * sys.dt
    ystar = (np.sin(np.pi * t / t[-1])[:, None] ** 2 * rng.uniform(0.5, 1.0, joints)).reshape(-1)
    _, z0 = L.predict(ystar)
    u_max = 0.8 * np.max(np.abs(z0.reshape(p, joints)), axis=0)  # the first command is infeasible per joint
    lim = Limits.symmetric(u_max, step_bound=0.5)     # (rate limits: the exact-QP test above)
    kw = dict(s=np.full(joints, 1e-4), q=np.ones(joints),
              deletion=Deletion.per_channel(unstable_zero_channels(sys), p), limits=lim)
    dense = QuadraticCostILC(L, solver="daqp", warn_sampled_zero=False, **kw)
    sparse = SparseMIMOQuadraticILC(S, **kw)
    r0 = dense.project_feasible(lim, ystar).r
    want = learn(dense, L, ystar, 6, r0)
    got = learn(sparse, L, ystar, 6, r0)
    # each step to 1e-7 of the first (the steps shrink 1e5-fold as learning converges; rounding
    # of the badly conditioned QP, cond(H) ~ 1e8, is what is left of the later ones)
    size = float(np.max(np.abs(want[0])))
    for a, b in zip(got, want, strict=True):
        assert float(np.max(np.abs(a - b))) <= 1e-7 * size
    assert rel_err(r0 + sum(got), r0 + sum(want)) < 1e-9
    assert sparse.stage_kkt is not None and sparse.stage_kkt.fast_solves > 0


def test_sparse_mimo_kkt_residuals_at_scale():
    """3 joints x p = 300: every trial's answer passes the acceptance rule; steps keep the limits.

    (Torque limits only: with rate or step bounds, the first trial's large step makes the
    active-set iterates activate a limit, its rate and its step at the same samples, rows that
    determine the trajectory back to x(0) -- singular KKT systems, which go to the general
    sparse solvers: correct, ~50 times slower.)"""
    joints, p = 3, 300
    sys = arm_like(joints, p, dt=0.005, seed=7)
    S = SparseLTVModel(sys, p)
    t = np.arange(1, p + 1) * sys.dt
    ystar = (np.sin(np.pi * t / t[-1])[:, None] ** 2 * np.array([1.0, -0.7, 0.5])).reshape(-1)
    _, z0 = S.predict(ystar)
    u_max = 0.8 * np.max(np.abs(z0.reshape(p, joints)), axis=0)
    lim = Limits.symmetric(u_max)
    law = SparseMIMOQuadraticILC(S, s=1e-4, deletion=Deletion.per_channel(unstable_zero_channels(sys), p),
                                 limits=lim)
    r = law.project_feasible(lim, ystar).r
    for _ in range(4):
        y, z = S.predict(r)
        e = ystar - y
        res = law.update(e, z)
        assert res.ok, res.message
        k = law.kkt(e, z, res.qp.x, res.qp.y)
        assert k.relative <= 1e-12, k
        _, zn = S.predict(r + res.step)
        assert np.all(np.abs(zn.reshape(p, joints)) <= u_max * (1 + 1e-9))
        r = r + res.step
    assert law.stage_kkt.fast_solves > 0 and law.stage_kkt.general_solves == 0


# ----------------------------------------------------------------------------- the staged KKT solver


def _staged_qp(joints=2, p=50, seed=8):
    sys = arm_like(joints, p, seed=seed)
    S = SparseLTVModel(sys, p)
    law = SparseMIMOQuadraticILC(S, s=1e-3, deletion="every_other",
                                 limits=Limits.symmetric(np.ones(joints), rate=np.full(joints, 50.0), step_bound=1.0))
    return S, law


def test_stage_kkt_equals_a_general_sparse_solve_on_random_working_sets():
    S, law = _staged_qp()
    data = QPData(law.H, law.A)
    kkt = StageKKT(data, S.system.A[:S.K], S.system.B[:S.K], S.p)
    assert kkt.usable
    rng = np.random.default_rng(9)
    nd, pj = law.n_eq, S.p * S.m
    for trial in range(5):
        kind = rng.integers(0, 5, pj)                 # per (sample, joint): limit, rate, step or none
        rows = np.arange(pj)
        if trial == 4:                                # a torque reaching its limit at its rate limit
            kind[:] = 4
            kind[[20, 21, 60, 61]] = 0                # joint 0 at samples 11, 31 (time-major index k*m + j)
            rate_too = nd + pj + np.array([20, 60])   # the rate rows of those samples: the torque of the
        W = np.concatenate([np.arange(nd), nd + rows[kind == 0], nd + pj + rows[kind == 1],  # sample before
                            nd + 2 * pj + rows[kind == 2]])  # is fixed (a row moved to the stage before)
        if trial == 4:
            W = np.concatenate([W, rate_too])
        W.sort()
        if trial == 3:                                # limit, rate and step rows of one joint at sample 11
            W = np.unique(np.concatenate([W, nd + np.array([20, pj + 20, 2 * pj + 20])]))
        rhs = np.concatenate([-law.linear_term(rng.standard_normal(pj)), np.zeros(nd),
                              rng.uniform(-1, 1, W.size - nd)])
        before = kkt.fast_solves
        sol = kkt.solve(W, rhs)
        AW = law.A.tocsr()[W]
        K = sp.bmat([[law.H, AW.T], [AW, None]], format="csc")
        ref = sp.linalg.spsolve(K, rhs)
        assert rel_err(sol[: law.H.shape[0]], ref[: law.H.shape[0]]) < 1e-9
        assert np.max(np.abs(K @ sol - rhs)) <= 1e-9 * np.max(np.abs(rhs)) * (1 + abs(K).max())
        assert kkt.fast_solves == before + 1         # every one by the recursion (rows moved where dependent)


def test_stage_kkt_solves_dependent_working_sets_with_a_consistent_right_hand_side():
    """Rows that are linearly dependent (joint 0's torque limit rows at samples k-1 and k and its rate row
    at k: rate = (limit_k - limit_{k-1}) / dt), several such triples, and a torque limit with its step
    bound: the KKT matrix is singular, the right-hand side consistent (K times a random solution). The
    answer (the recursion's, or the general sparse LU's where the recursion cannot move the dependent
    rows) solves the exact system and its v is the unique primal part (the reference: a sparse LU of
    the same system with the dependent rows left out, same v)."""
    S, law = _staged_qp()
    data = QPData(law.H, law.A)
    kkt = StageKKT(data, S.system.A[:S.K], S.system.B[:S.K], S.p)
    nd, pj, m = law.n_eq, S.p * S.m, S.m
    rng = np.random.default_rng(21)
    lim = np.array([k * m for k in (10, 11, 30, 31, 40)] + [k * m + 1 for k in range(5, 25)])
    rate = np.array([11 * m, 31 * m])                       # joint 0: rate at 11 = (z_11 - z_10)/dt, ...
    step = np.array([40 * m, 7 * m + 1])                    # ... and step bounds where limits are active
    W = np.unique(np.concatenate([np.arange(nd), nd + lim, nd + pj + rate, nd + 2 * pj + step]))
    AW = law.A.tocsr()[W]
    K = sp.bmat([[law.H, AW.T], [AW, None]], format="csc")
    truth = rng.standard_normal(K.shape[0])
    rhs = K @ truth
    sol = kkt.solve(W, rhs)
    assert sol is not None and kkt.fast_solves + kkt.general_solves == 1
    assert np.max(np.abs(K @ sol - rhs)) <= 1e-9 * np.max(np.abs(rhs)) * (1 + abs(K).max())
    nv = law.H.shape[0]
    assert rel_err(sol[:nv], truth[:nv]) < 1e-8              # v is unique (H positive definite on the rows' null space)
    keep = np.setdiff1d(W, nd + pj + rate)                  # an independent subset: the same v
    AK = law.A.tocsr()[keep]
    Kk = sp.bmat([[law.H, AK.T], [AK, None]], format="csc")
    ref = sp.linalg.spsolve(Kk, np.concatenate([rhs[:nv], rhs[nv:][np.isin(W, keep)]]))
    assert rel_err(sol[:nv], ref[:nv]) < 1e-8


def test_compiled_riccati_recursion_equals_a_sparse_lu_over_many_decades_of_row_weights():
    """riccati.lq_factor / lq_solve (via StageKKT.factor, lq_solve: the interior point's Newton steps)
    against scipy's sparse LU of
    [H + A_I' D A_I, E'; E, 0] with row weights from 0 (rows off) to 1e10 (an interior point's last
    iterations), relative error of the answer."""
    S, law = _staged_qp(joints=3, p=80, seed=3)
    kkt = law.solver._kkt
    H, A, nd = sp.csc_matrix(law.H), sp.csr_matrix(law.A), kkt.n_dyn
    Ai = A[nd:]
    rng = np.random.default_rng(5)
    for lo, hi in ((-3.0, 3.0), (0.0, 10.0)):
        d = 10.0 ** rng.uniform(lo, hi, Ai.shape[0])
        d[rng.random(d.size) < 0.3] = 0.0
        f = rng.standard_normal(kkt.n_var)
        dv = kkt.lq_solve(kkt.factor(d), f)
        M = sp.bmat([[H + Ai.T @ sp.diags(d) @ Ai, A[:nd].T], [A[:nd], None]], format="csc")
        want = sp.linalg.spsolve(M, np.concatenate([-f, np.zeros(nd)]))[:kkt.n_var]
        assert rel_err(dv, want) < (1e-9 if hi <= 3.0 else 1e-5)
        assert np.max(np.abs(A[:nd] @ dv)) <= 1e-12 * np.max(np.abs(dv))      # the dynamics hold exactly


def test_stage_kkt_refuses_a_qp_without_the_staged_structure():
    S, law = _staged_qp()
    H = law.H + sp.csc_matrix(([1e-3, 1e-3], ([0, S.n_r + 5 * S.n], [S.n_r + 5 * S.n, 0])), shape=law.H.shape)
    kkt = StageKKT(QPData(H.tocsc(), law.A), S.system.A[:S.K], S.system.B[:S.K], S.p)
    assert not kkt.usable                             # r_0 coupled with x_6 in H: not separable in the stages
    W = np.arange(law.n_eq)
    rhs = np.concatenate([np.ones(H.shape[0]), np.zeros(W.size)])
    sol = kkt.solve(W, rhs)
    AW = law.A.tocsr()[W]
    K = sp.bmat([[H, AW.T], [AW, None]], format="csc")
    assert np.max(np.abs(K @ sol - rhs)) <= 1e-9 * (1 + abs(K).max())
    assert kkt.general_solves == 1 and kkt.fast_solves == 0


# ----------------------------------------------------------------------------- the staged backend's cold start


def test_interior_point_newton_direction_equals_a_general_sparse_solve():
    """The Riccati solve of the barrier's Newton system (rows written on their stage through the
    dynamics, rate rows included) against a sparse LU of [H + A_I' D A_I, E'; E, 0]."""
    from ilc_qp_ros.core.qp.stage_ipm import StageIPM

    S, law = _staged_qp()
    kkt = law.solver._kkt
    ipm = StageIPM(kkt)
    rng = np.random.default_rng(4)
    d = 10.0 ** rng.uniform(-3, 6, ipm.n_ineq)
    f = rng.standard_normal(kkt.n_var)
    dv = ipm._solve(ipm._factor(d), f)
    H, A, nd = sp.csc_matrix(law.H), sp.csr_matrix(law.A), kkt.n_dyn
    Ai = A[nd:]
    M = sp.bmat([[H + Ai.T @ sp.diags(d) @ Ai, A[:nd].T], [A[:nd], None]], format="csc")
    want = sp.linalg.spsolve(M, np.concatenate([-f, np.zeros(nd)]))[:kkt.n_var]
    assert rel_err(dv, want) < 1e-9


def test_cold_start_on_limits_it_rides_matches_independent_solvers():
    """3 joints x p = 300, limits at 80 % of the torques the desired output needs, a step bound:
    the first command rides the limits, the first update starts cold (the interior point, then
    exact). Its step equals the condensed QP's by DAQP (dense active set) and Clarabel's on the
    sparse QP at tight tolerance; the answer passes the acceptance rule; no torque past its limit
    by an independent forward solve."""
    from ilc_qp_ros.core.qp import make_solver

    joints, p = 3, 300
    sys = arm_like(joints, p, dt=0.005, seed=7)
    S = SparseLTVModel(sys, p)
    L = lift_ltv(sys, p)
    t = np.arange(1, p + 1) * sys.dt
    ystar = (np.sin(np.pi * t / t[-1])[:, None] ** 2 * np.array([1.0, -0.7, 0.5])).reshape(-1)
    _, z0 = S.predict(ystar)
    u_max = 0.8 * np.max(np.abs(z0.reshape(p, joints)), axis=0)
    lim = Limits.symmetric(u_max, step_bound=0.5)
    kw = dict(s=1e-4, deletion=Deletion.per_channel(unstable_zero_channels(sys), p), limits=lim)
    law = SparseMIMOQuadraticILC(S, **kw)
    r = law.project_feasible(lim, ystar).r
    y, z = S.predict(r)
    e = ystar - y
    res = law.update(e, z)
    assert res.ok, res.message
    assert law.solver.ipm_uses >= 1 and law.solver.fallback_uses == 0
    assert law.kkt(e, z, res.qp.x, res.qp.y).relative <= 1e-14
    assert int(np.count_nonzero(res.active)) > 50                          # the rows mean something
    _, zn = S.predict(r + res.step)
    assert np.all(np.abs(zn.reshape(p, joints)) <= u_max * (1 + 1e-9))
    dense = QuadraticCostILC(L, solver="daqp", warn_sampled_zero=False, **kw)
    ref = dense.update(e, z)
    assert ref.ok, ref.message
    assert rel_err(res.step, ref.step) < 1e-7
    # Clarabel on the same sparse QP, tight tolerances (its own answer, not refined: its stationarity
    # error, ~1e-11, times the QP's conditioning at s = 1e-4 leaves ~2e-5 of the step)
    cl = make_solver("clarabel", refine=False, residual_tol=1e-9, tol_gap_abs=1e-12, tol_gap_rel=1e-12,
                     tol_feas=1e-12, max_iter=400)
    l, u = law.bounds(z)
    cl.setup(law.H, law.A, l, u)
    out = cl.solve(law.linear_term(e), l, u)
    assert out.x is not None
    assert rel_err(law.S_r @ out.x, res.step) < 1e-4
