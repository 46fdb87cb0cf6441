"""What a running engine is doing, for a live display or a log line (read from another thread).

The engine updates one :class:`RunStatus` in place as it goes; a display polls
:meth:`RunStatus.snapshot` a few times a second of wall time, whatever the clock. Times are
on the engine's clock (``now_s``), so a countdown is ``phase_ends_s - now_s`` on virtual time
too.

The ETA is the plan left (the rest of the running trial and the trials not yet run, as
:func:`aerosafe_daq.protocol.estimate.estimate` plans them) at the pace measured so far: clock
seconds taken per planned second of the work done, time paused or at a prompt left out
(:func:`pace`, :func:`eta_s`). A real testbed is slower than its plan (rovers, device calls,
the operator), so the plan alone runs out before the run does.
"""

from __future__ import annotations

import copy
import threading
from dataclasses import dataclass, field

PHASES = ("setup", "baseline", "cough", "record", "settle", "paused", "prompt", "done",
          "stopped", "interrupted")
ENDED = ("done", "stopped", "interrupted")
"""The phases a run ends in: every trial run, stopped (an abort, a device), or interrupted."""

MIN_MEASURED_S = 1.0
"""Planned seconds of work done before the measured pace is used (until then: the plan's)."""
MIN_ETA_S = 1.0
"""The least ETA while work remains: an overrunning phase is not done yet."""


def pace(done_plan_s: float, elapsed_s: float, *, min_plan_s: float = MIN_MEASURED_S) -> float:
    """Clock seconds per planned second of the work done: ``elapsed_s / done_plan_s``.

    1.0 (the plan's own pace) until ``min_plan_s`` of the plan is done, so the first seconds
    of setup do not give an ETA of hours.
    """
    if done_plan_s < min_plan_s or elapsed_s <= 0:
        return 1.0
    return elapsed_s / done_plan_s


def eta_s(left_plan_s: float, done_plan_s: float, elapsed_s: float, *,
          at_least_s: float = 0.0) -> float:
    """Clock seconds the rest of the run should take: the plan left at the pace so far.

    ``elapsed_s`` leaves out time paused; ``at_least_s`` is a floor the caller knows (the
    running phase's own countdown). Never under :data:`MIN_ETA_S`: call it while work remains.
    """
    return max(left_plan_s * pace(done_plan_s, elapsed_s), at_least_s, MIN_ETA_S)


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
    """Clock seconds the rest of the run is estimated to take (:func:`eta_s`); ``None`` once
    the run has ended, or before it is known."""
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
