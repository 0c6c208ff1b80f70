"""``make demo SCENARIO=<name> PLANT_PARAMS=<yaml> ILC_PARAMS=<yaml>``: any pair of parameter files.

A good pair runs through the real nodes with the scenario's outputs (``<out>/<scenario>/``:
the bag and ``report/summary.json``), and both files take effect (the plant's trial length in
the bag, the ILC's weight in its start-up line). A bad file ends the driver before any process
starts, with one line naming the file and the parameter, exit status 2.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

import ros_helpers

REPO = ros_helpers.REPO


def write(path: Path, node: str, params: dict) -> Path:
    path.write_text(yaml.safe_dump({node: {"ros__parameters": params}}))
    return path


def test_make_demo_runs_a_plant_and_ilc_parameter_file_pair(tmp_path):
    plant = write(tmp_path / "plant.yaml", "sim_plant", {"I": 8.0, "Kp": 800.0, "p": 60, "u_max": 90.0, "u_min": -90.0})
    ilc = write(tmp_path / "ilc.yaml", "ilc", {"model_file": str(plant), "law": "quadratic_cost", "s": 3.0e-6,
                                               "trajectory": {"kind": "optimal_rotation"}})
    out = tmp_path / "bags"
    proc = subprocess.run(["make", "demo", "SCENARIO=feasible", f"DEMO_OUT={out}", f"PLANT_PARAMS={plant}",
                           f"ILC_PARAMS={ilc}"], capture_output=True, text=True, timeout=300,
                          env=ros_helpers.ros_env(), cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    assert f"ILC parameters   {ilc}" in proc.stdout and f"plant parameters {plant}" in proc.stdout
    assert "bag: 915 joint states" in proc.stdout, proc.stdout[-2000:]        # 15 trials x (60 + 1)
    summary = json.loads((out / "feasible" / "report" / "summary.json").read_text())
    rows = summary["trials"] if isinstance(summary, dict) else summary
    rms = [r["rms_error"] for r in rows]
    assert len(rows) == 15 and rms[3] <= 1e-3 * rms[0], rms                    # the ILC's model is the plant
    assert max(r["max_abs_torque"] for r in rows) <= 90.0 * (1 + 1e-9)       # the file's limits
    log = (out / "feasible" / "logs" / "ilc_node.log").read_text()
    assert "s = 3e-06" in log and "limits [-90, 90] N m" in log, log[-2000:]
    assert (out / "feasible" / "feasible.mcap").is_file()


BAD = [
    ("ilc", {"ilc": {"ros__parameters": {"s": "1e-6"}}}, "parameter 's'"),             # YAML 1.1 reads a string
    ("ilc", {"ilc": {"ros__parameters": {"sigma": 1.0}}}, "parameter 'sigma'"),         # unknown
    ("ilc", {"ilc": {"ros__parameters": {"initial_command": "nearest"}}}, "parameter 'initial_command'"),
    ("ilc", {"ilc_node": {"ros__parameters": {"s": 1.0e-6}}}, "no 'ros__parameters' for node 'ilc'"),
    ("ilc", {"ilc": {"ros__parameters": {"model_file": "/nonexistent/model.yaml"}}}, "parameter 'model_file'"),
    ("plant", {"sim_plant": {"ros__parameters": {"I": -1.0}}}, "parameter 'I'"),
    ("plant", {"sim_plant": {"ros__parameters": {"p": 100.5}}}, "parameter 'p'"),
]


@pytest.fixture(scope="module")
def demo():
    """tools/demo.py as a module (its check runs in-process: no ROS process is started by it)."""
    sys.path.insert(0, str(REPO / "tools"))
    import demo as module

    return module


@pytest.mark.parametrize("which, doc, expect", BAD, ids=[f"{w}-{e.split()[-1]}" for w, _d, e in BAD])
def test_a_bad_file_is_one_error_naming_the_file_and_the_parameter_before_any_process_starts(tmp_path, capsys, demo,
                                                                                            which, doc, expect):
    bad = tmp_path / f"{which}.yaml"
    bad.write_text(yaml.safe_dump(doc))
    out = tmp_path / "bags"
    assert demo.main(["--scenario", "feasible", "--out", str(out), f"--{which}-params", str(bad)]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1, captured.err
    what = "ILC" if which == "ilc" else "plant"
    assert lines[0].startswith(f"error: {what} parameter file {bad}: ") and expect in lines[0], lines[0]
    assert captured.out == "" and not out.exists()            # nothing started, nothing written


def test_only_a_plant_file_falls_back_to_the_scenarios_ilc_file_and_notes_the_model(tmp_path, capsys, demo):
    plant = write(tmp_path / "plant.yaml", "sim_plant", {"I": 11.0})
    ilc_yaml, plant_yaml, samples = demo.params_files("contraction", str(plant), None)
    assert Path(ilc_yaml) == Path(demo.config("ilc_qp_ros", "contraction.yaml")) and plant_yaml == str(plant)
    assert samples == 101
    assert "note: the ILC's model_file is ''" in capsys.readouterr().out
    ilc_yaml, plant_yaml, _ = demo.params_files("isometry", None, None)    # neither: the scenario's pair
    assert ilc_yaml.endswith("/config/isometry.yaml") and plant_yaml.endswith("/config/default.yaml")
    ilc_yaml, plant_yaml, _ = demo.params_files("identified", None, None)  # a scenario with a plant of its own
    assert ilc_yaml.endswith("/ilc_qp_ros/config/identified.yaml")
    assert plant_yaml.endswith("/sim_plant/config/identified.yaml")
    assert capsys.readouterr().out == ""


def test_a_plant_whose_trial_length_the_ilc_model_does_not_share_is_refused(tmp_path, capsys, demo):
    plant = write(tmp_path / "plant.yaml", "sim_plant", {"p": 80})
    assert demo.main(["--scenario", "feasible", "--out", str(tmp_path / "bags"), "--plant-params", str(plant)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ILC parameter file ") and "parameter 'model_file'" in err and "p = 80" in err, err
    assert len(err.splitlines()) == 1 and not (tmp_path / "bags").exists()


def test_a_missing_or_broken_file_names_the_file(tmp_path, capsys, demo):
    broken = tmp_path / "broken.yaml"
    broken.write_text("ilc: {ros__parameters: {s: [1.0e-6\n")
    for arg, path, expect in (("--ilc-params", tmp_path / "none.yaml", "no such file"),
                              ("--ilc-params", broken, "not valid YAML"),
                              ("--plant-params", tmp_path / "none.yaml", "no such file")):
        assert demo.main(["--out", str(tmp_path / "bags"), arg, str(path)]) == 2
        err = capsys.readouterr().err
        assert str(path) in err and expect in err and len(err.strip().splitlines()) == 1, err


def test_make_demo_with_a_bad_file_fails_with_the_drivers_message(tmp_path):
    bad = write(tmp_path / "ilc.yaml", "ilc", {"deletion": "odd"})
    proc = subprocess.run(["make", "demo", f"DEMO_OUT={tmp_path / 'bags'}", f"ILC_PARAMS={bad}"], capture_output=True,
                          text=True, timeout=120, env=ros_helpers.ros_env(), cwd=REPO)
    assert proc.returncode != 0
    assert f"error: ILC parameter file {bad}: parameter 'deletion'" in proc.stderr, proc.stderr
    assert not (tmp_path / "bags").exists()
