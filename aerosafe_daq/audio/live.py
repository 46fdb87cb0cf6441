"""The live cough detector of the engine: microphone blocks in, cough events out.

:meth:`LiveDetector.feed` is called from the microphone's callback with each
:class:`~aerosafe_daq.devices.base.AudioBlock`; it only appends the block to a buffer and hands
each complete window (0.975 s: one 96-frame VGGish patch, started every 0.96 s, the front end's
hop) to a worker thread, so the audio callback never waits on the network. The worker mixes the
window to mono at 16 kHz, scores it with the model's ``predict_patches``, and for a positive
window localizes the window's multichannel audio (:func:`~aerosafe_daq.audio.localize.localize`)
to a testbed cell. A run of consecutive positive windows is one cough, reported at its first
window (its confidence is that window's). Each cough is

- recorded as the event ``microphone / cough_detected`` with ``{"t_s", "confidence", "cell"}``
  (``t_s``: the window's start on the run's clock, seconds; ``cell``: ``[row, col]`` or ``None``
  when the window could not be localized), stamped at the window's first frame;
- put on :attr:`LiveDetector.heard`, which the engine drains from its own thread
  (:meth:`LiveDetector.take`) and hands to the live placement.

On the virtual clock the detector runs ``threaded=False``: each window is scored in the
callback, as virtual time stands still meanwhile (and results stay reproducible).
"""

from __future__ import annotations

import logging
import queue
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..protocol.testbed import Testbed
from .frontend import to_mono_16k
from .localize import LocalizationError, localize

log = logging.getLogger(__name__)
SOURCE, KIND = "microphone", "cough_detected"


@dataclass(frozen=True)
class LiveCough:
    """One cough the detector heard: its window's start on the clock, the cough
    probability, the estimated cell (``None``: not localized) and the window's ``adc_ns``."""

    t_s: float
    confidence: float
    cell: tuple[int, int] | None
    adc_ns: int

    def to_dict(self) -> dict[str, Any]:
        return {"t_s": round(self.t_s, 3), "confidence": round(self.confidence, 4),
                "cell": list(self.cell) if self.cell is not None else None}


class LiveDetector:
    """Cough detection on a live stream of ``(frames, channels)`` int16 blocks.

    ``model``: anything with ``frontend`` (a :class:`~aerosafe_daq.audio.frontend.FrontEnd`),
    ``threshold`` and ``predict_patches(patches) -> probabilities`` (a
    :class:`~aerosafe_daq.audio.classifier.CoughDetector`). ``recorder``: where the events go
    (``None``: nowhere). ``testbed``: the array geometry for the cells (``None`` or no array:
    every cell is ``None``)."""

    def __init__(self, model: Any, samplerate: int, *, testbed: Testbed | None = None,
                 recorder: Any = None, threaded: bool = True, max_pending: int = 8):
        self.model, self.samplerate = model, int(samplerate)
        self.testbed, self.recorder, self.threaded = testbed, recorder, threaded
        fe = model.frontend
        self.window = int(np.ceil(fe.patch_samples * self.samplerate / fe.sample_rate_hz))
        self.hop = round(fe.patch_hop_s * self.samplerate)
        self.heard: queue.Queue[LiveCough] = queue.Queue()
        self.dropped = 0
        """Windows not scored because the worker fell behind (``max_pending`` waiting)."""
        self.scored = self.coughs = 0
        self.errors: list[str] = []
        self._jobs: queue.Queue = queue.Queue(maxsize=max_pending)
        self._buffer: np.ndarray | None = None
        self._buffer_ns = 0  # adc_ns of the buffer's first frame
        self._previous_hit = False
        self._thread: threading.Thread | None = None

    @classmethod
    def from_run(cls, run_dir: str | Path, samplerate: int, **kw: Any) -> LiveDetector:
        """A detector with the model of an ``aerosafe cough train`` run folder."""
        from .classifier import CoughDetector

        return cls(CoughDetector.load(Path(run_dir)), samplerate, **kw)

    # ---- lifecycle ---------------------------------------------------------------------
    def start(self) -> None:
        if self.threaded and self._thread is None:
            self._thread = threading.Thread(target=self._work, name="cough-detector",
                                            daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Score the windows still waiting, end the worker, and record how it went (the
        event ``microphone / detector``: windows scored and dropped, coughs, errors)."""
        if self._thread is not None:
            self._jobs.put(None)
            self._thread.join()
            self._thread = None
        if self.recorder is not None and (self.scored or self.dropped):
            self.recorder.event(SOURCE, "detector", {
                "windows_scored": self.scored, "windows_dropped": self.dropped,
                "coughs": self.coughs, "errors": list(self.errors)})

    # ---- the audio side (the microphone's callback) --------------------------------------
    def feed(self, block: Any) -> None:
        """Append one block; hand every complete window on (never blocks)."""
        frames = np.asarray(block.frames)
        if frames.ndim == 1:
            frames = frames[:, None]
        if self._buffer is None or len(self._buffer) == 0:
            self._buffer, self._buffer_ns = frames.copy(), int(block.adc_ns)
        else:
            self._buffer = np.concatenate([self._buffer, frames])
        while len(self._buffer) >= self.window:
            job = (self._buffer[:self.window].copy(), self._buffer_ns)
            self._buffer = self._buffer[self.hop:]
            self._buffer_ns += round(self.hop / self.samplerate * 1e9)
            if not self.threaded:
                self._score(*job)
                continue
            try:
                self._jobs.put_nowait(job)
            except queue.Full:
                self.dropped += 1

    def take(self) -> list[LiveCough]:
        """The coughs heard since the last call (for the engine's thread)."""
        out = []
        while True:
            try:
                out.append(self.heard.get_nowait())
            except queue.Empty:
                return out

    # ---- the worker side -----------------------------------------------------------------
    def _work(self) -> None:
        while (job := self._jobs.get()) is not None:
            try:
                self._score(*job)
            except Exception as exc:  # keep listening; say why once per kind
                text = f"{type(exc).__name__}: {exc}"
                if text not in self.errors:
                    self.errors.append(text)
                    log.warning("cough detector: %s", text)

    def _score(self, window: np.ndarray, adc_ns: int) -> LiveCough | None:
        fe = self.model.frontend
        mono = to_mono_16k(window, self.samplerate, fe.sample_rate_hz)
        patches = fe.patches(mono)[:1]
        p = float(self.model.predict_patches(patches)[0]) if len(patches) else 0.0
        self.scored += 1
        hit = p >= self.model.threshold
        first = hit and not self._previous_hit
        self._previous_hit = hit
        if not first:
            return None
        cough = LiveCough(adc_ns / 1e9, p, self._cell(window), adc_ns)
        self.coughs += 1
        if self.recorder is not None:
            self.recorder.event(SOURCE, KIND, cough.to_dict(), host_ns=adc_ns)
        self.heard.put(cough)
        return cough

    def _cell(self, window: np.ndarray) -> tuple[int, int] | None:
        bed = self.testbed
        if bed is None or bed.microphone is None or window.shape[1] != bed.microphone.channels:
            return None
        try:
            return tuple(int(v) for v in localize(window.T, self.samplerate, bed).cell)
        except LocalizationError:
            return None
