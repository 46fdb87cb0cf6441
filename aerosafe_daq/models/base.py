"""The estimator contract every concentration model follows, the registry of names, save/load.

scikit-learn style (STYLE.md): ``__init__`` stores hyper-parameters only and :meth:`get_params`
returns them; ``fit(trials)`` learns and sets attributes ending in ``_`` (at least ``grid_``,
``norm_``, ``t_s_``); ``predict(conditions, t_s)`` returns normalized excess concentration
``(N, C, T)``. A model is saved as a run folder: ``model.json`` (name, hyper-parameters,
grid, normalization, time base, feature version, package version, creation time, training
data, the sha256 of every weight file) with its weights beside it: ``weights.npz`` for numpy
arrays (the scikit-learn baselines' fitted trees and support vectors included), ``weights.pt``
for torch (read with ``weights_only=True``), and whatever side files a model's
:meth:`Estimator._files` names. Nothing is ever unpickled: :func:`load_model` reads only the
files the model's type owns, after checking their hashes, and refuses a folder that holds a
pickle (``*.joblib``, ``*.pkl``, ``*.pickle``) or a model file its ``model.json`` does not record
(one left by an earlier training). Every problem is one line of :class:`ModelError`.
"""

from __future__ import annotations

import hashlib
import json
import pickle
import zipfile
from collections.abc import Callable, Iterable
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, Self

import numpy as np

from ..errors import ModelError
from ..extras import need
from ..files import MAX_JSON_BYTES, FileProblem, output_dir, read_bounded
from ..provenance import software

if TYPE_CHECKING:
    import pandas as pd

    from .data import GridSpec, Trials

MODEL_NAME = "model.json"
WEIGHTS_NPZ, WEIGHTS_PT, RATES_JSON = "weights.npz", "weights.pt", "rates.json"
MODEL_FILES = (WEIGHTS_NPZ, WEIGHTS_PT, RATES_JSON, "model.joblib")
"""The files a run folder's models own (``model.joblib``: the pickle older versions wrote):
removed by :func:`save_model` before it writes, refused by :func:`load_model` when
``model.json`` does not record them."""
PICKLE_SUFFIXES = (".joblib", ".pkl", ".pickle")
"""A file with one of these suffixes can run code when loaded: a model folder never holds one."""
SHA256 = "sha256"
"""The ``model.json`` key of ``{file: hex digest}``, every weight file the model wrote."""
Progress = Callable[[int, int, str], None]
"""``progress(done, total, text)``: called as training goes."""



class Estimator:
    """Base of every concentration model: construct with hyper-parameters, fit, predict.

    Subclasses set ``name`` (the command-line name), take their hyper-parameters as keyword
    arguments of ``__init__`` (passed up through ``super().__init__(**hyper)``), and implement
    :meth:`fit` and :meth:`predict`; they store weights through :meth:`_state` (arrays and
    plain values, written to ``weights.npz``; torch tensors to ``weights.pt``) and
    :meth:`_load_state`, and name any side file they write in :meth:`_save` in :meth:`_files`.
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
        torch objects (a ``state_dict``, a tensor) to weights.pt through ``torch.save``;
        nothing else is saved (no pickle)."""
        return {}

    def _files(self) -> tuple[str, ...]:
        """The files, relative to the run folder, this model may write and read: the only ones
        :func:`load_model` opens, each checked against its recorded sha256."""
        return (WEIGHTS_NPZ, WEIGHTS_PT)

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
        if other:
            raise TypeError(f"model {self.name!r}: {', '.join(other)} is neither an array nor "
                            "a torch tensor; only those are saved (a model folder holds no "
                            "pickle)")
        if arrays:
            np.savez(run_dir / WEIGHTS_NPZ, **arrays)
        if torch_state:
            import torch

            torch.save(torch_state, run_dir / WEIGHTS_PT)

    def _load(self, run_dir: Path, files: Iterable[str]) -> None:
        """Read the weights among ``files`` (recorded and checked) and restore them."""
        files = set(files)
        state: dict[str, Any] = {}
        if WEIGHTS_NPZ in files:
            with np.load(run_dir / WEIGHTS_NPZ, allow_pickle=False) as npz:
                state.update({k: npz[k] for k in npz.files})
        if WEIGHTS_PT in files:
            torch = need("torch", "ml", "this model", error=ModelError)
            state.update(torch.load(run_dir / WEIGHTS_PT, weights_only=True))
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
    """Write ``est`` (fitted) into ``run_dir``: its weights, then model.json with their sha256.
    Model files of an earlier save there (:data:`MODEL_FILES`, model.json) are removed first,
    so no stale file is left beside the new model; a folder holding a pickle is refused.
    Returns the model.json path."""
    from .. import __version__
    from .data import FEATURE_VERSION

    est._check_fitted()
    run_dir = prepare_run_dir(run_dir)
    for name in (MODEL_NAME, *MODEL_FILES):
        (run_dir / name).unlink(missing_ok=True)
    meta = {"name": est.name, "params": _plain(est.get_params()), "grid": est.grid_.to_dict(),
            "norm": est.norm_.to_dict(), "t_s": [float(t) for t in est.t_s_],
            "feature_version": FEATURE_VERSION, "package_version": __version__,
            "software": software(),
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
            "training": getattr(est, "training_", {})}
    est._save(run_dir)
    meta[SHA256] = {name: file_sha256(run_dir / name) for name in est._files()
                    if (run_dir / name).is_file()}
    path = run_dir / MODEL_NAME
    tmp = path.with_name(MODEL_NAME + ".tmp")
    tmp.write_text(json.dumps(meta, indent=2) + "\n")
    tmp.replace(path)
    return path


REQUIRED = {"name": str, "params": dict, "grid": dict, "norm": dict, "t_s": list,
            "feature_version": int, SHA256: dict}
"""The keys of a model.json :func:`load_model` needs, with their JSON types."""
JSON_TYPES = {str: "string", dict: "object", list: "array", int: "integer"}
BROKEN = (KeyError, TypeError, ValueError, IndexError, AttributeError, RuntimeError, EOFError,
          OSError, zipfile.BadZipFile, pickle.UnpicklingError)
"""What reading a broken (but correctly hashed) weight file or model.json may raise."""


def load_model(run_dir: str | Path, *, grid: GridSpec | None = None) -> Estimator:
    """The model saved in ``run_dir``; with ``grid``, check it was trained for that testbed.

    Only the files the model's type owns (:meth:`Estimator._files`) are read, each after its
    sha256 is checked against model.json; a folder holding a pickle, or a model file
    model.json does not record, is refused. Every problem is one line of :class:`ModelError`
    naming the folder or file."""
    from .data import FEATURE_VERSION, GridSpec, Normalization

    run_dir = Path(run_dir)
    path = run_dir / MODEL_NAME
    meta = read_meta(run_dir, "not a saved model (aerosafe train --out writes one)")
    refuse_pickles(run_dir, "train the model again into an empty folder")
    missing = [k for k in REQUIRED if k not in meta]
    if missing:
        raise ModelError(f"{path}: no {', '.join(missing)}; not a model.json that aerosafe "
                         "train wrote (older versions recorded no sha256): train the model "
                         "again")
    wrong = [f"{k} is not a JSON {JSON_TYPES[kind]}" for k, kind in REQUIRED.items()
             if not isinstance(meta[k], kind) or (kind is int and isinstance(meta[k], bool))]
    if wrong:
        raise ModelError(f"{path}: {', '.join(wrong)}; not a model.json aerosafe wrote")
    if meta["feature_version"] != FEATURE_VERSION:
        raise ModelError(f"{path}: saved with feature version {meta['feature_version']}, "
                         f"this package uses {FEATURE_VERSION}; train the model again")
    name = meta["name"]
    if name not in REGISTRY:
        _load_all()
    if name not in REGISTRY:
        raise ModelError(f"{path}: unknown model type {name[:40]!r}; this package has "
                         f"{', '.join(sorted(REGISTRY))}")
    try:
        est = make(name, **meta["params"])
    except ModelError:
        raise
    except (TypeError, ValueError) as exc:
        raise ModelError(f"{path}: params do not fit a {name} model ({exc})") from exc
    files = verify_files(run_dir, meta[SHA256], est._files(), what=f"a {name} model")
    try:
        trained = GridSpec.from_dict(meta["grid"])
        norm = Normalization.from_dict(meta["norm"])
        t_s = np.asarray(meta["t_s"], dtype=float)
    except BROKEN as exc:
        raise ModelError(f"{path}: a broken grid, norm or t_s ({type(exc).__name__}: {exc}); "
                         "train the model again") from exc
    if grid is not None:
        trained.check_matches(grid)
    est.grid_, est.norm_, est.t_s_ = trained, norm, t_s
    est.training_ = meta.get("training", {})
    try:
        est._load(run_dir, files)
    except ModelError:
        raise
    except BROKEN as exc:
        raise ModelError(f"{run_dir}: the weights do not load into a {name} model "
                         f"({type(exc).__name__}: {exc}); train the model again") from exc
    return est


# ---- run-folder checks, shared with the cough models ---------------------------------------
def file_sha256(path: Path) -> str:
    """The hex sha256 of the file at ``path``."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def prepare_run_dir(run_dir: str | Path) -> Path:
    """``run_dir`` created and checked to take a model: writable, and holding no pickle. The
    CLI calls it before training, so a bad ``--out`` fails before the work, not after."""
    try:
        run_dir = output_dir(run_dir)
    except FileProblem as exc:
        raise ModelError(str(exc)) from None
    refuse_pickles(run_dir, "remove it or save into another folder", skip=MODEL_FILES)
    return run_dir


def read_meta(run_dir: Path, absent: str) -> dict[str, Any]:
    """``run_dir``'s model.json as a dict; ``absent`` says what a folder without one is."""
    path = Path(run_dir) / MODEL_NAME
    if not path.exists():
        raise ModelError(f"{run_dir}: no {MODEL_NAME}; {absent}")
    try:
        raw = read_bounded(path, MAX_JSON_BYTES)
    except FileProblem as exc:
        raise ModelError(f"{path}: cannot be read ({exc})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ModelError(f"{path}: not UTF-8 text (byte {exc.start}); not a model.json "
                         "aerosafe wrote") from None
    try:
        meta = json.loads(text)
    except ValueError as exc:
        raise ModelError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        kind = {list: "array", str: "string", bool: "boolean", type(None): "null"}.get(
            type(meta), "number")
        raise ModelError(f"{path}: holds a JSON {kind}, not an object; not a model.json "
                         "aerosafe wrote")
    return meta


def refuse_pickles(run_dir: Path, todo: str, *, skip: Iterable[str] = ()) -> None:
    """Refuse ``run_dir`` when it holds a pickle (:data:`PICKLE_SUFFIXES`) other than ``skip``:
    loading one can run any code, so a model folder never has one; one there was planted or
    is stale. ``todo`` says what to do about it."""
    skip = set(skip)
    found = sorted(p.name if p.name.isprintable() else ascii(p.name)
                   for p in Path(run_dir).iterdir()
                   if p.suffix.lower() in PICKLE_SUFFIXES and p.name not in skip)
    if found:
        raise ModelError(f"{run_dir}: holds {', '.join(found[:3])}, a pickle (it could run "
                         f"code when loaded; aerosafe never loads one): {todo}")


def verify_files(run_dir: Path, recorded: dict[str, Any], owned: Iterable[str], *,
                 what: str, known: Iterable[str] = MODEL_FILES) -> list[str]:
    """The files of ``owned`` that model.json's ``recorded`` ``{name: sha256}`` lists, after
    checking each: owned by ``what``, present, and of the recorded sha256. A file of ``owned``
    or ``known`` that is in the folder but not recorded is refused (stale, or planted)."""
    run_dir = Path(run_dir)
    owned = tuple(owned)
    for name, digest in recorded.items():
        if name not in owned:
            raise ModelError(f"{run_dir / MODEL_NAME}: records {str(name)[:60]!r}, which "
                             f"{what} does not use; train the model again")
        if not isinstance(digest, str):
            raise ModelError(f"{run_dir / MODEL_NAME}: the sha256 of {name} is not a string")
    for name in dict.fromkeys((*owned, *known)):
        if name not in recorded and (run_dir / name).exists():
            raise ModelError(f"{run_dir / name}: not recorded in {MODEL_NAME} (left by an "
                             "earlier training, or put there); delete it or train again into "
                             "an empty folder")
    for name, digest in recorded.items():
        path = run_dir / name
        if not path.is_file():
            raise ModelError(f"{path}: missing; {MODEL_NAME} records it: the saved model is "
                             "incomplete, train it again")
        if file_sha256(path) != digest.lower():
            raise ModelError(f"{path}: sha256 does not match {MODEL_NAME} (changed since the "
                             "model was saved, or left by another training): train it again")
    return list(recorded)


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

