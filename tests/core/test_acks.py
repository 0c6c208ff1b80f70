"""The plant's acknowledgement rule (sim_plant.acks), step by step on a fake clock."""

from sim_plant.acks import AckGate


def test_a_reader_that_answers_is_always_waited_for():
    gate = AckGate(wait_s=5.0, give_up=1, suspend_s=10.0)
    for t in range(100):
        assert gate.timeout(float(t)) == 5.0
        assert gate.outcome(True, float(t)) == "ok"
    assert gate.missed == 0


def test_a_reader_gone_quiet_is_not_waited_for_during_the_suspension_then_waited_for_again():
    gate = AckGate(wait_s=5.0, give_up=2, suspend_s=10.0)
    assert gate.outcome(False, 5.0) == "late"
    assert gate.timeout(5.0) == 5.0               # one miss: still waited for
    assert gate.outcome(False, 10.0) == "gave_up"  # two in a row: suspended until 20 s
    assert gate.timeout(10.0) is None and gate.timeout(19.9) is None
    assert gate.timeout(20.0) == 1.0               # then a short probe ...
    assert gate.outcome(False, 21.0) == "gave_up"  # ... that runs out: suspended again at once
    assert gate.timeout(30.9) is None and gate.timeout(31.0) == 1.0
    assert gate.outcome(True, 31.1) == "ok" and gate.missed == 3 and gate.in_a_row == 0
    assert gate.timeout(32.0) == 5.0               # answered: the full wait again


def test_a_miss_between_answers_does_not_count_towards_giving_up():
    gate = AckGate(wait_s=5.0, give_up=2, suspend_s=10.0)
    for t in range(0, 40, 2):
        assert gate.outcome(False, float(t)) == "late"
        assert gate.outcome(True, t + 1.0) == "ok"
    assert gate.missed == 20 and gate.timeout(100.0) == 5.0
