"""``aerosafe cough synth | train | evaluate | detect`` end to end on a small synthetic clip
folder with the tiny configuration (the default YAMNet model, and the CNN baseline), and their
one-line errors. Real audio is not fetched: a local file stands in for it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from typer.testing import CliRunner

from aerosafe_daq.cli import app

pytest.importorskip("onnxruntime")
pytest.importorskip("sklearn")


def invoke(*args: str):
    return CliRunner().invoke(app, list(args))


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("cough")
    result = invoke("cough", "synth", "--out", str(root / "clips"), "--sources", "2",
                    "--clips", "3")
    assert result.exit_code == 0, result.output
    noise = np.random.default_rng(0).standard_normal(16000 * 5).astype(np.float32) * 0.05
    sf.write(root / "room.wav", noise, 16000)
    return root


@pytest.fixture(scope="module")
def run(folder) -> Path:
    out = folder / "run"
    result = invoke("cough", "train", "--data", str(folder / "clips"), "--out", str(out),
                    "--config", "tiny", "--holdout", "0.5", "--negatives",
                    str(folder / "room.wav"))
    assert result.exit_code == 0, result.output
    return out


def test_synth_writes_the_documented_layout(folder):
    lines = (folder / "clips" / "clips.csv").read_text().splitlines()
    assert lines[0] == "path,label,kind,source" and len(lines) == 1 + 4 * 2 * 3


def test_train_writes_a_run_folder_with_the_front_end(run):
    meta = json.loads((run / "model.json").read_text())
    assert meta["format"] == "aerosafe-cough-yamnet/1" and (run / "head.npz").exists()
    # YAMNet's front end: log(mel + 0.001), patches every 48 frames
    assert meta["frontend"]["log_offset"] == 0.001 and meta["frontend"]["patch_hop_frames"] == 48
    assert meta["negatives"] == ["room.wav"] and meta["params"]["hop_s"] == 0.24


def test_the_cnn_baseline_trains_too(folder):
    pytest.importorskip("torch")
    out = folder / "cnn"
    result = invoke("cough", "train", "--model", "cnn", "--data", str(folder / "clips"), "--out",
                    str(out), "--config", "tiny", "--holdout", "0.5", "--negatives",
                    str(folder / "room.wav"))
    assert result.exit_code == 0, result.output
    meta = json.loads((out / "model.json").read_text())
    assert meta["format"] == "aerosafe-cough-cnn/1" and (out / "weights.pt").exists()
    result = invoke("cough", "detect", str(folder / "room.wav"), "--model", str(out), "--json")
    assert result.exit_code == 0 and json.loads(result.stdout)["detections"] == []


def test_evaluate_json_has_table_one_and_false_alarms_by_source(run, folder):
    result = invoke("cough", "evaluate", "--model", str(run), "--data", str(folder / "clips"),
                    "--negatives", str(folder / "room.wav"), "--no-coughs", "--json")
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert list(out["conditions"]) == ["clean", "speech", "noise", "all"]
    assert set(out["conditions"]["clean"]) == {"recall", "precision", "f1"}
    # the file is all test; steady noise never gives an event
    assert out["false_alarms_per_h"] == {"room.wav": 0.0}
    assert out["false_alarm_hours"]["room.wav"] == pytest.approx(5 / 3600)
    assert out["model"] == "yamnet" and out["threshold"] == 0.5 and out["real_coughs"] == {}


def test_detect_json_lists_detections_with_a_null_cell(run, folder):
    cough = next((folder / "clips" / "clips").glob("*cough000-00.wav"))
    result = invoke("cough", "detect", str(cough), "--model", str(run), "--threshold", "0",
                    "--json")
    assert result.exit_code == 0, result.output
    line = json.loads(result.stdout)
    assert line["path"] == str(cough) and line["duration_s"] == 1.0
    found = line["detections"]
    assert 1 <= len(found) <= 2  # a clip holds one cough or a bout of two
    assert set(found[0]) == {"t_s", "end_s", "confidence", "cell"} and found[0]["cell"] is None


def test_detect_a_missing_file_is_one_line_exit_1(run):
    result = invoke("cough", "detect", "nowhere.wav", "--model", str(run))
    assert result.exit_code == 1 and "nowhere.wav: no such file" in result.stderr
    assert "Traceback" not in result.output


def test_train_on_a_folder_in_no_layout_names_the_layouts(tmp_path):
    result = invoke("cough", "train", "--data", str(tmp_path), "--out", str(tmp_path / "r"))
    assert result.exit_code == 2 and "COUGHVID" in result.output


def test_evaluate_prints_table_one(run, folder):
    result = invoke("cough", "evaluate", "--model", str(run), "--data", str(folder / "clips"),
                    "--negatives", str(folder / "room.wav"), "--no-coughs")
    assert result.exit_code == 0, result.output
    assert "Table I" in result.output and "room.wav" in result.output


def test_evaluate_on_training_sources_only_asks_for_held_out_data(run, folder):
    seen = set(json.loads((run / "model.json").read_text())["train_sources"])
    rows = (folder / "clips" / "clips.csv").read_text().splitlines()
    only = folder / "seen"
    only.mkdir(exist_ok=True)
    (only / "clips.csv").write_text("\n".join(
        [rows[0]] + ["../clips/" + r for r in rows[1:] if r.split(",")[3] in seen]) + "\n")
    result = invoke("cough", "evaluate", "--model", str(run), "--data", str(only))
    assert result.exit_code == 2 and "held-out data" in result.output


TESTBED = Path(__file__).resolve().parents[2] / "protocols" / "testbeds" / "chamber-3x3.yaml"


def _array_recording(path: Path, cell: tuple[int, int]) -> Path:
    """A 2 s 4-channel WAV of a cough rendered from ``cell``'s centre, starting at 0.2 s."""
    pytest.importorskip("pyroomacoustics")
    from aerosafe_daq.audio.render import cough_burst, cough_source_m, render_at_array
    from aerosafe_daq.protocol import load_testbed

    bed = load_testbed(TESTBED)
    audio = render_at_array(cough_burst(seed=2), cough_source_m(bed, cell), bed, seed=2)
    x = np.random.default_rng(1).normal(0, 1e-3 * np.abs(audio).max(), (4, 32000))
    n = min(audio.shape[1], 32000 - 3200)
    x[:, 3200:3200 + n] += audio[:, :n]
    sf.write(path, (x / (1.2 * np.abs(x).max())).T.astype(np.float32), 16000)
    return path


@pytest.mark.parametrize("cell", [(0, 2), (2, 0), (1, 1)])
def test_detect_with_a_testbed_gives_the_cell_of_a_4_channel_recording(run, folder, cell):
    wav = _array_recording(folder / f"array-{cell[0]}{cell[1]}.wav", cell)
    result = invoke("cough", "detect", str(wav), "--model", str(run), "--threshold", "0",
                    "--testbed", str(TESTBED), "--json")
    assert result.exit_code == 0, result.output
    found = json.loads(result.stdout)["detections"]
    # the render's sound starts at 0.2 s (its 0.05 s lead of 20 dB-down noise, then the
    # cough, within the 0.15 s one onset covers)
    assert found and found[0]["t_s"] == pytest.approx(0.2, abs=0.011)
    assert found[0]["cell"] == list(cell)


def test_detect_with_a_testbed_leaves_a_mono_file_without_a_cell(run, folder):
    cough = next((folder / "clips" / "clips").glob("*cough000-00.wav"))
    result = invoke("cough", "detect", str(cough), "--model", str(run), "--threshold", "0",
                    "--testbed", str(TESTBED), "--json")
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["detections"][0]["cell"] is None
    assert "1 channel(s), the testbed's array 4" in result.stderr


def test_detect_with_a_testbed_that_has_no_file_is_one_line_exit_2(run, folder):
    cough = next((folder / "clips" / "clips").glob("*cough000-00.wav"))
    result = invoke("cough", "detect", str(cough), "--model", str(run), "--testbed",
                    "nowhere.yaml")
    assert result.exit_code == 2 and "--testbed nowhere.yaml: no such file" in result.output
