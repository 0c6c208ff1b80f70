"""Never an inaccurate step: every backend against an independent exact solve of the reference QP.

The reference scenario (the paper's Section VII): the reference loop lifted over p = 100
samples, the optimal-rotation trajectory, |u| <= 115 N m, every-other-sample deletion, the
quadratic-cost law with s = 1e-4 ... 1e-10, without and with a step bound (0.1 rad, active
on the first trial). Trials of learning on the exact model: r_{j+1} = r_j + the exact step.
This QP is badly conditioned (H = sI + P_D'P_D, sigma_min(P_D) ~ 1e-3, condition number
~0.5 / s; active multipliers down to 1e-20), so only exact active-set answers give the
right step: an answer with norm-wise relative stationarity 1e-4 was 1 % off.

The exact step here is computed independently of the library: a dense primal active-set
method (Nocedal & Wright, Alg. 16.3) written below, its iterates from direct KKT solves,
every feasibility and sign decision and the final solve refined with residuals in extended
precision (numpy longdouble), on the QP built here from the lifted P and Pz.

Stated tolerance: every answer a backend returns (ok) is within 100 eps kappa(H) of the
exact step (max-norm, relative to the exact step's max-norm) -- the accuracy an exact
solve in double precision can promise (forward error ~ eps x condition number; measured
errors are 1/100 to 1/2 of this bound) -- and satisfies the KKT conditions at a tight
relative tolerance (checked here, independently of ``core.qp``). A backend may instead
refuse (ok False, no step); the exact backends (daqp, pdas, auto) must not.
Trials stop once the kept-sample RMS error is below 1e-13 rad: the error is then rounding
noise of the model's prediction and the step is determined by noise.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
import scipy.linalg as sla

from ilc_qp_ros.core.laws import Limits, QuadraticCostILC, SparseQuadraticCostILC, project_feasible
from ilc_qp_ros.core.models import REFERENCE_PARAMS, reference_loop
from ilc_qp_ros.core.qp import REFUSED, DAQPSolver

import scenario as shared

pytest.importorskip("daqp")
pytest.importorskip("clarabel")
pytest.importorskip("osqp")

P_SAMPLES = 100
LIMIT = 115.0
S_VALUES = (1e-4, 1e-6, 1e-8, 1e-10)
STEP_BOUNDS = (None, 0.1)
MAX_TRIALS = 4
NOISE_RMS = 1e-13
EPS = np.finfo(float).eps
LD = np.longdouble


# --------------------------------------------------------------------------- the exact solve
def _kkt_solve(H, AW, rhs_x, rhs_c, steps=12):
    """[H AW'; AW 0] [x; y] = [rhs_x; rhs_c]: LU in double, residuals in extended precision."""
    n, k = H.shape[0], AW.shape[0]
    K = np.zeros((n + k, n + k))
    K[:n, :n], K[:n, n:], K[n:, :n] = H, AW.T, AW
    rhs = np.concatenate([rhs_x, rhs_c])
    lu = sla.lu_factor(K)
    sol = sla.lu_solve(lu, rhs).astype(LD)
    K_ld, rhs_ld = K.astype(LD), rhs.astype(LD)
    for _ in range(steps):
        sol = sol + sla.lu_solve(lu, (rhs_ld - K_ld @ sol).astype(float)).astype(LD)
    return sol[:n], sol[n:]


def exact_qp(H, g, A, l, u, max_iter=2000):
    """min 1/2 x'Hx + g'x s.t. l <= Ax <= u by the primal active-set method from x = 0 (feasible).

    Returns (x, y) with OSQP's sign convention (y > 0 at an upper bound).
    """
    n, m = H.shape[0], A.shape[0]
    A_ld = A.astype(LD)
    row_size = np.abs(A).sum(axis=1)
    bmag = np.abs(l) + np.abs(u)
    assert np.all(l <= 1e-12 * bmag) and np.all(u >= -1e-12 * bmag), "x = 0 must be feasible"
    x = np.zeros(n, dtype=LD)
    work: list[tuple[int, int]] = []                       # (row, +1 upper / -1 lower)
    for _ in range(max_iter):
        rows = [i for i, _ in work]
        b = np.array([u[i] if side > 0 else l[i] for i, side in work])
        xw, lam = _kkt_solve(H, A[rows] if rows else np.zeros((0, n)), -g, b)
        Axw = A_ld @ xw
        tol = 1e-18 * (row_size * float(np.max(np.abs(xw))) + bmag)
        free = np.ones(m, dtype=bool)
        free[rows] = False
        over, under = free & (Axw > u + tol), free & (Axw < l - tol)
        if not (over.any() or under.any()):
            x = xw
            signed = lam * np.array([side for _, side in work], dtype=float)
            if not np.any(signed < -1e-15 * float(np.max(np.abs(lam), initial=0.0))):
                y = np.zeros(m)
                y[rows] = lam.astype(float)
                return x.astype(float), y
            work.pop(int(np.argmin(signed)))
            continue
        Ax, Ap = A_ld @ x, Axw - A_ld @ x
        alpha, block = LD(1.0), None
        for i in np.flatnonzero(over | under):
            bound, side = (u[i], 1) if over[i] else (l[i], -1)
            a = (bound - Ax[i]) / Ap[i]
            if a < alpha:
                alpha, block = max(a, LD(0.0)), (int(i), side)
        x = x + alpha * (xw - x)
        work.append(block)
    raise AssertionError("the exact solve did not converge")


def kkt_holds(H, g, A, l, u, x, y) -> str:
    """'' if (x, y) satisfies the KKT conditions at tight relative tolerances, else what fails."""
    Hx, Ax, Aty = H @ x, A @ x, A.T @ y
    scale = max(np.max(np.abs(g)), np.max(np.abs(Hx)), np.max(np.abs(Aty)))
    stat = np.max(np.abs(Hx + g + Aty)) / scale
    viol = np.max(np.maximum(np.maximum(l - Ax, Ax - u), 0.0))
    ymax = max(np.max(np.abs(y)), 1e-300)
    slack = np.where(y > 0, u - Ax, np.where(y < 0, Ax - l, 0.0))
    comp = np.max(np.abs(y) / ymax * np.abs(slack))
    bad = []
    if not stat <= 1e-10:
        bad.append(f"stationarity {stat:.1e}")
    if not viol <= 1e-12 * 2 * LIMIT:
        bad.append(f"violation {viol:.1e}")
    if not comp <= 1e-10 * 2 * LIMIT:
        bad.append(f"complementarity {comp:.1e}")
    return ", ".join(bad)


# --------------------------------------------------------------------------- the scenario
@functools.lru_cache(maxsize=None)
def lifted():
    return shared.core_model(P_SAMPLES)


@functools.lru_cache(maxsize=None)
def scenario(s: float, step_bound: float | None):
    """The reference QP's data and the exact trials: (H, A, kappa, [(e, z, g, l, u, x*, y*)])."""
    lm = lifted()
    p = P_SAMPLES
    ystar = shared.desired(p, LIMIT).y_desired()
    PD = lm.P[1::2]                                         # every-other deletion: y(2), y(4), ...
    H = PD.T @ PD + s * np.eye(p)
    A = np.vstack([lm.Pz] + ([np.eye(p)] if step_bound else []))
    ev = np.linalg.eigvalsh(H)
    kappa = ev[-1] / ev[0]
    lim = Limits.symmetric(LIMIT, step_bound=step_bound)
    r = project_feasible(lm, lim, ystar).r                   # the first reference (Fig. 3)
    trials = []
    for _ in range(MAX_TRIALS):
        e = ystar - (lm.P @ r + lm.y_free)
        if np.sqrt(np.mean(e[1::2] ** 2)) < NOISE_RMS:
            break
        z = lm.Pz @ r + lm.z_free
        g = -PD.T @ e[1::2]
        l = np.concatenate([-LIMIT - z] + ([np.full(p, -step_bound)] if step_bound else []))
        u = np.concatenate([LIMIT - z] + ([np.full(p, step_bound)] if step_bound else []))
        x, y = exact_qp(H, g, A, l, u)
        assert kkt_holds(H, g, A, l, u, x, y) == ""
        trials.append((e, z, g, l, u, x, y))
        r = r + x
    return H, A, kappa, trials


def tolerance(kappa: float) -> float:
    return 100 * EPS * kappa


CASES = [(s, sb) for s in S_VALUES for sb in STEP_BOUNDS]


def _id(case):
    s, sb = case
    return f"s={s:g}-{'bound' if sb else 'nobound'}"


# --------------------------------------------------------------------------- tests
@pytest.mark.parametrize("case", CASES, ids=_id)
@pytest.mark.parametrize("backend", ["daqp", "clarabel", "osqp", "pdas", "auto"])
def test_condensed_backends_are_exact_or_refuse(case, backend):
    s, sb = case
    H, A, kappa, trials = scenario(s, sb)
    assert len(trials) >= 2
    law = QuadraticCostILC(lifted(), s=s, deletion="every_other", limits=Limits.symmetric(LIMIT, step_bound=sb),
                           solver=backend)
    tol = tolerance(kappa)
    for j, (e, z, g, l, u, x, _y) in enumerate(trials):
        res = law.update(e, z)
        if not res.ok:
            assert res.step is None and res.qp is not None and not res.qp.ok, (j, res.message)
            assert backend not in ("daqp", "pdas", "auto"), f"trial {j}: {backend} refused: {res.message}"
            continue
        err = np.max(np.abs(res.step - x)) / np.max(np.abs(x))
        assert err <= tol, f"trial {j}: step error {err:.2e} > {tol:.1e} ({res.message})"
        assert kkt_holds(H, g, A, l, u, res.qp.x, res.qp.y) == "", f"trial {j}"


@pytest.mark.parametrize("case", CASES, ids=_id)
@pytest.mark.parametrize("backend", ["clarabel", "osqp", "pdas", "auto"])
def test_sparse_backends_are_exact_or_refuse(case, backend):
    """The sparse formulation (daqp does not apply: its H is singular on the state variables)."""
    s, sb = case
    H, A, kappa, trials = scenario(s, sb)
    law = SparseQuadraticCostILC(reference_loop(REFERENCE_PARAMS), P_SAMPLES, s=s, deletion="every_other",
                                 limits=Limits.symmetric(LIMIT, step_bound=sb), solver=backend)
    tol = tolerance(kappa)
    n_eq = law.n_eq
    for j, (e, z, g, l, u, x, _y) in enumerate(trials):
        res = law.update(e, z)
        if not res.ok:
            assert res.step is None and res.qp is not None and not res.qp.ok, (j, res.message)
            assert backend not in ("pdas", "auto"), f"trial {j}: {backend} refused: {res.message}"
            continue
        err = np.max(np.abs(res.step - x)) / np.max(np.abs(x))
        assert err <= tol, f"trial {j}: step error {err:.2e} > {tol:.1e} ({res.message})"
        # the inequality rows' multipliers are the condensed QP's (same rows, same order)
        assert kkt_holds(H, g, A, l, u, res.step, res.qp.y[n_eq:]) == "", f"trial {j}"


def test_an_inaccurate_answer_is_detected_and_refined():
    """DAQP's own answer at s = 1e-8 is off (it iterates on H's Cholesky factor, condition number
    5e7): the acceptance rule refuses it as it is, and the refinement gives the exact step."""
    s = 1e-8
    H, A, kappa, trials = scenario(s, None)
    lim = Limits.symmetric(LIMIT)
    raw = QuadraticCostILC(lifted(), s=s, deletion="every_other", limits=lim, solver=DAQPSolver(refine=False))
    refined = QuadraticCostILC(lifted(), s=s, deletion="every_other", limits=lim, solver=DAQPSolver())
    refused = 0
    for e, z, _g, _l, _u, x, _y in trials:
        a, b = raw.update(e, z), refined.update(e, z)
        assert b.ok, b.message
        assert np.max(np.abs(b.step - x)) <= tolerance(kappa) * np.max(np.abs(x))
        if not a.ok:
            refused += 1
            assert a.qp.status == REFUSED and a.step is None and "stationarity" in a.qp.message
            assert b.qp.info["refined"]
        else:
            assert np.max(np.abs(a.step - x)) <= tolerance(kappa) * np.max(np.abs(x))
    assert refused >= 2, "DAQP's answers on later trials are known to be inaccurate here"
