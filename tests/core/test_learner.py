"""IterativeLearner on the lifted reference loop (core.lifting), model-only trials.

Trials are simulated with the lifted model itself, y_{j+1} = P r + y_free and
z_{j+1} = Pz r + z_free (saturation ignored): the runs against the sim_plant physics
belong to the end-to-end tests.
"""

from __future__ import annotations

import numpy as np
import pytest

from ilc_qp_ros.core import laws
from ilc_qp_ros.core.learner import IterativeLearner
from ilc_qp_ros.core.qp import QPResult
from ilc_qp_ros.core.trajectory import scaled

U_MAX = 115.0
#: |u| <= U_MAX and the paper's step bound |delta r| <= 1 rad
STEP_BOUNDED = laws.Limits.symmetric(U_MAX, step_bound=1.0)


@pytest.fixture(scope="module")
def model(reference_lifted):
    return reference_lifted


@pytest.fixture(scope="module")
def feasible(reference_trajectory):
    return reference_trajectory


def run(learner: IterativeLearner, trials: int, allow_failures: bool = False):
    """Model-only trials; returns RMS at kept samples per trial (0..trials) and max |z| per trial."""
    rms, zmax = [], []
    r = learner.reference
    for _ in range(trials + 1):
        y, z = learner.predict(r)
        rms.append(learner.rms_kept(learner.error(y)))
        zmax.append(float(np.max(np.abs(z))))
        r_next, res = learner.update(y, z)
        if allow_failures and not res.ok:
            assert r_next is None and res.step is None
            r_next = learner.reference            # the next trial repeats the last good one
        assert res.ok or allow_failures, res.message
        r = r_next
    return np.array(rms), np.array(zmax)


def test_independent_lifting_agrees_with_core_lifting(model):
    from scenario import reference_model

    mine = reference_model(100)
    np.testing.assert_allclose(model.P, mine.P, rtol=1e-10, atol=1e-12 * np.abs(mine.P).max())
    np.testing.assert_allclose(model.Pz, mine.Pz, rtol=1e-10, atol=1e-12 * np.abs(mine.Pz).max())
    assert model.z_names[0] in ("u", "torque") or model.nz == 1


def test_constrained_quadratic_cost_cuts_error_1000_fold_within_limits(model, feasible):
    law = laws.QuadraticCostILC(model, s=1e-4, deletion="every_other", limits=STEP_BOUNDED)
    learner = IterativeLearner(law, feasible.y_desired())
    # r0 = y* would demand ~118.6 N m: it is projected onto the limits first (Fig. 3)
    assert learner.projection is not None and learner.projection.adjusted
    rms, zmax = run(learner, 12)
    assert rms[12] <= 1e-3 * rms[0], rms
    assert np.all(zmax <= U_MAX * (1 + 1e-9)), zmax
    assert learner.j == 13 and learner.failures == 0


def test_unconstrained_law_drives_the_torque_past_the_limit(model, feasible):
    law = laws.QuadraticCostILC(model, s=1e-4, deletion="every_other")
    learner = IterativeLearner(law, feasible.y_desired())
    rms, zmax = run(learner, 6)
    assert rms[6] <= 1e-3 * rms[0]
    assert zmax.max() > U_MAX                      # Fig. 2, top: limits ignored


def test_infeasible_desired_converges_to_a_feasible_floor(model, feasible):
    too_much = scaled(feasible, 140.0 / U_MAX)
    law = laws.QuadraticCostILC(model, s=1e-4, deletion="every_other", limits=STEP_BOUNDED)
    learner = IterativeLearner(law, too_much.y_desired())
    pf = learner.projection
    assert pf.adjusted and pf.desired_violation > 0.15          # ~140 N m demanded
    np.testing.assert_allclose(learner.initial_reference(), pf.r)
    # At the floor the optimal step is ~0 with many limits active: a degenerate QP on which
    # OSQP may stop at its iteration limit; such trials return no step and repeat r_j.
    rms, zmax = run(learner, 12, allow_failures=True)
    assert learner.j >= 2
    assert np.all(zmax <= U_MAX * (1 + 1e-9))
    assert rms[-1] > 1e-4 * rms[0]                                # a non-zero floor ...
    assert rms[-1] <= rms[2] * (1 + 1e-9)                         # ... no higher than after trial 2
    assert abs(rms[-1] - rms[-2]) <= 1e-3 * rms[-1]              # settled


@pytest.mark.parametrize("cls,phi", [(laws.ContractionMappingILC, 2.0), (laws.PartialIsometryILC, 1.0)])
def test_section_vi_laws_in_the_learner(model, feasible, cls, phi):
    law = cls(model, phi=phi, deletion="every_other", limits=laws.Limits.symmetric(U_MAX), form="one_qp")
    learner = IterativeLearner(law, feasible.y_desired())
    rms, zmax = run(learner, 10)
    assert np.all(np.diff(rms) < 0) and np.all(zmax <= U_MAX * (1 + 1e-9))


class _FailingSolver:
    name = "failing"

    def setup(self, H, A, l, u):
        pass

    def solve(self, g, l=None, u=None):
        return QPResult(None, None, "maximum iterations reached", False)


def test_failed_update_keeps_the_last_good_reference(model, feasible):
    law = laws.QuadraticCostILC(model, s=1e-4, deletion="every_other", limits=laws.Limits.symmetric(U_MAX),
                           solver=_FailingSolver())
    learner = IterativeLearner(law, feasible.y_desired())
    r0 = learner.reference
    y, z = learner.predict()
    r_next, res = learner.update(y, z)
    assert r_next is None and not res.ok and res.status == laws.UpdateStatus.SOLVER_FAILED
    np.testing.assert_array_equal(learner.reference, r0)
    assert learner.j == 0 and learner.trials_seen == 1 and learner.failures == 1


def test_z_defaults_to_the_model_prediction_and_inputs_are_checked(model, feasible):
    lim = laws.Limits.symmetric(U_MAX)
    a = IterativeLearner(laws.QuadraticCostILC(model, s=1e-4, deletion="every_other", limits=lim), feasible.y_desired())
    b = IterativeLearner(laws.QuadraticCostILC(model, s=1e-4, deletion="every_other", limits=lim), feasible.y_desired())
    y, z = a.predict()
    ra, _ = a.update(y, z)
    rb, _ = b.update(y)
    np.testing.assert_allclose(ra, rb, rtol=1e-9, atol=1e-12)
    with pytest.raises(laws.LawInputError, match="y_measured has shape"):
        a.update(np.zeros(99))
    with pytest.raises(laws.LawInputError, match="y_desired"):
        IterativeLearner(a.law, np.zeros(3))
    free = IterativeLearner(laws.QuadraticCostILC(model, s=1e-4, deletion="every_other"), feasible.y_desired(),
                            r_initial=np.zeros(100))
    assert free.projection is None
    np.testing.assert_array_equal(free.initial_reference(), np.zeros(100))
