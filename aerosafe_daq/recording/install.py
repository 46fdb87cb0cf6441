"""Put what ``aerosafe recover`` rebuilt into a session folder without losing what is there.

A salvage can hold less than the folder does: a truncated or damaged copy of a complete
session's recording gives back part of it, while the tables written during the run are whole.
So nothing is overwritten unless the rebuilt copy is no worse:

- each rebuilt table is first written beside its table as ``NAME.recovered.parquet``
  (``pm.recovered.parquet``...). It replaces the table only when it has at least as many rows
  and, for ``trials.parquet``, loses no trial and turns no trial that ended (``done``,
  ``skipped``, ``aborted``, ``interrupted``) back into an open one (``torn``). Otherwise the
  table stays and the salvage is left beside it to look at;
- a rebuilt FLAC file replaces the trial's file only when it has at least as many frames;
- whatever is replaced is kept first, under ``previous/<UTC time>/`` with its own name
  (``previous/20250101T120000Z/pm.parquet``, ``.../audio/trial-0001.flac``);
- a rebuilt copy identical to what is there changes nothing.
"""

from __future__ import annotations

import filecmp
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from .export import TRIALS_NAME, write_table_atomic

PREVIOUS_DIR = "previous"
OPEN_STATUSES = ("torn", "running", "unfinished")
"""Trial statuses of an attempt that did not end (the recovered, live and finished names)."""


@dataclass
class Placed:
    """What became of one rebuilt table or audio file."""

    name: str
    outcome: str
    """``new`` (there was none), ``replaced``, ``same`` (identical: nothing done) or ``kept``
    (the folder's copy is better; the salvage is in ``aside``, for a table)."""
    before: int | None
    """Rows (a table) or frames (audio) of the folder's copy; None when there was none or it
    could not be read."""
    after: int
    """Rows or frames of the rebuilt copy."""
    aside: Path | None = None
    """Where the replaced copy was kept, or where the salvage was left beside a kept table."""
    why: str | None = None
    """Why a table was kept."""


class Previous:
    """``previous/<UTC time>/`` of a session folder, made when first needed."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.dir: Path | None = None

    def keep(self, path: Path, relative: str) -> Path:
        """A copy of ``path`` (a hard link where the file system allows) at ``relative``."""
        if self.dir is None:
            stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
            self.dir, n = self.folder / PREVIOUS_DIR / stamp, 1
            while self.dir.exists():
                self.dir, n = self.folder / PREVIOUS_DIR / f"{stamp}-{n}", n + 1
        dest = self.dir / relative
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(path, dest)
        except OSError:
            shutil.copy2(path, dest)
        return dest


def recovered_name(path: Path) -> Path:
    """``pm.parquet`` -> ``pm.recovered.parquet``."""
    return path.with_name(f"{path.stem}.recovered{path.suffix}")


def install_table(folder: Path, name: str, table: pa.Table, previous: Previous) -> Placed:
    """Put the rebuilt ``table`` at ``folder/name`` if it is no worse than the one there."""
    path = folder / name
    if not path.exists():
        write_table_atomic(table, path)
        return Placed(name, "new", None, table.num_rows)
    try:
        old: pa.Table | None = pq.read_table(path)
    except (OSError, pa.ArrowException):
        old = None  # unreadable: anything is better, and it is kept all the same
    if old is not None and old.equals(table):
        recovered_name(path).unlink(missing_ok=True)
        return Placed(name, "same", old.num_rows, table.num_rows)
    beside = recovered_name(path)
    write_table_atomic(table, beside)
    why = worse(name, old, table) if old is not None else None
    before = old.num_rows if old is not None else None
    if why is not None:
        return Placed(name, "kept", before, table.num_rows, beside, why)
    kept = previous.keep(path, name)
    os.replace(beside, path)
    return Placed(name, "replaced", before, table.num_rows, kept)


def worse(name: str, old: pa.Table, new: pa.Table) -> str | None:
    """Why ``new`` would lose something ``old`` has (None: it would not)."""
    if new.num_rows < old.num_rows:
        return f"the salvage has {new.num_rows} rows, the table {old.num_rows}"
    if name != TRIALS_NAME:
        return None
    after = dict(zip(new.column("trial").to_pylist(), new.column("status").to_pylist(),
                     strict=True))
    for trial, status in zip(old.column("trial").to_pylist(), old.column("status").to_pylist(),
                             strict=True):
        if trial not in after:
            return f"trial {trial} is missing from the salvage"
        if status not in OPEN_STATUSES and after[trial] in OPEN_STATUSES:
            return f"trial {trial} is {status} in the table but {after[trial]} in the salvage"
    return None


def install_audio(folder: Path, staged: list[Path], audio_dir: str,
                  previous: Previous) -> list[Placed]:
    """Move each rebuilt FLAC file in ``staged`` into ``folder/audio_dir`` unless the file
    there has more frames; the staged files are gone afterwards either way."""
    placed = []
    (folder / audio_dir).mkdir(exist_ok=True)
    for path in staged:
        dest = folder / audio_dir / path.name
        relative = f"{audio_dir}/{path.name}"
        after = _frames(path) or 0
        if not dest.exists():
            os.replace(path, dest)
            placed.append(Placed(relative, "new", None, after))
            continue
        before = _frames(dest)
        if filecmp.cmp(path, dest, shallow=False):
            path.unlink()
            placed.append(Placed(relative, "same", before, after))
        elif before is not None and after < before:
            path.unlink()
            placed.append(Placed(relative, "kept", before, after,
                                 why=f"the salvage has {after} frames, the file {before}"))
        else:
            kept = previous.keep(dest, relative)
            os.replace(path, dest)
            placed.append(Placed(relative, "replaced", before, after, kept))
    return placed


def _frames(path: Path) -> int | None:
    import soundfile as sf

    try:
        return int(sf.info(str(path)).frames)
    except (OSError, RuntimeError):  # soundfile raises LibsndfileError, a RuntimeError
        return None
