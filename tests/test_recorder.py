"""The MCAP writer and the trial_recorder node, checked with readers that are not ours.

Every bag written here is read back with the ``mcap`` reader plus ``mcap_ros2``'s CDR
decoder, and with ``rosbags``; each message is compared field by field with what was
published. The recorder runs in-process (one executor, one context) and as a real
process stopped with SIGTERM in the middle of a trial, and killed with SIGKILL.
"""

from __future__ import annotations

import os
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

import ros_helpers
from ilc_qp_ros.mcap_writer import (
    DELIMITER,
    BagError,
    BagWriter,
    DefinitionNotFoundError,
    QosPolicy,
    full_message_definition,
    iter_records,
    msg_dependencies,
    parse_type_name,
    qos_profiles_yaml,
    recover,
    type_description_hash,
)

P = 20  # samples per trial in these tests (the plant sends P + 1 joint states)


# --------------------------------------------------------------------------- helpers


def _level(v) -> int:
    return v[0] if isinstance(v, (bytes, bytearray)) else int(v)


def plain(topic: str, m) -> tuple:
    """Field values of a message from rclpy, mcap_ros2 or rosbags, in one comparable form."""
    if topic == "/joint_states":
        h = m.header
        return (h.stamp.sec, h.stamp.nanosec, h.frame_id, list(m.name), list(m.position),
                list(m.velocity), list(m.effort))
    if topic == "/diagnostics":
        return (m.header.stamp.sec, m.header.stamp.nanosec, [
            (_level(s.level), s.name, s.message, s.hardware_id, [(kv.key, kv.value) for kv in s.values])
            for s in m.status
        ])
    dims = [(d.label, d.size, d.stride) for d in m.layout.dim]
    return (dims, m.layout.data_offset, [float(x) for x in m.data])


def read_mcap_ros2(path: Path) -> tuple[dict[str, list], object]:
    """All messages per topic (file order) decoded by mcap + mcap_ros2, and the summary."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    out: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        for _, channel, message, decoded in reader.iter_decoded_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append((message, plain(channel.topic, decoded)))
    return out, summary


def read_rosbags(path: Path) -> dict[str, list]:
    """All messages per topic decoded by rosbags' AnyReader (bag folder or .mcap file)."""
    from rosbags.highlevel import AnyReader

    out: dict[str, list] = {}
    with AnyReader([path]) as reader:
        for conn, stamp, raw in reader.messages():
            out.setdefault(conn.topic, []).append((stamp, plain(conn.topic, reader.deserialize(raw, conn.msgtype))))
    return out


class TrialSource:
    """Builds the contract's messages of a run of trials, as the plant and the ILC node send them.

    Each message goes to ``send(topic, msg)`` and is remembered, in plain form, in ``sent``.
    """

    def __init__(self, contract, send):
        self.c, self.send = contract, send
        self.sent: dict[str, list] = {}
        self.rng = np.random.default_rng(5)

    def publish(self, topic, msg):
        self.send(topic, msg)
        self.sent.setdefault(topic, []).append(plain(topic, msg))

    def desired(self):
        self.publish(self.c.DESIRED_TOPIC, self.c.encode_desired(np.sin(np.linspace(0, 3, P))))

    def reference(self, j):
        self.publish(self.c.REFERENCE_TOPIC, self.c.encode_reference(j, self.rng.normal(size=P)))

    def joint_states(self, j, samples=range(P + 1)):
        for k in samples:
            q, v, u = self.rng.normal(size=3)
            self.publish(self.c.JOINT_STATES_TOPIC,
                         self.c.encode_joint_state(j * 10**9 + k * 10**7, ["joint1"], [q], [v], [u]))

    def record_and_diagnostics(self, j):
        sig = self.rng.normal(size=(4, P + 1))
        sat = (self.rng.random(P + 1) < 0.2).astype(float)
        rec = self.c.TrialRecord(j, j, sig[0], sig[1], sig[2], sig[3], sat)
        self.publish(self.c.TRIAL_RECORD_TOPIC, self.c.encode_trial_record(rec))
        diag = self.c.TrialDiagnostics(j, 0.1 / (j + 1), 0.2 / (j + 1), 110.0, 130.0, int(sat.sum()),
                                       "solved", 12, 1.25, extra={"torque_upper": "115.0"})
        self.publish(self.c.DIAGNOSTICS_TOPIC, self.c.encode_diagnostics(diag, time.time_ns()))

    def trial(self, j):
        self.reference(j)
        self.joint_states(j)
        self.record_and_diagnostics(j)


def ros_source(node, c) -> tuple[TrialSource, object]:
    """A :class:`TrialSource` publishing with the contract's QoS; and a 'all matched' check."""
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    pubs = {
        c.REFERENCE_TOPIC: node.create_publisher(Float64MultiArray, c.REFERENCE_TOPIC, c.reference_qos()),
        c.DESIRED_TOPIC: node.create_publisher(Float64MultiArray, c.DESIRED_TOPIC, c.desired_qos()),
        c.JOINT_STATES_TOPIC: node.create_publisher(JointState, c.JOINT_STATES_TOPIC, c.joint_states_qos(P + 1)),
        c.TRIAL_RECORD_TOPIC: node.create_publisher(Float64MultiArray, c.TRIAL_RECORD_TOPIC, c.trial_record_qos()),
        c.DIAGNOSTICS_TOPIC: node.create_publisher(DiagnosticArray, c.DIAGNOSTICS_TOPIC, c.diagnostics_qos()),
    }
    source = TrialSource(c, lambda topic, msg: pubs[topic].publish(msg))
    return source, lambda: all(p.get_subscription_count() > 0 for p in pubs.values())


def assert_same_as_sent(sent: dict[str, list], got: dict[str, list], what: str):
    for topic, msgs in sent.items():
        values = [v for _, v in got.get(topic, [])]
        assert values == msgs, f"{what}: {topic}: {len(values)} read back, {len(msgs)} sent, or contents differ"


# --------------------------------------------------------------------------- schemas and QoS


def test_schema_text_is_the_msg_file_then_each_dependency_once_in_rosbag2_order():
    text = full_message_definition("diagnostic_msgs/msg/DiagnosticArray")
    own = (Path(sys.prefix) / "share/diagnostic_msgs/msg/DiagnosticArray.msg").read_text()
    assert text.startswith(own)
    lines = text.splitlines()
    headers = [lines[i + 1] for i, line in enumerate(lines) if line == DELIMITER]
    assert headers == [
        "MSG: diagnostic_msgs/DiagnosticStatus",  # sorted, depth first
        "MSG: diagnostic_msgs/KeyValue",
        "MSG: std_msgs/Header",
        "MSG: builtin_interfaces/Time",
    ]
    # each section is the installed file's text, verbatim
    sections = text.split(f"\n{DELIMITER}\n")
    for header_and_body in sections[1:]:
        header, body = header_and_body.split("\n", 1)
        pkg, name = header[len("MSG: "):].split("/")
        assert body == (Path(sys.prefix) / f"share/{pkg}/msg/{name}.msg").read_text()
    f64 = full_message_definition("std_msgs/Float64MultiArray")
    assert [ln for ln in f64.splitlines() if ln.startswith("MSG: ")] == [
        "MSG: std_msgs/MultiArrayLayout", "MSG: std_msgs/MultiArrayDimension"]


def test_schema_text_is_understood_by_rosbags_type_parser():
    from rosbags.typesys import get_types_from_msg

    types = get_types_from_msg(full_message_definition("sensor_msgs/msg/JointState"), "sensor_msgs/msg/JointState")
    assert set(types) >= {"sensor_msgs/msg/JointState", "std_msgs/msg/Header", "builtin_interfaces/msg/Time"}


@pytest.mark.parametrize(
    ("text", "deps"),
    [
        ("float64[] data\nMultiArrayLayout layout # c\n", ["pkg/MultiArrayLayout"]),
        ("# Header header\nstd_msgs/Header header\n", ["std_msgs/Header"]),
        ("byte OK=0\nstring<=8 name\nint32[<=3] small\nwstring w\n", []),
        ("geometry_msgs/msg/Point[4] corners\nPoint p\n", ["geometry_msgs/Point", "pkg/Point"]),
        ("  KeyValue[] values\n\n---\nbool ok\n", ["pkg/KeyValue"]),
    ],
)
def test_msg_dependencies(text, deps):
    assert msg_dependencies(text, "pkg") == deps


def test_type_names_and_hashes():
    assert parse_type_name("std_msgs/Float64MultiArray") == ("std_msgs", "msg", "Float64MultiArray")
    for bad in ("Float64MultiArray", "std_msgs/msg/", "a/b/c/d", "std_msgs/idl/X", "1pkg/X"):
        with pytest.raises(BagError):
            parse_type_name(bad)
    with pytest.raises(DefinitionNotFoundError):
        full_message_definition("std_msgs/msg/NoSuchType")
    with pytest.raises(DefinitionNotFoundError):
        full_message_definition("no_such_pkg_xyz/msg/X")
    # the hash rclpy reports for a live publisher is the one from the installed description
    assert type_description_hash("std_msgs/msg/Float64MultiArray").startswith("RIHS01_")
    assert type_description_hash("std_msgs/msg/NoSuchType") == ""


def test_qos_yaml_parses_back_in_rosbags_with_the_same_policies():
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy
    from rosbags.interfaces import QosDurability, QosHistory, QosReliability
    from rosbags.rosbag2.metadata import parse_qos

    profile = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=7, reliability=ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL, deadline=Duration(seconds=1, nanoseconds=5),
                         liveliness=LivelinessPolicy.AUTOMATIC)
    text = qos_profiles_yaml([profile, QosPolicy(history="unknown", depth=0)])
    assert text.startswith("- history: keep_last\n  depth: 7\n  reliability: best_effort\n")
    a, b = parse_qos(text)
    assert (a.history, a.depth, a.reliability, a.durability) == (
        QosHistory.KEEP_LAST, 7, QosReliability.BEST_EFFORT, QosDurability.TRANSIENT_LOCAL)
    assert (a.deadline.sec, a.deadline.nsec) == (1, 5)
    assert b.history == QosHistory.UNKNOWN and b.reliability == QosReliability.RELIABLE
    assert qos_profiles_yaml([]) == ""


# --------------------------------------------------------------------------- writer


PER_TRIAL_ORDER = ["/ilc/desired"] + ["/ilc/reference", "/sim_plant/trial", "/diagnostics"] * 3


def _write_synthetic(path: Path, trials: int = 3, **kw) -> tuple[dict[str, list], list[int]]:
    """A bag of ``trials`` trials written directly, flushed after every per-trial message.

    Returns what was written (plain form, per topic) and the file size after each flush.
    """
    import ilc_qp_ros_msgs_py as c

    ends: list[int] = []
    clock = [1_700_000_000 * 10**9]
    with BagWriter(path, **kw) as bag:

        def send(topic, msg):
            clock[0] += 1000
            bag.write_message(topic, msg, clock[0], clock[0] - 10)
            if topic != c.JOINT_STATES_TOPIC:
                bag.flush()
                ends.append(bag.path.stat().st_size)

        source = TrialSource(c, send)
        source.desired()
        for j in range(trials):
            source.trial(j)
    return source.sent, ends


def test_writer_output_reads_back_in_mcap_ros2_and_rosbags(tmp_path):
    path = tmp_path / "bag" / "bag.mcap"
    sent, _ = _write_synthetic(path, 3, write_metadata_yaml=True)
    got, summary = read_mcap_ros2(path)
    assert_same_as_sent(sent, got, "mcap_ros2")
    assert_same_as_sent(sent, read_rosbags(path), "rosbags (file)")
    assert_same_as_sent(sent, read_rosbags(path.parent), "rosbags (bag folder with metadata.yaml)")
    with open(path, "rb") as f:
        from mcap.reader import make_reader

        header = make_reader(f).get_header()
    assert header.profile == "ros2" and "mcap-python" in header.library
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
    assert {s.name for s in summary.schemas.values()} == {
        "std_msgs/msg/Float64MultiArray", "sensor_msgs/msg/JointState", "diagnostic_msgs/msg/DiagnosticArray"}
    assert {ch.message_encoding for ch in summary.channels.values()} == {"cdr"}
    assert all(set(ch.metadata) == {"offered_qos_profiles", "topic_type_hash"} for ch in summary.channels.values())
    assert {ci.compression for ci in summary.chunk_indexes} <= {"zstd", "lz4"}
    assert summary.statistics.message_count == sum(len(v) for v in sent.values())
    meta = yaml.safe_load((path.parent / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    assert meta["relative_file_paths"] == ["bag.mcap"]
    assert {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]} == {
        k: len(v) for k, v in sent.items()}


def test_writer_refuses_bad_use(tmp_path):
    path = tmp_path / "a.mcap"
    with BagWriter(path) as bag:
        with pytest.raises(BagError, match="not registered"):
            bag.write("/x", b"", 1)
        with pytest.raises(BagError, match="fully qualified"):
            bag.add_topic("x", "std_msgs/msg/Bool")
        bag.add_topic("/x", "std_msgs/msg/Bool")
        with pytest.raises(BagError, match="registered as std_msgs/msg/Bool"):
            bag.add_topic("/x", "std_msgs/msg/Int32")
        with pytest.raises(BagError, match="log time"):
            bag.write("/x", b"\x00\x01\x00\x00\x01", -1)
    with pytest.raises(BagError, match="closed"):
        bag.write("/x", b"", 1)
    with pytest.raises(FileExistsError):
        BagWriter(path)
    with pytest.raises(BagError, match="compression"):
        BagWriter(tmp_path / "b.mcap", compression="gzip")
    with pytest.raises(BagError, match=r"\.mcap"):
        BagWriter(tmp_path / "b.bag")
    not_mcap = tmp_path / "c.mcap"
    not_mcap.write_bytes(b"hello world")
    with pytest.raises(BagError, match="not an MCAP file"):
        list(iter_records(not_mcap))


@settings(max_examples=40, deadline=None)
@given(cut=st.floats(0.0, 1.0))
def test_a_file_cut_anywhere_yields_every_flushed_trial(tmp_path_factory, cut):
    """What a SIGKILL leaves: the file ends somewhere; every chunk flushed before the cut is read."""
    from mcap.records import Channel, Message

    path = tmp_path_factory.mktemp("cut") / "full.mcap"
    _, ends = _write_synthetic(path)
    data = path.read_bytes()
    n = int(cut * len(data))
    cut_path = path.with_name("cut.mcap")
    cut_path.write_bytes(data[:n])
    if n < 8:
        with pytest.raises(BagError, match="not an MCAP file"):
            list(iter_records(cut_path))
        return
    full = [r for r in iter_records(path, strict=True) if isinstance(r, Message)]
    got = [r for r in iter_records(cut_path) if isinstance(r, Message)]
    assert [(m.channel_id, m.log_time, m.data) for m in got] == [
        (m.channel_id, m.log_time, m.data) for m in full[: len(got)]], "not a prefix of the full file"
    topics = {r.id: r.topic for r in iter_records(path) if isinstance(r, Channel)}
    per_trial = [topics[m.channel_id] for m in got if topics[m.channel_id] != "/joint_states"]
    on_disk = sum(1 for e in ends if e <= n)  # per-trial messages flushed before the cut
    assert per_trial[:on_disk] == PER_TRIAL_ORDER[:on_disk] and len(per_trial) >= on_disk
    if n < len(data):
        with pytest.raises(BagError, match="ends early"):
            list(iter_records(cut_path, strict=True))


# --------------------------------------------------------------------------- the node


def test_recorder_in_process_records_every_message_as_published(ros_context, executor, tmp_path):
    import ilc_qp_ros_msgs_py as c
    from rclpy.parameter import Parameter

    from ilc_qp_ros.recorder import TrialRecorder

    talker = __import__("rclpy").create_node("test_talker", context=ros_context)
    executor.add_node(talker)
    pub, matched = ros_source(talker, c)
    pub.desired()  # latched before the recorder exists: transient local must still deliver it
    pub.reference(0)
    out = tmp_path / "run"
    rec = TrialRecorder(context=ros_context, parameter_overrides=[
        Parameter("output", value=str(out)), Parameter("samples_per_trial", value=P + 1)])
    executor.add_node(rec)
    assert ros_helpers.spin_until(executor, matched, 10.0, "recorder subscribed to all topics")
    assert ros_helpers.spin_until(executor, lambda: rec.bag.message_count == 2, 10.0, "latched messages")
    pub.joint_states(0)
    pub.record_and_diagnostics(0)
    for j in (1, 2, None):  # the next reference follows once the recorder has the trial (depth 1)
        total = sum(len(v) for v in pub.sent.values())
        assert ros_helpers.spin_until(executor, lambda: rec.bag.message_count == total, 10.0, f"{total} messages")
        if j is not None:
            pub.trial(j)
    assert rec.trials_recorded == 3
    rec.close()
    path = out / "run.mcap"
    got, summary = read_mcap_ros2(path)
    assert_same_as_sent(pub.sent, got, "mcap_ros2")
    assert_same_as_sent(pub.sent, read_rosbags(out), "rosbags")
    for msgs in got.values():
        for message, _ in msgs:  # publish time = the publisher's source stamp, before receipt
            assert 0 < message.publish_time <= message.log_time
    qos = {ch.topic: yaml.safe_load(ch.metadata["offered_qos_profiles"]) for ch in summary.channels.values()}
    assert [(q["reliability"], q["durability"]) for q in qos[c.REFERENCE_TOPIC]] == [("reliable", "transient_local")]
    assert [q["durability"] for q in qos[c.JOINT_STATES_TOPIC]] == ["volatile"]
    hashes = {ch.topic: ch.metadata["topic_type_hash"] for ch in summary.channels.values()}
    assert hashes[c.JOINT_STATES_TOPIC] == type_description_hash("sensor_msgs/msg/JointState")
    # one chunk at least per per-trial message: the trial boundaries are chunk boundaries
    assert summary.statistics.chunk_count >= 3 * 3


# --------------------------------------------------------------------------- the process


def _wait_for_log(processes, name, text, executor, timeout_s=20.0):
    return ros_helpers.spin_until(executor, lambda: text in processes.log(name), timeout_s, f"log line {text!r}")


def _start_recorder(processes, out: Path):
    # Default joint-state depth (1000): headroom, so a recorder slowed by a loaded machine
    # does not lose samples of a trial published in one burst.
    return processes.start("recorder", [sys.executable, "-m", "ilc_qp_ros.recorder", "--ros-args",
                                        "-p", f"output:={out}"])


def test_recorder_process_stopped_by_sigterm_mid_trial_keeps_every_trial(ros_context, executor, processes, tmp_path):
    import ilc_qp_ros_msgs_py as c

    out = tmp_path / "term"
    proc = _start_recorder(processes, out)
    talker = __import__("rclpy").create_node("test_talker_term", context=ros_context)
    executor.add_node(talker)
    pub, matched = ros_source(talker, c)
    assert _wait_for_log(processes, "recorder", "recording /ilc/reference", executor), processes.log("recorder")
    assert ros_helpers.spin_until(executor, matched, 20.0, "recorder process subscribed")
    pub.desired()
    for j in range(3):  # paced as the plant is: one trial after the other
        pub.trial(j)
        assert _wait_for_log(processes, "recorder", f"trial record {j + 1} written", executor), processes.log("recorder")
    pub.reference(3)
    pub.joint_states(3, range(P // 2))  # trial 3 is half done when the signal comes
    ros_helpers.spin_until(executor, lambda: False, 0.3, "let the half trial arrive")
    # The wheels' bootstrapper re-executes the interpreter with execve (same PID), and the
    # child leads its own session, so the group signal reaches the recorder either way.
    assert os.getpgid(proc.pid) == proc.pid
    os.killpg(proc.pid, signal.SIGTERM)
    assert proc.wait(timeout=15) == 0, processes.log("recorder")
    log = processes.log("recorder")
    assert "stopped (SIGTERM)" in log and "closed" in log
    path = out / "term.mcap"
    got, summary = read_mcap_ros2(path)  # the summary is there: a complete file
    assert summary is not None and summary.statistics.message_count == sum(len(v) for v in got.values())
    rb = read_rosbags(out)
    for topic in (c.DESIRED_TOPIC, c.TRIAL_RECORD_TOPIC, c.DIAGNOSTICS_TOPIC):
        assert [v for _, v in got[topic]] == pub.sent[topic], topic
        assert [v for _, v in rb[topic]] == pub.sent[topic], topic
    assert [v for _, v in got[c.REFERENCE_TOPIC]] == pub.sent[c.REFERENCE_TOPIC]
    joint = [v for _, v in got[c.JOINT_STATES_TOPIC]]
    assert 3 * (P + 1) <= len(joint) <= len(pub.sent[c.JOINT_STATES_TOPIC])
    assert joint == pub.sent[c.JOINT_STATES_TOPIC][: len(joint)]
    meta = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["message_count"] == summary.statistics.message_count


def test_recorder_process_killed_leaves_every_trial_for_a_tolerant_reader(ros_context, executor, processes, tmp_path):
    import ilc_qp_ros_msgs_py as c
    from mcap.records import Channel, Message

    out = tmp_path / "kill"
    proc = _start_recorder(processes, out)
    talker = __import__("rclpy").create_node("test_talker_kill", context=ros_context)
    executor.add_node(talker)
    pub, matched = ros_source(talker, c)
    assert _wait_for_log(processes, "recorder", "recording /ilc/reference", executor), processes.log("recorder")
    assert ros_helpers.spin_until(executor, matched, 20.0, "recorder process subscribed")
    for j in range(2):
        pub.trial(j)
        assert _wait_for_log(processes, "recorder", f"trial record {j + 1} written", executor), processes.log("recorder")
    os.killpg(proc.pid, signal.SIGKILL)
    assert proc.wait(timeout=10) == -signal.SIGKILL
    path = out / "kill.mcap"
    records = list(iter_records(path))
    topics = {r.id: r.topic for r in records if isinstance(r, Channel)}
    trials = [r for r in records if isinstance(r, Message) and topics[r.channel_id] == c.TRIAL_RECORD_TOPIC]
    assert len(trials) == 2
    with pytest.raises(BagError, match="ends early"):
        list(iter_records(path, strict=True))
    fixed = tmp_path / "fixed.mcap"
    report = recover(path, fixed)
    assert not report.source_complete and report.messages[c.TRIAL_RECORD_TOPIC] == 2
    rb = read_rosbags(fixed)
    assert [v for _, v in rb[c.TRIAL_RECORD_TOPIC]] == pub.sent[c.TRIAL_RECORD_TOPIC]
    assert [v for _, v in rb[c.DIAGNOSTICS_TOPIC]] == pub.sent[c.DIAGNOSTICS_TOPIC][: len(rb[c.DIAGNOSTICS_TOPIC])]
