"""The neural concentration models: an LSTM baseline and the compartment hybrids, in plain PyTorch.

All predict the normalized excess of every cell, ``(N, C, T)``, on the time base ``t_s``:

- ``lstm``: an LSTM over the per-step condition vector of :func:`data.global_features`
  ``(N, T, Fg)``, a linear head to the C cells.
- ``comp-lstm``: the same, with the compartment model's output of the C cells at that step
  appended to each step's vector.
- ``comp-gc-lstm``: a graph-convolution LSTM over the grid's cells: each cell's input is
  :func:`data.node_features` ``(N, T, C, Fn)`` and the compartment output in that cell; every
  gate is ``sigma(X W + A_hat H U + b)`` with ``A_hat = D^-1/2 (A + I) D^-1/2`` of the
  4-neighbour grid (:func:`normalized_adjacency`), so a cell's state mixes with its
  neighbours' each step; a linear head per cell.
- ``-res``: the network predicts the compartment model's error, ``y - compartment``, and the
  output adds the compartment back (the paper's residual connection). Its head starts at zero,
  so an untrained residual model is its compartment model.

The hybrids take a fitted :class:`CompartmentModel` as ``compartment=`` (cross-validation shares
one per fold) or fit their own on the training trials with the purifier off. Its output is
converted to this model's normalization if the two differ. Saved models keep the compartment
beside the weights (``compartment/``).

Every net predicts the *tail-aware target* ``z = asinh(y / s)`` (``tail_scale`` ``s``, 3e-4 by
default, about the trials' return threshold delta): linear below ``s``, logarithmic above, so
the decay tails near delta, which set the MRT, weigh in the loss as much as the peaks (on the
linear scale, normalized by the 99th-percentile peak, most points are about 1e-3 and an MSE
ignores them). The output is ``s sinh(z)``; a residual model's ``z`` is ``asinh(comp / s)``
plus the net's output, and the compartment output enters every hybrid as
``asinh(comp / s) / 4`` (order one, like the other features). ``tail_scale=None`` trains on
``y`` itself (in units of 0.01). Scores stay on linear normalized concentration
(:mod:`~aerosafe_daq.models.metrics`).

Training minimizes the MSE of ``z`` over the valid (non-NaN) points with Adam, in mini-batches
of trials; with ``maml=True`` it is first-order MAML with tasks by purifier row
(:mod:`aerosafe_daq.models.maml`), and :meth:`NeuralEstimator.adapt` fine-tunes a copy on a few
trials of a new setup. Runs are deterministic on CPU given ``seed`` (and ``threads``); the
global torch RNG and thread count are restored afterwards.

Torch is the ``[ml]`` extra: it is imported when a model is fitted or loaded, never when this
module is.
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace
from typing import Any, ClassVar, Self

import numpy as np
import pandas as pd

from .base import (
    MODEL_NAME,
    WEIGHTS_NPZ,
    WEIGHTS_PT,
    Estimator,
    ModelError,
    Progress,
    load_model,
    register,
    save_model,
)
from .data import Trials, global_features, node_features
from .maml import fine_tune, meta_train, tasks_by_purifier_row

COMPARTMENT_DIR = "compartment"
PREDICT_CHUNK = 256  # trials per forward pass at prediction
TARGET_VERSION = 2  # what the net's output means (2: z = asinh(y / tail_scale)); saved
LINEAR_UNIT = 1e-2  # tail_scale None: the net's output is y / LINEAR_UNIT (order one)
Z_MAX = 12.0  # |z| clip at prediction: sinh(12) 3e-4 is 50 times the 99th-percentile peak
COMP_INPUT_SCALE = 4.0  # the compartment output enters the net as to_z(comp) / this
# Small enough for CI and the unit tests; every model learns something in a second or two.
TINY = {"hidden": 8, "epochs": 4, "batch_size": 16, "support": 4, "query": 4,
        "adapt_steps": 2}


def import_torch() -> Any:
    """The torch module, or a :class:`ModelError` that says how to install it."""
    try:
        import torch
    except ImportError as exc:
        raise ModelError("the neural models need PyTorch, part of the ml extra: "
                         "pip install 'aerosafe-daq[ml]'") from exc
    return torch


def normalized_adjacency(adjacency: np.ndarray) -> np.ndarray:
    """``D^-1/2 (A + I) D^-1/2`` of a (C, C) 0/1 adjacency (Kipf and Welling's GCN)."""
    a = np.asarray(adjacency, dtype=float) + np.eye(len(adjacency))
    d = 1.0 / np.sqrt(a.sum(axis=1))
    return d[:, None] * a * d[None, :]


@functools.cache
def _nets() -> Any:
    """The torch modules, built on first use so that importing this module needs no torch."""
    torch = import_torch()
    nn = torch.nn

    class SequenceNet(nn.Module):
        """LSTM over (N, T, F) step vectors -> (N, C, T)."""

        def __init__(self, n_inputs: int, n_cells: int, hidden: int, layers: int):
            super().__init__()
            self.lstm = nn.LSTM(n_inputs, hidden, num_layers=layers, batch_first=True)
            self.head = nn.Linear(hidden, n_cells)

        def forward(self, x):
            h, _ = self.lstm(x)
            return self.head(h).transpose(1, 2)

    class GraphConvLSTM(nn.Module):
        """LSTM cells on the grid's nodes, (N, T, C, F) -> (N, C, T): every gate is
        ``sigma(X W + A_hat H U + b)``, so each step mixes the neighbours' hidden states.
        Gates in the order input, forget, output (sigmoid), candidate (tanh)."""

        def __init__(self, n_inputs: int, hidden: int, a_hat: np.ndarray):
            super().__init__()
            self.hidden = hidden
            self.w = nn.Linear(n_inputs, 4 * hidden)  # X W + b, for all steps at once
            self.u = nn.Linear(hidden, 4 * hidden, bias=False)
            self.head = nn.Linear(hidden, 1)
            self.register_buffer("a_hat", torch.as_tensor(a_hat, dtype=torch.float32))
            with torch.no_grad():  # forget gate open at the start
                self.w.bias[hidden:2 * hidden].fill_(1.0)

        def forward(self, x):
            n, _, cells, _ = x.shape
            hid = self.hidden
            h = x.new_zeros(n, cells, hid)
            c = x.new_zeros(n, cells, hid)
            out = []
            # unbind, not xw[:, k]: the backward of T slices would write T full-size gradients
            for xw in self.w(x).unbind(dim=1):
                gates = xw + self.u(self.a_hat @ h)
                i, f, o = torch.sigmoid(gates[..., :3 * hid]).chunk(3, dim=-1)
                c = torch.addcmul(f * c, i, torch.tanh(gates[..., 3 * hid:]))
                h = o * torch.tanh(c)
                out.append(h)
            return self.head(torch.stack(out, dim=2)).squeeze(-1)

    for cls in (SequenceNet, GraphConvLSTM):  # importable as neural.<name>, so they pickle
        cls.__module__, cls.__qualname__ = __name__, cls.__name__
    return SimpleNamespace(SequenceNet=SequenceNet, GraphConvLSTM=GraphConvLSTM)


def __getattr__(name: str) -> Any:
    """``SequenceNet`` and ``GraphConvLSTM`` on first access (what unpickling a model asks)."""
    if name in ("SequenceNet", "GraphConvLSTM"):
        return getattr(_nets(), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@contextmanager
def _torch_run(torch: Any, seed: int | None, threads: int | None) -> Iterator[None]:
    """Seeded torch RNG and thread count for one fit or prediction; both restored after."""
    before = torch.get_num_threads()
    with torch.random.fork_rng(devices=[]):
        if seed is not None:
            torch.manual_seed(seed)
        if threads:
            torch.set_num_threads(threads)
        try:
            yield
        finally:
            torch.set_num_threads(before)


def _masked_mse(torch: Any, pred, y, mask):
    """MSE over the points where ``mask`` is set (``y`` is 0 elsewhere)."""
    return ((pred - y) ** 2 * mask).sum() / mask.sum().clamp(min=1.0)


def to_z(y: np.ndarray, scale: float | None) -> np.ndarray:
    """The training target of normalized excess ``y``: ``asinh(y / scale)`` (linear below
    ``scale``, logarithmic above), or ``y / LINEAR_UNIT`` when ``scale`` is None."""
    y = np.asarray(y, dtype=float)
    return np.arcsinh(y / scale) if scale else y / LINEAR_UNIT


def from_z(z: np.ndarray, scale: float | None) -> np.ndarray:
    """Inverse of :func:`to_z`; with a ``scale``, ``z`` is clipped to :data:`Z_MAX` first (no
    overflow of sinh)."""
    z = np.asarray(z, dtype=float)
    return scale * np.sinh(np.clip(z, -Z_MAX, Z_MAX)) if scale else z * LINEAR_UNIT


class NeuralEstimator(Estimator):
    """Training, prediction, adaptation and saving shared by the neural models.

    Hyper-parameters: ``hidden`` LSTM units (per cell in the graph net), ``layers`` (sequence
    models), ``epochs``, ``lr`` and ``batch_size`` (trials) of Adam, ``weight_decay``, ``seed``,
    ``threads`` (torch CPU threads, 1 by default: these small recurrent nets run fastest on one,
    and several threads on a busy machine run them 10-100x slower; None keeps torch's setting),
    ``clip`` (gradient norm); ``hidden``, ``epochs`` and ``batch_size`` left None take the
    model's :attr:`defaults` (``meta_lr`` too). ``tail_scale``: the target's scale (module
    docstring). ``maml`` trains with FOMAML: ``inner_steps`` K and ``inner_lr``
    alpha of the inner loop, ``meta_lr`` beta of the outer Adam, ``support`` and ``query``
    trials per episode. :meth:`adapt` takes ``adapt_steps`` plain steps of size ``inner_lr``
    (more than K: the adaptation keeps improving past the K it was meta-trained for).
    The loss on ``z`` is of order 0.1 to 1, so alpha is the usual 0.01 (the earlier 0.1 was
    tuned for the linear target, about 1e-4). Episodes of 8 + 8 trials give about six outer
    steps per epoch on the corpus' folds (16 + 16 gave three, and the graph net barely moved in
    20 epochs). Inner steps are clipped to ``clip`` like the outer ones.
    """

    uses_compartment: ClassVar[bool] = False
    residual: ClassVar[bool] = False
    graph: ClassVar[bool] = False
    # Defaults of the hyper-parameters given as None, per model (the graph net pays per step).
    defaults: ClassVar[dict[str, Any]] = {"hidden": 64, "epochs": 100, "batch_size": 32,
                                          "meta_lr": 3e-3}

    def __init__(self, *, hidden: int | None = None, layers: int = 1, epochs: int | None = None,
                 lr: float = 3e-3, batch_size: int | None = None, weight_decay: float = 0.0,
                 seed: int = 0, threads: int | None = 1, clip: float = 1.0, maml: bool = False,
                 inner_steps: int = 1, inner_lr: float = 0.01, meta_lr: float | None = None,
                 support: int = 8, query: int = 8, adapt_steps: int = 10,
                 tail_scale: float | None = 3e-4):
        d = self.defaults
        super().__init__(hidden=d["hidden"] if hidden is None else hidden, layers=layers,
                         epochs=d["epochs"] if epochs is None else epochs, lr=lr,
                         batch_size=d["batch_size"] if batch_size is None else batch_size,
                         weight_decay=weight_decay, seed=seed, threads=threads, clip=clip,
                         maml=maml, inner_steps=inner_steps, inner_lr=inner_lr,
                         meta_lr=d["meta_lr"] if meta_lr is None else meta_lr,
                         support=support, query=query,
                         adapt_steps=adapt_steps, tail_scale=tail_scale)

    # -- inputs ------------------------------------------------------------------------------

    def _compartment_out(self, conditions: pd.DataFrame, t_s: np.ndarray) -> np.ndarray | None:
        """The compartment model's (N, C, T) in this model's normalization, or None."""
        if not self.uses_compartment:
            return None
        comp = self.compartment_
        out = np.asarray(comp.simulate(conditions, t_s), dtype=float)
        if comp.norm_ != self.norm_:
            out = self.norm_.apply(comp.norm_.invert(out))
        return out

    def _inputs(self, conditions: pd.DataFrame,
                t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Network input ((N, T, F) or (N, T, C, F) float32) and the residual base (N, C, T),
        both on the net's scale: the compartment output ``comp`` enters as
        ``to_z(comp) / COMP_INPUT_SCALE`` (order one, like the other features; the raw
        normalized excess, mostly about 1e-3, would be all but invisible to the net) and
        the base of a residual model is ``to_z(comp)``."""
        comp = self._compartment_out(conditions, t_s)
        zc = None
        if comp is not None:
            comp = np.nan_to_num(comp, nan=0.0, posinf=0.0, neginf=0.0)
            zc = to_z(comp, self.tail_scale)
            if self.tail_scale:
                zc = np.clip(zc, -Z_MAX, Z_MAX)
        if self.graph:
            x = node_features(conditions, self.grid_, t_s)
            x = np.concatenate([x, zc.transpose(0, 2, 1)[..., None] / COMP_INPUT_SCALE],
                               axis=-1)
        else:
            x = global_features(conditions, self.grid_, t_s)
            if zc is not None:
                x = np.concatenate([x, zc.transpose(0, 2, 1) / COMP_INPUT_SCALE], axis=-1)
        base = zc if self.residual else None
        return x.astype(np.float32), base

    def _build_net(self, n_inputs: int) -> Any:
        """A new network; a residual one starts as its compartment model (a zero head)."""
        nets = _nets()
        if self.graph:
            a_hat = normalized_adjacency(self.grid_.adjacency())
            net = nets.GraphConvLSTM(n_inputs, self.hidden, a_hat)
        else:
            net = nets.SequenceNet(n_inputs, self.grid_.n_cells, self.hidden, self.layers)
        if self.residual:
            import torch

            with torch.no_grad():
                net.head.weight.zero_()
                net.head.bias.zero_()
        return net

    def _loss_fn(self, torch: Any, x: np.ndarray, base: np.ndarray | None,
                 y: np.ndarray) -> Callable:
        """``loss(params, index)``: masked MSE of the net (with ``params`` if given) on trials
        ``index``, on the training target ``to_z(y)``."""
        xt = torch.as_tensor(x)
        ok = np.isfinite(y)
        mask = torch.as_tensor(ok, dtype=torch.float32)
        yt = torch.as_tensor(np.where(ok, to_z(np.where(ok, y, 0.0), self.tail_scale), 0.0),
                             dtype=torch.float32)
        bt = None if base is None else torch.as_tensor(base, dtype=torch.float32)
        net = self.net_

        def loss(params: dict | None, index: np.ndarray):
            idx = torch.as_tensor(index, dtype=torch.long)
            if params is None:
                pred = net(xt[idx])
            else:
                pred = torch.func.functional_call(net, params, (xt[idx],))
            if bt is not None:
                pred = pred + bt[idx]
            return _masked_mse(torch, pred, yt[idx], mask[idx])

        return loss

    # -- the estimator contract --------------------------------------------------------------

    def fit(self, trials: Trials, *, progress: Progress | None = None) -> Self:
        """Learn the weights (and, for a hybrid without ``compartment=``, its compartment)."""
        torch = import_torch()
        self._remember(trials)
        if self.uses_compartment:
            self.compartment_ = self._fitted_compartment(trials)
        x, base = self._inputs(trials.conditions, self.t_s_)
        with _torch_run(torch, self.seed, self.threads):
            self.net_ = self._build_net(x.shape[-1])
            loss = self._loss_fn(torch, x, base, trials.y)
            if self.maml:
                self.loss_history_ = meta_train(
                    self.net_, loss, tasks_by_purifier_row(trials.conditions),
                    epochs=self.epochs, inner_steps=self.inner_steps, inner_lr=self.inner_lr,
                    meta_lr=self.meta_lr, support=self.support, query=self.query,
                    seed=self.seed, clip=self.clip, progress=progress)
            else:
                self.loss_history_ = self._train(torch, loss, len(trials), progress)
        self.net_.eval()
        return self

    def _train(self, torch: Any, loss: Callable, n_trials: int,
               progress: Progress | None) -> list[float]:
        """Plain mini-batch Adam; the mean batch loss of each epoch."""
        optimizer = torch.optim.Adam(self.net_.parameters(), lr=self.lr,
                                     weight_decay=self.weight_decay)
        rng = np.random.default_rng(self.seed)
        history = []
        for epoch in range(self.epochs):
            order = rng.permutation(n_trials)
            total = 0.0
            for start in range(0, n_trials, self.batch_size):
                index = order[start:start + self.batch_size]
                value = loss(None, index)
                optimizer.zero_grad()
                value.backward()
                if self.clip:
                    torch.nn.utils.clip_grad_norm_(self.net_.parameters(), self.clip)
                optimizer.step()
                total += float(value.detach()) * len(index)
            history.append(total / n_trials)
            if progress is not None:
                progress(epoch + 1, self.epochs,
                         f"{self.name} epoch {epoch + 1}/{self.epochs}: loss {history[-1]:.4g}")
        return history

    def predict(self, conditions: pd.DataFrame, t_s: np.ndarray | None = None) -> np.ndarray:
        """Normalized excess of every cell, (N, C, T), for the trials in ``conditions``."""
        self._check_fitted()
        torch = import_torch()
        t_s = self.t_s_ if t_s is None else np.asarray(t_s, dtype=float)
        x, base = self._inputs(conditions, t_s)
        parts = []
        with _torch_run(torch, None, self.threads), torch.no_grad():
            for start in range(0, len(x), PREDICT_CHUNK):
                parts.append(self.net_(torch.as_tensor(x[start:start + PREDICT_CHUNK])))
        z = (torch.cat(parts).double().numpy() if parts
             else np.zeros((0, self.grid_.n_cells, len(t_s))))
        return from_z(z if base is None else z + base, self.tail_scale)

    def adapt(self, trials: Trials, *, steps: int | None = None) -> Self:
        """A copy fine-tuned on ``trials`` (the k shots of a new setup): ``steps`` (default
        ``adapt_steps``) plain gradient steps of size ``inner_lr`` on all of them at once; the
        compartment model is kept as it is. Zero-shot is the model without this."""
        self._check_fitted()
        torch = import_torch()
        self.grid_.check_matches(trials.grid, what="adaptation data")
        if len(trials) == 0:
            raise ModelError("adapt needs at least one trial (the shots); got none")
        adapted = copy.deepcopy(self)
        x, base = adapted._inputs(trials.conditions, np.asarray(trials.t_s, dtype=float))
        y = trials.y
        if trials.norm != self.norm_:  # the shots were loaded with their own normalization
            y = self.norm_.apply(trials.norm.invert(y))
        with _torch_run(torch, self.seed, self.threads):
            adapted.net_.train()
            loss = adapted._loss_fn(torch, x, base, y)
            fine_tune(adapted.net_, loss, np.arange(len(trials)),
                      steps=self.adapt_steps if steps is None else steps, lr=self.inner_lr,
                      clip=self.clip)
            adapted.net_.eval()
        return adapted

    def _check_fitted(self) -> None:
        if not hasattr(self, "net_"):
            raise ModelError(f"model {self.name!r} is not fitted: call fit(trials) first")

    # -- saving ------------------------------------------------------------------------------

    def _state(self) -> dict[str, Any]:
        return {"net": self.net_.state_dict(), "n_inputs": self._n_inputs(),
                "target_version": TARGET_VERSION,
                "loss_history": np.asarray(self.loss_history_, dtype=float)}

    def _files(self) -> tuple[str, ...]:
        nested = (f"{COMPARTMENT_DIR}/{MODEL_NAME}",) if self.uses_compartment else ()
        return (WEIGHTS_NPZ, WEIGHTS_PT, *nested)

    def _save(self, run_dir: Path) -> None:
        """weights.pt, weights.npz (sizes, loss history) and, for a hybrid, its compartment
        model in ``compartment/`` (its model.json's sha256 recorded in ours)."""
        super()._save(run_dir)
        if self.uses_compartment:
            save_model(self.compartment_, Path(run_dir) / COMPARTMENT_DIR)

    def _load_state(self, run_dir: Path, state: dict[str, Any]) -> None:
        if "net" not in state:
            raise ModelError(f"{run_dir}: no {WEIGHTS_PT} with the network's weights")
        if int(state.get("target_version", 1)) != TARGET_VERSION:
            raise ModelError(f"{run_dir}: saved by an older version whose network predicts "
                             "another target; train the model again")
        if self.uses_compartment:
            self.compartment_ = load_model(Path(run_dir) / COMPARTMENT_DIR, grid=self.grid_)
        with _torch_run(import_torch(), self.seed, self.threads):
            self.net_ = self._build_net(int(state["n_inputs"]))
        self.net_.load_state_dict(state["net"])
        self.net_.eval()
        self.loss_history_ = [float(v) for v in state.get("loss_history", [])]

    def _n_inputs(self) -> int:
        return self.net_.w.in_features if self.graph else self.net_.lstm.input_size


class _Hybrid(NeuralEstimator):
    """A neural model fed (and, if residual, corrected towards) the compartment model.

    ``compartment``: a fitted :class:`CompartmentModel` to use as it is; None fits one on the
    training trials with the purifier off.
    """

    uses_compartment = True

    def __init__(self, *, compartment: Any = None, **hyper: Any):
        super().__init__(**hyper)
        self.compartment = compartment  # not a saved parameter: saved as compartment/

    def _fitted_compartment(self, trials: Trials) -> Any:
        if self.compartment is not None:
            if not hasattr(self.compartment, "grid_"):
                raise ModelError(f"{self.name}: the compartment= model is not fitted")
            self.compartment.grid_.check_matches(trials.grid, what="training data")
            return self.compartment
        from .compartment import CompartmentModel

        off = np.flatnonzero(trials.conditions["purifier_fan"].to_numpy(dtype=int) == 0)
        if len(off) == 0:
            raise ModelError(f"{self.name} fits its compartment model on trials with the "
                             "purifier off and the training data has none; pass compartment=")
        return CompartmentModel().fit(trials.subset(off))


@register
class LSTMModel(NeuralEstimator):
    """The LSTM baseline: conditions and time encoding only, no physics."""

    name = "lstm"


@register
class CompLSTM(_Hybrid):
    """Comp-LSTM: an LSTM over the conditions and the compartment output of all cells."""

    name = "comp-lstm"


@register
class CompLSTMRes(CompLSTM):
    """Comp-LSTM-Res: the LSTM predicts the compartment model's error."""

    name = "comp-lstm-res"
    residual = True


@register
class CompGCLSTM(_Hybrid):
    """Comp-GC-LSTM: a graph-convolution LSTM over the cells, fed the compartment output."""

    name = "comp-gc-lstm"
    graph = True
    defaults = {"hidden": 16, "epochs": 30, "batch_size": 32, "meta_lr": 1e-2}


@register
class CompGCLSTMRes(CompGCLSTM):
    """Comp-GC-LSTM-Res: the GC-LSTM predicts the compartment model's error."""

    name = "comp-gc-lstm-res"
    residual = True
