"""One notion of time for the engine and the devices, real or simulated.

Everything stamps with :meth:`Clock.monotonic_ns`; waiting goes through :meth:`Clock.sleep`.
With real devices that is the host's monotonic clock; on the simulated testbed it is virtual
time that only moves when someone sleeps, so a run goes as fast as the physics allows.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    def monotonic_ns(self) -> int: ...

    def sleep(self, seconds: float) -> None: ...

    def time_ns(self) -> int:
        """Wall-clock time (UTC epoch ns) matching ``monotonic_ns`` now."""
        ...


class RealClock:
    """The host's clocks. Also drives the simulated testbed in real time, when a lab mixes
    real devices with simulated ones (``now_s``, ``advance``)."""

    def monotonic_ns(self) -> int:
        return time.monotonic_ns()

    def time_ns(self) -> int:
        return time.time_ns()

    @property
    def now_s(self) -> float:
        return time.monotonic_ns() / 1e9

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)

    def advance(self, seconds: float) -> None:
        self.sleep(seconds)


class SimClock:
    """Virtual time: starts at ``start_ns`` and advances only in :meth:`sleep`/:meth:`advance`.

    ``epoch_ns`` is the wall-clock time that virtual time 0 stands for, so recordings made on
    the sim carry plausible UTC stamps.
    """

    def __init__(self, start_ns: int = 0, epoch_ns: int | None = None):
        self._now_ns = int(start_ns)
        self.epoch_ns = time.time_ns() if epoch_ns is None else int(epoch_ns)
        self._lock = threading.Lock()

    def monotonic_ns(self) -> int:
        return self._now_ns

    def time_ns(self) -> int:
        return self.epoch_ns + self._now_ns

    @property
    def now_s(self) -> float:
        return self._now_ns / 1e9

    def sleep(self, seconds: float) -> None:
        self.advance(seconds)

    def advance(self, seconds: float) -> None:
        if seconds < 0:
            raise ValueError(f"cannot go back in time ({seconds} s)")
        with self._lock:
            self._now_ns += round(seconds * 1e9)

    def continue_after(self, epoch_ns: int, gap_s: float = 1.0) -> None:
        """Move the epoch so that now is at least ``gap_s`` after ``epoch_ns`` (UTC ns).

        A resumed session's virtual time carries on after the last stamp of its recording: the
        first run's virtual time ran ahead of the wall clock, so a fresh epoch (the wall time
        now) would stamp the new run before the old one. Only ever moves the epoch forward.
        """
        target = int(epoch_ns) + round(gap_s * 1e9)
        with self._lock:
            if self.epoch_ns + self._now_ns < target:
                self.epoch_ns = target - self._now_ns
