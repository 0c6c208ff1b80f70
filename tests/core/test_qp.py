"""QP layer: OSQP backend vs DAQP (dense active set) and the KKT conditions; status handling."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.linalg import toeplitz

from ilc_qp_ros.core.qp import (
    KKTResidual,
    OSQPSolver,
    QPResult,
    QPSetupError,
    QPSolver,
    kkt_residual,
    make_solver,
)

daqp = pytest.importorskip("daqp")


def ilc_like_qp(rng: np.random.Generator, p: int = 40, s: float = 1e-3):
    """H = sI + P_D'P_D with a lower-triangular Toeplitz P (decaying Markov parameters), A = [Pz; I]."""
    h = 0.3 * 0.9 ** np.arange(p) * (1 + 0.2 * rng.standard_normal(p))
    P = np.tril(toeplitz(h))
    PD = P[1::2]
    hz = 5.0 * 0.7 ** np.arange(p) * np.cos(0.3 * np.arange(p))
    Pz = np.tril(toeplitz(hz))
    H = s * np.eye(p) + PD.T @ PD
    A = np.vstack([Pz, np.eye(p)])
    e = rng.standard_normal(p // 2)
    g = -PD.T @ e
    z = rng.uniform(-0.5, 0.5, p)
    l = np.concatenate([-1.0 - z, -np.full(p, 2.0)])
    u = np.concatenate([1.0 - z, np.full(p, 2.0)])
    return H, g, A, l, u


def daqp_solve(H, g, A, l, u):
    x, _fval, flag, info = daqp.solve(np.asarray(H, float), np.asarray(g, float), np.asarray(A, float),
                                      np.asarray(u, float), np.asarray(l, float))
    assert flag == 1, f"daqp exitflag {flag}"
    return np.asarray(x), np.asarray(info["lam"])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_osqp_matches_daqp_and_kkt(seed):
    rng = np.random.default_rng(seed)
    H, g, A, l, u = ilc_like_qp(rng)
    solver = OSQPSolver()
    solver.setup(H, A, l, u)
    res = solver.solve(g, l, u)
    assert res.ok, res.message
    assert res.status == "solved"
    x_ref, y_ref = daqp_solve(H, g, A, l, u)
    # some constraints must be active, or the test would not exercise them
    Ax = A @ x_ref
    assert np.sum(np.isclose(Ax, u, atol=1e-9) | np.isclose(Ax, l, atol=1e-9)) >= 3
    assert np.max(np.abs(res.x - x_ref)) <= 1e-7 * max(1.0, np.max(np.abs(x_ref)))
    k = kkt_residual(H, g, A, l, u, res.x, res.y)
    assert k.stationarity <= 1e-8 * k.scale
    assert k.primal <= 1e-9
    assert k.complementarity <= 1e-8
    assert k.dual_sign == 0.0
    assert res.primal_residual <= 1e-9 and res.dual_residual <= 1e-8 * k.scale


def test_warm_started_resolve_with_new_bounds():
    rng = np.random.default_rng(5)
    H, g, A, l, u = ilc_like_qp(rng)
    solver = OSQPSolver()
    solver.setup(H, A, l, u)
    first = solver.solve(g, l, u)
    assert first.ok
    for trial in range(3):
        g2 = g * (0.5 ** (trial + 1))
        l2, u2 = l * 0.9, u * 0.9
        res = solver.solve(g2, l2, u2)
        assert res.ok, res.message
        x_ref, _ = daqp_solve(H, g2, A, l2, u2)
        assert np.max(np.abs(res.x - x_ref)) <= 1e-7 * max(1.0, np.max(np.abs(x_ref)))


def test_infeasible_is_reported_not_raised_and_next_solve_recovers():
    H = np.eye(2)
    A = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    solver = OSQPSolver()
    solver.setup(H, A, np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0]))
    bad = solver.solve(np.array([1.0, 1.0]), np.array([1.0, -np.inf, 0.0]), np.array([2.0, 0.0, 2.0]))
    assert not bad.ok and bad.x is None and bad.y is None
    assert bad.status == "primal infeasible"
    good = solver.solve(np.array([1.0, 1.0]), np.array([-1.0, -np.inf, 0.0]), np.array([2.0, 0.0, 2.0]))
    assert good.ok
    np.testing.assert_allclose(good.x, [-1.0, 0.0], atol=1e-9)


def test_l_greater_than_u_is_an_invalid_bounds_result():
    solver = OSQPSolver()
    solver.setup(np.eye(1), np.eye(1), np.array([-1.0]), np.array([1.0]))
    res = solver.solve(np.zeros(1), np.array([2.0]), np.array([1.0]))
    assert not res.ok and res.status == "invalid bounds" and res.x is None


def test_iteration_limit_is_not_ok():
    rng = np.random.default_rng(3)
    H, g, A, l, u = ilc_like_qp(rng)
    solver = OSQPSolver(max_iter=5, polishing=False)
    solver.setup(H, A, l, u)
    res = solver.solve(g)
    assert not res.ok and res.x is None
    assert res.status == "maximum iterations reached"


def test_kkt_residual_detects_wrong_answers():
    H = np.eye(2)
    g = np.array([-3.0, 0.0])
    A = np.array([[1.0, 0.0]])
    l, u = np.array([-np.inf]), np.array([1.0])
    # the optimum is x = (1, 0) with y = 2 on the upper bound
    good = kkt_residual(H, g, A, l, u, np.array([1.0, 0.0]), np.array([2.0]))
    assert good.max == pytest.approx(0.0, abs=1e-15)
    wrong_sign = kkt_residual(H, g, A, l, u, np.array([1.0, 0.0]), np.array([-2.0]))
    assert wrong_sign.dual_sign == pytest.approx(2.0)
    infeasible = kkt_residual(H, g, A, l, u, np.array([1.5, 0.0]), np.array([1.5]))
    assert infeasible.primal == pytest.approx(0.5)
    not_compl = kkt_residual(H, g, A, l, u, np.array([0.5, 0.0]), np.array([2.5]))
    assert not_compl.complementarity == pytest.approx(1.25)
    assert not_compl.stationarity == pytest.approx(0.0)
    assert isinstance(good, KKTResidual)


def test_bad_setup_data_raise_specific_errors():
    s = OSQPSolver()
    with pytest.raises(QPSetupError, match="before setup"):
        s.solve(np.zeros(2))
    with pytest.raises(QPSetupError, match="symmetric"):
        s.setup(np.array([[1.0, 1.0], [0.0, 1.0]]), np.eye(2), -np.ones(2), np.ones(2))
    with pytest.raises(QPSetupError, match="columns"):
        s.setup(np.eye(2), np.eye(3), -np.ones(3), np.ones(3))
    with pytest.raises(QPSetupError, match="shape"):
        s.setup(np.eye(2), np.eye(2), -np.ones(3), np.ones(2))
    with pytest.raises(QPSetupError, match="unknown settings"):
        OSQPSolver(eps_absolute=1.0)
    with pytest.raises(QPSetupError, match="unknown solver"):
        make_solver("gurobi")


def test_make_solver_and_protocol():
    s = make_solver("osqp")
    assert isinstance(s, OSQPSolver) and isinstance(s, QPSolver)
    assert make_solver(s) is s
    s.setup(sp.identity(3, format="csc"), sp.identity(3, format="csc"), -np.ones(3), np.ones(3))
    res = s.solve(np.array([-2.0, 0.5, 0.0]))
    assert isinstance(res, QPResult) and res.ok
    np.testing.assert_allclose(res.x, [1.0, -0.5, 0.0], atol=1e-10)


def test_acceptance_is_relative_to_each_rows_terms_not_to_the_norm():
    """H = diag(1, 1e-10): x = (1, 1e-6) has norm-wise relative stationarity 1e-16 but is 1e-6
    away from the optimum (1, 0); row 2's residual is 1e-6 of its own terms, and is refused."""
    H = np.diag([1.0, 1e-10])
    g = np.array([-1.0, 0.0])
    A = np.eye(2)
    l, u = np.full(2, -10.0), np.full(2, 10.0)
    exact = kkt_residual(H, g, A, l, u, np.array([1.0, 0.0]), np.zeros(2))
    off = kkt_residual(H, g, A, l, u, np.array([1.0, 1e-6]), np.zeros(2))
    assert exact.inaccuracy() == "" and exact.relative == 0.0
    assert off.stationarity / off.scale <= 1e-15              # a norm-wise test would accept it
    assert off.rel_stationarity == pytest.approx(1e-6, rel=1e-9)
    assert "stationarity" in off.inaccuracy()
    # primal feasibility is never loosened with the tolerance
    outside = kkt_residual(H, g, A, l, np.array([10.0, -1e-9]), np.array([1.0, 0.0]), np.zeros(2))
    assert "primal" in outside.inaccuracy(rtol=1e-3)


def test_residuals_are_computed_once_from_the_result():
    solver = OSQPSolver()
    H, A = np.eye(2), np.eye(2)
    solver.setup(H, A, -np.ones(2), np.ones(2))
    res = solver.solve(np.array([-3.0, 0.5]))
    k = res.residuals()
    assert res.ok and k is res.residuals()                    # cached
    np.testing.assert_allclose(res.x, [1.0, -0.5], atol=1e-12)
    assert k == kkt_residual(H, np.array([-3.0, 0.5]), A, -np.ones(2), np.ones(2), res.x, res.y)
    assert res.primal_residual == k.primal and res.dual_residual == k.stationarity


def test_one_registry_one_infeasibility_rule():
    from ilc_qp_ros.core.qp import INFEASIBLE_STATUSES, INVALID_BOUNDS, SOLVERS, register_solver, solver_names
    from ilc_qp_ros.settings import SOLVERS as SETTINGS_SOLVERS
    from ilc_qp_ros.settings import IlcSettings

    assert SETTINGS_SOLVERS == solver_names() and solver_names()[0] == "auto"
    assert set(solver_names()) == {"auto", "clarabel", "daqp", "osqp", "pdas"} == set(SOLVERS)
    assert IlcSettings().solver == "auto"
    for name in solver_names():
        assert make_solver(name).name == name
    with pytest.raises(QPSetupError, match="already registered"):
        register_solver("daqp", OSQPSolver)
    assert QPResult(None, None, INVALID_BOUNDS, False).infeasible
    assert QPResult(None, None, "primal infeasible", False).infeasible
    assert not QPResult(None, None, "dual infeasible", False).infeasible   # unbounded, not infeasible
    assert not QPResult(None, None, "maximum iterations reached", False).infeasible
    assert INVALID_BOUNDS in INFEASIBLE_STATUSES
