"""The simulated testbed: room, air, agents and devices' state, advancing on a SimClock.

The sim devices act on a :class:`World` (relays, rovers, purifier, AC) and read from it
(particle sensors, microphones). Physics runs lazily: whenever the world is touched it
first catches up with its clock, one transport step at a time, so devices that sleep on the
clock get the room as it is at that moment.

Each cough's aerosol is a tracer: one column of voxel contents, the share of that puff in
each voxel, carried by the flow and taken by its sinks. A bin's concentration is the
tracer times that puff's particles in the bin times what uniform losses (deposition,
evaporation) have left of the bin since the puff. A new configuration (AC, purifier, layout)
swaps in its transport step; what is in the air carries over.
"""

from __future__ import annotations

import functools
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from hashlib import sha256

import numpy as np

from ..clock import RealClock, SimClock
from ..errors import AerosafeError
from ..protocol.plan import AcState, PurifierState
from ..protocol.testbed import BASE_LAYOUT, Testbed
from .aerosol import BACKGROUND, FOG, N_BINS, Aerosol
from .flow import AirConfig, solve_flow
from .room import VoxelRoom
from .sources import (
    Puff,
    ac_vent,
    exhaust_of,
    mouth_position,
    puff_distribution,
    purifier_vent,
)
from .sps30 import Sps30Bank
from .transport import DEFAULT_DIFFUSIVITY, Transport, build_transport, step_for

COUGH_FLOW_M3_PER_S = 2.6e-3   # the emulator's compressor valve: 2.6 L/s
FOG_OUTPUT_UG_PER_S = 1000.0   # aerosol the fog machine loads into the tube per second
MOUTH_HEIGHT_M = 1.2
RELAYS = {"cougher.fog": "fog", "cougher.compressor": "compressor"}
"""The cough emulator's relays in the world, by device role."""
SPENT_UG_M3 = 1e-4             # a puff whose densest voxel holds less is dropped
PRUNE_EVERY_S = 30.0           # how often spent puffs are looked for (simulated seconds)

_CACHE: OrderedDict[tuple, Transport] = OrderedDict()
_CACHE_SIZE = 24


class SimError(AerosafeError, ValueError):
    """A request the simulated testbed cannot carry out (a cell under furniture...)."""


@dataclass
class Release:
    time_s: float
    particles: np.ndarray  # per bin, 0.3-10 um
    aerosol: Aerosol


def _locked(method):
    """Run ``method`` holding the world's lock: in real time, sensor threads read the twin
    while the engine switches its relays and moves its agents."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with self._lock:
            return method(self, *args, **kwargs)

    return wrapper


@dataclass
class World:
    testbed: Testbed
    resolution_m: float = 0.1
    clock: SimClock | RealClock = field(default_factory=SimClock)
    """Virtual time by default; a RealClock runs the twin in real time beside real devices."""
    aerosol: Aerosol = FOG
    background_pm2_5: float = 3.0
    """Ambient PM2.5 (ug/m3), constant: the building's air."""
    seed: int = 0
    method: str = "semi-lagrangian"
    diffusivity_m2_per_s: float = DEFAULT_DIFFUSIVITY
    fog_output_ug_per_s: float = FOG_OUTPUT_UG_PER_S
    mouth_height_m: float = MOUTH_HEIGHT_M

    def __post_init__(self) -> None:
        self.dt_s = step_for(self.resolution_m)
        self.layout = BASE_LAYOUT
        self.ac = AcState(power=False)
        self.purifier = PurifierState(power=False)
        self.agents: dict[str, tuple[tuple[int, int], str]] = {
            name: (agent.home, agent.heading) for name, agent in self.testbed.agents.items()}
        self.relays = {"fog": False, "compressor": False}
        self.relay_max_on_s: dict[str, float] = {}
        """Watchdog limits set by the sim relays: a relay on longer is switched off."""
        self._relay_deadline: dict[str, float] = {}
        self.audio_listeners: list = []
        self._changes = 0  # counts changes to the air between steps (puffs, configurations)
        self._bins_key: tuple | None = None
        self._bins: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._readings_key: tuple | None = None
        self._readings: dict[str, dict[str, float]] = {}
        """One measurement of every unit per state of the air, handed out unit by unit (the
        sensors of one second are read one after another; measuring them together is 9x
        cheaper)."""
        self._fog_since: float | None = None
        self._valve_since: float | None = None
        self._fog_charge_ug = 0.0
        self.releases: list[Release] = []
        self.tracers = np.zeros((0, 0))
        self.events: list[tuple[float, str, str]] = []
        self._t = self.clock.now_s
        self._next_prune_s = self._t
        self._lock = threading.RLock()  # sensor loops read while the engine drives
        self._fingerprint = sha256(self.testbed.model_dump_json().encode()).hexdigest()
        self.sensor_ids = [s.id for s in self.testbed.sensors]
        serials = [f"SIM{self.seed:04d}{i:04d}" for i in range(len(self.sensor_ids))]
        self.sensors = Sps30Bank(serials, np.random.default_rng(self.seed))
        self._configure()

    # ---- configuration ---------------------------------------------------------------------
    def _configure(self) -> None:
        self._changes += 1
        self.room = VoxelRoom(self.testbed, self.resolution_m, self.layout)
        positions = [self.testbed.sensor_position_m(s) for s in self.testbed.sensors]
        self._probe = self.room.probe(np.array(positions))
        vents = []
        if self.ac.power:
            vents.append(ac_vent(self.testbed, self.ac.fan, self.ac.location))
        if self.purifier.power and self.purifier.cell is not None:
            vents.append(purifier_vent(self.testbed, self.purifier.cell,
                                       self.purifier.cadr_m3_per_s))
        self.air = AirConfig(tuple(vents), exhaust_of(self.testbed), self.testbed.leakage)
        key = (self._fingerprint, self.resolution_m, self.layout, self.air, self.dt_s,
               self.diffusivity_m2_per_s, self.method)
        transport = _CACHE.pop(key, None)
        if transport is None:
            flow = solve_flow(self.room, self.air)
            transport = build_transport(flow, self.dt_s, self.diffusivity_m2_per_s, self.method)
        _CACHE[key] = transport
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
        self.transport = transport
        if self.tracers.shape[0] not in (0, self.room.n):
            raise AssertionError("voxel count changed with the configuration")

    @_locked
    def set_ac(self, power: bool, fan: str | None = None, location: str | None = None) -> None:
        self.sync()
        unit = self.testbed.ac
        if unit is None:
            if power:
                raise SimError(f"testbed {self.testbed.name!r} has no AC unit")
            return
        location = location or unit.default_location
        if location not in unit.locations:
            raise SimError(f"AC location {location!r} is not one of {', '.join(unit.locations)}")
        if power:
            fan = fan or next(iter(unit.fans))
            if fan not in unit.fans:
                raise SimError(f"AC fan level {fan!r} is not one of {', '.join(unit.fans)}")
            self.ac = AcState(True, fan, location, unit.fans[fan])
        else:
            self.ac = AcState(False, None, location)
        self._event("ac", self.ac.label())
        self._configure()

    @_locked
    def set_purifier(self, power: bool, cell: tuple[int, int] | None = None,
                     cadr_m3_per_s: float = 0.0, fan: int | None = None) -> None:
        self.sync()
        if power:
            cell = cell if cell is not None else (self.agents.get("purifier", (None,))[0])
            if cell is None:
                raise SimError("the purifier needs a cell")
            self._check_cell(cell, "purifier")
            self.agents["purifier"] = (tuple(cell), self.agents.get("purifier", (cell, "N"))[1])
            self.purifier = PurifierState(True, tuple(cell), False, fan, cadr_m3_per_s)
        else:
            self.purifier = PurifierState(False)
        self._event("purifier", self.purifier.label())
        self._configure()

    @_locked
    def set_layout(self, layout: str) -> None:
        if layout not in self.testbed.layout_names:
            known = ", ".join(self.testbed.layout_names)
            raise SimError(f"layout {layout!r} is not one of {known}")
        self.sync()
        self.layout = layout
        self._event("layout", layout)
        self._configure()

    @_locked
    def place(self, agent: str, cell: tuple[int, int], heading: str = "N") -> None:
        """Put a rover on a cell (the sim rover's motion ends here)."""
        self.sync()
        self._check_cell(cell, agent)
        self.agents[agent] = (tuple(cell), heading)
        self._event(f"{agent}.rover", f"at {list(cell)} {heading}")
        if agent == "purifier" and self.purifier.power:
            self.purifier = PurifierState(True, tuple(cell), False, self.purifier.fan,
                                          self.purifier.cadr_m3_per_s)
            self._configure()

    def _check_cell(self, cell: tuple[int, int], what: str) -> None:
        reason = self.testbed.why_inaccessible(tuple(cell), self.layout)
        if reason:
            raise SimError(f"{what}: {reason}")

    # ---- the cough emulator ----------------------------------------------------------------
    @_locked
    def set_relay(self, name: str, on: bool) -> None:
        """``fog`` loads the tube while on; ``compressor`` blows it out as a puff."""
        if name not in self.relays:
            raise SimError(f"no relay {name!r} (fog, compressor)")
        self.sync()
        self._switch(name, on, self.clock.now_s)

    def _switch(self, name: str, on: bool, now: float) -> None:
        if self.relays[name] == on:
            return
        self.relays[name] = on
        self._event(name, "on" if on else "off")
        if on and name in self.relay_max_on_s:
            self._relay_deadline[name] = now + self.relay_max_on_s[name]
        else:
            self._relay_deadline.pop(name, None)
        if name == "fog":
            if on:
                self._fog_since = now
            else:
                self._fog_charge_ug += self.fog_output_ug_per_s * (now - self._fog_since)
        elif on:
            self._valve_since = now
        else:
            duration = now - self._valve_since
            self.release(Puff(COUGH_FLOW_M3_PER_S * duration, duration, self._fog_charge_ug))
            self._fog_charge_ug = 0.0

    @_locked
    def release(self, puff: Puff) -> None:
        """Put one puff into the air now, from the cougher's mouth along its heading."""
        self.sync()
        if "cougher" not in self.agents:
            raise SimError("no cougher on the testbed (testbed agents.cougher)")
        cell, heading = self.agents["cougher"]
        mouth = mouth_position(self.testbed, cell, heading, self.mouth_height_m)
        column = puff_distribution(self.room, mouth, heading, puff)
        self._changes += 1
        self.tracers = (column[:, None] if self.tracers.size == 0
                        else np.column_stack([self.tracers, column]))
        self.releases.append(Release(self.clock.now_s,
                                     self.aerosol.numbers_for_mass(puff.mass_ug), self.aerosol))
        self._event("cough", f"{puff.volume_m3 * 1e3:.2f} L, {puff.mass_ug / 1e3:.1f} mg")

    # ---- time ------------------------------------------------------------------------------
    @_locked
    def sync(self) -> None:
        """Step the physics up to the clock's time (relay watchdogs and microphones too)."""
        target = self.clock.now_s
        for name, deadline in list(self._relay_deadline.items()):
            if deadline <= target:
                self._event(f"{name}.watchdog", f"on longer than {self.relay_max_on_s[name]:g} s")
                self._switch(name, False, deadline)
        for listener in self.audio_listeners:
            listener(target)
        while self._t + self.dt_s <= target + 1e-9:
            if self.tracers.size:
                self.tracers = self.transport.step(self.tracers)
                self._drop_spent()
            self._t += self.dt_s

    def _drop_spent(self) -> None:
        """Forget the puffs whose densest voxel holds less than :data:`SPENT_UG_M3`: a
        thousandth of the SPS30's resolution, so no reading can change, while every tracer
        kept costs a transport product per step (a long sweep leaves dozens behind)."""
        if self._t < self._next_prune_s or not self.tracers.size:
            return
        self._next_prune_s = self._t + PRUNE_EVERY_S
        peak_share = self.tracers.max(axis=0) / self.room.voxel_m3
        mass = np.array([float(r.particles @ (r.aerosol.survival(self._t - r.time_s)
                                              * r.aerosol.particle_mass_ug))
                         for r in self.releases])
        alive = (peak_share * mass > SPENT_UG_M3) | (self._t - np.array(
            [r.time_s for r in self.releases]) < PRUNE_EVERY_S)
        if not alive.all():
            self.tracers = np.ascontiguousarray(self.tracers[:, alive])
            self.releases = [r for r, a in zip(self.releases, alive, strict=True) if a]
            self._changes += 1

    # ---- what the sensors see --------------------------------------------------------------
    @_locked
    def bins_at_sensors(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """True number (#/cm3), mass (ug/m3) and diameter sum per bin at every sensor,
        background included; each of shape ``(sensors, N_BINS)``. Computed once per state of
        the air: sensors read one by one in the same second share it."""
        self.sync()
        key = (self._t, self._changes)
        if self._bins_key == key:
            return self._bins
        self._bins_key, self._bins = key, self._bins_now()
        return self._bins

    def _bins_now(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        unit = BACKGROUND.numbers_for_mass(1.0)  # particles in 1 ug of background aerosol
        per_m3 = unit * self.background_pm2_5 / float(unit[:3] @ BACKGROUND.particle_mass_ug[:3])
        count = len(self.sensor_ids)
        numbers = np.tile(per_m3 * 1e-6, (count, 1))
        mass = np.tile(per_m3 * BACKGROUND.particle_mass_ug, (count, 1))
        diameters = numbers * BACKGROUND.particle_diameter_um
        if self.tracers.size:
            share = self._probe @ self.tracers / self.room.voxel_m3  # (sensors, releases) 1/m3
            for k, release in enumerate(self.releases):
                alive = release.particles * release.aerosol.survival(self._t - release.time_s)
                per_cm3 = share[:, k, None] * alive[None, :] * 1e-6
                numbers = numbers + per_cm3
                mass = mass + per_cm3 * 1e6 * release.aerosol.particle_mass_ug
                diameters = diameters + per_cm3 * release.aerosol.particle_diameter_um
        return numbers, mass, diameters

    @_locked
    def read_sensors(self) -> dict[str, dict[str, float]]:
        """One SPS30 reading from every sensor, now."""
        readings = self.sensors.measure(*self.bins_at_sensors())
        return dict(zip(self.sensor_ids, readings, strict=True))

    @_locked
    def read_sensor(self, sensor_id: str) -> dict[str, float]:
        """One SPS30 reading from one sensor, now."""
        if sensor_id not in self.sensor_ids:
            raise SimError(f"no sensor {sensor_id!r} on testbed {self.testbed.name!r}")
        i = self.sensor_ids.index(sensor_id)
        numbers, mass, diameters = self.bins_at_sensors()
        if self._readings_key != self._bins_key:  # the air changed: every unit measures anew
            self._readings_key = self._bins_key
            self._readings = dict(zip(self.sensor_ids, self.sensors.measure(
                numbers, mass, diameters), strict=True))
        reading = self._readings.pop(sensor_id, None)  # each unit's first read of this state
        if reading is not None:
            return reading
        return self.sensors.measure(numbers[i:i + 1], mass[i:i + 1], diameters[i:i + 1],
                                    units=[i])[0]

    def airborne_mass_ug(self) -> np.ndarray:
        """Aerosol from the puffs still in the air, per bin (background left out)."""
        self.sync()
        total = np.zeros(N_BINS)
        for k, release in enumerate(self.releases):
            share = float(self.tracers[:, k].sum())
            total += (share * release.particles * release.aerosol.survival(self._t - release.time_s)
                      * release.aerosol.particle_mass_ug)
        return total

    def _event(self, source: str, value: str) -> None:
        self.events.append((self.clock.now_s, source, value))
