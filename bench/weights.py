#!/usr/bin/env python3
"""The weight s of R = sI (Eq. 14) on the reference scenario: learning, refinements, robustness.

    .venv/bin/python bench/weights.py [--s 1e-4,1e-5,...] [--json bench/weights.json]

For each s, with the scenario files' other settings (``ilc_qp_ros/config/feasible.yaml`` and
``infeasible.yaml``), the core design learns in-process against the sim_plant physics (as the
nodes do, without ROS) and the table gives: the kept-sample RMS error after 1 and 3 updates
relative to trial 0 and after 14; the all-sample RMS error after 14; how many of 15 trials'
QP answers DAQP returned inaccurate so that the QP layer refined them (feasible and
infeasible scenario; ``core/qp/active_set.verify``) and how many were refused; the update's
median and largest time (feasible); and two mismatched cases: a plant whose actuator lag is
0.03 s instead of 0.02 s (kept error after 14 trials, and whether it ever grew), and a model
with twice the plant's inertia (the trial at which the supervisor stops learning as
diverging, within 40 trials, or "-"). The README's choice of the default s cites this table.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from statistics import median

import numpy as np
import yaml

from ilc_qp_ros.design import build_design, build_supervisor
from ilc_qp_ros.settings import IlcSettings
from sim_plant.params import PlantParams
from sim_plant.physics import Plant

REPO = Path(__file__).resolve().parents[1]
DEFAULT_S = (1e-4, 1e-5, 3e-6, 1e-6, 3e-7, 1e-7, 1e-8)


def scenario(name: str, **changes) -> IlcSettings:
    doc = yaml.safe_load((REPO / "ilc_qp_ros" / "config" / f"{name}.yaml").read_text())["/**/ilc"]["ros__parameters"]
    return IlcSettings.from_mapping({**doc, **changes})


def learn(settings: IlcSettings, trials: int, plant: dict | None = None) -> dict:
    """Trials against the plant physics with the node's supervisor watching; the limits bind the
    model's predicted torque (``torque_base: model``, the node's default)."""
    design = build_design(settings)
    learner = design.learner
    sup = build_supervisor(design)
    physics = Plant(PlantParams(**(plant or {})))
    r = learner.initial_reference()
    rms, rms_all, ms, refined, refused, stop = [], [], [], 0, 0, None
    for j in range(trials):
        res = physics.run_trial(r)
        y = res.measured[1:]
        e = learner.error(y)
        rms.append(learner.rms_kept(e))
        rms_all.append(float(np.sqrt(np.mean(e ** 2))))
        if sup.observe(j, rms[-1], r, learner.last_result, e).stop:
            stop = j
            break
        t0 = time.perf_counter()
        r_next, result = learner.update(y, None)      # torque_base model, the node's default
        ms.append(1e3 * (time.perf_counter() - t0))
        refined += bool(result.qp is not None and result.qp.info.get("refined"))
        refused += not result.ok
        if r_next is not None:
            r = r_next
    return dict(rms=rms, rms_all=rms_all, ms=ms, refined=refined, refused=refused, stop=stop)


def row(s: float) -> dict:
    f = learn(scenario("feasible", s=s), 15)
    i = learn(scenario("infeasible", s=s), 15)
    lag = learn(scenario("feasible", s=s), 15, plant={"tau": 0.03})
    with tempfile.TemporaryDirectory() as tmp:
        model = Path(tmp) / "model.yaml"
        model.write_text(yaml.safe_dump({"model": {"ros__parameters": {"I": 20.0}}}))
        heavy = learn(scenario("feasible", s=s, model_file=str(model)), 40)
    r = f["rms"]
    return dict(s=s, cut_1=r[1] / r[0], cut_3=r[3] / r[0], rms_14=r[14], rms_all_14=f["rms_all"][14],
                refined_feasible=f["refined"], refined_infeasible=i["refined"], refused=f["refused"] + i["refused"],
                ms_median=median(f["ms"]), ms_max=max(f["ms"]), floor_infeasible=i["rms"][-1],
                lag_rms_14=lag["rms"][14], lag_grew=bool(np.any(np.diff(lag["rms"]) > 0)),
                heavy_model_stop=heavy["stop"])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--s", default=",".join(f"{v:g}" for v in DEFAULT_S), help="weights, comma-separated")
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    a = ap.parse_args(argv)
    rows = [row(float(v)) for v in a.s.split(",")]
    print(f"{'s':>7} {'r1/r0':>8} {'r3/r0':>8} {'r14':>8} {'all 14':>8} {'refined f/i':>11} {'refused':>7} "
          f"{'ms med':>6} {'ms max':>6} {'tau .03: r14':>12} {'grew':>4} {'I 2x stop':>9}")
    for x in rows:
        print(f"{x['s']:7.0e} {x['cut_1']:8.1e} {x['cut_3']:8.1e} {x['rms_14']:8.1e} {x['rms_all_14']:8.2e} "
              f"{x['refined_feasible']:>5}/{x['refined_infeasible']:<5} {x['refused']:>7} {x['ms_median']:6.2f} "
              f"{x['ms_max']:6.1f} {x['lag_rms_14']:12.2e} {'yes' if x['lag_grew'] else 'no':>4} "
              f"{'-' if x['heavy_model_stop'] is None else x['heavy_model_stop']:>9}")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
