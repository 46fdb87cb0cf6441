"""Closed-loop evaluation of the placement strategies on the simulated testbed.

For each random scenario (cough cell, orientation, AC state, the purifier's starting cell and,
with several coughs, their schedule) every strategy of :mod:`.strategies` chooses, its choice
is run in the sim :class:`~aerosafe_daq.sim.world.World`, and it is scored by the true room
MRT; the oracle is the best of every candidate cell run the same way. Runs are shared: a
strategy that chooses a cell the oracle ran reuses that run, so a scenario costs one sim trial
per candidate cell (8 on the 3 x 3 chamber) plus one per Algorithm 1 path that moves the
purifier at a later cough.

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
- ``resolution_m``: the sim's voxel size, 0.1 m as the models' training corpus; 0.2 m runs
  about 4x faster but is a different (coarser) room flow.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field, replace
from functools import partial
from typing import Any

import numpy as np
import pandas as pd

from ..catalog import PURIFIERS
from ..protocol.plan import AcState, CoughSequence, PurifierState, SettleRule, Trial, relay_switches
from ..protocol.testbed import Testbed
from .algorithm import Cell, PlacementError, Placer, Situation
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


def room_mrt(frame: pd.DataFrame, record_s: float) -> tuple[float, bool]:
    """The room mean's MRT (s) of a run, and whether it was censored at ``record_s``."""
    from ..residence.analyze import ROOM, analyze_pm

    stats = analyze_pm(frame, size="pm2_5")
    room = stats[stats["sensor"] == ROOM].iloc[0]
    if bool(room["returned"]) and np.isfinite(room["mrt_s"]):
        return float(room["mrt_s"]), False
    return float(record_s), True


def run_path(testbed: Testbed, settings: SimSettings, job: tuple[Situation, Path]
             ) -> tuple[float, bool]:
    """True room MRT of one run: ``job`` is (situation, path). Module level: a process pool
    calls it."""
    situation, path = job
    record_s = float(situation.cough_times_s[-1]) + settings.record_after_last_s
    return room_mrt(simulate(testbed, situation, path, settings), record_s)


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
    """Every scenario's choices and true MRTs; :meth:`summary` is the ``--json`` output."""

    scenarios: list[Scenario]
    rows: list[dict[str, Any]]
    settings: SimSettings
    model: str = ""
    tolerance_s: float = 0.0
    criterion: str = "room"
    elapsed_s: float = 0.0
    runs: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, saved: dict[str, Any]) -> Evaluation:
        """An evaluation back from the JSON :func:`~.report.write_results` wrote (its rows and
        summary; the scenarios themselves are not kept)."""
        summary = saved["summary"]
        return cls([], saved["scenarios"], SimSettings(**summary["settings"]),
                   model=summary.get("model", ""), tolerance_s=summary.get("tolerance_s", 0.0),
                   criterion=summary.get("criterion", "room"),
                   elapsed_s=summary.get("elapsed_s", 0.0), runs=summary.get("sim_runs", 0))

    def mrts(self, strategy: str) -> np.ndarray:
        return np.array([r["strategies"][strategy]["mrt_s"] for r in self.rows])

    def summary(self) -> dict[str, Any]:
        strategies = {}
        for name in (OPTIMAL, FIXED, RANDOM, ORACLE):
            values = self.mrts(name)
            strategies[name] = {
                "mrt_s": float(values.mean()), "median_s": float(np.median(values)),
                "std_s": float(values.std()), "min_s": float(values.min()),
                "max_s": float(values.max()),
                "censored": int(sum(r["strategies"][name]["censored"] for r in self.rows))}
        opt, oracle = self.mrts(OPTIMAL), self.mrts(ORACLE)
        at_or_below = {name: float(np.mean(opt <= self.mrts(name) + 1e-9))
                       for name in (FIXED, RANDOM)}
        at_or_below["both"] = float(np.mean((opt <= self.mrts(FIXED) + 1e-9)
                                            & (opt <= self.mrts(RANDOM) + 1e-9)))
        by_ac = {}
        for ac in sorted({r["ac"] for r in self.rows}):
            mine = np.array([r["ac"] == ac for r in self.rows])
            by_ac[ac] = {"scenarios": int(mine.sum()),
                         **{f"{name}_mrt_s": float(self.mrts(name)[mine].mean())
                            for name in (OPTIMAL, FIXED, RANDOM, ORACLE)},
                         "optimal_at_or_below_both": float(np.mean(
                             (opt[mine] <= self.mrts(FIXED)[mine] + 1e-9)
                             & (opt[mine] <= self.mrts(RANDOM)[mine] + 1e-9)))}
        latency = np.array([d for r in self.rows for d in r["latency_s"]])
        return {"strategies": strategies, "scenarios": len(self.rows),
                "coughs": len(self.rows[0]["cough_times_s"]) if self.rows else 0,
                "optimal_at_or_below": at_or_below,
                "optimal_vs_oracle": {"ratio_of_means": float(opt.mean() / oracle.mean()),
                                      "mean_ratio": float(np.mean(opt / oracle)),
                                      "mean_gap_s": float(np.mean(opt - oracle)),
                                      "oracle_found": float(np.mean(opt <= oracle + 1e-9))},
                "by_ac": by_ac,
                "latency_s": {"mean": float(latency.mean()), "max": float(latency.max())},
                "model": self.model, "tolerance_s": self.tolerance_s,
                "criterion": self.criterion, "settings": asdict(self.settings),
                "sim_runs": self.runs, "elapsed_s": round(self.elapsed_s, 1), **self.extra}


def evaluate(placer: Placer, scenarios: Sequence[Scenario], settings: SimSettings = SimSettings(),
             *, seed: int = 0, jobs: int = 1, progress: Progress | None = None) -> Evaluation:
    """Run every strategy of every scenario in the sim (the module docstring).

    ``seed`` draws the random neighbours; ``jobs`` > 1 runs the sim trials in that many
    processes. ``progress(done, total, text)`` is called after each sim run.
    """
    began = time.perf_counter()
    testbed = placer.testbed
    optimal, fixed = Optimal(placer), FixedCorner(testbed)
    neighbour = RandomNeighbour(testbed, seed)
    plans, jobs_list, index = [], [], {}

    def need(situation: Situation, path: Path, key: int) -> None:
        if (key, path) not in index:
            index[(key, path)] = len(jobs_list)
            jobs_list.append((situation, path))

    for scenario in scenarios:
        s = scenario.situation
        chosen = {OPTIMAL: optimal.choose(s, scenario.index),
                  FIXED: fixed.choose(s, scenario.index),
                  RANDOM: neighbour.choose(s, scenario.index)}
        latency = [d.latency_s for d in optimal.decisions]
        predicted = optimal.decisions[0].predicted_mrt_s
        candidates = placer.cells(replace(s, cough_times_s=s.cough_times_s[:1]))
        paths = {name: path_of(testbed, s, moves, settings) for name, moves in chosen.items()}
        every = {cell: path_of(testbed, s, [(0.0, cell)], settings) for cell in candidates}
        for path in (*paths.values(), *every.values()):
            need(s, path, scenario.index)
        plans.append((scenario, chosen, paths, every, latency, predicted))

    results = _run_all(testbed, settings, jobs_list, jobs, progress)
    rows = []
    for scenario, chosen, paths, every, latency, predicted in plans:
        s, key = scenario.situation, scenario.index
        truth = {cell: results[index[(key, path)]] for cell, path in every.items()}
        best = min(truth.values(), key=lambda r: r[0])[0]
        ties = [c for c, r in truth.items() if r[0] <= best + 1e-9]
        here = s.purifier_cell
        oracle_cell = min(ties, key=lambda c: (testbed.path_length_m(here, c, s.layout) or 0.0,
                                               c)) if here is not None else ties[0]
        row = {"index": key, "cough_cell": list(s.cough_cell), "orientation": s.orientation,
               "ac": f"{s.ac_fan}@{s.ac_location}" if s.ac_power else "off",
               "purifier_start": list(here) if here is not None else None,
               "cough_times_s": list(s.cough_times_s), "latency_s": latency,
               "true_mrt_s": {f"{r},{c}": v[0] for (r, c), v in truth.items()},
               "predicted_mrt_s": {f"{r},{c}": v for (r, c), v in predicted.items()},
               "strategies": {}}
        for name, moves in chosen.items():
            mrt_s, censored = results[index[(key, paths[name])]]
            row["strategies"][name] = {"cells": [list(c) for _, c in moves], "mrt_s": mrt_s,
                                       "censored": censored}
        row["strategies"][ORACLE] = {"cells": [list(oracle_cell)], "mrt_s": best,
                                     "censored": truth[oracle_cell][1]}
        rows.append(row)
    return Evaluation(list(scenarios), rows, settings, model=placer.model.name,
                      tolerance_s=placer.tolerance_s, criterion=placer.criterion,
                      elapsed_s=time.perf_counter() - began, runs=len(jobs_list))


def _run_all(testbed: Testbed, settings: SimSettings, jobs_list: list, jobs: int,
             progress: Progress | None) -> list[tuple[float, bool]]:
    task = partial(run_path, testbed, settings)
    total = len(jobs_list)
    out: list[tuple[float, bool]] = []

    def tell(result: tuple[float, bool]) -> None:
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
