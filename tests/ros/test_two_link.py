"""Issue 16 end to end: ``make demo SCENARIO=two-link``, the coupled two-link arm learnt at once.

The demo runs its three processes (recorder, the arm's plant, the ILC on the arm's model) and
turns the bag into a report. Its trials must show what the issue asks: the kept-sample RMS
error cut at least 1,000-fold in 12 trials, no joint's applied torque past its own limit, no
clamped sample after trial 2; the report holds every joint (figures per joint, per-joint lists
next to today's keys in summary.json).
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

import ros_helpers

REPO = ros_helpers.REPO
TRIALS = 12
LIMITS = {"shoulder": 140.0, "elbow": 40.0}


@pytest.fixture(scope="module")
def two_link(tmp_path_factory):
    out = tmp_path_factory.mktemp("two_link")
    proc = subprocess.run([sys.executable, str(REPO / "tools" / "demo.py"), "--scenario", "two-link",
                           "--out", str(out)], capture_output=True, text=True, timeout=600, env=ros_helpers.ros_env(),
                          cwd=REPO)
    logs = out / "two-link" / "logs"
    if proc.returncode != 0:
        tail = [ln for f in sorted(logs.glob("*.log")) for ln in f.read_text(errors="replace").splitlines()
                if "WARN" in ln or "ERROR" in ln][:20] if logs.is_dir() else []
        pytest.fail(f"demo two-link exited {proc.returncode}:\n{proc.stdout[-3000:]}\n" + "\n".join(tail)
                    + proc.stderr[-2000:])
    return {"stdout": proc.stdout, "report": out / "two-link" / "report", "logs": logs,
            "summary": json.loads((out / "two-link" / "report" / "summary.json").read_text())}


def test_two_link_demo_learns_every_joint_within_its_limits(two_link):
    rows = two_link["summary"]
    assert len(rows) == TRIALS, rows
    assert f"bag: {TRIALS * 101} joint states" in two_link["stdout"], two_link["stdout"][-2000:]
    rms = [r["rms_error"] for r in rows]
    assert rms[-1] <= 1e-3 * rms[0], rms
    for r in rows:
        assert r["joints"] == list(LIMITS)
        for name, peak in zip(r["joints"], r["max_abs_torque_per_joint"], strict=True):
            assert peak <= LIMITS[name], (r["trial"], name, peak)
        assert r["max_abs_torque"] == max(r["max_abs_torque_per_joint"])
        assert r["saturated_samples"] == sum(r["saturated_samples_per_joint"])
        if r["trial"] > 2:
            assert r["saturated_samples_per_joint"] == [0, 0], r
    # the desired move rides the limits: the learnt torque reaches within 0.01 % of both
    last = rows[-1]
    for name, peak in zip(last["joints"], last["max_abs_torque_per_joint"], strict=True):
        assert peak >= LIMITS[name] * (1 - 1e-4), (name, peak)
    # each joint learns: its own kept-sample error falls too
    for j in range(2):
        assert rows[-1]["rms_error_per_joint"][j] <= 1e-3 * rows[0]["rms_error_per_joint"][j], rows
    assert "ILC: learning stopped: trial limit reached (12 trials)" in two_link["stdout"]


def test_two_link_report_and_logs(two_link):
    for name in ("overview.png", "trajectories.png", "torque.png", "error.png"):
        assert (two_link["report"] / name).stat().st_size > 20_000, name
    keys = {"trial", "rms_error", "rms_error_all", "max_abs_torque", "max_abs_torque_demand", "saturated_samples",
            "qp_status", "qp_solve_ms", "qp_iterations", "source", "rms_error_per_joint", "rms_error_all_per_joint",
            "max_abs_torque_per_joint", "max_abs_torque_demand_per_joint", "saturated_samples_per_joint", "joints"}
    assert keys <= set(two_link["summary"][0])
    ilc = (two_link["logs"] / "ilc_node.log").read_text()
    assert "2 joints (shoulder, elbow), model linearised every trial" in ilc
    assert "Traceback" not in ilc and "ERROR" not in ilc
    assert "shoulder: rms kept" in two_link["stdout"] and "elbow: rms kept" in two_link["stdout"]


def test_two_link_sparse_formulation_gives_the_condensed_trials(two_link, tmp_path):
    """formulation sparse over ROS: the banded LTV model with the n*p stage-KKT law (its interior
    point and exact active set) runs the trials the condensed demo ran, to relative rounding of the
    badly conditioned QP (s = 1e-6; in-process the references agree to 7e-10)."""
    n = 4
    proc = subprocess.run([sys.executable, str(REPO / "tools" / "demo.py"), "--scenario", "two-link", "--trials",
                           str(n), "--ilc-arg", "formulation:=sparse", "--out", str(tmp_path)], capture_output=True,
                          text=True, timeout=600, env=ros_helpers.ros_env(), cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    rows = json.loads((tmp_path / "two-link" / "report" / "summary.json").read_text())
    assert len(rows) == n, rows
    for got, want in zip(rows, two_link["summary"][:n], strict=True):
        assert got["rms_error"] == pytest.approx(want["rms_error"], rel=1e-6), (got["trial"], got, want)
        assert got["max_abs_torque_per_joint"] == pytest.approx(want["max_abs_torque_per_joint"], rel=1e-8)
    assert rows[-1]["rms_error"] <= 1e-4 * rows[0]["rms_error"]
    ilc = (tmp_path / "two-link" / "logs" / "ilc_node.log").read_text()
    assert "model linearised every trial, formulation sparse" in ilc and "Traceback" not in ilc and "ERROR" not in ilc


def test_two_link_identified_on_an_off_nominal_arm_and_ilc_identify_on_its_bag(tmp_path):
    """model_source identified on a plant off the model file by tens of percent (masses -20 %, upper arm
    -10 %, centres of mass -15 %, inertias, friction +30 %): one probe, then learning on the identified arm
    meets the demo's targets; ``ilc_identify --prior two_link.yaml`` on the bag writes the arm's parameter
    file, whose base parameters are the plant's (only they are identifiable from joint data)."""
    import numpy as np
    import yaml

    from ilc_qp_ros.arm_identification import base_parameters
    from sim_plant.arm import load_params

    nominal = REPO / "sim_plant" / "config" / "two_link.yaml"
    doc = yaml.safe_load(nominal.read_text())
    values = doc["/**/sim_plant"]["ros__parameters"]
    values.update(mass=[16.0, 8.0], length=[0.9, 0.8], com=[0.42, 0.34], inertia=[1.296, 0.34133333333333335],
                  b=[1.3, 0.65])
    plant_file = tmp_path / "off_nominal.yaml"
    plant_file.write_text(yaml.safe_dump(doc))
    env = ros_helpers.ros_env()
    proc = subprocess.run([sys.executable, str(REPO / "tools" / "demo.py"), "--scenario", "two-link",
                           "--plant-params", str(plant_file), "--ilc-arg", "model_source:=identified",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=600, env=env, cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    rows = json.loads((tmp_path / "two-link" / "report" / "summary.json").read_text())
    assert len(rows) == TRIALS, rows
    assert [r["phase"] for r in rows] == ["identification"] + ["learning"] * (TRIALS - 1), rows
    rms = [r["rms_error"] for r in rows]
    assert rms[-1] <= 1e-3 * rms[0] and rms[-1] <= 1e-3 * rms[1], rms
    for r in rows:
        for name, peak in zip(r["joints"], r["max_abs_torque_per_joint"], strict=True):
            assert peak <= LIMITS[name], (r["trial"], name, peak)
        if r["trial"] > 2:
            assert r["saturated_samples_per_joint"] == [0, 0], r
    ilc = (tmp_path / "two-link" / "logs" / "ilc_node.log").read_text()
    assert "model identified from a probing trial" in ilc and "(probe): identified from the probe" in ilc, ilc[-3000:]
    assert "Traceback" not in ilc and "ERROR" not in ilc

    out = tmp_path / "identified_arm.yaml"
    cli = subprocess.run([sys.executable, "-m", "ilc_qp_ros.identify", str(tmp_path / "two-link" / "two-link.mcap"),
                          "--output", str(out), "--prior", str(nominal)], capture_output=True, text=True, timeout=300,
                         env=env, cwd=REPO)
    assert cli.returncode == 0, cli.stdout + cli.stderr
    assert "arm of 2 links from 2 trial(s)" in cli.stdout, cli.stdout
    truth, got = base_parameters(load_params(plant_file)), base_parameters(load_params(out))
    assert np.max(np.abs(got - truth) / np.abs(truth)) <= 1e-8, (got, truth)
