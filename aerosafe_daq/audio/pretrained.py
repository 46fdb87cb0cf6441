"""The default cough detector: YAMNet's pretrained embedding under a small head trained here.

YAMNet (:mod:`.yamnet_model`) learnt AudioSet's 521 classes from about two million real
clips, real coughs among them; the 1,024-dimensional embedding it computes for a 0.96 s
window is the input of the *head*, a one-hidden-layer network (64 ReLU units, L2 ``alpha``
1.0; ``hidden=0``: a logistic regression), fitted with scikit-learn on the project's clips
(each cough twelve times, as it is and under the paper's augmentations; each non-cough
three times), every window of the
real non-cough recordings it is given (``docs/real-audio.md``: speech, words, UI sounds, music,
games, street) at random gains, and room backgrounds at many levels (:func:`backgrounds`:
digital silence, the sim's quiet room, coloured noise from -90 to -20 dBFS, hum, level
steps). A window's score is the larger of two calibrated probabilities:

- the head's, which learns the coughs and rooms it is given;
- YAMNet's own ``Cough`` class, which keeps what AudioSet's real coughs taught it, whatever
  the head was trained on.

Each path's logit is shifted so that its own threshold, chosen on a validation split (the
lowest at which no source of validation real non-cough audio gives more than
``target_fa_per_h`` cough events per hour, never below 0.5; where validation raised it, one
more logit, ``margin``, as tens of minutes per source bound a rate loosely), lands at 0.5;
the combined score's threshold is then chosen the same way (:func:`lowest_clean`).

scikit-learn style (STYLE.md): ``fit`` learns ``layers_``, ``mean_``, ``scale_``, the shifts
and ``threshold``; inference needs numpy and onnxruntime only (the ``[cough]`` extra), so a
Raspberry Pi runs it without torch or scikit-learn. The run folder holds ``model.json``
(parameters, thresholds, what it was trained and validated on) and ``head.npz`` (the
weights).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from .. import __version__
from ..errors import ModelError
from ..provenance import software
from .classifier import Augmenter, augmentation_pools, crop_window, load_clip
from .events import DEFAULT_HOP_S, Detection, find_events
from .frontend import SAMPLE_RATE_HZ, FrontEnd, to_mono_16k
from .synth import Clip, _colored_noise
from .yamnet_model import COUGH_CLASS, YAMNET_FRONTEND, shared_yamnet

FORMAT = "aerosafe-cough-yamnet/1"
MODEL_JSON, HEAD_NPZ = "model.json", "head.npz"
Progress = Callable[[int, int, str], None]
TARGET_FA_PER_H = 1.0


def _sigmoid(z: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(z, np.float64)))


def _logit(p: float) -> float:
    p = min(max(p, 1e-9), 1 - 1e-9)
    return float(np.log(p / (1 - p)))


@dataclass
class Recording:
    """Real non-cough audio for training or validation: ``name`` is its source."""

    name: str
    audio: np.ndarray  # 16 kHz mono


def backgrounds(rng: np.random.Generator, count: int, n: int) -> list[np.ndarray]:
    """Room backgrounds at many levels, none of them a cough: digital silence, white, pink
    and brown noise from -90 to -20 dBFS, the sim's quiet room (white, 30 int16 counts), hum,
    and level steps (noise jumping 10-30 dB inside the window)."""
    out = [np.zeros(n), np.full(n, 1e-4)]
    for i in range(count):
        level = 10 ** (rng.uniform(-90, -20) / 20)
        x = _colored_noise(rng, n, float(rng.choice([0.0, 1.0, 2.0]))) * level
        kind = i % 4
        if kind == 1:
            x = rng.normal(0.0, 30.0 / 32768, n)
        elif kind == 2:
            t = np.arange(n) / SAMPLE_RATE_HZ
            x = x + level * np.sin(2 * np.pi * float(rng.choice([50, 60, 100, 120])) * t)
        elif kind == 3:
            step = int(rng.integers(n // 8, 7 * n // 8))
            x[step:] *= 10 ** (rng.uniform(10, 30) / 20)
        out.append(x)
    return out


class YamnetCoughDetector:
    """Cough / not-cough on 0.96 s windows: YAMNet embeddings, a logistic head, YAMNet's own
    Cough class beside it. ``threshold`` applies to :meth:`predict_patches`."""

    kind = "yamnet"

    def __init__(self, *, seed: int = 0, threshold: float = 0.5, copies: int = 12,
                 hidden: int = 64, alpha: float = 1.0, prior: bool = True,
                 hop_s: float = DEFAULT_HOP_S,
                 snrs_db: Sequence[float] = (0, 5, 10, 20), gain_db: float = 10.0,
                 shift_s: float = 0.1, target_fa_per_h: float = TARGET_FA_PER_H,
                 margin: float = 1.0):
        self.seed, self.threshold, self.copies, self.hidden, self.alpha, self.prior = (
            seed, threshold, copies, hidden, alpha, prior)
        self.hop_s, self.snrs_db, self.gain_db, self.shift_s = (
            hop_s, tuple(snrs_db), gain_db, shift_s)
        self.target_fa_per_h, self.margin = target_fa_per_h, margin
        self.frontend: FrontEnd = YAMNET_FRONTEND

    def get_params(self) -> dict[str, Any]:
        return {"seed": self.seed, "threshold": self.threshold, "copies": self.copies,
                "hidden": self.hidden, "alpha": self.alpha, "prior": self.prior,
                "hop_s": self.hop_s, "snrs_db": list(self.snrs_db), "gain_db": self.gain_db,
                "shift_s": self.shift_s, "target_fa_per_h": self.target_fa_per_h,
                "margin": self.margin}

    # ---- learning ---------------------------------------------------------------------
    def fit(self, clips: Sequence[Clip], *, negatives: Sequence[Recording] = (),
            validation: Sequence[Clip] = (), validation_negatives: Sequence[Recording] = (),
            progress: Progress | None = None) -> YamnetCoughDetector:
        """Learn the head from labelled clips and real non-cough recordings, then choose the
        thresholds on the validation clips and recordings (none given: keep 0.5)."""
        try:
            import sklearn  # noqa: F401
        except ImportError:
            raise ModelError("training the cough head needs scikit-learn: pip install "
                             "'aerosafe-daq[cough]'") from None
        if not any(c.is_cough for c in clips) or all(c.is_cough for c in clips):
            raise ModelError("training needs both cough and non-cough clips")
        rng = np.random.default_rng(self.seed)
        n = self.frontend.patch_samples
        audio = [load_clip(c, self.frontend) for c in clips]
        speech, noise = augmentation_pools(clips, audio)
        rooms = backgrounds(rng, 160, n + n // 4)
        # mixed behind the coughs: the clips' own noise and the room backgrounds; not the real
        # recordings (coughs over music at 0 dB taught the head that music is coughing: the
        # validation threshold rose to 0.9998, its recall fell to 0.52)
        noise = noise + rooms[2:]
        augment = Augmenter(speech, noise, snrs_db=self.snrs_db, gain_db=self.gain_db,
                            shift_s=self.shift_s)
        windows, labels = [], []
        for c, a in zip(clips, audio, strict=True):  # non-coughs: a quarter as many copies
            for k in range(self.copies if c.is_cough else max(1, self.copies // 4)):
                w = crop_window(a, n, rng)
                windows.append(w if k == 0 else augment(w, rng))
                labels.append(int(c.is_cough))
        windows += [r[:n] for r in rooms]
        labels += [0] * len(rooms)
        parts = [self._embed(windows, progress, "clip windows")]
        chunk = 10 * SAMPLE_RATE_HZ  # every window the detector will see, at random gains
        pieces = [r.audio[i:i + chunk + n] for r in negatives
                  for i in range(0, max(1, len(r.audio) - n + 1), chunk)]
        for i, piece in enumerate(pieces):
            gain = 10 ** (rng.uniform(-self.gain_db, self.gain_db) / 20)
            patches, starts = self.frontend.hop_patches(piece * gain, self.hop_s)
            keep = patches[starts * SAMPLE_RATE_HZ < chunk]
            parts.append(shared_yamnet().run(keep)[0].astype(np.float64))
            labels += [0] * len(keep)
            if progress and (i % 20 == 0 or i + 1 == len(pieces)):
                progress(i + 1, len(pieces), "real non-cough audio (10 s pieces)")
        x = np.concatenate(parts)
        y = np.asarray(labels)
        self.mean_ = x.mean(axis=0)
        self.scale_ = x.std(axis=0) + 1e-6
        z = (x - self.mean_) / self.scale_
        # the coughs weigh as much as all the rest together
        weight = np.where(y == 1, (y == 0).sum() / max(1, y.sum()), 1.0)
        if progress:
            progress(0, 1, f"fitting the head on {len(y)} windows ({int(y.sum())} coughs)")
        self.layers_ = self._fit_head(z, y, weight)
        self.windows_ = {"cough": int(y.sum()), "other": int((y == 0).sum())}
        self.head_shift_ = self.prior_shift_ = 0.0
        # every source it has seen, validation too: evaluate leaves them all out
        self.train_sources_ = sorted({c.source for c in [*clips, *validation]})
        self.negatives_ = sorted({r.name for r in negatives})
        self.validation_ = {}
        if validation_negatives:
            self._choose_thresholds(validation, validation_negatives, progress)
        return self

    def _fit_head(self, z: np.ndarray, y: np.ndarray, weight: np.ndarray
                  ) -> list[tuple[np.ndarray, np.ndarray]]:
        """The head's layers ``[(W, b), ...]`` (ReLU between them) fitted with scikit-learn:
        a logistic regression, or an MLP with ``hidden`` units."""
        from sklearn.linear_model import LogisticRegression
        from sklearn.neural_network import MLPClassifier

        if self.hidden:
            mlp = MLPClassifier(hidden_layer_sizes=(self.hidden,), alpha=self.alpha,
                                max_iter=40, random_state=self.seed, batch_size=256)
            import warnings

            from sklearn.exceptions import ConvergenceWarning
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConvergenceWarning)
                mlp.fit(z, y, sample_weight=weight / weight.mean())
            return [(w.astype(np.float32), b.astype(np.float32))
                    for w, b in zip(mlp.coefs_, mlp.intercepts_, strict=True)]
        head = LogisticRegression(C=1.0 / self.alpha, max_iter=5000)
        head.fit(z, y, sample_weight=weight / weight.mean())
        return [(head.coef_.T.astype(np.float32), head.intercept_.astype(np.float32))]

    def _embed(self, windows: Sequence[np.ndarray], progress: Progress | None,
               what: str = "windows", batch: int = 64) -> np.ndarray:
        net = shared_yamnet()
        out = []
        for b in range(0, len(windows), batch):
            patches = np.stack([self.frontend.patches(w)[0] for w in windows[b:b + batch]])
            out.append(net.run(patches)[0])
            if progress:
                progress(min(b + batch, len(windows)), len(windows), what)
        return np.concatenate(out).astype(np.float64)

    def _choose_thresholds(self, clips: Sequence[Clip], recordings: Sequence[Recording],
                           progress: Progress | None) -> None:
        """Each path's threshold, then the combined one: the lowest at which no validation
        recording gives a cough event (at most ``target_fa_per_h`` of them)."""
        scored = [(r, *self._paths(r.audio)) for r in recordings]
        self.head_shift_ = -self._guarded(self._lowest_clean([(r, h, st)
                                                              for r, h, _, st in scored]))
        if self.prior:
            self.prior_shift_ = -self._guarded(self._lowest_clean([(r, p, st)
                                                                   for r, _, p, st in scored]))
        combined = [(r, self._combine(h, p), st) for r, h, p, st in scored]
        self.threshold = self._lowest_clean(combined)
        report: dict[str, Any] = {"threshold": self.threshold,
                                  "hours": hours_by_source(recordings)}
        if clips:
            probs = self.predict_windows([load_clip(c, self.frontend) for c in clips])
            truth = np.array([c.is_cough for c in clips])
            report["recall"] = float(np.mean(probs[truth] >= self.threshold)) \
                if truth.any() else None
            report["clips"] = len(clips)
        self.validation_ = report

    def _guarded(self, threshold: float) -> float:
        """The logit of a path's threshold: where validation raised it above the 0.5 floor
        (just above its loudest false alarm), ``margin`` more, as a few tens of minutes per
        source bound the rate loosely."""
        return _logit(threshold) + (self.margin if threshold > 0.5 else 0.0)

    def _lowest_clean(self, scored: Sequence[tuple[Recording, np.ndarray, np.ndarray]]
                      ) -> float:
        return lowest_clean(scored, self.frontend.patch_s, self.target_fa_per_h)

    # ---- use --------------------------------------------------------------------------
    def _check_fitted(self) -> None:
        if not hasattr(self, "layers_"):
            raise ModelError("the cough detector is not trained: call fit or load a run folder")

    def _logits(self, patches: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self._check_fitted()
        emb, logits = shared_yamnet().run(patches)
        head = _forward(self.layers_, (emb - self.mean_) / self.scale_)
        return head, logits[:, COUGH_CLASS].astype(np.float64)

    def _combine(self, head_p: np.ndarray, prior_p: np.ndarray) -> np.ndarray:
        h = _sigmoid(_to_logit(head_p) + self.head_shift_)
        if not self.prior:
            return h
        return np.maximum(h, _sigmoid(_to_logit(prior_p) + self.prior_shift_))

    def _paths(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Raw head and prior probabilities of every window of ``x`` and the starts."""
        patches, starts = self.frontend.hop_patches(x, self.hop_s)
        if len(patches) == 0:
            return np.zeros(0), np.zeros(0), starts
        head, prior = self._logits(patches)
        return _sigmoid(head), _sigmoid(prior), starts

    def predict_patches(self, patches: np.ndarray) -> np.ndarray:
        """Cough score of each ``(96, 64)`` log-mel patch (YAMNet's front end)."""
        if len(patches) == 0:
            return np.zeros(0)
        head, prior = self._logits(np.asarray(patches))
        return self._combine(_sigmoid(head), _sigmoid(prior))

    def predict_windows(self, windows: Sequence[np.ndarray]) -> np.ndarray:
        """Cough score of each clip, on its centred 0.96 s window."""
        n = self.frontend.patch_samples
        return self.predict_patches(np.stack([self.frontend.patches(crop_window(w, n, None))[0]
                                              for w in windows]))

    def scores(self, audio: np.ndarray, sample_rate_hz: int = SAMPLE_RATE_HZ
               ) -> tuple[np.ndarray, np.ndarray]:
        """``(starts_s, scores)`` of every window of a recording, hop ``hop_s``, the tail
        zero-padded."""
        x = to_mono_16k(audio, sample_rate_hz, self.frontend.sample_rate_hz)
        head, prior, starts = self._paths(x)
        return starts, self._combine(head, prior)

    def detect(self, audio: np.ndarray, sample_rate_hz: int = SAMPLE_RATE_HZ
               ) -> list[Detection]:
        """One :class:`~.events.Detection` per cough, with its onset and offset."""
        x = to_mono_16k(audio, sample_rate_hz, self.frontend.sample_rate_hz)
        starts, s = self.scores(x)
        return find_events(s, starts, self.frontend.patch_s, x, self.frontend.sample_rate_hz,
                           self.threshold)

    # ---- run folder -------------------------------------------------------------------
    def save(self, run_dir: Path, *, data: Sequence[str] = ()) -> Path:
        from ..models.base import SHA256, file_sha256

        self._check_fitted()
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        arrays = {"mean": self.mean_, "scale": self.scale_}
        for i, (w, b) in enumerate(self.layers_):
            arrays[f"w{i}"], arrays[f"b{i}"] = w, b
        with open(run_dir / (HEAD_NPZ + ".tmp"), "wb") as f:
            np.savez(f, **arrays)
        (run_dir / (HEAD_NPZ + ".tmp")).replace(run_dir / HEAD_NPZ)
        meta = {"format": FORMAT, "params": self.get_params(),
                "frontend": self.frontend.to_dict(), "layers": len(self.layers_),
                "head_shift": self.head_shift_, "prior_shift": self.prior_shift_,
                "windows": self.windows_,
                "validation": self.validation_, "train_sources": self.train_sources_,
                "data": list(data), "negatives": self.negatives_,
                "package_version": __version__,
                "software": software(),
                "created": datetime.now(UTC).isoformat(timespec="seconds"),
                SHA256: {HEAD_NPZ: file_sha256(run_dir / HEAD_NPZ)}}
        tmp = run_dir / (MODEL_JSON + ".tmp")
        tmp.write_text(json.dumps(meta, indent=2) + "\n")
        tmp.replace(run_dir / MODEL_JSON)
        return run_dir

    @classmethod
    def from_meta(cls, meta: dict[str, Any], run_dir: Path) -> YamnetCoughDetector:
        """The model of a run folder whose ``model.json`` holds ``meta``: head.npz (its sha256
        checked against ``meta``, read without pickle) and nothing else."""
        from ..models.base import SHA256, refuse_pickles, verify_files

        where = Path(run_dir) / HEAD_NPZ
        refuse_pickles(Path(run_dir), "train the model again into an empty folder")
        if not isinstance(meta.get(SHA256), dict):
            raise ModelError(f"{Path(run_dir) / MODEL_JSON}: records no sha256 of {HEAD_NPZ} "
                             "(saved by an older version): train it again")
        verify_files(Path(run_dir), meta[SHA256], (HEAD_NPZ,), what="the YAMNet cough head",
                     known=())
        try:
            model = cls(**meta["params"])
            model.head_shift_ = float(meta["head_shift"])
            model.prior_shift_ = float(meta["prior_shift"])
            with np.load(where, allow_pickle=False) as z:
                model.mean_, model.scale_ = z["mean"], z["scale"]
                model.layers_ = [(z[f"w{i}"], z[f"b{i}"]) for i in range(int(meta["layers"]))]
        except (OSError, KeyError, TypeError, ValueError) as exc:
            raise ModelError(f"{where}: a broken cough model ({exc})") from None
        if model.mean_.shape != (1024,) or model.layers_[0][0].shape[0] != 1024:
            raise ModelError(f"{where}: the head must take YAMNet's 1024-value embedding")
        model.windows_ = meta.get("windows", {})
        model.validation_ = meta.get("validation", {})
        model.train_sources_ = meta.get("train_sources", [])
        model.negatives_ = meta.get("negatives", [])
        return model


def _forward(layers: Sequence[tuple[np.ndarray, np.ndarray]], z: np.ndarray) -> np.ndarray:
    """The head's logit: ``(N, 1024)`` standardized embeddings through its layers."""
    h = np.asarray(z, np.float32)
    for i, (w, b) in enumerate(layers):
        h = h @ w + b
        if i + 1 < len(layers):
            h = np.maximum(h, 0.0)
    return h[:, 0].astype(np.float64)


def hours_by_source(recordings: Sequence[Recording]) -> dict[str, float]:
    """Hours of audio per source, in the recordings' order."""
    hours: dict[str, float] = {}
    for r in recordings:
        hours[r.name] = hours.get(r.name, 0.0) + len(r.audio) / SAMPLE_RATE_HZ / 3600
    return hours


def lowest_clean(scored: Sequence[tuple[Recording, np.ndarray, np.ndarray]], window_s: float,
                 target_fa_per_h: float = TARGET_FA_PER_H) -> float:
    """The lowest threshold at which the cough events per hour of every source of
    ``(recording, window scores, window starts)`` stay within ``target_fa_per_h``; never
    below 0.5, so validation can only make a threshold stricter."""
    hours = hours_by_source([r for r, _, _ in scored])
    grid = np.unique(np.concatenate([[0.5]] + [s[s > 0.5] for _, s, _ in scored]))
    lo, hi = 0, len(grid)  # events fall as the threshold rises: bisect the grid
    while lo < hi:
        mid = (lo + hi) // 2
        counts: dict[str, int] = {}
        for r, s, st in scored:
            counts[r.name] = counts.get(r.name, 0) + len(find_events(
                s, st, window_s, r.audio, SAMPLE_RATE_HZ, grid[mid]))
        ok = all(counts[k] / hours[k] <= target_fa_per_h for k in counts)
        lo, hi = (lo, mid) if ok else (mid + 1, hi)
    if lo == 0:
        return float(grid[0])  # the floor is clean
    return float(np.nextafter(grid[lo - 1], 1.0))  # just above the loudest false alarm


def choose_threshold(model: Any, recordings: Sequence[Recording],
                     target_fa_per_h: float = TARGET_FA_PER_H) -> float:
    """:func:`lowest_clean` for any detector with ``scores(audio) -> (starts, scores)``
    (the from-scratch CNN)."""
    scored = [(r, *model.scores(r.audio)[::-1]) for r in recordings]
    return lowest_clean(scored, model.frontend.patch_s, target_fa_per_h)


def _to_logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, np.float64), 1e-12, 1 - 1e-12)
    return np.log(p) - np.log1p(-p)


def load_detector(run_dir: str | Path) -> Any:
    """The cough detector of an ``aerosafe cough train`` run folder, whichever model it
    holds: :class:`YamnetCoughDetector` or the from-scratch CNN
    (:class:`~.classifier.CoughDetector`)."""
    from ..models.base import read_meta
    from . import classifier

    run_dir = Path(run_dir)
    meta = read_meta(run_dir, "not a cough model run folder")
    if meta.get("format") == FORMAT:
        return YamnetCoughDetector.from_meta(meta, run_dir)
    if meta.get("format") == classifier.FORMAT:
        return classifier.CoughDetector.load(run_dir)
    raise ModelError(f"{run_dir / MODEL_JSON}: format {meta.get('format')!r} is neither "
                     f"{FORMAT!r} nor {classifier.FORMAT!r}; train it with aerosafe cough train")
