"""The compartment model's fit: the exact solution against ``solve_ivp``, and a full DE fit.

Data: the purifier-off trials of the sim corpus (``corpus/grid-sweep``, made by
``make corpus``; or the sessions given with ``--data``), the first ``--trials`` (100) of them;
without a corpus (or with ``--synthetic``), synthetic trials from the compartment model itself
(typical rates, 100 random cough cells, orientations and AC settings, 900 s at 10 s) plus
Gaussian noise of 0.002 (``delta`` 0.006). The JSON says which (``data``).

- Objective: the DE objective (:class:`~aerosafe_daq.models.compartment.Objective`) at one
  parameter vector (the fitted one), of the curves of the exact solution (eigen-decomposition,
  the code the fit uses) and of the curves of ``scipy.integrate.solve_ivp`` (RK45, rtol 1e-6,
  atol 1e-10: a step-by-step integrator, bin means from an integral state) on the same trials:
  the same function of two sets of curves, which must agree within 1 %, the exact one at least
  20x faster. Also the largest gap between the two sets of curves, over their peak. The exact
  timing is the best of 5 single-vector calls, and per vector inside a population of 88 (how
  DE calls it); solve_ivp runs once.
- Fit: ``CompartmentModel().fit`` with its defaults (seeded), timed (wall and CPU seconds, and
  the load average: the machine may be shared), on ``--cores`` (2) cores (the process is
  pinned to them when the machine has more).
- Recovery (synthetic data only): each fitted rate against the generating one, and the MRTE
  of the fit beside the truth's own against the same noisy trials (a cell whose true peak is
  below ``delta`` returns, in the noisy data, where its noise peaks: that floor is the
  noise's, not the fit's), and against the noise-free curves.

Targets (issue 7): exact >= 20x solve_ivp per objective evaluation, same answer within 1 %;
a full DE fit on 100 trials under 60 s on 2 cores; on synthetic data every rate within 10 %.
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import os
import sys


def _pin(cores: int) -> None:
    """Run on ``cores`` CPUs, BLAS threads included (before numpy is imported)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", str(cores))
    os.environ.setdefault("OMP_NUM_THREADS", str(cores))
    if hasattr(os, "sched_setaffinity") and len(os.sched_getaffinity(0)) > cores:
        os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[:cores])


def _args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", nargs="*", help="session folders (default: corpus/grid-sweep)")
    parser.add_argument("--synthetic", action="store_true",
                        help="use synthetic trials even when the corpus is there")
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--cores", type=int, default=2)
    return parser.parse_args()


ARGS = _args() if __name__ == "__main__" else None
if ARGS is not None:
    _pin(ARGS.cores)

import json  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass, replace  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aerosafe_daq.models import GridSpec, Normalization, Trials, load_trials, mrt, scores  # noqa: E402,I001
from aerosafe_daq.models.compartment import CompartmentModel, solve_ivp_reference  # noqa: E402

CORPUS = ROOT / "corpus" / "grid-sweep"
IVP = {"method": "RK45", "rtol": 1e-6, "atol": 1e-10}
TARGET_SPEEDUP, TARGET_AGREE, TARGET_FIT_S, TARGET_RATES = 20.0, 0.01, 60.0, 0.10
NOISE = 0.002
TYPICAL = {"exchange_per_s": {"off": 0.003, "low": 0.002, "high": 0.003},
           "loss_per_s": {"off": 0.02, "low": 0.03, "high": 0.045}, "jet_gain": 2.0,
           "volatile_share": 0.7, "evaporation_per_s": 0.04, "source_share": 0.3,
           "source_mass": 0.6}


@dataclass
class Data:
    trials: Trials
    description: str
    truth: CompartmentModel | None = None  # synthetic only: the generating model
    clean: np.ndarray | None = None  # synthetic only: its curves before the noise


def corpus_trials(paths: list[str] | None, n: int) -> Data | None:
    sources = [Path(p) for p in paths] if paths else ([CORPUS] if CORPUS.is_dir() else [])
    if not sources:
        return None
    trials = load_trials(sources)
    off = np.flatnonzero(trials.conditions["purifier_fan"].to_numpy() == 0)[:n]
    return Data(trials.subset(off), f"sim corpus: {', '.join(str(s) for s in sources)}")


def synthetic_trials(n: int, seed: int = 0) -> Data:
    grid = GridSpec(testbed="chamber-3x3", rows=3, cols=3, volume_m3=21.6, cell_volume_m3=2.4,
                    ac_locations=("east", "north"), ac_fans_m3_h={"low": 250.0, "high": 400.0},
                    purifier_cadr_m3_h={1: 66.8, 2: 116.9, 3: 167.0}, room_m=(3.0, 3.0, 2.4),
                    ac_positions_m={"north": (1.5, 2.85), "east": (2.85, 1.5)},
                    ac_directions={"north": "S", "east": "W"}, default_ac_location="north")
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        fan = str(rng.choice(["off", "low", "high"]))
        rows.append({"session": "synthetic", "trial": i, "setup": "", "layout": "base",
                     "cough_row": int(rng.integers(3)), "cough_col": int(rng.integers(3)),
                     "orientation": str(rng.choice(list("NESW"))), "ac_power": fan != "off",
                     "ac_fan": fan, "ac_location": "north", "purifier_row": -1,
                     "purifier_col": -1, "purifier_fan": 0, "cough_times_s": (0.0,)})
    frame = pd.DataFrame(rows)
    t_s = np.arange(0.0, 901.0, 10.0)
    truth = CompartmentModel.from_rates(grid, TYPICAL, t_s=t_s)
    clean = truth.predict(frame)
    y = clean + rng.normal(0.0, NOISE, (n, 9, t_s.size))
    delta = np.full((n, 9), 3 * NOISE)
    trials = Trials(t_s, y, delta, mrt(t_s, y, delta), frame, grid, Normalization())
    return Data(trials, f"synthetic: the compartment model's own curves + N(0, {NOISE})",
                truth, clean)


def best_of(fn, repeats: int) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def flat_rates(rates: dict) -> dict[str, float]:
    """``{"exchange_off": ..., "jet_gain": ...}`` of a ``rates_`` / TYPICAL dict."""
    out = {}
    for key in ("exchange_per_s", "loss_per_s"):
        out.update({f"{key.split('_')[0]}_{s}": float(v) for s, v in rates[key].items()})
    out.update({k: float(rates[k]) for k in ("jet_gain", "volatile_share", "evaporation_per_s",
                                             "source_share", "source_mass")})
    return out


def recovery(model: CompartmentModel, data: Data) -> dict:
    """Fitted against generating rates, and the MRTE of the fit beside the truth's."""
    got, true = flat_rates(model.rates_), flat_rates(TYPICAL)
    rel = {k: got[k] / true[k] - 1.0 for k in true}
    trials = data.trials
    clean = replace(trials, y=data.clean, mrt_s=mrt(trials.t_s, data.clean, trials.delta))
    return {"rates": {k: {"true": true[k], "fitted": got[k], "relative_error": rel[k]}
                      for k in true},
            "max_relative_error": max(abs(v) for v in rel.values()),
            # MRT of a noisy curve whose true peak is below delta is where its noise peaks:
            # the truth's own MRTE against the noisy trials is the floor the noise sets
            "mrte_s": {"fit_vs_noisy": scores(trials, model.predict(trials.conditions))["mrte_s"],
                       "truth_vs_noisy": scores(trials, data.clean)["mrte_s"],
                       "fit_vs_noise_free": scores(clean, model.predict(trials.conditions))[
                           "mrte_s"]}}


def main(args: argparse.Namespace) -> dict:
    loaded = None if args.synthetic else corpus_trials(args.data, args.trials)
    data = loaded if loaded is not None else synthetic_trials(args.trials)
    trials = data.trials
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None

    start, cpu = time.perf_counter(), time.process_time()
    model = CompartmentModel().fit(trials)
    fit_s, fit_cpu_s = time.perf_counter() - start, time.process_time() - cpu

    # one objective, its predictions by the exact solution and by solve_ivp
    _, objective = model.objective(trials)
    x = model.x_
    exact_s, exact = best_of(lambda: objective(x), 5)
    population = np.repeat(x[:, None], 88, axis=1)
    pop_s, _ = best_of(lambda: objective(population), 3)
    start = time.perf_counter()
    ivp_pred = solve_ivp_reference(trials.grid, model.layout_, x, trials.conditions,
                                   trials.t_s, objective.half_s, **IVP)
    ivp = objective.of(ivp_pred)
    ivp_s = time.perf_counter() - start
    exact_pred = model.predict(trials.conditions)
    curve_gap = float(np.max(np.abs(exact_pred - ivp_pred)) / np.max(np.abs(ivp_pred)))

    agree = abs(exact - ivp) / abs(ivp)
    speedup = ivp_s / exact_s
    met = {"speedup": bool(speedup >= TARGET_SPEEDUP), "agree": bool(agree <= TARGET_AGREE),
           "fit_s": bool(fit_s < TARGET_FIT_S)}
    out = {
        "benchmark": "compartment", "data": data.description, "trials": len(trials),
        "samples_per_trial": int(trials.y.shape[1] * trials.y.shape[2]),
        "cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
        else os.cpu_count(), "load_average_1min": load,
        "objective": {"exact": exact, "solve_ivp": ivp, "relative_difference": agree,
                      "curves_max_difference_over_peak": curve_gap,
                      "exact_s": exact_s, "exact_per_vector_in_population_s": pop_s / 88,
                      "solve_ivp_s": ivp_s, "solve_ivp_options": IVP, "speedup": speedup,
                      "speedup_in_population": ivp_s / (pop_s / 88)},
        "fit": {"seconds": fit_s, "cpu_seconds": fit_cpu_s, **model.fit_,
                "parameters": len(model.x_), "popsize": model.popsize,
                "maxiter": model.maxiter, "rates": model.rates_,
                "scores": scores(trials, exact_pred)},
    }
    if data.truth is not None:
        out["recovery"] = recovery(model, data)
        met["rates"] = bool(out["recovery"]["max_relative_error"] <= TARGET_RATES)
    out["targets"] = {"speedup_min": TARGET_SPEEDUP, "agree_within": TARGET_AGREE,
                      "fit_s_max": TARGET_FIT_S, "rates_within": TARGET_RATES,
                      "met": {**met, "all": all(met.values())}}
    return out


if __name__ == "__main__":
    print(json.dumps(main(ARGS), indent=2))
