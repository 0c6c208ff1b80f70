"""``ilc_node``: the learning loop over ROS 2. A thin adapter around :mod:`ilc_qp_ros.design`.

    ros2 run ilc_qp_ros ilc_node --ros-args --params-file ilc_qp_ros/config/feasible.yaml

On start it builds the design once (model, lifting, desired trajectory, law), publishes
the desired trajectory, and, once ``start_delay`` has passed and ``wait_for_observers``
subscribers are matched on ``/diagnostics``, the first reference (trial 0; the desired
trajectory adjusted to be feasible where it is not, Fig. 3). Then, for each complete trial
record whose reference index is the one it is waiting for, it computes the error, solves
the update on the node's solver thread (the executor thread stays free for parameters,
timers and input while it solves), and publishes the next reference and one diagnostics
message; it logs one line per trial.

Liveness (nothing a single message or restart does can stop the loop):

- The reference in force, the index awaited and "not learning" change together, under one
  lock, in the same step that publishes the next reference: a plant fast enough to answer
  before the solver thread returns finds the node already waiting for that record.
- ``record_timeout`` (automatic by default: 3 trial durations p T, plus the plant's longest
  wait for its joint-state subscribers, 5 s, plus 2 s; wall clock) runs while a plant is
  matched to the reference: a record that never comes (lost, refused by the plant,
  a plant that restarted mid-trial) makes the node republish the reference under the next
  index, so the plant runs it again.
- The record subscription keeps every message until taken (``lossless``, KEEP_ALL), so a
  flood of bad messages cannot push the one good record out of the queue before the node
  takes it.
- Records that are malformed (empty, wrong layout or length, NaN/Inf, a bad header or
  flags), implausible (``plausible_position``, ``plausible_torque``), stale, duplicate or for
  a reference not yet published are refused, never used for learning, with one log line and
  one status ``ilc_qp_ros: input`` on ``/diagnostics`` (WARN; OK for a stale record, as a
  plant's repeat gives) per kind per ``LOG_PERIOD_S``.

Safety: with limits on (the default) no reference is published whose model-predicted
actuator torque breaks them; on a failed update it logs why and republishes the last safe
reference. With ``state_file`` it saves its state before each reference goes out and,
restarted, resumes with the saved reference under the next trial index. SIGINT and SIGTERM
stop it cleanly (exit status 0) between two steps of the solver thread.
"""

from __future__ import annotations

import json
import math
import queue
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from ilc_qp_ros_msgs_py import (
    DESIRED_TOPIC,
    DIAGNOSTICS_TOPIC,
    ILC_NODE_NAME,
    JOINT_STATES_ACK_WAIT_S,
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
    lossless,
    reference_qos,
    trial_record_qos,
)
from ilc_qp_ros_msgs_py.scaffold import LOG_PERIOD_S, Level, RefusalReporter, declare_all, publish_status, run_node

from .arm_identification import IdentifiedArmLearner
from .core.identified_learner import IdentifiedLearner
from .core.learner import IterativeLearner
from .design import Design, build_design, build_supervisor, load_state, plausibility, save_state
from .settings import IlcSettings, SettingsError

__all__ = ["IlcNode", "main", "INPUT_STATUS_NAME", "STALL_STATUS_NAME", "LOG_PERIOD_S",
           "auto_record_timeout"]

#: Name of the DiagnosticStatus that reports refused input (the per-trial status is DIAGNOSTIC_NAME).
INPUT_STATUS_NAME = "ilc_qp_ros: input"
#: Name of the DiagnosticStatus that reports a stall of the error (WARN) and its end (OK).
STALL_STATUS_NAME = "ilc_qp_ros: stall"
#: Automatic record timeout: this many trial durations, plus the plant's longest wait for its
#: joint-state subscribers before it publishes the record (JOINT_STATES_ACK_WAIT_S), plus RECORD_TIMEOUT_MARGIN_S.
RECORD_TIMEOUT_TRIALS = 3.0
RECORD_TIMEOUT_MARGIN_S = 2.0
#: Period of the housekeeping timer (start gating, record timeout), s.
TICK_S = 0.05


def share_config_dirs() -> tuple[Path, ...]:
    """The installed config folders of ilc_qp_ros and sim_plant (where relative model and trajectory
    files are looked for after the working directory); those not installed through ament are left out."""
    out = []
    for pkg in ("ilc_qp_ros", "sim_plant"):
        try:
            from ament_index_python.packages import get_package_share_directory

            out.append(Path(get_package_share_directory(pkg)) / "config")
        except Exception:  # noqa: BLE001 - not installed through ament: not searched
            continue
    return tuple(out)


def auto_record_timeout(p: int, T: float) -> float:
    """The automatic ``record_timeout``: 3 trial durations (3 p T), the plant's acknowledgement wait (5 s), 2 s."""
    return RECORD_TIMEOUT_TRIALS * p * T + JOINT_STATES_ACK_WAIT_S + RECORD_TIMEOUT_MARGIN_S


class IlcNode(Node):
    """The ILC node. Raises ``SettingsError`` / ``ValueError`` at start-up on bad parameters.

    ``hooks`` (tests only) maps a point of the solver thread to a callable run there:
    ``"after_publish"`` runs right after the next reference went out, still on the solver
    thread (a delay there widens the window in which a fast plant's record arrives).
    """

    def __init__(self, hooks: dict[str, Callable[[], None]] | None = None, **kwargs: Any) -> None:
        super().__init__(ILC_NODE_NAME, **kwargs)
        self.hooks = dict(hooks or {})
        try:
            self._setup()
        except BaseException:
            self.destroy_node()  # no half-built node keeps DDS endpoints alive
            raise

    def _setup(self) -> None:
        values = declare_all(self, IlcSettings.specs(), SettingsError)
        self.settings = IlcSettings.from_mapping(values)
        self.design: Design = build_design(self.settings, search=self._share_config_dir())
        for note in self.design.notes:
            self.get_logger().warning(note)
        self.supervisor = build_supervisor(self.design)
        self._lock = threading.Lock()
        self._last_used: tuple[int, int] | None = None   # (reference index, plant trial_seq) last learned from
        self.plausible = plausibility(self.design)
        self.learner = self.design.learner
        self.p = self.design.p
        self.index = 0                      # trial index of the reference in force (the record awaited)
        self.reference = self.learner.initial_reference()
        self.trials_learned = 0
        self.timeouts = 0
        self._resume()

        self.pub_ref = self.create_publisher(Float64MultiArray, REFERENCE_TOPIC, reference_qos())
        self.pub_des = self.create_publisher(Float64MultiArray, DESIRED_TOPIC, desired_qos())
        self.pub_diag = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, diagnostics_qos())
        self.input = RefusalReporter(self, self.pub_diag, status_name=INPUT_STATUS_NAME, hardware_id="ilc",
                                     topic=self.resolve_topic_name(TRIAL_RECORD_TOPIC),
                                     context=lambda: {"waiting_for_reference": str(self.index)})
        self._in_progress = False
        self._closing = False
        self._jobs: queue.Queue = queue.Queue()
        self._worker_thread = threading.Thread(target=self._work, name="ilc_solver", daemon=True)
        self._worker_thread.start()
        self.sub_record = self.create_subscription(Float64MultiArray, TRIAL_RECORD_TOPIC, self._on_record,
                                                   lossless(trial_record_qos()))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._created_at = time.monotonic()
        self._published_at = time.monotonic()
        self._started = False
        self._waiting_logged = 0.0
        self._timer = self.create_timer(TICK_S, self._tick)
        self._announce()
        self.pub_des.publish(encode_desired(self.learner.y_desired, first_sample=1, channels=self.design.joints))
        self._tick()

    # ------------------------------------------------------------------ start-up
    @staticmethod
    def _share_config_dir() -> tuple[Path, ...]:
        """Where relative model and trajectory files are looked for: this package's config folder, then
        sim_plant's (whose plant files the ILC may take as its model)."""
        return share_config_dirs()

    @property
    def record_timeout(self) -> float:
        """The record timeout in force, s (0 = wait forever)."""
        t = self.settings.record_timeout
        return auto_record_timeout(self.p, float(self.design.model_params["T"])) if t < 0 else t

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
        timeout = f"{self.record_timeout:g} s" if self.record_timeout > 0 else "off"
        peak = "unknown" if d.trajectory.u is None else f"{d.trajectory.peak_torque():.1f} N m"
        if d.arm is None:
            lo, hi = d.u_limits
            what = f"deletion {s.deletion}, s = {s.s:g}, limits [{lo:g}, {hi:g}] N m"
        else:
            what = (f"{d.joints} joints ({', '.join(d.joint_names)}), model linearised "
                    f"{s.model_update.replace('_', ' ')}, formulation {d.formulation}, deletion {s.deletion}, "
                    f"s = {s.s}, limits "
                    + ", ".join(f"[{lo:g}, {hi:g}]" for lo, hi in zip(d.u_lower, d.u_upper, strict=True)) + " N m"
                    + (", model identified from a probing trial" if isinstance(self.learner, IdentifiedArmLearner)
                       else ""))
        self.get_logger().info(
            f"ILC ready: law {s.law}{'' if s.constrained else ' (UNCONSTRAINED)'}, p = {self.p}, "
            f"T = {d.model_params['T']} s, {what}, solver {s.solver}, trajectory {s.trajectory__kind} "
            f"(peak torque {peak}), record timeout {timeout}")
        if not s.constrained:
            self.get_logger().warning(
                "constrained:=false: learning ignores the actuator limits and may command the actuator past them")
        proj = self.learner.projection
        if proj is not None and proj.adjusted:
            self.get_logger().info(
                f"initial command adjusted to be feasible (Fig. 3): the desired trajectory as command would "
                f"break the limits by {100 * proj.desired_violation:.2f} %")

    def _tick(self) -> None:
        """Housekeeping on the executor thread: start gating, then the record timeout."""
        if not self._started:
            self._try_start()
        else:
            self._check_timeout()

    def _try_start(self) -> None:
        now = time.monotonic()
        waited = now - self._created_at
        observers = self.pub_diag.get_subscription_count()
        if waited < self.settings.start_delay or observers < self.settings.wait_for_observers:
            if waited >= self.settings.start_delay and now - self._waiting_logged >= 10.0:
                self._waiting_logged = now
                self.get_logger().info(f"waiting for {self.settings.wait_for_observers} subscriber(s) on "
                                       f"{self.pub_diag.topic_name} before the first trial ({observers} matched)")
            return
        with self._lock:
            self._started = True
            self._publish_reference()

    # ------------------------------------------------------------------ helpers
    def _publish_reference(self) -> None:
        """Publish the reference in force under ``self.index`` (the caller holds the lock)."""
        self.pub_ref.publish(encode_reference(self.index, self.reference, channels=self.design.joints))
        self._published_at = time.monotonic()

    def _publish_diag(self, diag: TrialDiagnostics) -> None:
        self.pub_diag.publish(encode_diagnostics(diag, self.get_clock().now().nanoseconds, hardware_id="ilc"))

    def _refuse(self, kind: str, text: str, level: Level = Level.WARN) -> None:
        self.input.refuse(kind, f"refused trial record ({kind}): {text}", level)

    @property
    def refused(self) -> dict[str, int]:
        """Refused trial records by kind (malformed kinds, "implausible", "stale", "duplicate", "future")."""
        return self.input.counts

    # ------------------------------------------------------------------ trial records
    def _on_record(self, msg: Float64MultiArray) -> None:
        try:
            rec = decode_trial_record(msg, samples=self.p + 1, joints=self.design.model.ny)
        except ContractError as exc:
            self._refuse(str(exc.kind), str(exc))
            return
        with self._lock:
            idx, seq = rec.reference_index, rec.trial_seq
            if idx != self.index or self._in_progress:
                if idx > self.index:
                    kind, why, level = "future", "this node has not published that reference yet", Level.WARN
                elif (idx, seq) == self._last_used:
                    kind, why, level = "duplicate", "this very record was learned from already", Level.WARN
                elif idx == self.index:
                    kind, why, level = "stale", "the trial of this reference is being learned from; a repeat", Level.OK
                else:
                    kind, why, level = "stale", "an older reference (a repeat, or its trial was skipped)", Level.OK
                self._refuse(kind, f"record for reference {idx} (plant trial {seq}) while waiting for the trial "
                                   f"of reference {self.index}: {why}", level)
                return
            reason = self.plausible.check(rec.position, rec.applied_torque, rec.demanded_torque)
            if not reason and rec.demanded_torque is None and self.settings.torque_base == "measured":
                self._refuse("incomplete", f"record for reference {idx} carries no demanded torque (a robot's "
                                           f"record), which torque_base measured needs; use torque_base model")
                return
            if reason:
                self._refuse("implausible", f"record for reference {idx}: {reason} "
                                            f"(parameters plausible_position, plausible_torque)")
                return
            if self.supervisor.stopped:
                self.input.refuse("stopped", f"learning has stopped ({self.supervisor.stopped}); "
                                             f"trial of reference {idx} not used", Level.OK)
                return
            self._last_used = (idx, seq)
            self._in_progress = True
        self._jobs.put(rec)

    def _work(self) -> None:
        """The solver thread: learns from one accepted record at a time, off the executor thread."""
        while True:
            rec = self._jobs.get()
            if rec is None:
                return
            try:
                self._learn(rec)
            except Exception as exc:  # noqa: BLE001 - never let the worker die: log, keep the last safe reference
                self.get_logger().error(f"update of trial {self.index} failed unexpectedly: {exc!r}; "
                                        f"republishing the last safe reference")
                self._advance(self.index + 1, self.reference)
            hook = self.hooks.get("after_publish")
            if hook is not None:
                hook()

    def _advance(self, next_index: int, reference: np.ndarray, publish: bool = True) -> None:
        """In one step: the reference in force, the index awaited, learning done, the reference out."""
        with self._lock:
            self.index = next_index
            self.reference = reference
            self._in_progress = False
            if self.settings.state_file:  # saved before publishing (see _resume)
                save_state(self.settings.state_file, self.design, self.index, self.reference, self.supervisor)
            if publish and not self._closing:
                self._publish_reference()

    def _learn(self, rec) -> None:
        if self.design.identified:
            return self._learn_identified(rec)
        learner = self.learner
        assert isinstance(learner, IterativeLearner)
        t0 = time.perf_counter()
        d = self.design
        y = rec.position[1:].reshape(-1)
        # torque_base model: the limits bind the model's prediction Pz r + z_free (learner.predict);
        # measured: the last trial's demanded torque plus the model's increment (Eq. 29, measured u_j).
        z = rec.demanded_torque[1:].reshape(-1) if self.settings.torque_base == "measured" else None
        e = self.learner.error(y)
        rms_kept = self.learner.rms_kept(e)
        rms_all = float(np.sqrt(np.mean(e**2)))
        trial = self.index
        reference = self.reference
        applied = float(np.max(np.abs(rec.applied_torque)))
        # a robot's record carries neither (MEASURED_SIGNALS): NaN and -1 say "unknown"
        demanded = math.nan if rec.demanded_torque is None else float(np.max(np.abs(rec.demanded_torque)))
        saturated = -1 if rec.saturated is None else int(np.count_nonzero(rec.saturated))
        verdict = self.supervisor.observe(trial, rms_kept, reference, self.learner.last_result, e)
        stop = verdict.stop
        if verdict.new_stall or verdict.stall_over:
            self._report_stall(verdict)
        status, iters, ms, level, message = "not_solved", 0, 0.0, Level.OK, ""
        # an identified arm's probe is an identification trial (the report marks it as the one-link mode's)
        probing = isinstance(learner, IdentifiedArmLearner) and learner.phase == "probing"
        if stop:
            if self.supervisor.diverged and self.supervisor.best_reference is not None:
                reference = self.supervisor.best_reference
                self.learner.restore(reference, self.learner.j)
                level = Level.ERROR
            message = f"learning stopped: {stop}"
        else:
            if isinstance(learner, IdentifiedArmLearner):  # identifies from the record's applied torque
                r_next, res = learner.update(y, z, applied=np.asarray(rec.applied_torque, dtype=float))
                if r_next is not None and learner.j == 1:
                    self.get_logger().info(f"trial {self.index} (probe): {res.message}")
            else:
                r_next, res = learner.update(y, z)
            status, iters, ms = str(res.status), int(res.iterations), 1e3 * res.solve_time_s
            if r_next is None:
                level = Level.WARN
                message = f"update failed ({status}: {res.message}); repeating the last safe reference"
            else:
                reference = r_next
                peak = float(np.max(np.abs(res.z_predicted))) if res.z_predicted is not None else math.nan
                message = f"max predicted |u| {peak:.2f} N m"
        lo, hi = d.u_limits
        update_ms = 1e3 * (time.perf_counter() - t0)
        if self._closing:
            return
        # The next reference first (the plant waits for it), then the diagnostics and the log
        # line, which otherwise add to the loop's latency (bench/latency.py, bench/results.json).
        # After a stop the plant keeps the last reference; a divergence stop republishes the best one.
        self._advance(trial + 1, reference, publish=not stop or self.supervisor.diverged)
        extra = {"learning": "stopped" if stop else "on", "law": self.settings.law,
                 "constrained": str(self.settings.constrained).lower(), "reference_index": str(trial),
                 "torque_lower": repr(lo), "torque_upper": repr(hi),
                 "sample_time": repr(float(d.model_params["T"])), "namespace": self.get_namespace(),
                 "update_ms": f"{update_ms:.4f}"}
        if d.joints > 1:
            extra.update(self._joint_values(e, rec))
        if isinstance(learner, IdentifiedArmLearner):
            extra["phase"] = "identification" if probing else "learning"
        self._publish_diag(TrialDiagnostics(trial, rms_kept, rms_all, applied, demanded, saturated, status, iters,
                                            ms, int(level), message, extra))
        self.trials_learned += 1
        torque = (f"max |u| {applied:.2f} N m (demanded {demanded:.2f}), {saturated} saturated samples"
                  if saturated >= 0 else f"max |u| {applied:.2f} N m (measured; demand and saturation unknown)")
        self.get_logger().info(f"trial {trial}: rms error {rms_kept:.3e} rad (kept), {rms_all:.3e} rad (all); "
                               f"{torque}; QP {status}, {iters} it, {ms:.2f} ms")
        if stop:
            self.get_logger().warning(message) if level else self.get_logger().info(message)
        elif level:
            self.get_logger().error(message)

    def _joint_values(self, e: np.ndarray, rec) -> dict[str, str]:
        """The per-joint diagnostics of an arm (JSON lists, one entry per joint, in ``joint_names`` order)."""
        d, n = self.design, self.design.joints
        err = e.reshape(-1, n)
        kept = self.learner.deletion.row_mask.reshape(-1, n)
        out = {"joints": str(n), "joint_names": ",".join(d.joint_names),
               "rms_error_per_joint": json.dumps([float(np.sqrt(np.mean(err[kept[:, j], j] ** 2))) for j in range(n)]),
               "rms_error_all_per_joint": json.dumps(np.sqrt(np.mean(err**2, axis=0)).tolist()),
               "max_abs_torque_per_joint": json.dumps(np.max(np.abs(rec.applied_torque), axis=0).tolist()),
               "saturated_samples_per_joint": json.dumps(
                   [-1] * n if rec.saturated is None else np.count_nonzero(rec.saturated, axis=0).tolist()),
               "torque_lower_per_joint": json.dumps([float(v) for v in d.u_lower]),
               "torque_upper_per_joint": json.dumps([float(v) for v in d.u_upper])}
        if d.arm is not None:
            arm = getattr(self.learner, "arm", d.arm)  # an identified arm's model is replaced after its probe
            out.update(linearisations=str(arm.linearisations), simulations=str(arm.simulations),
                       corrections=str(getattr(self.learner, "corrections", 0)))
        if isinstance(self.learner, IdentifiedArmLearner):
            out.update(torque_prediction_error_per_joint=json.dumps(
                           [None if math.isnan(v) else v for v in self.learner.prediction_error.tolist()]),
                       identification_refits=str(self.learner.refits))
            if self.learner.refit_failure:
                out["identification_refit_failure"] = self.learner.refit_failure
        return out

    def _learn_identified(self, rec) -> None:
        """One trial of ``model_source: identified`` (``core.identified_learner``): probing trials are not
        supervised (their error says nothing about learning); the prediction errors, the back-off and the
        identification's state go on /diagnostics with the learning status."""
        t0 = time.perf_counter()
        learner = self.learner
        assert isinstance(learner, IdentifiedLearner)
        p, ny, nz = self.p, self.design.model.ny, self.design.model.nz
        y = rec.position[1:].reshape(-1)
        off = self.design.model.z_offsets[0] if nz else 1
        applied = np.asarray(rec.applied_torque, dtype=float).reshape(p + 1, -1)[:, :nz]
        z = applied[off:off + p].reshape(-1)
        saturated = getattr(rec, "saturated", None)
        reset = np.concatenate([rec.position[0].reshape(-1)[:ny], applied[0]])
        e = learner.error(y)
        rms_kept = learner.rms_kept(e)
        rms_all = float(np.sqrt(np.mean(e**2)))
        trial, reference = self.index, self.reference
        phase = learner.phase
        stop, level = "", Level.OK
        if phase == "learning":
            verdict = self.supervisor.observe(trial, rms_kept, reference, learner.last_result, e)
            stop = verdict.stop
            if verdict.new_stall or verdict.stall_over:
                self._report_stall(verdict)
        elif self.settings.max_trials and trial + 1 >= self.settings.max_trials:
            stop = self.supervisor.stopped = f"trial limit reached ({self.settings.max_trials} trials)"
        if stop:
            values = learner.prediction_errors(y, z)  # of the reference that ran, before a restore replaces it
            if self.supervisor.diverged and self.supervisor.best_reference is not None:
                reference = self.supervisor.best_reference
                learner.restore(reference, learner.j)
                level = Level.ERROR
            status, message, result = "not_solved", f"learning stopped: {stop}", None
        else:
            out = learner.observe(y, z, saturated, reset=reset, applied=applied)
            reference, status, message, values, result = out.reference, out.status, out.message, out.values, out.result
            level = Level(out.level)
            self.supervisor.kept = learner.deletion.row_mask
        lo, hi = self.design.u_limits
        demanded_torque = getattr(rec, "demanded_torque", None)
        demanded = math.nan if demanded_torque is None else float(np.max(np.abs(demanded_torque)))
        saturated_n = -1 if saturated is None else int(np.count_nonzero(saturated))
        extra = {"learning": "stopped" if stop else "on", "law": self.settings.law,
                 "constrained": str(self.settings.constrained).lower(), "reference_index": str(trial),
                 "torque_lower": repr(lo), "torque_upper": repr(hi),
                 "sample_time": repr(float(self.design.model_params["T"])), "namespace": self.get_namespace(),
                 "model_source": "identified", "identification_prior": self.settings.identification__prior,
                 "update_ms": f"{1e3 * (time.perf_counter() - t0):.4f}", **values}
        if self._closing:
            return
        iters = int(result.iterations) if result is not None else 0
        ms = 1e3 * result.solve_time_s if result is not None else 0.0
        self._publish_diag(TrialDiagnostics(trial, rms_kept, rms_all, float(np.max(np.abs(applied))), demanded,
                                            saturated_n, status, iters, ms, int(level), message, extra))
        self.trials_learned += 1
        self.get_logger().info(
            f"trial {trial} ({phase}): rms error {rms_kept:.3e} rad (kept); max |u| "
            f"{float(np.max(np.abs(applied))):.2f} N m, {saturated_n} saturated samples; prediction error "
            f"{values.get('prediction_error_z_max', 'nan')} N m; "
            f"{status}: {message}")
        if level >= Level.WARN:
            (self.get_logger().error if level >= Level.ERROR else self.get_logger().warning)(message)
        self._advance(trial + 1, reference, publish=not stop or self.supervisor.diverged)

    def _report_stall(self, verdict) -> None:
        """One log line and one STALL_STATUS_NAME status: WARN when a stall starts, OK when it ends."""
        sup = self.supervisor
        values = {"trial": str(verdict.trial), "rms_kept": repr(verdict.rms), "best_rms": repr(sup.best_rms),
                  "best_trial": str(sup.best_trial), "stall_trials": str(sup.stall_trials),
                  "allowance": repr(sup.allowance(sup.best_rms)), "cause": verdict.cause_kind or "unknown",
                  "limit_share": repr(verdict.limit_share)}
        publish_status(self, self.pub_diag, STALL_STATUS_NAME, "ilc", Level.WARN if verdict.new_stall else Level.OK,
                       verdict.message, values)
        if verdict.new_stall:
            self.get_logger().warning(f"trial {verdict.trial}: {verdict.message}")
        else:
            self.get_logger().info(f"trial {verdict.trial}: {verdict.message}")

    def _check_timeout(self) -> None:
        timeout = self.record_timeout
        if not timeout or self.supervisor.stopped:
            return
        with self._lock:
            if self._in_progress:
                return
            if self.pub_ref.get_subscription_count() == 0:
                self._published_at = time.monotonic()  # no plant: nothing can run, nothing is late
                return
            if time.monotonic() - self._published_at < timeout:
                return
            skipped = self.index
            self.index += 1
            self.timeouts += 1
            self.input.refuse("timeout", f"no trial record for reference {skipped} within {timeout:g} s: "
                                         f"skipping it, republishing the reference as trial {self.index}")
            if self.settings.state_file:  # saved before publishing, as after a trial (see _resume)
                save_state(self.settings.state_file, self.design, self.index, self.reference, self.supervisor)
            self._publish_reference()

    # ------------------------------------------------------------------ parameters
    def _on_set_parameters(self, params) -> SetParametersResult:
        # rclpy refuses changes to read-only parameters (fixed once the design is built) itself.
        try:
            new = self.settings.replace(**{prm.name: prm.value for prm in params})
        except (SettingsError, TypeError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        self.settings = new
        self.plausible = plausibility(self.design, new)
        self.supervisor.configure(new)
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------ shutdown
    def shutdown(self) -> None:
        """Stop the solver thread (it finishes a solve in progress, publishing nothing more)."""
        worker = getattr(self, "_worker_thread", None)
        if worker is None:  # start-up failed before the thread existed
            return
        with self._lock:
            self._closing = True
        if worker is not None and worker.is_alive() and worker is not threading.current_thread():
            self._jobs.put(None)
            worker.join(timeout=30.0)

    def stop_summary(self) -> str:
        return (f"{self.trials_learned} trial(s) learned, waiting for the record of reference {self.index}"
                + (f", {self.timeouts} record timeout(s)" if self.timeouts else ""))

    def destroy_node(self) -> None:
        self.shutdown()
        super().destroy_node()


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ilc_node``."""
    # One executor thread; the solve runs on the node's own solver thread. rclpy's
    # MultiThreadedExecutor made the loop's latency much longer (README, "Speed: solvers,
    # formulations, benchmark"; bench/results.json).
    return run_node(lambda context: IlcNode(context=context), prog="ilc_node",
                    summary="Iterative learning control: one QP per trial, next reference published.",
                    options=((s.name, s.default, s.text) for s in IlcSettings.specs().values()),
                    argv=argv, startup_errors=(SettingsError, ValueError))


if __name__ == "__main__":
    sys.exit(main())
