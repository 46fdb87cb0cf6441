"""The things that move air or release aerosol, placed in the room from the testbed file.

- The AC unit: draws air in low at its back, blows a horizontal jet from its outlet.
- The purifier (a Levoit Core-style tower): draws air in all round its base, blows it
  straight up from the top. Its air flow is its CADR over its filter's single-pass
  efficiency (HEPA: ``PURIFIER_EFFICIENCY``), so what it removes is exactly its CADR.
- The cough: the emulator's puff, a cone of aerosol along the cougher's heading from its
  mouth out to the distance the puff's momentum carries it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..protocol.testbed import Testbed
from .flow import DIRECTIONS, Exhaust, Vent
from .room import Box, VoxelRoom

PURIFIER_EFFICIENCY = 0.97
PURIFIER_HEIGHT_M = 0.36      # Core 200S: about 0.2 m across, 0.36 m tall
PURIFIER_OUTLET_M2 = 0.03

MOUTH_AREA_M2 = 3.8e-4        # the paper's emulator: 3.8 cm2
MOUTH_AHEAD_M = 0.15          # the mannequin's face, forward of the rover's centre
COUGH_SPREAD_DEG = 12.0       # half of the ~24 degree jet spread
REFERENCE_COUGH = (0.002, 7.0, 2.0)  # 2 L at 7 m/s reaches about 2 m (REFERENCE section 7)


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
    def reach_m(self) -> float:
        """How far the puff's momentum carries it: a puff's penetration grows as the fourth
        root of its momentum, scaled to about 2 m for the reference cough."""
        v0, u0, reach0 = REFERENCE_COUGH
        momentum = self.volume_m3 * self.exit_speed_m_per_s
        return reach0 * (momentum / (v0 * u0)) ** 0.25


def mouth_position(testbed: Testbed, cell: tuple[int, int], heading: str,
                   height_m: float) -> np.ndarray:
    """The cougher's mouth: above its cell, ``MOUTH_AHEAD_M`` forward of the centre."""
    x, y = testbed.cell_center_m(cell)
    return np.array([x, y, height_m]) + MOUTH_AHEAD_M * np.asarray(DIRECTIONS[heading])


def puff_distribution(room: VoxelRoom, mouth_m: np.ndarray, heading: str,
                      puff: Puff) -> np.ndarray:
    """Where the puff's aerosol is when its momentum is spent: a cone along ``heading``
    from the mouth to ``reach_m``, Gaussian across (about 12 degrees), summing to one over
    the air voxels."""
    centres = room.centres()
    d = np.asarray(DIRECTIONS[heading], float)
    rel = centres - mouth_m
    along = rel @ d
    radial = np.linalg.norm(rel - along[:, None] * d, axis=1)
    reach = puff.reach_m
    width = 0.05 + np.tan(np.radians(COUGH_SPREAD_DEG)) * np.clip(along, 0, None)
    inside = (along >= -0.3 * room.h.min()) & (along <= reach)
    weight = np.where(inside, np.exp(-0.5 * (radial / width) ** 2) / width**2, 0.0)
    weight[~room.fluid.ravel()] = 0.0
    if weight.sum() <= 0:  # mouth against a wall or furniture: it all stays at the mouth
        weight[room.nearest_air(mouth_m)] = 1.0
    return weight / weight.sum()
