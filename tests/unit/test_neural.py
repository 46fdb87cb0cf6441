"""The neural models (LSTM and the compartment hybrids) and FOMAML, on synthetic trials.

The trials come from a known compartment model; the hybrids get a deliberately wrong one
(slower loss, another source split), so there is something for their networks to learn.
"""

from __future__ import annotations

import hashlib
import json
import pickle
import sys

import numpy as np
import pandas as pd
import pytest

torch = pytest.importorskip("torch")

from aerosafe_daq.models import (  # noqa: E402
    REGISTRY,
    GridSpec,
    ModelError,
    Normalization,
    Trials,
    load_model,
    make,
    mrt,
    save_model,
)
from aerosafe_daq.models.compartment import CompartmentModel  # noqa: E402
from aerosafe_daq.models.maml import tasks_by_purifier_row  # noqa: E402
from aerosafe_daq.models.neural import TINY, from_z, normalized_adjacency, to_z  # noqa: E402
from tests.model_fixtures import GRID, RATES  # noqa: E402

NEURAL = ("lstm", "comp-lstm", "comp-lstm-res", "comp-gc-lstm", "comp-gc-lstm-res")
T_S = np.arange(0.0, 401.0, 20.0)
NORM = Normalization("pm2_5", 1000.0)
TAIL = 0.02  # the training target's tail scale, about these trials' return threshold delta


@pytest.fixture(autouse=True)
def one_thread():
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def conditions(n: int, seed: int, purifier_rows=(-1, 0, 1, 2)) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        fan = str(rng.choice(["off", "low", "high"]))
        row = int(rng.choice(purifier_rows))
        rows.append({"session": "syn", "trial": i, "setup": "", "layout": "base",
                     "cough_row": int(rng.integers(3)), "cough_col": int(rng.integers(3)),
                     "orientation": str(rng.choice(list("NESW"))), "ac_power": fan != "off",
                     "ac_fan": fan, "ac_location": str(rng.choice(["north", "east"])),
                     "purifier_row": row, "purifier_col": int(rng.integers(3)) if row >= 0 else -1,
                     "purifier_fan": int(rng.integers(1, 4)) if row >= 0 else 0,
                     "cough_times_s": (0.0,)})
    return pd.DataFrame(rows)


def synthetic(n: int, seed: int = 0, *, scale: float = 1.0, noise: float = 0.005,
              **kw) -> Trials:
    """Trials of the true compartment model (times ``scale``) with Gaussian noise."""
    frame = conditions(n, seed, **kw)
    truth = CompartmentModel.from_rates(GRID, RATES, t_s=T_S)
    rng = np.random.default_rng(seed)
    y = scale * truth.predict(frame, T_S) + rng.normal(0.0, noise, (n, 9, T_S.size))
    y[0, 4, 3:5] = np.nan  # a sensor gap: the loss must skip it
    delta = np.full((n, 9), 0.02)
    return Trials(T_S, y, delta, mrt(T_S, y, delta), frame, GRID, NORM)


def wrong_compartment() -> CompartmentModel:
    rates = {**RATES, "loss_per_s": {k: 0.6 * v for k, v in RATES["loss_per_s"].items()},
             "source_share": 0.6}
    return CompartmentModel.from_rates(GRID, rates, t_s=T_S, norm=NORM)


def model(name: str, **hyper) -> object:
    extra = {} if name == "lstm" else {"compartment": wrong_compartment()}
    return make(name, **{**TINY, "tail_scale": TAIL, **hyper}, **extra)


def mse(pred: np.ndarray, trials: Trials) -> float:
    return float(np.nanmean((pred - trials.y) ** 2))


@pytest.fixture(scope="module")
def train() -> Trials:
    return synthetic(24)


def test_the_five_neural_models_are_registered_and_predict_cells_by_time(train):
    for name in NEURAL:
        est = model(name, epochs=1).fit(train)
        assert type(est) is REGISTRY[name]
        assert est.predict(train.conditions[:3]).shape == (3, 9, T_S.size)
        assert est.predict(train.conditions[:2], t_s=T_S[:7]).shape == (2, 9, 7)
        assert np.isfinite(est.predict(train.conditions)).all()


def test_a_tiny_lstm_learns_a_synthetic_task(train):
    est = model("lstm", epochs=30, lr=1e-2).fit(train)
    assert est.loss_history_[-1] < 0.3 * est.loss_history_[0]


def test_a_tiny_gc_lstm_beats_its_wrong_compartment_model(train):
    comp = wrong_compartment()
    est = make("comp-gc-lstm-res", **{**TINY, "epochs": 30, "lr": 1e-2, "tail_scale": TAIL},
               compartment=comp)
    est.fit(train)
    held = synthetic(12, seed=1)
    assert est.loss_history_[-1] < 0.6 * est.loss_history_[0]
    assert mse(est.predict(held.conditions), held) < 0.75 * mse(
        comp.predict(held.conditions, T_S), held)


@pytest.mark.parametrize("name", ["comp-lstm-res", "comp-gc-lstm-res"])
def test_a_residual_model_with_its_network_zeroed_is_its_compartment_model(train, name):
    est = model(name, epochs=2).fit(train)
    assert est.net_.head.weight.abs().sum() > 0  # trained away from its zero start
    with torch.no_grad():
        est.net_.head.weight.zero_()
        est.net_.head.bias.zero_()
    expected = wrong_compartment().predict(train.conditions, T_S)
    np.testing.assert_allclose(est.predict(train.conditions), expected, atol=1e-12)


def test_the_compartment_output_is_rescaled_to_the_models_normalization(train):
    comp = CompartmentModel.from_rates(GRID, RATES, t_s=T_S, norm=Normalization("pm2_5", 500.0))
    est = make("comp-lstm-res", **{**TINY, "epochs": 1}, compartment=comp).fit(train)
    with torch.no_grad():
        est.net_.head.weight.zero_()
        est.net_.head.bias.zero_()
    np.testing.assert_allclose(est.predict(train.conditions[:2]),
                               0.5 * comp.predict(train.conditions[:2], T_S), atol=1e-12)


def test_gc_adjacency_is_the_symmetric_normalization_with_self_loops():
    a = GRID.adjacency()
    a_hat = normalized_adjacency(a)
    degree = a.sum(axis=1) + 1  # corners 3, edges 4, the centre 5
    assert degree.tolist() == [3, 4, 3, 4, 5, 4, 3, 4, 3]
    np.testing.assert_allclose(a_hat, a_hat.T)
    assert a_hat[0, 0] == pytest.approx(1 / 3)
    assert a_hat[0, 1] == pytest.approx(1 / np.sqrt(3 * 4))
    assert a_hat[4, 1] == pytest.approx(1 / np.sqrt(5 * 4))
    assert a_hat[0, 4] == 0.0  # diagonal neighbours are not neighbours
    eig = np.linalg.eigvalsh(a_hat)
    assert eig.max() == pytest.approx(1.0)  # eigenvector sqrt(degree)
    assert np.all(eig > -1.0)


def test_fit_is_deterministic_given_the_seed(train):
    for name in ("comp-lstm", "comp-gc-lstm"):
        a = model(name, epochs=2).fit(train).predict(train.conditions)
        b = model(name, epochs=2).fit(train).predict(train.conditions)
        c = model(name, epochs=2, seed=1).fit(train).predict(train.conditions)
        np.testing.assert_array_equal(a, b)
        assert not np.allclose(a, c)


def test_fit_reports_progress_once_per_epoch_and_restores_torch_threads(train):
    calls = []
    torch.set_num_threads(1)
    model("lstm", epochs=3, threads=2).fit(train, progress=lambda *a: calls.append(a))
    assert [(done, total) for done, total, _ in calls] == [(1, 3), (2, 3), (3, 3)]
    assert "loss" in calls[-1][2]
    assert torch.get_num_threads() == 1


def test_save_and_load_give_identical_predictions_and_keep_the_compartment(train, tmp_path):
    for name in ("lstm", "comp-gc-lstm-res"):
        est = model(name, epochs=2).fit(train)
        save_model(est, tmp_path / name)
        back = load_model(tmp_path / name, grid=GRID)
        assert type(back) is type(est)
        assert back.get_params() == est.get_params()
        np.testing.assert_array_equal(back.predict(train.conditions),
                                      est.predict(train.conditions))
    assert (tmp_path / "comp-gc-lstm-res" / "compartment" / "model.json").is_file()
    np.testing.assert_array_equal(back.compartment_.x_, est.compartment_.x_)


def test_a_model_saved_with_the_old_linear_target_is_refused(train, tmp_path):
    est = model("lstm", epochs=1).fit(train)
    save_model(est, tmp_path / "old")
    path = tmp_path / "old" / "weights.npz"
    arrays = dict(np.load(path))
    del arrays["target_version"]
    np.savez(path, **arrays)
    meta_path = tmp_path / "old" / "model.json"  # as the older version saved it, hashed
    meta = json.loads(meta_path.read_text())
    meta["sha256"]["weights.npz"] = hashlib.sha256(path.read_bytes()).hexdigest()
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="older version"):
        load_model(tmp_path / "old")


def test_the_tail_aware_target_round_trips_and_is_linear_near_zero():
    y = np.array([-1e-3, 0.0, 1e-5, 3e-4, 0.01, 1.0])
    np.testing.assert_allclose(from_z(to_z(y, 3e-4), 3e-4), y, rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(from_z(to_z(y, None), None), y, rtol=1e-12)
    assert to_z(np.array([1e-6]), 3e-4)[0] == pytest.approx(1e-6 / 3e-4, rel=1e-5)
    assert np.isfinite(from_z(np.array([1e6]), 3e-4)).all()  # clipped, no overflow
    assert make("lstm").get_params()["tail_scale"] == 3e-4
    assert CompartmentModel().get_params()["tail_scale"] == 3e-4


def test_a_fitted_model_pickles_for_worker_processes(train):
    est = model("comp-gc-lstm", epochs=1).fit(train)
    back = pickle.loads(pickle.dumps(est))
    np.testing.assert_array_equal(back.predict(train.conditions), est.predict(train.conditions))


def test_the_tasks_of_meta_learning_are_the_purifier_rows(train):
    tasks = tasks_by_purifier_row(train.conditions)
    rows = train.conditions["purifier_row"].to_numpy()
    assert set(tasks) <= {"purifier off", "purifier row 0", "purifier row 1", "purifier row 2"}
    np.testing.assert_array_equal(tasks["purifier off"], np.flatnonzero(rows == -1))
    assert sum(len(v) for v in tasks.values()) == len(train)


def test_fomaml_trains_and_its_adapted_model_beats_the_unadapted_one():
    train = synthetic(48, seed=2)
    shifted = synthetic(16, seed=3, scale=1.6)  # more aerosol per cough than in training
    shots, held = shifted.subset(np.arange(4)), shifted.subset(np.arange(4, 16))
    # alpha 0.5, not the default 0.01: a tiny net meta-trained for 12 epochs, adapted 5 steps
    est = model("comp-lstm-res", maml=True, epochs=12, support=6, query=6, inner_lr=0.5)
    est.fit(train)
    assert len(est.loss_history_) == 12
    zero_shot = mse(est.predict(held.conditions), held)
    weights = {k: v.clone() for k, v in est.net_.state_dict().items()}
    adapted = est.adapt(shots, steps=5)
    assert mse(adapted.predict(held.conditions), held) < 0.95 * zero_shot
    for k, v in est.net_.state_dict().items():  # adapt fine-tunes a copy
        assert torch.equal(v, weights[k])
    np.testing.assert_allclose(est.adapt(shots, steps=0).predict(held.conditions),
                               est.predict(held.conditions))


def test_adapt_refuses_another_grid_and_needs_a_fitted_model(train):
    est = model("lstm", epochs=1)
    with pytest.raises(ModelError, match="not fitted"):
        est.adapt(train)
    est.fit(train)
    other = GridSpec(testbed="room-4x4", rows=4, cols=4, volume_m3=40.0, cell_volume_m3=2.5)
    with pytest.raises(ModelError, match="trained for testbed chamber-3x3"):
        est.adapt(Trials(T_S, train.y, train.delta, train.mrt_s, train.conditions, other, NORM))


def test_a_hybrid_without_compartment_needs_purifier_off_trials():
    only_purifier = synthetic(6, purifier_rows=(0, 1))
    with pytest.raises(ModelError, match="purifier off"):
        make("comp-lstm", **TINY).fit(only_purifier)


def test_without_torch_the_neural_models_say_how_to_install_it(train, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)
    with pytest.raises(ModelError, match=r"pip install 'aerosafe-daq\[ml\]'"):
        make("lstm", **TINY).fit(train)
