"""The VGGish front end against values derived independently of it: the frame and patch count
formulas, the HTK mel matrix computed element by element, scipy's STFT without centring, and
where pure tones land."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.signal import get_window, stft

from aerosafe_daq.audio.frontend import FrontEnd, hz_to_mel, periodic_hann

FE = FrontEnd()


def tone(freq_hz: float, seconds: float = 1.0, rate: int = 16000, amp: float = 0.5):
    t = np.arange(int(seconds * rate)) / rate
    return amp * np.sin(2 * np.pi * freq_hz * t)


def band_centre_hz(i: int) -> float:
    lo, hi = 1127 * math.log(1 + 125 / 700), 1127 * math.log(1 + 7500 / 700)
    mel = lo + (hi - lo) * (i + 1) / 65
    return 700 * (math.exp(mel / 1127) - 1)


def test_frame_count_is_one_plus_samples_minus_window_over_hop():
    for n in (0, 399, 400, 559, 560, 15600, 16000, 160000):
        expected = 0 if n < 400 else 1 + (n - 400) // 160
        assert FE.n_frames(n) == expected
        assert FE.log_mel(np.zeros(n)).shape == (expected, 64)


def test_one_patch_is_15600_samples_and_ten_seconds_make_ten():
    assert FE.patch_samples == 15600 and FE.patch_s == pytest.approx(0.96)
    assert FE.patches(np.zeros(15599)).shape == (0, 96, 64)
    assert FE.patches(np.zeros(15600)).shape == (1, 96, 64)
    assert FE.patches(np.zeros(160000)).shape == (10, 96, 64)  # 998 frames


def test_window_is_the_periodic_hann():
    assert np.allclose(periodic_hann(400), get_window("hann", 400, fftbins=True))
    assert periodic_hann(400)[0] == 0.0 and periodic_hann(400)[200] == pytest.approx(1.0)


def test_mel_matrix_matches_htk_triangles_computed_one_by_one():
    matrix = FE.mel_matrix()
    assert matrix.shape == (257, 64)
    lo, hi = 1127 * math.log(1 + 125 / 700), 1127 * math.log(1 + 7500 / 700)
    edges = [lo + (hi - lo) * k / 65 for k in range(66)]
    for b in range(1, 257, 7):
        mel = 1127 * math.log(1 + (b * 8000 / 256) / 700)
        for i in range(0, 64, 5):
            left, centre, right = edges[i], edges[i + 1], edges[i + 2]
            w = max(0.0, min((mel - left) / (centre - left), (right - mel) / (right - centre)))
            assert matrix[b, i] == pytest.approx(w, abs=1e-12)
    assert not matrix[0].any()  # no DC
    freqs = np.linspace(0, 8000, 257)
    assert not matrix[freqs < 125].any() and not matrix[freqs > 7500].any()


def test_hz_to_mel_is_htk():
    assert hz_to_mel(700.0) == pytest.approx(1127 * math.log(2))
    assert hz_to_mel(1000.0) == pytest.approx(1000.0, abs=0.1)  # the scale's anchor


def test_log_mel_equals_uncentred_scipy_stft_magnitude_times_mel_matrix():
    rng = np.random.default_rng(0)
    x = rng.standard_normal(16000) * 0.1
    window = periodic_hann(400)
    _, _, z = stft(x, window=window, nperseg=400, noverlap=240, nfft=512, boundary=None,
                   padded=False, detrend=False)
    magnitude = np.abs(z).T * window.sum()  # scipy scales by 1 / sum(window)
    expected = np.log(magnitude @ FE.mel_matrix() + 0.01)
    assert np.allclose(FE.log_mel(x), expected, atol=1e-4)


def test_silence_is_log_of_the_offset():
    assert np.allclose(FE.log_mel(np.zeros(4000)), math.log(0.01))


@pytest.mark.parametrize("freq_hz", [300.0, 1000.0, 2500.0, 6000.0])
def test_a_pure_tone_lands_in_the_band_centred_on_it(freq_hz):
    band = int(np.argmax(FE.log_mel(tone(freq_hz)).mean(axis=0)))
    nearest = min(range(64), key=lambda i: abs(band_centre_hz(i) - freq_hz))
    assert abs(band - nearest) <= 1


def test_magnitude_not_power_a_tone_at_twice_the_amplitude_adds_log_two():
    quiet, loud = (FE.log_mel(tone(1000.0, amp=a)).mean(axis=0) for a in (0.25, 0.5))
    band = int(np.argmax(loud))
    assert loud[band] - quiet[band] == pytest.approx(math.log(2), abs=0.01)


def test_other_rates_and_channels_are_resampled_and_averaged():
    at_16k = FE.log_mel(tone(1000.0))
    at_48k = FE.log_mel(tone(1000.0, rate=48000), 48000)
    assert at_48k.shape == at_16k.shape
    assert int(np.argmax(at_48k.mean(0))) == int(np.argmax(at_16k.mean(0)))
    stereo = np.stack([tone(1000.0), tone(1000.0)], axis=1)
    assert np.allclose(FE.log_mel(stereo), at_16k)
    ints = (tone(1000.0) * 32768).astype(np.int16)  # quantization changes only the floor
    loud = at_16k.mean(axis=0) > 0
    assert np.allclose(FE.log_mel(ints)[:, loud], at_16k[:, loud], atol=1e-3)


def test_parameters_round_trip():
    assert FrontEnd.from_dict(FE.to_dict()) == FE
