"""The ILC of the two-link arm in-process (issue 16): the desired move, per-joint settings, learning.

Independent checks: the one-link optimal rotation (core.trajectory.optimal_rotation, a single
QP on the exact linear model) for the several-joint design reduced to one joint; the arm's own
simulation (sim_plant.arm) of every reference the learner publishes, and of the scenario's
trajectory file; the plant run trial by trial from the design's references.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from ilc_qp_ros.arm import LIMIT_MARGIN, ArmModel, desired_move
from ilc_qp_ros.core.trajectory import from_arm_file, optimal_rotation
from ilc_qp_ros.design import build_design
from ilc_qp_ros.settings import IlcSettings, SettingsError
from ilc_qp_ros.supervisor import Supervisor
from ilc_qp_ros_msgs_py.fields import unwrap_params_file
from sim_plant.arm import ArmParams, ArmPlant, load_params, simulate_arm

REPO = Path(__file__).resolve().parents[2]
SEARCH = (REPO / "ilc_qp_ros" / "config", REPO / "sim_plant" / "config")
TWO_LINK = REPO / "sim_plant" / "config" / "two_link.yaml"
MOVE = REPO / "ilc_qp_ros" / "config" / "two_link_move.csv"


def scenario_settings(**changes) -> IlcSettings:
    values = unwrap_params_file(yaml.safe_load((REPO / "ilc_qp_ros" / "config" / "two-link.yaml").read_text()),
                                ValueError)
    values.update(changes)
    return IlcSettings.from_mapping(values)


# ------------------------------------------------------------------ the desired move


def test_optimal_move_of_one_link_is_the_optimal_rotation():
    """One joint, direction 1: the sequential QPs on the arm's map solve the one-link problem of Sec. VII."""
    I, b, tau, u_max = 10.0, 1.0, 0.02, 115.0
    arm = ArmParams(links=1, joint_names=("joint1",), mass=(1.0,), length=(1.0,), com=(0.0,), inertia=(I,), b=(b,),
                    tau=(tau,), u_max=(u_max,), u_min=(-u_max,), controller=("p_rate",), Kp=(1000.0,), Kv=(0.14,),
                    Kd=(0.0,), Ki=(0.0,), q0=(0.0,), qd0=(0.0,), u0=(0.0,))
    move = desired_move(arm, direction=np.ones(1), u_max=np.array([u_max]), u_min=np.array([-u_max]))
    ref = optimal_rotation(I, b, tau, arm.T, arm.p, u_max)
    assert move.info["status"] == "converged"
    # RK4 (the arm) against the exact ZOH (the one-link model): the same optimum to RK4's truncation
    assert abs(move.info["alpha"] - ref.info["rotation"]) <= 1e-7 * ref.info["rotation"]
    assert np.max(np.abs(move.q[:, 0] - ref.q)) <= 1e-6 * np.max(np.abs(ref.q))
    assert np.max(np.abs(move.u[:, 0] - ref.u)) <= 1e-5 * u_max


def test_the_scenario_file_is_the_two_link_optimal_move():
    """two_link_move.csv is what tools/arm_move.py designs: exactly feasible for the arm, at rest at both
    ends, riding both joints' limits."""
    arm = load_params(TWO_LINK)
    traj = from_arm_file(MOVE, arm.T, arm.joint_names, arm.p)
    limits = np.array(arm.u_max)
    assert np.max(np.abs(traj.u) / limits) <= 1.0 + 1e-12
    at = (np.abs(traj.u[1:]) >= 0.995 * limits).sum(axis=0)
    assert at[0] >= 30 and at[1] >= 20, at
    assert np.max(np.abs(traj.qd[[0, -1]])) < 1e-9 and np.max(np.abs(traj.u[[0, -1]])) < 1e-9
    np.testing.assert_allclose(traj.q[-1], [2.576085, -2.576085], rtol=1e-6)
    # the arm, under the reference that inverts its controllers for the file's torque, reproduces the file
    model = ArmModel(arm)
    run = simulate_arm(arm, model.reference_for(traj))
    assert run.saturated_samples == 0
    assert np.max(np.abs(run.position - traj.q)) <= 1e-12 * np.max(np.abs(traj.q))
    assert np.max(np.abs(run.applied_torque - traj.u)) <= 1e-9 * limits.max()
    # and the file is the design's output
    design = desired_move(arm, direction=np.array([1.0, -1.0]), u_max=limits, u_min=np.array(arm.u_min))
    assert np.max(np.abs(design.q - traj.q)) <= 1e-9 * np.max(np.abs(traj.q))
    assert np.max(np.abs(design.u - traj.u)) <= 1e-7 * limits.max()


# ------------------------------------------------------------------ settings


@pytest.mark.parametrize("change,name,text", [
    ({"u_max": [140.0, 40.0, 10.0]}, "u_max", "3 entries for 2 joint"),
    ({"s": [1e-6, 1e-6, 1e-6]}, "s", "3 entries for 2 joint"),
    ({"deletion": ["every_other", "none", "none"]}, "deletion", "3 entries"),
    ({"u_min": [-140.0, 50.0], "u_max": [140.0, 40.0]}, "u_min", "below u_max"),
    ({"u_max": [140.0, -5.0], "u_min": [-140.0, -40.0]}, "u_max", "must contain 0"),
    ({"law": "contraction"}, "law", "quadratic_cost only"),
    ({"initial_command": "paper"}, "initial_command", "closest"),
    ({"trajectory": {"kind": "optimal_rotation"}}, "trajectory.kind", "optimal_move"),
    ({"trajectory": {"kind": "optimal_move", "direction": [1.0]}}, "trajectory.direction", "1 entries for 2"),
    ({"trajectory": {"kind": "file", "file": "nowhere.csv"}}, "trajectory.file", "no such file"),
])
def test_per_joint_settings_are_checked_against_the_arm(change, name, text):
    with pytest.raises(SettingsError, match=text) as exc:
        build_design(scenario_settings(**change), search=SEARCH)
    assert exc.value.name == name


def test_per_joint_settings_take_one_value_or_one_per_joint():
    s = IlcSettings.from_mapping({"s": [2e-6], "deletion": ["none"], "u_max": [100]})
    assert (s.s, s.deletion, s.u_max) == (2e-6, "none", 100.0)  # a one-entry list is the value
    assert IlcSettings.from_mapping({"s": [1, 2]}).s == (1.0, 2.0)
    with pytest.raises(SettingsError, match="'deletion': entry 1: must be one of every_other, none"):
        IlcSettings.from_mapping({"deletion": ["none", "all"]})
    with pytest.raises(SettingsError, match="'s': entry 0:"):
        IlcSettings.from_mapping({"s": [-1.0, 1.0]})
    with pytest.raises(SettingsError, match="'u_min'"):
        IlcSettings.from_mapping({"u_max": [1.0, 2.0], "u_min": [0.0, 3.0]})
    with pytest.raises(SettingsError, match="'s': has 2 entries for 1 joint"):  # the one-link model has one joint
        build_design(IlcSettings.from_mapping({"s": [1e-6, 1e-6]}))


def test_supervisor_limit_share_with_limits_per_joint():
    """At-limit samples are judged against each joint's own limit (one pair of limits would miss the elbow's)."""
    z = np.array([140.0, 10.0,      # sample 1: the shoulder at its 140 N m
                  50.0, -40.0])     # sample 2: the elbow at its -40 N m
    e = np.array([1.0, 0.0, 0.0, 1.0])
    per_joint = Supervisor(p=2, limits=(np.array([-140.0, -40.0]), np.array([140.0, 40.0])))
    assert per_joint.limit_share(z, e) == pytest.approx(1.0)
    assert Supervisor(p=2, limits=(-140.0, 140.0)).limit_share(z, e) == pytest.approx(0.5)


# ------------------------------------------------------------------ learning


@pytest.mark.parametrize("model_update", ["once"])
def test_two_link_design_learns_with_the_nonlinear_torque_within_every_limit(model_update):
    """12 trials of the plant from the design's references (the ROS demo runs every_trial): the kept error
    falls more than 1,000-fold and no trial's torque is clamped; every published reference has the
    nonlinear model's torque within the limits (at most LIMIT_MARGIN inside them at the limit)."""
    design = build_design(scenario_settings(model_update=model_update), search=SEARCH)
    assert design.joints == 2 and design.learner.deletion.channel_mask[:4].tolist() == [[False, False], [True, True],
                                                                                        [False, False], [True, True]]
    plant = ArmPlant(load_params(TWO_LINK))
    learner, arm = design.learner, design.arm
    limits = np.tile(design.u_upper, design.p)
    r = learner.initial_reference()
    kept = []
    for j in range(12):
        z_model = arm.torque(r)
        assert np.max(np.abs(z_model) / limits) <= 1.0, j
        run = plant.run_trial(r)
        assert run.saturated_samples == 0, (j, run.saturated.sum(axis=0))
        np.testing.assert_allclose(run.applied_torque[1:].reshape(-1), z_model, rtol=0, atol=1e-9 * limits.max())
        kept.append(learner.rms_kept(learner.error(run.measured[1:].reshape(-1))))
        r_next, result = learner.update(run.measured[1:].reshape(-1))
        assert r_next is not None, result.message
        r = r_next
    assert kept[-1] <= 1e-3 * kept[0], kept
    assert np.max(np.abs(run.applied_torque), axis=0) == pytest.approx(design.u_upper, rel=10 * LIMIT_MARGIN)
