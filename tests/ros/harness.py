"""The in-process loop the robustness tests share: an outside observer of the wire, a
plant-like fake whose records the test controls, the ILC and plant nodes in one executor,
and the common outcome check (``assert_healthy``). The ``loop_factory`` fixture (conftest)
makes a :class:`Loop` and closes it after the test. :class:`PlantPeer` is the ILC side of
the contract for the tests of the plant node alone.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import Log
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from ilc_qp_ros.core.lifting import lift
from ilc_qp_ros.core.models import reference_loop
from ilc_qp_ros.node import IlcNode
from ilc_qp_ros_msgs_py import (
    DESIRED_TOPIC,
    DIAGNOSTIC_NAME,
    DIAGNOSTICS_TOPIC,
    JOINT_STATES_TOPIC,
    REFERENCE_TOPIC,
    TRIAL_RECORD_TOPIC,
    ContractError,
    TrialRecord,
    decode_desired,
    decode_diagnostics,
    decode_reference,
    decode_trial_record,
    desired_qos,
    encode_trial_record,
    joint_states_qos,
    reference_qos,
    trial_record_qos,
)
from ilc_qp_ros_msgs_py.codecs import decode_joint_state, encode_reference
from sim_plant import Plant, PlantParams
from sim_plant.node import SimPlantNode

import ros_helpers

LIMIT = 115.0
P = 100
#: Convergence on the wire: the last trial's kept-sample RMS error against the first's.
CONVERGED = 1e-3




def predicted_peak(references: dict[int, np.ndarray], params: dict | None = None) -> float:
    """Largest |u| that an independent lifting of the model predicts for any of the references."""
    model = lift(reference_loop(params or {}), len(next(iter(references.values()))))
    return max(float(np.max(np.abs(model.Pz @ r + model.z_free))) for r in references.values())


class Observer:
    """Listens to the contract topics and ``/rosout`` as an outside tool would.

    Messages whose data the test injected (``ignore``) or that do not decode are not kept
    as published references or plant records; they are counted in ``foreign_references``
    and ``bad_records``.
    """

    def __init__(self, ctx, name: str = "observer") -> None:
        self.node = ros_helpers.track(ctx, rclpy.create_node(name, context=ctx))
        self.references: dict[int, np.ndarray] = {}
        self.reference_msgs = 0
        self.foreign_references = 0
        self.records: list[TrialRecord] = []
        self.bad_records = 0
        self.desired: np.ndarray | None = None
        self.learning: list = []            # decoded per-trial ILC statuses
        self.inputs: list[tuple[str, dict[str, str], str]] = []   # (status name, values, message)
        self.inputs_with_level: list[tuple[str, dict[str, str], str, int]] = []
        self.logs: list[tuple[str, int, str]] = []                # (logger, level, text)
        self._ignored: set[tuple[float, ...]] = set()
        n = self.node
        n.create_subscription(Float64MultiArray, REFERENCE_TOPIC, self._ref, QoSProfile(  # deep: miss none
            depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        n.create_subscription(Float64MultiArray, DESIRED_TOPIC, self._des, desired_qos())
        n.create_subscription(Float64MultiArray, TRIAL_RECORD_TOPIC, self._rec, QoSProfile(
            depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE))
        n.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, self._diag, QoSProfile(
            depth=1000, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE))
        n.create_subscription(Log, "/rosout", self._log, QoSProfile(
            depth=1000, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE))

    def ignore(self, msg: Float64MultiArray) -> Float64MultiArray:
        """Mark an injected reference or record so that it is not taken for the ILC's or the plant's."""
        self._ignored.add(tuple(msg.data))
        return msg

    def _ref(self, m) -> None:
        self.reference_msgs += 1
        if tuple(m.data) in self._ignored:
            self.foreign_references += 1
            return
        try:
            r = decode_reference(m)
        except ContractError:
            self.foreign_references += 1
            return
        self.references[r.trial_index] = r.values

    def _des(self, m) -> None:
        self.desired = decode_desired(m).values

    def _rec(self, m) -> None:
        if tuple(m.data) in self._ignored:
            self.bad_records += 1
            return
        try:
            self.records.append(decode_trial_record(m, samples=P + 1, joints=1))
        except ContractError:
            self.bad_records += 1

    def _diag(self, m) -> None:
        for st in m.status:
            if st.name == DIAGNOSTIC_NAME:
                self.learning.append(decode_diagnostics(DiagnosticArray(status=[st])))
            else:
                values = {kv.key: kv.value for kv in st.values}
                self.inputs.append((st.name, values, st.message))
                level = st.level[0] if isinstance(st.level, (bytes, bytearray)) else int(st.level)
                self.inputs_with_level.append((st.name, values, st.message, level))

    def _log(self, m) -> None:
        self.logs.append((m.name, int(m.level), m.msg))

    # ---- views
    def log_lines(self, logger: str, needle: str = "") -> list[str]:
        return [text for name, _, text in self.logs if name == logger and needle in text]

    def statuses(self, name: str, kind: str | None = None) -> list[tuple[dict[str, str], str]]:
        return [(v, msg) for n, v, msg in self.inputs if n == name and (kind is None or v.get("kind") == kind)]

    def genuine_records(self, since: int = 0) -> list[TrialRecord]:
        """Records from the plant: answering a reference on the wire, the first per (reference, plant trial).

        (A flood from another process cannot be marked with ``ignore``; its decodable records
        either name a reference never published or arrive after the plant's own.)
        """
        seen, out = set(), []
        for rec in self.records[since:]:
            key = (rec.reference_index, rec.trial_seq)
            if key not in seen and rec.reference_index in self.references:
                seen.add(key)
                out.append(rec)
        return out

    def rms_by_index(self, since: int = 0) -> dict[int, float]:
        """Kept-sample (y(2), y(4), ...) RMS error of the first plant record of each reference
        index, in index order (records from ``records[since]`` on)."""
        first: dict[int, TrialRecord] = {}
        for rec in self.genuine_records(since):
            first.setdefault(rec.reference_index, rec)
        out = {}
        for idx in sorted(first):
            e = self.desired - first[idx].position[1:, 0]
            out[idx] = float(np.sqrt(np.mean(e[1::2] ** 2)))
        return out

    def rms_kept(self, since: int = 0) -> list[float]:
        """``rms_by_index`` as a list, in index order."""
        return list(self.rms_by_index(since).values())


def plant_result(reference: np.ndarray, params: PlantParams | None = None):
    return Plant(params or PlantParams()).run_trial(reference)


def record_of(index: int, seq: int, res) -> TrialRecord:
    return TrialRecord(reference_index=index, trial_seq=seq, position=res.measured, velocity=res.velocity,
                       applied_torque=res.applied_torque, demanded_torque=res.demanded_torque,
                       saturated=res.saturated.astype(np.float64))


class FakePlant:
    """A plant-like test node: runs the sim_plant physics on every new reference and
    publishes its record, unless told to hold it (``hold = True``) or to drop the
    records of some indices once (``drop``)."""

    def __init__(self, ctx, params: PlantParams | None = None, name: str = "fake_plant") -> None:
        self.node = ros_helpers.track(ctx, rclpy.create_node(name, context=ctx))
        self.params = params or PlantParams()
        self.pub = self.node.create_publisher(Float64MultiArray, TRIAL_RECORD_TOPIC, trial_record_qos())
        self.node.create_subscription(Float64MultiArray, REFERENCE_TOPIC, self._on_ref, reference_qos())
        self.hold = False
        self.drop: set[int] = set()
        self.dropped: list[int] = []
        self.held: list[TrialRecord] = []
        self.sent: list[TrialRecord] = []
        self.references: dict[int, np.ndarray] = {}
        self.seq = 0
        self._last: int | None = None

    def _on_ref(self, m) -> None:
        try:
            ref = decode_reference(m, samples=self.params.p, channels=1)
        except ContractError:
            return
        if self._last is not None and ref.trial_index <= self._last and ref.trial_index != 0:
            return
        self._last = ref.trial_index
        self.references[ref.trial_index] = ref.values
        rec = record_of(ref.trial_index, self.seq, plant_result(ref.values, self.params))
        self.seq += 1
        if ref.trial_index in self.drop:
            self.drop.discard(ref.trial_index)
            self.dropped.append(ref.trial_index)
        elif self.hold:
            self.held.append(rec)
        else:
            self.send(rec)

    def send(self, rec: TrialRecord) -> None:
        self.pub.publish(encode_trial_record(rec))
        self.sent.append(rec)

    def release(self) -> None:
        held, self.held = self.held, []
        for rec in held:
            self.send(rec)


class PlantPeer:
    """The ILC side of the contract, for a plant under test: publishes references of one or more
    channels, collects the decoded joint states and records (with the wall time of each record)."""

    def __init__(self, context, p: int, name: str = "test_peer") -> None:
        self.node = rclpy.create_node(name, context=context)
        self.pub = self.node.create_publisher(Float64MultiArray, REFERENCE_TOPIC, reference_qos())
        self.joints: list = []
        self.records: list = []
        self.record_wall: list[float] = []
        self.node.create_subscription(JointState, JOINT_STATES_TOPIC,
                                      lambda m: self.joints.append(decode_joint_state(m)), joint_states_qos(p + 1))
        self.node.create_subscription(Float64MultiArray, TRIAL_RECORD_TOPIC, self._on_record, trial_record_qos())

    def _on_record(self, msg) -> None:
        self.records.append(decode_trial_record(msg))
        self.record_wall.append(time.monotonic())

    def send(self, index: int, r: np.ndarray) -> None:
        """Reference ``r`` for trial ``index``: shape (p,) or, one column a joint, (p, joints)."""
        self.pub.publish(encode_reference(index, r.reshape(-1), channels=r.shape[1] if r.ndim == 2 else 1))

    def wait_matched(self, executor, what: str = "plant and peer matched", timeout_s: float = 15.0) -> None:
        """Spin until the plant subscribes to the references and publishes records to this peer."""
        ros_helpers.spin_asserting(executor, lambda: self.pub.get_subscription_count() >= 1 and
                                   self.node.count_publishers(TRIAL_RECORD_TOPIC) >= 1, what, timeout_s)


def as_float64_multiarray(decoded) -> Float64MultiArray:
    """A Float64MultiArray decoded by another reader (mcap_ros2, rosbags) as the rclpy message,
    for the contract's decoders."""
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=d.label, size=d.size, stride=d.stride) for d in decoded.layout.dim]
    msg.layout.data_offset = decoded.layout.data_offset
    msg.data = [float(x) for x in decoded.data]
    return msg


def file_values(path: Path) -> dict:
    """A node's parameters in a ROS params file, flattened to ``{dotted name: value}``."""
    from ilc_qp_ros_msgs_py.fields import flatten, unwrap_params_file

    return flatten(unwrap_params_file(yaml.safe_load(path.read_text()), ValueError))


def learned_alone(ilc_values: dict, plant_values: dict, done: Callable[[IlcNode], bool], what: str,
                  timeout_s: float = 60.0) -> list[float]:
    """An ILC node and a plant node (``{parameter: value}`` overrides each) in a context of their own,
    in-process, spun until ``done(ilc)``: the error sequence the ILC's supervisor saw."""
    with rclpy.Context() as ctx:
        ilc = IlcNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in ilc_values.items()])
        plant = SimPlantNode(context=ctx, parameter_overrides=[Parameter(k, value=v) for k, v in plant_values.items()])
        ex = ros_helpers.make_executor(ctx, [ilc, plant])
        try:
            ros_helpers.spin_asserting(ex, lambda: done(ilc), what, timeout_s)
        finally:
            ex.shutdown()
            history = list(ilc.supervisor.history)
            ilc.destroy_node()
            plant.destroy_node()
    return history


def start_plant_process(processes, params_file: Path, folder: Path, **changes):
    """sim_plant_node as a process (the ``processes`` fixture's "plant") from ``params_file`` with
    ``changes`` to its ``ros__parameters``, written to a copy in ``folder``."""
    body = yaml.safe_load(params_file.read_text())
    (wrapper,) = body.values()
    wrapper["ros__parameters"].update(changes)
    edited = folder / params_file.name
    edited.write_text(yaml.safe_dump(body))
    return processes.start("plant", [sys.executable, "-m", "sim_plant.node", "--ros-args",
                                     "--params-file", str(edited)])


class Loop:
    """The ILC node, a plant (SimPlantNode, a FakePlant or none) and an Observer in one process.

    ``ilc`` and ``plant`` take ROS parameter overrides as dicts. All nodes are tracked.
    """

    def __init__(self, ctx, ilc: dict | None = None, plant: dict | None = "sim", fake: bool = False,
                 extra_nodes: Iterable = ()) -> None:
        self.ctx = ctx
        self.obs = Observer(ctx)
        self.injector = ros_helpers.track(ctx, rclpy.create_node("injector", context=ctx))
        self.ex = MultiThreadedExecutor(num_threads=4, context=ctx)
        for n in (self.obs.node, self.injector, *extra_nodes):
            self.ex.add_node(n)
        self.ilc: IlcNode | None = None
        self.plant: SimPlantNode | None = None
        self.fake: FakePlant | None = None
        if fake:
            self.fake = FakePlant(ctx)
            self.ex.add_node(self.fake.node)
        elif plant is not None:
            self.start_plant({} if plant == "sim" else plant)
        if ilc is not None:
            self.start_ilc(ilc)

    def start_ilc(self, params: dict) -> IlcNode:
        self.ilc = ros_helpers.track(self.ctx, IlcNode(context=self.ctx, parameter_overrides=[
            Parameter(k, value=v) for k, v in params.items()]))
        self.ex.add_node(self.ilc)
        return self.ilc

    def start_plant(self, params: dict) -> SimPlantNode:
        self.plant = ros_helpers.track(self.ctx, SimPlantNode(context=self.ctx, parameter_overrides=[
            Parameter(k, value=v) for k, v in params.items()]))
        self.ex.add_node(self.plant)
        return self.plant

    def stop_node(self, node) -> None:
        """Take a node out of the loop as a crash would (its callbacks in flight finish first)."""
        self.ex.remove_node(node)
        self.pause(0.2)
        node.destroy_node()

    def spin(self, cond: Callable[[], bool], what: str, timeout: float = 30.0) -> None:
        res = ros_helpers.spin_until(self.ex, cond, timeout, what)
        assert res, f"{res}; ILC refused {self.ilc.refused if self.ilc else None}, learned " \
                    f"{len(self.ilc.supervisor.history) if self.ilc else None}"

    def pause(self, seconds: float) -> None:
        ros_helpers.spin_until(self.ex, lambda: False, seconds, "pause")

    def learned(self) -> int:
        return len(self.ilc.supervisor.history)

    def learn(self, n: int, what: str = "", timeout: float = 30.0) -> None:
        """Spin until the ILC has learned from ``n`` more trials."""
        target = self.learned() + n
        self.spin(lambda: self.learned() >= target, what or f"{target} trials learned", timeout)

    def close(self) -> None:
        self.ex.shutdown()


def assert_healthy(loop: Loop, since: int = 0, more: int = 3, params: dict | None = None,
                   limit: float = LIMIT, from_record: int = 0) -> None:
    """The common outcome of every robustness test, measured on the wire.

    The nodes still run (the ILC learns ``more`` further trials from the plant), learning
    has converged (the last trial's kept-sample RMS error is below CONVERGED times the
    first's; records from ``obs.records[from_record]`` on, e.g. since a new learning run), no
    reference on the wire lets the independently predicted torque leave the limits, and no
    plant record shows an applied torque beyond them.
    """
    loop.learn(more, f"{more} more trials learned (nodes still running)")
    assert loop.learned() > since
    if loop.plant is not None:
        assert loop.plant.trials_run > 0 and loop.plant.context.ok()
    assert loop.ilc.context.ok() and loop.ilc.handle is not None
    loop.spin(lambda: loop.obs.desired is not None and loop.obs.references, "desired and references seen")
    rms = loop.obs.rms_kept(from_record)
    assert len(rms) >= 2 and rms[-1] <= CONVERGED * rms[0], f"kept-sample RMS per trial on the wire: {rms}"
    peak = predicted_peak(loop.obs.references, params)
    assert peak <= limit * (1 + 1e-9), f"a reference on the wire predicts |u| = {peak} N m"
    for rec in loop.obs.genuine_records():
        assert np.max(np.abs(rec.applied_torque)) <= limit * (1 + 1e-9)


def flood(loop: Loop, pub, msgs: list, n: int, per_tick: int = 20, period_s: float = 0.01) -> float:
    """Publish ``n`` messages (cycling through ``msgs``), ``per_tick`` every ``period_s`` from a
    timer of the injector node while the loop spins (about 2,000 per second); returns the seconds taken."""
    sent = 0

    def tick() -> None:
        nonlocal sent
        for _ in range(per_tick):
            if sent < n:
                pub.publish(msgs[sent % len(msgs)])
                sent += 1

    t0 = time.monotonic()
    timer = loop.injector.create_timer(period_s, tick)
    loop.spin(lambda: sent >= n, f"{n} messages sent", timeout=60.0)
    loop.injector.destroy_timer(timer)
    return time.monotonic() - t0


class Wire:
    """Listens to the contract topics like an outside observer."""

    def __init__(self, context, name="wire"):
        self.node = ros_helpers.track(context, rclpy.create_node(name, context=context))
        self.references: dict[int, np.ndarray] = {}
        self.reference_msgs = 0
        self.records = []
        self.desired = None
        self.node.create_subscription(Float64MultiArray, REFERENCE_TOPIC, self._ref, reference_qos())
        self.node.create_subscription(Float64MultiArray, DESIRED_TOPIC, self._des, desired_qos())
        self.record_sub = self.node.create_subscription(Float64MultiArray, TRIAL_RECORD_TOPIC, self._rec,
                                                        trial_record_qos(100))

    def _ref(self, m):
        r = decode_reference(m)
        self.reference_msgs += 1
        self.references[r.trial_index] = r.values

    def _des(self, m):
        self.desired = decode_desired(m).values

    def _rec(self, m):
        self.records.append(decode_trial_record(m))

    def rms_kept(self):
        """Kept-sample (y(2), y(4), ...) RMS error of each distinct trial, in trial order."""
        seen, out = set(), []
        for rec in self.records:
            if rec.reference_index in seen:
                continue
            seen.add(rec.reference_index)
            e = self.desired - rec.position[1:, 0]
            out.append(float(np.sqrt(np.mean(e[1::2] ** 2))))
        return out


def run_loop(ctx, trials, ilc_params=(), plant_params=(), extra_nodes=(), timeout_s=60.0):
    ilc = ros_helpers.track(ctx, IlcNode(context=ctx, parameter_overrides=[Parameter("max_trials", value=trials),
                                                                             *ilc_params]))
    plant = ros_helpers.track(ctx, SimPlantNode(context=ctx, parameter_overrides=list(plant_params)))
    wire = Wire(ctx)
    ex = MultiThreadedExecutor(num_threads=4, context=ctx)
    for n in (ilc, plant, wire.node, *extra_nodes):
        ex.add_node(n)
    result = ros_helpers.spin_until(
        ex, lambda: len({r.reference_index for r in wire.records}) >= trials and wire.desired is not None,
        timeout_s, f"{trials} trials on the wire")
    ex.shutdown()
    return ilc, plant, wire, result
