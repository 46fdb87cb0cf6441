"""Purifier placement: the paper's Algorithm 1, the strategies it is compared with, and their
closed-loop evaluation on the simulated testbed (DESIGN section 10).

- :mod:`.algorithm`: :class:`Placer` (Algorithm 1 bound to a trained model and a testbed:
  ``decide(Situation) -> Decision``, one batched model prediction for every candidate cell),
  :class:`FanPolicy` (the fan after the cough).
- :mod:`.objective`: what it minimizes, ``mrt`` (the paper's, the default) or ``exposure``
  (the time-integrated excess over the room or the testbed's occupied cells).
- :mod:`.strategies`: optimal (Algorithm 1), fixed corner (an outlet), random neighbour.
- :mod:`.closedloop`: random scenarios, each strategy's choice run in the sim
  :class:`~aerosafe_daq.sim.world.World` and scored by the true room MRT and exposure, beside
  the oracle
  (every candidate cell run); :func:`evaluate` -> :class:`Evaluation`.
- :mod:`.report`: results as JSON and Markdown, the box plot of the paper's figure.
- :mod:`.live`: the engine's live intervention (a ``purifier: {cell: policy}`` trial):
  :class:`LivePlacement`, the built-in model (:func:`default_model`).

Example::

    from aerosafe_daq.models import load_model
    from aerosafe_daq.placement import Placer, Situation
    from aerosafe_daq.protocol import load_testbed

    placer = Placer(load_model("runs/compartment"), load_testbed("testbeds/chamber-3x3.yaml"))
    decision = placer.decide(Situation(cough_cell=(1, 1), orientation="N",
                                       purifier_cell=(0, 0), ac_power=True, ac_fan="low"))
    decision.cell, decision.predicted_mrt_s, decision.reason
    placer.decide(situation, objective="exposure").predicted_exposure  # ug s/m3 per cell
"""

from . import builtin_model
from .algorithm import (
    CRITERIA,
    DEFAULT_TOLERANCE_S,
    Decision,
    FanCommand,
    FanPolicy,
    PlacementError,
    Placer,
    Situation,
    decide,
    grid_of,
)
from .closedloop import Evaluation, RunScore, Scenario, SimSettings, draw_scenarios, evaluate
from .live import CoughHeard, LivePlacement, default_model, live_placement
from .objective import DEFAULT_EXPOSURE_TOLERANCE, EXPOSURE_UNIT, OBJECTIVES, exposure
from .strategies import STRATEGIES, FixedCorner, Optimal, RandomNeighbour

__all__ = ["CRITERIA", "DEFAULT_EXPOSURE_TOLERANCE", "DEFAULT_TOLERANCE_S", "EXPOSURE_UNIT",
           "OBJECTIVES", "STRATEGIES", "CoughHeard", "Decision", "Evaluation", "FanCommand",
           "FanPolicy", "FixedCorner", "LivePlacement", "Optimal", "PlacementError", "Placer",
           "RandomNeighbour", "RunScore", "Scenario", "SimSettings", "Situation",
           "builtin_model", "decide", "default_model", "draw_scenarios", "evaluate",
           "exposure", "grid_of", "live_placement"]
