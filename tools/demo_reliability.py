#!/usr/bin/env python3
"""Run the main command many times, idle and with the machine busy, and count the failures.

    tools/demo_reliability.py --runs 50                       (idle machine)
    tools/demo_reliability.py --runs 50 --busy suite          (the test suite running beside it)
    tools/demo_reliability.py --runs 50 --busy cpu            (one CPU burner per core beside it)

Each run is ``tools/demo.py`` with the next scenario in turn (feasible,
feasible-unconstrained, infeasible, contraction, isometry), each in its own ROS domain so
that the load beside it (which uses other domains) cannot talk to it. A run succeeds when the
driver exits 0: all its trials, a complete bag (every trial record and diagnostics message,
trials x (p + 1) joint states) and a report. The results (per run: scenario, exit status,
seconds, the bag's message counts) go to ``--out`` (JSON, default bench/demo_reliability.json,
a section per load). SIGINT/SIGTERM stop the runs and the load.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from procs import Children, guarded, ros_defaults  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SCENARIOS = ("feasible", "feasible-unconstrained", "infeasible", "contraction", "isometry")
BURNER = "import time\nwhile True:\n    sum(i * i for i in range(10000))\n"

ros_defaults()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=50)
    ap.add_argument("--busy", choices=("none", "suite", "cpu"), default="none", help="load beside the runs")
    ap.add_argument("--out", default=str(REPO / "bench" / "demo_reliability.json"))
    ap.add_argument("--first-domain", type=int, default=110, help="ROS domain of the first run (then +1 ...)")
    a = ap.parse_args(argv)
    results = []
    work = Path(tempfile.mkdtemp(prefix="ilc_demo_reliability_"))
    with Children() as children:
        if a.busy == "cpu":
            for i in range(os.cpu_count() or 2):
                children.start(f"burner{i}", [sys.executable, "-c", BURNER], work / f"burner{i}.log")
        t_all = time.monotonic()
        for i in range(a.runs):
            if a.busy == "suite" and not any(n == "suite" for n, p in children.items if p.poll() is None):
                # the test suite beside the runs, in its own domain, restarted whenever it ends
                env = dict(os.environ, ILC_TEST_DOMAIN_ID="94")  # domains 94-101 (two workers)
                children.start("suite", [sys.executable, "-m", "pytest", "-q", "-x", "-n", "2", "--dist", "loadfile",
                                         str(REPO / "tests"),
                                         "-k", "not demo and not soak"], work / f"suite{i}.log", env=env, cwd=REPO)
            scenario = SCENARIOS[i % len(SCENARIOS)]
            env = dict(os.environ, ROS_DOMAIN_ID=str(a.first_domain + i % 50))
            t0 = time.monotonic()
            res = children.run(f"demo{i}", [sys.executable, str(REPO / "tools" / "demo.py"), "--scenario", scenario,
                                            "--out", str(work / f"run{i}")], timeout_s=400.0, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            elapsed = time.monotonic() - t0
            out = res.stdout or ""
            bag = re.search(r"^bag: (.*)$", out, re.M)
            results.append({"run": i, "scenario": scenario, "exit": res.returncode, "seconds": round(elapsed, 2),
                            "load_average_1min": round(os.getloadavg()[0], 2),
                            "bag": bag.group(1) if bag else None,
                            "errors": [line for line in out.splitlines() if line.startswith("error")]})
            print(f"run {i:>3} {scenario:<24} exit {res.returncode} {elapsed:6.1f} s  {results[-1]['bag']}",
                  flush=True)
        total = time.monotonic() - t_all
    ok = sum(r["exit"] == 0 for r in results)
    print(f"{ok} of {len(results)} runs succeeded ({a.busy} load beside), {total:.0f} s")
    path = Path(a.out)
    doc = json.loads(path.read_text()) if path.is_file() else {}
    loads = [r["load_average_1min"] for r in results]
    doc[a.busy] = {"runs": len(results), "succeeded": ok, "seconds": round(total, 1),
                   "machine": {"cpus": os.cpu_count(), "load_average_1min_min_max": [min(loads), max(loads)]},
                   "results": results}
    path.write_text(json.dumps(doc, indent=1))
    return 0 if ok == len(results) else 1


if __name__ == "__main__":
    sys.exit(guarded(main, name="demo_reliability"))
