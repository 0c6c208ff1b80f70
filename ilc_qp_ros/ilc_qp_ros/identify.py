"""``ilc_identify BAG --output MODEL``: identify the lifted maps of a loop from a recorded bag.

Reads the trials of a bag written by ``trial_recorder`` (``report.read_bag``: every
trial's reference and record), estimates the maps the QP needs -- reference -> output P,
reference -> applied torque Pz, and their free responses -- with the estimator of the
identified mode (``core.identification.LiftedIdentifier``: regularised least squares on
the Markov parameters, hyperparameters by marginal likelihood), and writes an identified
model file (``identified.save_model``), which ``ilc_node`` takes as its ``model_file``
(``model_source: nominal`` trusts it as it is; ``identified`` starts from it).

Only the measured signals are used: the reference the ILC published, the position, and the
applied torque (the effort; a record's demanded torque is not needed). Rows from a trial's
first clamped sample on are left out (the record's saturation flags, or, without them, an
applied torque at a limit). A trial with fewer than half its rows usable, or without its
reference in the bag, is skipped and said so. The hyperparameters are fitted on the first
``--ml-trials`` usable trials (the marginal likelihood's cost grows with the cube of the
rows), and every usable trial then enters the posterior.

An arm's bag (``--prior`` an arm's model file, ``links`` >= 1, e.g. ``two_link.yaml``): the
FIR maps do not describe its loop; its rigid-body base parameters are fitted instead
(``arm_identification.identify_arm``: the controllers and lags are the prior's), from the first
``ARM_TRIALS`` usable trials, and the output is the prior's parameter file with the identified
physical parameters, a ``model_file`` for the arm's ILC.

Exit status: 0 written, 1 the bag is unusable or the fit fails, 2 bad arguments.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from .bag import BagError
from .core.identification import IdentificationError, LiftedIdentifier, clamped_rows
from .core.lifting import LiftedModel
from .identified import save_model
from .report import parse_bag_arguments, read_bag_arguments

__all__ = ["ARM_TRIALS", "identify_arm_bag", "identify_bag", "main"]

#: An arm's bag: the base parameters are fitted on its first this many usable trials (each one
#: simulated again per output-error evaluation).
ARM_TRIALS = 2


def identify_bag(bag: str | Path, output: str | Path, *, torque_limits: tuple[float, float] | None = None,
                 sample_time: float | None = None, markov_length: int | None = None, ml_trials: int = 4,
                 prior_file: str | None = None, trials: list[int] | None = None,
                 log=print) -> dict:
    """Identify from ``bag`` and write ``output``; returns the mapping written. Raises IdentificationError/BagError."""
    contents = read_bag_arguments(argparse.Namespace(bag=bag, torque_limits=torque_limits, sample_time=sample_time))
    limits = contents.torque_limits
    if limits is None:
        raise IdentificationError("the bag has no torque limits (diagnostics) and none were given (--torque-limits)")
    T = sample_time or _sample_time(contents)
    if T is None:
        raise IdentificationError("the sample time is unknown (no joint states or diagnostics): give --sample-time")
    usable = [t for t in contents.trials if t.reference is not None and (trials is None or t.index in trials)]
    if not usable:
        raise IdentificationError("no trial in the bag has its reference recorded")
    S, ny = usable[0].position.shape
    p = S - 1
    first_reference = usable[0].reference
    assert first_reference is not None
    m = first_reference.shape[1]
    nz = usable[0].applied.shape[1]
    prior = None
    arm = _arm_prior(prior_file) if prior_file else None
    if arm is not None:
        return identify_arm_bag(contents, arm, output, limits=limits, trials=trials, log=log)
    if prior_file:
        from .design import build_design
        from .settings import IlcSettings

        prior_model = build_design(IlcSettings(model_file=str(prior_file), formulation="condensed")).model
        if not isinstance(prior_model, LiftedModel):
            raise IdentificationError(f"the prior {prior_file} gives no dense lifted model")
        prior = prior_model
    # the constrained signals are the joints' applied torques (efforts), named as the models name them
    names = tuple(f"u[{n}]" for n in contents.joint_names) if len(contents.joint_names) == nz else None
    ident = LiftedIdentifier(p, m, ny, nz, prior=prior, markov_length=markov_length, dt=T, z_names=names,
                             reset=np.concatenate([usable[0].position[0], usable[0].applied[0]]))
    offset = ident.z_offsets[0] if nz else 1
    used, data = [], []
    for t in usable:
        assert t.reference is not None  # usable trials have theirs
        if t.reference.shape != (p, m) or t.position.shape != (S, ny):
            log(f"ilc_identify: trial {t.index}: shapes {t.reference.shape}, {t.position.shape} differ; skipped")
            continue
        sat = None if t.saturated is None else t.saturated
        clamped = clamped_rows(p, offset, sat, t.applied, limits)
        z = t.applied[offset:offset + p].reshape(-1)
        try:
            td = ident.check(t.reference.reshape(-1), t.position[1:].reshape(-1), z, clamped)
        except IdentificationError as exc:
            log(f"ilc_identify: trial {t.index}: {exc}; skipped")
            continue
        if td.n_valid < p // 2:
            log(f"ilc_identify: trial {t.index}: clamped from sample {int(np.argmin(td.valid)) + 1}, fewer than half "
                f"its rows usable; skipped")
            continue
        used.append(t.index)
        data.append(td)
    if len(data) < 2:
        raise IdentificationError(f"{len(data)} usable trial(s): the maps need at least 2 trials with different "
                                  f"references")
    for td in data[:max(2, ml_trials)]:
        ident.add(td)
    hypers = ident.fit()
    for td in data[max(2, ml_trials):]:
        ident.measure(td)
    try:
        real = ident.realization()
    except IdentificationError:
        real = None
    doc = save_model(output, ident, torque_limits=limits, dt=T, realization=real, source=str(contents.path),
                     trials=used)
    model = ident.model()
    res = [float(np.max(np.abs(model.predict(td.r)[1] - td.z)[np.repeat(td.valid, nz)])) for td in data]
    zeros = [] if real is None else [complex(z) for z in real.zeros if abs(z) > 1.001]
    log(f"ilc_identify: {len(used)} trials ({', '.join(map(str, used))}) of {contents.path}; p = {p}, T = {T:g} s, "
        f"limits [{limits[0]:g}, {limits[1]:g}]")
    log(f"ilc_identify: noise sd {', '.join(f'{h.sigma:.3g}' for h in hypers)} (y..., z...); largest torque misfit "
        f"{max(res):.3g} N m; realisation order {real.order if real else '-'}; sampled zeros outside the unit "
        f"circle {[complex(round(z.real, 3), round(z.imag, 3)) for z in zeros] or 'none'}")
    log(f"ilc_identify: wrote {output}")
    return doc


def _arm_prior(prior_file: str):
    """The ``ArmParams`` of a prior model file that describes an arm (``links`` >= 1), else None."""
    from sim_plant.arm import ArmParams

    from .settings import read_model_file

    doc, _ = read_model_file(str(prior_file), ())
    links = doc.get("links", 0)
    if isinstance(links, bool) or not isinstance(links, int) or links < 1:
        return None
    return ArmParams.from_dict(doc, ignore_unknown=True)


def identify_arm_bag(contents, arm, output: str | Path, *, limits: tuple[float, float],
                     trials: list[int] | None = None, log=print) -> dict:
    """An arm's bag (the prior is an arm's model file): the grey-box base parameters
    (``arm_identification.identify_arm``) from the trials' references, positions and applied torques,
    written as the prior's parameter file with the identified physical parameters (a ``model_file``
    for the arm's ILC: nominal trusts it, identified starts from it)."""
    import yaml

    from .arm_identification import ArmIdentificationError, ArmRecord, identify_arm

    records, used = [], []
    for t in contents.trials:
        if t.reference is None or (trials is not None and t.index not in trials):
            continue
        try:
            records.append(ArmRecord.checked(arm, t.reference, t.position, t.applied))
            used.append(t.index)
        except ArmIdentificationError as exc:
            log(f"ilc_identify: trial {t.index}: {exc}; skipped")
    if not records:
        raise IdentificationError("no trial of the bag fits the arm's model file (references, joints, samples)")
    try:
        ident = identify_arm(arm, records[:ARM_TRIALS])
    except ArmIdentificationError as exc:
        raise IdentificationError(str(exc)) from None
    fields = ("mass", "length", "com", "inertia", "b")
    values = {k: [float(v) for v in getattr(ident.params, k)] for k in fields}
    doc = {"/**/sim_plant": {"ros__parameters": {**{k: v for k, v in arm.to_dict().items()
                                                      if not isinstance(v, tuple)},
                                                   **{k: list(v) for k, v in arm.to_dict().items()
                                                      if isinstance(v, tuple)}, **values}}}
    base = ", ".join(f"{n} {v:.10g}" for n, v in zip(ident.names, ident.beta, strict=True))
    Path(output).write_text(f"# arm identified by ilc_identify from {contents.path}, trials {used[:ARM_TRIALS]}:\n"
                            f"# base parameters {base}\n# (only these combinations of the physical parameters "
                            f"below are identifiable; the rest is the prior's)\n"
                            + yaml.safe_dump(doc, sort_keys=False, width=120))
    log(f"ilc_identify: arm of {arm.links} links from {min(len(records), ARM_TRIALS)} trial(s) "
        f"({', '.join(map(str, used[:ARM_TRIALS]))}) of {contents.path}; limits [{limits[0]:g}, {limits[1]:g}]")
    log(f"ilc_identify: base parameters {base}; torque misfit {float(np.max(ident.torque_rms)):.3g} N m rms")
    log(f"ilc_identify: wrote {output}")
    return doc


def _sample_time(contents) -> float | None:
    if contents.sample_time_s:
        return float(contents.sample_time_s)
    for t in contents.trials:
        extra = getattr(t.diagnostics, "extra", None) or {}
        try:
            if "sample_time" in extra:
                v = float(extra["sample_time"])
                if math.isfinite(v) and v > 0:
                    return v
        except ValueError:
            pass
    return None


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ilc_identify``; returns the process exit status."""
    parser = argparse.ArgumentParser(prog="ilc_identify", description=__doc__.split("\n\n")[0].strip("`"))
    parser.add_argument("bag", help="bag folder or .mcap file written by trial_recorder")
    parser.add_argument("--output", "-o", required=True, help="the identified model file to write (YAML)")
    parser.add_argument("--torque-limits", nargs=2, type=float, metavar=("LOWER", "UPPER"),
                        help="actuator limits, N m (default: from the bag's diagnostics)")
    parser.add_argument("--sample-time", type=float, metavar="T", help="sample time, s (default: from the bag)")
    parser.add_argument("--markov-length", type=int, default=0, help="Markov parameters per channel pair (0 = p)")
    parser.add_argument("--ml-trials", type=int, default=4, help="trials the hyperparameters are fitted on (>= 2)")
    parser.add_argument("--prior", metavar="MODEL_FILE", help="a model file whose loop is the prior mean; an arm's "
                                                              "model file (links >= 1): identify that arm")
    parser.add_argument("--trials", type=int, nargs="*", help="trial indices to use (default: every trial)")
    args = parse_bag_arguments(parser, argv)
    if args.ml_trials < 2 or args.markov_length < 0:
        parser.error("--ml-trials must be >= 2 and --markov-length >= 0")
    try:
        identify_bag(args.bag, args.output, torque_limits=tuple(args.torque_limits) if args.torque_limits else None,
                     sample_time=args.sample_time, markov_length=args.markov_length or None,
                     ml_trials=args.ml_trials, prior_file=args.prior, trials=args.trials)
    except (BagError, IdentificationError, OSError, np.linalg.LinAlgError) as exc:
        print(f"ilc_identify: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
