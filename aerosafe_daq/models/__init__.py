"""Concentration models of the digital twin (the paper's Tables II and III).

- :mod:`.data`: trial tensors from sessions (:func:`load_trials` -> :class:`Trials`: the grid
  sensors' normalized excess on a common time base from the cough, with the conditions), the
  testbed's :class:`GridSpec`, the :class:`Normalization`, and the model input features.
- :mod:`.base`: the one estimator contract (:class:`Estimator`: ``fit(trials)``,
  ``predict(conditions, t_s)``), the :data:`REGISTRY` of command-line names, :func:`make`,
  :func:`save_model` and :func:`load_model`.
- :mod:`.metrics`: MRT of model curves and the paper's scores (MAE, MSE, rho, MRTE).
- :mod:`.compartment`: the nine-cell compartment model, solved exactly (numpy/scipy only).
- ``baselines``, ``neural``, ``maml`` (the ``[ml]`` extra: scikit-learn, torch): loaded by
  :func:`make` on first use.
"""

from .base import REGISTRY, Estimator, ModelError, load_model, make, register, save_model
from .compartment import CompartmentModel
from .data import (
    CONDITION_COLUMNS,
    FEATURE_VERSION,
    GridSpec,
    Normalization,
    Trials,
    global_features,
    load_trials,
    node_features,
)
from .metrics import mrt, scores

__all__ = ["CONDITION_COLUMNS", "FEATURE_VERSION", "REGISTRY", "CompartmentModel", "Estimator",
           "GridSpec", "ModelError", "Normalization", "Trials", "global_features", "load_model",
           "load_trials", "make", "mrt", "node_features", "register", "save_model", "scores"]
