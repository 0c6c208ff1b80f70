#!/usr/bin/env python3
"""The paper's Figs. 2-4 in one command, through the ROS nodes.

    make paper            (this script with the project's ROS environment)

Runs three scenarios exactly as ``make demo`` does (recorder, plant and ILC as three
processes; bags and reports under ``bags/<scenario>/``):

- ``feasible-unconstrained`` and ``feasible``: learning without and with the torque
  limits on the feasible trajectory (Fig. 2, top and bottom rows);
- ``infeasible``: the trajectory whose torque would peak at 140 N m; its first command is
  adjusted as the paper does it (``initial_command: paper``: the torque clipped to the
  limits, the command producing it from Eq. 31; Fig. 3) and learning converges to the
  closest feasible trajectory (Fig. 4);
- ``infeasible`` once more with ``initial_command:=closest`` (this project's default, the
  feasible command nearest to the desired one), into ``bags/paper/closest/``, for the
  comparison in Fig. 3 and the table.

The QP of the constrained runs is Sec. VII's: 100 variables, the torque limits (200
inequalities) and bounds on the steps (200 more, ``step_bound`` 1 rad in the scenario files:
the paper gives no value; above every step taken, so never active), 400 in all; the table
gives its size, counted from the design, and its solve time.

Then it draws ``bags/paper/fig2.png``, ``fig3.png``, ``fig4.png`` from the bags (Fig. 3
also needs the model's prediction of the torque of the unadjusted command, which no trial
ran, and the desired trajectory's own torque: both come from the ILC's design) and writes
``bags/paper/paper.json`` and ``bags/paper/paper.md``, a table of the numbers beside the
paper's statements. ``--docs DIR`` also copies the figures and the table there.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from itertools import pairwise
from pathlib import Path
from statistics import median

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent))
import demo  # noqa: E402  (sets the ROS networking defaults first)
from procs import guarded  # noqa: E402

# isort: split
from ilc_qp_ros.design import build_design  # noqa: E402
from ilc_qp_ros.report import draw_error, draw_torque, draw_trajectories, read_bag, summarize  # noqa: E402
from ilc_qp_ros.settings import IlcSettings  # noqa: E402

SCENARIOS = ("feasible-unconstrained", "feasible", "infeasible")
LIMIT = 115.0


def settings_of(scenario: str) -> IlcSettings:
    from ilc_qp_ros_msgs_py.fields import unwrap_params_file

    doc = yaml.safe_load(Path(demo.config("ilc_qp_ros", f"{scenario}.yaml")).read_text())
    body = unwrap_params_file(doc, lambda k, why: SystemExit(f"{scenario}.yaml: {k}: {why}"))
    return IlcSettings.from_mapping(body)


def figure(width: float, height: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=100, layout="constrained")


def fig2(bags: dict, out: Path) -> Path:
    fig = figure(15.5, 10.5)
    axes = fig.subplots(2, 2)
    for row, (scenario, label) in enumerate((("feasible-unconstrained", "ILC-QP without torque constraints"),
                                              ("feasible", "ILC-QP with torque constraints"))):
        draw_trajectories(axes[row, 0], bags[scenario])
        draw_torque(axes[row, 1], bags[scenario])
        axes[row, 0].set_title(f"{label}: desired, commands, outputs")
        axes[row, 1].set_title(f"{label}: torque per trial")
    fig.suptitle("Fig. 2: learning without (top) and with (bottom) the torque limits, feasible trajectory",
                 fontweight="bold")
    path = out / "fig2.png"
    fig.savefig(path, dpi=110)
    return path


def fig3(bags: dict, out: Path) -> tuple[Path, dict]:
    """Re-initialisation of the command (paper's Fig. 3) for the infeasible trajectory: the paper's
    adjustment (the run ``infeasible``) and the closest one (``infeasible-closest``), both as run."""
    paper, closest = bags["infeasible"], bags["infeasible-closest"]
    design = build_design(settings_of("infeasible"))
    if design.settings.initial_command != "paper":
        raise SystemExit("infeasible.yaml must set initial_command: paper (Fig. 3 as the paper makes it)")
    learner, model = design.learner, design.model
    T = float(design.model_params["T"])
    p = design.p
    original = learner.y_desired                       # the desired trajectory used as command
    adjusted = paper.trials[0].reference[:, 0]         # the command trial 0 ran, from the bag
    nearest = closest.trials[0].reference[:, 0]
    z_original = model.Pz @ original + model.z_free    # torque the unadjusted command would demand
    z_desired = np.asarray(design.trajectory.u)        # the desired trajectory's own torque, u(0..p)
    t_cmd = np.arange(p) * T
    t_z = np.arange(1, p + 1) * T
    t_all = np.arange(p + 1) * T
    fig = figure(15.5, 6.2)
    ax_cmd, ax_u = fig.subplots(1, 2)
    ax_cmd.plot(t_cmd, original, color="tab:green", lw=1.6, label="initial command = desired trajectory")
    ax_cmd.plot(t_cmd, adjusted, color="tab:red", lw=1.6, label="adjusted as the paper does (Eq. 31), trial 0")
    ax_cmd.plot(t_cmd, nearest, color="tab:purple", lw=1.2, ls=(0, (5, 2)),
                label="closest feasible command (this project's default), trial 0")
    ax_cmd.set(xlabel="time t (s)", ylabel="command r (rad)", title="Adjustment of the initial command")
    ax_u.plot(t_all, z_desired, color="tab:blue", lw=2.4, alpha=0.6, label="torque the desired trajectory requires")
    ax_u.plot(t_z, z_original, color="tab:green", lw=1.4, label="torque of the initial command (model)")
    ax_u.plot(t_all, paper.trials[0].applied[:, 0], color="tab:red", lw=1.4,
              label="torque of the paper's adjusted command (measured): the green one clipped")
    ax_u.plot(t_all, closest.trials[0].applied[:, 0], color="tab:purple", lw=1.2, ls=(0, (5, 2)),
              label="torque of the closest command (measured)")
    for v in (-LIMIT, LIMIT):
        ax_u.axhline(v, color="black", ls=(0, (6, 3)), lw=1.2)
    ax_u.set(xlabel="time t (s)", ylabel="actuator torque (N m)", title="Torque: infeasible, adjusted to the limits")
    for ax in (ax_cmd, ax_u):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, frameon=False)
    fig.suptitle("Fig. 3: re-initialisation of the command when the initial torques are infeasible",
                 fontweight="bold")
    path = out / "fig3.png"
    fig.savefig(path, dpi=110)
    clipped = np.clip(z_original, -LIMIT, LIMIT)
    stats = dict(desired_peak_torque=float(np.max(np.abs(z_desired))),
                 initial_command_peak_torque=float(np.max(np.abs(z_original))),
                 adjusted_command_peak_torque=float(np.max(np.abs(paper.trials[0].applied))),
                 paper_torque_vs_clipped=float(np.max(np.abs(paper.trials[0].demanded[1:, 0] - clipped))),
                 command_change_rms=float(np.sqrt(np.mean((adjusted - original) ** 2))),
                 closest_command_change_rms=float(np.sqrt(np.mean((nearest - original) ** 2))),
                 closest_peak_torque=float(np.max(np.abs(closest.trials[0].applied))))
    return path, stats


def qp_size(scenario: str) -> dict:
    """Variables, two-sided rows and inequalities of the constrained QP of a scenario, from its design."""
    design = build_design(settings_of(scenario))
    cons = design.learner.law.constraints
    blocks = {name: sl.stop - sl.start for name, sl in cons.blocks.items()}
    return dict(variables=int(design.learner.law.n_var), rows=int(cons.n_rows), inequalities=2 * int(cons.n_rows),
                torque_inequalities=2 * blocks.get("limit", 0), step_inequalities=2 * blocks.get("step", 0),
                step_bound=design.settings.step_bound, s=design.settings.s)


def initial_torque(scenario: str) -> float:
    """Peak torque the desired trajectory would demand as the first command (model)."""
    design = build_design(settings_of(scenario))
    proj = design.learner.projection
    model = design.model
    return float(np.max(np.abs(model.Pz @ design.learner.y_desired + model.z_free))) if proj else float("nan")


def fig4(bags: dict, out: Path) -> Path:
    fig = figure(19.5, 5.4)
    axes = fig.subplots(1, 3, width_ratios=[1.15, 1.15, 0.9])
    draw_trajectories(axes[0], bags["infeasible"])
    draw_torque(axes[1], bags["infeasible"])
    draw_error(axes[2], bags["infeasible"])
    fig.suptitle("Fig. 4: infeasible trajectory (140 N m), learning from the adjusted command", fontweight="bold")
    path = out / "fig4.png"
    fig.savefig(path, dpi=110)
    return path


def numbers(bags: dict, fig3_stats: dict) -> dict:
    out: dict = {}
    for scenario, contents in bags.items():
        rows = summarize(contents)
        rms = [r["rms_error"] for r in rows]
        ms = [r["qp_solve_ms"] for r in rows if r["qp_solve_ms"] and r["qp_status"] not in ("not_solved", None)]
        out[scenario] = dict(
            trials=len(rows), rms_first=rms[0], rms_trial_3=rms[3] if len(rms) > 3 else None, rms_last=rms[-1],
            cut_3=(rms[0] / rms[3]) if len(rms) > 3 and rms[3] else None,
            rms_all_last=rows[-1]["rms_error_all"],
            peak_applied=max(r["max_abs_torque"] for r in rows),
            peak_demanded=max(r["max_abs_torque_demand"] for r in rows),
            saturated_samples=sum(r["saturated_samples"] for r in rows),
            trials_saturated=sum(1 for r in rows if r["saturated_samples"]),
            qp_ms_median=median(ms) if ms else None, qp_ms_max=max(ms) if ms else None,
            largest_step=max((float(np.max(np.abs(nxt.reference - prev.reference)))
                              for prev, nxt in pairwise(contents.trials)), default=0.0))
    out["fig3"] = fig3_stats
    out["qp"] = {s: qp_size(s) for s in ("feasible", "infeasible")}
    out["feasible"]["initial_command_peak_torque"] = initial_torque("feasible")
    return out


def table(n: dict) -> str:
    u, c, i, ic, f3 = n["feasible-unconstrained"], n["feasible"], n["infeasible"], n["infeasible-closest"], n["fig3"]
    q = n["qp"]["feasible"]
    step = max(c["largest_step"], i["largest_step"], ic["largest_step"])
    lines = [
        f"| paper's statement | measured here ({c['trials']} trials each, through the ROS nodes) |",
        "|---|---|",
        f"| Fig. 2 top: ignoring the limits, the iterations violate them | unconstrained: peak demanded torque "
        f"{u['peak_demanded']:.1f} N m; the actuator clamped in {u['trials_saturated']} of {u['trials']} trials "
        f"({u['saturated_samples']} samples); RMS error {u['rms_first']:.3g} -> {u['rms_last']:.3g} rad |",
        f"| Fig. 2 bottom: with the limits as QP constraints, convergence within the limits | constrained: peak "
        f"applied {c['peak_applied']:.3f} N m, peak demanded {c['peak_demanded']:.3f} N m, "
        f"{c['saturated_samples']} saturated samples; RMS error at kept samples {c['rms_first']:.3g} -> "
        f"{c['rms_trial_3']:.3g} rad after 3 updates ({c['cut_3']:.3g}-fold), {c['rms_last']:.3g} rad at the end "
        f"(all samples: {c['rms_all_last']:.3g} rad, the deleted samples' floor). The paper starts from the desired "
        f"trajectory itself; this project first adjusts it (it would demand {c['initial_command_peak_torque']:.1f} "
        f"N m) |",
        f"| Fig. 3: the desired trajectory as initial command gives infeasible torques; they are adjusted to stay "
        f"within the limits and the command producing them is computed with Eq. (31) | desired trajectory needs "
        f"{f3['desired_peak_torque']:.1f} N m; as command it would demand {f3['initial_command_peak_torque']:.1f} "
        f"N m (model); the paper's adjusted command peaks at {f3['adjusted_command_peak_torque']:.3f} N m "
        f"(measured; within {f3['paper_torque_vs_clipped']:.1e} N m of the clipped torque), RMS change of the "
        f"command {f3['command_change_rms']:.3g} rad; the closest feasible command (this project's default): "
        f"{f3['closest_command_change_rms']:.3g} rad |",
        f"| Fig. 4: iterations converge as close as possible to the infeasible trajectory, torques within limits | "
        f"peak applied {i['peak_applied']:.3f} N m, {i['saturated_samples']} saturated samples; RMS error "
        f"{i['rms_first']:.3g} -> {i['rms_last']:.4g} rad (a non-zero floor); from the closest command "
        f"{ic['rms_first']:.3g} -> {ic['rms_last']:.4g} rad |",
        f"| Sec. VII: the QP has {q['variables']} variables and 400 constraints (200 torque limits, 200 bounds on "
        f"the steps), solved by a NAG QP solver | {q['variables']} variables, {q['torque_inequalities']} torque "
        f"limits and {q['step_inequalities']} step bounds ({q['step_bound']:g} rad on each entry of delta r; "
        f"largest step taken {step:.2f} rad: {'never active' if step < q['step_bound'] else 'active'}), "
        f"{q['inequalities']} inequalities; s = {q['s']:g}; DAQP (auto): median {c['qp_ms_median']:.2f} ms per "
        f"update, at most {c['qp_ms_max']:.2f} ms (feasible); {i['qp_ms_median']:.2f} ms, at most "
        f"{i['qp_ms_max']:.2f} ms (infeasible) |",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=15)
    ap.add_argument("--out", type=Path, default=demo.REPO / "bags")
    ap.add_argument("--docs", type=Path, default=None, help="also copy figures and table here")
    a = ap.parse_args(argv)
    out = a.out / "paper"
    runs = [(scenario, a.out, []) for scenario in SCENARIOS]
    runs.append(("infeasible", out / "closest", ["-p", "initial_command:=closest"]))
    for scenario, root, extra in runs:
        print(f"\n=== {scenario}{' (' + ' '.join(extra[1:]) + ')' if extra else ''} ===", flush=True)
        if demo.run(scenario, a.trials, 240.0, root, None, extra) != 0:
            print(f"error: scenario {scenario} failed")
            return 1
    bags = {s: read_bag(a.out / s / f"{s}.mcap") for s in SCENARIOS}
    bags["infeasible-closest"] = read_bag(out / "closest" / "infeasible" / "infeasible.mcap")
    out.mkdir(parents=True, exist_ok=True)
    paths = [fig2(bags, out)]
    p3, stats = fig3(bags, out)
    paths += [p3, fig4(bags, out)]
    n = numbers(bags, stats)
    (out / "paper.json").write_text(json.dumps(n, indent=2) + "\n")
    (out / "paper.md").write_text(table(n))
    print("\n" + table(n))
    print("figures: " + ", ".join(str(p) for p in paths))
    if a.docs:
        a.docs.mkdir(parents=True, exist_ok=True)
        for p in paths + [out / "paper.md", out / "paper.json"]:
            shutil.copy(p, a.docs / p.name)
        for s in SCENARIOS:
            shutil.copy(a.out / s / "report" / "overview.png", a.docs / f"{s}-overview.png")
    return 0


if __name__ == "__main__":
    sys.exit(guarded(main, name="paper"))
