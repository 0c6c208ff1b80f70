"""Supervision of the learning loop (ROS-free): when learning stops, divergence, stalls.

``Supervisor.observe`` is given each trial's RMS error at the kept samples (the samples
the deletion keeps, Sec. II.D; the quantity the quadratic cost of Eq. (14) weighs) and
returns a :class:`Verdict`: whether learning stops (trial limit, error tolerance,
divergence), whether the error has stalled, and why where it can tell. It keeps the best
reference so far, which the node republishes after a divergence stop.

**Noise allowance.** Changes of the error smaller than

    allowance(e) = rtol * e + atol

are noise: they count neither as growth (divergence) nor as improvement (stall). Defaults
(parameters ``allowance_rtol``, ``allowance_atol``):

- ``rtol = 2e-3`` (``DEFAULT_RTOL``). A mismatched loop at its floor still moves a little
  from trial to trial. Measured in-process on the reference scenario (sim_plant physics,
  quadratic-cost law, p = 100; ``tests/core/test_supervisor.py``), the largest one-trial growth
  of a stalled error is 4.2e-4 of the error (plant inertia 0.8x the model's, s = 1e-4) and
  9.5e-4 (the same at s = 1e-6, where the error sits 1.26e-3 above its best for good);
  the model inertia 2x the plant's bounces by up to 8 % a trial before it settles, but never
  grows three trials in a row. The divergence of the model gain 5x the plant's grows by
  0.50 %, 0.80 % and 0.35 % in the three trials after its best (2.538e-2 rad, trial 4).
  2e-3 sits between 9.5e-4 and 3.5e-3, about 2x from each.
- ``atol = ROUNDOFF_ULPS * eps * max|y*|`` (100 units of round-off of the largest desired
  position; 5.2e-14 rad on the reference scenario). The exact model at s = 1e-8 reaches
  the round-off floor by trial 11 and stays there (300 trials): 3.2e-16 to 7.5e-16 rad (0.6
  to 1.4 eps max|y*|), moving by up to 4.3e-16 rad a trial; a min-jerk move at p = 100
  sits at 0.4 to 0.8 eps max|y*|. atol is 70x the largest of these errors, so round-off
  never counts as growth.

With measurement noise on the position the RMS error itself scatters from trial to trial
(noise_std 1e-4 or 1e-6 rad: a standard deviation of 23-33 % of the mean at its floor, over
300 trials): raise ``allowance_rtol`` to about that scatter (0.3 there: no stop in 300
trials, where 2e-3 stops them by trial 14-34), or a few noisy trials growing in a row read
as divergence. The allowance then also hides slower divergences (model inertia 5x: not
stopped at 0.3).

**Divergence** (``divergence_trials`` = D, default 3): the error grew by more than the
allowance in each of the last D trials, e_i > e_(i-1) + allowance(e_(i-1)). Each of those
trials is then above the best so far plus the allowance, and the total growth is at least
D allowances. Counting instead the trials that merely sit above the best so far would stop
a noisy stall: the model inertia 2x the plant's has its best (7.148e-3 rad) at trial 8 and
settles 0.4 % above it after bounces of up to 8 %; such a rule would stop it at trial 11.
Measured (kept RMS error, rad): model gain 5x the plant's, 2.538e-2 -> 2.550e-2 ->
2.571e-2 -> 2.580e-2, stopped at trial 7; model inertia 5x the plant's, 2.13e-2 -> 3.75e-2
-> 4.62e-2 -> 6.12e-2, stopped at trial 4. Not stopped: plant inertia 0.8x the model's
(flat at 2.38e-3 from trial 3, s = 1e-4 and s = 1e-6), the exact model at s = 1e-8 at its
round-off floor, the model inertia 0.2x the plant's (flat at 5.699 rad), the infeasible
trajectory (flat at 2.483e-2 rad from trial 1).

**Stall** (``stall_trials`` = W, default 10): the best error of the last W trials is not
below the best before them by more than the allowance, while the error is above
``error_tolerance`` and above the round-off floor (``STALL_FLOOR_FACTOR`` x atol, 5.2e-13
rad on the reference scenario). The first such trial starts a stall episode: the verdict
says so once (``new_stall``), with the likely cause; learning goes on; a real improvement
(below the best before the window by more than the allowance) ends the episode
(``stall_over``). W = 10: the slowest learning case measured (the contraction law, Eq. 43,
at its 300th trial) still improves by 2 % in 10 trials, 10x the allowance; the stalls
measured are reported at trials 11 to 17.

**Likely cause.** Where the update that produced the trial's reference (passed to
``observe``) reports the model's predicted torque (``UpdateResult.z_predicted``) and the
error vector is given: if at least ``LIMIT_SHARE`` of the squared kept error lies at
samples where that torque is at a limit, the limits block the learning (the desired
trajectory is out of the model's reach within the limits). Measured at the stall (first
verdict): 95-100 % (infeasible trajectory 97 %, model inertia 0.2x 100 %, plant inertia
0.8x 99 %, 0.9x 96 %, 1.1x 95 %); 54 % at a noise floor (noise_std 1e-4 rad) and for the
slow path-feasible sequential contraction law, whose causes it cannot tell; 0-18 % while
learning. ``LIMIT_SHARE`` = 0.75 sits between. A failed update (the last safe reference
repeats) is the other cause it can tell.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from .core.laws import UpdateResult
    from .settings import IlcSettings

__all__ = ["DEFAULT_RTOL", "DEFAULT_STALL_TRIALS", "LIMIT_SHARE", "ROUNDOFF_ULPS", "STALL_FLOOR_FACTOR",
           "Supervisor", "Verdict", "default_atol"]

#: Relative part of the noise allowance (module docstring: measured growth of stalls and divergences).
DEFAULT_RTOL = 2e-3
#: Absolute part of the allowance, in units of round-off of the largest desired position.
ROUNDOFF_ULPS = 100.0
#: Stall window, trials.
DEFAULT_STALL_TRIALS = 10
#: No stall is reported while the error is below this many atol (converged to round-off).
STALL_FLOOR_FACTOR = 10.0
#: Share of the squared kept error at samples where the predicted torque is at a limit above
#: which a stall is put down to the limits.
LIMIT_SHARE = 0.75
#: A predicted torque within this fraction of the larger limit magnitude counts as at the limit.
AT_LIMIT_RTOL = 1e-6


def default_atol(y_desired: np.ndarray) -> float:
    """``ROUNDOFF_ULPS * eps * max|y*|``, rad: the absolute part of the noise allowance."""
    y = np.abs(np.asarray(y_desired, dtype=float))
    return ROUNDOFF_ULPS * float(np.finfo(float).eps) * float(y.max(initial=0.0))


@dataclass(frozen=True)
class Verdict:
    """What the supervisor concluded from one trial.

    Attributes:
        trial: the trial index. rms: its kept-sample RMS error, rad.
        stop: why learning stops ('' = it goes on); the same as ``Supervisor.stopped``.
        diverged: the stop is a divergence stop (the node republishes the best reference).
        stalled: the error has stalled at this trial (learning goes on).
        new_stall: this trial starts a stall episode: report it (once per episode).
        stall_over: a real improvement ended the stall episode of the previous trials.
        message: one line for the log when something is to be reported (a stop, a new stall,
            the end of a stall), else ''.
        cause: the likely cause of a new stall, '' when the supervisor cannot tell.
        cause_kind: "torque_limit", "update_failed" or ''.
        limit_share: share of the squared kept error at samples where the model's predicted
            torque is at a limit (NaN when unknown).
    """

    trial: int
    rms: float
    stop: str = ""
    diverged: bool = False
    stalled: bool = False
    new_stall: bool = False
    stall_over: bool = False
    message: str = ""
    cause: str = ""
    cause_kind: str = ""
    limit_share: float = math.nan


@dataclass
class Supervisor:
    """Decides when learning stops, reports stalls, and remembers the best reference so far.

    The rules and their measured defaults are in the module docstring. Verdicts depend on
    ``history`` only (and on the update and error passed for the cause), so a supervisor
    whose ``history``, ``best_*`` and ``stopped`` are restored from a saved state goes on
    where it was. ``history`` is appended to by ``observe``; to restore it, assign a list.
    Each verdict costs O(``stall_trials`` + ``divergence_trials``), whatever the history's length.

    Args:
        max_trials: stop after this many trials (0 = never).
        error_tolerance: stop when the kept-sample RMS error is below this (0 = never), rad.
        divergence_trials: stop when the error grew by more than the allowance this many
            trials in a row (0 = never).
        stall_trials: the stall window W (0 = no stall reports).
        rtol, atol: the noise allowance ``rtol * e + atol`` (atol in rad).
        roundoff_atol: the atol that ``allowance_atol`` 0 (automatic) stands for, rad
            (``default_atol(y*)``).
        p: samples per trial (for the likely cause; 0 = unknown).
        limits: (lower, upper) of the constrained signals the model predicts (N m; numbers, or
            arrays of one per signal, e.g. per joint), or None.
        kept: (p*ny,) bool, the kept rows of the error vector (the deletion's row mask), or
            None (all kept).
    """

    max_trials: int = 0
    error_tolerance: float = 0.0
    divergence_trials: int = 3
    stall_trials: int = DEFAULT_STALL_TRIALS
    rtol: float = DEFAULT_RTOL
    atol: float = 0.0
    roundoff_atol: float = 0.0
    p: int = 0
    limits: tuple[Any, Any] | None = None
    kept: np.ndarray | None = None
    history: list[float] = field(default_factory=list)
    best_rms: float = math.inf
    best_reference: np.ndarray | None = None
    best_trial: int = -1
    stopped: str = ""
    _mins: list[float] = field(default_factory=list, init=False, repr=False, compare=False)
    _mins_of: list[float] | None = field(default=None, init=False, repr=False, compare=False)

    @classmethod
    def from_settings(cls, settings: "IlcSettings", y_desired: np.ndarray, *, p: int = 0,
                      limits: tuple[Any, Any] | None = None, kept: np.ndarray | None = None) -> "Supervisor":
        """A supervisor with the node's parameters; ``allowance_atol`` 0 stands for ``default_atol(y_desired)``."""
        sup = cls(roundoff_atol=default_atol(y_desired), p=int(p), limits=limits,
                  kept=None if kept is None else np.asarray(kept, dtype=bool))
        sup.configure(settings)
        return sup

    def configure(self, settings: "IlcSettings") -> None:
        """Apply the run-time parameters (max_trials, error_tolerance, divergence_trials,
        stall_trials, allowance_rtol, allowance_atol)."""
        self.max_trials = settings.max_trials
        self.error_tolerance = settings.error_tolerance
        self.divergence_trials = settings.divergence_trials
        self.stall_trials = settings.stall_trials
        self.rtol = settings.allowance_rtol
        self.atol = settings.allowance_atol or self.roundoff_atol

    # ------------------------------------------------------------------ the rules
    def allowance(self, e: float) -> float:
        """The noise allowance at error level ``e``: rtol * e + atol, rad."""
        return self.rtol * e + self.atol

    def _growth_run(self, h: list[float]) -> int:
        """Trials in a row, ending at the last, whose error grew by more than the allowance."""
        n = 0
        for i in range(len(h) - 1, 0, -1):
            if h[i] > h[i - 1] + self.allowance(h[i - 1]):
                n += 1
            else:
                break
        return n

    def _prefix_min(self, n: int) -> float:
        """min(history[:n]), n >= 1, from running minima kept alongside the history."""
        h = self.history
        if self._mins_of is not h or len(self._mins) > len(h):
            self._mins, self._mins_of = [], h
        mins = self._mins
        for x in h[len(mins):]:
            mins.append(min(mins[-1], x) if mins else x)
        return mins[n - 1]

    def _stalled(self, n: int) -> bool:
        """The stall condition at trial ``n - 1`` of the history (its first ``n`` trials)."""
        w, h = self.stall_trials, self.history
        if not w or n <= w:
            return False
        before, recent = self._prefix_min(n - w), min(h[n - w:n])
        floor = max(self.error_tolerance, STALL_FLOOR_FACTOR * self.atol)
        if not math.isfinite(before) or recent <= floor:
            return False
        return before - recent <= self.allowance(before)

    # ------------------------------------------------------------------ one trial
    def observe(self, trial: int, rms: float, reference: np.ndarray, update: "UpdateResult | None" = None,
                error: np.ndarray | None = None) -> Verdict:
        """Record trial ``trial``'s kept-sample RMS error (its reference produced it).

        Args:
            update: the update that produced ``reference`` (the learner's last result
                before this trial's update), for the likely cause of a stall.
            error: this trial's error e = y* - y, (p*ny,), for the same.
        """
        self.history.append(float(rms))
        if rms < self.best_rms:
            self.best_rms, self.best_reference, self.best_trial = rms, np.array(reference, copy=True), trial
        if self.stopped:
            return Verdict(trial, rms, stop=self.stopped, diverged=self.diverged)
        h = self.history
        grew = self._growth_run(h)
        if self.divergence_trials and grew >= self.divergence_trials:
            run = " -> ".join(f"{x:.4g}" for x in h[-grew - 1:])
            self.stopped = (f"diverging: the RMS error grew by more than the noise allowance ({self.rtol:g} x error "
                            f"+ {self.atol:.2g} rad) {grew} trials in a row ({run} rad); keeping the best "
                            f"reference, from trial {self.best_trial} (RMS {self.best_rms:.3e} rad)")
        elif self.error_tolerance and rms < self.error_tolerance:
            self.stopped = f"converged: RMS error {rms:.3e} rad below the tolerance {self.error_tolerance:.3e} rad"
        elif self.max_trials and trial + 1 >= self.max_trials:
            self.stopped = f"trial limit reached ({self.max_trials} trials)"
        if self.stopped:
            return Verdict(trial, rms, stop=self.stopped, diverged=self.diverged, message=self.stopped)
        stalled, was = self._stalled(len(h)), self._stalled(len(h) - 1)
        if stalled and not was:
            kind, cause, share = self._cause(update, error)
            w = self.stall_trials
            message = (f"stalled: the RMS error has not improved by more than the noise allowance "
                       f"({self.allowance(self._prefix_min(len(h) - w)):.2e} rad) in {w} trials "
                       f"(best {self.best_rms:.4e} rad at trial "
                       f"{self.best_trial}, now {rms:.4e} rad); learning goes on")
            if cause:
                message += f"; likely cause: {cause}"
            return Verdict(trial, rms, stalled=True, new_stall=True, message=message, cause=cause,
                           cause_kind=kind, limit_share=share)
        if was and not stalled:
            return Verdict(trial, rms, stall_over=True,
                           message=f"stall over: the RMS error improved to {rms:.4e} rad (best "
                                   f"{self.best_rms:.4e} rad at trial {self.best_trial})")
        return Verdict(trial, rms, stalled=stalled)

    @property
    def diverged(self) -> bool:
        return self.stopped.startswith("diverging")

    # ------------------------------------------------------------------ the cause
    def limit_share(self, z_predicted: np.ndarray, error: np.ndarray) -> float:
        """Share of the squared kept error at samples where ``z_predicted`` is at a limit.

        Both vectors are time-major: (p*nz,) and (p*ny,); a sample counts as at the limit when
        any of its constrained signals is within AT_LIMIT_RTOL of the larger limit magnitude
        of either limit (or beyond it). NaN without limits or when the kept error is zero.
        """
        if self.limits is None:
            return math.nan
        z = np.asarray(z_predicted, dtype=float)
        e = np.asarray(error, dtype=float)
        kept = np.ones(e.shape, dtype=bool) if self.kept is None else self.kept
        p = self.p
        if p <= 0 or kept.shape != e.shape or not z.size or not e.size or e.size % p or z.size % p:
            return math.nan
        at = self._at_limit(z).reshape(p, -1).any(axis=1)
        energy = np.where(kept, e, 0.0).reshape(p, -1)
        energy = np.sum(energy**2, axis=1)
        total = float(energy.sum())
        return float(energy[at].sum() / total) if total > 0 else math.nan

    def _at_limit(self, z: np.ndarray) -> np.ndarray:
        """Per entry of a time-major z: within AT_LIMIT_RTOL of its signal's limit (limits scalar or per signal)."""
        assert self.limits is not None
        lo, hi = (np.atleast_1d(np.asarray(v, dtype=float)) for v in self.limits)
        tol = AT_LIMIT_RTOL * np.maximum(np.abs(lo), np.abs(hi))
        zz = z.reshape(-1, lo.size)
        return ((zz >= hi - tol) | (zz <= lo + tol)).reshape(-1)

    def _cause(self, update: Any, error: np.ndarray | None) -> tuple[str, str, float]:
        """(kind, text, limit share) of the likely cause of a stall; ('', '', share) when unknown."""
        if update is not None and not getattr(update, "ok", True):
            return ("update_failed", f"the update fails ({update.status}: {update.message}), so the last safe "
                                     "reference repeats", math.nan)
        z = getattr(update, "z_predicted", None)
        if z is None or error is None:
            return "", "", math.nan
        share = self.limit_share(z, error)
        if not share >= LIMIT_SHARE:
            return "", "", share
        assert self.limits is not None  # limit_share is NaN without limits
        lo, hi = (np.atleast_1d(np.asarray(v, dtype=float)) for v in self.limits)
        zz = np.asarray(z, dtype=float)
        n_at = int(np.count_nonzero(self._at_limit(zz)))
        shown = f"{lo[0]:g}, {hi[0]:g}" if lo.size == 1 else \
            ", ".join(f"[{a:g}, {b:g}]" for a, b in zip(lo, hi, strict=True))
        return ("torque_limit",
                f"the model's predicted torque rides its limits ({shown} N m) at {n_at} of {zz.size} samples, "
                f"where {100 * share:.0f} % of the squared error lies: the desired trajectory is out of the model's "
                "reach within the limits (an infeasible trajectory, or a model that needs more torque than the plant)",
                share)
