"""Bad input on every subscribed topic, and bad parameters (issue: robustness, point 1).

The ILC subscribes to ``/sim_plant/trial``, the plant to ``/ilc/reference``, the recorder
to all five contract topics. Bad input is injected from a separate publisher node (and
from a separate process for the flood): empty messages, wrong layouts and lengths,
NaN/Inf, implausible values, stale, duplicate and future indices, floods of 2,000
messages. Each refusal has a specific log line (read back from ``/rosout``) and a WARN
status on ``/diagnostics``, both at most once per kind per two seconds; nothing refused
is learned from; no node crashes; learning converges afterwards; and no reference on the
wire lets the torque that an independent lifting of the model predicts leave the limits.

The loop, observer and fake plant come from ``harness.py``.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from ilc_qp_ros.node import INPUT_STATUS_NAME as ILC_INPUT
from ilc_qp_ros.node import LOG_PERIOD_S, IlcNode
from ilc_qp_ros_msgs_py import (
    DESIRED_TOPIC,
    DIAGNOSTICS_TOPIC,
    JOINT_STATES_TOPIC,
    REFERENCE_TOPIC,
    TRIAL_RECORD_TOPIC,
    TrialRecord,
    desired_qos,
    diagnostics_qos,
    encode_reference,
    encode_trial_record,
    joint_states_qos,
    lossless,
    qualified,
    reference_qos,
    trial_record_qos,
)
from sim_plant.node import INPUT_STATUS_NAME as PLANT_INPUT
from sim_plant.node import MAX_ABS_REFERENCE

import ros_helpers
from harness import LIMIT, P, assert_healthy, flood, plant_result, record_of

# =============================================================================== bad records


def _msg(data: list[float], dims: list[tuple[str, int, int]], offset: int) -> Float64MultiArray:
    m = Float64MultiArray()
    m.layout.dim = [MultiArrayDimension(label=l, size=s, stride=st) for l, s, st in dims]
    m.layout.data_offset = offset
    m.data = [float(x) for x in data]
    return m


def _edit(rec_msg: Float64MultiArray, flat_index: int, value: float) -> Float64MultiArray:
    data = list(rec_msg.data)
    data[flat_index] = value
    out = Float64MultiArray(layout=rec_msg.layout)
    out.data = data
    return out


def _signal_at(signal: int, k: int) -> int:
    """Flat data index of signal ``signal`` (0 position .. 4 saturated) at sample k (one joint)."""
    return 2 + signal * (P + 1) + k


def bad_records(good: TrialRecord, last_learned: TrialRecord) -> list[tuple[str, Float64MultiArray, str]]:
    """(kind the ILC must report, message, text its log line must hold) for every kind of bad record.

    ``good`` is a genuine record for the reference the ILC waits for; the bad ones copy it.
    """
    m = encode_trial_record(good)
    wrong_labels = Float64MultiArray(layout=m.layout, data=list(m.data))
    wrong_labels.layout = type(m.layout)(dim=[MultiArrayDimension(label="x", size=d.size, stride=d.stride)
                                             for d in m.layout.dim], data_offset=2)
    short = TrialRecord(good.reference_index, good.trial_seq, *(s[:-1] for s in good.signals()))
    two_joints = TrialRecord(good.reference_index, good.trial_seq,
                             *(np.hstack([s, s]).astype(float) for s in good.signals()))
    future = TrialRecord(good.reference_index + 5, good.trial_seq + 100, *good.signals())
    stale = TrialRecord(last_learned.reference_index, last_learned.trial_seq + 1000, *last_learned.signals())
    return [
        ("empty", Float64MultiArray(), "empty"),
        ("layout", wrong_labels, "labelled"),
        ("layout", _msg(list(m.data), [(d.label, d.size, d.stride) for d in m.layout.dim], 0), "data_offset"),
        ("length", encode_trial_record(short), f"expected {P + 1} samples"),
        ("length", encode_trial_record(two_joints), "expected 1 joint"),
        ("length", _msg(list(m.data)[:-3], [(d.label, d.size, d.stride) for d in m.layout.dim], 2), "data length"),
        ("non-finite", _edit(m, _signal_at(0, 50), math.nan), "non-finite"),
        ("non-finite", _edit(m, _signal_at(3, 7), math.inf), "non-finite"),
        ("header", _edit(m, 0, -3.0), "reference index"),
        ("header", _edit(m, 0, good.reference_index + 0.5), "reference index"),
        ("flags", _edit(m, _signal_at(4, 3), 0.5), "saturated flags"),
        ("implausible", _edit(m, _signal_at(0, 60), 1e6), "implausible position"),
        ("implausible", _edit(m, _signal_at(2, 10), 5e4), "implausible applied torque"),
        ("implausible", _edit(m, _signal_at(3, 10), 1e9), "implausible demanded torque"),
        ("future", encode_trial_record(future), "future"),
        ("stale", encode_trial_record(stale), "stale"),
        ("duplicate", encode_trial_record(last_learned), "duplicate"),
    ]


def test_every_reader_of_a_per_trial_topic_keeps_all_it_has_not_taken(loop_factory):
    """A KEEP_LAST reader that falls behind a flood drops the one good message among the
    garbage (a flooded demo lost a trial record in its recorder, and a diagnostic in its
    monitor): the nodes' readers of the per-trial topics keep all (``lossless``)."""
    from rclpy.qos import HistoryPolicy

    loop = loop_factory(ilc={})
    per_trial = {qualified(t) for t in (REFERENCE_TOPIC, DESIRED_TOPIC, TRIAL_RECORD_TOPIC)} | {DIAGNOSTICS_TOPIC}
    readers = {(node.get_name(), sub.topic_name): sub.qos_profile.history
               for node in (loop.ilc, loop.plant) for sub in node.subscriptions if sub.topic_name in per_trial}
    assert readers == {("ilc", qualified(TRIAL_RECORD_TOPIC)): HistoryPolicy.KEEP_ALL,
                       ("sim_plant", qualified(REFERENCE_TOPIC)): HistoryPolicy.KEEP_ALL}, readers
    q = lossless(trial_record_qos())
    assert (q.history, q.reliability, q.durability) == (HistoryPolicy.KEEP_ALL, trial_record_qos().reliability,
                                                        trial_record_qos().durability)


def test_every_kind_of_bad_trial_record_is_refused_logged_reported_and_never_learned(loop_factory):
    """The fake plant holds back each genuine record while the injector sends the bad ones first."""
    loop = loop_factory(ilc={}, fake=True)
    fake, obs = loop.fake, loop.obs
    loop.learn(2, "two trials learned before the injection")
    fake.hold = True
    loop.spin(lambda: len(fake.held) == 1, "the next record held back")
    good, last = fake.held[0], fake.sent[-1]
    waiting = good.reference_index
    loop.spin(lambda: loop.ilc.index == waiting, f"ILC waiting for reference {waiting}")
    pub = loop.injector.create_publisher(Float64MultiArray, TRIAL_RECORD_TOPIC, trial_record_qos())
    loop.spin(lambda: pub.get_subscription_count() >= 2, "injector matched")
    history = list(loop.ilc.supervisor.history)
    cases = bad_records(good, last)
    for kind, msg, needle in cases:
        before = loop.ilc.refused.get(kind, 0)
        pub.publish(obs.ignore(msg))
        loop.spin(lambda kind=kind, before=before: loop.ilc.refused.get(kind, 0) == before + 1,
                  f"{kind} record refused ({needle})")
        assert loop.ilc.index == waiting and loop.ilc.supervisor.history == history, f"{kind} was learned from"
    assert sum(loop.ilc.refused.values()) == len(cases)
    # a specific log line and a WARN input status for each kind: the first of the kind (a
    # second one within LOG_PERIOD_S is counted, not logged)
    first = {}
    for kind, _, needle in cases:
        first.setdefault(kind, needle)
    loop.spin(lambda: all(obs.statuses(ILC_INPUT, k) for k in first), "an input status per kind")
    loop.spin(lambda: all(obs.log_lines("ilc", n) for n in first.values()), "a log line per kind")
    levels = {v["kind"]: lvl for n, v, _m, lvl in obs.inputs_with_level if n == ILC_INPUT}
    assert levels.pop("stale") == 0 and set(levels.values()) == {1}, levels  # OK for stale (plant repeats), else WARN
    for kind, needle in first.items():
        (values, message), *_ = obs.statuses(ILC_INPUT, kind)
        assert values["topic"] == qualified(TRIAL_RECORD_TOPIC), values
        assert values["waiting_for_reference"] == str(waiting), values
        assert message.startswith("refused trial record") and needle in message, (kind, message)
        assert any(kind in line for line in obs.log_lines("ilc", needle)), (kind, obs.log_lines("ilc", needle))
    for kind in first:
        assert len(obs.statuses(ILC_INPUT, kind)) <= sum(1 for k, _, _ in cases if k == kind)

    # the rate limit: a burst of one kind gives at most one line and status per LOG_PERIOD_S
    t0 = time.monotonic()
    statuses0, lines0 = len(obs.statuses(ILC_INPUT, "non-finite")), len(obs.log_lines("ilc", "(non-finite)"))
    before = loop.ilc.refused["non-finite"]
    burst = [obs.ignore(_edit(encode_trial_record(good), _signal_at(1, i), math.nan)) for i in range(P)]
    flood(loop, pub, burst, 200)
    loop.pause(0.2)
    # a depth-10 queue drops part of a burst when the machine is busy; what matters is that
    # several arrived inside one rate-limit period (measured: 17 to 100 of the 100 sent)
    assert loop.ilc.refused["non-finite"] >= before + 5
    allowed = (time.monotonic() - t0) / LOG_PERIOD_S + 1
    assert len(obs.statuses(ILC_INPUT, "non-finite")) - statuses0 <= allowed
    assert len(obs.log_lines("ilc", "(non-finite)")) - lines0 <= allowed
    assert loop.ilc.index == waiting and loop.ilc.supervisor.history == history

    fake.hold = False
    fake.release()  # the genuine record of the awaited reference is learned from
    loop.spin(lambda: loop.ilc.index == waiting + 1, "genuine record learned after the bad ones")
    assert_healthy(loop, since=len(history), more=6)
    trials = sorted(d.trial for d in obs.learning)
    assert trials == list(range(len(trials))), f"one learning status per trial: {trials}"


def test_a_flood_of_bad_records_from_another_process_floods_neither_logs_nor_diagnostics(loop_factory, processes):
    """2,000 bad records within about a second, from a separate process, while the loop runs."""
    loop = loop_factory(ilc={"record_timeout": 1.0}, plant={"real_time_factor": 20.0})
    loop.learn(2)
    script = ros_helpers.REPO / "tests" / "ros" / "test_bad_input.py"
    proc = processes.start("flood", [sys.executable, str(script), "flood-records", "2000"],
                           ILC_TEST_DOMAIN_ID=str(ros_helpers.RUN_BASE_DOMAIN_ID))
    loop.spin(lambda: "flooding" in processes.log("flood"), "flood started", timeout=30.0)
    t0 = time.monotonic()
    learned0 = loop.learned()
    loop.spin(lambda: proc.poll() is not None, "flood finished", timeout=30.0)
    assert proc.returncode == 0, processes.log("flood")
    assert "sent 2000" in processes.log("flood")
    loop.learn(4, "learning goes on after the flood")
    refused = {k: v for k, v in loop.ilc.refused.items() if k not in ("timeout",)}
    kinds = {"layout", "non-finite", "implausible", "future", "stale", "duplicate", "empty", "length", "header"}
    assert sum(refused.get(k, 0) for k in kinds) >= 20, refused  # the flood did arrive (the rest: QoS depth)
    # rate limits: one log line and one status per kind per LOG_PERIOD_S, from the flood's start to now
    # (on a loaded machine the ILC is still taking the flood's records after the flood process ended)
    window = time.monotonic() - t0
    bound = len(kinds) * (window / LOG_PERIOD_S + 2)
    statuses = loop.obs.statuses(ILC_INPUT)
    lines = loop.obs.log_lines("ilc", "refused trial record")
    assert len(statuses) <= bound and len(lines) <= bound, (len(statuses), len(lines), bound)
    assert loop.learned() >= learned0 + 4
    assert_healthy(loop, more=2)


def _flood_records(n: int) -> int:
    """Child process: publish ``n`` bad trial records as fast as about 2,000 per second."""
    with rclpy.Context() as ctx:
        node = rclpy.create_node("flooder", context=ctx)
        pub = node.create_publisher(Float64MultiArray, TRIAL_RECORD_TOPIC, trial_record_qos())
        deadline = time.monotonic() + 20
        while pub.get_subscription_count() < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        res = plant_result(np.zeros(P))
        good = record_of(0, 0, res)
        base = encode_trial_record(good)
        kinds = [
            Float64MultiArray(),
            _edit(base, _signal_at(0, 3), math.nan),
            _edit(base, _signal_at(0, 3), 1e6),
            encode_trial_record(TrialRecord(10**9, 1, *good.signals())),   # future
            encode_trial_record(good),                                     # stale (reference 0)
            _msg(list(base.data)[:-1], [(d.label, d.size, d.stride) for d in base.layout.dim], 2),
            _edit(base, 1, -1.0),
        ]
        print("flooding", flush=True)
        t0 = time.monotonic()
        for i in range(n):
            pub.publish(kinds[i % len(kinds)])
            delay = t0 + (i + 1) / 2000.0 - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        print(f"sent {n} in {time.monotonic() - t0:.2f} s", flush=True)
        time.sleep(0.5)  # let reliable delivery finish before the node goes
        node.destroy_node()
    return 0


# =============================================================================== bad references


def bad_references(last_accepted: int, r: np.ndarray) -> list[tuple[str, Float64MultiArray, str]]:
    """(kind the plant must report, message, text of its log line) for every kind of bad reference."""
    good = encode_reference(last_accepted + 1000, r)
    nan = Float64MultiArray(layout=good.layout, data=list(good.data))
    data = list(good.data)
    data[10] = math.nan
    nan.data = data
    inf = Float64MultiArray(layout=good.layout)
    data = list(good.data)
    data[-1] = -math.inf
    inf.data = data
    garbled = encode_reference(last_accepted + 1001, r)
    garbled.layout.data_offset = 0
    huge = r.copy()
    huge[40] = 1e6
    return [
        ("empty", Float64MultiArray(), "empty message"),
        ("layout", garbled, "data_offset"),
        ("length", encode_reference(last_accepted + 1002, r[:-5]), f"expected {P} samples"),
        ("length", encode_reference(last_accepted + 1003, np.tile(r, 2), channels=2), "expected 1 channel"),
        ("non-finite", nan, "non-finite"),
        ("non-finite", inf, "non-finite"),
        ("implausible", encode_reference(last_accepted + 1004, huge), "implausible value r(40)"),
        ("stale", encode_reference(max(last_accepted - 1, 1), r), "stale trial index"),
        ("duplicate", encode_reference(last_accepted, r), f"duplicate trial index {last_accepted}"),
    ]


def test_every_kind_of_bad_reference_is_rejected_by_the_plant_and_learning_goes_on(loop_factory, tmp_path):
    """The ILC is taken out while the injector sends (so the plant's last index stays put),
    then resumes from its state file."""
    state = str(tmp_path / "state.npz")
    loop = loop_factory(ilc={"state_file": state})
    loop.learn(3)
    plant, obs = loop.plant, loop.obs
    pub = loop.injector.create_publisher(Float64MultiArray, REFERENCE_TOPIC, reference_qos())
    loop.spin(lambda: pub.get_subscription_count() >= 1, "injector matched the plant")
    loop.stop_node(loop.ilc)
    loop.pause(0.2)
    last, n0 = plant._last_index, plant.trials_run  # the plant idles: nothing else is published
    cases = bad_references(last, obs.references[last])
    for kind, msg, needle in cases:
        before = plant.rejections.get(kind, 0)
        pub.publish(obs.ignore(msg))
        loop.spin(lambda kind=kind, before=before: plant.rejections.get(kind, 0) > before,
                  f"{kind} reference rejected ({needle})")
        assert needle in plant.last_rejection, (kind, plant.last_rejection)
    loop.pause(0.2)
    assert plant._last_index == last and plant.trials_run == n0, "a bad reference ran a trial"
    first = {}
    for kind, _, needle in cases:
        first.setdefault(kind, needle)
    loop.spin(lambda: all(obs.statuses(PLANT_INPUT, k) for k in first), "a plant input status per kind")
    loop.spin(lambda: all(obs.log_lines("sim_plant", n) for n in first.values()), "a plant log line per kind")
    for kind, needle in first.items():
        (values, message), *_ = obs.statuses(PLANT_INPUT, kind)
        assert values["topic"] == qualified(REFERENCE_TOPIC), values
        assert message.startswith("rejected reference") and needle in message, message
        assert values["last_accepted_index"] == str(last)
    for kind in first:
        assert len(obs.statuses(PLANT_INPUT, kind)) <= sum(1 for k, _, _ in cases if k == kind)
    assert MAX_ABS_REFERENCE < 1e6
    loop.start_ilc({"state_file": state})
    assert_healthy(loop, more=4)
    assert plant.trials_run >= n0 + 4
    for rec in obs.genuine_records():  # every trial ran a reference the ILC published
        np.testing.assert_array_equal(plant_result(obs.references[rec.reference_index]).measured,
                                      rec.position[:, 0])


def test_a_flood_of_references_is_rejected_within_rate_limits(loop_factory):
    """2,000 bad references in about a second from an in-process publisher node."""
    loop = loop_factory(ilc={"record_timeout": 1.0})
    loop.learn(2)
    plant = loop.plant
    pub = loop.injector.create_publisher(Float64MultiArray, REFERENCE_TOPIC, reference_qos())
    loop.spin(lambda: pub.get_subscription_count() >= 1, "injector matched")
    r = loop.obs.references[0]
    msgs = [loop.obs.ignore(m) for kind, m, _n in bad_references(10**6, r) if kind not in ("stale", "duplicate")]
    stale = loop.obs.ignore(encode_reference(1, r))
    msgs.append(stale)
    warnings0, rejected0 = plant.rejection_warnings, sum(plant.rejections.values())
    window = flood(loop, pub, msgs, 2000)
    loop.pause(0.3)
    rejected = sum(plant.rejections.values()) - rejected0
    kinds = {"empty", "layout", "length", "non-finite", "implausible", "stale"}
    # the plant's reference queue is one deep (latched topic), so most of a burst is dropped by
    # DDS before the node sees it; what arrives is rejected
    assert rejected >= 10, plant.rejections
    bound = len(kinds) * (window / 2.0 + 2)
    assert plant.rejection_warnings - warnings0 <= bound
    assert len(loop.obs.statuses(PLANT_INPUT)) <= bound
    assert len(loop.obs.log_lines("sim_plant", "rejected reference")) <= bound
    assert_healthy(loop, more=4)


# =============================================================================== the recorder


def test_the_recorder_records_bad_input_verbatim_and_survives_a_flood(ros_context, processes, tmp_path):
    """The recorder does not judge what it records: bad messages go into the bag as received."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    out = tmp_path / "bad"
    rec = processes.start("recorder", [sys.executable, "-m", "ilc_qp_ros.recorder", "--ros-args",
                                       "-p", f"output:={out}"])
    node = ros_helpers.track(ros_context, rclpy.create_node("bad_talker", context=ros_context))
    ex = ros_helpers.make_executor(ros_context, [node])
    pubs = {
        REFERENCE_TOPIC: node.create_publisher(Float64MultiArray, REFERENCE_TOPIC, reference_qos()),
        DESIRED_TOPIC: node.create_publisher(Float64MultiArray, DESIRED_TOPIC, desired_qos()),
        TRIAL_RECORD_TOPIC: node.create_publisher(Float64MultiArray, TRIAL_RECORD_TOPIC, trial_record_qos()),
        DIAGNOSTICS_TOPIC: node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, diagnostics_qos()),
        JOINT_STATES_TOPIC: node.create_publisher(JointState, JOINT_STATES_TOPIC, joint_states_qos(P + 1)),
    }
    assert ros_helpers.spin_until(ex, lambda: all(p.get_subscription_count() for p in pubs.values()), 30.0,
                                  "recorder subscribed"), processes.log("recorder")
    # and matched from the recorder's side too (discovery is not symmetric: on a loaded machine the
    # recorder can see these writers seconds after they saw it, and drops what they send meanwhile)
    matched = "every recorded topic has a publisher matched"
    assert ros_helpers.spin_until(ex, lambda: matched in processes.log("recorder"), 30.0, "recorder matched"), \
        processes.log("recorder")
    bad_js = JointState(name=["joint1"], position=[math.nan], velocity=[], effort=[1e9])
    bad_diag = DiagnosticArray(status=[DiagnosticStatus(name="junk", message="x" * 1000)])
    payloads = {
        REFERENCE_TOPIC: _msg([math.nan] * 5, [("sample", 99, 99)], 7),
        DESIRED_TOPIC: Float64MultiArray(),
        TRIAL_RECORD_TOPIC: _msg([1e300, -1.0], [], 0),
        DIAGNOSTICS_TOPIC: bad_diag,
        JOINT_STATES_TOPIC: bad_js,
    }
    sent = {t: 0 for t in pubs}
    for i in range(2000):  # a flood of 2,000 messages, 400 on each topic
        topic = list(pubs)[i % len(pubs)]
        pubs[topic].publish(payloads[topic])
        sent[topic] += 1
        if i % 100 == 0:
            ex.spin_once(timeout_sec=0.0)
    ros_helpers.spin_until(ex, lambda: False, 1.0, "let the flood arrive")
    assert rec.poll() is None, processes.log("recorder")  # still running
    code = ros_helpers.stop_process(rec, __import__("signal").SIGTERM)
    ex.shutdown()
    assert code == 0 and "Traceback" not in processes.log("recorder"), processes.log("recorder")
    path = out / "bad.mcap"
    got: dict[str, int] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, _, decoded in reader.iter_decoded_messages(log_time_order=False):
            got[channel.topic] = got.get(channel.topic, 0) + 1
            if channel.topic == qualified(REFERENCE_TOPIC):
                assert decoded.layout.data_offset == 7 and all(math.isnan(x) for x in decoded.data)
    with AnyReader([out]) as reader:
        rb = sum(1 for _ in reader.messages())
    assert rb == sum(got.values())
    for topic, n in sent.items():
        assert 1 <= got.get(qualified(topic), 0) <= n, (topic, got, sent)  # reliable, but depth-limited under a flood


# =============================================================================== parameters


def _model_file(tmp_path: Path, **params: Any) -> str:
    import yaml

    path = tmp_path / f"model_{len(list(tmp_path.iterdir()))}.yaml"
    path.write_text(yaml.safe_dump({"sim_plant": {"ros__parameters": {"I": 10.0, **params}}}))
    return str(path)


def _trajectory_file(tmp_path: Path, samples: int) -> str:
    path = tmp_path / f"q_{samples}.csv"
    np.savetxt(path, 2.0 * np.linspace(0.0, 1.0, samples) ** 2)
    return str(path)


START_UP_CASES = [
    ("lower limit above the upper", {"u_min": 100.0, "u_max": 50.0}, "'u_min'", "below"),
    ("lower limit equal to the upper", {"u_min": 80.0, "u_max": 80.0}, "'u_min'", "below"),
    ("limits that exclude zero torque", {"u_min": 20.0}, "'u_min'", "must contain"),
    ("negative step weight", {"s": -1.0}, "'s'", "out of range"),
    ("negative error weight", {"q_weight": -2.0}, "'q_weight'", "out of range"),
    ("zero weights without deletion", {"s": 0.0, "deletion": "none"}, "'s'", "singular"),
    ("wrong type", {"s": "big"}, "'s'", "type"),
    ("unknown law", {"law": "newton"}, "'law'", "one of"),
    ("too few trajectory samples", {"trajectory.kind": "file", "trajectory.file": 50}, "'trajectory.file'",
     "p+1 = 101"),
    ("too many trajectory samples", {"trajectory.kind": "file", "trajectory.file": 150}, "'trajectory.file'",
     "p+1 = 101"),
    ("trajectory file missing", {"trajectory.kind": "file"}, "'trajectory.file'", "required"),
    ("negative Kp", {"model_file": {"Kp": -1000.0}}, "'Kp'", "> 0"),
    ("huge Kp: unstable loop", {"model_file": {"Kp": 1e9}}, "'model_file'", "unstable"),
    ("rate gain that destabilises", {"model_file": {"Kv": 10.0}}, "'model_file'", "unstable"),
    ("zero inertia", {"model_file": {"I": 0.0}}, "'I'", "> 0"),
    ("negative inertia", {"model_file": {"I": -10.0}}, "'I'", "> 0"),
    ("zero actuator lag", {"model_file": {"tau": 0.0}}, "'tau'", "> 0"),
    ("one-sample trial", {"model_file": {"p": 1}}, "'model_file'", "p must be"),
    ("missing model file", {"model_file": "/nonexistent/robot.yaml"}, "'model_file'", "no such file"),
]


def test_invalid_parameters_fail_fast_naming_the_parameter(ros_context, loop_factory, tmp_path):
    from ilc_qp_ros.settings import SettingsError

    for what, params, name, reason in START_UP_CASES:
        overrides = dict(params)
        if isinstance(overrides.get("model_file"), dict):
            overrides["model_file"] = _model_file(tmp_path, **overrides["model_file"])
        if isinstance(overrides.get("trajectory.file"), int):
            overrides["trajectory.file"] = _trajectory_file(tmp_path, overrides["trajectory.file"])
        t0 = time.monotonic()
        with pytest.raises(SettingsError) as info:
            IlcNode(context=ros_context, parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()])
        text = str(info.value)
        assert name in text and reason in text, f"{what}: {text}"
        assert time.monotonic() - t0 < 30.0  # fails at once (generous: no timed behaviour asserted)
    # the failed nodes left nothing behind: a valid loop in the same context learns normally
    loop = loop_factory(ilc={})
    assert_healthy(loop, more=6)


def test_a_process_with_an_invalid_parameter_exits_with_a_message_naming_it(processes, loop_factory):
    from ament_index_python.packages import get_package_prefix

    exe = [sys.executable, str(Path(get_package_prefix("ilc_qp_ros")) / "lib" / "ilc_qp_ros" / "ilc_node")]
    proc = processes.start("ilc_bad", exe + ["--ros-args", "-p", "q_weight:=-1.0"])
    assert proc.wait(timeout=60) == 2, processes.log("ilc_bad")
    log = processes.log("ilc_bad")
    assert "cannot start: parameter 'q_weight'" in log and "Traceback" not in log, log
    loop = loop_factory(ilc={})
    assert_healthy(loop, more=6)


def test_run_time_changes_are_refused_with_the_reason(loop_factory):
    from rclpy.parameter_client import AsyncParameterClient

    loop = loop_factory(ilc={})
    loop.learn(2)
    ilc = loop.ilc
    refused = {
        "u_max": (Parameter("u_max", value=200.0), "read-only"),
        "law": (Parameter("law", value="contraction"), "read-only"),
        "record_timeout": (Parameter("record_timeout", value=-2.0), "record_timeout"),
        "divergence_trials": (Parameter("divergence_trials", value=5000), "divergence_trials"),
        "max_trials": (Parameter("max_trials", value="many"), "Wrong parameter type"),  # rclpy's own check
        "plausible_torque": (Parameter("plausible_torque", value=-5.0), "plausible_torque"),
    }
    for name, (prm, reason) in refused.items():
        res = ilc.set_parameters([prm])[0]
        assert not res.successful and reason in res.reason, (name, res.reason)
    assert math.isnan(ilc.get_parameter("u_max").value) and ilc.get_parameter("law").value == "quadratic_cost"
    assert ilc.settings.record_timeout == -1.0 and ilc.settings.divergence_trials == 3

    # the same through the parameter services, from another node
    client = AsyncParameterClient(loop.injector, "/ilc")
    loop.spin(lambda: client.services_are_ready(), "parameter services up")
    fut = client.set_parameters([Parameter("u_max", value=10.0), Parameter("record_timeout", value=-3.0)])
    loop.spin(fut.done, "remote set_parameters answered")
    results = fut.result().results
    assert [r.successful for r in results] == [False, False]
    assert "read-only" in results[0].reason and "record_timeout" in results[1].reason
    fut = client.set_parameters([Parameter("record_timeout", value=5.0)])  # a valid change is taken
    loop.spin(fut.done, "valid remote change answered")
    assert fut.result().results[0].successful and ilc.settings.record_timeout == 5.0
    assert ilc.design.u_limits == (-LIMIT, LIMIT)
    assert_healthy(loop, more=6)


if __name__ == "__main__":  # the flood process of test_a_flood_of_bad_records_from_another_process...
    if sys.argv[1] == "flood-records":
        ros_helpers.use_module_domain("test_bad_input")
        sys.exit(_flood_records(int(sys.argv[2])))
    sys.exit(f"unknown role {sys.argv[1]}")
