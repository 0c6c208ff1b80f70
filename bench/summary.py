#!/usr/bin/env python3
"""The README's speed tables, printed from one bench/results.json (every figure from one run).

    bench/summary.py [bench/results.json]

Prints: the cases table (as bench/run.py does), the speed-up over the two baselines measured
in the same run (cvxpy's default, OSQP's default: baseline median / case median, same p),
the split of the p = 100 update (bench/profile_update.py), the pdas stress counts
(bench/stress.py), the growth of the sparse pdas median per decade of p, and the issue's
targets next to the measured values.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tools"))


def find(rows: list[dict], backend: str, formulation: str, p) -> dict:
    return next((r for r in rows if r.get("backend") == backend and r.get("formulation") == formulation
                 and r.get("p") == p), {})


def main(argv: list[str] | None = None) -> int:
    import run as bench_run

    argv = sys.argv[1:] if argv is None else argv
    path = Path(argv[0]) if argv else HERE / "results.json"
    rows = json.loads(path.read_text())
    cases = [r for r in rows if r.get("backend") != "pdas-stress" and "split_us" not in r
             and not (r.get("skipped_reason") and r.get("median_ms") is None)]
    print(bench_run.table(cases))
    print("\nspeed-up over the baselines of the same run (baseline median / median):")
    print(bench_run.ratio_table(rows))
    prof = next((r for r in rows if "split_us" in r), None)
    if prof:
        print(f"\np = 100 update split (bench/profile_update.py; unwrapped median {prof['median_ms'] * 1e3:.1f} us, "
              f"p90 {prof['p90_ms'] * 1e3:.1f} us):")
        for k, v in prof["split_us"].items():
            print(f"  {k:<20} {v:7.1f} us  {100 * prof['split_share'][k]:5.1f} %   "
                  f"(median {prof['split_median_us'][k]:6.1f} us, mean {prof['split_mean_us'][k]:6.1f} us)")
    st = next((r for r in rows if r.get("backend") == "pdas-stress"), None)
    if st:
        print(f"\npdas stress: {st.get('trials')} cold trials, {st.get('ok')} solved, {st.get('fallbacks')} fallbacks "
              f"(trials {st.get('fallback_trials')}), {st.get('kkt_failures')} KKT failures, "
              f"{st.get('trials_with_every_kind_active')} with both torque limits, the rate and the step bound active; "
              f"median {st.get('median_ms', 0):.0f} ms, max {st.get('max_ms', 0):.0f} ms")
    med = {p: find(rows, "pdas", "sparse", p).get("median_ms") for p in (1000, 10_000, 100_000)}
    if all(med.values()):
        print(f"\ngrowth of the sparse pdas median: 1,000 -> 10,000 x{med[10_000] / med[1000]:.1f}, "
              f"10,000 -> 100,000 x{med[100_000] / med[10_000]:.1f}")
    targets = [
        ("p = 100 condensed auto median <= 0.1 ms", find(rows, "auto", "condensed", 100).get("median_ms"), 0.1),
        ("p = 100 condensed auto p90 <= 0.2 ms", find(rows, "auto", "condensed", 100).get("p90_ms"), 0.2),
        ("p = 10,000 sparse pdas median <= 50 ms", find(rows, "pdas", "sparse", 10_000).get("median_ms"), 50.0),
        ("p = 10,000 sparse pdas p90 <= 150 ms", find(rows, "pdas", "sparse", 10_000).get("p90_ms"), 150.0),
        ("p = 100,000 sparse pdas median <= 2000 ms", find(rows, "pdas", "sparse", 100_000).get("median_ms"), 2000.0),
        ("p = 100,000 sparse pdas peak <= 400 MB", find(rows, "pdas", "sparse", 100_000).get("peak_mb"), 400.0),
        ("ROS loop p = 100 median <= 1.5 ms", find(rows, "ros-loop(auto)", "condensed", 100).get("median_ms"), 1.5),
        ("ROS loop p = 100 p90 <= 3 ms", find(rows, "ros-loop(auto)", "condensed", 100).get("p90_ms"), 3.0),
        ("ROS loop p = 10,000 median <= 60 ms", find(rows, "ros-loop(auto)", "sparse", 10_000).get("median_ms"), 60.0),
    ]
    a1000 = find(rows, "auto", "condensed", 1000)
    if a1000.get("median_ms"):
        targets.append(("p = 1,000 condensed auto p90 / median <= 3", a1000["p90_ms"] / a1000["median_ms"], 3.0))
    if all(med.values()):
        targets.append(("growth 1,000 -> 10,000 <= 12x", med[10_000] / med[1000], 12.0))
        targets.append(("growth 10,000 -> 100,000 <= 12x", med[100_000] / med[10_000], 12.0))
    print("\ntargets (issue 17):")
    for name, value, bound in targets:
        verdict = "-" if value is None else ("met" if value <= bound else "NOT met")
        print(f"  {name:<46} {'-' if value is None else format(value, '.3g'):>8}  {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
