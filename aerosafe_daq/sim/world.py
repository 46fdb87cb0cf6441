"""The simulated testbed: room, air, agents and devices' state, advancing on a SimClock.

The sim devices act on a :class:`World` (relays, rovers, purifier, AC) and read from it
(particle sensors, microphones). Physics runs lazily: whenever the world is touched it
first catches up with its clock, one transport step at a time, so devices that sleep on the
clock get the room as it is at that moment.

Each cough's aerosol is a tracer: one column of voxel contents, the share of that puff in
each voxel. While the puff's own momentum carries it, the column is the travelling cloud of
:class:`~.sources.PuffTrack` (sinks it passes still take their share); then the flow carries
it and its sinks take it. Room-scale eddies, too large for the grid's diffusion, exchange each
voxel's air with the room at the eddy turnover rate ``u' / L``, where ``u'`` is the room's
turbulent velocity: its natural convection and what the jets (AC, purifier outlet) stir up
from their kinetic energy, ``(jet_mixing * epsilon * L)^(1/3)``. A bin's concentration is the
tracer times what the puff's particles have become since it left the mouth (evaporation,
deposition at the room's turbulence; :meth:`~.aerosol.Aerosol.per_particle`). A new
configuration (AC, purifier, layout) swaps in its transport step; what is in the air carries
over. The free parameters a calibration fits are in :mod:`.twin`.
"""

from __future__ import annotations

import functools
import threading
from collections import OrderedDict
from dataclasses import dataclass, field
from hashlib import sha256
from pathlib import Path

import numpy as np

from ..clock import RealClock, SimClock
from ..errors import AerosafeError
from ..protocol.plan import AcState, PurifierState
from ..protocol.testbed import BASE_LAYOUT, Testbed
from .aerosol import BACKGROUND, FOG, N_BINS, Aerosol, load_aerosol
from .flow import SINK_STEP_S, AirConfig, solve_flow
from .room import VoxelRoom
from .sources import (
    Puff,
    PuffTrack,
    ac_vent,
    exhaust_of,
    mouth_position,
    purifier_vent,
    start_puff,
)
from .sps30 import Sps30Bank
from .transport import DEFAULT_DIFFUSIVITY, Transport, build_transport, step_for
from .twin import (
    DEFAULTS,
    NO_SPREAD,
    TwinParameters,
    Variability,
    ac_filter_efficiency,
    load_calibration,
    variability_from,
)

COUGH_FLOW_M3_PER_S = 2.6e-3   # the emulator's compressor valve: 2.6 L/s
FOG_OUTPUT_UG_PER_S = 1000.0   # aerosol the fog machine loads into the tube per second
MOUTH_HEIGHT_M = 1.2
RELAYS = {"cougher.fog": "fog", "cougher.compressor": "compressor"}
"""The cough emulator's relays in the world, by device role."""
SPENT_UG_M3 = 1e-4             # a puff whose densest voxel holds less is dropped
PRUNE_EVERY_S = 30.0           # how often spent puffs are looked for (simulated seconds)
MERGE_AFTER_S = 600.0          # an evaporated release this old joins its aerosol's pool

_BACKGROUND_PER_PARTICLE = BACKGROUND.per_particle(0.0)
_CACHE: OrderedDict[tuple, Transport] = OrderedDict()
_CACHE_SIZE = 24


class SimError(AerosafeError, ValueError):
    """A request the simulated testbed cannot carry out (a cell under furniture...)."""


@dataclass
class Release:
    time_s: float
    count: float  # particles between 0.3 and 10 um when released
    aerosol: Aerosol
    track: PuffTrack | None = None
    """While the puff still travels on its own momentum."""
    deposition_s: float = 0.0
    """Deposition exposure so far: the integral of the deposition factor over its age."""
    sections: np.ndarray | None = None
    """A pool of old, evaporated releases merged into one (see ``World._consolidate``):
    its airborne particles per size section when it was made; ``count`` is then 1."""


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
    params: TwinParameters = DEFAULTS
    """The twin's free parameters (a calibration's; :mod:`.twin`)."""
    variability: Variability = NO_SPREAD
    """Run-to-run spread, drawn at each release (:class:`.twin.Variability`); none by
    default, so a trial is a function of its conditions and seed."""

    @classmethod
    def for_testbed(cls, testbed: Testbed, *, aerosol: str | Aerosol | None = None,
                    calibration: str | Path | TwinParameters | None = None,
                    variability: str | dict | Variability | None = None,
                    **options) -> World:
        """The twin of a testbed with its own aerosol and calibration (its ``aerosol:`` and
        ``calibration:`` keys) unless ``aerosol`` or ``calibration`` says otherwise."""
        aerosol = testbed.aerosol if aerosol is None else aerosol
        if not isinstance(aerosol, Aerosol):
            aerosol = load_aerosol(aerosol)
        calibration = testbed.calibration if calibration is None else calibration
        if calibration is None:
            params = DEFAULTS
        elif isinstance(calibration, TwinParameters):
            params = calibration
        else:
            params = load_calibration(calibration)
        return cls(testbed, aerosol=aerosol, params=params,
                   variability=variability_from(variability), **options)

    def __post_init__(self) -> None:
        self.dt_s = step_for(self.resolution_m)
        changes = {k: v for k, v in (("volatile_fraction", self.params.volatile_fraction),
                                     ("evaporation_s", self.params.evaporation_s))
                   if v is not None}
        if changes:
            self.aerosol = self.aerosol.with_changes(**changes)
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
        self._spread_rng = np.random.default_rng([self.seed, 0x5EED])
        self._spread = {"mixing": 1.0, "removal": 1.0}
        """The factors of the latest draw of :attr:`variability` (1 without spread)."""
        unknown = set(self.params.sensor_gains) - set(self.sensor_ids)
        if unknown:
            raise SimError(f"calibration names sensor {sorted(unknown)[0]!r}, which testbed "
                           f"{self.testbed.name!r} does not have")
        self.sensors.gains = self.sensors.gains * np.array(
            [self.params.sensor_gains.get(s, 1.0) for s in self.sensor_ids])
        self._centres = None
        self._configure()

    # ---- configuration ---------------------------------------------------------------------
    def _configure(self) -> None:
        self._changes += 1
        self.room = VoxelRoom(self.testbed, self.resolution_m, self.layout)
        positions = [self.testbed.sensor_position_m(s) for s in self.testbed.sensors]
        self._positions = np.array(positions, float)
        self._probe = self.room.probe(self._positions)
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
        self._mixing()
        self._local_sinks()

    def _mixing(self) -> None:
        """The room's turbulent velocity and what follows from it: the eddy turnover rate,
        the speed at which a puff stops, the deposition factor."""
        volume = self.room.air_volume_m3
        # kinetic energy the jets bring in per second and per kg of the room's air (W/kg)
        epsilon = sum(0.5 * v.flow_m3_per_s * (v.flow_m3_per_s / v.jet_area_m2) ** 2
                      for v in self.air.vents) / volume
        scale = volume ** (1 / 3)
        jets = (self.params.jet_mixing * epsilon * scale) ** (1 / 3)
        natural = self.params.natural_mixing_m_s * self._spread["mixing"]
        self.turbulence_m_per_s = float(np.hypot(natural, jets))
        self.mixing_per_s = self.turbulence_m_per_s / scale
        self.deposition_factor = self._spread["removal"] * self.params.deposition_scale * (
            1 + self.params.deposition_turbulence * self.turbulence_m_per_s / 0.1)
        fluid = self.room.fluid.ravel()
        self._fluid_share = fluid / fluid.sum()

    @property
    def ac_filter_efficiency(self) -> float:
        """The calibration's, else the testbed AC's, else the prior."""
        return ac_filter_efficiency(self.params, self.testbed)

    def _local_sinks(self) -> None:
        """The AC's own sinks (coil and filter, outdoor air): each step they take the share
        ``removal`` of the air its intake draws (``Q dt`` at the concentration of the voxels
        it draws from), as the transport's mass fixer takes a purifier's (the whole field is
        scaled, so the intake is not emptied by a filter that is really inside the unit).
        ``_ac_take`` is that share per voxel; None when the AC removes nothing. Kept out of
        the transport matrix, so a calibration that tries another efficiency does not
        rebuild it."""
        self._ac_take = None
        fresh = self.params.ac_fresh_air_fraction
        filtered = min(1.0, self.ac_filter_efficiency * self._spread["removal"])
        removal = fresh + (1 - fresh) * filtered
        if not (self.ac.power and removal > 0):
            return
        vent = ac_vent(self.testbed, self.ac.fan, self.ac.location)
        cells = self.room.region(vent.intake, vent.flow_m3_per_s * SINK_STEP_S)
        take = np.zeros(self.room.n)
        take[cells] = removal * vent.flow_m3_per_s * self.dt_s / (len(cells) * self.room.voxel_m3)
        self._ac_take = take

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
        turn_deg, shift_m, spread_mass = self._draw_spread()
        mouth = mouth_position(self.testbed, cell, heading, self.mouth_height_m, turn_deg)
        mouth[:2] += shift_m
        track = start_puff(mouth, heading, puff, self.params.cough_reach_scale, turn_deg)
        column = track.distribution(self.room, self.centres)
        self._changes += 1
        self.tracers = (column[:, None] if self.tracers.size == 0
                        else np.column_stack([self.tracers, column]))
        mass = puff.mass_ug * self.params.source_scale * spread_mass
        self.releases.append(Release(self.clock.now_s, self.aerosol.count_for_mass(mass),
                                     self.aerosol, track))
        self._event("cough", f"{puff.volume_m3 * 1e3:.2f} L, {mass / 1e3:.1f} mg")

    def _draw_spread(self) -> tuple[float, np.ndarray, float]:
        """This release's draw of the run-to-run spread: the heading's turn (deg), the
        mouth's shift on the floor (m) and the shot's mass factor; the room's turbulence and
        removal factors hold from now to the next release."""
        spread = self.variability
        if not spread.any:
            return 0.0, np.zeros(2), 1.0
        rng = self._spread_rng
        mass, mixing, removal = np.exp(rng.normal(0.0, [spread.release_log_sd,
                                                        spread.mixing_log_sd,
                                                        spread.removal_log_sd]))
        turn = float(rng.normal(0.0, spread.heading_sd_deg))
        shift = rng.normal(0.0, spread.position_sd_m, 2)
        self._spread = {"mixing": float(mixing), "removal": float(removal)}
        self._mixing()
        self._local_sinks()
        return turn, shift, float(mass)

    @property
    def centres(self) -> np.ndarray:
        if self._centres is None:
            self._centres = self.room.centres()
        return self._centres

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
                self._step()
                self._drop_spent()
            self._t += self.dt_s

    def _step(self) -> None:
        """One step of every tracer: transport and sinks, the AC's sinks, room-scale
        mixing, and the puffs that still travel laid where they have got to."""
        dt = self.dt_s
        tracers = self.transport.step(self.tracers)
        if self._ac_take is not None:
            taken = np.einsum("i,i...->...", self._ac_take, self.tracers)
            held = tracers.sum(axis=0)
            tracers *= np.divide(held - taken, held, out=np.ones_like(held), where=held > 0)
        travelling = [k for k, r in enumerate(self.releases) if r.track is not None]
        mixed = 1 - np.exp(-self.mixing_per_s * dt)
        if mixed > 0 and len(travelling) < len(self.releases):
            settled = np.ones(len(self.releases), bool)
            settled[travelling] = False
            part = tracers[:, settled] if travelling else tracers
            part = (1 - mixed) * part + mixed * np.outer(self._fluid_share, part.sum(axis=0))
            if travelling:
                tracers[:, settled] = part
            else:
                tracers = part
        for k in travelling:
            release = self.releases[k]
            held = float(tracers[:, k].sum())  # what the sinks it passed left of it
            track = release.track
            moving = track.advance(dt, self._velocity_at(track.centre_m), self.room,
                                   self.turbulence_m_per_s)
            tracers[:, k] = held * track.distribution(self.room, self.centres)
            if not moving:  # from now on the flow carries it
                release.track = None
        for release in self.releases:
            release.deposition_s += dt * self.deposition_factor
        self.tracers = tracers

    def _velocity_at(self, point: np.ndarray) -> np.ndarray:
        velocity = self.transport.velocity
        if velocity is None:
            return np.zeros(3)
        return velocity[self.room.voxel_of(point)]

    def _drop_spent(self) -> None:
        """Forget the puffs whose densest voxel holds less than :data:`SPENT_UG_M3`: a
        thousandth of the SPS30's resolution, so no reading can change, while every tracer
        kept costs a transport product per step (a long sweep leaves dozens behind)."""
        if self._t < self._next_prune_s or not self.tracers.size:
            return
        self._next_prune_s = self._t + PRUNE_EVERY_S
        self._consolidate()
        peak_share = self.tracers.max(axis=0) / self.room.voxel_m3
        mass = np.array([float(self._seen(r)[1].sum()) for r in self.releases])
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

    def _seen(self, release: Release) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Number, mass (ug) and diameter sum per bin of a whole release now, as the SPS30
        responds to its aerosol."""
        response = np.asarray(release.aerosol.sps30_response)
        if release.sections is not None:
            parts = release.aerosol.per_particle(np.inf, numbers=release.sections,
                                                 exposure_s=release.deposition_s)
        else:
            age = max(self._t - release.time_s, 0.0)  # a puff released during this step
            scale = release.deposition_s / age if age > 0 else 1.0
            parts = release.aerosol.per_particle(age, scale)
        return tuple(release.count * response * part for part in parts)

    def _consolidate(self) -> None:
        """Merge the releases that have evaporated and no longer travel into one pool per
        aerosol. Their clouds have long mixed through the room by then, so one column,
        weighted by the mass each carries, stands for them; totals per size section are
        kept exactly. Without this, a residue that stays would keep a tracer per cough of a
        long sweep (each costs a transport product per step)."""
        old = [k for k, r in enumerate(self.releases)
               if r.track is None and (r.sections is not None or self._t - r.time_s
                                       > max(MERGE_AFTER_S, r.aerosol.evaporated_by_s()))]
        for aerosol in {self.releases[k].aerosol for k in old}:
            group = [k for k in old if self.releases[k].aerosol == aerosol]
            if len(group) < 2:
                continue
            totals = np.zeros_like(aerosol.number_fraction)
            weights = []
            for k in group:
                r = self.releases[k]
                share = float(self.tracers[:, k].sum())
                if r.sections is not None:
                    now, _ = aerosol.sections(np.inf, numbers=r.sections,
                                              exposure_s=r.deposition_s)
                else:
                    age = self._t - r.time_s
                    now, _ = aerosol.sections(age, r.deposition_s / age)
                    now = now * r.count
                totals += share * now
                weights.append(share * float(now @ aerosol.particle_mass_ug))
            w = np.array(weights)
            column = self.tracers[:, group] @ (w / w.sum()) if w.sum() > 0 else \
                self.tracers[:, group[0]]
            held = float(column.sum())
            pool = Release(self.releases[group[0]].time_s, 1.0, aerosol,
                           sections=totals / held if held > 0 else totals)
            keep = [k for k in range(len(self.releases)) if k not in group]
            self.tracers = np.ascontiguousarray(
                np.column_stack([self.tracers[:, keep], column]))
            self.releases = [self.releases[k] for k in keep] + [pool]
            self._changes += 1
            return  # one aerosol a call: the indices have changed

    def _bins_now(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        n, m, d = _BACKGROUND_PER_PARTICLE
        per_m3 = self.background_pm2_5 / float(m[:3].sum())  # background particles per m3
        count = len(self.sensor_ids)
        numbers = np.tile(n * per_m3 * 1e-6, (count, 1))
        mass = np.tile(m * per_m3, (count, 1))
        diameters = np.tile(d * per_m3 * 1e-6, (count, 1))
        if self.tracers.size:
            share = self._probe @ self.tracers / self.room.voxel_m3  # (sensors, releases) 1/m3
            for k, release in enumerate(self.releases):
                if release.track is not None:  # a puff smaller than a voxel: its own cloud
                    share[:, k] = float(self.tracers[:, k].sum()) * release.track.density_at(
                        self._positions)
                rn, rm, rd = self._seen(release)
                numbers = numbers + share[:, k, None] * rn[None, :] * 1e-6
                mass = mass + share[:, k, None] * rm[None, :]
                diameters = diameters + share[:, k, None] * rd[None, :] * 1e-6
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
            total += float(self.tracers[:, k].sum()) * self._seen(release)[1]
        return total

    def _event(self, source: str, value: str) -> None:
        self.events.append((self.clock.now_s, source, value))
