"""The placement strategies the paper compares, as choices for one scenario.

A strategy answers a :class:`~.algorithm.Situation` (the whole cough schedule of a scenario)
with its moves: ``[(t_s, cell), ...]``, the cell it sends the purifier to at each decision,
``t_s`` seconds from the first cough (the first decision at 0.0). Only Algorithm 1 decides
again at later coughs; the others choose once.

- ``optimal``: Algorithm 1 (:class:`~.algorithm.Placer`) at each cough, with the coughs heard
  so far; a move only when the chosen cell changes.
- ``fixed-corner``: the testbed's first outlet (a wall socket the purifier plugs into; the
  next one when the cougher stands on it), whatever the cough.
- ``random-neighbour``: a 4-neighbour of the cough cell the purifier can stand on, drawn with
  ``seed`` and the scenario's number (the same draw for the same scenario, whatever else runs).
- ``oracle``: the cell of lowest true MRT, found by running every candidate cell in the sim;
  it is not a strategy here but the closed loop's brute force (:mod:`.closedloop`).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Protocol

import numpy as np

from ..protocol.testbed import HEADINGS, Testbed
from .algorithm import Cell, Decision, PlacementError, Placer, Situation

OPTIMAL, FIXED, RANDOM, ORACLE = "optimal", "fixed-corner", "random-neighbour", "oracle"
STRATEGIES = (OPTIMAL, FIXED, RANDOM, ORACLE)

Moves = list[tuple[float, Cell]]


class Strategy(Protocol):
    name: str

    def choose(self, situation: Situation, index: int = 0) -> Moves:
        """The moves for the scenario numbered ``index`` (its whole cough schedule)."""
        ...


class Optimal:
    """Algorithm 1 at every cough; :attr:`decisions` keeps the last scenario's decisions."""

    name = OPTIMAL

    def __init__(self, placer: Placer):
        self.placer = placer
        self.decisions: list[Decision] = []

    def choose(self, situation: Situation, index: int = 0) -> Moves:
        moves: Moves = []
        self.decisions = []
        here = situation.purifier_cell
        times = situation.cough_times_s
        for k, t_s in enumerate(times):
            heard = replace(situation, cough_times_s=tuple(times[:k + 1]), purifier_cell=here)
            decision = self.placer.decide(heard)
            self.decisions.append(decision)
            if not moves or decision.cell != moves[-1][1]:
                moves.append((float(t_s), decision.cell))
            here = decision.cell
        return moves


class FixedCorner:
    """The first outlet of the testbed the cougher does not stand on."""

    name = FIXED

    def __init__(self, testbed: Testbed):
        if not testbed.outlets:
            raise PlacementError(f"testbed {testbed.name!r} lists no outlets: the fixed-corner "
                                 "strategy needs one")
        self.testbed = testbed

    def choose(self, situation: Situation, index: int = 0) -> Moves:
        for outlet in self.testbed.outlets:
            cell = tuple(outlet.cell)
            if cell != tuple(situation.cough_cell) and \
                    self.testbed.why_inaccessible(cell, situation.layout) is None:
                return [(0.0, cell)]
        raise PlacementError(f"no outlet free of the cougher at {list(situation.cough_cell)}")


class RandomNeighbour:
    """A 4-neighbour of the cough cell, drawn from ``(seed, index)``."""

    name = RANDOM

    def __init__(self, testbed: Testbed, seed: int = 0):
        self.testbed, self.seed = testbed, int(seed)

    def neighbours(self, situation: Situation) -> list[Cell]:
        row, col = situation.cough_cell
        out = []
        for d_row, d_col in HEADINGS.values():
            cell = (row + d_row, col + d_col)
            if self.testbed.why_inaccessible(cell, situation.layout) is None:
                out.append(cell)
        return sorted(out)

    def choose(self, situation: Situation, index: int = 0) -> Moves:
        cells = self.neighbours(situation)
        if not cells:
            raise PlacementError(f"the cough cell {list(situation.cough_cell)} has no neighbour "
                                 "the purifier can stand on")
        rng = np.random.default_rng([self.seed, int(index)])
        return [(0.0, cells[int(rng.integers(len(cells)))])]
