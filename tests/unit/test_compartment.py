"""The compartment model: exact solution, physics checks, the DE fit, save and load."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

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
from aerosafe_daq.models.compartment import CompartmentModel, jet_matrix, laplacian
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
    rng = np.random.default_rng(seed)
    y = model.predict(frame, T_S) + rng.normal(0.0, noise, (len(frame), 9, T_S.size))
    delta = np.full((len(frame), 9), 3 * max(noise, 1e-3))
    return Trials(T_S, y, delta, mrt(T_S, y, delta), frame, GRID, Normalization("pm2_5", 1000.0))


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


def test_a_purifier_lowers_the_curve_most_in_its_cell_even_where_never_seen():
    model = CompartmentModel.from_rates(GRID, RATES, t_s=T_S)
    off = conditions([{"cough_row": 1, "cough_col": 1}])
    on = off.assign(purifier_row=2, purifier_col=2, purifier_fan=3)
    y_off, y_on = model.predict(off)[0], model.predict(on)[0]
    assert (y_on <= y_off + 1e-12).all() and y_on.sum() < 0.95 * y_off.sum()
    drop = (y_off - y_on).sum(axis=1) / y_off.sum(axis=1)
    assert drop.argmax() == 8  # the purifier's own cell [2, 2]
    # a stronger fan removes more
    y_low = model.predict(on.assign(purifier_fan=1))[0]
    assert y_on.sum() < y_low.sum() < y_off.sum()


def test_fit_recovers_known_rates_from_noisy_synthetic_trials():
    truth = CompartmentModel.from_rates(GRID, RATES, t_s=T_S)
    frame = random_conditions(40)
    trials = synthetic(truth, frame, noise=0.002)
    # the linear MSE (tail_scale None), so that the fit's MSE can be held against the noise's
    model = CompartmentModel(seed=1, maxiter=60, popsize=6, tail_scale=None).fit(trials)
    got = model.rates_
    for state in ("off", "low", "high"):
        assert got["exchange_per_s"][state] == pytest.approx(RATES["exchange_per_s"][state],
                                                             rel=0.2)
        assert got["loss_per_s"][state] == pytest.approx(RATES["loss_per_s"][state], rel=0.2)
    for key in ("source_mass", "source_share", "volatile_share", "jet_gain"):
        assert got[key] == pytest.approx(RATES[key], rel=0.15), key
    assert model.fit_["mse"] < 1.5 * 0.002 ** 2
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
