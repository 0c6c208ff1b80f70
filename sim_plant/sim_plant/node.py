"""``sim_plant_node``: the simulated robot (the one-link plant, or an n-link arm) as a ROS 2 node.

Run::

    ros2 run sim_plant sim_plant_node --ros-args --params-file sim_plant/config/default.yaml
    ros2 run sim_plant sim_plant_node --ros-args --params-file sim_plant/config/two_link.yaml

Behaviour (topic contract: :mod:`ilc_qp_ros_msgs_py`):

* the parameter ``links`` picks the plant, once at start: 0 (the default) the one-link robot
  (:mod:`sim_plant.physics`, parameters :class:`~sim_plant.params.PlantParams`); n >= 1 the
  n-link arm (:mod:`sim_plant.arm`, parameters :class:`~sim_plant.arm.ArmParams`, per-joint
  lists of n entries). With n joints a reference carries n channels (one per joint, in
  ``joint_names`` order), every joint state all n joints and the trial record n joints;

* ``mode: streaming`` makes it a robot under ros2_control conventions instead (commands
  sample by sample, state kept, simulated time on ``/clock``): :mod:`sim_plant.streaming`.
  The rest of this list is ``mode: trial`` (the default);
* topic names are relative (``--ros-args -r __ns:=/robot1`` moves them all);
* subscribes to ``ilc/reference`` (reliable, transient local: a late-starting plant
  still gets the latest reference); every *new* valid reference runs one trial;
* a reference is rejected, with a rate-limited warning naming the problem and a
  rate-limited WARN status ``sim_plant: input`` on ``/diagnostics``, when it is empty,
  its layout is wrong, it has the wrong number of samples (not ``p``) or channels (not n),
  holds non-finite values or implausible ones (|r| > ``MAX_ABS_REFERENCE``), or its
  trial index is not above the last accepted one (stale or duplicate); the plant keeps
  the last valid reference. Trial index 0 always starts a new learning run (an ILC that
  restarted from scratch): it is accepted and resets the index history;
* for every trial it publishes ``joint_states`` at every sample k = 0..p (position =
  measured angle, velocity, effort = applied torque); then one per-trial record on
  ``sim_plant/trial`` (``TrialRecord``: the reference index used, the plant's trial
  sequence number, position, velocity, applied and demanded torque, saturated flags);
* joint-state stamps are on the node's clock (system time, or ``/clock`` with
  ``use_sim_time``) and never run ahead of it: with ``real_time_factor`` r > 0 sample k is
  stamped ``t_start + k T / r``, the instant it is due (so ``t_start + k T`` in real time),
  and published then; as fast as possible (r = 0), where a trial's simulated second takes
  a few milliseconds, each sample is stamped with the instant it is published. Stamps
  strictly increase. The sample time of the trial is T whatever the stamps: the ILC's
  diagnostics state it (``sample_time``);
* ``real_time_factor`` 0 runs a trial as fast as possible; r > 0 publishes sample k at
  ``k T / r`` wall-clock seconds after the trial start (the record after the last one);
* while anyone subscribes to ``/joint_states``, the samples go out at most
  ``joint_states_rate`` per second (a fast trial is paced to it) and, after each trial,
  the plant waits until every subscriber has acknowledged them (:mod:`sim_plant.acks`:
  at most 5 s, so a reader stalled for less loses nothing; after a wait that ran out,
  not at all for 10 s, then 1 s probes until one is answered): the writer keeps one
  trial, so no sample is overwritten before a reader has it, and a subscriber that
  takes that many messages per second gets every one. Without subscribers trials run
  at full speed. ``wait_for_observers`` holds the first trial
  until that many subscribers are matched;
* the reference subscription keeps every message until taken (``lossless``, KEEP_ALL), so
  a flood of bad references cannot push the good one out before the plant takes it;
* ``repeat_period`` > 0 reruns the last valid reference (same reference index, next
  sequence number) that many seconds after the previous trial started, while no new
  reference arrives — as the paper allows while the next reference is computed.

Every plant parameter (:mod:`sim_plant.params`) is a ROS parameter with description
and range; changes at run time are validated as a whole (the change is refused with
the reason otherwise) and take effect at once, or at the next trial if a paced trial
is being published. ``p`` is read-only (it sizes the joint-state QoS depth). SIGINT and
SIGTERM stop the node cleanly, also in the middle of a trial (exit status 0).
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.timer import Timer
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from ilc_qp_ros_msgs_py import (
    DIAGNOSTICS_TOPIC,
    JOINT_STATES_ACK_WAIT_S,
    JOINT_STATES_TOPIC,
    PLANT_NODE_NAME,
    REFERENCE_TOPIC,
    TRIAL_RECORD_TOPIC,
    ContractError,
    TrialRecord,
    decode_reference,
    diagnostics_qos,
    encode_joint_state,
    encode_trial_record,
    joint_states_qos,
    lossless,
    reference_qos,
    trial_record_qos,
)
from ilc_qp_ros_msgs_py.scaffold import LOG_PERIOD_S, RefusalReporter, declare_all, run_node

from .acks import AckGate
from .arm import LINKS_SPEC, ArmParams, ArmPlant, ArmTrialResult, arm_param_specs
from .params import ParameterError, PlantParams, param_specs
from .physics import Plant, TrialResult
from .streaming import StreamingLoop, command_topic, trajectory_topic

__all__ = ["SimPlantNode", "main"]

#: Seconds between two warnings (and input statuses) of the same kind of rejected reference.
REJECT_LOG_PERIOD_S = LOG_PERIOD_S
#: References with any |r(k)| above this (rad; N m for the open_loop controller) are implausible.
MAX_ABS_REFERENCE = 1e3
#: Name of the DiagnosticStatus reporting rejected references.
INPUT_STATUS_NAME = "sim_plant: input"
#: Service-timer period for paced trials, repeats and chunked publishing, s.
TICK_S = 0.005
#: Joint-state messages published in one callback at the most, so that the executor stays
#: responsive during long trials.
PUBLISH_BURST = 1000


@dataclass
class _Active:
    """A paced trial being published."""

    result: TrialResult | ArmTrialResult
    reference_index: int
    seq: int
    stamp0_ns: int
    wall0: float
    next_k: int = 0


class SimPlantNode(Node):
    """The plant node; see the module docstring. Keyword arguments go to ``rclpy.node.Node``."""

    def __init__(self, node_name: str = PLANT_NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self._lock = threading.RLock()
        try:
            links = declare_all(self, {LINKS_SPEC.name: LINKS_SPEC}, ParameterError)[LINKS_SPEC.name]
            if links == 0:
                self._specs = param_specs()
                self._plant = Plant(PlantParams.from_dict(declare_all(self, self._specs, ParameterError)))
            else:
                self._specs = {k: v for k, v in arm_param_specs().items() if k != LINKS_SPEC.name}
                values = declare_all(self, self._specs, ParameterError)
                self._plant = ArmPlant(ArmParams.from_dict({**values, LINKS_SPEC.name: links}))
        except ParameterError:
            self.destroy_node()
            raise
        p = self._plant.params.p
        self._pending: tuple[int, np.ndarray] | None = None
        self._last_valid: tuple[int, np.ndarray] | None = None
        self._last_index: int | None = None
        self._staged: PlantParams | None = None
        self._active: _Active | None = None
        self._seq = 0
        self._last_start_wall = 0.0  # monotonic time of the last trial's start (read once one ran)
        self._stamp_floor_ns = 0
        self._timer: Timer | None = None
        # Joint-state pacing: a token bucket holding at most one trial's samples (the contract's
        # reader depth), refilled at joint_states_rate.
        self._tokens = float(p + 1)
        self._tokens_at = time.monotonic()
        self._waiting_logged = False
        #: the acknowledgement waits after each trial (sim_plant.acks)
        self._acks = AckGate(wait_s=JOINT_STATES_ACK_WAIT_S)

        self._pub_js = self.create_publisher(JointState, JOINT_STATES_TOPIC, joint_states_qos(p + 1))
        self._pub_diag = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, diagnostics_qos())
        self.streaming: StreamingLoop | None = None
        P = self._plant.params
        if P.mode == "streaming":
            self.input = RefusalReporter(self, self._pub_diag, status_name=INPUT_STATUS_NAME, hardware_id="sim_plant",
                                         topic=self.resolve_topic_name(command_topic(P.command_controller)))
            self.streaming = StreamingLoop(self, P, self._pub_js, self._pub_diag,
                                           lambda kind, text: self.input.refuse(kind, f"refused {text}"))
            self.add_on_set_parameters_callback(self._on_set_parameters)
            clock = "simulated time on /clock" + (", lockstep" if P.lockstep else "") if P.publish_clock else \
                "the node's clock, real time"
            self.get_logger().info(
                f"ready (streaming): T={P.T} s, limits [{P.u_min}, {P.u_max}] N m, controller {P.controller}; "
                f"following {self.resolve_topic_name(command_topic(P.command_controller))}"
                + (f" and {self.resolve_topic_name(trajectory_topic(P.trajectory_controller))}"
                   if P.trajectory_controller else "")
                + f"; {self._pub_js.topic_name} every sample period, on {clock}")
            return
        self._pub_rec = self.create_publisher(Float64MultiArray, TRIAL_RECORD_TOPIC, trial_record_qos())
        self.input = RefusalReporter(self, self._pub_diag, status_name=INPUT_STATUS_NAME, hardware_id="sim_plant",
                                     topic=self.resolve_topic_name(REFERENCE_TOPIC),
                                     context=lambda: {"last_accepted_index": str(self._last_index)})
        # Its own callback group: under a multi-threaded executor the service timer (always ready
        # while a trial or repeats run) cannot starve the reference subscription; the lock orders them.
        self._sub = self.create_subscription(Float64MultiArray, REFERENCE_TOPIC, self._on_reference,
                                             lossless(reference_qos()),
                                             callback_group=MutuallyExclusiveCallbackGroup())
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._update_timer()
        P = self._plant.params
        if isinstance(P, ArmParams):
            plant = (f"{P.links}-link arm, joints {', '.join(P.joint_names)}, limits "
                     + ", ".join(f"[{lo}, {hi}]" for lo, hi in zip(P.u_min, P.u_max, strict=True))
                     + f" N m, controllers {', '.join(P.controller)}, rk4 with {P.substeps} substeps")
        else:
            plant = f"limits [{P.u_min}, {P.u_max}] N m, controller {P.controller}, integrator {P.method}"
        self.get_logger().info(
            f"ready: p={P.p}, T={P.T} s, {plant}, real_time_factor {P.real_time_factor}, "
            f"repeat_period {P.repeat_period} s; waiting for {self._sub.topic_name}")

    # ------------------------------------------------------------------ parameters

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        with self._lock:
            base = self._staged or self._plant.params
            try:
                candidate = base.replace(**{p.name: tuple(p.value) if self._specs[p.name].type is tuple else p.value
                                            for p in params if p.name in self._specs})
            except ParameterError as exc:
                return SetParametersResult(successful=False, reason=str(exc))
            if candidate == self._plant.params and self._staged is None:
                return SetParametersResult(successful=True)
            text = ", ".join(f"{p.name}={p.value!r}" for p in params)
            if self.streaming is not None:  # from the next sample period on
                self._plant.params = self.streaming.params = candidate
                self.get_logger().info(f"parameters changed: {text}")
            elif self._active is None:  # idle: apply now (a trial in progress keeps its values)
                self._plant.params = candidate
                self._staged = None
                self._update_timer()
                self.get_logger().info(f"parameters changed: {text}")
            else:
                self._staged = candidate
                self.get_logger().info(f"parameters changed: {text} (effective from the next trial)")
            return SetParametersResult(successful=True)

    @property
    def trials_run(self) -> int:
        """Trials started since the node started (repeats included)."""
        return self._seq

    @property
    def params(self) -> PlantParams | ArmParams:
        """The parameters in force (changes made during a paced trial apply at the next one)."""
        return self._plant.params

    @property
    def rejections(self) -> dict[str, int]:
        """Rejected references by kind ("layout", "stale", "duplicate", ...)."""
        return self.input.counts

    @property
    def last_rejection(self) -> str:
        return self.input.last_message

    @property
    def rejection_warnings(self) -> int:
        """Rejection warnings actually logged (at most one per kind per REJECT_LOG_PERIOD_S)."""
        return self.input.logged

    # ------------------------------------------------------------------ references

    def _reject(self, kind: str, message: str) -> None:
        self.input.refuse(kind, f"rejected reference ({kind}): {message}; keeping the last valid one")

    def _on_reference(self, msg: Float64MultiArray) -> None:
        with self._lock:
            p, joints = self._plant.params.p, _joints(self._plant.params)
            try:
                ref = decode_reference(msg, samples=p, channels=joints)
            except ContractError as exc:
                self._reject(str(exc.kind), str(exc))
                return
            big = np.abs(ref.values)
            if big.max() > MAX_ABS_REFERENCE:
                i = int(np.argmax(big))
                where = f"r({i})" if joints == 1 else f"r({i // joints}) of joint {i % joints}"
                self._reject("implausible", f"implausible value {where} = {ref.values[i]:.4g} for trial "
                                            f"{ref.trial_index} (|r| <= {MAX_ABS_REFERENCE:g})")
                return
            idx = ref.trial_index
            if idx == 0 and self._last_index is not None:
                self.get_logger().info(f"reference for trial 0: a new learning run starts; index history "
                                       f"reset (last accepted {self._last_index})")
                self._last_index = None
            if self._last_index is not None and idx <= self._last_index:
                kind = "duplicate" if idx == self._last_index else "stale"
                self._reject(kind, f"{kind} trial index {idx} (last accepted {self._last_index})")
                return
            self._last_index = idx
            if self._pending is not None:
                self.get_logger().info(
                    f"reference for trial {self._pending[0]} superseded by trial {idx} before it ran")
            self._pending = (idx, ref.values.copy())
            self.get_logger().debug(f"accepted reference for trial {idx}")
            self._service()

    # ------------------------------------------------------------------ trials

    def _update_timer(self) -> None:
        P = self._plant.params
        want = self._active is not None or P.repeat_period > 0.0 or self._pending is not None
        if want and self._timer is None:
            self._timer = self.create_timer(TICK_S, self._service)
        elif not want and self._timer is not None:
            self.destroy_timer(self._timer)
            self._timer = None

    def _observed(self) -> bool:
        """Whether the subscribers the first trial waits for (``wait_for_observers``) are matched."""
        want = self._plant.params.wait_for_observers
        if self._seq > 0 or want == 0:
            return True
        have = self._pub_js.get_subscription_count()
        if have < want and not self._waiting_logged:
            self._waiting_logged = True
            self.get_logger().info(f"waiting for {want} subscriber(s) on {self._pub_js.topic_name} before "
                                   f"the first trial ({have} matched)")
        return have >= want

    def _service(self) -> None:
        """Advance a paced trial, then start the pending trial or a due repeat."""
        with self._lock:
            if self._active is not None:
                self._publish_due(time.monotonic())
                if self._active is not None:
                    return
            if self._pending is not None:
                if self._observed():
                    idx, r = self._pending
                    self._pending = None
                    self._start_trial(idx, r)
            elif self._last_valid is not None and self._plant.params.repeat_period > 0.0:
                if time.monotonic() - self._last_start_wall >= self._plant.params.repeat_period:
                    self._start_trial(*self._last_valid, repeat=True)
            self._update_timer()

    def _start_trial(self, idx: int, r: np.ndarray, repeat: bool = False) -> None:
        if self._staged is not None:
            self._plant.params = self._staged
            self._staged = None
        # the clock read at the same instant as wall0, before the simulation: sample k is due at
        # wall0 + k T / r and stamped stamp0 + k T / r, so no stamp runs ahead of its publication
        wall0 = time.monotonic()
        stamp0 = max(self.get_clock().now().nanoseconds, self._stamp_floor_ns)
        self._last_start_wall = wall0
        result = self._plant.run_trial(r)
        self._last_valid = (idx, r)
        active = _Active(result, idx, self._seq, stamp0, wall0)
        self._seq += 1
        log = self.get_logger().debug if repeat else self.get_logger().info
        log(f"trial {active.seq} (reference {idx}{', repeat' if repeat else ''}): "
            f"peak applied {result.peak_applied:.2f} N m, peak demanded {result.peak_demanded:.2f} N m, "
            f"{result.saturated_samples} saturated sample(s), simulated in "
            f"{1e3 * (time.monotonic() - wall0):.1f} ms")
        self._active = active
        self._publish_due(time.monotonic())
        self._update_timer()

    def _paced_budget(self, now: float, subscribers: int) -> int:
        """Joint-state samples the pacing allows now (token bucket at ``joint_states_rate``)."""
        rate = self._plant.params.joint_states_rate
        if rate <= 0.0 or subscribers == 0:
            return PUBLISH_BURST
        self._tokens = min(float(self._plant.params.p + 1), self._tokens + rate * (now - self._tokens_at))
        self._tokens_at = now
        return int(self._tokens)

    def _publish_due(self, now: float) -> None:
        a = self._active
        assert a is not None
        P = self._plant.params
        res = a.result
        last_k = res.p
        if P.real_time_factor > 0.0:
            last_k = min(last_k, int((now - a.wall0) * P.real_time_factor / P.T + 1e-9))
            step_ns = P.T / P.real_time_factor * 1e9
        subscribers = self._pub_js.get_subscription_count()
        budget = self._paced_budget(now, subscribers)
        last_k = min(last_k, a.next_k + min(budget, PUBLISH_BURST) - 1)
        names = list(P.joint_names) if isinstance(P, ArmParams) else [P.joint_name]
        S = res.p + 1
        measured, velocity, applied = (x.reshape(S, -1) for x in (res.measured, res.velocity, res.applied_torque))
        for k in range(a.next_k, last_k + 1):
            # Stamps never run ahead of the clock: paced, the instant the sample is due (at or before
            # its publication); as fast as possible, the instant of publication. Strictly increasing.
            stamp = a.stamp0_ns + round(k * step_ns) if P.real_time_factor > 0.0 else \
                self.get_clock().now().nanoseconds
            stamp = self._stamp_floor_ns = max(stamp, self._stamp_floor_ns + 1)
            self._pub_js.publish(encode_joint_state(stamp, names, measured[k], velocity[k], applied[k]))
        if subscribers and P.joint_states_rate > 0.0:
            self._tokens -= max(0, last_k + 1 - a.next_k)
        a.next_k = max(a.next_k, last_k + 1)
        if a.next_k > res.p:
            if subscribers and P.joint_states_rate > 0.0:
                self._wait_for_acks(a.seq)
            self._pub_rec.publish(encode_trial_record(TrialRecord(
                reference_index=a.reference_index, trial_seq=a.seq, position=res.measured,
                velocity=res.velocity, applied_torque=res.applied_torque,
                demanded_torque=res.demanded_torque, saturated=res.saturated.astype(np.float64))))
            self._active = None

    def _wait_for_acks(self, seq: int) -> None:
        """Wait until every ``/joint_states`` reader has this trial's samples (:mod:`sim_plant.acks`)."""
        gate = self._acks
        timeout = gate.timeout(time.monotonic())
        if timeout is None:
            return
        acknowledged = self._pub_js.wait_for_all_acked(Duration(seconds=timeout))
        gate.outcome(acknowledged, time.monotonic())
        if not acknowledged:
            self.get_logger().warning(
                f"a {self._pub_js.topic_name} subscriber did not acknowledge trial {seq} within {timeout:g} s "
                f"({gate.missed} time(s) in all): it may miss samples; taken for gone, not waiting for "
                f"acknowledgements for {gate.suspend_s:g} s")

    def shutdown(self) -> None:
        if self.streaming is not None:
            self.streaming.report()

    def stop_summary(self) -> str:
        if self.streaming is not None:
            return self.streaming.summary()
        with self._lock:
            during = f", stopped during trial {self._active.seq}" if self._active is not None else ""
        return f"{self.trials_run} trial(s) run{during}"


def _joints(params: PlantParams | ArmParams) -> int:
    """Joints of the plant (reference channels)."""
    return params.links if isinstance(params, ArmParams) else 1


def main(args: list[str] | None = None) -> int:
    """Entry point of ``sim_plant_node``; returns the process exit code (0 on SIGINT/SIGTERM)."""
    return run_node(lambda context: SimPlantNode(context=context), prog="sim_plant_node",
                    summary="The simulated robot under feedback control, the one-link plant (links 0) or an "
                            "n-link arm (links n, per-joint lists): one trial per reference (mode trial), or the "
                            "plant streamed sample by sample (mode streaming).",
                    options=((s.name, s.default, s.text) for s in
                             [LINKS_SPEC, *param_specs().values(),
                              *(a for k, a in arm_param_specs().items() if k not in param_specs() and k != "links")]),
                    argv=args, startup_errors=(ParameterError,))


if __name__ == "__main__":
    sys.exit(main())
