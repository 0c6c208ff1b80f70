"""The sparse formulation (core/sparse.py, laws.SparseQuadraticCostILC) against the condensed law.

Same answer: on the reference loop the sparse step (exact active-set backend, PDAS) equals
QuadraticCostILC's step (DAQP on the condensed QP) to 1e-7 relative at p = 100 and
p = 400, trial after trial. Why that tolerance: both backends end on an exact solve of the
KKT system of the same active set, so they differ only by rounding amplified by the
conditioning (H = sI + P_D'P_D with s = 1e-6 has condition ~5e5; the KKT systems ~1e8):
measured ~1e-11, so 1e-7 leaves room for other BLAS builds without hiding a wrong active
set (one wrong active row moves the step by >1e-3 here).
"""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
import scipy.sparse as sp

from ilc_qp_ros.core.laws import LawInputError, Limits, QuadraticCostILC, SparseQuadraticCostILC
from ilc_qp_ros.core.lifting import lift
from ilc_qp_ros.core.models import ClosedLoop, StateSpace, reference_loop
from ilc_qp_ros.core.qp import DAQPSolver
from ilc_qp_ros.core.sparse import SparseFormulationError, SparseTrialModel

import scenario

pytest.importorskip("daqp")


def chained_rotation(p: int) -> np.ndarray:
    """y*(1..p): the Section VII optimal rotation (1 s, 100 samples) forward, back, forward, ..."""
    q = scenario.desired(100).q
    return np.concatenate([q[1:] if j % 2 == 0 else q[-1] - q[1:] for j in range(p // 100)])


def random_loop(seed: int, n: int = 3, m: int = 2, ny: int = 2, nz: int = 2) -> ClosedLoop:
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((n, n))
    A *= 0.9 / max(abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((n, m))
    C = rng.standard_normal((ny + nz, n))
    D = np.zeros((ny + nz, m))
    D[ny] = rng.standard_normal(m)  # first z channel has feedthrough: offset 0
    return ClosedLoop(StateSpace(A, B, C, D, 0.01), ny, nz, tuple(f"z{i}" for i in range(nz)))


@pytest.mark.parametrize("loop", [
    reference_loop(),
    reference_loop(constrain_command=True),                           # z offsets 1 and 0
    reference_loop({"controller": "pd", "Kp": 800.0, "Kd": 30.0}),    # reset depends on r(0)
    random_loop(0),
    random_loop(1, n=4, m=1, ny=1, nz=2),
])
def test_model_maps_equal_the_lifted_matrices(loop):
    p = 37
    lm = lift(loop, p)
    sm = SparseTrialModel(loop, p)
    rng = np.random.default_rng(1)
    dr = rng.standard_normal(p * sm.m)
    dy, dz = sm.response(dr)
    scale = 1.0 + np.max(np.abs(lm.P)) + np.max(np.abs(lm.Pz))
    assert np.max(np.abs(dy - lm.P @ dr)) <= 1e-11 * scale * np.max(np.abs(dr))
    assert np.max(np.abs(dz - lm.Pz @ dr)) <= 1e-11 * scale * np.max(np.abs(dr))
    wy = rng.standard_normal(p * sm.ny)
    wz = rng.standard_normal(p * sm.nz)
    assert np.max(np.abs(sm.adjoint(wy, wz) - (lm.P.T @ wy + lm.Pz.T @ wz))) <= 1e-10 * scale
    yf, zf = sm.free_response(lm.x0)
    np.testing.assert_allclose(yf, lm.y_free, atol=1e-12)
    np.testing.assert_allclose(zf, lm.z_free, atol=1e-12)
    assert (sm.y_offset, sm.z_offsets) == (lm.y_offset, lm.z_offsets)


def run_both(p: int, trials: int, *, s: float = 1e-6, limits: Limits | None = None, solver: str = "pdas"):
    cl = reference_loop()
    lm = lift(cl, p)
    lim = limits or Limits.symmetric(115.0, step_bound=1.0)
    law = QuadraticCostILC(lm, s=s, deletion="every_other", limits=lim, dt=0.01, solver=DAQPSolver())
    sq = SparseQuadraticCostILC(cl, p, s=s, deletion="every_other", limits=lim, dt=0.01, solver=solver)
    ystar = chained_rotation(p)
    r = ystar.copy()
    out = []
    for _ in range(trials):
        e = ystar - (lm.P @ r + lm.y_free)
        z = lm.Pz @ r + lm.z_free
        rc = law.update(e, z)
        rs = sq.update(e, z)
        assert rc.ok, rc.message
        assert rs.ok, rs.message
        out.append((rc, rs, e, z))
        r = r + rc.step
    return law, sq, out


@pytest.mark.parametrize("p", [100, 400])
def test_sparse_step_equals_condensed_step(p):
    law, sq, out = run_both(p, trials=5)
    for rc, rs, e, z in out:
        assert np.max(np.abs(rs.step - rc.step)) <= 1e-7 * np.max(np.abs(rc.step))
        np.testing.assert_allclose(rs.z_predicted, rc.z_predicted, rtol=0, atol=1e-7 * 115.0)
        assert rs.max_violation <= 1e-9
        # the same multipliers make the condensed KKT conditions hold (matrix-free check)
        stat, scale = sq.condensed_stationarity(e, rs.step, rs.qp.y[sq.n_eq:])
        assert stat <= 1e-9 * scale
        k = sq.kkt(e, z, rs.qp.x, rs.qp.y)
        assert k.stationarity <= 1e-9 * k.scale and k.primal <= 1e-9 * 115.0
    # the limit is active over about a third of each rotation in the later trials
    assert out[-1][1].qp.info["active"] >= 0.25 * p


def test_rate_limits_and_offsets_match_the_condensed_law():
    """Torque, rate and step bounds all active at once: the hardest case for the active-set
    iteration. On the cold first trial it may not converge (it cycles among dependent active
    rows); the backend then returns Clarabel's answer, feasible to 1e-9 but only
    tolerance-accurate (documented in PDASSolver). Later trials are warm and exact."""
    p = 100
    lim = Limits(lower=-115.0, upper=115.0, rate_lower=-2500.0, rate_upper=2500.0, step_bound=0.5)
    law, sq, out = run_both(p, trials=3, s=1e-4, limits=lim)
    assert "rate" in sq.blocks
    unrefined = 0
    for rc, rs, _e, _z in out:
        assert rs.max_violation <= 1e-9
        if rs.qp.info.get("refined"):
            assert np.max(np.abs(rs.step - rc.step)) <= 1e-7 * np.max(np.abs(rc.step))
        else:
            unrefined += 1
            assert np.max(np.abs(rs.step - rc.step)) <= 0.1 * np.max(np.abs(rc.step))
    assert unrefined <= 1 and out[-1][1].qp.info["refined"]
    l, u = sq.bounds(out[-1][3])
    l2, u2 = law.constraints.bounds(out[-1][3])
    np.testing.assert_allclose(l[sq.n_eq:], l2)
    np.testing.assert_allclose(u[sq.n_eq:], u2)


def test_mimo_with_feedthrough_and_reset_matches_condensed():
    cl = random_loop(4)
    p = 30
    lm = lift(cl, p)
    lim = Limits(lower=[-0.8, -0.5], upper=[0.8, 0.5], step_bound=2.0)
    law = QuadraticCostILC(lm, s=1e-3, deletion="none", limits=lim, solver=DAQPSolver(), warn_sampled_zero=False)
    sq = SparseQuadraticCostILC(cl, p, s=1e-3, limits=lim)
    rng = np.random.default_rng(2)
    e = rng.standard_normal(p * 2)
    z = rng.uniform(-0.3, 0.3, p * 2)
    rc, rs = law.update(e, z), sq.update(e, z)
    assert rc.ok and rs.ok
    assert np.sum(rc.active) >= 3
    assert np.max(np.abs(rs.step - rc.step)) <= 1e-8 * np.max(np.abs(rc.step))


def test_clarabel_backend_on_the_sparse_problem_is_feasible_and_close():
    # Clarabel stops at its tolerance (1e-8): its step carries an absolute error of about
    # tol / s amplified by the near-degenerate active set (the trajectory rides the limit),
    # measured 1.1e-3 rad at s = 1e-3 whatever the step's size. Bounded here by 5e-3 of the
    # first step; every limit still holds to 1e-9 of 115 N m (checked on an independent
    # forward solve). The exact backend is PDAS (the default).
    law, sq, out = run_both(100, trials=2, s=1e-3, solver="clarabel")
    first = np.max(np.abs(out[0][0].step))
    for rc, rs, _, _ in out:
        assert rs.max_violation <= 1e-9
        assert np.max(np.abs(rs.step - rc.step)) <= 5e-3 * first


def test_set_up_builds_no_dense_p_by_p_array():
    p = 20_000
    cl = reference_loop()
    tracemalloc.start()
    sq = SparseQuadraticCostILC(cl, p, s=1e-6, deletion="every_other",
                               limits=Limits.symmetric(115.0, step_bound=1.0), solver="pdas")
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    dense_pp = 8 * p * p  # one dense p x p float64 array: 3.2 GB
    assert peak < 200e6 and peak < dense_pp / 10
    rows = sq.rows
    for M in (sq.H, sq.A, sq.A_ineq, sq.model.E_dyn, sq.model.S_y, sq.model.S_z, rows.S_y, rows.S_z, rows.S_r):
        assert sp.issparse(M)
        assert M.nnz <= 40 * p  # O(p) nonzeros
    # the filtered reference: one variable per sample, no equality rows
    assert rows.kind == "filtered" and rows.n_var == p
    assert sq.A.shape == (2 * p, p) and sq.n_eq == 0


def test_bad_input_raises_specific_errors():
    cl = reference_loop()
    with pytest.raises(SparseFormulationError, match="p must be"):
        SparseTrialModel(cl, 0)
    with pytest.raises(SparseFormulationError, match="ClosedLoop"):
        SparseTrialModel("loop", 10)
    # the law's input errors are the law interface's (LawInputError), as for the condensed law
    with pytest.raises(LawInputError, match="exactly one of s"):
        SparseQuadraticCostILC(cl, 10)
    with pytest.raises(LawInputError, match="dense matrix"):
        SparseQuadraticCostILC(cl, 10, s=1.0, Q=np.eye(10))
    sq = SparseQuadraticCostILC(cl, 10, s=1.0, limits=Limits.symmetric(115.0))
    with pytest.raises(LawInputError, match="z_measured"):
        sq.update(np.zeros(10))
    with pytest.raises(LawInputError, match="shape"):
        sq.update(np.zeros(9), np.zeros(10))
    with pytest.raises(LawInputError, match="non-finite"):
        sq.update(np.full(10, np.nan), np.zeros(10))
    with pytest.raises(LawInputError, match="Limits.lower"):
        SparseQuadraticCostILC(cl, 10, s=1.0, limits=Limits(lower=np.zeros(3), upper=np.ones(3)))


def test_infeasible_trial_returns_no_step():
    cl = reference_loop()
    p = 20
    sq = SparseQuadraticCostILC(cl, p, s=1e-3, limits=Limits.symmetric(115.0, step_bound=1e-4))
    z = np.full(p, 300.0)  # far above the limit, and the step bound forbids getting back
    res = sq.update(np.zeros(p), z)
    assert not res.ok and res.step is None and res.status in ("infeasible", "solver_failed")


def test_banded_kkt_solve_equals_a_sparse_lu_solve():
    import scipy.sparse.linalg as spla

    from ilc_qp_ros.core.qp import BandedKKT

    p = 300
    sq = SparseQuadraticCostILC(reference_loop(), p, s=1e-6, deletion="every_other",
                               limits=Limits.symmetric(115.0, step_bound=1.0), solver="pdas")
    H, A = sq.H.tocsc(), sq.A.tocsr()
    kkt = BandedKKT(H, A)
    assert kkt.usable  # the time structure gives a narrow band whatever p
    rng = np.random.default_rng(0)
    W = np.concatenate([np.arange(sq.n_eq), sq.n_eq + rng.choice(p, p // 3, replace=False)])
    rhs = rng.standard_normal(H.shape[0] + W.size)
    x = kkt.solve(W, rhs)
    K = sp.bmat([[H, A[W].T], [A[W], None]], format="csc")
    x_ref = spla.spsolve(K, rhs)
    assert np.max(np.abs(x - x_ref)) <= 1e-8 * np.max(np.abs(x_ref))
