"""``aerosafe train`` and ``aerosafe evaluate`` on the shipped sample dataset, with the tiny
configuration; and their errors."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from aerosafe_daq.cli import app
from tests.conftest import REPO

SAMPLE = REPO / "datasets" / "sample"
KEYS = ["model", "residual", "mae", "mse", "rho", "mrte_s"]


@pytest.fixture(scope="module")
def data() -> Path:
    """The shipped sample dataset (its adaptation session holds the changed setups)."""
    assert any(SAMPLE.glob("*/session.json")), f"{SAMPLE} is part of the repository"
    return SAMPLE


@pytest.fixture(scope="module")
def trained(data, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("runs") / "dtr"
    result = invoke("train", "--data", str(data), "--model", "dtr", "--out", str(run))
    assert result.exit_code == 0, result.output
    return run


def invoke(*args: str):
    return CliRunner().invoke(app, list(args))


def test_train_saves_a_run_folder_that_scores_on_the_data(trained, data):
    meta = json.loads((trained / "model.json").read_text())
    assert meta["name"] == "dtr" and meta["grid"]["rows"] == 3
    assert (trained / "weights.npz").is_file() and not (trained / "model.joblib").exists()
    result = invoke("evaluate", "score", str(trained), "--data", str(data), "--json")
    assert result.exit_code == 0, result.output
    scores = json.loads(result.stdout)
    assert scores["model"] == "dtr" and scores["rho"] > 0.3


def test_train_a_hybrid_with_maml_shows_progress_and_saves_its_weights(data, tmp_path):
    run = tmp_path / "hybrid"
    result = invoke("train", "--data", str(data), "--model", "comp-gc-lstm-res", "--maml",
                    "--config", "tiny", "--out", str(run))
    assert result.exit_code == 0, result.output
    assert "training comp-gc-lstm-res" in result.stderr and "wrote" in result.stdout
    meta = json.loads((run / "model.json").read_text())
    assert meta["params"]["maml"] is True


def test_evaluate_models_json_is_exactly_the_results(data, tmp_path):
    result = invoke("evaluate", "models", "--data", str(data), "--models", "dtr,comp-lstm-res",
                    "--folds", "2", "--config", "tiny", "--json", "--out", str(tmp_path))
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert list(doc) == ["results"]
    assert [list(r) for r in doc["results"]] == [KEYS, KEYS]
    assert [r["model"] for r in doc["results"]] == ["dtr", "comp-lstm-res"]
    assert [r["residual"] for r in doc["results"]] == [False, True]
    written = json.loads((tmp_path / "table2.json").read_text())
    assert len(written["results"][0]["folds"]) == 2
    assert "| Base | ML module | Residual |" in (tmp_path / "table2.md").read_text()
    assert (tmp_path / "table2.csv").is_file()


def test_evaluate_models_prints_the_table_ii_layout(data, tmp_path):
    result = invoke("evaluate", "models", "--data", str(data), "--models", "compartment,gbr",
                    "--folds", "2", "--config", "tiny", "--out", str(tmp_path))
    assert result.exit_code == 0, result.output
    for word in ("Base", "ML module", "Residual", "MAE", "MSE", "rho", "MRTE s",
                 "Multi-compartment", "GBR", "wrote"):
        assert word in result.stdout


def test_evaluate_adaptation_gives_zero_and_two_shot_rows(data, tmp_path):
    result = invoke("evaluate", "adaptation", "--data", str(data), "--models", "comp-lstm",
                    "--config", "tiny", "--repeats", "1", "--json", "--out", str(tmp_path))
    assert result.exit_code == 0, result.output
    rows = json.loads(result.stdout)["results"]
    assert rows[0]["change"] == "-"
    assert {r["k_shot"] for r in rows[1:]} == {0, 2}
    assert (tmp_path / "table3.md").is_file()


@pytest.mark.parametrize(("args", "message"), [
    (["train", "--data", "{data}", "--model", "xgb", "--out", "{tmp}/r"],
     "error: unknown model 'xgb'; choose one of mean, condition-mean, compartment, svr, dtr"),
    (["evaluate", "models", "--data", "{data}", "--models", "dtr,nope"],
     "error: unknown model 'nope'"),
    (["train", "--data", "{tmp}/missing", "--model", "dtr", "--out", "{tmp}/r"],
     "missing: no such file or folder"),
    (["evaluate", "models", "--data", "{tmp}", "--models", "dtr"],
     "not a session folder"),
    (["train", "--data", "{data}", "--model", "dtr", "--maml", "--out", "{tmp}/r"],
     "--maml: model 'dtr' has no meta-training"),
    (["evaluate", "models", "--data", "{data}", "--config", "huge"],
     "unknown configuration 'huge'"),
    (["evaluate", "adaptation", "--data", "{data}", "--shots", "two"],
     "--shots 'two'"),
])
def test_bad_input_is_one_line_and_exit_2(args, message, data, tmp_path):
    args = [a.format(data=data, tmp=tmp_path) for a in args]
    result = invoke(*args)
    assert result.exit_code == 2, result.output
    assert message in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.output


def test_a_model_trained_for_another_grid_is_refused(trained, data, tmp_path):
    other = tmp_path / "other"
    other.mkdir()
    for f in trained.iterdir():
        (other / f.name).write_bytes(f.read_bytes())
    meta = json.loads((other / "model.json").read_text())
    meta["grid"].update(testbed="office-4x4", rows=4, cols=4)
    (other / "model.json").write_text(json.dumps(meta))
    result = invoke("evaluate", "score", str(other), "--data", str(data))
    assert result.exit_code == 2
    assert "the model was trained for testbed office-4x4 (4x4 cells)" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1


def test_a_missing_ml_extra_says_how_to_install_it(data, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "sklearn", None)
    result = invoke("train", "--data", str(data), "--model", "gbr", "--out", str(tmp_path / "r"))
    assert result.exit_code == 2
    assert "needs scikit-learn, part of the ml extra: pip install 'aerosafe-daq[ml]'" in \
        result.stderr
