"""Labelled cough clips from the folder layouts users bring.

:func:`read_dataset` recognizes a folder by its layout and returns :class:`~.synth.Clip` rows
(``label`` cough or other, ``kind``, ``source`` for leak-free splits):

- the synthetic layout (``clips.csv``, :mod:`.synth`);
- ESC-50: ``audio/{fold}-{clip}-{take}-{target}.wav`` and ``meta/esc50.csv``; coughing is
  target 24; the source is the Freesound clip (``src_file``);
- COUGHVID: ``<uuid>.webm|.ogg|.wav`` (+ ``<uuid>.json``) and ``metadata_compiled.csv``;
  cough when ``cough_detected >= 0.8``, other below 0.2, in between left out; the source is
  the uuid. soundfile cannot decode WebM: convert those files to OGG or WAV first;
- FluSense: a Praat TextGrid (long text format) beside each clip, tier ``word``; every labelled
  interval is one clip (cough; speech; anything else is other; silence and empty left out);
  the source is the recording;
- Coswara: ``<date>/<id>/cough-heavy.wav`` ... and ``combined_data.csv``; cough-heavy and
  cough-shallow are coughs, counting is speech, breathing and vowels are other; the source is
  the participant.

Real recorded non-cough audio (and a few real coughs) from PyPI wheels and Debian packages is
:mod:`.real`'s.
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

from ..errors import ModelError
from .synth import CLIPS_CSV, Clip, read_clips

ESC50_COUGH_TARGET = 24
COUGHVID_COUGH, COUGHVID_OTHER = 0.8, 0.2
AUDIO_SUFFIXES = (".wav", ".flac", ".ogg", ".webm")


class DatasetError(ModelError):
    """A data folder in no layout we read, or with a broken metadata file."""


def read_dataset(folder: Path) -> list[Clip]:
    """The clips of ``folder``, whatever its layout (see the module docstring)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DatasetError(f"{folder}: no such folder")
    if (folder / CLIPS_CSV).exists():
        return read_clips(folder)
    if (folder / "meta" / "esc50.csv").exists():
        return read_esc50(folder)
    if (folder / "metadata_compiled.csv").exists():
        return read_coughvid(folder)
    if (folder / "combined_data.csv").exists() or any(folder.glob("*/*/cough-heavy.wav")):
        return read_coswara(folder)
    if any(folder.rglob("*.TextGrid")):
        return read_flusense(folder)
    raise DatasetError(f"{folder}: not a clip folder (clips.csv), ESC-50, COUGHVID, FluSense "
                       "or Coswara layout")


def _rows(path: Path) -> list[dict[str, str]]:
    try:
        with open(path, newline="") as f:
            return list(csv.DictReader(f))
    except (OSError, csv.Error) as exc:
        raise DatasetError(f"{path}: cannot read ({exc})") from None


def read_esc50(folder: Path) -> list[Clip]:
    clips = []
    for row in _rows(folder / "meta" / "esc50.csv"):
        try:
            target = int(row["target"])
            name = row["filename"]
        except (KeyError, ValueError):
            raise DatasetError(f"{folder / 'meta' / 'esc50.csv'}: needs filename and target "
                               "columns") from None
        cough = target == ESC50_COUGH_TARGET
        clips.append(Clip(folder / "audio" / name, "cough" if cough else "other",
                          "cough" if cough else row.get("category", "other"),
                          f"esc50-{row.get('src_file') or name}"))
    return clips


def read_coughvid(folder: Path) -> list[Clip]:
    clips = []
    for row in _rows(folder / "metadata_compiled.csv"):
        try:
            uuid, p = row["uuid"], float(row["cough_detected"] or "nan")
        except (KeyError, ValueError):
            continue
        if p != p or COUGHVID_OTHER <= p < COUGHVID_COUGH:
            continue
        label = "cough" if p >= COUGHVID_COUGH else "other"
        path = next((folder / f"{uuid}{s}" for s in AUDIO_SUFFIXES
                     if (folder / f"{uuid}{s}").exists()), None)
        if path is not None:
            clips.append(Clip(path, label, label, f"coughvid-{uuid}"))
    return clips


def read_coswara(folder: Path) -> list[Clip]:
    kinds = {"cough-heavy": "cough", "cough-shallow": "cough", "counting-normal": "speech",
             "counting-fast": "speech"}
    clips = []
    for path in sorted(folder.glob("*/*/*.wav")):
        kind = kinds.get(path.stem, "other")
        clips.append(Clip(path, "cough" if kind == "cough" else "other", kind,
                          f"coswara-{path.parent.name}"))
    return clips


def read_flusense(folder: Path) -> list[Clip]:
    clips = []
    for grid in sorted(folder.rglob("*.TextGrid")):
        audio = next((grid.with_suffix(s) for s in AUDIO_SUFFIXES
                      if grid.with_suffix(s).exists()), None)
        if audio is None:
            continue
        for start, end, text in textgrid_intervals(grid, "word"):
            label = text.strip().lower()
            if label in ("", "silence"):
                continue
            kind = label if label in ("cough", "speech") else "other"
            clips.append(Clip(audio, "cough" if kind == "cough" else "other", kind,
                              f"flusense-{grid.stem}", start, end))
    return clips


_FIELD = re.compile(r'^\s*(xmin|xmax|text|name|class)\s*=\s*(.*?)\s*$')


def textgrid_intervals(path: Path, tier: str) -> list[tuple[float, float, str]]:
    """``(start_s, end_s, text)`` of every interval of ``tier`` in a long-format TextGrid."""
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read ({exc})") from None
    out: list[tuple[float, float, str]] = []
    current_tier, in_interval = None, False
    xmin = xmax = None
    for line in lines:
        stripped = line.strip()
        if stripped.startswith("item ["):
            current_tier, in_interval = None, False
        elif stripped.startswith("intervals ["):
            in_interval, xmin, xmax = True, None, None
        m = _FIELD.match(line)
        if not m:
            continue
        key, value = m.groups()
        if key == "name" and not in_interval:
            current_tier = value.strip('"')
        elif in_interval and current_tier == tier:
            if key == "xmin":
                xmin = float(value)
            elif key == "xmax":
                xmax = float(value)
            elif key == "text" and xmin is not None and xmax is not None:
                out.append((xmin, xmax, value.strip('"')))
    return out
