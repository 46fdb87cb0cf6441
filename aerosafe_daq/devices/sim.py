"""The ``sim`` driver of every kind: devices that act on the simulated testbed's World.

They keep the same contracts as the real drivers (typed errors, relays off on close, the
relay watchdog, readings stamped on the clock), so the engine cannot tell them apart. Time
is the world's SimClock: a rover's trip or a relay pulse advances virtual time.
"""

from __future__ import annotations

import logging
from collections.abc import Callable

import numpy as np

from ..sim.sources import mouth_position
from ..sim.world import RELAYS, SimError, World
from .base import (
    AudioBlock,
    DeviceBase,
    DeviceError,
    DeviceInfo,
    DeviceNotConnectedError,
    DeviceTimeoutError,
    PmSample,
    Pose,
    PurifierStatus,
)
from .registry import DeviceContext

log = logging.getLogger(__name__)

SPS30_PERIOD_S = 1.0
CLEANING_S = 10.0


class SimDevice(DeviceBase):
    driver = "sim"

    def __init__(self, role: str, settings, context: DeviceContext):
        super().__init__(role)
        if not isinstance(context.world, World):
            raise DeviceNotConnectedError("a sim device needs the simulated testbed (no World "
                                          "in the device context)", role=role)
        self.settings = settings
        self.world: World = context.world
        self.clock = context.world.clock  # virtual time: the world's, whatever else is passed

    def describe(self) -> DeviceInfo:
        return DeviceInfo("sim", self.role, product="simulated",
                          detail={"testbed": self.world.testbed.name})


class SimParticleSensor(SimDevice):
    """An SPS30 at its testbed position: a new reading once a second."""

    def __init__(self, role: str, settings, context: DeviceContext):
        super().__init__(role, settings, context)
        self.sensor_id = role.partition(".")[2]
        if self.sensor_id not in self.world.sensor_ids:
            raise DeviceNotConnectedError(f"no sensor {self.sensor_id!r} on testbed "
                                          f"{self.world.testbed.name!r}", role=role)
        self._last_s: float | None = None
        self._cleaning_until = -1.0

    def describe(self) -> DeviceInfo:
        index = self.world.sensor_ids.index(self.sensor_id)
        return DeviceInfo("sim", self.role, serial=self.world.sensors.serials[index],
                          firmware="sim", product="00080000",
                          detail={"testbed": self.world.testbed.name})

    def read(self) -> PmSample | None:
        self._require()
        now = self.clock.now_s
        if now < self._cleaning_until:
            return None
        if self._last_s is not None and now - self._last_s < SPS30_PERIOD_S - 1e-9:
            return None
        self._last_s = now
        return PmSample.from_values(self.world.read_sensor(self.sensor_id),
                                    self.clock.monotonic_ns())

    def clean(self) -> None:
        self._require()
        self._cleaning_until = self.clock.now_s + CLEANING_S


class SimRelay(SimDevice):
    """The fog machine's trigger or the compressor valve of the cough emulator."""

    def __init__(self, role: str, settings, context: DeviceContext):
        super().__init__(role, settings, context)
        if role not in RELAYS:
            raise DeviceError(f"the simulated testbed has no relay for role {role!r}", role=role)
        self.name = RELAYS[role]

    def connect(self) -> None:
        super().connect()
        self.world.relay_max_on_s[self.name] = float(self.settings.max_on)
        self.world.set_relay(self.name, False)

    @property
    def state(self) -> bool:
        self.world.sync()  # the watchdog may have switched it off meanwhile
        return self.world.relays[self.name]

    def set(self, on: bool) -> None:
        self._require()
        self.world.set_relay(self.name, bool(on))

    def pulse(self, seconds: float) -> None:
        self.set(True)
        try:
            self.clock.sleep(seconds)
        finally:
            self.world.set_relay(self.name, False)

    def close(self) -> None:
        if self.connected:
            self.world.set_relay(self.name, False)
        super().close()


class SimRover(SimDevice):
    """A rover that drives the grid path around furniture at its profile speed."""

    def __init__(self, role: str, settings, context: DeviceContext):
        super().__init__(role, settings, context)
        self.agent = role.partition(".")[0]

    def _where(self) -> tuple[tuple[int, int], str]:
        if self.agent in self.world.agents:
            return self.world.agents[self.agent]
        raise DeviceError(f"the testbed gives no home cell for the {self.agent}", role=self.role)

    def goto(self, cell: tuple[int, int], heading: str, timeout_s: float | None = None) -> Pose:
        self._require()
        here, _ = self._where()
        world = self.world
        reason = world.testbed.why_inaccessible(tuple(cell), world.layout)
        if reason:
            raise DeviceError(f"cannot drive there: {reason}", role=self.role)
        metres = world.testbed.path_length_m(here, tuple(cell), world.layout)
        if metres is None:
            raise DeviceError(f"no path from {list(here)} to {list(cell)} around the furniture",
                              role=self.role)
        travel = metres / float(self.settings.speed)
        limit = float(timeout_s) if timeout_s is not None else float("inf")
        if travel > limit:
            self.clock.sleep(limit)
            raise DeviceTimeoutError(f"did not reach {list(cell)} within {limit:g} s "
                                     f"(needs {travel:.0f} s)", role=self.role)
        self.clock.sleep(travel)
        try:
            world.place(self.agent, tuple(cell), heading)
        except SimError as exc:
            raise DeviceError(str(exc), role=self.role) from None
        return self.pose()

    def pose(self) -> Pose:
        cell, heading = self._where()
        x, y = self.world.testbed.cell_center_m(cell)
        return Pose(tuple(cell), heading, False, x, y)

    def stop(self) -> None:
        """Moves are whole in virtual time: nothing is ever under way."""

    def ping(self) -> float:
        return 0.0


class SimPurifier(SimDevice):
    """The purifier's fan, on the purifier rover's cell."""

    def __init__(self, role: str, settings, context: DeviceContext):
        super().__init__(role, settings, context)
        self.model = settings.purifier_model()
        self.mode = "manual"

    def set(self, power: bool, fan: int | None = None, mode: str | None = None) -> None:
        self._require()
        fan = fan if fan is not None else max(self.model.levels)
        if power and fan not in self.model.cadr_m3_per_s:
            raise DeviceError(f"fan level {fan} is not one the {self.model.name} has "
                              f"({', '.join(map(str, self.model.levels))})", role=self.role)
        if mode is not None and mode not in self.model.modes:
            raise DeviceError(f"mode {mode!r} is not one the {self.model.name} has "
                              f"({', '.join(self.model.modes)})", role=self.role)
        self.mode = mode or self.mode
        cell = self.world.agents.get("purifier", (None,))[0]
        try:
            self.world.set_purifier(bool(power), cell, self.model.cadr_m3_per_s.get(fan, 0.0)
                                    if power else 0.0, fan if power else None)
        except SimError as exc:
            raise DeviceError(str(exc), role=self.role) from None

    def status(self) -> PurifierStatus:
        state = self.world.purifier
        return PurifierStatus(state.power, state.fan, self.mode, 100)


class SimAc(SimDevice):
    def set(self, power: bool, fan: str | None = None) -> None:
        self._require()
        try:
            self.world.set_ac(bool(power), fan, self.world.ac.location)  # it stays where it is
        except SimError as exc:
            raise DeviceError(str(exc), role=self.role) from None


class SimMicrophone(SimDevice):
    """The array's channels as virtual time passes: room background noise, plus each cough's
    sound from the cougher's mouth, rendered to the testbed's array by
    :func:`aerosafe_daq.audio.render.render_at_array` (RT60 0.4 s; without pyroomacoustics,
    or without ``microphone:`` in the testbed, the coughs are silent)."""

    samplerate = 16000
    channels = 4
    NOISE_RMS = 30.0  # int16 counts: a quiet room
    COUGH_PEAK = 8000.0  # int16 counts at the loudest microphone: a cough at 1-2 m

    def __init__(self, role: str, settings, context: DeviceContext):
        super().__init__(role, settings, context)
        self._callback: Callable[[AudioBlock], None] | None = None
        self._frames = 0
        self._start_s = 0.0
        self._rng = np.random.default_rng(self.world.seed + 101)
        self.block = 1600
        self._sounds: list[tuple[int, np.ndarray]] = []  # (first frame, (frames, channels))
        self._seen_releases = 0
        self._cough_cache: dict[tuple, np.ndarray | None] = {}

    def start(self, callback: Callable[[AudioBlock], None]) -> None:
        self._require()
        self._callback = callback
        self._frames = 0
        self._start_s = self.clock.now_s
        self._start_ns = self.clock.monotonic_ns()
        self._sounds, self._seen_releases = [], len(self.world.releases)
        self.world.audio_listeners.append(self._render)

    def _render(self, now_s: float) -> None:
        for release in self.world.releases[self._seen_releases:]:
            sound = self._cough_sound()
            if sound is not None:
                at = round((release.time_s - self._start_s) * self.samplerate)
                self._sounds.append((max(at, self._frames), sound))
        self._seen_releases = len(self.world.releases)
        due = int((now_s - self._start_s) * self.samplerate)
        while self._callback is not None and due - self._frames >= self.block:
            audio = self._rng.normal(0, self.NOISE_RMS, (self.block, self.channels))
            audio += self._sound_in(self._frames, self.block)
            adc_ns = self._start_ns + round(self._frames / self.samplerate * 1e9)
            block = AudioBlock(np.clip(audio, -32768, 32767).astype(np.int16), adc_ns,
                               self._frames)
            self._frames += self.block
            self._callback(block)

    def _sound_in(self, first: int, frames: int) -> np.ndarray:
        """The coughs' sound over frames ``first`` to ``first + frames``; finished ones go."""
        out = np.zeros((frames, self.channels))
        for start, sound in self._sounds:
            lo, hi = max(first, start), min(first + frames, start + len(sound))
            if lo < hi:
                out[lo - first:hi - first] += sound[lo - start:hi - start]
        self._sounds = [(s, x) for s, x in self._sounds if s + len(x) > first + frames]
        return out

    def _cough_sound(self) -> np.ndarray | None:
        """``(frames, channels)`` counts of a cough from where the cougher stands (cached)."""
        testbed = self.world.testbed
        where = self.world.agents.get("cougher")
        if where is None or testbed.microphone is None \
                or testbed.microphone.channels != self.channels:
            return None
        if where not in self._cough_cache:
            try:
                from ..audio.render import LEAD_S, cough_sound, render_at_array
                mouth = mouth_position(testbed, *where, self.world.mouth_height_m)
                audio = render_at_array(cough_sound(self.samplerate, seed=self.world.seed),
                                        tuple(mouth), testbed, self.samplerate, snr_db=None)
            except ImportError:
                log.warning("%s: coughs are silent in the sim without pyroomacoustics "
                            "(pip install pyroomacoustics)", self.role)
                audio = None
            if audio is not None:
                audio = audio[:, round(LEAD_S * self.samplerate):].T
                audio *= self.COUGH_PEAK / np.abs(audio).max()
            self._cough_cache[where] = audio
        return self._cough_cache[where]

    def stop(self) -> None:
        if self._render in self.world.audio_listeners:
            self.world.audio_listeners.remove(self._render)
        self._callback = None

    def close(self) -> None:
        self.stop()
        super().close()
