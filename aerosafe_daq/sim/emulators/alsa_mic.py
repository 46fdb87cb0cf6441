"""A fake ALSA capture device: the real PortAudio/ALSA path for the microphone driver, no hardware.

ALSA's ``file`` plugin reads capture data from its ``infile``; over an inline ``null`` slave it is
a capture device (``fakemic``) that returns the file's interleaved frames, read in the stream's
own format and channel count. :func:`fake_alsa_mic` writes the file and an ``.asoundrc``
defining the device into a HOME folder the caller owns, and gives the environment to run under.

What this device does, as seen with alsa-lib 1.2.8 and PortAudio 19.6:

- it is not paced in real time: PortAudio's callbacks come as fast as they can run;
- after the file's last frame it keeps delivering stale buffer contents, so compare only the
  first ``frames`` of a capture with the samples written;
- it accepts 1 to 128 channels and 1000 to 384000 Hz, whatever the file holds.

ALSA's configuration is read when PortAudio initialises (sounddevice does that at import), so
the environment must be in place before: give :attr:`FakeMic.env` to a child process.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEVICE = "fakemic"
PATTERN_STEPS = (1, 3, 7, 13)
"""Per-channel increments of :func:`pattern` (channel ``c`` uses ``PATTERN_STEPS[c % 4]``)."""


def pattern(frames: int, channels: int = 4) -> np.ndarray:
    """A known int16 signal of shape ``(frames, channels)``, different in every channel.

    Channel ``c`` at frame ``n`` is ``(n * step_c + 8192 * c) mod 65536 - 32768``: a ramp whose
    consecutive frames differ, covering negative and positive values, so a swapped channel, a
    lost, repeated or reordered frame and a byte-order mistake all show.
    """
    n = np.arange(frames, dtype=np.int64)[:, None]
    steps = np.array([PATTERN_STEPS[c % len(PATTERN_STEPS)] for c in range(channels)])
    offsets = 8192 * np.arange(channels)
    return ((n * steps + offsets) % 65536 - 32768).astype(np.int16)


def write_raw(path: Path, samples: np.ndarray) -> Path:
    """Write ``(frames, channels)`` samples as interleaved little-endian int16 (ALSA S16_LE)."""
    data = np.asarray(samples)
    if data.ndim != 2 or data.shape[0] == 0 or data.shape[1] == 0:
        raise ValueError(f"samples must have shape (frames, channels), got {data.shape}")
    integral = np.issubdtype(data.dtype, np.integer)
    if not integral or data.min() < -32768 or data.max() > 32767:
        raise ValueError(f"samples must be int16 values, got {data.dtype} in "
                         f"[{data.min()}, {data.max()}]")
    path = Path(path)
    path.write_bytes(np.ascontiguousarray(data, dtype="<i2").tobytes())
    return path


def asoundrc(raw_path: Path, name: str = DEVICE) -> str:
    """The ``.asoundrc`` text defining capture device ``name`` that reads ``raw_path``."""
    raw = str(Path(raw_path).resolve())
    if '"' in raw or "\\" in raw or not name.isidentifier():
        raise ValueError(f"cannot write {raw!r} / device {name!r} into an ALSA configuration")
    # The slave is inline so that PortAudio lists only the fake device, not a separate null one.
    return (f"pcm.{name} {{\n"
            "    type file\n"
            "    slave.pcm { type null }\n"
            '    file "/dev/null"\n'
            f'    infile "{raw}"\n'
            '    format "raw"\n'
            "}\n")


@dataclass(frozen=True)
class FakeMic:
    """A fake capture device written into ``home``; run PortAudio under ``env`` to see it."""

    name: str
    home: Path
    raw_path: Path
    asoundrc_path: Path
    frames: int
    channels: int
    env: dict[str, str]


@contextmanager
def fake_alsa_mic(home: Path, samples: np.ndarray, *, name: str = DEVICE,
                  base_env: Mapping[str, str] | None = None) -> Iterator[FakeMic]:
    """Write ``samples`` and an ``.asoundrc`` for device ``name`` into ``home``; remove on exit.

    ``env`` is ``base_env`` (default: this process's environment) with ``HOME`` set to ``home``,
    ``XDG_CONFIG_HOME`` pointed inside it and ``ALSA_CONFIG_PATH`` removed, so ALSA loads its
    system configuration plus this ``.asoundrc`` only. An existing ``.asoundrc`` is never
    overwritten: pass an empty folder.
    """
    home = Path(home).resolve()
    rc_path = home / ".asoundrc"
    if rc_path.exists():
        raise FileExistsError(f"{rc_path} exists: give fake_alsa_mic an empty HOME folder")
    data = np.asarray(samples)
    raw_path = write_raw(home / f"{name}.raw", data)
    try:
        rc_path.write_text(asoundrc(raw_path, name))
        env = dict(os.environ if base_env is None else base_env)
        env.pop("ALSA_CONFIG_PATH", None)
        env.update(HOME=str(home), XDG_CONFIG_HOME=str(home / ".config"))
        yield FakeMic(name, home, raw_path, rc_path, data.shape[0], data.shape[1], env)
    finally:
        rc_path.unlink(missing_ok=True)
        raw_path.unlink(missing_ok=True)
