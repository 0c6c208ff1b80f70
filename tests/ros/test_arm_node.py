"""sim_plant_node as a two-link arm over DDS: every joint in joint_states and the trial record,
references of n channels, per-joint list parameters (the params file, validation, run-time changes),
and a real process from two_link.yaml."""

from __future__ import annotations

import sys
import time

import numpy as np
import pytest
import rclpy
import yaml
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from ilc_qp_ros_msgs_py import (
    JOINT_STATES_TOPIC,
    REFERENCE_TOPIC,
    TRIAL_RECORD_TOPIC,
    decode_joint_state,
    decode_trial_record,
    encode_reference,
    joint_states_qos,
    reference_qos,
    trial_record_qos,
)
from ilc_qp_ros_msgs_py.fields import flatten, unwrap_params_file
from sim_plant import ParameterError
from sim_plant.arm import ArmParams, simulate_arm
from sim_plant.node import SimPlantNode

import ros_helpers

P_TEST = 30
TWO_LINK_YAML = ros_helpers.REPO / "sim_plant" / "config" / "two_link.yaml"


def two_link_overrides(**changes) -> list[Parameter]:
    values = flatten(unwrap_params_file(yaml.safe_load(TWO_LINK_YAML.read_text()), ValueError))
    values.update(changes)
    return [Parameter(k, value=v) for k, v in values.items()]


def move(p: int, amplitudes=(0.0, 0.8)) -> np.ndarray:
    """A fast move of both joints, (p, 2): the elbow's torque demand passes its 40 N m limit."""
    s = np.minimum((np.arange(p) + 1) / p, 1.0)
    return np.outer(10 * s**3 - 15 * s**4 + 6 * s**5, amplitudes)


class Peer:
    """The ILC side: publishes n-channel references, collects joint states and records."""

    def __init__(self, context, p: int) -> None:
        self.node = rclpy.create_node("arm_peer", context=context)
        self.pub = self.node.create_publisher(Float64MultiArray, REFERENCE_TOPIC, reference_qos())
        self.joints: list = []
        self.records: list = []
        self.node.create_subscription(JointState, JOINT_STATES_TOPIC,
                                      lambda m: self.joints.append(decode_joint_state(m)), joint_states_qos(p + 1))
        self.node.create_subscription(Float64MultiArray, TRIAL_RECORD_TOPIC,
                                      lambda m: self.records.append(decode_trial_record(m)), trial_record_qos())

    def send(self, index: int, r: np.ndarray) -> None:
        self.pub.publish(encode_reference(index, r.reshape(-1), channels=r.shape[1] if r.ndim == 2 else 1))


def spin(executor, cond, what, timeout=15.0):
    result = ros_helpers.spin_until(executor, cond, timeout, what)
    assert result, str(result)


def connected(peer: Peer, executor) -> None:
    spin(executor, lambda: peer.pub.get_subscription_count() >= 1 and
         peer.node.count_publishers(TRIAL_RECORD_TOPIC) >= 1, "plant and peer matched")


def test_two_joint_trial_carries_every_joint_and_matches_offline_simulation(ros_context, executor):
    plant = SimPlantNode(context=ros_context, parameter_overrides=two_link_overrides(p=P_TEST))
    peer = Peer(ros_context, P_TEST)
    executor.add_node(plant)
    executor.add_node(peer.node)
    connected(peer, executor)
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

    peer = Peer(ros_context, P_TEST)
    executor.add_node(peer.node)
    connected(peer, executor)
    r = move(P_TEST)
    peer.send(0, r)
    spin(executor, lambda: bool(peer.records), "trial with the new limits")
    offline = simulate_arm(ArmParams(p=P_TEST, u_max=(140.0, 30.0), u_min=(-140.0, -30.0)), r)
    np.testing.assert_array_equal(peer.records[0].applied_torque, offline.applied_torque)
    assert np.max(np.abs(peer.records[0].applied_torque[:, 1])) == 30.0


def test_arm_process_from_the_params_file(ros_context, executor, processes, tmp_path):
    body = yaml.safe_load(TWO_LINK_YAML.read_text())
    (wrapper,) = body.values()
    wrapper["ros__parameters"].update(p=P_TEST)
    params_file = tmp_path / "arm.yaml"
    params_file.write_text(yaml.safe_dump(body))
    proc = processes.start("plant", [sys.executable, "-m", "sim_plant.node", "--ros-args",
                                     "--params-file", str(params_file)])
    peer = Peer(ros_context, P_TEST)
    executor.add_node(peer.node)
    spin(executor, lambda: peer.pub.get_subscription_count() >= 1
         and peer.node.count_publishers(TRIAL_RECORD_TOPIC) >= 1, "plant process up", timeout=30.0)
    r = move(P_TEST)
    peer.send(1, r)
    spin(executor, lambda: bool(peer.records), "trial from the process")
    np.testing.assert_array_equal(peer.records[0].position, simulate_arm(ArmParams(p=P_TEST), r).measured)
    code = ros_helpers.stop_process(proc)
    log = processes.log("plant")
    assert code == 0, log
    assert "2-link arm, joints shoulder, elbow" in log and "stopped (SIGINT): 1 trial(s) run" in log
    assert "Traceback" not in log, log
