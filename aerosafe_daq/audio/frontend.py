"""The VGGish front end in numpy/scipy: audio in, 96 x 64 log-mel patches out.

It reproduces the feature extraction of the published VGGish model (``vggish_input.py`` and
``mel_features.py`` of the AudioSet release) so a model trained on these patches sees what
VGGish sees: 16 kHz mono; 25 ms (400-sample) periodic Hann frames every 10 ms (160 samples),
FFT of 512 points; the *magnitude* spectrum (not power); 64 mel bands over 125-7500 Hz with
triangles linear in HTK mel (``1127 ln(1 + f/700)``) and the DC bin weighted zero;
``log(mel + 0.01)``; no centring or padding (a frame starts at sample 0); patches of 96 frames
(0.96 s) with a hop of 96 frames. librosa, torchaudio and ``torch.stft`` centre their frames
and use Hz-linear triangles by default, so they do not give the same numbers.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from fractions import Fraction
from functools import lru_cache

import numpy as np
from scipy.signal import resample_poly

SAMPLE_RATE_HZ = 16000


@dataclass(frozen=True)
class FrontEnd:
    """The front-end parameters; saved with every trained model so it is rebuilt exactly."""

    sample_rate_hz: int = SAMPLE_RATE_HZ
    window_samples: int = 400
    hop_samples: int = 160
    fft_size: int = 512
    n_mels: int = 64
    fmin_hz: float = 125.0
    fmax_hz: float = 7500.0
    log_offset: float = 0.01
    patch_frames: int = 96
    patch_hop_frames: int = 96

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> FrontEnd:
        return cls(**values)

    @property
    def patch_s(self) -> float:
        """Duration of one patch (0.96 s)."""
        return self.patch_frames * self.hop_samples / self.sample_rate_hz

    @property
    def patch_hop_s(self) -> float:
        return self.patch_hop_frames * self.hop_samples / self.sample_rate_hz

    @property
    def patch_samples(self) -> int:
        """Samples that make exactly one patch: ``(96 - 1) * 160 + 400 = 15,600``."""
        return (self.patch_frames - 1) * self.hop_samples + self.window_samples

    def n_frames(self, n_samples: int) -> int:
        """Frames of ``n_samples`` samples: ``1 + (n - 400) // 160``, 0 when shorter than one."""
        if n_samples < self.window_samples:
            return 0
        return 1 + (n_samples - self.window_samples) // self.hop_samples

    def n_patches(self, n_samples: int) -> int:
        frames = self.n_frames(n_samples)
        if frames < self.patch_frames:
            return 0
        return 1 + (frames - self.patch_frames) // self.patch_hop_frames

    def log_mel(self, audio: np.ndarray, sample_rate_hz: int | None = None) -> np.ndarray:
        """``(frames, 64)`` log-mel spectrogram of mono or ``(samples, channels)`` audio."""
        x = to_mono_16k(audio, sample_rate_hz or self.sample_rate_hz, self.sample_rate_hz)
        n = self.n_frames(len(x))
        if n == 0:
            return np.zeros((0, self.n_mels), np.float32)
        starts = np.arange(n)[:, None] * self.hop_samples
        frames = x[starts + np.arange(self.window_samples)[None, :]]
        window = periodic_hann(self.window_samples)
        magnitude = np.abs(np.fft.rfft(frames * window, n=self.fft_size, axis=1))
        mel = magnitude @ self.mel_matrix()
        return np.log(mel + self.log_offset).astype(np.float32)

    def patches(self, audio: np.ndarray, sample_rate_hz: int | None = None) -> np.ndarray:
        """``(patches, 96, 64)`` float32 patches, hop 0.96 s; patch ``i`` starts at
        ``i * patch_hop_s``. Audio shorter than one patch gives zero patches."""
        return self.frames_to_patches(self.log_mel(audio, sample_rate_hz))

    def hop_patches(self, audio: np.ndarray, hop_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(patches, starts_s)``: a patch starting every ``hop_s`` (rounded to whole
        frames) while one still starts inside the 16 kHz mono ``audio``; the end is
        zero-padded, so the tail is scored and a short recording gives one patch."""
        from .events import window_starts

        hop_frames = max(1, int(round(hop_s * self.sample_rate_hz / self.hop_samples)))
        hop = hop_frames * self.hop_samples
        count = len(window_starts(len(audio), self.sample_rate_hz, hop / self.sample_rate_hz))
        padded = np.pad(np.asarray(audio, np.float64), (0, self.patch_samples))
        log_mel = self.log_mel(padded[:(count - 1) * hop + self.patch_samples])
        idx = (np.arange(count)[:, None] * hop_frames + np.arange(self.patch_frames)[None, :])
        return log_mel[idx], np.arange(count) * hop / self.sample_rate_hz

    def frames_to_patches(self, log_mel: np.ndarray) -> np.ndarray:
        n = len(log_mel)
        if n < self.patch_frames:
            return np.zeros((0, self.patch_frames, self.n_mels), np.float32)
        count = 1 + (n - self.patch_frames) // self.patch_hop_frames
        idx = (np.arange(count)[:, None] * self.patch_hop_frames
               + np.arange(self.patch_frames)[None, :])
        return log_mel[idx]

    def mel_matrix(self) -> np.ndarray:
        """``(fft_size // 2 + 1, n_mels)`` weights from magnitude bins to mel bands."""
        return _mel_matrix(self.n_mels, self.fft_size // 2 + 1, self.sample_rate_hz,
                           self.fmin_hz, self.fmax_hz)


def hz_to_mel(hz: np.ndarray | float) -> np.ndarray:
    """HTK mel scale, as VGGish: ``1127 ln(1 + f / 700)``."""
    return 1127.0 * np.log1p(np.asarray(hz, dtype=np.float64) / 700.0)


def periodic_hann(n: int) -> np.ndarray:
    """The periodic ("DFT-even") Hann window VGGish uses: ``0.5 - 0.5 cos(2 pi k / n)``."""
    return 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(n) / n)


@lru_cache(maxsize=8)
def _mel_matrix(n_mels: int, n_bins: int, sample_rate_hz: int, fmin_hz: float,
                fmax_hz: float) -> np.ndarray:
    bins_mel = hz_to_mel(np.linspace(0.0, sample_rate_hz / 2.0, n_bins))
    edges = np.linspace(hz_to_mel(fmin_hz), hz_to_mel(fmax_hz), n_mels + 2)
    lower, centre, upper = edges[:-2], edges[1:-1], edges[2:]
    rising = (bins_mel[:, None] - lower) / (centre - lower)
    falling = (upper - bins_mel[:, None]) / (upper - centre)
    weights = np.maximum(0.0, np.minimum(rising, falling))
    weights[0, :] = 0.0  # VGGish drops the DC bin
    weights.setflags(write=False)
    return weights


def to_mono_16k(audio: np.ndarray, sample_rate_hz: int,
                target_hz: int = SAMPLE_RATE_HZ) -> np.ndarray:
    """Float64 mono at ``target_hz``: channels averaged, integers scaled to +-1, other rates
    resampled with :func:`scipy.signal.resample_poly` (polyphase, Kaiser window)."""
    x = np.asarray(audio)
    if np.issubdtype(x.dtype, np.integer):
        x = x / float(np.iinfo(x.dtype).max + 1)
    x = x.astype(np.float64)
    if x.ndim == 2:
        x = x.mean(axis=1)
    if sample_rate_hz != target_hz:
        ratio = Fraction(target_hz, int(sample_rate_hz))
        x = resample_poly(x, ratio.numerator, ratio.denominator)
    return x
