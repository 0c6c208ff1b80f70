"""The learning loop over ROS 2, end to end (issue: the ILC node).

Outcomes are measured from the messages on the wire (trial records, references, the
desired trajectory), not from the nodes' internals: the kept-sample RMS error falls
>= 1000-fold within 12 trials, and every published reference keeps the torque that an
independent lifting of the model predicts within the limits.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray

from ilc_qp_ros.node import IlcNode
from ilc_qp_ros_msgs_py import (
    TRIAL_RECORD_TOPIC,
    encode_trial_record,
    trial_record_qos,
)
from sim_plant.node import SimPlantNode

import ros_helpers
from harness import LIMIT, Wire, predicted_peak, run_loop


def test_in_process_loop_converges_within_limits(ros_context):
    ilc, plant, wire, result = run_loop(ros_context, 12)
    assert result, str(result)
    rms = wire.rms_kept()
    assert rms[11] <= 1e-3 * rms[0], f"kept-sample RMS per trial: {rms}"
    assert predicted_peak(wire.references) <= LIMIT * (1 + 1e-9)
    for rec in wire.records:
        assert np.max(np.abs(rec.applied_torque)) <= LIMIT * (1 + 1e-9)
        assert np.max(np.abs(rec.demanded_torque)) <= LIMIT * (1 + 1e-9)
    # pairing: one reference per trial index, every record answers a published reference
    assert sorted({r.reference_index for r in wire.records}) == list(range(len(rms)))
    assert ilc.supervisor.stopped.startswith("trial limit")


def test_pairing_survives_repeated_references_and_duplicate_records(ros_context):
    """The plant repeats the last reference on a period, and an injector re-sends old records."""
    injector = ros_helpers.track(ros_context, rclpy.create_node("injector", context=ros_context))
    pub = injector.create_publisher(Float64MultiArray, TRIAL_RECORD_TOPIC, trial_record_qos())
    sent = []

    def reinject():
        if wire_ref[0] is not None and wire_ref[0].records:
            pub.publish(encode_trial_record(wire_ref[0].records[0]))  # trial 0's record, again and again
            sent.append(1)

    wire_ref = [None]
    injector.create_timer(0.02, reinject)
    ilc = ros_helpers.track(ros_context, IlcNode(context=ros_context,
                                                 parameter_overrides=[Parameter("max_trials", value=8)]))
    plant = ros_helpers.track(ros_context, SimPlantNode(context=ros_context, parameter_overrides=[
        Parameter("repeat_period", value=0.01), Parameter("real_time_factor", value=20.0)]))
    wire = Wire(ros_context)
    wire_ref[0] = wire
    ex = MultiThreadedExecutor(num_threads=4, context=ros_context)
    for n in (ilc, plant, wire.node, injector):
        ex.add_node(n)
    res = ros_helpers.spin_until(ex, lambda: ilc.supervisor.stopped != "", 60.0, "8 trials learned")
    ex.shutdown()
    assert res, str(res)
    repeats = len(wire.records) - len({r.reference_index for r in wire.records})
    assert sent and ilc.refused.get("stale", 0) >= 1, f"duplicates injected {len(sent)}, refused {ilc.refused}"
    rms = ilc.supervisor.history
    assert len(rms) == 8, f"one learning step per reference, got {len(rms)} ({repeats} repeats on the wire)"
    assert rms[-1] <= 1e-3 * rms[0], rms
    assert predicted_peak(wire.references) <= LIMIT * (1 + 1e-9)


def test_a_user_changes_only_yaml(ros_context, tmp_path):
    """Another inertia, other gains, another sample time and trial length: no code change."""
    plant_yaml = tmp_path / "robot.yaml"
    params = {"I": 4.0, "b": 0.5, "tau": 0.015, "Kp": 500.0, "Kv": 0.1, "T": 0.005, "p": 200,
              "u_max": 60.0, "u_min": -60.0}
    plant_yaml.write_text(yaml.safe_dump({"sim_plant": {"ros__parameters": params}}))
    plant_overrides = [Parameter(k, value=v) for k, v in params.items()]
    ilc, plant, wire, result = run_loop(
        ros_context, 10, ilc_params=[Parameter("model_file", value=str(plant_yaml))], plant_params=plant_overrides)
    assert result, str(result)
    assert ilc.p == 200 and wire.desired.size == 200
    rms = wire.rms_kept()
    assert rms[9] <= 1e-3 * rms[0], rms
    assert predicted_peak(wire.references, params) <= 60.0 * (1 + 1e-9)


def test_two_real_processes_learn(processes, ros_context):
    """sim_plant_node and ilc_node as separate processes, started as `ros2 run` would."""
    from ament_index_python.packages import get_package_prefix

    def exe(pkg, name):
        return [sys.executable, str(Path(get_package_prefix(pkg)) / "lib" / pkg / name)]

    wire = Wire(ros_context)
    ex = ros_helpers.make_executor(ros_context, [wire.node])
    processes.start("plant", exe("sim_plant", "sim_plant_node"))
    # the observer matched to the plant's records before the loop starts (12 trials take 0.1 s)
    assert ros_helpers.spin_until(ex, lambda: wire.record_sub.get_publisher_count() >= 1, 60.0, "wire matched")
    processes.start("ilc", exe("ilc_qp_ros", "ilc_node") + ["--ros-args", "-p", "max_trials:=12"])
    res = ros_helpers.spin_until(ex, lambda: len({r.reference_index for r in wire.records}) >= 12
                                 and wire.desired is not None, 90.0, "12 trials from two processes")
    ex.shutdown()
    assert res, f"{res}\nplant log:\n{processes.log('plant')[-2000:]}\nilc log:\n{processes.log('ilc')[-2000:]}"
    rms = wire.rms_kept()
    assert rms[11] <= 1e-3 * rms[0], rms
    assert predicted_peak(wire.references) <= LIMIT * (1 + 1e-9)
    logged = ros_helpers.wait_for(lambda: "trial 11:" in processes.log("ilc"), 20.0)
    assert logged, f"the ILC never logged trial 11:\n{processes.log('ilc')[-2000:]}"


def test_unconstrained_mode_warns_once_at_start(processes):
    from ament_index_python.packages import get_package_prefix

    exe = [sys.executable, str(Path(get_package_prefix("ilc_qp_ros")) / "lib" / "ilc_qp_ros" / "ilc_node")]
    proc = processes.start("ilc", exe + ["--ros-args", "-p", "constrained:=false"])
    deadline = time.monotonic() + 30
    while "ILC ready" not in processes.log("ilc") and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
    ros_helpers.stop_process(proc)
    log = processes.log("ilc")
    assert log.count("may command the actuator past") == 1, log
    assert "UNCONSTRAINED" in log


@pytest.mark.parametrize("bad, needle", [
    ({"u_min": 100.0, "u_max": 50.0}, "u_min"),
    ({"s": -1.0}, "s"),
    ({"law": "newton"}, "law"),
])
def test_invalid_parameters_fail_fast_naming_the_parameter(ros_context, bad, needle):
    from ilc_qp_ros.settings import SettingsError

    with pytest.raises((SettingsError, Exception)) as info:
        IlcNode(context=ros_context, parameter_overrides=[Parameter(k, value=v) for k, v in bad.items()])
    assert needle in str(info.value)


def test_node_stays_responsive_while_it_solves(ros_context):
    """The update runs in the worker callback group: a parameter request is answered mid-solve."""
    import threading

    from rclpy.parameter_client import AsyncParameterClient

    ilc = ros_helpers.track(ros_context, IlcNode(context=ros_context, parameter_overrides=[
        Parameter("max_trials", value=3), Parameter("start_delay", value=0.0)]))
    plant = ros_helpers.track(ros_context, SimPlantNode(context=ros_context))
    asker = ros_helpers.track(ros_context, rclpy.create_node("asker", context=ros_context))
    inside, release, events = threading.Event(), threading.Event(), []
    update = ilc.learner.update

    def slow_update(y, z):  # holds the worker until the answer arrived (or 20 s pass)
        inside.set()
        events.append("solve started")
        release.wait(20.0)
        events.append("solve finished")
        return update(y, z)

    ilc.learner.update = slow_update
    ex = MultiThreadedExecutor(num_threads=4, context=ros_context)
    for n in (ilc, plant, asker):
        ex.add_node(n)
    client = AsyncParameterClient(asker, "ilc")
    assert ros_helpers.spin_until(ex, inside.is_set, 30.0, "a trial reaches the solver")
    assert ros_helpers.spin_until(ex, lambda: client.services_are_ready(), 10.0, "parameter services")
    future = client.get_parameters(["max_trials"])
    answered = ros_helpers.spin_until(ex, future.done, 10.0, "parameter answer while solving")
    events.append("answered" if answered else "no answer")
    release.set()
    done = ros_helpers.spin_until(ex, lambda: len(ilc.supervisor.history) >= 2, 30.0, "learning goes on")
    ex.shutdown()
    assert answered, str(answered)
    assert events[:3] == ["solve started", "answered", "solve finished"], events
    assert future.result().values[0].integer_value == 3
    assert done, str(done)
