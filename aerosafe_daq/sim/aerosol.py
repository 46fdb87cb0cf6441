"""Aerosols as data: size distribution, volatility, losses and what an SPS30 reports of them.

The shipped aerosols live in ``aerosols.yaml`` beside this module (``fog``, ``salt``,
``respiratory``); :func:`load_aerosol` takes one of those names or the path of a YAML file
of the same shape, so a lab can describe its own.

Each aerosol is lognormal in size (count median diameter ``cmd_um``, geometric standard
deviation ``gsd``) and is followed as ``SECTIONS`` size sections between 0.3 and 10 um (what
the SPS30 counts). A particle is a volatile share ``volatile_fraction`` of its mass and a
residue that stays. The volatile share evaporates with a time constant that grows as the
square of the particle's diameter (the d-squared law of droplet evaporation):
``tau(d) = evaporation_s * (d / 1 um)^2``, so a 0.5 um droplet loses it four times faster than
a 1 um one. As a particle shrinks it moves to a smaller SPS30 bin, and below 0.3 um the sensor
no longer sees it. Deposition is a first-order rate that depends on the particle's current
diameter (indoor values of REFERENCE section 7, interpolated between the SPS30's bins).

Sinks that depend on place (a purifier's filter, exhaust, leakage) are in the transport; the
SPS30's response (``sps30_response``: reported over true, per bin) is applied where the
sensors read the air.

Bins (um): 0.3-0.5, 0.5-1.0, 1.0-2.5, 2.5-4.0, 4.0-10; the sensor's outputs are cumulative
sums of these (REFERENCE section 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cache
from math import erf, log, pi, sqrt
from pathlib import Path

import numpy as np

from ..errors import AerosafeError

EDGES_UM = (0.3, 0.5, 1.0, 2.5, 4.0, 10.0)
N_BINS = len(EDGES_UM) - 1
PER_HOUR = 1 / 3600.0
SECTIONS = 60
"""Size sections between 0.3 and 10 um a release is followed in (12 per SPS30 bin)."""
_SECTION_EDGES = np.geomspace(EDGES_UM[0], EDGES_UM[-1], SECTIONS + 1)
_SECTION_D = np.sqrt(_SECTION_EDGES[:-1] * _SECTION_EDGES[1:])
_BIN_MID_UM = np.sqrt(np.array(EDGES_UM[:-1]) * np.array(EDGES_UM[1:]))
SHIPPED = Path(__file__).with_name("aerosols.yaml")


class AerosolError(AerosafeError, ValueError):
    """An aerosol name or file that cannot be used."""


def _cdf(d_um: float, cmd_um: float, gsd: float) -> float:
    return 0.5 * (1 + erf(log(d_um / cmd_um) / (sqrt(2) * log(gsd))))


_EDGES = np.array(EDGES_UM)
_LOG_BIN_MID = np.log(_BIN_MID_UM)


def _bin_of(d_um: np.ndarray) -> np.ndarray:
    """SPS30 bin index of each diameter; -1 below 0.3 um (unseen), N_BINS - 1 at the top."""
    index = np.searchsorted(_EDGES, d_um, side="right") - 1
    return np.where(d_um < _EDGES[0], -1, np.minimum(index, N_BINS - 1))


@dataclass(frozen=True)
class Aerosol:
    """A particle population: lognormal size, density, volatility, losses, SPS30 response."""

    name: str
    cmd_um: float
    """Count median diameter at release."""
    gsd: float
    density_g_cm3: float
    deposition_per_s: tuple[float, ...]
    """First-order deposition in still air for particles of each SPS30 bin's size."""
    volatile_fraction: float = 0.0
    """Share of a fresh particle's mass that evaporates."""
    evaporation_s: float = 60.0
    """Time constant of that evaporation for a 1 um particle (grows as d squared)."""
    sps30_response: tuple[float, ...] = (1.0,) * N_BINS
    """What an SPS30 reports of each bin's true number and mass (optical response)."""
    description: str = ""
    number_fraction: np.ndarray = field(init=False, repr=False, compare=False)
    """Share of the particles between 0.3 and 10 um that falls in each size section."""
    particle_mass_ug: np.ndarray = field(init=False, repr=False, compare=False)
    """Mass of one fresh particle of each section."""

    def __post_init__(self) -> None:
        if not (0.01 < self.cmd_um < 20 and 1.0 < self.gsd < 4 and self.density_g_cm3 > 0):
            raise AerosolError(f"aerosol {self.name!r}: cmd_um, gsd or density out of range")
        if not 0 <= self.volatile_fraction < 1:
            raise AerosolError(f"aerosol {self.name!r}: volatile_fraction must be in [0, 1)")
        for key in ("deposition_per_s", "sps30_response"):
            if len(getattr(self, key)) != N_BINS:
                raise AerosolError(f"aerosol {self.name!r}: {key} needs {N_BINS} values")
        weight = np.diff([_cdf(x, self.cmd_um, self.gsd) for x in _SECTION_EDGES])
        if weight.sum() <= 0:
            raise AerosolError(f"aerosol {self.name!r}: no particles between 0.3 and 10 um")
        object.__setattr__(self, "number_fraction", weight / weight.sum())
        volume_cm3 = pi / 6 * (_SECTION_D * 1e-4) ** 3
        object.__setattr__(self, "particle_mass_ug", volume_cm3 * self.density_g_cm3 * 1e6)
        # what every call needs: the evaporation time per section, and for the residue
        # (or a non-volatile aerosol) its diameters, deposition rates and bins
        object.__setattr__(self, "_tau", self.evaporation_s * _SECTION_D**2)
        object.__setattr__(self, "_deposition", np.asarray(self.deposition_per_s, float))
        d_end = _SECTION_D * np.cbrt(1.0 - self.volatile_fraction)
        object.__setattr__(self, "_end", (d_end, self._rate(d_end), _bin_of(d_end)))

    @property
    def mean_particle_mass_ug(self) -> float:
        return float(self.number_fraction @ self.particle_mass_ug)

    def count_for_mass(self, mass_ug: float) -> float:
        """Particles (0.3-10 um at release) that make up ``mass_ug`` of fresh aerosol."""
        return mass_ug / self.mean_particle_mass_ug

    def with_changes(self, **changes) -> Aerosol:
        values = {k: getattr(self, k) for k in ("name", "cmd_um", "gsd", "density_g_cm3",
                                                 "deposition_per_s", "volatile_fraction",
                                                 "evaporation_s", "sps30_response",
                                                 "description")}
        values.update(changes)
        return Aerosol(**values)

    def evaporated_by_s(self) -> float:
        """Age by which the volatile share of every particle up to 2.5 um has gone (to a
        thousandth): from then on only deposition and the sinks change a release."""
        if self.volatile_fraction == 0:
            return 0.0
        return float(self.evaporation_s * 2.5**2 * np.log(1000.0))

    def sections(self, age_s: float, deposition_scale: float = 1.0,
                 numbers: np.ndarray | None = None, exposure_s: float | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Per size section: the airborne particles of one release (``numbers`` at release,
        default one particle spread as :attr:`number_fraction`) and their diameters, after
        ``age_s`` (``inf``: evaporated) with a deposition exposure of ``exposure_s``
        (seconds at the still-air rate; default ``deposition_scale * age_s``)."""
        airborne, d, _ = self._airborne(age_s, deposition_scale, numbers, exposure_s)
        return airborne, d

    def _airborne(self, age_s, deposition_scale, numbers, exposure_s):
        """Airborne particles per section, their diameters and SPS30 bins."""
        d, rate, which = self._sizes(age_s)
        exposure = deposition_scale * age_s if exposure_s is None else exposure_s
        start = self.number_fraction if numbers is None else numbers
        return start * np.exp(-rate * exposure), d, which

    def _rate(self, d: np.ndarray) -> np.ndarray:
        return np.interp(np.log(d), _LOG_BIN_MID, self._deposition)

    def _sizes(self, age_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Diameter, deposition rate and SPS30 bin of each section's particles at an age."""
        if self.volatile_fraction == 0 or not np.isfinite(age_s):
            return self._end
        left = (1.0 - self.volatile_fraction) + self.volatile_fraction * np.exp(
            -age_s / self._tau)
        if left[-1] - (1.0 - self.volatile_fraction) < 1e-9:  # all evaporated
            return self._end
        d = _SECTION_D * np.cbrt(left)
        return d, self._rate(d), _bin_of(d)

    def per_particle(self, age_s: float, deposition_scale: float = 1.0,
                     numbers: np.ndarray | None = None, exposure_s: float | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What one released particle has become after ``age_s``, in the SPS30's bins.

        Returns the expected number, mass (ug) and diameter sum (um) per bin, each of shape
        ``(N_BINS,)``, with evaporation (particles shrink, change bin, drop below 0.3 um)
        and deposition (at the current size, ``deposition_scale`` times the still-air rate).
        True values: the SPS30's response is applied by the sensor. ``numbers``,
        ``exposure_s`` and an infinite age: see :meth:`sections`.
        """
        airborne, d, which = self._airborne(age_s, deposition_scale, numbers, exposure_s)
        mass_share = (d / _SECTION_D) ** 3
        seen = which >= 0
        bins = which[seen]
        n = airborne[seen]
        return (np.bincount(bins, n, N_BINS),
                np.bincount(bins, n * (self.particle_mass_ug * mass_share)[seen], N_BINS),
                np.bincount(bins, n * d[seen], N_BINS))



def _rates(*per_hour: float) -> tuple[float, ...]:
    return tuple(r * PER_HOUR for r in per_hour)


def _from_mapping(name: str, data: dict, where: str) -> Aerosol:
    known = {"cmd_um", "gsd", "density_g_cm3", "deposition_per_h", "volatile_fraction",
             "evaporation_s", "sps30_response", "description"}
    unknown = set(data) - known
    if unknown:
        raise AerosolError(f"{where}: aerosol {name!r}: unknown key "
                           f"{sorted(unknown)[0]!r} (known: {', '.join(sorted(known))})")
    try:
        return Aerosol(
            name=name, cmd_um=float(data["cmd_um"]), gsd=float(data["gsd"]),
            density_g_cm3=float(data["density_g_cm3"]),
            deposition_per_s=_rates(*map(float, data["deposition_per_h"])),
            volatile_fraction=float(data.get("volatile_fraction", 0.0)),
            evaporation_s=float(data.get("evaporation_s", 60.0)),
            sps30_response=tuple(map(float, data.get("sps30_response", (1.0,) * N_BINS))),
            description=str(data.get("description", "")))
    except KeyError as missing:
        raise AerosolError(f"{where}: aerosol {name!r}: missing key {missing}") from None
    except (TypeError, ValueError) as exc:
        if isinstance(exc, AerosolError):
            raise
        raise AerosolError(f"{where}: aerosol {name!r}: {exc}") from None


@cache
def _read(path: Path) -> dict[str, Aerosol]:
    from ruamel.yaml import YAML, YAMLError

    from ..files import read_bounded
    from ..protocol.source import MAX_BYTES

    try:
        data = YAML(typ="safe").load(read_bounded(path, MAX_BYTES).decode("utf-8"))
    except OSError as exc:  # FileProblem among them: not a regular file, too large
        raise AerosolError(f"{path}: cannot read ({exc.strerror or exc})") from None
    except UnicodeDecodeError as exc:
        raise AerosolError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    except YAMLError as exc:
        raise AerosolError(f"{path}: not YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict) or not data:
        raise AerosolError(f"{path}: expected a mapping of aerosol names to their properties")
    return {str(name): _from_mapping(str(name), spec or {}, str(path))
            for name, spec in data.items()}


def shipped_aerosols() -> dict[str, Aerosol]:
    return _read(SHIPPED)


def load_aerosol(name_or_path: str | Path) -> Aerosol:
    """A shipped aerosol by name (``fog``, ``salt``, ``respiratory``) or the only (or first)
    aerosol of a YAML file."""
    shipped = shipped_aerosols()
    if isinstance(name_or_path, str) and name_or_path in shipped:
        return shipped[name_or_path]
    path = Path(name_or_path)
    if path.suffix in (".yaml", ".yml"):
        if not path.exists():
            raise AerosolError(f"aerosol file {path}: no such file")
        return next(iter(_read(path.resolve()).values()))
    raise AerosolError(f"unknown aerosol {str(name_or_path)!r}: one of "
                       f"{', '.join(shipped)}, or a .yaml file describing one")


FOG = shipped_aerosols()["fog"]
"""Fog-machine aerosol, the cough emulator's."""
SALT = shipped_aerosols()["salt"]
"""A dry, non-volatile test aerosol (nebulised salt), the CADR test's."""
RESPIRATORY = shipped_aerosols()["respiratory"]
"""Dried respiratory droplet nuclei: what carries an infection."""

BACKGROUND = Aerosol("background", cmd_um=0.45, gsd=1.9, density_g_cm3=1.6,
                     deposition_per_s=_rates(0, 0, 0, 0, 0))
"""Ambient particles, held constant by exchange with the rest of the building."""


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
