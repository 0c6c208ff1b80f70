"""``ilc_node``: the learning loop over ROS 2. A thin adapter around :mod:`ilc_qp_ros.design`.

    ros2 run ilc_qp_ros ilc_node --ros-args --params-file ilc_qp_ros/config/feasible.yaml

On start it builds the design once (model, lifting, desired trajectory, law) and
publishes the desired trajectory and the first reference (trial 0; the desired
trajectory adjusted to be feasible where it is not, Fig. 3). Then, for each complete
trial record whose reference index is the one it is waiting for, it computes the error,
solves the update on the node's worker thread (the record subscription has its own
callback group, and the executor thread stays free for parameters and other callbacks
while it solves), and publishes the next reference and one diagnostics message; it logs one
line per trial. Records that are malformed (empty, wrong layout or length, NaN/Inf, a
bad header or flags), implausible (``plausible_position``, ``plausible_torque``), stale,
duplicate or for a reference not yet published are refused, never used for learning,
with one log line and one status ``ilc_qp_ros: input`` on ``/diagnostics`` (WARN; OK for
a stale record, as a plant's repeat gives) per kind per ``LOG_PERIOD_S``. With limits on (the default) no reference is published whose
model-predicted actuator torque breaks them: on a failed update it logs why and
republishes the last safe reference. With ``state_file`` it saves its state before each
reference goes out and, restarted, resumes with the saved reference under the next
trial index; ``record_timeout`` skips a trial whose record never comes.
"""

from __future__ import annotations

import math
import sys
import queue
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from ilc_qp_ros_msgs_py import (
    DESIRED_TOPIC,
    DIAGNOSTICS_TOPIC,
    ILC_NODE_NAME,
    REFERENCE_TOPIC,
    TRIAL_RECORD_TOPIC,
    ContractError,
    TrialDiagnostics,
    decode_trial_record,
    desired_qos,
    diagnostics_qos,
    encode_desired,
    encode_diagnostics,
    encode_reference,
    reference_qos,
    trial_record_qos,
)

from ilc_qp_ros_msgs_py.cli import print_usage, wants_help

from .design import Design, build_design, build_supervisor, load_state, plausibility, save_state
from .settings import IlcSettings, SettingsError

#: Seconds between two log lines (and input diagnostics) of the same kind of refused input.
LOG_PERIOD_S = 2.0
#: Name of the DiagnosticStatus that reports refused input (the per-trial status is DIAGNOSTIC_NAME).
INPUT_STATUS_NAME = "ilc_qp_ros: input"
#: Name of the DiagnosticStatus that reports a stall of the error (WARN) and its end (OK).
STALL_STATUS_NAME = "ilc_qp_ros: stall"


def _descriptor(f) -> ParameterDescriptor:
    md = f.metadata
    d = ParameterDescriptor(description=md["desc"], read_only=False)
    if isinstance(f.default, bool):
        pass
    elif isinstance(f.default, float):
        if not math.isnan(f.default):
            d.floating_point_range = [FloatingPointRange(from_value=float(md["low"]), to_value=float(md["high"]))]
    elif isinstance(f.default, int):
        d.integer_range = [IntegerRange(from_value=int(md["low"]), to_value=int(md["high"]), step=1)]
    elif md.get("choices"):
        d.additional_constraints = "one of: " + ", ".join(md["choices"])
    return d


class IlcNode(Node):
    """The ILC node. Raises ``SettingsError`` / ``ValueError`` at start-up on bad parameters."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(ILC_NODE_NAME, **kwargs)
        try:
            self._setup()
        except BaseException:
            self.destroy_node()  # no half-built node keeps DDS endpoints alive
            raise

    def _setup(self) -> None:
        values = {}
        for f in IlcSettings.specs():
            name = IlcSettings.ros_name(f.name)
            try:
                values[name] = self.declare_parameter(name, f.default, _descriptor(f)).value
            except ParameterException as exc:  # out of range or wrong type in an override / params file
                raise SettingsError(name, str(exc)) from None
        self.settings = IlcSettings.from_mapping(values)
        self._share = self._share_config_dir()
        self.design: Design = build_design(self.settings, search=self._share)
        for note in self.design.notes:
            self.get_logger().warning(note)
        self.supervisor = build_supervisor(self.design)
        self._lock = threading.Lock()
        self._last_log: dict[str, float] = {}
        #: refused trial records by kind (malformed kinds, "implausible", "stale", "duplicate", "future", ...)
        self.refused: dict[str, int] = {}
        self._suppressed: dict[str, int] = {}
        self._last_used: tuple[int, int] | None = None   # (reference index, plant trial_seq) last learned from
        self.plausible = plausibility(self.design)
        self.learner = self.design.learner
        self.p = self.design.p
        self.index = 0                      # trial index of the reference in force
        self.reference = self.learner.initial_reference()
        self._resume()

        self.pub_ref = self.create_publisher(Float64MultiArray, REFERENCE_TOPIC, reference_qos())
        self.pub_des = self.create_publisher(Float64MultiArray, DESIRED_TOPIC, desired_qos())
        self.pub_diag = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, diagnostics_qos())
        self._in_progress = False
        self._jobs: queue.Queue = queue.Queue()
        self._worker_thread = threading.Thread(target=self._work, name="ilc_solver", daemon=True)
        self._worker_thread.start()
        self._worker = MutuallyExclusiveCallbackGroup()
        self.create_subscription(Float64MultiArray, TRIAL_RECORD_TOPIC, self._on_record, trial_record_qos(),
                                 callback_group=self._worker)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._published_at = time.monotonic()
        self._started = False
        self.create_timer(0.5, self._check_timeout)
        self._announce()
        self.pub_des.publish(encode_desired(self.learner.y_desired, first_sample=1))
        if self.settings.start_delay > 0:
            # Let DDS discovery match the volatile publishers (diagnostics) with observers that
            # run in other processes (recorder, monitors): a fast loop would otherwise finish
            # trials before they see them. The latched desired trajectory goes out at once.
            self._start_timer = self.create_timer(self.settings.start_delay, self._start)
        else:
            self._start()

    def _start(self) -> None:
        if getattr(self, "_start_timer", None) is not None:
            self._start_timer.cancel()
            self.destroy_timer(self._start_timer)
            self._start_timer = None
        with self._lock:
            self._started = True
            self._publish_reference()

    # ------------------------------------------------------------------ start-up
    @staticmethod
    def _share_config_dir() -> tuple[Path, ...]:
        try:
            from ament_index_python.packages import get_package_share_directory

            return (Path(get_package_share_directory("ilc_qp_ros")) / "config",)
        except Exception:  # noqa: BLE001 - not installed through ament: search nothing
            return ()

    def _resume(self) -> None:
        if not self.settings.state_file:
            return
        state = load_state(self.settings.state_file, self.design)
        if state is None:
            self.get_logger().info(f"no saved state at {self.settings.state_file}: starting from trial 0")
            return
        # The state is saved before each reference is published, so the reference of trial
        # next_index may have run before the restart (its record is lost, and the plant would
        # refuse that index again as a duplicate): publish it afresh as trial next_index + 1.
        self.index = state.next_index + 1
        self.reference = state.reference
        self.learner.restore(state.reference, state.next_index)
        sup = self.supervisor
        sup.history = list(state.history)
        sup.best_reference, sup.best_trial = state.best_reference, state.best_trial
        sup.best_rms = min(state.history) if state.history else math.inf
        sup.stopped = state.stopped
        self.get_logger().info(f"resumed from {self.settings.state_file}: {len(state.history)} trials learned so far; "
                               f"the reference of trial {state.next_index} may have run before the restart, "
                               f"publishing it as trial {self.index}")

    def _announce(self) -> None:
        s, d = self.settings, self.design
        lo, hi = d.u_limits
        self.get_logger().info(
            f"ILC ready: law {s.law}{'' if s.constrained else ' (UNCONSTRAINED)'}, p = {self.p}, "
            f"T = {d.model_params['T']} s, deletion {s.deletion}, s = {s.s:g}, limits [{lo:g}, {hi:g}] N m, "
            f"solver {s.solver}, trajectory {s.trajectory__kind} (peak torque {d.trajectory.peak_torque():.1f} N m)")
        if not s.constrained:
            self.get_logger().warning(
                "constrained:=false: learning ignores the actuator limits and may command the actuator past them")
        proj = self.learner.projection
        if proj is not None and proj.adjusted:
            self.get_logger().info(
                f"initial command adjusted to be feasible (Fig. 3): the desired trajectory as command would "
                f"break the limits by {100 * proj.desired_violation:.2f} %")

    # ------------------------------------------------------------------ helpers
    def _throttled(self, kind: str, text: str, level: str = "warning") -> bool:
        """Count one refusal of ``kind``; log it at most once per LOG_PERIOD_S. True if logged."""
        self.refused[kind] = self.refused.get(kind, 0) + 1
        now = time.monotonic()
        if now - self._last_log.get(kind, -math.inf) < LOG_PERIOD_S:
            self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
            return False
        self._last_log[kind] = now
        n = self.refused[kind]
        line = text + (f" ({n} so far)" if n > 1 else "")
        # One call site per severity: rclpy refuses a logging call site whose severity changes.
        if level == "info":
            self.get_logger().info(line)
        else:
            self.get_logger().warning(line)
        return True

    def _refuse(self, kind: str, text: str, level: str = "warning") -> None:
        """Refuse one trial record: a rate-limited log line and input DiagnosticStatus (never learned from)."""
        if self._throttled(kind, text, level):
            self._refuse_diag(kind, text)

    def _publish_reference(self) -> None:
        self.pub_ref.publish(encode_reference(self.index, self.reference))
        self._published_at = time.monotonic()

    def _publish_diag(self, diag: TrialDiagnostics) -> None:
        self.pub_diag.publish(encode_diagnostics(diag, self.get_clock().now().nanoseconds, hardware_id="ilc"))

    def _refuse_diag(self, kind: str, message: str) -> None:
        """One status named INPUT_STATUS_NAME (rate-limited with the log line by the caller): OK
        for a stale record (a plant repeating a reference does that), WARN for every other kind."""
        suppressed = self._suppressed.pop(kind, 0)
        values = {"topic": TRIAL_RECORD_TOPIC, "kind": kind, "count": str(self.refused.get(kind, 0)),
                  "not_reported": str(suppressed), "waiting_for_reference": str(self.index)}
        level = DiagnosticStatus.OK if kind == "stale" else DiagnosticStatus.WARN
        status = DiagnosticStatus(level=level, name=INPUT_STATUS_NAME, hardware_id="ilc",
                                  message=f"refused trial record: {message}",
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)

    # ------------------------------------------------------------------ trial records
    def _on_record(self, msg: Float64MultiArray) -> None:
        try:
            rec = decode_trial_record(msg, samples=self.p + 1, joints=self.design.model.ny)
        except ContractError as exc:
            kind = _malformed_kind(msg, str(exc))
            self._refuse(kind, f"refused trial record ({kind}): {exc}")
            return
        with self._lock:
            idx, seq = rec.reference_index, rec.trial_seq
            if self._in_progress and idx == self.index and (idx, seq) != self._last_used:
                self._refuse("stale", f"refused trial record for reference {idx} (plant trial {seq}): the trial of "
                                      f"reference {idx} is being learned from; stale: a repeat", "info")
                return
            if idx != self.index or self._in_progress:
                if idx > self.index:
                    kind, why = "future", "this node has not published that reference yet"
                elif (idx, seq) == self._last_used:
                    kind, why = "duplicate", "this very record was learned from already"
                else:
                    kind, why = "stale", "an older reference (a repeat, or its trial was skipped)"
                self._refuse(kind, f"refused trial record for reference {idx} (plant trial {seq}): "
                                   f"waiting for the trial of reference {self.index}; {kind}: {why}",
                             "warning" if kind == "future" else "info")
                return
            reason = self.plausible.check(rec.position, rec.applied_torque, rec.demanded_torque)
            if reason:
                self._refuse("implausible", f"refused trial record for reference {idx} (implausible): {reason} "
                                            f"(parameters plausible_position, plausible_torque)")
                return
            if self.supervisor.stopped:
                self._throttled("stopped", f"learning has stopped ({self.supervisor.stopped}); "
                                           f"trial of reference {idx} not used", "info")
                return
            self._last_used = (idx, seq)
            self._in_progress = True
        self._jobs.put(rec)

    def _work(self) -> None:
        """The solver worker: learns from one accepted record at a time, off the executor thread."""
        while True:
            rec = self._jobs.get()
            if rec is None:
                return
            try:
                self._learn(rec)
            except Exception as exc:  # noqa: BLE001 - never let the worker die: log, keep the last safe reference
                self.get_logger().error(f"update of trial {self.index} failed unexpectedly: {exc!r}; "
                                        f"republishing the last safe reference")
                with self._lock:
                    self.index += 1
                    self._publish_reference()
            finally:
                with self._lock:
                    self._in_progress = False

    def destroy_node(self) -> None:
        worker = getattr(self, "_worker_thread", None)
        if worker is not None:
            self._jobs.put(None)
            if worker.is_alive() and worker is not threading.current_thread():
                worker.join(timeout=5.0)
        super().destroy_node()

    def _learn(self, rec) -> None:
        d = self.design
        y = rec.position[1:].reshape(-1)
        # torque_base model: the limits bind the model's prediction Pz r + z_free (learner.predict);
        # measured: the last trial's demanded torque plus the model's increment (Eq. 29, measured u_j).
        z = rec.demanded_torque[1:].reshape(-1) if self.settings.torque_base == "measured" else None
        e = self.learner.error(y)
        rms_kept = self.learner.rms_kept(e)
        rms_all = float(np.sqrt(np.mean(e**2)))
        trial = self.index
        applied = float(np.max(np.abs(rec.applied_torque)))
        demanded = float(np.max(np.abs(rec.demanded_torque)))
        saturated = int(np.count_nonzero(rec.saturated))
        verdict = self.supervisor.observe(trial, rms_kept, self.reference, self.learner.last_result, e)
        stop = verdict.stop
        if verdict.new_stall or verdict.stall_over:
            self._report_stall(verdict)
        status, iters, ms, level, message = "not_solved", 0, 0.0, 0, ""
        if stop:
            if self.supervisor.diverged and self.supervisor.best_reference is not None:
                self.reference = self.supervisor.best_reference
                self.learner.restore(self.reference, self.learner.j)
                level = 2
            message = f"learning stopped: {stop}"
        else:
            r_next, res = self.learner.update(y, z)
            status, iters, ms = str(res.status), int(res.iterations), 1e3 * res.solve_time_s
            if r_next is None:
                level = 1
                message = f"update failed ({status}: {res.message}); repeating the last safe reference"
            else:
                self.reference = r_next
                message = f"max predicted |u| {float(np.max(np.abs(res.z_predicted))) if res.z_predicted is not None else math.nan:.2f} N m"
        self.index = trial + 1
        lo, hi = d.u_limits
        extra = {"learning": "stopped" if stop else "on", "law": self.settings.law,
                 "constrained": str(self.settings.constrained).lower(), "reference_index": str(trial),
                 "torque_lower": repr(lo), "torque_upper": repr(hi)}
        self._publish_diag(TrialDiagnostics(trial, rms_kept, rms_all, applied, demanded, saturated, status, iters,
                                            ms, level, message, extra))
        self.get_logger().info(
            f"trial {trial}: rms error {rms_kept:.3e} rad (kept), {rms_all:.3e} rad (all); max |u| {applied:.2f} N m "
            f"(demanded {demanded:.2f}), {saturated} saturated samples; QP {status}, {iters} it, {ms:.2f} ms")
        if stop:
            self.get_logger().warning(message) if level else self.get_logger().info(message)
        elif level:
            self.get_logger().error(message)
        if self.settings.state_file:
            save_state(self.settings.state_file, d, self.index, self.reference, self.supervisor)
        if not stop or self.supervisor.diverged:
            self._publish_reference()

    def _report_stall(self, verdict) -> None:
        """One log line and one STALL_STATUS_NAME status: WARN when a stall starts, OK when it ends."""
        sup = self.supervisor
        values = {"trial": str(verdict.trial), "rms_kept": repr(verdict.rms), "best_rms": repr(sup.best_rms),
                  "best_trial": str(sup.best_trial), "stall_trials": str(sup.stall_trials),
                  "allowance": repr(sup.allowance(sup.best_rms)), "cause": verdict.cause_kind or "unknown",
                  "limit_share": repr(verdict.limit_share)}
        level = DiagnosticStatus.WARN if verdict.new_stall else DiagnosticStatus.OK
        status = DiagnosticStatus(level=level, name=STALL_STATUS_NAME, hardware_id="ilc", message=verdict.message,
                                  values=[KeyValue(key=k, value=v) for k, v in values.items()])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.pub_diag.publish(msg)
        if verdict.new_stall:
            self.get_logger().warning(f"trial {verdict.trial}: {verdict.message}")
        else:
            self.get_logger().info(f"trial {verdict.trial}: {verdict.message}")

    def _check_timeout(self) -> None:
        timeout = self.settings.record_timeout
        if not timeout or self.supervisor.stopped or not self._started:
            return
        with self._lock:
            if self._in_progress or time.monotonic() - self._published_at < timeout:
                return
            skipped = self.index
            self.index += 1
            self._throttled("timeout", f"no trial record for reference {skipped} within {timeout:g} s: "
                                       f"skipping it, republishing the reference as trial {self.index}")
            if self.settings.state_file:  # saved before publishing, as after a trial (see _resume)
                save_state(self.settings.state_file, self.design, self.index, self.reference, self.supervisor)
            self._publish_reference()

    # ------------------------------------------------------------------ parameters
    def _on_set_parameters(self, params) -> SetParametersResult:
        specs = {IlcSettings.ros_name(f.name): f for f in IlcSettings.specs()}
        changes = {}
        for prm in params:
            f = specs.get(prm.name)
            if f is None:
                return SetParametersResult(successful=False, reason=f"unknown parameter {prm.name}")
            if not f.metadata.get("runtime"):
                return SetParametersResult(
                    successful=False, reason=f"{prm.name} is fixed once the design is built; restart the node to change it")
            changes[f.name] = prm.value
        try:
            new = IlcSettings(**{**{f.name: getattr(self.settings, f.name) for f in IlcSettings.specs()}, **changes})
            new.validate()
        except (SettingsError, TypeError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self.settings = new
        self.plausible = plausibility(self.design, new)
        self.supervisor.configure(new)
        return SetParametersResult(successful=True)


def _malformed_kind(msg: Float64MultiArray, text: str) -> str:
    """Classify a ContractError of a trial record: empty, non-finite, header, flags, length or layout."""
    if not msg.data and not msg.layout.dim:
        return "empty"
    if "non-finite" in text:
        return "non-finite"
    if "reference index" in text or "trial_seq" in text:
        return "header"
    if "saturated flags" in text:
        return "flags"
    if "expected" in text and ("samples" in text or "joint" in text or "signals" in text) or "data length" in text:
        return "length"
    return "layout"


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    if wants_help(argv):
        print_usage("ilc_node", "Iterative learning control: one QP per trial, next reference published.",
                    ((IlcSettings.ros_name(f.name), f.default, f.metadata["desc"]) for f in IlcSettings.specs()))
        return 0
    context = rclpy.Context()
    rclpy.init(args=argv, context=context)
    node = None
    try:
        try:
            node = IlcNode(context=context)
        except (SettingsError, ValueError) as exc:
            rclpy.logging.get_logger(ILC_NODE_NAME).fatal(f"cannot start: {exc}")
            return 2
        # One executor thread; the solve runs on the node's own worker thread. rclpy's
        # MultiThreadedExecutor added 14-52 ms (median) and up to 0.4 s (p90) to the loop's
        # latency at p = 100 here, against 1.8-2.7 ms and 4 ms with this arrangement.
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        if context.ok():
            rclpy.shutdown(context=context)
    return 0


if __name__ == "__main__":
    sys.exit(main())
