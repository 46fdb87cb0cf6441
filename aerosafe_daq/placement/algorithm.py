"""Algorithm 1 of the paper: where the purifier goes after a cough, and its fan afterwards.

When a cough is heard at a cell, :class:`Placer` predicts the concentration with the purifier at
every accessible cell (one batched ``predict`` of the digital-twin model), turns each prediction
into its objective (:mod:`.objective`), keeps the cells within the tolerance (the paper's tau)
of the best, and chooses the one nearest the purifier's current cell by grid path length
around furniture (:meth:`~aerosafe_daq.protocol.testbed.Testbed.path_length_m`).

The objective (``objective``):

- ``"mrt"`` (the default, the paper's): the residence time of a prediction, by ``criterion``;
  tau is ``tolerance_s``, seconds.
- ``"exposure"``: the predicted excess averaged over the room's cells (or the testbed's
  ``occupied`` ones) and integrated over the model's horizon, ug s/m3; tau is
  ``exposure_tolerance``, a fraction of the lowest (0.05: cells within 5 % of it).

Every decision predicts both, whichever it minimizes: the fan policy runs on the predicted
residence times, and a recorded decision shows what the other objective would have said.

Residence time of a prediction (``criterion``):

- ``"room"`` (the default): the MRT of the room mean, the mean over the grid's cells of the
  predicted excess. That is the figure the closed-loop evaluation scores (the room mean of the
  sensors, ``sensor = "room"`` of :func:`aerosafe_daq.residence.analyze.analyze_pm`), so the
  policy minimizes what it is judged on; one curve per cell is also what the paper's
  ``R_(x_i, y_i)`` denotes.
- ``"cells"``: the mean over the cells of each cell's own MRT (as the models' MRTE is
  computed); it weighs the slowest corners more.

MRT is the paper's time to baseline (:func:`aerosafe_daq.models.metrics.mrt`): from the first
cough until the curve stays below ``delta_ug_m3`` (1 ug/m3, the residence analysis' floor, which
is the room mean's threshold on the testbed) for ``hold_s``. The model's curve is interpolated
from its own time base (10 s) onto ``step_s`` (1 s) first, so nearby cells do not tie on the
coarse steps. A curve that never returns counts as the end of the model's horizon.

The fan after the cough is :class:`FanPolicy` (the algorithm's ``else`` branch).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from ..errors import AerosafeError
from ..models.data import CONDITION_COLUMNS, ORIENTATIONS, GridSpec
from ..models.metrics import mrt
from ..protocol.testbed import BASE_LAYOUT, Testbed
from .objective import (
    DEFAULT_EXPOSURE_TOLERANCE,
    DEFAULT_OBJECTIVE,
    EXPOSURE_UNIT,
    OBJECTIVES,
    cell_mask,
    exposure,
)

if TYPE_CHECKING:
    from ..models.base import Estimator

Cell = tuple[int, int]
CRITERIA = ("room", "cells")
DEFAULT_TOLERANCE_S = 5.0
DELTA_UG_M3 = 1.0
HOLD_S = 30.0


class PlacementError(AerosafeError, ValueError):
    """A placement request that cannot be answered (a cell outside the grid...)."""


@dataclass(frozen=True)
class Situation:
    """What Algorithm 1 knows when a cough is heard.

    ``cough_times_s`` are the coughs heard so far, seconds from the first (0.0 first);
    ``purifier_cell`` is where the purifier rover stands now (``None``: unknown, then the first
    candidate in row-major order wins a tie); ``purifier_fan`` the level it runs at after the
    cough (``None``: the purifier's top level); ``ac_fan`` a fan level of the testbed's AC when
    ``ac_power``; ``ac_location`` where the unit stands (``None``: the testbed's default).
    """

    cough_cell: Cell
    orientation: str
    purifier_cell: Cell | None = None
    cough_times_s: tuple[float, ...] = (0.0,)
    ac_power: bool = False
    ac_fan: str | None = None
    ac_location: str | None = None
    purifier_fan: int | None = None
    layout: str = BASE_LAYOUT


@dataclass(frozen=True)
class Decision:
    """Algorithm 1's answer: the cell, why, and what it predicted for every cell."""

    cell: Cell
    predicted_mrt_s: dict[Cell, float]
    """Predicted residence time (s, ``criterion``) with the purifier at each candidate cell."""
    candidates: tuple[Cell, ...]
    """The cells within tolerance of the best by the objective, nearest first."""
    best_mrt_s: float
    """The lowest predicted residence time."""
    path_m: float | None
    """Grid path length from the purifier's cell to :attr:`cell` (``None``: its cell unknown)."""
    tolerance_s: float
    criterion: str
    reason: str
    latency_s: float
    """Wall time of the decision: the batched prediction, both objectives and the choice."""
    objective: str = DEFAULT_OBJECTIVE
    """What the choice minimized: ``mrt`` or ``exposure`` (:mod:`.objective`)."""
    predicted_exposure: dict[Cell, float] = field(default_factory=dict)
    """Predicted exposure (ug s/m3, over :attr:`occupied` or the room) at each candidate."""
    best_exposure: float = float("nan")
    exposure_tolerance: float = DEFAULT_EXPOSURE_TOLERANCE
    occupied: tuple[Cell, ...] | None = None
    """The cells the exposure is taken over; ``None``: the whole room."""

    @property
    def mrt_s(self) -> float:
        """Predicted residence time at the chosen cell."""
        return self.predicted_mrt_s[self.cell]

    @property
    def exposure(self) -> float:
        """Predicted exposure (ug s/m3) at the chosen cell."""
        return self.predicted_exposure.get(self.cell, float("nan"))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: cells as ``[row, col]``, the per-cell figures as ``"row,col": value``."""
        return {"cell": list(self.cell), "objective": self.objective,
                "mrt_s": round(self.mrt_s, 1), "best_mrt_s": round(self.best_mrt_s, 1),
                "exposure": _round(self.exposure), "best_exposure": _round(self.best_exposure),
                "predicted_mrt_s": {f"{r},{c}": round(v, 1)
                                    for (r, c), v in self.predicted_mrt_s.items()},
                "predicted_exposure": {f"{r},{c}": _round(v)
                                       for (r, c), v in self.predicted_exposure.items()},
                "exposure_unit": EXPOSURE_UNIT,
                "occupied": None if self.occupied is None else [list(c) for c in self.occupied],
                "candidates": [list(c) for c in self.candidates],
                "path_m": None if self.path_m is None else round(self.path_m, 3),
                "tolerance_s": self.tolerance_s, "exposure_tolerance": self.exposure_tolerance,
                "criterion": self.criterion, "reason": self.reason,
                "latency_s": round(self.latency_s, 4)}


def _round(value: float) -> float | None:
    return None if not np.isfinite(value) else round(float(value), 1)


class Placer:
    """Algorithm 1 bound to a trained model and the testbed it was trained for.

    ``model`` is any fitted :class:`~aerosafe_daq.models.base.Estimator`; ``objective`` what
    :meth:`decide` minimizes unless told otherwise (the module docstring). The exposure is
    taken over the testbed's ``occupied`` cells when it lists some.
    Raises :class:`~aerosafe_daq.models.base.ModelError` when the model is of another testbed.
    """

    def __init__(self, model: Estimator, testbed: Testbed, *,
                 tolerance_s: float = DEFAULT_TOLERANCE_S, criterion: str = "room",
                 objective: str = DEFAULT_OBJECTIVE,
                 exposure_tolerance: float = DEFAULT_EXPOSURE_TOLERANCE,
                 delta_ug_m3: float = DELTA_UG_M3, hold_s: float = HOLD_S, step_s: float = 1.0):
        if criterion not in CRITERIA:
            raise PlacementError(f"criterion {criterion!r} is not one of {', '.join(CRITERIA)}")
        _check_objective(objective)
        if not tolerance_s >= 0:
            raise PlacementError(f"tolerance {tolerance_s:g} s: it must be 0 or more")
        if not exposure_tolerance >= 0:
            raise PlacementError(f"exposure tolerance {exposure_tolerance:g}: it must be 0 or "
                                 "more (a fraction of the lowest exposure)")
        model.grid_.check_matches(grid_of(testbed), what="testbed")
        self.model, self.testbed = model, testbed
        self.grid: GridSpec = model.grid_
        self.tolerance_s, self.criterion = float(tolerance_s), criterion
        self.objective, self.exposure_tolerance = objective, float(exposure_tolerance)
        self.delta_ug_m3, self.hold_s, self.step_s = float(delta_ug_m3), float(hold_s), step_s

    @property
    def occupied(self) -> tuple[Cell, ...] | None:
        """The testbed's occupied cells (the exposure's cells); ``None``: the whole room."""
        cells = tuple(tuple(c) for c in self.testbed.occupied)
        return cells or None

    # ---- the pieces ---------------------------------------------------------------------
    def check(self, situation: Situation) -> None:
        """Raise :class:`PlacementError` for a situation the testbed cannot have."""
        bed = self.testbed
        if situation.layout not in bed.layout_names:
            raise PlacementError(f"layout {situation.layout!r} is not one of "
                                 f"{', '.join(bed.layout_names)}")
        reason = bed.why_inaccessible(tuple(situation.cough_cell), situation.layout)
        if reason:
            raise PlacementError(f"cough cell: {reason}")
        if situation.purifier_cell is not None and not bed.in_grid(situation.purifier_cell):
            raise PlacementError(f"purifier cell: {bed.why_inaccessible(situation.purifier_cell)}")
        if situation.orientation not in ORIENTATIONS:
            raise PlacementError(f"orientation {situation.orientation!r} is not one of "
                                 f"{', '.join(ORIENTATIONS)}")
        if situation.ac_power and situation.ac_fan not in self.grid.ac_fans_m3_h:
            raise PlacementError(f"AC fan {situation.ac_fan!r} is not one of "
                                 f"{', '.join(self.grid.ac_fans_m3_h) or '(no AC)'}")
        times = situation.cough_times_s
        if not times or times[0] != 0.0 or any(np.diff(times) < 0):
            raise PlacementError(f"cough times {list(times)}: they start at 0.0 (the first "
                                 "cough) and rise")
        for cell in self.occupied or ():
            if not bed.in_grid(cell):
                raise PlacementError(f"occupied {bed.why_inaccessible(cell)}")

    def cells(self, situation: Situation) -> list[Cell]:
        """Where the purifier may go: the accessible cells of the layout but the cougher's,
        reachable from the purifier's cell around the furniture."""
        bed, here = self.testbed, situation.purifier_cell
        out = []
        for cell in bed.accessible_cells(situation.layout):
            if cell == tuple(situation.cough_cell):
                continue
            if here is not None and bed.path_length_m(tuple(here), cell,
                                                      situation.layout) is None:
                continue
            out.append(cell)
        if not out:
            raise PlacementError(f"no cell the purifier can reach from {list(here or ())}")
        return out

    def conditions(self, situation: Situation, cells: list[Cell]) -> pd.DataFrame:
        """One model-input row (:data:`~aerosafe_daq.models.data.CONDITION_COLUMNS`) per cell."""
        grid = self.grid
        ac_fan = situation.ac_fan if situation.ac_power else "off"
        location = situation.ac_location or grid.default_ac_location
        fan = situation.purifier_fan or grid.purifier_levels
        row, col = situation.cough_cell
        common = {"session": "placement", "setup": f"{situation.layout}|ac-{location}|fan-{ac_fan}",
                  "layout": situation.layout, "cough_row": int(row), "cough_col": int(col),
                  "orientation": situation.orientation, "ac_power": bool(situation.ac_power),
                  "ac_fan": ac_fan, "ac_location": location, "purifier_fan": int(fan),
                  "cough_times_s": tuple(float(t) for t in situation.cough_times_s)}
        rows = [{**common, "trial": k, "purifier_row": int(r), "purifier_col": int(c)}
                for k, (r, c) in enumerate(cells)]
        return pd.DataFrame(rows, columns=list(CONDITION_COLUMNS))

    def predict(self, situation: Situation, cells: list[Cell]) -> tuple[np.ndarray, np.ndarray]:
        """(len(cells),) predicted residence time, s, by :attr:`criterion`, and (len(cells),)
        predicted exposure, ug s/m3, over :attr:`occupied` (the module docstring); one
        batched prediction."""
        pred = np.asarray(self.model.predict(self.conditions(situation, cells)), dtype=float)
        t_model = np.asarray(self.model.t_s_, dtype=float)
        scale = self.model.norm_.scale_ug_m3
        mask = cell_mask(self.occupied, self.grid.rows, self.grid.cols)
        dose = exposure(t_model, pred, mask) * scale
        t_fine = _fine_base(t_model[0], t_model[-1], self.step_s)
        curves = np.nanmean(pred, axis=1, keepdims=True) if self.criterion == "room" else pred
        fine = _resample(t_model, curves, t_fine)
        delta = np.full(fine.shape[:2], self.delta_ug_m3 / scale)
        return np.nanmean(mrt(t_fine, fine, delta, self.hold_s), axis=1), dose

    def predict_mrt(self, situation: Situation, cells: list[Cell]) -> np.ndarray:
        """(len(cells),) predicted residence time, s, by :attr:`criterion`."""
        return self.predict(situation, cells)[0]

    # ---- the algorithm ------------------------------------------------------------------
    def decide(self, situation: Situation, *, objective: str | None = None) -> Decision:
        """Algorithm 1 for one heard cough (the module docstring); ``objective`` overrides
        :attr:`objective` for this decision."""
        began = time.perf_counter()
        objective = objective or self.objective
        _check_objective(objective)
        self.check(situation)
        cells = self.cells(situation)
        mrts, doses = self.predict(situation, cells)
        if objective == "mrt":
            score, best = mrts, float(np.min(mrts))
            limit = best + self.tolerance_s
        else:
            score, best = doses, float(np.min(doses))
            limit = best + self.exposure_tolerance * abs(best)
        within = [c for c, m in zip(cells, score, strict=True) if m <= limit]
        here = situation.purifier_cell
        if here is None:
            ranked = [(None, c) for c in within]
        else:
            bed, layout = self.testbed, situation.layout
            ranked = sorted(((bed.path_length_m(tuple(here), c, layout), c) for c in within),
                            key=lambda pc: pc[0])
        path, cell = ranked[0]
        predicted = {c: float(m) for c, m in zip(cells, mrts, strict=True)}
        dosed = {c: float(d) for c, d in zip(cells, doses, strict=True)}
        latency = time.perf_counter() - began
        lowest = cells[int(np.argmin(score))]
        if objective == "mrt":
            label = "room-mean MRT" if self.criterion == "room" else "mean cell MRT"
            reason = (f"lowest predicted {label} {best:.0f} s at {list(lowest)}; "
                      f"{len(within)} cell(s) within {self.tolerance_s:g} s")
        else:
            where = "occupied-cell" if self.occupied else "room"
            reason = (f"lowest predicted {where} exposure {best:.0f} {EXPOSURE_UNIT} at "
                      f"{list(lowest)}; {len(within)} cell(s) within "
                      f"{100 * self.exposure_tolerance:g} %")
        if here is not None:
            reason += f"; nearest to the purifier at {list(here)}: {path:g} m"
        return Decision(cell=cell, predicted_mrt_s=predicted,
                        candidates=tuple(c for _, c in ranked), best_mrt_s=float(np.min(mrts)),
                        path_m=path, tolerance_s=self.tolerance_s, criterion=self.criterion,
                        reason=reason, latency_s=latency, objective=objective,
                        predicted_exposure=dosed, best_exposure=float(np.min(doses)),
                        exposure_tolerance=self.exposure_tolerance, occupied=self.occupied)


def _check_objective(objective: str) -> None:
    if objective not in OBJECTIVES:
        raise PlacementError(f"objective {objective!r} is not one of {', '.join(OBJECTIVES)}")


def decide(model: Estimator, testbed: Testbed, situation: Situation, **settings: Any
           ) -> Decision:
    """Algorithm 1 in one call: ``Placer(model, testbed, **settings).decide(situation)``."""
    return Placer(model, testbed, **settings).decide(situation)


def grid_of(testbed: Testbed, profile: Any = None) -> GridSpec:
    """The model-side description of ``testbed`` (what a model trained on it carries)."""
    profile_dict = profile.model_dump(mode="json") if hasattr(profile, "model_dump") else profile
    return GridSpec.from_testbed(testbed.model_dump(mode="json"), profile_dict)


def _fine_base(start: float, end: float, step: float) -> np.ndarray:
    """``start, start + step, ...`` up to the model's last time ``end``, which it always ends
    on: never past it (the curve would be extrapolated), nor a sliver short of it."""
    t = np.arange(start, end, step)
    return np.append(t[t < end - 1e-6 * step], end)


def _resample(t_src: np.ndarray, y: np.ndarray, t_dst: np.ndarray) -> np.ndarray:
    """Linear interpolation of ``y`` (N, C, T_src) from ``t_src`` onto ``t_dst``."""
    idx = np.clip(np.searchsorted(t_src, t_dst, side="right") - 1, 0, t_src.size - 2)
    w = (t_dst - t_src[idx]) / (t_src[idx + 1] - t_src[idx])
    return y[..., idx] * (1 - w) + y[..., idx + 1] * w


# ---- the fan ------------------------------------------------------------------------------
@dataclass(frozen=True)
class FanCommand:
    """A fan setting the policy asks for: ``power`` and ``fan`` level, and why."""

    power: bool
    fan: int | None
    reason: str


@dataclass
class FanPolicy:
    """The purifier's fan after a cough (Algorithm 1's ``else`` branch).

    After each cough the fan runs at ``cough_fan``. Then:

    - with a sensor on the purifier (``update`` given its excess over the pre-cough baseline,
      ug/m3): off once the excess has been above ``threshold_ug_m3`` since the last cough (the
      plume reached the purifier) and then stayed below it for ``hold_s``; or below it for
      ``hold_s`` once the predicted residence times have passed (a plume that never came);
    - without one: the ``lowest_fan`` level once the time since the last cough exceeds the sum
      of the predicted residence times of the coughs so far (``sum_k R_k``).
    """

    cough_fan: int
    lowest_fan: int = 1
    threshold_ug_m3: float = 3.0
    hold_s: float = HOLD_S
    coughs: list[tuple[float, float]] = field(default_factory=list)
    """(time, predicted residence time) of each cough, s."""
    _setting: tuple[bool, int | None] | None = None
    _seen_plume: bool = False
    _below_since: float | None = None

    def cough(self, t_s: float, residence_s: float) -> FanCommand | None:
        """A cough at ``t_s`` whose aerosol is predicted to stay ``residence_s``: the fan up."""
        self.coughs.append((float(t_s), float(residence_s)))
        self._seen_plume, self._below_since = False, None
        return self._set(True, self.cough_fan, f"cough {len(self.coughs)} heard")

    @property
    def residence_sum_s(self) -> float:
        return float(sum(r for _, r in self.coughs))

    def update(self, t_s: float, excess_ug_m3: float | None = None) -> FanCommand | None:
        """The command to send at ``t_s``, or ``None`` when the fan stays as it is."""
        if not self.coughs:
            return None
        since = t_s - self.coughs[-1][0]
        expired = since > self.residence_sum_s
        if excess_ug_m3 is None:
            if expired:
                return self._set(True, self.lowest_fan,
                                 f"{since:.0f} s since the last cough > the predicted "
                                 f"residence times ({self.residence_sum_s:.0f} s)")
            return None
        if excess_ug_m3 >= self.threshold_ug_m3:
            self._seen_plume, self._below_since = True, None
            return None
        self._below_since = t_s if self._below_since is None else self._below_since
        if (self._seen_plume or expired) and t_s - self._below_since >= self.hold_s:
            return self._set(False, None, f"purifier sensor below {self.threshold_ug_m3:g} "
                             f"ug/m3 over baseline for {self.hold_s:g} s")
        return None

    def _set(self, power: bool, fan: int | None, reason: str) -> FanCommand | None:
        if self._setting == (power, fan):
            return None
        self._setting = (power, fan)
        return FanCommand(power, fan, reason)
