"""``trial_runner``: run each ILC reference on a robot that follows the ros2_control conventions.

    ros2 run ilc_qp_ros trial_runner --ros-args --params-file ilc_qp_ros/config/trial_runner.yaml

The ILC node speaks a per-trial protocol (one reference ``ilc/reference`` per trial, one
record ``sim_plant/trial`` back); a robot under ros2_control takes commands sample by sample
through a standard controller and reports ``joint_states`` in real time. This node stands
between them, in the robot's namespace:

- **Before every trial** it brings the robot back to the trial's initial state (``home``): a
  smooth minimum-jerk motion of the command inside the joint limits (:func:`.runner.homing_motion`),
  then it holds ``home`` and waits until the robot is at rest there within
  ``position_tolerance`` / ``velocity_tolerance`` for ``settle_samples`` consecutive samples.
- **Every reference is checked** against the joint limits (``joint_limits.<joint>.*``, as
  ros2_control names them: positions, the change per sample as velocity, acceleration, jerk)
  before a single sample is streamed; one that breaks them is refused with an ERROR status
  ``trial_runner: input`` saying which joint, sample and limit. Position and velocity limits
  are required for every joint: without them the runner does not start.
- **Streaming** (``command_interface: forward``): one ``std_msgs/Float64MultiArray`` (one
  position per joint, in ``joints`` order) on ``<controller>/commands`` per controller cycle,
  as ros2_control's ``forward_command_controller`` takes them; the command for the cycle at
  t_k goes out as soon as the joint state of cycle k-1 arrives, and must go out by its
  deadline t_k - ``command_deadline`` T (T/2 by default, :mod:`.runner`). While no trial
  runs it repeats the hold position every
  cycle, as streaming drivers do. ``command_interface: trajectory`` sends each homing motion
  and each trial as one ``trajectory_msgs/JointTrajectory`` (points every T, ``header.stamp``
  the instant of the first) on ``<controller>/joint_trajectory`` instead.
- **The record**: the joint states at the instants t_0 + k T, k = 0..p, found by their stamps
  (within ``stamp_tolerance`` T), give position, velocity and effort (the applied torque); the
  demanded torque and saturation are unknown on a robot, so the record carries the measured
  signals only (``MEASURED_SIGNALS``); the ILC's default ``torque_base: model`` needs neither.
- **Trust**: a record with a sample missing, or of a trial whose commands did not all go out
  by their deadlines, is not published; the per-trial status ``trial_runner: trial`` on
  ``/diagnostics`` says why, with the timing seen: commands' lead before their instants and
  the jitter of their period, the largest stamp offset, the delay of the joint states, the
  homing and settling times, the peak effort (WARN beyond ``max_effort``). The ILC's record
  timeout then republishes the reference under the next index, so the loop goes on.

Time: every instant is on the node's ROS clock, as the joint-state stamps are; with a
simulator on ``/clock`` run it (and every node) with ``use_sim_time:=true``. Reference
indices follow the plant's rules: only indices above the last accepted, except 0, which
starts a new learning run. SIGINT and SIGTERM stop it cleanly (exit status 0).
"""

from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np
from builtin_interfaces.msg import Duration as DurationMsg
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from ilc_qp_ros_msgs_py import (
    DIAGNOSTICS_TOPIC,
    JOINT_STATES_TOPIC,
    REFERENCE_TOPIC,
    RUNNER_NODE_NAME,
    SUBSCRIBER_DEPTH,
    TRIAL_RECORD_TOPIC,
    ContractError,
    TrialRecord,
    decode_joint_state,
    decode_reference,
    diagnostics_qos,
    encode_trial_record,
    joint_states_qos,
    lossless,
    ns_to_stamp,
    reference_qos,
    trial_record_qos,
)
from ilc_qp_ros_msgs_py.fields import specs_of
from ilc_qp_ros_msgs_py.scaffold import Level, RefusalReporter, declare_all, publish_status, run_node

from .runner import (
    AtRest,
    CommandTiming,
    JointLimits,
    RunnerSettings,
    SettingsError,
    check_reference,
    homing_motion,
    limit_specs,
    limits_from_values,
    sample_at,
)

__all__ = ["TrialRunner", "main", "TRIAL_STATUS", "INPUT_STATUS", "HOMING_STATUS"]

#: Joint-state stamps this far (ns) before the latest mean the robot's clock was reset (a simulator
#: restarted); nearer ones are samples that arrived out of order.
CLOCK_RESET_NS = 1_000_000_000
TRIAL_STATUS = "trial_runner: trial"
INPUT_STATUS = "trial_runner: input"
HOMING_STATUS = "trial_runner: homing"


class _Trial:
    """The trial being streamed and the joint states gathered for its record."""

    def __init__(self, index: int, seq: int, r: np.ndarray, t0: int, T_ns: int, deadline: float) -> None:
        self.index, self.seq, self.r, self.t0 = index, seq, r, t0
        self.p = r.shape[0]
        self.timing = CommandTiming(T_ns, deadline)
        self.t_end = t0 + self.p * T_ns          # the instant of the last sample, k = p
        self.stamps: list[int] = []
        self.values: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.receipt_lag_ns: list[int] = []


class TrialRunner(Node):
    """The ``trial_runner`` node; see the module docstring. Raises ``SettingsError`` on bad parameters."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(RUNNER_NODE_NAME, **kwargs)
        try:
            self._setup()
        except BaseException:
            self.destroy_node()
            raise

    def _setup(self) -> None:
        specs = RunnerSettings.specs()
        values = declare_all(self, specs, SettingsError)
        s = self.settings = RunnerSettings(**{specs[k].field: v for k, v in values.items()})
        s.validate()
        self.limits = []
        for joint in s.joints:
            lim = limits_from_values(joint, declare_all(self, limit_specs(joint), SettingsError))
            if not (lim.has_position_limits and lim.has_velocity_limits):
                raise SettingsError(f"joint_limits.{joint}.has_position_limits",
                                    f"joint {joint} needs position and velocity limits (has_position_limits, "
                                    f"min_position, max_position, has_velocity_limits, max_velocity): the runner "
                                    f"streams nothing it cannot check")
            self.limits.append(lim)
        self.home = np.asarray(s.home, dtype=float)
        for joint, h, lim in zip(s.joints, self.home, self.limits, strict=True):
            if not lim.min_position <= h <= lim.max_position:
                raise SettingsError("home", f"home position {h} of joint {joint} is outside its position limits "
                                            f"[{lim.min_position}, {lim.max_position}]")
        self.T_ns = round(s.sample_time * 1e9)
        self.n = len(s.joints)
        # cycles between sending a motion and its first point: the next cycle, or (a trajectory
        # sent whole) trajectory_lead later
        self.lead = 1 if s.command_interface == "forward" else max(1, round(s.trajectory_lead / s.sample_time))
        self.pub_record = self.create_publisher(Float64MultiArray, TRIAL_RECORD_TOPIC, trial_record_qos())
        self.pub_diag = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, diagnostics_qos())
        if s.command_interface == "forward":
            self.pub_cmd = self.create_publisher(Float64MultiArray, f"{s.controller}/commands", 10)
        else:
            self.pub_cmd = self.create_publisher(JointTrajectory, f"{s.controller}/joint_trajectory", 10)
        self.input = RefusalReporter(self, self.pub_diag, status_name=INPUT_STATUS, hardware_id="trial_runner",
                                     topic=self.resolve_topic_name(REFERENCE_TOPIC),
                                     context=lambda: {"last_accepted_index": str(self._last_index)})
        self.create_subscription(Float64MultiArray, REFERENCE_TOPIC, self._on_reference,
                                 lossless(reference_qos()))
        self.create_subscription(JointState, JOINT_STATES_TOPIC, self._on_joint_state,
                                 joint_states_qos(SUBSCRIBER_DEPTH))
        self._last_index: int | None = None
        self._pending: tuple[int, np.ndarray] | None = None
        self._trial: _Trial | None = None
        self._phase = "start"                      # start, homing, settling, ready, running
        self._motion: np.ndarray | None = None     # homing commands still to send
        self._command = self.home.copy()           # the command in force (last sent)
        self._rest = AtRest(self.home, s.position_tolerance, s.velocity_tolerance, s.settle_samples)
        self._last_stamp: int | None = None
        self._seen = 0                             # the stamp of the last cycle seen
        self._cycle_stamp: int | None = None
        self._homing_started = self._settle_started = 0
        self._settle_reported = 0
        self.homing_s = self.settle_s = 0.0
        self.trials_run = self.records_published = self.records_refused = 0
        self.refusals: dict[str, int] = {}
        limits = "; ".join(f"{j} [{lim.min_position:g}, {lim.max_position:g}] rad, {lim.max_velocity:g} rad/s"
                           for j, lim in zip(s.joints, self.limits, strict=True))
        self.get_logger().info(
            f"ready: joints {list(s.joints)}, T = {s.sample_time} s, home {list(s.home)}, limits {limits}; "
            f"commands to {self.pub_cmd.topic_name}, joint states from "
            f"{self.resolve_topic_name(JOINT_STATES_TOPIC)}, "
            f"references from {self.resolve_topic_name(REFERENCE_TOPIC)}")

    # ------------------------------------------------------------------ references
    def _on_reference(self, msg: Float64MultiArray) -> None:
        try:
            ref = decode_reference(msg, channels=self.n)
        except ContractError as exc:
            self.input.refuse(str(exc.kind), f"refused reference ({exc.kind}): {exc}")
            return
        idx = ref.trial_index
        if idx == 0 and self._last_index is not None:
            self.get_logger().info(f"reference for trial 0: a new learning run starts (last accepted "
                                   f"{self._last_index})")
            self._last_index = None
        if self._last_index is not None and idx <= self._last_index:
            kind = "duplicate" if idx == self._last_index else "stale"
            self.input.refuse(kind, f"refused reference ({kind}): trial index {idx} (last accepted "
                                    f"{self._last_index})", Level.OK)
            return
        r = ref.values.reshape(-1, self.n)
        why = check_reference(r, self.home, self.settings.sample_time, self.settings.joints, self.limits)
        if why:
            self._last_index = idx
            self._refuse_count("limits")
            self.input.refuse("limits", f"refused reference for trial {idx} (joint limits): {why}; nothing of it "
                                        f"was streamed", Level.ERROR)
            return
        self._last_index = idx
        if self._pending is not None:
            self.get_logger().info(f"reference for trial {self._pending[0]} superseded by trial {idx} before it ran")
        self._pending = (idx, r.copy())

    def _refuse_count(self, kind: str) -> None:
        self.refusals[kind] = self.refusals.get(kind, 0) + 1

    # ------------------------------------------------------------------ joint states
    def _on_joint_state(self, msg: JointState) -> None:
        try:
            js = decode_joint_state(msg)
        except ContractError as exc:
            self.input.refuse(f"joint_states {exc.kind}", f"refused joint state ({exc.kind}): {exc}")
            return
        try:
            cols = [js.names.index(j) for j in self.settings.joints]
        except ValueError:
            self.input.refuse("joints", f"joint state without the joints {list(self.settings.joints)} "
                                        f"(it names {list(js.names)}); not used", Level.OK)
            return
        stamp = js.stamp_ns
        q, v, e = js.position[cols], js.velocity[cols], js.effort[cols]
        if self._last_stamp is not None and stamp <= self._last_stamp:
            if stamp < self._last_stamp - CLOCK_RESET_NS:
                self._clock_went_back(stamp)
            elif stamp < self._last_stamp and self._trial is not None:  # late, out of order: still a sample
                self._gather(self._trial, stamp, q, v, e)
            return
        self._last_stamp = stamp
        if self._trial is not None:
            self._gather(self._trial, stamp, q, v, e)
        if self._cycle_stamp is not None and stamp - self._cycle_stamp < self.T_ns // 2:
            return  # a faster joint-state stream: one command per controller cycle
        self._cycle_stamp = stamp
        self._cycle(stamp, q, v)

    def _gather(self, trial: _Trial, stamp: int, q: np.ndarray, v: np.ndarray, e: np.ndarray) -> None:
        i = len(trial.stamps)
        while i > 0 and trial.stamps[i - 1] > stamp:
            i -= 1
        trial.stamps.insert(i, stamp)
        trial.values.insert(i, (q, v, e))
        trial.receipt_lag_ns.append(self.get_clock().now().nanoseconds - stamp)

    def _clock_went_back(self, stamp: int) -> None:
        """The robot's clock jumped back (a simulator restarted): whatever runs is void; home again."""
        self.get_logger().warning(f"joint-state stamps went back in time ({self._last_stamp} -> {stamp} ns): "
                                  f"the clock was reset; homing again")
        if self._trial is not None:
            self._finish(self._trial, "the clock went back in time during the trial")
        self._last_stamp = self._cycle_stamp = None
        self._phase = "start"

    def _now(self, s: int) -> int:
        """ROS time now, ns; at least ``s``, the stamp of the cycle just seen (a /clock message may lag it)."""
        return max(self.get_clock().now().nanoseconds, s)

    def _cycle(self, s: int, q: np.ndarray, v: np.ndarray) -> None:
        """The joint state of the cycle at ``s`` is in: choose and send the command for the cycle at s + T."""
        t = s + self.T_ns
        self._seen = s
        trial = self._trial
        if trial is not None and s >= trial.t_end:
            self._finish(trial)
            trial = None
        if self._phase == "start":
            self._start_homing(q, s)
        if self._phase == "running" and trial is not None:
            k = (t - trial.t0) // self.T_ns
            if k < 0:  # a trajectory sent ahead: its first point is still to come
                return
            if k < trial.p:
                self._send(trial.r[k], t, trial)
                return
            self._command = trial.r[-1].copy()
            self._start_homing(self._command, s)
        if self._phase == "homing":
            if self._motion is not None and len(self._motion):
                self._send(self._motion[0], t)
                self._motion = self._motion[1:]
                return
            self._phase, self._settle_started, self._settle_reported = "settling", s, s
            self.homing_s = (s - self._homing_started) * 1e-9
            self._rest.reset()
        if self._phase in ("settling", "ready"):
            at_rest = self._rest.update(q, v)
            if self._phase == "settling" and at_rest:
                self._phase = "ready"
                self.settle_s = (s - self._settle_started) * 1e-9
            elif self._phase == "ready" and not at_rest:
                self._phase, self._settle_started = "settling", s
            elif self._phase == "settling":
                self._report_settling(s)
        if self._phase == "ready" and self._pending is not None and self._trial is None:
            idx, r = self._pending
            self._pending = None
            t0 = s + self.lead * self.T_ns
            self._trial = _Trial(idx, self.trials_run, r, t0, self.T_ns, self.settings.command_deadline)
            self.trials_run += 1
            self._phase = "running"
            if self.settings.command_interface == "trajectory":
                self._send_trajectory(r, t0)
                self._trial.timing.add(t0, self._now(s))
            else:
                self._send(r[0], t, self._trial)
            return
        self._send(self.home if self._phase in ("settling", "ready") else self._command, t)

    def _start_homing(self, start: np.ndarray, s: int) -> None:
        S = self.settings
        self._motion = homing_motion(start, self.home, S.sample_time, self.limits, S.homing_speed,
                                     S.homing_min_duration)
        self._phase, self._homing_started = "homing", s
        if S.command_interface == "trajectory":  # the whole motion at once; the cycles count it down
            self._send_trajectory(self._motion, s + self.lead * self.T_ns)
            self._motion = np.concatenate((np.repeat(self._motion[:1], self.lead - 1, axis=0), self._motion))

    def _report_settling(self, s: int) -> None:
        timeout = self.settings.settle_timeout
        if timeout > 0 and s - self._settle_reported > timeout * 1e9:
            self._settle_reported = s
            dq, dv = self._rest.worst
            publish_status(self, self.pub_diag, HOMING_STATUS, "trial_runner", Level.WARN,
                           f"not at rest at home {(s - self._settle_started) * 1e-9:.1f} s after homing: "
                           f"|q - home| {dq:.3g} rad, |v| {dv:.3g} rad/s; still waiting",
                           {"position_error": repr(dq), "velocity": repr(dv),
                            "position_tolerance": repr(self.settings.position_tolerance),
                            "velocity_tolerance": repr(self.settings.velocity_tolerance)})
            self.get_logger().warning(f"robot not at rest at home {(s - self._settle_started) * 1e-9:.1f} s after "
                                      f"homing (|q - home| {dq:.3g} rad, |v| {dv:.3g} rad/s); still waiting")

    # ------------------------------------------------------------------ commands
    def _send(self, command: np.ndarray, instant: int, trial: _Trial | None = None) -> None:
        self._command = np.asarray(command, dtype=float).copy()
        if self.settings.command_interface == "forward":
            self.pub_cmd.publish(Float64MultiArray(data=self._command.tolist()))
            if trial is not None:
                trial.timing.add(instant, self._now(self._seen))

    def _send_trajectory(self, points: np.ndarray, first_instant: int) -> None:
        msg = JointTrajectory(joint_names=list(self.settings.joints))
        msg.header.stamp = ns_to_stamp(first_instant)
        for i, row in enumerate(np.atleast_2d(points)):
            ns = i * self.T_ns
            msg.points.append(JointTrajectoryPoint(positions=[float(x) for x in row],
                                                   time_from_start=DurationMsg(sec=ns // 10**9, nanosec=ns % 10**9)))
        self.pub_cmd.publish(msg)
        self._command = np.atleast_2d(points)[-1].astype(float).copy()

    # ------------------------------------------------------------------ the record
    def _finish(self, trial: _Trial, void: str = "") -> None:
        """Check the gathered joint states and the command timing; publish the record or say why not."""
        self._trial = None
        instants = trial.t0 + np.arange(trial.p + 1, dtype=np.int64) * self.T_ns
        idx, off = sample_at(np.asarray(trial.stamps, dtype=np.int64), instants,
                             self.settings.stamp_tolerance * self.T_ns)
        timing = trial.timing.summary()
        late = trial.timing.late()
        missing = np.flatnonzero(idx < 0)
        why = void
        if not why and missing.size:
            why = (f"no joint state for {missing.size} of {trial.p + 1} samples (first: k = {int(missing[0])}, "
                   f"instant {int(instants[missing[0]])} ns)")
        sent = set(trial.timing.instants)
        unsent = [k for k in range(trial.p) if int(trial.t0 + k * self.T_ns) not in sent]
        if not why and unsent and self.settings.command_interface == "forward":
            why = (f"{len(unsent)} command(s) never sent (first: r({unsent[0]}); the joint state of the cycle "
                   f"before it did not come in time): the robot held the previous command")
        if not why and late:
            k = late[0]
            margin = round(self.settings.command_deadline * self.T_ns)
            delay = (trial.timing.published[k] - (trial.timing.instants[k] - margin)) * 1e-6
            why = (f"{len(late)} command(s) published after their deadline ({margin * 1e-6:g} ms before their "
                   f"cycle); first: "
                   f"r({k}), {delay:.3f} ms late: the robot may have applied it a period late")
        found = idx[idx >= 0]
        if found.size:
            q = np.array([trial.values[i][0] for i in found])
            effort = np.array([trial.values[i][2] for i in found])
        else:
            q = effort = np.zeros((1, self.n))
        peak_effort = float(np.max(np.abs(effort)))
        over = [j for j, lim in zip(self.settings.joints, self.limits, strict=True)
                if lim.has_effort_limits and np.max(np.abs(effort[:, self.settings.joints.index(j)])) > lim.max_effort]
        outside = [j for c, (j, lim) in enumerate(zip(self.settings.joints, self.limits, strict=True))
                   if np.any(q[:, c] < lim.min_position) or np.any(q[:, c] > lim.max_position)]
        lag = np.asarray(trial.receipt_lag_ns, dtype=float) * 1e-6
        values = {"reference_index": trial.index, "trial_seq": trial.seq, "samples": trial.p + 1,
                  "missing_samples": int(missing.size), "unsent_commands": len(unsent),
                  "stamp_offset_max_ms": repr(float(np.nanmax(off)) * 1e-6 if found.size else math.nan),
                  "joint_state_delay_max_ms": repr(float(lag.max()) if lag.size else math.nan),
                  "homing_s": repr(self.homing_s), "settle_s": repr(self.settle_s),
                  "peak_effort": repr(peak_effort), "effort_over_limit": ",".join(over),
                  "position_outside_limits": ",".join(outside),
                  # which commands were late (the first 20 sample indices): a late one is named even when
                  # a busy machine made earlier ones late too
                  "late_samples": ",".join(str(k) for k in late[:20]),
                  **{k: (repr(v) if isinstance(v, float) else v) for k, v in timing.items()}}
        if why:
            self.records_refused += 1
            values["record"] = "refused"
            publish_status(self, self.pub_diag, TRIAL_STATUS, "trial_runner", Level.WARN,
                           f"record of trial {trial.index} not published: {why}", values)
            self.get_logger().warning(f"trial {trial.index}: record not published: {why}")
            return
        pos = np.array([trial.values[i][0] for i in idx])
        vel = np.array([trial.values[i][1] for i in idx])
        eff = np.array([trial.values[i][2] for i in idx])
        self.pub_record.publish(encode_trial_record(TrialRecord(trial.index, trial.seq, pos, vel, eff)))
        self.records_published += 1
        values["record"] = "published"
        level = Level.WARN if over or outside else Level.OK
        note = "".join((f"; effort past max_effort on {', '.join(over)}" if over else "",
                        f"; position outside its limits on {', '.join(outside)}" if outside else ""))
        publish_status(self, self.pub_diag, TRIAL_STATUS, "trial_runner", level,
                       f"record of trial {trial.index} published" + note, values)
        self.get_logger().info(
            f"trial {trial.index}: {trial.p + 1} samples recorded; commands' lead "
            f"{timing.get('lead_min_ms', math.nan):.3f} ms at least, period jitter "
            f"{timing.get('period_jitter_max_ms', math.nan):.3f} ms at most; homing {self.homing_s:.2f} s, "
            f"settling {self.settle_s:.2f} s; peak effort {peak_effort:.2f} N m{note}")

    def stop_summary(self) -> str:
        return (f"{self.trials_run} trial(s) run, {self.records_published} record(s) published, "
                f"{self.records_refused} not published, {self.refusals.get('limits', 0)} reference(s) refused "
                f"for the joint limits")


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``trial_runner``."""
    options = [(s.name, s.default, s.text) for s in RunnerSettings.specs().values()]
    options += [(f"joint_limits.<joint>.{s.name}", s.default, s.text) for s in specs_of(JointLimits).values()]
    return run_node(lambda context: TrialRunner(context=context), prog="trial_runner",
                    summary="Run each ILC reference on a ros2_control robot: homing, limit check, per-sample "
                            "commands, the trial record from joint_states.",
                    options=options, argv=argv, startup_errors=(SettingsError,))


if __name__ == "__main__":
    sys.exit(main())
