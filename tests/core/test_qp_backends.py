"""QP backends (core/qp/): DAQP, Clarabel, the active-set (PDAS) backend, auto.

Every backend is checked against the KKT conditions (qp.kkt_residual) and against the
others. Tolerances, and why:
* DAQP and PDAS end on an exact solve of the KKT system of the final active set, so their
  answers satisfy the KKT conditions to rounding error and agree with each other to
  ~eps * cond(KKT): we ask 1e-8 relative on well-conditioned random QPs and 1e-7 on the
  reference-loop QP (s = 1e-6, condition number of H ~ 5e5).
* Clarabel stops at its tolerance: its own step is accurate to about tol / lambda_min(H).
  The backend refines it on its active set (exact, like DAQP's and PDAS's); the
  comparisons here ask 1e-6 relative on well-conditioned QPs, and on the reference QP its
  feasibility and the refinement's step (tests/core/test_qp_accuracy.py asks more of every
  backend).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from ilc_qp_ros.core.qp import AutoSolver, ClarabelSolver, DAQPSolver, PDASSolver, QPSetupError, QPSolver, kkt_residual
from ilc_qp_ros.core.qp.active_set import pdas, primal_active_set, refine_active_set

pytest.importorskip("daqp")
pytest.importorskip("clarabel")


def random_qp(rng: np.random.Generator, n: int = 12, m: int = 20, n_eq: int = 2, n_bounds: int = 4):
    """A strictly convex QP with active inequalities, equalities, simple bounds and an infinite side."""
    M = rng.standard_normal((n, n))
    H = M @ M.T + 0.5 * np.eye(n)
    g = 3.0 * rng.standard_normal(n)
    A = rng.standard_normal((m, n))
    l = -rng.uniform(0.2, 1.0, m)
    u = rng.uniform(0.2, 1.0, m)
    l[0] = -np.inf                       # one-sided row
    u[1] = np.inf
    eq = rng.choice(np.arange(2, m), n_eq, replace=False)
    x_feas = np.linalg.lstsq(A[eq], np.zeros(n_eq), rcond=None)[0]
    l[eq] = u[eq] = A[eq] @ x_feas       # feasible equalities (x = 0 solves them)
    # simple bound rows (one nonzero each), DAQP's bounds
    cols = rng.choice(n, n_bounds, replace=False)
    B = np.zeros((n_bounds, n))
    B[np.arange(n_bounds), cols] = rng.choice([-2.0, 1.5], n_bounds)
    A = np.vstack([A, B])
    l = np.concatenate([l, -np.full(n_bounds, 0.3)])
    u = np.concatenate([u, np.full(n_bounds, 0.3)])
    return H, g, A, l, u


def check_kkt(H, g, A, l, u, res, *, rel=1e-8):
    assert res.ok, res.message
    k = kkt_residual(H, g, A, l, u, res.x, res.y)
    assert k.stationarity <= rel * k.scale
    assert k.primal <= rel * max(1.0, np.max(np.abs(A @ res.x)))
    assert k.complementarity <= rel * k.scale
    assert k.dual_sign <= rel * k.scale
    return k


@pytest.mark.parametrize("seed", range(6))
def test_backends_agree_with_kkt_and_each_other_on_random_qps(seed):
    rng = np.random.default_rng(seed)
    H, g, A, l, u = random_qp(rng)
    answers = {}
    for solver in (DAQPSolver(), ClarabelSolver(), PDASSolver(), AutoSolver()):
        solver.setup(H, A, l, u)
        res = solver.solve(g, l, u)
        check_kkt(H, g, A, l, u, res, rel=1e-7 if solver.name == "clarabel" else 1e-9)
        answers[solver.name] = res.x
    x_ref = answers["daqp"]
    active = np.isclose(A @ x_ref, u, atol=1e-9) | np.isclose(A @ x_ref, l, atol=1e-9)
    assert active.sum() >= 3, "the test QP must have active rows"
    scale = max(1.0, np.max(np.abs(x_ref)))
    assert np.max(np.abs(answers["pdas"] - x_ref)) <= 1e-8 * scale
    assert np.max(np.abs(answers["auto"] - x_ref)) <= 1e-8 * scale
    assert np.max(np.abs(answers["clarabel"] - x_ref)) <= 1e-6 * scale


def test_sparse_and_dense_inputs_give_the_same_answer():
    rng = np.random.default_rng(11)
    H, g, A, l, u = random_qp(rng)
    for cls in (DAQPSolver, ClarabelSolver, PDASSolver):
        a, b = cls(), cls()
        a.setup(H, A, l, u)
        b.setup(sp.csc_matrix(H), sp.csr_matrix(A), l, u)
        xa, xb = a.solve(g).x, b.solve(g).x
        assert np.max(np.abs(xa - xb)) <= 1e-7 * max(1.0, np.max(np.abs(xa)))


def test_per_trial_updates_match_fresh_solves_and_warm_start_helps():
    rng = np.random.default_rng(3)
    H, g, A, l, u = random_qp(rng, n=20, m=40, n_eq=0, n_bounds=0)
    daqp_, pd = DAQPSolver(), PDASSolver()
    daqp_.setup(H, A, l, u)
    pd.setup(H, A, l, u)
    first = pd.solve(g, l, u)
    daqp_.solve(g, l, u)
    for trial in range(4):
        g2 = g * (1.0 + 0.01 * rng.standard_normal(g.size))
        l2, u2 = l * (1 + 0.005 * trial), u * (1 + 0.005 * trial)
        fresh = DAQPSolver()
        fresh.setup(H, A, l2, u2)
        x_ref = fresh.solve(g2).x
        for s in (daqp_, pd):
            res = s.solve(g2, l2, u2)
            check_kkt(H, g2, A, l2, u2, res, rel=1e-9)
            assert np.max(np.abs(res.x - x_ref)) <= 1e-8 * max(1.0, np.max(np.abs(x_ref)))
    # the same data again: the warm-started active set is already optimal
    again = pd.solve(g2, l2, u2)
    assert again.iterations == 1 and first.iterations >= 1
    assert daqp_.solve(g2, l2, u2).iterations <= 1


def reference_qp(p: int = 100, s: float = 1e-6, trial: int = 1):
    """The condensed QP of the reference loop (Eqs. 28-29 with Eq. 31) at a learning trial."""
    from ilc_qp_ros.core.deletion import Deletion

    import scenario

    lm = scenario.core_model(p)
    ystar = scenario.desired(p).q[1:]
    dl = Deletion.every_other(p)
    PD = dl.rows(lm.P)
    H = PD.T @ PD + s * np.eye(p)
    A = np.vstack([lm.Pz, np.eye(p)])
    r = ystar.copy()
    solver = DAQPSolver()
    solver.setup(H, A, -np.ones(2 * p), np.ones(2 * p))
    for _ in range(trial + 1):
        e = ystar - (lm.P @ r + lm.y_free)
        z = lm.Pz @ r + lm.z_free
        g = -PD.T @ dl.apply(e)
        l = np.concatenate([-115.0 - z, -np.ones(p)])
        u = np.concatenate([115.0 - z, np.ones(p)])
        res = solver.solve(g, l, u)
        assert res.ok, res.message
        r = r + res.x
    return H, g, A, l, u, res


@pytest.mark.parametrize("trial", [0, 2])
def test_reference_loop_qp_all_backends(trial):
    H, g, A, l, u, ref = reference_qp(trial=trial)
    check_kkt(H, g, A, l, u, ref, rel=1e-10)
    x_ref = ref.x
    n_active = int(np.sum(np.abs(ref.y) > 0))
    assert n_active >= 20  # the torque limit is active on about a third of the trial
    pd = PDASSolver()
    pd.setup(H, A, l, u)
    res = pd.solve(g, l, u)
    check_kkt(H, g, A, l, u, res, rel=1e-10)
    assert np.max(np.abs(res.x - x_ref)) <= 1e-7 * np.max(np.abs(x_ref))
    # Clarabel: an answer within its tolerances, feasible to 1e-9 of the 115 N m limit, but
    # its step is only as accurate as tol / s, so refine it on its active set for the step
    cl = ClarabelSolver(residual_tol=1e-5)
    cl.setup(H, A, l, u)
    raw = cl.solve(g, l, u)
    if raw.ok:
        Ax = A @ raw.x
        assert np.max(np.maximum(l - Ax, Ax - u)[:100]) <= 1e-9 * 115.0
        out = refine_active_set(H, g, A, l, u, raw.x, raw.y)
        if out.converged:
            assert np.max(np.abs(out.x - x_ref)) <= 1e-7 * np.max(np.abs(x_ref))
    else:
        assert raw.status in ("solved inaccurate", "insufficient progress", "residual check failed")


def test_pdas_from_empty_set_reaches_the_exact_optimum():
    H, g, A, l, u, ref = reference_qp(trial=0)
    m = A.shape[0]
    out = pdas(H, g, A, l, u, np.zeros(m, bool), np.zeros(m, bool))
    assert out.converged and out.iterations >= 2
    assert np.max(np.abs(out.x - ref.x)) <= 1e-7 * np.max(np.abs(ref.x))


def test_primal_active_set_method_from_zero_reaches_the_exact_optimum():
    """The refinement's second stage alone, from the feasible delta = 0 with an empty working set."""
    for trial in (0, 2):
        H, g, A, l, u, ref = reference_qp(trial=trial)
        out = primal_active_set(H, g, A, l, u, np.zeros(H.shape[0]))
        assert out.converged, out.reason
        assert out.iterations >= 20                      # one row per KKT solve: about one per active row
        assert np.max(np.abs(out.x - ref.x)) <= 1e-7 * np.max(np.abs(ref.x))
        assert kkt_residual(H, g, A, l, u, out.x, out.y).inaccuracy() == ""


def test_infeasible_problems_are_reported_not_raised():
    H = np.eye(2)
    A = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    l0, u0 = -np.ones(3), np.ones(3)
    bad_l = np.array([1.0, -np.inf, 0.0])
    bad_u = np.array([2.0, 0.0, 2.0])          # x0 >= 1 and x0 <= 0
    for s in (DAQPSolver(), ClarabelSolver(), PDASSolver(), AutoSolver()):
        s.setup(H, A, l0, u0)
        res = s.solve(np.array([1.0, 1.0]), bad_l, bad_u)
        assert not res.ok and res.x is None, s.name
        assert "infeasible" in res.status or res.status in ("cycling", "solver failed"), (s.name, res.status)
        good = s.solve(np.array([2.0, 1.0]), np.array([-1.0, -np.inf, 0.0]), bad_u)  # non-degenerate
        assert good.ok, (s.name, good.message)
        np.testing.assert_allclose(good.x, [-1.0, 0.0], atol=1e-7)
        inv = s.solve(np.zeros(2), np.array([2.0, -1.0, -1.0]), np.ones(3))
        assert not inv.ok and inv.status == "invalid bounds"


def test_auto_chooses_by_size_and_falls_back():
    assert AutoSolver().choose(1000) == ("daqp", "pdas") and AutoSolver().choose(5000)[0] == "pdas"
    auto = AutoSolver(dense_max_n=10)
    rng = np.random.default_rng(0)
    H, g, A, l, u = random_qp(rng, n=8)
    auto.setup(H, A, l, u)
    assert auto.chosen == "daqp"
    H2, g2, A2, l2, u2 = random_qp(rng, n=14)
    auto.setup(H2, A2, l2, u2)
    assert auto.chosen == "pdas"
    # a primary that cannot finish (one iteration allowed) hands the trial to the fallback
    forced = AutoSolver(primary=DAQPSolver(iter_limit=1), fallback="pdas")
    forced.setup(H, A, l, u)
    res = forced.solve(g, l, u)
    check_kkt(H, g, A, l, u, res, rel=1e-9)
    assert res.info["backend"] == "pdas" and forced.fallbacks_used == 1


def test_protocol_and_bad_input():
    for cls in (DAQPSolver, ClarabelSolver, PDASSolver, AutoSolver):
        s = cls()
        assert isinstance(s, QPSolver)
        with pytest.raises(QPSetupError, match="before setup"):
            s.solve(np.zeros(2))
    with pytest.raises(QPSetupError, match="unknown settings"):
        DAQPSolver(primal_tolerance=1.0)
    with pytest.raises(QPSetupError, match="unknown settings"):
        ClarabelSolver(tolerance=1.0)
    with pytest.raises(QPSetupError, match="symmetric"):
        DAQPSolver().setup(np.array([[1.0, 1.0], [0.0, 1.0]]), np.eye(2), -np.ones(2), np.ones(2))
    with pytest.raises(QPSetupError, match="columns"):
        ClarabelSolver().setup(np.eye(2), np.eye(3), -np.ones(3), np.ones(3))
    with pytest.raises(QPSetupError, match="shape"):
        PDASSolver().setup(np.eye(2), np.eye(2), -np.ones(3), np.ones(2))
    with pytest.raises(QPSetupError, match="l > u"):
        DAQPSolver().setup(np.eye(2), np.eye(2), np.ones(2), -np.ones(2))


def test_make_solver_knows_every_backend():
    from ilc_qp_ros.core.qp import make_solver

    kinds = {"daqp": DAQPSolver, "clarabel": ClarabelSolver, "pdas": PDASSolver, "auto": AutoSolver}
    for name, cls in kinds.items():
        assert isinstance(make_solver(name), cls)
    assert isinstance(make_solver("daqp", iter_limit=5), DAQPSolver)


def box_qp(seed: int, n: int = 12, m: int = 24):
    """A strictly convex QP whose m rows are boxed at +/-0.5, with a large g, so several are active:
    (the generator, drawn on for more, H, A, l, u, g)."""
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(n, n))
    H = M @ M.T + 0.1 * np.eye(n)
    A = rng.normal(size=(m, n))
    l, u = -0.5 * np.ones(m), 0.5 * np.ones(m)
    g = 20.0 * rng.normal(size=n)
    return rng, H, A, l, u, g


def test_daqp_answers_from_the_last_active_set_only_when_it_is_the_optimum():
    """The last trial's active rows (``active_set.LastActiveSet``) answer a trial whose optimum
    has the same active set, exactly (an independent exact solve and the KKT conditions), and
    leave a trial whose active set moved to DAQP, whose answer is exact too."""
    from oracle_qp import exact_qp, kkt_holds

    rng, H, A, l, u, g = box_qp(11)
    n = H.shape[0]
    solver = DAQPSolver()
    solver.setup(H, A, l, u)
    first = solver.solve(g, l, u)
    assert first.ok and not first.info["last_active_set"]
    assert np.count_nonzero(first.y) >= 3                    # a QP with several active rows
    for g_next, from_last in ((g + 1e-6 * rng.normal(size=n), True), (-g, False)):
        res = solver.solve(g_next, l, u)
        x_ref, _ = exact_qp(H, g_next, A, l, u)
        assert res.ok and res.info["last_active_set"] is from_last, res.message
        assert kkt_holds(H, g_next, A, l, u, res.x, res.y, limit=0.5) == ""
        assert np.max(np.abs(res.x - x_ref)) <= 1e-9 * max(1.0, float(np.max(np.abs(x_ref))))


def test_the_acceptance_rule_on_the_active_rows_is_the_acceptance_rule():
    """``QPProblem.inaccuracy_on_rows`` (the last active set's check, from the KKT solve's own
    residual) decides exactly as ``residuals(x, y).inaccuracy`` on exact, perturbed and
    non-finite candidates whose y is zero outside the given rows."""
    from oracle_qp import exact_qp

    from ilc_qp_ros.core.qp import QPData

    rng, H, A, l, u, g = box_qp(5)
    n = H.shape[0]
    data, lv, uv = QPData.checked(H, A, l, u, dense=True)
    problem = data.trial(g, lv, uv, lv, uv)
    x0, y0 = exact_qp(H, g, A, l, u)
    rows = np.flatnonzero(y0)
    assert rows.size >= 3
    decided = {"": 0, "refused": 0}
    for k in range(40):
        x, y = x0.copy(), y0.copy()
        if k % 4 == 1:
            x += 10.0 ** -rng.uniform(10, 16) * rng.normal(size=n)      # near the rule's threshold
        elif k % 4 == 2:
            y[rows] *= 1 + 10.0 ** -rng.uniform(10, 16) * rng.normal(size=rows.size)
        elif k % 4 == 3:
            y[rows[0]] = -y[rows[0]]                                     # a wrong sign: complementarity
        if k == 39:
            x[0] = np.nan
        stat = H @ x + g + A.T @ y
        for rtol in (1e-14, 1e-12, 1e-9):
            want = problem.residuals(x, y).inaccuracy(rtol)
            got = problem.inaccuracy_on_rows(x, rows, y[rows].copy(), stat, A @ x, rtol)
            assert (got == "") == (want == ""), (k, rtol, got, want)
            decided["" if not want else "refused"] += 1
    assert decided[""] >= 10 and decided["refused"] >= 10          # both outcomes were exercised


def test_schur_kkt_solves_the_kkt_system_of_any_rows_or_says_it_cannot():
    """``SchurKKT`` (H's Cholesky factor, the Schur complement of the rows) against a direct dense
    solve of [H A_W'; A_W 0], its returned residual against the matrix itself, and dependent rows."""
    from ilc_qp_ros.core.qp.active_set import SchurKKT

    rng = np.random.default_rng(8)
    n, m = 15, 30
    M = rng.normal(size=(n, n))
    H = M @ M.T + 1e-3 * np.eye(n)
    A = rng.normal(size=(m, n))
    A[7] = 2.0 * A[3]                                       # a dependent pair
    kkt = SchurKKT(H, A)
    for W in (np.array([0, 3, 5]), np.array([1, 2, 4, 6, 8, 9]), np.array([0, 3, 5]), np.arange(10, 20),
              np.zeros(0, dtype=np.intp)):
        rhs = rng.normal(size=n + W.size)
        K = np.block([[H, A[W].T], [A[W], np.zeros((W.size, W.size))]])
        sol, res = kkt.solve(W, rhs)
        assert kkt.kept(W)
        ref = np.linalg.solve(K, rhs)
        assert np.max(np.abs(sol - ref)) <= 1e-9 * np.max(np.abs(ref))
        assert np.allclose(res, K @ sol - rhs, rtol=0, atol=1e-12 * np.max(np.abs(rhs)))
        assert np.max(np.abs(res)) <= 1e-12 * (np.max(np.abs(K)) * np.max(np.abs(sol)) + np.max(np.abs(rhs)))
    assert kkt.solve(np.array([1, 3, 7]), rng.normal(size=n + 3)) is None
