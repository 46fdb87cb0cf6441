"""The compartment model: exact solution, physics checks, the DE fit, save and load."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from scipy.linalg import expm
from scipy.optimize import minimize
from threadpoolctl import threadpool_limits

from aerosafe_daq.models import (
    REGISTRY,
    ModelError,
    Normalization,
    Trials,
    load_model,
    make,
    mrt,
    save_model,
)
from aerosafe_daq.models.compartment import (
    CompartmentModel,
    jet_matrix,
    laplacian,
    rates_to_dict,
)
from tests.model_fixtures import GRID, RATES

T_S = np.arange(0.0, 601.0, 10.0)


def conditions(rows: list[dict]) -> pd.DataFrame:
    base = {"session": "syn", "setup": "", "layout": "base", "orientation": "N",
            "ac_power": False, "ac_fan": "off", "ac_location": "north", "purifier_row": -1,
            "purifier_col": -1, "purifier_fan": 0, "cough_times_s": (0.0,)}
    return pd.DataFrame([{**base, "trial": i, **r} for i, r in enumerate(rows)])


def mixed() -> pd.DataFrame:
    """AC off, low (north) and high (east), a purifier, two coughs off the time grid."""
    return conditions([
        {"cough_row": 1, "cough_col": 1},
        {"cough_row": 0, "cough_col": 2, "orientation": "W", "ac_power": True, "ac_fan": "low"},
        {"cough_row": 2, "cough_col": 0, "orientation": "E", "ac_power": True, "ac_fan": "high",
         "ac_location": "east", "purifier_row": 0, "purifier_col": 0, "purifier_fan": 2},
        {"cough_row": 0, "cough_col": 0, "orientation": "S", "cough_times_s": (0.0, 63.7)},
    ])


def synthetic(model: CompartmentModel, frame: pd.DataFrame, noise: float, seed: int = 0
              ) -> Trials:
    return noisy(model.predict(frame, T_S), frame, noise, seed)


def noisy(curves: np.ndarray, frame: pd.DataFrame, noise: float, seed: int = 0) -> Trials:
    rng = np.random.default_rng(seed)
    y = curves + rng.normal(0.0, noise, curves.shape)
    delta = np.full((len(frame), 9), 3 * max(noise, 1e-3))
    return Trials(T_S, y, delta, mrt(T_S, y, delta), frame, GRID, Normalization("pm2_5", 1000.0))


def paper_curves(rates: dict, frame: pd.DataFrame, half_s: float = 5.0) -> np.ndarray:
    """(N, C, T) bin means over ``[t - h, t + h)`` of the module docstring's equation, written
    out again here as ``dC/dt = A C`` and solved by ``expm`` (none of the model's solver):
    the data a fit must recover the rates from."""
    with threadpool_limits(1):  # 9x9 products: BLAS threads slow them 100x on busy cores
        return _paper_curves(rates, frame, half_s)


def _paper_curves(rates: dict, frame: pd.DataFrame, half_s: float) -> np.ndarray:
    out = np.zeros((len(frame), 9, T_S.size))
    vc = GRID.cell_volume_m3
    for n, r in enumerate(frame.itertuples(index=False)):
        state = r.ac_fan if r.ac_power and r.ac_fan != "off" else "off"
        a0 = rates["exchange_per_s"][state] * laplacian(GRID)
        if state != "off":
            flow_per_s = GRID.ac_fans_m3_h[state] / 3600 / vc
            a0 = a0 + rates["jet_gain"] * flow_per_s * jet_matrix(GRID, r.ac_location)
        if r.purifier_fan > 0:
            cell = GRID.cell(r.purifier_row, r.purifier_col)
            a0[cell, cell] -= GRID.purifier_cadr_m3_h[r.purifier_fan] / 3600 / vc
        cough = GRID.cell(r.cough_row, r.cough_col)
        faced = GRID.faced_cell(r.cough_row, r.cough_col, r.orientation)
        b = np.zeros(9)
        b[cough] += rates["source_mass"] * rates["source_share"]
        b[cough if faced is None else faced] += rates["source_mass"] * (1 - rates["source_share"])
        v, loss = rates["volatile_share"], rates["loss_per_s"][state]
        for share, rate in ((1 - v, loss), (v, loss + rates["evaporation_per_s"])):
            a = a0 - rate * np.eye(9)
            for tk in r.cough_times_s:
                for j, t in enumerate(T_S):
                    lo, hi = max(t - half_s, tk), t + half_s
                    if hi > tk:  # int_lo^hi expm(a (s - tk)) b ds, a invertible (rate > 0)
                        grown = expm(a * (hi - tk)) - expm(a * (lo - tk))
                        out[n, :, j] += share * np.linalg.solve(a, grown @ b) / (2 * half_s)
    return out


def random_conditions(n: int, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(n):
        fan = str(rng.choice(["off", "low", "high"]))
        rows.append({"cough_row": int(rng.integers(3)), "cough_col": int(rng.integers(3)),
                     "orientation": str(rng.choice(list("NESW"))), "ac_power": fan != "off",
                     "ac_fan": fan, "ac_location": str(rng.choice(["north", "east"]))})
    return conditions(rows)


def test_the_model_is_registered_as_compartment():
    assert REGISTRY["compartment"] is CompartmentModel
    assert isinstance(make("compartment", maxiter=3), CompartmentModel)
    with pytest.raises(ModelError, match="unknown model 'nope'"):
        make("nope")


@pytest.mark.parametrize("bin_average", [True, False])
def test_exact_solution_matches_solve_ivp(bin_average):
    model = CompartmentModel.from_rates(GRID, RATES, t_s=T_S, bin_average=bin_average)
    frame = mixed()
    exact, ivp = model.predict(frame), model.predict_ivp(frame)
    assert exact.shape == (4, 9, T_S.size)
    np.testing.assert_allclose(exact, ivp, rtol=1e-6, atol=1e-9 * exact.max())


@pytest.mark.parametrize("bin_average", [True, False])
def test_the_exact_solution_holds_on_an_uneven_time_base(bin_average):
    """Sample times as a torn or resampled log has them: the closed form at each, not at a
    step it assumed (solve_ivp integrates step by step, the independent reference)."""
    model = CompartmentModel.from_rates(GRID, RATES, t_s=T_S, bin_average=bin_average)
    uneven = np.array([0.0, 3.0, 7.5, 30.0, 31.0, 95.0, 250.0, 251.5, 600.0])
    exact, ivp = model.predict(mixed(), uneven), model.predict_ivp(mixed(), uneven)
    assert exact.shape == (4, 9, uneven.size)
    np.testing.assert_allclose(exact, ivp, rtol=1e-6, atol=1e-9 * exact.max())


def test_a_defective_rate_matrix_falls_back_to_expm_and_stays_exact():
    # pure advection round the AC's loop (no mixing): repeated eigenvalues, no eigenbasis
    loop = {**RATES, "exchange_per_s": {"off": 0.0, "low": 0.0, "high": 0.0}}
    model = CompartmentModel.from_rates(GRID, loop, t_s=T_S)
    exact, ivp = model.predict(mixed()), model.predict_ivp(mixed())
    np.testing.assert_allclose(exact, ivp, rtol=1e-6, atol=1e-9 * exact.max())


def test_jet_circulation_conserves_air_in_every_cell():
    for location in ("north", "east"):
        j = jet_matrix(GRID, location)
        np.testing.assert_allclose(j.sum(axis=0), 0.0, atol=1e-12)  # mass leaves what it enters
        np.testing.assert_allclose(j.sum(axis=1), 0.0, atol=1e-12)  # air in = air out per cell
    north = jet_matrix(GRID, "north")
    assert north[1, 4] == 1.0 and north[4, 7] == 1.0  # down the middle column, north to south
    np.testing.assert_allclose(laplacian(GRID).sum(axis=0), 0.0)


def test_a_sealed_room_without_loss_keeps_its_mass():
    sealed = {**RATES, "loss_per_s": {"off": 0.0, "low": 0.0, "high": 0.0},
              "volatile_share": 0.0}
    model = CompartmentModel.from_rates(GRID, sealed, t_s=T_S, bin_average=False)
    frame = mixed().assign(purifier_fan=0, purifier_row=-1, purifier_col=-1)
    total = model.predict(frame).sum(axis=1)  # cell volumes are equal
    coughs = frame["cough_times_s"].map(len).to_numpy()[:, None]
    expected = RATES["source_mass"] * coughs * np.ones_like(total)
    expected[3, T_S < 63.7] = RATES["source_mass"]
    np.testing.assert_allclose(total, expected, rtol=1e-9)
    # well mixed in the end: every cell holds the same share
    final = model.predict(frame, np.array([0.0, 20000.0]))[:, :, -1]
    np.testing.assert_allclose(final, np.broadcast_to(final.mean(axis=1, keepdims=True),
                                                      final.shape), rtol=1e-6)


@pytest.mark.parametrize(("row", "col"), [(2, 2), (0, 2), (2, 0), (1, 2)])
def test_a_purifier_lowers_the_curve_most_in_its_cell_even_where_never_seen(row, col):
    """Off the diagonal too: a purifier at [0, 2] (row 0, column 2) cleans cell 0 * 3 + 2,
    not [2, 0] (a swapped row and column would)."""
    model = CompartmentModel.from_rates(GRID, RATES, t_s=T_S)
    off = conditions([{"cough_row": 1, "cough_col": 1}])
    on = off.assign(purifier_row=row, purifier_col=col, purifier_fan=3)
    y_off, y_on = model.predict(off)[0], model.predict(on)[0]
    assert (y_on <= y_off + 1e-12).all() and y_on.sum() < 0.95 * y_off.sum()
    drop = (y_off - y_on).sum(axis=1) / y_off.sum(axis=1)
    assert drop.argmax() == row * GRID.cols + col  # the purifier's own cell
    # a stronger fan removes more
    y_low = model.predict(on.assign(purifier_fan=1))[0]
    assert y_on.sum() < y_low.sum() < y_off.sum()


# fast loss and a small release: many samples are at the noise, which is 3x the tail scale
FAST = {"exchange_per_s": {"off": 0.004, "low": 0.01, "high": 0.02},
        "loss_per_s": {"off": 0.02, "low": 0.03, "high": 0.045}, "jet_gain": 2.0,
        "volatile_share": 0.6, "evaporation_per_s": 0.05, "source_share": 0.35,
        "source_mass": 0.6}


def relative_errors(got: dict, true: dict) -> dict[str, float]:
    out = {f"{k}[{s}]": got[k][s] / v - 1 for k in ("exchange_per_s", "loss_per_s")
           for s, v in true[k].items()}
    out.update({k: got[k] / true[k] - 1 for k in ("jet_gain", "volatile_share",
                                                  "evaporation_per_s", "source_share",
                                                  "source_mass")})
    return out


def test_the_paper_curves_of_this_file_are_the_models():
    truth = CompartmentModel.from_rates(GRID, RATES, t_s=T_S)
    np.testing.assert_allclose(truth.predict(mixed()), paper_curves(RATES, mixed()),
                               rtol=1e-6, atol=1e-9)


def test_fit_recovers_every_generating_rate_within_10_percent():
    frame = random_conditions(24)
    trials = noisy(paper_curves(RATES, frame), frame, noise=0.002)
    model = CompartmentModel().fit(trials)  # the defaults: the tail-aware objective
    errors = relative_errors(model.rates_, RATES)
    assert max(abs(e) for e in errors.values()) < 0.10, errors
    assert model.fit_["mse"] < 1.1 * 0.002 ** 2  # the noise's, no more
    assert model.fit_["n_trials"] == 24


def test_the_objective_of_noisy_trials_is_least_at_the_generating_rates():
    # squashing the noisy samples (asinh(y / s), s below the noise) moved this minimum by
    # 15 to 25 % in the loss, evaporation and mixing rates
    truth = CompartmentModel.from_rates(GRID, FAST, t_s=T_S)
    trials = synthetic(truth, random_conditions(100), noise=0.001)
    problem, objective = CompartmentModel().objective(trials)
    names = problem.layout.names
    x_true = np.array([truth.x_[truth.layout_.names.index(n)] for n in names])
    start = objective(x_true)  # L-BFGS-B's tolerances are absolute: the same scale for any
    best = minimize(lambda x: objective(x) / start, x_true, method="L-BFGS-B",
                    bounds=problem.layout.bounds())
    errors = relative_errors(rates_to_dict(problem.layout, best.x, GRID), FAST)
    assert max(abs(e) for e in errors.values()) < 0.10, errors


def test_the_objective_is_the_same_through_the_exact_solution_and_solve_ivp():
    truth = CompartmentModel.from_rates(GRID, RATES, t_s=T_S)
    trials = synthetic(truth, mixed(), noise=0.002)
    _, objective = truth.objective(trials)
    wrong = truth.x_ + 0.1  # away from the truth, so that the curves, not the noise, count
    ivp_model = CompartmentModel.from_rates(GRID, truth.rates_, t_s=T_S)
    ivp_model.x_ = wrong
    assert objective.of(ivp_model.predict_ivp(trials.conditions)) == pytest.approx(
        objective(wrong), rel=1e-6)
    assert objective(wrong) > 3 * objective(truth.x_)


def test_the_objective_does_not_depend_on_the_normalization():
    truth = CompartmentModel.from_rates(GRID, RATES, t_s=T_S)
    trials = synthetic(truth, random_conditions(6), noise=0.002)
    _, objective = truth.objective(trials)
    small = replace(trials, y=trials.y * 1e-3, delta=trials.delta * 1e-3)
    problem, small_objective = CompartmentModel(tail_scale=3e-7).objective(small)
    x = truth.x_ + 0.05
    x_small = x.copy()
    x_small[problem.layout.names.index("source_mass")] -= 3.0  # log10
    assert small_objective(x_small) == pytest.approx(objective(x), rel=1e-9)
    assert objective.of(np.zeros_like(trials.y)) == pytest.approx(1.0)  # whatever the scale
    assert 0 < objective(x) < 1


def test_the_tail_deviance_is_squared_below_s_relative_above_and_least_at_the_sample():
    y = np.array([0.0, 1e-5, 0.02, 0.2, 2.0, -0.05])[None, None, :]
    frame = conditions([{"cough_row": 1, "cough_col": 1}])
    trials = Trials(T_S[:6], y, np.array([[0.01]]), np.zeros((1, 1)), frame, GRID,
                    Normalization())
    _, objective = CompartmentModel(tail_scale=1e-3).objective(trials)  # s = delta = 0.01
    dev = objective.deviance
    np.testing.assert_allclose(dev(y)[..., :5], 0.0, atol=1e-15)
    assert (dev(y * 1.1 + 1e-6)[..., :5] > 0).all()
    # well below s: the squared error over 2 s^2
    assert dev(y + 1e-5)[0, 0, 1] == pytest.approx(1e-10 / (2 * 0.01 ** 2), rel=0.01)
    # well above s: the same for the same ratio, whatever the level
    assert dev(2 * y)[0, 0, 3] == pytest.approx(dev(2 * y)[0, 0, 4], rel=0.1)
    # a sample below -s (noise): finite, least at a curve of zeros
    assert 0.0 == dev(np.zeros_like(y))[0, 0, 5] < dev(np.full_like(y, 0.01))[0, 0, 5] < np.inf
    plain = CompartmentModel(tail_scale=None).objective(trials)[1]
    np.testing.assert_allclose(plain.deviance(y + 0.1), 0.01)


def test_the_plain_mse_fit_recovers_known_rates_from_noisy_synthetic_trials():
    truth = CompartmentModel.from_rates(GRID, RATES, t_s=T_S)
    frame = random_conditions(40)
    trials = synthetic(truth, frame, noise=0.002)
    model = CompartmentModel(seed=1, maxiter=60, popsize=6, tail_scale=None).fit(trials)
    errors = relative_errors(model.rates_, RATES)
    assert max(abs(e) for e in errors.values()) < 0.10, errors
    assert model.fit_["mse"] < 1.1 * 0.002 ** 2
    assert model.fit_["n_trials"] == 40


def test_fit_uses_purifier_off_trials_and_needs_some():
    truth = CompartmentModel.from_rates(GRID, RATES, t_s=T_S)
    frame = random_conditions(6).assign(purifier_row=0, purifier_col=0, purifier_fan=3)
    with pytest.raises(ModelError, match="purifier-off trials"):
        CompartmentModel(maxiter=2).fit(synthetic(truth, frame, 0.0))


def test_save_and_load_round_trip(tmp_path):
    truth = CompartmentModel.from_rates(GRID, RATES, t_s=T_S)
    trials = synthetic(truth, random_conditions(8, seed=2), noise=0.001)
    model = CompartmentModel(seed=0, maxiter=5, popsize=4, polish=False).fit(trials)
    save_model(model, tmp_path / "run")
    meta = json.loads((tmp_path / "run" / "model.json").read_text())
    assert meta["name"] == "compartment" and meta["params"]["maxiter"] == 5
    assert meta["grid"]["testbed"] == "chamber-3x3" and meta["norm"]["scale_ug_m3"] == 1000.0
    assert meta["training"] == {"sessions": ["syn"], "n_trials": 8}
    assert (tmp_path / "run" / "weights.npz").is_file()
    assert (tmp_path / "run" / "rates.json").is_file()
    loaded = load_model(tmp_path / "run", grid=GRID)
    assert isinstance(loaded, CompartmentModel) and loaded.get_params() == model.get_params()
    np.testing.assert_array_equal(loaded.predict(mixed()), model.predict(mixed()))
    assert loaded.rates_ == model.rates_
    with pytest.raises(ModelError, match=r"trained for testbed chamber-3x3 \(3x3 cells\); "
                                         r"the data is 4x4"):
        load_model(tmp_path / "run", grid=replace(GRID, rows=4, cols=4))
    with pytest.raises(ModelError, match="not a saved model"):
        load_model(tmp_path)
