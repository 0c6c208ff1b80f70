"""Model mismatch (issue: robustness, point 3): the ILC's model differs from the plant.

What is guaranteed (README, "When the model is wrong"): every published reference keeps the
torque that the ILC's *model* predicts within the limits at the sample times (checked here
with an independent lifting of that model), and the plant's applied torque never exceeds
its physical limit. What is not: the torque the mismatched plant demands may exceed the
limits (its actuator then saturates), and the error may settle above zero.

Moderate mismatch (+20 % inertia and a 50 % slower actuator; a slower actuator alone) still
learns without diverging. Gross mismatch (the model's gain 5x the plant's, or its inertia
5x) makes the error grow trial after trial: the Supervisor stops learning after
``divergence_trials`` (3) growing trials with a clear message, and the best reference so
far is republished and run.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from harness import CONVERGED, LIMIT, predicted_peak


def _model_file(tmp_path: Path, params: dict) -> str:
    path = tmp_path / "model.yaml"
    path.write_text(yaml.safe_dump({"ilc_model": {"ros__parameters": {"I": 10.0, **params}}}))
    return str(path)


def _report(what: str, rms: list[float], demanded: list[float], peak: float) -> None:
    print(f"\n{what}: kept RMS per trial " + " ".join(f"{x:.3g}" for x in rms)
          + f"\n  model-predicted peak |u| {peak:.2f} N m; plant demanded peak per trial "
          + " ".join(f"{x:.0f}" for x in demanded))


@pytest.mark.parametrize("plant, floor", [
    ({"I": 12.0, "tau": 0.03}, 0.1),    # the time-optimal move is out of the heavier plant's reach
    ({"tau": 0.03}, CONVERGED),          # a slower actuator only: learns the move
], ids=["inertia+20%,tau0.03", "tau0.03"])
def test_moderate_mismatch_learns_without_diverging_and_the_model_limits_hold(loop_factory, plant, floor):
    trials = 14
    loop = loop_factory(ilc={"max_trials": trials}, plant=plant)
    loop.spin(lambda: loop.ilc.supervisor.stopped != "", f"{trials} trials", 60.0)
    assert loop.ilc.supervisor.stopped.startswith("trial limit"), loop.ilc.supervisor.stopped  # no divergence
    # the ILC may have learned from the last record before the observer's callback took it (a
    # full-suite run read 13 of 14): wait for the observer too
    loop.spin(lambda: len(loop.obs.rms_kept()) >= trials, "the observer has every trial's record", 10.0)
    recs = loop.obs.genuine_records()
    rms = loop.obs.rms_kept()
    demanded = [float(np.max(np.abs(r.demanded_torque))) for r in recs]
    peak = predicted_peak(loop.obs.references)
    _report(f"plant {plant}", rms, demanded, peak)
    assert len(rms) == trials
    assert rms[-1] <= floor * rms[0], rms
    assert rms[-1] <= (1 + 1e-3) * min(rms), f"the error grew back: {rms}"
    # guaranteed: the model's prediction of every published reference, and the applied torque
    assert peak <= LIMIT * (1 + 1e-9)
    assert all(np.max(np.abs(r.applied_torque)) <= LIMIT * (1 + 1e-9) for r in recs)
    # not guaranteed: the mismatched plant demands more than the limits
    assert max(demanded) > LIMIT
    assert loop.ilc.context.ok() and loop.plant.trials_run == trials
    assert "implausible" not in loop.ilc.refused  # a mismatched plant's records pass the plausibility check


@pytest.mark.parametrize("model, stop_by", [
    ({"Kp": 5000.0}, 12),   # the model's gain 5x the plant's
    ({"I": 50.0}, 10),      # the model's inertia 5x the plant's
], ids=["model_Kp_5x", "model_inertia_5x"])
def test_gross_mismatch_is_detected_as_divergence_and_the_best_reference_is_kept(loop_factory, tmp_path,
                                                                                 model, stop_by):
    loop = loop_factory(ilc={"model_file": _model_file(tmp_path, model)})
    ilc, obs = loop.ilc, loop.obs
    loop.spin(lambda: ilc.supervisor.stopped != "", "learning stopped", 60.0)
    sup = ilc.supervisor
    assert sup.diverged, sup.stopped
    stop = len(sup.history) - 1          # the trial at which it stopped
    assert stop < stop_by, sup.history
    h = sup.history
    assert all(h[i + 1] > h[i] for i in range(stop - 3, stop)), f"not growing 3 trials in a row: {h}"
    assert sup.best_rms == min(h) and sup.best_trial == int(np.argmin(h))
    # the message says what happened and what is kept
    loop.spin(lambda: obs.log_lines("ilc", "learning stopped: diverging"), "divergence logged")
    line = obs.log_lines("ilc", "learning stopped: diverging")[0]
    assert f"keeping the best reference, from trial {sup.best_trial}" in line, line
    loop.spin(lambda: any(d.extra.get("learning") == "stopped" for d in obs.learning), "stop in the diagnostics")
    final = next(d for d in obs.learning if d.extra.get("learning") == "stopped")
    assert final.level == 2 and "diverging" in final.message
    # the best reference is republished as the next trial, and the plant runs it
    loop.spin(lambda: stop + 1 in obs.references, "best reference republished")
    np.testing.assert_array_equal(obs.references[stop + 1], obs.references[sup.best_trial])
    loop.spin(lambda: stop + 1 in obs.rms_by_index(), "the plant ran the best reference")
    rms = obs.rms_by_index()
    assert rms[stop + 1] == pytest.approx(rms[sup.best_trial], rel=1e-9, abs=1e-12)  # deterministic plant
    assert rms[stop + 1] < rms[stop]
    loop.pause(0.3)
    assert max(obs.references) == stop + 1 and ilc.refused.get("stopped", 0) >= 1  # no more learning
    # guaranteed even so: every reference within the limits by the (wrong) model; applied within the limits
    params = {"I": 10.0, **model}
    peak = predicted_peak(obs.references, params)
    demanded = [float(np.max(np.abs(r.demanded_torque))) for r in obs.genuine_records()]
    _report(f"model {model}", list(rms.values()), demanded, peak)
    assert peak <= LIMIT * (1 + 1e-9)
    assert all(np.max(np.abs(r.applied_torque)) <= LIMIT * (1 + 1e-9) for r in obs.genuine_records())
    assert ilc.context.ok() and loop.plant.context.ok()
    assert "implausible" not in ilc.refused
