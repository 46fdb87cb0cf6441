"""The estimator contract every concentration model follows, the registry of names, save/load.

scikit-learn style (STYLE.md): ``__init__`` stores hyper-parameters only and :meth:`get_params`
returns them; ``fit(trials)`` learns and sets attributes ending in ``_`` (at least ``grid_``,
``norm_``, ``t_s_``); ``predict(conditions, t_s)`` returns normalized excess concentration
``(N, C, T)``. A model is saved as a run folder: ``model.json`` (name, hyper-parameters,
grid, normalization, time base, feature version, package version, creation time, training
data) with its weights beside it (``weights.npz`` for numpy, ``weights.pt`` for torch,
``model.joblib`` for scikit-learn; each subclass writes its own in :meth:`Estimator._save`).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Self

import numpy as np

from ..errors import ModelError
from ..extras import need
from ..provenance import software

if TYPE_CHECKING:
    import pandas as pd

    from .data import GridSpec, Trials

MODEL_NAME = "model.json"
WEIGHTS_NPZ, WEIGHTS_PT, MODEL_JOBLIB = "weights.npz", "weights.pt", "model.joblib"
Progress = Callable[[int, int, str], None]
"""``progress(done, total, text)``: called as training goes."""



class Estimator:
    """Base of every concentration model: construct with hyper-parameters, fit, predict.

    Subclasses set ``name`` (the command-line name), take their hyper-parameters as keyword
    arguments of ``__init__`` (passed up through ``super().__init__(**hyper)``), and implement
    :meth:`fit` and :meth:`predict`; they store weights through :meth:`_state` (arrays and
    plain values, written to ``weights.npz``) or by overriding :meth:`_save` and
    :meth:`_load_state` for torch or scikit-learn objects.
    """

    name: ClassVar[str] = ""

    def __init__(self, **hyper: Any):
        self._params = dict(hyper)
        for key, value in hyper.items():
            setattr(self, key, value)

    # ---- the contract -------------------------------------------------------------------
    def get_params(self) -> dict[str, Any]:
        """The hyper-parameters given to ``__init__``."""
        return dict(self._params)

    def fit(self, trials: Trials, *, progress: Progress | None = None) -> Self:
        raise NotImplementedError

    def predict(self, conditions: pd.DataFrame, t_s: np.ndarray | None = None) -> np.ndarray:
        """Normalized excess ``(N, C, T)`` for each row of ``conditions`` at ``t_s`` (the
        training time base when ``None``)."""
        raise NotImplementedError

    def adapt(self, trials: Trials, *, steps: int | None = None) -> Self:
        """Fine-tune on a few trials of a changed setup (k-shot); not every model can."""
        raise ModelError(f"model {self.name!r} cannot adapt; it has no fine-tuning step")

    # ---- helpers for subclasses ---------------------------------------------------------
    @property
    def fitted(self) -> bool:
        return hasattr(self, "grid_")

    def _check_fitted(self) -> None:
        if not self.fitted:
            raise ModelError(f"model {self.name!r} is not fitted: call fit(trials) first")

    def _remember(self, trials: Trials) -> None:
        """Set ``grid_``, ``norm_``, ``t_s_`` and the training-data summary from ``trials``."""
        self.grid_ = trials.grid
        self.norm_ = trials.norm
        self.t_s_ = np.asarray(trials.t_s, dtype=float)
        sessions = sorted({str(s) for s in trials.conditions["session"]})
        self.training_ = {"sessions": sessions, "n_trials": len(trials)}

    def _time_base(self, t_s: np.ndarray | None) -> np.ndarray:
        return self.t_s_ if t_s is None else np.asarray(t_s, dtype=float)

    # ---- weights ------------------------------------------------------------------------
    def _state(self) -> dict[str, Any]:
        """Learned state as ``{name: value}``. Arrays and plain numbers go to weights.npz,
        torch objects (a ``state_dict``, a tensor) to weights.pt through ``torch.save``, and
        anything else (a fitted scikit-learn estimator) to model.joblib."""
        return {}

    def _load_state(self, run_dir: Path, state: dict[str, Any]) -> None:
        """Restore what :meth:`_state` returned (arrays come back as numpy arrays)."""

    def _save(self, run_dir: Path) -> None:
        arrays, torch_state, other = {}, {}, {}
        for key, value in self._state().items():
            if _is_torch(value):
                torch_state[key] = value
            elif (a := _as_array(value)) is not None:
                arrays[key] = a
            else:
                other[key] = value
        if arrays:
            np.savez(run_dir / WEIGHTS_NPZ, **arrays)
        if torch_state:
            import torch

            torch.save(torch_state, run_dir / WEIGHTS_PT)
        if other:
            import joblib

            joblib.dump(other, run_dir / MODEL_JOBLIB)

    def _load(self, run_dir: Path) -> None:
        state: dict[str, Any] = {}
        if (run_dir / WEIGHTS_NPZ).is_file():
            with np.load(run_dir / WEIGHTS_NPZ, allow_pickle=False) as npz:
                state.update({k: npz[k] for k in npz.files})
        if (run_dir / WEIGHTS_PT).is_file():
            torch = need("torch", "ml", "this model", error=ModelError)
            state.update(torch.load(run_dir / WEIGHTS_PT, weights_only=True))
        if (run_dir / MODEL_JOBLIB).is_file():
            joblib = need("joblib", "ml", "this model", distribution="scikit-learn",
                          error=ModelError)
            state.update(joblib.load(run_dir / MODEL_JOBLIB))
        self._load_state(run_dir, state)

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self._params.items())
        return f"{type(self).__name__}({args})"


REGISTRY: dict[str, type[Estimator]] = {}
"""Every model class by its command-line name."""


def register(cls: type[Estimator]) -> type[Estimator]:
    """Class decorator: add ``cls`` to :data:`REGISTRY` under ``cls.name``."""
    if not cls.name:
        raise TypeError(f"{cls.__name__} has no name")
    REGISTRY[cls.name] = cls
    return cls


def _load_all() -> None:
    """Import the model modules so that their ``@register`` has run (the ml ones only when
    their extra is installed)."""
    from importlib import import_module

    for module in ("trivial", "compartment", "baselines", "neural", "maml"):
        try:
            import_module(f"{__package__}.{module}")
        except ImportError:
            continue


def make(name: str, **hyper: Any) -> Estimator:
    """A new unfitted model by its command-line name, e.g. ``make("compartment")``."""
    if name not in REGISTRY:
        _load_all()
    if name not in REGISTRY:
        raise ModelError(f"unknown model {name!r}; choose one of {', '.join(sorted(REGISTRY))}")
    return REGISTRY[name](**hyper)


def save_model(est: Estimator, run_dir: str | Path) -> Path:
    """Write ``est`` (fitted) into ``run_dir``: model.json and its weights. Returns the
    model.json path."""
    from .. import __version__
    from .data import FEATURE_VERSION

    est._check_fitted()
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    meta = {"name": est.name, "params": _plain(est.get_params()), "grid": est.grid_.to_dict(),
            "norm": est.norm_.to_dict(), "t_s": [float(t) for t in est.t_s_],
            "feature_version": FEATURE_VERSION, "package_version": __version__,
            "software": software(),
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "training": getattr(est, "training_", {})}
    est._save(run_dir)
    path = run_dir / MODEL_NAME
    path.write_text(json.dumps(meta, indent=2) + "\n")
    return path


def load_model(run_dir: str | Path, *, grid: GridSpec | None = None) -> Estimator:
    """The model saved in ``run_dir``; with ``grid``, check it was trained for that testbed."""
    from .data import FEATURE_VERSION, GridSpec, Normalization

    run_dir = Path(run_dir)
    path = run_dir / MODEL_NAME
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise ModelError(f"{run_dir}: no {MODEL_NAME}; not a saved model (aerosafe train "
                         "--out writes one)") from None
    except ValueError as exc:
        raise ModelError(f"{path}: not valid JSON ({exc})") from None
    if meta.get("feature_version") != FEATURE_VERSION:
        raise ModelError(f"{path}: saved with feature version {meta.get('feature_version')}, "
                         f"this package uses {FEATURE_VERSION}; train the model again")
    trained = GridSpec.from_dict(meta["grid"])
    if grid is not None:
        trained.check_matches(grid)
    est = make(meta["name"], **meta.get("params", {}))
    est.grid_ = trained
    est.norm_ = Normalization.from_dict(meta["norm"])
    est.t_s_ = np.asarray(meta["t_s"], dtype=float)
    est.training_ = meta.get("training", {})
    est._load(run_dir)
    return est


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _is_torch(value: Any) -> bool:
    """A torch tensor or module state, or a dict holding them (a ``state_dict``)."""
    if type(value).__module__.split(".")[0] == "torch":
        return True
    return isinstance(value, dict) and any(_is_torch(v) for v in value.values())


def _as_array(value: Any) -> np.ndarray | None:
    """``value`` as a non-object numpy array, or ``None`` when it is not one."""
    if isinstance(value, dict):
        return None
    try:
        array = np.asarray(value)
    except Exception:
        return None
    return None if array.dtype == object else array

