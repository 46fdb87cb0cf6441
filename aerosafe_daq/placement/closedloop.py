"""Closed-loop evaluation of the placement strategies on the simulated testbed.

For each random scenario (cough cell, orientation, AC state, the purifier's starting cell and,
with several coughs, their schedule) every strategy of :mod:`.strategies` chooses, its choice
is run in the sim :class:`~aerosafe_daq.sim.world.World`, and it is scored by the true room
MRT and the true exposure (:mod:`.objective`); Algorithm 1 minimizes its placer's
``objective``. The oracle is the brute force: every candidate cell run the same way, and for
each score the lowest (the two may be different cells; its ``cells`` is the objective's).
Runs are shared: a strategy that chooses a cell the oracle ran reuses that run, so a scenario
costs one sim trial per candidate cell (8 on the 3 x 3 chamber) plus one per Algorithm 1 path
that moves the purifier at a later cough; ``cache`` shares them between evaluations too (the
same scenarios by another objective cost only the paths the other choices add).

How a choice is run (:class:`SimSettings`):

- ``travel`` off (the default): the purifier stands at the chosen cell from the start and a
  later move happens as that cough ends, as in the paper's comparison of placements (the same
  coughs repeated with the purifier at different cells); this is also what the models predict.
  On: it starts at the scenario's purifier cell and drives there at ``rover_speed_m_per_s``
  along the grid path after the cough ends (the live intervention), every strategy alike.
- ``truth``: ``"clean"`` (default) scores the room mean of the true PM2.5 at the sensors'
  positions (the world's aerosol, no sensor noise); ``"sensors"`` the simulated SPS30 readings.
  The SPS30 model's noise and per-unit gain move a room MRT by up to 15 s between noise seeds,
  more than the gap between most cells, so with ``"sensors"`` the ranking is partly chance.
  Either way the MRT is the residence analysis' (:func:`aerosafe_daq.residence.analyze.
  analyze_pm`, ``sensor = "room"``: time to baseline, delta 1 ug/m3, hold 30 s). A room that
  does not return within the record counts as the record length (and is counted as censored).
  The exposure is each sensor's excess over its pre-cough baseline (the same analysis'),
  averaged over the sensors (those in the testbed's ``occupied`` cells when it lists some)
  and integrated from the first cough to the end of the record, ug s/m3.
- ``resolution_m``: the sim's voxel size, 0.1 m as the models' training corpus; 0.2 m runs
  about 4x faster but is a different (coarser) room flow.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from typing import Any, NamedTuple

import numpy as np
import pandas as pd

from ..catalog import PURIFIERS
from ..protocol.plan import AcState, CoughSequence, PurifierState, SettleRule, Trial, relay_switches
from ..protocol.testbed import Testbed
from .algorithm import Cell, PlacementError, Placer, Situation
from .objective import EXPOSURE_UNIT, OBJECTIVES, exposure
from .strategies import (
    FIXED,
    OPTIMAL,
    ORACLE,
    RANDOM,
    FixedCorner,
    Moves,
    Optimal,
    RandomNeighbour,
)

Progress = Callable[[int, int, str], None]
TRUTHS = ("clean", "sensors")
METRICS = {"mrt": "mrt_s", "exposure": "exposure"}
"""Each objective's key in a strategy's scores."""
COUGH_DURATION_S, FOG_S = 0.95, 3.0
Path = tuple[tuple[float | None, Cell], ...]
"""Where the purifier is during a trial: ``(None, cell)`` from the setup, then ``(t_s, cell)``
arrivals, seconds from the first cough."""


@dataclass(frozen=True)
class Scenario:
    index: int
    situation: Situation
    """The whole scenario: every cough time, the AC, where the purifier starts."""


@dataclass(frozen=True)
class SimSettings:
    """How a choice is run in the sim (the module docstring)."""

    resolution_m: float = 0.1
    truth: str = "clean"
    travel: bool = False
    rover_speed_m_per_s: float = 0.2
    baseline_s: float = 60.0
    record_after_last_s: float = 900.0
    """The record runs this long after the last cough."""
    purifier_model: str = "core-200s"
    world_seed: int = 0

    def __post_init__(self) -> None:
        if self.truth not in TRUTHS:
            raise PlacementError(f"truth {self.truth!r} is not one of {', '.join(TRUTHS)}")
        if not 0.02 <= self.resolution_m <= 0.5:
            raise PlacementError(f"sim resolution {self.resolution_m:g} m: use 0.02 to 0.5 m")
        if self.purifier_model not in PURIFIERS:
            raise PlacementError(f"purifier {self.purifier_model!r} is not one of "
                                 f"{', '.join(PURIFIERS)}")


def draw_scenarios(testbed: Testbed, n: int, *, coughs: int = 1, interval_s: float = 60.0,
                   seed: int = 0, purifier_fan: int = 3, layout: str = "base"
                   ) -> list[Scenario]:
    """``n`` scenarios drawn with ``seed``: cough cell, orientation, AC state (off or any fan
    level at any location, each alike), the purifier's starting cell (not the cougher's)."""
    if n < 1 or coughs < 1:
        raise PlacementError("draw at least one scenario of at least one cough")
    rng = np.random.default_rng(seed)
    cells = testbed.accessible_cells(layout)
    if len(cells) < 2:
        raise PlacementError(f"testbed {testbed.name!r} has fewer than two accessible cells")
    ac: list[tuple[bool, str | None, str | None]] = [(False, None, None)]
    if testbed.ac is not None:
        ac += [(True, fan, where) for where in testbed.ac.locations for fan in testbed.ac.fans]
    out = []
    for index in range(n):
        cough = cells[int(rng.integers(len(cells)))]
        orientation = "NESW"[int(rng.integers(4))]
        power, fan, where = ac[int(rng.integers(len(ac)))]
        others = [c for c in cells if c != cough]
        start = others[int(rng.integers(len(others)))]
        out.append(Scenario(index, Situation(
            cough_cell=cough, orientation=orientation, purifier_cell=start,
            cough_times_s=tuple(k * float(interval_s) for k in range(coughs)), ac_power=power,
            ac_fan=fan, ac_location=where, purifier_fan=purifier_fan, layout=layout)))
    return out


# ---- one run in the sim -------------------------------------------------------------------
def trial_of(testbed: Testbed, situation: Situation, cell: Cell, settings: SimSettings) -> Trial:
    """The sim trial of ``situation`` with the purifier at ``cell`` from the setup."""
    times = situation.cough_times_s
    interval = times[1] - times[0] if len(times) > 1 else 60.0
    if not np.allclose(np.diff(times), interval):
        raise PlacementError(f"cough times {list(times)}: the sim fires coughs at one interval")
    model = PURIFIERS[settings.purifier_model]
    fan = situation.purifier_fan or max(model.levels)
    if situation.ac_power:
        unit = testbed.ac
        where = situation.ac_location or unit.default_location
        ac = AcState(True, situation.ac_fan, where, unit.fans[situation.ac_fan])
    else:
        ac = AcState(False, None, situation.ac_location)
    return Trial(index=0, entry=0, repeat=0, cough_cell=tuple(situation.cough_cell),
                 orientation=situation.orientation, ac=ac,
                 purifier=PurifierState(True, tuple(cell), False, fan, model.cadr_m3_per_s[fan]),
                 cough=CoughSequence(len(times), float(interval), COUGH_DURATION_S, FOG_S),
                 baseline_s=settings.baseline_s,
                 record_s=float(times[-1]) + settings.record_after_last_s,
                 settle=SettleRule("none"), layout=situation.layout)


def simulate(testbed: Testbed, situation: Situation, path: Path, settings: SimSettings
             ) -> pd.DataFrame:
    """The PM2.5 of every sensor, once a second, of one run (``trial, sensor, t, pm2_5``)."""
    from ..sim.world import RELAYS, World

    trial = trial_of(testbed, situation, path[0][1], settings)
    world = World.for_testbed(testbed, resolution_m=settings.resolution_m,
                              seed=settings.world_seed)
    if world.layout != trial.layout:
        world.set_layout(trial.layout)
    world.place("cougher", trial.cough_cell, trial.orientation)
    if trial.ac.location:
        world.set_ac(trial.ac.power, trial.ac.fan, trial.ac.location)
    else:
        world.set_ac(trial.ac.power, trial.ac.fan)
    world.place("purifier", trial.purifier.cell)
    world.set_purifier(True, trial.purifier.cell, trial.purifier.cadr_m3_per_s, trial.purifier.fan)
    actions = [(a.t_s, 0, RELAYS[a.role], a.command == "on") for a in relay_switches(trial)]
    actions += [(t, 1, cell, None) for t, cell in path[1:]]
    actions.sort(key=lambda a: (a[0], a[1]))
    start = -trial.cough.fog_s - trial.baseline_s
    origin = world.clock.now_s - start
    samples = int(np.floor(trial.record_s - start)) + 1
    clean = settings.truth == "clean"
    t_out, pm_out = np.empty(samples), np.empty((samples, len(world.sensor_ids)))
    try:
        for k in range(samples):
            t = start + k
            while actions and actions[0][0] <= t + 1e-9:
                when, kind, what, on = actions.pop(0)
                world.clock.advance(max(0.0, origin + when - world.clock.now_s))
                if kind == 0:
                    world.set_relay(what, on)
                else:
                    world.place("purifier", what)
            world.clock.advance(max(0.0, origin + t - world.clock.now_s))
            if clean:
                pm_out[k] = world.bins_at_sensors()[1][:, :3].sum(axis=1)
            else:
                pm_out[k] = [r["pm2_5"] for r in world.read_sensors().values()]
            t_out[k] = t
    finally:
        for relay in RELAYS.values():
            world.set_relay(relay, False)
    n = len(world.sensor_ids)
    return pd.DataFrame({"trial": np.zeros(samples * n, np.int64),
                         "sensor": np.tile(np.asarray(world.sensor_ids, dtype=object), samples),
                         "t": np.repeat(np.round(t_out, 6), n), "pm2_5": pm_out.reshape(-1)})


class RunScore(NamedTuple):
    """The true scores of one run: room MRT (s), whether it was censored, exposure
    (ug s/m3, :mod:`.objective`)."""

    mrt_s: float
    censored: bool
    exposure: float


def score_run(frame: pd.DataFrame, record_s: float, sensors: Sequence[str] | None = None
              ) -> RunScore:
    """The room MRT and the exposure over ``sensors`` (all when ``None``) of one run."""
    from ..residence.analyze import ROOM, analyze_pm

    stats = analyze_pm(frame, size="pm2_5")
    room = stats[stats["sensor"] == ROOM].iloc[0]
    if bool(room["returned"]) and np.isfinite(room["mrt_s"]):
        mrt_s, censored = float(room["mrt_s"]), False
    else:
        mrt_s, censored = float(record_s), True
    base = stats[stats["sensor"] != ROOM].set_index("sensor")["baseline"]
    ids = list(base.index) if sensors is None else list(sensors)
    table = frame[frame["sensor"].isin(ids)].pivot(index="t", columns="sensor", values="pm2_5")
    excess = table[ids].to_numpy(dtype=float) - base.reindex(ids).to_numpy(dtype=float)
    dose = exposure(table.index.to_numpy(dtype=float), excess.T[None], start_s=0.0)[0]
    return RunScore(mrt_s, censored, float(dose))


def room_mrt(frame: pd.DataFrame, record_s: float) -> tuple[float, bool]:
    """The room mean's MRT (s) of a run, and whether it was censored at ``record_s``."""
    score = score_run(frame, record_s)
    return score.mrt_s, score.censored


def occupied_sensors(testbed: Testbed) -> list[str] | None:
    """The ids of the sensors in the testbed's occupied cells (the truth's exposure is read
    there); ``None`` when it lists none (every sensor). An occupied cell without a sensor is a
    :class:`PlacementError`: the sim's truth is what the sensors' positions see."""
    if not testbed.occupied:
        return None
    by_cell: dict[tuple[int, int], list[str]] = {}
    for sensor in testbed.sensors:
        by_cell.setdefault(tuple(sensor.cell), []).append(sensor.id)
    bare = [list(c) for c in testbed.occupied if tuple(c) not in by_cell]
    if bare:
        raise PlacementError(f"occupied cell(s) {bare} of testbed {testbed.name!r} have no "
                             "sensor: the closed loop reads the true exposure at the sensors")
    return [i for c in testbed.occupied for i in by_cell[tuple(c)]]


def run_path(testbed: Testbed, settings: SimSettings, job: tuple[Situation, Path]) -> RunScore:
    """True scores of one run: ``job`` is (situation, path). Module level: a process pool
    calls it."""
    situation, path = job
    record_s = float(situation.cough_times_s[-1]) + settings.record_after_last_s
    return score_run(simulate(testbed, situation, path, settings), record_s,
                     occupied_sensors(testbed))


def path_of(testbed: Testbed, situation: Situation, moves: Moves, settings: SimSettings
            ) -> Path:
    """Where the purifier is during the run of a strategy's ``moves``: each decision is made
    as its cough ends; without travel the purifier is at the first cell from the setup and
    jumps to later ones, with travel it drives each move along the grid path."""
    if not settings.travel:
        first = ((None, tuple(moves[0][1])),)
        return first + tuple((t + COUGH_DURATION_S, tuple(c)) for t, c in moves[1:])
    here = tuple(situation.purifier_cell)
    out: list[tuple[float | None, Cell]] = [(None, here)]
    for t, cell in moves:
        metres = testbed.path_length_m(here, tuple(cell), situation.layout)
        if metres is None:
            raise PlacementError(f"no path from {list(here)} to {list(cell)}")
        if tuple(cell) != here:
            out.append((t + COUGH_DURATION_S + metres / settings.rover_speed_m_per_s,
                        tuple(cell)))
        here = tuple(cell)
    return tuple(out)


# ---- the evaluation -----------------------------------------------------------------------
@dataclass
class Evaluation:
    """Every scenario's choices and true scores; :meth:`summary` is the ``--json`` output."""

    scenarios: list[Scenario]
    rows: list[dict[str, Any]]
    settings: SimSettings
    model: str = ""
    tolerance_s: float = 0.0
    criterion: str = "room"
    elapsed_s: float = 0.0
    runs: int = 0
    extra: dict[str, Any] = field(default_factory=dict)
    objective: str = "mrt"
    exposure_tolerance: float = 0.0
    occupied: list[list[int]] | None = None

    @classmethod
    def from_dict(cls, saved: dict[str, Any]) -> Evaluation:
        """An evaluation back from the JSON :func:`~.report.write_results` wrote (its rows and
        summary; the scenarios themselves are not kept)."""
        summary = saved["summary"]
        return cls([], saved["scenarios"], SimSettings(**summary["settings"]),
                   model=summary.get("model", ""), tolerance_s=summary.get("tolerance_s", 0.0),
                   criterion=summary.get("criterion", "room"),
                   elapsed_s=summary.get("elapsed_s", 0.0), runs=summary.get("sim_runs", 0),
                   objective=summary.get("objective", "mrt"),
                   exposure_tolerance=summary.get("exposure_tolerance", 0.0),
                   occupied=summary.get("occupied"),
                   extra={k: summary[k] for k in ("aerosol", "calibration") if k in summary})

    def mrts(self, strategy: str) -> np.ndarray:
        return self.scores(strategy, "mrt")

    def scores(self, strategy: str, metric: str | None = None) -> np.ndarray:
        """(scenarios,) the true ``metric`` (``mrt``, ``exposure``; default the objective) of
        ``strategy``."""
        key = METRICS[metric or self.objective]
        return np.array([r["strategies"][strategy][key] for r in self.rows], dtype=float)

    def summary(self) -> dict[str, Any]:
        strategies = {}
        for name in (OPTIMAL, FIXED, RANDOM, ORACLE):
            mrts, doses = self.scores(name, "mrt"), self.scores(name, "exposure")
            strategies[name] = {
                "mrt_s": float(mrts.mean()), "median_s": float(np.median(mrts)),
                "std_s": float(mrts.std()), "min_s": float(mrts.min()),
                "max_s": float(mrts.max()),
                "censored": int(sum(r["strategies"][name]["censored"] for r in self.rows)),
                "exposure": float(doses.mean()), "exposure_median": float(np.median(doses)),
                "exposure_std": float(doses.std()), "exposure_min": float(doses.min()),
                "exposure_max": float(doses.max())}
        metrics = {m: self._metric(m) for m in OBJECTIVES}
        by_ac = {}
        for ac in sorted({r["ac"] for r in self.rows}):
            mine = np.array([r["ac"] == ac for r in self.rows])
            entry: dict[str, Any] = {"scenarios": int(mine.sum())}
            for metric, key in METRICS.items():
                for name in (OPTIMAL, FIXED, RANDOM, ORACLE):
                    entry[f"{name}_{key}"] = float(self.scores(name, metric)[mine].mean())
                entry[f"optimal_at_or_below_both_{metric}"] = float(np.mean(
                    _at_or_below(self, metric, FIXED)[mine]
                    & _at_or_below(self, metric, RANDOM)[mine]))
            entry["optimal_at_or_below_both"] = entry[
                f"optimal_at_or_below_both_{self.objective}"]
            by_ac[ac] = entry
        latency = np.array([d for r in self.rows for d in r["latency_s"]])
        return {"objective": self.objective, "strategies": strategies,
                "scenarios": len(self.rows),
                "coughs": len(self.rows[0]["cough_times_s"]) if self.rows else 0,
                "optimal_at_or_below": metrics[self.objective]["optimal_at_or_below"],
                "optimal_vs_oracle": metrics[self.objective]["optimal_vs_oracle"],
                "metrics": metrics, "exposure_unit": EXPOSURE_UNIT, "by_ac": by_ac,
                "latency_s": {"mean": float(latency.mean()), "max": float(latency.max())},
                "model": self.model, "tolerance_s": self.tolerance_s,
                "exposure_tolerance": self.exposure_tolerance, "occupied": self.occupied,
                "criterion": self.criterion, "settings": asdict(self.settings),
                "sim_runs": self.runs, "elapsed_s": round(self.elapsed_s, 1), **self.extra}

    def _metric(self, metric: str) -> dict[str, Any]:
        """How optimal compares with the others and the oracle by one score."""
        n = len(self.rows)
        wins = {name: _at_or_below(self, metric, name) for name in (FIXED, RANDOM)}
        wins["both"] = wins[FIXED] & wins[RANDOM]
        opt, oracle = self.scores(OPTIMAL, metric), self.scores(ORACLE, metric)
        ratio = opt / oracle
        gap = opt - oracle
        key = METRICS[metric]
        truths = [np.array(list(r[f"true_{key}"].values()), dtype=float) for r in self.rows]
        return {
            "optimal_at_or_below": {k: float(v.mean()) for k, v in wins.items()},
            "optimal_at_or_below_ci95": {k: wilson(int(v.sum()), n) for k, v in wins.items()},
            "optimal_vs_oracle": {
                "ratio_of_means": float(opt.mean() / oracle.mean()),
                "mean_ratio": float(ratio.mean()), "ratio_std": float(ratio.std()),
                "ratio_p90": float(np.percentile(ratio, 90)), "mean_gap": float(gap.mean()),
                "gap_std": float(gap.std()), "oracle_found": float(np.mean(opt <= oracle + 1e-9)),
                **({"mean_gap_s": float(gap.mean())} if metric == "mrt" else {})},
            "cells_spread": float(np.mean([t.max() / t.min() - 1 if t.min() > 0 else np.nan
                                           for t in truths])),
            "indistinct": float(np.mean([np.ptp(t) <= 1e-9 for t in truths])),
        }


def _at_or_below(result: Evaluation, metric: str, other: str) -> np.ndarray:
    return result.scores(OPTIMAL, metric) <= result.scores(other, metric) + 1e-9


def wilson(k: int, n: int, z: float = 1.96) -> list[float]:
    """The 95 % Wilson interval of a share ``k`` of ``n`` (scenarios), as ``[low, high]``."""
    if n == 0:
        return [float("nan"), float("nan")]
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [round(float(centre - half), 4), round(float(centre + half), 4)]


Cache = dict[tuple[Situation, Path], RunScore]


def evaluate(placer: Placer, scenarios: Sequence[Scenario], settings: SimSettings = SimSettings(),
             *, seed: int = 0, jobs: int = 1, progress: Progress | None = None,
             cache: Cache | None = None) -> Evaluation:
    """Run every strategy of every scenario in the sim (the module docstring).

    ``seed`` draws the random neighbours; ``jobs`` > 1 runs the sim trials in that many
    processes. ``progress(done, total, text)`` is called after each sim run. ``cache`` (a
    dict, filled here) holds the runs of earlier evaluations with the same testbed and
    ``settings``, keyed by (situation, path).
    """
    began = time.perf_counter()
    testbed = placer.testbed
    occupied_sensors(testbed)  # an occupied cell without a sensor: said before any run
    optimal, fixed = Optimal(placer), FixedCorner(testbed)
    neighbour = RandomNeighbour(testbed, seed)
    cache = {} if cache is None else cache
    plans: list[tuple] = []
    todo: dict[tuple[Situation, Path], None] = {}  # in order, each once

    def need(situation: Situation, path: Path) -> None:
        if (situation, path) not in cache:
            todo.setdefault((situation, path), None)

    for scenario in scenarios:
        s = scenario.situation
        chosen = {OPTIMAL: optimal.choose(s, scenario.index),
                  FIXED: fixed.choose(s, scenario.index),
                  RANDOM: neighbour.choose(s, scenario.index)}
        latency = [d.latency_s for d in optimal.decisions]
        first = optimal.decisions[0]
        candidates = placer.cells(replace(s, cough_times_s=s.cough_times_s[:1]))
        paths = {name: path_of(testbed, s, moves, settings) for name, moves in chosen.items()}
        every = {cell: path_of(testbed, s, [(0.0, cell)], settings) for cell in candidates}
        for path in (*paths.values(), *every.values()):
            need(s, path)
        plans.append((scenario, chosen, paths, every, latency, first))

    jobs_list = list(todo)
    for job, result in zip(jobs_list, _run_all(testbed, settings, jobs_list, jobs, progress),
                           strict=True):
        cache[job] = result
    rows = [_row(testbed, placer.objective, *plan, cache) for plan in plans]
    return Evaluation(list(scenarios), rows, settings, model=placer.model.name,
                      tolerance_s=placer.tolerance_s, criterion=placer.criterion,
                      elapsed_s=time.perf_counter() - began, runs=len(jobs_list),
                      objective=placer.objective, exposure_tolerance=placer.exposure_tolerance,
                      occupied=None if placer.occupied is None
                      else [list(c) for c in placer.occupied],
                      extra={"aerosol": testbed.aerosol, "calibration": testbed.calibration})


def _row(testbed: Testbed, objective: str, scenario: Scenario, chosen: dict, paths: dict,
         every: dict, latency: list[float], first: Any, cache: Cache) -> dict[str, Any]:
    """One scenario's row: every candidate's true and predicted scores, each strategy's."""
    s = scenario.situation
    truth = {cell: cache[(s, path)] for cell, path in every.items()}
    here = s.purifier_cell

    def best_cell(key: str) -> Cell:
        best = min(getattr(r, key) for r in truth.values())
        ties = [c for c, r in truth.items() if getattr(r, key) <= best + 1e-9]
        if here is None:
            return ties[0]
        return min(ties, key=lambda c: (testbed.path_length_m(here, c, s.layout) or 0.0, c))

    oracle = {metric: best_cell(key) for metric, key in METRICS.items()}
    row = {"index": scenario.index, "cough_cell": list(s.cough_cell),
           "orientation": s.orientation,
           "ac": f"{s.ac_fan}@{s.ac_location}" if s.ac_power else "off",
           "purifier_start": list(here) if here is not None else None,
           "cough_times_s": list(s.cough_times_s), "latency_s": latency,
           "true_mrt_s": {f"{r},{c}": v.mrt_s for (r, c), v in truth.items()},
           "true_exposure": {f"{r},{c}": v.exposure for (r, c), v in truth.items()},
           "predicted_mrt_s": {f"{r},{c}": v for (r, c), v in first.predicted_mrt_s.items()},
           "predicted_exposure": {f"{r},{c}": v
                                  for (r, c), v in first.predicted_exposure.items()},
           "strategies": {}}
    for name, moves in chosen.items():
        score = cache[(s, paths[name])]
        row["strategies"][name] = {"cells": [list(c) for _, c in moves], "mrt_s": score.mrt_s,
                                   "censored": score.censored, "exposure": score.exposure}
    by_mrt, by_dose = truth[oracle["mrt"]], truth[oracle["exposure"]]
    row["strategies"][ORACLE] = {
        "cells": [list(oracle[objective])], "mrt_s": by_mrt.mrt_s,
        "censored": by_mrt.censored, "exposure": by_dose.exposure,
        "cells_by_metric": {m: list(c) for m, c in oracle.items()}}
    return row


def _run_all(testbed: Testbed, settings: SimSettings, jobs_list: list, jobs: int,
             progress: Progress | None) -> list[RunScore]:
    task = partial(run_path, testbed, settings)
    total = len(jobs_list)
    out: list[RunScore] = []

    def tell(result: RunScore) -> None:
        out.append(result)
        if progress is not None:
            progress(len(out), total, f"sim run {len(out)}/{total}")

    if jobs <= 1 or total <= 1:
        for job in jobs_list:
            tell(task(job))
        return out
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        for result in pool.map(task, jobs_list, chunksize=1):
            tell(result)
    return out
