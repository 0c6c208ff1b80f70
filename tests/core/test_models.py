"""core.models: state-space objects, ZOH, controllers, filters and every closed loop of the paper.

Each closed-loop constructor is checked against an independent time-domain simulation written
out here: plant matrices stepped on their own, controllers and filters as their difference
equations (not through any closed-loop matrix), and the lifted prediction compared sample by
sample.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import scipy.signal
from hypothesis import given, settings
from hypothesis import strategies as st

from ilc_qp_ros.core import models as M
from ilc_qp_ros.core.lifting import lift, markov_parameters, sampled_zeros, toeplitz

RTOL = 1e-10


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b)) / max(1.0, float(np.max(np.abs(b)))))


def random_stable(rng: np.random.Generator, n: int, m: int, q: int, rho: float = 0.9):
    A = rng.standard_normal((n, n))
    A *= rho / max(1e-9, np.max(np.abs(np.linalg.eigvals(A))))
    return A, rng.standard_normal((n, m)), rng.standard_normal((q, n))


# ----------------------------------------------------------------------------- StateSpace


def test_statespace_shapes_and_readonly():
    s = M.StateSpace([[0.5]], [1.0], [2.0], None, 0.1)
    assert (s.n_states, s.n_inputs, s.n_outputs) == (1, 1, 1)
    assert s.D.shape == (1, 1) and s.D[0, 0] == 0.0
    with pytest.raises(ValueError):
        s.A[0, 0] = 1.0  # read-only
    s2 = M.StateSpace(np.eye(3), np.ones(3), np.ones(3), None, 0.1)  # 1-D B column, 1-D C row
    assert s2.B.shape == (3, 1) and s2.C.shape == (1, 3)
    static = M.StateSpace(np.zeros((0, 0)), np.zeros((0, 2)), np.zeros((3, 0)), np.ones((3, 2)), 0.1)
    y, x = static.simulate(np.ones((4, 2)))
    assert y.shape == (4, 3) and x.shape == (5, 0) and np.all(y == 2.0)


@pytest.mark.parametrize(
    "kwargs, text",
    [
        (dict(A=np.ones((2, 3)), B=np.ones((2, 1)), C=np.ones((1, 2))), "square"),
        (dict(A=np.eye(2), B=np.ones((3, 1)), C=np.ones((1, 2))), "B has 3 rows"),
        (dict(A=np.eye(2), B=np.ones((2, 1)), C=np.ones((1, 3))), "C has 3 columns"),
        (dict(A=np.eye(2), B=np.ones((2, 1)), C=np.ones((1, 2)), D=np.ones((2, 2))), "D has shape"),
        (dict(A=np.eye(2), B=np.ones((2, 1)), C=np.ones((1, 2)), dt=-0.1), "dt"),
        (dict(A=np.eye(2), B=np.ones((2, 1)), C=np.ones((1, 2)), dt=0.0), "dt"),
        (dict(A=[[np.nan]], B=[[1.0]], C=[[1.0]]), "NaN"),
    ],
)
def test_statespace_rejects_bad_input(kwargs, text):
    with pytest.raises(M.ModelError, match=text):
        M.StateSpace(**kwargs)


def test_simulate_matches_recursion_and_checks_input():
    rng = np.random.default_rng(1)
    A, B, C = random_stable(rng, 3, 2, 2)
    D = rng.standard_normal((2, 2))
    s = M.StateSpace(A, B, C, D, 0.01)
    u = rng.standard_normal((20, 2))
    x0 = rng.standard_normal(3)
    y, x = s.simulate(u, x0)
    xk = x0.copy()
    for k in range(20):
        assert np.allclose(x[k], xk, rtol=1e-13, atol=1e-13)
        assert np.allclose(y[k], C @ xk + D @ u[k], rtol=1e-13, atol=1e-13)
        xk = A @ xk + B @ u[k]
    assert np.allclose(x[20], xk)
    with pytest.raises(M.ModelError, match="expected \\(N, 2\\)"):
        s.simulate(np.ones((5, 3)))
    with pytest.raises(M.ModelError, match="x0"):
        s.simulate(u, np.ones(2))
    with pytest.raises(M.ModelError, match="discrete"):
        M.StateSpace(A, B, C, D, None).simulate(u)


# ----------------------------------------------------------------------------- c2d_zoh


def test_c2d_double_integrator_closed_form():
    T = 0.05
    d = M.c2d_zoh(M.StateSpace([[0, 1], [0, 0]], [[0], [1]], [[1, 0]]), T)
    assert np.allclose(d.A, [[1, T], [0, 1]], rtol=0, atol=1e-15)
    assert np.allclose(d.B, [[T**2 / 2], [T]], rtol=1e-14, atol=0)
    assert d.dt == T


def test_c2d_first_order_lag_closed_form():
    tau, T = 0.02, 0.01
    d = M.c2d_zoh(M.first_order_lag(tau), T)
    a = math.exp(-T / tau)
    assert d.A[0, 0] == pytest.approx(a, rel=1e-14)
    assert d.B[0, 0] == pytest.approx(1 - a, rel=1e-13)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 5), m=st.integers(1, 3), q=st.integers(1, 3),
       T=st.floats(1e-3, 0.5))
def test_c2d_matches_expm_and_quadrature(seed, n, m, q, T):
    """c2d_zoh uses scipy's augmented-matrix ZOH; the reference here is Ad = e^{AT} and
    Bd = int_0^T e^{As} B ds by adaptive quadrature (no augmented matrix)."""
    rng = np.random.default_rng(seed)
    A, B, C = rng.standard_normal((n, n)), rng.standard_normal((n, m)), rng.standard_normal((q, n))
    D = rng.standard_normal((q, m))
    d = M.c2d_zoh(M.StateSpace(A, B, C, D), T)
    Ad = scipy.linalg.expm(A * T)
    Bd, _ = scipy.integrate.quad_vec(lambda s: scipy.linalg.expm(A * s) @ B, 0.0, T, epsabs=1e-14, epsrel=1e-13)
    assert np.allclose(d.A, Ad, rtol=1e-10, atol=1e-12)
    assert np.allclose(d.B, Bd, rtol=1e-10, atol=1e-12)
    assert np.array_equal(d.C, C) and np.array_equal(d.D, D)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 6), m=st.integers(1, 3), T=st.floats(1e-3, 0.5))
def test_c2d_equals_scipy_signal_cont2discrete(seed, n, m, T):
    """c2d_zoh computes the ZOH by one scipy.linalg.expm (no scipy.signal import); it is what
    scipy.signal.cont2discrete(..., "zoh") gives, to rounding."""
    rng = np.random.default_rng(seed)
    A, B = rng.standard_normal((n, n)), rng.standard_normal((n, m))
    C, D = rng.standard_normal((2, n)), rng.standard_normal((2, m))
    d = M.c2d_zoh(M.StateSpace(A, B, C, D), T)
    Ad, Bd, *_ = scipy.signal.cont2discrete((A, B, C, D), T, method="zoh")
    for got, ref in ((d.A, Ad), (d.B, Bd)):
        assert np.max(np.abs(got - ref)) <= 1e-13 * np.max(np.abs(ref))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), order=st.integers(0, 4), N=st.integers(0, 300), channels=st.integers(1, 3))
def test_all_pole_filter_equals_lfilter(seed, order, N, channels):
    """all_pole_filter(a, x): a(q) y = x along axis 0 by a banded solve, as scipy.signal.lfilter([1], a, x)."""
    rng = np.random.default_rng(seed)
    poles = rng.uniform(-0.95, 0.95, order)
    a = np.poly(poles) * rng.uniform(0.5, 2.0)  # a[0] != 1 too
    x = rng.standard_normal((N, channels))
    got = M.all_pole_filter(a, x)
    if not N:  # lfilter refuses an empty signal
        assert got.shape == x.shape
        return
    ref = scipy.signal.lfilter([1.0], a, x, axis=0)
    assert got.shape == ref.shape
    assert np.max(np.abs(got - ref)) <= 1e-12 * max(np.max(np.abs(ref)), 1e-300)


def test_the_core_imports_neither_scipy_signal_nor_scipy_stats():
    """scipy.signal costs about 45 MB and 0.6 s per process, scipy.stats about 22 MB: the ILC
    node and the plant node import neither (pole placement imports scipy.signal when used)."""
    import subprocess
    import sys

    code = ("import sys, ilc_qp_ros.node, sim_plant.node, ilc_qp_ros.core.laws, ilc_qp_ros.core.identification; "
            "print(sorted(m for m in ('scipy.signal', 'scipy.stats') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_c2d_rejects_discrete_and_bad_T():
    s = M.StateSpace([[0.0]], [[1.0]], [[1.0]])
    with pytest.raises(M.ModelError, match="already discrete"):
        M.c2d_zoh(M.c2d_zoh(s, 0.1), 0.1)
    with pytest.raises(M.ModelError, match="positive"):
        M.c2d_zoh(s, 0.0)


def test_series_is_the_cascade():
    rng = np.random.default_rng(2)
    s1 = M.StateSpace(*random_stable(rng, 2, 1, 2), rng.standard_normal((2, 1)), 0.1)
    s2 = M.StateSpace(*random_stable(rng, 3, 2, 1), rng.standard_normal((1, 2)), 0.1)
    u = rng.standard_normal((15, 1))
    y1, _ = s1.simulate(u)
    y2, _ = s2.simulate(y1)
    y, _ = M.series(s1, s2).simulate(u)
    assert rel_err(y, y2) < 1e-12
    with pytest.raises(M.ModelError, match="outputs"):
        M.series(s2, s2)


# ----------------------------------------------------------------------------- controllers and filters
# Each controller as its own difference equation, with zero history, called once per sample.

T0 = 0.01


class Recurrence:
    """u(k) from a(k) and stored history, the way a hand-written controller would compute it."""

    def __init__(self, kind: str, g: dict):
        self.kind, self.g = kind, g
        self.a1 = self.a2 = 0.0  # a(k-1), a(k-2)
        self.s = 0.0  # integral state
        self.u_int = 0.0
        self.v1 = self.u1 = 0.0  # compensator history

    def __call__(self, a: float) -> float:
        g, k = self.g, self.kind
        if k == "P":
            u = g["Kp"] * a
        elif k == "P_delay":
            u = g["Kp"] * self.a1
        elif k == "PD":
            u = g["K1"] * a + g["K2"] * self.a1
        elif k == "PD_delay":
            u = g["K1"] * self.a2 + g["K2"] * self.a1
        elif k == "I":
            u = self.u_int
            self.u_int = self.u_int + g["Ki"] * T0 * a
        elif k == "PID":
            u = g["K1"] * self.a2 + g["K2"] * self.a1 + g["Ki"] * self.s
            self.s += T0 * a
        elif k == "P+comp":
            v = g["Kp"] * a
            u = g["pole"] * self.u1 + g["gain"] * (v - g["zero"] * self.v1)
            self.v1, self.u1 = v, u
        else:  # pragma: no cover
            raise AssertionError(k)
        self.a2, self.a1 = self.a1, a
        return u


GAINS = {"Kp": 0.6, "K1": 0.5, "K2": -0.2, "Ki": 8.0, "gain": 0.7, "zero": 0.3, "pole": 0.5}


def make_controller(kind: str) -> M.StateSpace:
    g = GAINS
    return {
        "P": lambda: M.proportional(g["Kp"], T0),
        "P_delay": lambda: M.proportional_delay(g["Kp"], T0),
        "PD": lambda: M.pd(g["K1"], g["K2"], T0),
        "PD_delay": lambda: M.pd_delay(g["K1"], g["K2"], T0),
        "I": lambda: M.integral(g["Ki"], T0),
        "PID": lambda: M.pid(g["K1"], g["K2"], g["Ki"], T0),
        "P+comp": lambda: M.series(M.proportional(g["Kp"], T0),
                                   M.compensator(g["gain"], g["zero"], g["pole"], T0)),
    }[kind]()


CONTROLLERS = ["P", "P_delay", "PD", "PD_delay", "I", "PID", "P+comp"]


@pytest.mark.parametrize("kind", CONTROLLERS)
def test_controller_realisation_matches_difference_equation(kind):
    a = np.random.default_rng(3).standard_normal(25)
    rec = Recurrence(kind, GAINS)
    want = np.array([rec(ak) for ak in a])
    got, _ = make_controller(kind).simulate(a.reshape(-1, 1))
    assert rel_err(got[:, 0], want) < 1e-13


def test_controller_forms_of_the_paper():
    pd_del = M.pd_delay(2.0, 3.0, T0)  # Eq. (20)
    assert np.array_equal(pd_del.A, [[0, 1], [0, 0]]) and np.array_equal(pd_del.B, [[0], [1]])
    assert np.array_equal(pd_del.C, [[2, 3]]) and pd_del.D[0, 0] == 0
    p = M.pid(1.0, 2.0, 3.0, T0)  # Eq. (21)
    assert np.array_equal(p.A, [[0, 1, 0], [0, 0, 0], [0, 0, 1]])
    assert np.allclose(p.B[:, 0], [0, 1, T0]) and np.array_equal(p.C, [[1, 2, 3]])
    pdl = M.proportional_delay(5.0, T0)
    assert pdl.D[0, 0] == 0 and (pdl.C @ pdl.B)[0, 0] == 5.0
    i = M.integral(4.0, T0)
    assert i.A[0, 0] == 1 and i.C[0, 0] == 1 and i.B[0, 0] == pytest.approx(4.0 * T0) and i.D[0, 0] == 0
    # compensator transfer function gain (z - zero)/(z - pole)
    c = M.compensator(2.0, 0.3, 0.6, T0)
    num, den = scipy.signal.ss2tf(c.A, c.B, c.C, c.D)
    assert np.allclose(num[0], [2.0, -0.6]) and np.allclose(den, [1.0, -0.6])


def test_pd_from_continuous():
    Kp, Kd = 3.0, 0.2
    e = np.random.default_rng(4).standard_normal(12)
    ep = np.r_[0.0, e[:-1]]
    epp = np.r_[0.0, 0.0, e[:-2]]
    u0, _ = M.pd_from_continuous(Kp, Kd, T0, delay=False).simulate(e)
    assert rel_err(u0[:, 0], Kp * e + Kd * (e - ep) / T0) < 1e-13
    u1, _ = M.pd_from_continuous(Kp, Kd, T0, delay=True).simulate(e)
    assert rel_err(u1[:, 0], Kp * ep + Kd * (ep - epp) / T0) < 1e-13


def test_mimo_controllers_have_matrix_gains():
    K = np.array([[1.0, 0.5], [0.0, 2.0], [0.3, 0.3]])  # 3 outputs, 2 error inputs
    for c in (M.proportional(K, T0), M.proportional_delay(K, T0), M.pd(K, -K, T0), M.pd_delay(K, K, T0),
              M.integral(K, T0), M.pid(K, K, K, T0)):
        assert (c.n_inputs, c.n_outputs) == (2, 3)
    with pytest.raises(M.ModelError, match="1-D"):
        M.proportional(np.ones(2), T0)
    with pytest.raises(M.ModelError, match="same shape"):
        M.pd(np.ones((2, 2)), np.ones((1, 2)), T0)


def test_filters_of_eq30():
    T, Kv = 0.01, 0.14
    y = np.random.default_rng(5).standard_normal(20)
    f, _ = M.rate_feedback(Kv, T).simulate(y, x0=[y[0]])  # reset y(-1) = y(0)
    yprev = np.r_[y[0], y[:-1]]
    assert rel_err(f[:, 0], y + Kv * (y - yprev) / T) < 1e-13
    u, _ = M.unity_filter(T, ny=2).simulate(np.c_[y, -y])
    assert np.array_equal(u, np.c_[y, -y])
    lp = M.low_pass_filter(0.05, T)
    ref = M.c2d_zoh(M.first_order_lag(0.05), T)
    assert np.allclose(lp.A, ref.A) and np.allclose(lp.B, ref.B)
    assert markov_parameters(lp, 400).sum() == pytest.approx(1.0, rel=1e-6)  # unit DC gain


# ----------------------------------------------------------------------------- plants for the loops


def siso_plant(rng) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A stable 3-state plant with CB != 0."""
    A, B, C = random_stable(rng, 3, 1, 1, rho=0.85)
    return A, B, C


def run_feedback(Ap, Bu, Cy, ctrl, filt, r, *, Bd=None, d=None, v=None, xp0=None, f_init=None):
    """Independent loop: plant matrices stepped alone, controller/filter as recurrences.

    filt: "unity" | ("rate", Kv) | ("lowpass", tau_f).  Returns y(0..N-1) (measured), u(0..N-1).
    """
    N = len(r)
    xp = np.zeros(Ap.shape[0]) if xp0 is None else np.array(xp0, float)
    y_out, u_out = np.zeros(N), np.zeros(N)
    yprev = f_init  # rate: y(-1);  low-pass: f(0)
    flp = f_init
    for k in range(N):
        y = float((Cy @ xp)[0]) + (0.0 if v is None else v[k])
        if filt == "unity":
            f = y
        elif filt[0] == "rate":
            f = y + filt[1] * (y - yprev) / T0
            yprev = y
        else:
            a_lp = math.exp(-T0 / filt[1])
            f = flp
            flp = a_lp * flp + (1 - a_lp) * y
        u = ctrl(r[k] - f)
        y_out[k], u_out[k] = y, u
        xp = Ap @ xp + Bu[:, 0] * u + (0.0 if Bd is None else Bd[:, 0] * d[k])
    return y_out, u_out


@pytest.mark.parametrize("kind", CONTROLLERS)
def test_unity_feedback_loop_matches_independent_simulation(kind):
    rng = np.random.default_rng(10 + CONTROLLERS.index(kind))
    Ap, Bu, Cy = siso_plant(rng)
    Bd = rng.standard_normal((3, 1))
    p = 30
    r = rng.standard_normal(p + 3)  # samples beyond p-1 must not matter
    v = rng.standard_normal(p + 3)
    d = rng.standard_normal(p + 3)
    xp0 = rng.standard_normal(3)
    plant = M.Plant(M.StateSpace(Ap, np.hstack([Bu, Bd]), Cy, None, T0), nd=1)
    cl = M.unity_feedback_loop(plant, make_controller(kind), output_disturbance=True)
    assert cl.z_names == ("u",) and cl.m == 1 and cl.n_disturbances == 2
    y_ref, u_ref = run_feedback(Ap, Bu, Cy, Recurrence(kind, GAINS), "unity", r, Bd=Bd, d=d, v=v, xp0=xp0)
    x0 = np.r_[np.zeros(cl.n_states - 3), xp0]  # [xc; xp], controller at rest
    L = lift(cl, p, x0, disturbance=np.c_[d, v])
    y, z = L.predict(r[:p])
    assert rel_err(y, y_ref[L.y_samples()]) < RTOL
    assert rel_err(z, u_ref[L.z_samples("u")]) < RTOL
    dc0 = kind in ("P", "PD", "P+comp")  # Dc != 0
    assert L.z_offsets == ((0,) if dc0 else (1,))
    assert L.y_offset == (1 if dc0 else 2)  # Dc = 0 loses a step: C_CL B_CL = 0


def test_unity_loop_matrices_are_eq23():
    rng = np.random.default_rng(20)
    Ap, Bp, Cp = siso_plant(rng)
    c = M.pd(0.7, -0.2, T0)
    cl = M.unity_feedback_loop(M.StateSpace(Ap, Bp, Cp, None, T0), c)
    Ac, Bc, Cc, Dc = c.A, c.B, c.C, c.D
    A23 = np.block([[Ac, -Bc @ Cp], [Bp @ Cc, Ap - Bp @ Dc @ Cp]])
    B23 = np.vstack([Bc, Bp @ Dc])
    C23 = np.hstack([np.zeros((1, 1)), Cp])
    assert np.allclose(cl.system.A, A23) and np.allclose(cl.system.B, B23)
    assert np.allclose(cl.system.C[:1], C23) and cl.system.D[0, 0] == 0


def test_unity_loop_free_response_is_eq24_and_u_is_eq27():
    """y = P_CL y_r + A_CL x(0) + [v1 - P_CL v0] (Eq. 24); u = Pc (I - S P_CL) y_r (Eq. 27, aligned)."""
    rng = np.random.default_rng(21)
    Ap, Bp, Cp = siso_plant(rng)
    c = M.pd(0.7, -0.2, T0)
    cl = M.unity_feedback_loop(M.StateSpace(Ap, Bp, Cp, None, T0), c, output_disturbance=True)
    p = 25
    x0 = rng.standard_normal(cl.n_states)
    v = rng.standard_normal(p + 1)
    L = lift(cl, p, x0, disturbance=v)
    Acl, Ccl = cl.system.A, cl.system.C[:1]
    obs = np.vstack([Ccl @ np.linalg.matrix_power(Acl, k + 1) for k in range(p)])
    assert rel_err(L.y_free, obs @ x0 + v[1:] - L.P @ v[:p]) < RTOL
    # Eq. (25)/(27): u(0..p-1) = Pc a(0..p-1); a = r - y(0..p-1) and y(k) = row k-1 of P_CL r
    Pc = toeplitz(markov_parameters(c, p))  # Dc on the diagonal
    S = np.eye(p, k=-1)  # y(0..p-1) from y(1..p): shift down one sample
    assert rel_err(L.Pz, Pc @ (np.eye(p) - S @ L.P)) < RTOL


@pytest.mark.parametrize("filt", [("rate", 0.005), ("lowpass", 0.03)])
@pytest.mark.parametrize("kind", ["P", "PD_delay", "PID"])
def test_filtered_feedback_loop_matches_independent_simulation(filt, kind):
    rng = np.random.default_rng(30)
    Ap, Bu, Cy = siso_plant(rng)
    p = 30
    r = rng.standard_normal(p + 3)
    v = rng.standard_normal(p + 3)
    xp0 = rng.standard_normal(3)
    f_init = rng.standard_normal()
    hf = M.rate_feedback(filt[1], T0) if filt[0] == "rate" else M.low_pass_filter(filt[1], T0)
    ctrl = make_controller(kind)
    cl = M.filtered_feedback_loop(M.StateSpace(Ap, Bu, Cy, None, T0), ctrl, hf, output_disturbance=True)
    y_ref, u_ref = run_feedback(Ap, Bu, Cy, Recurrence(kind, GAINS), filt, r, v=v, xp0=xp0, f_init=f_init)
    x0 = np.r_[np.zeros(ctrl.n_states), xp0, f_init]  # [xc; xp; xf]
    L = lift(cl, p, x0, disturbance=v)
    y, z = L.predict(r[:p])
    assert rel_err(y, y_ref[L.y_samples()]) < RTOL
    assert rel_err(z, u_ref[L.z_samples("u")]) < RTOL


def test_filtered_loop_u_is_eq31_aligned():
    """Pz = Pc (I - Pf S P_CL) with Pf, Pc the Toeplitz maps of Eq. (25)/(30) including D on the diagonal."""
    rng = np.random.default_rng(31)
    Ap, Bu, Cy = siso_plant(rng)
    c, hf = M.pd(0.6, -0.1, T0), M.rate_feedback(0.04, T0)
    cl = M.filtered_feedback_loop(M.StateSpace(Ap, Bu, Cy, None, T0), c, hf)
    p = 20
    L = lift(cl, p)
    Pc, Pf = toeplitz(markov_parameters(c, p)), toeplitz(markov_parameters(hf, p))
    assert rel_err(L.Pz, Pc @ (np.eye(p) - Pf @ np.eye(p, k=-1) @ L.P)) < RTOL


def test_mimo_filtered_feedback_loop():
    rng = np.random.default_rng(32)
    n, nu, ny = 4, 2, 2
    Ap, Bu, Cy = random_stable(rng, n, nu, ny, rho=0.8)
    K = 0.3 * rng.standard_normal((nu, ny))
    Kv = np.diag([0.02, 0.05])
    cl = M.filtered_feedback_loop(M.StateSpace(Ap, Bu, Cy, None, T0), M.pd(K, -0.5 * K, T0),
                                  M.rate_feedback(Kv, T0, ny=2))
    p = 20
    r = rng.standard_normal((p + 2, ny))
    # independent loop, vectors
    xp, a1, y1 = np.zeros(n), np.zeros(ny), np.zeros(ny)
    Y, U = [], []
    for k in range(p + 2):
        y = Cy @ xp
        f = y + Kv @ (y - y1) / T0
        y1 = y
        a = r[k] - f
        u = K @ a - 0.5 * K @ a1
        a1 = a
        Y.append(y)
        U.append(u)
        xp = Ap @ xp + Bu @ u
    Y, U = np.array(Y), np.array(U)
    L = lift(cl, p)
    assert cl.z_names == ("u[0]", "u[1]") and L.P.shape == (p * 2, p * 2)
    y, z = L.predict(r[:p].reshape(-1))
    assert rel_err(y, Y[1:p + 1].reshape(-1)) < RTOL  # time-major rows, samples 1..p
    assert rel_err(z, U[:p].reshape(-1)) < RTOL  # Dc != 0: samples 0..p-1


def test_plant_input_loop():
    rng = np.random.default_rng(40)
    Ap, Bu, Cy = random_stable(rng, 3, 2, 2)
    cl = M.plant_input_loop(M.StateSpace(Ap, Bu, Cy, None, T0), output_disturbance=True)
    p = 15
    L = lift(cl, p, disturbance=np.zeros((p + 1, 2)))
    assert np.array_equal(L.Pz, np.eye(2 * p)) and L.z_offsets == (0, 0)
    r = rng.standard_normal((p, 2))
    y_ref, _ = M.StateSpace(Ap, Bu, Cy, None, T0).simulate(np.r_[r, np.zeros((1, 2))])
    y, z = L.predict(r.reshape(-1))
    assert rel_err(y, y_ref[1:].reshape(-1)) < RTOL and np.array_equal(z, r.reshape(-1))


def test_plant_input_loop_with_actuator_state():
    """Section IV with an actuator lag: z = [w (input, rows 0..p-1), u (lag output, rows 1..p)]."""
    link = M.StateSpace([[0, 1], [0, -0.1]], [[0], [0.1]], [[1, 0]])
    pl = M.actuated_plant(link, M.first_order_lag(0.02), T0)
    cl = M.plant_input_loop(pl, input_names=("w",))
    assert cl.z_names == ("w", "u") and cl.z_offsets == (0, 1)
    p = 40
    w = np.random.default_rng(41).standard_normal(p)
    a = math.exp(-T0 / 0.02)
    u = np.zeros(p + 1)
    for k in range(p):
        u[k + 1] = a * u[k] + (1 - a) * w[k]  # exact lag under ZOH
    _, z = lift(cl, p).predict(w)
    assert rel_err(z.reshape(p, 2)[:, 1], u[1:]) < RTOL


def kalman_by_iteration(A, C, Q, R, iters=3000):
    P = np.eye(A.shape[0])
    for _ in range(iters):
        K = A @ P @ C.T @ np.linalg.inv(C @ P @ C.T + R)
        P = A @ P @ A.T + Q - K @ (C @ P @ C.T + R) @ K.T
    return A @ P @ C.T @ np.linalg.inv(C @ P @ C.T + R)


def test_gain_helpers():
    rng = np.random.default_rng(50)
    A, B, C = random_stable(rng, 3, 1, 1, rho=1.05)  # open-loop unstable
    Q, R = np.eye(3) * 0.1, np.eye(1) * 0.5
    K3 = M.kalman_predictor_gain(A, C, Q, R)
    assert np.allclose(K3, kalman_by_iteration(A, C, Q, R), rtol=1e-8, atol=1e-10)
    assert np.max(np.abs(np.linalg.eigvals(A - K3 @ C))) < 1
    poles = [0.2, 0.3, 0.4]
    assert np.allclose(np.sort(np.linalg.eigvals(A - M.place_observer(A, C, poles) @ C).real), poles)
    K1 = M.place_state_feedback(A, B, [0.5, 0.6, 0.7])
    assert np.allclose(np.sort(np.linalg.eigvals(A + B @ K1).real), [0.5, 0.6, 0.7])
    Kl = M.lqr_gain(A, B, np.eye(3), np.eye(1))
    assert np.max(np.abs(np.linalg.eigvals(A + B @ Kl))) < 1
    K2 = M.dc_reference_gain(M.StateSpace(A, B, C, None, T0), K1)
    dc = C @ np.linalg.solve(np.eye(3) - A - B @ K1, B @ K2)
    assert dc[0, 0] == pytest.approx(1.0, rel=1e-12)


@pytest.mark.parametrize("design", ["kalman", "luenberger"])
def test_observer_feedback_loop_matches_independent_simulation(design):
    rng = np.random.default_rng(60)
    n = 3
    A, B, C = random_stable(rng, n, 1, 1, rho=1.02)
    Bd = rng.standard_normal((n, 1))
    K1 = M.place_state_feedback(A, B, [0.3, 0.4, 0.5])
    K2 = M.dc_reference_gain(M.StateSpace(A, B, C, None, T0), K1)
    K3 = (M.kalman_predictor_gain(A, C, 0.1 * np.eye(n), np.eye(1)) if design == "kalman"
          else M.place_observer(A, C, [0.1, 0.2, 0.25]))
    plant = M.Plant(M.StateSpace(A, np.hstack([B, Bd]), C, None, T0), nd=1)
    cl = M.observer_feedback_loop(plant, K1, K2, K3, output_disturbance=True)
    p = 30
    r, v, d = rng.standard_normal(p + 2), rng.standard_normal(p + 2), rng.standard_normal(p + 2)
    xp, xh = rng.standard_normal(n), rng.standard_normal(n)
    x0 = np.r_[xp, xp - xh]  # [xp; eps]
    Y, U = [], []
    for k in range(p + 2):
        y = float((C @ xp)[0]) + v[k]
        u = float((K1 @ xh)[0]) + float(K2[0, 0]) * r[k]  # Eq. (32)
        Y.append(y)
        U.append(u)
        xh = A @ xh + B[:, 0] * u + K3[:, 0] * (y - float((C @ xh)[0]))  # Eq. (33)
        xp = A @ xp + B[:, 0] * u + Bd[:, 0] * d[k]
    Y, U = np.array(Y), np.array(U)
    L = lift(cl, p, x0, disturbance=np.c_[d, v])
    y, z = L.predict(r[:p])
    assert L.y_offset == 1 and L.z_offsets == (0,)
    assert rel_err(y, Y[1:p + 1]) < RTOL
    assert rel_err(z, U[:p]) < RTOL


def test_observer_loop_matrices_eq35_and_u_map_eq40():
    rng = np.random.default_rng(61)
    n = 3
    A, B, C = random_stable(rng, n, 1, 1)
    K1 = M.place_state_feedback(A, B, [0.3, 0.4, 0.5])
    K2 = np.array([[1.7]])
    K3 = M.place_observer(A, C, [0.1, 0.2, 0.25])
    cl = M.observer_feedback_loop(M.StateSpace(A, B, C, None, T0), K1, K2, K3, output_disturbance=True)
    A35 = np.block([[A + B @ K1, -B @ K1], [np.zeros((n, n)), A - K3 @ C]])
    assert np.allclose(cl.system.A, A35)
    assert np.allclose(cl.system.B[:, 0], np.r_[B @ K2, np.zeros((n, 1))][:, 0])
    assert np.allclose(cl.system.B[:, 1], -np.r_[np.zeros(n), K3[:, 0]])
    # Eq. (36): y = P_CL1 r + P_CL2 v0 + v1 + A x0, P_CL2 with B2 = -[0; K3]
    p = 20
    x0 = rng.standard_normal(2 * n)
    v = rng.standard_normal(p + 1)
    L = lift(cl, p, x0, disturbance=v)
    sys2 = M.StateSpace(cl.system.A, cl.system.B[:, 1:], cl.system.C[:1], None, T0)
    P2 = toeplitz(markov_parameters(sys2, p + 1)[1:])
    obs = np.vstack([cl.system.C[:1] @ np.linalg.matrix_power(cl.system.A, k + 1) for k in range(p)])
    assert rel_err(L.y_free, P2 @ v[:p] + v[1:] + obs @ x0) < RTOL
    # Eq. (37)-(40), sample-aligned: u(k) = K1 C_hat x(k) + K2 r(k), x(k) from r(0..k-1)
    Chat = np.hstack([np.eye(n), -np.eye(n)])
    hat = M.StateSpace(cl.system.A, cl.system.B[:, :1], K1 @ Chat, None, T0)
    Phat = toeplitz(markov_parameters(hat, p + 1)[1:])  # K1 C_hat A^i B1, i = 0..p-1
    assert rel_err(L.Pz, K2[0, 0] * np.eye(p) + np.eye(p, k=-1) @ Phat) < RTOL


def test_with_rate_outputs():
    cl = M.with_rate_outputs(M.reference_loop(), ["u"])
    assert cl.z_names == ("u", "u_rate") and cl.z_offsets == (1, 1)
    p = 50
    r = np.sin(np.linspace(0, 3, p))
    _, z = lift(cl, p).predict(r)
    z = z.reshape(p, 2)
    u = np.r_[0.0, z[:, 0]]  # u(0) = 0 at rest
    assert rel_err(z[:, 1], np.diff(u) / T0) < RTOL


def test_loop_constructor_errors():
    rng = np.random.default_rng(70)
    Ap, Bu, Cy = siso_plant(rng)
    plant = M.StateSpace(Ap, Bu, Cy, None, T0)
    with pytest.raises(M.ModelError, match="feedthrough"):
        M.unity_feedback_loop(M.StateSpace(Ap, Bu, Cy, [[1.0]], T0), M.proportional(1.0, T0))
    with pytest.raises(M.ModelError, match="sample times"):
        M.unity_feedback_loop(plant, M.proportional(1.0, 0.02))
    with pytest.raises(M.ModelError, match="inputs"):
        M.unity_feedback_loop(plant, M.proportional(np.ones((1, 2)), T0))
    with pytest.raises(M.ModelError, match="discrete"):
        M.unity_feedback_loop(M.StateSpace(Ap, Bu, Cy), M.proportional(1.0, T0))
    with pytest.raises(M.ModelError, match="K1"):
        M.observer_feedback_loop(plant, np.ones((1, 2)), np.ones((1, 1)), np.ones((3, 1)))
    with pytest.raises(M.ModelError, match="offset must be 0"):
        M.ClosedLoop(M.plant_input_loop(plant).system, 1, 1, ("u",), z_offsets=(1,))
    with pytest.raises(M.ModelError, match="z_names"):
        M.ClosedLoop(M.plant_input_loop(plant).system, 1, 1, ())


# ----------------------------------------------------------------------------- reference scenario


def test_reference_loop_defaults_and_zero():
    cl = M.reference_loop({})
    assert cl.ny == 1 and cl.z_names == ("u",) and cl.z_offsets == (1,)
    assert cl.state_names == ("q", "qd", "u", "q_prev")
    w_to_q = M.link_plant().system.select(outputs=[0])
    z = sampled_zeros(w_to_q)
    assert len(z) == 2
    assert np.min(np.abs(z + 3.31)) < 0.01  # the reference scenario: a zero near -3.31
    assert np.sum(np.abs(z) > 1) == 1
    # the loop keeps the plant's zeros (and gains one at 0 from the rate filter)
    zc = sampled_zeros(cl)
    assert np.min(np.abs(zc + 3.3109)) < 1e-3


def test_reference_loop_params_dict():
    base = M.reference_loop()
    same = M.reference_loop({"I": 10, "b": 1, "tau": 0.02, "Kp": 1000, "Kv": 0.14, "T": 0.01,
                             "u_max": 115.0, "noise_std": 0.0})  # other plant keys ignored
    assert np.allclose(base.system.A, same.system.A) and np.allclose(base.system.B, same.system.B)
    other = M.reference_loop({"T": 0.005, "Kp": 500})
    assert other.dt == 0.005
    for bad in ({"I": 0}, {"tau": -1}, {"Kp": "x"}, {"T": float("nan")}, {"Kv": -0.1}, {"b": True}):
        with pytest.raises(M.ModelError, match=list(bad)[0]):
            M.reference_loop(bad)
    with pytest.raises(M.ModelError, match="controller"):
        M.reference_loop({"controller": "lqr"})
    cmd = M.reference_loop(constrain_command=True)
    assert cmd.z_names == ("w", "u") and cmd.z_offsets == (0, 1)


def reference_by_ode(r: np.ndarray, I=10.0, b=1.0, tau=0.02, Kp=1000.0, Kv=0.14, T=0.01):
    """Continuous plant and actuator integrated numerically; the controller as its difference equation."""
    x = np.zeros(3)  # q, qd, u
    q_prev = None
    q, u, w = [x[0]], [x[2]], []
    for k in range(len(r)):
        qk = x[0]
        q_prev = qk if q_prev is None else q_prev
        f = qk + Kv * (qk - q_prev) / T
        q_prev = qk
        wk = Kp * (r[k] - f)
        sol = scipy.integrate.solve_ivp(
            lambda t, s, wk=wk: [s[1], (s[2] - b * s[1]) / I, (wk - s[2]) / tau],
            (0.0, T), x, method="DOP853", rtol=1e-12, atol=1e-13)
        x = sol.y[:, -1]
        q.append(x[0])
        u.append(x[2])
        w.append(wk)
    return np.array(q), np.array(u), np.array(w)


def test_reference_loop_matches_continuous_integration():
    p = 100
    t = np.arange(p) * 0.01
    r = 2.35 * (t / 1.0) ** 2 * (3 - 2 * t / 1.0)  # a smooth 1 s rotation
    q, u, w = reference_by_ode(r)
    cl = M.reference_loop(constrain_command=True)
    yq, z = lift(cl, p).predict(r)
    z = z.reshape(p, 2)
    assert np.max(np.abs(yq - q[1:])) < 1e-8 * np.max(np.abs(q))
    assert np.max(np.abs(z[:, 1] - u[1:])) < 1e-8 * np.max(np.abs(u))
    assert np.max(np.abs(z[:, 0] - w)) < 1e-8 * np.max(np.abs(w))


@pytest.mark.parametrize("controller", ["p_rate", "pd", "pid"])
def test_reference_loop_matches_sim_plant_physics_when_unsaturated(controller):
    physics = pytest.importorskip("sim_plant.physics")
    params_mod = pytest.importorskip("sim_plant.params")
    cfg = {"controller": controller, "Kd": 20.0 if controller != "p_rate" else 0.0,
           "Ki": 50.0 if controller == "pid" else 0.0, "u_max": 1e9, "u_min": -1e9}
    params = params_mod.PlantParams.from_dict(cfg)
    p = params.p
    r = np.sin(np.linspace(0.0, 3.0, p)) + 0.3
    trial = physics.simulate_trial(params, r)
    cl = M.reference_loop(cfg)
    y, z = lift(cl, p).predict(r)
    assert rel_err(y, trial.position[1:]) < 1e-9
    assert rel_err(z, trial.applied_torque[1:]) < 1e-9
