"""sim_plant_node over DDS: round trip, rejection of bad references, repeats, pacing,
parameters (descriptors, runtime changes, params file) and a clean Ctrl-C in a real process."""

from __future__ import annotations

import time

import numpy as np
import pytest
from rclpy.parameter import Parameter

from ilc_qp_ros_msgs_py import encode_reference
from sim_plant import PlantParams, simulate_trial
from sim_plant.node import SimPlantNode

import ros_helpers
from harness import PlantPeer, start_plant_process

P_TEST = 30
DEFAULT_YAML = ros_helpers.REPO / "sim_plant" / "config" / "default.yaml"


def rise(p: int, amplitude: float = 2.35) -> np.ndarray:
    s = np.minimum((np.arange(p) + 1) / p, 1.0)
    return amplitude * (10 * s**3 - 15 * s**4 + 6 * s**5)


def plant_node(context, **overrides) -> SimPlantNode:
    return SimPlantNode(context=context,
                        parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])


spin = ros_helpers.spin_asserting


def matched(ros_context, executor, p: int = P_TEST, **overrides) -> tuple[SimPlantNode, PlantPeer]:
    """A plant node (``overrides`` its parameters) and a peer in ``executor``, matched."""
    plant = plant_node(ros_context, p=p, **overrides)
    peer = PlantPeer(ros_context, p)
    executor.add_node(plant)
    executor.add_node(peer.node)
    peer.wait_matched(executor)
    return plant, peer


# ------------------------------------------------------------------ round trip


def test_round_trip_matches_offline_simulation(ros_context, executor):
    plant, peer = matched(ros_context, executor)
    r = rise(P_TEST)
    peer.send(4, r)
    spin(executor, lambda: peer.records and len(peer.joints) >= P_TEST + 1, "trial published")

    rec = peer.records[0]
    offline = simulate_trial(PlantParams(p=P_TEST), r)
    assert rec.reference_index == 4 and rec.trial_seq == 0 and rec.samples == P_TEST + 1
    np.testing.assert_array_equal(rec.position[:, 0], offline.measured)
    np.testing.assert_array_equal(rec.velocity[:, 0], offline.velocity)
    np.testing.assert_array_equal(rec.applied_torque[:, 0], offline.applied_torque)
    np.testing.assert_array_equal(rec.demanded_torque[:, 0], offline.demanded_torque)
    np.testing.assert_array_equal(rec.saturated[:, 0], offline.saturated)
    assert offline.saturated.any() and rec.demanded_torque.max() > 115.0 >= rec.applied_torque.max()

    js = peer.joints[: P_TEST + 1]
    stamps = np.array([j.stamp_ns for j in js])
    # as fast as possible: stamped when published, on the node's clock, never ahead of it
    assert np.all(np.diff(stamps) > 0) and stamps[-1] <= time.time_ns()
    assert all(j.names == ("joint1",) for j in js)
    np.testing.assert_array_equal([j.position[0] for j in js], offline.measured)
    np.testing.assert_array_equal([j.effort[0] for j in js], offline.applied_torque)

    # a second trial: stamps continue after the first trial's, never back in time
    peer.send(5, 0.5 * r)
    spin(executor, lambda: len(peer.records) == 2 and len(peer.joints) >= 2 * (P_TEST + 1), "second trial")
    assert peer.records[1].reference_index == 5 and peer.records[1].trial_seq == 1
    assert peer.joints[P_TEST + 1].stamp_ns > stamps[-1]


def test_late_plant_gets_the_latched_reference(ros_context, executor):
    peer = PlantPeer(ros_context, P_TEST)
    executor.add_node(peer.node)
    peer.send(9, rise(P_TEST))  # published before the plant exists
    plant = plant_node(ros_context, p=P_TEST)
    executor.add_node(plant)
    spin(executor, lambda: bool(peer.records), "trial from the latched reference")
    assert peer.records[0].reference_index == 9


# ------------------------------------------------------------------ rejections


def test_bad_references_are_rejected_and_the_last_valid_one_kept(ros_context, executor):
    plant, peer = matched(ros_context, executor)
    r = rise(P_TEST)
    peer.send(5, r)
    spin(executor, lambda: len(peer.records) == 1, "first trial")

    def reject(msg, kind, text):
        before = plant.rejections.get(kind, 0)
        peer.pub.publish(msg)
        spin(executor, lambda: plant.rejections.get(kind, 0) == before + 1, f"{kind} rejected")
        assert text in plant.last_rejection, plant.last_rejection

    reject(encode_reference(5, r), "duplicate", "duplicate trial index 5 (last accepted 5)")
    reject(encode_reference(3, r), "stale", "stale trial index 3 (last accepted 5)")
    reject(encode_reference(6, r[:-1]), "length", f"expected {P_TEST} samples, got {P_TEST - 1}")
    bad = encode_reference(7, r)
    data = list(bad.data)
    data[4] = float("nan")
    bad.data = data
    reject(bad, "non-finite", "non-finite")
    garbled = encode_reference(8, r)
    garbled.layout.data_offset = 0
    reject(garbled, "layout", "data_offset")
    reject(encode_reference(9, np.tile(r, 2), channels=2), "length", "expected 1 channel")
    assert len(peer.records) == 1  # none of them ran a trial
    logged = plant.rejection_warnings
    for _ in range(5):  # a flood of one kind is logged once per REJECT_LOG_PERIOD_S
        reject(encode_reference(4, r), "stale", "stale trial index 4")
    assert plant.rejection_warnings == logged

    peer.send(10, r)  # rejected indices 6..9 were never accepted, so 10 is new
    spin(executor, lambda: len(peer.records) == 2, "trial after rejections")
    assert peer.records[1].reference_index == 10 and peer.records[1].trial_seq == 1


def test_repeat_period_reruns_the_last_valid_reference(ros_context, executor):
    plant, peer = matched(ros_context, executor, repeat_period=0.05)
    peer.send(2, rise(P_TEST))
    spin(executor, lambda: len(peer.records) >= 3, "three trials of one reference")
    assert [rec.reference_index for rec in peer.records[:3]] == [2, 2, 2]
    assert [rec.trial_seq for rec in peer.records[:3]] == [0, 1, 2]
    np.testing.assert_array_equal(peer.records[0].position, peer.records[2].position)
    peer.send(3, rise(P_TEST, 1.0))
    spin(executor, lambda: any(rec.reference_index == 3 for rec in peer.records), "new reference runs")
    n = len(peer.records)
    spin(executor, lambda: len(peer.records) >= n + 2, "the new reference repeats")
    assert peer.records[-1].reference_index == 3


def test_real_time_factor_paces_the_samples(ros_context, executor):
    rtf = 2.0
    plant, peer = matched(ros_context, executor, real_time_factor=rtf)
    sent = time.monotonic()
    peer.send(0, rise(P_TEST))
    # the record follows the trial's last joint state, but on another topic: the executor may take
    # the record first, so wait for both
    spin(executor, lambda: bool(peer.records) and len(peer.joints) >= P_TEST + 1, "paced trial")
    # the last sample is due p T / rtf after the trial start, which follows the send
    assert peer.record_wall[0] - sent >= P_TEST * 0.01 / rtf
    assert len(peer.joints) == P_TEST + 1
    # each sample stamped with the instant it is due, k T / rtf after the trial start
    np.testing.assert_array_equal(np.diff([j.stamp_ns for j in peer.joints]), 5_000_000)
    assert peer.joints[-1].stamp_ns <= time.time_ns()


# ------------------------------------------------------------------ parameters


def test_parameters_have_descriptors_and_are_validated(ros_context, executor):
    plant = plant_node(ros_context, p=P_TEST)
    executor.add_node(plant)
    d = plant.describe_parameter("u_max")
    assert "torque limit" in d.description and "N m" in d.description
    assert d.floating_point_range[0].from_value <= 115.0 <= d.floating_point_range[0].to_value
    assert plant.describe_parameter("p").integer_range[0].from_value == 1
    assert plant.describe_parameter("p").read_only
    assert "p_rate" in plant.describe_parameter("controller").additional_constraints

    bad = plant.set_parameters([Parameter("u0", value=500.0)])[0]
    assert not bad.successful and "u0" in bad.reason
    bad = plant.set_parameters([Parameter("u_min", value=120.0)])[0]
    assert not bad.successful and "u_min" in bad.reason
    assert not plant.set_parameters([Parameter("p", value=10)])[0].successful
    assert not plant.set_parameters([Parameter("tau", value=-1.0)])[0].successful  # range
    assert plant.params == PlantParams(p=P_TEST)

    ok = plant.set_parameters([Parameter("b", value=3.0), Parameter("u_max", value=90.0)])
    assert all(res.successful for res in ok)
    assert plant.params.b == 3.0 and plant.params.u_max == 90.0

    peer = PlantPeer(ros_context, P_TEST)
    executor.add_node(peer.node)
    peer.wait_matched(executor)
    r = rise(P_TEST)
    peer.send(0, r)
    spin(executor, lambda: bool(peer.records), "trial with changed parameters")
    offline = simulate_trial(PlantParams(p=P_TEST, b=3.0, u_max=90.0), r)
    np.testing.assert_array_equal(peer.records[0].applied_torque[:, 0], offline.applied_torque)
    assert peer.records[0].applied_torque.max() == 90.0


def test_invalid_overrides_raise_naming_the_parameter(ros_context):
    from sim_plant import ParameterError

    with pytest.raises(ParameterError, match="'u0'"):
        plant_node(ros_context, u0=200.0)
    with pytest.raises(ParameterError, match="'I'.*decimal point"):
        plant_node(ros_context, I=10)


# ------------------------------------------------------------------ a real process


def test_process_loads_params_file_logs_rejections_and_stops_cleanly(ros_context, executor,
                                                                      processes, tmp_path):
    proc = start_plant_process(processes, DEFAULT_YAML, tmp_path, p=P_TEST, u_max=100.0)
    peer = PlantPeer(ros_context, P_TEST)
    executor.add_node(peer.node)
    peer.wait_matched(executor, "plant process up", timeout_s=30.0)

    r = rise(P_TEST)
    peer.send(1, r[:-2])
    spin(executor, lambda: "rejected reference" in processes.log("plant"), "rejection logged")
    peer.send(2, r)
    spin(executor, lambda: bool(peer.records), "trial from the process")
    rec = peer.records[0]
    assert rec.reference_index == 2 and rec.samples == P_TEST + 1
    assert rec.applied_torque.max() == 100.0 and rec.demanded_torque.max() > 100.0

    code = ros_helpers.stop_process(proc)
    log = processes.log("plant")
    assert code == 0, log
    assert f"expected {P_TEST} samples, got {P_TEST - 2}" in log
    assert "stopped (SIGINT): 1 trial(s) run" in log
    assert "Traceback" not in log, log


def test_long_trial_is_published_in_order_in_chunks(ros_context, executor):
    """p = 3000: a first burst then timer-paced chunks; every sample arrives, in order,
    to a subscriber in the same executor (topics are not ordered among themselves, so
    the record may be taken before the last joint states)."""
    p = 3000
    plant, peer = matched(ros_context, executor, p=p)
    peer.send(1, rise(p))
    spin(executor, lambda: peer.records and len(peer.joints) >= p + 1, "long trial", 30.0)
    assert len(peer.joints) == p + 1
    assert np.all(np.diff([j.stamp_ns for j in peer.joints]) > 0)
    np.testing.assert_array_equal([j.position[0] for j in peer.joints], peer.records[0].position[:, 0])
