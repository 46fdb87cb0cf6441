"""The YAMNet cough detector's rules, each checked where its answer follows from the
construction: the room backgrounds it trains on, how many windows training sees, training
being seeded, what ``alpha`` means, the head's arithmetic and the two paths' combination,
resampling, a chosen threshold, the recall recorded, and run folders saved and read back.

YAMNet itself is replaced here by a stand-in network whose embedding of a patch is known (a
few summary numbers of the log-mel patch, the rest zero) and whose ``Cough`` logit is set, so
every test is fast and every score can be worked out by hand. The real network is checked in
``test_yamnet.py`` and a real trained model in ``test_cough_pretrained.py``."""

from __future__ import annotations

import json

import numpy as np
import pytest
import soundfile as sf

pytest.importorskip("sklearn")

from aerosafe_daq.audio import pretrained  # noqa: E402
from aerosafe_daq.audio.pretrained import (  # noqa: E402
    Recording,
    YamnetCoughDetector,
    backgrounds,
    choose_threshold,
    load_detector,
)
from aerosafe_daq.audio.synth import Clip, _colored_noise  # noqa: E402
from aerosafe_daq.audio.yamnet_model import COUGH_CLASS, YAMNET_FRONTEND  # noqa: E402

# a training set under the head's minibatch of 256 is one batch; scikit-learn says so
pytestmark = pytest.mark.filterwarnings("ignore:Got `batch_size`:UserWarning")

FS = 16000
N = YAMNET_FRONTEND.patch_samples  # 15,600 samples: one 0.96 s window


def sigmoid(z: float) -> float:
    return float(1.0 / (1.0 + np.exp(-z)))


class FakeYamnet:
    """Stands in for YAMNet: a patch's embedding is its first value (``[0, 0]``), its mean,
    its spread and its high-minus-low band contrast, the other 1,020 values zero; the Cough
    logit is ``cough_logit`` for every patch. Every batch it is given is kept in ``seen``."""

    def __init__(self, cough_logit: float = -30.0):
        self.cough_logit = cough_logit
        self.seen: list[np.ndarray] = []

    def run(self, patches):
        p = np.asarray(patches, np.float32)
        self.seen.append(p)
        emb = np.zeros((len(p), 1024), np.float32)
        if len(p):
            emb[:, 0] = p[:, 0, 0]
            emb[:, 1] = p.mean(axis=(1, 2))
            emb[:, 2] = p.std(axis=(1, 2))
            emb[:, 3] = p[:, :, 32:].mean(axis=(1, 2)) - p[:, :, :32].mean(axis=(1, 2))
        logits = np.zeros((len(p), 521), np.float32)
        logits[:, COUGH_CLASS] = self.cough_logit
        return emb, logits


@pytest.fixture
def fake(monkeypatch):
    net = FakeYamnet()
    monkeypatch.setattr(pretrained, "shared_yamnet", lambda threads=1: net)
    return net


def write_clips(folder, seed: int = 0) -> list[Clip]:
    """Three cough clips (a decaying noise burst), three steady noises and two knocks, 1 s
    each, one source per clip."""
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    t = np.arange(FS) / FS
    clips = []
    for _ in range(3):
        x = rng.normal(0, 1e-3, FS)
        x[4000:] += 0.4 * rng.standard_normal(FS - 4000) * np.exp(-t[:FS - 4000] / 0.08)
        clips.append(("cough", "cough", x))
    for _ in range(3):
        clips.append(("other", "noise", 0.05 * _colored_noise(rng, FS, 1.0)))
    for _ in range(2):
        x = rng.normal(0, 1e-3, FS)
        x[6000:6400] += 0.5 * np.sin(2 * np.pi * 300 * t[:400])
        clips.append(("other", "transient", x))
    out = []
    for i, (label, kind, x) in enumerate(clips):
        path = folder / f"{kind}-{i}.wav"
        sf.write(path, x, FS)
        out.append(Clip(path, label, kind, f"{kind}{i}"))
    return out


def hand_made(threshold: float = 0.5) -> YamnetCoughDetector:
    """A detector whose head is set by hand: standardize dimension 0 as ``(e - 1) / 2``, two
    ReLU units ``relu(z)`` and ``relu(-z)``, logit ``unit1 - 2 * unit2``."""
    model = YamnetCoughDetector(threshold=threshold)
    model.mean_, model.scale_ = np.zeros(1024), np.ones(1024)
    model.mean_[0], model.scale_[0] = 1.0, 2.0
    w1 = np.zeros((1024, 2), np.float32)
    w1[0] = [1.0, -1.0]
    model.layers_ = [(w1, np.zeros(2, np.float32)),
                     (np.array([[1.0], [-2.0]], np.float32), np.zeros(1, np.float32))]
    model.head_shift_ = model.prior_shift_ = 0.0
    model.windows_, model.validation_, model.train_sources_, model.negatives_ = {}, {}, [], []
    return model


def patches_with_first_value(values) -> np.ndarray:
    p = np.zeros((len(values), 96, 64), np.float32)
    p[:, 0, 0] = values
    return p


# ---- the room backgrounds --------------------------------------------------------------
def test_backgrounds_are_silence_the_sims_quiet_room_hum_and_level_steps():
    """``backgrounds(rng, count, n)``: digital silence and a 1e-4 constant first; then, by
    ``i % 4``, coloured noise, the sim's quiet room (white, mean 0, rms 30 int16 counts),
    noise plus mains hum (50, 60, 100 or 120 Hz) and noise jumping 10-30 dB at a sample
    between n/8 and 7n/8."""
    n = 20000  # 1.25 s: a tone's frequency resolves to 0.8 Hz
    rng = np.random.default_rng(3)
    out = backgrounds(rng, 80, n)
    assert len(out) == 82 and all(len(x) == n for x in out)
    assert not out[0].any() and np.all(out[1] == 1e-4)
    t = np.arange(n) / FS
    freqs = np.arange(40, 131)  # integer Hz: the mains frequencies and their neighbours
    basis = np.exp(-2j * np.pi * freqs[:, None] * t[None, :])
    for i, x in enumerate(out[2:]):
        kind = i % 4
        if kind == 1:  # white noise of 30 counts: std 30/32768, mean 0 (within 3 std errors)
            assert np.std(x) == pytest.approx(30 / 32768, rel=0.05), i
            assert abs(np.mean(x)) < 3 * 30 / 32768 / np.sqrt(n), i
        elif kind == 2:  # the tone of amplitude `level` outweighs the noise at its frequency
            tone = freqs[np.argmax(np.abs(basis @ x))]
            assert tone in (50, 60, 100, 120), (i, tone)
        elif kind == 3:
            # the step scales everything after it: the first n/8 samples keep the noise's
            # level, the last n/8 are 10-30 dB louder (compared on first differences, which
            # are stationary for white, pink and brown noise alike)
            d = np.diff(x)
            gain_db = 20 * np.log10(np.std(d[-n // 8:]) / np.std(d[:n // 8 - 1]))
            assert 9.0 <= gain_db <= 31.0, (i, gain_db)


# ---- what training sees ----------------------------------------------------------------
def test_training_sees_each_window_its_number_of_times_and_reports_its_progress(tmp_path,
                                                                                 fake):
    """Coughs ``copies`` (8) times, non-coughs ``copies // 4`` (2) times, the 162 room
    backgrounds once, and every 0.24 s window of the 25 s recording (cut in 10 s pieces):
    ceil(25 / 0.24) = 105 windows. ``gain_db=0`` is a gain of 10 ** (0 / 20) = 1: the
    recording's first window (its first 0.96 s) is shown to the network as it is. Progress
    is ``(done, total, what)`` in whole numbers: the clip windows (3 x 8 + 5 x 2 + 162 = 196)
    end at 196 of 196, the 3 pieces of real audio at 3 of 3."""
    clips = write_clips(tmp_path / "clips")
    speech = np.random.default_rng(5).normal(0, 0.05, 25 * FS)
    calls = []
    model = YamnetCoughDetector(copies=8, hidden=4, gain_db=0.0).fit(
        clips, negatives=[Recording("speech", speech)],
        progress=lambda done, total, what: calls.append((done, total, what)))
    assert model.windows_ == {"cough": 3 * 8, "other": 5 * 2 + 162 + 105}
    assert model.negatives_ == ["speech"]
    assert model.train_sources_ == sorted(c.source for c in clips)
    first = YAMNET_FRONTEND.patches(speech[:N])[0]
    assert any(np.allclose(p, first, atol=1e-5) for batch in fake.seen for p in batch)
    for done, total, what in calls:
        assert isinstance(done, int) and isinstance(total, int), (done, total, what)
        assert 0 <= done <= total, (done, total, what)
    last = {what: (done, total) for done, total, what in calls}
    assert last["clip windows"] == (196, 196)
    assert last["real non-cough audio (10 s pieces)"] == (3, 3)
    # the standardization is per embedding value: 1,024 means and 1,024 positive scales,
    # a value that never varies (most of the stand-in's) included
    assert model.mean_.shape == model.scale_.shape == (1024,)
    assert np.all(model.scale_ > 0)


def test_validation_records_its_threshold_hours_and_recall_and_the_run_folder_keeps_them(
        tmp_path, monkeypatch):
    """The stand-in's Cough logit is +10 on every window, so every validation cough scores
    at least sigmoid(10) ~ 0.99995; the validation recording is digital silence, which never
    starts a sound: no false alarm at any threshold, so both paths and the combined score
    keep the 0.5 floor, and all coughs are called: recall 1. Saved and loaded, the model
    scores a recording as before."""
    net = FakeYamnet(cough_logit=10.0)
    monkeypatch.setattr(pretrained, "shared_yamnet", lambda threads=1: net)
    clips = write_clips(tmp_path / "clips")
    val = write_clips(tmp_path / "val", seed=1)
    model = YamnetCoughDetector(copies=4, hidden=4).fit(
        clips, validation=val, validation_negatives=[Recording("quiet", np.zeros(20 * FS))])
    v = model.validation_
    assert model.threshold == v["threshold"] == 0.5
    assert model.head_shift_ == model.prior_shift_ == 0.0
    assert v["hours"] == {"quiet": pytest.approx(20 / 3600)}
    assert v["recall"] == 1.0 and v["clips"] == len(val)
    back = load_detector(model.save(tmp_path / "run"))
    assert back.validation_ == v and back.threshold == 0.5
    net.cough_logit = -30.0  # the head's score only
    x = np.random.default_rng(1).normal(0, 0.05, 3 * FS)
    np.testing.assert_allclose(back.scores(x)[1], model.scores(x)[1], rtol=1e-6)


# ---- the head ----------------------------------------------------------------------------
def test_the_head_is_seeded_and_ranks_separable_coughs_first():
    """Embeddings whose first 8 values are +1 +- 0.3 for coughs and -1 +- 0.3 for the rest
    (16 values): the head ranks every cough above every non-cough (trained on inverted
    labels, every non-cough above), and the same seed gives the same weights."""
    rng = np.random.default_rng(0)
    y = np.array([1] * 128 + [0] * 384)
    z = rng.normal(0, 0.3, (len(y), 16))
    z[:, :8] += np.where(y == 1, 1.0, -1.0)[:, None]
    weight = np.where(y == 1, 3.0, 1.0)
    head = YamnetCoughDetector(hidden=16, seed=2)
    a, b = head._fit_head(z, y, weight), head._fit_head(z, y, weight)
    for (wa, ba), (wb, bb) in zip(a, b, strict=True):
        np.testing.assert_array_equal(wa, wb)
        np.testing.assert_array_equal(ba, bb)
    logit = pretrained._forward(a, z)
    assert logit[y == 1].min() > logit[y == 0].max()
    inverted = pretrained._forward(head._fit_head(z, 1 - y, weight), z)
    assert inverted[y == 1].max() < inverted[y == 0].min()


def solve_logistic_weight(total_weight: float, c: float) -> float:
    """The weight ``w`` of a 1-D logistic regression on ``z = +1`` (coughs) and ``z = -1``
    (the rest) with the classes' weights balanced: the intercept is 0 by symmetry, and
    setting the gradient of ``w**2 / 2 + C * sum(s_i * log(1 + exp(-w)))`` to zero gives
    ``w = C * S * sigmoid(-w)``; bisect it."""
    lo, hi = 0.0, c * total_weight
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if mid < c * total_weight * sigmoid(-mid) else (lo, mid)
    return 0.5 * (lo + hi)


def test_a_logistic_head_takes_alpha_as_its_l2_strength_and_weights_of_mean_one():
    """``hidden=0``: scikit-learn's logistic regression with ``C = 1 / alpha``, the sample
    weights scaled to mean 1 (so ``alpha`` means the same whatever the class balance). 10
    coughs weighing 3 and 30 others weighing 1: mean 1.5, so S = 40 after scaling; alpha 4:
    w = (40 / 4) sigmoid(-w)."""
    y = np.array([1] * 10 + [0] * 30)
    z = np.where(y == 1, 1.0, -1.0)[:, None]
    weight = np.where(y == 1, 3.0, 1.0)
    [(w, b)] = YamnetCoughDetector(hidden=0, alpha=4.0)._fit_head(z, y, weight)
    assert float(w[0, 0]) == pytest.approx(solve_logistic_weight(40.0, 1 / 4.0), rel=2e-3)
    assert abs(float(b[0])) < 1e-3


def test_the_head_is_relu_layers_on_the_standardized_embedding(fake):
    """Embeddings 5, -2 and 1 standardize to z = 2, -1.5 and 0; the ReLU units
    (relu(z), relu(-z)) give logits 2, -3 and 0. The Cough logit is -30, so the larger of
    the two probabilities is the head's."""
    model = hand_made()
    scores = model.predict_patches(patches_with_first_value([5.0, -2.0, 1.0]))
    np.testing.assert_allclose(scores, [sigmoid(2.0), sigmoid(-3.0), 0.5], rtol=1e-6)
    assert np.all((scores >= 0) & (scores <= 1))


def test_a_score_is_the_larger_of_the_two_shifted_probabilities(fake):
    """Head logit -3 (embedding -2); YAMNet's Cough logit 1. The shifts add to each logit."""
    fake.cough_logit = 1.0
    model = hand_made()
    p = patches_with_first_value([-2.0])
    assert model.predict_patches(p)[0] == pytest.approx(sigmoid(1.0))  # YAMNet's is larger
    model.prior_shift_ = -5.0  # 1 - 5 = -4 < -3: the head's is larger now
    assert model.predict_patches(p)[0] == pytest.approx(sigmoid(-3.0))
    model.head_shift_ = np.log(3.0)
    assert model.predict_patches(p)[0] == pytest.approx(sigmoid(-3.0 + np.log(3.0)))
    model.prior, model.prior_shift_ = False, 0.0  # no prior: the head's alone
    assert model.predict_patches(p)[0] == pytest.approx(sigmoid(-3.0 + np.log(3.0)))


# ---- recordings at other rates ---------------------------------------------------------
def test_a_48_khz_recording_is_resampled_before_windows_and_events(fake):
    """3 s at 48 kHz is 48,000 samples at 16 kHz: ceil(3 / 0.24) = 13 windows, 0.24 s
    apart; a burst 1 s in is one event at 1 s (to a 10 ms frame) whatever the rate."""
    fake.cough_logit = 10.0  # every window is a cough: the event is where the sound starts
    model = hand_made()
    rng = np.random.default_rng(0)
    x = rng.normal(0, 1e-3, 3 * 48000)
    t = np.arange(int(0.3 * 48000)) / 48000
    x[48000:48000 + len(t)] += 0.4 * rng.standard_normal(len(t)) * np.exp(-t / 0.06)
    starts, scores = model.scores(x, 48000)
    np.testing.assert_allclose(starts, 0.24 * np.arange(13))
    assert len(scores) == 13
    found = model.detect(x, 48000)
    assert len(found) == 1 and abs(found[0].t_s - 1.0) <= 0.015, found


# ---- thresholds for any detector -------------------------------------------------------
class Scored:
    """A detector with given window scores: 0.8 on the windows that hold a burst at 2 s,
    0.3 elsewhere."""

    frontend = YAMNET_FRONTEND

    def scores(self, audio):
        starts = np.arange(0, len(audio) / FS, 0.24)
        s = np.where((starts <= 2.0) & (starts + 0.96 >= 2.2), 0.8, 0.3)
        return starts, s


def test_choose_threshold_holds_any_detector_to_the_false_alarm_rate_asked():
    """One false alarm in 5 s is 720 per hour: over a 1/h target the threshold rises just
    above it (0.8); a target of a million per hour lets it fire and keeps the 0.5 floor."""
    rng = np.random.default_rng(0)
    x = rng.normal(0, 1e-3, 5 * FS)
    x[2 * FS:2 * FS + 2000] += rng.normal(0, 0.3, 2000)
    street = [Recording("street", x)]
    assert 0.8 < choose_threshold(Scored(), street) < 0.8 + 1e-9
    assert choose_threshold(Scored(), street, target_fa_per_h=1e6) == 0.5


# ---- run folders -----------------------------------------------------------------------
def test_a_run_folder_is_made_with_its_parents_and_keeps_what_the_model_knows(tmp_path,
                                                                               fake):
    model = hand_made(threshold=0.8)
    model.head_shift_, model.prior_shift_ = 0.7, -0.3
    model.windows_ = {"cough": 3, "other": 5}
    model.validation_ = {"threshold": 0.8, "hours": {"speech": 0.5}, "recall": 0.9}
    model.train_sources_, model.negatives_ = ["p01", "p02"], ["speech"]
    run = model.save(tmp_path / "runs" / "cough" / "1")  # none of these folders exist yet
    back = load_detector(run)
    assert back.threshold == 0.8 and back.get_params() == model.get_params()
    assert (back.head_shift_, back.prior_shift_) == (0.7, -0.3)
    assert back.windows_ == model.windows_ and back.validation_ == model.validation_
    assert back.train_sources_ == ["p01", "p02"] and back.negatives_ == ["speech"]
    p = patches_with_first_value([5.0, -2.0, 1.0])
    np.testing.assert_allclose(back.predict_patches(p), model.predict_patches(p))


def test_a_model_json_without_the_training_record_still_loads_with_empty_ones(tmp_path):
    """windows, validation, train_sources and negatives are a record of the training, not
    the model: a model.json without them loads (their sha256 does not cover model.json)."""
    run = hand_made().save(tmp_path / "run")
    meta = json.loads((run / "model.json").read_text())
    for key in ("windows", "validation", "train_sources", "negatives"):
        del meta[key]
    (run / "model.json").write_text(json.dumps(meta))
    back = load_detector(run)
    assert back.windows_ == {} and back.validation_ == {}
    assert back.train_sources_ == [] and back.negatives_ == []
