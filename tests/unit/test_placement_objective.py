"""The exposure objective of Algorithm 1: the integral, the occupied cells, the choice it makes,
the protocol and testbed fields that ask for it, and the closed loop's scores (no sim runs)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from aerosafe_daq.models.base import Estimator
from aerosafe_daq.models.data import Normalization
from aerosafe_daq.placement import (
    CoughHeard,
    Evaluation,
    LivePlacement,
    PlacementError,
    Placer,
    RunScore,
    SimSettings,
    Situation,
    closedloop,
    draw_scenarios,
    evaluate,
    exposure,
    grid_of,
)
from aerosafe_daq.placement.closedloop import occupied_sensors, score_run
from aerosafe_daq.protocol import load_protocol, load_testbed
from aerosafe_daq.protocol.plan import AcState, CoughSequence, PurifierState, SettleRule, Trial
from tests.conftest import PROTOCOLS, line_of, problems_of

BED = load_testbed(PROTOCOLS / "testbeds" / "chamber-3x3.yaml")
SCALE = 1000.0  # ug/m3 per unit of normalized excess
T_S = np.arange(0.0, 905.0, 10.0)


class CurveModel(Estimator):
    """A stand-in twin: ``curves(purifier_cell) -> (C, T)`` normalized excess per cell."""

    name = "curve-stub"

    def __init__(self, curves):
        super().__init__()
        self.curves = curves
        self.grid_ = grid_of(BED)
        self.norm_ = Normalization("pm2_5", SCALE)
        self.t_s_ = T_S

    def predict(self, conditions, t_s=None):
        return np.stack([self.curves((r.purifier_row, r.purifier_col))
                         for r in conditions.itertuples()])


def uniform(amplitude: dict, rate: dict, default=(1.0, 0.02)):
    """Every cell ``amplitude * exp(-rate t)``, both set by the purifier's cell."""
    def curves(cell):
        a, k = amplitude.get(cell, default[0]), rate.get(cell, default[1])
        return np.repeat((a * np.exp(-k * T_S))[None], 9, axis=0)

    return CurveModel(curves)


def situation(**kw) -> Situation:
    return Situation(**{"cough_cell": (1, 1), "orientation": "N", "purifier_cell": (0, 0), **kw})


# ---- the integral -------------------------------------------------------------------------
def test_exposure_of_an_exponential_decay_is_its_integral():
    t = np.arange(0.0, 901.0, 1.0)
    curve = 500.0 * np.exp(-0.01 * t)
    expected = 500.0 / 0.01 * (1 - np.exp(-9.0))
    assert exposure(t, curve[None, None])[0] == pytest.approx(expected, rel=1e-4)


def test_exposure_averages_the_masked_cells_from_the_first_cough_on():
    t = np.arange(-60.0, 101.0, 1.0)
    excess = np.stack([np.full(t.size, 2.0), np.full(t.size, 4.0), np.full(t.size, 9.0)])[None]
    assert exposure(t, excess)[0] == pytest.approx(5.0 * 100)  # the baseline window left out
    mask = np.array([True, True, False])
    assert exposure(t, excess, mask)[0] == pytest.approx(3.0 * 100)
    excess[0, 1, 100:] = np.nan  # silent from t = 40 s: the other cells' mean stands in
    assert exposure(t, excess, mask)[0] == pytest.approx(3.0 * 39 + 2.5 + 2.0 * 60, rel=1e-9)


def test_predicted_exposure_is_the_integral_of_the_predicted_room_mean():
    decision = Placer(uniform({(2, 2): 0.5}, {}), BED).decide(situation())
    analytic = SCALE * (1 - np.exp(-0.02 * 900)) / 0.02  # the trapezoid on 10 s: +0.3 %
    assert decision.predicted_exposure[(0, 1)] == pytest.approx(analytic, rel=0.01)
    assert decision.predicted_exposure[(2, 2)] == pytest.approx(analytic / 2, rel=0.01)


# ---- the choice ---------------------------------------------------------------------------
def test_the_exposure_objective_chooses_the_lowest_dose_where_mrt_chooses_the_fastest_end():
    # (2, 2): a third of the plume but the slow decay (MRT 285 s, exposure 15 units);
    # (0, 2): the whole plume, faster (MRT 230 s, exposure 33 units)
    model = uniform({(2, 2): 0.3}, {(0, 2): 0.03})
    placer = Placer(model, BED, tolerance_s=0, exposure_tolerance=0)
    by_mrt, by_dose = placer.decide(situation()), placer.decide(situation(), objective="exposure")
    assert (by_mrt.objective, by_mrt.cell) == ("mrt", (0, 2))
    assert (by_dose.objective, by_dose.cell) == ("exposure", (2, 2))
    assert by_dose.mrt_s > by_mrt.mrt_s and by_dose.exposure < by_mrt.exposure
    assert "lowest predicted room exposure" in by_dose.reason
    assert Placer(model, BED, objective="exposure", exposure_tolerance=0).decide(
        situation()).cell == (2, 2)


def test_exposure_tolerance_is_a_fraction_of_the_lowest_and_the_nearest_wins():
    model = uniform({(2, 2): 0.50, (0, 1): 0.52}, {})  # (0, 1): 4 % worse, next to (0, 0)
    loose = Placer(model, BED, objective="exposure", exposure_tolerance=0.05).decide(situation())
    strict = Placer(model, BED, objective="exposure", exposure_tolerance=0.03).decide(situation())
    assert loose.cell == (0, 1) and set(loose.candidates) == {(0, 1), (2, 2)}
    assert strict.cell == (2, 2) and strict.candidates == ((2, 2),)
    assert "within 5 %" in loose.reason


def local(cell_of_purifier):
    """The purifier's own cell is clean, every other cell decays alike: the room's exposure
    barely depends on where it stands, an occupied cell's a lot."""
    curves = np.repeat(np.exp(-0.02 * T_S)[None], 9, axis=0)
    curves[cell_of_purifier[0] * 3 + cell_of_purifier[1]] = 0.0
    return curves


def test_occupied_cells_are_what_the_exposure_is_taken_over():
    room = Placer(CurveModel(local), BED, objective="exposure", exposure_tolerance=0.0)
    assert room.occupied is None
    assert room.decide(situation()).cell == (0, 0)  # all tie: it stays where it is
    seated = BED.model_copy(update={"occupied": [(2, 2), (2, 1)]})
    placer = Placer(CurveModel(local), seated, objective="exposure", exposure_tolerance=0.0)
    decision = placer.decide(situation())
    assert placer.occupied == ((2, 2), (2, 1))
    assert decision.cell in {(2, 2), (2, 1)} and decision.occupied == ((2, 2), (2, 1))
    assert decision.predicted_exposure[(2, 2)] == pytest.approx(
        decision.predicted_exposure[(0, 0)] / 2)
    assert "occupied-cell exposure" in decision.reason
    # the MRT objective stays the paper's room figure, whatever is occupied
    assert placer.decide(situation(), objective="mrt").predicted_mrt_s == pytest.approx(
        room.decide(situation(), objective="mrt").predicted_mrt_s)


def test_a_decision_records_both_objectives_and_where_the_exposure_was_taken():
    seated = BED.model_copy(update={"occupied": [(0, 1)]})
    record = Placer(CurveModel(local), seated).decide(situation()).to_dict()
    assert record["objective"] == "mrt" and record["occupied"] == [[0, 1]]
    assert record["exposure_unit"] == "ug s/m3" and record["exposure_tolerance"] == 0.05
    assert record["predicted_exposure"].keys() == record["predicted_mrt_s"].keys()
    assert record["exposure"] == record["predicted_exposure"][
        f"{record['cell'][0]},{record['cell'][1]}"]


def test_unknown_objectives_and_occupied_cells_off_the_grid_are_placement_errors():
    model = uniform({}, {})
    with pytest.raises(PlacementError, match="objective 'dose' is not one of mrt, exposure"):
        Placer(model, BED, objective="dose")
    with pytest.raises(PlacementError, match="objective 'dose'"):
        Placer(model, BED).decide(situation(), objective="dose")
    with pytest.raises(PlacementError, match="exposure tolerance"):
        Placer(model, BED, exposure_tolerance=-0.1)
    off = BED.model_copy(update={"occupied": [(3, 0)]})
    with pytest.raises(PlacementError, match=r"occupied cell \[3, 0\] is outside the 3 x 3"):
        Placer(model, off).decide(situation())


# ---- the protocol and testbed fields ------------------------------------------------------
def test_the_testbed_marks_occupied_cells_and_one_off_the_grid_is_reported_where_it_is(lab):
    source = (PROTOCOLS / "testbeds" / "chamber-3x3.yaml").read_text()
    good = lab.write("testbeds/seated.yaml", source + "occupied: [[2, 1], [2, 2]]\n")
    assert load_testbed(good).occupied == [(2, 1), (2, 2)]
    bad = lab.write("testbeds/off.yaml", source + "occupied:\n  - [2, 1]\n  - [5, 0]\n"
                    "  - [2, 1]\n")
    problems = problems_of(load_testbed, bad)
    assert [str(p) for p in problems] == [
        f"{bad}:{line_of(bad, '[5, 0]')}:5: occupied cell [5, 0] is outside the 3 x 3 grid "
        "(rows 0-2, cols 0-2)",
        f"{bad}:{line_of(bad, '[5, 0]') + 1}:5: occupied cell [2, 1] is listed twice"]


POLICY = """
    name: exposure-policy
    testbed: testbeds/chamber-3x3.yaml
    devices: devices/sim.yaml
    trials:
      - trial: {cough_cell: [1, 1], orientation: N, purifier: {cell: policy, objective: exposure}}
      - trial: {cough_cell: [1, 1], orientation: N, purifier: {cell: policy}}
"""


def test_a_protocol_asks_the_live_policy_for_the_exposure(lab):
    plan = load_protocol(lab.write("policy.yaml", POLICY))
    first, second = plan.trials
    assert first.purifier.policy and first.purifier.objective == "exposure"
    assert second.purifier.objective is None
    assert first.purifier.label() == "policy (exposure) f3"


@pytest.mark.parametrize(("purifier", "message"), [
    ("{cell: [0, 0], objective: exposure}", "objective is for the live placement: give it "
                                            "with cell: policy"),
    ("{cell: policy, objective: dose}", "'dose' is not 'mrt' or 'exposure'"),
])
def test_a_bad_objective_is_reported_at_its_line(lab, purifier, message):
    path = lab.write("bad.yaml", f"""
    name: bad
    testbed: testbeds/chamber-3x3.yaml
    devices: devices/sim.yaml
    trials:
      - trial: {{cough_cell: [1, 1], orientation: N, purifier: {purifier}}}
    """)
    problems = problems_of(load_protocol, path)
    assert len(problems) == 1 and problems[0].line == line_of(path, "objective")
    assert message in problems[0].message


def test_the_live_policy_minimizes_the_trials_objective():
    def trial(objective):
        return Trial(index=0, entry=0, repeat=0, cough_cell=(1, 1), orientation="N",
                     ac=AcState(False),
                     purifier=PurifierState(True, None, True, 3, objective=objective),
                     cough=CoughSequence(1, 60.0, 0.95, 3.0), baseline_s=30.0,
                     record_s=300.0, settle=SettleRule("none"))

    live = LivePlacement(Placer(uniform({(2, 2): 0.3}, {(0, 2): 0.03}), BED, tolerance_s=0,
                                exposure_tolerance=0))
    for objective, cell in (("exposure", (2, 2)), (None, (0, 2)), ("mrt", (0, 2))):
        t = trial(objective)
        live.begin(t)
        decision = live.heard(t, CoughHeard(0.95, (1, 1), "N"), (0, 0))
        assert (decision.objective, decision.cell) == (objective or "mrt", cell)


# ---- the closed loop's scores -------------------------------------------------------------
def frame(levels: dict[str, float], k: float = 0.01, base: float = 3.0) -> pd.DataFrame:
    """One run's pm table: each sensor ``base`` before the cough, ``base + level e^-kt``."""
    t = np.arange(-60.0, 901.0, 1.0)
    rows = []
    for sensor, level in levels.items():
        pm = np.where(t < 0, base, base + level * np.exp(-k * np.clip(t, 0, None)))
        rows.append(pd.DataFrame({"trial": 0, "sensor": sensor, "t": t, "pm2_5": pm}))
    return pd.concat(rows, ignore_index=True)


def test_a_runs_exposure_is_the_sensors_mean_excess_integrated_from_the_cough():
    run = frame({"pm-00": 100.0, "pm-11": 300.0})
    score = score_run(run, 900.0)
    integral = (1 - np.exp(-9.0)) / 0.01
    assert score.exposure == pytest.approx(200.0 * integral, rel=1e-3)
    assert score_run(run, 900.0, ["pm-11"]).exposure == pytest.approx(300.0 * integral, rel=1e-3)
    assert score.mrt_s == pytest.approx(np.log(200.0) / 0.01, abs=2.0) and not score.censored


def test_the_truth_is_read_at_the_sensors_of_the_occupied_cells():
    assert occupied_sensors(BED) is None
    assert occupied_sensors(BED.model_copy(update={"occupied": [(2, 2), (0, 1)]})) == [
        "pm-22", "pm-01"]
    lone = BED.model_copy(update={"sensors": BED.sensors[:1], "occupied": [(2, 2)]})
    with pytest.raises(PlacementError, match=r"occupied cell\(s\) \[\[2, 2\]\] .* no sensor"):
        occupied_sensors(lone)


def fake_runs(monkeypatch) -> list[int]:
    """The sim replaced by a table: exposure low in the cell the cough faces, MRT low in the
    corners; counts the runs asked for."""
    asked: list[int] = []

    def run_all(testbed, settings, jobs, n_jobs, progress):
        asked.append(len(jobs))
        out = []
        for situation, path in jobs:
            cell = path[-1][1]
            faced = (situation.cough_cell[0] + 1, situation.cough_cell[1])  # all face N below
            out.append(RunScore(120.0 if cell in {(0, 0), (0, 2), (2, 0), (2, 2)} else 140.0,
                                False, 1000.0 if cell == faced else 3000.0))
        return out

    monkeypatch.setattr(closedloop, "_run_all", run_all)
    return asked


class FacedModel(CurveModel):
    """Predicts what :func:`fake_runs` does: a low plume with the purifier where the cough
    faces, a fast one in the corners."""

    def __init__(self):
        super().__init__(None)

    def predict(self, conditions, t_s=None):
        out = []
        for r in conditions.itertuples():
            faced = (r.cough_row + 1, r.cough_col) == (r.purifier_row, r.purifier_col)
            corner = r.purifier_row in (0, 2) and r.purifier_col in (0, 2)
            out.append(np.repeat(((0.3 if faced else 1.0)
                                  * np.exp(-(0.03 if corner else 0.02) * T_S))[None], 9, 0))
        return np.stack(out)


def test_the_closed_loop_scores_both_objectives_and_shares_runs_between_them(monkeypatch):
    asked = fake_runs(monkeypatch)
    scenarios = [s for s in draw_scenarios(BED, 30, seed=1)
                 if s.situation.cough_cell[0] < 2][:6]
    scenarios = [closedloop.Scenario(s.index, Situation(
        cough_cell=s.situation.cough_cell, orientation="N", purifier_cell=s.situation.purifier_cell,
        purifier_fan=3)) for s in scenarios]
    cache: dict = {}
    by_mrt = evaluate(Placer(FacedModel(), BED), scenarios, SimSettings(), cache=cache)
    by_dose = evaluate(Placer(FacedModel(), BED, objective="exposure"), scenarios,
                       SimSettings(), cache=cache)
    assert asked == [by_mrt.runs, 0] and by_dose.runs == 0  # every run reused
    dose = by_dose.summary()
    assert dose["objective"] == "exposure"
    assert all({"mrt_s", "exposure"} <= set(s) for s in dose["strategies"].values())
    assert dose["strategies"]["optimal"]["exposure"] == 1000.0
    assert dose["optimal_at_or_below"] == dose["metrics"]["exposure"]["optimal_at_or_below"]
    assert dose["metrics"]["exposure"]["optimal_vs_oracle"]["ratio_of_means"] == 1.0
    assert 1.0 < dose["metrics"]["mrt"]["optimal_vs_oracle"]["ratio_of_means"] <= 140 / 120
    mrt = by_mrt.summary()
    assert mrt["strategies"]["optimal"]["mrt_s"] == 120.0
    assert mrt["strategies"]["oracle"]["exposure"] == 1000.0  # the oracle is each score's best
    row = by_dose.rows[0]
    assert row["strategies"]["oracle"]["cells_by_metric"]["exposure"] == [
        row["cough_cell"][0] + 1, row["cough_cell"][1]]
    again = Evaluation.from_dict({"summary": dose, "scenarios": by_dose.rows}).summary()
    assert again["metrics"] == dose["metrics"] and again["objective"] == "exposure"


def test_shares_come_with_their_95_percent_interval_and_ties_are_counted():
    from aerosafe_daq.placement.closedloop import wilson

    assert wilson(0, 10)[0] == 0.0 and wilson(10, 10)[1] == 1.0
    low, high = wilson(9, 20)
    assert low < 0.45 < high and high - low == pytest.approx(0.40, abs=0.01)
