"""How long a calibration takes: a local process pool against a Dask LocalCluster.

The problem is the one ``aerosafe sim calibrate`` solves on a lab's recordings: 10 runs of
17 minutes each (2 min baseline + 15 min record after one cough) on the chamber
(``protocols/testbeds/chamber-3x3.yaml``, nine SPS30s), under varied conditions (the
cougher's cell and heading, the AC off / on low / on high, the Core 200S at fan 3 on a
corner cell or off), fitted over the CLI's default free parameters
(``calibrate.FREE_DEFAULT``) with a gain per sensor, at the fitting twin's 0.2 m grid.

The "recordings" are synthetic: the twin itself (``calibrate.simulate_case``, same grid) with
hidden parameters unlike the defaults (:data:`HIDDEN`), read through SPS30-like noise (a
gain per unit of a few per cent, 1.5 % precision, counting scatter of a few tenths of ug/m3
at background, readings rounded to 0.1 ug/m3); each run's baseline gives its sensors'
baseline and return threshold as ``calibrate._case`` takes them from a recording. So the
objective at the hidden parameters is the floor the search can reach (noise only), and the
recovered parameters can be set beside the hidden ones.

Timed, in this order, each with the flow and transport caches emptied first (every worker
builds its own, as on a cluster):

- serial: ``mapper(workers=1)``, a few evaluations one by one (the search's start point with
  the configurations built from scratch, then the hidden point and random points with them
  cached): the baseline the pool is compared against;
- ``fit(problem, mapper, budget=B)`` with ``mapper(workers=2)`` (a process pool);
- the same with ``mapper(LocalCluster(n_workers=2, threads_per_worker=1, processes=True))``.

Same seed, same budget: a noise-free twin gives both backends the same losses, so CMA-ES
takes the same path on both (``same_search``; false when the simulator's files changed
during the run, ``sources_changed_during_run``, since Dask's workers import them afresh).
Start-up (pool processes, cluster and client, a first trivial task on each worker) is timed
apart from the fit; each fit ends with one re-score of the best point in this process
(``fit`` solves the sensor gains there), timed apart too and left out of
``s_per_evaluation``. ``ideal_speed_up``: a generation's points
over the rounds two workers need for them. ``--budget`` sets B (default: the whole script in
under 10 minutes on two idle cores; CMA-ES stops once it has made more than B evaluations, a
whole generation at a time); ``--quick`` is one generation and one cached serial evaluation
(about a minute).

Prints one JSON object. No target: the figures say what a lab's calibration costs here and
whether the cluster's overhead matters at this size (``dask_over_pool_wall``).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import hashlib
import json
import logging
import math
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aerosafe_daq.catalog import PURIFIERS  # noqa: E402
from aerosafe_daq.protocol import load_testbed  # noqa: E402
from aerosafe_daq.protocol.plan import (  # noqa: E402
    AcState,
    CoughSequence,
    PurifierState,
    SettleRule,
    Trial,
)
from aerosafe_daq.sim import calibrate as calibrate_module  # noqa: E402
from aerosafe_daq.sim import world as world_module  # noqa: E402
from aerosafe_daq.sim.calibrate import (  # noqa: E402
    FREE_DEFAULT,
    Case,
    Problem,
    fit,
    objective,
    simulate_case,
)
from aerosafe_daq.sim.parallel import mapper  # noqa: E402
from aerosafe_daq.sim.twin import DEFAULTS, PARAMETERS, TwinParameters  # noqa: E402

TESTBED = load_testbed(ROOT / "protocols" / "testbeds" / "chamber-3x3.yaml")
RESOLUTION_M = 0.2
BASELINE_S = 120.0
RECORD_S = 900.0
WORKERS = 2
DEFAULT_BUDGET = 125
"""Twin evaluations per fit. CMA-ES (9 points a generation for 7 free parameters) stops once
it has made more than the budget, so 125 is 14 generations, 126 evaluations."""
HIDDEN = TwinParameters(natural_mixing_m_s=0.03, jet_mixing=0.4, volatile_fraction=0.9,
                        evaporation_s=90.0, ac_filter_efficiency=0.3)
"""The room the synthetic runs were "recorded" in."""
RUNS = (  # cough cell, heading, AC fan (None: off), purifier cell (None: off)
    ((0, 2), "N", None, None),
    ((1, 1), "E", "low", (0, 0)),
    ((2, 0), "S", "high", None),
    ((0, 0), "N", "low", (2, 2)),
    ((1, 2), "W", None, (0, 0)),
    ((2, 1), "S", "high", (0, 0)),
    ((0, 1), "N", "high", None),
    ((1, 0), "E", None, (2, 2)),
    ((2, 2), "W", "low", None),
    ((1, 1), "S", None, None),
)
# SPS30-like noise (sim/sps30.py): unit gains, precision, counting scatter at background
GAIN_SPREAD = 0.03
PRECISION = 0.015
BACKGROUND_UG_M3 = 3.0
COUNTING_SD_AT_BACKGROUND = 0.3


# ---- the synthetic recordings ----------------------------------------------------------------
def trial_of(index: int, cell, heading: str, fan: str | None, purifier) -> Trial:
    ac = (AcState(True, fan, TESTBED.ac.default_location, TESTBED.ac.fans[fan]) if fan
          else AcState(False))
    cadr = PURIFIERS["core-200s"].cadr_m3_per_s[3]
    pur = PurifierState(True, purifier, False, 3, cadr) if purifier else PurifierState(False)
    return Trial(index, 0, 0, cell, heading, ac, pur, CoughSequence(1, 60.0, 0.95, 3.0),
                 BASELINE_S, RECORD_S, SettleRule("none"))


def _label(trial: Trial) -> str:
    cell = f"{trial.cough_cell[0]},{trial.cough_cell[1]}"
    return f"cough {cell} {trial.orientation}, AC {trial.ac.label()}, purifier " \
           f"{trial.purifier.label()}"


def _read(rng: np.random.Generator, gains: np.ndarray, excess: np.ndarray) -> np.ndarray:
    """What the sensors (rows) report of background plus ``excess`` (ug/m3)."""
    true = BACKGROUND_UG_M3 + np.maximum(excess, 0.0)
    precision = 1 + PRECISION * np.clip(rng.standard_normal(true.shape), -3, 3)
    counting = COUNTING_SD_AT_BACKGROUND * np.sqrt(true / BACKGROUND_UG_M3)
    reading = gains[:, None] * true * precision + counting * rng.standard_normal(true.shape)
    return np.round(np.maximum(reading, 0.0), 1)


def recorded_cases(seed: int) -> tuple[list[Case], dict[str, float]]:
    """The 10 runs as ``Case`` objects (``t`` 0..900 s) and the units' hidden gains."""
    rng = np.random.default_rng(seed)
    sensors = [s.id for s in TESTBED.sensors]
    gains = 1 + GAIN_SPREAD * np.clip(rng.standard_normal(len(sensors)), -3, 3)
    t = np.arange(0.0, RECORD_S + 1)
    cases = []
    for index, (cell, heading, fan, purifier) in enumerate(RUNS):
        trial = trial_of(index, cell, heading, fan, purifier)
        blank = Case(f"run-{index:02d}", f"run-{index:02d}#0", trial, TESTBED.aerosol,
                     sensors, t, np.zeros((len(sensors), len(t))), np.ones(len(sensors)))
        truth = simulate_case(TESTBED, blank, HIDDEN, RESOLUTION_M)
        pre = _read(rng, gains, np.zeros((len(sensors), int(BASELINE_S))))
        post = _read(rng, gains, truth)
        base = np.median(pre, axis=1)
        noise = 1.4826 * np.median(np.abs(pre - base[:, None]), axis=1)
        blank.excess = post - base[:, None]
        blank.delta = np.maximum(3 * noise, 1.0)
        cases.append(blank)
    return cases, dict(zip(sensors, gains.tolist(), strict=True))


# ---- timing ----------------------------------------------------------------------------------
def _sources_digest() -> str:
    """The simulator's code and data as the workers would import them from disk: the pool's
    forked workers inherit this process's modules, Dask's spawned ones read the files when
    the cluster starts, so an edit in between gives the two different twins."""
    digest = hashlib.sha256()
    for path in sorted((ROOT / "aerosafe_daq").rglob("*")):
        if path.suffix in (".py", ".yaml") and path.is_file():
            digest.update(path.read_bytes())
    return digest.hexdigest()


def _unit(name: str, value: float) -> float:
    """A parameter's value where the search keeps it (log where it spans decades)."""
    return math.log(value) if PARAMETERS[name].log else value


def _warm_up(_item: int) -> int:
    """A worker's first task: the simulator imported, nothing computed (the short sleep lets
    every worker take one)."""
    import aerosafe_daq.sim.calibrate  # noqa: F401

    time.sleep(0.05)
    return os.getpid()


@contextlib.contextmanager
def _timed_rescore():
    """Seconds of the ``score`` calls made in this process (``fit``'s final re-score)."""
    original = calibrate_module.score
    spent = [0.0]

    @functools.wraps(original)
    def timed(*args, **kwargs):
        began = time.perf_counter()
        try:
            return original(*args, **kwargs)
        finally:
            spent[0] += time.perf_counter() - began

    calibrate_module.score = timed
    try:
        yield spent
    finally:
        calibrate_module.score = original


def serial(problem: Problem, points: list[np.ndarray]) -> dict:
    """One evaluation at a time in this process: the first builds the configurations."""
    world_module._CACHE.clear()
    f = functools.partial(objective, problem=problem)
    seconds, losses = [], []
    with mapper(workers=1) as run:
        for x in points:
            began = time.perf_counter()
            losses += run(f, [x])
            seconds.append(time.perf_counter() - began)
    cached = seconds[1:]
    return {"workers": 1, "evaluations": len(points),
            "first_evaluation_s": round(seconds[0], 3),
            "s_per_evaluation": round(float(np.mean(cached)), 3) if cached else None,
            "objective_at_start": round(losses[0], 5),
            "objective_at_hidden": round(losses[1], 5) if len(losses) > 1 else None}


def timed_fit(problem: Problem, run, budget: int, seed: int, hidden: dict,
              gains: dict[str, float]) -> dict:
    with _timed_rescore() as rescore:
        began = time.perf_counter()
        result = fit(problem, run, budget=budget, seed=seed)
        wall = time.perf_counter() - began
    recovered = {k: v for k, v in result.params.values().items() if k in problem.free}
    population = result.evaluations // max(len(result.history), 1)
    searching = wall - rescore[0]
    geomean = math.exp(np.mean(np.log(list(gains.values()))))
    gain_error = max(abs(result.params.sensor_gains.get(s, 1.0) - g / geomean)
                     for s, g in gains.items())
    return {"wall_s": round(wall, 2), "evaluations": result.evaluations,
            "generations": len(result.history), "population": population,
            "s_per_evaluation": round(searching / result.evaluations, 3),
            "final_rescore_in_this_process_s": round(rescore[0], 3),
            "objective": round(result.loss, 5),
            "history": [round(h, 5) for h in result.history],
            "parameters": {k: {"recovered": round(v, 4), "hidden": hidden[k]}
                           for k, v in recovered.items()},
            "sensor_gain_error_max": round(gain_error, 4)}


def pool_fit(problem: Problem, budget: int, seed: int, hidden: dict, gains: dict) -> dict:
    world_module._CACHE.clear()  # the forked workers start without flows, as Dask's do
    began = time.perf_counter()
    with mapper(workers=WORKERS) as run:
        pids = set(run(_warm_up, range(2 * WORKERS)))
        start_up = time.perf_counter() - began
        out = timed_fit(problem, run, budget, seed, hidden, gains)
    return {"backend": f"process pool, mapper(workers={WORKERS})", "workers": WORKERS,
            "start_up_s": round(start_up, 3), "worker_processes_seen": len(pids), **out}


def dask_fit(problem: Problem, budget: int, seed: int, hidden: dict, gains: dict) -> dict:
    from distributed import LocalCluster

    world_module._CACHE.clear()
    began = time.perf_counter()
    cluster = LocalCluster(n_workers=WORKERS, threads_per_worker=1, processes=True,
                           dashboard_address=None, silence_logs=logging.ERROR)
    cluster_s = time.perf_counter() - began
    try:
        began = time.perf_counter()
        with mapper(cluster) as run:
            client_s = time.perf_counter() - began
            pids = set(run(_warm_up, range(2 * WORKERS)))
            start_up = cluster_s + (time.perf_counter() - began)
            out = timed_fit(problem, run, budget, seed, hidden, gains)
    finally:
        cluster.close()
    return {"backend": f"Dask LocalCluster({WORKERS} workers x 1 thread, processes)",
            "workers": WORKERS, "cluster_start_s": round(cluster_s, 3),
            "client_connect_s": round(client_s, 3), "start_up_s": round(start_up, 3),
            "worker_processes_seen": len(pids), **out}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="one CMA-ES generation per backend, one cached serial evaluation")
    parser.add_argument("--budget", type=int, default=None,
                        help=f"twin evaluations per fit (default {DEFAULT_BUDGET}; --quick: 8, "
                        "one generation)")
    parser.add_argument("--serial", type=int, default=None,
                        help="serial evaluations of the baseline (default 4; --quick: 2)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    budget = args.budget or (8 if args.quick else DEFAULT_BUDGET)
    n_serial = max(args.serial or (2 if args.quick else 4), 2)
    load_before = os.getloadavg()
    sources = _sources_digest()
    began = time.perf_counter()
    cases, gains = recorded_cases(args.seed)
    synthesis_s = time.perf_counter() - began
    problem = Problem(TESTBED, cases, FREE_DEFAULT, DEFAULTS, RESOLUTION_M, True)
    hidden = {k: getattr(HIDDEN, k) for k in problem.free}
    low, high = np.array(problem.bounds()).T
    start = np.array([calibrate_module._default_unit(problem, n) for n in problem.free])
    truth = np.array([_unit(n, v) for n, v in hidden.items()])
    rng = np.random.default_rng(args.seed + 1)
    points = [start, truth] + [low + (high - low) * rng.random(len(low))
                               for _ in range(n_serial - 2)]
    baseline = serial(problem, points)
    pool = pool_fit(problem, budget, args.seed, hidden, gains)
    dask = dask_fit(problem, budget, args.seed, hidden, gains)
    for backend in (pool, dask):
        backend["speed_up_vs_serial"] = (round(baseline["s_per_evaluation"]
                                               / backend["s_per_evaluation"], 2)
                                         if baseline["s_per_evaluation"] else None)
        population = backend["population"]  # a generation's last round may leave one idle
        backend["ideal_speed_up"] = round(population / math.ceil(population / WORKERS), 2)
    result = {
        "benchmark": "calibration: process pool vs Dask LocalCluster",
        "quick": args.quick,
        "host": {"cpus": os.cpu_count(), "python": platform.python_version(),
                 "platform": platform.platform(),
                 "loadavg_1min_before_after": [round(load_before[0], 2),
                                               round(os.getloadavg()[0], 2)]},
        "problem": {"testbed": TESTBED.name, "runs": len(cases),
                    "run_s": BASELINE_S + RECORD_S, "baseline_s": BASELINE_S,
                    "record_s": RECORD_S, "sensors": len(TESTBED.sensors),
                    "resolution_m": RESOLUTION_M, "free": list(problem.free),
                    "fit_gains": True, "budget": budget, "seed": args.seed,
                    "conditions": [_label(c.trial) for c in cases]},
        "synthesis_s": round(synthesis_s, 2),
        "serial": baseline,
        "pool": pool,
        "dask": dask,
        "same_search": bool(pool["history"] == dask["history"]
                            and pool["evaluations"] == dask["evaluations"]),
        "sources_changed_during_run": _sources_digest() != sources,
        "dask_over_pool_wall": round(dask["wall_s"] / pool["wall_s"], 3),
        "dask_over_pool_wall_with_start_up": round(
            (dask["wall_s"] + dask["start_up_s"]) / (pool["wall_s"] + pool["start_up_s"]), 3),
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
