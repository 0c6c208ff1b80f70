"""Grey-box identification of the arm (ilc_qp_ros.arm_identification; issues 15, 16).

Independent checks: the arm's own rigid-body dynamics (sim_plant.arm.Dynamics) for the
regressor; the true plant's base parameters (from its physical parameters) for the estimator;
the plant itself, run trial by trial, for learning with the identified model.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from ilc_qp_ros.arm_identification import (
    ArmIdentificationError,
    ArmRecord,
    IdentifiedArmLearner,
    base_names,
    base_parameters,
    identify_arm,
    realize,
    regressor,
    relative_error,
)
from ilc_qp_ros.design import build_design
from ilc_qp_ros.settings import IlcSettings, SettingsError
from ilc_qp_ros_msgs_py.fields import unwrap_params_file
from sim_plant.arm import ArmParams, ArmPlant, Dynamics, load_params, simulate_arm

REPO = Path(__file__).resolve().parents[2]
SEARCH = (REPO / "ilc_qp_ros" / "config", REPO / "sim_plant" / "config")
NOMINAL = load_params(REPO / "sim_plant" / "config" / "two_link.yaml")


def off_nominal(arm: ArmParams) -> ArmParams:
    """The two-link arm off its file by tens of percent: masses -20 %, upper arm -10 %, centres of mass
    -16 % / -15 %, inertias about them -14 % / -52 %, friction +30 %."""
    m, length, com = (16.0, 8.0), (0.9, 0.8), (0.42, 0.34)
    inertia = (m[0] * length[0] ** 2 / 12 * 1.2, m[1] * length[1] ** 2 / 12 * 0.8)
    return arm.replace(mass=m, length=length, com=com, inertia=inertia, b=(1.3, 0.65))


def scenario_settings(**changes) -> IlcSettings:
    values = unwrap_params_file(yaml.safe_load((REPO / "ilc_qp_ros" / "config" / "two-link.yaml").read_text()),
                                ValueError)
    values.update(changes)
    return IlcSettings.from_mapping(values)


def random_arm(rng: np.random.Generator, n: int, gravity: float) -> ArmParams:
    length = rng.uniform(0.5, 1.2, n)
    m = rng.uniform(2.0, 20.0, n)
    return ArmParams(links=n, joint_names=tuple(f"j{i}" for i in range(n)), mass=tuple(m), length=tuple(length),
                     com=tuple(length * rng.uniform(0.2, 0.8, n)),
                     inertia=tuple(m * length**2 * rng.uniform(0.03, 0.2, n)),
                     gravity=gravity, b=tuple(rng.uniform(0.1, 2.0, n)), tau=(0.02,) * n, u_max=(500.0,) * n,
                     u_min=(-500.0,) * n, controller=("p_rate",) * n, Kp=(2000.0,) * n, Kv=(0.14,) * n,
                     Kd=(0.0,) * n, Ki=(0.0,) * n, q0=(0.0,) * n, qd0=(0.0,) * n, u0=(0.0,) * n, p=60, substeps=20)


@pytest.mark.parametrize("n,gravity", [(2, 0.0), (3, 9.81)])
def test_regressor_times_base_parameters_is_the_arms_inverse_dynamics(n, gravity):
    rng = np.random.default_rng(n)
    arm = random_arm(rng, n, gravity)
    q, qd, u = rng.normal(size=(3, 50, n))
    qdd = Dynamics(arm).accel(q, qd, u)
    Y = regressor(arm, q, qd, qdd)
    assert Y.shape == (50, n, len(base_names(arm)))
    np.testing.assert_allclose(Y @ base_parameters(arm), u, rtol=0, atol=1e-11 * np.max(np.abs(u)))


@pytest.mark.parametrize("n,gravity", [(2, 0.0), (2, 9.81), (3, 9.81)])
def test_realize_gives_an_arm_with_the_base_parameters(n, gravity):
    rng = np.random.default_rng(10 + n)
    truth, nominal = random_arm(rng, n, gravity), random_arm(rng, n, gravity)
    arm = realize(base_parameters(truth), nominal)
    assert np.max(relative_error(base_parameters(arm), base_parameters(truth))) <= 1e-9
    assert arm.controller == nominal.controller and arm.tau == nominal.tau and arm.gravity == gravity
    bad = base_parameters(truth)
    bad[0] = -1.0  # a negative inertia about the first joint
    with pytest.raises(ArmIdentificationError, match="no physical arm"):
        realize(bad, nominal)


def test_identify_recovers_the_base_parameters_of_an_off_nominal_arm():
    """One trial of the off-nominal two-link arm under the probe (its file's first reference, scaled 0.3):
    the equation-error stage within 20 %, the output-error fit to 1e-9 of every base parameter, while the
    file is off by 23-68 %."""
    design = build_design(scenario_settings(model_source="identified"), search=SEARCH)
    learner = design.learner
    assert isinstance(learner, IdentifiedArmLearner)
    truth = off_nominal(NOMINAL)
    r = learner.initial_reference().reshape(NOMINAL.p, 2)
    run = simulate_arm(truth, r)
    ident = identify_arm(NOMINAL, [ArmRecord.checked(NOMINAL, r, run.measured, run.applied_torque)])
    beta = base_parameters(truth)
    assert np.min(relative_error(base_parameters(NOMINAL), beta)) >= 0.2
    assert np.max(relative_error(ident.beta_equation, beta)) <= 0.2
    assert np.max(relative_error(ident.beta, beta)) <= 1e-9, dict(zip(ident.names, ident.beta, strict=True))
    assert np.max(relative_error(base_parameters(ident.params), beta)) <= 1e-9
    # the identified arm reproduces the trial (an independent simulation of the realised parameters)
    again = simulate_arm(ident.params, r)
    assert np.max(np.abs(again.applied_torque - run.applied_torque)) <= 1e-9 * 140.0


def test_identify_with_gravity_and_a_clamped_trial():
    """Gravity on (its moments are base parameters too) and a trial that hits the clamp: the fit simulates
    the clamps it saw and still recovers every base parameter."""
    nominal = NOMINAL.replace(gravity=9.81, p=60, u_max=(400.0, 120.0), u_min=(-400.0, -120.0))
    truth = off_nominal(nominal).replace(u_max=(260.0, 120.0), u_min=(-260.0, -120.0))
    t = np.arange(nominal.p) * nominal.T
    r = np.column_stack([1.2 * np.sin(2 * np.pi * t / 0.6), -0.8 * np.sin(2 * np.pi * t / 0.4)])
    run = simulate_arm(truth, r)
    assert run.saturated_samples > 0
    ident = identify_arm(nominal.replace(u_max=truth.u_max, u_min=truth.u_min),
                         [ArmRecord.checked(nominal, r, run.measured, run.applied_torque)])
    assert np.max(relative_error(ident.beta, base_parameters(truth))) <= 1e-8, \
        dict(zip(ident.names, ident.beta, strict=True))


def test_records_that_cannot_identify_are_refused():
    r = np.zeros((NOMINAL.p, 2))
    run = simulate_arm(NOMINAL, r)
    with pytest.raises(ArmIdentificationError, match="excite"):  # at rest: nothing to fit
        identify_arm(NOMINAL, [ArmRecord.checked(NOMINAL, r, run.measured, run.applied_torque)])
    q = run.measured.copy()
    q[5, 1] = np.nan
    with pytest.raises(ArmIdentificationError, match="non-finite"):
        ArmRecord.checked(NOMINAL, r, q, run.applied_torque)
    with pytest.raises(ArmIdentificationError, match="no record"):
        identify_arm(NOMINAL, [])


def test_design_settings_of_the_identified_arm():
    with pytest.raises(SettingsError) as exc:
        build_design(scenario_settings(model_source="identified", identification={"prior": "none"}), search=SEARCH)
    assert exc.value.name == "identification.prior"


def test_learning_with_the_identified_arm_meets_the_two_link_targets():
    """The two-link scenario on the off-nominal arm, 12 trials (the probe included): the kept error falls more
    than 1,000-fold from the probe and from the first learning trial, no trial has a clamped sample, and the
    identified model predicts every learning trial's torque to 1e-8 of the limits; the nominal model on the
    same plant clamps samples in every trial after the first and stalls above 1e-3 rad."""
    truth = off_nominal(NOMINAL)
    design = build_design(scenario_settings(model_source="identified"), search=SEARCH)
    learner = design.learner
    assert isinstance(learner, IdentifiedArmLearner) and learner.phase == "probing"
    plant = ArmPlant(truth)
    r = learner.initial_reference()
    kept, clamped = [], []
    for j in range(12):
        run = plant.run_trial(r)
        clamped.append(run.saturated_samples)
        kept.append(learner.rms_kept(learner.error(run.measured[1:].reshape(-1))))
        if j == 1:  # a bad record: refused, the model and the reference kept
            bad = run.applied_torque.copy()
            bad[3, 0] = np.nan
            again, result = learner.update(run.measured[1:].reshape(-1), applied=bad)
            assert again is None and "non-finite" in result.message and learner.j == 1
        r_next, result = learner.update(run.measured[1:].reshape(-1), applied=run.applied_torque)
        assert r_next is not None, (j, result.message)
        if j > 0:
            assert np.max(learner.prediction_error / np.asarray(NOMINAL.u_max)) <= 1e-8, learner.prediction_error
        r = r_next
    assert learner.phase == "learning" and learner.refits == 0
    assert np.max(relative_error(learner.identification.beta, base_parameters(truth))) <= 1e-9
    assert clamped == [0] * 12, clamped
    assert kept[-1] <= 1e-3 * kept[0] and kept[-1] <= 1e-3 * kept[1], kept
    assert np.all(np.max(np.abs(run.applied_torque), axis=0) <= np.asarray(NOMINAL.u_max))

    nominal = build_design(scenario_settings(), search=SEARCH).learner
    r = nominal.initial_reference()
    plant = ArmPlant(truth)
    kept_nominal, clamped_nominal = [], []
    for _ in range(4):
        run = plant.run_trial(r)
        clamped_nominal.append(run.saturated_samples)
        kept_nominal.append(nominal.rms_kept(nominal.error(run.measured[1:].reshape(-1))))
        r, _ = nominal.update(run.measured[1:].reshape(-1))
    assert min(clamped_nominal[1:]) > 0 and kept_nominal[-1] > 1e-3, (clamped_nominal, kept_nominal)
