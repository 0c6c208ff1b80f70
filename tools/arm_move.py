#!/usr/bin/env python3
"""Design an arm's desired move and write it as the trajectory file the ILC reads (issue 16).

    .venv/bin/python tools/arm_move.py [--model sim_plant/config/two_link.yaml] [--direction 1.0 -1.0]
                                       [--out ilc_qp_ros/config/two_link_move.csv]

The move is ``core.trajectory.optimal_move`` on the arm of the model file (``ilc_qp_ros.arm.desired_move``:
its own sampled map, open loop): every joint as far as the torque limits allow along the
direction in 1 s, from rest to rest, with the torque-change penalty of the one-link optimal
rotation. Designing it takes tens of sequential QPs (seconds), so the two-link scenario reads
the result from ``two_link_move.csv`` (``trajectory.kind: file``); tests/core/test_arm_learning.py
checks that the file is this design.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    from ilc_qp_ros.arm import desired_move
    from ilc_qp_ros.core.trajectory import DEFAULT_SMOOTHING, write_arm_file
    from sim_plant.arm import ArmParams, load_params

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[1])
    ap.add_argument("--model", default=str(REPO / "sim_plant" / "config" / "two_link.yaml"))
    ap.add_argument("--direction", type=float, nargs="+", default=[1.0, -1.0])
    ap.add_argument("--smoothing", type=float, default=DEFAULT_SMOOTHING)
    ap.add_argument("--out", default=str(REPO / "ilc_qp_ros" / "config" / "two_link_move.csv"))
    a = ap.parse_args(argv)
    arm = load_params(a.model)
    if not isinstance(arm, ArmParams):
        print(f"error: {a.model} is not an arm (links >= 1)", file=sys.stderr)
        return 2
    traj = desired_move(arm, direction=np.array(a.direction), u_max=np.array(arm.u_max), u_min=np.array(arm.u_min),
                        smoothing=a.smoothing)
    info = traj.info
    at = (np.abs(traj.u[1:]) >= 0.995 * np.array(arm.u_max)).sum(axis=0)
    comment = (f"Desired move of the arm in {Path(a.model).name} (tools/arm_move.py): core.trajectory.optimal_move, "
               f"direction {info['direction']}, smoothing {info['smoothing']:g} rad/(N m)^2,\n"
               f"limits {list(arm.u_min)} .. {list(arm.u_max)} N m: alpha = {info['alpha']:.6f} rad in "
               f"{info['iterations']} sequential QPs (last change of w {info['step']:.2e} N m, end velocity "
               f"{info['end_velocity']:.1e} rad/s);\nsamples within 0.5 % of the limit per joint: {at.tolist()}. "
               "Columns: sample k, then q (rad), qd (rad/s), u (N m) per joint at t = k T.")
    path = write_arm_file(traj, a.out, arm.joint_names, comment)
    print(comment)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
