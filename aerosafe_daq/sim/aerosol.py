"""Aerosol in the SPS30's five size bins, and how each bin is lost over time.

Bins (um): 0.3-0.5, 0.5-1.0, 1.0-2.5, 2.5-4.0, 4.0-10; the sensor's outputs are cumulative
sums of these (REFERENCE section 1). Particles are lognormal in size; each bin carries the
mean mass of its particles, so number and mass outputs stay consistent.

Losses that are the same everywhere in the room are applied per bin in closed form:
deposition (a first-order rate per bin, indoor values of REFERENCE section 7) and, for fog,
evaporation. Fog from a fog machine evaporates in two stages: most of the fresh mass in the
first tens of seconds, the rest slowly (about 75 /h apparent, fitted from 60 s after the peak
in a real office). The two-stage model is fitted to those measurements: a volatile fraction
``volatile_fraction`` with time constant ``evaporation_s`` and a residue lost at
``residue_loss_per_s``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from math import erf, log, pi, sqrt

import numpy as np

EDGES_UM = (0.3, 0.5, 1.0, 2.5, 4.0, 10.0)
N_BINS = len(EDGES_UM) - 1
PER_HOUR = 1 / 3600.0


def _cdf(d_um: float, cmd_um: float, gsd: float) -> float:
    return 0.5 * (1 + erf(log(d_um / cmd_um) / (sqrt(2) * log(gsd))))


@dataclass(frozen=True)
class Aerosol:
    """A particle population: lognormal size, density, and uniform losses per bin."""

    name: str
    cmd_um: float
    """Count median diameter."""
    gsd: float
    density_g_cm3: float
    deposition_per_s: tuple[float, ...]
    volatile_fraction: float = 0.0
    evaporation_s: float = 1.0
    residue_loss_per_s: float = 0.0
    number_fraction: np.ndarray = field(init=False, repr=False, compare=False)
    """Share of the particles between 0.3 and 10 um that falls in each bin."""
    particle_mass_ug: np.ndarray = field(init=False, repr=False, compare=False)
    """Mean mass of one particle of each bin."""
    particle_diameter_um: np.ndarray = field(init=False, repr=False, compare=False)
    """Mean diameter of the particles of each bin."""

    def __post_init__(self) -> None:
        fractions, masses, diameters = [], [], []
        for lo, hi in zip(EDGES_UM[:-1], EDGES_UM[1:], strict=True):
            d = np.geomspace(lo, hi, 201)
            mid = np.sqrt(d[:-1] * d[1:])
            weight = np.diff([_cdf(x, self.cmd_um, self.gsd) for x in d])
            share = weight.sum()
            fractions.append(share)
            w = weight / share if share > 0 else np.full_like(mid, 1 / len(mid))
            volume_cm3 = pi / 6 * (mid * 1e-4) ** 3
            masses.append(float((w * volume_cm3).sum() * self.density_g_cm3 * 1e6))
            diameters.append(float((w * mid).sum()))
        total = sum(fractions)
        object.__setattr__(self, "number_fraction", np.array(fractions) / total)
        object.__setattr__(self, "particle_mass_ug", np.array(masses))
        object.__setattr__(self, "particle_diameter_um", np.array(diameters))

    @property
    def mean_particle_mass_ug(self) -> float:
        return float(self.number_fraction @ self.particle_mass_ug)

    def numbers_for_mass(self, mass_ug: float) -> np.ndarray:
        """Particles in each bin that make up ``mass_ug`` of this aerosol (0.3-10 um)."""
        return self.number_fraction * (mass_ug / self.mean_particle_mass_ug)

    def survival(self, age_s: float | np.ndarray) -> np.ndarray:
        """Fraction of each bin still airborne after ``age_s`` from uniform losses alone.

        Shape ``(..., N_BINS)``; sinks that depend on place (purifier, exhaust, leakage)
        are in the transport, not here.
        """
        age = np.asarray(age_s, dtype=float)[..., None]
        evaporating = (self.volatile_fraction * np.exp(-age / self.evaporation_s)
                       + (1 - self.volatile_fraction) * np.exp(-age * self.residue_loss_per_s))
        return evaporating * np.exp(-age * np.asarray(self.deposition_per_s))


def _rates(*per_hour: float) -> tuple[float, ...]:
    return tuple(r * PER_HOUR for r in per_hour)


FOG = Aerosol(
    "fog", cmd_um=0.9, gsd=1.7, density_g_cm3=1.05,
    deposition_per_s=_rates(0.3, 0.4, 1.0, 1.5, 4.0),
    volatile_fraction=0.8, evaporation_s=15.0, residue_loss_per_s=72 * PER_HOUR)
"""Fog-machine aerosol, the cough emulator's."""

SALT = Aerosol("salt", cmd_um=0.7, gsd=1.8, density_g_cm3=2.16,
               deposition_per_s=_rates(0.2, 0.4, 0.9, 1.5, 4.0))
"""A dry, non-volatile test aerosol (nebulised salt)."""

BACKGROUND = Aerosol("background", cmd_um=0.45, gsd=1.9, density_g_cm3=1.6,
                     deposition_per_s=_rates(0, 0, 0, 0, 0))
"""Ambient particles, held constant by exchange with the rest of the building."""

AEROSOLS = {a.name: a for a in (FOG, SALT)}


FIELDS = ("pm1_0", "pm2_5", "pm4_0", "pm10", "nc0_5", "nc1_0", "nc2_5", "nc4_0", "nc10",
          "typical_size")
"""The SPS30's ten outputs, in its own order: mass (ug/m3), number (#/cm3), size (um)."""


def sps30_fields(numbers_per_cm3: np.ndarray, mass_ug_m3: np.ndarray,
                 diameter_sum: np.ndarray) -> dict[str, np.ndarray]:
    """The ten SPS30 outputs from per-bin quantities, cumulative as the sensor reports them.

    All three arrays have shape ``(..., N_BINS)``: the number concentration of each bin, its
    mass concentration, and the sum of particle diameters per cm3 (for the typical size,
    the number-weighted mean diameter).
    """
    n = np.asarray(numbers_per_cm3, dtype=float)
    nc = np.cumsum(n, axis=-1)
    pm = np.cumsum(np.asarray(mass_ug_m3, dtype=float), axis=-1)
    total = nc[..., -1]
    typical = np.divide(np.asarray(diameter_sum).sum(axis=-1), total,
                        out=np.zeros_like(total), where=total > 0)
    return {
        "pm1_0": pm[..., 1], "pm2_5": pm[..., 2], "pm4_0": pm[..., 3], "pm10": pm[..., 4],
        "nc0_5": nc[..., 0], "nc1_0": nc[..., 1], "nc2_5": nc[..., 2], "nc4_0": nc[..., 3],
        "nc10": nc[..., 4], "typical_size": typical,
    }
