"""Synthetic labelled clips for the cough detector: cough-like bursts, speech, hospital noise.

Good for pipeline tests and a first model, not a substitute for real recordings (a model trained
on synthetic coughs alone flags ordinary street noise; REFERENCE.md section 9): report its false
alarms on real non-cough audio.

A cough has three phases (Korpas et al.): an *explosive* broadband burst of 20-50 ms with a sharp
onset, an *intermediate* noisy phase shaped by the vocal tract's formants, and an optional
*voiced* phase; 0.3-0.55 s each here, one or two per clip, in a small room's reverberation
(:func:`cough`). Each
synthetic *source* (a cougher, a speaker, a room's noise) fixes its formants, pitch or spectrum,
so a split by source keeps every recording of one source on one side.

The folder :func:`synthesize` writes (read back with :func:`read_clips`)::

    DIR/clips.csv           path,label,kind,source  (label: cough | other)
    DIR/clips/<source>-<n>.wav   1.0 s, 16 kHz mono, float32

``kind`` is ``cough``, ``speech``, ``noise`` or ``transient`` (knocks, claps, monitor beeps,
door thumps: impulsive non-coughs); the training augmentations draw speech and noise from
the clips of those kinds.
"""

from __future__ import annotations

import csv
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import soundfile as sf
from scipy.signal import butter, fftconvolve, lfilter, sosfilt

from .frontend import SAMPLE_RATE_HZ, to_mono_16k

CLIPS_CSV = "clips.csv"
CLIP_S = 1.0
SENTENCES = (
    "the patient in bed four needs some water", "could you pass me the chart please",
    "good morning how are you feeling today", "the doctor will see you in ten minutes",
    "please take a deep breath and hold it", "we will check your temperature again later",
    "is the window open or closed", "turn the light off when you leave",
    "I think the results came back normal", "let me know if the pain gets worse",
    "the nurse station is down the hall", "visiting hours end at eight tonight",
)
VOICES = ("en-us", "en-gb", "en-gb-scotland", "en-029", "en-gb-x-rp", "en-gb-x-gbclan")


@dataclass(frozen=True)
class Clip:
    """One labelled clip: ``label`` is ``cough`` or ``other``; ``source`` groups recordings
    (one person or one recording) so a split never leaks; ``start_s`` and ``end_s`` cut a
    segment out of a longer file (``end_s`` None: to the end)."""

    path: Path
    label: str
    kind: str
    source: str
    start_s: float = 0.0
    end_s: float | None = None

    @property
    def is_cough(self) -> bool:
        return self.label == "cough"


def synthesize(out: Path, *, n_sources: int = 12, clips_per_source: int = 8, seed: int = 0,
               speech: bool = True) -> list[Clip]:
    """Write a clip folder to ``out``: per source kind (cough, speech, noise, transient)
    ``n_sources`` sources of ``clips_per_source`` clips each. Speech uses espeak-ng when it is
    installed, else formant-filtered babble."""
    rng = np.random.default_rng(seed)
    out = Path(out)
    (out / "clips").mkdir(parents=True, exist_ok=True)
    clips: list[Clip] = []
    makers = {"cough": _cough_source, "noise": _noise_source, "transient": _transient_source}
    if speech:
        makers["speech"] = _speech_source
    for kind, maker in makers.items():
        for s in range(n_sources):
            source = f"s{seed}-{kind}{s:03d}"
            for n, audio in enumerate(maker(rng, clips_per_source)):
                path = out / "clips" / f"{source}-{n:02d}.wav"
                sf.write(path, _fit(audio).astype(np.float32), SAMPLE_RATE_HZ)
                label = "cough" if kind == "cough" else "other"
                clips.append(Clip(path, label, kind, source))
    write_clips(out, clips)
    return clips


def write_clips(out: Path, clips: list[Clip]) -> None:
    with open(Path(out) / CLIPS_CSV, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["path", "label", "kind", "source"])
        for c in clips:
            writer.writerow([c.path.relative_to(out).as_posix(), c.label, c.kind, c.source])


def read_clips(folder: Path) -> list[Clip]:
    """The clips of a folder written by :func:`synthesize`."""
    folder = Path(folder)
    with open(folder / CLIPS_CSV, newline="") as f:
        return [Clip(folder / row["path"], row["label"], row["kind"], row["source"])
                for row in csv.DictReader(f)]


def _fit(audio: np.ndarray, n: int = int(CLIP_S * SAMPLE_RATE_HZ)) -> np.ndarray:
    out = np.zeros(n)
    out[:min(n, len(audio))] = audio[:n]
    return out


# ---- coughs ---------------------------------------------------------------------------
def cough(rng: np.random.Generator, formants_hz: np.ndarray, pitch_hz: float,
          duration_s: float, voiced: bool, *, decay_s: float = 0.2,
          bandwidth_hz: float = 100.0, explosive: float = 0.5) -> np.ndarray:
    """One cough of ``duration_s`` (0.3-0.55 s), peak-normalized to 1.

    Turbulent noise (band 100-5,000 Hz) through three parallel vocal-tract resonances with
    narrow bandwidths (``bandwidth_hz``), under an envelope with a 4 ms attack, an explosive
    part decaying in 40 ms (weight ``explosive``) and the rest decaying in ``decay_s``; a
    voiced cough adds a weak glottal buzz at ``pitch_hz`` falling 30 %. Its noise is not
    modulated by the glottis. YAMNet's pretrained Cough class, which learnt real coughs, is the
    measure this model was shaped by: it scores a modulated or strongly voiced burst, or one in
    a long reverberation, near 0.001, these near 0.2 (median; ``docs/audio.md``)."""
    fs = SAMPLE_RATE_HZ
    n = int(duration_s * fs)
    t = np.arange(n) / fs
    noise = sosfilt(butter(2, [100.0, 5000.0], "bandpass", fs=fs, output="sos"),
                    rng.standard_normal(n))
    source = noise
    if voiced:
        f0 = pitch_hz * (1 - 0.3 * t / duration_s)
        glottis = np.maximum(0.0, np.sin(2 * np.pi * np.cumsum(f0) / fs)) ** 3
        source = noise + rng.uniform(1.0, 3.0) * np.diff(glottis, prepend=0.0)
    tract = sum(g * lfilter(*_resonator(f, bandwidth_hz, fs), source)
                for f, g in zip(formants_hz * rng.uniform(0.95, 1.05, 3), (1.0, 0.7, 0.4),
                                strict=True))
    tract /= tract.std() + 1e-12
    env = (1 - np.exp(-t / 0.004)) * (explosive * np.exp(-t / 0.04) + 0.5 * np.exp(-t / decay_s))
    x = tract * env * np.minimum(1.0, (n - np.arange(n)) / (0.03 * fs))
    return x / (np.abs(x).max() + 1e-12)


def _reverb(rng: np.random.Generator, x: np.ndarray, rt60_s: float) -> np.ndarray:
    """``x`` in a room: the direct sound plus an exponentially decaying noise tail."""
    n = int(rt60_s * SAMPLE_RATE_HZ)
    t = np.arange(n) / SAMPLE_RATE_HZ
    ir = 0.15 * rng.standard_normal(n) * np.exp(-6.9 * t / rt60_s)
    ir[0] = 1.0
    return fftconvolve(x, ir)[:len(x)]


def _cough_source(rng: np.random.Generator, count: int) -> list[np.ndarray]:
    """One cougher: formants, pitch, decay, resonance bandwidth and room fixed; each clip one
    cough or a bout of two at 0.5-0.9 of full scale, in the room's quiet tone."""
    formants = np.array([rng.uniform(450, 750), rng.uniform(1000, 1600), rng.uniform(2200, 2900)])
    pitch = rng.uniform(90, 200)
    voiced_p = rng.uniform(0.0, 0.3)
    decay, bandwidth = rng.uniform(0.12, 0.3), rng.uniform(60, 150)
    rt60 = rng.uniform(0.15, 0.35)
    n = int(CLIP_S * SAMPLE_RATE_HZ)
    out = []
    for _ in range(count):
        clip = np.zeros(n)
        at = rng.uniform(0.02, 0.25)
        for k in range(1 if rng.random() < 0.8 else 2):
            c = cough(rng, formants, pitch, rng.uniform(0.3, 0.55),
                      bool(rng.random() < voiced_p), decay_s=decay, bandwidth_hz=bandwidth,
                      explosive=rng.uniform(0.3, 0.8)) * 0.8 ** k
            lo = int(at * SAMPLE_RATE_HZ)
            m = min(len(c), n - lo)
            clip[lo:lo + m] += c[:m]
            at += len(c) / SAMPLE_RATE_HZ + rng.uniform(0.05, 0.15)
            if at > 0.7:
                break
        clip = _reverb(rng, clip, rt60)
        clip *= rng.uniform(0.5, 0.9) / (np.abs(clip).max() + 1e-12)
        # a room's tone behind it (a recorded cough always has one): pink to brown, quiet
        clip += _colored_noise(rng, n, rng.uniform(1, 2)) * rng.uniform(0.002, 0.01)
        out.append(clip)
    return out


# ---- speech ---------------------------------------------------------------------------
def _speech_source(rng: np.random.Generator, count: int) -> list[np.ndarray]:
    voice = VOICES[rng.integers(len(VOICES))] + ("+f3" if rng.random() < 0.5 else "+m3")
    speed = int(rng.uniform(130, 190))
    pitch = int(rng.uniform(30, 70))
    audio = None
    if shutil.which("espeak-ng"):
        text = " ".join(rng.choice(SENTENCES, size=4, replace=False))
        audio = espeak(text, voice=voice, speed_wpm=speed, pitch=pitch)
    if audio is None:
        audio = _babble(rng, count * CLIP_S + 1.0)
    n = int(CLIP_S * SAMPLE_RATE_HZ)
    out = []
    for _ in range(count):
        start = int(rng.integers(0, max(1, len(audio) - n)))
        seg = audio[start:start + n]
        out.append(seg / (np.abs(seg).max() + 1e-12) * rng.uniform(0.3, 0.9))
    return out


def espeak(text: str, *, voice: str = "en-us", speed_wpm: int = 160,
           pitch: int = 50) -> np.ndarray | None:
    """Speech from espeak-ng at 16 kHz, or None when espeak-ng is missing or fails."""
    with tempfile.TemporaryDirectory() as tmp:
        wav = Path(tmp) / "speech.wav"
        try:
            subprocess.run(["espeak-ng", "-v", voice, "-s", str(speed_wpm), "-p", str(pitch),
                            "-w", str(wav), text], check=True, capture_output=True, timeout=30)
            audio, rate = sf.read(wav)
        except (OSError, subprocess.SubprocessError, RuntimeError):
            return None
    return to_mono_16k(audio, rate)


def _babble(rng: np.random.Generator, duration_s: float) -> np.ndarray:
    """Speech-like fallback: syllables of a voiced pulse train through moving formants."""
    fs = SAMPLE_RATE_HZ
    pieces = []
    total = 0
    while total < duration_s * fs:
        n = int(rng.uniform(0.12, 0.3) * fs)
        f0 = rng.uniform(90, 250)
        phase = np.cumsum(np.full(n, f0) * (1 + 0.05 * rng.standard_normal())) / fs
        pulses = (np.mod(phase, 1) < 0.2).astype(float)
        form = np.array([rng.uniform(300, 900), rng.uniform(900, 2500), rng.uniform(2500, 3500)])
        syl = _formants(pulses, form, fs) * np.hanning(n)
        pieces += [syl, np.zeros(int(rng.uniform(0.02, 0.12) * fs))]
        total += n
    return np.concatenate(pieces)


# ---- noise and transients -------------------------------------------------------------
def _noise_source(rng: np.random.Generator, count: int) -> list[np.ndarray]:
    """Hospital-like background: HVAC (coloured noise plus mains hum), ventilator hiss,
    monitor beeps, a quiet cart rolling by."""
    fs = SAMPLE_RATE_HZ
    n = int(CLIP_S * fs)
    colour = rng.uniform(0.5, 2.0)
    hum_hz = rng.choice([50.0, 60.0])
    beep_hz = rng.uniform(800, 2200)
    out = []
    t = np.arange(n) / fs
    for _ in range(count):
        x = _colored_noise(rng, n, colour)
        x += sum(rng.uniform(0, 0.3) / k * np.sin(2 * np.pi * hum_hz * k * t + rng.uniform(0, 6))
                 for k in range(1, 5))
        if rng.random() < 0.5:
            period = rng.uniform(0.3, 1.0)
            on = np.mod(t + rng.uniform(0, period), period) < 0.12
            x += rng.uniform(0.2, 1.0) * np.sin(2 * np.pi * beep_hz * t) * on
        if rng.random() < 0.3:
            x += _highpass(rng.standard_normal(n), 2000, fs) * rng.uniform(0.2, 1.0)
        out.append(x / (np.abs(x).max() + 1e-12) * rng.uniform(0.1, 0.8))
    return out


def _transient_source(rng: np.random.Generator, count: int) -> list[np.ndarray]:
    """Impulsive non-coughs: knocks, claps, door thumps, object drops, short beeps."""
    fs = SAMPLE_RATE_HZ
    n = int(CLIP_S * fs)
    resonance = rng.uniform(150, 3000)
    out = []
    for _ in range(count):
        x = _colored_noise(rng, n, rng.uniform(0, 2)) * rng.uniform(0.001, 0.02)
        for _ in range(int(rng.integers(1, 5))):
            start = int(rng.uniform(0, CLIP_S - 0.2) * fs)
            m = int(rng.uniform(0.02, 0.2) * fs)
            tt = np.arange(m) / fs
            kind = rng.integers(3)
            if kind == 0:  # knock: a damped resonance
                f = resonance * rng.uniform(0.8, 1.2)
                ev = np.sin(2 * np.pi * f * tt) * np.exp(-tt / rng.uniform(0.005, 0.04))
            elif kind == 1:  # clap or drop: a short broadband burst
                ev = rng.standard_normal(m) * np.exp(-tt / rng.uniform(0.003, 0.02))
            else:  # beep
                ev = np.sin(2 * np.pi * rng.uniform(500, 3000) * tt) * np.hanning(m)
            x[start:start + m] += ev * rng.uniform(0.3, 1.0)
        out.append(x / (np.abs(x).max() + 1e-12) * rng.uniform(0.3, 0.9))
    return out


def _formants(x: np.ndarray, formants_hz: np.ndarray, fs: int) -> np.ndarray:
    y = np.zeros_like(x)
    for f in formants_hz:
        b, a = _resonator(f, 0.08 * f + 60, fs)
        y += lfilter(b, a, x)
    return y


def _resonator(f_hz: float, bw_hz: float, fs: int) -> tuple[np.ndarray, np.ndarray]:
    r = np.exp(-np.pi * bw_hz / fs)
    theta = 2 * np.pi * f_hz / fs
    return np.array([1 - r]), np.array([1.0, -2 * r * np.cos(theta), r * r])


def _highpass(x: np.ndarray, f_hz: float, fs: int) -> np.ndarray:
    return sosfilt(butter(2, f_hz, "highpass", fs=fs, output="sos"), x)


def _colored_noise(rng: np.random.Generator, n: int, exponent: float) -> np.ndarray:
    """Noise with a ``1 / f**exponent`` power spectrum (0 white, 1 pink, 2 brown)."""
    spectrum = np.fft.rfft(rng.standard_normal(n))
    f = np.fft.rfftfreq(n)
    f[0] = f[1]
    x = np.fft.irfft(spectrum / f ** (exponent / 2), n)
    return x / (x.std() + 1e-12)
