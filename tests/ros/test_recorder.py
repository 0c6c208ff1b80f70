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

from ilc_qp_ros.bag import (
    BagError,
    BagReader,
    BagWriter,
    DefinitionNotFoundError,
    QosPolicy,
    find_definition,
    iter_records,
    parse_qos_profiles,
    parse_type_name,
    qos_profiles_yaml,
    recover,
)
from ilc_qp_ros.bag.definitions import FROM_INSTALLED_FILES, FROM_TYPESTORE

import ros_helpers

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
        self.publish(self.c.qualified(self.c.DESIRED_TOPIC), self.c.encode_desired(np.sin(np.linspace(0, 3, P))))

    def reference(self, j):
        self.publish(self.c.qualified(self.c.REFERENCE_TOPIC), self.c.encode_reference(j, self.rng.normal(size=P)))

    def joint_states(self, j, samples=range(P + 1)):
        for k in samples:
            q, v, u = self.rng.normal(size=3)
            self.publish(self.c.qualified(self.c.JOINT_STATES_TOPIC),
                         self.c.encode_joint_state(j * 10**9 + k * 10**7, ["joint1"], [q], [v], [u]))

    def record_and_diagnostics(self, j):
        sig = self.rng.normal(size=(4, P + 1))
        sat = (self.rng.random(P + 1) < 0.2).astype(float)
        rec = self.c.TrialRecord(j, j, sig[0], sig[1], sig[2], sig[3], sat)
        self.publish(self.c.qualified(self.c.TRIAL_RECORD_TOPIC), self.c.encode_trial_record(rec))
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

    kinds = ((c.REFERENCE_TOPIC, Float64MultiArray, c.reference_qos()),
             (c.DESIRED_TOPIC, Float64MultiArray, c.desired_qos()),
             (c.JOINT_STATES_TOPIC, JointState, c.joint_states_qos(P + 1)),
             (c.TRIAL_RECORD_TOPIC, Float64MultiArray, c.trial_record_qos()),
             (c.DIAGNOSTICS_TOPIC, DiagnosticArray, c.diagnostics_qos()))
    pubs = {c.qualified(name): node.create_publisher(kind, c.qualified(name), qos) for name, kind, qos in kinds}
    source = TrialSource(c, lambda topic, msg: pubs[topic].publish(msg))
    return source, lambda: all(p.get_subscription_count() > 0 for p in pubs.values())


def assert_same_as_sent(sent: dict[str, list], got: dict[str, list], what: str):
    for topic, msgs in sent.items():
        values = [v for _, v in got.get(topic, [])]
        assert values == msgs, f"{what}: {topic}: {len(values)} read back, {len(msgs)} sent, or contents differ"


# --------------------------------------------------------------------------- schemas and QoS


DELIMITER = "=" * 80
#: The message types the recorder records (one per topic of the contract).
RECORDED_TYPES = ("std_msgs/msg/Float64MultiArray", "sensor_msgs/msg/JointState", "diagnostic_msgs/msg/DiagnosticArray")
#: rclpy's field type names (IDL) of the .msg primitive types that are spelled differently.
_IDL_NAMES = {"float64": "double", "float32": "float", "byte": "octet", "bool": "boolean", "char": "uint8"}


def _idl_type(msg_type: str) -> str:
    """A .msg field type as rclpy's ``get_fields_and_field_types`` spells it."""
    base, _, array = msg_type.partition("[")
    base, _, bound = base.partition("<=")
    base = _IDL_NAMES.get(base, base)
    if bound:
        base = f"{base}<{bound}>"
    if not array:
        return base
    size = array.rstrip("]")
    if size.startswith("<="):
        return f"sequence<{base}, {size[2:]}>"
    return f"{base}[{size}]" if size else f"sequence<{base}>"


def _sections(text: str) -> dict[str, str]:
    """The sections of a complete definition: type name (``pkg/Type``, '' for the first) -> body."""
    first, *rest = text.split(f"{DELIMITER}\n")
    out = {"": first}
    for part in rest:
        header, body = part.split("\n", 1)
        assert header.startswith("MSG: ") and header[5:] not in out, f"{header!r} twice or malformed"
        out[header[5:]] = body
    return out


def _assert_section_is_the_rclpy_type(type_name: str, body: str) -> None:
    """The fields (names, types, order) and constants of a section are those of rclpy's class."""
    package, name = type_name.split("/")
    cls = getattr(__import__(f"{package}.msg", fromlist=[name]), name)
    fields, constants = [], {}
    for line in body.splitlines():
        if not line:
            continue
        field_type, field_name = line.split(" ", 1)
        if "=" in field_name:
            constants[field_name.split("=")[0]] = field_name.split("=", 1)[1]
        else:
            fields.append((field_name, _idl_type(field_type)))
    assert fields == list(cls.get_fields_and_field_types().items()), type_name
    for constant, value in constants.items():
        have = getattr(cls, constant)
        assert (have[0] if isinstance(have, bytes) else have) == int(value), (type_name, constant)


def test_schema_text_is_each_type_once_with_the_fields_rclpy_serialises():
    text = find_definition("diagnostic_msgs/msg/DiagnosticArray").text
    sections = _sections(text)
    assert list(sections) == [
        "",  # DiagnosticArray itself; then each type once, in the order first met (depth first)
        "std_msgs/Header",
        "builtin_interfaces/Time",
        "diagnostic_msgs/DiagnosticStatus",
        "diagnostic_msgs/KeyValue",
    ]
    # every section holds what the generated Python class (what rclpy serialises) holds
    for type_name in RECORDED_TYPES:
        for section_type, body in _sections(find_definition(type_name).text).items():
            _assert_section_is_the_rclpy_type(section_type or type_name.replace("/msg/", "/"), body)
    f64 = find_definition("std_msgs/Float64MultiArray").text
    assert [ln for ln in f64.splitlines() if ln.startswith("MSG: ")] == [
        "MSG: std_msgs/MultiArrayLayout", "MSG: std_msgs/MultiArrayDimension"]
    assert {find_definition(t).source for t in RECORDED_TYPES} == {FROM_TYPESTORE}


def test_schema_text_is_understood_by_rosbags_type_parser():
    from rosbags.typesys import get_types_from_msg

    types = get_types_from_msg(find_definition("sensor_msgs/msg/JointState").text, "sensor_msgs/msg/JointState")
    assert set(types) >= {"sensor_msgs/msg/JointState", "std_msgs/msg/Header", "builtin_interfaces/msg/Time"}


def _installed_descriptions() -> dict[str, str]:
    """RIHS01 hash of every installed message type, from rosidl's generated ``.json`` description."""
    out = {}
    for path in sorted((Path(sys.prefix) / "share").glob("*/msg/*.json")):
        name = f"{path.parent.parent.name}/msg/{path.stem}"
        hashes = yaml.safe_load(path.read_text())["type_hashes"]
        out[name] = next(h["hash_string"] for h in hashes if h["type_name"] == name)
    return out


def test_hashes_equal_rosidls_for_every_installed_type_from_either_source():
    from rosbags.typesys import Stores, get_typestore

    installed = _installed_descriptions()
    assert len(installed) > 100 and set(RECORDED_TYPES) <= set(installed)
    sources = {FROM_TYPESTORE: 0, FROM_INSTALLED_FILES: 0}
    for type_name, want in installed.items():
        found = find_definition(type_name)
        assert found.type_hash == want, (type_name, found.source)
        sources[found.source] += 1
        # an announced hash the typestore's does not match: the installed files are used
        forced = find_definition(type_name, "RIHS01_" + "0" * 64)
        assert forced.source == FROM_INSTALLED_FILES and forced.type_hash == want, type_name
        assert forced.text == found.text, type_name  # the typestore holds the installed definitions
        assert find_definition(type_name, want).source == found.source
    assert sources[FROM_TYPESTORE] > 100
    # nav_msgs/msg/Goals is newer than the typestore: defined from the installed files
    assert find_definition("nav_msgs/msg/Goals").source == FROM_INSTALLED_FILES
    # rosbags 0.11.9 hashes a .msg char as IDL char (rosidl: uint8); the correction is needed
    # while this holds (when it fails, rosbags agrees with rosidl and the correction can go)
    assert get_typestore(Stores.ROS2_JAZZY).hash_rihs01("std_msgs/msg/Char") != installed["std_msgs/msg/Char"]


def test_an_unmatched_hash_without_installed_files_keeps_the_typestore_definition(monkeypatch):
    from ilc_qp_ros.bag import definitions

    def not_installed(type_name):
        raise DefinitionNotFoundError(f"{type_name} not installed")

    monkeypatch.setattr(definitions, "_interface_file", not_installed)
    other = "RIHS01_" + "1" * 64
    found = find_definition("std_msgs/msg/Float64MultiArray", other)
    assert found.source == FROM_TYPESTORE and found == find_definition("std_msgs/msg/Float64MultiArray")
    with pytest.raises(DefinitionNotFoundError, match="not installed"):
        find_definition("nav_msgs/msg/Goals", other)  # neither source has it


def test_hashes_are_what_rclpy_publishers_announce(ros_context, executor):
    """For every recorded type (and a char type, and one the typestore lacks)."""
    import rclpy

    from ilc_qp_ros.recorder import _TOPICS

    recorded = {spec.replace(".msg:", "/msg/") for _, _, spec, _ in _TOPICS}
    assert recorded == set(RECORDED_TYPES)
    node = rclpy.create_node("hash_announcer", context=ros_context)
    executor.add_node(node)
    topics = {}
    for i, type_name in enumerate(sorted(recorded) + ["std_msgs/msg/Char", "nav_msgs/msg/Goals"]):
        package, _, name = type_name.split("/")
        cls = getattr(__import__(f"{package}.msg", fromlist=[name]), name)
        topics[f"/hash_check_{i}"] = type_name
        node.create_publisher(cls, f"/hash_check_{i}", 1)

    def announced() -> dict[str, str]:
        infos = {t: node.get_publishers_info_by_topic(t) for t in topics}
        return {t: str(i[0].topic_type_hash) for t, i in infos.items() if i}

    assert ros_helpers.spin_until(executor, lambda: len(announced()) == len(topics), 10.0, "publishers in the graph")
    for topic, got in announced().items():
        assert got.startswith("RIHS01_") and got == find_definition(topics[topic]).type_hash, topics[topic]


def test_types_the_typestore_lacks_are_defined_from_the_installed_msg_files(tmp_path, monkeypatch):
    """A package of its own (every .msg syntax the definitions meet), read back by two readers."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import get_types_from_msg
    from rosbags.typesys.store import Typestore

    pkg = "ilc_bag_test_msgs"
    share = tmp_path / "share"
    (share / "ament_index/resource_index/packages").mkdir(parents=True)
    (share / f"ament_index/resource_index/packages/{pkg}").write_text("")
    files = {
        "Outer": "# comment line\nfloat64[] data\nInner inner # a type of this package\n"
                 "std_msgs/Header header\ngeometry_msgs/msg/Point[2] corners\nInner[<=3] few\n"
                 "byte OK=0\nstring<=8 name\nint32[<=3] small\nchar c\n",
        "Inner": "# Header header\nPoint p\nbool ok\n",
        "Point": "float64 x\n",
    }
    (share / pkg / "msg").mkdir(parents=True)
    for name, text in files.items():
        (share / pkg / "msg" / f"{name}.msg").write_text(text)
    monkeypatch.setenv("AMENT_PREFIX_PATH", f"{tmp_path}{os.pathsep}{os.environ['AMENT_PREFIX_PATH']}")
    type_name = f"{pkg}/msg/Outer"
    found = find_definition(type_name)
    assert found.source == FROM_INSTALLED_FILES and found.type_hash.startswith("RIHS01_")
    assert list(_sections(found.text)) == [
        "", f"{pkg}/Inner", f"{pkg}/Point", "std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Point"]
    assert "# comment" not in found.text and "string<=8 name" in found.text and "int32[<=3] small" in found.text

    # one message, serialised by rosbags from the schema text, read back by mcap_ros2 and rosbags
    store = Typestore()
    store.register(get_types_from_msg(found.text, type_name))
    T = store.types
    msg = T[type_name](
        data=np.array([1.5, -2.0]),
        inner=T[f"{pkg}/msg/Inner"](p=T[f"{pkg}/msg/Point"](x=3.0), ok=True),
        header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=4, nanosec=5), frame_id="f"),
        corners=[T["geometry_msgs/msg/Point"](x=float(i), y=0.0, z=-1.0) for i in range(2)],
        few=[T[f"{pkg}/msg/Inner"](p=T[f"{pkg}/msg/Point"](x=6.0), ok=False)],
        name="eight ch", small=np.array([7, 8], dtype=np.int32), c=65,
    )
    path = tmp_path / "custom.mcap"
    with BagWriter(path) as bag:
        bag.add_topic("/custom", type_name)
        bag.write("/custom", bytes(store.serialize_cdr(msg, type_name)), 1)

    def values(m) -> tuple:
        return (list(m.data), m.inner.p.x, bool(m.inner.ok), m.header.stamp.sec, m.header.stamp.nanosec,
                m.header.frame_id, [(p.x, p.z) for p in m.corners], [(i.p.x, bool(i.ok)) for i in m.few],
                m.name, [int(x) for x in m.small], int(m.c))

    want = ([1.5, -2.0], 3.0, True, 4, 5, "f", [(0.0, -1.0), (1.0, -1.0)], [(6.0, False)], "eight ch", [7, 8], 65)
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    with open(path, "rb") as f:
        decoded = [d for *_, d in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]
    assert [values(d) for d in decoded] == [want]
    with AnyReader([path]) as reader:
        assert [values(reader.deserialize(raw, c.msgtype)) for c, _, raw in reader.messages()] == [want]


def test_type_names_and_hashes(tmp_path):
    from mcap.reader import make_reader

    assert parse_type_name("std_msgs/Float64MultiArray") == ("std_msgs", "msg", "Float64MultiArray")
    for bad in ("Float64MultiArray", "std_msgs/msg/", "a/b/c/d", "std_msgs/idl/X", "1pkg/X"):
        with pytest.raises(BagError):
            parse_type_name(bad)
    with pytest.raises(DefinitionNotFoundError):
        find_definition("std_msgs/msg/NoSuchType")
    with pytest.raises(DefinitionNotFoundError):
        find_definition("no_such_pkg_xyz/msg/X")
    assert find_definition("std_msgs/msg/Float64MultiArray").type_hash.startswith("RIHS01_")
    # a type without definition, recorded with an empty schema (as the recorder does): no hash
    with BagWriter(tmp_path / "x.mcap") as bag:
        with pytest.raises(DefinitionNotFoundError):
            bag.add_topic("/x", "std_msgs/msg/NoSuchType")
        bag.add_topic("/x", "std_msgs/msg/NoSuchType", message_definition="")
    with open(tmp_path / "x.mcap", "rb") as f:
        channels = list(make_reader(f).get_summary().channels.values())
    assert [ch.metadata["topic_type_hash"] for ch in channels] == [""]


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
    # and back, as recovery reads it
    assert parse_qos_profiles(text) == [QosPolicy.from_profile(profile), QosPolicy(history="unknown", depth=0)]
    assert parse_qos_profiles("") == []
    for bad in ("history: keep_last", "- history: keep_last\n  depth: 1", "[1, 2]", "- {"):
        with pytest.raises(BagError):
            parse_qos_profiles(bad)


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
            if topic != c.qualified(c.JOINT_STATES_TOPIC):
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
    # the reader the report and recovery use: the same messages, each with its channel
    reader = BagReader(cut_path)
    items = list(reader)
    assert [(i.message.log_time, i.message.data) for i in items] == [(m.log_time, m.data) for m in got]
    assert [i.topic for i in items] == [topics[m.channel_id] for m in got]
    assert all(i.schema is not None and i.schema.id == i.channel.schema_id for i in items)
    assert reader.complete == (n >= len(data) - 8)  # only the closing magic bytes may be missing


def test_reader_refuses_a_message_on_a_channel_never_defined(tmp_path):
    """A malformed file (no writer of a bag does this), not a file cut short."""
    from mcap.writer import Writer

    path = tmp_path / "orphan.mcap"
    with open(path, "wb") as f:
        writer = Writer(f, use_chunking=False)
        writer.start(profile="ros2")
        writer.add_message(channel_id=7, log_time=1, data=b"\x00\x01\x00\x00", publish_time=1)
        writer.finish()
    assert sum(1 for _ in iter_records(path)) > 0
    with pytest.raises(BagError, match="unknown channel 7"):
        list(BagReader(path))


# --------------------------------------------------------------------------- the node


def test_recorder_in_process_records_every_message_as_published(ros_context, executor, tmp_path):
    from rclpy.parameter import Parameter

    import ilc_qp_ros_msgs_py as c
    from ilc_qp_ros.recorder import TrialRecorder

    talker = __import__("rclpy").create_node("test_talker", context=ros_context)
    executor.add_node(talker)
    pub, matched = ros_source(talker, c)
    pub.desired()  # latched before the recorder exists: transient local must still deliver it
    pub.reference(0)
    out = tmp_path / "run"
    rec = TrialRecorder(context=ros_context, parameter_overrides=[
        Parameter("output", value=str(out))])
    executor.add_node(rec)
    # a recorder behind (a flood, a loaded machine) must not drop what it has not taken yet
    assert {s.qos_profile.history for s in rec.subscriptions} == {__import__("rclpy").qos.HistoryPolicy.KEEP_ALL}
    assert ros_helpers.spin_until(executor, matched, 10.0, "recorder subscribed to all topics")
    assert ros_helpers.spin_until(executor, lambda: rec.bag.message_count == 2, 10.0, "latched messages")
    pub.joint_states(0)
    pub.record_and_diagnostics(0)
    for j in (1, 2, None):  # the next reference follows once the recorder has the trial (depth 1)
        total = sum(len(v) for v in pub.sent.values())
        assert ros_helpers.spin_until(executor, lambda total=total: rec.bag.message_count == total, 10.0,
                                      f"{total} messages")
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
    reference_qos = [(q["reliability"], q["durability"]) for q in qos[c.qualified(c.REFERENCE_TOPIC)]]
    assert reference_qos == [("reliable", "transient_local")]
    assert [q["durability"] for q in qos[c.qualified(c.JOINT_STATES_TOPIC)]] == ["volatile"]
    hashes = {ch.topic: ch.metadata["topic_type_hash"] for ch in summary.channels.values()}
    assert hashes[c.qualified(c.JOINT_STATES_TOPIC)] == find_definition("sensor_msgs/msg/JointState").type_hash
    # every trial record closes its chunk: the trial boundaries are chunk boundaries
    chunk_ends = {ci.message_end_time for ci in summary.chunk_indexes}
    record_times = [m.log_time for m, _ in got[c.qualified(c.TRIAL_RECORD_TOPIC)]]
    assert len(record_times) == 3 and set(record_times) <= chunk_ends, (record_times, sorted(chunk_ends))


# --------------------------------------------------------------------------- the process


def _wait_for_log(processes, name, text, executor, timeout_s=20.0):
    return ros_helpers.spin_until(executor, lambda: text in processes.log(name), timeout_s, f"log line {text!r}")


def _start_recorder(processes, out: Path, **env: str):
    return processes.start("recorder", [sys.executable, "-m", "ilc_qp_ros.recorder", "--ros-args",
                                        "-p", f"output:={out}"], **env)


def _recording_process(ros_context, executor, processes, out: Path, c, **env: str):
    """A recorder process writing to ``out`` (``env``: more environment), and a :class:`TrialSource`
    it has subscribed to."""
    proc = _start_recorder(processes, out, **env)
    talker = __import__("rclpy").create_node(f"test_talker_{out.name}", context=ros_context)
    executor.add_node(talker)
    pub, matched = ros_source(talker, c)
    assert _wait_for_log(processes, "recorder", "recording /ilc/reference", executor), processes.log("recorder")
    assert ros_helpers.spin_until(executor, matched, 20.0, "recorder process subscribed")
    return proc, pub


def _trials_written(pub: TrialSource, processes, executor, trials: int) -> None:
    """Publish whole trials paced as the plant is, each after the recorder wrote the one before."""
    for j in range(trials):
        pub.trial(j)
        assert _wait_for_log(processes, "recorder", f"trial record {j + 1} written", executor), \
            processes.log("recorder")


def test_recorder_process_stopped_by_sigterm_mid_trial_keeps_every_trial(ros_context, executor, processes, tmp_path):
    import ilc_qp_ros_msgs_py as c

    out = tmp_path / "term"
    proc, pub = _recording_process(ros_context, executor, processes, out, c)
    pub.desired()
    _trials_written(pub, processes, executor, 3)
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
    for topic in (c.qualified(c.DESIRED_TOPIC), c.qualified(c.TRIAL_RECORD_TOPIC), c.DIAGNOSTICS_TOPIC):
        assert [v for _, v in got[topic]] == pub.sent[topic], topic
        assert [v for _, v in rb[topic]] == pub.sent[topic], topic
    assert [v for _, v in got[c.qualified(c.REFERENCE_TOPIC)]] == pub.sent[c.qualified(c.REFERENCE_TOPIC)]
    joint = [v for _, v in got[c.qualified(c.JOINT_STATES_TOPIC)]]
    assert 3 * (P + 1) <= len(joint) <= len(pub.sent[c.qualified(c.JOINT_STATES_TOPIC)])
    assert joint == pub.sent[c.qualified(c.JOINT_STATES_TOPIC)][: len(joint)]
    meta = yaml.safe_load((out / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["message_count"] == summary.statistics.message_count


def test_recorder_process_killed_leaves_every_trial_for_a_tolerant_reader(ros_context, executor, processes, tmp_path):
    from mcap.records import Channel, Message

    import ilc_qp_ros_msgs_py as c

    out = tmp_path / "kill"
    proc, pub = _recording_process(ros_context, executor, processes, out, c)
    _trials_written(pub, processes, executor, 2)
    os.killpg(proc.pid, signal.SIGKILL)
    assert proc.wait(timeout=10) == -signal.SIGKILL
    path = out / "kill.mcap"
    records = list(iter_records(path))
    topics = {r.id: r.topic for r in records if isinstance(r, Channel)}
    record_topic = c.qualified(c.TRIAL_RECORD_TOPIC)
    trials = [r for r in records if isinstance(r, Message) and topics[r.channel_id] == record_topic]
    assert len(trials) == 2
    with pytest.raises(BagError, match="ends early"):
        list(iter_records(path, strict=True))
    fixed = tmp_path / "fixed.mcap"
    report = recover(path, fixed)
    assert not report.source_complete and report.messages[c.qualified(c.TRIAL_RECORD_TOPIC)] == 2
    rb = read_rosbags(fixed)
    assert [v for _, v in rb[c.qualified(c.TRIAL_RECORD_TOPIC)]] == pub.sent[c.qualified(c.TRIAL_RECORD_TOPIC)]
    assert [v for _, v in rb[c.DIAGNOSTICS_TOPIC]] == pub.sent[c.DIAGNOSTICS_TOPIC][: len(rb[c.DIAGNOSTICS_TOPIC])]


def test_a_recorder_far_behind_a_flood_when_stopped_records_every_message_received_before(
        ros_context, executor, processes, tmp_path):
    """A recorder slowed to 2 ms per message (its test hook) holds 1,000 malformed messages on
    the trial-record topic (acknowledged: in its queue), then a whole trial arrives and SIGINT
    right after it, while the flood goes on: the record is 2 s of work behind. The bag must
    hold the trial whole, the record after the 1,000. Before: a KEEP_LAST queue of 1,000
    dropped the record behind the flood, and the drain's 2 s cap stopped short of it (the
    CI failure of a flooded demo: 14 trial records of 15)."""
    from std_msgs.msg import Float64MultiArray

    import ilc_qp_ros_msgs_py as c
    from ilc_qp_ros.recorder import SLOW_RECORD_ENV

    out = tmp_path / "behind"
    proc, pub = _recording_process(ros_context, executor, processes, out, c, **{SLOW_RECORD_ENV: "0.002"})
    record_topic = c.qualified(c.TRIAL_RECORD_TOPIC)
    talker = __import__("rclpy").create_node("test_garbage_behind", context=ros_context)
    executor.add_node(talker)
    garbage = talker.create_publisher(Float64MultiArray, record_topic, c.trial_record_qos(5000))
    assert ros_helpers.spin_until(executor, lambda: garbage.get_subscription_count() > 0, 20.0, "garbage matched")
    assert ros_helpers.spin_until(executor, lambda: "every recorded topic has a publisher matched"
                                  in processes.log("recorder"), 20.0, "recorder matched every publisher")

    def burst(n: int) -> None:
        for _ in range(n):
            garbage.publish(Float64MultiArray())  # empty: not a trial record

    pub.desired()
    burst(1000)
    assert garbage.wait_for_all_acked(__import__("rclpy").duration.Duration(seconds=10))  # all 1,000 queued
    pub.trial(0)
    os.killpg(proc.pid, signal.SIGINT)
    assert "trial record 1 written" not in processes.log("recorder")  # the window is open: the record is queued
    stopped_by = time.monotonic() + 25.0
    while proc.poll() is None and time.monotonic() < stopped_by:  # the flood goes on while it drains
        burst(20)
        ros_helpers.spin_until(executor, lambda: False, 0.02, "flood")
    assert proc.wait(timeout=5) == 0, processes.log("recorder")
    log = processes.log("recorder")
    assert "trial record 1 written" in log and "not recorded" not in log, log[-3000:]
    got, _ = read_mcap_ros2(out / "behind.mcap")
    for topic in (c.qualified(c.DESIRED_TOPIC), c.qualified(c.REFERENCE_TOPIC), c.qualified(c.JOINT_STATES_TOPIC),
                  c.DIAGNOSTICS_TOPIC):
        assert [v for _, v in got[topic]] == pub.sent[topic], topic
    records = [v for _, v in got[record_topic]]
    empty = records[0]
    assert records[:1000] == [empty] * 1000 and records[1000] == pub.sent[record_topic][0]
