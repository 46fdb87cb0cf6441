"""Cross-validation (Table II) and the adaptation study (Table III) on synthetic trials, with the
tiny configuration of every model."""

from __future__ import annotations

import json

import numpy as np
import pytest

from aerosafe_daq.models import ModelError
from aerosafe_daq.models import evaluate as ev
from aerosafe_daq.models.base import REGISTRY
from tests.unit.test_baselines import synthetic_trials

KEYS = {"model", "residual", "mae", "mse", "rho", "mrte_s"}
SETUPS = (("base", "north", "low"), ("base", "north", "low"), ("base", "north", "low"),
          ("furnished", "north", "low"), ("base", "east", "low"), ("base", "north", "high"))


def test_folds_split_the_trials_once_each_and_are_seeded():
    parts = ev.fold_indices(23, 5, seed=3)
    assert sorted(np.concatenate(parts).tolist()) == list(range(23))
    assert [len(p) for p in parts] == [5, 5, 5, 4, 4]
    assert all(np.array_equal(a, b) for a, b in zip(parts, ev.fold_indices(23, 5, seed=3),
                                                   strict=True))
    assert not np.array_equal(parts[0], ev.fold_indices(23, 5, seed=4)[0])


def test_too_few_trials_or_folds_say_so():
    with pytest.raises(ModelError, match="at least 2 folds"):
        ev.fold_indices(10, 1)
    with pytest.raises(ModelError, match="3 trial.*5 folds"):
        ev.fold_indices(3, 5)


def test_unknown_model_names_list_the_zoo():
    with pytest.raises(ModelError, match="unknown model 'xgb'.*compartment, svr, dtr, gbr"):
        ev.model_names("svr,xgb")
    assert ev.model_names("all") == list(ev.MODEL_NAMES)
    assert ev.model_names(" dtr , gbr ") == ["dtr", "gbr"]


def test_the_tiny_configuration_names_only_real_hyper_parameters():
    ev.model_names("all")
    for name, hyper in ev.CONFIGS["tiny"].items():
        accepted = ev._accepted(REGISTRY[name])
        assert accepted is None or set(hyper) <= accepted, name


def test_cross_validation_scores_every_model_on_held_out_trials():
    trials = synthetic_trials(30, seed=1)
    results = ev.cross_validate(trials, "all", folds=3, config="tiny")
    assert [r["model"] for r in results] == list(ev.MODEL_NAMES)
    for r in results:
        assert set(r) >= KEYS and len(r["folds"]) == 3
        assert r["residual"] == r["model"].endswith("-res")
        assert np.isfinite([r["mae"], r["mse"], r["mrte_s"]]).all()
        assert r["mae_std"] >= 0
        assert np.isclose(r["mae"], np.mean([f["mae"] for f in r["folds"]]))
    json.dumps(ev.plain(results))  # NaN-free, plain types


def test_the_hybrids_share_the_folds_compartment_model(monkeypatch):
    fitted = []
    real = ev.build

    def spy(name, config="default", **extra):
        if extra.get("compartment") is not None:
            fitted.append((name, id(extra["compartment"])))
        return real(name, config, **extra)

    monkeypatch.setattr(ev, "build", spy)
    ev.cross_validate(synthetic_trials(12), ["comp-lstm", "comp-gc-lstm-res"], folds=2,
                      config="tiny")
    assert [n for n, _ in fitted] == ["comp-lstm", "comp-gc-lstm-res"] * 2
    ids = [i for _, i in fitted]
    assert ids[0] == ids[1] and ids[2] == ids[3] and ids[0] != ids[2]


def test_baselines_beat_the_mean_in_cross_validation():
    results = {r["model"]: r for r in ev.cross_validate(synthetic_trials(30, seed=2),
                                                        ["dtr", "gbr"], folds=3, config="tiny")}
    assert results["gbr"]["rho"] > 0.8 and results["dtr"]["rho"] > 0.8


def test_adaptation_scores_each_change_zero_and_k_shot():
    trials = synthetic_trials(36, seed=3, setups=SETUPS)
    rows = ev.adaptation(trials, ["comp-gc-lstm-res", "gbr"], shots=(0, 2), repeats=1,
                         config="tiny")
    changes = {"(+)Furniture", "AC location", "AC fan speed"}
    net = [r for r in rows if r["model"] == "comp-gc-lstm-res"]
    assert net[0]["change"] == "-" and net[0]["k_shot"] is None
    assert {(r["change"], r["k_shot"]) for r in net[1:]} == {(c, k) for c in changes
                                                             for k in (0, 2)}
    for r in net[1:]:
        assert np.isfinite([r["mae"], r["mse"], r["mrte_s"]]).all()
        assert r["n_trials"] == 6 - r["k_shot"]
    gbr = [r for r in rows if r["model"] == "gbr"]
    assert {r["k_shot"] for r in gbr} == {None, 0}  # a tree ensemble has no fine-tuning step


def test_adaptation_trains_only_on_the_reference_setup(monkeypatch):
    trials = synthetic_trials(18, seed=4, setups=SETUPS)
    seen = []
    real = REGISTRY["dtr"].fit

    def fit(self, data, **kw):
        seen.append(set(data.conditions["setup"]))
        return real(self, data, **kw)

    monkeypatch.setattr(REGISTRY["dtr"], "fit", fit)
    ev.adaptation(trials, ["dtr"], shots=(0,))
    assert seen == [{"base|ac-north|fan-low"}]
    assert ev.reference_setup(trials) == "base|ac-north|fan-low"


def test_adaptation_needs_a_changed_setup():
    with pytest.raises(ModelError, match="only the setup"):
        ev.adaptation(synthetic_trials(8), ["dtr"])


def test_tables_follow_the_papers_layout(tmp_path):
    result = {"model": "comp-gc-lstm-res", "residual": True, "mae": 0.061, "mse": 0.016,
              "rho": 0.85, "mrte_s": 34.191, "folds": []}
    assert ev.table2_cells(result) == ["Multi-compartment", "GC-LSTM", "yes", "0.061",
                                       "0.016", "0.850", "34.2"]
    spread = {**result, "mae_std": 0.004, "mse_std": 0.0, "rho_std": 0.021, "mrte_s_std": 5.04}
    assert ev.table2_cells(spread)[3:] == ["0.061 ± 0.004", "0.016", "0.850 ± 0.021",
                                           "34.2 ± 5.0"]
    text = ev.markdown(ev.TABLE2_HEADER, [ev.table2_cells(result)])
    assert text.splitlines()[0] == "| Base | ML module | Residual | MAE | MSE | rho | MRTE s |"
    paths = ev.write_results([result], tmp_path, "table2", text, {"folds": 5})
    assert [p.name for p in paths] == ["table2.md", "table2.csv", "table2.json"]
    assert json.loads(paths[2].read_text())["folds"] == 5
