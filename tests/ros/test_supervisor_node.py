"""The ILC node reports a stall on /diagnostics (the supervisor's rules: tests/core/test_supervisor.py)."""

from __future__ import annotations

from ilc_qp_ros.supervisor import DEFAULT_STALL_TRIALS


def test_the_node_reports_a_stall_once_as_warn_with_its_cause_and_learning_goes_on(loop_factory):
    from ilc_qp_ros.node import STALL_STATUS_NAME

    trials = DEFAULT_STALL_TRIALS + 6
    loop = loop_factory(ilc={"trajectory.peak_torque": 140.0, "max_trials": trials, "start_delay": 0.5})
    ilc, obs = loop.ilc, loop.obs
    loop.spin(lambda: ilc.supervisor.stopped != "", f"{trials} trials", 60.0)
    assert ilc.supervisor.stopped.startswith("trial limit"), ilc.supervisor.stopped
    loop.spin(lambda: len(obs.learning) >= trials, "every trial's diagnostics")
    loop.spin(lambda: obs.log_lines("ilc", "stalled:"), "the stall logged")
    stalls = [(v, msg, level) for name, v, msg, level in obs.inputs_with_level if name == STALL_STATUS_NAME]
    assert len(stalls) == 1, stalls
    values, message, level = stalls[0]
    assert level == 1 and values["cause"] == "torque_limit" and float(values["limit_share"]) > 0.9, values
    assert int(values["trial"]) == DEFAULT_STALL_TRIALS + 1 and "likely cause" in message
    (line,) = obs.log_lines("ilc", "stalled:")
    assert line.startswith(f"trial {DEFAULT_STALL_TRIALS + 1}: stalled") and "out of the model's reach" in line
    # learning went on after it: every trial updated, none stopped early
    assert len(ilc.supervisor.history) == trials
    assert [d.extra.get("learning") for d in obs.learning[:trials - 1]] == ["on"] * (trials - 1)
