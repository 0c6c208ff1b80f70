"""The plant's acknowledgement rule (sim_plant.acks), step by step on a fake clock."""

from sim_plant.acks import AckGate


def test_a_reader_that_answers_is_always_waited_for():
    gate = AckGate(wait_s=5.0, suspend_s=10.0)
    for t in range(100):
        assert gate.timeout(float(t)) == 5.0
        gate.outcome(True, float(t))
    assert gate.missed == 0


def test_a_reader_gone_quiet_is_not_waited_for_during_the_suspension_then_probed():
    gate = AckGate(wait_s=5.0, suspend_s=10.0, probe_s=1.0)
    assert gate.timeout(5.0) == 5.0
    gate.outcome(False, 10.0)                      # a full wait ran out: suspended until 20 s
    assert gate.timeout(10.0) is None and gate.timeout(19.9) is None
    assert gate.timeout(20.0) == 1.0               # then a short probe ...
    gate.outcome(False, 21.0)                      # ... that runs out: suspended again at once
    assert gate.timeout(30.9) is None and gate.timeout(31.0) == 1.0
    gate.outcome(True, 31.1)
    assert gate.missed == 2
    assert gate.timeout(32.0) == 5.0               # answered: the full wait again


def test_a_reader_that_answers_again_is_given_the_full_wait_before_the_next_suspension():
    gate = AckGate(wait_s=5.0, suspend_s=10.0, probe_s=1.0)
    for t in range(0, 400, 20):
        assert gate.timeout(float(t)) == 5.0
        gate.outcome(False, t + 5.0)               # suspended until t + 15
        assert gate.timeout(t + 15.0) == 1.0
        gate.outcome(True, t + 15.5)               # the probe is answered
    assert gate.missed == 20 and gate.timeout(1000.0) == 5.0
