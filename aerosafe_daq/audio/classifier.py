"""The cough / not-cough classifier: a small VGGish-architecture CNN on 96 x 64 log-mel patches.

Four blocks of conv 3x3 - batch norm - ReLU - max-pool 2x2 (16, 32, 64, 128 channels), global
average pooling, a 128-unit hidden layer and two outputs: about 0.11 M parameters, a couple of
milliseconds per 0.96 s window on one core, small enough for a Raspberry Pi. No pretrained
weights can be had offline, so it is trained here from scratch, with the paper's augmentations:
speech and hospital-like noise mixed in at set SNRs, random gain and a random time shift.

scikit-learn style (STYLE.md): ``__init__`` stores hyper-parameters; :meth:`CoughDetector.fit`
learns ``net_``, ``mean_`` and ``std_``; :meth:`CoughDetector.predict_proba` and
:meth:`CoughDetector.detect` use them. A run folder holds ``model.json`` (hyper-parameters, the
front-end parameters, the normalization, the training sources) and ``weights.pt``. torch is
part of the ``[ml]`` extra; without it every entry point raises one-line :class:`ModelError`.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import soundfile as sf

from .. import __version__
from ..errors import ModelError
from ..extras import need
from ..provenance import software
from .events import DEFAULT_HOP_S, Detection, find_events
from .frontend import SAMPLE_RATE_HZ, FrontEnd, to_mono_16k
from .synth import Clip

MODEL_JSON, WEIGHTS_PT = "model.json", "weights.pt"
FORMAT = "aerosafe-cough-cnn/1"
CONFIGS: dict[str, dict[str, Any]] = {
    "default": {"epochs": 30, "batch_size": 32, "lr": 3e-3},
    "short": {"epochs": 8, "batch_size": 32, "lr": 3e-3},  # Table I's baseline row
    "tiny": {"epochs": 2, "batch_size": 16, "lr": 3e-3},
}
Progress = Callable[[int, int, str], None]


def build_net(width: Sequence[int] = (16, 32, 64, 128), hidden: int = 128) -> Any:
    """The VGGish-style network: ``(batch, 1, 96, 64)`` patches in, two logits out."""
    nn = need("torch.nn", "ml", "the CNN cough model", distribution="torch", error=ModelError)
    layers: list[Any] = []
    channels = 1
    for c in width:
        layers += [nn.Conv2d(channels, c, 3, padding=1), nn.BatchNorm2d(c), nn.ReLU(),
                   nn.MaxPool2d(2)]
        channels = c
    layers += [nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(channels, hidden), nn.ReLU(),
               nn.Linear(hidden, 2)]
    return nn.Sequential(*layers)


def load_clip(clip: Clip | Path, frontend: FrontEnd | None = None) -> np.ndarray:
    """A clip (or a whole file) as float64 mono at the front end's rate."""
    path = clip.path if isinstance(clip, Clip) else Path(clip)
    try:
        audio, rate = sf.read(path, always_2d=False)
    except (RuntimeError, sf.LibsndfileError) as exc:
        raise ModelError(f"{path}: cannot read audio ({exc}); convert it to WAV, FLAC or "
                         "OGG") from None
    if isinstance(clip, Clip) and (clip.start_s or clip.end_s is not None):
        end = None if clip.end_s is None else int(clip.end_s * rate)
        audio = audio[int(clip.start_s * rate):end]
    return to_mono_16k(audio, rate, (frontend or FrontEnd()).sample_rate_hz)


def crop_window(a: np.ndarray, n: int, rng: np.random.Generator | None) -> np.ndarray:
    """``n`` samples of a clip: a random stretch (``rng``) or the centred one (``None``);
    a shorter clip zero-padded at the end."""
    if len(a) < n:
        return np.pad(a, (0, n - len(a)))
    start = int(rng.integers(0, len(a) - n + 1)) if rng is not None else (len(a) - n) // 2
    return a[start:start + n]


def active_power(x: np.ndarray, frame: int = 160, floor_db: float = 30.0) -> float:
    """Mean power over the active 10 ms frames of ``x`` (those within ``floor_db`` of the
    loudest), so a short cough's SNR is not diluted by the silence around it."""
    n = len(x) // frame
    if n == 0:
        return float(np.mean(x ** 2) + 1e-20)
    power = np.mean(x[:n * frame].reshape(n, frame) ** 2, axis=1)
    active = power >= power.max() * 10 ** (-floor_db / 10)
    return float(power[active].mean() + 1e-20)


def mix_at_snr(signal: np.ndarray, interferer: np.ndarray, snr_db: float) -> np.ndarray:
    """``signal`` plus ``interferer`` (tiled or cut to length) scaled to ``snr_db`` below the
    signal's active power."""
    reps = int(np.ceil(len(signal) / max(1, len(interferer))))
    other = np.tile(interferer, reps)[:len(signal)]
    scale = np.sqrt(active_power(signal) / (active_power(other) * 10 ** (snr_db / 10)))
    return signal + scale * other


class Augmenter:
    """The paper's augmentations on one window: speech and noise mixed in (each with
    probability ``p_mix``) at an SNR drawn from ``snrs_db``, a gain of +-``gain_db`` and a
    shift of up to ``shift_s`` (zero-filled)."""

    def __init__(self, speech: list[np.ndarray], noise: list[np.ndarray], *,
                 snrs_db: Sequence[float] = (0.0, 5.0, 10.0, 20.0), gain_db: float = 10.0,
                 shift_s: float = 0.1, p_mix: float = 0.5):
        self.speech, self.noise = speech, noise
        self.snrs_db, self.gain_db, self.shift_s, self.p_mix = snrs_db, gain_db, shift_s, p_mix

    def __call__(self, x: np.ndarray, rng: np.random.Generator, *, speech: bool = True,
                 noise: bool = True, gain: bool = True, shift: bool = True,
                 always: bool = False) -> np.ndarray:
        y = x.copy()
        if shift and self.shift_s > 0:
            k = int(rng.uniform(-self.shift_s, self.shift_s) * SAMPLE_RATE_HZ)
            y = np.roll(y, k)
            if k > 0:
                y[:k] = 0.0
            elif k < 0:
                y[k:] = 0.0
        for pool, wanted in ((self.speech, speech), (self.noise, noise)):
            if wanted and pool and (always or rng.random() < self.p_mix):
                other = pool[int(rng.integers(len(pool)))]
                if len(other) > len(y):  # a random stretch of a long recording
                    start = int(rng.integers(0, len(other) - len(y) + 1))
                    other = other[start:start + len(y)]
                y = mix_at_snr(y, other, float(rng.choice(self.snrs_db)))
        if gain:
            y = y * 10 ** (rng.uniform(-self.gain_db, self.gain_db) / 20)
        return y


def augmentation_pools(clips: Sequence[Clip], audio: Sequence[np.ndarray]
                       ) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The speech and the noise clips among ``clips``, the pools mixed into others."""
    speech = [a for c, a in zip(clips, audio, strict=True) if c.kind == "speech"]
    noise = [a for c, a in zip(clips, audio, strict=True) if c.kind == "noise"]
    return speech, noise


class CoughDetector:
    """Cough / not-cough classifier on 0.96 s windows; ``threshold`` is the cough probability
    above which :meth:`detect` reports a window."""

    kind = "cnn"

    def __init__(self, *, epochs: int = 30, batch_size: int = 32, lr: float = 3e-3,
                 seed: int = 0, threshold: float = 0.5, snrs_db: Sequence[float] = (0, 5, 10, 20),
                 gain_db: float = 10.0, shift_s: float = 0.1, hop_s: float = DEFAULT_HOP_S,
                 frontend: FrontEnd | None = None):
        self.epochs, self.batch_size, self.lr, self.seed = epochs, batch_size, lr, seed
        self.threshold = threshold
        self.snrs_db, self.gain_db, self.shift_s = tuple(snrs_db), gain_db, shift_s
        self.hop_s = hop_s
        self.frontend = frontend or FrontEnd()

    def get_params(self) -> dict[str, Any]:
        return {"epochs": self.epochs, "batch_size": self.batch_size, "lr": self.lr,
                "seed": self.seed, "threshold": self.threshold, "snrs_db": list(self.snrs_db),
                "gain_db": self.gain_db, "shift_s": self.shift_s, "hop_s": self.hop_s}

    # ---- learning ---------------------------------------------------------------------
    def fit(self, clips: Sequence[Clip], *, negatives: Sequence[np.ndarray] = (),
            progress: Progress | None = None) -> CoughDetector:
        """Learn from labelled clips (their speech and noise clips also feed the mixing)
        and optional extra non-cough audio at 16 kHz (cut into windows)."""
        torch = need("torch", "ml", "the CNN cough model", error=ModelError)
        if not any(c.is_cough for c in clips) or all(c.is_cough for c in clips):
            raise ModelError("training needs both cough and non-cough clips")
        rng = np.random.default_rng(self.seed)
        torch.manual_seed(self.seed)
        audio = [load_clip(c, self.frontend) for c in clips]
        labels = [int(c.is_cough) for c in clips]
        speech, noise = augmentation_pools(clips, audio)
        n = self.frontend.patch_samples
        for rec in negatives:  # overlapping stretches a little longer than a window
            for start in range(0, len(rec) - n + 1, n // 2):
                audio.append(rec[start:start + n + n // 4])
                labels.append(0)
        noise = noise + [np.asarray(r) for r in negatives]  # real backgrounds behind coughs
        augment = Augmenter(speech, noise, snrs_db=self.snrs_db, gain_db=self.gain_db,
                            shift_s=self.shift_s)
        y = torch.tensor(labels)
        clean = self._features(audio, rng, None)
        self.mean_ = float(clean.mean())
        self.std_ = float(clean.std() + 1e-6)
        self.net_ = build_net()
        opt = torch.optim.Adam(self.net_.parameters(), lr=self.lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(1, self.epochs))
        weight = torch.tensor([1.0, (len(y) - y.sum().item()) / max(1, y.sum().item())],
                              dtype=torch.float32)
        loss_fn = torch.nn.CrossEntropyLoss(weight=weight)
        for epoch in range(self.epochs):
            x = torch.from_numpy(self._normalize(self._features(audio, rng, augment)))
            self.net_.train()
            order = torch.from_numpy(rng.permutation(len(y)))
            total = 0.0
            for b in range(0, len(y), self.batch_size):
                idx = order[b:b + self.batch_size]
                if len(idx) < 2:
                    continue
                opt.zero_grad()
                loss = loss_fn(self.net_(x[idx]), y[idx])
                loss.backward()
                opt.step()
                total += loss.item() * len(idx)
            sched.step()
            if progress:
                progress(epoch + 1, self.epochs, f"loss {total / len(y):.4f}")
        self.net_.eval()
        self.train_sources_ = sorted({c.source for c in clips})
        return self

    def _features(self, audio: Sequence[np.ndarray], rng: np.random.Generator,
                  augment: Augmenter | None) -> np.ndarray:
        out = np.empty((len(audio), 1, self.frontend.patch_frames, self.frontend.n_mels),
                       np.float32)
        for i, a in enumerate(audio):
            a = self._window(a, rng)
            if augment is not None:
                a = augment(a, rng)
            out[i, 0] = self.frontend.patches(a)[0]
        return out

    def _window(self, a: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        return crop_window(a, self.frontend.patch_samples, rng)

    def _normalize(self, x: np.ndarray) -> np.ndarray:
        return ((x - self.mean_) / self.std_).astype(np.float32)

    # ---- use --------------------------------------------------------------------------
    def predict_patches(self, patches: np.ndarray) -> np.ndarray:
        """Cough probability of each ``(96, 64)`` log-mel patch."""
        torch = need("torch", "ml", "the CNN cough model", error=ModelError)
        self._check_fitted()
        if len(patches) == 0:
            return np.zeros(0)
        with torch.no_grad():
            x = torch.from_numpy(self._normalize(patches[:, None]))
            return torch.softmax(self.net_(x), dim=1)[:, 1].numpy().astype(np.float64)

    def predict_windows(self, windows: Sequence[np.ndarray]) -> np.ndarray:
        """Cough probability of each clip, scored on its centred 0.96 s window."""
        feats = np.stack([self.frontend.patches(self._window(w, None))[0] for w in windows])
        return self.predict_patches(feats)

    def scores(self, audio: np.ndarray, sample_rate_hz: int = SAMPLE_RATE_HZ
               ) -> tuple[np.ndarray, np.ndarray]:
        """``(starts_s, probabilities)`` of every window of a recording, a window every
        ``hop_s`` (0.24 s), the tail zero-padded."""
        x = to_mono_16k(audio, sample_rate_hz, self.frontend.sample_rate_hz)
        patches, starts = self.frontend.hop_patches(x, self.hop_s)
        return starts, self.predict_patches(patches)

    def predict_proba(self, audio: np.ndarray, sample_rate_hz: int = SAMPLE_RATE_HZ
                      ) -> np.ndarray:
        """Cough probability of every window of a recording (hop ``hop_s``)."""
        return self.scores(audio, sample_rate_hz)[1]

    def detect(self, audio: np.ndarray, sample_rate_hz: int = SAMPLE_RATE_HZ
               ) -> list[Detection]:
        """One :class:`~.events.Detection` per cough, with its onset and offset
        (:func:`~.events.find_events`)."""
        x = to_mono_16k(audio, sample_rate_hz, self.frontend.sample_rate_hz)
        starts, p = self.scores(x)
        return find_events(p, starts, self.frontend.patch_s, x, self.frontend.sample_rate_hz,
                           self.threshold)

    def _check_fitted(self) -> None:
        if not hasattr(self, "net_"):
            raise ModelError("the cough detector is not trained: call fit or load a run folder")

    # ---- run folder -------------------------------------------------------------------
    def save(self, run_dir: Path, *, data: Sequence[str] = ()) -> Path:
        from ..models.base import SHA256, file_sha256

        torch = need("torch", "ml", "the CNN cough model", error=ModelError)
        self._check_fitted()
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        torch.save(self.net_.state_dict(), run_dir / WEIGHTS_PT)
        meta = {"format": FORMAT, "params": self.get_params(),
                "frontend": self.frontend.to_dict(), "mean": self.mean_, "std": self.std_,
                "train_sources": self.train_sources_, "data": list(data),
                "negatives": list(getattr(self, "negatives_", [])),
                "package_version": __version__,
                "software": software(),
                "created": datetime.now(UTC).isoformat(timespec="seconds"),
                SHA256: {WEIGHTS_PT: file_sha256(run_dir / WEIGHTS_PT)}}
        (run_dir / MODEL_JSON).write_text(json.dumps(meta, indent=2) + "\n")
        return run_dir

    @classmethod
    def load(cls, run_dir: Path) -> CoughDetector:
        """The model of an ``aerosafe cough train`` run folder: weights.pt (its sha256 checked
        against model.json, read with ``weights_only``) and nothing else."""
        from ..models.base import BROKEN, SHA256, read_meta, refuse_pickles, verify_files

        torch = need("torch", "ml", "the CNN cough model", error=ModelError)
        run_dir = Path(run_dir)
        meta = read_meta(run_dir, "not a cough model run folder")
        if meta.get("format") != FORMAT:
            raise ModelError(f"{run_dir / MODEL_JSON}: format {meta.get('format')!r} is not "
                             f"{FORMAT!r}; train it with aerosafe cough train")
        refuse_pickles(run_dir, "train the model again into an empty folder")
        if not isinstance(meta.get(SHA256), dict):
            raise ModelError(f"{run_dir / MODEL_JSON}: records no sha256 of {WEIGHTS_PT} "
                             "(saved by an older version): train it again")
        verify_files(run_dir, meta[SHA256], (WEIGHTS_PT,), what="the CNN cough model",
                     known=())
        try:
            model = cls(**meta["params"], frontend=FrontEnd.from_dict(meta["frontend"]))
            model.mean_, model.std_ = meta["mean"], meta["std"]
            model.train_sources_ = meta["train_sources"]
            model.negatives_ = meta.get("negatives", [])
            model.net_ = build_net()
            model.net_.load_state_dict(torch.load(run_dir / WEIGHTS_PT, weights_only=True))
        except BROKEN as exc:
            raise ModelError(f"{run_dir}: a broken cough model ({type(exc).__name__}: {exc}); "
                             "train it again") from exc
        model.net_.eval()
        return model


def split_by_source(clips: Sequence[Clip], holdout: float, seed: int = 0
                    ) -> tuple[list[Clip], list[Clip]]:
    """Train and held-out clips, whole sources on one side; each kind keeps at least one
    source on each side when it has two or more."""
    rng = np.random.default_rng(seed)
    held: set[str] = set()
    for kind in sorted({c.kind for c in clips}):
        sources = sorted({c.source for c in clips if c.kind == kind})
        k = int(round(holdout * len(sources)))
        if len(sources) >= 2:
            k = min(max(k, 1), len(sources) - 1)
        held.update(rng.permutation(sources)[:k].tolist() if k else [])
    return ([c for c in clips if c.source not in held], [c for c in clips if c.source in held])


# ---- Table I --------------------------------------------------------------------------
CONDITIONS = ("clean", "speech", "noise", "all")
EVAL_SNR_DB = 5.0


def score(truth: np.ndarray, predicted: np.ndarray) -> dict[str, float]:
    """Recall, precision and F1 of the cough class (0 where undefined)."""
    tp = float(np.sum(truth & predicted))
    fp = float(np.sum(~truth & predicted))
    fn = float(np.sum(truth & ~predicted))
    recall = tp / (tp + fn) if tp + fn else 0.0
    precision = tp / (tp + fp) if tp + fp else 0.0
    f1 = 2 * recall * precision / (recall + precision) if recall + precision else 0.0
    return {"recall": recall, "precision": precision, "f1": f1}


def evaluate_conditions(model: CoughDetector, clips: Sequence[Clip], *, seed: int = 0,
                        snr_db: float = EVAL_SNR_DB) -> dict[str, dict[str, float]]:
    """Recall, precision and F1 per condition, as the paper's Table I: ``clean`` (the clips
    as they are), ``speech`` and ``noise`` (every clip mixed with a speech or a noise clip of
    the same held-out set at ``snr_db``), ``all`` (speech and noise, gain and time shift)."""
    if not any(c.is_cough for c in clips):
        raise ModelError("the evaluation data has no cough clips")
    audio = [load_clip(c, model.frontend) for c in clips]
    speech, noise = augmentation_pools(clips, audio)
    truth = np.array([c.is_cough for c in clips])
    augment = Augmenter(speech, noise, snrs_db=(snr_db,), gain_db=model.gain_db,
                        shift_s=model.shift_s)
    settings = {"clean": None,
                "speech": {"noise": False, "gain": False, "shift": False},
                "noise": {"speech": False, "gain": False, "shift": False},
                "all": {}}
    out = {}
    for name, kw in settings.items():
        rng = np.random.default_rng(seed)
        windows = [a if kw is None else augment(a, rng, always=True, **kw) for a in audio]
        out[name] = score(truth, model.predict_windows(windows) >= model.threshold)
    return out


def false_alarms_by_source(model: Any, recordings: Sequence[Any]) -> dict[str, dict]:
    """Cough events per hour of real non-cough recordings (each with ``name`` and 16 kHz
    ``audio``), by source: ``{name: {"events", "hours", "per_h", "onsets"}}``; ``onsets`` is
    the trivial detector's count, one that calls every onset a cough."""
    from .events import level_db, onsets

    out: dict[str, dict] = {}
    rate = model.frontend.sample_rate_hz
    for r in recordings:
        row = out.setdefault(r.name, {"events": 0, "hours": 0.0, "onsets": 0})
        row["events"] += len(model.detect(r.audio))
        row["hours"] += len(r.audio) / rate / 3600
        row["onsets"] += len(onsets(level_db(r.audio, rate)))  # every onset called a cough
    for row in out.values():
        row["per_h"] = row["events"] / row["hours"] if row["hours"] else None
    return out
