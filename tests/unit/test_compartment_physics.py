"""The compartment model against physics written out here: the jet's circulation cell by cell,
the room's total mass (exchange and the jet only move air, so the sum over the nine equal cells
decays as the two aerosol stages do), the reference integrator, and the fit's contract.

The mass balance used throughout: with the purifier off, ``sum_i C_i(t)`` after a cough of
mass ``M`` at ``t_k`` is ``M ((1 - v) e^{-lambda u} + v e^{-(lambda + eps) u})``, ``u = t - t_k``
(``lambda`` the AC state's loss, ``v`` the volatile share, ``eps`` its evaporation), whatever
the exchange, the jet or the cough's cell.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from aerosafe_daq.models import Normalization, Trials, mrt
from aerosafe_daq.models.compartment import CompartmentModel, jet_matrix
from tests.model_fixtures import GRID, RATES
from tests.unit.test_compartment import T_S, conditions


def total_mass(rates: dict, state: str, t: np.ndarray, tk: float = 0.0, half_s: float = 0.0
               ) -> np.ndarray:
    """The mass balance of the module docstring: point values (``half_s`` 0), else the mean
    over ``[t - h, t + h)`` of the part after the cough (integrated by hand)."""
    t = np.asarray(t, dtype=float)
    m, v = rates["source_mass"], rates["volatile_share"]
    loss = rates["loss_per_s"][state]
    out = np.zeros_like(t)
    for share, rate in ((1 - v, loss), (v, loss + rates["evaporation_per_s"])):
        if half_s <= 0:
            out += share * np.where(t >= tk, np.exp(-rate * np.clip(t - tk, 0, None)), 0.0)
        else:
            lo, hi = np.maximum(t - half_s, tk) - tk, np.maximum(t + half_s, tk) - tk
            out += share * (np.exp(-rate * lo) - np.exp(-rate * hi)) / rate / (2 * half_s)
    return m * out


def flows_to_matrix(flows: dict[tuple[int, int], float]) -> np.ndarray:
    """``dC/dt = J C`` of flows ``{(from, to): cell volumes per s}``: ``J[to, from]`` gains
    what ``from`` sends, ``J[i, i]`` loses all that ``i`` sends."""
    j = np.zeros((9, 9))
    for (a, b), q in flows.items():
        j[b, a] += q
        j[a, a] -= q
    return j


def test_the_jet_blows_down_its_line_and_returns_half_along_each_side_lane():
    # cells: row * 3 + col, row 2 the north wall. North unit (1.5, 2.85): cell 7, blowing S
    # down the middle column 7 -> 4 -> 1, split at the south wall into columns 0 and 2, back
    # north along them and into the unit's cell: the module docstring's loop, by hand.
    north = flows_to_matrix({(7, 4): 1, (4, 1): 1, (1, 0): .5, (1, 2): .5, (0, 3): .5,
                             (3, 6): .5, (6, 7): .5, (2, 5): .5, (5, 8): .5, (8, 7): .5})
    np.testing.assert_allclose(jet_matrix(GRID, "north"), north, atol=1e-15)
    # east unit (2.85, 1.5): cell 5, blowing W along the middle row 5 -> 4 -> 3, back along
    # rows 0 and 2
    east = flows_to_matrix({(5, 4): 1, (4, 3): 1, (3, 0): .5, (3, 6): .5, (0, 1): .5,
                            (1, 2): .5, (2, 5): .5, (6, 7): .5, (7, 8): .5, (8, 5): .5})
    np.testing.assert_allclose(jet_matrix(GRID, "east"), east, atol=1e-15)


CORNER = replace(GRID, ac_locations=("corner-w", "corner-s"),
                 ac_positions_m={"corner-w": (2.85, 2.85), "corner-s": (2.85, 2.85)},
                 ac_directions={"corner-w": "W", "corner-s": "S"},
                 default_ac_location="corner-w")


@pytest.mark.parametrize(("location", "flows"), [
    # along the north wall 8 -> 7 -> 6, back along row 1 (the only lane: row 3 is outside)
    ("corner-w", {(8, 7): 1, (7, 6): 1, (6, 3): 1, (3, 4): 1, (4, 5): 1, (5, 8): 1}),
    # along the east wall 8 -> 5 -> 2, back along column 1 (column 3 is outside)
    ("corner-s", {(8, 5): 1, (5, 2): 1, (2, 1): 1, (1, 4): 1, (4, 7): 1, (7, 8): 1}),
])
def test_a_corner_unit_returns_its_jet_along_the_one_lane_inside_the_room(location, flows):
    np.testing.assert_allclose(jet_matrix(CORNER, location), flows_to_matrix(flows),
                               atol=1e-15)


def test_a_unit_blowing_into_its_own_wall_makes_no_circulation():
    # the north unit turned to blow north: its jet has no line of cells to run down
    grid = replace(GRID, ac_directions={"north": "N", "east": "W"})
    np.testing.assert_array_equal(jet_matrix(grid, "north"), np.zeros((9, 9)))


@pytest.mark.parametrize("bin_average", [True, False])
def test_the_room_total_follows_the_mass_balance_on_a_log_that_starts_after_the_cough(
        bin_average):
    """An even time base whose first sample is 30 s after the cough (and a second cough
    between samples): each bin is the closed form's, none shifted."""
    model = CompartmentModel.from_rates(GRID, RATES, t_s=T_S, bin_average=bin_average)
    frame = conditions([{"cough_row": 0, "cough_col": 2},
                        {"cough_row": 1, "cough_col": 0, "orientation": "E", "ac_power": True,
                         "ac_fan": "high", "cough_times_s": (0.0, 93.7)}])
    t = np.arange(30.0, 601.0, 10.0)
    total = model.predict(frame, t).sum(axis=1)
    h = 5.0 if bin_average else 0.0
    np.testing.assert_allclose(total[0], total_mass(RATES, "off", t, 0.0, h), rtol=1e-9)
    both = total_mass(RATES, "high", t, 0.0, h) + total_mass(RATES, "high", t, 93.7, h)
    np.testing.assert_allclose(total[1], both, rtol=1e-9)


def test_point_values_of_a_defective_rate_matrix_follow_the_mass_balance_and_solve_ivp():
    # no mixing, the AC's pure advection loop: no eigenbasis, the expm fallback's point values
    loop = {**RATES, "exchange_per_s": {"off": 0.0, "low": 0.0, "high": 0.0}}
    model = CompartmentModel.from_rates(GRID, loop, t_s=T_S, bin_average=False)
    frame = conditions([{"cough_row": 0, "cough_col": 1, "ac_power": True, "ac_fan": "low"},
                        {"cough_row": 2, "cough_col": 2, "ac_power": True, "ac_fan": "high",
                         "ac_location": "east", "cough_times_s": (0.0, 63.7)}])
    exact = model.predict(frame)
    np.testing.assert_allclose(exact[0].sum(axis=0), total_mass(loop, "low", T_S), rtol=1e-9)
    np.testing.assert_allclose(exact[1].sum(axis=0), total_mass(loop, "high", T_S)
                               + total_mass(loop, "high", T_S, 63.7), rtol=1e-9)
    np.testing.assert_allclose(exact, model.predict_ivp(frame), rtol=1e-6,
                               atol=1e-9 * exact.max())


def test_a_cough_half_a_second_before_a_bin_ends_counts_in_that_bin_in_both_solvers():
    # cough at 64.5 s: the bin [55, 65) of t = 60 holds the mean of its first 0.5 s
    model = CompartmentModel.from_rates(GRID, RATES, t_s=T_S)
    frame = conditions([{"cough_row": 1, "cough_col": 1, "cough_times_s": (64.5,)}])
    expected = total_mass(RATES, "off", T_S, 64.5, 5.0)
    assert expected[6] > 0 and expected[:6].max() == 0  # t = 60 is the bin with the cough
    np.testing.assert_allclose(model.predict(frame)[0].sum(axis=0), expected, rtol=1e-9)
    np.testing.assert_allclose(model.predict_ivp(frame)[0].sum(axis=0), expected, rtol=1e-6,
                               atol=1e-9 * expected.max())


def test_a_model_made_for_one_sample_time_predicts_the_point_value_there():
    # one sample: no step, so no bin to average over
    model = CompartmentModel.from_rates(GRID, RATES, t_s=np.array([60.0]))
    frame = conditions([{"cough_row": 2, "cough_col": 0}])
    got = model.predict(frame)
    assert got.shape == (1, 9, 1)
    np.testing.assert_allclose(got.sum(axis=1)[0], total_mass(RATES, "off", [60.0]), rtol=1e-9)


def test_each_ac_state_keeps_its_own_rates_even_where_two_fan_levels_blow_alike():
    # 'mid' blows what 'low' does, but has rates of its own: its loss sets the total
    grid = replace(GRID, ac_fans_m3_h={"low": 250.0, "mid": 250.0, "high": 400.0})
    rates = {**RATES, "exchange_per_s": {"off": 0.004, "low": 0.01, "mid": 0.03, "high": 0.02},
             "loss_per_s": {"off": 0.004, "low": 0.006, "mid": 0.012, "high": 0.008}}
    model = CompartmentModel.from_rates(grid, rates, t_s=T_S)
    for fan in ("low", "mid"):
        frame = conditions([{"cough_row": 1, "cough_col": 1, "ac_power": True, "ac_fan": fan}])
        np.testing.assert_allclose(model.predict(frame)[0].sum(axis=0),
                                   total_mass(rates, fan, T_S, 0.0, 5.0), rtol=1e-9)


def off_trials() -> Trials:
    """Noise-free AC-off, purifier-off trials of RATES (the model's own curves: these tests
    are about the fit's bookkeeping, not its accuracy)."""
    frame = conditions([{"cough_row": 0, "cough_col": 0, "orientation": "E"},
                        {"cough_row": 1, "cough_col": 2, "orientation": "S"},
                        {"cough_row": 2, "cough_col": 1, "orientation": "N"}])
    y = CompartmentModel.from_rates(GRID, RATES, t_s=T_S).predict(frame)
    delta = np.full((len(frame), 9), 3e-3)
    return Trials(T_S, y, delta, mrt(T_S, y, delta), frame, GRID, Normalization("pm2_5", 1e3))


SMALL = {"maxiter": 3, "popsize": 2, "polish": False}  # a few cheap DE generations


@pytest.fixture(scope="module")
def fitted_off() -> tuple[CompartmentModel, list[tuple]]:
    calls: list[tuple] = []
    model = CompartmentModel(seed=3, **SMALL).fit(
        off_trials(), progress=lambda done, total, text: calls.append((done, total, text)))
    return model, calls


def test_a_fit_reports_each_generation_in_turn_and_the_objective_it_ended_at(fitted_off):
    model, calls = fitted_off
    *generations, last = calls
    assert [c[0] for c in generations] == list(range(1, len(generations) + 1))
    assert generations and all(c[1] == 3 for c in generations)
    assert last[:2] == (3, 3) and last[2].startswith("done")
    # the objective recorded is the objective at the fitted rates
    _, objective = model.objective(off_trials())
    assert model.fit_["objective"] == pytest.approx(objective(model.x_), rel=1e-9)


def test_the_same_seed_gives_the_same_fit(fitted_off):
    model, _ = fitted_off
    assert model.get_params()["seed"] == 3
    again = CompartmentModel(seed=3, **SMALL).fit(off_trials())
    np.testing.assert_array_equal(again.x_, model.x_)


def test_a_model_fitted_on_ac_off_trials_alone_runs_ac_on_rooms_at_the_off_rates(fitted_off):
    model, _ = fitted_off
    assert model.rates_["fitted_states"] == ["off"]
    assert model.rates_["loss_per_s"]["high"] == model.rates_["loss_per_s"]["off"]
    frame = conditions([{"cough_row": 1, "cough_col": 1, "ac_power": True, "ac_fan": "high"}])
    np.testing.assert_allclose(model.predict(frame)[0].sum(axis=0),
                               total_mass(model.rates_, "off", T_S, 0.0, 5.0), rtol=1e-9)


def test_the_objective_of_one_vector_is_a_float_and_of_many_an_array():
    truth = CompartmentModel.from_rates(GRID, RATES, t_s=T_S)
    problem, objective = truth.objective(off_trials())  # AC off: the off rates, no jet gain
    x = np.array([truth.x_[truth.layout_.names.index(n)] for n in problem.layout.names])
    one = objective(x)
    assert isinstance(one, float) and one == pytest.approx(0.0, abs=1e-12)  # noise-free
    many = objective(np.stack([x, x + 0.1], axis=1))
    assert many.shape == (2,) and many[0] == pytest.approx(one, abs=1e-12)
    assert many[1] == pytest.approx(objective(x + 0.1), rel=1e-12) and many[1] > 0


def test_a_fit_on_an_uneven_log_uses_the_bins_its_predictions_use():
    """On an uneven base (0, 4, 10, 30, ...) a sensor bin is the first step, 4 s: the fit
    must match bin means of that width, the bins its predictions give once fitted (it matched
    point values, half-width 0, until the model had a base of its own: a second fit of the
    same model used a different objective)."""
    t = np.array([0.0, 4.0, 10.0, 30.0, 60.0, 120.0, 240.0, 480.0, 900.0])
    frame = conditions([{"cough_row": 0, "cough_col": 0, "orientation": "E"}])
    y = CompartmentModel.from_rates(GRID, RATES, t_s=t).predict(frame, t)
    delta = np.full((1, 9), 3e-3)
    trials = Trials(t, y, delta, mrt(t, y, delta), frame, GRID, Normalization("pm2_5", 1e3))
    model = CompartmentModel(seed=3, **SMALL)
    before = model.objective(trials)[1].half_s
    model.fit(trials)
    assert before == model.objective(trials)[1].half_s == 2.0
