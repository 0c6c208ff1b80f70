"""Long trials with the sparse formulation (issue 6): ilc_node at p = 2,500 and p = 10,000.

The sparse design must give the condensed design's steps (an independent formulation of the
same QP, Eqs. 16-17 / 28-29), keep the model-predicted torque within the limits, build at
p = 10,000 without any dense p x p array, and learn over ROS.
"""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
import yaml

from ilc_qp_ros.core.lifting import lift
from ilc_qp_ros.core.models import reference_loop
from ilc_qp_ros.design import build_design
from ilc_qp_ros.settings import IlcSettings, SettingsError

LIMIT = 115.0


def model_file(tmp_path, p: int) -> str:
    f = tmp_path / f"model_{p}.yaml"
    f.write_text(yaml.safe_dump({"p": p}))
    return str(f)


@pytest.mark.parametrize("peak", [0.0, 140.0])
def test_sparse_design_gives_the_condensed_steps(tmp_path, peak):
    """p = 400, the paper's trajectory (feasible, and scaled to the infeasible 140 N m peak).

    Tolerance: the initial references agree to 1e-9 relative; each of the first two steps to
    1e-6 of the largest first-step entry. The learners run on the model's own prediction
    (an independent dense lifting checks the sparse design's limits).
    """
    mf = model_file(tmp_path, 400)
    a = build_design(IlcSettings(model_file=mf, formulation="condensed", trajectory__peak_torque=peak))
    b = build_design(IlcSettings(model_file=mf, formulation="sparse", trajectory__peak_torque=peak))
    assert a.formulation == "condensed" and b.formulation == "sparse"
    assert not hasattr(b.model, "P")
    la, lb = a.learner, b.learner
    scale_r = np.max(np.abs(la.reference))
    assert np.max(np.abs(la.reference - lb.reference)) <= 1e-9 * scale_r
    assert la.projection.adjusted == lb.projection.adjusted
    dense = lift(reference_loop({}), 400)
    scale_step = None
    for _ in range(2):
        ya, za = la.predict()
        yb, zb = lb.predict()
        np.testing.assert_allclose(yb, ya, rtol=0, atol=1e-9 * np.max(np.abs(ya)))
        ra, resa = la.update(ya, za)
        rb, resb = lb.update(yb, zb)
        assert resa.ok and resb.ok, (resa.message, resb.message)
        assert resb.status in ("ok", "ok_shrunk")
        scale_step = scale_step or np.max(np.abs(resa.step))
        assert np.max(np.abs(resa.step - resb.step)) <= 1e-6 * scale_step
        assert np.max(np.abs(dense.Pz @ rb + dense.z_free)) <= LIMIT * (1 + 1e-9)


def test_formulation_auto_and_refusals(tmp_path):
    small, big = model_file(tmp_path, 200), model_file(tmp_path, 2001)   # auto: condensed up to p = 2000
    assert build_design(IlcSettings(model_file=small, trajectory__kind="min_jerk")).formulation == "condensed"
    assert build_design(IlcSettings(model_file=big, trajectory__kind="min_jerk")).formulation == "sparse"
    with pytest.raises(SettingsError, match="formulation"):
        IlcSettings(formulation="sparse", law="contraction").validate()
    with pytest.raises(SettingsError, match="formulation"):
        build_design(IlcSettings(model_file=big, law="isometry", trajectory__kind="min_jerk"))
    with pytest.raises(SettingsError, match="trajectory.kind"):
        build_design(IlcSettings(model_file=big))          # optimal_rotation: dense (p, 3, p)


def test_p_10000_design_builds_without_dense_matrices(tmp_path):
    """A dense p x p float64 array alone is 800 MB at p = 10,000: the peak stays far below."""
    mf = model_file(tmp_path, 10_000)
    tracemalloc.start()
    try:
        d = build_design(IlcSettings(model_file=mf, trajectory__kind="min_jerk"))
        y, z = d.learner.predict()
        r, res = d.learner.update(y + 1e-3 * np.sin(np.arange(10_000) / 50.0), z)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert d.formulation == "sparse" and d.p == 10_000
    assert res.ok, res.message
    assert peak < 200e6, f"peak {peak / 1e6:.0f} MB"
    assert np.max(np.abs(d.learner.predict(r)[1])) <= LIMIT * (1 + 1e-9)


def test_node_learns_at_p_2500_over_ros(ros_context, tmp_path):
    """ilc_node (sparse) and sim_plant at p = 2,500 in one process: 3 trials, error falls, limits hold."""
    from rclpy.parameter import Parameter

    from harness import run_loop

    p = 2500
    ilc, plant, wire, result = run_loop(
        ros_context, 3,
        ilc_params=[Parameter("model_file", value=model_file(tmp_path, p)),
                    Parameter("trajectory.kind", value="min_jerk")],
        plant_params=[Parameter("p", value=p), Parameter("real_time_factor", value=0.0)], timeout_s=60.0)
    assert result, str(result)
    assert ilc.design.formulation == "sparse" and ilc.p == p and wire.desired.size == p
    rms = wire.rms_kept()
    assert rms[2] < 0.1 * rms[0], rms
    sd = ilc.design.model
    for r in wire.references.values():
        assert np.max(np.abs(sd.predict(r)[1])) <= LIMIT * (1 + 1e-9)
    for rec in wire.records:
        assert np.max(np.abs(rec.applied_torque)) <= LIMIT * (1 + 1e-9)
