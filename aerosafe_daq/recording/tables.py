"""The session's Parquet tables during a run: rewritten whole at each trial's end, cheaply.

A long session (the grid sweep: 396 trials, millions of samples) cannot rebuild ``pm.parquet``
from Python rows at every trial's end, nor keep every row in memory. So each finished trial's
samples become one part file (``.pm-parts/pm-NNNN.parquet``, written once), and
``pm.parquet`` is streamed from the parts, one trial in memory at a time. A trial run again
(a resumed session) replaces its part. The parts are a cache, removed when the recording is
finished; ``aerosafe recover`` rebuilds every table from the MCAP without them.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import pyarrow.parquet as pq

from .export import (
    EVENTS_NAME,
    PM_NAME,
    PM_TABLE,
    TRIALS_NAME,
    _replace_atomic,
    events_table,
    pm_table,
    trial_records,
    trials_table,
    write_table_atomic,
)

PARTS_DIR = ".pm-parts"


class SessionTables:
    """Writes ``pm.parquet``, ``events.parquet`` and ``trials.parquet`` of one session folder."""

    def __init__(self, folder: Path, session: str):
        self.folder, self.session = Path(folder), session
        self.parts: dict[int, Path] = {}
        """Part file of each finished trial, in the order the trials ended."""

    def add_finished(self, finished: list[tuple[int, list[tuple]]],
                     event_rows: list[tuple]) -> None:
        """Write the part of each ``(trial, pm rows)`` that ended since the last call."""
        if not finished:
            return
        trials = trial_records(event_rows)
        (self.folder / PARTS_DIR).mkdir(exist_ok=True)
        for trial, rows in finished:
            path = self.folder / PARTS_DIR / f"pm-{trial:04d}.parquet"
            write_table_atomic(pm_table(self.session, rows, trials), path)
            self.parts.pop(trial, None)
            self.parts[trial] = path

    def write(self, open_rows: list[tuple], event_rows: list[tuple], *,
              open_status: str) -> None:
        """All three tables: the finished trials' parts, then the rows of any trial still open
        (whose status is ``open_status``)."""
        trials = trial_records(event_rows, open_status)
        path = self.folder / PM_NAME
        tmp = path.with_name(f".{path.name}.tmp")
        try:
            with pq.ParquetWriter(tmp, PM_TABLE) as writer:
                for part in self.parts.values():
                    writer.write_table(pq.read_table(part, schema=PM_TABLE))
                if open_rows:
                    writer.write_table(pm_table(self.session, open_rows, trials))
            _replace_atomic(tmp, path)
        finally:
            tmp.unlink(missing_ok=True)
        write_table_atomic(events_table(event_rows), self.folder / EVENTS_NAME)
        write_table_atomic(trials_table(trials), self.folder / TRIALS_NAME)

    def close(self) -> None:
        """Remove the parts once the final tables are written (a resumed run makes them
        again from the recording)."""
        for part in (self.folder / PARTS_DIR).glob("pm-*.parquet"):
            part.unlink(missing_ok=True)
        self.parts.clear()
        with contextlib.suppress(OSError):
            (self.folder / PARTS_DIR).rmdir()
