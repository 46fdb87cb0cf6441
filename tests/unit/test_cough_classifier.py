"""The cough detector: synthetic clips, SNR mixing, leak-free splits, the CNN's size, a tiny
training run saved and loaded, detection, dataset layouts, and the real non-cough recordings."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import soundfile as sf

from aerosafe_daq.audio import classifier, datasets
from aerosafe_daq.audio.synth import cough, read_clips, synthesize
from aerosafe_daq.models.base import ModelError

pytest.importorskip("torch")


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    return synthesize(tmp_path_factory.mktemp("clips"), n_sources=2, clips_per_source=3, seed=0)


@pytest.fixture(scope="module")
def trained(clips):
    train, _ = classifier.split_by_source(clips, 0.5, seed=0)
    return classifier.CoughDetector(epochs=2, batch_size=16, seed=0).fit(train)


def test_synth_writes_labelled_one_second_clips_of_four_kinds(clips):
    folder = clips[0].path.parents[1]
    back = read_clips(folder)
    assert back == clips
    assert {c.kind for c in back} == {"cough", "speech", "noise", "transient"}
    assert {c.label for c in back} == {"cough", "other"}
    audio, rate = sf.read(back[0].path)
    assert rate == 16000 and len(audio) == 16000


def test_a_cough_lasts_what_was_asked_and_starts_explosively():
    rng = np.random.default_rng(1)
    x = cough(rng, np.array([600.0, 1500.0, 2800.0]), 150.0, 0.5, voiced=True)
    assert len(x) == 8000 and np.abs(x).max() == pytest.approx(1.0)
    assert np.abs(x[:800]).max() > 2 * np.abs(x[-1600:]).max()


def test_mix_at_snr_measures_the_signal_over_its_active_samples():
    rng = np.random.default_rng(0)
    burst = np.zeros(16000)
    burst[4000:6000] = rng.standard_normal(2000)
    noise = rng.standard_normal(16000) * 3
    mixed = classifier.mix_at_snr(burst, noise, 10.0)
    added = mixed - burst
    snr = 10 * np.log10(np.mean(burst[4000:6000] ** 2) / np.mean(added ** 2))
    assert snr == pytest.approx(10.0, abs=0.5)


def test_split_by_source_never_leaks_a_source_and_holds_out_every_kind(clips):
    train, held = classifier.split_by_source(clips, 0.5, seed=0)
    assert not {c.source for c in train} & {c.source for c in held}
    assert {c.kind for c in held} == {c.kind for c in train} == {c.kind for c in clips}
    assert len(train) + len(held) == len(clips)


def test_the_cnn_is_vggish_shaped_with_about_0_11_m_parameters():
    import torch

    net = classifier.build_net()
    assert sum(p.numel() for p in net.parameters()) == 114_402
    assert net(torch.zeros(3, 1, 96, 64)).shape == (3, 2)


def test_training_is_seeded_and_a_saved_model_predicts_the_same(trained, clips, tmp_path):
    run = trained.save(tmp_path / "run")
    meta = json.loads((run / "model.json").read_text())
    assert meta["frontend"]["n_mels"] == 64 and meta["params"]["seed"] == 0
    back = classifier.CoughDetector.load(run)
    audio = np.concatenate([classifier.load_clip(c) for c in clips[:5]])
    assert np.allclose(back.predict_proba(audio), trained.predict_proba(audio), atol=1e-6)
    train, _ = classifier.split_by_source(clips, 0.5, seed=0)
    again = classifier.CoughDetector(epochs=2, batch_size=16, seed=0).fit(train)
    assert np.allclose(again.predict_proba(audio), trained.predict_proba(audio), atol=1e-5)


def test_the_cnn_detects_events_at_onsets_and_never_in_silence(trained):
    trained.threshold = 0.0  # every window a cough
    try:
        assert trained.detect(np.zeros(16000 * 5)) == []  # nothing starts: no event
        rng = np.random.default_rng(0)
        x = rng.normal(0, 1e-3, 16000 * 5)
        for at in (1.0, 1.5, 3.2):  # a burst of two and one more
            lo = int(at * 16000)
            x[lo:lo + 3000] += rng.normal(0, 0.3, 3000) * np.exp(-np.arange(3000) / 800)
        found = trained.detect(x)
    finally:
        trained.threshold = 0.5
    assert [round(d.t_s, 2) for d in found] == [1.0, 1.5, 3.2]
    assert set(found[0].to_dict()) == {"t_s", "end_s", "confidence", "cell"}


def test_table_one_has_every_condition(trained, clips):
    _, held = classifier.split_by_source(clips, 0.5, seed=0)
    table = classifier.evaluate_conditions(trained, held)
    assert list(table) == ["clean", "speech", "noise", "all"]
    for s in table.values():
        assert set(s) == {"recall", "precision", "f1"} and 0 <= s["f1"] <= 1


def test_score_counts_the_cough_class():
    truth = np.array([True, True, False, False])
    s = classifier.score(truth, np.array([True, False, True, False]))
    assert s == {"recall": 0.5, "precision": 0.5, "f1": 0.5}


def test_an_untrained_or_foreign_run_folder_is_one_line_error(tmp_path):
    with pytest.raises(ModelError, match="not trained"):
        classifier.CoughDetector().predict_proba(np.zeros(16000))
    (tmp_path / "model.json").write_text('{"format": "other"}')
    with pytest.raises(ModelError, match="aerosafe cough train"):
        classifier.CoughDetector.load(tmp_path)


def test_without_torch_the_error_says_install_the_ml_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)
    monkeypatch.setitem(sys.modules, "torch.nn", None)
    with pytest.raises(ModelError, match=r"aerosafe-daq\[ml\]"):
        classifier.build_net()


# ---- dataset layouts (tiny synthetic fixtures) ------------------------------------------
def _wav(path, seconds=1.0):
    path.parent.mkdir(parents=True, exist_ok=True)
    sf.write(path, np.zeros(int(seconds * 16000), np.float32), 16000)


def test_esc50_layout_marks_target_24_as_cough(tmp_path):
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "esc50.csv").write_text(
        "filename,fold,target,category,esc10,src_file,take\n"
        "1-19111-A-24.wav,1,24,coughing,False,19111,A\n"
        "1-100032-A-0.wav,1,0,dog,True,100032,A\n")
    for name in ("1-19111-A-24.wav", "1-100032-A-0.wav"):
        _wav(tmp_path / "audio" / name)
    clips = datasets.read_dataset(tmp_path)
    assert [(c.label, c.source) for c in clips] == [("cough", "esc50-19111"),
                                                    ("other", "esc50-100032")]


def test_coughvid_layout_thresholds_cough_detected(tmp_path):
    (tmp_path / "metadata_compiled.csv").write_text(
        "uuid,datetime,cough_detected\naaa,x,0.95\nbbb,x,0.05\nccc,x,0.5\nddd,x,\n")
    for uuid in ("aaa", "bbb", "ccc", "ddd"):
        _wav(tmp_path / f"{uuid}.ogg".replace(".ogg", ".wav"))
        (tmp_path / f"{uuid}.json").write_text("{}")
    clips = datasets.read_dataset(tmp_path)
    assert [(c.label, c.source) for c in clips] == [("cough", "coughvid-aaa"),
                                                    ("other", "coughvid-bbb")]


def test_flusense_layout_cuts_word_tier_intervals(tmp_path):
    _wav(tmp_path / "rec1.wav", 3.0)
    (tmp_path / "rec1.TextGrid").write_text("""File type = "ooTextFile"
Object class = "TextGrid"
xmin = 0
xmax = 3
tiers? <exists>
size = 1
item []:
    item [1]:
        class = "IntervalTier"
        name = "word"
        xmin = 0
        xmax = 3
        intervals: size = 3
        intervals [1]:
            xmin = 0
            xmax = 1.2
            text = "cough"
        intervals [2]:
            xmin = 1.2
            xmax = 2
            text = ""
        intervals [3]:
            xmin = 2
            xmax = 3
            text = "speech"
""")
    clips = datasets.read_dataset(tmp_path)
    assert [(c.label, c.kind, c.start_s, c.end_s) for c in clips] == [
        ("cough", "cough", 0.0, 1.2), ("other", "speech", 2.0, 3.0)]
    assert len(classifier.load_clip(clips[0])) == int(1.2 * 16000)


def test_coswara_layout_groups_by_participant(tmp_path):
    for name in ("cough-heavy", "counting-normal", "breathing-deep"):
        _wav(tmp_path / "20200413" / "p01" / f"{name}.wav")
    (tmp_path / "combined_data.csv").write_text("id,covid_status\np01,healthy\n")
    clips = datasets.read_dataset(tmp_path)
    assert {(c.path.stem, c.label, c.kind) for c in clips} == {
        ("cough-heavy", "cough", "cough"), ("counting-normal", "other", "speech"),
        ("breathing-deep", "other", "other")}
    assert {c.source for c in clips} == {"coswara-p01"}


def test_an_unknown_folder_names_the_layouts(tmp_path):
    with pytest.raises(datasets.DatasetError, match="ESC-50, COUGHVID"):
        datasets.read_dataset(tmp_path)


# ---- false alarms by source -------------------------------------------------------------
def test_false_alarms_are_counted_per_source_and_hour(trained):
    from aerosafe_daq.audio.pretrained import Recording

    rng = np.random.default_rng(0)
    recordings = [Recording("quiet", np.zeros(10 * 16000)),
                  Recording("quiet", rng.normal(0, 1e-3, 5 * 16000)),
                  Recording("noise", rng.normal(0, 0.1, 20 * 16000))]
    out = classifier.false_alarms_by_source(trained, recordings)
    assert out["quiet"] == {"events": 0, "hours": pytest.approx(15 / 3600), "per_h": 0.0,
                            "onsets": 0}
    n = out["noise"]
    assert n["hours"] == pytest.approx(20 / 3600) and n["per_h"] == n["events"] / n["hours"]
    assert n["events"] == 0  # steady noise has no onset, whatever the CNN says


def test_crop_window_centres_pads_and_draws_inside_the_clip():
    a = np.arange(10.0)
    assert classifier.crop_window(a, 4, None).tolist() == [3.0, 4.0, 5.0, 6.0]  # centred
    assert classifier.crop_window(a[:2], 4, None).tolist() == [0.0, 1.0, 0.0, 0.0]
    rng = np.random.default_rng(0)
    for _ in range(20):
        w = classifier.crop_window(a, 4, rng)
        assert len(w) == 4 and np.all(np.diff(w) == 1) and 0 <= w[0] <= 6


def test_the_cnn_scores_held_out_coughs_above_held_out_non_coughs(tmp_path):
    """Skill on a source it never saw: the chance a cough outscores a non-cough (the
    Mann-Whitney AUC) after six epochs on three sources. Inverted training labels, or a network
    that ignores its input, fail here (the fixture above trains two epochs for speed only)."""
    clips = synthesize(tmp_path, n_sources=4, clips_per_source=4, seed=0, speech=False)
    train, held = classifier.split_by_source(clips, 0.25, seed=0)
    model = classifier.CoughDetector(epochs=6, batch_size=16, seed=0).fit(train)
    scores = model.predict_windows([classifier.load_clip(c) for c in held])
    is_cough = np.array([c.is_cough for c in held])
    assert 0 < is_cough.sum() < len(held)
    pos, neg = scores[is_cough], scores[~is_cough]
    auc = (pos[:, None] > neg[None, :]).mean() + 0.5 * (pos[:, None] == neg[None, :]).mean()
    assert auc >= 0.9, auc
