"""The ILC of an n-link arm (issue 16): its model, its desired move and its learner. ROS-free.

The ILC's model of the arm is ``sim_plant.arm`` with the model file's parameters (the
independent check of that model is the arm's own test: its linearisation against direct
simulation). The coupled mechanics are nonlinear, so the lifted model of a trial is the
closed loop *linearised along a reference* r0 (``sim_plant.arm.linearise``: every joint's
controller, actuator lag and the links), lifted as a linear time-varying system
(``core.models.ltv.lift_ltv``)::

    y = y_nom(r0) + P(r0) (r - r0),   z = z_nom(r0) + Pz(r0) (r - r0)

exact to first order in r - r0; every law of ``core.laws`` takes it as it takes the
time-invariant lifting (Eqs. 5, 24 with time-varying Markov parameters).

:class:`ArmLearner` is the :class:`~ilc_qp_ros.core.learner.IterativeLearner` of the arm. Its
law's model is linearised along the current reference every trial (``model_update``
every_trial) or once along the desired trajectory (once). The limits are imposed on the
model's *nonlinear* prediction of the torque: the update's QP bounds the torque of the next
trial as z_model(r_j) + Pz delta (the base is the nonlinear model's torque for the reference
in force, not the linear model's), and before a reference is published its torque is
predicted by the nonlinear model again (a simulation of the loop without its clamps, or the
nominal run of the next linearisation); where that breaks a limit (the linear step
overshoots on the curved dynamics) the reference is moved to the nearest one that the
model, linearised there, keeps within the limits (the Fig. 3 projection of
``core.laws.feasibility``), and again, until the nonlinear prediction holds every limit.
That nonlinear run (``sim_plant.arm``'s compiled trial, a few ms at 2 joints x p = 100) is
in every update, with model_update once too: the linear prediction alone is not
safe for this arm (measured on the two-link scenario: from the model's accumulated linear
increments the second reference's nonlinear torque was 2.3 times the shoulder's limit). The
projections aim at limits drawn in by :data:`LIMIT_MARGIN` of their magnitude, so that the
iteration, which converges linearly, ends after a few steps. The first reference is the
desired trajectory made feasible the same way.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from sim_plant.arm import ArmParams, ideal_reference, linearise, simulate_arm

from .core.laws import FeasibleReference, LawInputError, LearningLaw, Limits, UpdateResult, UpdateStatus, check_vector
from .core.learner import IterativeLearner
from .core.lifting import LiftedModel
from .core.models.ltv import LTVSystem, lift_ltv
from .core.sparse_ltv import SparseLTVModel
from .core.trajectory import DEFAULT_SMOOTHING, DesiredTrajectory, optimal_move

__all__ = ["ArmLearner", "ArmModel", "LIMIT_MARGIN", "MAX_CORRECTIONS", "desired_move", "working_limits"]

#: The projections of :class:`ArmLearner` aim at limits drawn in by this fraction of their magnitude.
LIMIT_MARGIN = 1e-6
#: Projections onto the limits at most per reference (each one linearisation of the arm).
MAX_CORRECTIONS = 8


class ArmModel:
    """The ILC's model of an n-link arm: ``sim_plant.arm`` with the model file's parameters.

    Attributes:
        params: the model's :class:`~sim_plant.arm.ArmParams`. n, p, T: joints, samples, s.
        linearisations, simulations: how many of each were run (for the diagnostics).
        system: the LTV system of the last linearisation (``core.models.ltv.LTVSystem``), or None.
    """

    def __init__(self, params: ArmParams, formulation: str = "condensed") -> None:
        if formulation not in ("condensed", "sparse"):
            raise ValueError(f"formulation must be condensed or sparse, got {formulation!r}")
        self.params = params
        self.formulation = formulation
        self.n, self.p, self.T = params.links, params.p, params.T
        big = (1e12,) * params.links  # the loop without its clamps: what the linear model describes
        self._free = params.replace(u_max=big, u_min=tuple(-b for b in big), noise_std=0.0)
        self.linearisations = 0
        self.simulations = 0
        self.system: LTVSystem | None = None

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.params.joint_names

    def lifted(self, r: np.ndarray) -> tuple[LiftedModel | SparseLTVModel, np.ndarray]:
        """(the lifted model linearised along r (p*n,), the nonlinear model's torque z(1..p) (p*n,)).

        The model is ``lift_ltv``'s dense LiftedModel (formulation condensed) or the banded
        ``SparseLTVModel`` of the same linearisation (sparse: the n*p stage-KKT law)."""
        r2 = np.asarray(r, dtype=float).reshape(self.p, self.n)
        lin = linearise(self.params, r2)
        self.linearisations += 1
        system = self.system = LTVSystem.from_arrays(lin.A, lin.B, lin.Cy, lin.Cz, lin.Dz, lin.dt,
                                                     z_names=tuple(f"u[{j}]" for j in self.joint_names))
        build = SparseLTVModel if self.formulation == "sparse" else lift_ltv
        model = build(system, self.p, r_nominal=r2, y_nominal=lin.y_nom, z_nominal=lin.z_nom)
        return model, lin.z_nom[1:].reshape(-1)

    def torque(self, r: np.ndarray) -> np.ndarray:
        """The nonlinear model's actuator torque z(1..p) (p*n,) for reference r (the loop without its clamps)."""
        self.simulations += 1
        return simulate_arm(self._free, np.asarray(r, dtype=float)).applied_torque[1:].reshape(-1)

    def reference_for(self, traj: DesiredTrajectory) -> np.ndarray | None:
        """The reference (p*n,) under which the model reproduces ``traj`` exactly, or None when the
        trajectory has no torque: its controller outputs w follow from the torque samples by the lag,
        u(k+1) = a u(k) + (1 - a) w(k), a = exp(-T/tau), and the controllers are inverted for them."""
        if traj.u is None or traj.q.ndim != 2 or traj.q.shape != (self.p + 1, self.n):
            return None
        a = np.exp(-self.T / np.asarray(self.params.tau, dtype=float))
        w = (traj.u[1:] - a * traj.u[:-1]) / (1.0 - a)
        return ideal_reference(self.params, traj.q, w).reshape(-1)


def desired_move(params: ArmParams, *, direction: np.ndarray, u_max: np.ndarray, u_min: np.ndarray,
                 smoothing: float = DEFAULT_SMOOTHING) -> DesiredTrajectory:
    """:func:`~ilc_qp_ros.core.trajectory.optimal_move` on the arm of ``params`` (its own sampled map, open loop)."""
    n = params.links
    open_loop = params.replace(controller=("open_loop",) * n)
    return optimal_move(lambda w: linearise(open_loop, w), p=params.p, T=params.T, u_max=u_max, u_min=u_min,
                        direction=direction, q_index=range(n), qd_index=range(n, 2 * n),
                        u_index=range(2 * n, 3 * n), smoothing=smoothing)


def working_limits(limits: Limits, margin: float = LIMIT_MARGIN) -> Limits:
    """The limits each drawn in by ``margin`` of its magnitude (rates and step bound unchanged)."""
    lo, hi = np.asarray(limits.lower, dtype=float), np.asarray(limits.upper, dtype=float)
    return Limits(lower=lo + margin * np.abs(lo), upper=hi - margin * np.abs(hi), rate_lower=limits.rate_lower,
                  rate_upper=limits.rate_upper, step_bound=limits.step_bound)


class ArmLearner(IterativeLearner):
    """The learner of an arm: re-linearises its model and keeps the nonlinear torque within the limits.

    Args:
        model: the :class:`ArmModel`. make_law: the law on a lifted model (its limits are the
            working limits, :func:`working_limits` of ``limits``). y_desired: (p*n,).
        limits: the limits (per joint); None: unconstrained (no corrections).
        linearise_at: the reference (p*n,) to linearise along first (the desired trajectory's
            own reference; default y_desired). every_trial: re-linearise along every reference.
        dt: sample time. z_initial: the torques at k = 0 (rate limits).

    Attributes (besides IterativeLearner's): corrections (projections of the last
    reference), the model (the current lifted model).
    """

    def __init__(self, model: ArmModel, make_law: Callable[[LiftedModel | SparseLTVModel], LearningLaw],
                 y_desired: np.ndarray, *,
                 limits: Limits | None, linearise_at: np.ndarray | None = None, every_trial: bool = True,
                 dt: float | None = None, z_initial: np.ndarray | None = None) -> None:
        self.arm = model
        self.make_law = make_law
        self.every_trial = every_trial
        self.true_limits = limits
        self._dt, self._z_initial = dt, z_initial
        n_y = model.p * model.n
        y = check_vector(y_desired, n_y, "y_desired")
        lifted, _ = model.lifted(y if linearise_at is None else check_vector(linearise_at, n_y, "linearise_at"))
        super().__init__(make_law(lifted), y, project_initial=False, dt=dt)
        self.corrections = 0
        r0, lifted0, z0, k, first = self._feasible(y, y, lifted=None)
        if r0 is None:
            raise LawInputError(f"no feasible initial reference for the arm's model after {MAX_CORRECTIONS} "
                                f"projections (the desired trajectory breaks the limits by {100 * first:.3g} %)")
        self._r, self._z = r0, z0
        self._lifted = lifted0
        if every_trial and lifted0 is not None:
            self._use(lifted0)
        self.projection = FeasibleReference(ok=True, status=str(UpdateStatus.OK), r=r0.copy(), z_predicted=z0.copy(),
                                            adjusted=k > 0, desired_violation=max(first, 0.0),
                                            max_violation=max(self._violation(z0), 0.0),
                                            message=f"{k} projection(s) onto the limits of the nonlinear model")

    # ---- helpers ---------------------------------------------------------------------
    def _use(self, lifted: LiftedModel | SparseLTVModel) -> None:
        self.law = self.make_law(lifted)
        self.model = self.law.model  # the lifted model, as the law holds it

    def _violation(self, z: np.ndarray) -> float:
        """Largest limit violation of torques z (p*n,) relative to each limit's magnitude (< 0: inside)."""
        if self.true_limits is None:
            return -np.inf
        lo = np.tile(np.asarray(self.true_limits.lower, dtype=float), self.p)
        hi = np.tile(np.asarray(self.true_limits.upper, dtype=float), self.p)
        scale = np.maximum(np.maximum(np.abs(lo), np.abs(hi)), 1e-300)
        return float(np.max(np.maximum(z - hi, lo - z) / scale))

    def _feasible(self, r: np.ndarray, target: np.ndarray, *, lifted: LiftedModel | SparseLTVModel | None
                  ) -> tuple[np.ndarray | None, LiftedModel | SparseLTVModel | None, np.ndarray, int, float]:
        """(reference, its lifted model or None, its nonlinear torque, projections made, first violation).

        ``r`` is kept when the nonlinear model's torque holds every limit; else it is replaced by
        the projection of ``target`` onto the working limits of the model linearised at it, and
        so on (reference None: not within MAX_CORRECTIONS)."""
        first = np.nan
        for k in range(MAX_CORRECTIONS + 1):
            if lifted is None and (self.every_trial or k > 0):
                lifted, z = self.arm.lifted(r)
            elif lifted is None:
                z = self.arm.torque(r)
            else:
                z = lifted.predict(r)[1]
            v = self._violation(z)
            first = v if k == 0 else first
            if v <= 0.0:
                return r, lifted, z, k, first
            if k == MAX_CORRECTIONS:
                break
            if lifted is None:
                lifted, z = self.arm.lifted(r)
            assert self.true_limits is not None
            proj = self.make_law(lifted).project_feasible(working_limits(self.true_limits), target, dt=self._dt,
                                                          z_initial=self._z_initial)
            if not proj.ok or proj.r is None:
                return None, None, z, k, first
            r, lifted = proj.r, None
        return None, None, z, MAX_CORRECTIONS, first

    # ---- the trial update --------------------------------------------------------------
    def restore(self, reference: np.ndarray, j: int) -> None:
        """Resume from a saved reference: its model and nonlinear torque are recomputed."""
        super().restore(reference, j)
        if self.every_trial:
            lifted, self._z = self.arm.lifted(self._r)
            self._use(lifted)
        else:
            self._z = self.arm.torque(self._r)

    def update(self, y_measured: np.ndarray, z_measured: np.ndarray | None = None
               ) -> tuple[np.ndarray | None, UpdateResult]:
        """Learn from trial j (as IterativeLearner.update); the base of the torque limits is the nonlinear
        model's torque for r_j unless ``z_measured`` is given, and r_{j+1} is projected until the nonlinear
        model keeps it within the limits."""
        e = self.error(y_measured)
        z = self._z if z_measured is None else check_vector(z_measured, self.p * self.nz, "z_measured")
        result = self._learn(e, z)
        if not result.ok or result.step is None:
            return None, result
        candidate = self._r + result.step
        r_next, lifted, z_next, k, _ = self._feasible(candidate, candidate, lifted=None)
        self.corrections = k
        if r_next is None:
            self.failures += 1
            refused = UpdateResult(ok=False, status=str(UpdateStatus.LIMIT_VIOLATION), step=None, z_predicted=None,
                                   iterations=result.iterations, solve_time_s=result.solve_time_s,
                                   message=f"the nonlinear model's torque breaks a limit after {k} projection(s)")
            self.last_result = refused
            return None, refused
        result.step = r_next - self._r
        result.z_predicted = z_next
        if k:
            result.message += f"; {k} projection(s) onto the limits of the nonlinear model"
        self._r, self._z = r_next, z_next
        self.j += 1
        if self.every_trial and lifted is not None:
            self._use(lifted)
        return self._r.copy(), result
