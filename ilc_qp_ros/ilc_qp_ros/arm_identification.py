"""Grey-box identification of an n-link arm from its trials (issues 15, 16). ROS-free.

The FIR estimator of ``core.identification`` describes a time-invariant linear loop; the arm's
loop is neither. Its rigid-body dynamics, though, are *linear in its base parameters*
(the standard answer for robot arms): with theta_i = q_1 + ... + q_i the absolute link
angles, ``sim_plant.arm``'s model ``M(q) q'' + c(q, q') + g(q) + B q' = u`` reads::

    u = S' ht + B q',   ht_a = D_a theta_a'' + sum_{b != a} W_ab (cos(theta_a - theta_b) theta_b''
                                                                + sin(theta_a - theta_b) theta_b'^2)
                                             + G_a sin(theta_a)

with D_a = W_aa + I_a, W = L' diag(m) L (``sim_plant.arm.Dynamics``) and G_a the gravity
moments: every joint torque is a regressor row Y(q, q', q'') times the base parameters
beta = (D_1..D_n, W_ab (a < b), G_1..G_n when gravity acts, b_1..b_n). The individual masses,
lengths, centres of mass and inertias are *not* identifiable from joint data (only these
combinations enter the motion); :func:`realize` picks the physical parameters nearest (in
log scale) to the model file's that have the identified base parameters, so that
``sim_plant.arm``'s simulation and linearisation run on the identified arm.

Estimator, in two stages:

1. Equation error (linear least squares, column-scaled): q' and q'' from a quintic spline
   through the sampled positions, the regressor against the measured (applied) torque. Only
   samples are recorded (a robot's record: position, effort), so the derivatives carry the
   spline's error where the torque has kinks (every sample: the actuator's lag of a held
   command): measured on the two-link scenario's probe 0.2-0.9 % on the inertia parameters, up
   to 10 % on the friction; with position noise the second derivatives can make it unphysical.
   It is a starting point only.
2. Output error (Gauss-Newton, ``scipy.optimize.least_squares``), from the equation error's
   estimate, the file's base parameters and the equation error's on a smoothing spline, in the
   order the records fit them, keeping the best fit (a fit to rounding ends the search): the trials are simulated
   again as they ran -- the recorded references through the model file's controllers and
   actuator lags (known structure, not fitted) into the arm of the candidate base parameters,
   clamps included -- and the residual is the measured torque and the position (times each
   joint's proportional gain, in N m) minus the simulated. The simulation is the plant's own
   sampled map, so on noise-free data the fit converges to the true base parameters to the
   integration's accuracy (1e-13 on the two-link scenario, tests/core/test_arm_identification.py).
   Position noise is not simulated (the controllers fed it back in the trial): 1e-5 rad of it
   leaves the base parameters 0.02-2.3 % off, 1e-4 rad up to 120 % (``bench/arm_identification.py``).

The learner (:class:`IdentifiedArmLearner`) runs one probing trial, identifies, and learns as
``arm.ArmLearner`` on the identified arm, refitting when a trial's torque is mispredicted.

Nothing here imports ROS.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import scipy.interpolate
import scipy.optimize

from sim_plant import ParameterError
from sim_plant.arm import ArmParams, Dynamics, check_arm_reference, simulate_arm

from .arm import ArmLearner, ArmModel
from .core.laws import LearningLaw, Limits, UpdateResult, UpdateStatus, check_vector
from .core.lifting import LiftedModel
from .core.sparse_ltv import SparseLTVModel

__all__ = ["REFIT_RTOL", "ArmIdentification", "ArmIdentificationError", "ArmRecord", "IdentifiedArmLearner",
           "base_names", "base_parameters", "identify_arm", "realize", "regressor", "relative_error"]

#: A learning trial whose applied torque the identified model predicted worse than this fraction of
#: the joint's limit is refitted from (IdentifiedArmLearner).
REFIT_RTOL = 1e-6
#: The output-error stage moves each base parameter within this factor of its starting value.
OUTPUT_ERROR_RANGE = 10.0
#: An output-error fit whose RMS misfit is below this fraction of the smallest limit fits the records to
#: their rounding (noise-free): the other starts are not tried.
FIT_RTOL = 1e-9


class ArmIdentificationError(ValueError):
    """The records cannot identify the arm (too few, malformed, or the fit failed)."""


@dataclass(frozen=True)
class ArmRecord:
    """One trial of the arm: reference (p, n), position and applied torque (p+1, n) at samples 0..p."""

    reference: np.ndarray
    position: np.ndarray
    applied: np.ndarray

    @classmethod
    def checked(cls, params: ArmParams, reference: np.ndarray, position: np.ndarray,
                applied: np.ndarray) -> "ArmRecord":
        """A record validated against the model file's shape (raises ArmIdentificationError)."""
        p, n = params.p, params.links
        try:
            r = check_arm_reference(reference, p, n)
        except ValueError as exc:
            raise ArmIdentificationError(str(exc)) from None
        q = np.asarray(position, dtype=float).reshape(p + 1, -1) if np.size(position) == (p + 1) * n else None
        u = np.asarray(applied, dtype=float).reshape(p + 1, -1) if np.size(applied) == (p + 1) * n else None
        if q is None or u is None:
            raise ArmIdentificationError(f"position and applied torque must hold ({p + 1}, {n}) samples, got "
                                         f"{np.shape(position)} and {np.shape(applied)}")
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(u))):
            raise ArmIdentificationError("the record holds a non-finite position or torque")
        return cls(r, q, u)


def _gravity(params: ArmParams) -> bool:
    return params.gravity > 0.0


def base_names(params: ArmParams) -> tuple[str, ...]:
    """Names of the base parameters, in :func:`base_parameters`' order."""
    n, names = params.links, params.joint_names
    out = [f"D[{names[a]}]" for a in range(n)]
    out += [f"W[{names[a]},{names[b]}]" for a, b in zip(*np.triu_indices(n, 1), strict=True)]
    if _gravity(params):
        out += [f"G[{names[a]}]" for a in range(n)]
    return tuple(out + [f"b[{names[a]}]" for a in range(n)])


def base_parameters(params: ArmParams) -> np.ndarray:
    """The base parameters beta of an arm (module docstring): D, W off the diagonal, G (gravity only), b."""
    d = Dynamics(params)
    parts = [np.diag(d.W) + d.inertia, d.W[np.triu_indices(params.links, 1)]]
    if _gravity(params):
        parts.append(d.G)
    return np.concatenate(parts + [d.b])


def regressor(params: ArmParams, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    """Y (S, n, len(beta)) with Y @ base_parameters(arm) the joint torques of any arm of this structure
    (links, gravity on or off) at joint positions, velocities and accelerations (S, n)."""
    q, qd, qdd = (np.atleast_2d(np.asarray(a, dtype=float)) for a in (q, qd, qdd))
    S, n = q.shape
    th, om, al = np.cumsum(q, 1), np.cumsum(qd, 1), np.cumsum(qdd, 1)
    iu = list(zip(*np.triu_indices(n, 1), strict=True))
    grav = _gravity(params)
    n_beta = n + len(iu) + (n if grav else 0) + n
    Yt = np.zeros((S, n, n_beta))  # generalised forces in absolute angles, ht
    Yt[:, np.arange(n), np.arange(n)] = al
    for k, (a, b) in enumerate(iu):
        dab = th[:, a] - th[:, b]
        Yt[:, a, n + k] = np.cos(dab) * al[:, b] + np.sin(dab) * om[:, b] ** 2
        Yt[:, b, n + k] = np.cos(dab) * al[:, a] - np.sin(dab) * om[:, a] ** 2
    if grav:
        Yt[:, np.arange(n), n + len(iu) + np.arange(n)] = np.sin(th)
    Y = np.einsum("ba,kbp->kap", np.tril(np.ones((n, n))), Yt)  # u = S' ht
    Y[:, np.arange(n), n_beta - n + np.arange(n)] = qd
    return Y


# ---------------------------------------------------------------------- realisation

def realize(beta: np.ndarray, nominal: ArmParams, *, rtol: float = 1e-10) -> ArmParams:
    """Physical parameters (masses, lengths, centres of mass, inertias, gravity as the model file's)
    whose base parameters are ``beta``, nearest to the model file's in log scale; friction b from beta.

    Raises:
        ArmIdentificationError: no physical arm has these base parameters (to ``rtol``), e.g. a
            non-positive inertia.
    """
    beta = np.asarray(beta, dtype=float)
    n = nominal.links
    if beta.shape != (len(base_names(nominal)),) or not np.all(np.isfinite(beta)):
        raise ArmIdentificationError(f"base parameters: expected {len(base_names(nominal))} finite values, "
                                     f"got {beta.shape}")
    b = beta[-n:]
    if np.any(b < 0):
        raise ArmIdentificationError(f"identified friction b = {b.tolist()} is negative")
    mech = beta[:-n]
    # x = (log m, log length, logit(com / length), log inertia): every such x is a valid arm
    ratio = np.clip(nominal.joint("com") / nominal.joint("length"), 1e-6, 1.0 - 1e-6)
    x0 = np.concatenate([np.log(nominal.joint("mass")), np.log(nominal.joint("length")), np.log(ratio / (1 - ratio)),
                         np.log(nominal.joint("inertia"))])
    scale = np.maximum(np.abs(mech), 1e-12)

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        v = x.reshape(4, n)
        length = np.exp(v[1])
        return np.exp(v[0]), length, length / (1.0 + np.exp(-v[2])), np.exp(v[3])

    def parts(x: np.ndarray) -> np.ndarray:
        m, length, lc, inertia = unpack(x)
        L = np.tril(np.broadcast_to(length, (n, n)), -1) + np.diag(lc)
        W = L.T @ (m[:, None] * L)
        out = [np.diag(W) + inertia, W[np.triu_indices(n, 1)]]
        if _gravity(nominal):
            out.append(nominal.gravity * (m @ L))
        return np.concatenate(out)

    reg = 1e-9  # a weak pull to the file's parameters: it only picks among the arms that fit exactly

    def residual(x: np.ndarray) -> np.ndarray:
        return np.concatenate([(parts(x) - mech) / scale, reg * (x - x0)])

    def jacobian(x: np.ndarray) -> np.ndarray:  # complex step: exact to rounding
        J = np.empty((len(mech), len(x)))
        for i in range(len(x)):
            xi = x.astype(complex)
            xi[i] += 1e-30j
            J[:, i] = parts(xi).imag / 1e-30 / scale
        return np.vstack([J, reg * np.eye(len(x))])

    sol = scipy.optimize.least_squares(residual, x0, jac=jacobian, method="lm", xtol=1e-15, ftol=1e-15,
                                       gtol=1e-15, max_nfev=200)
    miss = float(np.max(np.abs(parts(sol.x) - mech) / scale))
    if miss > rtol:
        values = dict(zip(base_names(nominal), beta.tolist(), strict=True))
        raise ArmIdentificationError(f"no physical arm has the identified base parameters (closest misses by "
                                     f"{miss:.3g} relative): {values}")
    m, length, lc, inertia = (tuple(float(a) for a in v) for v in unpack(sol.x))
    try:
        return nominal.replace(mass=m, length=length, com=lc, inertia=inertia, b=tuple(float(v) for v in b))
    except ParameterError as exc:
        raise ArmIdentificationError(f"the identified arm is not a valid arm: {exc}") from None


# ---------------------------------------------------------------------- estimator


@dataclass
class ArmIdentification:
    """The result of :func:`identify_arm`.

    Attributes:
        params: the identified arm (``realize`` of beta; controllers, lags, limits as the model file's).
        beta: the base parameters; beta_equation: those of the equation-error stage.
        names: their names. torque_rms, position_rms: per joint, the output-error fit's residual
            RMS (N m, rad) over the records; torque_max: its largest torque residual per joint, N m.
            simulations: arm simulations the fit ran.
    """

    params: ArmParams
    beta: np.ndarray
    beta_equation: np.ndarray
    names: tuple[str, ...]
    torque_rms: np.ndarray
    position_rms: np.ndarray
    torque_max: np.ndarray
    simulations: int = 0
    records: int = 0
    notes: list[str] = field(default_factory=list)


def _equation_error(nominal: ArmParams, records: Sequence[ArmRecord], *, smoothing: bool = False) -> np.ndarray:
    """Least squares of the regressor on the applied torque, q' and q'' from a quintic spline through the
    positions (``smoothing``: a cubic smoothing spline per joint, its penalty by generalised cross-validation)."""
    rows, rhs = [], []
    t = np.arange(nominal.p + 1) * nominal.T
    for rec in records:
        if smoothing:
            splines = [scipy.interpolate.make_smoothing_spline(t, rec.position[:, j]) for j in range(nominal.links)]
            qd = np.column_stack([sp(t, 1) for sp in splines])
            qdd = np.column_stack([sp(t, 2) for sp in splines])
        else:
            spline = scipy.interpolate.make_interp_spline(t, rec.position, k=5)
            qd, qdd = spline(t, 1), spline(t, 2)
        Y = regressor(nominal, rec.position, qd, qdd)
        rows.append(Y.reshape(-1, Y.shape[2]))
        rhs.append(rec.applied.reshape(-1))
    A, y = np.vstack(rows), np.concatenate(rhs)
    col = np.linalg.norm(A, axis=0)
    if np.any(col == 0.0):
        idle = [base_names(nominal)[i] for i in np.flatnonzero(col == 0)]
        raise ArmIdentificationError(f"the records do not excite {idle}")
    sol, _, rank, sv = np.linalg.lstsq(A / col, y, rcond=None)
    if rank < A.shape[1] or sv[-1] < 1e-8 * sv[0]:
        raise ArmIdentificationError(f"the records excite too few directions of the base parameters "
                                     f"(condition {sv[0] / max(sv[-1], 1e-300):.3g})")
    return sol / col


def identify_arm(nominal: ArmParams, records: Sequence[ArmRecord], *, start: np.ndarray | None = None,
                 refine: bool = True, max_nfev: int = 12) -> ArmIdentification:
    """Identify the base parameters of the arm behind ``records`` (module docstring).

    Args:
        nominal: the model file: structure (links, gravity on or off, controllers, lags, limits, T, p)
            and the prior of the physical parameters that :func:`realize` picks among.
        records: the trials (at least one; a trial with clamped samples is simulated with its clamps).
        start: base parameters to start the output-error stage from instead of the equation error's
            (e.g. the last identification's, when refining).
        refine: run the output-error stage (else the equation error's estimate is the result).
        max_nfev: output-error residual evaluations at most (each simulates every record).

    Raises:
        ArmIdentificationError: no record, too little excitation, or no physical arm fits.
    """
    if not records:
        raise ArmIdentificationError("no record to identify the arm from")
    n = nominal.links
    names = base_names(nominal)
    beta_eq = _equation_error(nominal, records)
    plant0 = nominal.replace(noise_std=0.0)
    gain = np.maximum(np.abs(nominal.joint("Kp")), 1.0)  # position residual in N m, as the controller sees it
    sims = [0]

    def simulate(beta: np.ndarray) -> list:
        arm = realize(beta, plant0, rtol=1e-9)
        sims[0] += len(records)
        return [simulate_arm(arm, rec.reference) for rec in records]

    def misfit(beta: np.ndarray) -> np.ndarray:
        try:
            runs = simulate(beta)
        except ArmIdentificationError:
            return np.full(2 * len(records) * (nominal.p + 1) * n, 1e6)
        return np.concatenate([np.concatenate([(run.applied_torque - rec.applied).ravel(),
                                               ((run.position - rec.position) * gain).ravel()])
                               for run, rec in zip(runs, records, strict=True)])

    # the starts, in order of their misfit: the one given, else the equation error's, the file's and the
    # equation error's on a smoothing spline (with noisy positions the interpolating spline's second
    # derivatives make the first a poor start, from which the fit can stop in a local minimum)
    starts = [np.asarray(start, dtype=float)] if start is not None else \
        [beta_eq, base_parameters(nominal), _equation_error(nominal, records, smoothing=True)]
    labels = ["given"] if start is not None else ["equation error", "file", "equation error, smoothed"]
    costs = [float(np.sum(misfit(b) ** 2)) for b in starts]
    order = np.argsort(costs)
    notes: list[str] = []
    scale = np.maximum(np.abs(nominal.joint("u_max")), np.abs(nominal.joint("u_min")))
    best: tuple[float, np.ndarray] | None = None
    for i in order:
        beta0 = starts[i]
        if not refine:
            best = (costs[i], beta0)
            break

        def residual(x: np.ndarray, beta0: np.ndarray = beta0) -> np.ndarray:
            return misfit(beta0 * np.exp(x))

        bound = math.log(OUTPUT_ERROR_RANGE)
        sol = scipy.optimize.least_squares(residual, np.zeros(len(beta0)), method="trf", bounds=(-bound, bound),
                                           diff_step=1e-7, xtol=1e-12, ftol=1e-14, max_nfev=max_nfev)
        if not np.all(np.isfinite(sol.x)):
            continue
        cost = 2.0 * float(sol.cost)
        notes.append(f"output error from the {labels[i]}'s start: {sol.nfev} evaluations, misfit {cost:.3g} "
                     f"(start {costs[i]:.3g}), {sol.message}")
        if best is None or cost < best[0]:
            best = (cost, beta0 * np.exp(sol.x))
        # a fit to the records' rounding (noise-free records) needs no other start
        if math.sqrt(cost / sol.fun.size) <= FIT_RTOL * float(np.min(scale)):
            break
    if best is None:
        raise ArmIdentificationError("the output-error fit diverged from every start")
    beta = best[1]
    params = realize(beta, plant0)
    runs = [simulate_arm(params, rec.reference) for rec in records]
    sims[0] += len(records)
    du = np.concatenate([run.applied_torque - rec.applied for run, rec in zip(runs, records, strict=True)])
    dq = np.concatenate([run.position - rec.position for run, rec in zip(runs, records, strict=True)])
    return ArmIdentification(params=params.replace(noise_std=nominal.noise_std), beta=beta, beta_equation=beta_eq,
                             names=names, torque_rms=np.sqrt(np.mean(du**2, axis=0)),
                             torque_max=np.max(np.abs(du), axis=0),
                             position_rms=np.sqrt(np.mean(dq**2, axis=0)), simulations=sims[0],
                             records=len(records), notes=notes)


def relative_error(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """|estimate - truth| / |truth| per parameter."""
    truth = np.asarray(truth, dtype=float)
    return np.abs(np.asarray(estimate, dtype=float) - truth) / np.maximum(np.abs(truth), math.ulp(1.0))


# ---------------------------------------------------------------------- the learner


class IdentifiedArmLearner(ArmLearner):
    """``model_source: identified`` for an arm: one probing trial, the identified arm, then ArmLearner.

    Trial 0 runs a *probe*: the model file's first reference (its projection of the desired
    trajectory) with the motion scaled about q0 by ``probe_scale`` (the torque it needs shrinks
    about as much), well inside the limits on any plant near the file. From its record
    (reference, position, applied torque) :func:`identify_arm` fits the base parameters; the
    learner then continues as :class:`~ilc_qp_ros.arm.ArmLearner` on the identified arm: the
    feasible projection of the desired trajectory for that arm is trial 1, and every update
    linearises the identified arm and keeps its nonlinear torque within the limits.

    Refinement: after every learning trial the identified model's torque for the reference that
    ran is compared with the applied torque; where it missed by more than :data:`REFIT_RTOL` of a
    joint's limit and twice the largest torque misfit of the last fit (what noise leaves in the
    records' fit) the base parameters are fitted again, from the last ``window`` records, starting
    at the current estimate (a sliding window: older records are forgotten). The record of a
    trial that the fit cannot use (NaN, wrong shape) is refused and the last model kept.

    Args (besides ArmLearner's): nominal: the model file's arm. probe_scale: the probe's scale
        (0 < s <= 1). window: records a refit uses (>= 1).

    Attributes: phase ("probing" or "learning"), identification (the last :class:`ArmIdentification`),
        prediction_error (per joint, the last learning trial's max |applied - predicted| torque, N m),
        refits (output-error fits run after the probe's), refit_failure (why the last refit failed, if one did:
        the model is then kept).
    """

    def __init__(self, model: ArmModel, make_law: Callable[[LiftedModel | SparseLTVModel], LearningLaw],
                 y_desired: np.ndarray, *, limits: Limits | None, probe_scale: float = 0.3, window: int = 2,
                 linearise_at: np.ndarray | None = None, every_trial: bool = True, dt: float | None = None,
                 z_initial: np.ndarray | None = None) -> None:
        if not 0.0 < probe_scale <= 1.0 or window < 1:
            raise ValueError(f"probe_scale must be in (0, 1] and window >= 1, got {probe_scale}, {window}")
        super().__init__(model, make_law, y_desired, limits=limits, linearise_at=linearise_at,
                         every_trial=every_trial, dt=dt, z_initial=z_initial)
        self.nominal = model.params
        self.window = window
        self.phase = "probing"
        q0 = np.tile(np.asarray(self.nominal.q0, dtype=float), self.nominal.p)
        self.probe = q0 + probe_scale * (self._r - q0)
        self._r = self.probe.copy()  # the reference in force: the probe runs first
        self.identification: ArmIdentification | None = None
        self.records: list[ArmRecord] = []
        self.prediction_error = np.full(model.n, np.nan)
        self.refits = 0
        self.refit_failure = ""

    def initial_reference(self) -> np.ndarray:
        """The probe (the first trial's reference)."""
        return self.probe.copy()

    def _adopt(self, ident: ArmIdentification, *, along: bool = True) -> None:
        """Make the identified arm the model; ``along``: its torque (and linearisation) along the reference
        in force."""
        self.identification = ident
        self.arm = ArmModel(ident.params, formulation=self.arm.formulation)
        if not along:
            return
        if self.every_trial:
            lifted, self._z = self.arm.lifted(self._r)
            self._use(lifted)
        else:
            self._z = self.arm.torque(self._r)

    def _refused(self, message: str) -> tuple[None, UpdateResult]:
        self.failures += 1
        self.last_result = UpdateResult(ok=False, status=str(UpdateStatus.SOLVER_FAILED), step=None,
                                        z_predicted=None, message=message)
        return None, self.last_result

    def update(self, y_measured: np.ndarray, z_measured: np.ndarray | None = None, *,
               applied: np.ndarray | None = None) -> tuple[np.ndarray | None, UpdateResult]:
        """Learn from trial j; ``applied`` is its record's applied torque (p+1, n) at samples 0..p."""
        p, n = self.arm.p, self.arm.n
        if applied is None:
            return self._refused("the identified arm needs the record's applied torque")
        y = check_vector(y_measured, p * n, "y_measured").reshape(p, n)
        q = np.vstack([np.asarray(self.nominal.q0, dtype=float), y])
        try:
            rec = ArmRecord.checked(self.nominal, self._r.reshape(p, n), q, applied)
        except ArmIdentificationError as exc:
            return self._refused(f"record refused: {exc}; the last model is kept")
        if self.phase == "probing":
            self.trials_seen += 1
            try:
                ident = identify_arm(self.nominal, [rec])
            except ArmIdentificationError as exc:
                return self._refused(f"identification failed: {exc}; the probe is repeated")
            arm = self.arm
            self._adopt(ident, along=False)
            r0, lifted, z0, k, _ = self._feasible(self.y_desired, self.y_desired, lifted=None)
            if r0 is None:
                self.arm = arm
                return self._refused(f"no feasible first reference for the identified arm after {k} projections; "
                                     f"the probe is repeated")
            self.records = [rec]
            self.phase = "learning"
            self._r, self._z = r0, z0
            if lifted is None:
                lifted, _ = self.arm.lifted(r0)
            self._use(lifted)
            self.j += 1
            beta = ", ".join(f"{nm} {v:.6g}" for nm, v in zip(ident.names, ident.beta, strict=True))
            self.last_result = UpdateResult(ok=True, status=str(UpdateStatus.OK), step=self._r - rec.reference.ravel(),
                                            z_predicted=z0.copy(),
                                            message=f"identified from the probe: {beta}; torque misfit "
                                                    f"{np.max(ident.torque_rms):.3g} N m rms; {k} projection(s)")
            return self._r.copy(), self.last_result
        # learning: how well did the identified model predict this trial's torque?
        miss = np.max(np.abs(rec.applied[1:] - self._z.reshape(p, n)), axis=0)
        self.prediction_error = miss
        self.records = (self.records + [rec])[-self.window:]
        assert self.identification is not None
        scale = np.maximum(np.abs(self.nominal.joint("u_max")), np.abs(self.nominal.joint("u_min")))
        if np.any(miss > np.maximum(REFIT_RTOL * scale, 2.0 * self.identification.torque_max)):
            try:
                ident = identify_arm(self.nominal, self.records, start=self.identification.beta)
            except ArmIdentificationError as exc:  # the last model is kept
                self.refit_failure = str(exc)
            else:
                self.refits += 1
                self._adopt(ident)
        return super().update(y_measured, z_measured)
