"""The trivial predictors (``mean``, ``condition-mean``): what each predicts, worked out by hand
from made-up curves, and their place in Table II and III."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from aerosafe_daq.models import Normalization, Trials, load_model, make, save_model
from aerosafe_daq.models.evaluate import MODEL_NAMES, adaptation, cross_validate, model_names
from aerosafe_daq.models.metrics import mrt
from tests.unit.test_baselines import GRID, synthetic_trials

T_S = np.array([0.0, 100.0, 200.0, 300.0])


def _row(i: int, *, ac="low", cough=(1, 1), heading="N", purifier=(-1, -1), layout="base"):
    return {"session": "s", "trial": i, "setup": f"{layout}|ac-north|fan-{ac}",
            "layout": layout, "cough_row": cough[0], "cough_col": cough[1],
            "orientation": heading, "ac_power": ac != "off", "ac_fan": ac,
            "ac_location": "north", "purifier_row": purifier[0], "purifier_col": purifier[1],
            "purifier_fan": 3 if purifier[0] >= 0 else 0, "cough_times_s": (0.0,)}


def _trials(rows: list[dict], levels: list[float]) -> Trials:
    """Trial i's every sensor reads ``levels[i]`` at every time: means are plain arithmetic."""
    y = np.array([np.full((9, T_S.size), v) for v in levels])
    delta = np.full((len(rows), 9), 0.03)
    return Trials(t_s=T_S, y=y, delta=delta, mrt_s=mrt(T_S, y, delta),
                  conditions=pd.DataFrame(rows), grid=GRID, norm=Normalization(100.0))


TRAIN = _trials([_row(0, heading="N"), _row(1, heading="N"), _row(2, heading="E"),
                 _row(3, ac="high"), _row(4, ac="off", cough=(0, 0))],
                [1.0, 3.0, 5.0, 7.0, 9.0])


def _predict(name: str, rows: list[dict], train: Trials = TRAIN) -> np.ndarray:
    return make(name).fit(train).predict(pd.DataFrame(rows), T_S)


def test_mean_predicts_the_training_mean_whatever_the_conditions():
    got = _predict("mean", [_row(9), _row(9, ac="off", cough=(2, 2))])
    assert got.shape == (2, 9, T_S.size)
    np.testing.assert_allclose(got, 5.0)  # (1 + 3 + 5 + 7 + 9) / 5


def test_mean_leaves_out_missing_samples():
    train = _trials([_row(0), _row(1)], [2.0, 4.0])
    train.y[1, 3, 2] = np.nan
    got = make("mean").fit(train).predict(pd.DataFrame([_row(9)]), T_S)
    assert got[0, 3, 2] == 2.0 and got[0, 3, 1] == 3.0


def test_condition_mean_takes_the_trials_that_share_every_condition():
    got = _predict("condition-mean", [_row(9, heading="N")])
    np.testing.assert_allclose(got, 2.0)  # trials 0 and 1: same AC, cell, heading


def test_condition_mean_falls_back_to_the_longest_shared_run_of_conditions():
    # heading W: no training trial has it; trials 0-2 share AC, purifier off and cell
    np.testing.assert_allclose(_predict("condition-mean", [_row(9, heading="W")]), 3.0)
    # AC high at another cell: only the AC (and purifier off) is shared, with trial 3
    np.testing.assert_allclose(_predict("condition-mean", [_row(9, ac="high", cough=(2, 2))]),
                               7.0)
    # an AC setting no training trial has: every trial
    rows = [_row(9)]
    rows[0]["ac_location"] = "east"
    np.testing.assert_allclose(_predict("condition-mean", rows), 5.0)


def test_condition_mean_needs_min_trials_before_it_narrows():
    model = make("condition-mean", min_trials=3).fit(TRAIN)
    np.testing.assert_allclose(model.predict(pd.DataFrame([_row(9)]), T_S), 3.0)  # trials 0-2
    with pytest.raises(ValueError, match="min_trials"):
        make("condition-mean", min_trials=0)


def test_a_trivial_model_interpolates_another_time_base():
    train = _trials([_row(0)], [0.0])
    train.y[0] = np.linspace(0.0, 3.0, T_S.size)[None, :]  # 0, 1, 2, 3 at 0..300 s
    got = make("mean").fit(train).predict(pd.DataFrame([_row(9)]), np.array([50.0, 250.0]))
    np.testing.assert_allclose(got[0, 0], [0.5, 2.5])


def test_adapting_mean_becomes_the_mean_of_the_shots_and_condition_mean_adds_them():
    shots = _trials([_row(10, layout="furnished"), _row(11, layout="furnished")], [20.0, 40.0])
    wanted = [_row(12, layout="furnished")]
    mean = make("mean").fit(TRAIN).adapt(shots)
    np.testing.assert_allclose(mean.predict(pd.DataFrame(wanted), T_S), 30.0)
    cond = make("condition-mean").fit(TRAIN).adapt(shots)
    np.testing.assert_allclose(cond.predict(pd.DataFrame(wanted), T_S), 30.0)
    # a base-layout trial still shares every condition with training trials 0 and 1 only
    np.testing.assert_allclose(cond.predict(pd.DataFrame([_row(13)]), T_S), 2.0)


def test_a_saved_trivial_model_predicts_the_same(tmp_path):
    model = make("condition-mean").fit(TRAIN)
    save_model(model, tmp_path / "run")
    again = load_model(tmp_path / "run")
    rows = pd.DataFrame([_row(9), _row(9, heading="W")])
    np.testing.assert_array_equal(again.predict(rows, T_S), model.predict(rows, T_S))


def test_the_trivial_models_are_rows_of_table_ii_and_iii():
    assert MODEL_NAMES[:2] == ("mean", "condition-mean")
    assert model_names("all")[:2] == ["mean", "condition-mean"]
    trials = synthetic_trials(30)
    rows = cross_validate(trials, ["mean", "condition-mean"], folds=3)
    assert [r["model"] for r in rows] == ["mean", "condition-mean"]
    for r in rows:
        assert np.isfinite(r["mrte_s"]) and len(r["folds"]) == 3 and "mrte_s_std" in r
    # the synthetic curves depend on the conditions: knowing them beats ignoring them
    assert rows[1]["mse"] < rows[0]["mse"]
    setups = (("base", "north", "low"), ("furnished", "north", "low"))
    changed = synthetic_trials(40, setups=setups)
    table3 = adaptation(changed, ["mean"], shots=(0, 2))
    assert {(r["change"], r["k_shot"]) for r in table3} == {("-", None), ("(+)Furniture", 0),
                                                           ("(+)Furniture", 2)}
