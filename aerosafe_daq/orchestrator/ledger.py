"""The write-ahead ledger of a session: ``ledger.jsonl``, one JSON object per line.

The engine appends a line when a run starts or resumes and at every trial boundary, and
fsyncs each one, so after a crash the ledger says which trials ended and how.
``aerosafe run --resume`` runs, in plan order, every trial the ledger does not show as
``done`` or ``skipped``: a finished trial never runs twice, and a trial that was cut short
(killed, aborted by an interlock) runs again from its start.

Lines: ``{"kind": "run", "resume": bool, "time": ..., "plan": [indexes], ...}``,
``{"kind": "trial_start", "trial": i, "attempt": n, "time": ...}`` and
``{"kind": "trial_end", "trial": i, "attempt": n, "status": ..., "time": ..., "note": ...}``.
A torn last line (the process died while writing it) is ignored.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import AerosafeError, printable, snippet
from ..files import FileProblem, read_bounded

LEDGER_NAME = "ledger.jsonl"
FINISHED = ("done", "skipped")
MAX_LEDGER_BYTES = 256 * 1024 * 1024  # a few hundred bytes a trial: far past limits.trials
"""Trial end statuses that resume does not run again."""


class LedgerError(AerosafeError, ValueError):
    """The ledger cannot be read (not a session's ledger, or a line that is not JSON)."""


@dataclass
class LedgerState:
    """What a ledger says: the latest status of each trial and how often each started."""

    status: dict[int, str] = field(default_factory=dict)
    attempts: dict[int, int] = field(default_factory=dict)
    runs: int = 0

    def finished(self, trial: int) -> bool:
        return self.status.get(trial) in FINISHED

    def unfinished(self, indexes: list[int]) -> list[int]:
        return [i for i in indexes if not self.finished(i)]


class Ledger:
    """Appends fsynced lines to ``folder/ledger.jsonl``."""

    def __init__(self, folder: str | Path):
        self.path = Path(folder) / LEDGER_NAME
        self.state = read_ledger(self.path) if self.path.exists() else LedgerState()

    def run(self, *, resume: bool, **fields: Any) -> None:
        self.state.runs += 1
        self._append({"kind": "run", "resume": resume, **fields})

    def trial_start(self, trial: int) -> int:
        attempt = self.state.attempts.get(trial, 0) + 1
        self.state.attempts[trial] = attempt
        self.state.status[trial] = "running"
        self._append({"kind": "trial_start", "trial": trial, "attempt": attempt})
        return attempt

    def trial_end(self, trial: int, status: str, note: str = "") -> None:
        self.state.status[trial] = status
        self._append({"kind": "trial_end", "trial": trial,
                      "attempt": self.state.attempts.get(trial, 0), "status": status,
                      "note": note})

    def _append(self, entry: dict[str, Any]) -> None:
        line = json.dumps({**entry, "time": time.time()}, default=str) + "\n"
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())


def read_ledger(path: str | Path) -> LedgerState:
    """The state a ledger file describes; its torn last line, if any, is ignored."""
    path = Path(path)
    state = LedgerState()
    try:
        lines = read_bounded(path, MAX_LEDGER_BYTES).split(b"\n")
    except FileProblem as exc:
        raise LedgerError(f"{path}: cannot read the ledger ({exc})") from None
    for number, raw in enumerate(lines, 1):
        if not raw.strip():
            continue
        try:
            entry = json.loads(raw.decode("utf-8"))
        except ValueError:  # not UTF-8, or not JSON
            if number == len(lines):  # written up to the crash, without its newline
                break
            raise LedgerError(f"{path}:{number}: not a ledger line (not JSON)") from None
        if not isinstance(entry, dict):
            raise LedgerError(f"{path}:{number}: not a ledger line (not a JSON object)")
        kind, trial = entry.get("kind"), entry.get("trial")
        if kind == "run":
            state.runs += 1
        elif kind == "trial_start" and isinstance(trial, int):
            attempt = entry.get("attempt", state.attempts.get(trial, 0) + 1)
            if isinstance(attempt, bool) or not isinstance(attempt, int):
                raise LedgerError(f"{path}:{number}: not a ledger line (attempt "
                                  f"{snippet(attempt)} is not a whole number)")
            state.attempts[trial] = attempt
            state.status[trial] = "running"
        elif kind == "trial_end" and isinstance(trial, int):
            state.status[trial] = printable(str(entry.get("status", "done")), 40)
    return state
