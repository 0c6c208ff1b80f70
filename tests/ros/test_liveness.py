"""Liveness: no single late, lost or early message stops the loop, and no sample is lost.

- The race that stalled the loop (a fast plant's record for the next reference arriving
  before the solver thread had marked the update done) is widened deterministically: a hook
  sleeps on the solver thread right after the next reference went out. Every such window
  must see the plant's record arrive and be accepted, and the loop must go on.
- A record that never comes (the plant runs the trial, the record is lost) is recovered by
  the automatic record timeout (3 p T + 7 s), which republishes the reference under the
  next index; the plant runs it and learning continues.
- At full speed with a subscriber using the contract's joint-state QoS that takes the
  messages as fast as the plant paces them, every sample of every trial arrives (the plant
  paces the stream and waits for acknowledgements).
- A recorder process frozen (SIGSTOP) for 2.5 s while a flood of malformed messages fills its
  sockets loses no joint state: the plant waits for its acknowledgements (sim_plant.acks).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from ilc_qp_ros.node import IlcNode, auto_record_timeout
from ilc_qp_ros_msgs_py import (
    JOINT_STATES_TOPIC,
    REFERENCE_TOPIC,
    TRIAL_RECORD_TOPIC,
    TrialRecord,
    decode_reference,
    encode_trial_record,
    joint_states_qos,
    reference_qos,
    trial_record_qos,
)
from sim_plant.node import SimPlantNode
from sim_plant.params import PlantParams
from sim_plant.physics import Plant

import ros_helpers


def _spin(ex, cond, what, timeout=60.0):
    res = ros_helpers.spin_until(ex, cond, timeout, what)
    assert res, str(res)


def test_a_record_that_arrives_while_the_solver_thread_is_still_busy_is_learned_from(ros_context):
    """The deterministic version of the stall at trials 1,223 and 10,173 of a long run."""
    windows: list[bool] = []
    holder: dict[str, IlcNode] = {}

    def widen() -> None:  # runs on the solver thread, right after the next reference went out
        ilc = holder["ilc"]
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline and ilc._jobs.qsize() == 0 and not ilc.supervisor.stopped:
            time.sleep(0.005)
        windows.append(ilc._jobs.qsize() >= 1)  # the plant's record came and was accepted meanwhile

    trials = 8
    ilc = IlcNode(hooks={"after_publish": widen}, context=ros_context, parameter_overrides=[
        Parameter("max_trials", value=trials), Parameter("start_delay", value=0.0)])
    holder["ilc"] = ros_helpers.track(ros_context, ilc)
    plant = ros_helpers.track(ros_context, SimPlantNode(context=ros_context))
    ex = ros_helpers.make_executor(ros_context, [ilc, plant])
    try:
        _spin(ex, lambda: len(ilc.supervisor.history) >= trials, f"{trials} trials learned")
    finally:
        ex.shutdown()
    # every window but the last (after the stop no reference goes out) held an accepted record
    assert len(windows) >= trials - 1 and all(windows[: trials - 1]), windows
    assert ilc.refused.get("stale", 0) == 0 and ilc.timeouts == 0, ilc.refused
    assert ilc.supervisor.history[-1] < 1e-3 * ilc.supervisor.history[0]


class LossyPlant:
    """Runs every reference on the simulated plant; drops the records of the indices in ``drop``."""

    def __init__(self, context, drop: set[int]) -> None:
        import rclpy

        self.node = rclpy.create_node("lossy_plant", context=context)
        self.plant = Plant(PlantParams())
        self.drop, self.ran, self.sent = set(drop), [], []
        self.last = -1
        self.pub = self.node.create_publisher(Float64MultiArray, TRIAL_RECORD_TOPIC, trial_record_qos())
        self.node.create_subscription(Float64MultiArray, REFERENCE_TOPIC, self._on_ref, reference_qos(100))

    def _on_ref(self, msg) -> None:
        ref = decode_reference(msg)
        if ref.trial_index <= self.last:
            return
        self.last = ref.trial_index
        res = self.plant.run_trial(ref.values)
        self.ran.append(ref.trial_index)
        if ref.trial_index in self.drop:
            return
        self.sent.append(ref.trial_index)
        self.pub.publish(encode_trial_record(TrialRecord(ref.trial_index, len(self.ran), res.measured, res.velocity,
                                                         res.applied_torque, res.demanded_torque,
                                                         res.saturated.astype(float))))


def test_a_lost_record_is_recovered_by_the_automatic_record_timeout(ros_context):
    assert auto_record_timeout(100, 0.01) == pytest.approx(10.0)
    ilc = ros_helpers.track(ros_context, IlcNode(context=ros_context, parameter_overrides=[
        Parameter("max_trials", value=6), Parameter("start_delay", value=0.0)]))
    assert ilc.record_timeout == pytest.approx(10.0)  # the default: automatic
    plant = LossyPlant(ros_context, drop={2})
    ros_helpers.track(ros_context, plant.node)
    ex = ros_helpers.make_executor(ros_context, [ilc, plant.node])
    try:
        res = ros_helpers.spin_until(ex, lambda: bool(ilc.supervisor.stopped), 60.0, "six trial indices run")
        assert res, f"{res}: plant ran {plant.ran}, sent {plant.sent}; ILC refused {ilc.refused}, index {ilc.index}"
    finally:
        ex.shutdown()
    assert plant.ran[:4] == [0, 1, 2, 3] and 2 not in plant.sent
    assert ilc.timeouts == 1 and ilc.refused.get("timeout") == 1
    # the reference of the lost trial ran again under index 3: five trials learned of six indices
    h = ilc.supervisor.history
    assert len(h) == 5 and h[-1] < h[2] < h[0], h


#: Joint states per second the plant paces the stream to in the test below. The plant's promise
#: (``joint_states_rate``) is to a subscriber that takes that many per second: the acknowledgements
#: it waits for say a sample is in the subscriber's history, not that the subscriber took it. This
#: test's subscriber (rclpy, one callback a message) takes the default 2,000/s alone, but at load
#: 8 on 2 cores it lost 11-64 % of the samples in each of 8 runs, its history overflowing (with one
#: trial of history or two; the plant missed at most one acknowledgement a run, and never stopped
#: waiting). At 500/s it lost 30 in 1 run of 3 with one trial of history, none in 4 with two, and
#: 183 in 1 run of 3 with two at load 6.5: so 500/s and five trials of history (none lost in 4 runs at
#: load 4.5-4.7). At load 8-10 it still lost 6-28 % in 2 runs of 2, and the plant logged a 1 s wait for
#: acknowledgements that ran out (the wait was 1 s then; 5 s now, sim_plant.acks). What the test still
#: catches: a lost, repeated or reordered sample anywhere in the plant's stream of 40 trials.
JS_RATE = 500.0
JS_HISTORY_TRIALS = 5


def test_every_joint_state_reaches_a_subscriber_with_the_contract_qos_at_full_speed(ros_context, processes, tmp_path):
    import rclpy
    from ament_index_python.packages import get_package_prefix

    trials, samples = 40, 101
    node = ros_helpers.track(ros_context, rclpy.create_node("js_counter", context=ros_context))
    got: list[int] = []
    node.create_subscription(JointState, JOINT_STATES_TOPIC, lambda m: got.append(
        m.header.stamp.sec * 10**9 + m.header.stamp.nanosec), joint_states_qos(JS_HISTORY_TRIALS * samples))
    records: list[int] = []
    node.create_subscription(Float64MultiArray, TRIAL_RECORD_TOPIC, lambda m: records.append(1), trial_record_qos(100))
    ex = ros_helpers.make_executor(ros_context, [node])
    exe = lambda pkg, name: [sys.executable, str(Path(get_package_prefix(pkg)) / "lib" / pkg / name)]  # noqa: E731
    processes.start("plant", exe("sim_plant", "sim_plant_node") + ["--ros-args", "-p", "wait_for_observers:=1",
                                                                  "-p", f"joint_states_rate:={JS_RATE}"])
    processes.start("ilc", exe("ilc_qp_ros", "ilc_node") + ["--ros-args", "-p", f"max_trials:={trials + 1}",
                                                           "-p", "start_delay:=0.0"])
    try:
        _spin(ex, lambda: len(records) >= trials, f"{trials} trials", 120.0)
        res = ros_helpers.spin_until(ex, lambda: len(got) >= trials * samples, 10.0, "every joint state")
        assert res, f"{res}: {len(got)} of {trials * samples} joint states, {len(records)} records"
    finally:
        ex.shutdown()
    stamps = np.array(got[: trials * samples])
    assert len(set(stamps.tolist())) == trials * samples  # each sample once, none lost, none repeated
    assert np.all(np.diff(stamps) > 0)                     # in order


#: Seconds the recorder process is frozen (SIGSTOP) in the test below, while a flood fills its sockets.
#: The recorder talks UDP only there: a process frozen for longer than Fast DDS's 1 s shared-memory
#: health check may find its port re-created by the writers and receive nothing more (measured: 1 of
#: 4 recorders frozen for 3 s went deaf on the default transports; 4 of 4 recovered over UDP alone).
#: With the plant's former 1 s acknowledgement wait the bag missed 140 and 202 of 4,040 joint states here
#: (81-1,018 in earlier versions of the test, over shared memory).
STALL_S = 2.5


def test_a_recorder_stalled_for_seconds_under_a_flood_loses_no_joint_state(processes, tmp_path):
    """The CI failure of a flooded demo (44 joint states of 1,515 missing from the bag), made
    deterministic: the recorder is frozen for STALL_S while the loop runs at full speed and a flood
    of malformed messages overflows what its sockets hold; every joint state of every trial must
    still be in the bag, in order, equal to the trial records' positions."""
    import os
    import signal

    from ament_index_python.packages import get_package_prefix
    from rclpy.serialization import deserialize_message

    from ilc_qp_ros.bag.reader import BagReader
    from ilc_qp_ros_msgs_py import decode_joint_state, decode_trial_record, qualified

    trials = 40
    exe = lambda pkg, name: [sys.executable, str(Path(get_package_prefix(pkg)) / "lib" / pkg / name)]  # noqa: E731
    out = tmp_path / "bag"
    recorder = processes.start("recorder", exe("ilc_qp_ros", "trial_recorder") + ["--ros-args", "-p", f"output:={out}"],
                               FASTDDS_BUILTIN_TRANSPORTS="UDPv4")
    processes.start("flood", [sys.executable, str(ros_helpers.REPO / "tools" / "flood.py"), "--rate", "1500"])
    processes.start("plant", exe("sim_plant", "sim_plant_node") + ["--ros-args", "-p", "wait_for_observers:=1"])
    processes.start("ilc", exe("ilc_qp_ros", "ilc_node") + ["--ros-args", "-p", f"max_trials:={trials}",
                                                           "-p", "start_delay:=0.0"])
    written = lambda: processes.log("recorder").count(" written (reference ")  # noqa: E731
    assert ros_helpers.wait_for(lambda: written() >= 5, 120.0), processes.log("recorder")
    os.kill(recorder.pid, signal.SIGSTOP)
    time.sleep(STALL_S)
    os.kill(recorder.pid, signal.SIGCONT)
    assert ros_helpers.wait_for(lambda: written() >= trials, 120.0), processes.log("recorder")
    assert ros_helpers.stop_process(recorder) == 0
    positions, stamps, records = [], [], []
    for item in BagReader(out / "bag.mcap"):
        if item.channel.topic == qualified(JOINT_STATES_TOPIC):
            try:
                sample = decode_joint_state(deserialize_message(item.message.data, JointState))
            except Exception:  # noqa: BLE001 - the flood's garbage, recorded too
                continue
            positions.append(sample.position)
            stamps.append(sample.stamp_ns)
        elif item.channel.topic == qualified(TRIAL_RECORD_TOPIC):
            try:
                records.append(decode_trial_record(deserialize_message(item.message.data, Float64MultiArray)))
            except Exception:  # noqa: BLE001
                continue
    assert len(records) == trials, len(records)
    expected = np.concatenate([r.position.ravel() for r in records])
    got = np.concatenate([np.ravel(p) for p in positions]) if positions else np.zeros(0)
    assert got.size == expected.size, f"{got.size} joint states in the bag, {expected.size} published"
    np.testing.assert_array_equal(got, expected)
    # the plant held its next trial back while the recorder was stopped, instead of overwriting
    gap = np.max(np.diff(stamps)) / 1e9
    print(f"longest pause of the plant {gap:.2f} s;", [line for line in processes.log("plant").splitlines()
                                                        if "acknowledge" in line])
    assert gap > 0.5 * STALL_S, gap  # the plant waited for the frozen recorder
