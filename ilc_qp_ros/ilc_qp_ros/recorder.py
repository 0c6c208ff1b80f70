"""``trial_recorder``: record the ILC topics of every trial to an MCAP bag.

Run it as ``ros2 run ilc_qp_ros trial_recorder --output bags/demo`` (the same as
``--ros-args -p output:=bags/demo``; or the console script ``trial_recorder``). Start it
first: it records what arrives from the moment its subscriptions are matched, so a
recorder started during a run records every trial whole from the next one after it has
discovered every publisher (it logs when; about a second on a busy machine), and the latest
reference and desired trajectory (latched) at once. It subscribes, with
the QoS of the topic contract, to the reference and the desired trajectory, the joint
states, the per-trial record and the diagnostics, and writes what arrives, byte for byte
as received, with :class:`~.bag.BagWriter` (the layout rosbag2's MCAP storage plugin
writes; see :mod:`ilc_qp_ros.bag`).

- Which loop: the loop topics are relative, so the recorder records the loop of its own
  namespace (``--ros-args -r __ns:=/robot1`` records robot 1's), or, with
  ``namespaces`` (``-p "namespaces:=[/robot1, /robot2]"``), the loops of each of those
  namespaces in one bag; ``/diagnostics`` (shared by all) once. Remappings apply as usual.
- Message times: each message is logged at its DDS receipt time (system clock, ns); the
  messages' own header stamps are whatever their publishers put there (simulated time
  for a plant on ``/clock``).

- ``output`` naming a folder (``bags/demo``) writes ``bags/demo/demo.mcap`` and, on
  exit, ``bags/demo/metadata.yaml`` (``ros2 bag info bags/demo`` then works);
  ``output`` ending in ``.mcap`` writes just that file.
- A topic's channel is created with its first message, so the channel records the QoS
  that the topic's publishers offer (as ``ros2 bag record`` does).
- Every valid trial record closes the open chunk and hands it to the operating system
  (with the reference and the joint states of the trial before it), and so does a pause of
  0.2 s in the traffic; other messages, a flood's garbage included, do not (a chunk per
  message would make a flooded recorder fall behind and lose samples). A recorder killed
  outright (SIGKILL) so leaves a file holding
  every trial record that arrived (the record carries the whole trial: outputs,
  applied and demanded torque, saturation), readable by a streaming reader
  (:class:`~.bag.BagReader`, and ``ilc_report``);
  :func:`~.bag.recover` turns it into a finished file. Joint-state samples
  taken after a trial's record (the executor interleaves topics) go into the next chunk.
- A callback takes up to 100 more queued messages of its topic besides the one the
  executor hands it, so a flooded recorder is not held back by the executor's pass per
  message (alone under 8,000 malformed messages per second: all recorded, about half
  without).
- Every subscription keeps all it has received (KEEP_ALL history, at most 5000 unread
  messages per topic in Fast DDS): a recorder that falls behind, under a flood or on a
  loaded machine, drops nothing its publishers delivered; with a full queue it withholds
  its acknowledgement, and a reliable publisher sends again what it still holds.
- Ctrl-C (SIGINT) and SIGTERM end the recording cleanly: the recorder first takes every
  message received before the signal, however far behind it is (at most 10 s of
  taking), then what was still in flight (until the topics have been quiet for 0.3 s, at
  most 2 s more), then writes the summary section and ``metadata.yaml``, and exits with
  status 0.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from rclpy.exceptions import InvalidHandle
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64MultiArray

from ilc_qp_ros_msgs_py import decode_trial_record
from ilc_qp_ros_msgs_py import topics as contract
from ilc_qp_ros_msgs_py.fields import param, specs_of
from ilc_qp_ros_msgs_py.scaffold import LOG_PERIOD_S, declare_all, run_node

from .bag import BagError, BagWriter, DefinitionNotFoundError, QosPolicy, compressions_available, type_name_of

__all__ = ["RecorderSettings", "TrialRecorder", "main", "resolve_output"]

#: A chunk left open this long without new messages is closed (seconds).
_IDLE_FLUSH_S = 0.2
#: Asked to stop, the recorder first takes every queued message received before the signal
#: (for at most DRAIN_BACKLOG_MAX_S), then spins until no message came for DRAIN_IDLE_S (at
#: most DRAIN_MAX_S more): messages still in flight when the signal came.
DRAIN_BACKLOG_MAX_S = 10.0
DRAIN_IDLE_S = 0.3
DRAIN_MAX_S = 2.0
#: Test hook: seconds the recorder sleeps per message it writes (a slow recorder, made
#: deterministic); unset or 0 in use.
SLOW_RECORD_ENV = "ILC_QP_ROS_TEST_RECORD_DELAY_S"
#: Messages a subscription's callback takes from its queue beyond the one the executor handed it.
_TAKE_BATCH = 100
#: (parameter, default topic, message type, QoS factory)
_TOPICS = (
    ("reference_topic", contract.REFERENCE_TOPIC, "std_msgs.msg:Float64MultiArray", "reference"),
    ("desired_topic", contract.DESIRED_TOPIC, "std_msgs.msg:Float64MultiArray", "desired"),
    ("joint_states_topic", contract.JOINT_STATES_TOPIC, "sensor_msgs.msg:JointState", "joint_states"),
    ("trial_record_topic", contract.TRIAL_RECORD_TOPIC, "std_msgs.msg:Float64MultiArray", "trial_record"),
    ("diagnostics_topic", contract.DIAGNOSTICS_TOPIC, "diagnostic_msgs.msg:DiagnosticArray", "diagnostics"),
)


def _import_type(spec: str) -> type:
    module, name = spec.split(":")
    return getattr(__import__(module, fromlist=[name]), name)


def resolve_output(output: str) -> tuple[Path, bool]:
    """Map the ``output`` parameter to ``(mcap file, write metadata.yaml)``.

    A path ending in ``.mcap`` is the file itself (no metadata.yaml); any other path is a
    bag folder ``DIR`` holding ``DIR/<name of DIR>.mcap`` and ``DIR/metadata.yaml``.

    Raises:
        BagError: ``output`` is empty.
    """
    if not output.strip():
        raise BagError("parameter 'output' must name a folder or a .mcap file, got ''")
    path = Path(output).expanduser()
    if path.suffix == ".mcap":
        return path, False
    return path / f"{path.name}.mcap", True


@dataclass(frozen=True)
class RecorderSettings:
    """The recorder's parameters (all fixed once it has started)."""

    output: str = param("", "bag folder (DIR/DIR.mcap + metadata.yaml) or a .mcap file; '' = "
                            "bags/recording_<date>_<time>")
    overwrite: bool = param(False, "replace an existing .mcap file instead of refusing to start")
    compression: str = param("zstd", "chunk compression (falls back to what is installed)",
                             choices=("zstd", "lz4", "none"))
    chunk_size: int = param(1024 * 1024, "uncompressed bytes after which a chunk is closed (chunks also close "
                                         "at every trial)", "B", 1024, 1 << 30)
    namespaces: tuple[str, ...] = param((), "record the loops of these namespaces (e.g. [/robot1, /robot2]); "
                                            "empty = the recorder's own namespace")
    reference_topic: str = param(contract.REFERENCE_TOPIC, "reference topic (relative: in each namespace)")
    desired_topic: str = param(contract.DESIRED_TOPIC, "desired-trajectory topic (relative: in each namespace)")
    joint_states_topic: str = param(contract.JOINT_STATES_TOPIC, "joint-states topic (relative: in each namespace)")
    trial_record_topic: str = param(contract.TRIAL_RECORD_TOPIC, "per-trial record topic (relative: in each namespace)")
    diagnostics_topic: str = param(contract.DIAGNOSTICS_TOPIC, "diagnostics topic (absolute: recorded once)")


class TrialRecorder(Node):
    """Node ``trial_recorder``: writes the ILC topics to an MCAP bag until :meth:`close`.

    Parameters: :class:`RecorderSettings` (``trial_recorder --help`` lists them).

    Attributes:
        trials_recorded: per-trial records written so far.
        topics: the fully qualified topics recorded.
        bag: the :class:`BagWriter` (None after :meth:`close`).
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(contract.RECORDER_NODE_NAME, **kwargs)
        values = declare_all(self, specs_of(RecorderSettings), lambda name, why: BagError(f"parameter '{name}': {why}"))
        settings = RecorderSettings(**{specs_of(RecorderSettings)[k].field: v for k, v in values.items()})
        output = settings.output or f"bags/recording_{time.strftime('%Y%m%d_%H%M%S')}"
        compression = settings.compression if settings.compression in compressions_available() else \
            compressions_available()[0]
        self.path, write_yaml = resolve_output(str(output))
        self.bag: BagWriter | None = BagWriter(
            self.path, chunk_size=settings.chunk_size, compression=compression,
            write_metadata_yaml=write_yaml, overwrite=settings.overwrite)
        self.trials_recorded = 0
        self.drained = 0
        #: messages on the trial-record topic that are not valid trial records (recorded all the same)
        self.malformed_records = 0
        self._malformed_logged = -LOG_PERIOD_S
        self._record_delay_s = float(os.environ.get(SLOW_RECORD_ENV) or 0.0)
        qos_of = {  # the writers' QoS; each subscription reads it lossless (KEEP_ALL: no depth bound)
            "reference": contract.reference_qos(),
            "desired": contract.desired_qos(),
            "joint_states": contract.joint_states_qos(contract.SUBSCRIBER_DEPTH),
            "trial_record": contract.trial_record_qos(),
            "diagnostics": contract.diagnostics_qos(),
        }
        namespaces = [contract.normalize_namespace(ns) for ns in settings.namespaces]
        self._subscriptions_by_topic = {}
        #: per topic: take one queued message and record it; its receipt time (ns), None if none was queued
        self._takers: dict[str, Callable[[], int | None]] = {}
        for param_name, _, type_spec, qos_key in _TOPICS:
            name = str(getattr(settings, param_name))
            # own namespace: resolve as ROS does (remappings apply); named namespaces: each loop there
            full = [self.resolve_topic_name(name)] if not namespaces or name.startswith("/") else \
                [contract.qualified(name, ns) for ns in namespaces]
            msg_type = _import_type(type_spec)
            for topic in dict.fromkeys(full):
                qos = contract.lossless(qos_of[qos_key])  # a recorder behind drops nothing
                callback, take = self._make_callback(topic, type_name_of(msg_type), qos, qos_key == "trial_record")
                self._subscriptions_by_topic[topic] = self.create_subscription(msg_type, topic, callback, qos, raw=True)
                self._takers[topic] = take
        self.topics = list(self._subscriptions_by_topic)
        #: every topic has a matched publisher (from then on each trial is recorded whole)
        self.all_matched = False
        self._last_message = time.monotonic()
        self._idle_flush_timer = self.create_timer(_IDLE_FLUSH_S / 2, self._flush_if_idle)
        self.get_logger().info(f"recording {', '.join(self.topics)} to {self.path}")

    def _flush_if_idle(self) -> None:
        """Close the open chunk once the topics have been quiet for a moment; say when all topics are matched."""
        if not self.all_matched and all(sub.get_publisher_count() > 0 for sub in self._subscriptions_by_topic.values()):
            self.all_matched = True
            self.get_logger().info("every recorded topic has a publisher matched: every trial from the next on "
                                   "is recorded whole")
        bag = self.bag
        if bag is not None and bag.pending_messages and time.monotonic() - self._last_message > _IDLE_FLUSH_S:
            bag.flush()

    def _make_callback(self, topic: str, type_name: str, own_qos: Any, is_trial: bool):
        """The subscription's callback, and a function that takes and records one queued message."""
        def on_message(data: bytes, info: dict[str, Any]) -> None:
            record(data, info)
            # Take what else this subscription holds in the same callback: the executor rebuilds
            # its wait set for every message it hands out, which is most of a flooded recorder's
            # time; at most _TAKE_BATCH, so that the other topics and the timer take their turn.
            for _ in range(_TAKE_BATCH):
                if take() is None:
                    return

        def take() -> int | None:
            sub = self._subscriptions_by_topic.get(topic)
            if sub is None or self.bag is None:
                return None
            try:
                with sub.handle:
                    taken = sub.handle.take_message(sub.msg_type, sub.raw)
            except InvalidHandle:  # destroyed meanwhile (the node is stopping)
                return None
            if taken is None:
                return None
            return record(*taken)

        def record(data: bytes, info: dict[str, Any]) -> int:
            received = int(info.get("received_timestamp") or 0) or time.time_ns()
            bag = self.bag
            if bag is None:
                return received
            if self._record_delay_s:
                time.sleep(self._record_delay_s)
            source = int(info.get("source_timestamp") or 0) or received
            if not bag.has_topic(topic):
                qos, type_hash = self._offered_qos(topic, type_name, own_qos)
                try:
                    bag.add_topic(topic, type_name, qos, type_hash=type_hash)
                except DefinitionNotFoundError as exc:  # record anyway, as rosbag2 does
                    self.get_logger().warning(f"{exc}; {topic} is recorded with an empty schema")
                    bag.add_topic(topic, type_name, qos, type_hash=type_hash, message_definition="")
            bag.write(topic, data, received, source)
            self._last_message = time.monotonic()
            if is_trial:
                try:
                    rec = decode_trial_record(deserialize_message(data, Float64MultiArray))
                except Exception as exc:  # noqa: BLE001 - a ContractError, or bytes that do not deserialize
                    # recorded as they came, but not counted as a trial; the log stays bounded under a flood
                    self.malformed_records += 1
                    if time.monotonic() - self._malformed_logged >= LOG_PERIOD_S:
                        self._malformed_logged = time.monotonic()
                        self.get_logger().warning(f"recorded a message on {topic} that is not a trial record "
                                                  f"({self.malformed_records} so far): {exc}")
                    return received
                bag.flush()  # the trial is on disk before it is reported written
                self.trials_recorded += 1
                self.get_logger().info(
                    f"trial record {self.trials_recorded} written (reference {rec.reference_index}, "
                    f"{bag.message_count} messages in the bag)"
                )
            return received

        return on_message, take

    def _offered_qos(self, topic: str, type_name: str, own_qos: Any) -> tuple[list[QosPolicy], str | None]:
        """QoS profiles the topic's publishers offer and their type hash (as rosbag2 records).

        Without publisher information (not yet discovered) the subscription's own QoS,
        and the type hash of the installed type description.
        """
        infos = [i for i in self.get_publishers_info_by_topic(topic) if i.topic_type == type_name]
        if not infos:
            return [QosPolicy.from_profile(own_qos)], None
        hashes = {str(i.topic_type_hash) for i in infos if i.topic_type_hash.version >= 1}
        return [QosPolicy.from_profile(i.qos_profile) for i in infos], (hashes.pop() if len(hashes) == 1 else None)

    def close(self) -> None:
        """Finish the bag: summary, footer and (bag folder) metadata.yaml. Idempotent."""
        bag, self.bag = self.bag, None
        if bag is None:
            return
        bag.close()
        counts = ", ".join(f"{k}: {v}" for k, v in bag.message_counts.items()) or "no messages"
        self.get_logger().info(f"closed {self.path} ({counts}; {self.trials_recorded} trials)")

    def drain(self, spin_once: Callable[[float], None]) -> None:
        """Before closing, take what is still queued, so that a recording stopped right after the
        last trial holds it all, however far behind the recorder was.

        First every message received before the call, straight from each subscription's queue
        (a topic is done at its first message received later, or when its queue is empty; at
        most DRAIN_BACKLOG_MAX_S in all); then, spinning, what was still in flight: until no
        message came for DRAIN_IDLE_S, at most DRAIN_MAX_S more.
        """
        bag = self.bag
        if bag is None:
            return
        stop_ns, start, before = time.time_ns(), time.monotonic(), bag.message_count
        pending = dict(self._takers)
        while pending and time.monotonic() - start < DRAIN_BACKLOG_MAX_S:
            for topic, take in list(pending.items()):  # round robin, a batch per topic
                for _ in range(_TAKE_BATCH):
                    received = take()
                    if received is None or received >= stop_ns:
                        del pending[topic]
                        break
        backlog = bag.message_count - before
        if pending:
            self.get_logger().warning(
                f"stopping: {backlog} queued messages taken in {DRAIN_BACKLOG_MAX_S:.0f} s and still more "
                f"received before the signal on {', '.join(pending)}; those are not recorded")
        start = idle_since = time.monotonic()
        while time.monotonic() - start < DRAIN_MAX_S and time.monotonic() - idle_since < DRAIN_IDLE_S:
            count = bag.message_count
            spin_once(0.02)
            if bag.message_count != count:
                idle_since = time.monotonic()
        self.drained = bag.message_count - before

    def shutdown(self) -> None:
        self.close()

    def stop_summary(self) -> str:
        return (f"{self.trials_recorded} trial record(s) recorded to {self.path}"
                + (f" ({self.drained} message(s) taken from the queues after the signal)" if self.drained else ""))

    def destroy_node(self) -> None:
        self.close()
        super().destroy_node()


def _output_argument(args: list[str]) -> list[str]:
    """``--output PATH`` / ``-o PATH`` / ``--output=PATH`` before ``--ros-args``: the ``output`` parameter."""
    cut = args.index("--ros-args") if "--ros-args" in args else len(args)
    head, ros = args[:cut], args[cut:]
    out, rest, i = None, [head[0]] if head else [], 1
    while i < len(head):
        a = head[i]
        if a in ("--output", "-o"):
            if i + 1 >= len(head):
                raise SystemExit(f"trial_recorder: {a} needs a path")
            out, i = head[i + 1], i + 2
            continue
        if a.startswith("--output="):
            out = a.split("=", 1)[1]
        else:
            rest.append(a)
        i += 1
    if out is None:
        return args
    ros = ros or ["--ros-args"]
    return rest + ros + ["-p", f"output:={out}"]


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``trial_recorder``: record until SIGINT or SIGTERM, then finish the bag."""
    args = _output_argument(list(sys.argv if argv is None else argv))
    if not os.environ.get("AMENT_PREFIX_PATH"):
        os.environ["AMENT_PREFIX_PATH"] = sys.prefix  # message definitions of this environment
    return run_node(lambda context: TrialRecorder(context=context), prog="trial_recorder",
                    summary="Record the ILC topics of every trial to an MCAP bag (rosbag2 layout); "
                            "Ctrl-C or SIGTERM finishes the file.\n\n"
                            "  -o, --output PATH   bag folder (writes PATH/<name>.mcap + metadata.yaml) "
                            "or a .mcap file",
                    options=[(s.name, s.default, s.text) for s in specs_of(RecorderSettings).values()],
                    argv=args, startup_errors=(BagError, FileExistsError, OSError))


if __name__ == "__main__":
    sys.exit(main())
