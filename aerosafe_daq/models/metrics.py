"""The paper's scores of a concentration model (Tables II and III), on normalized excess.

- ``mae``, ``mse``: mean absolute and mean squared error over every valid point (a trial, cell
  and time where the measurement is finite).
- ``rho``: Pearson's correlation between prediction and measurement over the same points,
  flattened.
- ``mrte_s`` (MRT error, s): the mean over trials and cells of ``|mrt(pred) - mrt(measured)|``,
  with both MRTs from :func:`mrt` on the trials' time base and the measured ``delta``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..residence.metrics import ResidenceParams, time_to_baseline

if TYPE_CHECKING:
    from .data import Trials


def mrt(t_s: np.ndarray, y: np.ndarray, delta: np.ndarray,
        hold_s: float = ResidenceParams.hold_s) -> np.ndarray:
    """(N, C) time to return to baseline, s, of curves ``y`` (N, C, T) at ``t_s`` (T,).

    The paper's MRT (:func:`aerosafe_daq.residence.metrics.time_to_baseline`): the first sample
    at or after the peak from which ``y`` stays below ``delta`` (N, C) for ``hold_s``. A curve
    that does not return within the record counts as ``t_s[-1]`` (censored), so every curve
    has a number; a curve with no valid sample or no threshold is NaN.
    """
    y = np.asarray(y, dtype=float)
    n, c, t = y.shape
    d = np.asarray(delta, dtype=float).reshape(n * c)
    mrt_s, returned = time_to_baseline(t_s, y.reshape(n * c, t), np.nan_to_num(d, nan=np.inf),
                                       hold_s)
    out = np.where(returned, mrt_s, float(np.asarray(t_s)[-1]))
    has = np.isfinite(y).reshape(n * c, t).any(axis=1) & np.isfinite(d)
    return np.where(has, out, np.nan).reshape(n, c)


def scores(trials: Trials, pred: np.ndarray) -> dict[str, float]:
    """``{"mae", "mse", "rho", "mrte_s"}`` of ``pred`` (N, C, T) against ``trials``."""
    pred = np.asarray(pred, dtype=float)
    if pred.shape != trials.y.shape:
        from .base import ModelError

        raise ModelError(f"predictions have shape {pred.shape}, the trials {trials.y.shape}")
    ok = np.isfinite(trials.y) & np.isfinite(pred)
    err = pred[ok] - trials.y[ok]
    a, b = pred[ok], trials.y[ok]
    rho = float(np.corrcoef(a, b)[0, 1]) if a.size > 1 and a.std() > 0 and b.std() > 0 \
        else float("nan")
    mrt_pred = mrt(trials.t_s, np.where(np.isfinite(trials.y), pred, np.nan), trials.delta)
    gap = np.abs(mrt_pred - trials.mrt_s)
    return {"mae": float(np.mean(np.abs(err))) if err.size else float("nan"),
            "mse": float(np.mean(err ** 2)) if err.size else float("nan"),
            "rho": rho,
            "mrte_s": float(np.nanmean(gap)) if np.isfinite(gap).any() else float("nan")}
