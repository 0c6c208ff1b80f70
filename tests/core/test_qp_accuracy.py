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
refuse (ok False, no step); the exact backends (daqp, pdas, auto) must not, and pdas must
answer by its own iteration (never by its seed backend: these cold, bound-limited trials
are where its globalised phase is needed).
Trials stop once the kept-sample RMS error is below 1e-13 rad: the error is then rounding
noise of the model's prediction and the step is determined by noise.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest
from oracle_qp import EPS, exact_qp, kkt_holds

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


# --------------------------------------------------------------------------- the exact solve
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
        if backend == "pdas":   # its own iteration, not its seed backend
            assert not res.qp.info["seeded"], f"trial {j}: {res.qp.message}"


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
        if backend == "pdas":   # its own iteration, not its seed backend
            assert not res.qp.info["seeded"], f"trial {j}: {res.qp.message}"


def test_an_inaccurate_answer_is_detected_and_refined():
    """DAQP's own answer at s = 1e-8 is off (it iterates on H's Cholesky factor, condition number
    5e7): the acceptance rule refuses it as it is, and the refinement gives the exact step."""
    s = 1e-8
    H, A, kappa, trials = scenario(s, None)
    lim = Limits.symmetric(LIMIT)
    raw = QuadraticCostILC(lifted(), s=s, deletion="every_other", limits=lim, solver=DAQPSolver(refine=False))
    refined = QuadraticCostILC(lifted(), s=s, deletion="every_other", limits=lim,
                               solver=DAQPSolver(last_active_set=False))
    default = QuadraticCostILC(lifted(), s=s, deletion="every_other", limits=lim, solver=DAQPSolver())
    refused = from_last = 0
    for e, z, _g, _l, _u, x, _y in trials:
        a, b, c = raw.update(e, z), refined.update(e, z), default.update(e, z)
        assert b.ok, b.message
        assert np.max(np.abs(b.step - x)) <= tolerance(kappa) * np.max(np.abs(x))
        # the default first solves on the last trial's active rows; exact either way
        assert c.ok, c.message
        assert np.max(np.abs(c.step - x)) <= tolerance(kappa) * np.max(np.abs(x))
        from_last += bool(c.qp.info["last_active_set"])
        if not a.ok:
            refused += 1
            assert a.qp.status == REFUSED and a.step is None and "stationarity" in a.qp.message
            assert b.qp.info["refined"]
        else:
            assert np.max(np.abs(a.step - x)) <= tolerance(kappa) * np.max(np.abs(x))
    assert refused >= 2, "DAQP's answers on later trials are known to be inaccurate here"
    assert from_last >= 1, "consecutive trials share their active set: some answered without DAQP"
