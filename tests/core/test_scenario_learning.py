"""Issue-level outcomes on the reference scenario, ROS-free: the core laws learning against
the sim_plant physics (continuous-time dynamics, clamped actuator), in-process.

Thresholds are those of the core issue: the unconstrained law overdrives the actuator
(Fig. 2 top); the constrained law stays within +/-115 N m at every sample of every trial and
cuts the kept-sample RMS error >= 1000-fold within 12 trials (Fig. 2 bottom); the infeasible
trajectory is adjusted, stays within limits and settles at a non-zero floor (Figs. 3-4); the
Section VI laws stay within limits and reduce the error trial by trial.
"""

from __future__ import annotations

from itertools import pairwise

import numpy as np
import pytest

from ilc_qp_ros.design import build_design
from ilc_qp_ros.settings import IlcSettings

from scenario import learn_on_the_plant

LIMIT = 115.0
#: The plant integrates the continuous lag; the QP rides the limit exactly, so a sample may
#: exceed it by rounding. 1e-9 of the limit is the core's stated tolerance.
TOL = LIMIT * 1e-9


def learn(trials: int, **settings):
    design = build_design(IlcSettings.from_mapping(settings))
    learner = design.learner
    log = []
    for trial in learn_on_the_plant(design, trials):
        res, e = trial.result, trial.error
        log.append(dict(rms=learner.rms_kept(e), rms_all=float(np.sqrt(np.mean(e**2))),
                        applied=res.peak_applied, demanded=res.peak_demanded, r=trial.reference.copy(),
                        saturated=res.saturated_samples))
        if trial.next_reference is not None:
            _, z_pred = learner.predict(trial.next_reference)
            log[-1]["predicted_next"] = float(np.max(np.abs(z_pred)))
    return design, log


def test_unconstrained_law_drives_the_demanded_torque_past_the_limit():
    _, log = learn(6, constrained=False)
    demanded = [t["demanded"] for t in log]
    # during learning (trials 1..), not only the initial command (trial 0 is r = y*)
    assert max(demanded[1:]) > LIMIT + 0.5, f"peak demanded torques {demanded}"
    assert max(t["saturated"] for t in log) > 0, "the overdriven actuator must clamp"
    assert all(t["applied"] <= LIMIT + TOL for t in log), "the physical actuator never exceeds its limit"


def test_constrained_quadratic_cost_stays_within_limits_and_cuts_error_1000_fold():
    design, log = learn(12)
    assert design.learner.projection is not None and design.learner.projection.adjusted
    for j, t in enumerate(log):
        assert t["applied"] <= LIMIT + TOL, f"trial {j}: applied {t['applied']}"
        assert t["demanded"] <= LIMIT + TOL, f"trial {j}: demanded {t['demanded']}"
        assert t.get("predicted_next", 0.0) <= LIMIT + TOL
        assert t["saturated"] == 0, f"trial {j}: the actuator clamped in {t['saturated']} samples"
    ratio = log[-1]["rms"] / log[0]["rms"]
    assert ratio <= 1e-3, f"RMS at kept samples fell only {1 / ratio:.0f}-fold: {[t['rms'] for t in log]}"


def test_infeasible_trajectory_is_adjusted_and_settles_at_a_floor():
    design, log = learn(10, **{"trajectory.peak_torque": 140.0})
    proj = design.learner.projection
    assert proj.adjusted and proj.desired_violation > 0.1, "the 140 N m trajectory must need adjusting"
    assert abs(design.trajectory.peak_torque() - 140.0) < 1.0
    for j, t in enumerate(log):
        assert t["applied"] <= LIMIT + TOL and t["demanded"] <= LIMIT + TOL, f"trial {j}: {t}"
    rms = [t["rms"] for t in log]
    assert rms[-1] > 1e-3, f"an infeasible trajectory cannot be tracked exactly: floor {rms[-1]}"
    assert rms[-1] <= rms[1] * (1 + 1e-6), f"floor {rms[-1]} above the error after the second trial {rms[1]}"


@pytest.mark.parametrize("law", ["contraction", "isometry"])
@pytest.mark.parametrize("form", ["one_qp", "sequential"])
def test_section_vi_laws_with_limits_reduce_the_error_every_trial(law, form):
    _, log = learn(8, law=law, form=form)
    rms = [t["rms"] for t in log]
    for j, t in enumerate(log):
        assert t["applied"] <= LIMIT + TOL and t["demanded"] <= LIMIT + TOL, f"trial {j}: {t}"
    assert all(b <= a * (1 + 1e-9) for a, b in pairwise(rms)), f"error not decreasing: {rms}"
    assert rms[-1] < rms[0], rms
