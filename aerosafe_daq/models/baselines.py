"""The paper's tabular baselines: SVR, DTR and GBR (scikit-learn), one row per (trial, cell, t).

Each row is the cell's node features at ``t`` (:func:`~aerosafe_daq.models.data.node_features`:
cough and facing cell, purifier cell and fan, distance to the AC outlet and the global
conditions broadcast, time encoding included) and a one-hot of the cell; the target is the
trial's normalized excess in that cell at ``t``. Rows with no sample (NaN) are left out of
the fit. The models see no time series: each prediction is one row on its own, as in the paper.

- ``svr``: RBF support-vector regression (target standardized, features as they are, in
  [0, 1]). Its fit grows with the square of the rows, so it trains on a seeded uniform
  subsample of ``max_samples`` valid rows (5,000 by default: seconds to fit, about a second
  per 10 trials to predict), and predicts every row.
- ``dtr``: a decision tree (``min_samples_leaf`` 20 keeps it from memorizing the noise).
- ``gbr``: gradient-boosted trees, scikit-learn's histogram implementation
  (``HistGradientBoostingRegressor``, the one its docs recommend above 10,000 rows: minutes
  faster than ``GradientBoostingRegressor`` on the corpus' 300,000 rows, same model family).

scikit-learn is the ``[ml]`` extra: imported on first fit, never with this module; the fitted
estimator is saved as ``model.joblib`` beside ``model.json``.
"""

from __future__ import annotations

from typing import Any, Self

import numpy as np
import pandas as pd

from .base import Estimator, ModelError, Progress, register
from .data import GridSpec, Trials, node_features


def feature_rows(conditions: pd.DataFrame, grid: GridSpec, t_s: np.ndarray) -> np.ndarray:
    """``(N * C * T, F)`` float32 rows in (trial, cell, t) order, so ``y.reshape(-1)`` of a
    ``(N, C, T)`` target lines up with them: node features and a one-hot of the cell."""
    x = node_features(conditions, grid, np.asarray(t_s, dtype=float))  # (N, T, C, Fn)
    n, t, c, _ = x.shape
    cell = np.broadcast_to(np.eye(c, dtype=np.float32), (n, t, c, c))
    rows = np.concatenate([x.astype(np.float32, copy=False), cell], axis=-1)
    return rows.transpose(0, 2, 1, 3).reshape(n * c * t, -1)


def _sklearn(name: str) -> Any:
    try:
        import sklearn
    except ImportError:
        raise ModelError(f"model {name!r} needs scikit-learn, part of the ml extra: "
                         "pip install 'aerosafe-daq[ml]'") from None
    return sklearn


class TabularModel(Estimator):
    """A scikit-learn regressor on :func:`feature_rows`; subclasses build it in
    :meth:`_regressor`. ``max_samples`` (None: all rows) caps the fitted rows, drawn with
    ``seed``; ``threads`` caps the OpenMP/BLAS threads of fit and predict (1 by default: the
    histogram trees slow down tenfold when their threads share busy cores; None: every core).
    """

    def fit(self, trials: Trials, *, progress: Progress | None = None) -> Self:
        _sklearn(self.name)
        x = feature_rows(trials.conditions, trials.grid, trials.t_s)
        y = np.asarray(trials.y, dtype=float).reshape(-1)
        rows = np.flatnonzero(np.isfinite(y))
        if rows.size == 0:
            raise ModelError(f"model {self.name!r}: the training trials hold no sample")
        cap = self.get_params().get("max_samples")
        if cap is not None and rows.size > cap:
            rng = np.random.default_rng(self.get_params().get("seed", 0))
            rows = np.sort(rng.choice(rows, size=int(cap), replace=False))
        if progress:
            progress(0, 1, f"{self.name}: fitting on {rows.size} rows")
        with self._threads():
            self.model_ = self._regressor().fit(x[rows], y[rows])
        self.n_rows_ = int(rows.size)
        self._remember(trials)
        if progress:
            progress(1, 1, f"{self.name}: fitted on {rows.size} rows")
        return self

    def predict(self, conditions: pd.DataFrame, t_s: np.ndarray | None = None) -> np.ndarray:
        self._check_fitted()
        t_s = self._time_base(t_s)
        x = feature_rows(conditions, self.grid_, t_s)
        with self._threads():
            y = self.model_.predict(x)
        return y.reshape(len(conditions), self.grid_.n_cells, len(t_s)).astype(float)

    def _regressor(self) -> Any:
        raise NotImplementedError

    def _threads(self) -> Any:
        from threadpoolctl import threadpool_limits

        return threadpool_limits(limits=self.get_params().get("threads"))

    def _state(self) -> dict[str, Any]:
        return {"model": self.model_}

    def _load_state(self, run_dir, state: dict[str, Any]) -> None:
        _sklearn(self.name)
        if "model" not in state:
            raise ModelError(f"{run_dir}: no fitted {self.name} in model.joblib")
        self.model_ = state["model"]


@register
class SVRModel(TabularModel):
    """RBF support-vector regression on a seeded subsample of ``max_samples`` rows. The target
    is standardized (``epsilon`` is in its standard deviations); the features are not: they
    already lie in [0, 1], and standardizing the rare one-hot columns blows them up until
    they dominate the RBF distance."""

    name = "svr"

    def __init__(self, *, C: float = 10.0, epsilon: float = 0.05, gamma: str | float = "scale",
                 max_samples: int | None = 5000, seed: int = 0, threads: int | None = 1):
        super().__init__(C=C, epsilon=epsilon, gamma=gamma, max_samples=max_samples, seed=seed,
                         threads=threads)

    def _regressor(self) -> Any:
        from sklearn.compose import TransformedTargetRegressor
        from sklearn.preprocessing import StandardScaler
        from sklearn.svm import SVR

        p = self.get_params()
        svr = SVR(C=p["C"], epsilon=p["epsilon"], gamma=p["gamma"])
        return TransformedTargetRegressor(regressor=svr, transformer=StandardScaler())


@register
class DTRModel(TabularModel):
    """A regression tree on every valid row."""

    name = "dtr"

    def __init__(self, *, max_depth: int | None = None, min_samples_leaf: int = 20,
                 max_samples: int | None = None, seed: int = 0, threads: int | None = 1):
        super().__init__(max_depth=max_depth, min_samples_leaf=min_samples_leaf,
                         max_samples=max_samples, seed=seed, threads=threads)

    def _regressor(self) -> Any:
        from sklearn.tree import DecisionTreeRegressor

        p = self.get_params()
        return DecisionTreeRegressor(max_depth=p["max_depth"],
                                     min_samples_leaf=p["min_samples_leaf"],
                                     random_state=p["seed"])


@register
class GBRModel(TabularModel):
    """Gradient-boosted regression trees (histogram implementation) on every valid row."""

    name = "gbr"

    def __init__(self, *, max_iter: int = 200, learning_rate: float = 0.1,
                 max_leaf_nodes: int = 31, max_samples: int | None = None, seed: int = 0,
                 threads: int | None = 1):
        super().__init__(max_iter=max_iter, learning_rate=learning_rate,
                         max_leaf_nodes=max_leaf_nodes, max_samples=max_samples, seed=seed,
                         threads=threads)

    def _regressor(self) -> Any:
        from sklearn.ensemble import HistGradientBoostingRegressor

        p = self.get_params()
        return HistGradientBoostingRegressor(max_iter=p["max_iter"],
                                             learning_rate=p["learning_rate"],
                                             max_leaf_nodes=p["max_leaf_nodes"],
                                             early_stopping=False, random_state=p["seed"])
