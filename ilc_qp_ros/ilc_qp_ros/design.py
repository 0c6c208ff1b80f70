"""From the ILC node's settings to a ready learning design, and its supervision (ROS-free).

``build_design`` runs once at start-up: it reads the model of the loop (a plant-format
YAML, or an identified model file of ``ilc_identify``), builds the closed loop and lifts it
(``core.models``, ``core.lifting``), makes the desired trajectory (``core.trajectory``),
the law (``core.laws``, ``make_law``) and the learner (``core.learner``), adjusting an
infeasible first command to the limits (Fig. 3, ``initial_command``); with ``model_source:
identified`` the learner is ``core.identified_learner.IdentifiedLearner`` (``identified.build_learner``).
A model file with ``links`` >= 1 is an n-link arm: the design is then that of ``arm``
(the loop linearised along a reference, every joint learnt at once, per-joint settings).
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

from . import identified
from .core.deletion import Deletion
from .core.identified_learner import IdentifiedLearner
from .core.laws import (
    ContractionMappingILC,
    LawInputError,
    LearningLaw,
    Limits,
    PartialIsometryILC,
    QuadraticCostILC,
    SparseMIMOQuadraticILC,
    SparseQuadraticCostILC,
    project_feasible,
)
from .core.learner import IterativeLearner
from .core.lifting import LiftedModel, has_unstable_sampled_zero, lift, unstable_zero_channels
from .core.models import REFERENCE_PARAMS, ClosedLoop, ModelError, reference_loop
from .core.sparse import SparseLiftedModel
from .core.sparse_ltv import SparseLTVModel
from .core.trajectory import (
    DesiredTrajectory,
    TrajectoryConfigError,
    TrajectorySolveError,
    from_arm_file,
    from_config,
    min_jerk,
)
from .settings import CONDENSED_MAX_P, IlcSettings, SettingsError, load_model_params, per_joint, read_model_file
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
        loop: the closed loop (None for an identified model file or an arm). model: its lifting
            over one trial (p samples): a LiftedModel (condensed) or a SparseLiftedModel (sparse:
            no dense P, Pz); for an arm the lifting along the reference its learner linearises along.
        formulation: "condensed" or "sparse" (what ``formulation`` auto resolved to).
        trajectory: the desired trajectory; y_desired = trajectory q(1..p), (p*n,) rad time-major.
        limits: actuator limits (None when unconstrained). learner: the stateful learner.
        fingerprint: a hash of what the learning state depends on (for resuming).
        joints, joint_names: n and the joints' names. u_lower, u_upper: (n,) torque limits, N m.
        arm: the ILC's model of an arm (``arm.ArmModel``), or None for the one-link model.
    """

    settings: IlcSettings
    model_params: dict[str, Any]
    loop: ClosedLoop | None
    model: LiftedModel | SparseLiftedModel | SparseLTVModel
    trajectory: DesiredTrajectory
    limits: Limits | None
    learner: IterativeLearner | IdentifiedLearner
    fingerprint: str
    notes: list[str] = field(default_factory=list)
    formulation: str = "condensed"
    joints: int = 1
    joint_names: tuple[str, ...] = ("joint1",)
    u_lower: np.ndarray = field(default_factory=lambda: np.zeros(0))
    u_upper: np.ndarray = field(default_factory=lambda: np.zeros(0))
    arm: Any = None

    def __post_init__(self) -> None:
        if not self.u_lower.size:  # the one-link model: its limits
            self.u_lower = np.array([float(self.model_params["u_min"])])
            self.u_upper = np.array([float(self.model_params["u_max"])])

    @property
    def p(self) -> int:
        return self.model.p

    @property
    def identified(self) -> bool:
        """``model_source: identified``: the learner probes, identifies and refines its own model."""
        return isinstance(self.learner, IdentifiedLearner)

    @property
    def u_limits(self) -> tuple[float, float]:
        """(the lowest lower, the highest upper) torque limit over the joints, N m."""
        return float(np.min(self.u_lower)), float(np.max(self.u_upper))


def build_design(settings: IlcSettings, search: tuple[Path, ...] = ()) -> Design:
    """Build the design; raises ``SettingsError`` / ``ValueError`` naming what is wrong."""
    settings.validate()
    notes: list[str] = []
    doc, where = read_model_file(settings.model_file, search)
    links = doc.get("links", 0)
    if not isinstance(links, bool) and isinstance(links, int) and links >= 1:
        return build_arm_design(settings, doc, where, search)
    # the one-link model has one joint: each per-joint setting holds one value
    set_u_max, set_u_min, rate_limit = (per_joint(getattr(settings, name), 1, name)[0]
                                        for name in ("u_max", "u_min", "rate_limit"))
    for name in ("s", "q_weight", "deletion"):
        per_joint(getattr(settings, name), 1, name)
    params = dict(MODEL_DEFAULTS)
    params.update(load_model_params(settings.model_file, search))
    if not math.isnan(set_u_max):
        params["u_max"] = set_u_max
    if not math.isnan(set_u_min):
        params["u_min"] = set_u_min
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
    file_model: LiftedModel | None = None
    loop: ClosedLoop | None = None
    if identified.is_model_file(params):  # a lifted model from ilc_identify: no loop behind it
        try:
            file_model = identified.load_model(params, dt=float(params["T"]))
        except identified.ModelFileError as exc:
            raise SettingsError("model_file", str(exc)) from None
        if file_model.p != p:
            raise SettingsError("model_file", f"identified model has p = {file_model.p}, the file says p = {p}")
        if settings.formulation == "sparse":
            raise SettingsError("formulation", "an identified model file is a dense lifted model: condensed only")
        x0 = np.zeros(0)
    else:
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
    model: LiftedModel | SparseLiftedModel | SparseLTVModel
    if file_model is not None:
        model = file_model
    elif formulation == "sparse":
        assert loop is not None
        model = SparseLiftedModel(loop, p, x0=x0)
    else:
        assert loop is not None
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
                    rate_lower=-rate_limit if rate_limit > 0 else None,
                    rate_upper=rate_limit if rate_limit > 0 else None,
                    step_bound=settings.step_bound if settings.step_bound > 0 else None)
    if not settings.constrained:
        limits = None
    deletion = _deletion(settings, loop, params)
    solver = settings.solver  # a name from the QP registry (settings validates it); auto chooses by problem
    T = float(params["T"])
    learner: IterativeLearner | IdentifiedLearner | None = None
    law: LearningLaw | None = None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if isinstance(model, SparseLiftedModel):
            law = SparseQuadraticCostILC(model, s=_one(settings.s), Q=_one(settings.q_weight), deletion=deletion,
                                         limits=limits, dt=T, solver=solver)
        elif settings.model_source == "identified":
            assert isinstance(model, LiftedModel)
            base = None
            if settings.identification__prior == "nominal" and limits is not None:
                proj = project_feasible(model, limits, y_desired, dt=T, solver=solver)
                base = proj.r if proj.ok else None
            learner = identified.build_learner(
                settings, y_desired=y_desired, model=model, limits=limits, torque_limits=(u_min, u_max), dt=T,
                base=base, law_factory=lambda m, lim, dele: make_law(settings, m, lim, dele, T, warn=False))
        else:
            law = make_law(settings, model, limits, deletion, T)
        if not isinstance(learner, IdentifiedLearner):
            assert law is not None
            try:
                learner = IterativeLearner(law, y_desired, dt=T, initial_command=settings.initial_command)
            except LawInputError as exc:
                if settings.initial_command != "paper":
                    raise
                raise SettingsError("initial_command", f"paper: {exc}") from None
    notes += [str(w.message) for w in caught]
    h = hashlib.sha256()
    if isinstance(model, SparseLiftedModel):  # no dense P: the loop's matrices, x(0), p and y* determine the lifting
        assert loop is not None
        sysm = loop.system
        parts: tuple[np.ndarray, ...] = (sysm.A, sysm.B, sysm.C, sysm.D, x0, np.array([p, loop.ny, loop.nz]), y_desired)
    else:
        parts = (model.P, model.Pz, y_desired)
    for part in parts:
        h.update(np.ascontiguousarray(part).tobytes())
    # every setting that shapes the law's steps or its constraints (a saved reference may break a new
    # rate limit or step bound); not the solver or the supervisor's settings: the
    # steps are exact whichever backend computes them
    h.update(json.dumps([settings.law, settings.constrained, settings.s, settings.deletion, u_min, u_max,
                         settings.model_source, settings.q_weight, settings.form, settings.gain,
                         settings.step_bound, settings.rate_limit, settings.torque_base]).encode())
    return Design(settings, params, loop, model, traj, limits, learner, h.hexdigest()[:16], notes, formulation)


def build_arm_design(settings: IlcSettings, doc: dict[str, Any], where: Path | None,
                     search: tuple[Path, ...] = ()) -> Design:
    """The design of an n-link arm (model file with ``links`` >= 1): ``arm.ArmLearner`` with the
    quadratic-cost law (Eqs. 14-17, 28-29) on the arm's loop linearised along a reference, per-joint
    limits, weights and deletion. Raises ``SettingsError`` naming the parameter."""
    from sim_plant import ParameterError
    from sim_plant.arm import ArmParams

    from .arm import ArmLearner, ArmModel, desired_move, working_limits

    try:
        arm = ArmParams.from_dict(doc, ignore_unknown=True)
    except ParameterError as exc:
        raise SettingsError("model_file", f"{where}: {exc}") from None
    n, p, T = arm.links, arm.p, arm.T
    if settings.law != "quadratic_cost":
        raise SettingsError("law", f"an arm's model (links = {n}) learns with quadratic_cost only, "
                                   f"got {settings.law!r}")
    formulation = settings.formulation
    if formulation == "auto":
        formulation = "condensed" if p <= CONDENSED_MAX_P else "sparse"
    if settings.initial_command != "closest":
        raise SettingsError("initial_command", "an arm's first command is the closest feasible one (closest); "
                                               "paper solves Eq. (31) for the one-link model")
    if settings.model_source == "identified" and settings.identification__prior != "nominal":
        raise SettingsError("identification.prior", "an arm is identified around its model file's structure "
                                                    "(controllers, lags, limits): prior nominal only")
    if settings.trajectory__peak_torque > 0:
        raise SettingsError("trajectory.peak_torque", "scales a one-link trajectory; an arm's torque is not linear "
                                                      "in its motion (set the limits instead)")
    hi = np.array([v if not math.isnan(v) else arm.u_max[j]
                   for j, v in enumerate(per_joint(settings.u_max, n, "u_max"))])
    lo = np.array([v if not math.isnan(v) else arm.u_min[j]
                   for j, v in enumerate(per_joint(settings.u_min, n, "u_min"))])
    u0 = np.asarray(arm.u0, dtype=float)
    for j in range(n):
        if not lo[j] < hi[j]:
            raise SettingsError("u_min", f"entry {j} ({arm.joint_names[j]}): lower limit {lo[j]} is not below "
                                         f"the upper limit {hi[j]}")
        if not lo[j] <= u0[j] <= hi[j] or not lo[j] < 0.0 < hi[j]:
            raise SettingsError("u_max" if hi[j] <= max(u0[j], 0.0) else "u_min",
                                f"entry {j} ({arm.joint_names[j]}): the limits [{lo[j]:g}, {hi[j]:g}] N m must contain "
                                f"0 and the model's initial torque u0 = {u0[j]:g} N m")
    rate = np.array(per_joint(settings.rate_limit, n, "rate_limit"), dtype=float)
    s_j = np.array(per_joint(settings.s, n, "s"), dtype=float)
    q_j = np.array(per_joint(settings.q_weight, n, "q_weight"), dtype=float)
    dels = per_joint(settings.deletion, n, "deletion")
    model = ArmModel(arm, formulation=formulation)
    notes: list[str] = []

    kind = settings.trajectory__kind
    direction = np.asarray(settings.trajectory__direction or (1.0,) * n, dtype=float)
    if direction.shape != (n,):
        raise SettingsError("trajectory.direction", f"has {direction.size} entries for {n} joints")
    try:
        if kind == "optimal_move":
            traj = desired_move(arm, direction=direction, u_max=hi, u_min=lo, smoothing=settings.trajectory__smoothing)
        elif kind == "file":
            path = Path(settings.trajectory__file)
            if not path.is_absolute():
                path = next((d / path for d in (Path.cwd(), *search) if (d / path).is_file()), path)
            traj = from_arm_file(path, T, arm.joint_names, p)
        elif kind == "min_jerk":
            one = min_jerk(settings.trajectory__amplitude, T, p, q0=0.0)
            assert one.qd is not None  # min_jerk knows its velocity
            traj = DesiredTrajectory(T=T, q=np.asarray(arm.q0) + np.outer(one.q, direction),
                                     qd=np.outer(one.qd, direction), kind="min_jerk", info=dict(one.info))
        else:
            raise SettingsError("trajectory.kind", f"{kind} is the one-link problem; for an arm use optimal_move, "
                                                   "min_jerk or file")
    except TrajectoryConfigError as exc:
        key = "trajectory.file" if kind == "file" else "trajectory.kind"
        raise SettingsError(key, f"{exc} (the model has p = {p} samples per trial, joints {list(arm.joint_names)})") \
            from None
    except TrajectorySolveError as exc:
        raise SettingsError("trajectory.kind", f"optimal_move: {exc}") from None
    if traj.joints != n or traj.p != p:
        raise SettingsError("trajectory.kind", f"the desired trajectory has {traj.p} samples of {traj.joints} joints, "
                                               f"the model p = {p} of {n}")
    if np.max(np.abs(traj.q[0] - np.asarray(arm.q0))) > 1e-9 * max(1.0, float(np.max(np.abs(traj.q)))):
        notes.append(f"the desired trajectory starts at q(0) = {traj.q[0].tolist()}, the model at q0 = {list(arm.q0)}")
    y_desired = traj.y_desired()

    r_lin = model.reference_for(traj)
    if "auto" in dels:  # every_other for the joints whose own loop has a sampled zero outside the unit circle
        model.lifted(y_desired if r_lin is None else r_lin)
        assert model.system is not None
        unstable = unstable_zero_channels(model.system)
        dels = tuple("every_other" if d == "every_other" or (d == "auto" and unstable[j]) else "none"
                     for j, d in enumerate(dels))
    deletion = Deletion.per_channel([d == "every_other" for d in dels], p)  # y(2), y(4), ... per joint (Sec. II.D)
    limits = None
    if settings.constrained:
        limits = Limits(lower=lo, upper=hi,
                        rate_lower=np.where(rate > 0, -rate, -np.inf) if np.any(rate > 0) else None,
                        rate_upper=np.where(rate > 0, rate, np.inf) if np.any(rate > 0) else None,
                        step_bound=settings.step_bound if settings.step_bound > 0 else None)
    work = working_limits(limits) if limits is not None else None
    built = [0]

    def make_law(lifted: LiftedModel | SparseLTVModel) -> QuadraticCostILC | SparseMIMOQuadraticILC:
        built[0] += 1
        if isinstance(lifted, SparseLTVModel):  # the n*p stage-KKT law (its own backend unless one is named)
            return SparseMIMOQuadraticILC(lifted, s=s_j, q=q_j, deletion=deletion, limits=work, dt=T, z_initial=u0,
                                          solver=None if settings.solver == "auto" else settings.solver)
        return QuadraticCostILC(lifted, s=s_j, q=q_j, deletion=deletion, limits=work, dt=T, z_initial=u0,
                                solver=settings.solver, warn_sampled_zero=built[0] == 1)

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        learner: ArmLearner
        try:
            if settings.model_source == "identified":  # a probe, then the grey-box identified arm
                from .arm_identification import IdentifiedArmLearner

                learner = IdentifiedArmLearner(model, make_law, y_desired, limits=limits, linearise_at=r_lin,
                                               every_trial=settings.model_update == "every_trial", dt=T,
                                               z_initial=u0, probe_scale=settings.identification__probe_torque)
            else:
                learner = ArmLearner(model, make_law, y_desired, limits=limits, linearise_at=r_lin,
                                     every_trial=settings.model_update == "every_trial", dt=T, z_initial=u0)
        except LawInputError as exc:
            raise SettingsError("trajectory.kind", f"the arm's first command: {exc}") from None
    notes += [str(w.message) for w in caught]
    lifted = learner.model
    assert isinstance(lifted, (LiftedModel, SparseLTVModel))
    if model.system is not None:  # Sec. II.D per joint: a joint whose own loop has a zero outside the unit circle
        unstable = unstable_zero_channels(model.system)
        bare = [arm.joint_names[j] for j in range(n) if unstable[j] and dels[j] == "none"]
        if bare:
            notes.append(f"the loops of {', '.join(bare)} have a sampled zero outside the unit circle and no error "
                         "deletion: zero error at every sample needs a growing, alternating command (Sec. II.D); "
                         "set deletion every_other for them")
    if lifted.y_offset != 1:
        raise SettingsError("model_file", f"the arm's loop has relative degree {lifted.y_offset}; the trial record "
                                          "carries y(1..p)")
    h = hashlib.sha256()
    for part in (np.asarray(y_desired), s_j, q_j, deletion.row_mask, lo, hi):
        h.update(np.ascontiguousarray(part).tobytes())
    h.update(json.dumps([arm.to_dict(), settings.law, settings.constrained, settings.model_update,
                         settings.step_bound, list(rate)]).encode())
    params = {"T": T, "p": p, "q0": float(np.max(np.abs(arm.q0))), "u_min": float(lo.min()), "u_max": float(hi.max())}
    return Design(settings, params, None, lifted, traj, limits, learner, h.hexdigest()[:16], notes, formulation,
                  joints=n, joint_names=tuple(arm.joint_names), u_lower=lo, u_upper=hi, arm=model)


def _deletion(settings: IlcSettings, loop: ClosedLoop | None, params: dict[str, Any]) -> str:
    """every_other or none; ``auto``: every_other when the model has a sampled zero outside the unit circle
    (the nominal loop's, or those recorded in an identified model file; every_other when unknown).
    With model_source identified, ``auto`` is decided again from the identified model (IdentifiedLearner)."""
    kind = str(_one(settings.deletion))
    if kind != "auto":
        return kind
    if loop is not None:
        return "every_other" if has_unstable_sampled_zero(loop) else "none"
    zeros = identified.zeros_of(params)
    return "none" if zeros is not None and not np.any(np.abs(zeros) > 1.0 + 1e-3) else "every_other"


def make_law(settings: IlcSettings, model: LiftedModel, limits: Limits | None, deletion: str | Deletion,
             dt: float, *, warn: bool = True) -> LearningLaw:
    """The condensed law of ``settings.law`` on ``model`` (``warn``: the sampled-zero warning of the law)."""
    solver = settings.solver
    if settings.law == "quadratic_cost":
        kept = deletion.n_kept if isinstance(deletion, Deletion) else _kept(model.p * model.ny, deletion)
        q_weight = float(_one(settings.q_weight))
        Q = None if q_weight == 1.0 else q_weight * np.eye(kept)
        return QuadraticCostILC(model, s=float(_one(settings.s)), Q=Q, solver=solver, warn_sampled_zero=warn,
                                deletion=deletion,
                                limits=limits, dt=dt)
    cls = ContractionMappingILC if settings.law == "contraction" else PartialIsometryILC
    phi = settings.gain
    if phi == 0.0:
        if isinstance(deletion, Deletion):
            P_D = deletion.rows(model.P)
        else:
            P_D = model.P[1::2] if deletion == "every_other" else model.P
        smax = float(np.linalg.norm(P_D, 2))
        phi = 1.0 / smax**2 if settings.law == "contraction" else 1.0 / smax
    return cls(model, phi=phi, form=settings.form, solver=solver, deletion=deletion, limits=limits, dt=dt)


def _kept(n: int, deletion: str) -> int:
    return n // 2 if deletion == "every_other" else n


def _one(value: Any) -> Any:
    """The one value of a per-joint setting of the one-link model (``build_design`` checked it has one)."""
    return per_joint(value, 1, "")[0]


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
    q_scale = max(1.0, float(np.max(np.abs(design.learner.y_desired))),
                  float(np.max(np.abs(np.asarray(design.model_params.get("q0", 0.0), dtype=float)))))
    return Plausibility(position=s.plausible_position or 10.0 * q_scale,
                        torque=s.plausible_torque or 10.0 * max(abs(lo), abs(hi)))


# ------------------------------------------------------------------------------ supervision


def build_supervisor(design: Design, settings: IlcSettings | None = None) -> Supervisor:
    """The supervisor of this design (``supervisor.Supervisor``): the node's parameters, the
    round-off part of the noise allowance from y*, and what the likely cause of a stall needs
    (p, the torque limits when constrained, the kept samples)."""
    return Supervisor.from_settings(settings or design.settings, design.learner.y_desired, p=design.p,
                                    limits=(design.u_lower, design.u_upper) if design.limits is not None else None,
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
