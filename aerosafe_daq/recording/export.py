"""The session folder's files: the Parquet tables, written whole and atomically, and
session.json with the provenance of the run (secrets removed)."""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import socket
from pathlib import Path
from typing import Any

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ..datatypes import PM_FIELDS

MCAP_NAME, SESSION_NAME = "recording.mcap", "session.json"
PM_NAME, EVENTS_NAME, TRIALS_NAME = "pm.parquet", "events.parquet", "trials.parquet"
SCHEMA_VERSION = 1
_TS = pa.timestamp("ns", tz="UTC")
PM_TABLE = pa.schema([("session", pa.string()), ("trial", pa.int64()), ("sensor", pa.string()),
                      ("time", _TS), ("t", pa.float64()),
                      *((k, pa.float64()) for k in PM_FIELDS)])
EVENTS_TABLE = pa.schema([("time", _TS), ("trial", pa.int64()), ("source", pa.string()),
                          ("kind", pa.string()), ("value", pa.string())])
TRIALS_TABLE = pa.schema([
    ("trial", pa.int64()), ("entry", pa.int64()), ("layout", pa.string()),
    ("cough_row", pa.int64()), ("cough_col", pa.int64()), ("orientation", pa.string()),
    ("ac_power", pa.bool_()), ("ac_fan", pa.string()), ("purifier_row", pa.int64()),
    ("purifier_col", pa.int64()), ("purifier_fan", pa.int64()), ("purifier_policy", pa.bool_()),
    ("cough_count", pa.int64()), ("repeat", pa.int64()), ("status", pa.string()),
    ("start", _TS), ("cough_time", _TS), ("end", _TS), ("attempts", pa.int64()),
    ("note", pa.string()),
    # Added after the first sessions were recorded: readers must accept it missing.
    ("ac_location", pa.string())])
SESSION_KEYS = ("schema_version", "session", "protocol", "protocol_hash", "testbed",
                "device_profile", "sensors", "software", "host", "operator", "start", "end",
                "seed", "order")
_SECRET_WORDS = ("password", "passwd", "secret", "token", "api_key", "apikey", "email",
                 "credential", "authorize")


def _trial_conditions(trial: dict[str, Any]) -> dict[str, Any]:
    purifier, ac, cell = trial.get("purifier", {}), trial.get("ac", {}), trial.get("cough_cell")
    on, pcell = bool(purifier.get("power")), purifier.get("cell")
    return {"entry": trial.get("entry"), "layout": trial.get("layout"),
            "cough_row": cell[0] if cell else None, "cough_col": cell[1] if cell else None,
            "orientation": trial.get("orientation"), "ac_power": ac.get("power"),
            "ac_fan": ac.get("fan") if ac.get("power") else None,
            "ac_location": ac.get("location"),  # where the unit is, on or off
            "purifier_row": pcell[0] if on and pcell else None,
            "purifier_col": pcell[1] if on and pcell else None,
            "purifier_fan": purifier.get("fan") if on else None,
            "purifier_policy": bool(purifier.get("policy")),
            "cough_count": trial.get("cough", {}).get("count"), "repeat": trial.get("repeat")}


def build_tables(session: str, pm_rows: list[tuple], event_rows: list[tuple], *,
                 open_status: str = "running") -> tuple[pa.Table, pa.Table, pa.Table]:
    """The pm, events and trials tables from recorded rows (``aerosafe recover``).

    ``pm_rows``: ``(sensor, trial, log_ns, values)``; ``event_rows``: ``(log_ns, trial,
    source, kind, value)`` in the order they were recorded (the MCAP's file order). Trials
    come from the ``engine`` events ``trial_start`` (its value is ``Trial.to_dict()`` and,
    since resume numbers them, the ``attempt``), ``cough`` (the first is ``t = 0``) and
    ``trial_end``; a trial with no end gets ``open_status``. A trial that started more than
    once (a resumed session runs a cut-short trial again) is its last attempt, by attempt
    number: its row and its pm samples are that attempt's (the earlier attempts stay in
    events and the MCAP). Samples outside any trial stay in the MCAP only.
    """
    trials = trial_records(event_rows, open_status)
    windows = {k: attempt_window(v) for k, v in trials.items() if v["attempts"] > 1}
    rows = [r for r in pm_rows if r[1] is not None
            and (r[1] not in windows or _within(r[2], windows[r[1]]))]
    return pm_table(session, rows, trials), events_table(event_rows), trials_table(trials)


def trial_records(event_rows: list[tuple], open_status: str = "running"
                  ) -> dict[int, dict[str, Any]]:
    """One trials-table record per trial (its last attempt), from the engine's events.

    ``event_rows`` are taken in the order they were recorded, not sorted by time: a cough or
    a trial end belongs to its trial's latest start before it. The attempt kept is the one
    with the highest ``attempt`` number (a recording made before attempts were numbered:
    the last one recorded), whatever its times say; ``attempt_starts`` lists every
    attempt's start (see :func:`attempt_window`).
    """
    attempts: dict[int, list[dict[str, Any]]] = {}
    for log, trial, source, kind, value in event_rows:
        if source != "engine" or trial is None:
            continue
        if kind == "trial_start":
            value = value if isinstance(value, dict) else {}
            seen = attempts.setdefault(trial, [])
            number = value.get("attempt")
            if not isinstance(number, int) or isinstance(number, bool):
                number = seen[-1]["attempt"] + 1 if seen else 1
            seen.append({"trial": trial, **_trial_conditions(value), "status": open_status,
                         "start": log, "cough_time": None, "end": None, "attempt": number,
                         "note": None})
        elif trial in attempts:
            current = attempts[trial][-1]
            if kind == "cough" and current["cough_time"] is None:
                current["cough_time"] = log
            elif kind == "trial_end":
                value = value if isinstance(value, dict) else {}
                extra = {k: v for k, v in (value.get("conditions") or {}).items()
                         if k in TRIALS_TABLE.names}
                current.update(extra, end=log, status=value.get("status", "done"))
    trials: dict[int, dict[str, Any]] = {}
    for trial, seen in attempts.items():
        last = max(range(len(seen)), key=lambda i: (seen[i]["attempt"], i))
        trials[trial] = {**seen[last], "attempts": max(len(seen), seen[last]["attempt"]),
                         "attempt_starts": [a["start"] for a in seen]}
    return trials


def attempt_window(record: dict[str, Any]) -> tuple[int, int | None]:
    """``[start, stop)`` (epoch ns) of the samples of a trial record's attempt: from its
    start to the next start of another attempt of the trial, if one began later (a resumed
    clock that went back in time); ``stop`` None: no such attempt."""
    start = record["start"]
    later = [s for s in record.get("attempt_starts", ()) if s > start]
    return start, min(later) if later else None


def _within(log_ns: int, window: tuple[int, int | None]) -> bool:
    start, stop = window
    return log_ns >= start and (stop is None or log_ns < stop)


def finished_trial_rows(pm_rows: list[tuple], event_rows: list[tuple]
                        ) -> list[tuple[int, list[tuple]]]:
    """The pm rows of each trial whose last attempt ended, in the order they ended."""
    trials = trial_records(event_rows)
    ended = sorted((v["end"], k) for k, v in trials.items() if v["end"] is not None)
    windows = {k: attempt_window(trials[k]) for _, k in ended}
    by_trial: dict[int, list[tuple]] = {k: [] for _, k in ended}
    for row in pm_rows:
        if row[1] in by_trial and _within(row[2], windows[row[1]]):
            by_trial[row[1]].append(row)
    return [(k, by_trial[k]) for _, k in ended]


def pm_table(session: str, rows: list[tuple], trials: dict[int, dict[str, Any]]) -> pa.Table:
    """pm rows ``(sensor, trial, log_ns, values)`` as the pm table; ``t`` from each trial's
    first cough in ``trials`` (NaN before a trial's cough was recorded)."""
    cough = {k: v["cough_time"] for k, v in trials.items()}
    pm_cols: dict[str, list] = {
        "session": [session] * len(rows), "trial": [r[1] for r in rows],
        "sensor": [r[0] for r in rows], "time": [r[2] for r in rows],
        "t": [(r[2] - cough[r[1]]) / 1e9 if cough.get(r[1]) is not None else float("nan")
              for r in rows]}
    for i, name in enumerate(PM_FIELDS):
        pm_cols[name] = [r[3][i] for r in rows]
    return pa.table(pm_cols, schema=PM_TABLE)


def events_table(event_rows: list[tuple]) -> pa.Table:
    return pa.table({"time": [r[0] for r in event_rows], "trial": [r[1] for r in event_rows],
                     "source": [r[2] for r in event_rows], "kind": [r[3] for r in event_rows],
                     "value": [json.dumps(r[4], default=str) for r in event_rows]},
                    schema=EVENTS_TABLE)


def trials_table(trials: dict[int, dict[str, Any]]) -> pa.Table:
    ordered = [trials[k] for k in sorted(trials)]
    return pa.table({name: [t.get(name) for t in ordered] for name in TRIALS_TABLE.names},
                    schema=TRIALS_TABLE)


def _replace_atomic(tmp: Path, path: Path) -> None:
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_table_atomic(table: pa.Table, path: Path) -> None:
    """Write ``table`` whole to ``.name.tmp`` beside ``path``, then rename over ``path``."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        pq.write_table(table, tmp, row_group_size=1 << 20)
        _replace_atomic(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_json_atomic(obj: Any, path: Path) -> None:
    """Write ``obj`` as indented JSON to ``.name.tmp``, then rename over ``path``."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(json.dumps(obj, indent=2, default=str, allow_nan=False) + "\n")
        _replace_atomic(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def iso_utc(epoch_ns: int) -> str:
    """ISO 8601 UTC text of an epoch-ns stamp."""
    return pd.Timestamp(int(epoch_ns), unit="ns", tz="UTC").isoformat()


def plain(obj: Any) -> Any:
    """A pydantic model, dataclass, path or tuple as plain JSON-able data."""
    if hasattr(obj, "model_dump"):
        return plain(obj.model_dump(mode="json"))
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return plain(dataclasses.asdict(obj))
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | set):
        return [plain(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def scrub_secrets(obj: Any) -> Any:
    """``obj`` without secret-looking keys (password, token, email...; ``*_env`` names are
    kept) and without any value equal to an environment variable a ``*_env`` key names."""
    env_values: set[str] = set()

    def names(o: Any) -> None:
        if isinstance(o, dict):
            for k, v in o.items():
                if str(k).endswith("_env") and isinstance(v, str) and os.environ.get(v):
                    env_values.add(os.environ[v])
                names(v)
        elif isinstance(o, list):
            for v in o:
                names(v)

    def clean(o: Any) -> Any:
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()
                    if str(k).endswith("_env")
                    or not any(w in str(k).lower() for w in _SECRET_WORDS)}
        if isinstance(o, list):
            return [clean(v) for v in o]
        return "<removed>" if isinstance(o, str) and o in env_values else o

    names(obj)
    return clean(obj)


def software_versions() -> dict[str, Any]:
    """This package's version and commit, Python and every library the data depends on
    (:func:`aerosafe_daq.provenance.software`)."""
    from ..provenance import software

    return software()


def session_meta(session: str, given: dict[str, Any], *, start_ns: int | None = None,
                 anchor_offset_ns: int | None = None) -> dict[str, Any]:
    """session.json content: the documented keys first, then anything else given, scrubbed."""
    meta: dict[str, Any] = {k: None for k in SESSION_KEYS}
    meta.update(schema_version=SCHEMA_VERSION, session=session, software=software_versions(),
                host={"name": socket.gethostname(), "platform": platform.platform()}, order=[])
    if start_ns is not None:
        meta.update(start=iso_utc(start_ns), start_ns=int(start_ns),
                    clock={"epoch_minus_monotonic_ns": anchor_offset_ns})
    given = dict(given)
    if "profile" in given and "device_profile" not in given:
        given["device_profile"] = given.pop("profile")
    meta.update({k: v for k, v in plain(given).items() if v is not None or k not in meta})
    return scrub_secrets(meta)
