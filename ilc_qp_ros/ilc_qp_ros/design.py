"""From the ILC node's settings to a ready learning design, and its supervision (ROS-free).

``build_design`` runs once at start-up: it reads the model of the loop (a plant-format
YAML), builds the closed loop and lifts it (``core.models``, ``core.lifting``), makes the
desired trajectory (``core.trajectory``), the law (``core.laws``) and the learner
(``core.learner``), adjusting an infeasible first command to the limits (Fig. 3, ``initial_command``).
``plausibility`` gives the bounds beyond which a trial record is refused.
``build_supervisor`` makes the design's ``supervisor.Supervisor`` (stops, divergence,
stalls, the best reference so far); ``save_state`` / ``load_state`` persist the learning
state, its history included, so a restarted node resumes.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .core.laws import (
    ContractionMappingILC,
    LawInputError,
    LearningLaw,
    Limits,
    PartialIsometryILC,
    QuadraticCostILC,
    SparseQuadraticCostILC,
)
from .core.learner import IterativeLearner
from .core.lifting import LiftedModel, lift
from .core.models import REFERENCE_PARAMS, ClosedLoop, ModelError, reference_loop
from .core.sparse import SparseLiftedModel
from .core.trajectory import DesiredTrajectory, TrajectoryConfigError, from_config
from .settings import CONDENSED_MAX_P, IlcSettings, SettingsError, load_model_params
from .supervisor import Supervisor

#: trajectory.kind optimal_rotation builds dense (p, 3, p) matrices: refused above this p.
OPTIMAL_ROTATION_MAX_P = 2000

#: The reference scenario (sim_plant's defaults) where the model file says nothing.
MODEL_DEFAULTS: dict[str, Any] = {**REFERENCE_PARAMS, "p": 100, "u_max": 115.0, "u_min": -115.0}


@dataclass
class Design:
    """Everything the ILC node needs, built once.

    Attributes:
        settings: the validated parameters. model_params: the model's plant keys.
        loop: the closed loop. model: its lifting over one trial (p samples): a LiftedModel
            (condensed) or a SparseLiftedModel (sparse: no dense P, Pz).
        formulation: "condensed" or "sparse" (what ``formulation`` auto resolved to).
        trajectory: the desired trajectory; y_desired = trajectory q(1..p), (p,) rad.
        limits: actuator limits (None when unconstrained). learner: the stateful learner.
        fingerprint: a hash of what the learning state depends on (for resuming).
    """

    settings: IlcSettings
    model_params: dict[str, Any]
    loop: ClosedLoop
    model: LiftedModel | SparseLiftedModel
    trajectory: DesiredTrajectory
    limits: Limits | None
    learner: IterativeLearner
    fingerprint: str
    notes: list[str] = field(default_factory=list)
    formulation: str = "condensed"

    @property
    def p(self) -> int:
        return self.model.p

    @property
    def u_limits(self) -> tuple[float, float]:
        return float(self.model_params["u_min"]), float(self.model_params["u_max"])


def build_design(settings: IlcSettings, search: tuple[Path, ...] = ()) -> Design:
    """Build the design; raises ``SettingsError`` / ``ValueError`` naming what is wrong."""
    settings.validate()
    notes: list[str] = []
    params = dict(MODEL_DEFAULTS)
    params.update(load_model_params(settings.model_file, search))
    if not math.isnan(settings.u_max):
        params["u_max"] = settings.u_max
    if not math.isnan(settings.u_min):
        params["u_min"] = settings.u_min
    u_min, u_max = float(params["u_min"]), float(params["u_max"])
    if not u_min < u_max:
        raise SettingsError("u_min", f"lower limit {u_min} is not below the upper limit {u_max}")
    u0 = float(params.get("u0", 0.0))
    if not u_min <= u0 <= u_max or (settings.trajectory__kind == "optimal_rotation" and not u_min < 0.0 < u_max):
        which = "u_min" if u_min >= min(u0, 0.0) else "u_max"
        raise SettingsError(which, f"the limits [{u_min:g}, {u_max:g}] N m must contain the model's initial torque "
                                   f"u0 = {u0:g} N m (and 0 N m for trajectory.kind optimal_rotation)")
    p = params["p"]
    if isinstance(p, bool) or not isinstance(p, int) or p < 2:
        raise SettingsError("model_file", f"p must be an integer >= 2, got {p!r}")
    try:
        loop = reference_loop(params)
    except ModelError as exc:
        raise SettingsError("model_file", str(exc)) from None
    poles = np.abs(np.linalg.eigvals(loop.system.A))
    if poles.size and poles.max() >= 1.0 + 1e-9:
        raise SettingsError("model_file",
                            f"the model's closed loop is unstable (largest pole magnitude {poles.max():.4f})")
    x0 = np.zeros(loop.n_states)
    for i, name in enumerate(loop.state_names):
        if name in ("q", "qd", "u", "q_prev"):
            x0[i] = float(params.get({"q_prev": "q0"}.get(name, name + "0"), 0.0))
    formulation = settings.formulation
    if formulation == "auto":
        formulation = "condensed" if p <= CONDENSED_MAX_P else "sparse"
    if formulation == "sparse" and settings.law != "quadratic_cost":
        raise SettingsError("formulation", f"p = {p} > {CONDENSED_MAX_P} needs the sparse formulation, which supports "
                                           f"law quadratic_cost only (got {settings.law!r}); set formulation condensed "
                                           "to force the dense one")
    if formulation == "sparse" and settings.solver == "daqp":
        raise SettingsError("formulation", f"sparse (p = {p}) needs a sparse solver; solver daqp is dense")
    if settings.trajectory__kind == "optimal_rotation" and p > OPTIMAL_ROTATION_MAX_P:
        raise SettingsError("trajectory.kind", f"optimal_rotation builds dense (p, 3, p) matrices; p = {p} is above "
                                               f"{OPTIMAL_ROTATION_MAX_P}: use min_jerk or file for long trials")
    model: LiftedModel | SparseLiftedModel
    if formulation == "sparse":
        model = SparseLiftedModel(loop, p, x0=x0)
    else:
        model = lift(loop, p, x0=x0)
    if model.y_offset != 1:
        raise SettingsError("model_file",
                            f"the loop's relative degree is {model.y_offset}; the trial record carries y(1..p)")

    tcfg: dict[str, Any] = {"kind": settings.trajectory__kind}
    if settings.trajectory__kind == "optimal_rotation":
        tcfg.update(u_max=u_max if u_max <= -u_min else -u_min, smoothing=settings.trajectory__smoothing)
    elif settings.trajectory__kind == "min_jerk":
        tcfg.update(amplitude=settings.trajectory__amplitude)
    else:
        tcfg.update(path=settings.trajectory__file)
    if settings.trajectory__peak_torque > 0:
        tcfg["peak_torque"] = settings.trajectory__peak_torque
    plant_keys: dict[str, Any] = {k: params[k] for k in ("I", "b", "tau", "T", "p") if k in params}
    try:
        traj = from_config(tcfg, plant=plant_keys)
    except TrajectoryConfigError as exc:
        key = "trajectory.file" if settings.trajectory__kind == "file" else "trajectory.kind"
        raise SettingsError(key, f"{exc} (the model has p = {p} samples per trial)") from None
    y_desired = np.asarray(traj.y_desired(), dtype=float)
    if y_desired.shape != (p,):
        raise SettingsError("trajectory.kind",
                            f"the desired trajectory has {y_desired.size} samples, the model p = {p}")

    limits: Limits | None = Limits(lower=u_min, upper=u_max,
                    rate_lower=-settings.rate_limit if settings.rate_limit > 0 else None,
                    rate_upper=settings.rate_limit if settings.rate_limit > 0 else None,
                    step_bound=settings.step_bound if settings.step_bound > 0 else None)
    if not settings.constrained:
        limits = None
    deletion = "every_other" if settings.deletion == "every_other" else "none"
    solver = settings.solver  # a name from the QP registry (settings validates it); auto chooses by problem
    common: dict[str, Any] = dict(deletion=deletion, limits=limits, dt=float(params["T"]))
    law: LearningLaw
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if isinstance(model, SparseLiftedModel):
            law = SparseQuadraticCostILC(model, s=settings.s, Q=settings.q_weight, deletion=deletion,
                                         limits=limits, dt=float(params["T"]), solver=solver)
        elif settings.law == "quadratic_cost":
            Q = None if settings.q_weight == 1.0 else settings.q_weight * np.eye(_kept(p, deletion))
            law = QuadraticCostILC(model, s=settings.s, Q=Q, solver=solver, **common)
        else:
            cls = ContractionMappingILC if settings.law == "contraction" else PartialIsometryILC
            phi = settings.gain
            if phi == 0.0:
                P_D = model.P[1::2] if deletion == "every_other" else model.P
                smax = float(np.linalg.norm(P_D, 2))
                phi = 1.0 / smax**2 if settings.law == "contraction" else 1.0 / smax
            law = cls(model, phi=phi, form=settings.form, solver=solver, **common)
        try:
            learner = IterativeLearner(law, y_desired, dt=float(params["T"]), initial_command=settings.initial_command)
        except LawInputError as exc:
            if settings.initial_command != "paper":
                raise
            raise SettingsError("initial_command", f"paper: {exc}") from None
    notes += [str(w.message) for w in caught]
    h = hashlib.sha256()
    if isinstance(model, SparseLiftedModel):  # no dense P: the loop's matrices, x(0), p and y* determine the lifting
        sysm = loop.system
        parts: tuple[np.ndarray, ...] = (sysm.A, sysm.B, sysm.C, sysm.D, x0, np.array([p, loop.ny, loop.nz]), y_desired)
    else:
        parts = (model.P, model.Pz, y_desired)
    for part in parts:
        h.update(np.ascontiguousarray(part).tobytes())
    h.update(json.dumps([settings.law, settings.constrained, settings.s, settings.deletion, u_min, u_max]).encode())
    return Design(settings, params, loop, model, traj, limits, learner, h.hexdigest()[:16], notes, formulation)


def _kept(p: int, deletion: str) -> int:
    return p // 2 if deletion == "every_other" else p


# ------------------------------------------------------------------------------ plausibility


#: The demanded torque may exceed the applied-torque bound this many times: a mismatched or
#: saturating loop legitimately demands far more than the actuator can deliver.
DEMANDED_FACTOR = 100.0


@dataclass(frozen=True)
class Plausibility:
    """Bounds beyond which a trial record cannot come from the physical loop; such records are refused.

    Attributes:
        position: largest plausible |q(k)|, rad.
        torque: largest plausible |applied torque|, N m (the demanded torque may reach
            ``DEMANDED_FACTOR`` times it).
    """

    position: float
    torque: float

    def check(self, position: np.ndarray, applied: np.ndarray, demanded: np.ndarray | None = None) -> str:
        """'' if plausible, else the reason naming the signal, its largest magnitude and sample.

        ``demanded`` None: the record carries no demanded torque (a robot's), nothing to check.
        """
        for name, values, bound in (("position", position, self.position), ("applied torque", applied, self.torque),
                                    ("demanded torque", demanded, DEMANDED_FACTOR * self.torque)):
            if values is None:
                continue
            a = np.abs(np.asarray(values, dtype=float)).ravel()
            if a.size and a.max() > bound:
                k = int(np.argmax(a))
                return f"implausible {name}: |{name}| = {a[k]:.4g} at sample {k} exceeds {bound:.4g}"
        return ""


def plausibility(design: Design, settings: IlcSettings | None = None) -> Plausibility:
    """The bounds from ``plausible_position`` / ``plausible_torque`` (0 = automatic).

    Automatic: 10 max(1 rad, max|y*|, |q0|) for the position, 10 max(|u_min|, |u_max|) for
    the applied torque (generous: the ILC's limits may sit well inside the actuator's).
    """
    s = settings or design.settings
    lo, hi = design.u_limits
    q_scale = max(1.0, float(np.max(np.abs(design.learner.y_desired))), abs(float(design.model_params.get("q0", 0.0))))
    return Plausibility(position=s.plausible_position or 10.0 * q_scale,
                        torque=s.plausible_torque or 10.0 * max(abs(lo), abs(hi)))


# ------------------------------------------------------------------------------ supervision


def build_supervisor(design: Design, settings: IlcSettings | None = None) -> Supervisor:
    """The supervisor of this design (``supervisor.Supervisor``): the node's parameters, the
    round-off part of the noise allowance from y*, and what the likely cause of a stall needs
    (p, the torque limits when constrained, the kept samples)."""
    return Supervisor.from_settings(settings or design.settings, design.learner.y_desired, p=design.p,
                                    limits=design.u_limits if design.limits is not None else None,
                                    kept=design.learner.deletion.row_mask)


# ------------------------------------------------------------------------------ persistence


def save_state(path: str | Path, design: Design, next_index: int, reference: np.ndarray,
               supervisor: Supervisor) -> None:
    """Write the learning state atomically (temp file + rename), as .npz."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    os.close(fd)
    best = supervisor.best_reference if supervisor.best_reference is not None else reference
    with open(tmp, "wb") as f:
        np.savez(f, fingerprint=np.array(design.fingerprint), next_index=np.array(next_index),
                 reference=np.asarray(reference, float), best_reference=np.asarray(best, float),
                 history=np.asarray(supervisor.history, float), best_trial=np.array(supervisor.best_trial),
                 stopped=np.array(supervisor.stopped))
    os.replace(tmp, path)


@dataclass
class SavedState:
    next_index: int
    reference: np.ndarray
    best_reference: np.ndarray
    history: list[float]
    best_trial: int
    stopped: str


def load_state(path: str | Path, design: Design) -> SavedState | None:
    """Read a saved state; None if there is none. Raises ValueError if it belongs to another design."""
    path = Path(path)
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            fp = str(z["fingerprint"])
            st = SavedState(int(z["next_index"]), z["reference"].copy(), z["best_reference"].copy(),
                            [float(x) for x in z["history"]], int(z["best_trial"]), str(z["stopped"]))
    except (OSError, KeyError, ValueError) as exc:
        raise ValueError(f"state file {path} is unreadable: {exc}") from None
    if fp != design.fingerprint:
        raise ValueError(f"state file {path} was written by another design (fingerprint {fp}, "
                         f"this design {design.fingerprint}); delete it or set state_file to another path")
    n = design.p * design.model.m
    if st.reference.shape != (n,) or not np.all(np.isfinite(st.reference)):
        raise ValueError(f"state file {path}: reference has shape {st.reference.shape}, expected ({n},)")
    return st
