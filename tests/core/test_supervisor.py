"""The supervisor (issue 11, point 5): divergence is growth beyond a noise allowance, a stall is
reported once per episode with its likely cause, and learning goes on.

The measured cases run the loop in-process, as the node does (core learner against the
sim_plant physics; the supervisor observes each trial's kept-sample RMS error with the update
that produced its reference, before the next update). The rule's numbers are in the module
docstring of ``ilc_qp_ros.supervisor``; each case checks the measured sequence that justifies
them as well as the decision. The last test runs the ILC node over ROS and reads the stall's
WARN status and log line off the wire.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import yaml

from ilc_qp_ros.core.laws import UpdateResult
from ilc_qp_ros.design import build_design, build_supervisor, load_state, save_state
from ilc_qp_ros.settings import IlcSettings, SettingsError
from ilc_qp_ros.supervisor import (
    DEFAULT_RTOL,
    DEFAULT_STALL_TRIALS,
    ROUNDOFF_ULPS,
    STALL_FLOOR_FACTOR,
    Supervisor,
    Verdict,
    default_atol,
)
from sim_plant.params import PlantParams
from sim_plant.physics import Plant

EPS = float(np.finfo(float).eps)


# =============================================================================== the loop


@dataclass
class Run:
    supervisor: Supervisor
    verdicts: list[Verdict] = field(default_factory=list)

    @property
    def history(self) -> list[float]:
        return self.supervisor.history

    def stop_trial(self) -> int | None:
        return next((v.trial for v in self.verdicts if v.stop), None)

    def stalls(self) -> list[Verdict]:
        return [v for v in self.verdicts if v.new_stall]


def _model_file(tmp_path: Path, params: dict) -> str:
    path = tmp_path / "model.yaml"
    path.write_text(yaml.safe_dump({"ilc_model": {"ros__parameters": {"I": 10.0, **params}}}))
    return str(path)


def run_loop(trials: int, tmp_path: Path, *, model: dict | None = None, plant: dict | None = None,
             **settings) -> Run:
    """The node's loop without ROS: run, observe (with the update that produced the reference), update.

    The measured sequences of this module were taken at s = 1e-4 (the default weight until issue 13;
    the default is now 1e-6, ``settings.DEFAULT_S``), so that is the weight unless a case gives one."""
    settings.setdefault("s", 1e-4)
    if model:
        settings["model_file"] = _model_file(tmp_path, model)
    design = build_design(IlcSettings.from_mapping(settings))
    learner = design.learner
    sup = build_supervisor(design)
    physics = Plant(PlantParams(**(plant or {})))
    run = Run(sup)
    r = learner.initial_reference()
    for j in range(trials):
        res = physics.run_trial(r)
        y = res.measured[1:]
        e = learner.error(y)
        v = sup.observe(j, learner.rms_kept(e), r, learner.last_result, e)
        run.verdicts.append(v)
        if v.stop:
            break
        r_next, _ = learner.update(y, None)
        if r_next is not None:
            r = r_next
    return run


def old_rule_stop(history: list[float], trials: int = 3) -> int | None:
    """Where the former rule (any growth above 1e-9 relative, ``trials`` in a row) stopped learning."""
    run = 0
    for i in range(1, len(history)):
        run = run + 1 if history[i] > history[i - 1] * (1 + 1e-9) else 0
        if run >= trials:
            return i
    return None


def growths(history: list[float]) -> np.ndarray:
    h = np.asarray(history)
    return np.diff(h) / h[:-1]


# =============================================================================== measured: not stopped


@pytest.mark.parametrize("s, old_stop", [(1e-4, 19), (1e-6, 9)], ids=["s1e-4", "s1e-6"])
def test_plant_inertia_08_stalls_flat_is_not_stopped_and_the_stall_is_put_down_to_the_limits(tmp_path, s, old_stop):
    run = run_loop(40, tmp_path, plant={"I": 8.0}, s=s)
    h = run.history
    assert len(h) == 40 and run.stop_trial() is None, run.supervisor.stopped
    # measured: flat at 2.38e-3 rad from trial 3 on, wandering by at most 1.3e-3 of itself
    plateau = np.asarray(h[3:])
    assert plateau.min() == pytest.approx(2.38e-3, rel=2e-3)
    assert plateau.max() / plateau.min() - 1 < 0.65 * DEFAULT_RTOL, plateau
    assert growths(h[3:]).max() < 0.5 * DEFAULT_RTOL
    # the former rule stopped this stall as diverging (issue 11: trial 19 at s = 1e-4, trial 9 at 1e-6)
    assert old_rule_stop(h) == old_stop
    # one stall episode, from trial 13, put down to the limits
    (stall,) = run.stalls()
    assert stall.trial == 13 and stall.cause_kind == "torque_limit" and stall.limit_share > 0.9, stall
    assert "likely cause: the model's predicted torque rides its limits" in stall.message
    assert all(v.stalled for v in run.verdicts[13:]) and not any(v.stall_over for v in run.verdicts)


def test_exact_model_at_round_off_is_neither_stopped_nor_stalled(tmp_path):
    # 200 trials: with exact steps the round-off floor wanders for a while before it happens to
    # rise three trials in a row (trial 156 here), which the former rule took for divergence
    run = run_loop(200, tmp_path, s=1e-8)
    h = run.history
    y_scale = 2.353   # max|y*| of the reference scenario, rad
    assert run.supervisor.atol == pytest.approx(ROUNDOFF_ULPS * EPS * y_scale, rel=1e-3)
    # measured: at round-off from trial 11 on, where it wanders: 0.54-2.09 eps max|y*| (2.09 at trial
    # 119; 14 % of the trials above 1.2) with the exactly solved desired trajectory, 0.6-1.5 eps with
    # the former interior-point one (a different realisation of the round-off)
    floor = np.asarray(h[11:])
    assert floor.max() < 3 * EPS * y_scale and floor.min() > 0.1 * EPS * y_scale, floor
    assert growths(h[11:]).max() > 0.3  # it "grows" by large relative steps ...
    assert old_rule_stop(h) is not None  # ... so the former rule stopped it (3.5e-16 -> 5.0e-16 rad)
    # but by far less than the allowance: its largest rise is 1.2 % of it (0.6 % with the former trajectory)
    assert np.diff(floor).max() < 0.02 * run.supervisor.atol
    assert run.stop_trial() is None and not run.stalls() and not any(v.stalled for v in run.verdicts)


def test_model_inertia_02_stalls_at_5_7_rad_with_the_torque_at_its_limit(tmp_path):
    run = run_loop(30, tmp_path, model={"I": 2.0})
    h = run.history
    assert run.stop_trial() is None
    assert h[-1] == pytest.approx(5.699, rel=1e-3) and max(h[1:]) / min(h[1:]) - 1 < 1e-6, h
    (stall,) = run.stalls()
    assert stall.trial == DEFAULT_STALL_TRIALS + 1 and stall.cause_kind == "torque_limit", stall
    assert stall.limit_share > 0.99


def test_infeasible_trajectory_is_a_stall_at_its_floor_caused_by_the_limits_not_a_divergence(tmp_path):
    run = run_loop(30, tmp_path, **{"trajectory.peak_torque": 140.0})
    h = run.history
    assert run.stop_trial() is None and not run.supervisor.diverged
    assert h[-1] == pytest.approx(0.0248, rel=1e-2) and max(h[1:]) / min(h[1:]) - 1 < 1e-5, h
    (stall,) = run.stalls()
    assert stall.trial == DEFAULT_STALL_TRIALS + 1
    assert stall.cause_kind == "torque_limit" and stall.limit_share > 0.9, stall
    assert "out of the model's reach within the limits" in stall.cause


def test_model_inertia_2x_bounces_above_an_early_best_and_is_a_stall_not_a_divergence(tmp_path):
    """The case that rules out counting trials above the best so far (module docstring)."""
    run = run_loop(40, tmp_path, model={"I": 20.0})
    h = np.asarray(run.history)
    assert run.stop_trial() is None
    best = int(np.argmin(h[:12]))
    assert best == 8 and h[best] == pytest.approx(7.148e-3, rel=1e-3)
    assert np.all(h[9:17] > h[best] * (1 + DEFAULT_RTOL)), h  # above the best + allowance for 8 trials ...
    above_best_stop = next(j for j in range(3, len(h))         # ... which that rule stops at trial 11
                           if all(h[i] > min(h[:i]) * (1 + DEFAULT_RTOL) for i in range(j - 2, j + 1)))
    assert above_best_stop == 11
    assert growths(h[5:]).max() > 0.05                         # bouncing by up to 8 %
    assert old_rule_stop(run.history) is None                  # never growing 3 trials in a row
    assert [v.trial for v in run.stalls()] == [15]


@pytest.mark.parametrize("settings, plant, trials", [
    ({}, {}, 40),
    ({"law": "contraction"}, {}, 40),
    ({"law": "isometry"}, {}, 40),
    ({}, {"tau": 0.03}, 20),
], ids=["quadratic_cost", "contraction", "isometry", "plant_tau0.03"])
def test_learning_cases_are_neither_stopped_nor_stalled(tmp_path, settings, plant, trials):
    run = run_loop(trials, tmp_path, plant=plant, **settings)
    h = run.history
    assert len(h) == trials and run.stop_trial() is None
    assert not any(v.stalled for v in run.verdicts), [v.trial for v in run.verdicts if v.stalled]
    w = DEFAULT_STALL_TRIALS
    # the slowest of them still improves by more than 5x the allowance per window
    assert min(1 - min(h[i - w + 1:i + 1]) / min(h[:i - w + 1]) for i in range(w, trials)) > 5 * DEFAULT_RTOL


def test_with_position_noise_the_allowance_must_cover_the_scatter_of_the_error(tmp_path):
    """noise_std 1e-4 rad: the default allowance reads noisy trials in a row as growth; an
    allowance_rtol sized to the measured scatter (module docstring) does not."""
    noisy = {"noise_std": 1e-4}
    run = run_loop(40, tmp_path, plant=noisy)
    assert run.supervisor.diverged and run.stop_trial() == 34, run.supervisor.stopped
    run = run_loop(100, tmp_path, plant=noisy, allowance_rtol=0.3)
    h = np.asarray(run.history[20:])
    assert 0.2 < h.std() / h.mean() < 0.4   # the scatter at the floor
    assert run.stop_trial() is None and len(run.history) == 100
    stall = run.stalls()[0]                   # the noise floor is a stall whose cause it cannot tell
    assert stall.cause == "" and stall.limit_share < 0.75, stall


# =============================================================================== measured: stopped


@pytest.mark.parametrize("model, stop, best, first_growths", [
    ({"Kp": 5000.0}, 7, 4, (4.97e-3, 7.97e-3, 3.54e-3)),   # the model's gain 5x the plant's
    ({"I": 50.0}, 4, 1, (0.758, 0.233, 0.325)),            # the model's inertia 5x the plant's
], ids=["model_Kp_5x", "model_inertia_5x"])
def test_gross_mismatch_grows_beyond_the_allowance_and_is_stopped(tmp_path, model, stop, best, first_growths):
    run = run_loop(40, tmp_path, model=model)
    sup = run.supervisor
    assert run.stop_trial() == stop and sup.diverged, (sup.stopped, run.history)
    assert sup.best_trial == best and sup.best_rms == min(run.history)
    g = growths(run.history)[best:stop]
    np.testing.assert_allclose(g, first_growths, rtol=2e-2)
    assert np.all(g > DEFAULT_RTOL)  # each beyond the allowance (atol is negligible here)
    assert f"keeping the best reference, from trial {best}" in sup.stopped
    final = run.verdicts[-1]
    assert final.diverged and final.message == sup.stopped


# =============================================================================== the rule, synthetic


def _feed(sup: Supervisor, values, start: int = 0) -> list[Verdict]:
    return [sup.observe(start + j, float(x), np.array([float(j)])) for j, x in enumerate(values)]


def test_allowance_is_rtol_times_the_error_plus_atol_and_its_defaults_follow_the_settings():
    y = np.array([0.0, -3.0, 2.0])
    assert default_atol(y) == ROUNDOFF_ULPS * EPS * 3.0
    s = IlcSettings()
    sup = Supervisor.from_settings(s, y)
    assert (sup.rtol, sup.atol, sup.stall_trials, sup.divergence_trials) == (DEFAULT_RTOL, default_atol(y),
                                                                           DEFAULT_STALL_TRIALS, 3)
    assert sup.allowance(0.5) == DEFAULT_RTOL * 0.5 + default_atol(y)
    # run-time changes (the node calls configure on a parameter change)
    sup.configure(IlcSettings(allowance_rtol=0.3, allowance_atol=1e-6, stall_trials=4, divergence_trials=5,
                              max_trials=9, error_tolerance=1e-3))
    assert (sup.rtol, sup.atol, sup.stall_trials, sup.divergence_trials, sup.max_trials, sup.error_tolerance) == (
        0.3, 1e-6, 4, 5, 9, 1e-3)
    assert sup.allowance(2.0) == pytest.approx(0.6 + 1e-6, rel=1e-15)
    sup.configure(IlcSettings())  # allowance_atol 0 goes back to the round-off default
    assert sup.atol == default_atol(y)


@pytest.mark.parametrize("name, value", [("stall_trials", -1), ("allowance_rtol", -1e-3),
                                         ("allowance_rtol", 1e3), ("allowance_atol", -1.0)])
def test_new_parameters_are_range_checked_and_runtime(name, value):
    with pytest.raises(SettingsError, match=name):
        IlcSettings(**{name: value}).validate()
    spec = IlcSettings.specs()[name]
    assert not spec.read_only and spec.description


def test_growth_within_the_allowance_is_noise_and_beyond_it_stops_at_the_dth_growth():
    sup = Supervisor(divergence_trials=3, stall_trials=0, rtol=1e-2, atol=1e-12)
    within = [1.0 * (1 + 0.009) ** k for k in range(30)]   # +0.9 % a trial: below the 1 % allowance
    assert not any(v.stop for v in _feed(sup, within))
    sup = Supervisor(divergence_trials=3, stall_trials=0, rtol=1e-2, atol=1e-12)
    vs = _feed(sup, [1.0, 0.5, 0.506, 0.512, 0.518])        # +1.2 % a trial: beyond it
    assert [bool(v.stop) for v in vs] == [False, False, False, False, True]
    assert sup.diverged and sup.best_trial == 1 and "3 trials in a row" in sup.stopped
    np.testing.assert_array_equal(sup.best_reference, [1.0])
    # after the stop: still recorded, the verdict repeats the stop without a new message
    v = sup.observe(5, 0.1, np.zeros(1))
    assert v.stop == sup.stopped and v.diverged and not v.message and sup.history[-1] == 0.1
    # divergence_trials 0: never
    sup = Supervisor(divergence_trials=0, stall_trials=0, rtol=1e-2)
    assert not any(v.stop for v in _feed(sup, [1.0 * 2.0 ** k for k in range(20)]))


def test_a_jump_then_a_flat_error_is_a_stall_not_a_divergence():
    sup = Supervisor(divergence_trials=3, stall_trials=5, rtol=1e-3, atol=1e-12)
    vs = _feed(sup, [1.0, 0.5, 0.8] + [0.8] * 10)
    assert not any(v.stop for v in vs)
    assert [v.trial for v in vs if v.new_stall] == [6]   # no improvement below 0.5 in trials 2..6


def test_a_stall_is_reported_once_per_episode_and_a_real_improvement_ends_it():
    sup = Supervisor(divergence_trials=3, stall_trials=4, rtol=1e-2, atol=0.0)
    seq = [1.0, 0.5] + [0.5 * (1 - 0.002 * k) for k in range(1, 7)]  # improves by 0.2 % a trial: noise
    seq += [0.4]                                                        # a real improvement
    seq += [0.4] * 6 + [0.4 * (1 + 0.005)] * 2                          # flat again (and a little up)
    vs = _feed(sup, seq)
    assert [v.trial for v in vs if v.new_stall] == [5, 12]
    assert [v.trial for v in vs if v.stall_over] == [8]
    assert all(v.stalled for v in vs[5:8]) and not vs[8].stalled and not any(v.stop for v in vs)
    first = next(v for v in vs if v.new_stall)
    assert first.message.startswith("stalled: ") and "learning goes on" in first.message
    assert first.cause == "" and first.cause_kind == "" and math.isnan(first.limit_share)  # nothing to tell from
    assert "improved to 4.0000e-01" in vs[8].message


def test_no_stall_below_the_error_tolerance_or_at_the_round_off_floor():
    atol = 1e-14
    sup = Supervisor(stall_trials=3, rtol=1e-3, atol=atol)
    assert not any(v.stalled for v in _feed(sup, [1.0, 1e-3] + [0.9 * STALL_FLOOR_FACTOR * atol] * 10))
    sup = Supervisor(stall_trials=3, rtol=1e-3, atol=atol)
    assert [v.trial for v in _feed(sup, [1.0] + [1.1 * STALL_FLOOR_FACTOR * atol] * 6) if v.new_stall] == [4]
    # above the error tolerance a stall is reported; below it learning stops as converged
    sup = Supervisor(stall_trials=3, rtol=1e-3, atol=atol, error_tolerance=1e-3)
    vs = _feed(sup, [1.0] + [2e-3] * 5 + [0.5e-3])
    assert [v.trial for v in vs if v.new_stall] == [4] and vs[-1].stop.startswith("converged")
    assert not vs[-1].stalled


def test_a_failed_update_is_the_cause_it_reports_and_the_limit_share_reads_the_kept_error_at_the_limit():
    sup = Supervisor(stall_trials=2, rtol=1e-3, p=4, limits=(-1.0, 1.0),
                     kept=np.array([False, True, False, True]))
    failed = UpdateResult(ok=False, status="solver_failed", step=None, z_predicted=None, message="max iterations")
    vs = [sup.observe(j, x, np.zeros(4), failed, np.ones(4)) for j, x in enumerate([1.0, 0.5, 0.5, 0.5])]
    (stall,) = [v for v in vs if v.new_stall]
    assert stall.cause_kind == "update_failed" and "solver_failed: max iterations" in stall.cause
    # at the limit at samples 2 and 3 (1-based), kept samples 2 and 4: error 3 at sample 2, 1 at 4
    z = np.array([0.2, -1.0, 1.0 - 1e-9, 0.5])
    e = np.array([5.0, 3.0, 7.0, 1.0])
    assert sup.limit_share(z, e) == pytest.approx(9.0 / 10.0)
    assert math.isnan(Supervisor(p=4).limit_share(z, e))  # no limits: cannot tell


# =============================================================================== persistence


def test_saved_state_resumes_the_stall_episode_and_the_growth_run(tmp_path):
    design = build_design(IlcSettings())
    r = design.learner.initial_reference()
    sup = build_supervisor(design)
    flat = [0.3, 0.02] + [0.02] * (DEFAULT_STALL_TRIALS + 1)
    vs = _feed(sup, flat)
    assert [v.trial for v in vs if v.new_stall] == [DEFAULT_STALL_TRIALS + 1]
    path = tmp_path / "state.npz"
    save_state(path, design, len(flat), r, sup)
    st = load_state(path, design)
    again = build_supervisor(design)
    again.history, again.best_reference, again.best_trial = list(st.history), st.best_reference, st.best_trial
    again.best_rms, again.stopped = min(st.history), st.stopped
    v = again.observe(len(flat) + 1, 0.02, r)
    assert v.stalled and not v.new_stall  # the same episode: not reported again
    # two growths before the restart and one after make three in a row
    sup = build_supervisor(design)
    _feed(sup, [0.3, 0.02, 0.021, 0.022])
    save_state(path, design, 4, r, sup)
    st = load_state(path, design)
    again = build_supervisor(design)
    again.history, again.best_rms, again.best_trial = list(st.history), min(st.history), st.best_trial
    assert again.observe(5, 0.023, r).diverged


@pytest.mark.parametrize("change", [{"rate_limit": 5000.0}, {"step_bound": 0.5}, {"q_weight": 2.0},
                                    {"torque_base": "measured"}, {"s": 1e-5}])
def test_a_state_file_refuses_a_design_whose_law_changed(tmp_path, change):
    """The saved reference was learned, and kept feasible, under the old law and constraints."""
    design = build_design(IlcSettings())
    sup = build_supervisor(design)
    r = np.asarray(design.learner.reference, float)
    path = tmp_path / "state.npz"
    save_state(path, design, 1, r, sup)
    assert load_state(path, build_design(IlcSettings(solver="clarabel"))) is not None  # the same exact steps
    with pytest.raises(ValueError, match="another design"):
        load_state(path, build_design(IlcSettings(**change)))
