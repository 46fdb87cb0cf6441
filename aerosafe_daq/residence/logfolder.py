"""A folder of per-sensor PM logs, read as one multi-sensor session.

A *log folder* holds no ``pm.parquet`` and no ``session.json`` (it is not a session) but one
``.edf`` or ``.csv`` log per sensor (:func:`is_log_folder`). :func:`read_log_folder` reads
every log, names its sensor and merges the logs on time (UTC) into one pm table. Releases
are found once for the room, on the sensors' mean PM2.5
(:func:`~aerosafe_daq.residence.releases.room_curve`), so every sensor gets the same
releases, the same trial numbers and the same ``t = 0``.

A log's sensor is named by its file's stem, unless the folder holds a ``sensors.yaml`` that
maps file names (or stems) to sensor ids, such as a testbed's::

    2022-09-26_09-28-11-a.edf: s00
    b: s01

That map then names every log of the folder, and nothing else: a log it leaves out, or a
name it gives that is no log of the folder, is an error naming the file.
"""

from __future__ import annotations

from pathlib import Path

import pandas as pd
from ruamel.yaml import YAML
from ruamel.yaml.error import MarkedYAMLError, YAMLError
from ruamel.yaml.nodes import MappingNode, ScalarNode

from .analyze import ROOM
from .importers import ImportedLog, LogImportError, import_samples, log_samples

SENSORS_MAP = "sensors.yaml"
LOG_SUFFIXES = (".edf", ".csv")
SESSION_FILES = ("pm.parquet", "session.json")  # either makes a folder a session
MAX_GRID_SAMPLES = 10_000_000  # the room curve's common grid: about 115 days at 1 s


def log_files(path: str | Path) -> list[Path]:
    """The ``.edf`` and ``.csv`` files directly in ``path`` (hidden ones left out), by name."""
    path = Path(path)
    return sorted((p for p in path.iterdir()
                   if p.suffix.lower() in LOG_SUFFIXES and not p.name.startswith(".")
                   and p.is_file()), key=lambda p: p.name)


def is_log_folder(path: str | Path) -> bool:
    """Whether ``path`` is a folder of per-sensor logs: a folder that is not a session (no
    ``pm.parquet``, no ``session.json``) and holds at least one ``.edf`` or ``.csv`` file."""
    path = Path(path)
    return (path.is_dir() and not any((path / name).exists() for name in SESSION_FILES)
            and bool(log_files(path)))


def read_log_folder(path: str | Path, **release_options) -> ImportedLog:
    """Read a folder of per-sensor logs as one session of several sensors.

    Each ``.edf`` / ``.csv`` file is read as :func:`~aerosafe_daq.residence.importers.read_pm`
    reads it and must hold one sensor; its sensor is the file's stem or what ``sensors.yaml``
    maps it to. The samples are merged on time (UTC) and cut into trials at the releases
    found on the room curve (``release_options`` go to
    :func:`~aerosafe_daq.residence.releases.find_releases`). ``session`` is the folder's
    name, ``files`` maps each sensor to its file, ``serials`` lists the EDF serials.
    A log whose samples overlap no other log's in time is an error (a log folder is one
    session: check that log's clock).
    """
    path = Path(path)
    if not path.is_dir():
        raise LogImportError(f"{path}: not a folder")
    files = log_files(path)
    if not files:
        raise LogImportError(f"{path}: no .edf or .csv log in the folder")
    names = sensor_names(path, files)
    frames, serials = [], []
    for file in files:
        samples, file_serials, _ = log_samples(file)
        found = sorted(samples["sensor"].unique())
        if len(found) > 1:
            raise LogImportError(f"{file}: holds {len(found)} sensors ({', '.join(found)}); a "
                                 "log folder wants one sensor a file (read this log alone)")
        samples = samples.dropna(subset=["time"])
        if samples.empty:
            raise LogImportError(f"{file}: no samples")
        frames.append(samples.assign(sensor=names[file]))
        serials += [s for s in file_serials if s not in serials]
    _check_overlap(frames, files)
    _check_span(frames, path)
    merged = pd.concat(frames, ignore_index=True)
    session = path.name or path.resolve().name
    return import_samples(merged, path, session=session, serials=serials,
                          files={names[f]: f for f in files}, **release_options)


def sensor_names(path: str | Path, files: list[Path]) -> dict[Path, str]:
    """Each log's sensor name: from ``sensors.yaml`` in ``path`` when there is one (it must
    name every log, and only logs of the folder), else the file's stem."""
    path = Path(path)
    mapped = path / SENSORS_MAP
    names = _read_map(mapped, files) if mapped.is_file() else {f: f.stem for f in files}
    by_name: dict[str, Path] = {}
    for file, name in names.items():
        if name == ROOM:
            raise LogImportError(f"{file}: its sensor would be named {ROOM!r}, the name of the "
                                 f"room mean; rename the file or map it in {SENSORS_MAP}")
        if name in by_name:
            raise LogImportError(f"{file.parent}: {by_name[name].name} and {file.name} both "
                                 f"give the sensor name {name!r}; rename one or map them in "
                                 f"{SENSORS_MAP}")
        by_name[name] = file
    return names


def _read_map(mapped: Path, files: list[Path]) -> dict[Path, str]:
    """``sensors.yaml``: file name or stem -> sensor id, each error naming its line. Names
    are read as the text written (``2024-03-01`` or ``010`` stay text, not a date or 8)."""
    try:
        text = mapped.read_text(encoding="utf-8-sig")
        document = YAML(typ="safe", pure=True).compose(text)
    except MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark else 1
        raise LogImportError(f"{mapped}:{line}: YAML syntax error: "
                             f"{exc.problem or exc.context or 'invalid YAML'}") from None
    except (YAMLError, UnicodeDecodeError, OSError) as exc:
        raise LogImportError(f"{mapped}: cannot be read ({' '.join(str(exc).split())})") from None
    if not isinstance(document, MappingNode) or not document.value:
        line = document.start_mark.line + 1 if document is not None else 1
        raise LogImportError(f"{mapped}:{line}: not a map of log file names (or stems) to "
                             f"sensor ids (e.g. {files[0].name}: s00)")
    by_name = {f.name: f for f in files}
    by_stem: dict[str, list[Path]] = {}
    for f in files:
        by_stem.setdefault(f.stem, []).append(f)
    names: dict[Path, str] = {}
    line_of: dict[Path, int] = {}
    for key_node, value_node in document.value:
        line = key_node.start_mark.line + 1
        where = f"{mapped}:{line}"
        key = str(key_node.value)
        value = value_node.value if isinstance(value_node, ScalarNode) else None
        if not isinstance(key_node, ScalarNode) or not value or not value.strip():
            raise LogImportError(f"{where}: {key}: no sensor id; write one such as s00")
        if key in by_name:
            file = by_name[key]
        elif len(by_stem.get(key, [])) == 1:
            file = by_stem[key][0]
        elif key in by_stem:
            raise LogImportError(f"{where}: {key!r} is the stem of "
                                 f"{' and '.join(f.name for f in by_stem[key])}; write the "
                                 "file name")
        else:
            raise LogImportError(f"{where}: {key}: no such log in {mapped.parent} (its logs: "
                                 f"{', '.join(by_name)})")
        if file in names:
            raise LogImportError(f"{where}: {file.name} is mapped twice (line "
                                 f"{line_of[file]} and line {line})")
        names[file], line_of[file] = value.strip(), line
    for file in files:
        if file not in names:
            raise LogImportError(f"{file}: not in {mapped.name}, which must name every log "
                                 f"of the folder (add \"{file.name}: <sensor id>\")")
    return {f: names[f] for f in files}


def _check_overlap(frames: list[pd.DataFrame], files: list[Path]) -> None:
    """Each log's samples must overlap another log's in time (when there are several)."""
    if len(frames) < 2:
        return
    spans = [(f["time"].min(), f["time"].max()) for f in frames]
    for i, (start, end) in enumerate(spans):
        if not any(start <= other_end and other_start <= end
                   for j, (other_start, other_end) in enumerate(spans) if j != i):
            j = 1 if i == 0 else 0
            raise LogImportError(
                f"{files[i]}: its samples ({_utc(start)} to {_utc(end)}) overlap no other log "
                f"of the folder in time ({files[j].name}: {_utc(spans[j][0])} to "
                f"{_utc(spans[j][1])}); a log folder is one session: check the log's clock "
                "(a CSV of seconds since its start takes its day from its file name)")


def _check_span(frames: list[pd.DataFrame], path: Path) -> None:
    """The room curve's grid (the slowest log's interval, over all logs) must fit in memory."""
    first = min(f["time"].min() for f in frames)
    last = max(f["time"].max() for f in frames)
    steps = [f["time"].sort_values().diff().median() for f in frames if len(f) > 1]
    period_s = max((s.total_seconds() for s in steps if pd.notna(s)), default=1.0)
    samples = (last - first).total_seconds() / max(period_s, 1e-3)
    if samples > MAX_GRID_SAMPLES:
        raise LogImportError(f"{path}: the logs span {(last - first).total_seconds() / 3600:.0f}"
                             f" h at {period_s:g} s a sample, more than {MAX_GRID_SAMPLES} "
                             "samples: too long for one session; check the logs' clocks")


def _utc(stamp: pd.Timestamp) -> str:
    return stamp.strftime("%Y-%m-%d %H:%M:%S UTC")
