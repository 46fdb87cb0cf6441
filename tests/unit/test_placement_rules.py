"""Algorithm 1's rules on rooms small enough to work out by hand (no sim runs).

The stand-in twin here is a step: with the purifier at a cell, each room cell holds a fixed
excess until a time we choose and is clean from then on, on a 1 s time base. So a cell's
predicted MRT is that time exactly (the first sample below 1 ug/m3 that stays below for 30 s),
the room mean's MRT is the latest of the nine (the mean of nine cells stays above 1 ug/m3
while any one holds 1000 ug/m3), and its exposure is ``1000 * (T - 0.5)`` ug s/m3 (the
trapezoid rule on 1 s steps: T - 1 full seconds and half of the last one).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pandas as pd
import pytest

import aerosafe_daq.protocol.testbed as tb
from aerosafe_daq.models import ModelError
from aerosafe_daq.models.base import Estimator
from aerosafe_daq.models.data import CONDITION_COLUMNS, Normalization
from aerosafe_daq.placement import (
    Decision,
    FanPolicy,
    PlacementError,
    Placer,
    Situation,
    decide,
    grid_of,
)
from aerosafe_daq.protocol import load_profile, load_testbed
from tests.conftest import PROTOCOLS

BED = load_testbed(PROTOCOLS / "testbeds" / "chamber-3x3.yaml")
SCALE = 1000.0  # ug/m3 per unit of normalized excess
Cell = tuple[int, int]


class StepTwin(Estimator):
    """With the purifier at ``p``, room cell ``i`` (row-major) holds ``amplitude`` (x 1000
    ug/m3) until ``ends(p)[i]`` s and is clean after; keeps every conditions frame it gets."""

    name = "step-stub"

    def __init__(self, ends: Callable[[Cell], list[float]], bed: tb.Testbed = BED,
                 amplitude: float = 1.0, dt_s: float = 1.0):
        super().__init__()
        self.ends, self.amplitude = ends, amplitude
        self.grid_ = grid_of(bed)
        self.norm_ = Normalization("pm2_5", SCALE)
        self.t_s_ = np.arange(0.0, 900.0 + dt_s / 2, dt_s)
        self.frames: list[pd.DataFrame] = []

    def predict(self, conditions, t_s=None):
        self.frames.append(conditions)
        out = []
        for r in conditions.itertuples():
            ends = np.asarray(self.ends((r.purifier_row, r.purifier_col)), dtype=float)
            out.append(np.where(self.t_s_[None, :] < ends[:, None], self.amplitude, 0.0))
        return np.stack(out)


def room_clean_at(times: dict[Cell, float], default: float = 300.0):
    """Every room cell clean at ``times[purifier cell]`` (``default`` elsewhere)."""
    return lambda cell: [times.get(cell, default)] * 9


def situation(**kw) -> Situation:
    return Situation(**{"cough_cell": (1, 1), "orientation": "N", "purifier_cell": (0, 0), **kw})


def dose(t_clean: float) -> float:
    """Exposure of a 1000 ug/m3 step that ends at ``t_clean`` (module docstring)."""
    return SCALE * (t_clean - 0.5)


# ---- Algorithm 1: the choice -------------------------------------------------------------
def test_the_predicted_mrt_and_exposure_of_each_cell_are_the_step_ends():
    placer = Placer(StepTwin(room_clean_at({(0, 1): 200.0, (2, 2): 250.0})), BED)
    mrts = placer.predict_mrt(situation(), [(0, 1), (2, 2), (0, 2)])
    assert mrts.tolist() == [200.0, 250.0, 300.0]  # the ends we chose
    mrts, doses = placer.predict(situation(), [(2, 2)])
    assert mrts.tolist() == [250.0] and doses == pytest.approx([dose(250.0)])


def test_the_module_level_decide_passes_the_settings_on():
    # (2, 2) is the best at 200 s; (0, 1) 3 s worse and next to the purifier at (0, 0)
    model = StepTwin(room_clean_at({(2, 2): 200.0, (0, 1): 203.0}))
    assert decide(model, BED, situation()).cell == (0, 1)  # within the default 5 s: nearest
    strict = decide(model, BED, situation(), tolerance_s=0)
    assert strict.cell == (2, 2) and strict.candidates == ((2, 2),)


def test_equal_paths_go_to_the_first_cell_in_row_major_order():
    # cougher at (0, 0), purifier at (1, 1): its own cell is the slowest; the other seven
    # tie, and (0, 1), (1, 0), (1, 2), (2, 1) are all one 1 m step away
    model = StepTwin(room_clean_at({(1, 1): 400.0}, default=200.0))
    decision = Placer(model, BED).decide(situation(cough_cell=(0, 0), purifier_cell=(1, 1)))
    assert decision.cell == (0, 1) and decision.path_m == pytest.approx(1.0)
    assert decision.candidates == ((0, 1), (1, 0), (1, 2), (2, 1), (0, 2), (2, 0), (2, 2))
    unknown = Placer(model, BED).decide(situation(cough_cell=(0, 0), purifier_cell=None))
    assert unknown.cell == (0, 1) and unknown.path_m is None  # no path: row-major order


def test_the_room_criterion_takes_the_last_cell_to_clear_and_the_cells_criterion_the_mean():
    # purifier at (2, 2): cell i clears at 100 + 10 i s (mean 140 s, last 180 s);
    # anywhere else every cell clears at 160 s
    def ends(cell):
        return [100.0 + 10 * i for i in range(9)] if cell == (2, 2) else [160.0] * 9

    room = Placer(StepTwin(ends), BED, tolerance_s=0).decide(situation())
    cells = Placer(StepTwin(ends), BED, tolerance_s=0, criterion="cells").decide(situation())
    assert room.predicted_mrt_s[(2, 2)] == 180.0 and room.predicted_mrt_s[(0, 1)] == 160.0
    assert cells.predicted_mrt_s[(2, 2)] == 140.0 and cells.predicted_mrt_s[(0, 1)] == 160.0
    assert room.cell == (0, 0) and cells.cell == (2, 2)
    # seven cells tie at 160 s; the lowest is the first of them, the purifier's own cell
    assert room.reason == ("lowest predicted room-mean MRT 160 s at [0, 0]; 7 cell(s) within "
                           "0 s; nearest to the purifier at [0, 0]: 0 m")
    assert cells.reason == ("lowest predicted mean cell MRT 140 s at [2, 2]; 1 cell(s) within "
                            "0 s; nearest to the purifier at [0, 0]: 4 m")


def test_hold_s_is_how_long_the_curve_must_stay_clean():
    # every cell: clean from 100 s to 140 s, back up until 200 s, clean after
    def ends(cell):
        return [100.0] * 9

    class Relapse(StepTwin):
        def predict(self, conditions, t_s=None):
            out = super().predict(conditions, t_s)
            out[..., (self.t_s_ >= 140) & (self.t_s_ < 200)] = 1.0
            return out

    short = Placer(Relapse(ends), BED, hold_s=30).predict_mrt(situation(), [(0, 1)])
    long = Placer(Relapse(ends), BED, hold_s=60).predict_mrt(situation(), [(0, 1)])
    assert short.tolist() == [100.0]  # 40 s clean is more than 30 s
    assert long.tolist() == [200.0]  # but not 60 s: the return after the relapse counts


def test_step_s_is_the_time_base_the_mrt_is_read_on():
    # cells clear at 95 s: on 1 s steps that is 95 s, on 10 s steps the next sample, 100 s
    model = StepTwin(room_clean_at({}, default=95.0))
    assert Placer(model, BED).predict_mrt(situation(), [(0, 1)]).tolist() == [95.0]
    assert Placer(model, BED, step_s=10.0).predict_mrt(situation(), [(0, 1)]).tolist() == [100.0]


@pytest.mark.parametrize("step_s", [1.0, 7.0, 8.0, 0.1])
def test_a_curve_that_never_returns_counts_as_the_end_of_the_horizon(step_s):
    """The module docstring: the model's horizon is 900 s, whatever the step (the fine base
    was extended past it, 903 s for 7 s steps, or stopped short, 896 s for 8 s steps)."""
    model = StepTwin(room_clean_at({}, default=1e9))
    mrt = Placer(model, BED, step_s=step_s).predict_mrt(situation(), [(0, 1)])
    assert mrt.tolist() == [900.0]


# ---- Algorithm 1: the candidates ---------------------------------------------------------
def walled() -> tb.Testbed:
    """The chamber with a layout whose boxes stand on (0, 1) and (1, 0): (0, 0) is free but
    walled in."""
    box = [tb.Furniture(name="box-01", min_m=(1.3, 0.3, 0.0), max_m=(1.7, 0.7, 0.5)),
           tb.Furniture(name="box-10", min_m=(0.3, 1.3, 0.0), max_m=(0.7, 1.7, 0.5))]
    return BED.model_copy(update={"layouts": {**BED.layouts, "walled": box}})


def test_a_free_cell_the_purifier_cannot_reach_in_the_layout_is_no_candidate():
    bed = walled()
    assert bed.path_length_m((2, 2), (0, 0), "walled") is None  # the premise
    model = StepTwin(room_clean_at({(0, 0): 100.0}), bed=bed)  # (0, 0) would be the best
    decision = Placer(model, bed).decide(situation(purifier_cell=(2, 2), layout="walled"))
    # accessible in the layout: all but the two boxed cells; less the cougher's (1, 1)
    # and the walled-in (0, 0)
    assert sorted(decision.predicted_mrt_s) == [(0, 2), (1, 2), (2, 0), (2, 1), (2, 2)]
    assert decision.cell == (2, 2)  # all tie at 300 s: the purifier stays


def test_a_cough_on_a_cell_furniture_covers_in_the_trials_layout_is_refused():
    with pytest.raises(PlacementError, match=r"cough cell: cell \[1, 0\] is occupied by "
                                             r"furniture 'cardboard-box' in layout 'furnished'"):
        Placer(StepTwin(room_clean_at({})), BED).decide(
            situation(cough_cell=(1, 0), layout="furnished"))


def test_a_purifier_outside_the_grid_is_refused():
    with pytest.raises(PlacementError, match=r"purifier cell: cell \[3, 3\] is outside"):
        Placer(StepTwin(room_clean_at({})), BED).decide(situation(purifier_cell=(3, 3)))


def test_an_unknown_ac_fan_is_refused_with_the_testbeds_fans():
    with pytest.raises(PlacementError, match=r"AC fan 'turbo' is not one of low, high$"):
        Placer(StepTwin(room_clean_at({})), BED).decide(situation(ac_power=True, ac_fan="turbo"))
    no_ac = BED.model_copy(update={"ac": None})
    with pytest.raises(PlacementError, match=r"AC fan 'low' is not one of \(no AC\)$"):
        Placer(StepTwin(room_clean_at({}), bed=no_ac), no_ac).decide(
            situation(ac_power=True, ac_fan="low"))


# ---- the exposure objective --------------------------------------------------------------
def test_the_exposure_objective_over_occupied_cells_is_recorded_in_the_decision():
    # a person at (2, 1) (cell 7): with the purifier at (2, 2) that cell clears at 100 s and
    # the rest at 500 s; anywhere else it clears at 300 s and the rest at 100 s
    def ends(cell):
        return [500.0] * 7 + [100.0, 500.0] if cell == (2, 2) else [100.0] * 7 + [300.0, 100.0]

    bed = BED.model_copy(update={"occupied": [(2, 1)]})
    placer = Placer(StepTwin(ends, bed=bed), bed, objective="exposure", exposure_tolerance=0.2)
    decision = placer.decide(situation())
    assert decision.cell == (2, 2) and decision.occupied == ((2, 1),)
    assert decision.best_exposure == pytest.approx(dose(100.0))
    assert decision.predicted_exposure[(0, 1)] == pytest.approx(dose(300.0))
    assert decision.exposure_tolerance == 0.2
    assert decision.reason == ("lowest predicted occupied-cell exposure 99500 ug s/m3 at [2, 2]; "
                               "1 cell(s) within 20 %; nearest to the purifier at [0, 0]: 4 m")


# ---- the model input ---------------------------------------------------------------------
def test_the_conditions_frame_has_one_row_per_cell_as_the_models_were_trained_on():
    placer = Placer(StepTwin(room_clean_at({})), BED)
    on = placer.conditions(situation(cough_cell=(0, 2), orientation="E", ac_power=True,
                                     ac_fan="high", ac_location="east", purifier_fan=2,
                                     cough_times_s=(0.0, 60.0)), [(0, 1), (2, 2)])
    common = {"session": "placement", "setup": "base|ac-east|fan-high", "layout": "base",
              "cough_row": 0, "cough_col": 2, "orientation": "E", "ac_power": True,
              "ac_fan": "high", "ac_location": "east", "purifier_fan": 2,
              "cough_times_s": (0.0, 60.0)}
    expected = pd.DataFrame([{**common, "trial": 0, "purifier_row": 0, "purifier_col": 1},
                             {**common, "trial": 1, "purifier_row": 2, "purifier_col": 2}],
                            columns=list(CONDITION_COLUMNS))
    pd.testing.assert_frame_equal(on, expected)
    # the AC off is "off" whatever fan was named; no location: the testbed's (north);
    # no purifier level: its top one (3 on a Core 200S)
    off = placer.conditions(situation(ac_fan="low"), [(0, 1)]).iloc[0]
    assert (off["setup"], off["ac_power"], off["ac_fan"]) == ("base|ac-north|fan-off", False, "off")
    assert (off["ac_location"], off["purifier_fan"]) == ("north", 3)


def test_decide_sends_the_situation_to_the_model():
    model = StepTwin(room_clean_at({}))
    Placer(model, BED).decide(situation(ac_power=True, ac_fan="low"))
    frame = model.frames[-1]
    assert list(frame.columns) == list(CONDITION_COLUMNS) and len(frame) == 8
    assert set(frame["ac_fan"]) == {"low"} and set(frame["setup"]) == {"base|ac-north|fan-low"}


def test_grid_of_takes_the_purifier_of_the_device_profile(tmp_path):
    text = (PROTOCOLS / "devices" / "sim.yaml").read_text()
    custom = text.replace("fan: {driver: sim, model: core-200s}",
                          "fan: {driver: sim, model: core-200s, cadr: {1: 60 m3/h, 2: 120 m3/h}}")
    assert custom != text
    (tmp_path / "custom.yaml").write_text(custom)
    grid = grid_of(BED, load_profile(tmp_path / "custom.yaml", BED))
    assert grid.purifier_cadr_m3_h == pytest.approx({1: 60.0, 2: 120.0})
    assert grid.purifier_levels == 2


# ---- settings refused --------------------------------------------------------------------
def test_settings_out_of_range_are_refused_with_what_is_wrong():
    model = StepTwin(room_clean_at({}))
    with pytest.raises(PlacementError, match=r"^tolerance -1 s: it must be 0 or more$"):
        Placer(model, BED, tolerance_s=-1)
    with pytest.raises(PlacementError, match=r"^exposure tolerance -0.1: it must be 0 or more "
                                             r"\(a fraction of the lowest exposure\)$"):
        Placer(model, BED, exposure_tolerance=-0.1)
    with pytest.raises(PlacementError, match=r"^criterion 'worst' is not one of room, cells$"):
        Placer(model, BED, criterion="worst")
    other = StepTwin(room_clean_at({}), bed=BED.model_copy(update={"name": "other-room"}))
    with pytest.raises(ModelError, match=r"the testbed is from testbed chamber-3x3"):
        Placer(other, BED)


# ---- the JSON of a decision --------------------------------------------------------------
def test_a_decision_as_json_rounds_to_tenths_and_keeps_every_field():
    decision = Decision(
        cell=(2, 2), predicted_mrt_s={(0, 1): 150.04, (2, 2): 123.456},
        candidates=((2, 2), (0, 1)), best_mrt_s=123.456, path_m=2.12345, tolerance_s=5.0,
        criterion="cells", reason="why", latency_s=0.0123456, objective="exposure",
        predicted_exposure={(0, 1): 5000.06, (2, 2): float("nan")}, best_exposure=4321.06,
        exposure_tolerance=0.05, occupied=((2, 1),))
    # every figure rounded as documented: 0.1 s, 0.1 ug s/m3, 1 mm, 0.1 ms; NaN is null
    assert decision.to_dict() == {
        "cell": [2, 2], "objective": "exposure", "mrt_s": 123.5, "best_mrt_s": 123.5,
        "exposure": None, "best_exposure": 4321.1,
        "predicted_mrt_s": {"0,1": 150.0, "2,2": 123.5},
        "predicted_exposure": {"0,1": 5000.1, "2,2": None}, "exposure_unit": "ug s/m3",
        "occupied": [[2, 1]], "candidates": [[2, 2], [0, 1]], "path_m": 2.123,
        "tolerance_s": 5.0, "exposure_tolerance": 0.05, "criterion": "cells", "reason": "why",
        "latency_s": 0.0123}
    unknown = Decision(cell=(0, 1), predicted_mrt_s={(0, 1): 100.0}, candidates=((0, 1),),
                       best_mrt_s=100.0, path_m=None, tolerance_s=0.0, criterion="room",
                       reason="", latency_s=0.0).to_dict()
    assert (unknown["path_m"], unknown["occupied"], unknown["exposure"]) == (None, None, None)


# ---- the fan -----------------------------------------------------------------------------
def test_without_a_sensor_the_fan_stays_up_until_the_residence_times_are_exceeded():
    fan = FanPolicy(cough_fan=3, lowest_fan=1)
    fan.cough(0.0, 100.0)
    assert fan.update(100.0) is None  # exactly the predicted 100 s: not yet exceeded
    command = fan.update(100.5)
    assert (command.power, command.fan) == (True, 1)
