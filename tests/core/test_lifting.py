"""core.lifting: Markov parameters, Toeplitz matrices (Eq. 5), lift(), relative degree, sampled zeros."""

from __future__ import annotations

import math
import warnings
from itertools import pairwise

import numpy as np
import pytest
import scipy.linalg
import scipy.signal
from hypothesis import given, settings
from hypothesis import strategies as st

from ilc_qp_ros.core import lifting as Lf
from ilc_qp_ros.core import models as M

T0 = 0.01


def rel_err(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


def random_system(rng, n, m, q, *, rho=0.95, feedthrough=False):
    A = rng.standard_normal((n, n))
    A *= rho / max(1e-9, np.max(np.abs(np.linalg.eigvals(A))))
    D = rng.standard_normal((q, m)) if feedthrough else None
    return M.StateSpace(A, rng.standard_normal((n, m)), rng.standard_normal((q, n)), D, T0)


# ----------------------------------------------------------------------------- Markov and Toeplitz


def test_markov_parameters_are_C_A_B():
    rng = np.random.default_rng(0)
    s = random_system(rng, 4, 2, 3, feedthrough=True)
    h = Lf.markov_parameters(s, 8)
    assert h.shape == (8, 3, 2)
    assert np.array_equal(h[0], s.D)
    for i in range(1, 8):
        assert np.allclose(h[i], s.C @ np.linalg.matrix_power(s.A, i - 1) @ s.B, rtol=1e-12, atol=1e-14)
    assert np.allclose(Lf.markov_parameters(s, 3, start=5), h[5:8], rtol=1e-12, atol=1e-14)


def test_toeplitz_siso_equals_scipy():
    c = np.arange(1.0, 7.0)
    want = scipy.linalg.toeplitz(c, np.zeros(6))
    assert np.array_equal(Lf.toeplitz(c.reshape(6, 1, 1)), want)


def test_block_toeplitz_layout_is_time_major():
    rng = np.random.default_rng(1)
    p, q, m = 5, 2, 3
    H = rng.standard_normal((p, q, m))
    T = Lf.toeplitz(H)
    assert T.shape == (p * q, p * m)
    for k in range(p):
        for j in range(p):
            blk = T[k * q:(k + 1) * q, j * m:(j + 1) * m]
            assert np.array_equal(blk, H[k - j] if k >= j else np.zeros((q, m)))


def test_eq5_for_a_known_system():
    """P of Eq. (5): CB on the diagonal, CA^(i-j)B below, zero above."""
    s = M.StateSpace([[0.5, 1.0], [0.0, 0.3]], [[1.0], [1.0]], [[1.0, 0.0]], None, T0)
    cl = M.ClosedLoop(s, ny=1, nz=0, z_names=())
    P = Lf.lift(cl, 4).P
    CB, CAB, CA2B, CA3B = (float((s.C @ np.linalg.matrix_power(s.A, i) @ s.B)[0, 0]) for i in range(4))
    assert CB == 1.0 and CAB == pytest.approx(1.5)
    assert np.allclose(P, [[CB, 0, 0, 0], [CAB, CB, 0, 0], [CA2B, CAB, CB, 0], [CA3B, CA2B, CAB, CB]])


# ----------------------------------------------------------------------------- lifted prediction == simulation


def direct(cl: M.ClosedLoop, r: np.ndarray, x0: np.ndarray, dist: np.ndarray | None, N: int):
    """Step the loop's matrices directly (r padded with random samples beyond p-1)."""
    m, nd = cl.m, cl.n_disturbances
    w = np.zeros((N, m + nd))
    w[: r.shape[0], :m] = r
    w[r.shape[0]:, :m] = 1e3  # must not influence the lifted samples
    if nd:
        w[:, m:] = dist[:N]
    x = x0.copy()
    out = np.zeros((N, cl.system.n_outputs))
    for k in range(N):
        out[k] = cl.system.C @ x + cl.system.D @ w[k]
        x = cl.system.A @ x + cl.system.B @ w[k]
    return out


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 6), m=st.integers(1, 3), ny=st.integers(1, 3),
       nz=st.integers(0, 2), nd=st.integers(0, 2), p=st.integers(1, 40), feed_y=st.booleans())
def test_lifted_prediction_equals_direct_simulation(seed, n, m, ny, nz, nd, p, feed_y):
    rng = np.random.default_rng(seed)
    q = ny + nz
    s = random_system(rng, n, m + nd, q, feedthrough=True)
    D = s.D.copy()
    if not feed_y:
        D[:ny, :m] = 0.0  # y strictly proper in r: rows y(1..p)
    z_offsets = tuple(int(rng.integers(0, 2)) for _ in range(nz))
    for i, o in enumerate(z_offsets):
        if o == 1:
            D[ny + i, :m] = 0.0
    s = M.StateSpace(s.A, s.B, s.C, D, T0)
    cl = M.ClosedLoop(s, ny=ny, nz=nz, z_names=tuple(f"z{i}" for i in range(nz)), n_disturbances=nd)
    assert cl.z_offsets == z_offsets  # detected from D
    x0 = rng.standard_normal(n)
    dist = rng.standard_normal((p + 2, nd)) if nd else None
    L = Lf.lift(cl, p, x0, disturbance=dist)
    assert L.P.shape == (p * ny, p * m) and L.Pz.shape == (p * nz, p * m)
    assert L.y_offset == (0 if feed_y else 1)
    r = rng.standard_normal((p, m))
    y, z = L.predict(r.reshape(-1))
    out = direct(cl, r, x0, dist, p + 2)
    ys = L.y_samples()
    assert rel_err(y, out[ys, :ny].reshape(-1)) < 1e-10
    for i in range(nz):
        assert rel_err(z[L.z_rows(i)], out[L.z_samples(i), ny + i]) < 1e-10


def test_lift_p1000_matches_simulation():
    cl = M.reference_loop()
    p = 1000
    L = Lf.lift(cl, p)
    r = np.sin(np.arange(p) * 0.01)
    out, _ = cl.system.simulate(np.r_[r, 0.0])
    y, z = L.predict(r)
    assert rel_err(y, out[1:, 0]) < 1e-10 and rel_err(z, out[1:, 1]) < 1e-10


# ----------------------------------------------------------------------------- relative degree > 1 (CB = 0)


def cb_zero_plant(d: int) -> M.StateSpace:
    """A stable SISO plant with relative degree d: a chain of d-1 pure delays then a first-order lag."""
    n = d
    A = np.zeros((n, n))
    A[-1, -1] = 0.6
    for i in range(1, n):
        A[i, i - 1] = 1.0
    B = np.zeros((n, 1))
    B[0, 0] = 1.0
    C = np.zeros((1, n))
    C[0, -1] = 2.0
    return M.StateSpace(A, B, C, None, T0)


@pytest.mark.parametrize("d", [2, 3])
def test_relative_degree_shift(d):
    s = cb_zero_plant(d)
    assert Lf.relative_degree(s) == d
    cl = M.plant_input_loop(s)
    p = 20
    L = Lf.lift(cl, p)
    assert L.y_offset == d
    CAd1B = float((s.C @ np.linalg.matrix_power(s.A, d - 1) @ s.B)[0, 0])
    assert np.allclose(np.diag(L.P), CAd1B) and CAd1B != 0.0  # full rank, CA^(d-1)B on the diagonal
    r = np.random.default_rng(d).standard_normal(p)
    y_sim, _ = s.simulate(np.r_[r, np.zeros(d)])
    assert rel_err(L.predict(r)[0], y_sim[d:d + p, 0]) < 1e-12  # rows y(d..p+d-1)


def test_cb_zero_is_the_papers_drop_of_y1_and_last_reference():
    """Section V.E end: with CB = 0 drop y(1) and y_r(N-1); that is lift(cl, N-1)."""
    s = cb_zero_plant(2)
    cl = M.plant_input_loop(s)
    N = 12
    P_eq5 = Lf.lift(cl, N, relative_degree=1).P  # Eq. (5) as printed: zero diagonal, singular
    assert np.allclose(np.diag(P_eq5), 0.0) and np.linalg.matrix_rank(P_eq5) == N - 1
    P_shift = Lf.lift(cl, N - 1).P
    assert np.array_equal(P_shift, P_eq5[1:, :-1])  # row y(1) and column r(N-1) removed
    assert np.linalg.matrix_rank(P_shift) == N - 1


def test_unity_loop_with_lost_step_has_relative_degree_two():
    rng = np.random.default_rng(5)
    s = random_system(rng, 3, 1, 1, rho=0.8)
    cl = M.unity_feedback_loop(s, M.proportional_delay(0.5, T0))
    C, B = cl.system.C[:1], cl.system.B
    assert float((C @ B)[0, 0]) == 0.0  # Eq. (24) remark: Dc = 0 -> C_CL B_CL = 0
    assert Lf.lift(cl, 10).y_offset == 2


def test_wrong_relative_degree_is_refused():
    cl = M.reference_loop()
    with pytest.raises(Lf.LiftingError, match="h_1"):
        Lf.lift(cl, 10, relative_degree=2)
    zero = M.ClosedLoop(M.StateSpace([[0.5]], [[1.0]], [[0.0]], None, T0), 1, 0, ())
    with pytest.raises(Lf.LiftingError, match="no effect"):
        Lf.lift(zero, 10)


def test_relative_degree_of_an_unstable_loop_is_not_fooled_by_growth():
    s = M.StateSpace([[3.0, 0.0], [1.0, 3.0]], [[1.0], [0.0]], [[0.0, 1.0]], None, T0)  # CB = 0, CAB = 1
    assert Lf.relative_degree(s) == 2
    s1 = M.StateSpace([[3.0]], [[1e-6]], [[1.0]], None, T0)  # small but genuine CB
    assert Lf.relative_degree(s1) == 1


# ----------------------------------------------------------------------------- free responses, reset maps, errors


def test_reset_depending_on_first_reference_sample():
    """sim_plant's PD reset e(-1) = e(0): x(0) depends on r(0), folded into P's first column."""
    params = {"controller": "pd", "Kd": 20.0}
    cl = M.reference_loop(params)
    plant = M.link_plant(params)
    Ap, Bw = plant.system.A, plant.system.B[:, 0]
    Kp, Kd, T = 1000.0, 20.0, 0.01
    p = 60
    r = 0.2 + 0.5 * np.sin(np.linspace(0, 2, p))  # r(0) != 0 so that the reset matters
    x = np.zeros(3)
    e_prev = None
    q, u = [0.0], [0.0]
    for k in range(p):
        e = r[k] - x[0]
        e_prev = e if e_prev is None else e_prev
        w = Kp * e + Kd * (e - e_prev) / T
        e_prev = e
        x = Ap @ x + Bw * w
        q.append(x[0])
        u.append(x[2])
    y, z = Lf.lift(cl, p).predict(r)
    assert rel_err(y, q[1:]) < 1e-10 and rel_err(z, u[1:]) < 1e-10
    # without the reset map the first sample would be off: the map matters
    plain = M.ClosedLoop(cl.system, cl.ny, cl.nz, cl.z_names)
    assert rel_err(Lf.lift(plain, p).predict(r)[0], q[1:]) > 1e-4


def test_lift_argument_errors():
    cl = M.reference_loop()
    for bad_p in (0, -1, 2.5, True):
        with pytest.raises(Lf.LiftingError, match="p must"):
            Lf.lift(cl, bad_p)
    with pytest.raises(Lf.LiftingError, match="x0"):
        Lf.lift(cl, 10, np.zeros(3))
    with pytest.raises(Lf.LiftingError, match="no disturbance"):
        Lf.lift(cl, 10, disturbance=np.zeros((11, 1)))
    dl = M.unity_feedback_loop(M.link_plant(), M.proportional(1.0, T0), output_disturbance=True)
    with pytest.raises(Lf.LiftingError, match="N >= 11"):
        Lf.lift(dl, 10, disturbance=np.zeros((10, 1)))
    with pytest.raises(Lf.LiftingError, match="ClosedLoop"):
        Lf.lift(cl.system, 10)


def test_lifted_model_validation_and_helpers():
    L = Lf.lift(M.reference_loop(constrain_command=True), 5)
    assert L.z_names == ("w", "u") and list(L.z_samples("w")) == [0, 1, 2, 3, 4]
    assert list(L.z_samples("u")) == [1, 2, 3, 4, 5] and list(L.z_rows("u")) == [1, 3, 5, 7, 9]
    assert list(L.y_samples()) == [1, 2, 3, 4, 5]
    with pytest.raises(ValueError):
        L.P[0, 0] = 1.0  # read-only
    with pytest.raises(Lf.LiftingError, match="r has shape"):
        L.predict(np.zeros(4))
    with pytest.raises(Lf.LiftingError, match="no constrained signal"):
        L.z_samples("tau")
    with pytest.raises(Lf.LiftingError, match="P has shape"):
        Lf.LiftedModel(p=2, m=1, ny=1, nz=0, P=np.zeros((3, 2)), Pz=np.zeros((0, 2)),
                       y_free=np.zeros(2), z_free=np.zeros(0))


# ----------------------------------------------------------------------------- sampled zeros (Section II.D)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 6))
def test_sampled_zeros_match_transfer_function_roots(seed, n):
    rng = np.random.default_rng(seed)
    s = random_system(rng, n, 1, 1)
    num, _ = scipy.signal.ss2tf(s.A, s.B, s.C, s.D)
    want = np.roots(np.trim_zeros(num[0], "f"))
    got = Lf.sampled_zeros(s)
    assert len(got) == len(want) == n - 1
    for zw in want:
        assert np.min(np.abs(got - zw)) < 1e-6 * max(1.0, abs(zw))


def test_mimo_transmission_zeros_drop_rank():
    rng = np.random.default_rng(7)
    s = random_system(rng, 4, 2, 2)
    z = Lf.sampled_zeros(s)
    assert len(z) == 4 - 2  # generic square system, CB invertible: n - m zeros
    for zk in z:
        R = np.block([[s.A - zk * np.eye(4), s.B], [s.C, s.D]])
        sv = np.linalg.svd(R, compute_uv=False)
        assert sv[-1] < 1e-9 * sv[0]
    with pytest.raises(Lf.LiftingError, match="square"):
        Lf.sampled_zeros(random_system(rng, 3, 1, 2))


def test_reference_loop_zero_and_tiny_singular_value():
    """The reference scenario: a zero near -3.31; P(p=100) has a tiny singular value, P_D does not."""
    cl = M.reference_loop()
    z = Lf.sampled_zeros(cl)
    assert abs(z[0] - (-3.3109)) < 1e-3 and abs(z[0].imag) < 1e-12
    assert Lf.has_unstable_sampled_zero(cl)
    L = Lf.lift(cl, 100)
    smin = Lf.smallest_singular_value(L.P)
    smax = float(np.linalg.norm(L.P, 2))
    assert smin < 1e-12 * smax  # numerically singular (the computed ~3e-21 is rounding noise)
    P_D = L.P[1::2]  # keep y(2), y(4), ..., y(100): delete the odd-numbered samples
    smin_D = Lf.smallest_singular_value(P_D)
    assert smin_D > 1e-5 * smax and smin_D > 1e6 * smin


def test_singular_value_shrinks_like_zero_to_the_minus_p():
    """One small singular value per zero outside the unit circle, of order |z0|^-p (Section II.D)."""
    z0 = -2.0
    num, den = [1.0, -z0], np.poly([0.5, 0.3])
    A, B, C, D = scipy.signal.tf2ss(num, den)
    cl = M.plant_input_loop(M.StateSpace(A, B, C, D, T0), constrain_input=False)
    s20 = np.linalg.svd(Lf.lift(cl, 20).P, compute_uv=False)
    s30 = np.linalg.svd(Lf.lift(cl, 30).P, compute_uv=False)
    ratio = s30[-1] / s20[-1]
    assert 0.2 * 2.0**-10 < ratio < 5 * 2.0**-10
    assert s30[-2] > 1e3 * s30[-1]  # only one singular value is small


def test_deletion_warning():
    cl = M.reference_loop()
    with pytest.warns(Lf.UnstableSampledZeroWarning, match="-3.31"):
        assert Lf.warn_if_deletion_needed(cl, deletion_enabled=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert Lf.warn_if_deletion_needed(cl, deletion_enabled=True)
        # pole excess 1 (first-order lag alone): no sampled zero outside the unit circle
        lag = M.c2d_zoh(M.first_order_lag(0.02), T0)
        assert not Lf.warn_if_deletion_needed(lag, deletion_enabled=False)
        assert not Lf.has_unstable_sampled_zero(lag)


def test_sampled_zeros_tend_to_the_fast_sampling_limit():
    """Pole excess 3 under ZOH: as T -> 0 the sampling zeros tend to -2 -+ sqrt(3) (ref. [16])."""
    z = Lf.sampled_zeros(M.link_plant({"T": 1e-5}).system.select(outputs=[0]))
    assert np.allclose(np.sort(z.real), [-2 - math.sqrt(3), -2 + math.sqrt(3)], atol=2e-3)
    mags = [np.max(np.abs(Lf.sampled_zeros(M.link_plant({"T": T}).system.select(outputs=[0]))))
            for T in (0.001, 0.01, 0.1, 0.5)]
    assert all(a > b > 1.0 for a, b in pairwise(mags))  # slower sampling: closer to -1, still outside
