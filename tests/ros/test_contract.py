"""The topic contract: exact round trips and specific errors on malformed messages."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray

from ilc_qp_ros_msgs_py import (
    ContractError,
    ErrorKind,
    TrialDiagnostics,
    TrialRecord,
    decode_desired,
    decode_diagnostics,
    decode_joint_state,
    decode_reference,
    decode_trial_record,
    encode_desired,
    encode_diagnostics,
    encode_joint_state,
    encode_reference,
    encode_trial_record,
    joint_states_qos,
    reference_qos,
)

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
index = st.integers(min_value=0, max_value=2**53 - 1)


@st.composite
def samples(draw, max_p=60, max_m=3):
    m = draw(st.integers(1, max_m))
    p = draw(st.integers(1, max_p))
    return m, draw(arrays(np.float64, p * m, elements=finite))


@settings(max_examples=60, deadline=None)
@given(index, samples())
def test_reference_round_trip_is_exact(k, mv):
    m, values = mv
    ref = decode_reference(encode_reference(k, values, channels=m))
    assert ref.trial_index == k and ref.channels == m
    assert ref.values.dtype == np.float64
    np.testing.assert_array_equal(ref.values, values)
    assert ref.samples == values.size // m


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 5), samples())
def test_desired_round_trip_is_exact(first, mv):
    m, values = mv
    d = decode_desired(encode_desired(values, first_sample=first, channels=m))
    assert d.trial_index == first
    np.testing.assert_array_equal(d.values, values)


@st.composite
def records(draw):
    s = draw(st.integers(1, 40))
    n = draw(st.integers(1, 3))
    sig = [draw(arrays(np.float64, (s, n), elements=finite)) for _ in range(4)]
    sat = draw(arrays(np.bool_, (s, n)))
    return TrialRecord(draw(index), draw(index), *sig, sat)


@settings(max_examples=40, deadline=None)
@given(records())
def test_trial_record_round_trip_is_exact(rec):
    out = decode_trial_record(encode_trial_record(rec), samples=rec.samples, joints=rec.joints)
    assert (out.reference_index, out.trial_seq) == (rec.reference_index, rec.trial_seq)
    for a, b in zip(out.signals(), rec.signals(), strict=True):
        np.testing.assert_array_equal(a, b)
    assert out.saturated.dtype == np.bool_


@settings(max_examples=40, deadline=None)
@given(
    st.integers(0, 10**6), finite, finite, finite, finite, st.integers(0, 10**4),
    st.text(max_size=20), st.integers(0, 10**5), finite, st.integers(0, 2),
    st.dictionaries(st.text(min_size=1, max_size=8).filter(
                        lambda k: not k.startswith(("rms", "max", "qp", "trial", "sat"))),
                    st.text(max_size=8), max_size=3),
)
def test_diagnostics_round_trip_is_exact(trial, e, ea, t, td, sat, status, it, ms, level, extra):
    d = TrialDiagnostics(trial, e, ea, t, td, sat, status, it, ms, level, "msg", extra)
    assert decode_diagnostics(encode_diagnostics(d, 123)) == d


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**62),
       st.integers(1, 4).flatmap(lambda n: st.tuples(*[arrays(np.float64, n, elements=finite)] * 3)))
def test_joint_state_round_trip_is_exact(stamp, pve):
    n = pve[0].size
    names = [f"j{i}" for i in range(n)]
    js = decode_joint_state(encode_joint_state(stamp, names, *pve))
    assert js.stamp_ns == stamp and js.names == tuple(names)
    for a, b in zip((js.position, js.velocity, js.effort), pve, strict=True):
        np.testing.assert_array_equal(a, b)


def _ref(p=5):
    return encode_reference(7, np.linspace(0.0, 1.0, p))


@pytest.mark.parametrize(
    "mutate, needle, kind",
    [
        (lambda m: m.data.__setitem__(0, -1.0), "non-negative", ErrorKind.HEADER),
        (lambda m: m.data.__setitem__(0, 2.5), "integer", ErrorKind.HEADER),
        (lambda m: m.data.__setitem__(0, math.nan), "finite", ErrorKind.HEADER),
        (lambda m: m.data.__setitem__(3, math.inf), "non-finite", ErrorKind.NON_FINITE),
        (lambda m: m.data.__setitem__(2, math.nan), "non-finite", ErrorKind.NON_FINITE),
        (lambda m: m.data.pop(), "data length", ErrorKind.LENGTH),
        (lambda m: m.data.append(1.0), "data length", ErrorKind.LENGTH),
        (lambda m: setattr(m.layout, "data_offset", 0), "data_offset", ErrorKind.LAYOUT),
        (lambda m: m.layout.dim.pop(), "labelled", ErrorKind.LAYOUT),
        (lambda m: setattr(m.layout.dim[0], "label", "time"), "labelled", ErrorKind.LAYOUT),
        (lambda m: setattr(m.layout.dim[0], "stride", 3), "stride", ErrorKind.LAYOUT),
    ],
)
def test_malformed_reference_raises_contract_error(mutate, needle, kind):
    msg = _ref()
    mutate(msg)
    with pytest.raises(ContractError, match=needle) as info:
        decode_reference(msg)
    assert info.value.kind is kind


def test_reference_missing_or_empty_and_wrong_expectations():
    with pytest.raises(ContractError, match="empty message") as info:
        decode_reference(Float64MultiArray())
    assert info.value.kind is ErrorKind.EMPTY
    with pytest.raises(ContractError, match="expected 6 samples"):
        decode_reference(_ref(5), samples=6)
    with pytest.raises(ContractError, match="expected 2 channel"):
        decode_reference(_ref(4), channels=2)
    with pytest.raises(ContractError, match="Float64MultiArray"):
        decode_reference("not a message")  # type: ignore[arg-type]
    with pytest.raises(ContractError, match="whole samples"):
        encode_reference(0, np.ones(5), channels=2)
    with pytest.raises(ContractError, match="non-finite"):
        encode_reference(0, np.array([1.0, np.nan]))
    with pytest.raises(ContractError, match="int"):
        encode_reference(1.0, np.ones(3))  # type: ignore[arg-type]


def test_malformed_trial_record_raises_contract_error():
    rec = TrialRecord(1, 2, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3, bool))
    msg = encode_trial_record(rec)
    msg.data[2 + 12] = 0.5  # a saturated flag that is not 0 or 1
    with pytest.raises(ContractError, match="saturated") as info:
        decode_trial_record(msg)
    assert info.value.kind is ErrorKind.FLAGS
    msg = encode_trial_record(rec)
    msg.data[1] = -3.0
    with pytest.raises(ContractError, match="trial_seq"):
        decode_trial_record(msg)
    with pytest.raises(ContractError, match="expected 4 samples"):
        decode_trial_record(encode_trial_record(rec), samples=4)
    bad = TrialRecord(1, 2, np.zeros(3), np.zeros(4), np.zeros(3), np.zeros(3), np.zeros(3, bool))
    with pytest.raises(ContractError, match="velocity has shape"):
        encode_trial_record(bad)


def test_malformed_joint_state_and_diagnostics():
    js = encode_joint_state(1, ["a"], [0.0], [0.0], [0.0])
    js.effort = []
    with pytest.raises(ContractError, match="effort has 0 entries"):
        decode_joint_state(js)
    js = encode_joint_state(1, ["a"], [0.0], [0.0], [0.0])
    js.position = [float("nan")]
    with pytest.raises(ContractError, match="non-finite"):
        decode_joint_state(js)
    d = encode_diagnostics(TrialDiagnostics(1, 0.0, 0.0, 0.0, 0.0, 0, "ok", 0, 0.0), 0)
    d.status[0].values = [v for v in d.status[0].values if v.key != "rms_error"]
    with pytest.raises(ContractError, match="rms_error"):
        decode_diagnostics(d)
    d.status = []
    with pytest.raises(ContractError, match="no status"):
        decode_diagnostics(d)


def test_qos_profiles_have_the_contract_properties():
    q = reference_qos()
    assert q.depth == 1 and q.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert q.reliability == ReliabilityPolicy.RELIABLE
    assert joint_states_qos(101).depth >= 101
