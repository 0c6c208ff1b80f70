"""Section VI with limits: the two readings of the paper's per-time-step QPs and the checked form.

The paper imposes the limits on the contraction-mapping (Eq. 43) and partial-isometry
(Eq. 44) laws by one small QP per time step, in time order, and leaves open which
constraints each carries. Measured here (numbers in ``core/laws/section_vi.py``):

* the cautious reading (``form="sequential"``: every later sample no worse than now) is safe
  and slow on the reference scenario while the torque rides the limit;
* the current-sample reading (``path_feasible=False``) is as fast as ``one_qp`` there, but on
  random stable systems the kept error grows, and diverges on some;
* ``form="sequential_checked"`` keeps the current-sample step only when the model predicts
  every limit held and no growth of the kept error, else the cautious one (shortened by a
  line search if it would grow): on 100 random stable systems, never a model-predicted
  violation and never a growing error on the exact model; on the scenario within 10x of
  ``one_qp`` after 15 trials.

Everything is checked against independent computations: the predicted torque and error of
each trial from the model matrices (not the law's own prediction), the plant physics for the
scenario, and a separately written per-time-step loop for the cautious reading.
"""

from __future__ import annotations

from itertools import pairwise

import numpy as np
import pytest

from ilc_qp_ros.core.laws import FORMS, ContractionMappingILC, Limits, PartialIsometryILC
from ilc_qp_ros.design import build_design
from ilc_qp_ros.settings import IlcSettings

from scenario import learn_on_the_plant, safe_phi, small_model

LAWS = (ContractionMappingILC, PartialIsometryILC)
SYSTEMS = 100
TRIALS = 30
P_SMALL = 16
LIMIT = 115.0


def random_case(cls, seed: int):
    """A random stable system (``test_laws.small_model``), a reachable y*, phi at half the
    contraction bound, and limits at 0.8 of the peak |z| the unconstrained law reaches."""
    L = small_model(P_SMALL, seed=1000 + seed)
    phi = safe_phi(cls, L)
    rng = np.random.default_rng(seed)
    ys = L.P @ (0.3 * rng.standard_normal(P_SMALL)) + L.y_free
    free = cls(L, phi=phi, deletion="every_other")
    r = np.zeros(P_SMALL)
    peak = 0.0
    for _ in range(40):
        r = r + free.update(ys - (L.P @ r + L.y_free)).step
        peak = max(peak, float(np.max(np.abs(L.Pz @ r + L.z_free))))
    return L, phi, ys, Limits.symmetric(0.8 * peak)


def learn_on_model(L, law, ys, trials: int = TRIALS):
    """Trials on the exact model: kept-error norms, the largest predicted |z| / limit, refusals."""
    r = np.zeros(L.p)
    norms, peak, refused, messages = [], 0.0, 0, []
    bound = float(law.limits.upper[0])
    for _ in range(trials):
        z = L.Pz @ r + L.z_free
        e = ys - (L.P @ r + L.y_free)
        norms.append(float(np.linalg.norm(law.deletion.apply(e))))
        res = law.update(e, z)
        if not res.ok:
            refused += 1
            continue
        messages.append(res.message)
        r = r + res.step
        peak = max(peak, float(np.max(np.abs(L.Pz @ r + L.z_free))) / bound)
    return np.array(norms), peak, refused, messages


def grew(norms: np.ndarray) -> bool:
    """The kept error grew in some trial by more than round-off (1e-12 of itself, 1e-13 of the first)."""
    return bool(np.any(np.diff(norms) > 1e-12 * norms[:-1] + 1e-13 * norms[0]))


@pytest.mark.parametrize("cls", LAWS, ids=lambda c: c.__name__)
def test_checked_form_never_breaks_a_limit_nor_grows_the_error_on_100_random_systems(cls):
    fast_kept = fallbacks = 0
    for seed in range(SYSTEMS):
        L, phi, ys, lim = random_case(cls, seed)
        law = cls(L, phi=phi, deletion="every_other", limits=lim, form="sequential_checked")
        norms, peak, refused, messages = learn_on_model(L, law, ys)
        assert refused == 0, f"seed {seed}: {refused} refused updates"
        assert peak <= 1 + 1e-9, f"seed {seed}: predicted |z| reached {peak:.12f} of the limit"
        assert not grew(norms), f"seed {seed}: the kept error grew: {norms}"
        fast_kept += sum("fast pass kept" in m for m in messages)
        fallbacks += sum("fast pass not kept" in m for m in messages)
    # both branches are exercised (measured: the fast step is kept in about half the trials)
    total = SYSTEMS * TRIALS
    assert 0.2 * total < fast_kept < 0.8 * total and fast_kept + fallbacks == total, (fast_kept, fallbacks)


@pytest.mark.parametrize("cls", LAWS, ids=lambda c: c.__name__)
def test_the_current_sample_reading_grows_and_diverges_on_random_systems(cls):
    """Why the check is needed (measured: the error grew on 58 (Eq. 43) / 62 (Eq. 44) of 100
    systems and ended above its start on 21 / 22, up to 1e13-fold)."""
    growing = diverged = 0
    for seed in range(SYSTEMS):
        L, phi, ys, lim = random_case(cls, seed)
        law = cls(L, phi=phi, deletion="every_other", limits=lim, form="sequential", path_feasible=False)
        norms, _peak, _refused, _ = learn_on_model(L, law, ys)
        growing += grew(norms)
        diverged += bool(norms[-1] > norms[0])
    assert growing >= 30 and diverged >= 10, (growing, diverged)


def test_the_cautious_reading_keeps_the_contraction_law_descending_but_not_the_isometry_law():
    """Cautious steps are D t with D diagonal in [0, 1]: a descent direction for Eq. 43 (never
    grows), not for Eq. 44 (measured: grew on 31 of 100 systems within 15 trials, 36 within 30)."""
    growing = {}
    for cls in LAWS:
        growing[cls] = 0
        for seed in range(SYSTEMS):
            L, phi, ys, lim = random_case(cls, seed)
            norms, peak, refused, _ = learn_on_model(L, cls(L, phi=phi, deletion="every_other", limits=lim,
                                                            form="sequential"), ys, trials=15)
            assert refused == 0 and peak <= 1 + 1e-9
            growing[cls] += grew(norms)
    assert growing[ContractionMappingILC] == 0
    assert growing[PartialIsometryILC] >= 10, growing


@pytest.mark.parametrize("cls", LAWS, ids=lambda c: c.__name__)
def test_each_checked_step_is_the_fast_step_or_the_possibly_shortened_cautious_one(cls):
    for seed in range(10):
        L, phi, ys, lim = random_case(cls, seed)
        checked = cls(L, phi=phi, deletion="every_other", limits=lim, form="sequential_checked")
        fast = cls(L, phi=phi, deletion="every_other", limits=lim, form="sequential", path_feasible=False)
        safe = cls(L, phi=phi, deletion="every_other", limits=lim, form="sequential")
        r = np.zeros(L.p)
        for _ in range(8):
            z = L.Pz @ r + L.z_free
            e = ys - (L.P @ r + L.y_free)
            e_D = checked.deletion.apply(e)
            P_D = checked.deletion.rows(L.P)
            res = checked.update(e, z)
            assert res.ok
            if "fast pass kept" in res.message:
                expect = fast.update(e, z).step
                assert np.linalg.norm(e_D - P_D @ expect) <= np.linalg.norm(e_D)
            else:
                expect = safe.update(e, z).step
                if np.linalg.norm(e_D - P_D @ expect) > np.linalg.norm(e_D):   # shortened by the line search
                    Pd = P_D @ expect
                    expect = float(np.clip(e_D @ Pd / (Pd @ Pd), 0.0, 1.0)) * expect
            np.testing.assert_allclose(res.step, expect, rtol=1e-12, atol=1e-15)
            r = r + res.step


def per_step_checked(Pz: np.ndarray, t: np.ndarray, lo: np.ndarray, up: np.ndarray) -> np.ndarray:
    """The literal per-step check, written independently on the limit rows alone (A = Pz, lower
    triangular; lo <= Pz delta <= up): at time step k the current-sample value (t_k clipped to
    the interval of sample k+1) is kept if every later sample stays within its limit or no
    worse than now (later entries still 0), else the cautious value."""
    p = t.size
    delta = np.zeros(p)
    for k in range(p):
        a = Pz @ delta
        c = Pz[:, k]

        def interval(rows, lo_r, up_r, a=a, c=c):
            b1, b2 = (lo_r - a[rows]) / c[rows], (up_r - a[rows]) / c[rows]
            return np.max(np.where(c[rows] > 0, b1, b2), initial=-np.inf), np.min(np.where(c[rows] > 0, b2, b1),
                                                                                     initial=np.inf)

        f_lo, f_hi = interval(np.array([k]), lo[k:k + 1], up[k:k + 1])
        d = min(max(t[k], f_lo), f_hi)
        later = np.flatnonzero((np.arange(p) > k) & (c != 0))
        l_later, u_later = np.minimum(lo[later], a[later]), np.maximum(up[later], a[later])
        after = a[later] + c[later] * d
        if not np.all((after <= u_later) & (after >= l_later)):
            l_lo, l_hi = interval(later, l_later, u_later)
            if max(f_lo, l_lo) <= min(f_hi, l_hi):
                d = min(max(t[k], max(f_lo, l_lo)), min(f_hi, l_hi))
        delta[k] = d
    return delta


def test_checking_each_fast_one_variable_step_against_the_later_limits_gives_the_cautious_step():
    """Why the checked form checks the whole pass: checked step by step, the fast pass is the
    cautious one (t_k clipped to sample k+1's interval, when it lies in the later rows' interval
    too, is t_k clipped to the intersection), on every trial of learning from a feasible start."""
    cautious_differs_from_fast = 0
    for cls in LAWS:
        for seed in range(20):
            L, phi, ys, lim = random_case(cls, seed)
            law = cls(L, phi=phi, deletion="every_other", limits=lim, form="sequential")
            fast = cls(L, phi=phi, deletion="every_other", limits=lim, form="sequential", path_feasible=False)
            r = np.zeros(L.p)
            for _ in range(6):
                z = L.Pz @ r + L.z_free
                e = ys - (L.P @ r + L.y_free)
                step = law.update(e, z).step
                expect = per_step_checked(L.Pz, law.target(e), lim.lower[0] - z, lim.upper[0] - z)
                np.testing.assert_allclose(step, expect, rtol=1e-12, atol=1e-15)
                f = fast.update(e, z)
                cautious_differs_from_fast += (not f.ok) or bool(np.max(np.abs(f.step - step)) > 1e-9)
                r = r + step
    assert cautious_differs_from_fast > 20  # the limits bind: the two readings do differ


# ----------------------------------------------------------------------------- the scenario


def learn_scenario(trials: int, **settings) -> list[float]:
    """Kept-sample RMS per trial, the core design against the sim_plant physics (in-process)."""
    design = build_design(IlcSettings.from_mapping(settings))
    rms = []
    for j, trial in enumerate(learn_on_the_plant(design, trials)):
        res = trial.result
        rms.append(design.learner.rms_kept(trial.error))
        assert res.peak_applied <= LIMIT * (1 + 1e-9), (j, res.peak_applied)
        assert res.peak_demanded <= LIMIT * (1 + 1e-9), (j, res.peak_demanded)
        assert trial.update.ok, (j, trial.update.message)
    return rms


@pytest.mark.parametrize("law", ["contraction", "isometry"])
def test_on_the_scenario_checked_is_within_10x_of_one_qp_and_the_cautious_reading_is_slow(law):
    trials = 15
    runs = {form: learn_scenario(trials, law=law, form=form) for form in FORMS}
    for form, rms in runs.items():
        assert all(b <= a * (1 + 1e-9) for a, b in pairwise(rms)), (form, rms)
    one, checked, cautious = runs["one_qp"][-1], runs["sequential_checked"][-1], runs["sequential"][-1]
    # measured after 15 trials: one_qp 8.8e-4 / 1.3e-4, checked 7.8e-4 / 1.3e-4 rad; cautious 0.94 of trial 0
    assert checked <= 10 * one, (checked, one)
    assert checked <= 1e-2 * runs["sequential_checked"][0]
    assert cautious >= 0.9 * runs["sequential"][0], runs["sequential"]
