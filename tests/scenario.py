"""The reference scenario, shared by the core and the ROS tests.

Two independent builds of the same loop (the project's scenario: one-link robot
I q'' + b q' = u, I = 10 kg m^2, b = 1 N m s/rad, a first-order actuator lag tau = 0.02 s
whose output is limited to +/-115 N m, P control Kp = 1000 N m/rad with rate feedback
Kv = 0.14 s, zero-order hold T = 0.01 s, p = 100 samples):

- the *oracle* (``reference_loop``, ``lift``, ``reference_model``): written here from the
  equations, discretised with scipy and lifted by a plain loop over Markov parameters
  (rows: output at samples 1..p, time-major), independent of ``core/models`` and
  ``core/lifting``;
- the *core* build (``core_model``, ``core_loop``) and the Section VII desired trajectory
  (``desired``), cached, as the tests of other modules use them;
- ``learn_on_the_plant``: the core's whole design learning against the sim_plant physics.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Iterator

import numpy as np
from scipy.signal import cont2discrete

#: The repository's root, and the plant's parameter files.
REPO = Path(__file__).resolve().parents[1]
PLANT_CONFIG = REPO / "sim_plant" / "config"
#: Actuator torque limit of the scenario, N m.
LIMIT = 115.0
#: Samples per trial.
P = 100


@dataclass(frozen=True)
class Lifted:
    """LiftedModel-like container (the attributes the laws use)."""

    p: int
    m: int
    ny: int
    nz: int
    P: np.ndarray
    Pz: np.ndarray
    y_free: np.ndarray
    z_free: np.ndarray
    z_names: tuple = ("u",)


def lift(A, B, C, p, x0=None) -> tuple[np.ndarray, np.ndarray]:
    """Toeplitz of Markov parameters C A^i B (rows: output at samples 1..p) and the free response."""
    n, m = B.shape
    q = C.shape[0]
    P = np.zeros((p * q, p * m))
    Ak = np.eye(n)
    for i in range(p):
        blk = C @ Ak @ B
        for j in range(p - i):
            P[(i + j) * q:(i + j + 1) * q, j * m:(j + 1) * m] = blk
        Ak = A @ Ak
    free = np.zeros(p * q)
    if x0 is not None:
        x = np.asarray(x0, float)
        for k in range(p):
            x = A @ x
            free[k * q:(k + 1) * q] = C @ x
    return P, free


def reference_loop(T=0.01, I=10.0, b=1.0, tau=0.02, Kp=1000.0, Kv=0.14):
    """The scenario's loop from its equations: one-link robot, actuator lag, P control with rate feedback, ZOH.

    Closed-loop state [q, q', u, q(k-1)]; y = q, z = u (the lagged actuator torque).
    """
    Ac = np.array([[0, 1, 0], [0, -b / I, 1 / I], [0, 0, -1 / tau]])
    Bc = np.array([[0], [0], [1 / tau]])
    Ad, Bd, *_ = cont2discrete((Ac, Bc, np.eye(3), np.zeros((3, 1))), T, method="zoh")
    K = np.array([-Kp * (1 + Kv / T), 0, 0, Kp * Kv / T])     # w = Kp r + K x
    A = np.zeros((4, 4))
    A[:3, :3] = Ad
    A[3, 0] = 1.0
    Bw = np.zeros((4, 1))
    Bw[:3] = Bd
    return A + Bw @ K[None, :], Bw * Kp, np.array([[1.0, 0, 0, 0]]), np.array([[0, 0, 1.0, 0]])


def reference_model(p: int = P) -> Lifted:
    """The oracle's lifted reference loop (y = q, z = u)."""
    A, B, Cy, Cz = reference_loop()
    Pm, yf = lift(A, B, Cy, p, np.zeros(4))
    Pz, zf = lift(A, B, Cz, p, np.zeros(4))
    return Lifted(p, 1, 1, 1, Pm, Pz, yf, zf)


@lru_cache(maxsize=None)
def core_loop(**params):
    """The core's reference loop (``core.models.reference_loop``), with parameter overrides."""
    from ilc_qp_ros.core.models import reference_loop as core_reference_loop

    return core_reference_loop(dict(params))


@lru_cache(maxsize=None)
def core_model(p: int = P):
    """The core's lifting of the reference loop over p samples (do not modify: it is shared)."""
    from ilc_qp_ros.core.lifting import lift as core_lift

    return core_lift(core_loop(), p)


@lru_cache(maxsize=None)
def desired(p: int = P, u_max: float = LIMIT):
    """The Section VII optimal-rotation desired trajectory of the scenario."""
    from ilc_qp_ros.core.trajectory import optimal_rotation

    return optimal_rotation(10.0, 1.0, 0.02, 0.01, p, u_max)


@dataclass(frozen=True)
class PlantTrial:
    """One trial of :func:`learn_on_the_plant`: the reference run, the plant's result, the error,
    and the learner's update after it (the next reference, None where the update refused)."""

    reference: np.ndarray
    result: Any
    error: np.ndarray
    next_reference: np.ndarray | None
    update: Any


def learn_on_the_plant(design, trials: int) -> Iterator[PlantTrial]:
    """``design`` (``ilc_qp_ros.design.build_design``) learning against the sim_plant physics
    (default parameters), in-process: the next trial runs the updated reference, or the same one
    where the update refused."""
    from sim_plant.params import PlantParams
    from sim_plant.physics import Plant

    learner = design.learner
    plant = Plant(PlantParams())
    r = learner.initial_reference()
    for _ in range(trials):
        res = plant.run_trial(r)
        y, z = res.measured[1:], res.demanded_torque[1:]
        e = learner.error(y)
        r_next, result = learner.update(y, z)
        yield PlantTrial(r, res, e, r_next, result)
        if r_next is not None:
            r = r_next


def small_model(p: int = 16, seed: int = 0, m: int = 1, x0_scale: float = 0.0) -> Lifted:
    """A random stable discrete system with m inputs, m tracked outputs and m constrained ones."""
    rng = np.random.default_rng(seed)
    n = 3 * m
    A = rng.standard_normal((n, n))
    A *= 0.8 / max(abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((n, m))
    Cy = rng.standard_normal((m, n))
    Cz = rng.standard_normal((m, n)) * 3.0
    x0 = x0_scale * rng.standard_normal(n)
    P, yf = lift(A, B, Cy, p, x0)
    Pz, zf = lift(A, B, Cz, p, x0)
    # make the first Markov parameter well away from zero (CB != 0)
    P += np.kron(np.eye(p), 0.5 * np.eye(m))
    Pz += np.kron(np.eye(p), 1.0 * np.eye(m))
    return Lifted(p, m, m, m, P, Pz, yf, zf, tuple(f"z{i}" for i in range(m)))


def safe_phi(cls, L, fraction=0.5) -> float:
    """fraction of the contraction bound: 2/sigma_max^2 (Eq. 43) or 2/sigma_max (Eq. 44) of P_D."""
    from ilc_qp_ros.core.deletion import Deletion
    from ilc_qp_ros.core.laws import ContractionMappingILC

    smax = np.linalg.norm(Deletion.every_other(L.p, L.ny).rows(L.P), 2)
    return fraction * (2 / smax**2 if cls is ContractionMappingILC else 2 / smax)
