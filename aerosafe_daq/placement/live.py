"""The live placement of a run: Algorithm 1 when a cough is heard in a ``purifier: {cell: policy}``
trial, then the purifier rover there and its fan by the fan policy.

The engine (:class:`~aerosafe_daq.orchestrator.engine.Engine`, its ``placement``) calls:

- :meth:`LivePlacement.begin` when a policy trial starts;
- :meth:`LivePlacement.heard` for each cough heard, with where the purifier stands; it returns
  the :class:`~.algorithm.Decision` the engine records and drives to. It minimizes the
  trial's ``objective`` (``purifier: {cell: policy, objective: exposure}``; unset: the
  placer's, the paper's MRT). Today the cough is the
  engine's own cough event, taken as heard when the compressor valve closes (the cough is
  over). **The seam for the microphone**: a cough detector (DESIGN section 11, not built yet)
  makes a :class:`CoughHeard` with the time it heard the cough, ``source="microphone"`` and the
  cell its localization found, and hands it to the engine's ``_cough_heard`` instead;
- :meth:`LivePlacement.fan` once a second for the fan policy (:class:`~.algorithm.FanPolicy`),
  with the purifier's own sensor's excess when ``sensor`` names one.

Which model: ``aerosafe run --placement-model RUN_DIR`` (a run folder of ``aerosafe train``);
without it, :func:`default_model` (the compartment model fitted on the simulated corpus of the
``chamber-3x3`` testbed, whose rates ship in :mod:`.builtin_model`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..models.base import ModelError
from .algorithm import Cell, Decision, FanCommand, FanPolicy, Placer, Situation

if TYPE_CHECKING:
    from ..models.base import Estimator
    from ..protocol.plan import Plan, Trial


@dataclass(frozen=True)
class CoughHeard:
    """A cough as the live placement learns of it: ``t_s`` from the trial's first cough, the
    cell it came from, the cougher's heading, and who heard it (``"event"``: the engine's
    cough; ``"microphone"``: a detector)."""

    t_s: float
    cell: Cell
    orientation: str
    source: str = "event"


@dataclass
class LivePlacement:
    """Algorithm 1 and the fan policy for the policy trials of one run.

    ``sensor``: the id of a testbed sensor that rides on the purifier (the fan policy then
    switches off below ``threshold_ug_m3`` over its baseline); ``None``: the time rule.
    ``lowest_fan``: the purifier's lowest level.
    """

    placer: Placer
    sensor: str | None = None
    threshold_ug_m3: float = 3.0
    lowest_fan: int = 1
    decisions: list[Decision] = field(default_factory=list)
    _coughs: list[float] = field(default_factory=list)
    _fan: FanPolicy | None = None

    def begin(self, trial: Trial) -> None:
        """A policy trial starts: no cough heard yet, the fan policy reset."""
        self._coughs, self.decisions = [], []
        fan = int(trial.purifier.fan or self.placer.grid.purifier_levels)
        self._fan = FanPolicy(cough_fan=fan, lowest_fan=self.lowest_fan,
                              threshold_ug_m3=self.threshold_ug_m3)
        self._fan._setting = (True, fan)  # the engine's setup switched it on at that level

    def heard(self, trial: Trial, cough: CoughHeard, purifier_cell: Cell | None) -> Decision:
        """Algorithm 1 with every cough heard in this trial so far."""
        if self._fan is None:
            self.begin(trial)
        self._coughs.append(float(cough.t_s))
        first = self._coughs[0]
        situation = Situation(
            cough_cell=tuple(cough.cell), orientation=cough.orientation,
            purifier_cell=None if purifier_cell is None else tuple(purifier_cell),
            cough_times_s=tuple(round(t - first, 3) for t in self._coughs),
            ac_power=trial.ac.power, ac_fan=trial.ac.fan, ac_location=trial.ac.location,
            purifier_fan=trial.purifier.fan, layout=trial.layout)
        decision = self.placer.decide(situation, objective=trial.purifier.objective)
        self.decisions.append(decision)
        return decision

    def fan_after_cough(self) -> FanCommand | None:
        """The fan right after the last decision: up to the trial's level. The cough's
        residence time for the fan rule is the decision's predicted MRT (from the first cough)
        less the time since the first cough."""
        if self._fan is None or not self.decisions:
            return None
        since_first = self._coughs[-1] - self._coughs[0]  # the MRT counts from the first cough
        return self._fan.cough(self._coughs[-1], max(self.decisions[-1].mrt_s - since_first, 0.0))

    def fan(self, t_s: float, excess_ug_m3: float | None = None) -> FanCommand | None:
        """What the fan should do at ``t_s`` (from the first cough), or ``None``: no change."""
        if self._fan is None:
            return None
        return self._fan.update(t_s, excess_ug_m3 if self.sensor else None)


def live_placement(plan: Plan, model_dir: str | Path | None = None, **settings: Any
                   ) -> LivePlacement:
    """The live placement of ``plan``: the model of ``model_dir`` (or :func:`default_model`),
    checked against the plan's testbed; ``settings`` go to :class:`~.algorithm.Placer`."""
    from ..models import load_model

    testbed = plan.testbed
    if model_dir is None:
        model = default_model(plan)
    else:
        path = Path(model_dir)
        if not path.exists():
            raise ModelError(f"{path}: no such run folder (aerosafe train --out writes one)")
        model = load_model(path)
    sensor = settings.pop("sensor", None)
    if sensor is not None and sensor not in {s.id for s in testbed.sensors}:
        raise ModelError(f"purifier sensor {sensor!r} is not a sensor of testbed "
                         f"{testbed.name!r}")
    levels = getattr(plan.purifier_model, "levels", None) or [1]
    return LivePlacement(Placer(model, testbed, **settings), sensor=sensor,
                         lowest_fan=int(min(levels)))


def default_model(plan: Plan) -> Estimator:
    """The built-in placement model: the compartment model fitted on the simulated corpus of
    the ``chamber-3x3`` testbed (:mod:`.builtin_model`); another testbed needs its own."""
    from . import builtin_model as shipped
    from .algorithm import grid_of

    testbed = plan.testbed
    if testbed.name != shipped.TESTBED:
        raise ModelError(f"the built-in placement model is of testbed {shipped.TESTBED}, this "
                         f"run's is {testbed.name}; give --placement-model RUN_DIR (aerosafe "
                         "train --model compartment --out RUN_DIR on its sessions)")
    return shipped.build(grid_of(testbed, plan.profile))
