"""How long a plan takes: an upper bound (every settle runs to its timeout) and a lower one.

Rover travel is the grid path length around furniture between cell centres at the speed the
device profile gives each rover; the two rovers move at the same time. A purifier placed by
the live policy moves during the record and ends where the policy sent it, so the next trial's
travel from there is bounded by the longest path to its target.
"""

from __future__ import annotations

from dataclasses import dataclass

from .plan import Plan, Trial
from .testbed import Testbed


@dataclass(frozen=True)
class TrialEstimate:
    index: int
    travel_s: float
    baseline_s: float
    fog_s: float
    record_s: float
    settle_min_s: float
    settle_max_s: float

    @property
    def max_s(self) -> float:
        return self.travel_s + self.baseline_s + self.fog_s + self.record_s + self.settle_max_s

    @property
    def min_s(self) -> float:
        return self.travel_s + self.baseline_s + self.fog_s + self.record_s + self.settle_min_s


@dataclass(frozen=True)
class Estimate:
    trials: list[TrialEstimate]

    @property
    def duration_s(self) -> float:
        """Upper bound: every settle waits for its timeout."""
        return sum(t.max_s for t in self.trials)

    @property
    def duration_min_s(self) -> float:
        """Lower bound: every settle is done after its hold time."""
        return sum(t.min_s for t in self.trials)


def estimate(plan: Plan) -> Estimate:
    testbed = plan.testbed
    where: dict[str, tuple[int, int] | None] = {
        agent: (testbed.agents[agent].home if agent in testbed.agents else None)
        for agent in ("cougher", "purifier")}
    unknown: set[str] = set()
    out = []
    for trial in plan.trials:
        targets = {"cougher": trial.cough_cell}
        if trial.purifier.power and not trial.purifier.policy:
            targets["purifier"] = trial.purifier.cell
        travel = 0.0
        for agent, target in targets.items():
            speed = plan.rover_speed_m_per_s.get(agent) or 0.0
            if speed <= 0:
                continue
            metres = _distance(testbed, where[agent], target, trial, agent in unknown)
            travel = max(travel, metres / speed)
            where[agent] = target
            unknown.discard(agent)
        if trial.purifier.power and trial.purifier.policy:
            unknown.add("purifier")
        settle = trial.settle
        out.append(TrialEstimate(
            index=trial.index, travel_s=travel, baseline_s=trial.baseline_s,
            fog_s=trial.cough.fog_s, record_s=trial.record_s,
            settle_min_s=settle.hold_s if settle.until != "none" else 0.0,
            settle_max_s=settle.timeout_s if settle.until != "none" else 0.0))
    return Estimate(out)


def _distance(testbed: Testbed, start: tuple[int, int] | None, goal: tuple[int, int],
              trial: Trial, unknown: bool) -> float:
    if unknown:
        starts = testbed.accessible_cells(trial.layout)
    elif start is None:
        return 0.0  # placed by hand before the first trial
    else:
        starts = [start]
    lengths = []
    for cell in starts:
        metres = testbed.path_length_m(cell, goal, trial.layout)
        if metres is None:  # walled in by furniture: count the straight grid distance
            dx, dy = testbed.cell_size_m
            metres = abs(cell[0] - goal[0]) * dy + abs(cell[1] - goal[1]) * dx
        lengths.append(metres)
    return max(lengths, default=0.0)
