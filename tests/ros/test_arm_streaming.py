"""The two-link arm as a streaming robot: sim_plant in ``mode: streaming`` with two_link.yaml,
trial_runner with both joints (config/trial_runner_two_link.yaml) and the arm's ILC
(config/two-link.yaml), in-process on the plant's simulated time (``/clock``, lockstep).

Every joint's name, position, velocity and effort is on joint_states each sample period; the
runner assembles the record from them, and the ILC learns from those records as it learns
from the per-trial plant's: the same 8 trials' errors (to 1e-3 relative; the streamed trial
starts at rest within 1e-8 rad of the reset state), a 100-fold cut, no torque past a limit.
"""

from __future__ import annotations

import time

import numpy as np
import yaml
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from ilc_qp_ros.node import IlcNode
from ilc_qp_ros.trial_runner import TrialRunner
from ilc_qp_ros_msgs_py import JOINT_STATES_TOPIC, TRIAL_RECORD_TOPIC, decode_trial_record, trial_record_qos
from ilc_qp_ros_msgs_py.fields import flatten, unwrap_params_file
from sim_plant.node import SimPlantNode

import ros_helpers

REPO = ros_helpers.REPO
TRIALS = 8
LIMITS = np.array([140.0, 40.0])


def _file_params(path, **changes) -> list[Parameter]:
    values = flatten(unwrap_params_file(yaml.safe_load((REPO / path).read_text()), ValueError))
    values.update({k.replace("__", "."): v for k, v in changes.items()})
    return [Parameter(k, value=v) for k, v in values.items()]


def _ilc(**changes) -> list[Parameter]:
    return _file_params("ilc_qp_ros/config/two-link.yaml", max_trials=TRIALS, start_delay=0.0,
                        model_file=str(REPO / "sim_plant" / "config" / "two_link.yaml"),
                        trajectory__file=str(REPO / "ilc_qp_ros" / "config" / "two_link_move.csv"), **changes)


def test_the_streaming_arm_streams_every_joint_and_learns_as_the_per_trial_arm(ros_context):
    import rclpy

    with rclpy.Context() as solo:  # the per-trial arm: what learning gives
        solo.test_nodes = []
        try:
            ilc = ros_helpers.track(solo, IlcNode(context=solo, parameter_overrides=_ilc()))
            plant = ros_helpers.track(solo, SimPlantNode(context=solo, parameter_overrides=_file_params(
                "sim_plant/config/two_link.yaml")))
            per_trial = ros_helpers.learned_errors(solo, [ilc, plant], ilc, TRIALS)
        finally:
            for n in solo.test_nodes:
                n.destroy_node()
    spy = rclpy.create_node("arm_stream_spy", context=ros_context)
    ros_helpers.track(ros_context, spy)
    states: list[JointState] = []
    records = []
    commands: list[list[float]] = []
    spy.create_subscription(JointState, JOINT_STATES_TOPIC, states.append, 10_000)
    spy.create_subscription(Float64MultiArray, TRIAL_RECORD_TOPIC, lambda m: records.append(decode_trial_record(m)),
                            trial_record_qos(100))
    spy.create_subscription(Float64MultiArray, "forward_position_controller/commands",
                            lambda m: commands.append(list(m.data)), 10_000)
    sim = [Parameter("use_sim_time", value=True)]
    plant = ros_helpers.track(ros_context, SimPlantNode(context=ros_context, parameter_overrides=_file_params(
        "sim_plant/config/two_link.yaml", mode="streaming", publish_clock=True, lockstep=True, lockstep_timeout=2.0)))
    runner = ros_helpers.track(ros_context, TrialRunner(context=ros_context, parameter_overrides=_file_params(
        "ilc_qp_ros/config/trial_runner_two_link.yaml")))
    # a streamed trial is the homing and settling and the trial: a wall-clock budget of 60 s each
    ilc = ros_helpers.track(ros_context, IlcNode(context=ros_context,
                                                 parameter_overrides=_ilc(record_timeout=60.0) + sim))
    t0 = time.monotonic()
    streamed = ros_helpers.learned_errors(ros_context, [plant, runner, ilc, spy], ilc, TRIALS)
    print(f"\nper-trial arm: {['%.4g' % e for e in per_trial]}\nstreaming arm: {['%.4g' % e for e in streamed]}"
          f"\n{TRIALS} trials in {time.monotonic() - t0:.1f} s wall; {plant.streaming.summary()}")
    # every joint on joint_states each period, in the plant's order, with position, velocity and effort
    assert len(states) > TRIALS * 101
    assert all(list(s.name) == ["shoulder", "elbow"] and len(s.position) == len(s.velocity) == len(s.effort) == 2
               for s in states)
    assert all(len(c) == 2 for c in commands)
    efforts = np.array([s.effort for s in states])
    assert np.all(np.abs(efforts) <= LIMITS * (1 + 1e-12))
    assert np.max(np.abs(efforts[:, 1])) > 0.9 * LIMITS[1]  # the elbow's torque rides its limit
    # the records hold both joints; learning is the per-trial arm's
    assert runner.records_published == TRIALS and runner.records_refused == 0
    assert all(r.position.shape == (101, 2) and r.measured_only for r in records)
    np.testing.assert_allclose(streamed, per_trial, rtol=1e-3, atol=1e-11 * per_trial[0])
    assert streamed[-1] <= 1e-2 * streamed[0]
