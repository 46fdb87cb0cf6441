"""Clean air delivery rate from two decays, AHAM AC-1 style: ``CADR = V (k_with - k_natural)``.

Each ``k`` is the slope of a log-linear fit (:func:`~aerosafe_daq.residence.decay.fit_decay`)
after the log's highest reading, over the SPS30's multiplicative-error range (1000 to
100 ug/m3 by default), once for a run without the cleaner (deposition and leakage alone) and
once with it, in the same room of volume ``V``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from ..errors import AerosafeError
from .decay import DecayFit, FitError, fit_decay
from .importers import ImportedLog

M3_PER_H_PER_CFM = 1.699


class CadrError(AerosafeError, ValueError):
    """The inputs of a CADR cannot be used (no such size column, a bad volume)."""


@dataclass(frozen=True)
class CadrResult:
    """A CADR and the two fits it comes from; rates per hour, volume m3, range ug/m3."""

    cadr_m3_per_h: float
    uncertainty_m3_per_h: float
    volume_m3: float
    size: str
    natural: DecayFit
    with_: DecayFit
    k_natural_se_per_h: float
    k_with_se_per_h: float
    fit_range_ug_m3: tuple[float, float]

    @property
    def cadr_cfm(self) -> float:
        return self.cadr_m3_per_h / M3_PER_H_PER_CFM

    @property
    def k_natural_per_h(self) -> float:
        return self.natural.rate_per_h

    @property
    def k_with_per_h(self) -> float:
        return self.with_.rate_per_h

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready numbers (``aerosafe cadr --json``)."""
        return {"cadr_m3_per_h": self.cadr_m3_per_h, "cadr_cfm": self.cadr_cfm,
                "cadr_uncertainty_m3_per_h": self.uncertainty_m3_per_h,
                "k_natural_per_h": self.k_natural_per_h, "k_with_per_h": self.k_with_per_h,
                "fit_points": {"natural": self.natural.points, "with": self.with_.points},
                "fit_range_ug_m3": list(self.fit_range_ug_m3), "volume_m3": self.volume_m3,
                "size": self.size,
                "k_se_per_h": {"natural": self.k_natural_se_per_h,
                               "with": self.k_with_se_per_h},
                "r2": {"natural": self.natural.r2, "with": self.with_.r2}}


def cadr(natural: ImportedLog | pd.DataFrame, with_: ImportedLog | pd.DataFrame,
         volume_m3: float, *, size: str = "pm2_5", upper: float = 1000.0,
         lower: float = 100.0) -> CadrResult:
    """``CADR = V (k_with - k_natural)`` in m3/h from a natural-decay log and a log with the
    cleaner running (each an :class:`ImportedLog` or a pm-table frame).

    Each log becomes one curve of ``size`` against seconds from its first sample (the mean
    over sensors per whole second when it has several) and :func:`fit_decay` fits it after
    its highest reading, from ``upper`` down to where it first falls below ``lower``. For a
    log whose cleaner was switched on late, that stretch must begin after the switch, or
    the slow part before it lowers ``k_with`` (the robwiss 0804h run is such a case).

    Uncertainty: each slope's ordinary least-squares standard error,
    ``se = k sqrt((1 - r2) / (r2 (n - 2)))``, combined in quadrature and times ``V``:
    ``u = V sqrt(se_with^2 + se_natural^2)``. That counts the scatter about each fit only;
    1 Hz samples are correlated, so it is a lower bound, and it leaves out the error of
    ``V`` and whether the room was well mixed. A cleaner slower than the natural loss gives
    a negative CADR, reported as is.
    """
    if not math.isfinite(volume_m3) or volume_m3 <= 0:
        raise CadrError(f"volume must be a positive number of m3, not {volume_m3}")
    fits = {}
    for name, data in (("natural", natural), ("with", with_)):
        t_s, c = _curve(data, size, name)
        try:
            fits[name] = fit_decay(t_s, c, upper=upper, lower=lower)
        except FitError as exc:
            raise FitError(f"{name} decay ({_where(data)}): {exc}") from exc
    nat, wit = fits["natural"], fits["with"]
    se_nat, se_with = _slope_se_per_h(nat), _slope_se_per_h(wit)
    return CadrResult(volume_m3 * (wit.rate_per_h - nat.rate_per_h),
                      volume_m3 * math.hypot(se_nat, se_with), float(volume_m3), size,
                      nat, wit, se_nat, se_with, (float(upper), float(lower)))


def _slope_se_per_h(fit: DecayFit) -> float:
    """OLS standard error of the slope from r2 and n (what :class:`DecayFit` keeps):
    ``t = r sqrt(n - 2) / sqrt(1 - r2)`` is the slope over its standard error."""
    if fit.points <= 2 or fit.r2 <= 0:
        return math.inf
    return abs(fit.rate_per_h) * math.sqrt(max(1.0 - fit.r2, 0.0) / (fit.r2 * (fit.points - 2)))


def _where(data: ImportedLog | pd.DataFrame) -> str:
    return str(data.source) if isinstance(data, ImportedLog) else "frame"


def _curve(data: ImportedLog | pd.DataFrame, size: str, name: str
           ) -> tuple[np.ndarray, np.ndarray]:
    pm = data.pm if isinstance(data, ImportedLog) else data
    if size not in pm.columns:
        raise CadrError(f"{name} decay ({_where(data)}): no {size} column")
    if "time" in pm.columns:
        seconds = (pm["time"] - pm["time"].min()).dt.total_seconds()
    elif "t" in pm.columns:
        seconds = pm["t"] - pm["t"].min()
    else:
        raise CadrError(f"{name} decay ({_where(data)}): no time or t column")
    curve = pd.DataFrame({"t": seconds.to_numpy(dtype=float),
                          "c": pm[size].to_numpy(dtype=float)}).dropna()
    if "sensor" in pm.columns and pm["sensor"].nunique() > 1:
        curve = curve.groupby(np.floor(curve["t"]))["c"].mean().reset_index()
    curve = curve.sort_values("t", kind="stable")
    return curve["t"].to_numpy(), curve["c"].to_numpy()
