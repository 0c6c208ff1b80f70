#!/usr/bin/env python3
"""Benchmark of learning without an exact model (``model_source: identified``), in-process, ROS-free.

    .venv/bin/python bench/identification.py [--cases NAME ...] [--no-estimators] [--out FILE]

Every case is one simulated plant (``sim_plant.physics``, continuous-time dynamics, clamped
actuator) off the ILC's nominal model (the reference scenario: I = 10, b = 1, tau = 0.02,
Kp = 1000, Kv = 0.14, P + rate feedback): each physical parameter off by +/-30 %, several at
once, gravity or Coulomb friction on, the PD or PID controller instead of P + rate feedback.
The desired trajectory is the Section VII optimal rotation of the nominal plant (it rides
the +/-115 N m limit), the law the constrained quadratic cost (every other sample kept), the
settings the node's defaults (s included). Per case:

- floor: the true constrained floor, the smallest kept-sample RMS error any reference can
  reach with the torque inside the limits at the sample times. Linear plants: from the true
  plant's exact lifted model (``core.models.reference_loop`` with the plant's own parameters,
  ``core.lifting.lift``), the constrained least-squares problem solved by the proximal
  iteration of the quadratic-cost law on the model itself (s = 1e-9, to a relative change
  below 1e-12), checked against an independent interior-point solve (``laws.constrained_floor``).
  Plants that are not linear (gravity, friction) have no exact lifted model: Gauss-Newton
  on the plant simulation itself (finite-difference Jacobians of the position and of the
  torque, the same QP per iteration), a local optimum.
- exact: the same law with the true plant's exact lifted model (linear plants), 10 trials:
  how far the law itself gets in that many trials (the floor is approached at a speed set by s).
- nominal: today's behaviour, the nominal model trusted as it is (``model_source: nominal``).
- identified (prior nominal, prior none): the identification trials, then 10 learning
  trials: the kept-sample error after the 10th, the first learning trial within target
  (2 x max(floor, exact, TRACKABLE): 1e-8 rad stands for "about 0"), the clamped samples
  after the third learning trial, the peak demanded torque of the learning trials.

Also (unless ``--no-estimators``): the estimator comparison behind the choice of the identified mode's
estimator (regularised FIR, i.e. kernel-based least squares on the Markov parameters,
against plain least squares and a low-order ARX fit on the same identification trials).

Writes bench/identification.json and prints the tables (the README's).
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
for pkg in ("ilc_qp_ros", "sim_plant", "ilc_qp_ros_msgs_py"):
    sys.path.insert(0, str(ROOT / pkg))

from ilc_qp_ros.core.deletion import Deletion  # noqa: E402
from ilc_qp_ros.core.identification import LiftedIdentifier, lifted_from_markov, probe_shapes  # noqa: E402
from ilc_qp_ros.core.laws import Limits, QuadraticCostILC, constrained_floor, project_feasible  # noqa: E402
from ilc_qp_ros.core.learner import IterativeLearner  # noqa: E402
from ilc_qp_ros.core.lifting import LiftedModel, lift  # noqa: E402
from ilc_qp_ros.core.models import reference_loop  # noqa: E402
from ilc_qp_ros.design import build_design  # noqa: E402
from ilc_qp_ros.settings import IlcSettings  # noqa: E402
from sim_plant.params import PlantParams  # noqa: E402
from sim_plant.physics import simulate_trial  # noqa: E402

LIMIT = 115.0
P = 100
LEARNING_TRIALS = 10
#: A floor below this counts as "the plant can track" (rad); the error targets use max(floor, exact).
TRACKABLE = 1e-8

NOMINAL = dict(I=10.0, b=1.0, tau=0.02, Kp=1000.0, Kv=0.14)
CASES: dict[str, dict[str, Any]] = {
    "nominal plant": {},
    "I -30 %": dict(I=7.0), "I +30 %": dict(I=13.0),
    "b -30 %": dict(b=0.7), "b +30 %": dict(b=1.3),
    "tau -30 %": dict(tau=0.014), "tau +30 %": dict(tau=0.026),
    "Kp -30 %": dict(Kp=700.0), "Kp +30 %": dict(Kp=1300.0),
    "Kv -30 %": dict(Kv=0.098), "Kv +30 %": dict(Kv=0.182),
    "I +25 %, b -25 %, tau +30 %, Kp -20 %, Kv +20 %": dict(I=12.5, b=0.75, tau=0.026, Kp=800.0, Kv=0.168),
    "I -25 %, tau -30 %, Kp +30 %, Kv -30 %": dict(I=7.5, tau=0.014, Kp=1300.0, Kv=0.098),
    "gravity 30 N m": dict(gravity_torque=30.0),
    "Coulomb friction 5 N m": dict(coulomb_friction=5.0),
    "PD (Kd 140 N m s/rad)": dict(controller="pd", Kd=140.0),
    "PID (Kd 140, Ki 2000)": dict(controller="pid", Kd=140.0, Ki=2000.0),
}


def plant(case: dict[str, Any], noise_std: float = 0.0) -> PlantParams:
    return PlantParams().replace(**case, noise_std=noise_std)


def is_linear(pp: PlantParams) -> bool:
    return pp.linear_mechanics


def true_model(pp: PlantParams) -> LiftedModel:
    """The true plant's exact lifted model, from its own parameters (the core's models)."""
    keys = {k: getattr(pp, k) for k in ("I", "b", "tau", "Kp", "Kv", "Kd", "Ki", "T", "controller")}
    return lift(reference_loop(keys), pp.p)


def desired() -> np.ndarray:
    design = build_design(IlcSettings())
    return design.learner.y_desired.copy()


def kept_rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(Deletion.every_other(P).apply(e) ** 2)))


# ----------------------------------------------------------------------------- floors


def floor_linear(model: LiftedModel, y_star: np.ndarray) -> dict[str, float]:
    """min ||e_D|| s.t. |Pz r + z_free| <= LIMIT: the proximal iteration of the law on the exact model.

    Checked by an independent interior-point solve (``laws.constrained_floor``) where the floor is not zero; where it
    is (the plant can track), the reference found is its own certificate: zero error, torque
    inside the limits (``floor_peak_torque``).
    """
    limits = Limits(-LIMIT, LIMIT)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        law = QuadraticCostILC(model, s=1e-9, deletion="every_other", limits=limits, warn_sampled_zero=False)
    r = project_feasible(model, limits, y_star).r
    best, best_r = math.inf, r
    for _ in range(400):
        y, z = model.predict(r)
        e = y_star - y
        rms = kept_rms(e)
        done = best < math.inf and abs(best - rms) <= 1e-12 * max(best, 1e-300)
        if rms < best:
            best, best_r = rms, r
        if done:
            break
        res = law.update(e, z)
        if not res.ok or res.step is None:
            break
        r = r + res.step
    peak = float(np.max(np.abs(model.predict(best_r)[1])))
    check = _floor_clarabel(model, y_star) if best > TRACKABLE else math.nan
    return {"floor": best, "floor_check": check, "floor_peak_torque": peak, "floor_method": "exact lifted model"}


def _floor_clarabel(model: LiftedModel, y_star: np.ndarray) -> float:
    """The same floor by one interior-point solve (``laws.constrained_floor``), as a cross-check."""
    return constrained_floor(model, Limits(-LIMIT, LIMIT), y_star, Deletion.every_other(P))[0]


def floor_nonlinear(pp: PlantParams, y_star: np.ndarray, r0: np.ndarray, iterations: int = 30) -> dict[str, float]:
    """Damped Gauss-Newton on the plant simulation itself (plants that are not linear).

    From the nominal first command scaled until the plant does not clamp, per iteration: the
    plant's finite-difference Jacobians of the position and of the unclamped (demanded) torque at
    the current reference, the constrained QP of the quadratic-cost law on them (s = 1e-4, a
    damped step, until it stops gaining; then s = 1e-8), and a backtracking line search on the true
    plant (the step is halved until the demanded torque is inside the limits and the kept error
    falls). The floor is the last error: a local optimum of the true constrained problem, not a
    certified global one.
    """
    h = 1e-6

    def evaluate(r: np.ndarray) -> tuple[float, float, Any]:
        t = simulate_trial(pp, r)
        return kept_rms(y_star - t.position[1:]), t.peak_demanded, t

    r = r0.copy()
    rms, peak, base = evaluate(r)
    while peak > LIMIT * (1 - 1e-3):  # start where the plant does not clamp: its Jacobian is that of the limits
        r = r0[0] + (LIMIT * (1 - 2e-3) / peak) * (r - r0[0])
        rms, peak, base = evaluate(r)
    hist = [(rms, peak)]
    s_gain = 1e-4
    for _ in range(iterations):
        y0, z0 = base.position[1:], base.demanded_torque[1:]
        J = np.empty((P, P))
        Jz = np.empty((P, P))
        for i in range(P):
            rr = r.copy()
            rr[i] += h
            t = simulate_trial(pp, rr)
            J[:, i] = (t.position[1:] - y0) / h
            Jz[:, i] = (t.demanded_torque[1:] - z0) / h
        M = LiftedModel(p=P, m=1, ny=1, nz=1, P=J, Pz=Jz, y_free=y0 - J @ r, z_free=z0 - Jz @ r, z_names=("u",))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            inner = LIMIT * (1 - 1e-6)  # room for the torque's curvature along the step
            law = QuadraticCostILC(M, s=s_gain, deletion="every_other", limits=Limits(-inner, inner),
                                   warn_sampled_zero=False)
        res = law.update(y_star - y0, z0)
        if not res.ok or res.step is None:
            break
        alpha, accepted = 1.0, False
        while alpha >= 1.0 / 256:
            cand = r + alpha * res.step
            c_rms, c_peak, c_base = evaluate(cand)
            if c_peak <= LIMIT * (1 + 1e-9) and c_rms < rms:
                accepted = True
                break
            alpha *= 0.5
        if not accepted or rms - c_rms <= 1e-6 * rms:
            if s_gain > 1e-8:  # the damped phase is over: the undamped Gauss-Newton steps to the optimum
                s_gain = 1e-8
                if accepted:
                    r, rms, peak, base = cand, c_rms, c_peak, c_base
                    hist.append((rms, peak))
                continue
            if accepted:
                r, rms, peak, base = cand, c_rms, c_peak, c_base
                hist.append((rms, peak))
            break
        r, rms, peak, base = cand, c_rms, c_peak, c_base
        hist.append((rms, peak))
    floor = rms
    return {"floor": floor, "floor_check": math.nan, "floor_peak_torque": peak,
            "floor_method": "damped Gauss-Newton on the plant simulation", "floor_iterates": hist}


# ----------------------------------------------------------------------------- runs


@dataclass
class Run:
    rows: list[dict[str, Any]] = field(default_factory=list)

    def learning(self) -> list[dict[str, Any]]:
        return [r for r in self.rows if r["phase"] == "learning"]

    def summary(self, target: float, trackable: bool) -> dict[str, Any]:
        learn = self.learning()[:LEARNING_TRIALS]
        rms = [r["rms"] for r in learn]
        within = next((i + 1 for i, x in enumerate(rms) if x <= target), None)
        after3 = sum(r["saturated"] for r in learn[3:])
        out = {
            "identification_trials": sum(1 for r in self.rows if r["phase"] == "identification"),
            "learning_trials": len(learn), "reached": rms[-1] if rms else math.nan,
            "best": min(rms) if rms else math.nan, "within_target_at": within, "target": target,
            "clamped_after_3": after3, "clamped_learning": sum(r["saturated"] for r in learn),
            "clamped_identification": sum(r["saturated"] for r in self.rows if r["phase"] == "identification"),
            "peak_demanded": max((r["demanded"] for r in learn), default=math.nan),
            "peak_demanded_identification": max((r["demanded"] for r in self.rows if r["phase"] == "identification"),
                                                default=math.nan),
            "rms": rms,
        }
        out["meets"] = bool(out["identification_trials"] <= 3 and within is not None
                            and (not trackable or after3 == 0))
        return out


def run_node_design(case: dict[str, Any], settings: dict[str, Any], trials_learning: int = LEARNING_TRIALS,
                    noise_std: float = 0.0, max_trials: int = 30) -> Run:
    """The node's design (build_design) against the plant, in-process."""
    pp = plant(case, noise_std)
    design = build_design(IlcSettings.from_mapping(settings))
    learner = design.learner
    identified = design.identified
    r = learner.initial_reference()
    rng = np.random.default_rng(1)
    run = Run()
    while len(run.learning()) < trials_learning and len(run.rows) < max_trials:
        noise = rng.normal(0.0, noise_std, P + 1) if noise_std > 0 else None
        res = simulate_trial(pp, r, noise=noise)
        y = res.measured[1:]
        e = design.learner.y_desired - y
        row = {"rms": kept_rms(e), "demanded": res.peak_demanded, "saturated": res.saturated_samples,
               "phase": learner.phase if identified else "learning"}
        if identified:
            out = learner.observe(y, res.applied_torque[1:], res.saturated,
                                  reset=np.array([res.measured[0], res.applied_torque[0]]),
                                  applied=res.applied_torque[:, None])
            row.update(status=out.status, backoff=float(out.values.get("backoff", "nan")),
                       prediction_error_z=float(out.values.get("prediction_error_z_max", "nan")),
                       deletion=out.values.get("deletion"))
            r = out.reference
        else:
            r_next, _ = learner.update(y, None)
            if r_next is not None:
                r = r_next
        run.rows.append(row)
    return run


def run_exact(case: dict[str, Any], y_star: np.ndarray, s: float) -> Run:
    """The same law with the true plant's exact lifted model (linear plants)."""
    pp = plant(case)
    model = true_model(pp)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        law = QuadraticCostILC(model, s=s, deletion="every_other", limits=Limits(-LIMIT, LIMIT), dt=pp.T)
        learner = IterativeLearner(law, y_star, dt=pp.T)
    r = learner.initial_reference()
    run = Run()
    for _ in range(LEARNING_TRIALS):
        res = simulate_trial(pp, r)
        run.rows.append({"rms": kept_rms(y_star - res.position[1:]), "demanded": res.peak_demanded,
                         "saturated": res.saturated_samples, "phase": "learning"})
        r_next, _ = learner.update(res.position[1:], None)
        if r_next is not None:
            r = r_next
    return run


def case_row(name: str, case: dict[str, Any], y_star: np.ndarray) -> dict[str, Any]:
    t0 = time.perf_counter()
    pp = plant(case)
    s_gain = IlcSettings().s  # the node's default, as every run here uses
    if is_linear(pp):
        fl = floor_linear(true_model(pp), y_star)
        exact = run_exact(case, y_star, s_gain).summary(math.inf, False)
    else:
        nominal = build_design(IlcSettings())
        fl = floor_nonlinear(pp, y_star, nominal.learner.initial_reference())
        exact = None
    floor = fl["floor"]
    ref = max(floor, exact["reached"] if exact else 0.0, TRACKABLE)
    target = 2.0 * ref
    trackable = floor <= TRACKABLE
    out: dict[str, Any] = {"case": name, "plant": case, **fl, "trackable": trackable, "exact": exact,
                           "nominal": run_node_design(case, {}).summary(target, trackable)}
    for prior in ("nominal", "none"):
        run = run_node_design(case, {"model_source": "identified", "identification.prior": prior})
        summ = summ_ = run.summary(target, trackable)
        summ_["trials"] = run.rows
        out[f"identified_{prior}"] = summ
    out["seconds"] = time.perf_counter() - t0
    return out


# ----------------------------------------------------------------------------- estimators


def _arx_lifted(trials, n: int, p: int) -> tuple[np.ndarray, np.ndarray]:
    """ARX(n, n) on trial differences (free response cancels; rows k >= n), realised and lifted: (P, Pz)."""
    from ilc_qp_ros.core.lifting import toeplitz

    out = []
    for ch in ("y", "z"):
        rows, rhs = [], []
        base = trials[0]
        for t in trials[1:]:
            dr = t["r"] - base["r"]
            dd = t[ch] - base[ch]
            for k in range(n, p):
                rows.append(np.concatenate([-dd[k - n:k][::-1], dr[k - n + 1:k + 1][::-1]]))
                rhs.append(dd[k])
        th, *_ = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)
        a, b = th[:n], th[n:]
        # impulse response of d(k) = -sum a_i d(k-i) + sum b_i dr(k+1-i): h[k] = response at row k to dr(0)
        h = np.zeros(p)
        for k in range(p):
            acc = b[k] if k < n else 0.0
            acc -= sum(a[i] * h[k - 1 - i] for i in range(n) if k - 1 - i >= 0)
            h[k] = acc
        out.append(toeplitz(h.reshape(p, 1, 1)))
    return out[0], out[1]


def estimators(noise_levels=(0.0, 1e-4)) -> list[dict[str, Any]]:
    """The identification trials of the identified mode (prior none), three estimators, error of the maps."""
    y_star = desired()
    results = []
    for name in ("nominal plant", "I +30 %", "PD (Kd 140 N m s/rad)"):
        for noise in noise_levels:
            pp = plant(CASES[name], noise)
            truth = true_model(pp)
            shapes = probe_shapes(y_star, P, 1, 3, excitation=0.05, seed=0)
            rng = np.random.default_rng(3)
            trials = []
            for k, sh in enumerate(shapes):
                g = 0.05 * (k + 1)
                r = y_star[0] + g * (sh - y_star[0])
                res = simulate_trial(pp, r, noise=rng.normal(0, noise, P + 1) if noise else None)
                trials.append({"r": r, "y": res.measured[1:], "z": res.applied_torque[1:]})
            row: dict[str, Any] = {"case": name, "noise_std": noise}
            # regularised FIR (the identified mode's estimator)
            t0 = time.perf_counter()
            ident = LiftedIdentifier(P, 1, 1, 1, dt=pp.T)
            for t in trials:
                ident.add(ident.check(t["r"], t["y"], t["z"]))
            ident.fit()
            M = ident.model()
            row["fir_regularised"] = _errors(M.P, M.Pz, truth, time.perf_counter() - t0, ident.realization().zeros)
            # plain least squares on the same structure (no prior): minimum-norm solution
            t0 = time.perf_counter()
            s = ident.structure
            Phi = np.vstack([s.regressor(t["r"]) for t in trials])
            maps = []
            for ch in ("y", "z"):
                th = np.linalg.lstsq(Phi, np.concatenate([t[ch] for t in trials]), rcond=None)[0]
                h, c, _f = s.split(th)
                maps.append(lifted_from_markov(h[None], c[None], P))
            row["fir_least_squares"] = _errors(maps[0], maps[1], truth, time.perf_counter() - t0, None)
            for n in (4, 6):
                t0 = time.perf_counter()
                Pa, Pza = _arx_lifted(trials, n, P)
                row[f"arx_{n}"] = _errors(Pa, Pza, truth, time.perf_counter() - t0, None)
            results.append(row)
    return results


def _errors(Pm: np.ndarray, Pzm: np.ndarray, truth: LiftedModel, seconds: float, zeros) -> dict[str, Any]:
    rel = lambda A, B: float(np.linalg.norm(A - B) / np.linalg.norm(B))  # noqa: E731
    # the torque change of a typical first learning step (from a probe to the desired trajectory)
    y_star = desired()
    step = y_star - 0.15 * y_star
    dz_true, dz = truth.Pz @ step, Pzm @ step
    out = {"P_rel": rel(Pm, truth.P), "Pz_rel": rel(Pzm, truth.Pz),
           "step_torque_err": float(np.max(np.abs(dz - dz_true))), "seconds": seconds}
    if zeros is not None:
        out["zeros_outside"] = [[round(float(z.real), 3), round(float(z.imag), 3)] for z in zeros if abs(z) > 1.001]
    return out


# ----------------------------------------------------------------------------- output


def _fmt(x: Any, f: str = ".2e") -> str:
    if x is None:
        return "-"
    if isinstance(x, float) and not math.isfinite(x):
        return "-"
    return format(x, f)


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| plant | floor | exact (10) | nominal: reached / clamped | prior | ID trials | reached (10) | "
             "within 2x at | clamped after 3rd | peak demanded | met |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        nom = r["nominal"]
        for prior in ("nominal", "none"):
            s = r[f"identified_{prior}"]
            first = prior == "nominal"
            lines.append(
                f"| {r['case'] if first else ''} | {_fmt(r['floor']) if first else ''} | "
                f"{_fmt(r['exact']['reached']) if first and r['exact'] else ('' if not first else 'n/a')} | "
                f"{(_fmt(nom['reached']) + ' / ' + str(nom['clamped_learning'])) if first else ''} | {prior} | "
                f"{s['identification_trials']} | {_fmt(s['reached'])} | {s['within_target_at'] or '-'} | "
                f"{s['clamped_after_3']} | {_fmt(s['peak_demanded'], '.1f')} | {'yes' if s['meets'] else 'no'} |")
    return "\n".join(lines)


def estimator_table(rows: list[dict[str, Any]]) -> str:
    lines = ["| plant | noise (rad) | estimator | rel. error P | rel. error Pz "
             "| torque error of a first step (N m) | ms |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        for key, label in (("fir_regularised", "regularised FIR (TC kernel)"), ("fir_least_squares", "FIR, plain LS"),
                           ("arx_4", "ARX(4,4)"), ("arx_6", "ARX(6,6)")):
            e = r[key]
            lines.append(f"| {r['case']} | {r['noise_std']:g} | {label} | {e['P_rel']:.1e} | {e['Pz_rel']:.1e} | "
                         f"{e['step_torque_err']:.3g} | {1e3 * e['seconds']:.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", nargs="*", default=None, help="case names (default: all)")
    ap.add_argument("--no-estimators", action="store_true", help="skip the estimator comparison")
    ap.add_argument("--out", type=Path, default=HERE / "identification.json")
    a = ap.parse_args(argv)
    y_star = desired()
    names = a.cases or list(CASES)
    rows = []
    for name in names:
        row = case_row(name, CASES[name], y_star)
        rows.append(row)
        s1, s2 = row["identified_nominal"], row["identified_none"]
        print(f"{name}: floor {row['floor']:.3e} (check {row['floor_check']:.3e}); identified (nominal) "
              f"{s1['reached']:.3e} in {s1['identification_trials']}+{s1['learning_trials']} trials, "
              f"(none) {s2['reached']:.3e}; {row['seconds']:.1f} s", flush=True)
    est = [] if a.no_estimators else estimators()
    doc = {"machine": {"python": platform.python_version(), "processor": platform.processor() or platform.machine()},
           "settings": {"law": "quadratic_cost", "s": IlcSettings().s, "deletion": "every_other", "limits": LIMIT,
                        "p": P,
                        "learning_trials": LEARNING_TRIALS},
           "cases": rows, "estimators": est}
    a.out.write_text(json.dumps(doc, indent=1, default=float) + "\n")
    print()
    print(table(rows))
    if est:
        print()
        print(estimator_table(est))
    print(f"\nwrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
