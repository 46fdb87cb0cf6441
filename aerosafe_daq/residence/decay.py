"""Decay rate of a concentration after a release (tracer decay, ASTM E741 style).

``ln C`` is regressed on time over the stretch after the peak where ``C`` falls from
``upper`` to ``lower``: for an SPS30 that is 1000 to 100 ug/m3 by default, the range where
its error is a share of the reading (about 10 %), so a log-linear fit weighs every point
alike. For a well-mixed room the slope is ``k = ACH + k_deposition + CADR / V``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import AerosafeError


class FitError(AerosafeError, ValueError):
    """Too few usable points for a fit; the message says what was found."""


@dataclass(frozen=True)
class DecayFit:
    rate_per_s: float
    intercept: float
    points: int
    r2: float
    t_start_s: float
    t_end_s: float

    @property
    def rate_per_h(self) -> float:
        return self.rate_per_s * 3600


def fit_decay(t_s: np.ndarray, c: np.ndarray, upper: float = 1000.0, lower: float = 100.0,
              background: float = 0.0, min_points: int = 5) -> DecayFit:
    """Fit ``ln(C - background) = a - k t`` on the falling stretch from ``upper`` to ``lower``."""
    t = np.asarray(t_s, dtype=float)
    excess = np.asarray(c, dtype=float) - background
    if t.shape != excess.shape or t.ndim != 1:
        raise FitError("time and concentration must be 1-D arrays of the same length")
    peak = int(np.nanargmax(excess))
    after = slice(peak, None)
    tt, cc = t[after], excess[after]
    below = np.flatnonzero(cc < lower)
    end = below[0] if below.size else len(cc)
    tt, cc = tt[:end], cc[:end]
    use = (cc <= upper) & (cc >= lower)
    if use.sum() < min_points:
        raise FitError(f"only {int(use.sum())} points between {lower:g} and {upper:g} after the "
                       f"peak of {float(excess[peak]):.0f}; need {min_points}")
    slope, intercept = np.polyfit(tt[use], np.log(cc[use]), 1)
    fitted = intercept + slope * tt[use]
    residual = np.log(cc[use]) - fitted
    spread = np.log(cc[use]) - np.log(cc[use]).mean()
    r2 = 1 - float((residual**2).sum() / max((spread**2).sum(), 1e-300))
    return DecayFit(-float(slope), float(intercept), int(use.sum()), r2,
                    float(tt[use][0]), float(tt[use][-1]))
