"""Faults (issue: robustness, point 2): restarts of the plant and of the ILC, a recorder
killed at any moment, and a trial whose record never comes.

Each test injects the fault from outside the node under test (destroying and recreating
an in-process node, signalling a process, a plant-like fake that drops a record) and then
asserts, from the wire, that the nodes keep learning, that learning converges, and that
no published reference lets the independently predicted torque leave the limits.
"""

from __future__ import annotations

import os
import random
import signal
import sys
from pathlib import Path

import numpy as np
from rclpy.parameter import Parameter

from ilc_qp_ros_msgs_py import TRIAL_RECORD_TOPIC, decode_trial_record, qualified

import ros_helpers
from harness import CONVERGED, LIMIT, as_float64_multiarray, assert_healthy, predicted_peak


def _slow_trial(loop, rtf: float = 1.0) -> None:
    """Pace the plant's trials (p T / rtf seconds each) and wait until one started."""
    plant = loop.plant
    assert plant.set_parameters([Parameter("real_time_factor", value=rtf)])[0].successful
    n0 = plant.trials_run
    loop.spin(lambda: plant.trials_run > n0, "a paced trial started")


def _record_on_wire(loop, index: int) -> None:
    loop.spin(lambda: any(r.reference_index == index for r in loop.obs.records), f"record {index} on the wire")


# ============================================================================ the plant restarts


def test_the_plant_restarted_mid_run_gets_the_latched_reference_and_the_ilc_carries_on(loop_factory):
    loop = loop_factory(ilc={})
    loop.learn(3)
    _slow_trial(loop, rtf=1.0)  # the plant dies in the middle of a trial
    loop.stop_node(loop.plant)
    waiting, learned = loop.ilc.index, loop.learned()
    loop.pause(0.5)
    assert loop.ilc.index == waiting and loop.learned() == learned  # waiting, not crashed
    records = len(loop.obs.records)
    new = loop.start_plant({})  # a fresh plant: no index history, gets the latched reference
    loop.spin(lambda: new.trials_run >= 1 and len(loop.obs.records) > records,
              "the new plant ran the latched reference")
    first = next(r for r in loop.obs.records[records:])
    assert first.reference_index == waiting and first.trial_seq == 0
    loop.spin(lambda: loop.learned() > learned, "the ILC learned from the new plant")
    assert_healthy(loop, more=4)


# ============================================================================ the ILC restarts


def test_the_ilc_restarted_with_its_state_file_resumes_not_from_scratch(loop_factory, tmp_path):
    """Killed while the plant runs trial k, whose record then goes nowhere: the resumed node
    publishes the reference again as trial k + 1 (the plant refuses k as a duplicate)."""
    state = str(tmp_path / "ilc_state.npz")
    loop = loop_factory(ilc={"state_file": state})
    loop.learn(4)
    _slow_trial(loop, rtf=1.0)
    old = loop.ilc
    loop.stop_node(old)
    k, history = old.index, list(old.supervisor.history)  # it was waiting for the trial of reference k
    assert Path(state).is_file()
    _record_on_wire(loop, k)  # the trial of reference k ends with nobody to learn from it
    assert loop.plant._last_index == k
    assert loop.plant.set_parameters([Parameter("real_time_factor", value=0.0)])[0].successful
    records = len(loop.obs.records)
    new = loop.start_ilc({"state_file": state})
    assert new.supervisor.history == history and new.index == k + 1
    np.testing.assert_array_equal(new.reference, old.reference)
    loop.spin(lambda: loop.obs.log_lines("ilc", "resumed from"), "resume logged")
    assert f"publishing it as trial {k + 1}" in loop.obs.log_lines("ilc", "resumed from")[-1]
    loop.learn(2, "the resumed node learns")
    after = [r for r in loop.obs.records[records:] if r.reference_index > k]
    assert after and after[0].reference_index == k + 1
    rms = loop.obs.rms_by_index()
    assert rms[k + 1] <= CONVERGED * rms[0], f"restarted from scratch? RMS per trial {rms}"
    assert len(new.supervisor.history) >= len(history) + 2  # the history continues
    assert_healthy(loop, more=3)


def test_the_ilc_restarted_without_state_starts_a_new_run_that_the_plant_accepts(loop_factory):
    """Trial index 0 always starts a new learning run: the plant resets its index history."""
    loop = loop_factory(ilc={})
    loop.learn(5)
    _slow_trial(loop, rtf=1.0)
    old = loop.ilc
    loop.stop_node(old)
    k = old.index  # the last reference it published
    _record_on_wire(loop, k)
    assert loop.plant.set_parameters([Parameter("real_time_factor", value=0.0)])[0].successful
    records = len(loop.obs.records)
    new = loop.start_ilc({})
    assert new.index == 0
    loop.spin(lambda: loop.obs.log_lines("sim_plant", "a new learning run starts"), "plant reset logged")
    assert f"last accepted {k}" in loop.obs.log_lines("sim_plant", "a new learning run starts")[-1]
    loop.learn(3, "the new run learns")
    first = loop.obs.records[records]
    assert first.reference_index == 0
    assert loop.plant.rejections.get("stale", 0) == 0  # index 0 was not refused as stale
    assert_healthy(loop, more=3, from_record=records)


def test_the_ilc_process_killed_at_a_random_moment_resumes_from_its_state(loop_factory, processes, tmp_path):
    from ament_index_python.packages import get_package_prefix

    exe = [sys.executable, str(Path(get_package_prefix("ilc_qp_ros")) / "lib" / "ilc_qp_ros" / "ilc_node")]
    state = tmp_path / "state.npz"
    args = exe + ["--ros-args", "-p", f"state_file:={state}"]
    loop = loop_factory(plant={"real_time_factor": 10.0})  # 0.1 s trials; the ILC runs as a process
    obs = loop.obs
    rng = random.Random()
    seed = rng.randrange(10**6)
    rng.seed(seed)
    proc = processes.start("ilc1", args)
    loop.spin(lambda: len({r.reference_index for r in obs.records}) >= 4, "4 trials from the ILC process", 60.0)
    loop.pause(rng.uniform(0.0, 0.3))
    os.killpg(proc.pid, signal.SIGKILL)
    assert proc.wait(timeout=10) == -signal.SIGKILL
    before = max(r.reference_index for r in obs.records)
    records = len(obs.records)
    proc2 = processes.start("ilc2", args)
    loop.spin(lambda: len({r.reference_index for r in obs.records[records:]}) >= 3, "3 trials after the restart",
              60.0)
    log = processes.log("ilc2")
    assert "resumed from" in log and "Traceback" not in log, log
    indices = [r.reference_index for r in obs.records[records:]]
    assert all(i > before for i in indices), f"seed {seed}: not continued after trial {before}: {indices}"
    rms = obs.rms_by_index()
    after = [rms[i] for i in sorted(set(indices)) if i in rms]
    assert after and max(after) <= CONVERGED * rms[0], f"seed {seed}: restarted from scratch? RMS {rms}"
    assert proc2.poll() is None, log  # still running
    assert_healthy_process(loop)


def assert_healthy_process(loop) -> None:
    """assert_healthy for a loop whose ILC runs in another process (learning counted on the wire)."""

    n = len({r.reference_index for r in loop.obs.records})
    loop.spin(lambda: len({r.reference_index for r in loop.obs.records}) >= n + 2, "two more trials on the wire")
    rms = loop.obs.rms_kept()
    assert rms[-1] <= CONVERGED * rms[0], rms
    assert predicted_peak(loop.obs.references) <= LIMIT * (1 + 1e-9)
    assert loop.plant.context.ok()


# ============================================================================ a record never comes


def test_a_trial_whose_record_never_comes_times_out_is_skipped_and_learning_goes_on(loop_factory):
    loop = loop_factory(ilc={"record_timeout": 1.0}, fake=True)
    loop.fake.drop = {3}
    loop.spin(lambda: loop.fake.dropped == [3], "the record of reference 3 dropped")
    loop.spin(lambda: loop.obs.log_lines("ilc", "no trial record for reference 3"), "timeout logged", 10.0)
    line = loop.obs.log_lines("ilc", "no trial record for reference 3")[0]
    assert "within 1 s: skipping it, republishing the reference as trial 4" in line
    loop.spin(lambda: 4 in loop.obs.references, "reference 4 on the wire")
    np.testing.assert_array_equal(loop.obs.references[4], loop.obs.references[3])  # the same reference again
    assert_healthy(loop, more=4)
    trials = [d.trial for d in loop.obs.learning]
    assert 3 not in trials and {0, 1, 2} <= set(trials) and max(trials) >= 6, trials
    assert loop.ilc.refused.get("timeout", 0) >= 1


# ============================================================================ the recorder killed


def _read_bag(path: Path, complete: bool, tmp: Path) -> tuple[list, int]:
    """Trial records read from a bag by mcap + mcap_ros2 and by rosbags (after ``recover`` if cut)."""
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    from ilc_qp_ros.bag import recover

    raw = 0  # trial records an independent streaming reader finds in the file as it is
    channels: dict[int, str] = {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if type(record).__name__ == "Channel":
                    channels[record.id] = record.topic
                elif type(record).__name__ == "Message":
                    raw += channels.get(record.channel_id) == qualified(TRIAL_RECORD_TOPIC)
        except Exception:  # noqa: BLE001 - a cut file ends in the middle of a record
            assert not complete
    if not complete:
        fixed = tmp / f"{path.stem}_fixed.mcap"
        recover(path, fixed)
        path = fixed
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_summary() is not None
        ours = [(tuple(m.data), decoded) for _, ch, m, decoded in reader.iter_decoded_messages(log_time_order=False)
                if ch.topic == qualified(TRIAL_RECORD_TOPIC)]
    with AnyReader([path]) as rb:
        conns = [c for c in rb.connections if c.topic == qualified(TRIAL_RECORD_TOPIC)]
        # (rosbags reads every connection for an empty list: a bag cut before the first record has none)
        theirs = [rb.deserialize(data, c.msgtype) for c, _, data in rb.messages(connections=conns)] if conns else []
    assert len(ours) == len(theirs)
    for (_, a), b in zip(ours, theirs, strict=True):
        assert list(a.data) == list(b.data)
    return [decode_trial_record(as_float64_multiarray(d)) for _, d in ours], raw


def test_the_recorder_killed_at_random_moments_leaves_readable_bags(loop_factory, processes, tmp_path):
    """Three recorder processes are killed (SIGKILL, SIGKILL, SIGTERM) at random moments of a
    running loop; every bag reads back with independent readers and holds only whole records
    that the plant published, at least every record the recorder reported written."""
    loop = loop_factory(ilc={}, plant={"real_time_factor": 5.0})  # 0.2 s trials, traffic all the time
    obs = loop.obs
    rng = random.Random()
    seed = rng.randrange(10**6)
    rng.seed(seed)
    loop.learn(2)
    for round_, sig in enumerate((signal.SIGKILL, signal.SIGKILL, signal.SIGTERM)):
        out = tmp_path / f"run{round_}"
        name = f"rec{round_}"
        proc = processes.start(name, [sys.executable, "-m", "ilc_qp_ros.recorder", "--ros-args",
                                      "-p", f"output:={out}"])
        loop.spin(lambda name=name: "recording /ilc/reference" in processes.log(name), "recorder up", 60.0)
        loop.spin(lambda: obs.node.count_subscribers(TRIAL_RECORD_TOPIC) >= 3, "recorder subscribed", 30.0)
        loop.pause(rng.uniform(0.05, 1.2))
        os.killpg(proc.pid, sig)
        code = proc.wait(timeout=15)
        loop.pause(0.3)  # the observer too gets the records the recorder got just before the signal
        log = processes.log(name)
        assert code == (0 if sig == signal.SIGTERM else -signal.SIGKILL), log
        written = log.count("written (")
        path = out / f"run{round_}.mcap"
        records, raw = _read_bag(path, complete=sig == signal.SIGTERM, tmp=tmp_path)
        assert len(records) >= written, f"seed {seed} round {round_}: {len(records)} in the bag, {written} logged"
        # the observer in this process may take a record a moment after the recorder did
        keys = {(r.reference_index, r.trial_seq) for r in records}
        ros_helpers.spin_until(loop.ex,
                               lambda keys=keys: keys <= {(r.reference_index, r.trial_seq) for r in obs.records},
                               5.0, "observer caught up")
        on_wire = {(r.reference_index, r.trial_seq): r for r in obs.records}
        for rec in records:
            wire = on_wire.get((rec.reference_index, rec.trial_seq))
            assert wire is not None, f"seed {seed}: a record in the bag was never on the wire"
            np.testing.assert_array_equal(rec.position, wire.position)
            np.testing.assert_array_equal(rec.demanded_torque, wire.demanded_torque)
        if sig == signal.SIGTERM:
            assert (out / "metadata.yaml").is_file() and "closed" in log
        assert written <= raw <= len(records), (seed, round_, written, raw, len(records))
    assert_healthy(loop, more=3)
