"""Would the torque map be better known through the controller's map? (issue 15's two misses)

The identified mode fits a free FIR from the reference to the torque (``core.identification``).
The alternative measured here models the torque through the controller: the torque the loop
applies is a linear function of the reference *and the measured position* (controller and
actuator lag are linear even where the mechanics are not), so fit z on Toeplitz regressors of
r and y (L taps each, and a constant) by least squares, and predict a new command's torque from
it with the position the identified position map predicts for that command.

For each case, without a prior (``identification.prior: none``): the node's learner runs its
probes on the simulated plant until three are in; then, for the first command of learning (the
base the excitation check tests), the plant's own unclamped torque against

- today's FIR r -> z (its error and its posterior sd, the number the excitation check reads);
- the controller-map fit with the plant's true position for that command (how well the map is
  known), and with the FIR position map's prediction (what a model could use).

Run: ``.venv/bin/python bench/controller_map.py`` (about a minute); writes
``bench/controller_map.json`` and prints the table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import scipy.linalg as sla

from ilc_qp_ros.design import build_design
from ilc_qp_ros.settings import IlcSettings
from sim_plant.params import PlantParams
from sim_plant.physics import simulate_trial

CASES = {"Kv -30 %": {"Kv": 0.098}, "Coulomb friction 5 N m": {"coulomb_friction": 5.0}}
TAPS = (4, 8, 16)
PROBES = 3


def _toeplitz(x: np.ndarray, taps: int) -> np.ndarray:
    return sla.toeplitz(x, np.r_[x[0], np.zeros(taps - 1)])


def case(name: str, plant_change: dict) -> dict:
    pp = PlantParams().replace(**plant_change)
    design = build_design(IlcSettings.from_mapping({"model_source": "identified", "identification.prior": "none"}))
    learner = design.learner
    r = learner.initial_reference()
    while learner.identifier is None or len(learner.identifier.trials) < PROBES:
        run = simulate_trial(pp, r)
        out = learner.observe(run.measured[1:], run.applied_torque[1:], run.saturated,
                              reset=np.array([run.measured[0], run.applied_torque[0]]),
                              applied=run.applied_torque[:, None])
        r = out.reference
    ident = learner.identifier
    base = learner.base
    truth = simulate_trial(pp.replace(u_max=1e9, u_min=-1e9), base)  # the unclamped loop: what the maps describe
    y_true, z_true = truth.position[1:], truth.applied_torque[1:]
    y_fir, z_fir = ident.model().predict(base)
    _, sd = ident.predictive_sd(base)
    row = {"case": name, "probes": len(ident.trials), "peak_torque": float(np.max(np.abs(z_true))),
           "fir_z_error": float(np.max(np.abs(z_fir - z_true))), "fir_z_sd": float(np.max(sd)),
           "fir_y_error": float(np.max(np.abs(y_fir - y_true))), "controller_map": []}
    for taps in TAPS:
        A = np.vstack([np.hstack([_toeplitz(t.r, taps), _toeplitz(t.y, taps), np.ones((t.r.size, 1))])[t.valid]
                       for t in ident.trials])
        b = np.concatenate([t.z[t.valid] for t in ident.trials])
        theta, *_ = np.linalg.lstsq(A, b, rcond=None)

        def predict(y: np.ndarray, taps: int = taps, theta: np.ndarray = theta) -> np.ndarray:
            return np.hstack([_toeplitz(base, taps), _toeplitz(y, taps), np.ones((base.size, 1))]) @ theta

        row["controller_map"].append({"taps": taps, "fit_residual": float(np.max(np.abs(A @ theta - b))),
                                      "z_error_true_y": float(np.max(np.abs(predict(y_true) - z_true))),
                                      "z_error_fir_y": float(np.max(np.abs(predict(y_fir) - z_true)))})
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(Path(__file__).with_name("controller_map.json")))
    args = ap.parse_args(argv)
    rows = [case(name, change) for name, change in CASES.items()]
    print("| case | FIR r->z error / sd [N m] | FIR y error [rad] | controller map, taps: z error with true y / "
          "with FIR y [N m] |")
    print("|---|---|---|---|")
    for r in rows:
        cm = "; ".join(f"{c['taps']}: {c['z_error_true_y']:.2e} / {c['z_error_fir_y']:.3g}"
                       for c in r["controller_map"])
        print(f"| {r['case']} | {r['fir_z_error']:.3g} / {r['fir_z_sd']:.3g} | {r['fir_y_error']:.2e} | {cm} |")
    Path(args.out).write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
