"""Learning without an exact model: probe, identify, learn, refine, and trust the model only as far as it has earned.

``IdentifiedLearner`` runs the trials of ``model_source: identified``.

**Probing trials** (``probe_trials``, 3 by default). Probe k runs
r = r_hold + g_k (s_k - r_hold), s_k = base + probe_excitation * max|base| * delta_k
(``identification.probe_shapes``; base = the first command of learning, r_hold its first
sample), so a plant that is not linear is probed along the motion it will learn, scaled down
to stay well inside the actuator's linear range: g_k makes the predicted peak change of the
torque k/n of ``probe_torque`` times the torque margin (the distance from the reset torque to
the nearer limit), so that the last probe, predicted by the fit of the earlier ones, measures
how the model extrapolates to a larger motion. The prediction is the nominal model's for
probe 1 (without a model g_1 = ``probe_start``, a stated assumption about the plant's gain),
the measured response of probe 1 scaled linearly for probe 2, and from probe 3 on the
posterior of the trials so far, mean + 3 standard deviations. After the last probe the maps
are fitted (``identification.LiftedIdentifier``), their sampled zeros found
(``LiftedIdentifier.realization``, the order where the realisation matches the Markov parameters
to a third of their posterior spread) and, with deletion ``auto``, the kept samples chosen:
every other one when a zero lies outside the unit circle (Sec. II.D), else all (a non-square
map, or no realisation: every other one). Then learning starts from the desired reference
projected onto the guarded limits below (Fig. 3).

**Learning trials.** The law (any condensed law, built per trial by ``law_factory``) works
on the identified model, anchored at the last trial; after every trial the model is refined
with the trial's valid rows (``LiftedIdentifier.refine``: the stated forgetting rule).

**Prediction error and back-off.** For every trial the prediction made when its reference
was published is compared with what was measured: the errors of the output and of the
torque, their largest and RMS values, go on ``/diagnostics``. From the last trial j, per
signal s (y, z):

    c   = s^_j - s~_{j-1} = P (r_j - r_{j-1})       the predicted change (s~: the model's fit of a trial)
    rho = (max|(s_j - s_{j-1}) - c| - sqrt(2) mu_{j-1})+ / max|c|    its relative error beyond the noise
    mu  = max|s_j - s~_j|                            the refined model's misfit of trial j
    D   = max|c|

over the rows valid in both trials (and the clamped rows of trial j, where the measured
error is a lower bound); rho grows at once and decays by at most half a trial. The next
reference r_{j+1} = r_j + delta must keep, at every sample k and for each torque,

    z~_j(k) + (Pz delta)(k) +/- c |(Pz delta)(k)|  inside  [lower + b + beta(k), upper - b - beta(k)]

    c = min(kappa rho, 0.75), 0 below 1e-6            the change's relative error, times kappa
    b = kappa (mu + min(rho D / 2, 0.1 margin)) + b_floor     misfit, and the error a change half
                                                      the last one spreads to later samples
        or, where smaller, kappa (mu + min(rho D', 0.1 margin)) + b_floor with D' twice the
        largest torque change of the step solved under the first b, when the step solved again
        under it has a largest torque change within D' (``_bounded_step``)
    kappa = backoff_gain (2), b at most backoff_max (0.5) of half the limit range,
    b_floor = 1e-8 of the larger limit magnitude for records with saturation flags (ten times the
              laws' accepted violation), 2e-6 without them (twice the read-out of a clamp from a
              torque at its limit)

**Carry-over.** rho measures the model that predicted trial j; the step is taken with the model
refined by trial j. Where the posterior has earned it (``_carried``: the identification trials fit a
linear loop, the change detector found no learning trial inconsistent, and trial j's relative error
was within ``CALIBRATION`` of the relative posterior spread of its change), rho is multiplied by

    phi = (sd'(Pz delta) / max|Pz delta|) / (sd(Pz c_j) / max|Pz c_j|)   <= 1

(sd: the largest posterior standard deviation of a predicted change, ``LiftedIdentifier.change_spread``;
' the refined posterior, c_j the change trial j tested, delta the step), evaluated on the step solved
under the measured rho and kept once the step solved again under rho phi has no larger phi
(``_carry``, at most ``CARRY_ROUNDS`` re-solves); c never drops below MIN_RELATIVE through it. The
same for the first command (phi from the last probe's cross-validation). Without it rho halves at
most per trial from the two-probe fit's error, and the first learning steps of a plant that rides
the limit are solved far inside it, which leaves errors in the slow directions of P_D.

It is linear: each torque becomes two guard signals z~ + (1 +/- c) Pz delta bound to the
backed-off limits, which any law takes as its constrained signals, and the zero step stays
feasible whenever the last trial was (no fixed point, no forced pull-in beyond b). c < 1 keeps
a torque the model puts past the backed-off limits able to be pulled in. With c = 0 the guard
is the torque itself (one signal): two guards with parallel rows, both active where a torque
sits on its backed-off limit, make a degenerate active set that the QP's refinement cannot
settle when c is tiny (``MIN_RELATIVE``).

**A trial that saturated.** Its rows from the first clamp on do not enter the model (a clamp
changes that sample and every later one, never an earlier one). beta(k), the clamp back-off of
row k, doubles and grows by kappa times the shortfall (the unclamped torque was at least the
limit) where the actuator clamped, and halves elsewhere: a model that keeps under-predicting
the torque at the same samples is backed off there until the clamp stops. When the model fell
short by more than ``BACKTRACK_FACTOR`` (3) budgets, the next reference goes halfway back to
the previous one (projected onto the guarded limits): its data, unclamped where the model was
wrong, show the model the way, instead of a step it cannot see past.

**Bad or useless data** gets a diagnostic and never enters the model: a non-finite or
misshapen record (the same reference runs again); a probe that saturated before half its
samples (repeated at half the amplitude); a probe that moved the torque by less than
``MIN_EXCITATION`` (1 %) of the margin (too little excitation: repeated up to 10x larger); a
fit that cannot predict the first command's torque to within ``MAX_PREDICTIVE_SD`` (5 %) of
the margin (one more probe, while ``max_probe_trials`` allow); after ``max_probe_trials``
the last trusted model is kept (or, without one, the start position held). A plant that
changed: once the model has predicted ``TRUST_TRIALS`` (2) real changes within their budget,
a trial whose prediction error exceeds ``change_factor`` times the budget is held back, the
model kept, and the last well-predicted reference runs again; if that repeat is also far
off, the plant changed and identification starts again (its probes designed with the kept
model); if not, both trials are learned from.

**What is guaranteed.** Every new reference published for a learning trial has its torque,
as the identified model in force predicts it, inside the limits less the back-off above, at
every sample time (the laws' safety invariant, ``laws.safety``, on the guard signals); a
reference that already ran may be published again as it is (a failed update, a backtrack
whose midpoint the model finds infeasible, the last trusted reference after a failed
identification; the node's best reference after a divergence stop), its torque then the one
that trial measured; every probe designed from a model has its predicted torque change
within ``probe_torque`` of the margin; no record that is non-finite, clamped (from its first
clamp on) or held back as a possible plant change enters the model. **Not guaranteed:** that the plant's torque stays
inside the limits -- it does when the model errs on the next change by at most kappa times
the error measured on the last one (relative part c, the part b spread over later samples,
and the misfit), which holds for a linear plant once identified (measured:
``bench/identification.py``) but not for a plant that is not linear, whose linearisation
moves with the trajectory, nor for the first learning trial (its b extrapolates the last
probe's error to a larger step), nor for probe 1 without a model (its amplitude is an
assumption); the actuator's own clamp then protects the hardware, and the clamped trial is
handled as above. Nor that the error reaches the floor: a back-off that has not decayed, or
a model that stays wrong where learning does not excite it, leaves it above.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, TypeVar

import numpy as np

from . import identification as idn
from .deletion import Deletion
from .identification import IdentificationError, LiftedIdentifier, Realization, TrialData
from .laws import FeasibleReference, LawInputError, LearningLaw, Limits, UpdateResult, check_vector
from .learner import TrialState
from .lifting import LiftedModel

__all__ = ["MAX_RELATIVE", "IdentificationConfig", "IdentifiedLearner", "Prediction", "TrialOutcome"]

#: Largest relative guard kappa rho. Below 1, so that a reference whose torque the model puts past the
#: backed-off limits can still be pulled in (z + x + c|x| <= u has a solution x < 0 for z > u only if c < 1).
MAX_RELATIVE = 0.75
#: A relative guard kappa rho below this is taken as 0 (one guard signal per torque): the two guards
#: z~ + (1 +/- c) Pz delta have parallel rows, both active where a torque sits on its backed-off limit, and
#: with c this small the QP's refinement of that degenerate active set fails (measured: c ~ 1e-13 on an
#: exact prior, four failed updates in a row).
MIN_RELATIVE = 1e-6
#: A probe whose largest torque change is below this fraction of the margin has too little excitation.
MIN_EXCITATION = 0.01
#: A fit whose predictive standard deviation of the first command's torque exceeds this fraction
#: of the margin asks for one more probe.
MAX_PREDICTIVE_SD = 0.05
#: Learning trials predicted within budget before the plant-change check is armed.
TRUST_TRIALS = 2
#: Growth of a probe's amplitude at most per retry or per linear rescaling.
MAX_GROWTH = 10.0
#: A clamped trial whose torque the model under-predicted by more than this many budgets is backtracked
#: (the model was far off there); a smaller shortfall only raises the back-off.
BACKTRACK_FACTOR = 3.0
#: The part of the back-off for the error a change spreads to later samples, at most this fraction of the margin.
SPREAD_CAP = 0.1
#: The clamp back-off a clamped row gets at least, relative to the larger limit magnitude.
CLAMP_BACKOFF_MIN = 1e-3
#: Smallest back-off, relative to the larger limit magnitude, for records without saturation flags: twice the
#: read-out of a clamp from the applied torque (within 1e-6 of a limit, ``identification.clamped_rows``), so that
#: a torque the model puts on its backed-off limit is not read as clamped.
BACKOFF_FLOOR = 2e-6
#: The same for records with saturation flags (the clamps are known): ten times the laws' accepted violation of a
#: limit (``laws.safety``, 1e-9 relative).
BACKOFF_FLOOR_FLAGGED = 1e-8

#: The carry-over of the trust ratios to a refined model (``IdentifiedLearner._carried``) is used for a signal only when
#: the last tested change's measured relative error was within this many times its relative posterior spread.
CALIBRATION = 10.0
#: Re-solves at most of a step under the trust ratios carried over to the refined model (``IdentifiedLearner._carry``).
CARRY_ROUNDS = 3

_T = TypeVar("_T")

#: law_factory(model, limits or None, deletion) -> a LearningLaw on that model.
LawFactory = Callable[[LiftedModel, "Limits | None", Deletion], LearningLaw]


@dataclass(frozen=True)
class IdentificationConfig:
    """The settings of the identified mode (parameters ``identification.*`` of the node).

    Attributes:
        probe_trials: probes fitted before learning starts (>= 2; 3 separate the maps, the
            column-0 part and the free responses exactly on a linear loop).
        max_probe_trials: probing trials at most, repeats of bad probes included.
        probe_torque: the probes' predicted peak torque change, as a fraction of the margin.
        probe_start: without a model, probe 1's amplitude g_1 (fraction of the base shape).
        probe_excitation: the random part of the probe shapes, relative to max|base|.
        seed: seed of the probe shapes.
        map_drift, free_drift: the forgetting rule (``identification``).
        markov_length: Markov parameters per channel pair (0 = p).
        backoff_gain: the gain kappa of the back-off rule. backoff_max: its cap, as a
            fraction of half the limit range.
        change_factor: a trusted model's prediction error beyond this many times its
            budget means the plant changed.
    """

    probe_trials: int = 3
    max_probe_trials: int = 6
    probe_torque: float = 0.3
    probe_start: float = 0.02
    probe_excitation: float = 0.05
    seed: int = 0
    map_drift: float = 1e-2
    free_drift: float = 0.5
    markov_length: int = 0
    backoff_gain: float = 2.0
    backoff_max: float = 0.5
    change_factor: float = 10.0

    def __post_init__(self) -> None:
        checks = (("probe_trials", self.probe_trials >= 2),
                  ("max_probe_trials", self.max_probe_trials >= self.probe_trials),
                  ("probe_torque", 0 < self.probe_torque < 1), ("probe_start", 0 < self.probe_start <= 1),
                  ("probe_excitation", self.probe_excitation > 0), ("map_drift", self.map_drift >= 0),
                  ("free_drift", self.free_drift >= 0), ("markov_length", self.markov_length >= 0),
                  ("backoff_gain", self.backoff_gain >= 0), ("backoff_max", 0 <= self.backoff_max < 1),
                  ("change_factor", self.change_factor > 1))
        for name, ok in checks:
            if not ok:
                raise LawInputError(f"IdentificationConfig: {name} = {getattr(self, name)!r} is out of range")


@dataclass
class TrialOutcome:
    """What ``IdentifiedLearner.observe`` concluded from one trial.

    Attributes:
        reference: the reference of the next trial (p*m,).
        phase: "identification" or "learning": what the observed trial was.
        result: the law's UpdateResult when a learning step was computed, else None.
        status: one word for the diagnostics ("probe", "ok", "backtrack", "rejected", ...).
        message: one line saying what happened. level: 0 OK, 1 WARN, 2 ERROR.
        values: the diagnostics of the trial (prediction errors, back-off, ...), as strings.
    """

    reference: np.ndarray
    phase: str
    result: UpdateResult | None
    status: str
    message: str
    level: int = 0
    values: dict[str, str] = field(default_factory=dict)


@dataclass
class Prediction:
    """The model's prediction for a published reference, and what its trial is held to.

    Attributes:
        r: the reference. y, z: the model's prediction of its output and torque at the lifted
            rows (None without a model: probe 1 with no prior); the trial's prediction errors
            (``/diagnostics``) are measured against them.
        budget_y, budget_z: per row, the errors the model allows itself on this trial (z: the
            back-off b + c |Pz delta| of the module docstring; the clamp back-off comes on top).
        backoff: the largest of budget_z. fit_prev: the same model's fit (y, z) of ``base``,
            the trial the change is predicted from (the last one learned from at publication).
    """

    r: np.ndarray
    y: np.ndarray | None = None
    z: np.ndarray | None = None
    budget_y: np.ndarray | float = math.inf
    budget_z: np.ndarray | float = math.inf
    backoff: float = 0.0
    fit_prev: tuple[np.ndarray, np.ndarray] | None = None
    base: TrialData | None = None

    def anchor(self, fit: tuple[np.ndarray, np.ndarray] | None, base: TrialData | None) -> None:
        """The base trial of the predicted change and the model's fit of it."""
        self.fit_prev, self.base = fit, base


class IdentifiedLearner(TrialState):
    """Probing, identification and learning on the identified model (module docstring).

    Args:
        y_desired: y*(1..p), (p*ny,).
        p, m, ny, nz: the trial's shape (``LiftedModel``).
        torque_limits: (lower, upper) of the constrained signals (the probes' margin), N m.
        law_limits: the Limits the law imposes (rates, step bound; lower/upper are replaced
            by the backed-off ones), or None for an unconstrained law.
        law_factory: builds the law on a model (see ``LawFactory``).
        prior: the nominal lifted model (prior mean and probe design), or None.
        base: the first command of learning (the probes' base shape), (p*m,); default y*.
        deletion: "every_other", "none" or "auto" (from the identified model's sampled zeros).
        config: IdentificationConfig. dt: sample time, s.
    """

    def __init__(self, y_desired: np.ndarray, *, p: int, m: int, ny: int, nz: int,
                 torque_limits: tuple[float, float], law_limits: Limits | None, law_factory: LawFactory,
                 prior: LiftedModel | None = None, base: np.ndarray | None = None, deletion: str = "auto",
                 config: IdentificationConfig | None = None, dt: float | None = None) -> None:
        self.p, self.m, self.ny, self.nz = int(p), int(m), int(ny), int(nz)
        if self.nz < 1:
            raise LawInputError("IdentifiedLearner: the identified mode needs a constrained signal (nz >= 1)")
        self.y_desired = check_vector(y_desired, self.p * self.ny, "y_desired")
        self.config = config or IdentificationConfig()
        lo, hi = float(torque_limits[0]), float(torque_limits[1])
        if not lo < hi:
            raise LawInputError(f"IdentifiedLearner: torque limits ({lo}, {hi}) must have lower < upper")
        self.torque_limits = (lo, hi)
        self.law_limits = law_limits
        self.law_factory = law_factory
        self.prior = prior
        self.dt = dt
        self.z_offset = prior.z_offsets[0] if prior is not None else 1
        if deletion not in ("every_other", "none", "auto"):
            raise LawInputError(f"IdentifiedLearner: deletion must be every_other, none or auto, got {deletion!r}")
        self.deletion_setting = deletion
        self.deletion = Deletion.none(self.p, self.ny) if deletion == "none" else Deletion.every_other(self.p, self.ny)
        if base is None:
            if self.m != self.ny:
                raise LawInputError("IdentifiedLearner: base is required when m != ny")
            base = self.y_desired
        self.base = check_vector(base, self.p * self.m, "base")
        self.r_desired = self.y_desired if self.m == self.ny else self.base
        self.r_hold = np.tile(self.base.reshape(self.p, self.m)[0], self.p)
        self.shapes = idn.probe_shapes(self.base, self.p, self.m, self.config.max_probe_trials,
                                   excitation=self.config.probe_excitation, seed=self.config.seed)
        self.phase = "identification"
        self.model: LiftedModel | None = prior
        self.law: LearningLaw | None = None
        self.realization: Realization | None = None
        self.identifier: LiftedIdentifier | None = None
        self.trusted: LiftedIdentifier | None = None     # the last trusted identifier (kept on a plant change)
        self.reset_values: np.ndarray | None = None
        self.identifications = 0      # completed identifications
        self.j = 0                    # learning updates made (successful)
        self.trials_seen = 0
        self.failures = 0
        self.last_result: UpdateResult | None = None
        self.last_error: np.ndarray | None = None
        self.projection: FeasibleReference | None = None
        #: per signal, the trust ratio rho of the last predicted change (module docstring)
        self.rho: dict[str, float] = {"y": 1.0, "z": 1.0}
        self._mu = {"y": 0.0, "z": 0.0}  # the model's misfit of the last trial learned from
        self._change = {"y": 0.0, "z": 0.0}  # the largest predicted change of the last trial learned from
        self.within_budget = 0
        self.suspect = 0
        self._last: TrialData | None = None      # the last trial learned from, and the model's fit of it
        self._last_fit: tuple[np.ndarray, np.ndarray] | None = None
        self._r_prev: np.ndarray | None = None   # the reference of the trial before the last one learned from
        #: per row and torque, the clamp back-off (module docstring): where the actuator clamped
        self.clamp_backoff = np.zeros(self.p * self.nz)
        self._r_trusted: np.ndarray | None = None
        self._held: tuple[TrialData, Prediction] | None = None  # a trial held back on a suspected plant change
        self.flagged = False  # the last record carried saturation flags (the back-off floor, BACKOFF_FLOOR*)
        self._probe_fit: LiftedIdentifier | None = None  # the fit that predicted the probe in force
        #: per signal, the relative posterior spread of the last tested change, where it bounded the error
        #: (``_calibration``)
        self._tested: dict[str, float | None] | None = None
        self._start_identification()
        self._first = self._r.copy()

    # ------------------------------------------------------------------ public state
    def initial_reference(self) -> np.ndarray:
        """The reference of the first trial (probe 1)."""
        return self._first.copy()

    @property
    def prediction(self) -> Prediction:
        """The prediction made when the reference in force was published (what its trial is measured against)."""
        return self._pending

    def predict(self, r: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The model in force's (y, z) for r (default the current reference)."""
        if self.model is None:
            raise LawInputError("IdentifiedLearner.predict: no model yet (no prior, identification not done)")
        return self.model.predict(self._r if r is None else check_vector(r, self.p * self.m, "r"))

    def restore(self, reference: np.ndarray, j: int) -> None:
        """Set the reference in force (a divergence stop republishes the best one), j, and its prediction."""
        super().restore(reference, j)
        self._pending = self._predict(self._r)

    # ------------------------------------------------------------------ helpers
    @property
    def margin(self) -> float:
        """Distance from the reset torque to the nearer limit (the probes' budget), N m."""
        lo, hi = self.torque_limits
        if self.reset_values is not None:
            z0 = self.reset_values[self.ny:]
        elif self.prior is not None:
            z0 = self.prior.z_free.reshape(self.p, self.nz)[0]
        else:
            z0 = np.zeros(self.nz)
        return float(max(min(np.min(hi - z0), np.min(z0 - lo)), 1e-12))

    def _scale_limit(self) -> float:
        lo, hi = self.torque_limits
        return max(abs(lo), abs(hi))

    def _guard_limits(self, b: float, copies: int = 2) -> Limits | None:
        """The law's limits on the guard signals: each torque ``copies`` times (two guards, or one when
        c = 0), its limits shrunk by b and by the clamp back-off of each row, per row (p*copies*nz,)."""
        if self.law_limits is None:
            return None
        L = self.law_limits
        p, nz = self.p, self.nz
        beta = self.clamp_backoff.reshape(p, nz)

        def twice(v: np.ndarray | None, shift: np.ndarray | float) -> np.ndarray | None:
            if v is None:
                return None
            a = np.asarray(v, dtype=float).reshape(-1)
            per = np.tile(a, (p, 1)) if a.size == nz else a.reshape(p, nz)
            per = per + shift
            return np.hstack([per] * copies).reshape(-1)

        lo = twice(L.lower, b + beta)
        up = twice(L.upper, -(b + beta))
        assert lo is not None and up is not None
        mid = 0.5 * (lo + up)
        return Limits(lower=np.minimum(lo, mid), upper=np.maximum(up, mid), rate_lower=twice(L.rate_lower, 0.0),
                      rate_upper=twice(L.rate_upper, 0.0), step_bound=L.step_bound)

    @staticmethod
    def _copies(c: float) -> int:
        """Guard signals per torque: two (1 +/- c), or one when c = 0."""
        return 2 if c > 0 else 1

    def _guarded(self, model: LiftedModel, anchor: np.ndarray, base: np.ndarray, c: float) -> LiftedModel:
        """The law's model: the identified P, and per torque the guard signals base + (1 +/- c) Pz (r - anchor)
        (one, base + Pz (r - anchor), when c = 0)."""
        p, nz, n = self.p, self.nz, self.p * self.m
        Pz = model.Pz.reshape(p, nz, n)
        at = (model.Pz @ anchor).reshape(p, nz)
        b = np.asarray(base, float).reshape(p, nz)
        signs = (1.0, -1.0) if self._copies(c) == 2 else (0.0,)
        k = len(signs)
        Pg = np.concatenate([(1.0 + g * c) * Pz for g in signs], axis=1).reshape(k * p * nz, n)
        zf = np.concatenate([b - (1.0 + g * c) * at for g in signs], axis=1).reshape(-1)
        names = (tuple(f"{nm}+" for nm in model.z_names) + tuple(f"{nm}-" for nm in model.z_names)
                 if k == 2 else tuple(model.z_names))
        return LiftedModel(p=p, m=self.m, ny=self.ny, nz=k * nz, P=model.P, Pz=Pg, y_free=model.y_free, z_free=zf,
                           z_names=names, y_offset=model.y_offset, z_offsets=tuple(model.z_offsets) * k, dt=model.dt)

    def _predict(self, r: np.ndarray, backoff: float = 0.0, budget_y: np.ndarray | float = math.inf,
                 budget_z: np.ndarray | float = math.inf, model: LiftedModel | None = None) -> Prediction:
        model = model or self.model
        if model is None:
            return Prediction(r.copy(), backoff=backoff)
        y, z = model.predict(r)
        return Prediction(r.copy(), y, z, budget_y, budget_z, backoff)

    def _identifier(self) -> LiftedIdentifier:
        if self.identifier is None:
            cfg = self.config
            self.identifier = LiftedIdentifier(self.p, self.m, self.ny, self.nz, prior=self.prior,
                                               reset=self.reset_values, markov_length=cfg.markov_length or None,
                                               dt=self.dt, map_drift=cfg.map_drift, free_drift=cfg.free_drift)
        return self.identifier

    # ------------------------------------------------------------------ probe design
    def _start_identification(self) -> None:
        self.phase = "identification"
        self.identifier = None
        self.probe_index = 0          # probes accepted in this identification
        self.probe_attempts = 0       # probing trials run in this identification (repeats included)
        self.probes_needed = self.config.probe_trials
        self.probe_gain = 0.0
        self._gain_cap = math.inf
        self._last = self._last_fit = None
        self._held = None
        self.within_budget = 0
        self._next_probe()

    def _probe_fraction(self, k: int) -> float:
        """Probe k's share of the torque target: 1/3, 2/3, then 1, so that the last probe, predicted by the
        fit of the earlier ones, measures how the model extrapolates to a larger motion."""
        n = max(self.probes_needed, 1)
        return min((k + 1) / n, 1.0) if k < n else 1.0

    def _next_probe(self) -> None:
        """Design probe ``probe_index`` (module docstring) and its prediction; sets the reference in force."""
        cfg = self.config
        k = self.probe_index
        shape = self.shapes[min(k, len(self.shapes) - 1)]
        unit = shape - self.r_hold
        target = cfg.probe_torque * self.margin * self._probe_fraction(k)
        ident = self.identifier
        fitted = None
        if ident is not None and len(ident.trials) >= 2:
            fitted = ident.copy()
            try:
                fitted.fit()
            except (IdentificationError, np.linalg.LinAlgError):
                fitted = None
        if fitted is not None:
            M = fitted.model()
            _, sd = fitted.predictive_sd(self.r_hold + max(self.probe_gain, 1e-12) * unit)
            per_gain = np.abs(M.Pz @ unit) + 3.0 * sd / max(self.probe_gain, 1e-12)
            g = target / max(float(np.max(per_gain)), 1e-300)
            self.probe_gain = min(g, MAX_GROWTH * self.probe_gain, self._gain_cap)
        elif k == 0 and self.probe_gain == 0.0:
            design = self.trusted.model() if self.trusted is not None else self.prior
            if design is not None:
                self.probe_gain = target / max(float(np.max(np.abs(design.Pz @ unit))), 1e-300)
            else:
                self.probe_gain = cfg.probe_start
        self._r = self.r_hold + self.probe_gain * unit
        self._probe_fit = fitted
        if fitted is not None:
            M = fitted.model()
            self._pending = self._predict(self._r, model=M)
            self._pending.anchor(M.predict(ident.trials[-1].r), ident.trials[-1])  # type: ignore[union-attr]
        else:
            design = self.trusted.model() if self.trusted is not None else self.prior
            self._pending = self._predict(self._r, model=design)

    # ------------------------------------------------------------------ one trial
    @idn.one_blas_thread
    def observe(self, y: np.ndarray, z: np.ndarray, saturated: np.ndarray | None = None, *,
                reset: np.ndarray | None = None, applied: np.ndarray | None = None) -> TrialOutcome:
        """Learn from the trial of the reference in force; returns the next reference and the diagnostics.

        Args:
            y: (p*ny,) measured output at its lifted rows. z: (p*nz,) measured (applied)
                torque at its lifted rows.
            saturated: the record's saturation flags at samples 0..p, (p+1,) or (p+1, nz), or
                None (a record without them: clamps are read from the applied torque at a limit).
            reset: (ny + nz,) the signals at sample 0 (the reset state), if known.
            applied: (p+1, nz) the applied torque at samples 0..p (for the clamp test without flags;
                default z with an unknown sample 0).
        """
        self.trials_seen += 1
        self.flagged = saturated is not None
        if reset is not None and self.reset_values is None:
            rv = np.asarray(reset, float).reshape(-1)
            if rv.shape == (self.ny + self.nz,) and np.all(np.isfinite(rv)):
                self.reset_values = rv.copy()
                if self.identifier is not None and not self.identifier.trials:
                    self.identifier.reset = rv.copy()
        try:
            trial = self._trial(y, z, saturated, applied)
        except IdentificationError as exc:
            return self._rejected(f"record not used: {exc}")
        values = self._prediction_values(trial)
        if self.phase == "identification":
            return self._observe_probe(trial, values)
        if self.phase == "failed":
            return TrialOutcome(self._r.copy(), "identification", None, "identification_failed",
                                "identification failed earlier: holding the start position", level=2, values=values)
        return self._observe_learning(trial, values)

    def _trial(self, y: np.ndarray, z: np.ndarray, saturated: np.ndarray | None,
               applied: np.ndarray | None) -> TrialData:
        """The TrialData of the reference in force (raises IdentificationError on bad data)."""
        if applied is None:
            zz = np.asarray(z, float).reshape(-1)
            if zz.size != self.p * self.nz:
                raise IdentificationError(f"trial z has {zz.size} values, expected {self.p * self.nz}")
            applied = np.vstack([np.zeros((1, self.nz)), zz.reshape(self.p, self.nz)])
        applied = np.asarray(applied, float)
        if applied.size != (self.p + 1) * self.nz or not np.all(np.isfinite(applied)):
            raise IdentificationError("the applied torque is misshapen or not finite")
        clamped = idn.clamped_rows(self.p, self.z_offset, saturated, applied, self.torque_limits)
        return self._identifier().check(self._r, y, z, clamped)

    def _rejected(self, why: str) -> TrialOutcome:
        """Bad data: nothing enters the model; the same reference runs again."""
        self.failures += 1
        return TrialOutcome(self._r.copy(), self.phase, None, "rejected", f"{why}; keeping the model and the reference",
                            level=1, values={"phase": self.phase, "identification": "rejected"})

    def prediction_errors(self, y: np.ndarray, z: np.ndarray) -> dict[str, str]:
        """The diagnostics' prediction errors of a trial of the reference in force, without learning from it."""
        yy = check_vector(y, self.p * self.ny, "y")
        zz = check_vector(z, self.p * self.nz, "z")
        return self._prediction_values(TrialData(self._r, yy, zz, np.ones(self.p, dtype=bool)))

    def _prediction_values(self, trial: TrialData) -> dict[str, str]:
        """Prediction errors of the output and the torque against the prediction made at publication."""
        pend = self._pending
        v: dict[str, str] = {"phase": self.phase, "backoff": repr(float(pend.backoff))}
        keys = ("prediction_error_y_max", "prediction_error_y_rms", "prediction_error_z_max", "prediction_error_z_rms")
        if pend.y is None or pend.z is None:
            v.update({k: "nan" for k in keys})
            return v
        ey = trial.y - pend.y
        ez = trial.z - pend.z
        v.update(zip(keys, (repr(float(np.max(np.abs(ey)))), repr(float(np.sqrt(np.mean(ey**2)))),
                            repr(float(np.max(np.abs(ez)))), repr(float(np.sqrt(np.mean(ez**2))))), strict=True))
        return v

    # ------------------------------------------------------------------ identification trials
    def _observe_probe(self, trial: TrialData, values: dict[str, str]) -> TrialOutcome:
        cfg = self.config
        self.probe_attempts += 1
        ident = self._identifier()
        k = self.probe_index
        number = f"identification trial {self.probe_attempts} (probe {k + 1} of {self.probes_needed})"
        margin = self.margin
        z0 = self.reset_values[self.ny:] if self.reset_values is not None else np.zeros(self.nz)
        dz = np.abs(trial.z.reshape(self.p, self.nz) - z0)[trial.valid]
        moved = float(np.max(dz, initial=0.0))
        values.update(identification_trial=str(self.probe_attempts), probe=str(k + 1),
                      probe_gain=repr(self.probe_gain), probe_torque_change=repr(moved))
        problem = ""
        if trial.n_valid < self.p // 2:
            first = int(np.argmin(trial.valid)) + 1
            problem = (f"the probe saturated at sample {first} (fewer than half its samples usable); "
                       f"repeating it at half the amplitude")
            self.probe_gain *= 0.5
            self._gain_cap = self.probe_gain
        elif moved < MIN_EXCITATION * margin:
            grow = min(MAX_GROWTH, cfg.probe_torque * margin / max(moved, 1e-300))
            problem = (f"too little excitation: the probe moved the torque by {moved:.3g} N m, under "
                       f"{MIN_EXCITATION:g} of the {margin:.3g} N m margin; repeating it {grow:.3g}x larger")
            self.probe_gain *= grow
        if problem:
            if self.probe_attempts >= cfg.max_probe_trials:
                return self._give_up(f"{number}: {problem.split(';')[0]}; {cfg.max_probe_trials} probing trials used",
                                     values)
            self._next_probe()
            values["identification"] = "probe rejected"
            return TrialOutcome(self._r.copy(), "identification", None, "probe_rejected", f"{number}: {problem}",
                                level=1, values=values)
        ident.add(trial)
        self.probe_index += 1
        note = "" if trial.valid.all() else f" (rows from sample {int(np.argmin(trial.valid)) + 1} clamped, not used)"
        if self.probe_index == 1:  # probe 2: the measured response scaled linearly to the target
            scaled = self.probe_gain * cfg.probe_torque * margin * self._probe_fraction(1) / max(moved, 1e-300)
            self.probe_gain = min(scaled, MAX_GROWTH * self.probe_gain, self._gain_cap)
        if self.probe_index < self.probes_needed:
            self._next_probe()
            values["identification"] = "probing"
            return TrialOutcome(self._r.copy(), "identification", None, "probe",
                                f"{number}: torque moved by {moved:.3g} N m{note}", values=values)
        return self._finish_identification(trial, number + note, values)

    def _finish_identification(self, last: TrialData, number: str, values: dict[str, str]) -> TrialOutcome:
        ident = self.identifier
        assert ident is not None
        cfg = self.config
        # cross-validation: how well the fit of the earlier probes predicted the last one
        pend = self._pending
        if pend.z is not None and pend.y is not None and pend.fit_prev is not None:
            prev = ident.trials[-2]
            rows = last.valid & prev.valid
            self.rho["z"] = self._ratio(last.z, prev.z, pend.z, pend.fit_prev[1], rows, 0.0)
            self.rho["y"] = self._ratio(last.y, prev.y, pend.y, pend.fit_prev[0], rows, 0.0)
            self._change = {"y": float(np.max(np.abs(pend.y - pend.fit_prev[0]))),
                            "z": float(np.max(np.abs(pend.z - pend.fit_prev[1])))}
        try:
            hypers = ident.fit()
            model = ident.model()
        except (IdentificationError, np.linalg.LinAlgError) as exc:
            return self._give_up(f"{number}: the fit failed ({exc})", values)
        if not (np.all(np.isfinite(model.P)) and np.all(np.isfinite(model.Pz))):
            return self._give_up(f"{number}: the fit is not finite", values)
        self._tested = None
        if self._probe_fit is not None and pend.fit_prev is not None:
            self._tested = self._calibration(self._probe_fit, last.r - ident.trials[-2].r, self.rho)
        # too little excitation: the model cannot predict the first command's torque
        _, sd = ident.predictive_sd(self.base)
        sd_max = float(np.max(sd))
        values["predictive_sd_z"] = repr(sd_max)
        if sd_max > MAX_PREDICTIVE_SD * self.margin and self.probe_attempts < cfg.max_probe_trials:
            self.probes_needed += 1
            self._next_probe()
            return self._note("identification", "probe", "more probing", values,
                              f"{number}: too little excitation: the identified model predicts the first command's "
                              f"torque only to +/- {sd_max:.3g} N m (1 sd, more than {MAX_PREDICTIVE_SD:g} of the "
                              f"margin); one more probe")
        self.model = model
        self.trusted = ident.copy()
        self.identifications += 1
        self.phase = "learning"
        self._update_realization(ident)
        fit = model.predict(last.r)
        self._last, self._last_fit = last, fit
        self._r_prev = last.r.copy()
        self._r_trusted = None
        self.within_budget = 0
        mu_z = self._misfit(last.z, fit[1], last.valid)
        mu_y = self._misfit(last.y, fit[0], last.valid)
        self._mu = {"y": mu_y, "z": mu_z}
        try:
            measured = dict(self.rho)
            r0, b, proj = self._first_command(last.r, fit[1], mu_z)
        except LawInputError as exc:
            return self._give_up(f"{number}: no first command within the backed-off limits ({exc})", values)
        self.projection = proj
        self._r = r0
        by, bz = self._budgets(model, r0 - last.r, mu_y, mu_z, b)
        self._pending = self._predict(r0, backoff=float(np.max(bz)), budget_y=by, budget_z=bz)
        self._pending.anchor(fit, last)
        values.update(self._model_values(hypers))
        values.update(identification="identified", backoff_next=repr(b), backoff_relative_next=repr(self._relative()),
                      trust_ratio_z_next=repr(self.rho["z"]), trust_ratio_y_next=repr(self.rho["y"]),
                      trust_ratio_z=repr(measured["z"]), trust_ratio_y=repr(measured["y"]))
        zeros = self.realization.outside if self.realization is not None else np.zeros(0)
        msg = (f"{number}: identified from {len(ident.trials)} trials; sampled zeros outside the unit circle "
               f"{np.round(zeros, 3).tolist() if zeros.size else 'none'}, deletion {self._deletion_name()}; "
               f"back-off {b:.3g} N m + {self._relative():.3g} x the predicted change for the first command")
        return TrialOutcome(self._r.copy(), "identification", None, "identified", msg, values=values)

    def _give_up(self, why: str, values: dict[str, str]) -> TrialOutcome:
        """Identification failed: keep the last trusted model if there is one, else hold the start position."""
        values["identification"] = "failed"
        self.failures += 1
        if self.trusted is not None:
            self.identifier = self.trusted.copy()
            self.model = self.identifier.model()
            self.phase = "learning"
            self._r = (self._r_trusted if self._r_trusted is not None else self._r).copy()
            self._pending = self._predict(self._r, backoff=self._pending.backoff)
            self._last = self._last_fit = None
            return TrialOutcome(self._r.copy(), "identification", None, "identification_failed",
                                f"{why}; keeping the last trusted model and its last well-predicted reference",
                                level=2, values=values)
        self._r = self.r_hold.copy()
        self._pending = self._predict(self._r)
        self.phase = "failed"
        return TrialOutcome(self._r.copy(), "identification", None, "identification_failed",
                            f"{why}; no model: holding the start position", level=2, values=values)

    def _deletion_name(self) -> str:
        return "none" if self.deletion.is_identity else "every_other"

    def _update_realization(self, ident: LiftedIdentifier) -> None:
        """The sampled zeros of the identified r -> y map; with deletion auto, the kept samples."""
        try:
            self.realization = ident.realization()
        except (IdentificationError, np.linalg.LinAlgError, ValueError):
            self.realization = None
        if self.deletion_setting == "auto":
            keep_all = self.m == self.ny and self.realization is not None and self.realization.outside.size == 0
            self.deletion = Deletion.none(self.p, self.ny) if keep_all else Deletion.every_other(self.p, self.ny)

    def _model_values(self, hypers) -> dict[str, str]:
        v: dict[str, str] = {"deletion": self._deletion_name(), "identifications": str(self.identifications)}
        if self.realization is not None:
            z = self.realization.zeros
            v.update(model_order=str(self.realization.order),
                     model_zeros_outside=str(int(self.realization.outside.size)),
                     model_max_zero=repr(float(np.max(np.abs(z)))) if z.size else "nan")
        if hypers:
            v["model_sigma_y"] = repr(float(hypers[0].sigma))
            v["model_sigma_z"] = repr(float(hypers[self.ny].sigma))
        return v

    # ------------------------------------------------------------------ trust numbers
    @staticmethod
    def _ratio(s_now: np.ndarray, s_prev: np.ndarray, pred_now: np.ndarray, fit_prev: np.ndarray,
               rows: np.ndarray, noise: float) -> float:
        """rho: the largest error of the predicted change beyond the noise, relative to the largest change.

        Over ``rows`` (p,) valid in both trials; ``noise`` is the part of the error the two trials'
        misfits explain (sqrt 2 times the model's misfit), which the back-off b covers instead.
        """
        sel = np.repeat(rows, s_now.size // rows.shape[0])
        if not sel.any():
            return 1.0
        change = (pred_now - fit_prev)[sel]
        err = float(np.max(np.abs((s_now - s_prev)[sel] - change)))
        top = float(np.max(np.abs(change)))
        excess = max(err - noise, 0.0)
        return excess / top if top > 0 else (0.0 if excess == 0 else 1.0)

    def _decayed(self, which: str, new: float) -> float:
        """The trust ratio measured: the new one, but at least half the last one."""
        return max(new, 0.5 * self.rho[which])

    def _relative_spread(self, ident: LiftedIdentifier, delta: np.ndarray) -> tuple[float, float] | None:
        """(y, z): the posterior spread of the change ``delta`` predicts, relative to its largest value
        (``LiftedIdentifier.change_spread`` over max |P delta|, max |Pz delta| of ident's model); None when
        the change is zero or a spread is not finite."""
        M = ident.model()
        top = (float(np.max(np.abs(M.P @ delta), initial=0.0)), float(np.max(np.abs(M.Pz @ delta), initial=0.0)))
        sd = ident.change_spread(delta)
        if not all(t > 0 and math.isfinite(t) and math.isfinite(v) for t, v in zip(top, sd, strict=True)):
            return None
        return sd[0] / top[0], sd[1] / top[1]

    def _calibration(self, ident: LiftedIdentifier, delta: np.ndarray, measured: dict[str, float]
                     ) -> dict[str, float | None] | None:
        """Per signal, the relative posterior spread of the tested change ``delta`` under the posterior that
        predicted it (``_relative_spread``), or None where the measured relative error exceeded
        ``CALIBRATION`` times it (that posterior had not earned the carry-over on this change)."""
        rel = self._relative_spread(ident, delta)
        if rel is None:
            return None
        return {w: (rel[i] if measured[w] <= CALIBRATION * rel[i] else None) for i, w in enumerate(("y", "z"))}

    def _carried(self, step: np.ndarray) -> dict[str, float] | None:
        """The trust ratios carried over to the refined model for ``step``, or None (nothing to carry).

        rho measures the model that made the last prediction; the step is taken with the model refined
        by that trial. Its relative error on the step is taken to shrink as its posterior spread does:
        rho' = rho phi, phi = (the refined posterior's spread of the step, relative to the step's largest
        change) / (the predicting posterior's spread of the tested change, relative to that change),
        per signal, phi <= 1 (``_carry``). Only where the posterior has been consistent with the data: the
        identification trials fit a linear loop (``LiftedIdentifier.linear``), the change detector has found
        no learning trial inconsistent with it (``LiftedIdentifier.drifts`` = 0), and the last tested change's
        error was within ``CALIBRATION`` relative spreads (``_calibration``). A nonlinearity taken as noise, or
        a linearisation that moves, is not in the posterior's spread, which then says nothing of the error
        (measured, bench/identification.py: with the carry-over alone, Coulomb friction clamped 13 samples
        and gravity 37 after the third learning trial; with these conditions none). Measured on the linear plants of
        ``bench/identification.py``: the largest error of a learning change is 0.3 ... 1.2 times its
        largest posterior spread, so the measured rho stays the anchor and phi only transfers it.
        """
        ident = self.identifier
        if self._tested is None or ident is None or not ident.linear or ident.drifts:
            return None
        now = self._relative_spread(ident, step)
        if now is None:
            return None
        tested = self._tested
        phi = {w: min(now[i] / t, 1.0) if (t := tested[w]) is not None and t > 0 else 1.0
               for i, w in enumerate(("y", "z"))}
        if all(v >= 1.0 for v in phi.values()):
            return None
        out = {w: self.rho[w] * phi[w] for w in ("y", "z")}
        # never below the level where the relative guard switches off (MIN_RELATIVE): only a measurement does that
        # (measured: b -30 % clamped one sample of the first command when the carried rho switched it off)
        kappa = self.config.backoff_gain
        if kappa > 0:
            out["z"] = max(out["z"], min(self.rho["z"], MIN_RELATIVE / kappa))
        return out

    @staticmethod
    def _misfit(s: np.ndarray, fit: np.ndarray, rows: np.ndarray) -> float:
        sel = np.repeat(rows, s.size // rows.shape[0])
        return float(np.max(np.abs((s - fit)[sel]), initial=0.0))

    def _relative(self) -> float:
        """c = kappa rho of the torque, capped at MAX_RELATIVE; 0 below MIN_RELATIVE."""
        c = float(min(self.config.backoff_gain * self.rho["z"], MAX_RELATIVE))
        return c if c >= MIN_RELATIVE else 0.0

    def _spread(self, which: str, change: float | None = None) -> float:
        """rho D / 2: the error a change half as large as the last one (D, its largest value) spreads to every
        later sample -- where the predicted change itself may be zero (capped at SPREAD_CAP of the margin).
        With ``change``, rho times that bound on the next change instead (``_bounded_step``)."""
        value = self.rho[which] * (0.5 * self._change[which] if change is None else change)
        return float(min(value, SPREAD_CAP * self.margin)) if which == "z" else float(value)

    def _backoff(self, misfit: float, change: float | None = None) -> float:
        """b = kappa (mu + rho D / 2) + b_floor, capped at backoff_max of half the limit range (0 without limits);
        with ``change`` (a bound on the next step's largest torque change), rho times it for rho D / 2."""
        if self.law_limits is None:
            return 0.0
        lo, hi = self.torque_limits
        floor = BACKOFF_FLOOR_FLAGGED if self.flagged else BACKOFF_FLOOR
        b = self.config.backoff_gain * (misfit + self._spread("z", change)) + floor * self._scale_limit()
        return float(min(b, self.config.backoff_max * 0.5 * (hi - lo)))

    def _budgets(self, model: LiftedModel, step: np.ndarray, mu_y: float, mu_z: float,
                 b: float) -> tuple[np.ndarray, np.ndarray]:
        """Per row, the errors the model allows itself on the next trial: kappa (mu + rho |change|)."""
        kappa = self.config.backoff_gain
        by = kappa * (mu_y + self._spread("y") + self.rho["y"] * np.abs(model.P @ step))
        bz = b + self._relative() * np.abs(model.Pz @ step)
        return by, bz

    def _safe_reference(self, model: LiftedModel, anchor: np.ndarray, base: np.ndarray, target: np.ndarray,
                        b: float) -> FeasibleReference:
        """The reference closest to ``target`` whose guarded torque (anchored at ``anchor``) meets the backed-off
        limits."""
        c = self._relative()
        guard = self._guarded(model, anchor, base, c)
        limits = self._guard_limits(b, self._copies(c))
        assert limits is not None
        law = self.law_factory(guard, limits, self.deletion)
        self.law = law
        return law.project_feasible(limits, target, dt=self.dt)

    def _first_command(self, r_last: np.ndarray, fit_last: np.ndarray, mu_z: float
                       ) -> tuple[np.ndarray, float, FeasibleReference | None]:
        """The desired reference projected onto the guarded limits, anchored at the last probe (Fig. 3)."""
        model = self.model
        assert model is not None
        if self.law_limits is None:
            self.law = self.law_factory(model, None, self.deletion)
            return self.r_desired.copy(), 0.0, None
        b = self._backoff(mu_z)
        proj = self._safe_reference(model, r_last, fit_last, self.r_desired, b)
        if not proj.ok or proj.r is None:
            raise LawInputError(f"projection {proj.status}: {proj.message}")
        def solve(b_: float) -> tuple[np.ndarray | None, tuple[FeasibleReference, LearningLaw | None]]:
            pr = self._safe_reference(model, r_last, fit_last, self.r_desired, b_)
            return (pr.r - r_last if pr.ok and pr.r is not None else None), (pr, self.law)

        b, (proj, self.law) = self._carry(solve, proj.r - r_last, (proj, self.law), b, mu_z)
        assert proj.r is not None
        return proj.r, b, proj

    # ------------------------------------------------------------------ learning trials
    def _check_budget(self, trial: TrialData, pend: Prediction) -> tuple[bool, bool, bool, float, float]:
        """(within, far, tested, max torque error, max output error) of a trial against the budget of its prediction.

        within: every row inside its budget plus the noise level (3 sigma of the channel, at least
        1e-6 of its scale); far: some row beyond ``change_factor`` times that; tested: the
        prediction was of a real change (above 10 noise levels), so that it can earn trust.
        """
        ident = self.identifier
        assert ident is not None
        hyp = ident.hyperparameters()
        noise_z = 3.0 * max(h.sigma for h in hyp[self.ny:]) + 1e-6 * self._scale_limit()
        noise_y = 3.0 * max(h.sigma for h in hyp[:self.ny]) + 1e-6 * max(float(np.max(np.abs(self.y_desired))), 1e-12)
        if pend.z is None or pend.y is None:
            return False, False, False, math.inf, math.inf
        err_z, err_y = np.abs(trial.z - pend.z), np.abs(trial.y - pend.y)
        within = bool(np.all(err_z <= pend.budget_z + noise_z) and np.all(err_y <= pend.budget_y + noise_y))
        far = bool(np.any(err_z > self.config.change_factor * (pend.budget_z + noise_z))
                   or np.any(err_y > self.config.change_factor * (pend.budget_y + noise_y)))
        tested = pend.fit_prev is not None and float(np.max(np.abs(pend.z - pend.fit_prev[1]))) > 10.0 * noise_z
        return within, far, tested, float(np.max(err_z)), float(np.max(err_y))

    def _learn_from(self, trial: TrialData, pend: Prediction) -> tuple[LiftedModel, tuple[np.ndarray, np.ndarray],
                                                                         float, float]:
        """The envelope of this trial's predicted change, then the refinement; (model, fit, mu_y, mu_z)."""
        ident = self.identifier
        assert ident is not None
        prev = pend.base if pend.base is not None else self._last
        clamped = trial.clamped if trial.clamped is not None else np.zeros(self.p, dtype=bool)
        if prev is not None and pend.fit_prev is not None and pend.z is not None and pend.y is not None:
            rows = (trial.valid | clamped) & prev.valid
            noise = math.sqrt(2.0)
            new = {"z": self._ratio(trial.z, prev.z, pend.z, pend.fit_prev[1], rows, noise * self._mu["z"]),
                   "y": self._ratio(trial.y, prev.y, pend.y, pend.fit_prev[0], rows, noise * self._mu["y"])}
            self._tested = self._calibration(ident, trial.r - prev.r, new)
            self.rho = {w: self._decayed(w, new[w]) for w in ("y", "z")}
        else:
            self._tested = None
        change = None
        if pend.fit_prev is not None and pend.y is not None and pend.z is not None:
            dy = np.abs(pend.y - pend.fit_prev[0]).reshape(self.p, self.ny).max(axis=0)
            dz = np.abs(pend.z - pend.fit_prev[1]).reshape(self.p, self.nz).max(axis=0)
            change = np.concatenate([dy, dz])
            self._change = {"y": float(np.max(dy)), "z": float(np.max(dz))}
        ident.refine(trial, change, self.margin)
        model = ident.model()
        self.model = model
        fit = model.predict(trial.r)
        self._last, self._last_fit = trial, fit
        self._mu = {"y": self._misfit(trial.y, fit[0], trial.valid), "z": self._misfit(trial.z, fit[1], trial.valid)}
        return model, fit, self._mu["y"], self._mu["z"]

    def _observe_learning(self, trial: TrialData, values: dict[str, str]) -> TrialOutcome:
        cfg = self.config
        ident = self.identifier
        assert ident is not None and self.model is not None
        pend = self._pending
        within, far, tested, ez, ey = self._check_budget(trial, pend)
        values["within_budget"] = str(within).lower()
        held, self._held = self._held, None
        if held is not None and far:
            return self._reidentify(ey, ez, values)
        if held is None and far and self.within_budget >= TRUST_TRIALS:
            # hold this trial back; run the last well-predicted reference again to tell a plant change from a bad step
            self._held = (trial, pend)
            values["identification"] = "plant changed?"
            r = self._r_trusted if self._r_trusted is not None else self._r
            last = self._last if self._last is not None else trial
            b = self._backoff(self._mu["z"])
            if self._last_fit is not None and self.law_limits is not None:
                proj = self._safe_reference(self.model, last.r, self._last_fit[1], r, b)
                r = proj.r if proj.ok and proj.r is not None else last.r
            self._r = r.copy()
            by, bz = self._budgets(self.model, self._r - last.r, self._mu["y"], self._mu["z"], b)
            self._pending = self._predict(self._r, backoff=float(np.max(bz)), budget_y=by, budget_z=bz)
            self._pending.anchor(self._last_fit, self._last)
            return TrialOutcome(self._r.copy(), "learning", None, "plant_changed",
                                f"the torque and output prediction errors ({ez:.3g} N m, {ey:.3g} rad) are more than "
                                f"{cfg.change_factor:g} times the model's budget: the plant may have changed; the "
                                f"trial is held back, the model kept, and the last well-predicted reference runs "
                                f"again to tell", level=1, values=values)
        e = self.error(trial.y)
        self.last_error = e
        try:
            if held is not None:  # the repeat was predicted: no plant change; learn from the held trial first
                self._learn_from(*held)
                values["identification"] = "no plant change"
            model, fit, mu_y, mu_z = self._learn_from(trial, pend)
        except (IdentificationError, np.linalg.LinAlgError) as exc:
            return self._rejected(f"the refinement failed ({exc})")
        self.within_budget = self.within_budget + 1 if within and tested else (self.within_budget if within else 0)
        if within:
            self._r_trusted = trial.r.copy()
            self.trusted = ident.copy()
        values.update(trust_ratio_z=repr(self.rho["z"]), trust_ratio_y=repr(self.rho["y"]), misfit_z=repr(mu_z),
                      misfit_y=repr(mu_y), refinements=str(ident.refinements))
        values.setdefault("identification", "refined")
        self._update_clamp_backoff(trial, pend)
        values["clamp_backoff_max"] = repr(float(np.max(self.clamp_backoff, initial=0.0)))
        r_prev, self._r_prev = self._r_prev, trial.r.copy()
        if self._far_off(trial, pend) and r_prev is not None:
            return self._backtrack(trial, r_prev, fit, mu_y, mu_z, values)
        # the step: the law on the guarded model, anchored at this trial
        b = self._backoff(mu_z)
        if self.law_limits is None:
            law = self.law_factory(model, None, self.deletion)
            result = law.update(e, fit[1])
        else:
            law, result = self._guarded_step(model, trial, fit, e, b)
            if result.ok and result.step is not None:
                law, result, b = self._carried_step(model, trial, fit, e, mu_z, b, law, result)
            if result.ok and result.step is not None:
                law, result, b = self._bounded_step(model, trial, fit, e, mu_z, b, law, result)
        self.law = law
        self.last_result = result
        values.update(backoff_next=repr(b), backoff_relative_next=repr(self._relative()),
                      trust_ratio_z_next=repr(self.rho["z"]), trust_ratio_y_next=repr(self.rho["y"]))
        if not result.ok or result.step is None:
            self.failures += 1
            by, bz = self._budgets(model, np.zeros(self.p * self.m), mu_y, mu_z, b)
            self._pending = self._predict(self._r, backoff=b, budget_y=by, budget_z=bz)
            self._pending.anchor(fit, trial)
            return TrialOutcome(self._r.copy(), "learning", result, str(result.status),
                                f"update failed ({result.status}: {result.message}); repeating the last safe reference",
                                level=1, values=values)
        self._r = self._r + result.step
        self.j += 1
        by, bz = self._budgets(model, result.step, mu_y, mu_z, b)
        self._pending = self._predict(self._r, backoff=float(np.max(bz)), budget_y=by, budget_z=bz)
        self._pending.anchor(fit, trial)
        peak = float(np.max(np.abs(self._pending.z))) if self._pending.z is not None else math.nan
        return TrialOutcome(self._r.copy(), "learning", result, str(result.status),
                            f"max predicted |u| {peak:.2f} N m, back-off {b:.3g} N m + {self._relative():.3g} x the "
                            f"predicted change (at most {float(np.max(bz)):.3g} N m)", values=values)

    def _guarded_step(self, model: LiftedModel, trial: TrialData, fit: tuple[np.ndarray, np.ndarray],
                      e: np.ndarray, b: float) -> tuple[LearningLaw, UpdateResult]:
        """The law's step on the guarded model anchored at ``trial``, the torque limits backed off by b."""
        c = self._relative()
        k = self._copies(c)
        law = self.law_factory(self._guarded(model, trial.r, fit[1], c), self._guard_limits(b, k), self.deletion)
        return law, law.update(e, np.concatenate([fit[1].reshape(self.p, self.nz)] * k, axis=1).reshape(-1))

    def _carried_step(self, model: LiftedModel, trial: TrialData, fit: tuple[np.ndarray, np.ndarray],
                      e: np.ndarray, mu_z: float, b: float, law: LearningLaw, result: UpdateResult
                      ) -> tuple[LearningLaw, UpdateResult, float]:
        """The step solved again with the trust ratios carried over to the refined model (``_carry``)."""
        assert result.step is not None

        def solve(b_: float) -> tuple[np.ndarray | None, tuple[LearningLaw, UpdateResult]]:
            lw, res = self._guarded_step(model, trial, fit, e, b_)
            return (res.step if res.ok else None), (lw, res)

        b, (law, result) = self._carry(solve, result.step, (law, result), b, mu_z)
        return law, result, b

    def _carry(self, solve: Callable[[float], tuple[np.ndarray | None, _T]], step: np.ndarray, first: _T,
               b: float, mu_z: float, rounds: int = CARRY_ROUNDS) -> tuple[float, _T]:
        """The trust ratios carried over to the refined model (``_carried``) for the step ``solve`` takes.

        ``solve(b)`` solves the step under the trust ratios in force and back-off b; ``step``, ``first``
        the step solved under the measured ones. phi is evaluated on the step, the step solved again
        under rho phi, and kept once its own phi is at most the one it was solved under (the carried
        rho then covers the step it constrains); otherwise rho phi is raised to the new step's phi and
        solved again, at most ``rounds`` times; if that does not settle, the first step and the measured
        rho stand. Returns (b, what ``solve`` returned for the step kept) and leaves self.rho in force.
        """
        measured = dict(self.rho)
        carried = self._carried(step)
        for _ in range(rounds):
            if carried is None:
                break
            self.rho = carried
            b2 = self._backoff(mu_z)
            step2, out = solve(b2)
            self.rho = measured
            again = self._carried(step2) if step2 is not None else None
            if again is None:
                break
            if all(again[w] <= carried[w] * (1.0 + 1e-9) for w in carried):
                self.rho = carried
                return b2, out
            carried = {w: max(carried[w], again[w]) for w in carried}
        self.rho = measured
        return b, first

    def _bounded_step(self, model: LiftedModel, trial: TrialData, fit: tuple[np.ndarray, np.ndarray],
                      e: np.ndarray, mu_z: float, b: float, law: LearningLaw, result: UpdateResult
                      ) -> tuple[LearningLaw, UpdateResult, float]:
        """The spread part of b from the step actually taken instead of half the last change.

        The step under b (rho D / 2, D the last change) has the largest torque change D1. When
        rho times twice that, D' = 2 D1, is below rho D / 2, the step is solved again with
        b' = kappa (mu + rho D') + b_floor, and kept only if its own largest torque change is at
        most D' (so that b' covers the step it constrains); otherwise the first step stands.
        """
        assert result.step is not None
        d1 = float(np.max(np.abs(model.Pz @ result.step), initial=0.0))
        bound = 2.0 * d1
        b2 = self._backoff(mu_z, bound)
        if not b2 < b:
            return law, result, b
        law2, result2 = self._guarded_step(model, trial, fit, e, b2)
        if not result2.ok or result2.step is None:
            return law, result, b
        if float(np.max(np.abs(model.Pz @ result2.step), initial=0.0)) > bound:
            return law, result, b
        return law2, result2, b2

    def _far_off(self, trial: TrialData, pend: Prediction) -> bool:
        """The actuator clamped where the model's prediction fell short by more than BACKTRACK_FACTOR budgets."""
        if trial.clamped is None or not trial.clamped.any() or pend.z is None:
            return False
        sel = np.repeat(trial.clamped, self.nz)
        budget = np.broadcast_to(np.asarray(pend.budget_z, float), trial.z.shape)[sel]
        short = np.abs(trial.z - pend.z)[sel]
        noise = 1e-6 * self._scale_limit()
        return bool(np.any(short > BACKTRACK_FACTOR * (budget + noise)))

    def _update_clamp_backoff(self, trial: TrialData, pend: Prediction) -> None:
        """Where the actuator clamped, double the row's clamp back-off and add kappa times the model's
        shortfall there (the unclamped torque was at least the limit); elsewhere halve it."""
        beta = self.clamp_backoff
        clamped = np.repeat(trial.clamped, self.nz) if trial.clamped is not None else np.zeros(beta.shape, bool)
        short = np.abs(trial.z - pend.z) if pend.z is not None else np.zeros(beta.shape)
        grown = 2.0 * beta + self.config.backoff_gain * short + CLAMP_BACKOFF_MIN * self._scale_limit()
        lo, hi = self.torque_limits
        self.clamp_backoff = np.minimum(np.where(clamped, grown, 0.5 * beta), self.config.backoff_max * 0.5 * (hi - lo))

    def _backtrack(self, trial: TrialData, r_prev: np.ndarray, fit: tuple[np.ndarray, np.ndarray], mu_y: float,
                   mu_z: float, values: dict[str, str]) -> TrialOutcome:
        """Halfway back to the previous reference, projected onto the guarded limits if needed."""
        model = self.model
        assert model is not None
        first = int(np.argmin(trial.valid)) + 1
        r = r_prev + 0.5 * (trial.r - r_prev)
        b = self._backoff(mu_z)
        note = ""
        if self.law_limits is not None:
            proj = self._safe_reference(model, trial.r, fit[1], r, b)
            if proj.ok and proj.r is not None:
                note = " (projected onto the backed-off limits)" if proj.adjusted else ""
                r = proj.r
            else:
                r = r_prev.copy()
                note = " (the midpoint is not feasible by the model: the previous reference instead)"
        self._r = r
        by, bz = self._budgets(model, r - trial.r, mu_y, mu_z, b)
        self._pending = self._predict(r, backoff=float(np.max(bz)), budget_y=by, budget_z=bz)
        self._pending.anchor(fit, trial)
        values["backoff_next"] = repr(b)
        return TrialOutcome(r.copy(), "learning", None, "backtrack",
                            f"the actuator clamped from sample {first}: rows from there not used; the next reference "
                            f"goes halfway back to the previous one{note}", level=1, values=values)

    def _reidentify(self, err_y: float, err_z: float, values: dict[str, str]) -> TrialOutcome:
        """Two trials in a row far beyond budget: identify again, the probes designed with the kept model."""
        self.suspect = 0
        self.model = self.trusted.model() if self.trusted is not None else self.prior
        self._start_identification()
        return self._note("learning", "reidentify", "re-identifying", values,
                          f"prediction errors ({err_z:.3g} N m, {err_y:.3g} rad) far beyond the model's budget two "
                          f"trials in a row: the plant changed; identifying it again (the last trusted model is "
                          f"kept until then)")

    def _note(self, phase: str, status: str, identification: str, values: dict[str, str], message: str
              ) -> TrialOutcome:
        """A WARN outcome without a learning step: the reference in force runs next."""
        values["identification"] = identification
        return TrialOutcome(self._r.copy(), phase, None, status, message, level=1, values=values)
