"""``model_source: identified`` through ROS.

1. The ILC node identifying a sim plant whose inertia is 1.2x and 0.8x its nominal model (the
   prior), on the wire: three probing trials well inside the actuator's linear range, the
   prediction errors on ``/diagnostics`` (checked against the model's prediction at
   publication and the plant's record), every learning reference's predicted torque inside the
   limits less its back-off, no clamped sample and no demanded torque past the limit after the
   probing phase, and within 10 learning trials the kept-sample error within 2x of the true
   constrained floor (from the true plant's exact lifted model by an independent solver).
2. ``make demo SCENARIO=identified`` (a plant off the model in five parameters): its report marks
   the identification trials; ``ilc_identify`` turns its bag, minus one trial, into a model file
   that the ILC loads as ``model_file`` and that predicts the held-out trial.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import yaml

import ros_helpers
from harness import LIMIT, P

REPO = ros_helpers.REPO
#: The plant of the demo scenario (sim_plant/config/identified.yaml): off the nominal model in five parameters.
OFF = {"I": 12.5, "b": 0.75, "tau": 0.026, "Kp": 800.0, "Kv": 0.168}
#: Identification trials, then learning trials (the issue's budget: at most 3, then 10).
PROBES, LEARNING = 3, 10
#: A floor below this is "about 0" (the plant tracks the trajectory within the limits); the target is then 2x it.
ABOUT_ZERO = 1e-8


def _kept_rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(e[1::2] ** 2)))


def _true_floor(plant: dict, y_star: np.ndarray) -> float:
    """min over r of the kept-sample RMS error with |Pz r + z_free| <= LIMIT, on the true plant's exact lifted
    model (``laws.constrained_floor``, one interior-point solve), its torque checked here."""
    from ilc_qp_ros.core.deletion import Deletion
    from ilc_qp_ros.core.laws import Limits, constrained_floor
    from ilc_qp_ros.core.lifting import lift
    from ilc_qp_ros.core.models import reference_loop

    model = lift(reference_loop(plant), P)
    rms, r = constrained_floor(model, Limits(-LIMIT, LIMIT), y_star, Deletion.every_other(P))
    assert np.max(np.abs(model.Pz @ r + model.z_free)) <= LIMIT * (1 + 1e-8)
    assert rms == pytest.approx(_kept_rms(y_star - model.predict(r)[0]), rel=1e-12)
    return rms


def _capture_predictions(ilc) -> dict[int, tuple]:
    """Per reference index, the learner's prediction (y, z, torque budget with the clamp back-off) when the node
    published it (the node observes trial k and publishes reference k + 1)."""
    learner = ilc.learner
    preds: dict[int, tuple] = {}

    def keep(index: int) -> None:
        pred = learner.prediction
        budget = None if pred.z is None else np.broadcast_to(np.asarray(pred.budget_z, float), pred.z.shape) \
            + learner.clamp_backoff
        preds[index] = (None if pred.y is None else pred.y.copy(), None if pred.z is None else pred.z.copy(),
                        budget, learner.phase)

    keep(0)
    observe = learner.observe

    def observed(*args, **kwargs):
        out = observe(*args, **kwargs)
        keep(ilc.index + 1)
        return out

    learner.observe = observed
    return preds


@pytest.mark.parametrize("inertia", [12.0, 8.0], ids=["inertia 1.2x", "inertia 0.8x"])
def test_the_node_identifies_a_mismatched_plant_keeps_the_limits_and_reaches_the_floor(loop_factory, inertia):
    trials = PROBES + LEARNING
    loop = loop_factory(ilc={"model_source": "identified", "max_trials": trials}, plant={"I": inertia})
    preds = _capture_predictions(loop.ilc)
    obs = loop.obs
    loop.spin(lambda: len({d.trial for d in obs.learning}) >= trials and obs.desired is not None,
              f"{trials} trials", 180.0)
    diags = sorted({d.trial: d for d in obs.learning}.values(), key=lambda d: d.trial)[:trials]
    assert [d.trial for d in diags] == list(range(trials))
    assert all(float(d.extra["sample_time"]) == 0.01 and d.extra["namespace"] == "/" for d in diags)
    assert [d.extra["phase"] for d in diags] == ["identification"] * PROBES + ["learning"] * LEARNING
    assert [d.qp_status for d in diags[:PROBES]] == ["probe", "probe", "identified"], [d.message for d in diags]
    assert "identified from 3 trials" in diags[PROBES - 1].message
    assert diags[PROBES - 1].extra["deletion"] == "every_other"  # the identified model's zero near -3.31
    records = {r.reference_index: r for r in obs.genuine_records()}
    assert sorted(records) == list(range(trials))

    # the prediction errors on /diagnostics: the record on the wire against the prediction at publication
    for d in diags:
        y_pred, z_pred, _, _ = preds[d.trial]
        rec = records[d.trial]
        if z_pred is None:
            continue
        ez = rec.applied_torque[1:, 0] - z_pred
        ey = rec.position[1:, 0] - y_pred
        assert float(d.extra["prediction_error_z_max"]) == pytest.approx(float(np.max(np.abs(ez))), rel=1e-12)
        assert float(d.extra["prediction_error_z_rms"]) == pytest.approx(float(np.sqrt(np.mean(ez**2))), rel=1e-12)
        assert float(d.extra["prediction_error_y_max"]) == pytest.approx(float(np.max(np.abs(ey))), rel=1e-12)
        assert float(d.extra["backoff"]) >= 0
    learning = diags[PROBES:]
    # the model learned the plant: its torque prediction error of the last trial is a small part of the limit
    assert float(learning[-1].extra["prediction_error_z_max"]) < 1e-3 * LIMIT

    # the probes stay well inside the actuator's linear range
    for k in range(PROBES):
        rec = records[k]
        assert np.max(np.abs(rec.demanded_torque)) < 0.5 * LIMIT and not rec.saturated.any()
    # guaranteed: every learning reference's torque, as the identified model predicts it, inside the limits less
    # its back-off; measured on this plant: no clamp and no demanded torque past the limit after the probes
    for k in range(PROBES, trials):
        _, z_pred, budget, phase = preds[k]
        assert phase == "learning"
        assert np.all(np.abs(z_pred) + budget <= LIMIT * (1 + 1e-9)), (k, float(np.max(np.abs(z_pred) + budget)))
        rec = records[k]
        assert not rec.saturated.any(), (k, int(np.count_nonzero(rec.saturated)))
        assert np.max(np.abs(rec.demanded_torque)) <= LIMIT * (1 + 1e-9)
        assert np.max(np.abs(rec.applied_torque)) <= LIMIT * (1 + 1e-9)

    # within 10 learning trials, within 2x of the true constrained floor (about 0 for the lighter plant)
    rms = [_kept_rms(obs.desired - records[k].position[1:, 0]) for k in range(PROBES, trials)]
    assert rms == pytest.approx([d.rms_error for d in learning], rel=1e-9)
    floor = _true_floor({"I": inertia}, obs.desired)
    target = 2.0 * max(floor, ABOUT_ZERO)
    print(f"\ninertia {inertia}: floor {floor:.4g} rad; kept RMS per learning trial "
          + " ".join(f"{x:.3g}" for x in rms))
    assert rms[-1] <= target, (rms, floor)
    assert (floor > ABOUT_ZERO) == (inertia > 10.0)  # the heavier plant cannot track the move within the limits
    # the supervisor saw the learning trials only, and stopped at the trial limit
    assert loop.ilc.supervisor.stopped.startswith("trial limit")
    assert len(loop.ilc.supervisor.history) == LEARNING


def _bag_trials(bag) -> dict[int, dict[str, np.ndarray]]:
    """Per reference index, the reference and the first record of it: the bag read with rosbags, the
    messages decoded by the topic contract."""
    from rosbags.highlevel import AnyReader

    from ilc_qp_ros_msgs_py import REFERENCE_TOPIC, TRIAL_RECORD_TOPIC, decode_reference, decode_trial_record, qualified

    from harness import as_float64_multiarray as message

    refs: dict[int, np.ndarray] = {}
    out: dict[int, dict[str, np.ndarray]] = {}
    with AnyReader([bag]) as reader:
        for conn, _, raw in reader.messages():
            if conn.topic == qualified(REFERENCE_TOPIC):
                ref = decode_reference(message(reader.deserialize(raw, conn.msgtype)))
                refs[ref.trial_index] = np.asarray(ref.values, float).reshape(-1)
            elif conn.topic == qualified(TRIAL_RECORD_TOPIC):
                rec = decode_trial_record(message(reader.deserialize(raw, conn.msgtype)))
                out.setdefault(rec.reference_index,
                               {"position": rec.position[:, 0], "applied": rec.applied_torque[:, 0]})
    for index, rec in out.items():
        rec["reference"] = refs[index]
    return out


def test_demo_identified_marks_the_identification_trials_and_ilc_identify_predicts_a_held_out_trial(tmp_path):
    env = ros_helpers.ros_env()
    proc = subprocess.run([sys.executable, str(REPO / "tools" / "demo.py"), "--scenario", "identified", "--out",
                           str(tmp_path)], capture_output=True, text=True, timeout=300, env=env, cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-2000:]
    out = tmp_path / "identified"
    rows = json.loads((out / "report" / "summary.json").read_text())
    assert len(rows) == 15
    assert [r["phase"] for r in rows] == ["identification"] * PROBES + ["learning"] * 12
    assert {"trial", "rms_error", "rms_error_all", "max_abs_torque", "max_abs_torque_demand", "saturated_samples",
            "qp_status", "qp_solve_ms", "qp_iterations", "source"} <= set(rows[0])
    assert all(r["saturated_samples"] == 0 for r in rows)
    for name in ("overview", "trajectories", "torque", "error"):
        assert (out / "report" / f"{name}.png").stat().st_size > 10_000

    # the bag, trial 1 (the second probe) held out -> a model file -> the ILC's model_file
    bag = out / "identified.mcap"
    held_out = 1
    used = [k for k in range(15) if k != held_out]
    model_file = tmp_path / "model.yaml"
    cli = subprocess.run([sys.executable, "-m", "ilc_qp_ros.identify", str(bag), "--output", str(model_file),
                          "--trials", *map(str, used)], capture_output=True, text=True, timeout=120, env=env, cwd=REPO)
    assert cli.returncode == 0, cli.stdout + cli.stderr
    assert "14 trials" in cli.stdout and "wrote" in cli.stdout, cli.stdout
    doc = yaml.safe_load(model_file.read_text())
    assert doc["p"] == P and doc["T"] == 0.01 and (doc["u_min"], doc["u_max"]) == (-LIMIT, LIMIT)
    assert held_out not in doc["identified_model"]["trials"]
    from ilc_qp_ros.report import read_bag

    joints = read_bag(bag).joint_names  # the torque channel is named after the bag's joint (not z0)
    assert joints and doc["identified_model"]["z_names"] == [f"u[{j}]" for j in joints], doc["identified_model"]
    from ilc_qp_ros.design import build_design
    from ilc_qp_ros.settings import IlcSettings

    design = build_design(IlcSettings(model_file=str(model_file)))
    trials = _bag_trials(bag)
    assert sorted(trials) == list(range(15))
    t = trials[held_out]
    y, z = design.model.predict(t["reference"])
    # relative to how far the held-out trial moved the signal from its reset value
    rel_y = np.max(np.abs(y - t["position"][1:])) / np.max(np.abs(t["position"][1:] - t["position"][0]))
    rel_z = np.max(np.abs(z - t["applied"][1:])) / np.max(np.abs(t["applied"][1:] - t["applied"][0]))
    print(f"\nheld-out trial {held_out}: relative prediction error y {rel_y:.2e}, z {rel_z:.2e}")
    assert rel_y < 1e-4 and rel_z < 1e-4, (rel_y, rel_z)
    # and the maps are the plant's (the demo's plant has no noise)
    from ilc_qp_ros.core.lifting import lift
    from ilc_qp_ros.core.models import reference_loop

    true = lift(reference_loop(OFF), P)
    for a in ("P", "Pz"):
        rel = np.linalg.norm(getattr(design.model, a) - getattr(true, a)) / np.linalg.norm(getattr(true, a))
        assert rel < 1e-3, (a, rel)
    bad = subprocess.run([sys.executable, "-m", "ilc_qp_ros.identify", str(tmp_path / "nothing.mcap"), "-o",
                          str(tmp_path / "x.yaml")], capture_output=True, text=True, timeout=60, env=env, cwd=REPO)
    assert bad.returncode == 1 and "error" in bad.stderr
