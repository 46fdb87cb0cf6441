"""Sensor acquisition at 1 Hz per sensor, on the engine's clock.

In real time each sensor has its own thread on an absolute 1 s schedule (a slow or dead
sensor delays nobody else); on the simulated clock the engine calls :meth:`Acquisition.poll`
at each second of virtual time, because virtual time only moves when the engine sleeps. Either
way every reading goes to the recorder at once (its producers never block) and is kept here
for the engine: the latest value per sensor, the readings of the current trial (baseline and
settle decisions) and when each sensor last answered (the silent-sensor interlock).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from ..datatypes import PmSample
from ..devices.base import DeviceError

SAMPLE_PERIOD_S = 1.0
RETRY_S = 0.01
"""In real time, how soon a sensor that had no new reading at its tick is asked again."""


@dataclass
class SensorState:
    sensor: str
    device: Any
    silent_limit_s: float
    last_seen_s: float
    readings: list[tuple[float, float]] = field(default_factory=list)
    """(clock s, PM2.5) of the current trial."""
    error: str | None = None
    """The sensor's last failure, until it answers again."""
    excused: bool = False
    """Left out of the silence check for the rest of the trial (the operator chose so)."""


class Acquisition:
    """Reads every sensor once a second and hands each reading to ``on_sample``.

    ``on_sample(sensor, sample)`` records it; ``on_error(sensor, message)`` is called once
    when a sensor starts failing (and again with ``None`` when it comes back).
    """

    def __init__(self, sensors: dict[str, Any], clock: Any, *, threaded: bool,
                 silent_limits: dict[str, float],
                 on_sample: Callable[[str, PmSample], None],
                 on_error: Callable[[str, str | None], None]):
        self.clock, self.threaded = clock, threaded
        now = clock.now_s
        self.sensors = {sid: SensorState(sid, dev, silent_limits.get(sid, 10.0), now)
                        for sid, dev in sensors.items()}
        self._on_sample, self._on_error = on_sample, on_error
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        if not self.threaded:
            return
        origin = self.clock.now_s
        for state in self.sensors.values():
            thread = threading.Thread(target=self._loop, args=(state, origin), daemon=True,
                                      name=f"sensor-{state.sensor}")
            self._threads.append(thread)
            thread.start()

    def stop(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=5.0)
        self._threads.clear()

    # -- the engine's view -------------------------------------------------------------------
    def poll(self) -> None:
        """Simulated clock: read every sensor now (the engine calls this once a second)."""
        for state in self.sensors.values():
            self._read(state)

    def begin_trial(self) -> None:
        with self._lock:
            for state in self.sensors.values():
                state.readings.clear()
                state.excused = False

    def readings(self, sensor: str, since_s: float = float("-inf"),
                 until_s: float = float("inf")) -> list[float]:
        """PM2.5 of this trial's readings of ``sensor`` taken in ``[since_s, until_s)``."""
        with self._lock:
            return [v for t, v in self.sensors[sensor].readings if since_s <= t < until_s]

    def latest(self) -> dict[str, float]:
        """The newest PM2.5 of each sensor that has read in this trial (an excused, silent
        sensor's last value is left out: it would hold the settle rule up)."""
        with self._lock:
            return {s: st.readings[-1][1] for s, st in self.sensors.items()
                    if st.readings and not st.excused}

    def silent(self) -> list[tuple[str, float, str | None]]:
        """Sensors silent for longer than their limit: ``(sensor, seconds, last error)``."""
        now = self.clock.now_s
        with self._lock:
            return [(s.sensor, now - s.last_seen_s, s.error) for s in self.sensors.values()
                    if now - s.last_seen_s > s.silent_limit_s and not s.excused]

    def excuse(self, sensor: str) -> None:
        """Leave ``sensor`` out of the silence check until the next trial."""
        with self._lock:
            self.sensors[sensor].excused = True

    def forgive(self, sensor: str | None = None) -> None:
        """Start the silence count again (the operator chose to go on without it)."""
        now = self.clock.now_s
        with self._lock:
            for state in self.sensors.values():
                if sensor is None or state.sensor == sensor:
                    state.last_seen_s = now

    # -- reading -----------------------------------------------------------------------------
    def _read(self, state: SensorState) -> bool:
        got = False
        while self._read_one(state):
            got = True
            if not getattr(state.device, "pending", 0):  # a remote sensor's backlog: all now
                break
        return got

    def _read_one(self, state: SensorState) -> bool:
        try:
            sample = state.device.read()
        except DeviceError as exc:
            if state.error is None:
                state.error = str(exc)
                self._on_error(state.sensor, state.error)
            return False
        if sample is None:
            return False
        now = self.clock.now_s
        with self._lock:
            state.last_seen_s = now
            state.readings.append((now, sample.pm2_5))
            came_back, state.error = state.error is not None, None
        if came_back:
            self._on_error(state.sensor, None)
        self._on_sample(state.sensor, sample)
        return True

    def _loop(self, state: SensorState, origin_s: float) -> None:
        tick = 0
        while not self._stop.is_set():
            due = origin_s + tick * SAMPLE_PERIOD_S
            if self._wait_until(due):
                return
            got, late = self._read(state), False
            while not got and self.clock.now_s < due + SAMPLE_PERIOD_S - RETRY_S:
                if self._stop.wait(RETRY_S):  # no new reading yet: ask again shortly
                    return
                got, late = self._read(state), True
            if got and late:  # the sensor's own second runs behind ours: follow its phase
                origin_s += self.clock.now_s - due
            # the next tick on the absolute schedule, never two readings for one tick
            tick = max(tick + 1, int((self.clock.now_s - origin_s) / SAMPLE_PERIOD_S) + 1)

    def _wait_until(self, when_s: float) -> bool:
        """Sleep until ``when_s`` on the clock; True when asked to stop meanwhile."""
        wait = when_s - self.clock.now_s
        return self._stop.wait(wait) if wait > 0 else self._stop.is_set()
