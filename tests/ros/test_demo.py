"""The main command, as a newcomer runs it: ``make demo`` and every scenario of ``tools/demo.py``.

Each run is the real thing (three processes and the driver's monitor in one ROS domain):
it must exit 0 after all its trials, with a complete bag (every trial record, every
diagnostics message, trials x (p + 1) joint states: the driver checks and fails
otherwise) and a report whose numbers show the scenario's outcome. Under a flood of
malformed messages on every subscribed topic (``tools/flood.py``, both QoS kinds) the run
must learn exactly as without it, with logs that stay short.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

import ros_helpers

REPO = ros_helpers.REPO
TRIALS = 15
LIMIT = 115.0
_RUNS: dict[str, dict] = {}


def _demo(scenario: str, out, *extra: str, timeout: float = 300.0, make: bool = False) -> dict:
    """One run of tools/demo.py, or of ``make demo`` as the README gives it (``make``)."""
    t0 = time.monotonic()
    cmd = (["make", "demo", f"SCENARIO={scenario}", f"DEMO_OUT={out}"] if make else
           [sys.executable, str(REPO / "tools" / "demo.py"), "--scenario", scenario, "--out", str(out), *extra])
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=ros_helpers.ros_env(), cwd=REPO)
    elapsed = time.monotonic() - t0
    if proc.returncode != 0:
        errors = [line for line in proc.stdout.splitlines() if line.startswith(("error", "bag:"))]
        logs = out / scenario / "logs"
        warnings = [line for f in sorted(logs.glob("*.log")) for line in f.read_text(errors="replace").splitlines()
                    if "WARN" in line or "ERROR" in line][:20] if logs.is_dir() else []
        pytest.fail(f"demo {scenario} exited {proc.returncode}:\n" + "\n".join(errors + warnings) +
                    f"\n{proc.stderr[-2000:]}")
    summary = json.loads((out / scenario / "report" / "summary.json").read_text())
    return {"stdout": proc.stdout, "summary": summary, "elapsed": elapsed, "logs": out / scenario / "logs"}


def _rows(run: dict) -> list[dict]:
    rows = run["summary"]["trials"] if isinstance(run["summary"], dict) else run["summary"]
    assert len(rows) == TRIALS, rows
    return rows


@pytest.mark.parametrize("scenario", ["feasible", "feasible-unconstrained", "infeasible", "contraction", "isometry"])
def test_every_scenario_completes_with_a_complete_bag(scenario, tmp_path):
    """The feasible scenario is ``make demo`` as the README gives it (the Makefile's default)."""
    run = _RUNS[scenario] = _demo(scenario, tmp_path, make=scenario == "feasible")
    if scenario == "feasible":
        assert (tmp_path / "feasible" / "feasible.mcap").is_file()
        assert (tmp_path / "feasible" / "report" / "overview.png").is_file()
        assert "ILC: learning stopped: trial limit reached (15 trials)" in run["stdout"]
    rows = _rows(run)
    assert f"bag: {TRIALS * 101} joint states" in run["stdout"], run["stdout"][-2000:]
    rms = [r["rms_error"] for r in rows]
    peak = max(r["max_abs_torque"] for r in rows)
    assert peak <= LIMIT * (1 + 1e-9)
    if scenario == "feasible-unconstrained":
        assert sum(r["saturated_samples"] for r in rows) > 0  # the paper's baseline overdrives the actuator
    else:
        assert all(r["saturated_samples"] == 0 for r in rows), rows
    if scenario in ("feasible", "feasible-unconstrained"):
        assert rms[-1] <= 1e-4 * rms[0], rms
    elif scenario == "infeasible":
        assert 0.01 < rms[-1] < 0.1 * rms[0], rms  # the floor of the closest feasible trajectory
    else:
        assert rms[-1] <= 1e-2 * rms[0], rms


def test_the_demo_learns_alike_under_a_flood_of_malformed_messages(tmp_path):
    base = _RUNS.get("feasible") or _demo("feasible", tmp_path / "base")
    flood = subprocess.Popen([sys.executable, str(REPO / "tools" / "flood.py"), "--rate", "1500"],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ros_helpers.ros_env(),
                             cwd=REPO, start_new_session=True)
    try:
        time.sleep(1.0)
        run = _demo("feasible", tmp_path / "flooded")
    finally:
        ros_helpers.stop_process(flood)
    report = flood.stdout.read()
    assert "flooding /sim_plant/trial" in report and "flooding /ilc/reference" in report, report
    assert "flooding /diagnostics" in report and "flooding /joint_states" in report, report
    total = int(report.split("flooder: ")[1].split()[0])
    assert total >= 1000 * run["elapsed"] * 0.8, report  # the flood ran all along, at about 1,500 messages/s
    # the same learning, to the last digit: the flood changed nothing the loop used
    for a, b in zip(_rows(base), _rows(run), strict=True):
        assert a["rms_error"] == b["rms_error"] and a["max_abs_torque"] == b["max_abs_torque"], (a, b)
    # refusals are logged at most once per kind per 2 s, so the logs stay short
    for log in run["logs"].iterdir():
        lines = log.read_text().count("\n")
        assert lines < 80 + 10 * run["elapsed"], f"{log.name}: {lines} lines in {run['elapsed']:.0f} s"
    print(f"flooded demo {run['elapsed']:.1f} s, without flood {base['elapsed']:.1f} s")
