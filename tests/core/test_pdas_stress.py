"""The exact active-set backend (pdas) on cold, heavily constrained trials: converged, exact, no fallback.

The trials are bench/stress.py's (the benchmark runs 200 of them and records the counts in
bench/results.json): the reference loop on the sparse formulation, a fresh PDASSolver per
trial (no warm start), |u| <= 115 N m with a random torque-rate limit and a step bound that
binds, the first trial of a random desired trajectory that exceeds the torque limit on both
sides (its reference the projection onto the limits). Here the first trials of the same
seeded sequence, in bounded time.

Checked: every trial is solved by pdas itself (its seed backend, Clarabel, never used); the
step and multipliers satisfy the KKT conditions of the condensed QP built independently from
the dense lifted model (stationarity 1e-9, violation 1e-12, complementarity 1e-9, relative);
and the trials are as constrained as claimed (both torque limits, the rate limit and the step
bound active in most of them).
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
import stress  # noqa: E402

TRIALS = 12


def test_pdas_converges_on_cold_heavily_constrained_trials_without_fallback():
    res = stress.run(TRIALS, seed=1)
    summary = res.summary()
    assert res.trials == TRIALS
    assert res.ok == TRIALS, res.kkt_failures
    assert res.fallbacks == 0, f"seed backend used on trials {res.fallback_trials}"
    assert not res.kkt_failures, res.kkt_failures
    assert res.active["upper torque"] >= 0.8 * TRIALS and res.active["lower torque"] >= 0.8 * TRIALS, summary
    assert res.active["rate"] >= 0.8 * TRIALS and res.active["step"] >= 0.8 * TRIALS, summary


def test_the_condensed_kkt_check_detects_a_wrong_step():
    """The independent check is not vacuous: a step off by 1e-6 of its size fails it."""
    import numpy as np

    from ilc_qp_ros.core.laws import Limits, SparseQuadraticCostILC
    from ilc_qp_ros.core.models import reference_loop

    rng = np.random.default_rng(1)
    lifted: dict = {}
    tr = stress.make_trial(rng, lifted)
    lim = Limits(lower=-stress.LIMIT, upper=stress.LIMIT, rate_lower=-tr.rate, rate_upper=tr.rate,
                 step_bound=tr.step_bound)
    law = SparseQuadraticCostILC(reference_loop(), tr.p, s=tr.s, deletion="every_other", limits=lim, dt=0.01,
                                 solver="pdas")
    out = law.update(tr.e, tr.z)
    assert out.ok
    y = out.qp.y[law.n_eq:]
    assert stress.condensed_kkt(tr, lifted[tr.p], out.step, y, law.blocks) == ""
    bent = out.step * (1 + 1e-6 * np.sin(np.arange(tr.p)))
    assert stress.condensed_kkt(tr, lifted[tr.p], bent, y, law.blocks) != ""
