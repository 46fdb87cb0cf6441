"""What a running engine is doing, for a live display or a log line (read from another thread).

The engine updates one :class:`RunStatus` in place as it goes; a display polls
:meth:`RunStatus.snapshot` a few times a second of wall time, whatever the clock. Times are
on the engine's clock (``now_s``), so a countdown is ``phase_ends_s - now_s`` on virtual time
too.
"""

from __future__ import annotations

import copy
import threading
from dataclasses import dataclass, field

PHASES = ("setup", "baseline", "cough", "record", "settle", "paused", "prompt", "done")


@dataclass
class RunStatus:
    protocol: str = ""
    session: str = ""
    trials_total: int = 0
    trial: int | None = None
    """Index of the trial running (from 0), ``None`` between trials."""
    trials_done: int = 0
    """Trials ended so far (done, aborted or skipped), this run and any resumed from."""
    description: str = ""
    """The running trial's conditions in a few words."""
    phase: str = "setup"
    phase_ends_s: float | None = None
    """Clock time the phase is planned to end (``None``: open-ended, like setup)."""
    now_s: float = 0.0
    eta_s: float | None = None
    """Clock seconds the rest of the run is estimated to take."""
    latest_pm2_5: dict[str, float] = field(default_factory=dict)
    """Newest PM2.5 reading per sensor id (ug/m3)."""
    stale: dict[str, float] = field(default_factory=dict)
    """Sensors without a reading lately: seconds since their last one."""
    message: str = ""
    """The latest notable thing (an interlock, a prompt, a skipped trial)."""
    virtual: bool = False
    """True on the simulated clock (the run goes faster than real time)."""
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def update(self, **changes: object) -> None:
        with self._lock:
            for key, value in changes.items():
                setattr(self, key, value)

    def reading(self, sensor: str, pm2_5: float) -> None:
        with self._lock:
            self.latest_pm2_5[sensor] = pm2_5
            self.stale.pop(sensor, None)

    def snapshot(self) -> RunStatus:
        """A consistent copy, safe to read while the engine goes on."""
        with self._lock:
            out = copy.copy(self)
            out.latest_pm2_5 = dict(self.latest_pm2_5)
            out.stale = dict(self.stale)
        out._lock = threading.Lock()
        return out

    @property
    def countdown_s(self) -> float | None:
        if self.phase_ends_s is None:
            return None
        return max(0.0, self.phase_ends_s - self.now_s)
