"""The defaults, measured: the weight s, the scenarios' settings, and the core matching the node.

``make demo`` (the feasible scenario, ``ilc_qp_ros/config/feasible.yaml``) must cut the
kept-sample RMS error at least 1e6-fold by trial 3, every step accurate, the torque never past
the limits. Why s = 1e-6 (README, "Choices made, and why"): it is about sigma_min(P_D)^2 of
this project's reference scenario (1.14e-6), so P_D's slowest direction learns by a factor
s / (s + sigma_min^2) = 0.47 a trial and every other direction faster, while
H = sI + P_D'P_D stays conditioned well enough (4.9e5) for DAQP's own answers to pass the
acceptance rule in all but the first trial; at s = 1e-8 they are refined in nearly every trial.
Each claim is measured here in-process: the core design against the sim_plant physics, every
step against an independent exact solve (``test_qp_accuracy.exact_qp``).
"""

from __future__ import annotations

import inspect
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla
import yaml
from oracle_qp import EPS, exact_qp

from ilc_qp_ros.core.laws import (
    ContractionMappingILC,
    PartialIsometryILC,
    QuadraticCostILC,
    SparseQuadraticCostILC,
    project_feasible,
)
from ilc_qp_ros.core.learner import IterativeLearner
from ilc_qp_ros.design import build_design
from ilc_qp_ros.settings import DEFAULT_S, IlcSettings
from sim_plant.params import PlantParams
from sim_plant.physics import Plant

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "ilc_qp_ros" / "config"
LIMIT = 115.0


def scenario_settings(name: str, **changes) -> IlcSettings:
    doc = yaml.safe_load((CONFIG / f"{name}.yaml").read_text())["/**/ilc"]["ros__parameters"]
    return IlcSettings.from_mapping({**doc, **changes})


def learn(settings: IlcSettings, trials: int, exact: bool = False) -> list[dict]:
    """Trials against the plant physics; per trial the kept and all-sample RMS error, the torque,
    the update's status, whether DAQP's answer was refined, and (``exact``) the step's distance
    to an independent exact solve of the same QP relative to 100 eps kappa(H)."""
    design = build_design(settings)
    learner = design.learner
    plant = Plant(PlantParams())
    r = learner.initial_reference()
    P_D, Pz = design.model.P[1::2], design.model.Pz
    p = design.p
    H = P_D.T @ P_D + settings.s * np.eye(p)
    kappa = np.linalg.cond(H)
    sb = settings.step_bound
    A = np.vstack([Pz] + ([np.eye(p)] if sb else []))
    out = []
    for _ in range(trials):
        res = plant.run_trial(r)
        y, z = res.measured[1:], res.demanded_torque[1:]
        e = learner.error(y)
        row = dict(rms=learner.rms_kept(e), rms_all=float(np.sqrt(np.mean(e ** 2))), applied=res.peak_applied,
                   demanded=res.peak_demanded, saturated=res.saturated_samples)
        r_next, result = learner.update(y, None)          # torque_base model, the node's default
        row.update(ok=result.ok, status=str(result.status), refined=bool(result.qp and result.qp.info.get("refined")),
                   last_set=bool(result.qp and result.qp.info.get("last_active_set")))
        if exact and result.ok:
            l = np.concatenate([-LIMIT - z] + ([np.full(p, -sb)] if sb else []))
            u = np.concatenate([LIMIT - z] + ([np.full(p, sb)] if sb else []))
            x, _ = exact_qp(H, -P_D.T @ e[1::2], A, l, u)
            row["step_error"] = float(np.max(np.abs(result.step - x)) / np.max(np.abs(x))) / (100 * EPS * kappa)
        out.append(row)
        if r_next is not None:
            r = r_next
    return out


def test_make_demo_cuts_the_error_a_million_fold_by_trial_3_with_exact_steps_within_the_limits():
    settings = scenario_settings("feasible")
    assert settings.s == DEFAULT_S == IlcSettings().s and settings.step_bound == 1.0
    log = learn(settings, 4, exact=True)
    rms = [t["rms"] for t in log]
    assert rms[3] <= 1e-6 * rms[0], rms                        # measured: 5.2e-8 / 0.363 = 1.4e-7
    for j, t in enumerate(log):
        assert t["ok"] and t["status"] == "ok", (j, t)
        assert t["step_error"] <= 1.0, (j, t)                  # within 100 eps kappa of the exact step
        assert t["applied"] <= LIMIT * (1 + 1e-9) and t["demanded"] <= LIMIT * (1 + 1e-9) and t["saturated"] == 0


def test_why_s_1e_6_the_slowest_direction_of_p_d_learns_by_s_over_s_plus_sigma_min_squared():
    settings = scenario_settings("feasible")
    design = build_design(settings)
    sv = sla.svdvals(design.model.P[1::2])
    s = settings.s
    assert sv[-1] ** 2 == pytest.approx(1.14e-6, rel=1e-2)    # this project's scenario, not a number of the paper
    rate = s / (s + sv[-1] ** 2)                                # 0.468
    assert (s + sv[0] ** 2) / s == pytest.approx(4.9e5, rel=1e-2)
    rms = [t["rms"] for t in learn(settings, 10)]
    measured = np.array(rms[5:10]) / np.array(rms[4:9])        # measured 0.47-0.51 a trial
    assert np.all(np.abs(measured / rate - 1) < 0.12), (measured, rate)


@pytest.mark.parametrize("s, min_share, max_share", [(1e-4, 0.0, 0.0), (1e-6, 0.0, 0.5), (1e-8, 0.75, 1.0)])
def test_refinements_of_daqps_answers_per_weight(s, min_share, max_share):
    """Of the trials DAQP answers (the others are answered exactly from the last trial's active
    rows), the share whose answer needs refining by an exact KKT solve grows as s shrinks: none at
    s = 1e-4; at the default only the first trial's (many rows entering the active set at once),
    measured 1 of 3; at s = 1e-8 nearly every one (measured 7 of 8)."""
    log = learn(scenario_settings("feasible", s=s), 15)
    assert all(t["ok"] for t in log[:-1]), log
    daqps = [t for t in log if not t["last_set"]]
    refined = sum(t["refined"] for t in daqps)
    assert not any(t["refined"] for t in log if t["last_set"])
    assert len(daqps) >= 2 and min_share * len(daqps) <= refined <= max_share * len(daqps), \
        [(t["refined"], t["last_set"]) for t in log]
    if s == DEFAULT_S:
        assert log[0]["refined"] and refined == 1


def test_the_infeasible_scenario_at_the_default_needs_no_refinement():
    """With the former default s = 1e-4 DAQP's answers on the infeasible scenario are inaccurate in
    most trials (measured with this scenario's file: 14 of 15 refined when DAQP is asked every trial,
    the update then taking 150 ms median and up to 0.66 s); the default backend now asks DAQP only
    when the last trial's active rows do not give the optimum, and those trials are answered
    exactly from them instead. At 1e-6 no answer needs refining."""
    log = learn(scenario_settings("infeasible", s=DEFAULT_S), 15)
    assert all(t["ok"] for t in log[:-1])
    assert not any(t["refined"] for t in log), [t["refined"] for t in log]
    assert log[-1]["rms"] == pytest.approx(0.02483, rel=1e-3)
    log = learn(scenario_settings("infeasible", s=1e-4), 15)
    assert all(t["ok"] for t in log[:-1])
    not_daqps_own = sum(t["refined"] or t["last_set"] for t in log)
    assert 10 <= not_daqps_own <= 15, [(t["refined"], t["last_set"]) for t in log]
    assert log[-1]["rms"] == pytest.approx(0.02483, rel=1e-3)


def test_the_all_sample_error_is_bounded_by_the_deleted_samples():
    """The kept samples go to ~2e-10 rad; all samples settle at 2.29e-6 rad RMS. The steps never
    see the deleted samples: what the first command gets wrong in the null space of P_D (the
    directions only the deleted samples see) is never corrected. Predicted from that null-space
    component of (ideal command - first command) alone: 2.30e-6 rad."""
    settings = scenario_settings("feasible")
    design = build_design(settings)
    P = design.model.P
    r0 = design.learner.initial_reference()
    ideal = design.trajectory.ideal_reference(1000.0, 0.14)     # reproduces y* exactly (no limit broken)
    assert np.max(np.abs(P @ ideal + design.model.y_free - design.learner.y_desired)) < 1e-12
    N = sla.null_space(P[1::2])
    odd = (P @ (N @ (N.T @ (ideal - r0))))[0::2]                # its effect on the deleted samples
    predicted = float(np.sqrt(np.mean(odd ** 2) / 2))
    log = learn(settings, 15)
    assert log[-2]["rms"] < 1e-9
    assert log[-2]["rms_all"] == pytest.approx(predicted, rel=2e-2), (log[-2]["rms_all"], predicted)


def _default(fn, name):
    return inspect.signature(fn).parameters[name].default


def test_core_defaults_match_the_nodes():
    node = IlcSettings()
    for fn in (QuadraticCostILC, SparseQuadraticCostILC, ContractionMappingILC, PartialIsometryILC, project_feasible):
        assert _default(fn, "solver") == node.solver == "auto", fn
    for cls in (ContractionMappingILC, PartialIsometryILC):
        assert _default(cls, "form") == node.form == "one_qp"
    assert _default(IterativeLearner, "initial_command") == node.initial_command == "closest"
    # the scenario files keep the node's defaults except where they say otherwise
    for name in ("feasible", "feasible-unconstrained", "infeasible"):
        assert scenario_settings(name).s == node.s
    assert scenario_settings("infeasible").initial_command == "paper"
