"""ilc_report on a synthetic bag written with the project's writer (no ROS graph needed).

The bag holds what a run records: the desired trajectory, one reference, P + 1 joint
states, one trial record and one diagnostics message per trial; the last trial has no
diagnostics (as when the ILC stops), one trial is repeated by the plant and one message
breaks the contract. The summary is checked against values computed here from the
same arrays, the figures for content (the lines drawn) and as files (size, pixels).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import ilc_qp_ros_msgs_py as c
from ilc_qp_ros.bag import BagError, BagWriter
from ilc_qp_ros.report import draw_torque, draw_trajectories, main, read_bag, summarize

P = 30          # reference samples per trial
T = 0.01        # s
LIMIT = 10.0    # N m
TRIALS = 5


def _trial_arrays(j: int, ystar: np.ndarray):
    """Output converging to y*, torque that saturates at +/-LIMIT in early trials."""
    k = np.arange(P + 1)
    y = np.concatenate(([0.0], ystar)) * (1 - 0.5 ** (j + 1))
    demanded = 14.0 * np.sin(2 * np.pi * k / P) * (0.6 + 0.4 * 0.5**j)
    applied = np.clip(demanded, -LIMIT, LIMIT)
    saturated = np.abs(demanded) > LIMIT
    return y, np.gradient(y, T), applied, demanded, saturated


def write_bag(folder: Path, *, diagnostics_limits: bool = True, cut: bool = False) -> dict:
    """Write the synthetic run; return what the summary must say, trial by trial."""
    ystar = np.sin(np.linspace(0.1, 1.5, P))
    rng = np.random.default_rng(3)
    expect = {}
    t = 1_700_000_000 * 10**9
    path = folder / f"{folder.name}.mcap"
    bag = BagWriter(path, write_metadata_yaml=not cut)
    bag.write_message(c.qualified(c.DESIRED_TOPIC), c.encode_desired(ystar, first_sample=1), t)
    for j in range(TRIALS):
        r = ystar + 0.1 * rng.normal(size=P)
        bag.write_message(c.qualified(c.REFERENCE_TOPIC), c.encode_reference(j, r), t + 1)
        y, v, applied, demanded, sat = _trial_arrays(j, ystar)
        stamp0 = j * 2 * 10**9
        for k in range(P + 1):
            bag.write_message(c.qualified(c.JOINT_STATES_TOPIC), c.encode_joint_state(
                stamp0 + k * int(T * 1e9), ["joint1"], [y[k]], [v[k]], [applied[k]]), t + 2 + k)
        repeats = 2 if j == 1 else 1  # the plant repeats trial 1; the second record counts
        for rep in range(repeats):
            yy = y + (0.0 if rep == repeats - 1 else 0.3)
            bag.write_message(c.qualified(c.TRIAL_RECORD_TOPIC), c.encode_trial_record(
                c.TrialRecord(j, j + rep, yy, v, applied, demanded, sat.astype(float))), t + 100 + rep)
        e = ystar - y[1:]
        kept = e[1::2]
        row = {
            "trial": j,
            "rms_error": float(np.sqrt(np.mean(kept**2))),
            "rms_error_all": float(np.sqrt(np.mean(e**2))),
            "max_abs_torque": float(np.max(np.abs(applied))),
            "max_abs_torque_demand": float(np.max(np.abs(demanded))),
            "saturated_samples": int(sat.sum()),
            "qp_status": "solved" if j % 2 == 0 else "solved_inaccurate",
            "qp_solve_ms": 0.5 + j,
            "qp_iterations": 10 + j,
            "reference": r,
        }
        if j < TRIALS - 1:  # the ILC reports every trial but the last
            extra = {"torque_lower": str(-LIMIT), "torque_upper": str(LIMIT)} if diagnostics_limits else {}
            diag = c.TrialDiagnostics(j, row["rms_error"], row["rms_error_all"], row["max_abs_torque"],
                                      row["max_abs_torque_demand"], row["saturated_samples"], row["qp_status"],
                                      row["qp_iterations"], row["qp_solve_ms"], extra=extra)
            bag.write_message(c.DIAGNOSTICS_TOPIC, c.encode_diagnostics(diag, t + 200), t + 200)
        else:
            row.update(rms_error=None, qp_status=None, qp_solve_ms=None, qp_iterations=None)
        expect[j] = row
        t += 10**9
        bag.flush()
    # one message that breaks the contract (a reference without its layout): skipped, reported
    from std_msgs.msg import Float64MultiArray

    bag.write_message(c.qualified(c.TRIAL_RECORD_TOPIC), Float64MultiArray(data=[1.0, 2.0]), t)
    bag.flush()
    bag.write_message(c.qualified(c.REFERENCE_TOPIC), c.encode_reference(TRIALS, ystar), t + 1)
    bag.flush()
    flushed = path.stat().st_size
    bag.close()
    if cut:  # what SIGKILL leaves: no summary, and here the last chunk half written
        with open(path, "r+b") as f:
            f.truncate(flushed - 20)
    return expect


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    folder = tmp_path_factory.mktemp("synthetic") / "run"
    return folder, write_bag(folder)


def test_summary_json_holds_each_trial_from_diagnostics_and_records(bag, tmp_path, capsys):
    folder, expect = bag
    out = tmp_path / "report"
    assert main([str(folder), "--out", str(out)]) == 0
    printed = capsys.readouterr()
    assert "trial" in printed.out and "skipped" in printed.err  # the table; the bad message named
    summary = json.loads((out / "summary.json").read_text())
    assert [row["trial"] for row in summary] == list(range(TRIALS))
    keys = ("rms_error", "rms_error_all", "max_abs_torque", "max_abs_torque_demand", "saturated_samples",
            "qp_status", "qp_solve_ms", "qp_iterations")
    for row in summary:
        want = expect[row["trial"]]
        for key in keys:
            if isinstance(want[key], float):
                assert row[key] == pytest.approx(want[key], rel=1e-12, abs=1e-15), (row["trial"], key)
            else:
                assert row[key] == want[key], (row["trial"], key)
    last = summary[-1]  # no diagnostics: the error over all samples computed from the record
    assert last["source"]["rms_error_all"] == "trial record and desired" and last["rms_error"] is None
    assert summary[0]["source"]["rms_error"] == "diagnostics"


def test_contents_read_from_the_bag(bag):
    folder, expect = bag
    contents = read_bag(folder)
    assert contents.complete and contents.sample_time_s == pytest.approx(T)
    assert contents.torque_limits == (-LIMIT, LIMIT) and contents.limits_source == "diagnostics"
    assert [t.records for t in contents.trials] == [1, 2, 1, 1, 1]
    y1 = _trial_arrays(1, contents.desired[:, 0])[0]
    np.testing.assert_array_equal(contents.trials[1].position[:, 0], y1)  # the repeat's last record
    for t in contents.trials:
        np.testing.assert_array_equal(t.reference[:, 0], expect[t.index]["reference"])
    assert any("trial record" in w for w in contents.warnings)


def test_figures_exist_and_show_what_they_should(bag, tmp_path):
    from matplotlib.figure import Figure
    from matplotlib.image import imread

    folder, _ = bag
    out = tmp_path / "figs"
    assert main([str(folder / "run.mcap"), "--out", str(out), "--quiet"]) == 0
    for name, min_w in (("trajectories", 700), ("torque", 700), ("error", 600), ("overview", 1800)):
        png = out / f"{name}.png"
        assert png.stat().st_size > 20_000, name
        img = imread(png)
        assert img.shape[0] >= 450 and img.shape[1] >= min_w, (name, img.shape)
        rgb = img[..., :3].reshape(-1, 3)
        assert (rgb.std(axis=0) > 0.05).all(), f"{name} is nearly blank"
        packed = (rgb * 255).astype(np.int32) @ np.array([1 << 16, 1 << 8, 1], dtype=np.int32)
        assert np.unique(packed).size > 50, f"{name} has too few colours"
    contents = read_bag(folder)
    ax = Figure().add_subplot()
    draw_torque(ax, contents)
    flat = [tuple(set(np.asarray(line.get_ydata(), float))) for line in ax.lines]
    assert (-LIMIT,) in flat and (LIMIT,) in flat, "the torque limits are drawn as horizontal lines"
    assert sum(len(line.get_xdata()) == P + 1 for line in ax.lines) == 2 * TRIALS  # applied + demanded
    dashed = [line for line in ax.lines if line.get_linestyle() == "--" and len(line.get_xdata()) == P + 1]
    assert len(dashed) == TRIALS
    ax = Figure().add_subplot()
    draw_trajectories(ax, contents)
    assert len(ax.lines) == 1 + 2 * TRIALS  # desired, and per trial a command and an output
    assert ax.get_xlabel() == "time t (s)" and ax.get_ylabel() == "joint angle (rad)"
    desired = ax.lines[-1]  # y*(1..P) at t = kT
    np.testing.assert_allclose(desired.get_xdata(), np.arange(1, P + 1) * T)
    np.testing.assert_array_equal(desired.get_ydata(), contents.desired[:, 0])
    command = ax.lines[0]  # r(0..P-1) of trial 0 from t = 0
    np.testing.assert_allclose(command.get_xdata(), np.arange(P) * T)
    np.testing.assert_array_equal(command.get_ydata(), contents.trials[0].reference[:, 0])


def test_limits_inferred_from_saturated_samples_or_given(tmp_path):
    folder = tmp_path / "nolimits"
    write_bag(folder, diagnostics_limits=False)
    contents = read_bag(folder)
    assert contents.torque_limits == (-LIMIT, LIMIT) and contents.limits_source == "saturated samples"
    from matplotlib.figure import Figure

    contents.torque_limits = None  # a constrained run never clamps: nothing to infer from
    ax = Figure().add_subplot()
    draw_torque(ax, contents)
    assert any("not in the bag" in t.get_text() for t in ax.texts)
    given = read_bag(folder, torque_limits=(-12.0, 11.0), sample_time_s=0.02)
    assert given.torque_limits == (-12.0, 11.0) and given.sample_time_s == 0.02
    with pytest.raises(BagError, match="lower < upper"):
        read_bag(folder, torque_limits=(3.0, -3.0))


def test_a_bag_cut_short_is_reported_up_to_its_last_complete_chunk(tmp_path, capsys):
    folder = tmp_path / "cut"
    write_bag(folder, cut=True)
    contents = read_bag(folder)
    assert not contents.complete and len(contents.trials) == TRIALS
    assert main([str(folder), "--out", str(tmp_path / "r")]) == 0
    assert "cut short" in capsys.readouterr().err
    assert len(json.loads((tmp_path / "r" / "summary.json").read_text())) == TRIALS


def test_clear_errors(tmp_path, capsys):
    assert main([str(tmp_path / "missing"), "--out", str(tmp_path / "o")]) == 1
    assert "does not exist" in capsys.readouterr().err
    empty = tmp_path / "empty" / "empty.mcap"
    with BagWriter(empty) as b:
        b.write_message(c.qualified(c.DESIRED_TOPIC), c.encode_desired(np.zeros(3)), 1)
    assert main([str(empty), "--out", str(tmp_path / "o")]) == 1
    assert "no valid per-trial record" in capsys.readouterr().err
    (tmp_path / "two").mkdir()
    for n in ("a", "b"):
        (tmp_path / "two" / f"{n}.mcap").write_bytes(b"")
    with pytest.raises(BagError, match="2 .mcap files"):
        read_bag(tmp_path / "two")
    with pytest.raises(SystemExit):
        main([str(empty), "--out", str(tmp_path / "o"), "--sample-time", "-1"])


def test_summarize_without_desired_leaves_errors_unknown(bag):
    folder, _ = bag
    contents = read_bag(folder)
    contents.desired = None
    last = summarize(contents)[-1]
    assert last["rms_error_all"] is None and last["source"]["rms_error_all"] is None


def test_other_statuses_on_diagnostics_are_not_warnings():
    """/diagnostics is a shared topic: input refusals and other nodes' statuses are skipped quietly."""
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    from ilc_qp_ros.report import _learning_diagnostics
    from ilc_qp_ros_msgs_py import TrialDiagnostics, encode_diagnostics

    other = DiagnosticArray(status=[DiagnosticStatus(name="ilc_qp_ros: input", message="refused")])
    assert _learning_diagnostics(other) is None
    learning = encode_diagnostics(TrialDiagnostics(3, 0.1, 0.2, 1.0, 2.0, 0, "ok", 1, 0.5), 0)
    learning.status.insert(0, other.status[0])
    assert _learning_diagnostics(learning).trial == 3
