"""Algorithm 1, the fan policy, the strategies and the closed loop's bookkeeping (no sim runs)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from aerosafe_daq.models import ModelError
from aerosafe_daq.models.base import Estimator
from aerosafe_daq.placement import (
    Evaluation,
    FanPolicy,
    FixedCorner,
    Optimal,
    PlacementError,
    Placer,
    RandomNeighbour,
    SimSettings,
    Situation,
    builtin_model,
    draw_scenarios,
    grid_of,
)
from aerosafe_daq.placement.closedloop import COUGH_DURATION_S, path_of
from aerosafe_daq.protocol import load_testbed
from tests.conftest import PROTOCOLS

BED = load_testbed(PROTOCOLS / "testbeds" / "chamber-3x3.yaml")
SCALE = 1000.0  # ug/m3 per unit of normalized excess


class DecayModel(Estimator):
    """A stand-in digital twin: every cell decays as ``exp(-k t)`` from 1 (1000 ug/m3 over
    baseline), ``k`` set by the purifier's cell; counts its predict calls."""

    name = "decay-stub"

    def __init__(self, rates: dict[tuple[int, int], float], default: float = 0.02):
        super().__init__()
        self.rates, self.default = rates, default
        self.grid_ = grid_of(BED)
        from aerosafe_daq.models.data import Normalization

        self.norm_ = Normalization("pm2_5", SCALE)
        self.t_s_ = np.arange(0.0, 905.0, 10.0)
        self.calls: list[int] = []

    def predict(self, conditions, t_s=None):
        self.calls.append(len(conditions))
        k = np.array([self.rates.get((r.purifier_row, r.purifier_col), self.default)
                      for r in conditions.itertuples()])
        curve = np.exp(-k[:, None] * self.t_s_[None, :])
        return np.repeat(curve[:, None, :], self.grid_.n_cells, axis=1)


def mrt_of(k: float) -> float:
    """Time to fall below 1 ug/m3 from 1000 ug/m3 at rate k."""
    return float(np.log(SCALE / 1.0) / k)


def situation(**kw) -> Situation:
    base = {"cough_cell": (1, 1), "orientation": "N", "purifier_cell": (0, 0)}
    return Situation(**{**base, **kw})


# ---- Algorithm 1 --------------------------------------------------------------------------
def test_decide_predicts_every_accessible_cell_but_the_cougher_in_one_batch():
    model = DecayModel({})
    decision = Placer(model, BED).decide(situation())
    assert model.calls == [8]
    assert (1, 1) not in decision.predicted_mrt_s and len(decision.predicted_mrt_s) == 8
    assert decision.latency_s > 0 and decision.criterion == "room"


def test_predicted_mrt_is_the_time_to_baseline_of_the_room_mean():
    model = DecayModel({(2, 2): 0.04})
    decision = Placer(model, BED, tolerance_s=0).decide(situation())
    assert decision.cell == (2, 2)
    # the 10 s model curve is interpolated onto 1 s: the MRT lands within a second or two
    assert decision.mrt_s == pytest.approx(mrt_of(0.04), abs=2.0)
    assert decision.predicted_mrt_s[(0, 1)] == pytest.approx(mrt_of(0.02), abs=2.0)


def test_cells_within_tolerance_go_to_the_nearest_by_path_length():
    # (2, 2) is the best; (0, 1) is 3 s worse and one step from the purifier at (0, 0)
    k_best = 0.04
    k_near = np.log(SCALE) / (mrt_of(k_best) + 3.0)
    model = DecayModel({(2, 2): k_best, (0, 1): k_near})
    assert Placer(model, BED, tolerance_s=5.0).decide(situation()).cell == (0, 1)
    strict = Placer(model, BED, tolerance_s=1.0).decide(situation())
    assert strict.cell == (2, 2) and strict.candidates == ((2, 2),)
    assert strict.path_m == pytest.approx(BED.path_length_m((0, 0), (2, 2)))
    assert "nearest to the purifier at [0, 0]" in strict.reason


def test_furniture_cells_are_never_candidates():
    model = DecayModel({(1, 0): 0.5})  # the best cell, but a box stands on it when furnished
    decision = Placer(model, BED).decide(situation(layout="furnished", cough_cell=(0, 1)))
    assert (1, 0) not in decision.predicted_mrt_s and (1, 2) not in decision.predicted_mrt_s
    assert decision.cell != (1, 0)


def test_a_model_of_another_testbed_is_refused():
    model = DecayModel({})
    model.grid_ = replace(model.grid_, testbed="other-room", rows=4, cols=4)
    with pytest.raises(ModelError, match="trained for testbed other-room"):
        Placer(model, BED)


@pytest.mark.parametrize(("change", "message"), [
    ({"cough_cell": (3, 0)}, "outside the 3 x 3 grid"),
    ({"orientation": "X"}, "orientation"),
    ({"ac_power": True, "ac_fan": "turbo"}, "AC fan"),
    ({"cough_times_s": (5.0,)}, "cough times"),
])
def test_situations_the_testbed_cannot_have_are_placement_errors(change, message):
    with pytest.raises(PlacementError, match=message):
        Placer(DecayModel({}), BED).decide(situation(**change))


def test_the_cells_criterion_averages_each_cells_mrt():
    model = DecayModel({})
    room = Placer(model, BED, criterion="room").decide(situation())
    cells = Placer(model, BED, criterion="cells").decide(situation())
    assert cells.criterion == "cells"
    assert cells.predicted_mrt_s == pytest.approx(room.predicted_mrt_s)  # identical cells
    with pytest.raises(PlacementError, match="criterion"):
        Placer(model, BED, criterion="worst")


def test_the_builtin_model_places_on_the_chamber():
    placer = Placer(builtin_model.build(grid_of(BED)), BED)
    decision = placer.decide(situation(ac_power=True, ac_fan="low"))
    assert decision.cell in decision.predicted_mrt_s
    assert 60 < decision.mrt_s < 300
    assert decision.to_dict()["predicted_mrt_s"].keys() == {
        f"{r},{c}" for r, c in decision.predicted_mrt_s}


# ---- the fan policy -----------------------------------------------------------------------
def test_without_a_sensor_the_fan_goes_lowest_after_the_sum_of_residence_times():
    fan = FanPolicy(cough_fan=3, lowest_fan=1)
    fan._setting = (True, 3)
    assert fan.cough(0.0, 100.0) is None  # already at the cough level
    assert fan.cough(60.0, 80.0) is None
    assert fan.update(200.0) is None  # 140 s since the last cough < 180 s
    command = fan.update(241.0)
    assert (command.power, command.fan) == (True, 1) and "180 s" in command.reason
    assert fan.update(300.0) is None  # no repeat
    assert fan.cough(400.0, 50.0).fan == 3  # a new cough: up again


def test_with_a_sensor_the_fan_goes_off_once_the_plume_has_passed():
    fan = FanPolicy(cough_fan=3, threshold_ug_m3=3.0, hold_s=30.0)
    fan.cough(0.0, 500.0)
    assert all(fan.update(t, 0.5) is None for t in range(0, 60, 5))  # not arrived yet
    assert fan.update(60.0, 40.0) is None  # the plume at the purifier
    assert fan.update(100.0, 2.0) is None
    command = fan.update(130.0, 1.0)
    assert command is not None and command.power is False
    # a plume that never reaches the purifier: off once the residence times have passed
    quiet = FanPolicy(cough_fan=3, hold_s=30.0)
    quiet.cough(0.0, 100.0)
    assert quiet.update(90.0, 0.2) is None
    assert quiet.update(125.0, 0.2).power is False


# ---- strategies ---------------------------------------------------------------------------
def test_fixed_corner_is_the_first_outlet_unless_the_cougher_stands_there():
    fixed = FixedCorner(BED)
    assert fixed.choose(situation()) == [(0.0, (0, 0))]
    assert fixed.choose(situation(cough_cell=(0, 0))) == [(0.0, (2, 2))]


def test_random_neighbour_is_a_neighbour_drawn_the_same_for_the_same_scenario():
    rn = RandomNeighbour(BED, seed=4)
    draws = [rn.choose(situation(), index=i)[0][1] for i in range(30)]
    assert set(draws) == {(0, 1), (1, 0), (1, 2), (2, 1)}
    assert draws == [RandomNeighbour(BED, seed=4).choose(situation(), i)[0][1]
                     for i in range(30)]
    assert rn.neighbours(situation(cough_cell=(0, 0))) == [(0, 1), (1, 0)]


def test_optimal_decides_again_at_each_cough_and_moves_only_on_a_change():
    optimal = Optimal(Placer(DecayModel({(2, 2): 0.04}), BED))
    moves = optimal.choose(situation(cough_times_s=(0.0, 60.0, 120.0)))
    assert moves == [(0.0, (2, 2))] and len(optimal.decisions) == 3
    assert [d.path_m for d in optimal.decisions] == [pytest.approx(4.0), 0.0, 0.0]


# ---- the closed loop's bookkeeping --------------------------------------------------------
def test_scenarios_are_drawn_reproducibly_with_the_purifier_off_the_cough_cell():
    a = draw_scenarios(BED, 25, coughs=3, seed=2)
    assert a == draw_scenarios(BED, 25, coughs=3, seed=2)
    assert a != draw_scenarios(BED, 25, coughs=3, seed=3)
    for s in (x.situation for x in a):
        assert s.purifier_cell != s.cough_cell and s.cough_times_s == (0.0, 60.0, 120.0)
        assert (not s.ac_power) or (s.ac_fan in BED.ac.fans and s.ac_location in BED.ac.locations)
    assert {x.situation.ac_power for x in a} == {True, False}


def test_a_choice_stands_from_the_setup_or_drives_there_after_the_cough():
    s = situation(purifier_cell=(0, 0))
    moves = [(0.0, (2, 2)), (60.0, (2, 1))]
    assert path_of(BED, s, moves, SimSettings()) == ((None, (2, 2)),
                                                     (60.0 + COUGH_DURATION_S, (2, 1)))
    travel = path_of(BED, s, moves, SimSettings(travel=True, rover_speed_m_per_s=0.5))
    assert travel[0] == (None, (0, 0))
    assert travel[1] == (pytest.approx(COUGH_DURATION_S + 8.0), (2, 2))  # 4 m at 0.5 m/s
    assert travel[2] == (pytest.approx(60.0 + COUGH_DURATION_S + 2.0), (2, 1))


def test_settings_are_checked():
    with pytest.raises(PlacementError, match="truth"):
        SimSettings(truth="guess")
    with pytest.raises(PlacementError, match="resolution"):
        SimSettings(resolution_m=2.0)


def _row(ac: str, opt: float, fixed: float, rnd: float, oracle: float,
         exposure: tuple[float, float, float, float] = (1.0, 2.0, 3.0, 1.0)) -> dict:
    def entry(v, dose):
        return {"cells": [[0, 0]], "mrt_s": v, "censored": False, "exposure": dose}

    names = ("optimal", "fixed-corner", "random-neighbour", "oracle")
    values = (opt, fixed, rnd, oracle)
    return {"ac": ac, "cough_times_s": [0.0], "latency_s": [0.01],
            "true_mrt_s": {"0,0": oracle, "0,1": max(values)},
            "true_exposure": {"0,0": exposure[3], "0,1": max(exposure)},
            "strategies": {n: entry(v, d) for n, v, d in zip(names, values, exposure,
                                                             strict=True)}}


def test_the_summary_counts_scenarios_where_optimal_is_at_or_below_the_others():
    rows = [_row("off", 100, 120, 110, 100), _row("off", 105, 100, 110, 95),
            _row("low@north", 130, 130, 131, 128), _row("low@north", 140, 150, 139, 135)]
    summary = Evaluation([], rows, SimSettings(), model="stub").summary()
    assert summary["scenarios"] == 4 and summary["coughs"] == 1
    assert summary["optimal_at_or_below"] == {"fixed-corner": 0.75, "random-neighbour": 0.75,
                                              "both": 0.5}
    assert summary["strategies"]["optimal"]["mrt_s"] == pytest.approx(118.75)
    assert summary["optimal_vs_oracle"]["ratio_of_means"] == pytest.approx(475 / 458)
    assert summary["by_ac"]["off"]["optimal_at_or_below_both"] == 0.5
    again = Evaluation.from_dict({"summary": summary, "scenarios": rows}).summary()
    assert again["strategies"] == summary["strategies"]


# ---- the live placement -------------------------------------------------------------------
def test_live_placement_decides_with_every_cough_heard_and_runs_the_fan_policy():
    from aerosafe_daq.placement import CoughHeard, LivePlacement
    from aerosafe_daq.protocol.plan import (
        AcState,
        CoughSequence,
        PurifierState,
        SettleRule,
        Trial,
    )

    trial = Trial(index=0, entry=0, repeat=0, cough_cell=(1, 1), orientation="N",
                  ac=AcState(False), purifier=PurifierState(True, None, True, 3),
                  cough=CoughSequence(2, 60.0, 0.95, 3.0), baseline_s=30.0, record_s=300.0,
                  settle=SettleRule("none"))
    live = LivePlacement(Placer(DecayModel({(2, 2): 0.04}), BED), lowest_fan=1)
    live.begin(trial)
    first = live.heard(trial, CoughHeard(0.95, (1, 1), "N"), (0, 0))
    assert first.cell == (2, 2) and live.fan_after_cough() is None  # on at 3 since the setup
    second = live.heard(trial, CoughHeard(60.95, (1, 1), "N"), (2, 2))
    assert second.path_m == 0.0 and len(live.decisions) == 2
    live.fan_after_cough()
    residence = second.mrt_s - 60.0 + first.mrt_s
    assert live.fan(60.95 + residence - 5) is None
    assert live.fan(60.95 + residence + 5).fan == 1
