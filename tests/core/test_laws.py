"""Learning laws, deletion and feasibility: closed forms, KKT, a second solver, the safety invariant.

The lifted models here are built independently of core/models and core/lifting: the
reference loop discretised with scipy and small random systems (``tests/scenario.py``),
lifted by a plain loop over Markov parameters (time-major: sample k's outputs in a block).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ilc_qp_ros.core.deletion import Deletion, SampledZeroWarning, check_sampled_zero
from ilc_qp_ros.core.laws import (
    ConstraintSet,
    ContractionMappingILC,
    LawInputError,
    Limits,
    PartialIsometryILC,
    QuadraticCostILC,
    UpdateStatus,
    project_feasible,
)
from ilc_qp_ros.core.qp import OSQPSolver, QPResult, kkt_residual

from scenario import Lifted, reference_model, safe_phi, small_model

daqp = pytest.importorskip("daqp")


# --------------------------------------------------------------------------- fixtures
def desired_reference_trajectory() -> tuple[np.ndarray, np.ndarray]:
    """(y*, r0) for the reference loop: a smooth rotation whose torque rides the limit."""
    import scenario

    tr = scenario.desired(100)
    return tr.y_desired(), tr.q[:-1].copy()


def z_within(z, lim: Limits, rtol=1e-9) -> bool:
    scale = np.maximum(np.abs(lim.lower), np.abs(lim.upper))
    return bool(np.all(z <= lim.upper + rtol * scale) and np.all(z >= lim.lower - rtol * scale))


def daqp_qp(H, g, A, l, u):
    x, _f, flag, info = daqp.solve(np.asarray(H, float), np.asarray(g, float), np.asarray(A, float),
                                   np.asarray(u, float), np.asarray(l, float))
    assert flag == 1, f"daqp exitflag {flag}"
    return np.asarray(x), np.asarray(info["lam"])


# --------------------------------------------------------------------------- deletion
def test_every_other_keeps_y2_y4_and_mimo_rows():
    d = Deletion.every_other(6, ny=1)
    assert d.kept_rows.tolist() == [1, 3, 5]          # y(2), y(4), y(6)
    assert d.n_kept == 3 and not d.is_identity
    d2 = Deletion.every_other(4, ny=2)
    # row k*ny + i: samples 2 and 4 (k = 1, 3), both outputs
    assert d2.kept_rows.tolist() == [2, 3, 6, 7]
    e = np.arange(8.0)
    np.testing.assert_array_equal(d2.apply(e), [2, 3, 6, 7])
    P = np.arange(8 * 4.0).reshape(8, 4)
    np.testing.assert_array_equal(d2.rows(P), P[[2, 3, 6, 7]])
    np.testing.assert_array_equal(np.nan_to_num(d2.expand(d2.apply(e)), nan=-1), [-1, -1, 2, 3, -1, -1, 6, 7])


def test_patterns_and_errors():
    d = Deletion.from_pattern(np.array([1, 0, 1]), p=3, ny=2)
    assert d.kept_rows.tolist() == [0, 1, 4, 5]
    d = Deletion.from_pattern(np.array([True, False, False, True]), p=2, ny=2)
    assert d.kept_rows.tolist() == [0, 3]
    assert Deletion.none(3).is_identity
    assert Deletion.every_other(4) == Deletion.from_pattern(np.array([0, 1, 0, 1]), 4)
    with pytest.raises(ValueError, match="shape"):
        Deletion.from_pattern(np.ones(5, bool), p=3, ny=1)
    with pytest.raises(ValueError, match="keeps no sample"):
        Deletion.from_pattern(np.zeros(3, bool), p=3)
    with pytest.raises(ValueError, match="expected"):
        Deletion.every_other(4).apply(np.zeros(5))
    with pytest.raises(ValueError, match="p >= 2"):
        Deletion.every_other(1)


def test_sampled_zero_is_detected_and_warned_without_deletion():
    L = reference_model(100)
    with pytest.warns(SampledZeroWarning, match="zero outside the unit circle"):
        rc = check_sampled_zero(L.P, Deletion.none(100))
    assert rc < 1e-15                      # sigma_min ~ 3.31^-p relative
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_sampled_zero(L.P, Deletion.every_other(100))
        QuadraticCostILC(L, s=1e-4, deletion="every_other")
    with pytest.warns(SampledZeroWarning):
        QuadraticCostILC(L, s=1e-4, deletion=None)
    # deletion leaves a well-conditioned P_D: its smallest singular value is ~1e-3
    sv = np.linalg.svd(Deletion.every_other(100).rows(L.P), compute_uv=False)
    assert sv[-1] > 1e-4


# --------------------------------------------------------------------------- quadratic cost
def test_closed_form_is_eq_11_with_and_without_deletion_and_general_weights():
    L = small_model(16, seed=1)
    rng = np.random.default_rng(2)
    e = rng.standard_normal(16)
    for dele in (Deletion.none(16), Deletion.every_other(16)):
        PD, eD = dele.rows(L.P), dele.apply(e)
        law = QuadraticCostILC(L, s=0.05, deletion=dele, warn_sampled_zero=False)
        expect = np.linalg.solve(PD.T @ PD + 0.05 * np.eye(16), PD.T @ eD)
        np.testing.assert_allclose(law.update(e).step, expect, rtol=1e-10, atol=1e-12)
        q = rng.uniform(0.5, 2.0, dele.n_kept)
        r = rng.uniform(0.01, 0.1, 16)
        law = QuadraticCostILC(L, Q=q, R=r, deletion=dele, warn_sampled_zero=False)
        expect = np.linalg.solve(PD.T @ np.diag(q) @ PD + np.diag(r), PD.T @ np.diag(q) @ eD)
        np.testing.assert_allclose(law.update(e).step, expect, rtol=1e-10, atol=1e-12)
    # a full-size Q is reduced by the deletion pattern
    dele = Deletion.every_other(16)
    qfull = rng.uniform(0.5, 2.0, 16)
    a = QuadraticCostILC(L, Q=qfull, s=0.1, deletion=dele).update(e).step
    b = QuadraticCostILC(L, Q=dele.apply(qfull), s=0.1, deletion=dele).update(e).step
    np.testing.assert_allclose(a, b, rtol=1e-12)


def test_unconstrained_closed_form_equals_qp_when_no_limit_is_active():
    L = small_model(20, seed=3)
    e = np.random.default_rng(4).standard_normal(20)
    z = np.zeros(20)
    free = QuadraticCostILC(L, s=0.01, deletion="every_other")
    wide = QuadraticCostILC(L, s=0.01, deletion="every_other", limits=Limits.symmetric(1e6, step_bound=1e6))
    a, b = free.update(e, z), wide.update(e, z)
    assert a.ok and b.ok and b.status == "ok"
    assert not b.active.any()
    np.testing.assert_allclose(b.step, a.step, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(a.z_predicted, L.Pz @ a.step)


@pytest.mark.parametrize("seed", [0, 1])
def test_constrained_qp_satisfies_kkt_and_matches_daqp(seed):
    L = small_model(30, seed=seed)
    rng = np.random.default_rng(10 + seed)
    lim = Limits.symmetric(2.0, step_bound=1.0)
    law = QuadraticCostILC(L, s=1e-3, deletion="every_other", limits=lim)
    e = 3.0 * rng.standard_normal(30)
    z = rng.uniform(-1.5, 1.5, 30)
    res = law.update(e, z)
    assert res.ok, res.message
    assert res.active.sum() >= 2                        # the limits matter here
    l, u = law.constraints.bounds(z)
    g = -law.G @ law.deletion.apply(e)
    x_ref, _ = daqp_qp(law.H, g, law.constraints.A_dense, l, u)
    # stated tolerance: 1e-6 of the step's size
    assert np.max(np.abs(res.step - x_ref)) <= 1e-6 * np.max(np.abs(x_ref))
    k = kkt_residual(law.H, g, law.constraints.A_dense, l, u, res.qp.x, res.qp.y)
    assert k.stationarity <= 1e-9 * k.scale and k.primal <= 1e-9 and k.complementarity <= 1e-9
    assert z_within(res.z_predicted, lim)


def test_reference_loop_constrained_step_matches_daqp_over_trials():
    """The paper's case (p = 100, 100 variables, 300 rows): OSQP vs DAQP along a learning run."""
    L = reference_model(100)
    ys, r = desired_reference_trajectory()
    lim = Limits.symmetric(115.0, step_bound=1.0)
    law = QuadraticCostILC(L, s=1e-4, deletion="every_other", limits=lim)
    errs = []
    for _ in range(4):
        z = L.Pz @ r + L.z_free
        e = ys - (L.P @ r + L.y_free)
        res = law.update(e, z)
        assert res.ok, res.message
        l, u = law.constraints.bounds(z)
        x_ref, _ = daqp_qp(law.H, -law.G @ law.deletion.apply(e), law.constraints.A_dense, l, u)
        errs.append(np.max(np.abs(res.step - x_ref)) / np.max(np.abs(x_ref)))
        assert z_within(res.z_predicted, lim)
        r = r + res.step
    assert max(errs) <= 1e-4, errs


def test_rate_limits_hold_on_the_prediction():
    L = small_model(24, seed=5)
    dt = 0.01
    lim = Limits(lower=-3.0, upper=3.0, rate_lower=-50.0, rate_upper=50.0)
    law = QuadraticCostILC(L, s=1e-3, limits=lim, dt=dt, deletion="every_other")
    unconstrained = QuadraticCostILC(L, s=1e-3, deletion="every_other")
    e = 2.0 * np.sin(np.linspace(0, 6, 24))
    z = np.zeros(24)
    res = law.update(e, z)
    assert res.ok
    rate = np.diff(np.concatenate([[0.0], res.z_predicted])) / dt
    assert np.all(np.abs(rate) <= 50.0 * (1 + 1e-9))
    free_rate = np.diff(np.concatenate([[0.0], L.Pz @ unconstrained.update(e).step])) / dt
    assert np.max(np.abs(free_rate)) > 50.0            # so the rate limit was binding
    assert res.active[law.constraints.blocks["rate"]].any()
    with pytest.raises(LawInputError, match="dt"):
        QuadraticCostILC(L, s=1e-3, limits=lim)


def test_infeasible_qp_returns_no_step():
    L = small_model(12, seed=6)
    lim = Limits.symmetric(1.0, step_bound=1e-3)
    law = QuadraticCostILC(L, s=1e-2, limits=lim)
    z = np.full(12, 50.0)        # far above the limit; the step bound cannot bring it back
    res = law.update(np.ones(12), z)
    assert not res.ok and res.step is None and res.z_predicted is None
    assert res.status == UpdateStatus.INFEASIBLE and res.status == "infeasible"
    assert "infeasible" in res.message
    # and the law recovers on the next, feasible, trial
    ok = law.update(np.ones(12), np.zeros(12))
    assert ok.ok and ok.step is not None


class _PerturbingSolver:
    """Wraps OSQP; scales its answer by (1 + eps) so that active limits are slightly broken."""

    name = "perturbing"

    def __init__(self, eps: float, fail: bool = False) -> None:
        self.inner, self.eps, self.fail = OSQPSolver(), eps, fail

    def setup(self, H, A, l, u):
        self.inner.setup(H, A, l, u)

    def solve(self, g, l=None, u=None) -> QPResult:
        if self.fail:
            return QPResult(None, None, "maximum iterations reached", False, message="forced")
        res = self.inner.solve(g, l, u)
        if res.x is not None:
            res.x = res.x * (1 + self.eps)
        return res


def test_safety_net_removes_tiny_violations_and_rejects_large_ones():
    L = small_model(20, seed=7)
    lim = Limits.symmetric(1.0)
    e = 5.0 * np.ones(20)
    z = np.zeros(20)
    law = QuadraticCostILC(L, s=1e-3, limits=lim, solver=_PerturbingSolver(1e-8))
    res = law.update(e, z)
    assert res.ok and res.status == UpdateStatus.OK_SHRUNK
    assert z_within(res.z_predicted, lim, rtol=1e-9)
    assert res.max_violation <= 1e-9
    big = QuadraticCostILC(L, s=1e-3, limits=lim, solver=_PerturbingSolver(1e-2)).update(e, z)
    assert not big.ok and big.step is None and big.status == UpdateStatus.LIMIT_VIOLATION
    failed = QuadraticCostILC(L, s=1e-3, limits=lim, solver=_PerturbingSolver(0, fail=True)).update(e, z)
    assert not failed.ok and failed.step is None and failed.status == UpdateStatus.SOLVER_FAILED


def test_ratio_test_is_exact():
    Ax = np.array([2.0, -1.0, 0.5])
    l = np.array([-1.0, -0.25, -1.0])
    u = np.array([1.0, 1.0, 1.0])
    alpha = ConstraintSet.ratio_test(Ax, l, u)
    assert alpha == pytest.approx(0.25)              # row 1 (lower) binds before row 0 (upper)
    assert ConstraintSet.ratio_test(Ax, np.array([0.1, -1, -1]), u) is None   # 0 infeasible


LIMIT_CASES = st.tuples(
    st.integers(0, 10_000),                             # error seed
    st.floats(0.3, 5.0),                                # |z| limit
    st.floats(-1.5, 1.5),                               # where z_j sits, relative to the limit
    st.sampled_from([None, 0.05, 1.0]),                 # step bound
    st.sampled_from(["quadratic", "contraction", "isometry", "contraction_one_qp"]),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(LIMIT_CASES)
def test_invariant_no_returned_step_breaks_a_limit(case):
    seed, bound, where, step_bound, kind = case
    L = _INV_MODEL
    rng = np.random.default_rng(seed)
    e = rng.standard_normal(L.p) * rng.uniform(0.1, 10)
    z = where * bound + 0.3 * bound * rng.standard_normal(L.p)
    lim = Limits(lower=-bound * rng.uniform(0.5, 1.5), upper=bound, step_bound=step_bound)
    if kind == "quadratic":
        law = QuadraticCostILC(L, s=1e-3, deletion="every_other", limits=lim)
    elif kind == "contraction":
        law = ContractionMappingILC(L, phi=0.05, deletion="every_other", limits=lim, form="sequential")
    elif kind == "isometry":
        law = PartialIsometryILC(L, phi=0.1, deletion="every_other", limits=lim, form="sequential")
    else:
        law = ContractionMappingILC(L, phi=0.05, deletion="every_other", limits=lim, form="one_qp")
    res = law.update(e, z)
    if res.ok:
        z_next = z + L.Pz @ res.step
        np.testing.assert_allclose(res.z_predicted, z_next)
        assert z_within(z_next, lim), (res.status, res.max_violation)
        if step_bound is not None:
            assert np.max(np.abs(res.step)) <= step_bound * (1 + 1e-9)
    else:
        assert res.step is None and res.z_predicted is None and res.status != "ok"
        # a refusal must be justified: feasible starting points with no step bound always succeed
        assert not (step_bound is None and kind != "contraction_one_qp" and z_within(z, lim)), res.message


_INV_MODEL = small_model(16, seed=11)


# --------------------------------------------------------------------------- Section VI laws
@pytest.mark.parametrize("cls,phi", [(ContractionMappingILC, 0.01), (PartialIsometryILC, 0.05)])
def test_section_vi_laws_without_limits_are_eqs_43_44(cls, phi):
    L = small_model(16, seed=12)
    e = np.random.default_rng(13).standard_normal(16)
    dele = Deletion.every_other(16)
    law = cls(L, phi=phi, deletion=dele)
    PD = dele.rows(L.P)
    if cls is ContractionMappingILC:
        expect = phi * PD.T @ dele.apply(e)
    else:
        U, _S, Vt = np.linalg.svd(PD, full_matrices=False)
        expect = phi * Vt.T @ U.T @ dele.apply(e)
    np.testing.assert_allclose(law.update(e).step, expect, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("cls", [ContractionMappingILC, PartialIsometryILC])
def test_sequential_and_one_qp_agree_when_no_limit_is_active(cls):
    L = small_model(16, seed=14)
    phi = safe_phi(cls, L)
    e = 5.0 * np.random.default_rng(15).standard_normal(16)
    z = np.zeros(16)
    wide = Limits.symmetric(1e5, step_bound=1e5)
    seq = cls(L, phi=phi, deletion="every_other", limits=wide, form="sequential").update(e, z)
    one = cls(L, phi=phi, deletion="every_other", limits=wide, form="one_qp").update(e, z)
    target = cls(L, phi=phi, deletion="every_other").target(e)
    assert seq.ok and one.ok and not seq.active.any() and not one.active.any()
    np.testing.assert_allclose(seq.step, target, rtol=1e-12)
    np.testing.assert_allclose(one.step, target, rtol=1e-7, atol=1e-9)
    # with binding limits the two forms differ, and both respect them
    tight = Limits.symmetric(0.2)
    seq = cls(L, phi=phi, deletion="every_other", limits=tight, form="sequential").update(e, z)
    one = cls(L, phi=phi, deletion="every_other", limits=tight, form="one_qp").update(e, z)
    assert seq.ok and one.ok and seq.active.any()
    assert z_within(seq.z_predicted, tight) and z_within(one.z_predicted, tight)
    assert np.max(np.abs(seq.step - one.step)) > 1e-6


@pytest.mark.parametrize("path_feasible", [False, True])
def test_each_sequential_subproblem_is_the_exact_one_variable_qp(path_feasible):
    """Rebuild the p one-variable QPs with DAQP, row set as documented, and compare."""
    L = small_model(14, seed=16)
    lim = Limits.symmetric(0.5, step_bound=0.4 if path_feasible else None)
    law = ContractionMappingILC(L, phi=0.1, deletion="every_other", limits=lim, form="sequential",
                                path_feasible=path_feasible)
    rng = np.random.default_rng(17)
    e = 20.0 * rng.standard_normal(14)
    z = rng.uniform(-0.45, 0.45, 14)                    # a feasible trial
    res = law.update(e, z)
    assert res.ok and res.active.any()
    assert ("path-feasible" in res.message) == path_feasible     # no fallback pass in this case
    A = law.constraints.A_dense
    l, u = law.constraints.bounds(z)
    t = law.target(e)
    delta = np.zeros(14)
    for k in range(14):
        Ax = A @ delta
        c = A[:, k]
        final = np.flatnonzero(law._final_block == k)
        # the final rows of column k: sample k+1 (Pz's diagonal) and the step bound of delta_k
        expect_rows = {k} | ({law.constraints.blocks["step"].start + k} if path_feasible else set())
        assert set(final.tolist()) == expect_rows
        rows = final
        lo_b, up_b = l[final] - Ax[final], u[final] - Ax[final]
        if path_feasible:
            later = np.flatnonzero((law._final_block > k) & (c != 0))
            rows = np.concatenate([final, later])
            lo_b = np.concatenate([lo_b, np.minimum(l[later], Ax[later]) - Ax[later]])
            up_b = np.concatenate([up_b, np.maximum(u[later], Ax[later]) - Ax[later]])
        x, _ = daqp_qp(np.eye(1), np.array([-t[k]]), c[rows][:, None], lo_b, up_b)
        delta[k] = x[0]
    np.testing.assert_allclose(res.step, delta, rtol=1e-9, atol=1e-12)
    if path_feasible:       # from a feasible trial: each entry lies between 0 and the target
        assert np.all(res.step * t >= -1e-15) and np.all(np.abs(res.step) <= np.abs(t) + 1e-15)


def _run(L, law, r, ys, trials):
    norms = []
    zmax = 0.0
    for _ in range(trials):
        z = L.Pz @ r + L.z_free
        e = ys - (L.P @ r + L.y_free)
        norms.append(np.linalg.norm(law.deletion.apply(e)))
        res = law.update(e, z)
        assert res.ok, res.message
        r = r + res.step
        zmax = max(zmax, float(np.max(np.abs(res.z_predicted))))
    return np.array(norms), zmax


@pytest.mark.parametrize("cls,phi", [(ContractionMappingILC, 2.0), (PartialIsometryILC, 1.0)])
@pytest.mark.parametrize("variant", ["unlimited", "sequential", "sequential_final_rows", "one_qp"])
def test_section_vi_laws_reduce_the_error_on_the_reference_loop(cls, phi, variant):
    L = reference_model(100)
    ys, r0 = desired_reference_trajectory()
    lim = Limits.symmetric(115.0)
    r0 = project_feasible(L, lim, r0).r
    kw = {"unlimited": {}, "sequential": {"limits": lim, "form": "sequential"},
          "sequential_final_rows": {"limits": lim, "form": "sequential", "path_feasible": False},
          "one_qp": {"limits": lim, "form": "one_qp"}}[variant]
    law = cls(L, phi=phi, deletion="every_other", **kw)
    norms, zmax = _run(L, law, r0, ys, 12)
    assert np.all(np.diff(norms) < 0), norms          # trial by trial
    # the path-feasible sequential form is slow while the torque rides the limit (see laws/section_vi.py)
    assert norms[-1] < (0.99 if variant == "sequential" else 0.2) * norms[0]
    if variant != "unlimited":
        assert zmax <= 115.0 * (1 + 1e-9)


@pytest.mark.parametrize("cls", [ContractionMappingILC, PartialIsometryILC])
def test_section_vi_laws_reduce_the_error_on_a_small_system_with_active_limits(cls):
    L = small_model(16, seed=18)
    phi = safe_phi(cls, L)
    rng = np.random.default_rng(19)
    r_true = 0.3 * rng.standard_normal(16)
    ys = L.P @ r_true + L.y_free
    _n, zmax_free = _run(L, cls(L, phi=phi, deletion="every_other"), np.zeros(16), ys, 40)
    bound = 0.8 * zmax_free                              # so the limits are active
    lim = Limits.symmetric(bound)
    law = cls(L, phi=phi, deletion="every_other", limits=lim, form="sequential")
    norms, zmax = _run(L, law, np.zeros(16), ys, 40)
    assert np.all(np.diff(norms) <= 1e-12 * norms[0]) and norms[-1] < 0.7 * norms[0]
    assert zmax <= bound * (1 + 1e-9)


def test_mimo_laws_respect_limits_and_match_daqp():
    L = small_model(8, seed=20, m=2)
    rng = np.random.default_rng(21)
    e = rng.standard_normal(16)
    z = rng.uniform(-0.5, 0.5, 16)
    lim = Limits(lower=[-1.0, -2.0], upper=[1.0, 2.0], step_bound=1.0)
    qc = QuadraticCostILC(L, s=1e-2, deletion="every_other", limits=lim)
    res = qc.update(5 * e, z)
    assert res.ok and res.active.any()
    l, u = qc.constraints.bounds(z)
    x_ref, _ = daqp_qp(qc.H, -qc.G @ qc.deletion.apply(5 * e), qc.constraints.A_dense, l, u)
    np.testing.assert_allclose(res.step, x_ref, atol=1e-6 * np.max(np.abs(x_ref)))
    zp = res.z_predicted.reshape(8, 2)
    assert np.all(np.abs(zp) <= np.array([1.0, 2.0]) * (1 + 1e-9))
    for cls in (ContractionMappingILC, PartialIsometryILC):
        for form in ("sequential", "sequential_checked"):      # m = 2: one 2-variable sub-QP per time step
            r = cls(L, phi=safe_phi(cls, L), deletion="every_other", limits=lim, form=form).update(50 * e, z)
            assert r.ok, r.message
            assert np.all(np.abs(r.z_predicted.reshape(8, 2)) <= np.array([1.0, 2.0]) * (1 + 1e-9))


# --------------------------------------------------------------------------- feasibility
def test_project_feasible_is_the_closest_feasible_reference():
    L = reference_model(100)
    _ys, r0 = desired_reference_trajectory()
    lim = Limits.symmetric(115.0)
    r_bad = r0 * 140.0 / 115.0
    pf = project_feasible(L, lim, r_bad)
    assert pf.ok and pf.adjusted and pf.desired_violation > 0.1
    assert z_within(pf.z_predicted, lim)
    np.testing.assert_allclose(pf.z_predicted, L.Pz @ pf.r + L.z_free)
    # closest in the 2-norm: the same projection by DAQP
    x_ref, _ = daqp_qp(np.eye(100), -r_bad, L.Pz, lim.lower - L.z_free, lim.upper - L.z_free)
    assert np.max(np.abs(pf.r - x_ref)) <= 1e-6 * np.max(np.abs(x_ref))
    # an already feasible reference comes back unchanged, without a QP
    again = project_feasible(L, lim, pf.r)
    assert again.ok and not again.adjusted and again.qp is None
    np.testing.assert_array_equal(again.r, pf.r)


def test_project_feasible_reports_infeasible_limits():
    L = small_model(10, seed=22, x0_scale=5.0)
    # z_free is large and r cannot affect z(1) ... through the diagonal it can; use a rate limit
    lim = Limits(lower=-1e-3, upper=1e-3, rate_lower=-1e-3, rate_upper=1e-3)
    pf = project_feasible(L, lim, np.zeros(10), dt=1.0, z_initial=np.array([10.0]))
    assert not pf.ok and pf.r is None and pf.status == "infeasible"


def test_bad_inputs_raise_specific_errors():
    L = small_model(8, seed=23)
    with pytest.raises(LawInputError, match="exactly one of s"):
        QuadraticCostILC(L)
    with pytest.raises(LawInputError, match="lower > upper"):
        Limits(lower=1.0, upper=-1.0)
    with pytest.raises(LawInputError, match="step_bound"):
        Limits.symmetric(1.0, step_bound=-1.0)
    law = QuadraticCostILC(L, s=1.0, limits=Limits.symmetric(1.0))
    with pytest.raises(LawInputError, match="error has shape"):
        law.update(np.zeros(7), np.zeros(8))
    with pytest.raises(LawInputError, match="z_measured"):
        law.update(np.zeros(8))
    with pytest.raises(LawInputError, match="non-finite"):
        law.update(np.full(8, np.nan), np.zeros(8))
    with pytest.raises(LawInputError, match="Limits.lower has shape"):
        QuadraticCostILC(L, s=1.0, limits=Limits(lower=[-1.0, -1.0], upper=[1.0, 1.0]))
    with pytest.raises(LawInputError, match="phi"):
        ContractionMappingILC(L, phi=0.0)
    with pytest.raises(LawInputError, match="deletion is for"):
        QuadraticCostILC(L, s=1.0, deletion=Deletion.every_other(10))
    with pytest.raises(LawInputError, match="model.P has shape"):
        QuadraticCostILC(Lifted(8, 1, 1, 1, np.zeros((7, 8)), L.Pz, L.y_free, L.z_free), s=1.0)


def test_every_law_maps_a_failed_qp_by_the_one_infeasibility_rule():
    """An 'invalid bounds' answer (l > u) is infeasibility for the law and for the projection."""
    from ilc_qp_ros.core.qp import INVALID_BOUNDS

    class _Crossing:
        name = "crossing"

        def setup(self, H, A, l, u):
            pass

        def solve(self, g, l=None, u=None):
            return QPResult(None, None, INVALID_BOUNDS, False, message="l > u")

    L = reference_model(20)
    lim = Limits.symmetric(115.0)
    law = QuadraticCostILC(L, s=1e-3, deletion="every_other", limits=lim, solver=_Crossing())
    res = law.update(np.ones(20), np.zeros(20))
    assert not res.ok and res.status == UpdateStatus.INFEASIBLE
    pf = project_feasible(L, lim, np.full(20, 50.0), solver=_Crossing())
    assert not pf.ok and pf.status == UpdateStatus.INFEASIBLE


def test_the_learner_reaches_every_law_through_the_typed_interface():
    from ilc_qp_ros.core.laws import LearningLaw, SparseQuadraticCostILC, TrialModel
    from ilc_qp_ros.core.lifting import lift as core_lift
    from ilc_qp_ros.core.models import reference_loop as core_loop
    from ilc_qp_ros.core.sparse import SparseLiftedModel

    lim = Limits.symmetric(115.0)
    dense, sparse = core_lift(core_loop(), 20), SparseLiftedModel(core_loop(), 20)
    laws = [QuadraticCostILC(dense, s=1e-3, deletion="every_other", limits=lim),
            ContractionMappingILC(dense, phi=0.5, deletion="every_other", limits=lim),
            SparseQuadraticCostILC(sparse, s=1e-3, deletion="every_other", limits=lim)]
    for law in laws:
        assert isinstance(law, LearningLaw) and isinstance(law.model, TrialModel)
    np.testing.assert_allclose(sparse.predict(np.ones(20))[1], dense.predict(np.ones(20))[1], rtol=1e-10)
