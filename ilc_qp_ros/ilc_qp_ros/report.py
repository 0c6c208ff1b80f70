"""``ilc_report BAG --out DIR``: figures and a per-trial summary from a recorded bag alone.

Reads a bag written by ``trial_recorder`` (a ``.mcap`` file or its bag folder), also one
cut short by a killed recorder (every complete chunk is used), decodes the messages with
rclpy's own deserialiser and the topic contract's codecs, and writes into ``DIR``:

- ``trajectories.png``: the desired trajectory y* (blue), the command (reference) r_j
  of every trial (greens) and the output y_j (reds), light to dark as the trials go on,
  in the style of the left plots of the paper's Figs. 2-4;
- ``torque.png``: the applied actuator torque of every trial (solid) and the demanded,
  unsaturated one (dashed), with the torque limits drawn (the right plots of Figs. 2-4);
- ``error.png``: the RMS tracking error against trial on a log scale, over the kept
  samples (what the learning law minimises after deleting samples, Sec. II.D) and over
  all samples;
- ``overview.png``: the three side by side;
- ``summary.json``: one object per trial: ``trial``, ``rms_error`` (kept samples),
  ``rms_error_all``, ``max_abs_torque`` (applied), ``max_abs_torque_demand``,
  ``saturated_samples``, ``qp_status``, ``qp_solve_ms``, ``qp_iterations``, ``phase``
  (``identification`` for the probing trials of ``model_source: identified``, ``learning``
  for the others, null without diagnostics), and ``source``, which names where each value
  came from. Identification trials are drawn dotted in the trajectory and torque figures
  and shaded in the error figure. With several joints the errors and
  torques are over every joint (maxima, counts over all), and the same per joint follow as
  lists in joint order: ``rms_error_per_joint``, ``rms_error_all_per_joint``,
  ``max_abs_torque_per_joint``, ``max_abs_torque_demand_per_joint``,
  ``saturated_samples_per_joint`` (``joints`` names them).

Several joints (an arm): ``trajectories.png`` and ``torque.png`` get one panel per joint, each
with that joint's limits; ``error.png`` adds each joint's kept-sample error to the overall one;
``overview.png`` puts a joint in each row.

Where the values come from: the RMS errors and the QP figures are the ILC node's
diagnostics (``/diagnostics``); the torques and saturation counts are measured, from the
plant's per-trial record (``sim_plant/trial``). A trial without diagnostics (the last
one, or a run without the ILC) gets ``rms_error_all`` computed from its record and the
desired trajectory, and ``null`` for what only the ILC knows. A robot's record
(``trial_runner``) carries no demanded torque and no saturation flags: those keys are
``null`` (unknown) and the torque figure draws the applied torque only.

Namespaces: a bag may hold the loops of several robots (``/robot1/ilc/reference``, ...;
``trial_recorder`` with ``namespaces``). ``--namespace NS`` picks one; a bag with a single
loop needs none. The diagnostics used are those whose ``namespace`` key names that loop
(a status without the key counts for every loop).

Torque limits are taken from ``--torque-limits LO HI`` (for every joint), else from diagnostics keys
``torque_lower_per_joint``/``torque_upper_per_joint`` or ``torque_lower``/``torque_upper`` (N m), else
inferred from the samples flagged saturated (where the clamp holds the applied torque exactly at a
limit), else not drawn. Joint names come from the joint states.
The sample time comes from ``--sample-time``, else from the diagnostics (key ``sample_time``),
else from the joint-state stamps.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np
import yaml

from .bag import BagError, BagReader

__all__ = [
    "BagContents",
    "Trial",
    "draw_error",
    "draw_torque",
    "draw_trajectories",
    "find_bag_file",
    "main",
    "read_bag",
    "summarize",
    "write_report",
]

#: Colours of the paper's figures: desired blue, commands green, outputs red.
DESIRED_COLOUR = "tab:blue"
MAX_TRIALS_DRAWN = 16


@dataclass
class Trial:
    """One trial from the bag.

    Attributes:
        index: trial index (the reference index the plant echoed).
        position, applied, demanded: ``(S, n)`` rad / N m / N m at samples k = 0..p
            (demanded None: unknown, a robot's record).
        saturated: ``(S, n)`` bool, or None (unknown).
        reference: the command r(0..p-1) that produced it, ``(p, m)``, if recorded.
        diagnostics: the ILC's :class:`TrialDiagnostics` for this trial, if recorded.
        records: how many records carried this index (a plant may repeat a trial; the
            last one is kept).
    """

    index: int
    position: np.ndarray
    applied: np.ndarray
    demanded: np.ndarray | None
    saturated: np.ndarray | None
    reference: np.ndarray | None = None
    diagnostics: Any = None
    records: int = 1


@dataclass
class BagContents:
    """What :func:`read_bag` found.

    Attributes:
        path: the ``.mcap`` file read. namespace: the loop's namespace (``/`` for the root).
        trials: in trial order.
        desired: y*, ``(rows, ny)``, and ``desired_first``: the sample index of row 0.
        sample_time_s: T from the joint-state stamps, or None.
        torque_limits: ``(lower, upper)`` N m and ``limits_source`` ('diagnostics',
            'saturated samples', 'command line') or None; joint_limits: the same per joint
            (None where unknown). joint_names: from the joint states (or ``joint<i>``).
        complete: False when the file was cut short (recorder killed).
        warnings: messages that did not follow the contract, skipped (the first 50).
        skipped: how many such messages there were, by topic.
    """

    path: Path
    namespace: str = "/"
    trials: list[Trial] = field(default_factory=list)
    desired: np.ndarray | None = None
    desired_first: int = 1
    sample_time_s: float | None = None
    torque_limits: tuple[float, float] | None = None
    limits_source: str | None = None
    joint_limits: list[tuple[float, float] | None] | None = None
    joint_names: tuple[str, ...] = ()
    complete: bool = True
    warnings: list[str] = field(default_factory=list)
    skipped: dict[str, int] = field(default_factory=dict)
    message_counts: dict[str, int] = field(default_factory=dict)


# --------------------------------------------------------------------------- reading


def find_bag_file(bag: str | Path) -> Path:
    """The ``.mcap`` file of ``bag``: the file itself, or the one in a bag folder.

    A folder's ``metadata.yaml`` names its file; without one, the folder must hold
    exactly one ``.mcap`` file.

    Raises:
        BagError: nothing to read there.
    """
    path = Path(bag)
    if path.is_file():
        return path
    if not path.is_dir():
        raise BagError(f"bag {str(path)!r} does not exist")
    meta = path / "metadata.yaml"
    if meta.is_file():
        try:
            info = yaml.safe_load(meta.read_text())["rosbag2_bagfile_information"]
            files = [path / f for f in info["relative_file_paths"]]
        except (KeyError, TypeError, yaml.YAMLError) as exc:
            raise BagError(f"{meta}: not a rosbag2 metadata file ({exc})") from None
        files = [f for f in files if f.suffix == ".mcap" and f.is_file()]
        if len(files) == 1:
            return files[0]
    found = sorted(path.glob("*.mcap"))
    if len(found) != 1:
        raise BagError(f"bag folder {str(path)!r} holds {len(found)} .mcap files; name the file instead")
    return found[0]


def _message_class(type_name: str) -> type:
    package, kind, name = type_name.split("/")
    module = __import__(f"{package}.{kind}", fromlist=[name])
    return getattr(module, name)


def _learning_diagnostics(msg: Any) -> Any:
    """The ILC's per-trial learning status, or None for a DiagnosticArray without one."""
    import ilc_qp_ros_msgs_py as contract

    if not any(status.name == contract.DIAGNOSTIC_NAME for status in msg.status):
        return None
    return contract.decode_diagnostics(msg)


def read_bag(bag: str | Path, *, torque_limits: tuple[float, float] | None = None,
             sample_time_s: float | None = None, namespace: str | None = None) -> BagContents:
    """Read and decode the ILC topics of one loop of a bag (see the module doc for what is used).

    Args:
        namespace: the loop to read (``/robot1``); None: the bag's only loop.

    Raises:
        BagError: no such bag, not MCAP, no per-trial record in it, or several loops and
            no (or an absent) ``namespace``.
    """
    from rclpy.serialization import deserialize_message

    import ilc_qp_ros_msgs_py as c

    path = find_bag_file(bag)
    out = BagContents(path=path, complete=False)
    classes: dict[int, type | None] = {}
    decoders: dict[str, Callable[[Any], Any]] = {
        c.TRIAL_RECORD_TOPIC: c.decode_trial_record,
        c.REFERENCE_TOPIC: c.decode_reference,
        c.DESIRED_TOPIC: c.decode_desired,
        c.JOINT_STATES_TOPIC: c.decode_joint_state,
    }
    loops: dict[str, _Loop] = {}
    diagnostics: list[Any] = []
    reader = BagReader(path)
    decode: Callable[[Any], Any]
    for item in reader:
        topic, record = item.topic, item.message
        if topic == c.DIAGNOSTICS_TOPIC:
            name, decode = topic, _learning_diagnostics
        else:
            where = c.split_loop_topic(topic)
            if where is None:
                continue
            name, decode = where[1], decoders[where[1]]
        out.message_counts[topic] = out.message_counts.get(topic, 0) + 1
        if record.channel_id not in classes:
            schema = item.schema
            try:
                classes[record.channel_id] = _message_class(schema.name) if schema else None
            except (ImportError, AttributeError, ValueError):
                classes[record.channel_id] = None
                out.warnings.append(f"{topic}: message type {schema.name if schema else '?'} not installed")
        cls = classes[record.channel_id]
        if cls is None:
            continue
        try:
            decoded = decode(deserialize_message(record.data, cls))
        except (c.ContractError, TypeError) as exc:
            out.skipped[topic] = out.skipped.get(topic, 0) + 1
            if len(out.warnings) < 50:
                out.warnings.append(f"{topic} at {record.log_time} ns: {exc}")
            continue
        if decoded is None:  # another status on /diagnostics (input refusals, other nodes)
            continue
        if name == c.DIAGNOSTICS_TOPIC:
            diagnostics.append(decoded)
            continue
        assert where is not None  # a loop topic: diagnostics went on above
        loop = loops.setdefault(where[0], _Loop())
        if name == c.TRIAL_RECORD_TOPIC:
            previous = loop.records.get(decoded.reference_index)
            loop.records[decoded.reference_index] = Trial(
                decoded.reference_index, decoded.position, decoded.applied_torque,
                decoded.demanded_torque, decoded.saturated,
                records=1 + (previous.records if previous else 0),
            )
        elif name == c.REFERENCE_TOPIC:
            loop.references[decoded.trial_index] = decoded.values.reshape(-1, decoded.channels)
        elif name == c.DESIRED_TOPIC:
            loop.desired = decoded.values.reshape(-1, decoded.channels)
            loop.desired_first = decoded.trial_index
        else:
            loop.stamps.append(decoded.stamp_ns)
            loop.names = loop.names or decoded.names
    out.complete = reader.complete
    with_records = sorted(ns for ns, loop in loops.items() if loop.records)
    if namespace is not None:
        out.namespace = c.normalize_namespace(namespace)
        if out.namespace not in with_records:
            raise BagError(f"{path}: no valid per-trial record of the loop in {out.namespace} "
                           f"(loops with records: {', '.join(with_records) or 'none'})")
    elif len(with_records) > 1:
        raise BagError(f"{path} holds the loops of {', '.join(with_records)}: name one with --namespace")
    elif with_records:
        out.namespace = with_records[0]
    else:
        raise BagError(f"{path}: no valid per-trial record on {c.TRIAL_RECORD_TOPIC}"
                       + (f" ({out.warnings[0]})" if out.warnings else ""))
    loop = loops[out.namespace]
    mine = {d.trial: d for d in diagnostics if d.extra.get("namespace", out.namespace) == out.namespace}
    out.desired, out.desired_first = loop.desired, loop.desired_first
    for index in sorted(loop.records):
        trial = loop.records[index]
        trial.reference = loop.references.get(index)
        trial.diagnostics = mine.get(index)
        out.trials.append(trial)
    out.sample_time_s = sample_time_s or _diagnosed_sample_time(mine.values()) or _sample_time(loop.stamps)
    out.torque_limits, out.limits_source = _torque_limits(out.trials, torque_limits)
    joints = out.trials[0].position.shape[1] if out.trials else 1
    out.joint_names = tuple(loop.names) if len(loop.names) == joints else tuple(f"joint{j + 1}" for j in range(joints))
    out.joint_limits = _joint_limits(out, joints, torque_limits)
    return out


@dataclass
class _Loop:
    """What one namespace's loop topics held."""

    records: dict[int, Trial] = field(default_factory=dict)
    references: dict[int, np.ndarray] = field(default_factory=dict)
    desired: np.ndarray | None = None
    desired_first: int = 1
    stamps: list[int] = field(default_factory=list)
    names: tuple[str, ...] = ()


def _diagnosed_sample_time(diagnostics: Iterable[Any]) -> float | None:
    """T from the ILC's diagnostics (key ``sample_time``, s), if any says it."""
    for d in diagnostics:
        try:
            value = float(d.extra["sample_time"])
        except (KeyError, ValueError):
            continue
        if math.isfinite(value) and value > 0:
            return value
    return None


def _sample_time(stamps: Sequence[int]) -> float | None:
    """The most common positive stamp step of the joint states, in s (None if unknown)."""
    if len(stamps) < 2:
        return None
    steps = np.diff(np.asarray(stamps, dtype=np.int64))
    steps = steps[(steps > 0) & (steps < 10**10)]
    if steps.size == 0:
        return None
    values, counts = np.unique(steps, return_counts=True)
    return float(values[np.argmax(counts)]) * 1e-9


def _torque_limits(trials: Sequence[Trial], given: tuple[float, float] | None):
    if given is not None:
        lo, hi = float(given[0]), float(given[1])
        if not lo < hi:
            raise BagError(f"torque limits must satisfy lower < upper, got {lo} and {hi}")
        return (lo, hi), "command line"
    for t in trials:
        extra = getattr(t.diagnostics, "extra", None) or {}
        try:
            if "torque_lower" in extra and "torque_upper" in extra:
                return (float(extra["torque_lower"]), float(extra["torque_upper"])), "diagnostics"
            if "torque_upper" in extra:
                hi = float(extra["torque_upper"])
                return (-hi, hi), "diagnostics"
        except ValueError:
            pass
    known = [(t.applied, t.saturated) for t in trials if t.saturated is not None]
    highs = [float(a[s & (a > 0)].max()) for a, s in known if (s & (a > 0)).any()]
    lows = [float(a[s & (a < 0)].min()) for a, s in known if (s & (a < 0)).any()]
    if highs or lows:
        upper = max(highs) if highs else -min(lows)
        lower = min(lows) if lows else -max(highs)
        return (lower, upper), "saturated samples"
    return None, None


def _joint_limits(contents: BagContents, joints: int, given: tuple[float, float] | None):
    """Per joint (lower, upper) N m: the command line's for all, else the diagnostics' per-joint keys, else
    each joint's saturated samples, else the overall limits (None where nothing says)."""
    if given is not None or joints == 1:
        return [contents.torque_limits] * joints
    for t in contents.trials:
        extra = getattr(t.diagnostics, "extra", None) or {}
        try:
            lo = json.loads(extra["torque_lower_per_joint"])
            hi = json.loads(extra["torque_upper_per_joint"])
        except (KeyError, ValueError):
            continue
        if len(lo) == len(hi) == joints:
            return [(float(a), float(b)) for a, b in zip(lo, hi, strict=True)]
    out: list[tuple[float, float] | None] = []
    for j in range(joints):
        one = [Trial(t.index, t.position[:, j:j + 1], t.applied[:, j:j + 1], None,
                     None if t.saturated is None else t.saturated[:, j:j + 1]) for t in contents.trials]
        lim, _ = _torque_limits(one, None)
        out.append(lim if lim is not None else contents.torque_limits)
    return out


# --------------------------------------------------------------------------- summary


def _rms(x: np.ndarray) -> float:
    return float(math.sqrt(float(np.mean(np.square(x))))) if x.size else float("nan")


def _error_all(trial: Trial, contents: BagContents) -> float | None:
    """RMS of y* - y over every sample the desired trajectory covers (rad)."""
    if contents.desired is None:
        return None
    first = contents.desired_first
    rows = contents.desired.shape[0]
    y = trial.position[first:first + rows, : contents.desired.shape[1]]
    if y.shape != contents.desired.shape:
        return None
    return _rms(contents.desired - y)


def _finite_or_none(v: Any) -> float | None:
    return float(v) if v is not None and math.isfinite(float(v)) else None


def _per_joint_all(trial: Trial, contents: BagContents) -> list[float] | None:
    """RMS of y* - y over every covered sample, per joint (rad)."""
    if contents.desired is None:
        return None
    first, rows = contents.desired_first, contents.desired.shape[0]
    y = trial.position[first:first + rows]
    if y.shape != contents.desired.shape:
        return None
    return np.sqrt(np.mean((contents.desired - y) ** 2, axis=0)).tolist()


def _diag_list(d: Any, key: str, joints: int) -> list[float] | None:
    """A per-joint list from the diagnostics' extra values (JSON), or None."""
    try:
        values = json.loads((getattr(d, "extra", None) or {})[key])
    except (KeyError, ValueError, TypeError):
        return None
    return [float(v) for v in values] if isinstance(values, list) and len(values) == joints else None


#: The diagnostics' phase of an identification (probing) trial (``core.identified_learner``).
IDENTIFICATION = "identification"


def _phase(trial: Trial) -> str | None:
    """``identification`` or ``learning`` from the trial's diagnostics (None without them)."""
    d = trial.diagnostics
    if d is None:
        return None
    return (getattr(d, "extra", None) or {}).get("phase", "learning")


def _probing(trial: Trial) -> bool:
    return _phase(trial) == IDENTIFICATION


def summarize(contents: BagContents) -> list[dict[str, Any]]:
    """One dict per trial (the ``summary.json`` content; module doc for the sources)."""
    rows = []
    for t in contents.trials:
        d = t.diagnostics
        n = t.position.shape[1]
        kept_j = _diag_list(d, "rms_error_per_joint", n)
        if kept_j is None and n == 1 and d is not None and _finite_or_none(d.rms_error) is not None:
            kept_j = [float(d.rms_error)]
        row: dict[str, Any] = {
            "trial": t.index,
            "rms_error": _finite_or_none(d.rms_error) if d else None,
            "rms_error_all": _finite_or_none(d.rms_error_all) if d else _finite_or_none(_error_all(t, contents)),
            "max_abs_torque": float(np.max(np.abs(t.applied))),
            "max_abs_torque_demand": None if t.demanded is None else float(np.max(np.abs(t.demanded))),
            "saturated_samples": None if t.saturated is None else int(np.count_nonzero(t.saturated)),
            "qp_status": d.qp_status if d else None,
            "qp_solve_ms": _finite_or_none(d.qp_solve_ms) if d else None,
            "qp_iterations": int(d.qp_iterations) if d else None,
            "phase": _phase(t),
            "joints": list(contents.joint_names) or [f"joint{j + 1}" for j in range(n)],
            "rms_error_per_joint": kept_j,
            "rms_error_all_per_joint": _diag_list(d, "rms_error_all_per_joint", n) or _per_joint_all(t, contents),
            "max_abs_torque_per_joint": np.max(np.abs(t.applied), axis=0).tolist(),
            "max_abs_torque_demand_per_joint": None if t.demanded is None
            else np.max(np.abs(t.demanded), axis=0).tolist(),
            "saturated_samples_per_joint": None if t.saturated is None
            else np.count_nonzero(t.saturated, axis=0).tolist(),
            "source": {
                "rms_error": "diagnostics" if d else None,
                "rms_error_all": "diagnostics" if d else ("trial record and desired" if contents.desired is not None
                                                          else None),
                "torque": "trial record" + (" (applied only: demand and saturation unknown)"
                                            if t.demanded is None else ""),
                "qp": "diagnostics" if d else None,
            },
        }
        rows.append(row)
    return rows


# --------------------------------------------------------------------------- figures


def _shown(trials: Sequence[Trial], limit: int = MAX_TRIALS_DRAWN) -> list[Trial]:
    """All trials, or ``limit`` of them spread evenly, first and last included."""
    if len(trials) <= limit:
        return list(trials)
    picks = np.unique(np.round(np.linspace(0, len(trials) - 1, limit)).astype(int))
    return [trials[i] for i in picks]


_SHADE_RANGE = (0.35, 0.95)  # part of each colour map used: light (first trial) to dark (last)


def _shades(cmap_name: str, n: int) -> list[Any]:
    from matplotlib import colormaps

    cmap = colormaps[cmap_name]
    return [cmap(v) for v in (np.linspace(*_SHADE_RANGE, n) if n > 1 else [_SHADE_RANGE[1]] * n)]


def _trial_colorbar(ax, cmap_name: str, shown: Sequence[Trial], label: str) -> None:
    """A colour bar mapping the shade of a trace to its trial index."""
    if len(shown) < 2:
        return
    from matplotlib import colormaps
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import ListedColormap, Normalize

    part = ListedColormap(colormaps[cmap_name](np.linspace(*_SHADE_RANGE, 256)))
    sm = ScalarMappable(norm=Normalize(shown[0].index, shown[-1].index), cmap=part)
    bar = ax.figure.colorbar(sm, ax=ax, pad=0.01, fraction=0.045, aspect=30)
    bar.set_label(label, fontsize=9)
    bar.ax.tick_params(labelsize=8)
    if shown[-1].index - shown[0].index <= 12:
        bar.set_ticks(range(shown[0].index, shown[-1].index + 1))


def _time(contents: BagContents, samples: int, first: int = 0) -> np.ndarray:
    k = np.arange(first, first + samples)
    return k * contents.sample_time_s if contents.sample_time_s else k.astype(float)


def _time_label(contents: BagContents) -> str:
    return "time t (s)" if contents.sample_time_s else "sample k"


def _shown_note(contents: BagContents, shown: Sequence[Trial]) -> str:
    n = len(contents.trials)
    return f"{len(shown)} of {n} trials shown" if len(shown) < n else f"{n} trial{'s' if n != 1 else ''}"


def _legend_below(ax, handles) -> None:
    """A legend under the axes, so it never hides a trace."""
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=3, fontsize=8,
              frameon=False)


def _label_trial_axes(ax, contents: BagContents, joint: int, shown: Sequence[Trial], handles: list, ylabel: str,
                      title: str, cmap_name: str, bar_label: str) -> None:
    """The labels, grid, legend (below) and trial colour bar of a per-trial plot against time."""
    ax.set_xlabel(_time_label(contents))
    ax.set_ylabel(ylabel)
    ax.set_title(f"{_joint_label(contents, joint)}{title} ({_shown_note(contents, shown)})")
    ax.grid(True, alpha=0.3)
    _legend_below(ax, handles)
    _trial_colorbar(ax, cmap_name, shown, bar_label)


def draw_trajectories(ax, contents: BagContents, joint: int = 0) -> None:
    """Desired y* (blue), commands r_j (greens) and outputs y_j (reds) against time."""
    from matplotlib.lines import Line2D

    shown = _shown(contents.trials)
    greens, reds = _shades("Greens", len(shown)), _shades("Reds", len(shown))
    for t, g, r in zip(shown, greens, reds, strict=True):
        ls = ":" if _probing(t) else "-"
        if t.reference is not None:
            ax.plot(_time(contents, t.reference.shape[0]), t.reference[:, min(joint, t.reference.shape[1] - 1)],
                    color=g, lw=1.1, ls=ls)
        ax.plot(_time(contents, t.position.shape[0]), t.position[:, joint], color=r, lw=1.1, ls=ls)
    handles = _identification_handle(shown)
    if contents.desired is not None:
        ax.plot(_time(contents, contents.desired.shape[0], contents.desired_first),
                contents.desired[:, min(joint, contents.desired.shape[1] - 1)], color=DESIRED_COLOUR, lw=3.2,
                alpha=0.75, zorder=1)  # underneath, so the converged output stays visible on it
        handles.append(Line2D([], [], color=DESIRED_COLOUR, lw=3.2, alpha=0.75, label="desired y*"))
    first, last = shown[0].index, shown[-1].index
    if any(t.reference is not None for t in shown):
        handles += [Line2D([], [], color=greens[0], label=f"command r, trial {first}"),
                    Line2D([], [], color=greens[-1], label=f"command r, trial {last}")]
    handles += [Line2D([], [], color=reds[0], label=f"output y, trial {first}"),
                Line2D([], [], color=reds[-1], label=f"output y, trial {last}")]
    _label_trial_axes(ax, contents, joint, shown, handles, "joint angle (rad)", "Desired, commands and outputs",
                      "Reds", "trial j (outputs red, commands green)")


def _identification_handle(shown: Sequence[Trial]) -> list:
    """A legend entry for the dotted identification trials, when any is shown."""
    from matplotlib.lines import Line2D

    probes = [t.index for t in shown if _probing(t)]
    if not probes:
        return []
    return [Line2D([], [], color="0.35", lw=1.1, ls=":", label=f"identification trials {probes[0]}-{probes[-1]}"
                   if len(probes) > 1 else f"identification trial {probes[0]}")]


def draw_torque(ax, contents: BagContents, joint: int = 0) -> None:
    """Applied torque per trial (solid), demanded torque (dashed), limits as lines."""
    from matplotlib.lines import Line2D

    shown = _shown(contents.trials)
    colours = _shades("viridis_r", len(shown))
    for t, col in zip(shown, colours, strict=True):
        time_s = _time(contents, t.applied.shape[0])
        if t.demanded is not None:
            ax.plot(time_s, t.demanded[:, joint], color=col, lw=0.9, ls="--", alpha=0.8)
        ax.plot(time_s, t.applied[:, joint], color=col, lw=1.3, ls=":" if _probing(t) else "-")
    handles = _identification_handle(shown) + [
        Line2D([], [], color=colours[0], lw=1.3, label=f"applied u, trial {shown[0].index}"),
        Line2D([], [], color=colours[-1], lw=1.3, label=f"applied u, trial {shown[-1].index}")]
    if any(t.demanded is not None for t in shown):
        handles.append(Line2D([], [], color="0.4", lw=0.9, ls="--", label="demanded (unsaturated)"))
    per_joint = contents.joint_limits if len(contents.joint_names) > 1 else None
    limits = per_joint[joint] if per_joint else contents.torque_limits
    if limits is not None:
        lo, hi = limits
        for v in (lo, hi):
            ax.axhline(v, color="black", lw=1.4, ls=(0, (6, 3)), zorder=6)
        handles.append(Line2D([], [], color="black", lw=1.4, ls=(0, (6, 3)),
                              label=f"limits {lo:g} / {hi:g} N m"))
    else:
        ax.text(0.99, 0.01, "torque limits not in the bag (ilc_report --torque-limits LO HI)",
                transform=ax.transAxes, ha="right", va="bottom", fontsize=7, color="0.35")
    _label_trial_axes(ax, contents, joint, shown, handles, "actuator torque (N m)", "Torque per trial",
                      "viridis_r", "trial j")


def draw_error(ax, contents: BagContents, summary: Sequence[dict[str, Any]] | None = None) -> None:
    """RMS error against trial, log scale: kept samples and all samples."""
    rows = list(summary if summary is not None else summarize(contents))
    trials = [r["trial"] for r in rows]
    probes = [r["trial"] for r in rows if r.get("phase") == IDENTIFICATION]
    for k in probes:
        ax.axvspan(k - 0.5, k + 0.5, color="0.85", zorder=0, lw=0,
                   label="identification trials" if k == probes[0] else None)
    drew = bool(probes)
    for key, label, style in (("rms_error", "kept samples (learning objective)", dict(marker="o", ls="-")),
                              ("rms_error_all", "all samples", dict(marker="s", ls="--", mfc="none"))):
        pts = [(t, r[key]) for t, r in zip(trials, rows, strict=True) if r[key] is not None and r[key] > 0]
        if pts:
            x, y = zip(*pts, strict=True)
            ax.semilogy(x, y, label=label, lw=1.4, ms=4, **style)
            drew = True
    joints = list(contents.joint_names)
    if len(joints) > 1:  # each joint's kept-sample error
        for j, name in enumerate(joints):
            pts = [(t, r["rms_error_per_joint"][j]) for t, r in zip(trials, rows, strict=True)
                   if r.get("rms_error_per_joint") and r["rms_error_per_joint"][j] > 0]
            if pts:
                x, y = zip(*pts, strict=True)
                ax.semilogy(x, y, label=f"{name}, kept samples", lw=1.0, ms=3, marker="^v<>"[j % 4], ls=":")
    values = [r[k] for r in rows for k in ("rms_error", "rms_error_all") if r[k] is not None and r[k] > 0]
    if values and max(values) / min(values) > 30:  # several decades: label the decades only
        from matplotlib.ticker import NullFormatter

        ax.yaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel("trial j")
    ax.set_ylabel("RMS tracking error (rad)")
    ax.set_title("Error norm against trial" + (" (every joint, and each)" if len(joints) > 1 else ""))
    ax.grid(True, which="both", alpha=0.3)
    if drew:
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no error values in the bag", transform=ax.transAxes, ha="center")
    if trials and max(trials) - min(trials) <= 20:
        ax.set_xticks(range(min(trials), max(trials) + 1, max(1, (max(trials) - min(trials) + 9) // 10)))


def _joint_label(contents: BagContents, joint: int) -> str:
    """'<name>: ' in a several-joint report, '' for one joint."""
    return f"{contents.joint_names[joint]}: " if len(contents.joint_names) > 1 else ""


def _figure(width: float, height: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=100, layout="constrained")


def write_report(contents: BagContents, out: str | Path, title: str | None = None,
                 dpi: int = 130) -> dict[str, Path]:
    """Write the PNG figures and ``summary.json`` into ``out``; return the paths by name."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(contents)
    title = title or contents.path.stem
    note = "" if contents.complete else " (recording cut short)"
    paths: dict[str, Path] = {}
    n = len(contents.joint_names) or 1
    if n == 1:
        for name, draw, size in (("trajectories", draw_trajectories, (7.5, 5.0)),
                                 ("torque", draw_torque, (7.5, 5.0)),
                                 ("error", lambda ax, c: draw_error(ax, c, summary), (6.5, 4.5))):
            fig = _figure(*size)
            draw(fig.add_subplot(), contents)
            fig.suptitle(f"{title}{note}", fontsize=11, fontweight="bold")
            paths[name] = out / f"{name}.png"
            fig.savefig(paths[name], dpi=dpi)
        fig = _figure(19.5, 5.2)
        axes = fig.subplots(1, 3, width_ratios=[1.15, 1.15, 0.9])
        draw_trajectories(axes[0], contents)
        draw_torque(axes[1], contents)
        draw_error(axes[2], contents, summary)
    else:  # one panel per joint
        for name, draw in (("trajectories", draw_trajectories), ("torque", draw_torque)):
            fig = _figure(7.5, 4.6 * n)
            for j, ax in enumerate(fig.subplots(n, 1, squeeze=False)[:, 0]):
                draw(ax, contents, j)
            fig.suptitle(f"{title}{note}", fontsize=11, fontweight="bold")
            paths[name] = out / f"{name}.png"
            fig.savefig(paths[name], dpi=dpi)
        fig = _figure(6.5, 4.5)
        draw_error(fig.add_subplot(), contents, summary)
        fig.suptitle(f"{title}{note}", fontsize=11, fontweight="bold")
        paths["error"] = out / "error.png"
        fig.savefig(paths["error"], dpi=dpi)
        fig = _figure(19.5, 4.6 * n)
        grid = fig.add_gridspec(n, 3, width_ratios=[1.15, 1.15, 0.9])
        for j in range(n):
            draw_trajectories(fig.add_subplot(grid[j, 0]), contents, j)
            draw_torque(fig.add_subplot(grid[j, 1]), contents, j)
        draw_error(fig.add_subplot(grid[:, 2]), contents, summary)
    fig.suptitle(f"{title}{note}", fontsize=12, fontweight="bold")
    paths["overview"] = out / "overview.png"
    fig.savefig(paths["overview"], dpi=dpi)
    paths["summary"] = out / "summary.json"
    paths["summary"].write_text(json.dumps(summary, indent=2) + "\n")
    return paths


def _table(summary: Iterable[dict[str, Any]]) -> str:
    """The summary as a fixed-width text table (what ``ilc_report`` prints)."""
    cols = (("trial", 5, "d"), ("rms_error", 10, ".3e"), ("rms_error_all", 13, ".3e"), ("max_abs_torque", 14, ".2f"),
            ("max_abs_torque_demand", 21, ".2f"), ("saturated_samples", 17, "d"), ("qp_status", 17, "s"),
            ("qp_solve_ms", 11, ".2f"))
    lines = [" ".join(name.rjust(w) for name, w, _ in cols)]
    for row in summary:
        lines.append(" ".join(("-" if row[name] is None else format(row[name], fmt)).rjust(w)
                              for name, w, fmt in cols))
    return "\n".join(lines)


def parse_bag_arguments(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """The arguments of a CLI that reads a bag (``ilc_report``, ``ilc_identify``): ROS arguments removed,
    parsed, and ``--sample-time`` (when given) checked to be > 0."""
    argv = sys.argv[1:] if argv is None else argv
    try:
        from rclpy.utilities import remove_ros_args

        argv = remove_ros_args([parser.prog, *argv])[1:]
    except ImportError:
        pass
    args = parser.parse_args(argv)
    if args.sample_time is not None and not args.sample_time > 0:
        parser.error(f"--sample-time must be > 0, got {args.sample_time}")
    return args


def read_bag_arguments(args: argparse.Namespace, **kwargs: Any) -> BagContents:
    """``read_bag`` of the parsed arguments ``bag``, ``torque_limits`` and ``sample_time`` (the bag
    library's deprecation warnings silenced)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return read_bag(args.bag, torque_limits=tuple(args.torque_limits) if args.torque_limits else None,
                        sample_time_s=args.sample_time, **kwargs)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``ilc_report``; returns the process exit status."""
    parser = argparse.ArgumentParser(
        prog="ilc_report",
        description="Draw the paper-style figures (Figs. 2-4) and summary.json from an ilc_qp_ros bag.",
    )
    parser.add_argument("bag", help="bag folder or .mcap file written by trial_recorder")
    parser.add_argument("--out", required=True, help="folder for the PNG figures and summary.json")
    parser.add_argument("--title", help="figure title (default: the bag's name)")
    parser.add_argument("--torque-limits", nargs=2, type=float, metavar=("LOWER", "UPPER"),
                        help="torque limits to draw, N m (default: from the bag)")
    parser.add_argument("--sample-time", type=float, metavar="T",
                        help="sample time in s (default: from the joint-state stamps)")
    parser.add_argument("--namespace", help="the loop to report on, for a bag of several (e.g. /robot1)")
    parser.add_argument("--dpi", type=int, default=130, help="PNG resolution (default 130)")
    parser.add_argument("--quiet", action="store_true", help="do not print the table")
    args = parse_bag_arguments(parser, argv)
    try:
        contents = read_bag_arguments(args, namespace=args.namespace)
        paths = write_report(contents, args.out, args.title, args.dpi)
    except (BagError, OSError) as exc:
        print(f"ilc_report: error: {exc}", file=sys.stderr)
        return 1
    for w in contents.warnings[:10]:
        print(f"ilc_report: warning: skipped {w}", file=sys.stderr)
    if sum(contents.skipped.values()) > 10:
        print("ilc_report: warning: skipped "
              + ", ".join(f"{n} messages on {t}" for t, n in sorted(contents.skipped.items()))
              + " in all (they do not follow the topic contract)", file=sys.stderr)
    if not contents.complete:
        print(f"ilc_report: warning: {contents.path} was cut short; read up to its last complete chunk",
              file=sys.stderr)
    if not args.quiet:
        print(_table(json.loads(paths["summary"].read_text())))
        print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
