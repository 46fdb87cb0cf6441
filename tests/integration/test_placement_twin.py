"""Algorithm 1 against the baselines, closed-loop on the twin at the truth's resolution."""

from __future__ import annotations

import pytest

from aerosafe_daq.placement import (
    Placer,
    SimSettings,
    builtin_model,
    draw_scenarios,
    evaluate,
    grid_of,
)
from aerosafe_daq.protocol import load_testbed
from tests.conftest import PROTOCOLS


def _placement_on_the_twin(resolution_m: float) -> tuple[dict, dict]:
    """The built-in model placing by exposure on 8 single-cough scenarios (seed 0, as
    analysis/placement_figure.py draws them), each choice run in the twin at ``resolution_m``
    with the respiratory aerosol: the summary and each strategy's mean exposure."""
    bed = load_testbed(PROTOCOLS / "testbeds" / "chamber-3x3.yaml").model_copy(
        update={"aerosol": "respiratory"})
    placer = Placer(builtin_model.build(grid_of(bed)), bed, objective="exposure")
    result = evaluate(placer, draw_scenarios(bed, 8, seed=0),
                      SimSettings(resolution_m=resolution_m), jobs=2)
    summary = result.summary()
    return summary, {name: s["exposure"] for name, s in summary["strategies"].items()}


def test_placement_beats_both_baselines_on_a_coarse_twin():
    """The same claim in the fast suite, on the 0.25 m twin (seconds, not minutes): placing
    by the model's exposure must beat the fixed corner and the random neighbour by 2 % of mean
    exposure, be at or below both in half the scenarios, and stay within 10 % of the oracle
    (which tries every cell in the twin). A placer that ignores its model (or picks the worst
    cell) lands at a baseline's level or above and fails."""
    summary, exposure = _placement_on_the_twin(0.25)
    assert exposure["optimal"] < 0.98 * exposure["fixed-corner"]
    assert exposure["optimal"] < 0.98 * exposure["random-neighbour"]
    assert summary["optimal_at_or_below"]["both"] >= 0.5
    assert summary["optimal_vs_oracle"]["ratio_of_means"] <= 1.10


@pytest.mark.slow
def test_optimal_by_exposure_beats_both_baselines_on_the_twin_with_respiratory_nuclei():
    """The built-in model places by exposure on 8 single-cough scenarios (seed 0, as
    analysis/placement_figure.py draws them); each choice is run in the 0.1 m twin with the
    respiratory aerosol. Measured at 16fd45a: optimal 5 % below each baseline's mean exposure,
    at or below both in 7 of 8, 1.2 % above the oracle; the bounds below leave room for the
    twin's physics to move."""
    summary, exposure = _placement_on_the_twin(SimSettings().resolution_m)
    assert exposure["optimal"] < 0.98 * exposure["fixed-corner"]
    assert exposure["optimal"] < 0.98 * exposure["random-neighbour"]
    assert summary["optimal_at_or_below"]["both"] >= 0.5
    assert summary["optimal_vs_oracle"]["ratio_of_means"] <= 1.10
    assert all(s["exposure"] >= exposure["oracle"] for s in summary["strategies"].values())
