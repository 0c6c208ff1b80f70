"""The estimator of the identified mode (``core.identification``), checked against independent computations.

The data come from the simulated plant (``sim_plant.physics``: continuous-time dynamics
integrated on their own), the truth from the oracle of ``tests/scenario.py`` (the loop
written from its equations, lifted by a plain loop) or from a direct solve of the same
least-squares problem; the sampled zeros from scipy's own zero computation.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.signal
import yaml

from ilc_qp_ros.core import identification as I
from ilc_qp_ros.core.lifting import lift
from ilc_qp_ros.core.models import reference_loop
from sim_plant.params import PlantParams
from sim_plant.physics import simulate_trial

import scenario

P = scenario.P


def _rel(a, b):
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(b))


def _probes(y_star, gains=(0.1, 0.2, 0.3), seed=0):
    shapes = I.probe_shapes(y_star, P, 1, len(gains), excitation=0.05, seed=seed)
    return [y_star[0] + g * (s - y_star[0]) for g, s in zip(gains, shapes, strict=True)]


def _identify(params: PlantParams, refs, prior=None, noise=None, seed=1):
    ident = I.LiftedIdentifier(P, 1, 1, 1, prior=prior, dt=params.T)
    rng = np.random.default_rng(seed)
    for r in refs:
        res = simulate_trial(params, r, noise=None if noise is None else rng.normal(0, noise, P + 1))
        ident.add(ident.check(r, res.measured[1:], res.applied_torque[1:]))
    hypers = ident.fit()
    return ident, hypers


# ----------------------------------------------------------------------------- the maps


def test_three_probing_trials_give_the_exact_lifted_maps_of_the_reference_loop(reference_trajectory):
    y_star = np.asarray(reference_trajectory.y_desired())
    ident, hypers = _identify(PlantParams(), _probes(y_star))
    model = ident.model()
    oracle = scenario.reference_model(P)   # the loop from its equations, lifted by a plain loop
    assert _rel(model.P, oracle.P) < 1e-4
    assert _rel(model.Pz, oracle.Pz) < 1e-4
    assert np.max(np.abs(model.y_free)) < 1e-6 and np.max(np.abs(model.z_free)) < 1e-3  # at rest, no disturbance
    # the torque of the first command (a motion 3x the probes') predicted to 1e-4 of the limit
    z_true = oracle.Pz @ y_star + oracle.z_free
    assert np.max(np.abs(model.predict(y_star)[1] - z_true)) < 1e-4 * scenario.LIMIT
    assert all(h.sigma > 0 and 0 < h.lam < 1 for h in hypers)


def test_a_pd_loop_whose_reset_depends_on_r0_is_identified_with_its_column_0(reference_trajectory):
    """PD with e(-1) = e(0): the column of r(0) is not the Toeplitz one; the structure has it on its own."""
    y_star = np.asarray(reference_trajectory.y_desired())
    params = PlantParams(controller="pd", Kd=140.0)
    true = lift(reference_loop({"controller": "pd", "Kd": 140.0}), P)
    h, c = I.markov_of(true.P, P, 1, 1, P)
    assert np.max(np.abs(c)) > 0.1 * np.max(np.abs(h))  # a column 0 far from Toeplitz
    ident, _ = _identify(params, _probes(y_star, gains=(0.03, 0.06, 0.09)))
    model = ident.model()
    assert _rel(model.P, true.P) < 1e-3 and _rel(model.Pz, true.Pz) < 1e-3
    assert _rel(model.P[:, 0], true.P[:, 0]) < 1e-3


def test_a_nominal_prior_that_is_wrong_is_overruled_by_the_data(reference_trajectory):
    y_star = np.asarray(reference_trajectory.y_desired())
    nominal = lift(reference_loop({}), P)
    params = PlantParams(I=13.0, Kp=700.0)
    ident, _ = _identify(params, _probes(y_star), prior=nominal)
    true = lift(reference_loop({"I": 13.0, "Kp": 700.0}), P)
    assert _rel(nominal.P, true.P) > 0.1 and _rel(nominal.Pz, true.Pz) > 0.1
    model = ident.model()
    assert _rel(model.P, true.P) < 5e-3 and _rel(model.Pz, true.Pz) < 5e-3
    z_true = true.Pz @ y_star + true.z_free
    assert np.max(np.abs(model.predict(y_star)[1] - z_true)) < 1e-3 * scenario.LIMIT


def test_noise_level_is_estimated_by_the_marginal_likelihood(reference_trajectory):
    """Position noise of 1e-4 rad: the fitted sigma of y is that noise (within 30 %)."""
    y_star = np.asarray(reference_trajectory.y_desired())
    _, hypers = _identify(PlantParams(), _probes(y_star, gains=(0.2, 0.4, 0.6)), noise=1e-4)
    assert 0.7e-4 < hypers[0].sigma < 1.3e-4, hypers[0]


def test_markov_parameters_and_the_lifted_map_round_trip():
    true = lift(reference_loop({"controller": "pid", "Kd": 140.0, "Ki": 2000.0}), 40)
    h, c = I.markov_of(true.P, 40, 1, 1, 40)
    assert np.array_equal(I.lifted_from_markov(h, c, 40), true.P)
    Pm = np.random.default_rng(0).standard_normal((40 * 2, 40 * 3))  # MIMO shapes: time-major blocks
    H = np.random.default_rng(1).standard_normal((40, 2, 3))
    from ilc_qp_ros.core.lifting import toeplitz

    T = toeplitz(H)
    h2, c2 = I.markov_of(T, 40, 2, 3, 40)
    assert np.allclose(I.lifted_from_markov(h2, c2, 40), T, rtol=0, atol=0)
    del Pm


# ----------------------------------------------------------------------------- the numerics


def test_tc_kernel_factors_are_exact():
    for lam in (0.3, 0.9, 0.99):
        K = I.tc_kernel(12, 2.5, lam)
        R, U = I._tc_factors(12, 2.5, lam)
        assert np.allclose(U @ U.T, K, rtol=1e-13, atol=1e-15)
        assert np.allclose(R.T @ R @ K, np.eye(12), rtol=0, atol=1e-8)


def test_square_root_posterior_equals_the_regularised_least_squares_solution():
    """measure(): the SRIF mean equals the normal-equations solution of the same Bayesian problem;
    drift(): its covariance grows by exactly Q."""
    rng = np.random.default_rng(4)
    s = I.MapStructure(p=10, m=1, L=10)
    hyp = I.Hyperparameters(beta=0.7, lam=0.8, sigma=0.05)
    mean = rng.standard_normal(s.n)
    post = I.ChannelPosterior(s, mean, hyp, free_sd=3.0)
    S0 = post.prior_sqrt @ post.prior_sqrt.T
    Phis, ds = [], []
    for _ in range(3):
        r = rng.standard_normal(10)
        Phi = s.regressor(r)
        d = rng.standard_normal(10)
        post.measure(Phi, d)
        Phis.append(Phi)
        ds.append(d)
    A, d = np.vstack(Phis), np.concatenate(ds)
    Info = np.linalg.inv(S0) + A.T @ A / hyp.sigma**2
    direct = np.linalg.solve(Info, np.linalg.solve(S0, mean) + A.T @ d / hyp.sigma**2)
    assert np.allclose(post.mean(), direct, rtol=1e-9, atol=1e-9)
    S = np.linalg.inv(post.R.T @ post.R)
    post.drift(0.3, 0.2)
    Q = np.zeros_like(S0)
    Q[:s.n_map, :s.n_map] = 0.3 * S0[:s.n_map, :s.n_map]
    Q[s.n_map:, s.n_map:] = 0.2**2 * np.eye(s.p)
    assert np.allclose(np.linalg.inv(post.R.T @ post.R), S + Q, rtol=1e-8, atol=1e-10)
    assert np.allclose(post.mean(), direct, rtol=1e-9, atol=1e-9)  # a random walk does not move the mean


def test_the_change_detector_accepts_data_from_the_posterior_and_refuses_a_shift():
    """consistent(): rows drawn from the posterior predictive pass the chi-square test, the same rows shifted
    by 20 predictive standard deviations do not."""
    rng = np.random.default_rng(5)
    s = I.MapStructure(p=10, m=1, L=10)
    hyp = I.Hyperparameters(beta=0.7, lam=0.8, sigma=0.05)
    post = I.ChannelPosterior(s, rng.standard_normal(s.n), hyp, free_sd=3.0)
    for _ in range(3):
        r = rng.standard_normal(10)
        post.measure(s.regressor(r), rng.standard_normal(10))
    cov = np.linalg.inv(post.R.T @ post.R)
    Phi = s.regressor(rng.standard_normal(10))
    accepted = 0
    for _ in range(20):
        theta = rng.multivariate_normal(post.mean(), cov)
        accepted += post.consistent(Phi, Phi @ theta + rng.normal(0, hyp.sigma, 10))
    assert accepted >= 18
    sd = np.sqrt(post.predictive_sd(Phi) ** 2 + hyp.sigma**2)
    assert not post.consistent(Phi, Phi @ post.mean() + 20.0 * sd)


def test_the_forgetting_rule_drifts_only_when_a_trial_disagrees_with_the_model(reference_trajectory):
    """refine(): a learning trial of the identified linear plant adds information without a drift (the
    prediction sharpens); a trial of a plant with gravity on is a change: the random walk applies."""
    y_star = np.asarray(reference_trajectory.y_desired())
    params = PlantParams()
    ident, _ = _identify(params, _probes(y_star))
    r = y_star[0] + 0.5 * (y_star - y_star[0])
    Phi = ident.structure.regressor(r)
    sd0 = ident.channels[1].predictive_sd(Phi)
    res = simulate_trial(params, r)
    model = ident.model()
    change = np.abs(np.concatenate([model.predict(r)[0] - model.predict(_probes(y_star)[-1])[0],
                                    model.predict(r)[1] - model.predict(_probes(y_star)[-1])[1]])).reshape(2, -1)
    ident.refine(ident.check(r, res.measured[1:], res.applied_torque[1:]), change.max(axis=1), 100.0)
    assert ident.refinements == 1 and ident.drifts == 0
    assert np.all(ident.channels[1].predictive_sd(Phi) <= sd0 * (1 + 1e-9))
    changed = simulate_trial(params.replace(gravity_torque=30.0), r)
    ident.refine(ident.check(r, changed.measured[1:], changed.applied_torque[1:]), change.max(axis=1), 100.0)
    assert ident.refinements == 2 and ident.drifts == 1
    # Coulomb friction: the identification data fit a linear loop only to a noise level far above the detector's
    # precision (LINEAR_SIGMA): every refinement drifts, a consistent trial too
    rough_plant = params.replace(coulomb_friction=5.0)
    rough, hypers = _identify(rough_plant, _probes(y_star))
    assert hypers[1].sigma > I.LINEAR_SIGMA * rough.data_scale(1)
    res = simulate_trial(rough_plant, r)
    rough.refine(rough.check(r, res.measured[1:], res.applied_torque[1:]), change.max(axis=1), 100.0)
    assert rough.refinements == 1 and rough.drifts == 1


def test_regressor_reproduces_the_lifted_model():
    true = lift(reference_loop({"controller": "pd", "Kd": 140.0}), 30)
    s = I.MapStructure(30, 1, 30)
    h, c = I.markov_of(true.P, 30, 1, 1, 30)
    r = np.random.default_rng(2).standard_normal(30)
    theta = s.join(h[0], c[0], true.y_free)
    assert np.allclose(s.regressor(r) @ theta, true.P @ r + true.y_free, rtol=1e-12, atol=1e-14)


def test_clamped_rows_from_flags_and_from_the_applied_torque():
    p = 10
    flags = np.zeros(p + 1, dtype=bool)
    flags[4] = True  # the interval (3, 4]: sample 4 is clamped, lifted row 3 (offset 1)
    applied = np.zeros((p + 1, 1))
    rows = I.clamped_rows(p, 1, flags, applied, (-1.0, 1.0))
    assert np.flatnonzero(rows).tolist() == [3]
    assert I.rows_before_first(rows).tolist() == [True] * 3 + [False] * 7
    applied[6] = 1.0  # no flags (a robot's record): a torque at the limit counts as clamped
    assert np.flatnonzero(I.clamped_rows(p, 1, None, applied, (-1.0, 1.0))).tolist() == [5]
    assert not I.clamped_rows(p, 1, None, 0.5 * applied, (-1.0, 1.0)).any()


def test_bad_trial_data_is_refused():
    ident = I.LiftedIdentifier(10, 1, 1, 1)
    with pytest.raises(I.IdentificationError, match="non-finite"):
        ident.check(np.zeros(10), np.r_[np.zeros(9), np.nan], np.zeros(10))
    with pytest.raises(I.IdentificationError, match="expected 10"):
        ident.check(np.zeros(10), np.zeros(9), np.zeros(10))
    with pytest.raises(I.IdentificationError, match="at least 2"):
        ident.add(ident.check(np.ones(10), np.ones(10), np.ones(10)))
        ident.fit()


# ----------------------------------------------------------------------------- sampled zeros


def _scipy_zeros(A, B, C):
    z, _, _ = scipy.signal.ss2zpk(A, B, C, np.zeros((1, 1)))
    return np.sort_complex(z[np.isfinite(z)])


@pytest.mark.parametrize("params", [{}, {"controller": "pid", "Kd": 140.0, "Ki": 2000.0}], ids=["p_rate", "pid"])
def test_the_realisation_of_the_markov_parameters_has_the_loops_sampled_zeros(params):
    loop = reference_loop(params)
    true = lift(loop, P)
    h, _ = I.markov_of(true.P, P, 1, 1, P)
    real = I.realize(np.moveaxis(h, 2, 0)[:-1], 0.01, rtol=1e-9)  # h[p-1] is only defined with column 0
    s = loop.y_system
    expected = _scipy_zeros(s.A, s.B[:, :1], s.C)
    outside = expected[np.abs(expected) > 1.001]
    assert outside.size == 1 and abs(outside[0] + 3.31) < 0.01  # the sampled zero of Sec. II.D
    assert real.outside.size == 1 and abs(real.outside[0] - outside[0]) < 1e-6 * abs(outside[0])
    assert real.fit <= 1e-9


def test_identified_zeros_from_noise_free_trials(reference_trajectory):
    y_star = np.asarray(reference_trajectory.y_desired())
    ident, _ = _identify(PlantParams(), _probes(y_star))
    real = I.realize(ident.markov_y(), 0.01, rtol=1e-5)
    assert real.outside.size >= 1 and np.min(np.abs(real.outside + 3.31)) < 0.05


# ----------------------------------------------------------------------------- model files


def test_identified_model_file_round_trip_and_use_as_model_file(tmp_path, reference_trajectory):
    from ilc_qp_ros import identified
    from ilc_qp_ros.design import build_design
    from ilc_qp_ros.settings import IlcSettings

    y_star = np.asarray(reference_trajectory.y_desired())
    ident, _ = _identify(PlantParams(I=12.0), _probes(y_star))
    path = tmp_path / "model.yaml"
    identified.save_model(path, ident, torque_limits=(-115.0, 115.0), dt=0.01,
                          realization=I.realize(ident.markov_y(), 0.01, rtol=1e-5), source="test", trials=[0, 1, 2])
    doc = yaml.safe_load(path.read_text())
    back = identified.load_model(doc)
    model = ident.model()
    for a in ("P", "Pz", "y_free", "z_free"):
        assert np.array_equal(getattr(back, a), getattr(model, a)), a
    design = build_design(IlcSettings(model_file=str(path)))
    assert design.loop is None and np.array_equal(design.model.P, model.P)
    assert design.p == P and design.u_limits == (-115.0, 115.0)
    doc["identified_model"]["channels"][0]["free"][3] = float("nan")
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(doc))
    from ilc_qp_ros.settings import SettingsError

    with pytest.raises(SettingsError, match="non-finite"):
        build_design(IlcSettings(model_file=str(bad)))


@pytest.mark.parametrize("dof", [1, 2, 7, 40, 240, 5000])
@pytest.mark.parametrize("q", [0.5, 0.95, 0.999])
def test_the_change_detectors_quantile_is_scipy_stats_chi2(q, dof):
    """chi2_quantile takes scipy.special's inverse (no scipy.stats import): scipy.stats.chi2.ppf's value."""
    import scipy.stats

    from ilc_qp_ros.core.identification import chi2_quantile

    ref = scipy.stats.chi2.ppf(q, dof)
    assert abs(chi2_quantile(q, dof) - ref) <= 1e-12 * ref
