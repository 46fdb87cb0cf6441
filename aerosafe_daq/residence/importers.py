"""PM logs from outside a session, as our pm table, with their releases found.

- :func:`read_edf` reads a Sensirion ControlCenter EDF log (``# Key=Value`` header lines, then a
  tab-separated table with one ``MassConc_2p5_SPS3x_<serial>``-style column per signal and
  sensor).
- :func:`read_csv_log` reads a plain CSV log such as the robwiss chamber files
  (``time, mPM1.0 ... nPM10, typical``), mapping its column names to ours.
- :func:`read_pm` picks by what the path is: ``.edf``, ``.csv``, our ``pm.parquet``, a
  session folder, or a folder of per-sensor logs (:mod:`aerosafe_daq.residence.logfolder`).
- :func:`find_releases` finds where a log without events rises (a fill, a cough, a fog puff),
  on the room's PM2.5 (:func:`~aerosafe_daq.residence.releases.room_curve`); each release
  becomes a trial, with ``t`` in seconds from it.

Every reader returns an :class:`ImportedLog` whose ``pm`` has the pm table's columns
(``session, trial, sensor, time, t, pm1_0 ... typical_size``; ug/m3, #/cm3, um; ``time`` UTC;
``session`` the file's stem). For EDF and CSV, trial ``k`` holds the samples from ``pre_s``
(120 s) before its release (``t >= -pre_s``) to ``pre_s`` before the next one; samples before
the first trial's window are left out, and a log with no release is trial 0 with ``t`` NaN.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from ..datatypes import PM_FIELDS
from ..errors import AerosafeError
from ..recording.export import PM_TABLE
from ..recording.reader import Session, SessionError
from .releases import find_releases, room_curve

PM_COLUMNS = tuple(PM_TABLE.names)
_MASS = ("pm1_0", "pm2_5", "pm4_0", "pm10")
_SESSION_MARKS = ("pm.parquet", "session.json", "recording.mcap")  # what a session folder has
_SIZES = {0.5: "0_5", 1.0: "1_0", 2.5: "2_5", 4.0: "4_0", 10.0: "10"}
_MASS_PREFIXES = {"pm", "mpm", "mc", "massconc", "masscon", "massconcentration", "pmmass"}
_NUMBER_PREFIXES = {"npm", "nc", "numbconc", "numconc", "numberconcentration", "pn", "pmnum"}
_TYPICAL = {"typical", "typicalsize", "typpartsize", "typicalparticlesize", "tps",
            "typicalsizeum", "typicalsizenm", "typicalnm", "typicalum"}
_UNIT_SUFFIXES = {"", "ugm3", "ugm", "cm3", "ncm3", "pcm3"}
_TIME_NAMES = ("time", "timestamp", "datetime", "date_time", "epoch_utc", "epoch", "unix_time",
               "time_s", "t_s", "utc", "local_date_time")
_EDF_SIGNAL = re.compile(r"^(MassConc|NumbConc)_(\d+)p(\d*)_([A-Za-z0-9]+)_([A-Za-z0-9]+)$")
_EDF_TYPICAL = re.compile(r"^TypPartSize_([A-Za-z0-9]+)_([A-Za-z0-9]+)$")
_DATE_IN_NAME = re.compile(r"(20\d\d)-?([01]\d)-?([0-3]\d)")


class LogImportError(AerosafeError, ValueError):
    """A PM log could not be read, or holds no PM column we recognise; the message names the
    file (and the line, when one is to blame)."""


@dataclass
class ImportedLog:
    """One imported PM log: ``pm`` in the pm table's columns, the sensors' serial numbers
    (empty when the file does not say), the file or folder read, and the release times found
    (UTC timestamps, one per trial, in trial order).

    ``next_release_s`` maps each trial whose window was ended by the next release found in
    the log to that release's ``t`` (s from the trial's own release); empty for a session,
    whose trials end where its protocol says. ``files`` maps each sensor of a log folder to
    the file it came from.
    """

    pm: pd.DataFrame
    serials: list[str]
    source: Path
    releases: list[pd.Timestamp]
    meta: dict[str, str] = field(default_factory=dict)
    next_release_s: dict[int, float] = field(default_factory=dict)
    files: dict[str, Path] = field(default_factory=dict)


def read_edf(path: str | Path, **release_options) -> ImportedLog:
    """Read a Sensirion ControlCenter EDF log (v4.0; tab-separated, ``#`` header lines).

    Signal columns ``MassConc_<size>_<product>_<serial>``, ``NumbConc_...`` and
    ``TypPartSize_<product>_<serial>`` become ``pm1_0 ... typical_size`` (ControlCenter
    writes ug/m3, #/cm3 and um, as we do), one ``sensor`` per serial; ``time`` is
    ``Epoch_UTC``, or ``Local_Date_Time`` (which carries its UTC offset) when that is absent.
    Releases are found on PM2.5 (the mean over sensors) with :func:`find_releases`, to which
    ``release_options`` go.
    """
    path = Path(path)
    samples, serials, meta = edf_samples(path)
    return import_samples(samples, path, serials=serials, meta=meta, **release_options)


def edf_samples(path: str | Path) -> tuple[pd.DataFrame, list[str], dict[str, str]]:
    """The samples of an EDF log before any release is looked for (``sensor, time`` and the
    PM fields, one ``sensor`` per serial), its serials and its ``# Key=Value`` header."""
    path = Path(path)
    lines = _read_lines(path)
    meta: dict[str, str] = {}
    n_header = 0
    for line in lines:
        if not line.startswith("#"):
            break
        n_header += 1
        key, sep, value = line[1:].strip().partition("=")
        if sep and "\t" not in line:  # the tab-separated line describes each column
            meta.setdefault(key.strip(), value.strip())
    if n_header >= len(lines):
        raise LogImportError(f"{path}: no table after the EDF header (is it an EDF log?)")
    names = lines[n_header].split("\t")
    signals: dict[str, dict[str, int]] = {}
    for col, name in enumerate(names):
        name = name.strip()
        if m := _EDF_SIGNAL.match(name):
            kind, whole, frac, serial = m.group(1), m.group(2), m.group(3), m.group(5)
            size = float(f"{whole}.{frac}" if frac else whole)
            if size in _SIZES:
                ours = ("pm" if kind == "MassConc" else "nc") + _SIZES[size]
                if ours in PM_FIELDS:
                    signals.setdefault(serial, {})[ours] = col
        elif m := _EDF_TYPICAL.match(name):
            signals.setdefault(m.group(2), {})["typical_size"] = col
    if not any(any(k in _MASS for k in cols) for cols in signals.values()):
        raise LogImportError(f"{path}:{n_header + 1}: no MassConc_* column in the EDF table "
                             f"header ({len(names)} columns: {', '.join(names[:4])}, ...)")
    rows = [line.split("\t") for line in lines[n_header + 1:] if line.strip()]
    first_line = n_header + 2
    for i, row in enumerate(rows):
        if len(row) != len(names):
            raise LogImportError(f"{path}:{first_line + i}: {len(row)} fields, the header has "
                                 f"{len(names)}")
    table = pd.DataFrame(rows, columns=[n.strip() for n in names])
    if "Epoch_UTC" in table:
        time = _epoch(_numbers(table["Epoch_UTC"], path, "Epoch_UTC", first_line))
    elif "Local_Date_Time" in table:
        time = _datetimes(table["Local_Date_Time"], path, first_line)
    else:
        raise LogImportError(f"{path}:{n_header + 1}: no Epoch_UTC or Local_Date_Time column")
    frames = []
    for serial, cols in signals.items():
        values = {k: _numbers(table.iloc[:, c], path, names[c], first_line)
                  for k, c in cols.items()}
        frames.append(_frame(values, time, serial))
    serials = list(signals)
    for sid in meta.get("SensorId", "").replace(";", ",").split(","):
        if sid.strip() and sid.strip() not in serials:
            serials.append(sid.strip())
    return pd.concat(frames, ignore_index=True), serials, meta


def read_csv_log(path: str | Path, *, start: pd.Timestamp | str | None = None,
                 **release_options) -> ImportedLog:
    """Read a CSV PM log such as the robwiss chamber files, one sensor per file.

    Column names are matched loosely (case, spaces, ``_``, ``p`` for the decimal point and
    units in brackets ignored): ``mPM2.5``, ``PM2.5``, ``pm2_5``, ``MassConc_2p5`` are PM2.5
    mass; ``nPM0.5``, ``NC0.5``, ``NumbConc_0p5`` number; ``typical``, ``TypPartSize`` the
    typical size. A typical size whose median exceeds 20 is taken as nm (the SPS30's uint16
    output, as in the robwiss files) and divided by 1000; number concentrations are taken as
    #/cm3. Other columns (temperature, humidity) are ignored.

    Time: the first of the columns named ``time, timestamp, datetime, epoch_utc, ...``.
    Date-time text is parsed; text without a UTC offset is assumed to be UTC. Numbers above
    1e9 are Unix epoch seconds (UTC). Smaller numbers are seconds since the log started, which
    is ``start`` if given (naive means UTC), else midnight UTC of a ``YYYYMMDD`` or
    ``YYYY-MM-DD`` date in the file name (the robwiss files give the day only, so their
    timestamps are right in date and relative time but not in time of day), else
    1970-01-01 UTC.
    """
    path = Path(path)
    return import_samples(csv_samples(path, start=start), path, **release_options)


def csv_samples(path: str | Path, *, start: pd.Timestamp | str | None = None) -> pd.DataFrame:
    """The samples of a CSV log before any release is looked for (``sensor`` ``"sps30"``,
    ``time`` and the PM fields), read as :func:`read_csv_log` says."""
    path = Path(path)
    _read_lines(path, check_only=True)
    try:
        table = pd.read_csv(path, dtype=str, skipinitialspace=True, comment=None)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise LogImportError(f"{path}: not a readable CSV ({_one_line(exc)})") from exc
    mapping: dict[str, str] = {}
    for name in table.columns:
        ours = _our_name(str(name))
        if ours is None:
            continue
        if ours in mapping:
            raise LogImportError(f"{path}:1: columns {mapping[ours]!r} and {name!r} both look "
                                 f"like {ours}; rename one")
        mapping[ours] = str(name)
    if not any(k in mapping for k in (*_MASS, "nc0_5", "nc1_0", "nc2_5", "nc4_0", "nc10")):
        raise LogImportError(f"{path}:1: no PM column recognised among "
                             f"{', '.join(map(str, table.columns[:8]))}"
                             f"{', ...' if len(table.columns) > 8 else ''}; expected names "
                             "like mPM2.5, PM2.5 or pm2_5")
    values = {k: _numbers(table[c], path, c, 2) for k, c in mapping.items()}
    if "typical_size" in values:
        size = values["typical_size"]
        if "nm" in mapping["typical_size"].lower() or np.nanmedian(size) > 20:
            values["typical_size"] = size / 1000.0
    time = _csv_time(table, path, start)
    return _frame(values, time, "sps30")


def log_samples(path: str | Path) -> tuple[pd.DataFrame, list[str], dict[str, str]]:
    """The samples of one ``.edf`` or ``.csv`` log before any release is looked for, its
    serials and its header (:func:`edf_samples`, :func:`csv_samples`)."""
    path = Path(path)
    if path.suffix.lower() == ".edf" or _looks_like_edf(path):
        return edf_samples(path)
    return csv_samples(path), [], {}


def read_pm(path: str | Path, **release_options) -> ImportedLog:
    """Read a PM log of any kind we know: a session folder (its ``pm.parquet``), a folder of
    per-sensor ``.edf`` / ``.csv`` logs (:func:`~aerosafe_daq.residence.logfolder.read_log_folder`),
    a Parquet file in the pm table's schema, a ControlCenter ``.edf`` or a ``.csv``.

    Sessions and our Parquet keep their trials and ``t``; ``releases`` are then each trial's
    ``time - t``. EDF and CSV logs and log folders get their trials from
    :func:`find_releases`.
    """
    from .logfolder import is_log_folder, read_log_folder  # it builds on this module

    path = Path(path)
    if path.is_dir():
        if is_log_folder(path):
            return read_log_folder(path, **release_options)
        if not any((path / name).exists() for name in _SESSION_MARKS):
            raise LogImportError(f"{path / 'pm.parquet'}: missing, and no .edf or .csv log in "
                                 f"{path}: give a session folder, or a folder of per-sensor "
                                 "logs (one .edf or .csv file a sensor)")
        try:
            pm = Session(path).pm
        except SessionError as exc:
            raise LogImportError(str(exc)) from exc
        return _from_table(pm, path)
    suffix = path.suffix.lower()
    if suffix == ".parquet":
        try:
            pm = pd.read_parquet(path)
        except Exception as exc:
            raise LogImportError(f"{path}: unreadable Parquet ({_one_line(exc)})") from exc
        return _from_table(pm, path)
    if suffix == ".edf":
        return read_edf(path, **release_options)
    if suffix in (".csv", ".txt", ".tsv") and not _looks_like_edf(path):
        return read_csv_log(path, **release_options)
    if _looks_like_edf(path):
        return read_edf(path, **release_options)
    raise LogImportError(f"{path}: not a PM log we know (expected a session folder, .parquet, "
                         ".edf or .csv)")


def _read_lines(path: Path, check_only: bool = False) -> list[str]:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError as exc:
        raise LogImportError(f"{path}: no such file") from exc
    except UnicodeDecodeError as exc:
        line = path.read_bytes()[:exc.start].count(b"\n") + 1
        raise LogImportError(f"{path}:{line}: not text (bytes that are not UTF-8)") from exc
    except OSError as exc:
        raise LogImportError(f"{path}: cannot be read ({_one_line(exc)})") from exc
    if not text.strip():
        raise LogImportError(f"{path}: empty file")
    return [] if check_only else text.splitlines()


def _looks_like_edf(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(64).lstrip(b"\xef\xbb\xbf").startswith(b"# EdfVersion")
    except OSError:
        return False


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _our_name(name: str) -> str | None:
    s = re.sub(r"[\(\[].*?[\)\]]", "", name.lower())
    s = re.sub(r"(?<=\d)[p_](?=\d)", ".", s.strip())
    s = re.sub(r"[^a-z0-9.]", "", s)
    if s in _TYPICAL:
        return "typical_size"
    m = re.match(r"^([a-z]*?)(\d+(?:\.\d+)?)p?([a-z0-9]*)$", s)
    if not m or m.group(3) not in _UNIT_SUFFIXES:
        return None
    prefix, size = m.group(1), float(m.group(2))
    if size not in _SIZES:
        return None
    if prefix in _MASS_PREFIXES:
        ours = "pm" + _SIZES[size]
    elif prefix in _NUMBER_PREFIXES:
        ours = "nc" + _SIZES[size]
    else:
        return None
    return ours if ours in PM_FIELDS else None


def _numbers(column: pd.Series, path: Path, name: str, first_line: int) -> np.ndarray:
    text = column.astype("string").str.strip().fillna("")
    values = pd.to_numeric(text.replace("", None), errors="coerce")
    bad = (values.isna() & (text != "") & (text.str.lower() != "nan")).to_numpy(dtype=bool)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise LogImportError(f"{path}:{first_line + i}: {name} is {text.iloc[i]!r}, "
                             "not a number")
    return values.to_numpy(dtype=float)


def _datetimes(column: pd.Series, path: Path, first_line: int) -> pd.DatetimeIndex:
    """Date-time text to UTC; text without an offset is taken as UTC."""
    text = column.astype(str).str.strip()
    try:
        return pd.DatetimeIndex(pd.to_datetime(text, utc=True, format="ISO8601"))
    except (ValueError, TypeError):
        pass
    parsed = pd.to_datetime(text, utc=True, errors="coerce", format="mixed")
    bad = np.flatnonzero(pd.isna(parsed))
    if bad.size:
        raise LogImportError(f"{path}:{first_line + int(bad[0])}: time {text.iloc[bad[0]]!r} "
                             "is not a date and time")
    return pd.DatetimeIndex(parsed)


def _csv_time(table: pd.DataFrame, path: Path, start) -> pd.DatetimeIndex:
    by_name = {re.sub(r"[^a-z0-9_]", "", str(c).strip().lower()): c for c in table.columns}
    column = next((by_name[n] for n in _TIME_NAMES if n in by_name), None)
    if column is None:
        raise LogImportError(f"{path}:1: no time column (expected one of "
                             f"{', '.join(_TIME_NAMES[:6])}, ...)")
    numeric = pd.to_numeric(table[column].str.strip(), errors="coerce")
    if numeric.notna().all():
        seconds = numeric.to_numpy(dtype=float)
        if np.nanmedian(seconds) > 1e9:
            return _epoch(seconds)
        return pd.DatetimeIndex(_start_of(path, start) + pd.to_timedelta(seconds, unit="s"))
    if numeric.notna().mean() > 0.5:
        i = int(np.flatnonzero(numeric.isna().to_numpy())[0])
        raise LogImportError(f"{path}:{2 + i}: {column} is {table[column].iloc[i]!r}, "
                             "not a number")
    return _datetimes(table[column], path, 2)


def _epoch(seconds: np.ndarray) -> pd.DatetimeIndex:
    """Unix seconds to UTC, rounded to the microsecond (a float64 epoch is good to about
    0.2 us, so ``1664205897.6`` would otherwise come out as ``.599999905``)."""
    return pd.DatetimeIndex(pd.to_datetime(seconds, unit="s", utc=True)).round("us")


def _start_of(path: Path, start) -> pd.Timestamp:
    if start is not None:
        stamp = pd.Timestamp(start)
        return stamp.tz_localize("UTC") if stamp.tzinfo is None else stamp.tz_convert("UTC")
    if m := _DATE_IN_NAME.search(path.name):
        try:
            return pd.Timestamp(f"{m.group(1)}-{m.group(2)}-{m.group(3)}", tz="UTC")
        except ValueError:
            pass
    return pd.Timestamp(0, tz="UTC")


def _frame(values: dict[str, np.ndarray], time: pd.DatetimeIndex, sensor: str) -> pd.DataFrame:
    n = len(time)
    frame = pd.DataFrame({"sensor": [sensor] * n, "time": time.as_unit("ns")})
    for name in PM_FIELDS:
        frame[name] = values.get(name, np.full(n, np.nan))
    return frame


def import_samples(samples: pd.DataFrame, source: Path, *, session: str | None = None,
                   serials: list[str] | None = None, meta: dict[str, str] | None = None,
                   files: dict[str, Path] | None = None, **release_options) -> ImportedLog:
    """Samples read from logs (``sensor, time`` and the PM fields) as an :class:`ImportedLog`:
    releases found on the room's PM2.5 (:mod:`~aerosafe_daq.residence.releases`, to which
    ``release_options`` go) and the samples cut into trials; ``session`` defaults to the
    source's stem."""
    samples = samples.dropna(subset=["time"]).sort_values(["time", "sensor"], kind="stable")
    curve = room_curve(samples)
    seconds = (curve.index - curve.index[0]).total_seconds().to_numpy() if len(curve) else []
    found = find_releases(np.asarray(seconds), curve.to_numpy(), **release_options)
    releases = [curve.index[i] for i in found]
    pre_s = float(release_options.get("pre_s", 120.0))
    times = samples["time"]
    if releases:
        starts = [releases[0] - pd.Timedelta(seconds=pre_s)]
        for before, after in zip(releases, releases[1:], strict=False):
            starts.append(max(after - pd.Timedelta(seconds=pre_s), before))
        trial = np.searchsorted(pd.DatetimeIndex(starts).as_unit("ns").asi8,
                                times.dt.as_unit("ns").astype("int64").to_numpy(),
                                side="right") - 1
        keep = trial >= 0
        samples, trial = samples[keep], trial[keep]
        released = pd.DatetimeIndex(releases).as_unit("ns").asi8[trial]
        t = (samples["time"].dt.as_unit("ns").astype("int64").to_numpy() - released) / 1e9
    else:
        trial = np.zeros(len(samples), dtype=int)
        t = np.full(len(samples), np.nan)
    pm = pd.DataFrame({"session": session or source.stem, "trial": trial.astype("int64"),
                       "sensor": samples["sensor"].to_numpy(),
                       "time": samples["time"].to_numpy(), "t": t})
    pm["time"] = pd.to_datetime(pm["time"], utc=True)
    for name in PM_FIELDS:
        pm[name] = samples[name].to_numpy(dtype=float)
    following = {k: (after - before).total_seconds()
                 for k, (before, after) in enumerate(zip(releases, releases[1:], strict=False))}
    return ImportedLog(pm[list(PM_COLUMNS)].reset_index(drop=True), list(serials or []),
                       source, releases, dict(meta or {}), following, dict(files or {}))


def _from_table(pm: pd.DataFrame, path: Path) -> ImportedLog:
    missing = [c for c in PM_COLUMNS if c not in pm.columns]
    if missing:
        raise LogImportError(f"{path}: not a pm table, missing columns "
                             f"{', '.join(missing)}")
    pm = pm[list(PM_COLUMNS)].reset_index(drop=True)
    finite = pm[np.isfinite(pm["t"].to_numpy(dtype=float))]
    first = finite.groupby("trial", sort=True).head(1)
    releases = [pd.Timestamp(row.time) - pd.Timedelta(seconds=float(row.t))
                for row in first.itertuples()]
    return ImportedLog(pm, [], path, releases)
