"""The default cough detector (YAMNet embedding + head): no cough without a cough, coughs found
at their onsets, thresholds chosen on validation audio, run folders, and ``aerosafe cough
detect`` over many files. A small model is trained once here on synthetic clips and
synthetic room sounds (no network)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import soundfile as sf
from typer.testing import CliRunner

pytest.importorskip("onnxruntime")
pytest.importorskip("sklearn")

from aerosafe_daq.audio import synth  # noqa: E402
from aerosafe_daq.audio.classifier import split_by_source  # noqa: E402
from aerosafe_daq.audio.pretrained import (  # noqa: E402
    Recording,
    YamnetCoughDetector,
    load_detector,
    lowest_clean,
)
from aerosafe_daq.cli import app  # noqa: E402
from aerosafe_daq.models.base import ModelError  # noqa: E402

FS = 16000


def room_sounds(seed: int, seconds: float = 30.0) -> list[Recording]:
    """Non-cough recordings made here: babble, knocks and beeps, a hospital room."""
    rng = np.random.default_rng(seed)
    n = int(seconds * FS)
    babble = synth._babble(rng, seconds)[:n] * 0.3
    knocks = np.concatenate(synth._transient_source(rng, int(seconds)))
    room = np.concatenate(synth._noise_source(rng, int(seconds)))
    return [Recording("babble", babble), Recording("knocks", knocks), Recording("room", room)]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    folder = tmp_path_factory.mktemp("clips")
    clips = synth.synthesize(folder, n_sources=6, clips_per_source=6, seed=0, speech=False)
    train, held = split_by_source(clips, 0.34, seed=0)
    return folder, train, held


@pytest.fixture(scope="module")
def model(data):
    _, train, _ = data
    fit, val = split_by_source(train, 0.25, seed=1)
    return YamnetCoughDetector(copies=2, seed=0).fit(
        fit, negatives=room_sounds(1), validation=val, validation_negatives=room_sounds(2))


def test_no_cough_without_a_cough(model):
    """Silence, the sim's quiet room, steady noise at any level, hum and level changes give
    no event."""
    rng = np.random.default_rng(7)
    n = 8 * FS
    t = np.arange(n) / FS
    cases = {
        "digital silence": np.zeros(n),
        "sim background (30 int16 counts)": rng.normal(0, 30 / 32768, n),
        "pink noise at -40 dBFS": synth._colored_noise(rng, n, 1.0) * 0.01,
        "white noise at -10 dBFS": rng.normal(0, 0.3, n),
        "mains hum": 0.2 * np.sin(2 * np.pi * 50 * t) + rng.normal(0, 1e-3, n),
    }
    steps = rng.normal(0, 0.003, n)
    for k in range(1, 4):  # +12 dB every 2 s
        steps[k * 2 * FS:] *= 4
    cases["level steps"] = steps
    for name, x in cases.items():
        assert model.detect(x) == [], name


def test_coughs_are_found_at_their_onsets(data, model):
    _, _, held = data
    rng = np.random.default_rng(3)
    x = rng.normal(0, 0.002, 9 * FS)
    onsets = [1.0, 4.0, 7.0]
    sources = [c for c in held if c.is_cough][:3]
    for at, clip in zip(onsets, sources, strict=True):
        a, _ = sf.read(clip.path)
        lead = int(np.argmax(np.abs(a) > 0.05 * np.abs(a).max()))  # the clip's own onset
        x[int(at * FS):int(at * FS) + len(a) - lead] += a[lead:]
    found = model.detect(x)
    hits = [min(found, key=lambda e: abs(e.t_s - at)) for at in onsets]
    assert sum(abs(e.t_s - at) < 0.05 for e, at in zip(hits, onsets, strict=True)) >= 2
    # nothing outside the clips, and at most two events per clip (a clip is one cough or a
    # bout of two)
    per_clip = [sum(at <= e.t_s < at + 1.0 for e in found) for at in onsets]
    assert sum(per_clip) == len(found) and max(per_clip) <= 2


def test_held_out_coughs_score_above_held_out_non_coughs(data, model):
    """Skill, on sources the model never saw: the chance that a cough outscores a non-cough
    (the Mann-Whitney AUC) is high, and at its own threshold it calls most coughs and few
    non-coughs. Inverted training labels, or a head that ignores its input, fail here."""
    from aerosafe_daq.audio.classifier import load_clip

    _, _, held = data
    scores = model.predict_windows([load_clip(c) for c in held])
    is_cough = np.array([c.is_cough for c in held])
    assert 3 <= is_cough.sum() <= len(held) - 3
    pos, neg = scores[is_cough], scores[~is_cough]
    auc = ((pos[:, None] > neg[None, :]).mean() + 0.5 * (pos[:, None] == neg[None, :]).mean())
    assert auc >= 0.9, auc
    called = scores >= model.threshold
    assert called[is_cough].mean() >= 0.7 and called[~is_cough].mean() <= 0.2


def test_thresholds_are_chosen_on_validation_and_never_below_half(model):
    v = model.validation_
    assert model.threshold >= 0.5 and v["threshold"] == model.threshold
    assert set(v["hours"]) == {"babble", "knocks", "room"}
    assert v["hours"]["babble"] == pytest.approx(30 / 3600)
    assert 0.0 <= v["recall"] <= 1.0 and v["clips"] > 0


def test_lowest_clean_threshold_is_just_above_the_loudest_false_alarm():
    rng = np.random.default_rng(0)
    x = rng.normal(0, 1e-3, 5 * FS)
    x[2 * FS:2 * FS + 2000] += rng.normal(0, 0.3, 2000)  # one burst at 2 s
    starts = np.arange(0, 5, 0.24)
    scores = np.full(len(starts), 0.3)
    holds = (starts <= 2.0) & (starts + 0.96 >= 2.2)
    scores[holds] = 0.8
    r = Recording("street", x)
    quiet = (Recording("speech", rng.normal(0, 1e-3, 5 * FS)), np.full(len(starts), 0.9), starts)
    t = lowest_clean([quiet, (r, scores, starts)], 0.96)
    assert 0.8 < t < 0.8 + 1e-9  # 1 event in 5 s is 720 per hour: no source may fire
    scores[holds] = 0.3  # nothing fires: the floor
    assert lowest_clean([(r, scores, starts)], 0.96) == 0.5


def test_run_folder_round_trip_and_errors(tmp_path, model):
    run = model.save(tmp_path / "run")
    back = load_detector(run)
    x = np.random.default_rng(1).normal(0, 0.05, 3 * FS)
    assert np.allclose(back.scores(x)[1], model.scores(x)[1])
    assert back.threshold == model.threshold and back.kind == "yamnet"
    (run / "head.npz").write_bytes(b"not numpy")
    with pytest.raises(ModelError, match="head.npz"):
        load_detector(run)
    meta = json.loads((run / "model.json").read_text())
    (run / "model.json").write_text(json.dumps({**meta, "format": "something-else/9"}))
    with pytest.raises(ModelError, match="something-else/9"):
        load_detector(run)
    with pytest.raises(ModelError, match="not a cough model"):
        load_detector(tmp_path / "nothing")


def test_cough_detect_takes_many_files_and_prints_json_lines(tmp_path, data, model):
    run = model.save(tmp_path / "run")
    rng = np.random.default_rng(2)
    quiet = tmp_path / "quiet.wav"
    sf.write(quiet, rng.normal(0, 1e-3, 3 * 48000), 48000)  # 48 kHz: resampled
    cough = tmp_path / "cough.wav"
    x = rng.normal(0, 0.002, 4 * FS)
    a, _ = sf.read([c for c in data[2] if c.is_cough][0].path)
    x[FS:FS + len(a)] += a
    sf.write(cough, x, FS)
    result = CliRunner().invoke(app, ["cough", "detect", str(quiet), str(tmp_path / "gone.wav"),
                                      str(cough), "--model", str(run), "--json"])
    assert result.exit_code == 1  # one file could not be read; the others were done
    lines = [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]
    assert [row["path"] for row in lines] == [str(quiet), str(cough)]
    assert lines[0] == {"path": str(quiet), "duration_s": 3.0, "detections": []}
    assert lines[1]["duration_s"] == 4.0
    # at the model's own threshold (not --threshold 0): the cough is found at its onset, the
    # clip's first sample over 5 % of its peak, 1 s in
    onset = 1.0 + int(np.argmax(np.abs(a) > 0.05 * np.abs(a).max())) / FS
    found = lines[1]["detections"]
    assert found and any(abs(d["t_s"] - onset) < 0.05 for d in found), (onset, found)
    for d in found:
        assert set(d) == {"t_s", "end_s", "confidence", "cell"} and d["t_s"] < d["end_s"]
        assert d["confidence"] >= model.threshold
    assert "gone.wav: no such file" in result.stderr


def test_a_model_without_onnxruntime_says_how_to_install(monkeypatch):
    import builtins

    real_import = builtins.__import__

    def no_ort(name, *args, **kw):
        if name == "onnxruntime":
            raise ImportError(name)
        return real_import(name, *args, **kw)

    monkeypatch.setattr(builtins, "__import__", no_ort)
    from aerosafe_daq.audio.yamnet_model import YAMNet

    with pytest.raises(ModelError, match=r"aerosafe-daq\[cough\]"):
        YAMNet()


def test_a_threshold_validation_raised_gets_the_margin_and_the_floor_does_not():
    model = YamnetCoughDetector(margin=1.0)
    assert model._guarded(0.5) == 0.0  # the floor: validation did not raise it
    assert model._guarded(0.9) == pytest.approx(np.log(9.0) + 1.0)
