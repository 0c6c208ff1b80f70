"""The identified mode's glue (ROS-free): settings -> ``IdentifiedLearner``, and identified model files.

``model_source: identified`` (``settings``): ``build_learner`` makes the
``core.identified_learner.IdentifiedLearner`` of a design from the node's parameters, with
the law of ``law`` built on every identified model by ``design.make_law``.

An *identified model file* (written by ``ilc_identify BAG --output FILE``, read wherever a
``model_file`` is) is a YAML mapping with the plant-format keys ``T``, ``p``, ``u_min``,
``u_max`` and one block ``identified_model``: the shape (p, m, ny, nz, offsets, names),
and per channel (tracked outputs, then constrained signals) the Markov parameters
``markov`` (m x L), the column-0 part ``column0`` (m x L) and the free response ``free``
(p), as ``identification.MapStructure`` defines them; also how it was obtained (trials,
hyperparameters, sampled zeros). ``load_model`` rebuilds the ``LiftedModel`` exactly (the
floats are written with 17 significant digits).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import yaml

from .core.deletion import Deletion
from .core.identification import LiftedIdentifier, MapStructure, Realization, lifted_from_markov
from .core.identified_learner import IdentificationConfig, IdentifiedLearner
from .core.laws import LearningLaw, Limits
from .core.lifting import LiftedModel

__all__ = ["FORMAT", "MODEL_KEY", "ModelFileError", "build_learner", "config_of", "is_model_file", "load_model",
           "save_model", "zeros_of"]

#: The top-level key of an identified model file.
MODEL_KEY = "identified_model"
#: The file format version.
FORMAT = 1


def config_of(settings: Any) -> IdentificationConfig:
    """The ``IdentificationConfig`` of the node's ``identification.*`` parameters."""
    s = settings
    return IdentificationConfig(
        probe_trials=s.identification__probe_trials, max_probe_trials=s.identification__max_probe_trials,
        probe_torque=s.identification__probe_torque, probe_start=s.identification__probe_start,
        probe_excitation=s.identification__probe_excitation, seed=s.identification__seed,
        map_drift=s.identification__map_drift, free_drift=s.identification__free_drift,
        markov_length=s.identification__markov_length, backoff_gain=s.identification__backoff_gain,
        backoff_max=s.identification__backoff_max, change_factor=s.identification__change_factor)


def build_learner(settings: Any, *, y_desired: np.ndarray, model: LiftedModel, limits: Limits | None,
                  torque_limits: tuple[float, float], dt: float, base: np.ndarray | None,
                  law_factory: Callable[[LiftedModel, Limits | None, Deletion], LearningLaw]) -> IdentifiedLearner:
    """The learner of ``model_source: identified``.

    Args:
        model: the design's nominal lifted model: the prior with ``identification.prior``
            nominal; otherwise only its shape (p, m, ny, nz) and sample offsets are used.
        base: the first command of learning (the nominal projection of y* with a prior, else y*).
    """
    prior = model if settings.identification__prior == "nominal" else None
    return IdentifiedLearner(y_desired, p=model.p, m=model.m, ny=model.ny, nz=model.nz,
                             torque_limits=torque_limits, law_limits=limits, law_factory=law_factory, prior=prior,
                             base=base, deletion=settings.deletion, config=config_of(settings), dt=dt)


# ----------------------------------------------------------------------------- model files


def is_model_file(doc: Mapping[str, Any]) -> bool:
    """True for the mapping of an identified model file."""
    return isinstance(doc, Mapping) and MODEL_KEY in doc


def _floats(a: np.ndarray) -> list:
    return np.asarray(a, dtype=float).tolist()


def save_model(path: str | Path, identifier: LiftedIdentifier, *, torque_limits: tuple[float, float],
               dt: float, realization: Realization | None = None, source: str = "",
               trials: list[int] | None = None) -> dict[str, Any]:
    """Write the posterior mean of ``identifier`` as an identified model file; returns the mapping written."""
    s = identifier.structure
    channels = []
    names = [f"y{i}" for i in range(identifier.ny)] + list(identifier.z_names)
    for o, ((h, c, f), hyper) in enumerate(zip(identifier.parameters(), identifier.hyperparameters(), strict=True)):
        channels.append({"name": names[o], "markov": _floats(h), "column0": _floats(c), "free": _floats(f),
                         "kernel_scale": float(hyper.beta), "kernel_decay": float(hyper.lam),
                         "noise_sd": float(hyper.sigma)})
    block: dict[str, Any] = {
        "format": FORMAT, "p": s.p, "m": s.m, "ny": identifier.ny, "nz": identifier.nz,
        "markov_length": s.L, "y_offset": identifier.y_offset, "z_offsets": list(identifier.z_offsets),
        "z_names": list(identifier.z_names), "channels": channels, "source": str(source),
        "trials": list(trials or []), "refinements": identifier.refinements,
    }
    if realization is not None:
        block["realization_order"] = int(realization.order)
        block["sampled_zeros"] = [[float(z.real), float(z.imag)] for z in realization.zeros]
    doc = {"T": float(dt), "p": int(s.p), "u_min": float(torque_limits[0]), "u_max": float(torque_limits[1]),
           MODEL_KEY: block}
    Path(path).write_text("# identified lifted model of one ILC loop (ilc_identify); usable as model_file\n"
                          + yaml.safe_dump(doc, sort_keys=False, width=120))
    return doc


class ModelFileError(ValueError):
    """An identified model file is malformed."""


def load_model(doc: Mapping[str, Any], dt: float | None = None) -> LiftedModel:
    """The LiftedModel of an identified model file's mapping (raises ModelFileError naming what is wrong)."""
    try:
        block = doc[MODEL_KEY]
        if int(block["format"]) != FORMAT:
            raise ModelFileError(f"{MODEL_KEY}: format {block['format']} is not {FORMAT}")
        p, m, ny, nz, L = (int(block[k]) for k in ("p", "m", "ny", "nz", "markov_length"))
        structure = MapStructure(p, m, L)
        chans = block["channels"]
        if len(chans) != ny + nz:
            raise ModelFileError(f"{MODEL_KEY}: {len(chans)} channels for ny + nz = {ny + nz}")
        hs, cs, fs = [], [], []
        for ch in chans:
            h = np.asarray(ch["markov"], dtype=float).reshape(m, L)
            c = np.asarray(ch["column0"], dtype=float).reshape(m, L)
            f = np.asarray(ch["free"], dtype=float).reshape(p)
            if not (np.all(np.isfinite(h)) and np.all(np.isfinite(c)) and np.all(np.isfinite(f))):
                raise ModelFileError(f"{MODEL_KEY}: channel {ch.get('name', '?')} holds a non-finite value")
            hs.append(h)
            cs.append(c)
            fs.append(f)
        P = lifted_from_markov(np.stack(hs[:ny]), np.stack(cs[:ny]), structure.p)
        y_free = np.column_stack(fs[:ny]).reshape(-1)
        if nz:
            Pz = lifted_from_markov(np.stack(hs[ny:]), np.stack(cs[ny:]), structure.p)
            z_free = np.column_stack(fs[ny:]).reshape(-1)
        else:
            Pz, z_free = np.zeros((0, p * m)), np.zeros(0)
        T = dt if dt is not None else doc.get("T")
        return LiftedModel(p=p, m=m, ny=ny, nz=nz, P=P, Pz=Pz, y_free=y_free, z_free=z_free,
                           z_names=tuple(block["z_names"]), y_offset=int(block["y_offset"]),
                           z_offsets=tuple(int(o) for o in block["z_offsets"]),
                           dt=None if T is None or (isinstance(T, float) and math.isnan(T)) else float(T))
    except ModelFileError:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelFileError(f"{MODEL_KEY}: {exc!r}") from None


def zeros_of(doc: Mapping[str, Any]) -> np.ndarray | None:
    """The sampled zeros recorded in an identified model file, or None."""
    z = doc.get(MODEL_KEY, {}).get("sampled_zeros")
    if z is None:
        return None
    return np.array([complex(a, b) for a, b in z], dtype=complex)
