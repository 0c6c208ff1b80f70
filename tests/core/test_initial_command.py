"""The first command of an infeasible trajectory (Fig. 3): the paper's way and the closest one.

The paper (Sec. VII, Fig. 3): the torque of the initial command (the desired trajectory) is
clipped to the limits and "using equation (31), the adjusted command producing these torques
can be computed" -- ``initial_command: paper``. This project's other way, ``closest``: the
feasible reference nearest to the desired one in the 2-norm (one QP). Checked here against
the sim_plant physics (the torque the adjusted command produces, simulated independently of
the lifting), across both formulations, and by what each start learns to.

Measured on this project's infeasible scenario (torque 140 N m wanted, +/-115 N m allowed):
RMS change of the command 0.171 rad (paper) and 0.0221 rad (closest); the kept-sample RMS
error settles at 0.02483 rad from either.
"""

from __future__ import annotations

import numpy as np
import pytest

from ilc_qp_ros.core.laws import Limits, clipped_torque_reference
from ilc_qp_ros.core.lifting import lift
from ilc_qp_ros.core.models import REFERENCE_PARAMS, reference_loop
from ilc_qp_ros.core.sparse import SparseLiftedModel
from ilc_qp_ros.design import build_design
from ilc_qp_ros.settings import IlcSettings, SettingsError
from sim_plant.params import PlantParams
from sim_plant.physics import Plant

from scenario import small_model

LIMIT = 115.0
INFEASIBLE = {"trajectory.peak_torque": 140.0}


def design(**settings):
    return build_design(IlcSettings.from_mapping({**INFEASIBLE, **settings}))


def rms(v: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.asarray(v) ** 2)))


def test_the_papers_command_produces_the_clipped_torque_on_the_plant():
    d = design(initial_command="paper")
    y_star = d.learner.y_desired
    # the torque the desired trajectory would produce as command (Fig. 3 green): the plant
    # without its limit (the loop stays linear; with the limit the clamped actuator changes q
    # and with it the controller's output)
    wanted = Plant(PlantParams(u_max=1e6, u_min=-1e6)).run_trial(y_star).demanded_torque[1:]
    assert wanted.max() > 144.0 and wanted.min() < -144.0          # measured: 144.4 N m
    plant = Plant(PlantParams())
    r = d.learner.initial_reference()
    got = plant.run_trial(r)
    np.testing.assert_allclose(got.demanded_torque[1:], np.clip(wanted, -LIMIT, LIMIT), rtol=0, atol=1e-9 * LIMIT)
    assert got.saturated_samples == 0 and got.peak_applied <= LIMIT * (1 + 1e-9)
    assert d.learner.projection.adjusted and d.learner.projection.desired_violation > 0.2
    assert rms(r - y_star) == pytest.approx(0.1706, rel=1e-3)


def test_closest_changes_the_command_less_and_both_settle_at_the_same_floor():
    trials = 8
    floors, changes = {}, {}
    for how in ("paper", "closest"):
        d = design(initial_command=how)
        learner = d.learner
        plant = Plant(PlantParams())
        r = learner.initial_reference()
        changes[how] = rms(r - learner.y_desired)
        for _ in range(trials):
            res = plant.run_trial(r)
            assert res.peak_demanded <= LIMIT * (1 + 1e-9)
            y, z = res.measured[1:], res.demanded_torque[1:]
            floor = learner.rms_kept(learner.error(y))
            r_next, result = learner.update(y, z)
            assert result.ok, result.message
            r = r_next
        floors[how] = floor
    assert changes["closest"] == pytest.approx(0.02212, rel=1e-3) and changes["paper"] > 7 * changes["closest"]
    assert floors["paper"] == pytest.approx(0.02483, rel=1e-3)
    assert floors["closest"] == pytest.approx(floors["paper"], rel=1e-6)


def test_the_sparse_formulation_gives_the_same_command():
    dense, sparse = design(initial_command="paper"), design(initial_command="paper", formulation="sparse")
    assert isinstance(sparse.model, SparseLiftedModel)
    a, b = dense.learner.initial_reference(), sparse.learner.initial_reference()
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-10 * np.max(np.abs(a)))


def test_a_feasible_command_is_kept_and_mimo_needs_square_pz():
    loop = reference_loop({**REFERENCE_PARAMS, "p": 100, "u_max": LIMIT, "u_min": -LIMIT})
    model = lift(loop, 100)
    r = np.full(100, 0.01)
    out = clipped_torque_reference(model, Limits.symmetric(LIMIT), r)
    assert out.ok and not out.adjusted
    np.testing.assert_array_equal(out.r, r)
    # MIMO, m = nz = 2: Pz block lower triangular, solved as a whole; the torque is the clipped one
    L = small_model(8, seed=5, m=2)
    r0 = 3.0 * np.random.default_rng(6).standard_normal(16)
    z0 = L.Pz @ r0 + L.z_free
    lim = Limits(lower=[-1.0, -2.0], upper=[1.0, 2.0])
    out = clipped_torque_reference(L, lim, r0)
    assert out.ok and out.adjusted
    np.testing.assert_allclose(L.Pz @ out.r + L.z_free, np.clip(z0, np.tile([-1.0, -2.0], 8), np.tile([1.0, 2.0], 8)),
                               atol=1e-12)


def test_a_rate_limit_the_clipped_torque_breaks_is_a_settings_error_naming_initial_command():
    # measured: the clipped torque changes by up to 941 N m/s; closest keeps the rate rows too
    with pytest.raises(SettingsError, match="initial_command") as err:
        design(initial_command="paper", rate_limit=800.0)
    assert "rate limit" in str(err.value)
    ok = design(initial_command="closest", rate_limit=800.0)
    z = ok.learner.projection.z_predicted
    assert np.max(np.abs(np.diff(np.r_[0.0, z]))) <= 800.0 * 0.01 * (1 + 1e-9)


def test_constrained_floor_is_the_exact_solution_of_its_qp():
    """``laws.constrained_floor`` (interior point + the backends' acceptance) against the exact active-set
    oracle on the same QP: min |D (y* - P r - y_free)|^2 + ridge |r|^2, |Pz r + z_free| <= 1, where the limits
    bind (the unconstrained optimum asks for up to several times the limit)."""
    from oracle_qp import exact_qp

    from ilc_qp_ros.core.deletion import Deletion
    from ilc_qp_ros.core.laws import constrained_floor

    L = small_model(p=16, seed=3)
    D = Deletion.every_other(L.p)
    y_star = np.sin(np.linspace(0.0, 3.0, L.p)) * 4.0
    A, b = D.rows(L.P), D.apply(y_star - L.y_free)
    free = np.linalg.lstsq(A, b, rcond=None)[0]
    assert np.max(np.abs(L.Pz @ free + L.z_free)) > 2.0  # the limits bind
    rms, r = constrained_floor(L, Limits(-1.0, 1.0), y_star, D)
    H = A.T @ A
    H = H + 1e-10 * np.max(np.diag(H)) * np.eye(L.p)
    x, _ = exact_qp(H, -(A.T @ b), L.Pz, -1.0 - L.z_free, 1.0 - L.z_free)
    def cost(v):
        return 0.5 * v @ H @ v - (A.T @ b) @ v

    # the same optimum (the last samples of r, which the kept outputs barely see, are fixed only by the ridge)
    assert cost(r) == pytest.approx(cost(x), rel=1e-10)
    np.testing.assert_allclose(r[:-2], x[:-2], rtol=0, atol=1e-8 * np.max(np.abs(x)))
    assert np.max(np.abs(L.Pz @ r + L.z_free)) <= 1.0 + 1e-9
    assert rms == pytest.approx(float(np.sqrt(np.mean((b - A @ x) ** 2))), rel=1e-9)
    assert rms < float(np.sqrt(np.mean(b**2)))  # and it is a floor below doing nothing
