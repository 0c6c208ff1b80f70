"""core.models.ltv: LTVSystem (validation, from_arrays) and lift_ltv against direct simulation and the LTI lifting."""

from __future__ import annotations

import numpy as np
import oracle_qp
import pytest

from ilc_qp_ros.core import lifting as Lf
from ilc_qp_ros.core import models as M
from ilc_qp_ros.core.laws import Limits, QuadraticCostILC
from ilc_qp_ros.core.models import LTVSystem, ModelError, lift_ltv

T0 = 0.01


def rel_err(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(1e-300, float(np.max(np.abs(b)))))


def random_ltv(rng, N, n, m, ny, nz, *, feed_z=(), rho=0.97, vary=0.3):
    """A random LTV system whose matrices drift over the steps (stable frozen-time poles)."""
    A0 = rng.standard_normal((n, n))
    A0 *= rho / np.max(np.abs(np.linalg.eigvals(A0)))
    A1 = rng.standard_normal((n, n)) / np.sqrt(n)
    t = np.linspace(0.0, 1.0, N)[:, None, None]
    A = A0 + vary * np.sin(3 * t + 1) * A1 * (1 - rho)
    B = rng.standard_normal((n, m)) + 0.5 * np.cos(2 * t) * rng.standard_normal((n, m))
    C = rng.standard_normal((ny + nz, n)) + 0.3 * np.sin(5 * np.linspace(0, 1, N + 1))[:, None, None] \
        * rng.standard_normal((ny + nz, n))
    D = np.zeros((N + 1, ny + nz, m))
    for i in feed_z:
        D[:, ny + i] = rng.standard_normal(m) * (1 + 0.2 * np.linspace(0, 1, N + 1))[:, None]
    D[N] = 0.0
    return LTVSystem(A, B, C, D, ny=ny, dt=T0)


def direct_simulation(sys: LTVSystem, r: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """Outputs at samples 0..N by stepping the matrices one sample at a time (r (p, m), zero afterwards)."""
    x = x0.copy()
    out = np.zeros((sys.N + 1, sys.C.shape[1]))
    for k in range(sys.N + 1):
        u = r[k] if k < r.shape[0] else np.zeros(sys.m)
        out[k] = sys.C[k] @ x + sys.D[k] @ u
        if k < sys.N:
            x = sys.A[k] @ x + sys.B[k] @ u
    return out


@pytest.mark.parametrize("joints, n, feed_z, seed", [(2, 5, (), 0), (2, 6, (1,), 1), (3, 7, (0, 2), 2),
                                                     (3, 4, (), 3)])
def test_lifted_prediction_equals_direct_simulation(joints, n, feed_z, seed):
    rng = np.random.default_rng(seed)
    N = 40
    sys = random_ltv(rng, N, n, joints, joints, joints, feed_z=feed_z)
    assert sys.z_offsets == tuple(0 if i in feed_z else 1 for i in range(joints))
    x0 = rng.standard_normal(n)
    for p in (N, 17):
        L = lift_ltv(sys, p, x0)
        assert (L.P.shape, L.Pz.shape, L.y_offset) == ((p * joints, p * joints), (p * joints, p * joints), 1)
        r = rng.standard_normal((p, joints))
        y, z = L.predict(r.reshape(-1))
        out = direct_simulation(sys, r, x0)
        assert rel_err(y, out[1:p + 1, :joints].reshape(-1)) < 1e-12
        for i, o in enumerate(sys.z_offsets):
            assert rel_err(z.reshape(p, joints)[:, i], out[o:o + p, joints + i]) < 1e-12
        # the free response alone, and the columns of P: impulses
        assert rel_err(L.y_free, direct_simulation(sys, np.zeros((p, joints)), x0)[1:p + 1, :joints].reshape(-1)) \
            < 1e-12
        j = p // 2 * joints + joints - 1
        imp = np.zeros(p * joints)
        imp[j] = 1.0
        out = direct_simulation(sys, imp.reshape(p, joints), np.zeros(n))
        assert rel_err(L.P[:, j], out[1:p + 1, :joints].reshape(-1)) < 1e-12
        assert np.all(L.P[: (p // 2) * joints, j] == 0.0)          # causal: no effect before r(j) is applied


def test_simulate_equals_the_direct_recursion():
    rng = np.random.default_rng(7)
    sys = random_ltv(rng, 30, 5, 2, 2, 2, feed_z=(0,))
    r, x0 = rng.standard_normal((30, 2)), rng.standard_normal(5)
    out, x = sys.simulate(r, x0)
    assert rel_err(out, direct_simulation(sys, r, x0)) < 1e-13
    assert x.shape == (31, 5) and np.array_equal(x[0], x0)


@pytest.mark.parametrize("feed_y, feed_z", [(False, (0,)), (False, ()), (True, (1,))])
def test_constant_matrices_reduce_to_the_lti_lifting(feed_y, feed_z):
    rng = np.random.default_rng(11)
    n, m, ny, nz, p = 5, 2, 2, 2, 30
    A = rng.standard_normal((n, n))
    A *= 0.95 / np.max(np.abs(np.linalg.eigvals(A)))
    B, C = rng.standard_normal((n, m)), rng.standard_normal((ny + nz, n))
    D = np.zeros((ny + nz, m))
    if feed_y:
        D[:ny] = rng.standard_normal((ny, m))
    for i in feed_z:
        D[ny + i] = rng.standard_normal(m)
    cl = M.ClosedLoop(M.StateSpace(A, B, C, D, T0), ny=ny, nz=nz, z_names=("t0", "t1"))
    N = p + 1
    ltv = LTVSystem(np.repeat(A[None], N, 0), np.repeat(B[None], N, 0), np.repeat(C[None], N + 1, 0),
                    np.repeat(D[None], N + 1, 0), ny=ny, dt=T0, z_names=("t0", "t1"))
    x0 = rng.standard_normal(n)
    want, got = Lf.lift(cl, p, x0), lift_ltv(ltv, p, x0)
    assert (got.y_offset, got.z_offsets) == (want.y_offset, want.z_offsets)
    assert got.z_names == want.z_names and got.dt == want.dt
    for name in ("P", "Pz", "y_free", "z_free"):
        assert rel_err(getattr(got, name), getattr(want, name)) < 1e-13, name


def test_relative_degree_two_shifts_the_rows():
    """C[k+1] B[k] = 0 at every step (the input reaches y through two states): rows y(2..p+1)."""
    rng = np.random.default_rng(5)
    N, n = 25, 4
    A = np.zeros((N, n, n))
    for k in range(N):
        a = 0.5 + 0.3 * np.sin(k / 4)
        A[k] = [[a, 0, 0, 0], [1.0 + 0.1 * k / N, 0.6, 0, 0], [0, 0, 0.4, 0], [0, 0, 1.0, 0.3 + 0.01 * k]]
    B = np.zeros((N, n, 2))
    B[:, 0, 0] = 1.0 + 0.1 * rng.standard_normal(N)
    B[:, 2, 1] = 1.0
    C = np.zeros((N + 1, 2, n))
    C[:, 0, 1] = 1.0
    C[:, 1, 3] = 1.0 + 0.2 * np.linspace(0, 1, N + 1)
    sys = LTVSystem.from_arrays(A, B, C, None, None, T0)
    assert sys.relative_degree() == 2 and sys.nz == 0
    p = N - 1
    L = lift_ltv(sys, p)
    r = rng.standard_normal((p, 2))
    out = direct_simulation(sys, r, np.zeros(n))
    assert L.y_offset == 2
    assert rel_err(L.predict(r.reshape(-1))[0], out[2:p + 2].reshape(-1)) < 1e-12
    with pytest.raises(Lf.LiftingError, match="p = 25"):
        lift_ltv(sys, N)


def test_from_arrays_takes_the_linearisation_arrays():
    """The contract's arrays: Cy, Cz (p+1, n, nx), Dz (p+1, n, n) zero for a lagged actuator."""
    rng = np.random.default_rng(3)
    N, nx, joints = 20, 8, 2
    base = random_ltv(rng, N, nx, joints, joints, joints)
    Cy, Cz = base.C[:, :joints], base.C[:, joints:]
    sys = LTVSystem.from_arrays(base.A, base.B, Cy, Cz, np.zeros((N + 1, joints, joints)), T0,
                                z_names=("torque[0]", "torque[1]"))
    assert (sys.N, sys.n_states, sys.m, sys.ny, sys.nz) == (N, nx, joints, joints, joints)
    assert sys.z_offsets == (1, 1) and sys.z_names == ("torque[0]", "torque[1]")
    assert not sys.A.flags.writeable and not sys.D.flags.writeable
    L = lift_ltv(sys, N)
    r = rng.standard_normal((N, joints))
    out = direct_simulation(sys, r, np.zeros(nx))
    y, z = L.predict(r.reshape(-1))
    assert rel_err(z, out[1:N + 1, joints:].reshape(-1)) < 1e-12
    assert rel_err(y, out[1:N + 1, :joints].reshape(-1)) < 1e-12


def test_nominal_run_makes_the_model_affine_in_the_absolute_reference():
    rng = np.random.default_rng(4)
    N, joints = 30, 2
    sys = random_ltv(rng, N, 6, joints, joints, joints, feed_z=(1,))
    r_nom = rng.standard_normal((N, joints))
    y_nom, z_nom = rng.standard_normal((N + 1, joints)), rng.standard_normal((N + 1, joints))
    L = lift_ltv(sys, N, r_nominal=r_nom, y_nominal=y_nom, z_nominal=z_nom)
    y, z = L.predict(r_nom.reshape(-1))
    assert rel_err(y, y_nom[1:].reshape(-1)) < 1e-12
    assert rel_err(z[1::2], z_nom[:N, 1]) < 1e-12 and rel_err(z[0::2], z_nom[1:, 0]) < 1e-12
    dr = rng.standard_normal((N, joints))
    out = direct_simulation(sys, dr, np.zeros(6))
    y2, _ = L.predict((r_nom + dr).reshape(-1))
    assert rel_err(y2 - y_nom[1:].reshape(-1), out[1:, :joints].reshape(-1)) < 1e-11
    with pytest.raises(Lf.LiftingError, match="together"):
        lift_ltv(sys, N, r_nominal=r_nom, y_nominal=y_nom)


# ----------------------------------------------------------------------------- validation


def _good(N=6, n=3, m=2, q=4):
    return dict(A=np.zeros((N, n, n)) + 0.1 * np.eye(n), B=np.ones((N, n, m)), C=np.ones((N + 1, q, n)),
                D=None, ny=2, dt=T0)


@pytest.mark.parametrize("change, match", [
    (dict(A=np.zeros((6, 3, 2))), r"A has shape \(6, 3, 2\), expected \(N, n, n\)"),
    (dict(A=np.zeros((3, 3))), r"A has shape \(3, 3\)"),
    (dict(B=np.ones((6, 4, 2))), r"B has shape \(6, 4, 2\), expected \(N, n, m\) = \(6, 3, \?\)"),
    (dict(B=np.ones((5, 3, 2))), r"B has shape \(5, 3, 2\)"),
    (dict(C=np.ones((6, 4, 3))), r"C has shape \(6, 4, 3\), expected \(N\+1, q, n\) = \(7, \?, 3\)"),
    (dict(C=np.ones((7, 4, 2))), r"C has shape \(7, 4, 2\)"),
    (dict(D=np.zeros((7, 4, 3))), r"D has shape \(7, 4, 3\), expected \(N\+1, q, m\) = \(7, 4, 2\)"),
    (dict(ny=0), r"ny = 0"),
    (dict(ny=5), r"ny = 5"),
    (dict(dt=0.0), r"dt"),
    (dict(A=np.full((6, 3, 3), np.nan)), r"A contains NaN"),
])
def test_wrong_shapes_are_refused_with_the_array_named(change, match):
    kw = _good()
    kw.update(change)
    with pytest.raises(ModelError, match=match):
        LTVSystem(**kw)


def test_from_arrays_names_the_contract_arrays():
    N, nx, j = 5, 4, 2
    A, B = np.zeros((N, nx, nx)), np.ones((N, nx, j))
    with pytest.raises(ModelError, match=r"Cy has shape \(5, 2, 4\), expected \(N\+1, ny, nx\) = \(6, \?, 4\)"):
        LTVSystem.from_arrays(A, B, np.ones((N, j, nx)), np.ones((N + 1, j, nx)), None, T0)
    with pytest.raises(ModelError, match=r"Cz has shape \(6, 2, 3\)"):
        LTVSystem.from_arrays(A, B, np.ones((N + 1, j, nx)), np.ones((N + 1, j, 3)), None, T0)
    with pytest.raises(ModelError, match=r"Dz has shape \(6, 2, 3\), expected \(N\+1, nz, m\) = \(6, 2, 2\)"):
        LTVSystem.from_arrays(A, B, np.ones((N + 1, j, nx)), np.ones((N + 1, j, nx)), np.ones((N + 1, j, 3)), T0)
    with pytest.raises(ModelError, match="dt"):
        LTVSystem.from_arrays(A, B, np.ones((N + 1, j, nx)))


def test_lift_refuses_bad_arguments():
    sys = random_ltv(np.random.default_rng(0), 10, 3, 2, 2, 2)
    with pytest.raises(Lf.LiftingError, match="p must be a positive integer"):
        lift_ltv(sys, 0)
    with pytest.raises(Lf.LiftingError, match="p = 11"):
        lift_ltv(sys, 11)
    with pytest.raises(Lf.LiftingError, match=r"x0 has shape \(2,\)"):
        lift_ltv(sys, 10, np.zeros(2))
    with pytest.raises(Lf.LiftingError, match="expected an LTVSystem"):
        lift_ltv(sys.frozen(0), 5)
    with pytest.raises(ModelError, match=r"feedthrough from r, so its offset must be 0"):
        LTVSystem(sys.A, sys.B, sys.C, np.ones_like(sys.D), ny=2, dt=T0, z_offsets=(1, 1))


# ----------------------------------------------------------------------------- the laws accept it unchanged


def test_quadratic_law_on_an_ltv_model_takes_the_exact_constrained_step():
    """QuadraticCostILC on a lifted LTV model: the step equals the exact dense QP's (tests/oracle_qp.py)."""
    rng = np.random.default_rng(21)
    N, joints = 24, 2
    sys = random_ltv(rng, N, 6, joints, joints, joints, feed_z=(0,))
    L = lift_ltv(sys, N)
    lim = np.array([0.6, 1.1])
    law = QuadraticCostILC(L, s=1e-3, limits=Limits.symmetric(lim), solver="daqp", warn_sampled_zero=False)
    e = rng.standard_normal(N * joints)
    z = 0.5 * np.tile(lim, N) * rng.uniform(-1, 1, N * joints)
    res = law.update(e, z)
    assert res.ok and res.active.any(), res.message
    cons = law.constraints
    l, u = cons.bounds(z)
    x, _ = oracle_qp.exact_qp(law.H, -law.G @ e, cons.A_dense, l, u)
    assert rel_err(res.step, x) < 1e-8
    zp = z + L.Pz @ res.step
    assert np.all(np.abs(zp.reshape(N, joints)) <= lim * (1 + 1e-9))


# ----------------------------------------------------------------------------- the sparse formulation's model


@pytest.mark.parametrize("joints, n, feed_z, seed", [(2, 5, (), 0), (3, 6, (1,), 1)])
def test_sparse_ltv_model_maps_equal_the_lifted_matrices(joints, n, feed_z, seed):
    from ilc_qp_ros.core.sparse_ltv import SparseLTVModel

    rng = np.random.default_rng(seed)
    N = 30
    sys = random_ltv(rng, N, n, joints, joints, joints, feed_z=feed_z)
    x0 = rng.standard_normal(n)
    r_nom = rng.standard_normal((N, joints))
    y_nom, z_nom = rng.standard_normal((N + 1, joints)), rng.standard_normal((N + 1, joints))
    for kw in ({}, dict(r_nominal=r_nom, y_nominal=y_nom, z_nominal=z_nom)):
        L = lift_ltv(sys, N, x0, **kw)
        S = SparseLTVModel(sys, N, x0, **kw)
        dr = rng.standard_normal(N * joints)
        dy, dz = S.response(dr)
        assert rel_err(dy, L.P @ dr) < 1e-12 and rel_err(dz, L.Pz @ dr) < 1e-12
        wy, wz = rng.standard_normal(N * joints), rng.standard_normal(N * joints)
        assert rel_err(S.adjoint(wy, wz), L.P.T @ wy + L.Pz.T @ wz) < 1e-12
        assert rel_err(S.y_free, L.y_free) < 1e-12 and rel_err(S.z_free, L.z_free) < 1e-12
        # the rows: eliminating the states gives P and Pz
        X = S.states(dr)
        v = np.concatenate([dr, X])
        assert np.max(np.abs(S.E_dyn @ v)) < 1e-12 * max(1.0, np.max(np.abs(X)))
        assert rel_err(S.S_y @ v, L.P @ dr) < 1e-12 and rel_err(S.S_z @ v, L.Pz @ dr) < 1e-12
        assert (S.y_offset, S.z_offsets) == (L.y_offset, L.z_offsets)
