"""The scikit-learn baselines: one row per (trial, cell, t), shapes, skill, save and load."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from aerosafe_daq.models import GridSpec, Normalization, Trials, load_model, make, save_model
from aerosafe_daq.models.baselines import feature_rows
from aerosafe_daq.models.metrics import mrt, scores

GRID = GridSpec(testbed="synthetic-3x3", rows=3, cols=3, volume_m3=27.0, cell_volume_m3=3.0,
                ac_locations=("east", "north"), ac_fans_m3_h={"low": 250.0, "high": 400.0},
                purifier_cadr_m3_h={1: 100.0, 2: 130.0, 3: 167.0}, room_m=(3.0, 3.0, 3.0),
                ac_positions_m={"east": (3.0, 1.5), "north": (1.5, 3.0)},
                ac_directions={"east": "W", "north": "S"}, default_ac_location="north")


def synthetic_trials(n: int = 40, seed: int = 0, *, step_s: float = 30.0,
                     setups: tuple[tuple[str, str, str], ...] = (("base", "north", "low"),)
                     ) -> Trials:
    """Trials of a made-up room: each cell rises towards a peak that falls with its distance
    from the cough and decays faster with the AC fan and near the purifier; small noise.

    ``setups`` are (layout, ac_location, ac_fan) cycled over the trials; a changed layout
    slows the decay, a moved AC or another fan changes it, so adaptation has something to
    learn."""
    rng = np.random.default_rng(seed)
    t_s = np.arange(0.0, 900.0 + step_s / 2, step_s)
    rows = []
    for i in range(n):
        layout, location, fan = setups[i % len(setups)]
        cough = divmod(int(rng.integers(9)), 3)
        purifier = divmod(int(rng.integers(9)), 3) if i % 3 else (-1, -1)
        rows.append({"session": f"s{i // 20}", "trial": i, "setup": f"{layout}|ac-{location}|"
                     f"fan-{fan}", "layout": layout, "cough_row": cough[0], "cough_col": cough[1],
                     "orientation": "NESW"[int(rng.integers(4))], "ac_power": fan != "off",
                     "ac_fan": fan, "ac_location": location, "purifier_row": purifier[0],
                     "purifier_col": purifier[1], "purifier_fan": 3 if purifier[0] >= 0 else 0,
                     "cough_times_s": (0.0,)})
    conditions = pd.DataFrame(rows)
    y = np.zeros((n, 9, t_s.size))
    cells = np.array([divmod(c, 3) for c in range(9)], dtype=float)
    for i, r in enumerate(rows):
        d_cough = np.hypot(*(cells - (r["cough_row"], r["cough_col"])).T)
        k = 0.003 + {"off": 0.0, "low": 0.002, "high": 0.004}[r["ac_fan"]]
        k = k * (0.6 if r["layout"] != "base" else 1.0) * (1.3 if r["ac_location"] == "east"
                                                            else 1.0)
        if r["purifier_row"] >= 0:
            d_pur = np.hypot(*(cells - (r["purifier_row"], r["purifier_col"])).T)
            k = k + 0.004 * np.exp(-d_pur)
        else:
            k = np.full(9, k)
        rise = 1 - np.exp(-t_s[None, :] / (20 + 40 * d_cough[:, None]))
        y[i] = np.exp(-0.7 * d_cough)[:, None] * rise * np.exp(-np.asarray(k)[:, None] * t_s)
    y += rng.normal(0, 0.005, y.shape)
    delta = np.full((n, 9), 0.03)
    return Trials(t_s=t_s, y=y, delta=delta, mrt_s=mrt(t_s, y, delta), conditions=conditions,
                  grid=GRID, norm=Normalization(scale_ug_m3=100.0))


@pytest.fixture(scope="module")
def data() -> tuple[Trials, Trials]:
    trials = synthetic_trials(48)
    return trials.subset(np.arange(36)), trials.subset(np.arange(36, 48))


def test_feature_rows_follow_trial_cell_time_order(data):
    train, _ = data
    x = feature_rows(train.conditions, train.grid, train.t_s)
    n, c, t = train.y.shape
    assert x.shape[0] == n * c * t and x.dtype == np.float32
    cell_one_hot = x[:, -c:].reshape(n, c, t, c)
    assert (cell_one_hot.argmax(axis=-1) == np.arange(c)[None, :, None]).all()


@pytest.mark.parametrize("name", ["svr", "dtr", "gbr"])
def test_baseline_predicts_every_cell_and_time_and_beats_a_constant(name, data):
    train, test = data
    hyper = {"svr": {"max_samples": 1500}, "gbr": {"max_iter": 60}}.get(name, {})
    model = make(name, **hyper).fit(train)
    pred = model.predict(test.conditions)
    assert pred.shape == test.y.shape and np.isfinite(pred).all()
    constant = np.full_like(test.y, np.nanmean(train.y))
    assert scores(test, pred)["mse"] < 0.5 * scores(test, constant)["mse"]
    assert scores(test, pred)["rho"] > 0.7


def test_svr_fits_a_seeded_subsample_of_the_rows(data):
    train, test = data
    a = make("svr", max_samples=300, seed=1).fit(train)
    b = make("svr", max_samples=300, seed=1).fit(train)
    assert a.n_rows_ == 300
    assert np.array_equal(a.predict(test.conditions), b.predict(test.conditions))


def test_rows_without_a_sample_are_left_out_of_the_fit(data):
    train, _ = data
    holed = train.subset(np.arange(len(train)))
    holed.y = holed.y.copy()
    holed.y[:, 4, :] = np.nan  # the centre sensor never answered
    model = make("dtr").fit(holed)
    assert model.n_rows_ == int(np.isfinite(holed.y).sum())


def test_a_saved_baseline_predicts_the_same_after_loading(data, tmp_path):
    train, test = data
    model = make("gbr", max_iter=10).fit(train)
    save_model(model, tmp_path / "run")
    assert (tmp_path / "run" / "weights.npz").is_file()
    assert not (tmp_path / "run" / "model.joblib").exists()
    again = load_model(tmp_path / "run", grid=GRID)
    assert again.get_params() == model.get_params()
    assert np.allclose(again.predict(test.conditions), model.predict(test.conditions))


def test_a_missing_ml_extra_says_how_to_install_it(data, monkeypatch):
    from aerosafe_daq.models import ModelError

    monkeypatch.setitem(__import__("sys").modules, "sklearn", None)
    with pytest.raises(ModelError, match=r"needs scikit-learn.*aerosafe-daq\[ml\]"):
        make("dtr").fit(data[0])
