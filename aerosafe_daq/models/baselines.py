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

scikit-learn is the ``[ml]`` extra: imported on first fit, never with this module. A fitted
model is saved as plain arrays in ``weights.npz`` (no pickle): the support vectors, dual
coefficients, intercept, fitted gamma and target scaling of the SVR; every tree's nodes
(children, split feature and threshold, where a missing value goes, leaf value) and the
baseline of the trees. A loaded model predicts from those arrays with numpy
(:class:`TreeSum`, :class:`RBFMachine`), the same numbers as the fitted estimator to float
rounding, with no scikit-learn needed.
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

    # ---- save / load: plain arrays -------------------------------------------------------
    predictor: type[TreeSum] | type[RBFMachine]
    """What predicts from the saved arrays once loaded."""

    def _state(self) -> dict[str, Any]:
        arrays = getattr(self.model_, "arrays", None)
        if arrays is None:  # the fitted scikit-learn estimator
            arrays = self._export(self.model_)
            arrays["n_features"] = np.array(int(self.model_.n_features_in_))
        return {f"{self.name}.{k}": v for k, v in arrays.items()}

    def _export(self, fitted: Any) -> dict[str, np.ndarray]:
        """The arrays of ``fitted`` (the scikit-learn estimator) that :attr:`predictor` needs."""
        raise NotImplementedError

    def _load_state(self, run_dir, state: dict[str, Any]) -> None:
        prefix = f"{self.name}."
        arrays = {k[len(prefix):]: np.asarray(v) for k, v in state.items() if k.startswith(prefix)}
        if not arrays:
            raise ModelError(f"{run_dir}: no fitted {self.name} in weights.npz; the saved model "
                             "is incomplete")
        try:
            self.model_ = self.predictor(arrays)
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise ModelError(f"{run_dir}: the {self.name} arrays in weights.npz are broken "
                             f"({type(exc).__name__}: {exc}); train the model again") from exc


class TreeSum:
    """A sum of regression trees and a baseline, predicted with numpy: a decision tree (one
    tree, baseline 0) or the histogram gradient boosting's trees (its baseline prediction).

    ``arrays``: the nodes of every tree end to end, ``left``/``right`` (absolute node indices,
    -1 at a leaf), ``feature``, ``threshold`` (go left when the value is ``<=`` it),
    ``missing_left`` (where NaN goes), ``value`` (a leaf's prediction); ``roots`` (each tree's
    first node), ``base`` and ``n_features``. Checked on construction: every child comes after
    its parent, so a walk ends."""

    KEYS = ("left", "right", "feature", "threshold", "missing_left", "value", "roots", "base",
            "n_features")

    def __init__(self, arrays: dict[str, np.ndarray]):
        self.arrays = {k: np.asarray(arrays[k]) for k in self.KEYS}
        a = self.arrays
        self.left, self.right = a["left"].astype(np.int64), a["right"].astype(np.int64)
        self.feature = a["feature"].astype(np.int64)
        self.threshold = a["threshold"].astype(np.float64)
        self.missing_left = a["missing_left"].astype(bool)
        self.value = a["value"].astype(np.float64)
        self.roots = a["roots"].astype(np.int64).reshape(-1)
        self.base, self.n_features = float(a["base"]), int(a["n_features"])
        n = self.value.shape[0]
        if any(v.shape != (n,) for v in (self.left, self.right, self.feature, self.threshold,
                                         self.missing_left)):
            raise ValueError("the node arrays differ in length")
        inner = np.flatnonzero(self.left >= 0)
        nodes_ok = (self.right[inner] > inner).all() and (self.left[inner] > inner).all() and (
            np.maximum(self.left, self.right) < n).all()
        if not (nodes_ok and ((self.feature[inner] >= 0)
                              & (self.feature[inner] < self.n_features)).all()
                and ((self.roots >= 0) & (self.roots < n)).all()):
            raise ValueError("a node points outside its tree")

    def predict(self, x: np.ndarray) -> np.ndarray:
        """The baseline plus each tree's leaf value, in float64, for the rows ``x`` (n, F)."""
        x = np.asarray(x)
        if x.ndim != 2 or x.shape[1] != self.n_features:
            raise ModelError(f"the saved trees take {self.n_features} features per row, the "
                             f"data has {x.shape[-1]}")
        out = np.full(x.shape[0], self.base)
        for root in self.roots:
            out += self.value[self._leaves(x, root)]
        return out

    def _leaves(self, x: np.ndarray, root: int) -> np.ndarray:
        node = np.full(x.shape[0], root, dtype=np.int64)
        rows = np.arange(x.shape[0])
        while rows.size:
            at = node[rows]
            inner = self.left[at] >= 0
            rows, at = rows[inner], at[inner]
            v = x[rows, self.feature[at]]
            left = (v <= self.threshold[at]) | (np.isnan(v) & self.missing_left[at])
            node[rows] = np.where(left, self.left[at], self.right[at])
        return node


class RBFMachine:
    """An RBF support-vector regression on a standardized target, predicted with numpy:
    ``sum_i dual_i exp(-gamma |x - sv_i|^2) + intercept``, then scaled back by ``y_scale``
    and ``y_mean``."""

    KEYS = ("support_vectors", "dual_coef", "intercept", "gamma", "y_mean", "y_scale",
            "n_features")

    def __init__(self, arrays: dict[str, np.ndarray]):
        self.arrays = {k: np.asarray(arrays[k]) for k in self.KEYS}
        a = self.arrays
        self.sv = a["support_vectors"].astype(np.float64)
        self.dual = a["dual_coef"].astype(np.float64).reshape(-1)
        self.intercept, self.gamma = float(a["intercept"].reshape(-1)[0]), float(a["gamma"])
        self.y_mean = float(a["y_mean"].reshape(-1)[0])
        self.y_scale = float(a["y_scale"].reshape(-1)[0])
        self.n_features = int(a["n_features"])
        if self.sv.ndim != 2 or self.sv.shape != (self.dual.size, self.n_features):
            raise ValueError("the support vectors do not match their coefficients")
        self.sv_sq = np.einsum("ij,ij->i", self.sv, self.sv)

    def predict(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != self.n_features:
            raise ModelError(f"the saved SVR takes {self.n_features} features per row, the "
                             f"data has {x.shape[-1]}")
        out = np.empty(x.shape[0])
        step = max(1, 2**22 // max(1, self.sv.shape[0]))
        for i in range(0, x.shape[0], step):
            chunk = x[i:i + step]
            d2 = np.einsum("ij,ij->i", chunk, chunk)[:, None] + self.sv_sq[None, :] - 2.0 * (
                chunk @ self.sv.T)
            out[i:i + step] = np.exp(-self.gamma * np.maximum(d2, 0.0)) @ self.dual
        return (out + self.intercept) * self.y_scale + self.y_mean


def _tree_arrays(parts: list[dict[str, np.ndarray]], base: float, n_features: int
                 ) -> dict[str, np.ndarray]:
    """Trees (each ``left``/``right`` relative to itself, -1 at a leaf) joined end to end."""
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("left", "right", "feature", "threshold",
                                                       "missing_left", "value")}
    roots, offset = [], 0
    for part in parts:
        n = part["value"].shape[0]
        for k in out:
            v = np.asarray(part[k])
            if k in ("left", "right"):
                v = np.where(v >= 0, v.astype(np.int64) + offset, -1)
            out[k].append(v)
        roots.append(offset)
        offset += n
    arrays = {k: np.concatenate(v) for k, v in out.items()}
    arrays["left"], arrays["right"] = arrays["left"].astype(np.int64), arrays["right"].astype(
        np.int64)
    arrays["feature"] = np.where(arrays["left"] >= 0, arrays["feature"], 0).astype(np.int64)
    arrays["missing_left"] = arrays["missing_left"].astype(bool)
    arrays.update(roots=np.asarray(roots, dtype=np.int64), base=np.array(float(base)),
                  n_features=np.array(int(n_features)))
    return arrays


@register
class SVRModel(TabularModel):
    """RBF support-vector regression on a seeded subsample of ``max_samples`` rows. The target
    is standardized (``epsilon`` is in its standard deviations); the features are not: they
    already lie in [0, 1], and standardizing the rare one-hot columns blows them up until
    they dominate the RBF distance."""

    name = "svr"
    predictor = RBFMachine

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

    def _export(self, fitted: Any) -> dict[str, np.ndarray]:
        svr, scaler = fitted.regressor_, fitted.transformer_
        return {"support_vectors": np.asarray(svr.support_vectors_, dtype=np.float64),
                "dual_coef": np.asarray(svr.dual_coef_, dtype=np.float64).reshape(-1),
                "intercept": np.asarray(svr.intercept_, dtype=np.float64).reshape(-1),
                "gamma": np.array(float(svr._gamma)),  # the fitted value of gamma="scale"
                "y_mean": np.asarray(scaler.mean_, dtype=np.float64).reshape(-1),
                "y_scale": np.asarray(scaler.scale_, dtype=np.float64).reshape(-1)}


@register
class DTRModel(TabularModel):
    """A regression tree on every valid row."""

    name = "dtr"
    predictor = TreeSum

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

    def _export(self, fitted: Any) -> dict[str, np.ndarray]:
        tree = fitted.tree_
        missing = getattr(tree, "missing_go_to_left", np.zeros(tree.node_count, dtype=bool))
        part = {"left": tree.children_left, "right": tree.children_right,
                "feature": tree.feature, "threshold": tree.threshold, "missing_left": missing,
                "value": tree.value[:, 0, 0]}
        return _tree_arrays([part], 0.0, fitted.n_features_in_)


@register
class GBRModel(TabularModel):
    """Gradient-boosted regression trees (histogram implementation) on every valid row."""

    name = "gbr"
    predictor = TreeSum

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

    def _export(self, fitted: Any) -> dict[str, np.ndarray]:
        parts = []
        for (tree,) in fitted._predictors:  # one tree per iteration for a regression
            nodes = tree.nodes
            if nodes["is_categorical"].any():
                raise TypeError("categorical splits are not saved: the features are numeric")
            leaf = nodes["is_leaf"].astype(bool)
            parts.append({"left": np.where(leaf, -1, nodes["left"].astype(np.int64)),
                          "right": np.where(leaf, -1, nodes["right"].astype(np.int64)),
                          "feature": nodes["feature_idx"], "threshold": nodes["num_threshold"],
                          "missing_left": nodes["missing_go_to_left"], "value": nodes["value"]})
        base = float(np.ravel(fitted._baseline_prediction)[0])
        return _tree_arrays(parts, base, fitted.n_features_in_)
