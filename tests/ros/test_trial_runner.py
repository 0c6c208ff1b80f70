"""trial_runner and the streaming plant: a ros2_control robot learned on, in-process and as processes.

- ROS-free decisions of :mod:`ilc_qp_ros.runner`: the joint-limit check (each limit, at and
  past it, the first sample against the home position), the homing motion (inside the limits
  it is given, checked by its own finite differences), sampling by stamps.
- In-process, on the simulated time of the streaming plant (``/clock``, lockstep), so nothing
  waits in real time: the loop learns as the per-trial plant does; a command delivered up to
  a period after it was sent (its deadline is T/2 before its cycle) gives the same record as
  one delivered at once, a later one does not; a reference past the limits is refused with
  nothing streamed; a lost joint state withholds the record; the JointTrajectory interface
  gives the same record as the forward one.
- In real time, in-process: a joint state delayed past the deadline makes a late command,
  and the record is withheld, saying so.
- In-process, ``model_source: identified`` on the streaming robot: three probes, then learning from records
  of measured signals only, the prediction errors on the diagnostics, no torque asked past the limits.
- As processes: ``make demo SCENARIO=streaming`` (the driver) learns >= 1,000-fold in 12 trials
  with no torque past the limits; the runner stops cleanly on SIGTERM.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from ilc_qp_ros.node import IlcNode
from ilc_qp_ros.runner import (
    JointLimits,
    RunnerSettings,
    check_reference,
    homing_motion,
    limit_specs,
    limits_from_values,
    sample_at,
)
from ilc_qp_ros.trial_runner import INPUT_STATUS, TRIAL_STATUS, TrialRunner
from ilc_qp_ros_msgs_py import (
    DIAGNOSTICS_TOPIC,
    JOINT_STATES_TOPIC,
    REFERENCE_TOPIC,
    TRIAL_RECORD_TOPIC,
    decode_trial_record,
    diagnostics_qos,
    encode_reference,
    reference_qos,
    trial_record_qos,
)
from ilc_qp_ros_msgs_py.fields import flatten, unwrap_params_file
from sim_plant.node import SimPlantNode
from sim_plant.params import PlantParams
from sim_plant.physics import simulate_trial

import ros_helpers

REPO = ros_helpers.REPO
T = 0.01
LIMIT = 115.0
SIM = [Parameter("use_sim_time", value=True)]


def _file_params(path) -> list[Parameter]:
    values = flatten(unwrap_params_file(yaml.safe_load((REPO / path).read_text()), ValueError))
    return [Parameter(k, value=v) for k, v in values.items()]


def _over(base: list[Parameter], **changes) -> list[Parameter]:
    keep = [p for p in base if p.name not in changes]
    return keep + [Parameter(k.replace("__", "."), value=v) for k, v in changes.items()]


PLANT = _file_params("sim_plant/config/streaming.yaml")
RUNNER = _file_params("ilc_qp_ros/config/trial_runner.yaml")


# ------------------------------------------------------------------------------------------ ROS-free


LIM = JointLimits(has_position_limits=True, min_position=-0.5, max_position=3.0, has_velocity_limits=True,
                  max_velocity=8.0, has_acceleration_limits=True, max_acceleration=2000.0,
                  has_jerk_limits=True, max_jerk=1e6)


def test_every_joint_limit_is_checked_at_and_past_it():
    home = [0.0]
    ok = np.linspace(0.0, 1.0, 101)[1:, None]  # 1 rad in 1 s: 1 rad/s, no jerk to speak of
    assert check_reference(ok, home, T, ["joint1"], [LIM]) == ""
    r = ok.copy()
    r[57, 0] = 3.0001  # past max_position (the velocity jump is checked too, but position comes first)
    why = check_reference(r, home, T, ["joint1"], [JointLimits(has_position_limits=True, min_position=-0.5,
                                                               max_position=3.0)])
    assert "joint joint1" in why and "r(57)" in why and "position 3.0001" in why
    # the change per sample, the first one from the home position: 8 rad/s at the limit, past it refused
    at = np.full((10, 1), 8.0 * T)
    lim_v = JointLimits(has_position_limits=True, min_position=-0.5, max_position=3.0, has_velocity_limits=True,
                        max_velocity=8.0)
    assert check_reference(at, home, T, ["joint1"], [lim_v]) == ""
    why = check_reference(at * 1.001, home, T, ["joint1"], [lim_v])
    assert "r(0)" in why and "velocity" in why and "the home position" in why
    # acceleration: second differences / T^2 (home before r(0) twice: at rest)
    acc = np.cumsum(np.cumsum(np.full(20, 100.0 * T * T)))[:, None]  # 100 rad/s^2 from rest
    lim_a = JointLimits(has_position_limits=True, min_position=-0.5, max_position=3.0, has_acceleration_limits=True,
                        max_acceleration=100.0 * (1 + 1e-9))
    assert check_reference(acc, home, T, ["joint1"], [lim_a]) == ""
    why = check_reference(acc, home, T, ["joint1"], [JointLimits(**{**lim_a.__dict__, "max_acceleration": 99.0})])
    assert "acceleration" in why and "r(0)" in why
    # jerk: the same ramp of acceleration starts with a jerk of 100 / T = 1e4 rad/s^3
    why = check_reference(acc, home, T, ["joint1"], [JointLimits(**{**lim_a.__dict__, "has_jerk_limits": True,
                                                                    "max_jerk": 9e3})])
    assert "jerk" in why
    # every joint is checked, by its own limits, in the order of the reference's channels
    two = np.column_stack([ok[:, 0], -ok[:, 0]])
    why = check_reference(two, [0.0, 0.0], T, ["a", "b"], [LIM, lim_v])
    assert "joint b" in why and "position -" in why


def test_joint_limit_parameters_are_ros2_controls_names():
    specs = limit_specs("elbow")
    assert {"joint_limits.elbow.has_position_limits", "joint_limits.elbow.min_position",
            "joint_limits.elbow.max_position", "joint_limits.elbow.has_velocity_limits",
            "joint_limits.elbow.max_velocity", "joint_limits.elbow.has_acceleration_limits",
            "joint_limits.elbow.max_acceleration", "joint_limits.elbow.has_jerk_limits",
            "joint_limits.elbow.max_jerk", "joint_limits.elbow.has_effort_limits",
            "joint_limits.elbow.max_effort"} == set(specs)
    values = {name: spec.default for name, spec in specs.items()}
    values.update({"joint_limits.elbow.has_position_limits": True, "joint_limits.elbow.min_position": 1.0,
                   "joint_limits.elbow.max_position": 0.5})
    with pytest.raises(ValueError, match="min_position"):
        limits_from_values("elbow", values)


@pytest.mark.parametrize("start,home,speed", [(2.35, 0.0, 0.25), (-0.4, 1.2, 0.5), (0.0, 0.0, 1.0), (1e-3, 0.0, 0.1)])
def test_homing_is_a_smooth_motion_within_the_limits_to_home(start, home, speed):
    x = homing_motion([start], [home], T, [LIM], speed, 0.2)
    assert x[-1, 0] == home and x.shape[1] == 1
    path = np.concatenate(([start] * 3, x[:, 0]))
    v, a, j = (np.abs(np.diff(path, n)).max() / T**n for n in (1, 2, 3))
    assert v <= speed * LIM.max_velocity * (1 + 1e-12)
    assert a <= speed * LIM.max_acceleration * (1 + 1e-12)
    assert j <= speed * LIM.max_jerk * (1 + 1e-12)
    lo, hi = min(start, home), max(start, home)
    assert np.all((x >= lo - 1e-15) & (x <= hi + 1e-15))  # between start and home: inside the position limits
    if start != home:  # monotone, and not slower than needed: the velocity limit binds within a sample
        assert np.all(np.diff(path) * np.sign(home - start) >= 0)
        assert len(x) * T >= max(0.2, 1.875 * abs(home - start) / (speed * LIM.max_velocity)) - 1e-12


def test_samples_are_taken_by_their_stamps():
    stamps = np.array([0, 10, 20, 31, 40, 70]) * 1_000_000
    instants = np.array([0, 10, 20, 30, 40, 50, 60]) * 1_000_000
    idx, off = sample_at(stamps, instants, 2.5e6)
    assert idx.tolist() == [0, 1, 2, 3, 4, -1, -1]
    assert off[3] == 1e6 and math.isnan(off[5])


def test_runner_settings_check_joints_and_home():
    with pytest.raises(ValueError, match="home"):
        RunnerSettings(joints=("a", "b"), home=(0.0,)).validate()
    with pytest.raises(ValueError, match="joints"):
        RunnerSettings(joints=("a", "a"), home=(0.0, 0.0)).validate()


# ------------------------------------------------------------------------------------------ in-process


class Spy:
    """Records, references and the runner's statuses, as a monitor sees them; publishes references."""

    def __init__(self, context, name="runner_spy"):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray

        self.node = rclpy.create_node(name, context=context)
        self.records, self.statuses, self.commands = [], [], []
        self.node.create_subscription(Float64MultiArray, TRIAL_RECORD_TOPIC,
                                      lambda m: self.records.append(decode_trial_record(m)), trial_record_qos(100))
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._diag, diagnostics_qos(1000))
        self.node.create_subscription(Float64MultiArray, "forward_position_controller/commands",
                                      lambda m: self.commands.append(list(m.data)), 1000)
        self.pub = self.node.create_publisher(Float64MultiArray, REFERENCE_TOPIC, reference_qos())

    def _diag(self, msg):
        for s in msg.status:
            self.statuses.append((s.name, s.level[0], s.message, {kv.key: kv.value for kv in s.values}))

    def named(self, name):
        return [s for s in self.statuses if s[0] == name]


def _loop(ctx, plant=PLANT, runner=RUNNER, runner_args=None, ilc=None):
    nodes = [ros_helpers.track(ctx, SimPlantNode(context=ctx, parameter_overrides=plant)),
             ros_helpers.track(ctx, TrialRunner(context=ctx, parameter_overrides=runner, cli_args=runner_args))]
    if ilc is not None:
        nodes.append(ros_helpers.track(ctx, IlcNode(context=ctx, parameter_overrides=ilc)))
    return nodes


def test_the_streaming_robot_learns_as_the_per_trial_plant(ros_context):
    import rclpy

    trials = 12
    ilc_params = [Parameter("max_trials", value=trials), Parameter("start_delay", value=0.0)]
    with rclpy.Context() as solo:  # the per-trial plant, the reference of what learning gives
        solo.test_nodes = []
        try:
            ilc = ros_helpers.track(solo, IlcNode(context=solo, parameter_overrides=ilc_params))
            plant = ros_helpers.track(solo, SimPlantNode(context=solo))
            per_trial = ros_helpers.learned_errors(solo, [ilc, plant], ilc, trials)
        finally:
            for n in solo.test_nodes:
                n.destroy_node()
    spy = Spy(ros_context)
    ros_helpers.track(ros_context, spy.node)
    # A streamed trial is the runner's homing and settling (3.7 s simulated) and the trial (1 s): more
    # than the automatic record timeout (3 p T + 7 s = 10 s of wall-clock time) allows where simulated
    # time runs slower than real time (a loaded machine), and a timed-out trial is not learned from, so
    # the sequences would differ. The timeout is a wall-clock budget here: 60 s.
    plant, runner, ilc = _loop(ros_context, ilc=ilc_params + SIM + [Parameter("record_timeout", value=60.0)])
    t0 = time.monotonic()
    streamed = ros_helpers.learned_errors(ros_context, [plant, runner, ilc, spy.node], ilc, trials)
    wall = time.monotonic() - t0
    print(f"\nper-trial plant: {['%.4g' % e for e in per_trial]}\nstreaming robot: {['%.4g' % e for e in streamed]}"
          f"\n{trials} trials in {wall:.1f} s wall, {plant.streaming.t_ns * 1e-9:.1f} s simulated; "
          f"{plant.streaming.summary()}")
    # the same learning: the robot starts each trial at rest within 1e-8 rad of the reset state;
    # that start offset moves the error by a few 1e-13 rad, which is 0.2 % of the 1e-10 rad
    # reached by trial 10 at s = 1e-6: the floor of the comparison is 1e-11 of the first error
    np.testing.assert_allclose(streamed, per_trial, rtol=1e-3, atol=1e-11 * per_trial[0])
    assert streamed[11] <= 1e-3 * streamed[0]
    assert runner.records_published == trials and runner.records_refused == 0
    # no torque past the limits: the applied torque (effort) never is, and the controller never asked the
    # actuator for more than 1e-7 of its limit beyond it (the learned torque rides the limit)
    assert all(np.max(np.abs(r.applied_torque)) <= LIMIT * (1 + 1e-12) for r in spy.records)
    assert plant.streaming.plant.max_excess <= 1e-7 * LIMIT
    assert all(r.measured_only and r.demanded_torque is None for r in spy.records)
    timing = [s[3] for s in spy.named(TRIAL_STATUS)]
    assert len(timing) >= trials and all(t["record"] == "published" for t in timing)
    assert all(float(t["lead_min_ms"]) >= 0.5 * T * 1e3 and t["late_commands"] == "0" for t in timing)


def _one_trial(ctx, r, plant=PLANT, runner=RUNNER, index=0, timeout=60.0):
    """Run the reference r (index ``index``) on a fresh streaming plant through a runner; the spy."""
    spy = Spy(ctx, f"spy_{index}_{time.monotonic_ns()}")
    ros_helpers.track(ctx, spy.node)
    plant_node, runner_node = _loop(ctx, plant=plant, runner=runner)
    ex = ros_helpers.make_executor(ctx, [plant_node, runner_node, spy.node])
    try:
        assert ros_helpers.spin_until(ex, lambda: spy.pub.get_subscription_count() > 0, 20.0, "runner matched")
        spy.pub.publish(encode_reference(index, r))
        done = ros_helpers.spin_until(ex, lambda: bool(spy.named(TRIAL_STATUS)), timeout, "trial done")
        assert done, str(done)
        ros_helpers.spin_until(ex, lambda: bool(spy.records) or spy.named(TRIAL_STATUS)[0][3]["record"] != "published",
                               5.0, "record")
    finally:
        ex.shutdown()
    for n in (plant_node, runner_node, spy.node):
        n.destroy_node()
    ctx.test_nodes.clear()
    return spy, plant_node, runner_node


def _smooth_reference(p=100):
    t = np.arange(p) * T
    return 0.5 * (1 - np.cos(np.pi * t / (p * T)))  # 0 -> 1 rad, within every limit of trial_runner.yaml


@pytest.mark.parametrize("latency,same", [(0.0, True), (0.5, True), (0.98, True), (1.5, False)])
def test_a_command_up_to_a_period_late_gives_the_same_record(ros_context, latency, same):
    """In lockstep the runner sends r(k) a period T before its cycle (deadline: T/2 before); the plant
    delays each command by ``latency`` T. Up to T the record is the per-trial plant's, exactly (the robot
    starts at rest at q0); later, the robot applied every command a period late (one more period at home)."""
    r = _smooth_reference()
    spy, plant, _ = _one_trial(ros_context, r, plant=_over(PLANT, command_latency=latency * T))
    assert len(spy.records) == 1, spy.named(TRIAL_STATUS)
    rec = spy.records[0]
    expect = simulate_trial(PlantParams(), r)
    late = simulate_trial(PlantParams(), np.concatenate(([0.0], r[:-1])))
    err_same = np.max(np.abs(rec.position[:, 0] - expect.measured))
    err_late = np.max(np.abs(rec.position[:, 0] - late.measured))
    if same:
        assert err_same == 0.0 and np.array_equal(rec.applied_torque[:, 0], expect.applied_torque)
    else:
        assert err_same > 1e-3 and err_late == 0.0


def test_a_reference_past_the_joint_limits_is_refused_and_nothing_of_it_is_streamed(ros_context):
    bad = _smooth_reference()
    bad[0] = 0.2  # a jump of 0.2 rad in one sample from home: 20 rad/s, past max_velocity 8 rad/s
    spy = Spy(ros_context)
    ros_helpers.track(ros_context, spy.node)
    plant, runner = _loop(ros_context)
    ex = ros_helpers.make_executor(ros_context, [plant, runner, spy.node])
    try:
        assert ros_helpers.spin_until(ex, lambda: spy.pub.get_subscription_count() > 0 and len(spy.commands) >= 5,
                                      20.0, "runner matched and streaming")
        spy.pub.publish(encode_reference(0, bad))
        assert ros_helpers.spin_until(ex, lambda: bool(spy.named(INPUT_STATUS)), 20.0, "refusal")
        n = len(spy.commands)
        assert ros_helpers.spin_until(ex, lambda: len(spy.commands) >= n + 50, 20.0, "50 periods more")
        streamed_while_refused = list(spy.commands)
        spy.pub.publish(encode_reference(1, _smooth_reference()))  # the loop goes on with a good one
        assert ros_helpers.spin_until(ex, lambda: bool(spy.records), 60.0, "the next, good reference runs")
    finally:
        ex.shutdown()
    name, level, message, values = spy.named(INPUT_STATUS)[0]
    assert level == 2 and values["kind"] == "limits" and "joint joint1" in message and "r(0)" in message
    assert "velocity 20" in message and "nothing of it was streamed" in message
    assert streamed_while_refused and all(c == [0.0] for c in streamed_while_refused)
    assert [r.reference_index for r in spy.records] == [1] and runner.refusals == {"limits": 1}


def _stamp_ns(msg: JointState) -> int:
    return msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec


def _relayed_loop(ctx, plant, runner, k: int, divert):
    """A plant and a runner whose joint states pass through a relay on the spy's node: every one is
    passed on except that of sample ``k`` of the runner's trial, which goes to ``divert(msg)``.
    Returns the spy, the plant and runner nodes, and the relay's publisher."""
    spy = Spy(ctx)
    ros_helpers.track(ctx, spy.node)
    plant_node, runner_node = _loop(ctx, plant=plant, runner=runner,
                                    runner_args=["--ros-args", "-r", "joint_states:=relay/joint_states"])
    relay_pub = spy.node.create_publisher(JointState, "relay/joint_states", 1000)

    def relay(msg):
        trial = runner_node._trial
        if trial is not None and _stamp_ns(msg) == trial.t0 + k * runner_node.T_ns:
            divert(msg)
            return
        relay_pub.publish(msg)

    spy.node.create_subscription(JointState, JOINT_STATES_TOPIC, relay, 1000)
    return spy, plant_node, runner_node, relay_pub


def test_a_lost_joint_state_withholds_the_record(ros_context):
    """A relay between the robot and the runner drops the joint state of sample 40 of the trial."""
    dropped = []
    spy, plant, runner, _ = _relayed_loop(ros_context, _over(PLANT, lockstep_timeout=0.05), RUNNER, 40,
                                          lambda msg: dropped.append(_stamp_ns(msg)))
    ex = ros_helpers.make_executor(ros_context, [plant, runner, spy.node])
    try:
        assert ros_helpers.spin_until(ex, lambda: spy.pub.get_subscription_count() > 0, 20.0, "runner matched")
        spy.pub.publish(encode_reference(0, _smooth_reference()))
        assert ros_helpers.spin_until(ex, lambda: bool(spy.named(TRIAL_STATUS)), 60.0, "trial done")
    finally:
        ex.shutdown()
    _, level, message, values = spy.named(TRIAL_STATUS)[0]
    assert len(dropped) == 1 and not spy.records and runner.records_refused == 1
    assert level == 1 and values["record"] == "refused" and values["missing_samples"] == "1"
    assert "no joint state for 1 of 101 samples (first: k = 40" in message
    assert values["unsent_commands"] == "1"  # r(41) waited for the state of cycle 40, which never came


def test_a_command_sent_past_its_deadline_withholds_the_record_in_real_time(ros_context):
    """Real time (the node clock, no /clock), T = 50 ms: the relay holds the joint state of sample 10 for
    0.8 T, so the runner sends r(11) 0.3 T past its deadline (and before the state of cycle 11 comes); the
    record is not published and the status says why. (Held past the next cycle's state, it would come out
    of order and r(11) would never be sent: a record refused as well, for that reason.)"""
    Tl = 0.05
    plant_rt = _over(PLANT, publish_clock=False, lockstep=False, T=Tl)
    runner_rt = _over(RUNNER, use_sim_time=False, sample_time=Tl)
    held = []
    spy, plant, runner, relay_pub = _relayed_loop(ros_context, plant_rt, runner_rt, 10,
                                                  lambda msg: held.append((time.monotonic() + 0.8 * Tl, msg)))

    def release():
        while held and time.monotonic() >= held[0][0]:
            relay_pub.publish(held.pop(0)[1])

    spy.node.create_timer(0.001, release)
    ex = ros_helpers.make_executor(ros_context, [plant, runner, spy.node])
    try:
        assert ros_helpers.spin_until(ex, lambda: spy.pub.get_subscription_count() > 0, 20.0, "runner matched")
        spy.pub.publish(encode_reference(0, _smooth_reference(30)))
        assert ros_helpers.spin_until(ex, lambda: bool(spy.named(TRIAL_STATUS)), 30.0, "trial done")
    finally:
        ex.shutdown()
    _, level, message, values = spy.named(TRIAL_STATUS)[0]
    assert not spy.records and values["record"] == "refused" and level == 1
    # r(11) is late (the held joint state); on a busy machine others may be late too, and come first
    assert "published after their deadline" in message and "11" in values["late_samples"].split(","), message
    assert int(values["late_commands"]) >= 1 and float(values["joint_state_delay_max_ms"]) >= 0.7 * Tl * 1e3


def test_the_joint_trajectory_interface_gives_the_same_record(ros_context):
    """The runner sends each motion as one JointTrajectory (first point trajectory_lead ahead); the plant,
    free-running at 4x real time (no lockstep), holds each point's position from its instant on."""
    r = _smooth_reference()
    plant = _over(PLANT, trajectory_controller="joint_trajectory_controller", lockstep=False, real_time_factor=4.0)
    runner = _over(RUNNER, command_interface="trajectory", controller="joint_trajectory_controller")
    spy, _, _ = _one_trial(ros_context, r, plant=plant, runner=runner)
    assert len(spy.records) == 1, spy.named(TRIAL_STATUS)
    expect = simulate_trial(PlantParams(), r)
    np.testing.assert_array_equal(spy.records[0].position[:, 0], expect.measured)


# ------------------------------------------------------------------------------------------ processes


def test_make_demo_streaming_learns_a_thousandfold_in_12_trials(tmp_path):
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, str(REPO / "tools" / "demo.py"), "--scenario", "streaming", "--out",
                           str(tmp_path)], capture_output=True, text=True, timeout=300, env=ros_helpers.ros_env(),
                          cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    rows = json.loads((tmp_path / "streaming" / "report" / "summary.json").read_text())
    rms = [row["rms_error"] for row in rows]
    print(f"\nmake demo SCENARIO=streaming: {time.monotonic() - t0:.1f} s; kept rms {['%.4g' % e for e in rms]}")
    assert len(rows) == 15 and rms[11] <= 1e-3 * rms[0]
    per_joint = {"joints", "rms_error_per_joint", "rms_error_all_per_joint", "max_abs_torque_per_joint",
                 "max_abs_torque_demand_per_joint", "saturated_samples_per_joint"}  # one entry each: one joint
    assert set(rows[0]) == {"trial", "rms_error", "rms_error_all", "max_abs_torque", "max_abs_torque_demand",
                            "saturated_samples", "qp_status", "qp_solve_ms", "qp_iterations", "phase",
                            "source"} | per_joint
    assert rows[0]["joints"] == ["joint1"] and rows[0]["max_abs_torque_per_joint"] == [rows[0]["max_abs_torque"]]
    assert rows[0]["rms_error_per_joint"] == [rows[0]["rms_error"]]
    assert [row["phase"] for row in rows[:14]] == ["learning"] * 14  # no identification trials (model_source nominal)
    assert max(row["max_abs_torque"] for row in rows) <= LIMIT * (1 + 1e-12)
    assert all(row["max_abs_torque_demand"] is None and row["saturated_samples"] is None for row in rows)
    said = [x for x in proc.stdout.splitlines() if x.startswith(("runner:", "plant:"))]
    assert "runner: 15 record(s) published, 0 not published" in proc.stdout, said
    line = next(x for x in proc.stdout.splitlines() if x.startswith("plant: "))
    assert float(line.split("max_excess ")[1].split()[0]) <= 1e-7 * LIMIT, line
    for name in ("streaming.mcap", "metadata.yaml", "report/overview.png", "report/torque.png",
                 "logs/trial_runner.log"):
        assert (tmp_path / "streaming" / name).is_file(), name


def test_the_runner_stops_cleanly_on_sigterm(processes):
    from ament_index_python.packages import get_package_prefix

    exe = str(__import__("pathlib").Path(get_package_prefix("ilc_qp_ros")) / "lib" / "ilc_qp_ros" / "trial_runner")
    proc = processes.start("runner", [sys.executable, exe, "--ros-args", "--params-file",
                                      str(REPO / "ilc_qp_ros" / "config" / "trial_runner.yaml")])
    assert ros_helpers.wait_for(lambda: "ready: joints" in processes.log("runner"), 30.0), processes.log("runner")
    assert ros_helpers.stop_process(proc, signal.SIGTERM) == 0
    log = processes.log("runner")
    assert log.count("stopped (SIGTERM)") == 1 and "Traceback" not in log, log


def test_the_identified_mode_learns_on_the_streaming_robot(ros_context):
    """model_source identified through trial_runner (records of measured signals only, no saturation
    flags, no demanded torque): three probing trials, then learning, the prediction errors on /diagnostics,
    and no torque asked beyond the limits."""
    trials = 6  # three probes, three learning trials (about 10 s of wall time each on a loaded machine)
    ilc_params = [Parameter("max_trials", value=trials), Parameter("start_delay", value=0.0),
                  Parameter("model_source", value="identified"),
                  Parameter("record_timeout", value=60.0)]  # the robot's timing is the other tests' subject
    spy = Spy(ros_context, "identified_spy")
    ros_helpers.track(ros_context, spy.node)
    plant, runner, ilc = _loop(ros_context, ilc=ilc_params + SIM)
    ex = ros_helpers.make_executor(ros_context, [plant, runner, ilc, spy.node])
    try:  # every trial's status, the identification trials' included
        res = ros_helpers.spin_until(ex, lambda: len(spy.named("ilc_qp_ros: learning")) >= trials, 240.0,
                                     f"{trials} trials")
        assert res, str(res)
    finally:
        ex.shutdown()
    learning = [s[3] for s in spy.named("ilc_qp_ros: learning")][:trials]
    rms = [float(v["rms_error"]) for v in learning]
    print(f"\nidentified on the streaming robot: {['%.3g' % e for e in rms]}; phases {[v['phase'] for v in learning]}")
    assert [v["phase"] for v in learning] == ["identification"] * 3 + ["learning"] * (trials - 3)
    for v in learning[3:]:  # the prediction of every learning trial was measured against it
        assert math.isfinite(float(v["prediction_error_z_max"])) and math.isfinite(float(v["prediction_error_y_max"]))
    assert rms[-1] <= 1e-3 * rms[3], rms  # learnt a thousandfold from the first learning trial
    assert all(r.measured_only and r.demanded_torque is None for r in spy.records)
    assert all(np.max(np.abs(r.applied_torque)) <= LIMIT * (1 + 1e-12) for r in spy.records)
    assert plant.streaming.plant.max_excess <= 1e-7 * LIMIT
    assert runner.records_published >= trials and runner.records_refused == 0
