"""Learning without an exact model (``core.identified_learner``), ROS-free, against the simulated plant.

The design is the node's (``design.build_design`` with ``model_source: identified``); the
plant integrates its own continuous-time dynamics and clamps its actuator. Checked: the
identification budget (3 probing trials), the error against the true plant's exact-model
learning, no clamped sample, the guarantee (every published learning reference's torque,
as the identified model in force predicts it, inside the limits less the back-off), the
prediction errors on the diagnostics, automatic deletion, and the bad-data paths (NaN, a
saturated probe, too little excitation, a plant that changes), each keeping the last
trusted model.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from ilc_qp_ros.core.deletion import Deletion
from ilc_qp_ros.core.identified_learner import IdentifiedLearner
from ilc_qp_ros.core.laws import Limits, QuadraticCostILC
from ilc_qp_ros.core.learner import IterativeLearner
from ilc_qp_ros.core.lifting import lift
from ilc_qp_ros.core.models import reference_loop
from ilc_qp_ros.design import build_design
from ilc_qp_ros.settings import IlcSettings, SettingsError
from sim_plant.params import PlantParams
from sim_plant.physics import simulate_trial

LIMIT = 115.0
P = 100
#: Where the exact model tracks (its error after 8 trials 1e-9 or less), the identified model gets to 1e-9 to
#: 5e-8 rad in as many trials (bench/identification.json): the back-off of the first learning steps leaves errors
#: in the slow directions of P_D (singular values near sqrt(s)), which the law removes at its own slow rate.
ABOUT_ZERO = 1e-7
#: The benchmark's "about 0" (bench/identification.py, TRACKABLE), rad.
TRACKABLE = 1e-8


def _kept(e):
    return float(np.sqrt(np.mean(Deletion.every_other(P).apply(e) ** 2)))


def _learner(**settings) -> IdentifiedLearner:
    design = build_design(IlcSettings.from_mapping({"model_source": "identified", **settings}))
    assert design.identified
    return design.learner


def _observe(learner: IdentifiedLearner, res, y=None):
    y = res.measured[1:] if y is None else y
    return learner.observe(y, res.applied_torque[1:], res.saturated,
                           reset=np.array([res.measured[0], res.applied_torque[0]]),
                           applied=res.applied_torque[:, None])


def _run(learner: IdentifiedLearner, plant: PlantParams, learning: int, *, check=None, max_trials=30):
    """Run until ``learning`` learning trials; rows per trial. ``check(learner)`` runs before each trial."""
    rows = []
    r = learner.initial_reference()
    while sum(row["phase"] == "learning" for row in rows) < learning and len(rows) < max_trials:
        if check is not None:
            check(learner, r)
        res = simulate_trial(plant, r)
        phase = learner.phase
        out = _observe(learner, res)
        rows.append({"phase": phase, "rms": _kept(learner.y_desired - res.measured[1:]), "sat": res.saturated_samples,
                     "demanded": res.peak_demanded, "out": out})
        r = out.reference
    return rows


def _guarantee(learner: IdentifiedLearner, r: np.ndarray) -> None:
    """Every learning reference: the identified model in force puts its torque inside the limits less the back-off."""
    if learner.phase != "learning":
        return
    pend = learner.prediction
    _, z = learner.model.predict(r)
    assert np.array_equal(z, pend.z)
    budget = np.broadcast_to(np.asarray(pend.budget_z, float), z.shape) + learner.clamp_backoff
    assert np.all(np.abs(z) + budget <= LIMIT * (1 + 1e-9)), np.max(np.abs(z) + budget)


def _exact(plant: PlantParams, y_star: np.ndarray, trials: int) -> list[float]:
    keys = {k: getattr(plant, k) for k in ("I", "b", "tau", "Kp", "Kv", "Kd", "Ki", "T", "controller")}
    law = QuadraticCostILC(lift(reference_loop(keys), P), s=IlcSettings().s, deletion="every_other",
                           limits=Limits(-LIMIT, LIMIT),
                           dt=plant.T, warn_sampled_zero=False)
    learner = IterativeLearner(law, y_star, dt=plant.T)
    r, out = learner.initial_reference(), []
    for _ in range(trials):
        res = simulate_trial(plant, r)
        out.append(_kept(y_star - res.position[1:]))
        r_next, _ = learner.update(res.position[1:], None)
        r = r_next if r_next is not None else r
    return out


@pytest.mark.parametrize("prior, plant", [
    ("none", {}),
    ("nominal", {"I": 12.5, "b": 0.75, "tau": 0.026, "Kp": 800.0, "Kv": 0.168}),
    ("nominal", {"controller": "pd", "Kd": 140.0}),
    ("nominal", {"controller": "pid", "Kd": 140.0, "Ki": 2000.0}),
], ids=["no model, nominal plant", "nominal prior, five parameters off", "nominal prior, PD plant",
        "nominal prior, PID plant"])
def test_identifies_in_3_trials_and_learns_as_the_exact_model_does_without_clamping(prior, plant):
    params = PlantParams().replace(**plant)
    learner = _learner(**{"identification.prior": prior})
    rows = _run(learner, params, 8, check=_guarantee)
    probes = [r for r in rows if r["phase"] == "identification"]
    learning = [r for r in rows if r["phase"] == "learning"]
    assert len(probes) == 3 and len(learning) == 8
    assert all(r["sat"] == 0 for r in rows), [r["sat"] for r in rows]
    assert max(r["demanded"] for r in probes) < 0.5 * LIMIT  # the probes stay well inside the linear range
    exact = _exact(params, learner.y_desired, 8)
    # within 2x of the exact model's error; where that is about 0, within ABOUT_ZERO
    assert learning[-1]["rms"] <= 2.0 * max(exact[-1], ABOUT_ZERO), (learning[-1]["rms"], exact[-1])
    assert learning[-1]["rms"] < 1e-6 * learning[0]["rms"] or exact[-1] > 1e-3  # learnt, or at an infeasible floor
    # the diagnostics of every learning trial: prediction errors and the back-off
    for r in learning:
        v = r["out"].values
        assert v["phase"] == "learning" and math.isfinite(float(v["prediction_error_z_max"]))
        assert float(v["prediction_error_y_max"]) >= 0 and float(v["backoff"]) >= 0
    ident = probes[-1]["out"]
    assert ident.status == "identified" and ident.values["deletion"] == "every_other"  # the zero near -3.31
    assert int(ident.values["model_zeros_outside"]) >= 1 and learner.deletion.n_kept == P // 2


def test_the_spread_back_off_covers_the_step_taken_and_never_exceeds_half_the_last_change():
    """b = kappa (mu + rho D / 2) + b_floor with D the last change, or, where the step solved again under
    kappa (mu + rho D') + b_floor (D' twice the first step's largest torque change) stays within D', that
    smaller b: then rho times the step's own largest torque change is covered. rho is the trust ratio in
    force for the step (``trust_ratio_z_next``: the measured one, or carried over to the refined model)."""
    import ilc_qp_ros.core.identified_learner as IL

    learner = _learner(**{"identification.prior": "none"})
    kappa = learner.config.backoff_gain
    r = learner.initial_reference()
    smaller = 0
    for _ in range(12):
        res = simulate_trial(PlantParams(), r)
        phase = learner.phase
        out = _observe(learner, res)
        if phase == "learning" and out.status == "ok":
            v = out.values
            b, mu, rho = float(v["backoff_next"]), float(v["misfit_z"]), float(v["trust_ratio_z_next"])
            assert rho <= float(v["trust_ratio_z"]) * (1 + 1e-12)  # a carry-over only lowers it
            floor = (IL.BACKOFF_FLOOR_FLAGGED if learner.flagged else IL.BACKOFF_FLOOR) * LIMIT
            cap = IL.SPREAD_CAP * learner.margin
            rule = kappa * (mu + min(rho * 0.5 * learner._change["z"], cap)) + floor
            assert b <= rule * (1 + 1e-12), (b, rule)
            if b < rule * (1 - 1e-9):
                smaller += 1
                dz = float(np.max(np.abs(learner.model.Pz @ (out.reference - r))))
                assert kappa * (mu + min(rho * dz, cap)) + floor <= b * (1 + 1e-9), (dz, b)
        r = out.reference
    assert smaller >= 2  # the rule is used, not only stated


def test_an_exact_prior_learns_as_the_exact_model_does():
    """The nominal prior on the nominal plant: the identified model is as good as exact, the relative guard
    vanishes (below MIN_RELATIVE: one guard signal per torque, not two parallel ones the QP cannot refine),
    and every update is solved."""
    learner = _learner(**{"identification.prior": "nominal"})
    rows = _run(learner, PlantParams(), 6, check=_guarantee)
    learning = [r for r in rows if r["phase"] == "learning"]
    assert [r["out"].status for r in learning] == ["ok"] * 6, [r["out"].message for r in learning]
    assert float(learning[-1]["out"].values["backoff_relative_next"]) == 0.0
    exact = _exact(PlantParams(), learner.y_desired, 6)
    assert learning[-1]["rms"] <= 2.0 * exact[-1], (learning[-1]["rms"], exact[-1])


def test_prediction_errors_are_those_of_the_model_in_force():
    learner = _learner(**{"identification.prior": "nominal"})
    params = PlantParams(I=12.0)
    r = learner.initial_reference()
    for _ in range(4):
        pred = learner.prediction
        res = simulate_trial(params, r)
        out = _observe(learner, res)
        if pred.z is not None:
            assert float(out.values["prediction_error_z_max"]) == pytest.approx(
                float(np.max(np.abs(res.applied_torque[1:] - pred.z))), rel=1e-12)
            assert float(out.values["prediction_error_y_rms"]) == pytest.approx(
                float(np.sqrt(np.mean((res.measured[1:] - pred.y) ** 2))), rel=1e-12)
        r = out.reference


def test_a_record_with_nan_is_rejected_and_the_model_and_reference_are_kept():
    learner = _learner()
    params = PlantParams(I=11.0)
    rows = _run(learner, params, 2)
    model, r = learner.model, learner.reference
    res = simulate_trial(params, r)
    y = res.measured[1:].copy()
    y[17] = np.nan
    out = _observe(learner, res, y=y)
    assert out.status == "rejected" and out.level == 1 and "non-finite" in out.message
    assert np.array_equal(out.reference, r) and learner.model is model
    out = _observe(learner, simulate_trial(params, r))  # the repeat is learned from as usual
    assert out.status in ("ok", "ok_shrunk") and len(rows) == 5


def test_a_saturated_probe_is_repeated_at_half_the_amplitude():
    """No model: a stiff loop (Kp 10x) saturates the first probe of the stated 2 % amplitude."""
    learner = _learner(**{"identification.prior": "none", "identification.probe_start": 0.2})
    params = PlantParams(Kp=10000.0, Kv=0.05)
    g0 = learner.probe_gain
    res = simulate_trial(params, learner.initial_reference())
    assert res.saturated_samples > 0
    out = _observe(learner, res)
    assert out.status == "probe_rejected" and "saturated" in out.message and learner.probe_gain == 0.5 * g0
    assert learner.identifier is None or not learner.identifier.trials  # nothing entered the model
    rows = _run(learner, params, 3)
    assert learner.phase == "learning" and learner.identifications == 1
    assert sum(r["phase"] == "identification" for r in rows) <= 5


def test_too_little_excitation_is_said_and_the_probe_repeated_larger():
    learner = _learner(**{"identification.prior": "none", "identification.probe_start": 1e-5})
    res = simulate_trial(PlantParams(), learner.initial_reference())
    out = _observe(learner, res)
    assert out.status == "probe_rejected" and "too little excitation" in out.message
    assert learner.probe_gain == pytest.approx(1e-4)  # 10x at most per repeat


def test_a_plant_that_changes_is_detected_the_model_kept_and_identified_again():
    learner = _learner(**{"identification.prior": "nominal"})
    params = PlantParams()
    _run(learner, params, 4)
    assert learner.within_budget >= 2 and learner.phase == "learning"
    kept_model = learner.model
    changed = PlantParams(I=14.0, tau=0.03)  # the plant changes between two trials
    res = simulate_trial(changed, learner.reference)
    out = _observe(learner, res)
    assert out.status == "plant_changed" and "may have changed" in out.message
    assert learner.model is kept_model  # the suspicious trial did not enter the model
    res = simulate_trial(changed, out.reference)  # the last well-predicted reference, run again
    out = _observe(learner, res)
    assert out.status == "reidentify" and learner.phase == "identification"
    rows = _run(learner, changed, 2)
    assert learner.identifications == 2 and learner.phase == "learning"
    assert [r["phase"] for r in rows] == ["identification"] * 3 + ["learning"] * 2
    assert rows[-1]["rms"] < 0.5 * rows[-2]["rms"]  # learning again (the heavier plant's floor is ~0.1 rad)


def test_a_one_off_disturbance_is_not_a_plant_change():
    learner = _learner(**{"identification.prior": "nominal"})
    params = PlantParams()
    _run(learner, params, 4)
    res = simulate_trial(PlantParams(I=14.0), learner.reference)  # one odd trial
    assert _observe(learner, res).status == "plant_changed"
    out = _observe(learner, simulate_trial(params, learner.reference))  # the repeat is predicted: no change
    assert out.status != "reidentify" and learner.phase == "learning"
    assert out.values["identification"] == "no plant change"


def test_deletion_auto_keeps_every_sample_when_the_identified_model_has_no_zero_outside():
    """A loop whose r -> y has no finite zero (x+ = 0.9 x + 0.1 u, u+ = 0.5 u + 0.5 w, w = K (r - x), K = 1):
    deletion auto keeps every sample; the reference loop's own zero near -3.31 gives every_other (above)."""
    from ilc_qp_ros.core.lifting import sampled_zeros
    from ilc_qp_ros.core.models import ClosedLoop, StateSpace

    K = 1.0
    A = np.array([[0.9, 0.1], [-0.5 * K, 0.5]])
    loop = ClosedLoop(StateSpace(A, [[0.0], [0.5 * K]], [[1.0, 0.0], [0.0, 1.0]], np.zeros((2, 1)), 0.01), 1, 1, ("u",))
    assert sampled_zeros(loop).size == 0
    plant = lift(loop, P)
    y_star = np.sin(np.linspace(0, np.pi, P)) ** 2
    learner = IdentifiedLearner(
        y_star, p=P, m=1, ny=1, nz=1, torque_limits=(-LIMIT, LIMIT), law_limits=Limits(-LIMIT, LIMIT), dt=0.01,
        law_factory=lambda m, lim, d: QuadraticCostILC(m, s=1e-4, deletion=d, limits=lim, warn_sampled_zero=False))
    r = learner.initial_reference()
    while learner.phase == "identification":
        y, z = plant.predict(r)
        r = learner.observe(y, z, None, reset=np.zeros(2)).reference
    assert learner.deletion.is_identity and learner.realization is not None and learner.realization.outside.size == 0
    y, z = plant.predict(r)
    out = learner.observe(y, z, None)
    assert out.status == "ok" and _kept(y_star - plant.predict(out.reference)[0]) < 1e-2 * _kept(y_star - y)


def test_settings_refuse_what_the_identified_mode_does_not_support(tmp_path):
    with pytest.raises(SettingsError, match="state_file"):
        IlcSettings.from_mapping({"model_source": "identified", "state_file": str(tmp_path / "s.npz")})
    with pytest.raises(SettingsError, match="condensed"):
        IlcSettings.from_mapping({"model_source": "identified", "formulation": "sparse"})
    with pytest.raises(SettingsError, match="torque_base"):
        IlcSettings.from_mapping({"model_source": "identified", "torque_base": "measured"})
    with pytest.raises(SettingsError, match="initial_command"):
        IlcSettings.from_mapping({"model_source": "identified", "initial_command": "paper"})


def test_the_trust_ratio_carries_over_to_the_refined_model_where_the_posterior_has_earned_it():
    """A plant that rides the limit (Kp -30 %): the first learning steps' trust ratio is carried over to the
    refined model by the shrink of its posterior spread (trust_ratio_z_next below the measured one), the
    carried budget still covers every next trial (within budget, no clamped sample), and the error gets
    within 2x of max(the exact model's, about 0) in 10 learning trials. Coulomb friction (a nonlinearity the
    posterior does not hold): never carried over."""
    params = PlantParams().replace(Kp=700.0)
    learner = _learner(**{"identification.prior": "nominal"})
    rows = _run(learner, params, 10, check=_guarantee)
    learning = [r for r in rows if r["phase"] == "learning"]
    assert all(r["sat"] == 0 for r in rows), [r["sat"] for r in rows]
    v = [r["out"].values for r in learning]
    assert float(v[0]["trust_ratio_z_next"]) < 0.5 * float(v[0]["trust_ratio_z"]), v[0]
    assert all(x["within_budget"] == "true" for x in v[1:]), [x["within_budget"] for x in v]
    exact = _exact(params, learner.y_desired, 10)
    assert learning[-1]["rms"] <= 2.0 * max(exact[-1], TRACKABLE), (learning[-1]["rms"], exact[-1])

    friction = _learner(**{"identification.prior": "nominal"})
    rows = _run(friction, PlantParams().replace(coulomb_friction=5.0), 4)
    learning = [r for r in rows if r["phase"] == "learning" and r["out"].status == "ok"]
    assert learning and all(r["out"].values["trust_ratio_z_next"] == r["out"].values["trust_ratio_z"]
                            for r in learning)
