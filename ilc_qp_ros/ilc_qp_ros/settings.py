"""Every parameter of ``ilc_node``, with description, unit and range (ROS-free).

:class:`IlcSettings` is one frozen dataclass; each field's metadata (description,
range or choices, whether it may change at run time) becomes a ROS parameter
descriptor in the node, and :meth:`IlcSettings.validate` checks the same things,
raising :class:`SettingsError` that names the parameter. Nested YAML keys use dots,
as ROS does: ``trajectory.kind`` is ``trajectory: {kind: ...}`` in a params file.

The model of the feedback system is read from ``model_file``: a parameter file in
the plant's own format (``sim_plant/config/default.yaml``: flat keys ``I``, ``b``,
``tau``, ``Kp``, ``Kv``, ``T``, ``p``, ``u_max``, ``u_min``, ``controller``...),
loaded separately from the plant so that the model may differ from it, as it does on
hardware. A file with ``links`` >= 1 (``sim_plant/config/two_link.yaml``) is an n-link arm:
the ILC then learns all n joints at once (``ilc_qp_ros.arm``), and the per-joint parameters
here (``u_max``, ``u_min``, ``rate_limit``, ``s``, ``q_weight``, ``deletion``) take one value
for every joint or a list of one per joint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import yaml

from ilc_qp_ros_msgs_py.fields import FieldSpec, check_value, flatten, param, ros_name, specs_of, unwrap_params_file

from .core.laws import FORMS, INITIAL_COMMANDS
from .core.qp import DEFAULT_SOLVER, solver_names
from .supervisor import DEFAULT_RTOL, DEFAULT_STALL_TRIALS

LAWS = ("quadratic_cost", "contraction", "isometry")
DELETIONS = ("every_other", "none", "auto")
MODEL_SOURCES = ("nominal", "identified")
PRIORS = ("nominal", "none")
#: An arm's model (``ilc_qp_ros.arm``): linearised once along the desired trajectory, or along
#: each trial's reference.
MODEL_UPDATES = ("every_trial", "once")
#: QP backends by name, from the one registry (``core.qp.registry``); ``auto`` first.
SOLVERS = solver_names()
FORMULATIONS = ("auto", "condensed", "sparse")
#: formulation auto: condensed up to this many samples per trial, sparse above.
CONDENSED_MAX_P = 2000
TRAJECTORY_KINDS = ("optimal_rotation", "optimal_move", "min_jerk", "file")
TORQUE_BASES = ("model", "measured")
_BIG = 1e12
#: Default weight s of R = sI (README, "Choices made, and why"; tests/core/test_defaults.py).
DEFAULT_S = 1e-6


class SettingsError(ValueError):
    """An ILC parameter is missing, of the wrong type, out of range or inconsistent."""

    def __init__(self, name: str, message: str) -> None:
        super().__init__(f"parameter '{name}': {message}")
        self.name = name


def _f(default: float, desc: str, lo: float = -_BIG, hi: float = _BIG, runtime: bool = False) -> Any:
    return param(default, desc, low=lo, high=hi, read_only=not runtime)


def _i(default: int, desc: str, lo: int = 0, hi: int = 2**31 - 1, runtime: bool = False) -> Any:
    return param(default, desc, low=lo, high=hi, read_only=not runtime)


def _s(default: str, desc: str, choices: tuple[str, ...] = (), runtime: bool = False) -> Any:
    return param(default, desc, choices=choices, read_only=not runtime)


def _b(default: bool, desc: str, runtime: bool = False) -> Any:
    return param(default, desc, read_only=not runtime)


@dataclass(frozen=True)
class IlcSettings:
    """The ILC node's parameters (ROS names: the field names with ``__`` as ``.``)."""

    model_file: str = _s("", "plant-format YAML with the ILC's model of the loop; '' = the reference scenario")
    law: str = _s("quadratic_cost", "learning law: quadratic_cost (Eqs. 11, 28-29), contraction (Eq. 43), isometry (Eq. 44)", LAWS)
    constrained: bool = _b(True, "respect the actuator limits (QP); false reproduces the paper's unconstrained baseline and may overdrive the actuator")
    s: float | tuple[float, ...] = _f(
        DEFAULT_S, "quadratic-cost weight on the step, R = s I (Eq. 14), rad^2 per rad^2; the default is about "
        "sigma_min(P_D)^2 of the reference scenario (1.14e-6): its slowest direction then learns by a factor 0.47 a "
        "trial; smaller s learns faster but makes H = sI + P_D'P_D worse conditioned (README, Choices); a list: one "
        "per joint (R diagonal, joint j's reference steps weighted s_j)", 0.0, 1e6)
    q_weight: float | tuple[float, ...] = _f(1.0, "weight on the kept errors, Q = q_weight I (Eq. 10); a list: one "
                                                  "per joint", 1e-12, 1e12)
    deletion: str | tuple[str, ...] = _s("every_other", "error deletion (Sec. II.D): every_other keeps y(2), y(4), ..., y(p); none keeps all; auto = every_other when the model (nominal, or identified with model_source identified) has a sampled zero outside the unit circle, else none; a list: one per joint (every_other where a joint's loop has a sampled zero outside the unit circle)", DELETIONS)
    form: str = _s(FORMS[0], "contraction/isometry with limits: one_qp (the unconstrained step projected onto the limits in one QP), sequential (Sec. VI: p one-variable QPs in time order, each keeping every later sample no worse than now: safe, slow while the torque rides a limit) or sequential_checked (the one-variable QPs keeping only the current sample's limit, a step kept only when the model predicts every limit held and no growth of the kept error, else the sequential step)", FORMS)
    gain: float = _f(0.0, "learning gain phi of contraction/isometry (Eqs. 43-44); 0 = automatic: 1/sigma_max(P_D)^2 for contraction, 1/sigma_max(P_D) for isometry (half of each law's contraction bound)", 0.0, 1e6)
    u_max: float | tuple[float, ...] = _f(math.nan, "upper actuator limit, N m; NaN = u_max of the model file; "
                                                    "a list: one per joint (NaN entries from the model file)")
    u_min: float | tuple[float, ...] = _f(math.nan, "lower actuator limit, N m; NaN = u_min of the model file; "
                                                    "a list: one per joint")
    initial_command: str = _s(INITIAL_COMMANDS[0], "how an infeasible first command (the desired trajectory) is made feasible (Fig. 3): closest = the reference nearest to it in the 2-norm whose predicted torque meets the limits (one QP); paper = its predicted torque clipped to the limits and the command producing that torque (Eq. 31 solved for the command, Sec. VII; no rate limits)", INITIAL_COMMANDS)
    step_bound: float = _f(0.0, "bound on |change of the reference| per trial, rad; 0 = none ('for technical reasons', Sec. VII)", 0.0, 1e6)
    rate_limit: float | tuple[float, ...] = _f(0.0, "limit on |rate of change of the actuator torque|, N m/s; "
                                                     "0 = none; a list: one per joint", 0.0, 1e9)
    model_update: str = _s(MODEL_UPDATES[0], "an arm's model (model_file with links >= 1; ilc_qp_ros.arm): "
                           "every_trial = linearised along each trial's reference (the coupled dynamics are "
                           "nonlinear), once = along the desired trajectory only; either way every published "
                           "reference has the model's nonlinear torque prediction within the limits", MODEL_UPDATES)
    max_trials: int = _i(0, "stop learning after this many trials; 0 = never", 0, runtime=True)
    error_tolerance: float = _f(0.0, "stop learning when the RMS error at the kept samples falls below this, rad; 0 = never", 0.0, 1e3, runtime=True)
    solver: str = _s(DEFAULT_SOLVER, f"QP solver backend, one of {', '.join(SOLVERS)}; auto chooses by problem (condensed: daqp, sparse: pdas, each with a fallback); daqp is condensed-only", SOLVERS)
    formulation: str = _s("auto", "QP formulation: condensed (dense p x p lifted matrices, Eqs. 16-17, fastest for short trials), sparse (banded rows in the filtered reference, or the trajectory's states, as variables: O(p) memory, for long trials; quadratic_cost only), auto = condensed for p <= 2000, sparse above", FORMULATIONS)
    start_delay: float = _f(1.0, "seconds between start-up and the first reference (at least; see wait_for_observers); 0 = at once", 0.0, 60.0)
    wait_for_observers: int = _i(0, "before the first reference, wait until this many subscribers are matched on /diagnostics (a recorder, a monitor), so that they see every trial; 0 = do not wait", 0, 1000)
    record_timeout: float = _f(-1.0, "seconds to wait for a trial's record (while a plant is matched) before skipping the trial and republishing the reference under the next index; -1 = automatic, 3 trial durations (3 p T) + 7 s (the plant's longest wait for its joint-state subscribers, 5 s, and 2 s); 0 = wait forever", -1.0, 1e6, runtime=True)
    divergence_trials: int = _i(3, "stop learning when the kept RMS error grew by more than the noise allowance (allowance_rtol, allowance_atol) this many trials in a row (keeps the best reference); 0 = never", 0, 1000, runtime=True)
    stall_trials: int = _i(DEFAULT_STALL_TRIALS, "report a stall (WARN on /diagnostics, one log line, with the likely cause) when the kept RMS error has not improved by more than the noise allowance in this many trials; learning goes on; 0 = never", 0, 100000, runtime=True)
    allowance_rtol: float = _f(DEFAULT_RTOL, "noise allowance on the kept RMS error e, relative part: changes below allowance_rtol * e + allowance_atol are noise, neither growth (divergence) nor improvement (stall); raise it to the trial-to-trial scatter of the error when the position is measured with noise", 0.0, 100.0, runtime=True)
    allowance_atol: float = _f(0.0, "noise allowance, absolute part, rad; 0 = automatic: 100 eps max|y*| (round-off never counts)", 0.0, 1e3, runtime=True)
    state_file: str = _s("", "file to persist the learning state to after each trial and resume from at start; '' = off")
    torque_base: str = _s("model", "what the limits are imposed on: model = the model's prediction of the next trial, Pz r + z_free, stays within the limits whatever the plant does; measured = the last trial's measured demanded torque plus the model's increment (Eq. 29 with measured u_j: compensates a repeating disturbance, but under model mismatch or saturation the model-predicted torque of a published reference can leave the limits)", TORQUE_BASES)
    plausible_position: float = _f(0.0, "trial records with any |position| above this are refused as implausible, rad; 0 = 10 max(1 rad, max|y*|)", 0.0, 1e9, runtime=True)
    plausible_torque: float = _f(0.0, "trial records with any |applied torque| above this, or |demanded torque| above 100 times this, are refused as implausible, N m; 0 = 10 times the larger limit magnitude", 0.0, 1e12, runtime=True)
    # ---- learning without an exact model (core.identified_learner; issue: identify the loop from its own trials)
    model_source: str = _s("nominal", "where the lifted model comes from: nominal = model_file's physical parameters (the model is trusted as it is); identified = estimated from this loop's own trials (probing trials first, refined after every learning trial), the limits bound with a back-off derived from the model's measured prediction error", MODEL_SOURCES)
    identification__prior: str = _s("nominal", "identified: nominal = model_file's loop is the prior mean and designs the first probe; none = no model beyond T, p and the limits", PRIORS)
    identification__probe_trials: int = _i(3, "identified: probing trials fitted before learning (2 at least; 3 separate the maps, the column-0 part and the free responses)", 2, 20)
    identification__max_probe_trials: int = _i(6, "identified: probing trials at most, repeats of bad probes included", 2, 50)
    identification__probe_torque: float = _f(0.3, "identified: the probes' predicted peak torque change, as a fraction of the torque margin (reset torque to the nearer limit); probes 1..n take 1/n, 2/n, ..., 1 of it", 1e-3, 0.95)
    identification__probe_start: float = _f(0.02, "identified, prior none: the first probe's scale relative to the desired trajectory (a stated assumption about the plant's gain; later probes scale from the measured response)", 1e-6, 1.0)
    identification__probe_excitation: float = _f(0.05, "identified: the random part of the probe shapes, relative to max|first command|", 1e-4, 10.0)
    identification__seed: int = _i(0, "identified: seed of the probe shapes", 0)
    identification__map_drift: float = _f(1e-2, "identified, forgetting rule: between trials the Markov parameters random-walk by sqrt(map_drift) of their prior spread for a predicted torque change as large as the margin (scaled by the actual change)", 0.0, 1e3)
    identification__free_drift: float = _f(0.5, "identified, forgetting rule: between trials the free responses random-walk by free_drift times the change the model predicted for the trial", 0.0, 1e3)
    identification__markov_length: int = _i(0, "identified: Markov parameters estimated per channel pair (the impulse response is taken as zero after them); 0 = p", 0, 100000)
    identification__backoff_gain: float = _f(2.0, "identified: kappa; the limits bind the model's torque plus kappa times the error it made on the last trial (its misfit, and its relative error on the predicted change at every sample)", 0.0, 100.0)
    identification__backoff_max: float = _f(0.5, "identified: the largest back-off, as a fraction of half the limit range", 0.0, 0.99)
    identification__change_factor: float = _f(10.0, "identified: a trusted model's prediction error beyond this many times its budget means the plant may have changed (the trial is held back; confirmed by a repeat, identification starts again)", 1.01, 1e6)
    trajectory__kind: str = _s("optimal_rotation", "desired trajectory: optimal_rotation (Sec. VII), optimal_move "
                               "(an arm's joints as far as the limits allow along trajectory.direction, from rest "
                               "to rest: core.trajectory.optimal_move), min_jerk, or file", TRAJECTORY_KINDS)
    trajectory__smoothing: float = _f(1.3e-4, "optimal_rotation: penalty on torque changes, rad/(N m)^2 (this project's; the paper's problem has none): the default makes the torque ramp from 0 to the limit over 12 samples instead of jumping to it (bang-bang, at 0)", 0.0, 1.0)
    trajectory__peak_torque: float = _f(0.0, "scale the trajectory so its torque peaks here, N m (140 = the infeasible case); 0 = as designed", 0.0, 1e6)
    trajectory__amplitude: float = _f(2.35, "min_jerk: rotation, rad", -1e3, 1e3)
    trajectory__file: str = _s("", "file: CSV or .npy of q(0..p), rad; for an arm a CSV with columns q[<joint>] "
                                   "(and u[<joint>], N m), as core.trajectory.write_arm_file writes it")
    trajectory__direction: tuple[float, ...] = param(
        (), "optimal_move and an arm's min_jerk: the direction of the move in joint space, one entry per joint "
        "(scaled to max |d_j| = 1 for optimal_move; min_jerk moves joint j by amplitude d_j); () = 1 for every "
        "joint", "rad")

    def __post_init__(self) -> None:
        # A YAML or ROS integer for a float parameter means that number.
        for spec in self.specs().values():
            value = getattr(self, spec.field)
            if spec.type is float and isinstance(value, int) and not isinstance(value, bool):
                object.__setattr__(self, spec.field, float(value))
            if (spec.per_joint or spec.type is tuple) and isinstance(value, (list, tuple)):
                value = tuple(float(v) if spec.type is float and isinstance(v, int) and not isinstance(v, bool)
                              else v for v in value)
                object.__setattr__(self, spec.field, value[0] if spec.per_joint and len(value) == 1 else value)

    @staticmethod
    def ros_name(field_name: str) -> str:
        return ros_name(field_name)

    @classmethod
    def specs(cls) -> dict[str, FieldSpec]:
        """Every parameter's spec, keyed by ROS name (``trajectory.kind``), in declaration order."""
        return specs_of(cls)

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> "IlcSettings":
        """Build from ROS-style names (``trajectory.kind``) or nested dicts; unknown keys are errors."""
        specs = cls.specs()
        kwargs = {}
        for key, v in flatten(values).items():
            if key not in specs:
                raise SettingsError(key, f"unknown parameter; known: {', '.join(sorted(specs))}")
            kwargs[specs[key].field] = v
        out = cls(**kwargs)
        out.validate()
        return out

    def replace(self, **changes: Any) -> "IlcSettings":
        """A validated copy with some parameters (ROS names) changed."""
        specs = self.specs()
        values = {s.field: getattr(self, s.field) for s in specs.values()}
        for key, v in changes.items():
            if key not in specs:
                raise SettingsError(key, "unknown parameter")
            values[specs[key].field] = v
        out = IlcSettings(**values)
        out.validate()
        return out

    def validate(self) -> None:
        """Check types, ranges, choices and cross-parameter conditions."""
        for spec in self.specs().values():
            check_value(spec, getattr(self, spec.field), SettingsError)
        hi, lo = entries(self.u_max), entries(self.u_min)
        if len(hi) > 1 and len(lo) > 1 and len(hi) != len(lo):
            raise SettingsError("u_min", f"has {len(lo)} entries, u_max {len(hi)}: give one per joint for both")
        for j in range(max(len(hi), len(lo))):
            h, l_ = hi[min(j, len(hi) - 1)], lo[min(j, len(lo) - 1)]
            if not math.isnan(h) and not math.isnan(l_) and not l_ < h:
                raise SettingsError("u_min", f"must be below u_max ({h}), got {l_}"
                                             + (f" (entry {j})" if len(hi) > 1 or len(lo) > 1 else ""))
        if self.trajectory__kind == "file" and not self.trajectory__file:
            raise SettingsError("trajectory.file", "is required when trajectory.kind is 'file'")
        if self.formulation == "sparse" and self.law != "quadratic_cost":
            raise SettingsError("formulation", f"sparse supports law quadratic_cost only, got law {self.law!r} "
                                               "(contraction/isometry need the condensed formulation)")
        if self.formulation == "sparse" and self.solver == "daqp":
            raise SettingsError("formulation", "sparse needs a sparse solver (pdas, clarabel, osqp or auto), "
                                               "got solver 'daqp' (dense)")
        if self.law == "quadratic_cost" and 0.0 in entries(self.s) and "none" in entries(self.deletion):
            raise SettingsError("s", "must be > 0 without deletion: P is singular to machine precision (Sec. II.D)")
        if self.model_source == "identified":
            if self.formulation == "sparse":
                raise SettingsError("formulation", "model_source identified needs the condensed formulation (the "
                                                   "identified maps are dense lifted matrices)")
            if self.state_file:
                raise SettingsError("state_file", "is not supported with model_source identified (the identified "
                                                  "model is not saved): save one with ilc_identify and use it as "
                                                  "model_file")
            if self.torque_base != "model":
                raise SettingsError("torque_base", "must be model with model_source identified: the identified model "
                                                   "is anchored at every measured trial already")
            if self.initial_command != INITIAL_COMMANDS[0]:
                raise SettingsError("initial_command", f"must be {INITIAL_COMMANDS[0]} with model_source identified: "
                                                       "its first command is the desired reference projected onto "
                                                       "the identified model's backed-off limits")
            if self.identification__max_probe_trials < self.identification__probe_trials:
                raise SettingsError("identification.max_probe_trials",
                                    f"must be at least identification.probe_trials "
                                    f"({self.identification__probe_trials})")


def entries(value: Any) -> tuple:
    """A per-joint parameter's entries: a single value as a one-entry tuple, a list as it is."""
    return tuple(value) if isinstance(value, (list, tuple)) else (value,)


def per_joint(value: Any, n: int, name: str) -> tuple:
    """A per-joint parameter for n joints: a single value (or a one-entry list) for all, else n entries.

    Raises SettingsError naming the parameter when a list has another length."""
    vals = entries(value)
    if len(vals) == 1:
        return vals * n
    if len(vals) != n:
        raise SettingsError(name, f"has {len(vals)} entries for {n} joint(s): give one value, or one per joint")
    return vals


#: Keys of a plant-format YAML that the ILC's model uses.
MODEL_KEYS = ("I", "b", "tau", "Kp", "Kv", "Kd", "Ki", "T", "p", "u_max", "u_min", "controller", "q0", "qd0", "u0",
              "identified_model")


def read_model_file(path: str | Path | None, search: tuple[Path, ...] = ()) -> tuple[dict[str, Any], Path | None]:
    """The parameters of a plant-format file (one node's ``ros__parameters`` or a flat mapping) and
    where it was found. Relative paths are tried against the working directory, then each folder in
    ``search``. ``None`` or ``""`` gives ``({}, None)`` (the reference scenario)."""
    if not path:
        return {}, None
    p = Path(path)
    candidates = [p] if p.is_absolute() else [Path.cwd() / p] + [d / p for d in search]
    for c in candidates:
        if c.is_file():
            break
    else:
        raise SettingsError("model_file", f"no such file: {path} (looked in {', '.join(map(str, candidates))})")
    try:
        doc = yaml.safe_load(c.read_text())
    except yaml.YAMLError as exc:
        raise SettingsError("model_file", f"{c} is not valid YAML: {exc}") from None
    if not isinstance(doc, Mapping):
        raise SettingsError("model_file", f"{c} must hold a mapping")
    return unwrap_params_file(doc, SettingsError), c


def load_model_params(path: str | Path | None, search: tuple[Path, ...] = ()) -> dict[str, Any]:
    """The one-link model's keys (``MODEL_KEYS``) of a plant-format parameter file (``read_model_file``);
    ``None`` or ``""`` gives ``{}`` (the reference scenario). An identified model file (``ilc_identify``,
    ``identified.py``) passes its block ``identified_model`` through with T, p and the limits."""
    doc, where = read_model_file(path, search)
    if where is None:
        return {}
    params = {k: v for k, v in doc.items() if k in MODEL_KEYS}
    if "p" not in params and "T" not in params and "I" not in params:
        raise SettingsError("model_file", f"{where} has none of the plant keys {', '.join(MODEL_KEYS)}")
    return params
