"""The things that move air or release aerosol, placed in the room from the testbed file.

- The AC unit: draws air in low at its back, blows a horizontal jet from its outlet.
- The purifier (a Levoit Core-style tower): draws air in all round its base, blows it
  straight up from the top. Its air flow is its CADR over its filter's single-pass
  efficiency (HEPA: ``PURIFIER_EFFICIENCY``), so what it removes is exactly its CADR.
- The cough: the emulator's puff, a turbulent cloud that its momentum carries along the
  cougher's heading, slowing and entraining room air as it goes, until it is no faster than
  the room's own turbulence (:class:`PuffTrack`); from then on the room's air moves it.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import pi

import numpy as np

from ..protocol.testbed import Testbed
from .flow import DIRECTIONS, Exhaust, Vent
from .room import Box, VoxelRoom

PURIFIER_EFFICIENCY = 0.97
PURIFIER_HEIGHT_M = 0.36      # Core 200S: about 0.2 m across, 0.36 m tall
PURIFIER_OUTLET_M2 = 0.03

MOUTH_AREA_M2 = 3.8e-4        # the paper's emulator: 3.8 cm2
MOUTH_AHEAD_M = 0.15          # the mannequin's face, forward of the rover's centre
REFERENCE_COUGH = (0.0021, 2.6e-3 / MOUTH_AREA_M2, 2.5)
"""The paper's mannequin: 1.8-2.4 L at 2.6 L/s through 3.8 cm2 reaches 2.5 m (REFERENCE 7)."""
REFERENCE_AMBIENT_M_PER_S = 0.03
"""Room turbulence of that reach: still indoor air (the twin's default natural mixing)."""
PUFF_GROWTH = 0.25            # puff radius over distance travelled (entrainment)
PUFF_MAX_S = 60.0
PUFF_SAMPLES = 8              # points of a step's way a sensor's reading averages


def _box(centre: np.ndarray, half: np.ndarray, testbed: Testbed) -> Box:
    size = np.asarray(testbed.room.size_m, float)
    lo = np.clip(centre - half, 0, size)
    hi = np.clip(centre + half, 0, size)
    return (tuple(float(v) for v in lo), tuple(float(v) for v in hi))


def ac_vent(testbed: Testbed, fan: str, location: str | None = None) -> Vent:
    unit = testbed.ac
    placement = unit.locations[location or unit.default_location]
    p = np.asarray(placement.position_m, float)
    d = np.asarray(DIRECTIONS[placement.direction])
    across = np.abs(np.cross(d, (0, 0, 1)))
    outlet = _box(p + 0.1 * d, 0.1 * np.abs(d) + 0.15 * across + np.array([0, 0, 0.12]), testbed)
    intake_centre = p - 0.15 * d - np.array([0, 0, min(0.35, p[2] - 0.2)])
    intake = _box(intake_centre, 0.1 * np.abs(d) + 0.2 * across + np.array([0, 0, 0.15]),
                  testbed)
    return Vent(name=f"ac:{fan}", flow_m3_per_s=unit.fans[fan], intake=intake, outlet=outlet,
                jet_origin=tuple(p + 0.15 * d), jet_direction=tuple(d),
                jet_area_m2=unit.outlet_m2, efficiency=0.0)


def purifier_vent(testbed: Testbed, cell: tuple[int, int], cadr_m3_per_s: float) -> Vent:
    x, y = testbed.cell_center_m(cell)
    top = PURIFIER_HEIGHT_M
    # it draws from all round its base: a ring about 0.3 m out, up to 0.3 m high, which
    # holds more than a second of its flow even on a coarse grid
    intake = _box(np.array([x, y, 0.16]), np.array([0.3, 0.3, 0.14]), testbed)
    outlet = _box(np.array([x, y, top + 0.06]), np.array([0.12, 0.12, 0.06]), testbed)
    return Vent(name=f"purifier:{cell[0]},{cell[1]}",
                flow_m3_per_s=cadr_m3_per_s / PURIFIER_EFFICIENCY, intake=intake,
                outlet=outlet, jet_origin=(x, y, top), jet_direction=DIRECTIONS["U"],
                jet_area_m2=PURIFIER_OUTLET_M2, efficiency=PURIFIER_EFFICIENCY)


def exhaust_of(testbed: Testbed) -> tuple[Exhaust, ...]:
    if testbed.exhaust is None or testbed.exhaust.flow <= 0:
        return ()
    p = np.asarray(testbed.exhaust.position_m, float)
    return (Exhaust(testbed.exhaust.flow, _box(p, np.array([0.12, 0.12, 0.12]), testbed)),)


@dataclass(frozen=True)
class Puff:
    """One cough: air volume, how long the valve was open, aerosol mass it carried."""

    volume_m3: float
    duration_s: float
    mass_ug: float

    @property
    def exit_speed_m_per_s(self) -> float:
        return self.volume_m3 / max(self.duration_s, 1e-3) / MOUTH_AREA_M2

    @property
    def impulse_m4_per_s(self) -> float:
        """Kinematic impulse (momentum over air density) the valve gave the puff."""
        return self.volume_m3 * self.exit_speed_m_per_s

    def reach_m(self, ambient_m_per_s: float = REFERENCE_AMBIENT_M_PER_S,
                reach_scale: float = 1.0) -> float:
        """How far the puff travels before it is no faster than the room's turbulence: a
        turbulent puff penetrates as ``s = C (I (t + t0))^(1/4) - C (I t0)^(1/4)`` (Richards
        1965; ``t0`` gives it the exit speed at the mouth), so it slows as ``t^(-3/4)``."""
        return _reach(PUFF_COEFFICIENT * reach_scale, self.impulse_m4_per_s,
                      self.exit_speed_m_per_s, ambient_m_per_s)


def _reach(c: float, impulse: float, exit_speed: float, ambient: float) -> float:
    k = c * impulse**0.25
    t0 = (k / 4 / exit_speed) ** (4 / 3)
    stop = max((k / 4 / ambient) ** (4 / 3), t0)  # t + t0 where the speed is the ambient's
    return k * (stop**0.25 - t0**0.25)


def _puff_coefficient() -> float:
    """``C`` that carries the paper's mannequin cough its 2.5 m in still air."""
    from scipy.optimize import brentq

    volume, speed, reach = REFERENCE_COUGH
    return brentq(lambda c: _reach(c, volume * speed, speed, REFERENCE_AMBIENT_M_PER_S)
                  - reach, 0.5, 20.0, xtol=1e-10)


PUFF_COEFFICIENT = _puff_coefficient()


@dataclass
class PuffTrack:
    """A cough's puff while its own momentum carries it: a Gaussian cloud whose centre
    travels along the heading as ``s = C (I (t + t0))^(1/4) - C (I t0)^(1/4)`` (``t0`` makes
    its first speed the exit speed), drifts with the room's air, and grows by entrainment
    (radius ``r_mouth + PUFF_GROWTH s``). It stops when it is no faster than the room's
    turbulence, or when a wall or furniture is ahead; then the flow carries it."""

    mouth_m: np.ndarray
    direction: np.ndarray
    impulse: float
    coefficient: float
    exit_speed: float
    radius0_m: float = 0.05
    """Radius of the ball of air the cough blew out (``(3 V / 4 pi)^(1/3)``)."""
    centre_m: np.ndarray = None
    age_s: float = 0.0
    travelled_m: float = 0.0

    def __post_init__(self) -> None:
        self.centre_m = np.array(self.mouth_m, float)
        c4 = self.coefficient * self.impulse ** 0.25 / 4
        self.t0 = (c4 / max(self.exit_speed, 1e-3)) ** (4 / 3)

    def _along(self, t: float) -> float:
        c = self.coefficient * self.impulse ** 0.25
        return c * ((t + self.t0) ** 0.25 - self.t0 ** 0.25)

    def speed(self) -> float:
        return self.coefficient * self.impulse ** 0.25 / 4 * (self.age_s + self.t0) ** -0.75

    @property
    def sigma_m(self) -> float:
        """Half the puff's radius: the ball of the air the cough blew, grown by entrainment."""
        return 0.5 * (self.radius0_m + PUFF_GROWTH * self.travelled_m)

    def advance(self, dt: float, drift_m_per_s: np.ndarray, room: VoxelRoom,
                stop_m_per_s: float) -> bool:
        """Move ``dt`` on; False once the puff has stopped travelling (it stays put)."""
        step = self._along(self.age_s + dt) - self._along(self.age_s)
        moved = self.centre_m + step * self.direction + dt * np.asarray(drift_m_per_s)
        ahead = moved + self.sigma_m * self.direction
        size = np.asarray(room.testbed.room.size_m, float)
        blocked = (np.any(ahead < 0) or np.any(ahead > size)
                   or room.solid[room.voxel_of(ahead)])
        self.age_s += dt
        self._last = (self.centre_m.copy(), self.sigma_m)
        if not blocked:
            self.centre_m = np.clip(moved, 0, size)
            self.travelled_m += step
        return (not blocked) and self.speed() > stop_m_per_s and self.age_s < PUFF_MAX_S

    def density_at(self, points: np.ndarray) -> np.ndarray:
        """The cloud's share per m3 at ``points`` (n, 3), averaged over the last step as an
        SPS30 averages over its one-second reading (the cloud sampled at ``PUFF_SAMPLES``
        points of its way): the Gaussian itself, so a sensor the puff passes sees it whatever
        the voxel size (walls are left out: while a puff travels it is clear of them by its
        width)."""
        points = np.asarray(points, float)
        start, sigma0 = getattr(self, "_last", (self.centre_m, self.sigma_m))
        total = np.zeros(len(points))
        for f in (np.arange(PUFF_SAMPLES) + 0.5) / PUFF_SAMPLES:
            centre = start + f * (self.centre_m - start)
            sigma = max(sigma0 + f * (self.sigma_m - sigma0), 1e-3)
            r2 = ((points - centre) ** 2).sum(axis=1)
            total += np.exp(-0.5 * r2 / sigma**2) / ((2 * pi) ** 1.5 * sigma**3)
        return total / PUFF_SAMPLES

    def distribution(self, room: VoxelRoom, centres: np.ndarray) -> np.ndarray:
        """The cloud over the air voxels, summing to one."""
        sigma = max(self.sigma_m, 0.5 * float(room.h.min()))
        r2 = ((centres - self.centre_m) ** 2).sum(axis=1)
        weight = np.exp(-0.5 * r2 / sigma**2)
        weight[~room.fluid.ravel()] = 0.0
        if weight.sum() <= 0:
            weight[room.nearest_air(self.centre_m)] = 1.0
        return weight / weight.sum()


def facing(heading: str, turn_deg: float = 0.0) -> np.ndarray:
    """The unit vector of a heading (``N``, ``E``, ...), turned by ``turn_deg`` about the
    vertical (counter-clockwise seen from above)."""
    d = np.asarray(DIRECTIONS[heading], float)
    if not turn_deg:
        return d
    c, s = np.cos(np.radians(turn_deg)), np.sin(np.radians(turn_deg))
    return np.array([c * d[0] - s * d[1], s * d[0] + c * d[1], d[2]])


def start_puff(mouth_m: np.ndarray, heading: str, puff: Puff,
               reach_scale: float = 1.0, turn_deg: float = 0.0) -> PuffTrack:
    return PuffTrack(np.asarray(mouth_m, float), facing(heading, turn_deg),
                     puff.impulse_m4_per_s, PUFF_COEFFICIENT * reach_scale,
                     puff.exit_speed_m_per_s, (3 * puff.volume_m3 / (4 * pi)) ** (1 / 3))


def mouth_position(testbed: Testbed, cell: tuple[int, int], heading: str,
                   height_m: float, turn_deg: float = 0.0) -> np.ndarray:
    """The cougher's mouth: above its cell, ``MOUTH_AHEAD_M`` forward of the centre."""
    x, y = testbed.cell_center_m(cell)
    return np.array([x, y, height_m]) + MOUTH_AHEAD_M * facing(heading, turn_deg)
