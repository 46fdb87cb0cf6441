"""The live cough detector of the engine: microphone blocks in, cough events out.

:meth:`LiveDetector.feed` is called from the microphone's callback with each
:class:`~aerosafe_daq.devices.base.AudioBlock`; it only appends the block to a buffer and hands
each complete window (0.975 s: one 96-frame patch) to a worker thread, a window starting every
``hop_s`` of the model (0.24 s), so the audio callback never waits on the network. The worker
mixes the window to mono at 16 kHz and scores it with the model's ``predict_patches``; an
:class:`~aerosafe_daq.audio.events.EventStream` turns the scores and the sound level into one
event per cough, with the cough's onset and offset, as ``aerosafe cough detect`` does for a
file (:func:`~aerosafe_daq.audio.events.find_events`). An event is final about one window
after its onset. Each cough's multichannel audio, from its onset, is localized
(:func:`~aerosafe_daq.audio.localize.localize`) to a testbed cell. Each cough is

- recorded as the event ``microphone / cough_detected`` with ``{"t_s", "end_s",
  "confidence", "cell"}`` (``t_s``, ``end_s``: the cough's onset and offset on the session
  clock, seconds; ``cell``: ``[row, col]`` or ``None`` when it could not be localized),
  stamped at the cough's onset;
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
from .events import DEFAULT_HOP_S, Detection, EventStream, event_dict
from .frontend import to_mono_16k
from .localize import LocalizationError, localize

log = logging.getLogger(__name__)
SOURCE, KIND = "microphone", "cough_detected"


@dataclass(frozen=True)
class LiveCough:
    """One cough the detector heard: its onset on the clock, the cough probability, the
    estimated cell (``None``: not localized), the onset's ``adc_ns`` and the offset."""

    t_s: float
    confidence: float
    cell: tuple[int, int] | None
    adc_ns: int
    end_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return event_dict(self)


class LiveDetector:
    """Cough detection on a live stream of ``(frames, channels)`` int16 blocks.

    ``model``: anything with ``frontend`` (a :class:`~aerosafe_daq.audio.frontend.FrontEnd`),
    ``threshold``, ``hop_s`` and ``predict_patches(patches) -> probabilities`` (a
    :class:`~aerosafe_daq.audio.pretrained.YamnetCoughDetector` or
    :class:`~aerosafe_daq.audio.classifier.CoughDetector`). ``recorder``: where the events go
    (``None``: nowhere). ``testbed``: the array geometry for the cells (``None`` or no array:
    every cell is ``None``)."""

    def __init__(self, model: Any, samplerate: int, *, testbed: Testbed | None = None,
                 recorder: Any = None, threaded: bool = True, max_pending: int = 8):
        self.model, self.samplerate = model, int(samplerate)
        self.testbed, self.recorder, self.threaded = testbed, recorder, threaded
        fe = model.frontend
        self.window = int(np.ceil(fe.patch_samples * self.samplerate / fe.sample_rate_hz))
        self.hop_s = float(getattr(model, "hop_s", DEFAULT_HOP_S))
        self.hop = round(self.hop_s * self.samplerate)
        self.hop_16k = round(self.hop_s * fe.sample_rate_hz)
        self.events = EventStream(fe.sample_rate_hz, fe.patch_s, model.threshold)
        self._origin_ns: int | None = None
        self._recent: list[tuple[int, np.ndarray]] = []  # (adc_ns, window) to localize
        self.heard: queue.Queue[LiveCough] = queue.Queue()
        self.dropped = 0
        """Windows not scored because the worker fell behind (``max_pending`` waiting)."""
        self.scored = self.coughs = 0
        self.errors: list[str] = []
        self._jobs: queue.Queue = queue.Queue(maxsize=max_pending)
        self._buffer: np.ndarray | None = None
        self._buffer_ns = 0  # adc_ns of the buffer's first frame
        self._thread: threading.Thread | None = None

    @classmethod
    def from_run(cls, run_dir: str | Path, samplerate: int, **kw: Any) -> LiveDetector:
        """A detector with the model of an ``aerosafe cough train`` run folder."""
        from .pretrained import load_detector

        return cls(load_detector(Path(run_dir)), samplerate, **kw)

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
        for event in self.events.ready(final=True):
            self._emit(event)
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

    def _score(self, window: np.ndarray, adc_ns: int) -> list[LiveCough]:
        fe = self.model.frontend
        if self._origin_ns is None:
            self._origin_ns = adc_ns
        mono = to_mono_16k(window, self.samplerate, fe.sample_rate_hz)
        patches = fe.patches(mono)[:1]
        p = float(self.model.predict_patches(patches)[0]) if len(patches) else 0.0
        self.scored += 1
        self._recent = [(ns, w) for ns, w in self._recent
                        if adc_ns - ns < 4 * fe.patch_s * 1e9] + [(adc_ns, window)]
        self.events.add_audio(mono[:self.hop_16k])
        start_s = (adc_ns - self._origin_ns) / 1e9
        return [self._emit(e) for e in self.events.add_score(start_s, p)]

    def _emit(self, event: Detection) -> LiveCough:
        assert self._origin_ns is not None
        onset_ns = self._origin_ns + round(event.t_s * 1e9)
        end_s = None if event.end_s is None else (self._origin_ns / 1e9 + event.end_s)
        cough = LiveCough(onset_ns / 1e9, event.confidence, self._cell_at(onset_ns), onset_ns,
                          end_s)
        self.coughs += 1
        if self.recorder is not None:
            self.recorder.event(SOURCE, KIND, cough.to_dict(), host_ns=onset_ns)
        self.heard.put(cough)
        return cough

    def _cell_at(self, onset_ns: int) -> tuple[int, int] | None:
        """The cell of the window that starts nearest the onset (at or before it)."""
        before = [(ns, w) for ns, w in self._recent if ns <= onset_ns] or self._recent[:1]
        return self._cell(before[-1][1]) if before else None

    def _cell(self, window: np.ndarray) -> tuple[int, int] | None:
        bed = self.testbed
        if bed is None or bed.microphone is None or window.shape[1] != bed.microphone.channels:
            return None
        try:
            return tuple(int(v) for v in localize(window.T, self.samplerate, bed).cell)
        except LocalizationError:
            return None
