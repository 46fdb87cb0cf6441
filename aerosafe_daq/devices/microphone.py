"""The microphone array (e.g. a ReSpeaker 4-mic array) through PortAudio, with ``sounddevice``.

:class:`SoundDeviceMicrophone` implements :class:`~aerosafe_daq.devices.base.Microphone`:

- ``connect()`` looks before it opens: the device must exist and accept the profile's channels,
  rate and int16 (``sd.query_devices`` / ``sd.check_input_settings``);
- ``start(callback)`` opens an ``InputStream``. PortAudio's callback only copies the block, its
  frame index and its ADC-time estimate into a bounded queue; a consumer thread turns them into
  :class:`~aerosafe_daq.devices.base.AudioBlock` and calls ``callback`` (sounddevice's recorder
  pattern). A slow consumer never stalls PortAudio: when the queue is full the block is dropped
  and counted, and the next block delivered says ``overflow=True``; its ``first_frame`` jumps
  over the lost frames;
- stamps come from the frame count, re-anchored on drift: see :class:`FrameStamper`;
- PortAudio's status flags are kept: an input overflow or underflow marks the block
  ``overflow=True`` and is counted in :meth:`SoundDeviceMicrophone.stats`.

sounddevice is imported on ``connect()``, so this module (and :class:`FrameStamper`) loads on a
machine without PortAudio; the driver then needs Debian's ``libportaudio2`` and the ``hw`` extra.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from collections.abc import Callable
from types import ModuleType
from typing import TYPE_CHECKING, Any

import numpy as np

from .base import (
    AudioBlock,
    DeviceBase,
    DeviceError,
    DeviceInfo,
    DeviceNotConnectedError,
    DeviceTimeoutError,
)

if TYPE_CHECKING:
    from .registry import DeviceContext

log = logging.getLogger(__name__)

DTYPE = "int16"
DRIFT_LIMIT_S = 0.020
"""Largest accepted gap between a frame-count stamp and PortAudio's ADC time for that block."""
LATE_PERSIST_S = 0.5
"""How long (audio time) estimates must stay late beyond the limit before the anchor follows."""
QUEUE_S = 10.0
"""Audio the queue between PortAudio and the consumer holds before blocks are dropped."""
STOP_TIMEOUT_S = 5.0
"""How long ``stop()`` lets the consumer deliver what is queued before dropping the rest."""
_POLL_S = 0.05
_NS_PER_S = 1_000_000_000


class FrameStamper:
    """Host-clock stamps by frame count, re-anchored when they drift from PortAudio's ADC times.

    Each block comes with an estimate of its first frame's ADC time on the host clock,
    ``host_ns_at_callback - (currentTime - inputBufferAdcTime)``: a duration on PortAudio's clock
    taken off the host clock, so it holds whichever clock PortAudio uses. The estimate is late by
    however long the callback waited (for the GIL, the scheduler), so the stamp is rather
    ``anchor_ns + (first_frame - anchor_frame) * 1e9 / samplerate``, anchored on the first block.
    The anchor moves to a block (its frame, its estimate) when:

    - PortAudio flagged an input overflow on it (``lost``): frames vanished before it, so the
      count no longer maps to time;
    - its estimate is *earlier* than its stamp by more than ``drift_limit_ns``: waiting only makes
      estimates late, so this is the converter's clock running fast (or a device that is not paced
      in real time, such as the ALSA file plugin);
    - estimates stay *later* than the stamps by more than the limit for ``persist_frames`` of
      audio: lasting drift, not jitter. The anchor then moves by the smallest of those lags.

    Between re-anchors stamps advance by exactly ``frames * 1e9 / samplerate`` ns; a re-anchor
    moves them by at least ``drift_limit_ns``. Blocks dropped by the consumer's queue are still
    counted in ``first_frame``, so they need no re-anchor.
    """

    def __init__(self, samplerate_hz: int, drift_limit_ns: int = round(DRIFT_LIMIT_S * 1e9),
                 persist_frames: int | None = None):
        self.samplerate_hz = int(samplerate_hz)
        self.drift_limit_ns = int(drift_limit_ns)
        self.persist_frames = (math.ceil(LATE_PERSIST_S * samplerate_hz)
                               if persist_frames is None else int(persist_frames))
        self.reanchors = 0
        """Times the anchor moved after the first block."""
        self._anchor: tuple[int, int] | None = None  # (frame, ns)
        self._late_since: int | None = None  # first frame of the current run of late blocks
        self._late_min_ns = 0

    def stamp(self, first_frame: int, estimate_ns: int, lost: bool = False) -> int:
        """The host monotonic time (ns) of ``first_frame``, given this block's ADC estimate."""
        if self._anchor is None:
            self._anchor = (first_frame, estimate_ns)
            return estimate_ns
        stamp_ns = self._predict(first_frame)
        error_ns = estimate_ns - stamp_ns
        if lost or error_ns < -self.drift_limit_ns:
            self._move((first_frame, estimate_ns))
            return estimate_ns
        if error_ns <= self.drift_limit_ns:
            self._late_since = None
            return stamp_ns
        if self._late_since is None:
            self._late_since, self._late_min_ns = first_frame, error_ns
        self._late_min_ns = min(self._late_min_ns, error_ns)
        if first_frame - self._late_since < self.persist_frames:
            return stamp_ns
        frame, ns = self._anchor
        self._move((frame, ns + self._late_min_ns))
        return self._predict(first_frame)

    def _predict(self, first_frame: int) -> int:
        frame, ns = self._anchor  # type: ignore[misc]
        return ns + (first_frame - frame) * _NS_PER_S // self.samplerate_hz

    def _move(self, anchor: tuple[int, int]) -> None:
        self._anchor, self._late_since = anchor, None
        self.reanchors += 1


class SoundDeviceMicrophone(DeviceBase):
    """A PortAudio input device read as int16 blocks of ``block`` seconds, stamped on the host.

    ``drift_limit_s``, ``queue_s`` and ``stop_timeout_s`` are tuning knobs with safe defaults
    (see :data:`DRIFT_LIMIT_S`, :data:`QUEUE_S`, :data:`STOP_TIMEOUT_S`); profiles do not set them.
    """

    driver = "sounddevice"

    def __init__(self, role: str, settings: Any, context: DeviceContext, *,
                 drift_limit_s: float = DRIFT_LIMIT_S, queue_s: float = QUEUE_S,
                 stop_timeout_s: float = STOP_TIMEOUT_S):
        super().__init__(role)
        self.settings = settings
        self.clock = context.clock
        self.samplerate = int(settings.samplerate)
        self.channels = int(settings.channels)
        self.block_frames = max(1, round(float(settings.block) * self.samplerate))
        self.latency_s = float(settings.latency)
        self.drift_limit_s = drift_limit_s
        self.queue_s = queue_s
        self.stop_timeout_s = stop_timeout_s
        self._sd: ModuleType | None = None
        self._device: dict[str, Any] | None = None
        self._hostapi = ""
        self._stream: Any = None
        self._thread: threading.Thread | None = None
        self._queue: queue.Queue[tuple[np.ndarray, int, int, bool, bool]] = queue.Queue()
        self._stopping = threading.Event()
        self._discard = threading.Event()
        self._callback: Callable[[AudioBlock], None] | None = None
        self._reset()

    # -- Device -------------------------------------------------------------------------------

    def connect(self) -> None:
        """Find the input device and check it takes the profile's channels, rate and int16."""
        sd = self._sd = _load_sounddevice(self.role)
        device = self._find_device(sd)
        name = device["name"]
        if self.channels > device["max_input_channels"]:
            raise DeviceError(f"input device {name!r} has {device['max_input_channels']} input "
                              f"channels, the profile asks for {self.channels}: set channels: to "
                              "at most that in the device profile", role=self.role)
        try:
            sd.check_input_settings(device=device["index"], channels=self.channels,
                                    dtype=DTYPE, samplerate=self.samplerate)
        except (sd.PortAudioError, ValueError) as exc:
            raise DeviceError(f"input device {name!r} refuses {self.samplerate} Hz x "
                              f"{self.channels} channels {DTYPE} ({_reason(exc)}): set "
                              "samplerate:/channels: in the device profile to what it supports "
                              f"(its default rate is {device['default_samplerate']:g} Hz)",
                              role=self.role) from None
        self._device = device
        self._hostapi = sd.query_hostapis(device["hostapi"])["name"]
        super().connect()

    def close(self) -> None:
        """Stop capturing if running, then let the device go."""
        try:
            self.stop()
        finally:
            super().close()

    def describe(self) -> DeviceInfo:
        """Device name and index, host API, channels, rate (Hz), block (frames), latency (s)."""
        device = self._device or {}
        name = device.get("name", "" if self.settings.device is None else str(self.settings.device))
        return DeviceInfo(self.driver, self.role, product=name, detail={
            "device": name, "index": device.get("index"), "hostapi": self._hostapi,
            "channels": self.channels, "samplerate_hz": self.samplerate, "dtype": DTYPE,
            "block_frames": self.block_frames, "latency_s": self.latency_s})

    # -- Microphone ---------------------------------------------------------------------------

    def start(self, callback: Callable[[AudioBlock], None]) -> None:
        """Open the stream and call ``callback`` with each block, from a consumer thread."""
        self._require()
        if self._stream is not None:
            raise DeviceError("already capturing: call stop() before start()", role=self.role)
        sd, device = self._sd, self._device
        assert sd is not None and device is not None
        self._reset()
        self._callback = callback
        self._queue = queue.Queue(maxsize=max(2, math.ceil(
            self.queue_s * self.samplerate / self.block_frames)))
        self._stopping.clear()
        self._discard.clear()
        try:
            stream = sd.InputStream(device=device["index"], channels=self.channels,
                                    samplerate=self.samplerate, dtype=DTYPE,
                                    blocksize=self.block_frames, latency=self.latency_s,
                                    callback=self._on_audio)
        except (sd.PortAudioError, ValueError) as exc:
            raise DeviceError(f"cannot open input device {device['name']!r} ({_reason(exc)}): "
                              "check that no other program holds it (fuser -v /dev/snd/*)",
                              role=self.role) from None
        self._thread = threading.Thread(target=self._consume, name=f"{self.role}-audio",
                                        daemon=True)
        self._thread.start()
        self._stream = stream
        try:
            stream.start()
        except sd.PortAudioError as exc:
            self.stop()
            raise DeviceError(f"cannot start input device {device['name']!r} "
                              f"({_reason(exc)}): unplug and replug it, then retry",
                              role=self.role) from None

    def stop(self) -> None:
        """Stop the stream, deliver what is queued, and join the consumer thread."""
        stream, self._stream = self._stream, None
        if stream is None:
            return
        sd = self._sd
        assert sd is not None
        try:
            try:
                stream.stop()
            finally:
                stream.close()
        except sd.PortAudioError as exc:
            raise DeviceError(f"stopping input device failed ({_reason(exc)}): the recording "
                              "up to here is kept", role=self.role) from None
        finally:
            self._join()

    def stats(self) -> dict[str, int]:
        """Counters of the current (or last) capture: what PortAudio flagged, what was lost."""
        return {"frames_captured": self._next_frame, "blocks_delivered": self.blocks_delivered,
                "overflows": self.overflows, "underflows": self.underflows,
                "dropped_blocks": self.dropped_blocks, "dropped_frames": self.dropped_frames,
                "reanchors": self._stamper.reanchors, "callback_errors": self.callback_errors}

    # -- internals ----------------------------------------------------------------------------

    def _find_device(self, sd: ModuleType) -> dict[str, Any]:
        """The input device the profile names (index, exact name or unique substring)."""
        wanted = self.settings.device
        try:
            devices = [dict(d) for d in sd.query_devices()]
            hostapis = [h["name"] for h in sd.query_hostapis()]
        except sd.PortAudioError as exc:
            raise DeviceNotConnectedError(f"PortAudio cannot list devices ({_reason(exc)}): "
                                          "check the sound system (arecord -l)",
                                          role=self.role) from None
        inputs = [d for d in devices if d["max_input_channels"] > 0]
        found = "; ".join(f"[{d['index']}] {d['name']}" for d in inputs) or "none"
        if wanted is None:
            matches = [d for d in inputs if d["index"] == _default_input(sd)]
            what = "no default input device"
        elif isinstance(wanted, int):
            matches = [d for d in inputs if d["index"] == wanted]
            what = f"no input device with index {wanted}"
        else:
            matches = [d for d in inputs if d["name"] == wanted] or [
                d for d in inputs
                if wanted.lower() in f"{d['name']}, {hostapis[d['hostapi']]}".lower()]
            what = f"no input device matching {wanted!r}"
        if not matches:
            raise DeviceNotConnectedError(f"{what} (input devices found: {found}): plug it in, "
                                          "or set device: in the device profile to one of these",
                                          role=self.role)
        if len(matches) > 1:
            several = "; ".join(f"[{d['index']}] {d['name']}" for d in matches)
            raise DeviceError(f"input device {wanted!r} matches several ({several}): set device: "
                              "to the index or the full name", role=self.role)
        return matches[0]

    def _reset(self) -> None:
        self._next_frame = 0
        self._mark_next = False
        self.blocks_delivered = self.overflows = self.underflows = 0
        self.dropped_blocks = self.dropped_frames = self.callback_errors = 0
        self._stamper = FrameStamper(self.samplerate, round(self.drift_limit_s * 1e9))

    def _on_audio(self, indata: np.ndarray, frames: int, time_info: Any, status: Any) -> None:
        # PortAudio's thread: copy and queue, nothing that may block or raise.
        host_ns = self.clock.monotonic_ns()
        first = self._next_frame
        self._next_frame = first + frames
        lost = bool(status.input_overflow)
        self.overflows += lost
        self.underflows += bool(status.input_underflow)
        adc_s, now_s = time_info.inputBufferAdcTime, time_info.currentTime
        lag_ns = round((now_s - adc_s) * 1e9) if adc_s > 0 and now_s >= adc_s else 0
        flagged = lost or bool(status.input_underflow) or self._mark_next
        try:
            self._queue.put_nowait((indata.copy(), first, host_ns - lag_ns, lost, flagged))
        except queue.Full:
            self.dropped_blocks += 1
            self.dropped_frames += frames
            self._mark_next = True
            return
        self._mark_next = False

    def _consume(self) -> None:
        while True:
            try:
                frames, first, estimate_ns, lost, flagged = self._queue.get(timeout=_POLL_S)
            except queue.Empty:
                if self._stopping.is_set():
                    return
                continue
            if self._discard.is_set():
                self.dropped_blocks += 1
                self.dropped_frames += len(frames)
                continue
            adc_ns = self._stamper.stamp(first, estimate_ns, lost)
            self.blocks_delivered += 1
            try:
                self._callback(AudioBlock(frames, adc_ns, first, flagged))  # type: ignore[misc]
            except Exception:
                # A consumer bug must not end acquisition: log the first, count them all.
                self.callback_errors += 1
                if self.callback_errors == 1:
                    log.exception("%s: audio callback failed (further failures only counted)",
                                  self.role)

    def _join(self) -> None:
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._stopping.set()
        if thread is threading.current_thread():  # stop() from the callback: it ends on return
            return
        thread.join(self.stop_timeout_s)
        if thread.is_alive():
            self._discard.set()
            thread.join(1.0)
        if thread.is_alive():
            raise DeviceTimeoutError(f"the audio callback has not returned {self.stop_timeout_s:g}"
                                     " s after stop(): it must not block", role=self.role)


def _load_sounddevice(role: str) -> ModuleType:
    try:
        import sounddevice
    except ImportError:
        raise DeviceError("the sounddevice driver needs the sounddevice package: pip install "
                          "'aerosafe-daq[hw]'", role=role) from None
    except OSError as exc:
        raise DeviceError(f"PortAudio could not be loaded ({exc}): install it (Debian: "
                          "apt-get install libportaudio2)", role=role) from None
    return sounddevice


def _default_input(sd: ModuleType) -> int:
    """PortAudio's default input device, or -1 when there is none."""
    try:
        return int(sd.query_devices(kind="input")["index"])
    except (sd.PortAudioError, ValueError):
        return -1


def _reason(exc: Exception) -> str:
    """PortAudio's own words, without sounddevice's error-code suffix."""
    return str(exc.args[0]) if exc.args else type(exc).__name__
