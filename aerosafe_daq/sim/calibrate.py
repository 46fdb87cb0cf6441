"""Fit a room's twin to its own recordings: ``aerosafe sim calibrate``.

A *case* is one recorded release: its conditions (where the cougher stood and faced, the AC,
the purifier, how much fog) and what each sensor saw, as an excess over its own baseline, once
a second from the release. The twin replays the case's conditions with trial parameters
(:mod:`.twin`), noise-free, and is scored on the per-sensor curves:

- ``curve_error``: the normalised RMS difference of the excess curves,
  ``sqrt(sum (twin - real)^2 / sum real^2)`` over sensors and seconds (0: a perfect twin, 1:
  as far off as predicting nothing);
- ``peak_time_error_s``: mean over sensors of ``|t_peak twin - t_peak real|``;
- ``mrt_error_s``: mean over sensors of the difference in the paper's time to return to
  baseline (``residence.time_to_baseline``, each sensor's own threshold
  ``max(3 sigma, 1 ug/m3)`` for both curves; a curve that does not return counts as the
  record's length).

The search minimises ``curve_error`` plus half the RMS difference of ``log(1 + excess / 1
ug/m3)`` (so the tail, which decides the residence time, counts as well as the peak) with
CMA-ES (the ``cma`` package) over the chosen free parameters in their bounds (log-scaled
where the parameter spans decades). Sensor gains, where fitted, are solved in closed form at
each trial point (least squares, normalised to a geometric mean of one when the source is
also free, since the two are then the same lever). Each candidate twin is simulated on a local
process pool or on a Dask distributed cluster (:mod:`.parallel`).

Held-out figures: the cases are split into ``folds`` by run (a session or log folder, so a
run's repeats never sit on both sides); each fold is fitted on the others and scored with the
default and the fitted parameters.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import AerosafeError
from ..protocol.plan import AcState, CoughSequence, PurifierState, SettleRule, Trial
from ..protocol.testbed import Testbed
from .aerosol import load_aerosol
from .sources import Puff
from .twin import DEFAULTS, PARAMETERS, TwinParameters, ac_filter_efficiency

FREE_DEFAULT = ("natural_mixing_m_s", "jet_mixing", "volatile_fraction", "evaporation_s",
                "deposition_scale", "ac_filter_efficiency", "source_scale")
MAX_RECORD_S = 1800.0
RELEASE_STEP_S = 10.0
FILL_VALVE_S = 0.1
LOG_FLOOR_UG_M3 = 1.0


class CalibrationDataError(AerosafeError, ValueError):
    """Recordings a calibration cannot use."""


@dataclass
class Case:
    """One recorded release to reproduce."""

    run: str
    """The recording it came from (folds split by it)."""
    label: str
    trial: Trial
    aerosol: str
    sensors: list[str]
    t: np.ndarray
    """Seconds from the release, 0, 1, 2, ..."""
    excess: np.ndarray
    """(sensors, len(t)): PM2.5 over each sensor's baseline, ug/m3 (NaN where missing)."""
    delta: np.ndarray
    """Each sensor's return threshold, ug/m3."""
    purifier_on_s: float = 0.0
    """When the purifier was switched on, from the release (a CADR test's cleaner)."""


@dataclass
class Problem:
    testbed: Testbed
    cases: list[Case]
    free: tuple[str, ...]
    base: TwinParameters = DEFAULTS
    resolution_m: float = 0.2
    fit_gains: bool = True

    def bounds(self) -> list[tuple[float, float]]:
        specs = [PARAMETERS[name] for name in self.free]
        return [(math.log(s.low), math.log(s.high)) if s.log else (s.low, s.high)
                for s in specs]

    def params_at(self, x: Sequence[float]) -> TwinParameters:
        values = {name: _from_unit(PARAMETERS[name], v) for name, v in zip(self.free, x,
                                                                          strict=True)}
        return self.base.with_values(**values)


def _from_unit(spec, value: float) -> float:
    low, high = spec.low, spec.high
    v = math.exp(value) if spec.log else value
    return float(min(max(v, low), high))


# ---- the twin on one case --------------------------------------------------------------------
def simulate_case(testbed: Testbed, case: Case, params: TwinParameters,
                  resolution_m: float = 0.2) -> np.ndarray:
    """The twin's noise-free PM2.5 excess at each sensor of ``case`` (sensors, len(t))."""
    from .world import COUGH_FLOW_M3_PER_S, FOG_OUTPUT_UG_PER_S, World

    trial = case.trial
    world = World.for_testbed(testbed, aerosol=case.aerosol,
                              calibration=params.with_values(sensor_gains={}),
                              resolution_m=resolution_m)
    if trial.layout != world.layout:
        world.set_layout(trial.layout)
    world.place("cougher", trial.cough_cell, trial.orientation)
    world.set_ac(trial.ac.power, trial.ac.fan, trial.ac.location)
    purifier_at = case.purifier_on_s if trial.purifier.power else math.inf
    if purifier_at <= 0:
        _purifier_on(world, trial)
    index = [world.sensor_ids.index(s) for s in case.sensors]
    background = _pm25(world)[index]
    onsets = sorted(trial.cough.onsets_s())
    duration = trial.cough.duration_s
    puff = Puff(COUGH_FLOW_M3_PER_S * duration, duration,
                FOG_OUTPUT_UG_PER_S * trial.cough.fog_s)
    out = np.zeros((len(index), len(case.t)))
    start = world.clock.now_s
    for j, t in enumerate(case.t):
        while onsets and onsets[0] <= t + 1e-9:
            world.clock.advance(max(0.0, start + onsets.pop(0) - world.clock.now_s))
            world.release(puff)
        if t >= purifier_at:
            world.clock.advance(max(0.0, start + purifier_at - world.clock.now_s))
            _purifier_on(world, trial)
            purifier_at = math.inf
        world.clock.advance(max(0.0, start + float(t) - world.clock.now_s))
        out[:, j] = _pm25(world)[index] - background
    return out


def _purifier_on(world, trial: Trial) -> None:
    world.place("purifier", trial.purifier.cell)
    world.set_purifier(True, trial.purifier.cell, trial.purifier.cadr_m3_per_s,
                       trial.purifier.fan)


def _pm25(world) -> np.ndarray:
    _, mass, _ = world.bins_at_sensors()
    return mass[:, :3].sum(axis=1)


# ---- scores ----------------------------------------------------------------------------------
GAIN_LIMITS = (0.8, 1.25)
"""A unit's gain relative to the others: the SPS30's +-10 % accuracy, with room to spare."""


def gains_for(cases: Sequence[Case], predictions: Sequence[np.ndarray]) -> dict[str, float]:
    """Least-squares gain per sensor over all cases, ``sum(x y) / sum(x^2)``, relative to
    the others (geometric mean one: the overall scale is the source's, not the sensors')
    and within :data:`GAIN_LIMITS`, so that gains cannot stand in for the twin's physics."""
    num: dict[str, float] = {}
    den: dict[str, float] = {}
    for case, pred in zip(cases, predictions, strict=True):
        for i, sensor in enumerate(case.sensors):
            y, x = case.excess[i], pred[i]
            ok = np.isfinite(y)
            num[sensor] = num.get(sensor, 0.0) + float((x[ok] * y[ok]).sum())
            den[sensor] = den.get(sensor, 0.0) + float((x[ok] ** 2).sum())
    raw = {s: num[s] / den[s] if den[s] > 0 and num[s] > 0 else 1.0 for s in num}
    if not raw:
        return {}
    mean = math.exp(np.mean([math.log(g) for g in raw.values()]))
    return {s: float(np.clip(g / mean, *GAIN_LIMITS)) for s, g in raw.items()}


def case_scores(case: Case, pred: np.ndarray) -> dict[str, float]:
    """curve_error, log_error, peak_time_error_s and mrt_error_s of one prediction."""
    from ..residence.metrics import time_to_baseline

    y = case.excess
    ok = np.isfinite(y)
    diff = np.where(ok, pred - np.nan_to_num(y), 0.0)
    curve = math.sqrt(float((diff**2).sum()) / max(float((np.where(ok, y, 0) ** 2).sum()),
                                                     1e-12))
    logd = np.where(ok, np.log1p(np.maximum(pred, 0) / LOG_FLOOR_UG_M3)
                    - np.log1p(np.maximum(np.nan_to_num(y), 0) / LOG_FLOOR_UG_M3), 0.0)
    log_error = math.sqrt(float((logd**2).sum()) / max(int(ok.sum()), 1))
    peaks_real = case.t[np.nanargmax(np.where(ok, y, -np.inf), axis=1)]
    peaks_twin = case.t[np.argmax(pred, axis=1)]
    length = float(case.t[-1])
    real_mrt, real_back = time_to_baseline(case.t, np.where(ok, y, np.nan), case.delta)
    twin_mrt, twin_back = time_to_baseline(case.t, pred, case.delta)
    real_mrt = np.where(real_back, real_mrt, length)
    twin_mrt = np.where(twin_back, twin_mrt, length)
    return {"curve_error": curve, "log_error": log_error,
            "peak_time_error_s": float(np.mean(np.abs(peaks_twin - peaks_real))),
            "mrt_error_s": float(np.mean(np.abs(twin_mrt - real_mrt)))}


def mean_scores(scores: Sequence[dict[str, float]]) -> dict[str, float]:
    """The mean of each score over the cases, and its spread (``<score>_sd``, over cases)."""
    keys = ("curve_error", "peak_time_error_s", "mrt_error_s")
    out: dict[str, float] = {k: float(np.mean([s[k] for s in scores])) for k in keys}
    out |= {f"{k}_sd": float(np.std([s[k] for s in scores])) for k in keys}
    return out | {"cases": len(scores)}


def score(problem: Problem, params: TwinParameters, cases: Sequence[Case] | None = None,
          gains: dict[str, float] | None = None) -> tuple[float, dict[str, float], list]:
    """The objective of ``params`` on ``cases`` (default: the problem's), with the sensor
    gains solved for (or the ``gains`` given), and the per-case scores."""
    cases = problem.cases if cases is None else cases
    scaled, gains = predict(problem, params, cases, gains)
    per_case = [case_scores(c, p) for c, p in zip(cases, scaled, strict=True)]
    loss = float(np.mean([s["curve_error"] + 0.5 * s["log_error"] for s in per_case]))
    return loss, gains, per_case


def predict(problem: Problem, params: TwinParameters, cases: Sequence[Case],
            gains: dict[str, float] | None = None) -> tuple[list[np.ndarray], dict]:
    """The twin's curves for ``cases``, times the sensor gains (solved for when None)."""
    preds = [simulate_case(problem.testbed, c, params, problem.resolution_m) for c in cases]
    if gains is None:
        gains = gains_for(cases, preds) if problem.fit_gains else {}
    scaled = [p * np.array([gains.get(s, 1.0) for s in c.sensors])[:, None]
              for c, p in zip(cases, preds, strict=True)]
    return scaled, gains


def objective(x: np.ndarray, problem: Problem) -> float:
    """What the optimiser minimises (module level, so a worker process can run it)."""
    try:
        return score(problem, problem.params_at(x))[0]
    except (ValueError, ArithmeticError):
        return 1e6


# ---- the search ------------------------------------------------------------------------------
@dataclass
class Fit:
    params: TwinParameters
    loss: float
    evaluations: int
    seconds: float
    history: list[float] = field(default_factory=list)


def fit(problem: Problem, mapper: Callable, *, budget: int = 240, popsize: int | None = None,
        seed: int = 0, progress: Callable[[str], None] | None = None) -> Fit:
    """CMA-ES (the ``cma`` package) over the free parameters, each scaled to [0, 1] between
    its bounds (log-scaled where it spans decades), from the prior (the defaults) with a
    step of a quarter of the range; ``mapper(f, xs)`` evaluates a generation (a process
    pool's or a Dask client's map). Stops after ``budget`` twin evaluations or when the
    search has converged."""
    from functools import partial

    import cma

    start = time.perf_counter()
    bounds = np.array(problem.bounds())
    low, span = bounds[:, 0], bounds[:, 1] - bounds[:, 0]
    prior = (np.array([_default_unit(problem, n) for n in problem.free]) - low) / span
    options = {"bounds": [0.0, 1.0], "seed": seed + 1, "verbose": -9, "maxfevals": budget,
               "tolfun": 1e-4, "tolx": 1e-3}
    if popsize:
        options["popsize"] = popsize
    strategy = cma.CMAEvolutionStrategy(np.clip(prior, 0.02, 0.98), 0.25, options)
    f = partial(objective, problem=problem)
    history: list[float] = []
    best_x, best = None, math.inf
    evaluations = 0
    while not strategy.stop() and evaluations < budget:
        unit = strategy.ask()
        losses = mapper(f, [low + span * np.asarray(u) for u in unit])
        strategy.tell(unit, losses)
        evaluations += len(unit)
        i = int(np.argmin(losses))
        if losses[i] < best:
            best, best_x = float(losses[i]), low + span * np.asarray(unit[i])
        history.append(best)
        if progress:
            progress(f"{evaluations}/{budget} twin evaluations: best objective {best:.4f} "
                     f"({time.perf_counter() - start:.0f} s)")
    params = problem.params_at(best_x)
    _, gains, _ = score(problem, params)
    return Fit(params.with_values(sensor_gains=gains), best, evaluations,
               time.perf_counter() - start, history)


def _default_unit(problem: Problem, name: str) -> float:
    spec = PARAMETERS[name]
    value = getattr(problem.base, name)
    if name == "ac_filter_efficiency":
        value = ac_filter_efficiency(problem.base, problem.testbed)
    if value is None:
        aerosols = {c.aerosol for c in problem.cases}
        value = getattr(load_aerosol(sorted(aerosols)[0]), name)
    value = min(max(value, spec.low), spec.high)
    return math.log(value) if spec.log else value


def folds_of(cases: Sequence[Case], k: int) -> list[tuple[list[int], list[int]]]:
    """``k`` folds by run (every case of a run on one side); by case when there are fewer
    runs than folds."""
    if fold_unit(cases, k) == "run":
        key, keys = (lambda c: c.run), sorted({c.run for c in cases})
    else:
        key, keys = (lambda c: c.label), [c.label for c in cases]
    out = []
    for group in (set(keys[i::k]) for i in range(k)):
        held = [i for i, c in enumerate(cases) if key(c) in group]
        out.append(([i for i in range(len(cases)) if i not in held], held))
    return [f for f in out if f[0] and f[1]]


def mean_curve_of(train: Sequence[Case], case: Case) -> np.ndarray:
    """The trivial twin: each sensor's mean excess curve over the training cases (the room's
    mean over its sensors where a training case lacks that sensor), on ``case``'s seconds."""
    out = np.zeros_like(case.excess)
    for i, sensor in enumerate(case.sensors):
        rows = []
        for other in train:
            row = (other.excess[other.sensors.index(sensor)] if sensor in other.sensors
                   else np.nanmean(other.excess, axis=0))
            padded = np.full(len(case.t), np.nan)
            n = min(len(row), len(case.t))
            padded[:n] = row[:n]
            rows.append(padded)
        with np.errstate(all="ignore"):
            out[i] = np.nan_to_num(np.nanmean(np.array(rows), axis=0))
    return out


def fold_unit(cases: Sequence[Case], k: int) -> str:
    """What :func:`folds_of` splits by: ``run``, or ``release`` with fewer runs than folds."""
    return "run" if len({c.run for c in cases}) >= k else "release"


def calibrate(problem: Problem, mapper: Callable, *, folds: int = 2, budget: int = 240,
              seed: int = 0,
              progress: Callable[[str], None] | None = None) -> dict:
    """Held-out scores before and after, then the fit on every case: the JSON of
    ``aerosafe sim calibrate --json`` plus the fitted parameters and curves to draw."""
    say = progress or (lambda _m: None)
    before, after, curves, mean_curve, nothing = [], [], [], [], []
    plan = folds_of(problem.cases, folds) if folds > 1 else []
    for n, (train, held) in enumerate(plan, 1):
        say(f"fold {n}/{len(plan)}: fitting on {len(train)} cases, holding out {len(held)}")
        sub = Problem(problem.testbed, [problem.cases[i] for i in train], problem.free,
                      problem.base, problem.resolution_m, problem.fit_gains)
        result = fit(sub, mapper, budget=budget, seed=seed + n, progress=progress)
        held_cases = [problem.cases[i] for i in held]
        was, _ = predict(problem, problem.base, held_cases, gains={})
        now, _ = predict(problem, result.params, held_cases, result.params.sensor_gains)
        before += [case_scores(c, p) for c, p in zip(held_cases, was, strict=True)]
        after += [case_scores(c, p) for c, p in zip(held_cases, now, strict=True)]
        curves += list(zip(held_cases, was, now, strict=True))
        train_cases = [problem.cases[i] for i in train]
        mean_curve += [case_scores(c, mean_curve_of(train_cases, c)) for c in held_cases]
        nothing += [case_scores(c, np.zeros_like(c.excess)) for c in held_cases]
    say(f"fitting on all {len(problem.cases)} cases")
    final = fit(problem, mapper, budget=budget, seed=seed, progress=progress)
    out = {"parameters": {k: v for k, v in final.params.values().items()
                          if k in problem.free},
           "sensor_gains": final.params.sensor_gains,
           "holdout": {"folds": len(plan), "by": fold_unit(problem.cases, folds),
                       "before": mean_scores(before) if before else None,
                       "after": mean_scores(after) if after else None,
                       "mean_curve": mean_scores(mean_curve) if mean_curve else None,
                       "nothing": mean_scores(nothing) if nothing else None},
           "fit": {"objective": final.loss, "evaluations": final.evaluations,
                   "seconds": round(final.seconds, 1), "cases": len(problem.cases),
                   "free": list(problem.free), "resolution_m": problem.resolution_m}}
    return {"result": out, "params": final.params, "curves": curves}


# ---- cases from recordings ------------------------------------------------------------------
def cases_from(paths: Sequence[Path], testbed: Testbed, *, max_record_s: float = MAX_RECORD_S,
               aerosol: str | None = None) -> list[Case]:
    """The releases of session folders and folders (or files) of per-sensor logs."""
    cases: list[Case] = []
    for path in paths:
        path = Path(path)
        if not path.exists():
            raise CalibrationDataError(f"--data {path}: no such file or folder")
        if (path / "session.json").exists():
            cases += _session_cases(path, testbed, max_record_s, aerosol)
        else:
            cases += _log_cases(path, testbed, max_record_s, aerosol)
    if not cases:
        raise CalibrationDataError("no usable release in the data given")
    return cases


def _session_cases(path: Path, testbed: Testbed, max_record_s: float,
                   aerosol: str | None) -> list[Case]:
    from ..recording import Session

    session = Session(path)
    events = session.events
    starts = events[(events["source"] == "engine") & (events["kind"] == "trial_start")]
    trials = {}
    for _, row in starts.iterrows():
        spec = row["value"] if isinstance(row["value"], dict) else json.loads(row["value"])
        trials[int(row["trial"])] = trial_from_dict(spec)
    pm = session.pm
    done = session.trials
    good = set(done.loc[done["status"] == "done", "trial"].astype(int))
    out = []
    for trial_index, frame in pm.groupby("trial"):
        trial_index = int(trial_index)
        if trial_index not in trials or trial_index not in good:
            continue
        trial = trials[trial_index]
        if trial.purifier.policy:
            continue
        case = _case(f"{path.name}", f"{path.name}#{trial_index}", trial, frame, testbed,
                     max_record_s, aerosol or testbed.aerosol)
        if case is not None:
            out.append(case)
    return out


def _log_cases(path: Path, testbed: Testbed, max_record_s: float,
               aerosol: str | None) -> list[Case]:
    from ..residence.importers import read_pm

    log = read_pm(path)
    conditions = _conditions_file(path)
    trial = conditions_trial(testbed, conditions)
    purifier_on = float(conditions.get("purifier_on_s", 0.0))
    aerosol = aerosol or conditions.get("aerosol") or testbed.aerosol
    out = []
    pm = log.pm
    known = {s.id for s in testbed.sensors}
    if not set(pm["sensor"]) <= known:
        if len(known) == 1 and pm["sensor"].nunique() == 1:  # one sensor, one log
            pm = pm.assign(sensor=next(iter(known)))
        else:
            extra = sorted(set(pm["sensor"]) - known)
            raise CalibrationDataError(
                f"{path}: sensor {extra[0]!r} is not one of testbed {testbed.name!r}'s "
                f"({', '.join(sorted(known))}); name it in a sensors.yaml beside the logs")
    for trial_index, frame in pm.groupby("trial"):
        if frame["t"].isna().all():
            continue
        case = _case(path.name, f"{path.name}#{int(trial_index)}", trial, frame, testbed,
                     max_record_s, aerosol)
        if case is not None:
            case.purifier_on_s = purifier_on
            out.append(case)
    return out


def _conditions_file(path: Path) -> dict:
    folder = path if path.is_dir() else path.parent
    file = folder / "conditions.yaml"
    if not file.exists():
        return {}
    from ruamel.yaml import YAML

    data = YAML(typ="safe").load(file.read_text()) or {}
    if not isinstance(data, dict):
        raise CalibrationDataError(f"{file}: expected a mapping of conditions")
    if path.is_file() and isinstance(data.get(path.name), dict):
        return data[path.name]  # per-file conditions in a folder of logs
    return {k: v for k, v in data.items() if not isinstance(v, dict)}


def conditions_trial(testbed: Testbed, data: dict) -> Trial:
    """A trial from a ``conditions.yaml`` (what a foreign log cannot say itself): keys
    ``cough_cell``, ``orientation``, ``ac`` (``off`` or ``on:LEVEL``), ``purifier``
    (``ROW,COL:FAN``), ``purifier_model``, ``fog_s`` (the release's mass, as seconds of
    the fog machine), ``release_s`` (a fill that lasts this long: puffs every
    ``RELEASE_STEP_S`` through it), ``purifier_on_s`` (the purifier switched on this long
    after the release), ``layout``. Missing keys: the testbed's cougher at home, AC and
    purifier off, one 3 s release."""
    from ..catalog import PURIFIERS

    known = {"cough_cell", "orientation", "ac", "purifier", "purifier_model", "fog_s",
             "layout", "aerosol", "release_s", "purifier_on_s"}
    unknown = set(data) - known
    if unknown:
        raise CalibrationDataError(f"conditions.yaml: unknown key {sorted(unknown)[0]!r} "
                                   f"(known: {', '.join(sorted(known))})")
    cougher = testbed.agents.get("cougher")
    cell = tuple(data.get("cough_cell") or (cougher.home if cougher else (0, 0)))
    heading = data.get("orientation") or (cougher.heading if cougher else "N")
    ac_text = str(data.get("ac", "off"))
    ac = AcState(False)
    if ac_text != "off":
        level = ac_text.partition(":")[2]
        if testbed.ac is None or level not in testbed.ac.fans:
            raise CalibrationDataError(f"conditions.yaml: ac {ac_text!r} is not a fan level "
                                       f"of testbed {testbed.name!r}")
        ac = AcState(True, level, testbed.ac.default_location, testbed.ac.fans[level])
    purifier = PurifierState(False)
    if data.get("purifier"):
        where, _, fan = str(data["purifier"]).partition(":")
        row, col = (int(v) for v in where.split(","))
        model = PURIFIERS[data.get("purifier_model", "core-200s")]
        level = int(fan) if fan else max(model.levels)
        purifier = PurifierState(True, (row, col), False, level, model.cadr_m3_per_s[level])
    fog_s = float(data.get("fog_s", 3.0))
    release_s = float(data.get("release_s", 0.0))
    count = max(1, int(round(release_s / RELEASE_STEP_S)))  # a fill: puffs through it
    valve_s = 0.95 if count == 1 else FILL_VALVE_S  # a fill's puffs carry little momentum
    return Trial(0, 0, 0, (int(cell[0]), int(cell[1])), heading, ac, purifier,
                 CoughSequence(count, RELEASE_STEP_S, valve_s, fog_s / count), 0.0,
                 MAX_RECORD_S, SettleRule("none"), data.get("layout", "base"))


def trial_from_dict(spec: dict) -> Trial:
    """A :class:`Trial` from its ``to_dict()`` (a session's ``trial_start`` event)."""
    ac = spec["ac"]
    pur = spec["purifier"]
    cough = spec["cough"]
    settle = spec.get("settle") or {"until": "none"}
    return Trial(
        int(spec["index"]), int(spec.get("entry", 0)), int(spec.get("repeat", 0)),
        tuple(spec["cough_cell"]), spec["orientation"],
        AcState(bool(ac["power"]), ac.get("fan"), ac.get("location"),
                float(ac.get("flow_m3_per_s") or 0.0)),
        PurifierState(bool(pur["power"]), tuple(pur["cell"]) if pur.get("cell") else None,
                      bool(pur.get("policy")), pur.get("fan"),
                      float(pur.get("cadr_m3_per_s") or 0.0)),
        CoughSequence(int(cough["count"]), float(cough["interval_s"]),
                      float(cough["duration_s"]), float(cough["fog_s"])),
        float(spec["baseline_s"]), float(spec["record_s"]),
        SettleRule(settle.get("until", "none")), spec.get("layout", "base"))


def _case(run: str, label: str, trial: Trial, frame: pd.DataFrame, testbed: Testbed,
          max_record_s: float, aerosol: str) -> Case | None:
    frame = frame[np.isfinite(frame["t"]) & np.isfinite(frame["pm2_5"])]
    if frame.empty:
        return None
    sensors = sorted(set(frame["sensor"]) & {s.id for s in testbed.sensors})
    if not sensors:
        return None
    end = min(float(frame["t"].max()), max_record_s)
    if end < 60:
        return None
    t = np.arange(0.0, math.floor(end) + 1)
    excess = np.full((len(sensors), len(t)), np.nan)
    delta = np.ones(len(sensors))
    for i, sensor in enumerate(sensors):
        one = frame[frame["sensor"] == sensor]
        pre = one.loc[one["t"] < -5, "pm2_5"].to_numpy(float)
        post = one[one["t"] >= 0]
        second = np.floor(post["t"].to_numpy(float)).astype(int)
        values = pd.Series(post["pm2_5"].to_numpy(float)).groupby(second).mean()
        if len(pre) >= 30:
            base = float(np.median(pre))
            noise = 1.4826 * float(np.median(np.abs(pre - base)))
        else:  # no pre-release window: the background it decays towards
            rolling = values.rolling(60, min_periods=10).median()
            base = float(np.nanmin(rolling)) if rolling.notna().any() else float(values.min())
            noise = 0.0
        delta[i] = max(3 * noise, 1.0)
        inside = values.index[(values.index >= 0) & (values.index < len(t))]
        excess[i, inside.to_numpy()] = values.loc[inside].to_numpy() - base
    return Case(run, label, trial, aerosol, sensors, t, excess, delta)

