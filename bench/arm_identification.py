"""The two-link arm learnt with its identified model (issues 15, 16): the README's numbers.

In-process, the scenario's ILC settings (``ilc_qp_ros/config/two-link.yaml``) on a plant off its
model file by tens of percent (masses -20 %, upper arm -10 %, centres of mass -16 % / -15 %,
inertias -22 % / -36 %, friction +30 %), 12 trials each:

- identified: ``model_source: identified`` (one probe, the grey-box fit, ArmLearner on the
  identified arm); the base parameters' relative errors (equation-error start and final fit),
  the fit's simulations and wall time, each learning trial's torque prediction error;
- nominal: the file's model trusted as it is.

Per trial: kept-sample RMS error, clamped samples, peak applied torque per joint. Also the fit
from the probe's record alone with position-measurement noise (1e-5 and 1e-4 rad, seeded).

Run: ``.venv/bin/python bench/arm_identification.py`` (about a minute on a quiet machine);
writes ``bench/arm_identification.json`` and prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import yaml

from ilc_qp_ros import arm_identification as aid
from ilc_qp_ros.design import build_design
from ilc_qp_ros.settings import IlcSettings
from ilc_qp_ros_msgs_py.fields import unwrap_params_file
from sim_plant.arm import ArmPlant, load_params, simulate_arm

REPO = Path(__file__).resolve().parents[1]
SEARCH = (REPO / "ilc_qp_ros" / "config", REPO / "sim_plant" / "config")
TRIALS = 12
NOISE = (1e-5, 1e-4)


def off_nominal():
    arm = load_params(REPO / "sim_plant" / "config" / "two_link.yaml")
    m, length = (16.0, 8.0), (0.9, 0.8)
    inertia = (m[0] * length[0] ** 2 / 12 * 1.2, m[1] * length[1] ** 2 / 12 * 0.8)
    return arm, arm.replace(mass=m, length=length, com=(0.42, 0.34), inertia=inertia, b=(1.3, 0.65))


def run(model_source: str) -> dict:
    nominal, truth = off_nominal()
    values = unwrap_params_file(yaml.safe_load((REPO / "ilc_qp_ros" / "config" / "two-link.yaml").read_text()),
                                ValueError)
    values["model_source"] = model_source
    design = build_design(IlcSettings.from_mapping(values), search=SEARCH)
    learner = design.learner
    plant = ArmPlant(truth)
    r = learner.initial_reference()
    rows = []
    for j in range(TRIALS):
        trial = plant.run_trial(r)
        y = trial.measured[1:].reshape(-1)
        row = {"trial": j, "rms_kept": learner.rms_kept(learner.error(y)), "clamped": trial.saturated_samples,
               "peak_torque": np.max(np.abs(trial.applied_torque), axis=0).tolist()}
        t0 = time.perf_counter()
        if isinstance(learner, aid.IdentifiedArmLearner):
            r_next, result = learner.update(y, applied=trial.applied_torque)
            row["torque_prediction_error"] = learner.prediction_error.tolist() if j else None
        else:
            r_next, result = learner.update(y)
        row["update_s"] = time.perf_counter() - t0
        rows.append(row)
        if r_next is None:
            row["failed"] = result.message
            break
        r = r_next
    out = {"model_source": model_source, "trials": rows}
    if isinstance(learner, aid.IdentifiedArmLearner):
        out["probe"] = learner.probe.tolist()
        ident = learner.identification
        assert ident is not None
        beta = aid.base_parameters(truth)
        out.update(base_names=list(ident.names), base_true=beta.tolist(),
                   base_file_error=aid.relative_error(aid.base_parameters(nominal), beta).tolist(),
                   base_equation_error=aid.relative_error(ident.beta_equation, beta).tolist(),
                   base_error=aid.relative_error(ident.beta, beta).tolist(), simulations=ident.simulations,
                   identification_s=rows[0]["update_s"], refits=learner.refits)
    return out


def noisy(probe: np.ndarray) -> list[dict]:
    """The fit from the probe's record alone under position noise."""
    nominal, truth = off_nominal()
    rng = np.random.default_rng(0)
    out = []
    for sd in NOISE:
        r = probe.reshape(nominal.p, nominal.links)
        trial = simulate_arm(truth, r, noise=rng.normal(0.0, sd, (nominal.p + 1, nominal.links)))
        ident = aid.identify_arm(nominal, [aid.ArmRecord.checked(nominal, r, trial.measured, trial.applied_torque)])
        out.append({"noise_std": sd, "base_error": aid.relative_error(ident.beta, aid.base_parameters(truth)).tolist(),
                    "base_equation_error": aid.relative_error(ident.beta_equation, aid.base_parameters(truth)).tolist(),
                    "notes": ident.notes})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(Path(__file__).with_name("arm_identification.json")))
    args = ap.parse_args(argv)
    results = [run("identified"), run("nominal")]
    noise = noisy(np.asarray(results[0]["probe"]))
    load = os.getloadavg()
    for res in results:
        print(f"model_source {res['model_source']}:")
        print("| trial | rms kept [rad] | clamped | peak |u| [N m] |")
        print("|---|---|---|---|")
        for row in res["trials"]:
            print(f"| {row['trial']} | {row['rms_kept']:.3e} | {row['clamped']} | "
                  + " / ".join(f"{v:.4f}" for v in row["peak_torque"]) + " |")
    ident = results[0]
    columns = zip(ident["base_names"], ident["base_true"], ident["base_file_error"], ident["base_equation_error"],
                  ident["base_error"], strict=True)
    print("base parameters:", ", ".join(f"{n} {t:.6g} (file {f:.0%} off; start {e:.1e}, fit {g:.1e})"
                                        for n, t, f, e, g in columns))
    errs = [max(r["torque_prediction_error"]) for r in ident["trials"][1:]]
    print(f"identification: {ident['simulations']} simulations, {ident['identification_s']:.1f} s; refits "
          f"{ident['refits']}; learning trials' torque prediction error at most {max(errs):.2e} N m; "
          f"load average {load[0]:.2f}")
    for row in noise:
        print(f"probe alone, position noise {row['noise_std']:g} rad: base parameters off by "
              f"{min(row['base_error']):.2g}-{max(row['base_error']):.2g} (start {row['notes'][0]})")
    Path(args.out).write_text(json.dumps({"load_average": load, "runs": results, "noise": noise}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
