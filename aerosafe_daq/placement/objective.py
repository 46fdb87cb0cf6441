"""What Algorithm 1 minimizes, and what the closed loop scores: residence time or exposure.

- ``mrt`` (the default everywhere, the paper's): the time to baseline of the room mean, s
  (:mod:`.algorithm` says how it is computed from a prediction).
- ``exposure``: the excess concentration (PM2.5 over the pre-cough baseline, ug/m3) averaged
  over the room's cells, or over the testbed's ``occupied`` cells when it lists some, and
  integrated over time from the first cough to the end of the record, in ug s/m3. Up to a
  breathing rate, it is the dose a person in those cells takes in. Unlike the MRT, it counts
  how high the curve is and not only when it ends: a purifier in the cell the cough faces
  takes much of the plume before it spreads and so cuts the exposure far more than the MRT,
  which the slow tail of the well-mixed room sets.

A curve's exposure is the trapezoid rule on its own samples (the model's 10 s steps, the sim's
1 s), so no resampling changes it; below-baseline samples count negatively (noise averages
out, a purifier that also cleans the background is credited).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

OBJECTIVES = ("mrt", "exposure")
DEFAULT_OBJECTIVE = "mrt"
EXPOSURE_UNIT = "ug s/m3"
DEFAULT_EXPOSURE_TOLERANCE = 0.05
"""Algorithm 1's tau for the exposure: cells within this fraction of the lowest predicted
exposure count as best (5 %, about what tau = 5 s is of a 130 s MRT)."""


def exposure(t_s: np.ndarray, excess: np.ndarray, mask: np.ndarray | None = None,
             start_s: float = 0.0) -> np.ndarray:
    """(N,) exposure, ``excess`` units x s, of curves ``excess`` (N, C, T) at ``t_s`` (T,).

    The mean over the channels ``mask`` selects (C,) bool; all of them when ``None``) at each
    time, NaN channels left out, integrated by the trapezoid rule over the samples at or
    after ``start_s``. A curve with no finite sample there is NaN.
    """
    t = np.asarray(t_s, dtype=float)
    y = np.asarray(excess, dtype=float)
    if mask is not None:
        y = y[:, np.asarray(mask, dtype=bool)]
    keep = t >= start_s - 1e-9
    t, y = t[keep], y[..., keep]
    finite = np.isfinite(y)
    if finite.all():
        return np.trapezoid(y.mean(axis=1), t, axis=-1)
    count = finite.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(finite, y, 0.0).sum(axis=1) / count
    out = np.full(mean.shape[0], np.nan)
    for i, row in enumerate(mean):
        ok = count[i] > 0
        if ok.sum() >= 2:
            out[i] = float(np.trapezoid(row[ok], t[ok]))
    return out


def cell_mask(cells: Sequence[tuple[int, int]] | None, rows: int, cols: int) -> np.ndarray | None:
    """(rows * cols,) bool of ``cells`` in row-major order (a model's cell axis); ``None`` for
    none given (the whole room)."""
    if not cells:
        return None
    mask = np.zeros(rows * cols, bool)
    for row, col in cells:
        mask[int(row) * cols + int(col)] = True
    return mask
