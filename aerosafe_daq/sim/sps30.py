"""What an SPS30 reports for the particles at its inlet: noise, calibration, resolution.

Counting noise is Poisson over an effective ``SAMPLE_CM3`` of air per reading (the sensor
averages internally), which gives its scatter of a few tenths of ug/m3 at room background,
plus a ``PRECISION`` share of the reading, which dominates at high concentration. Each unit
also has its own calibration gain (the datasheet's accuracy: +-10 ug/m3 below 100 ug/m3,
+-10 % above, so a unit-to-unit spread of a few per cent). Noise is drawn per size bin,
then the bins are summed, so the ten outputs stay consistent with each other
(PM1.0 <= PM2.5 <= ... and NC0.5 <= ... <= NC10).
Readings are rounded to the float output's reported steps.
"""

from __future__ import annotations

import numpy as np

from .aerosol import sps30_fields

SAMPLE_CM3 = 30.0
GAIN_SPREAD = 0.03
PRECISION = 0.015
MASS_DECIMALS = 1      # ug/m3
NUMBER_DECIMALS = 2    # #/cm3
SIZE_DECIMALS = 3      # um


class Sps30Bank:
    """The simulated sensor units of a testbed, each with its own gain; one noise stream."""

    def __init__(self, serials: list[str], rng: np.random.Generator):
        self.serials = list(serials)
        self.rng = rng
        spread = np.clip(rng.standard_normal(len(self.serials)), -3, 3)
        self.gains = 1 + GAIN_SPREAD * spread

    def measure(self, numbers_per_cm3: np.ndarray, mass_ug_m3: np.ndarray,
                diameter_sum: np.ndarray, units: np.ndarray | None = None) -> list[dict]:
        """One reading of each unit (rows of the ``(units, N_BINS)`` truth arrays)."""
        units = np.arange(len(self.serials)) if units is None else np.asarray(units)
        n = np.maximum(np.asarray(numbers_per_cm3, float), 0.0)
        counted = self.rng.poisson(n * SAMPLE_CM3) / SAMPLE_CM3
        scale = np.divide(counted, n, out=np.zeros_like(n), where=n > 0)
        precision = 1 + PRECISION * np.clip(self.rng.standard_normal(len(units)), -3, 3)
        scale *= (self.gains[units] * precision)[:, None]
        fields = sps30_fields(n * scale, np.asarray(mass_ug_m3) * scale,
                              np.asarray(diameter_sum) * scale)
        rounded = {name: np.round(value, _decimals(name)) for name, value in fields.items()}
        return [{name: float(rounded[name][i]) for name in rounded} for i in range(len(units))]


def _decimals(name: str) -> int:
    if name.startswith("pm"):
        return MASS_DECIMALS
    return NUMBER_DECIMALS if name.startswith("nc") else SIZE_DECIMALS
