"""A model folder never runs code: no pickle is ever loaded, only the files the model's type owns
are read, each checked against the sha256 its model.json records, and every broken, tampered,
stale or foreign folder is refused in one line of ModelError (exit 2 at the command line)."""

from __future__ import annotations

import hashlib
import json
import pickle
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from aerosafe_daq.cli import app
from aerosafe_daq.models import ModelError, load_model, make, save_model
from aerosafe_daq.models.compartment import CompartmentModel
from aerosafe_daq.placement import builtin_model, grid_of
from aerosafe_daq.protocol import load_testbed
from tests.conftest import PROTOCOLS
from tests.model_fixtures import RATES
from tests.unit.test_baselines import synthetic_trials

TESTBED = PROTOCOLS / "testbeds" / "chamber-3x3.yaml"
GRID = grid_of(load_testbed(TESTBED))
TINY_BASELINES = {"svr": {"max_samples": 300}, "dtr": {"max_depth": 8}, "gbr": {"max_iter": 15}}


class Planted:
    """A pickle that, once loaded, creates ``marker``: what an attacker would drop in a folder."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


@pytest.fixture(scope="module")
def trials():
    data = synthetic_trials(16)
    return data.subset(np.arange(12)), data.subset(np.arange(12, 16))


@pytest.fixture
def compartment_dir(tmp_path) -> Path:
    run = tmp_path / "compartment"
    save_model(builtin_model.build(GRID), run)
    return run


def one_line_refusal(run_dir: Path, match: str) -> str:
    with pytest.raises(ModelError, match=match) as info:
        load_model(run_dir)
    message = str(info.value)
    assert "\n" not in message and str(run_dir) in message
    return message


def plant(path: Path) -> Path:
    marker = path.parent / "PWNED"
    path.write_bytes(pickle.dumps(Planted(marker)))
    return marker


def rewrite_meta(run_dir: Path, **changes) -> None:
    meta = json.loads((run_dir / "model.json").read_text())
    for key, value in changes.items():
        if value is None:
            meta.pop(key, None)
        else:
            meta[key] = value
    (run_dir / "model.json").write_text(json.dumps(meta))


# ---- no pickle, no file the model does not own -------------------------------------------
@pytest.mark.parametrize("name", ["model.joblib", "weights.pkl", "old.pickle"])
def test_a_pickle_planted_in_a_compartment_folder_never_runs(compartment_dir, name):
    marker = plant(compartment_dir / name)
    one_line_refusal(compartment_dir, f"holds {name}, a pickle")
    assert not marker.exists()


def test_a_weights_pt_planted_beside_a_compartment_model_is_neither_read_nor_accepted(
        compartment_dir):
    marker = plant(compartment_dir / "weights.pt")
    one_line_refusal(compartment_dir, r"weights.pt: not recorded in model.json")
    assert not marker.exists()


def test_model_json_may_not_name_a_file_its_model_type_does_not_use(compartment_dir):
    marker = plant(compartment_dir / "weights.pt")
    digest = hashlib.sha256((compartment_dir / "weights.pt").read_bytes()).hexdigest()
    meta = json.loads((compartment_dir / "model.json").read_text())
    rewrite_meta(compartment_dir, sha256={**meta["sha256"], "weights.pt": digest})
    one_line_refusal(compartment_dir, "records 'weights.pt', which a compartment model does "
                                      "not use")
    rewrite_meta(compartment_dir, sha256={"../../etc/passwd": digest})
    one_line_refusal(compartment_dir, "records '../../etc/passwd'")
    assert not marker.exists()


def test_other_files_in_the_folder_are_ignored(compartment_dir):
    (compartment_dir / "notes.txt").write_text("trained on Tuesday")
    (compartment_dir / "compartment").mkdir()
    assert isinstance(load_model(compartment_dir), CompartmentModel)


def test_saving_into_a_folder_with_a_pickle_is_refused_before_anything_is_written(tmp_path):
    marker = plant(tmp_path / "evil.pkl")
    with pytest.raises(ModelError, match="holds evil.pkl, a pickle"):
        save_model(builtin_model.build(GRID), tmp_path)
    assert not (tmp_path / "model.json").exists() and not marker.exists()


# ---- hashes: tampered, missing, stale ----------------------------------------------------
def test_the_sha256_of_each_weight_file_is_recorded(compartment_dir):
    meta = json.loads((compartment_dir / "model.json").read_text())
    assert set(meta["sha256"]) == {"weights.npz", "rates.json"}
    for name, digest in meta["sha256"].items():
        assert hashlib.sha256((compartment_dir / name).read_bytes()).hexdigest() == digest


@pytest.mark.parametrize("name", ["weights.npz", "rates.json"])
def test_a_tampered_weight_file_is_refused(compartment_dir, name):
    path = compartment_dir / name
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    one_line_refusal(compartment_dir, f"{name}: sha256 does not match model.json")


def test_a_missing_weight_file_is_refused(compartment_dir):
    (compartment_dir / "weights.npz").unlink()
    one_line_refusal(compartment_dir, "weights.npz: missing; model.json records it")


def test_saving_over_an_older_training_removes_its_stale_files(compartment_dir, trials):
    train, test = trials
    marker = plant(compartment_dir / "model.joblib")  # the file older versions wrote
    model = make("dtr", **TINY_BASELINES["dtr"]).fit(train)
    save_model(model, compartment_dir)
    assert sorted(p.name for p in compartment_dir.iterdir()) == ["model.json", "weights.npz"]
    back = load_model(compartment_dir)
    np.testing.assert_array_equal(back.predict(test.conditions), model.predict(test.conditions))
    assert not marker.exists()


def test_a_stale_file_of_another_training_is_refused(compartment_dir, tmp_path, trials):
    run = tmp_path / "dtr"
    save_model(make("dtr", **TINY_BASELINES["dtr"]).fit(trials[0]), run)
    (run / "rates.json").write_bytes((compartment_dir / "rates.json").read_bytes())
    one_line_refusal(run, "rates.json: not recorded in model.json")
    (run / "rates.json").unlink()
    (run / "weights.npz").write_bytes((compartment_dir / "weights.npz").read_bytes())
    one_line_refusal(run, "weights.npz: sha256 does not match")


def test_a_folder_saved_without_hashes_is_refused_with_train_again(compartment_dir):
    rewrite_meta(compartment_dir, sha256=None)
    one_line_refusal(compartment_dir, "no sha256.*train the model again")


# ---- a malformed model.json: one line, never a traceback ---------------------------------
@pytest.mark.parametrize(("content", "match"), [
    (b"[1, 2]", "holds a JSON array, not an object"),
    (b'"compartment"', "holds a JSON string, not an object"),
    (b"null", "holds a JSON null, not an object"),
    (b"3.5", "holds a JSON number, not an object"),
    (b"{", "not valid JSON"),
    (b'{"name": "caf\xe9"}', "not UTF-8 text"),
    (b"\xff\xfe{\x00}\x00", "not UTF-8 text"),
])
def test_a_model_json_that_is_no_json_object_is_refused(compartment_dir, content, match):
    (compartment_dir / "model.json").write_bytes(content)
    one_line_refusal(compartment_dir, match)


@pytest.mark.parametrize(("changes", "match"), [
    ({"name": "nonesuch"}, "unknown model type 'nonesuch'"),
    ({"name": None}, "no name"),
    ({"grid": None, "norm": None}, "no grid, norm"),
    ({"name": 7}, "name is not a JSON string"),
    ({"params": [1]}, "params is not a JSON object"),
    ({"sha256": "abc"}, "sha256 is not a JSON object"),
    ({"t_s": "0 to 900 s"}, "t_s is not a JSON array"),
    ({"feature_version": "1"}, "feature_version is not a JSON integer"),
    ({"feature_version": 999}, "feature version 999"),
    ({"params": {"wings": 2}}, "params do not fit a compartment model"),
    ({"grid": {"rows": 3}}, "a broken grid, norm or t_s"),
    ({"norm": {"size": "pm2_5", "scale_ug_m3": "lots"}}, "a broken grid, norm or t_s"),
    ({"t_s": [0, "ten"]}, "a broken grid, norm or t_s"),
    ({"sha256": {"weights.npz": 5, "rates.json": "0"}}, "the sha256 of weights.npz is not"),
])
def test_a_malformed_model_json_is_one_line_model_error(compartment_dir, changes, match):
    rewrite_meta(compartment_dir, **changes)
    one_line_refusal(compartment_dir, match)


def test_a_folder_with_no_model_json_is_refused(tmp_path):
    one_line_refusal(tmp_path, "no model.json; not a saved model")
    one_line_refusal(tmp_path / "absent", "no model.json")


def test_weights_that_hash_right_but_do_not_load_are_one_line(compartment_dir):
    path = compartment_dir / "weights.npz"
    path.write_bytes(b"not a zip at all")
    meta = json.loads((compartment_dir / "model.json").read_text())
    rewrite_meta(compartment_dir, sha256={**meta["sha256"], "weights.npz": hashlib.sha256(
        path.read_bytes()).hexdigest()})
    one_line_refusal(compartment_dir, "the weights do not load into a compartment model")


# ---- the baselines: plain arrays, the same predictions -----------------------------------
@pytest.mark.parametrize("name", ["svr", "dtr", "gbr"])
def test_each_baseline_round_trips_through_plain_arrays(name, trials, tmp_path, monkeypatch):
    train, test = trials
    model = make(name, **TINY_BASELINES[name]).fit(train)
    before = model.predict(test.conditions)
    save_model(model, tmp_path / name)
    assert sorted(p.name for p in (tmp_path / name).iterdir()) == ["model.json", "weights.npz"]
    with np.load(tmp_path / name / "weights.npz", allow_pickle=False) as npz:
        assert all(npz[k].dtype != object for k in npz.files)
    monkeypatch.setitem(sys.modules, "sklearn", None)  # a loaded baseline needs no sklearn
    back = load_model(tmp_path / name, grid=train.grid)
    assert back.get_params() == model.get_params()
    np.testing.assert_allclose(back.predict(test.conditions), before, rtol=1e-9, atol=1e-12)
    if name != "svr":  # the trees take the same branches and add in the same order
        np.testing.assert_array_equal(back.predict(test.conditions), before)
    save_model(back, tmp_path / "again")  # a loaded baseline saves the same arrays
    np.testing.assert_array_equal(load_model(tmp_path / "again").predict(test.conditions),
                                  back.predict(test.conditions))


def test_broken_baseline_arrays_are_one_line(trials, tmp_path):
    run = tmp_path / "dtr"
    save_model(make("dtr", **TINY_BASELINES["dtr"]).fit(trials[0]), run)
    with np.load(run / "weights.npz") as npz:
        arrays = dict(npz)
    arrays["dtr.left"] = np.zeros_like(arrays["dtr.left"])  # every node its own child: a loop
    np.savez(run / "weights.npz", **arrays)
    rewrite_meta(run, sha256={"weights.npz": hashlib.sha256(
        (run / "weights.npz").read_bytes()).hexdigest()})
    one_line_refusal(run, "the dtr arrays in weights.npz are broken")


# ---- a hybrid's nested compartment folder ------------------------------------------------
@pytest.mark.slow  # a torch import and a one-epoch fit: about 5 s
def test_a_hybrids_nested_compartment_folder_is_checked_the_same(tmp_path):
    pytest.importorskip("torch")
    from aerosafe_daq.models.neural import TINY

    data = synthetic_trials(8)
    comp = CompartmentModel.from_rates(data.grid, RATES, t_s=data.t_s, norm=data.norm)
    model = make("comp-lstm-res", **{**TINY, "epochs": 1}, compartment=comp).fit(data)
    run = tmp_path / "hybrid"
    save_model(model, run)
    meta = json.loads((run / "model.json").read_text())
    assert set(meta["sha256"]) == {"weights.npz", "weights.pt", "compartment/model.json"}
    np.testing.assert_array_equal(load_model(run).predict(data.conditions),
                                  model.predict(data.conditions))
    marker = plant(run / "compartment" / "model.joblib")
    one_line_refusal(run / "compartment", "holds model.joblib, a pickle")
    with pytest.raises(ModelError, match="compartment: holds model.joblib, a pickle"):
        load_model(run)
    assert not marker.exists()
    (run / "compartment" / "model.joblib").unlink()
    (run / "compartment" / "rates.json").write_text("{}")
    with pytest.raises(ModelError, match=r"compartment[/\\]rates.json: sha256 does not match"):
        load_model(run)
    rewrite_meta(run / "compartment", training={"sessions": ["elsewhere"]})
    with pytest.raises(ModelError, match=r"compartment[/\\]model.json: sha256 does not match"):
        load_model(run)


# ---- the cough models --------------------------------------------------------------------
def test_the_yamnet_cough_head_records_and_checks_its_sha256(tmp_path):
    from aerosafe_daq.audio.pretrained import YamnetCoughDetector, load_detector

    rng = np.random.default_rng(0)
    model = YamnetCoughDetector()
    model.mean_, model.scale_ = rng.normal(size=1024), np.ones(1024)
    model.layers_ = [(rng.normal(size=(1024, 4)), np.zeros(4)), (rng.normal(size=(4, 1)),
                                                                 np.zeros(1))]
    model.head_shift_, model.prior_shift_ = 0.0, 0.0
    model.windows_, model.validation_, model.train_sources_, model.negatives_ = {}, {}, [], []
    run = model.save(tmp_path / "yamnet")
    back = load_detector(run)
    np.testing.assert_array_equal(back.layers_[0][0], model.layers_[0][0])
    marker = plant(run / "model.joblib")
    with pytest.raises(ModelError, match="holds model.joblib, a pickle"):
        load_detector(run)
    (run / "model.joblib").unlink()
    np.savez(run / "head.npz", mean=np.zeros(1024), scale=np.ones(1024))
    with pytest.raises(ModelError, match="head.npz: sha256 does not match"):
        load_detector(run)
    meta = json.loads((run / "model.json").read_text())
    del meta["sha256"]
    (run / "model.json").write_text(json.dumps(meta))
    with pytest.raises(ModelError, match="records no sha256 of head.npz.*train it again"):
        load_detector(run)
    (run / "model.json").write_text("[]")
    with pytest.raises(ModelError, match="not an object"):
        load_detector(run)
    assert not marker.exists()


def test_the_cnn_cough_model_records_and_checks_its_sha256(tmp_path):
    pytest.importorskip("torch")
    from aerosafe_daq.audio.classifier import CoughDetector, build_net
    from aerosafe_daq.audio.pretrained import load_detector

    model = CoughDetector()
    model.net_, model.mean_, model.std_, model.train_sources_ = build_net(), 0.0, 1.0, []
    run = model.save(tmp_path / "cnn")
    assert isinstance(load_detector(run), CoughDetector)
    (run / "weights.pt").write_bytes((run / "weights.pt").read_bytes() + b"\0")
    with pytest.raises(ModelError, match="weights.pt: sha256 does not match"):
        load_detector(run)
    (run / "weights.pt").unlink()
    with pytest.raises(ModelError, match="weights.pt: missing"):
        CoughDetector.load(run)


# ---- the command line: exit 2, one line ------------------------------------------------
def test_place_with_a_tampered_model_folder_exits_2_with_one_line(compartment_dir):
    (compartment_dir / "rates.json").write_text('{"rates": {}, "fit": {}}\n')
    result = CliRunner().invoke(app, ["place", "--model", str(compartment_dir), "--cough-cell",
                                      "1,1", "--orientation", "N", "--testbed", str(TESTBED)])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ")
    assert "rates.json: sha256 does not match model.json" in lines[0]
    assert "Traceback" not in result.output


def test_evaluate_score_on_a_folder_with_a_planted_pickle_exits_2_without_running_it(
        compartment_dir):
    marker = plant(compartment_dir / "model.joblib")
    result = CliRunner().invoke(app, ["evaluate", "score", str(compartment_dir), "--data",
                                      "sample"])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "holds model.joblib, a pickle" in lines[0]
    assert not marker.exists()
