#!/usr/bin/env python3
"""The README's speed tables, printed as Markdown from one bench/results.json (every figure from one run).

    bench/summary.py [bench/results.json] [--readme README.md]

``--readme``: write the tables into that file between the lines ``BEGIN`` and ``END`` below
(the README's section "Speed: solvers, formulations, benchmark") instead of printing them;
``make bench`` runs bench/run.py and then this, so the README's figures are always those of
the last run.

Prints: the machine and its load averages during the run; the cases (median, p90, set-up,
peak memory, accuracy); the speed-up over the two baselines measured in the same run
(cvxpy's default and OSQP's default on the condensed QP: baseline median / case median, same
p); the split of the p = 100 update (bench/profile_update.py); the pdas stress counts
(bench/stress.py); the growth of the sparse pdas median per decade of p; and issue 17's
targets next to the measured values. Exits 1 if the rows are not all from one run.
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
BEGIN = "<!-- begin: tables written by bench/summary.py from bench/results.json (make bench) -->"
END = "<!-- end: tables written by bench/summary.py -->"

BASELINES = ("cvxpy-default", "osqp-default")


def find(rows: list[dict], backend: str, formulation: str, p, joints: int = 1) -> dict:
    return next((r for r in rows if r.get("backend") == backend and r.get("formulation") == formulation
                 and r.get("p") == p and r.get("joints", 1) == joints), {})


def fmt(v, spec: str = ".3g") -> str:
    return "-" if v is None else format(v, spec)


def ms(v) -> str:
    """A time in ms with 3 significant digits (no exponent below 1e6)."""
    if v is None:
        return "-"
    return f"{v:,.0f}" if v >= 100 else f"{v:.3g}"


def is_case(r: dict) -> bool:
    return r.get("backend") != "pdas-stress" and "split_us" not in r


def name(r: dict) -> str:
    b = r["backend"]
    if r.get("chosen") and b in ("auto", "cvxpy-default"):
        b += f" ({r['chosen']})"
    if r.get("model_update"):
        b += f", model {r['model_update'].replace('_', ' ')}"
    return b


def p_cell(r: dict) -> str:
    """p, or joints x p for a loop of several joints."""
    return f"{r['joints']} x {r['p']:,}" if r.get("joints", 1) > 1 else f"{r['p']:,}"


def cases_table(rows: list[dict]) -> str:
    out = ["| p | formulation | backend | median ms | p90 ms | set-up ms | peak MB | KKT rel | viol rel | step err "
           "| status |", "|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        if not is_case(r) or r.get("status") == "skipped":
            continue
        if r.get("median_ms") is None:
            out.append(f"| {p_cell(r)} | {r['formulation']} | {name(r)} | - | | | | | | | "
                       f"{r.get('status', '')}: {(r.get('skipped_reason') or '')[:80]} |")
            continue
        out.append(f"| {p_cell(r)} | {r['formulation']} | {name(r)} | {ms(r['median_ms'])} | {ms(r.get('p90_ms'))} "
                   f"| {ms(r.get('setup_ms'))} | {fmt(r.get('peak_mb'), '.0f')} | {fmt(r.get('kkt_residual'), '.1e')} "
                   f"| {fmt(r.get('max_violation'), '.1e')} | {fmt(r.get('step_err'), '.1e')} "
                   f"| {r.get('status', '')[:60]} |")
    return "\n".join(out)


def skipped(rows: list[dict]) -> str:
    """The cases not run, one line per reason."""
    why: dict[str, list[str]] = {}
    for r in rows:
        if is_case(r) and r.get("status") == "skipped":
            why.setdefault(r.get("skipped_reason", ""), []).append(f"{r['backend']} ({r['formulation']}) "
                                                                   f"at p = {r['p']:,}")
    return "\n".join(f"- {', '.join(cases)}: {reason}" for reason, cases in why.items())


def ratio_table(rows: list[dict]) -> str:
    out = ["| p | formulation | backend | " + " | ".join(f"x {b}" for b in BASELINES) + " |",
           "|---:|---|---|" + "---:|" * len(BASELINES)]
    for r in rows:
        if not is_case(r) or r.get("backend") in BASELINES or not r.get("median_ms") \
                or r["backend"].startswith("ros-loop"):
            continue
        base = [find(rows, b, "condensed", r["p"]).get("median_ms") for b in BASELINES]
        if not any(base):
            continue
        cells = " | ".join(fmt(b / r["median_ms"] if b else None) for b in base)
        out.append(f"| {r['p']:,} | {r['formulation']} | {name(r)} | {cells} |")
    return "\n".join(out)


def trials_table(rows: list[dict]) -> str:
    """Per trial of the rows with targets (condensed auto, sparse pdas): where the median and
    the p90 come from -- the slowest trials with their iterations and how they were answered,
    how many trials the last trial's active set answered, garbage collections inside updates."""
    out = ["| p | formulation | backend | answered from the last active set | slowest trials: trial (ms, "
           "iterations, answer) | garbage collections inside updates |", "|---:|---|---|---:|---|---:|"]
    for backend, form, ps in (("auto", "condensed", (100, 1000)), ("pdas", "sparse", (10_000, 100_000))):
        for p in ps:
            r = find(rows, backend, form, p)
            t = r.get("trial_ms")
            if not t:
                continue
            how = r.get("trial_answer") or [""] * len(t)
            it = r.get("trial_iterations") or [None] * len(t)
            last = sum(h == "last active set" for h in how)
            slow = sorted(range(len(t)), key=lambda j: -t[j])[:3]
            cells = "; ".join(f"{j} ({ms(t[j])}, {it[j] if it[j] is not None else '-'}, {how[j] or '-'})"
                              for j in slow)
            gc_rec = r.get("gc_in_updates") or {}
            gcs = gc_rec.get("collections")
            gc_cell = "-" if gcs is None else f"{gcs} ({1e3 * float(gc_rec.get('seconds') or 0.0):.2g} ms in all)"
            out.append(f"| {p:,} | {form} | {name(r)} | {last} of {len(t)} | {cells} | {gc_cell} |")
    return "\n".join(out)


def split_table(prof: dict) -> str:
    out = ["| part | update of median time, us | share | median over updates, us | mean, us |",
           "|---|---:|---:|---:|---:|"]
    for k, v in prof["split_us"].items():
        out.append(f"| {k} | {v:.1f} | {100 * prof['split_share'][k]:.0f} % | {prof['split_median_us'][k]:.1f} "
                   f"| {prof['split_mean_us'][k]:.1f} |")
    return "\n".join(out)


def targets(rows: list[dict]) -> list[tuple[str, float | None, float]]:
    med = {p: find(rows, "pdas", "sparse", p).get("median_ms") for p in (1000, 10_000, 100_000)}
    a100, a1000 = find(rows, "auto", "condensed", 100), find(rows, "auto", "condensed", 1000)
    s10k, s100k = find(rows, "pdas", "sparse", 10_000), find(rows, "pdas", "sparse", 100_000)
    ros100, ros10k = find(rows, "ros-loop(auto)", "condensed", 100), find(rows, "ros-loop(auto)", "sparse", 10_000)
    st = next((r for r in rows if r.get("backend") == "pdas-stress"), {})
    bench_fallbacks = sum(int(r.get("seed_uses") or 0) for r in rows if r.get("backend") == "pdas")
    out = [
        ("p = 100, condensed auto: median <= 0.1 ms", a100.get("median_ms"), 0.1),
        ("p = 100, condensed auto: p90 <= 0.2 ms", a100.get("p90_ms"), 0.2),
        ("p = 1,000, condensed auto: p90 / median <= 3",
         a1000["p90_ms"] / a1000["median_ms"] if a1000.get("median_ms") else None, 3.0),
        ("p = 10,000, sparse pdas: median <= 50 ms", s10k.get("median_ms"), 50.0),
        ("p = 10,000, sparse pdas: p90 <= 150 ms", s10k.get("p90_ms"), 150.0),
        ("p = 100,000, sparse pdas: median <= 2,000 ms", s100k.get("median_ms"), 2000.0),
        ("p = 100,000, sparse pdas: peak <= 400 MB", s100k.get("peak_mb"), 400.0),
        ("pdas on the benchmark's trials: fallbacks = 0", float(bench_fallbacks), 0.0),
        (f"pdas stress ({st.get('trials', '-')} cold trials): fallbacks = 0",
         None if st.get("fallbacks") is None else float(st["fallbacks"]), 0.0),
        ("ROS loop p = 100: median <= 1.5 ms", ros100.get("median_ms"), 1.5),
        ("ROS loop p = 100: p90 <= 3 ms", ros100.get("p90_ms"), 3.0),
        ("ROS loop p = 10,000: median <= 60 ms", ros10k.get("median_ms"), 60.0),
    ]
    if med[1000] and med[10_000]:
        out.append(("growth of the sparse pdas median, 1,000 -> 10,000: <= 12x", med[10_000] / med[1000], 12.0))
    if med[10_000] and med[100_000]:
        out.append(("growth of the sparse pdas median, 10,000 -> 100,000: <= 12x", med[100_000] / med[10_000], 12.0))
    return out


def targets_table(rows: list[dict]) -> str:
    out = ["| target (issue 17) | measured | |", "|---|---:|---|"]
    for what, value, bound in targets(rows):
        verdict = "-" if value is None else ("met" if value <= bound else "**not met**")
        out.append(f"| {what} | {fmt(value)} | {verdict} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    readme: Path | None = None
    if "--readme" in argv:
        i = argv.index("--readme")
        readme = Path(argv[i + 1])
        del argv[i:i + 2]
    path = Path(argv[0]) if argv else HERE / "results.json"
    if readme is None:
        return report(path)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        status = report(path)
    text = readme.read_text()
    if text.count(BEGIN) != 1 or text.count(END) != 1 or text.index(BEGIN) > text.index(END):
        print(f"{readme}: needs one line {BEGIN!r} and, after it, one line {END!r}", file=sys.stderr)
        return 1
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    readme.write_text(f"{head}{BEGIN}\n{buf.getvalue().strip()}\n{END}{tail}")
    print(f"wrote the tables of {path} into {readme}")
    return status


def report(path: Path) -> int:
    """Print the tables of one results.json; 1 if its rows are not all from one run."""
    rows = json.loads(path.read_text())
    runs = {json.dumps(r.get("machine"), sort_keys=True) for r in rows}
    mach = rows[0].get("machine", {}) if rows else {}
    loads = [v for r in rows for k in ("before", "after") for v in [(r.get("load_average") or {}).get(k)] if v]
    one_min = [v[0] for v in loads]
    versions = ", ".join(f"{k} {v}" for k, v in (mach.get("versions") or {}).items())
    print(f"Machine: {mach.get('cpu')}, {mach.get('cores')} cores, Python {mach.get('python')}, "
          f"numpy BLAS {mach.get('numpy_blas')}; {versions}.")
    if one_min:
        print(f"Load average (1 min) during the run: {min(one_min):.1f}-{max(one_min):.1f} "
              f"(start {mach.get('load_average_start')}, end {mach.get('load_average_end')}; 1, 5, 15 min); "
              f"the run took {fmt((mach.get('wall_s') or 0) / 60, '.0f')} min.")
    print("\n" + cases_table(rows))
    print("\nNot run:\n")
    print(skipped(rows))
    print("\nSpeed-up over the baselines of the same run (baseline median / median):\n")
    print(ratio_table(rows))
    if any(r.get("trial_ms") for r in rows):
        print("\nWhere the tails come from (the trials of the rows with targets; trial 0 starts from the desired "
              "trajectory):\n")
        print(trials_table(rows))
    prof = next((r for r in rows if "split_us" in r), None)
    if prof:
        print(f"\nThe p = 100 update, split (bench/profile_update.py, {prof['updates']} updates; unwrapped median "
              f"{prof['median_ms'] * 1e3:.0f} us, p90 {prof['p90_ms'] * 1e3:.0f} us; the wrappers add "
              f"{prof['overhead_us']:.0f} us per update on average):\n")
        print(split_table(prof))
    st = next((r for r in rows if r.get("backend") == "pdas-stress"), None)
    if st:
        print(f"\npdas stress (bench/stress.py, seed {st.get('seed')}): {st.get('trials')} cold trials, "
              f"{st.get('ok')} solved, {st.get('fallbacks')} fallbacks to the seed backend, {st.get('kkt_failures')} "
              f"failures of the independent condensed KKT check; {st.get('trials_with_every_kind_active')} with both "
              f"torque limits, the rate limit and the step bound active; {st.get('globalised')} needed the globalised "
              f"phase; time per trial median {fmt(st.get('median_ms'), '.0f')} ms, p90 {fmt(st.get('p90_ms'), '.0f')} "
              f"ms, max {fmt(st.get('max_ms'), '.0f')} ms.")
    print("\n" + targets_table(rows))
    if len(runs) != 1:
        print(f"\nthe rows come from {len(runs)} different runs", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
