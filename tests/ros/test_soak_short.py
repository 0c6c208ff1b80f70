"""A short soak inside the suite: ``tools/soak.py`` for 200 trials, plant at full speed (its joint states
paced to 1,000/s), recorder attached.

No timing is asserted (``make soak`` runs 10,000 trials and reports time and memory). What
must hold whatever the machine's load: no stall, every process stops cleanly, exactly one
reference, one record and one learning status per trial on the wire, no input refused,
every trial's record and p + 1 joint states in the recorder's bag, no reference whose
independently predicted torque leaves the limits, and learning down to the noise floor.
"""

from __future__ import annotations

import json
import subprocess
import sys

import ros_helpers

TRIALS = 200
LIMIT = 115.0
#: The plant's joint_states_rate here, 1/s: every joint state must reach the bag, which the plant
#: promises to a recorder that takes that many a second. At the default 2,000/s the recorder lost
#: 8-13 % of them in 2 of 3 runs at load 8 on 2 cores (its 5,000-sample history overflowed; the plant
#: missed at most one acknowledgement a run); at 1,000/s it lost none in 2 runs at load 9.
JOINT_STATES_RATE = 1000.0


def test_two_hundred_trials_at_full_speed_with_a_recorder(tmp_path):
    out = tmp_path / "soak.json"
    proc = subprocess.run([sys.executable, str(ros_helpers.REPO / "tools" / "soak.py"), "--trials", str(TRIALS),
                           "--every", "50", "--joint-states-rate", str(JOINT_STATES_RATE), "--out", str(out),
                           "--work", str(tmp_path / "work")],
                          capture_output=True, text=True, timeout=600, env=ros_helpers.ros_env(), cwd=ros_helpers.REPO)
    res = json.loads(out.read_text())
    assert not res["stalled"], res["stalled"]
    assert res["learned"] == TRIALS and res["exit_codes"] == {"recorder": 0, "plant": 0, "ilc": 0}, res["exit_codes"]
    # one of each per trial (the first reference is trial 0's): nothing lost, repeated or refused
    counts = dict(res["counts"])
    # the noise floor is reached: stalls are reported there (tests/core/test_supervisor.py)
    counts.pop("stall_statuses")
    assert counts == {"references": TRIALS, "records": TRIALS, "diagnostics": TRIALS, "input_statuses": 0}
    assert res["bag_counts"]["/sim_plant/trial"] == TRIALS
    assert res["bag_counts"]["/joint_states"] == TRIALS * 101
    assert res["timeouts"] == 0
    first, last = res["rms_first_last"]
    assert last <= 1e-3 * first, res["rms_first_last"]
    assert res["max_predicted_torque"] <= LIMIT * (1 + 1e-9) and res["max_applied_torque"] <= LIMIT * (1 + 1e-9)
    # the soak's own verdict: findings on growth are not asserted here (200 trials is too short)
    assert proc.returncode in (0, 1), proc.stdout[-3000:] + proc.stderr[-3000:]
    assert not [f for f in res["findings"] if "RSS" not in f and "trial time" not in f], res["findings"]
