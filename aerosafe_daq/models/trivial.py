"""The trivial predictors every model in Table II and III is judged against.

- ``mean``: each sensor's mean curve over the training trials, whatever the conditions. It
  is what a model that learnt nothing about the conditions would say.
- ``condition-mean``: the mean curve of the training trials that share the held-out trial's
  conditions. Conditions are matched in :data:`LEVELS` order (the AC, whether the purifier
  runs, the cough cell, the heading, the purifier's cell and fan, the furniture, the number of
  coughs): where no training trial shares them all, the trials that share the longest leading
  run of them. With repeats of a condition in the training data it is the repeat-to-repeat
  floor a model cannot beat by much; without, a lookup table of the nearest condition.

Both adapt (Table III's k-shot): ``mean`` becomes the mean of the k shots, ``condition-mean``
adds them to its pool, where they share more conditions with the changed setup's trials than
any training trial does. Fit is a mean; predicting at another time base interpolates.
"""

from __future__ import annotations

from typing import Any, Self

import numpy as np
import pandas as pd

from .base import Estimator, ModelError, Progress, register
from .data import Trials

LEVELS = ("ac", "purifier_on", "cough_cell", "orientation", "purifier_cell", "purifier_fan",
          "layout", "coughs")
"""The condition keys ``condition-mean`` matches, most telling first."""


def condition_keys(conditions: pd.DataFrame) -> np.ndarray:
    """``(N, len(LEVELS))`` strings: each trial's value of every :data:`LEVELS` key."""
    c = conditions
    cols = {
        "ac": c["ac_fan"].astype(str) + "@" + c["ac_location"].astype(str).where(
            c["ac_fan"].astype(str) != "off", "-"),
        "purifier_on": (c["purifier_fan"].astype(int) > 0).astype(str),
        "cough_cell": c["cough_row"].astype(str) + "," + c["cough_col"].astype(str),
        "orientation": c["orientation"].astype(str),
        "purifier_cell": c["purifier_row"].astype(str) + "," + c["purifier_col"].astype(str),
        "purifier_fan": c["purifier_fan"].astype(str),
        "layout": c["layout"].astype(str),
        "coughs": c["cough_times_s"].map(lambda times: str(len(times))),
    }
    return np.column_stack([cols[k].to_numpy(dtype=str) for k in LEVELS])


class _CurveTable(Estimator):
    """Shared by the trivial predictors: the training curves, kept to take means of."""

    def fit(self, trials: Trials, *, progress: Progress | None = None) -> Self:
        if len(trials) == 0:
            raise ModelError(f"model {self.name!r}: no training trials")
        self.curves_ = np.asarray(trials.y, dtype=float)
        self.keys_ = condition_keys(trials.conditions)
        self._remember(trials)
        if progress:
            progress(1, 1, f"{self.name}: mean of {len(trials)} trials")
        return self

    def adapt(self, trials: Trials, *, steps: int | None = None) -> Self:
        self._check_fitted()
        shots = self._on_time_base(np.asarray(trials.y, dtype=float), trials.t_s)
        self._take_shots(shots, condition_keys(trials.conditions))
        return self

    def predict(self, conditions: pd.DataFrame, t_s: np.ndarray | None = None) -> np.ndarray:
        self._check_fitted()
        means: dict[bytes, np.ndarray] = {}  # trials sharing a pool share its mean
        for rows in self._pools(conditions):
            if rows.tobytes() not in means:
                means[rows.tobytes()] = _mean_curve(self.curves_[rows])
        out = np.stack([means[rows.tobytes()] for rows in self._pools(conditions)])
        t_s = self._time_base(t_s)
        if t_s.shape == self.t_s_.shape and np.allclose(t_s, self.t_s_):
            return out
        return _resample(out, self.t_s_, t_s)

    def _on_time_base(self, y: np.ndarray, t_s: np.ndarray) -> np.ndarray:
        t_s = np.asarray(t_s, dtype=float)
        if t_s.shape == self.t_s_.shape and np.allclose(t_s, self.t_s_):
            return y
        return _resample(y, t_s, self.t_s_)

    def _pools(self, conditions: pd.DataFrame) -> list[np.ndarray]:
        raise NotImplementedError

    def _take_shots(self, shots: np.ndarray, keys: np.ndarray) -> None:
        raise NotImplementedError

    def _state(self) -> dict[str, Any]:
        return {"curves": self.curves_, "keys": self.keys_}

    def _load_state(self, run_dir, state: dict[str, Any]) -> None:
        if "curves" not in state or "keys" not in state:
            raise ModelError(f"{run_dir}: no training curves in weights.npz")
        self.curves_ = np.asarray(state["curves"], dtype=float)
        self.keys_ = np.asarray(state["keys"], dtype=str)


@register
class MeanCurveModel(_CurveTable):
    """Each sensor's mean curve over every training trial."""

    name = "mean"

    def __init__(self) -> None:
        super().__init__()

    def _pools(self, conditions: pd.DataFrame) -> list[np.ndarray]:
        every = np.arange(len(self.curves_))
        return [every] * len(conditions)

    def _take_shots(self, shots: np.ndarray, keys: np.ndarray) -> None:
        self.curves_, self.keys_ = shots, keys


@register
class ConditionMeanModel(_CurveTable):
    """The mean curve of the training trials sharing the most leading :data:`LEVELS` keys
    with the trial predicted (at least ``min_trials`` of them)."""

    name = "condition-mean"

    def __init__(self, *, min_trials: int = 1) -> None:
        if min_trials < 1:
            raise ModelError(f"condition-mean: min_trials must be at least 1, not {min_trials}")
        super().__init__(min_trials=min_trials)

    def _pools(self, conditions: pd.DataFrame) -> list[np.ndarray]:
        return [self.pool(key) for key in condition_keys(conditions)]

    def pool(self, key: np.ndarray) -> np.ndarray:
        """The training trials (indexes) whose curves predict a trial of conditions ``key``."""
        same = self.keys_ == key[None, :]
        shared = np.cumprod(same, axis=1).sum(axis=1)  # leading keys each trial shares
        for depth in range(len(LEVELS), 0, -1):
            rows = np.flatnonzero(shared >= depth)
            if len(rows) >= self.min_trials:
                return rows
        return np.arange(len(self.curves_))

    def _take_shots(self, shots: np.ndarray, keys: np.ndarray) -> None:
        self.curves_ = np.concatenate([self.curves_, shots])
        self.keys_ = np.concatenate([self.keys_, keys])


def _mean_curve(curves: np.ndarray) -> np.ndarray:
    """The mean over trials of ``(n, C, T)`` curves, NaN samples left out; a (sensor, time)
    no trial has a sample of is 0 (no excess)."""
    valid = np.isfinite(curves)
    total = np.where(valid, curves, 0.0).sum(axis=0)
    count = valid.sum(axis=0)
    return np.divide(total, count, out=np.zeros_like(total), where=count > 0)


def _resample(y: np.ndarray, t_from: np.ndarray, t_to: np.ndarray) -> np.ndarray:
    """``(..., T)`` curves at ``t_from`` linearly interpolated to ``t_to`` (0 outside)."""
    flat = y.reshape(-1, y.shape[-1])
    out = np.empty((flat.shape[0], len(t_to)))
    for i, row in enumerate(flat):
        ok = np.isfinite(row)
        out[i] = (np.interp(t_to, t_from[ok], row[ok], left=0.0, right=0.0) if ok.any()
                  else np.nan)
    return out.reshape(*y.shape[:-1], len(t_to))
