"""sim_plant_node as a two-link arm over DDS: every joint in joint_states and the trial record,
references of n channels, per-joint list parameters (the params file, validation, run-time changes),
and a real process from two_link.yaml."""

from __future__ import annotations

import time

import numpy as np
import pytest
from rclpy.parameter import Parameter

from sim_plant import ParameterError
from sim_plant.arm import ArmParams, simulate_arm
from sim_plant.node import SimPlantNode

import ros_helpers
from harness import PlantPeer, file_values, start_plant_process

P_TEST = 30
TWO_LINK_YAML = ros_helpers.REPO / "sim_plant" / "config" / "two_link.yaml"


def two_link_overrides(**changes) -> list[Parameter]:
    return [Parameter(k, value=v) for k, v in {**file_values(TWO_LINK_YAML), **changes}.items()]


def move(p: int, amplitudes=(0.0, 0.8)) -> np.ndarray:
    """A fast move of both joints, (p, 2): the elbow's torque demand passes its 40 N m limit."""
    s = np.minimum((np.arange(p) + 1) / p, 1.0)
    return np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, amplitudes)


spin = ros_helpers.spin_asserting


def test_two_joint_trial_carries_every_joint_and_matches_offline_simulation(ros_context, executor):
    plant = SimPlantNode(context=ros_context, parameter_overrides=two_link_overrides(p=P_TEST))
    peer = PlantPeer(ros_context, P_TEST, name="arm_peer")
    executor.add_node(plant)
    executor.add_node(peer.node)
    peer.wait_matched(executor)
    assert plant.params == ArmParams(p=P_TEST)
    r = move(P_TEST)
    peer.send(3, r)
    spin(executor, lambda: peer.records and len(peer.joints) >= P_TEST + 1, "two-joint trial")

    offline = simulate_arm(ArmParams(p=P_TEST), r)
    rec = peer.records[0]
    assert (rec.reference_index, rec.samples, rec.joints) == (3, P_TEST + 1, 2)
    for got, want in ((rec.position, offline.measured), (rec.velocity, offline.velocity),
                      (rec.applied_torque, offline.applied_torque), (rec.demanded_torque, offline.demanded_torque),
                      (rec.saturated, offline.saturated)):
        np.testing.assert_array_equal(got, want)
    assert offline.saturated[:, 1].any() and not offline.saturated[:, 0].any()
    assert np.max(np.abs(rec.applied_torque[:, 1])) == 40.0

    js = peer.joints[:P_TEST + 1]
    assert all(j.names == ("shoulder", "elbow") for j in js)
    np.testing.assert_array_equal([j.position for j in js], offline.measured)
    np.testing.assert_array_equal([j.velocity for j in js], offline.velocity)
    np.testing.assert_array_equal([j.effort for j in js], offline.applied_torque)
    assert np.all(np.diff([j.stamp_ns for j in js]) > 0) and js[-1].stamp_ns <= time.time_ns()

    # one channel for a two-joint arm is refused, and no trial runs
    before = plant.rejections.get("length", 0)
    peer.send(4, r[:, :1])
    spin(executor, lambda: plant.rejections.get("length", 0) == before + 1, "one-channel reference refused")
    assert "expected 2 channel(s), got 1" in plant.last_rejection
    peer.send(5, 0.5 * r)
    spin(executor, lambda: len(peer.records) == 2, "next trial")
    assert peer.records[1].reference_index == 5


def test_list_parameters_are_validated_at_start_and_at_run_time(ros_context, executor):
    with pytest.raises(ParameterError, match="parameter 'mass': has 3 entries, expected 2"):
        SimPlantNode(context=ros_context, parameter_overrides=two_link_overrides(mass=[20.0, 10.0, 5.0]))

    plant = SimPlantNode(context=ros_context, parameter_overrides=two_link_overrides(p=P_TEST))
    executor.add_node(plant)
    d = plant.describe_parameter("u_max")
    assert d.description.startswith("per joint: upper actuator torque limit")
    assert plant.describe_parameter("links").read_only and plant.describe_parameter("joint_names").read_only
    bad = plant.set_parameters([Parameter("u_max", value=[100.0])])[0]
    assert not bad.successful and "'u_max': has 1 entry, expected 2" in bad.reason
    bad = plant.set_parameters([Parameter("u0", value=[0.0, 80.0])])[0]
    assert not bad.successful and "'u0'" in bad.reason and "elbow" in bad.reason
    ok = plant.set_parameters([Parameter("u_max", value=[140.0, 30.0]), Parameter("u_min", value=[-140.0, -30.0])])
    assert all(res.successful for res in ok)
    assert plant.params.u_max == (140.0, 30.0) and plant.params.u_min == (-140.0, -30.0)

    peer = PlantPeer(ros_context, P_TEST, name="arm_peer")
    executor.add_node(peer.node)
    peer.wait_matched(executor)
    r = move(P_TEST)
    peer.send(0, r)
    spin(executor, lambda: bool(peer.records), "trial with the new limits")
    offline = simulate_arm(ArmParams(p=P_TEST, u_max=(140.0, 30.0), u_min=(-140.0, -30.0)), r)
    np.testing.assert_array_equal(peer.records[0].applied_torque, offline.applied_torque)
    assert np.max(np.abs(peer.records[0].applied_torque[:, 1])) == 30.0


def test_arm_process_from_the_params_file(ros_context, executor, processes, tmp_path):
    proc = start_plant_process(processes, TWO_LINK_YAML, tmp_path, p=P_TEST)
    peer = PlantPeer(ros_context, P_TEST, name="arm_peer")
    executor.add_node(peer.node)
    peer.wait_matched(executor, "plant process up", timeout_s=30.0)
    r = move(P_TEST)
    peer.send(1, r)
    spin(executor, lambda: bool(peer.records), "trial from the process")
    np.testing.assert_array_equal(peer.records[0].position, simulate_arm(ArmParams(p=P_TEST), r).measured)
    code = ros_helpers.stop_process(proc)
    log = processes.log("plant")
    assert code == 0, log
    assert "2-link arm, joints shoulder, elbow" in log and "stopped (SIGINT): 1 trial(s) run" in log
    assert "Traceback" not in log, log
