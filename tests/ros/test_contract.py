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

import ilc_qp_ros_msgs_py as contract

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
    ref = contract.decode_reference(contract.encode_reference(k, values, channels=m))
    assert ref.trial_index == k and ref.channels == m
    assert ref.values.dtype == np.float64
    np.testing.assert_array_equal(ref.values, values)
    assert ref.samples == values.size // m


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 5), samples())
def test_desired_round_trip_is_exact(first, mv):
    m, values = mv
    d = contract.decode_desired(contract.encode_desired(values, first_sample=first, channels=m))
    assert d.trial_index == first
    np.testing.assert_array_equal(d.values, values)


@st.composite
def records(draw):
    s = draw(st.integers(1, 40))
    n = draw(st.integers(1, 3))
    sig = [draw(arrays(np.float64, (s, n), elements=finite)) for _ in range(4)]
    sat = draw(arrays(np.bool_, (s, n)))
    return contract.TrialRecord(draw(index), draw(index), *sig, sat)


@settings(max_examples=40, deadline=None)
@given(records())
def test_trial_record_round_trip_is_exact(rec):
    out = contract.decode_trial_record(contract.encode_trial_record(rec), samples=rec.samples, joints=rec.joints)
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
    d = contract.TrialDiagnostics(trial, e, ea, t, td, sat, status, it, ms, level, "msg", extra)
    assert contract.decode_diagnostics(contract.encode_diagnostics(d, 123)) == d


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**62),
       st.integers(1, 4).flatmap(lambda n: st.tuples(*[arrays(np.float64, n, elements=finite)] * 3)))
def test_joint_state_round_trip_is_exact(stamp, pve):
    n = pve[0].size
    names = [f"j{i}" for i in range(n)]
    js = contract.decode_joint_state(contract.encode_joint_state(stamp, names, *pve))
    assert js.stamp_ns == stamp and js.names == tuple(names)
    for a, b in zip((js.position, js.velocity, js.effort), pve, strict=True):
        np.testing.assert_array_equal(a, b)


def _ref(p=5):
    return contract.encode_reference(7, np.linspace(0.0, 1.0, p))


@pytest.mark.parametrize(
    "mutate, needle, kind",
    [
        (lambda m: m.data.__setitem__(0, -1.0), "non-negative", contract.ErrorKind.HEADER),
        (lambda m: m.data.__setitem__(0, 2.5), "integer", contract.ErrorKind.HEADER),
        (lambda m: m.data.__setitem__(0, math.nan), "finite", contract.ErrorKind.HEADER),
        (lambda m: m.data.__setitem__(3, math.inf), "non-finite", contract.ErrorKind.NON_FINITE),
        (lambda m: m.data.__setitem__(2, math.nan), "non-finite", contract.ErrorKind.NON_FINITE),
        (lambda m: m.data.pop(), "data length", contract.ErrorKind.LENGTH),
        (lambda m: m.data.append(1.0), "data length", contract.ErrorKind.LENGTH),
        (lambda m: setattr(m.layout, "data_offset", 0), "data_offset", contract.ErrorKind.LAYOUT),
        (lambda m: m.layout.dim.pop(), "labelled", contract.ErrorKind.LAYOUT),
        (lambda m: setattr(m.layout.dim[0], "label", "time"), "labelled", contract.ErrorKind.LAYOUT),
        (lambda m: setattr(m.layout.dim[0], "stride", 3), "stride", contract.ErrorKind.LAYOUT),
    ],
)
def test_malformed_reference_raises_contract_error(mutate, needle, kind):
    msg = _ref()
    mutate(msg)
    with pytest.raises(contract.ContractError, match=needle) as info:
        contract.decode_reference(msg)
    assert info.value.kind is kind


def test_reference_missing_or_empty_and_wrong_expectations():
    with pytest.raises(contract.ContractError, match="empty message") as info:
        contract.decode_reference(Float64MultiArray())
    assert info.value.kind is contract.ErrorKind.EMPTY
    with pytest.raises(contract.ContractError, match="expected 6 samples"):
        contract.decode_reference(_ref(5), samples=6)
    with pytest.raises(contract.ContractError, match="expected 2 channel"):
        contract.decode_reference(_ref(4), channels=2)
    with pytest.raises(contract.ContractError, match="Float64MultiArray"):
        contract.decode_reference("not a message")  # type: ignore[arg-type]
    with pytest.raises(contract.ContractError, match="whole samples"):
        contract.encode_reference(0, np.ones(5), channels=2)
    with pytest.raises(contract.ContractError, match="non-finite"):
        contract.encode_reference(0, np.array([1.0, np.nan]))
    with pytest.raises(contract.ContractError, match="int"):
        contract.encode_reference(1.0, np.ones(3))  # type: ignore[arg-type]


def test_malformed_trial_record_raises_contract_error():
    rec = contract.TrialRecord(1, 2, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3, bool))
    msg = contract.encode_trial_record(rec)
    msg.data[2 + 12] = 0.5  # a saturated flag that is not 0 or 1
    with pytest.raises(contract.ContractError, match="saturated") as info:
        contract.decode_trial_record(msg)
    assert info.value.kind is contract.ErrorKind.FLAGS
    msg = contract.encode_trial_record(rec)
    msg.data[1] = -3.0
    with pytest.raises(contract.ContractError, match="trial_seq"):
        contract.decode_trial_record(msg)
    with pytest.raises(contract.ContractError, match="expected 4 samples"):
        contract.decode_trial_record(contract.encode_trial_record(rec), samples=4)
    bad = contract.TrialRecord(1, 2, np.zeros(3), np.zeros(4), np.zeros(3), np.zeros(3), np.zeros(3, bool))
    with pytest.raises(contract.ContractError, match="velocity has shape"):
        contract.encode_trial_record(bad)


def test_malformed_joint_state_and_diagnostics():
    js = contract.encode_joint_state(1, ["a"], [0.0], [0.0], [0.0])
    js.effort = []
    with pytest.raises(contract.ContractError, match="effort has 0 entries"):
        contract.decode_joint_state(js)
    js = contract.encode_joint_state(1, ["a"], [0.0], [0.0], [0.0])
    js.position = [float("nan")]
    with pytest.raises(contract.ContractError, match="non-finite"):
        contract.decode_joint_state(js)
    d = contract.encode_diagnostics(contract.TrialDiagnostics(1, 0.0, 0.0, 0.0, 0.0, 0, "ok", 0, 0.0), 0)
    d.status[0].values = [v for v in d.status[0].values if v.key != "rms_error"]
    with pytest.raises(contract.ContractError, match="rms_error"):
        contract.decode_diagnostics(d)
    d.status = []
    with pytest.raises(contract.ContractError, match="no status"):
        contract.decode_diagnostics(d)


def test_qos_profiles_have_the_contract_properties():
    q = contract.reference_qos()
    assert q.depth == 1 and q.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert q.reliability == ReliabilityPolicy.RELIABLE
    assert contract.joint_states_qos(101).depth >= 101
