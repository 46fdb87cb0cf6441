"""Per-trial FLAC files of the microphone audio: ``audio/trial-NNNN.flac`` in a session folder.

The MCAP's ``/audio/<mic>`` topic stays the source of truth; these files are the copy people
listen to and feed to audio tools. FLAC because it is lossless (the int16 samples come back
bit-exact), about half the size of raw PCM for room audio, and read by every audio tool.

- :class:`TrialAudio` writes them live, from the recorder's writer thread: one file per trial
  and microphone, opened on the trial's first block, written as ``audio/.NAME.tmp`` and renamed
  to its final name when the trial ends (or at :meth:`~TrialAudio.close`).
- :func:`export_audio` rebuilds them from the MCAP's audio messages (``aerosafe recover``).
- :func:`trial_of` says which trial a message's log time falls in.

Names: ``trial-NNNN.flac`` (4-digit trial index) for the session's first (primary)
microphone; any other microphone gets ``trial-NNNN-<mic>.flac``.
"""

from __future__ import annotations

import bisect
import contextlib
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import soundfile as sf

from ..errors import AerosafeError
from .export import _replace_atomic

AUDIO_DIR = "audio"
AUDIO_TOPIC_PREFIX = "/audio/"
_MIC_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")


class AudioExportError(AerosafeError, RuntimeError):
    """A trial's FLAC file could not be opened, written or finished; the message names it.

    ``paths`` are the files that were written all the same (set by :func:`export_audio`).
    """

    def __init__(self, message: str, *, paths: Sequence[Path] = ()):
        super().__init__(message)
        self.paths = list(paths)


def audio_name(trial: int, mic: str | None = None) -> str:
    """File name of ``trial``'s audio: ``trial-NNNN.flac``, or ``trial-NNNN-<mic>.flac``."""
    return f"trial-{trial:04d}.flac" if mic is None else f"trial-{trial:04d}-{mic}.flac"


@dataclass
class _Open:
    file: sf.SoundFile
    tmp: Path
    path: Path
    samplerate: int
    channels: int


class TrialAudio:
    """Writes each trial's microphone audio to its own FLAC file, from one thread.

    :meth:`write` is cheap per block (the file is opened once, on the trial's first block) and
    never raises for a bad block (not int16, not 1-D or 2-D, no channels): it drops it and
    counts it in ``dropped_blocks``. It raises :class:`AudioExportError` only when a file
    cannot be opened or written, or when a block's samplerate or channel count differs from
    its file's; the file is then ended (what it holds is kept under its final name) and later
    blocks of that trial and microphone are dropped. A trial ended here stays ended (its late
    blocks are dropped, not written over its file) until :meth:`begin_trial` runs it again:
    the new attempt's file then replaces the earlier one at its end, as an existing file is
    replaced when a resumed session re-runs a trial (the last attempt is the trial's, as in
    the tables).

    ``primary_mic`` is the microphone whose files get the plain name; by default the first one
    written.
    """

    def __init__(self, session_dir: str | Path, *, primary_mic: str | None = None):
        self.dir = Path(session_dir) / AUDIO_DIR
        self.primary_mic = primary_mic
        self.dropped_blocks = 0
        self.last_error: str | None = None
        self.written: list[Path] = []
        """Final paths of the files finished so far, each once, in the order they were finished."""
        self._open: dict[tuple[int, str], _Open] = {}
        self._ended_trials: set[int] = set()
        self._ended_files: set[tuple[int, str]] = set()

    def write(self, mic: str, trial: int, frames: np.ndarray, samplerate: int) -> None:
        """Append int16 ``frames`` (``(n, channels)`` or ``(n,)``) to its trial's file."""
        key = (trial, mic)
        frames = np.asarray(frames)
        if frames.ndim == 1:
            frames = frames[:, None]
        if (frames.ndim != 2 or frames.shape[1] == 0 or frames.dtype.kind != "i"
                or frames.dtype.itemsize != 2):
            self._drop(f"{mic} trial {trial}: block of {frames.dtype} {frames.shape} "
                       "is not int16 (frames, channels)")
            return
        if trial in self._ended_trials or key in self._ended_files:
            self._drop(f"{mic} trial {trial}: block after the trial's file was ended")
            return
        if len(frames) == 0:
            return
        out = self._open.get(key)
        if out is None:
            out = self._open[key] = self._start(mic, trial, samplerate, frames.shape[1])
        elif out.samplerate != samplerate or out.channels != frames.shape[1]:
            self._end(key)
            raise AudioExportError(
                f"{mic} trial {trial}: block is {frames.shape[1]} ch at {samplerate} Hz but "
                f"{out.path.name} is {out.channels} ch at {out.samplerate} Hz; the file is "
                "ended with what it had and later blocks of this trial are dropped")
        try:
            out.file.write(np.ascontiguousarray(frames, dtype=np.int16))
        except (RuntimeError, OSError) as exc:
            self._end(key)
            raise AudioExportError(f"{mic} trial {trial}: cannot write {out.tmp}: {exc}; "
                                   "the file is ended with what it had") from exc

    def begin_trial(self, trial: int) -> None:
        """Accept blocks of ``trial`` again after it ended here (a new attempt of it)."""
        self._ended_trials.discard(trial)
        self._ended_files = {k for k in self._ended_files if k[0] != trial}

    def end_trial(self, trial: int) -> list[Path]:
        """Finish every open file of ``trial`` under its final name; returns their paths."""
        self._ended_trials.add(trial)
        return self._end_all([k for k in self._open if k[0] == trial])

    def close(self) -> list[Path]:
        """End every open trial, keeping what was recorded; returns the files finished."""
        return self._end_all(list(self._open))

    def __enter__(self) -> TrialAudio:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _path(self, mic: str, trial: int) -> Path:
        if self.primary_mic is None:
            self.primary_mic = mic
        if mic == self.primary_mic:
            return self.dir / audio_name(trial)
        if not _MIC_NAME.fullmatch(mic):
            raise AudioExportError(f"microphone name {mic!r} (trial {trial}) cannot be part of "
                                   "a file name: use letters, digits, '_', '-' or '.'")
        return self.dir / audio_name(trial, mic)

    def _start(self, mic: str, trial: int, samplerate: int, channels: int) -> _Open:
        path = self._path(mic, trial)
        tmp = path.with_name(f".{path.name}.tmp")
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            file = sf.SoundFile(tmp, "w", samplerate, channels, subtype="PCM_16", format="FLAC")
        except (RuntimeError, OSError, ValueError, TypeError) as exc:
            self._ended_files.add((trial, mic))
            with contextlib.suppress(OSError):
                tmp.unlink(missing_ok=True)
            raise AudioExportError(f"{mic} trial {trial}: cannot open {tmp} as {channels} ch "
                                   f"FLAC at {samplerate} Hz: {exc}") from exc
        return _Open(file, tmp, path, int(samplerate), int(channels))

    def _end(self, key: tuple[int, str]) -> Path:
        out = self._open.pop(key)
        self._ended_files.add(key)
        try:
            out.file.close()
            _replace_atomic(out.tmp, out.path)
        except (RuntimeError, OSError) as exc:
            raise AudioExportError(f"{key[1]} trial {key[0]}: cannot finish {out.path}: "
                                   f"{exc}") from exc
        finally:
            with contextlib.suppress(OSError):
                out.tmp.unlink(missing_ok=True)
        if out.path in self.written:  # a trial run again: its file was replaced
            self.written.remove(out.path)
        self.written.append(out.path)
        return out.path

    def _end_all(self, keys: list[tuple[int, str]]) -> list[Path]:
        done, errors = [], []
        for key in keys:
            try:
                done.append(self._end(key))
            except AudioExportError as exc:
                errors.append(str(exc))
        if errors:
            raise AudioExportError("; ".join(errors))
        return done

    def _drop(self, why: str) -> None:
        self.dropped_blocks += 1
        self.last_error = why


def export_audio(session_dir: str | Path,
                 messages: Iterable[tuple[str, int | None, bytes]], *,
                 primary_mic: str | None = None) -> list[Path]:
    """Rebuild the session's FLAC files from ``(topic, trial, data)`` audio messages.

    ``data`` is an ``/audio/<mic>`` message as :func:`~.schema.encode_audio` wrote it (a
    foxglove.RawAudio, or an older recording's ``x-aerosafe-pcm`` one); other
    topics and messages with ``trial`` None are skipped. Give the messages in log-time order:
    a trial's file is finished when a message of another trial comes, and a trial that comes
    back later is a new attempt whose file replaces the earlier one. Every file that can be
    is written; problems (a message that does not decode, a format change within a file) are
    raised together at the end as one
    :class:`AudioExportError` whose ``paths`` are the files written. Returns those paths.
    """
    from .schema import decode_audio

    audio = TrialAudio(session_dir, primary_mic=primary_mic)
    problems: list[str] = []
    current: int | None = None
    try:
        for topic, trial, data in messages:
            if trial is None or not topic.startswith(AUDIO_TOPIC_PREFIX):
                continue
            mic = topic[len(AUDIO_TOPIC_PREFIX):]
            if trial != current:
                if current is not None:
                    audio.end_trial(current)
                audio.begin_trial(trial)
                current = trial
            try:
                block = decode_audio(data)
            except (ValueError, KeyError, TypeError) as exc:
                problems.append(f"{topic} trial {trial}: message does not decode: {exc}")
                continue
            try:
                audio.write(mic, trial, block["frames"], int(block["samplerate"]))
            except AudioExportError as exc:
                problems.append(str(exc))
    finally:
        try:
            audio.close()
        except AudioExportError as exc:
            problems.append(str(exc))
    if audio.dropped_blocks:
        problems.append(f"{audio.dropped_blocks} block(s) dropped, last: {audio.last_error}")
    if problems:
        raise AudioExportError(f"{session_dir}: audio export: " + "; ".join(problems),
                               paths=audio.written)
    return list(audio.written)


def trial_of(log_ns: int, spans: Sequence[tuple[int, int, int | None]]) -> int | None:
    """The trial whose ``[start_ns, end_ns)`` holds ``log_ns``, or None.

    ``spans`` are ``(trial, start_ns, end_ns)`` sorted by ``start_ns``; ``end_ns`` None is a
    trial that never ended, which runs until the next trial's start. O(log n) per call.
    """
    i = bisect.bisect_right(spans, log_ns, key=lambda span: span[1]) - 1
    if i < 0:
        return None
    trial, _, end_ns = spans[i]
    return trial if end_ns is None or log_ns < end_ns else None
