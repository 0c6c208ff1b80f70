"""A short soak (issue: robustness, point 4): 60 trials of ``tools/soak.py`` inside the suite.

No timing is asserted. Growth is checked where it cannot be flaky: the Python heap traced
by ``tracemalloc`` between trial 20 and trial 60 (bounded generously: 400 KB, where keeping
one trial record per trial would take about 20 KB per trial and the run itself keeps its
per-trial lists, about 0.4 KB per trial), and the counts of messages on the wire (exactly
one reference, one record and one learning status per trial, no input refusals: the soak
counts every other status as an input status, and the only others are the stall reports
that the supervisor's rule gives for the run's history, at the noise floor).
``make soak`` runs the 1,000-trial version and checks RSS and time per trial.
"""

from __future__ import annotations

import gc
import sys
import tracemalloc

import numpy as np

import ros_helpers
from ilc_qp_ros.design import build_design, build_supervisor
from ilc_qp_ros.settings import IlcSettings

sys.path.insert(0, str(ros_helpers.REPO / "tools"))
import soak  # noqa: E402

TRIALS = 60
LIMIT = 115.0
HEAP_GROWTH_BYTES = 400 * 1024


def test_sixty_trials_without_growth_of_the_python_heap_or_of_the_traffic():
    heap: dict[int, int] = {}

    def checkpoint(row: dict) -> None:
        gc.collect()
        heap[row["trial"]] = tracemalloc.get_traced_memory()[0]

    tracemalloc.start()
    try:
        res = soak.run_soak(TRIALS, every=20, on_checkpoint=checkpoint, print_rows=False)
    finally:
        tracemalloc.stop()
    assert not res.stalled, res.stalled
    assert len(res.update_ms) == TRIALS and res.nodes_ok and res.stop_reason.startswith("trial limit")
    grown = heap[TRIALS - 1] - heap[19]
    assert grown < HEAP_GROWTH_BYTES, f"the Python heap grew {grown / 1024:.1f} KB over {TRIALS - 20} trials: {heap}"
    # one of each per trial: nothing lost, nothing repeated, nothing refused; the other statuses
    # are the stall reports (start and end of each episode) of the node's rule for this history
    sup = build_supervisor(build_design(IlcSettings()), IlcSettings(**res.settings["ilc"]))
    verdicts = [sup.observe(j, x, np.zeros(1)) for j, x in enumerate(res.rms)]
    stall_reports = sum(v.new_stall or v.stall_over for v in verdicts)
    assert res.counts == {"references": TRIALS, "records": TRIALS, "diagnostics": TRIALS,
                          "input_statuses": stall_reports}, (res.counts, stall_reports)
    # learning converged (to the measurement-noise floor) and kept the limits all along
    assert res.rms[-1] <= 1e-3 * res.rms[0], res.rms
    assert res.max_predicted_torque <= LIMIT * (1 + 1e-9)
    assert res.max_applied_torque <= LIMIT * (1 + 1e-9)
    assert not soak.growth(res)  # the soak's own RSS criterion (time needs 300 trials)
