"""First-order MAML (FOMAML) for the neural models, in plain PyTorch (REFERENCE.md section 8).

Meta-training follows the paper: the training trials fall into *tasks* by the purifier's row
(purifier off, row 0, row 1, row 2; :func:`tasks_by_purifier_row`). Each round draws one
*episode* per task, a support set and a disjoint query set of that task's trials; a copy of the
weights takes ``inner_steps`` (K) plain gradient steps of size ``inner_lr`` (alpha) on the
support loss, and the query loss's gradient at the adapted weights (the first-order
approximation: the Hessian term is dropped) is averaged over the round's tasks and applied to
the shared weights by Adam with learning rate ``meta_lr`` (beta). Adam in the outer loop in place
of the plain ``theta - beta * sum(grad)`` step of the reference is the usual choice; it makes
beta insensitive to the loss's scale.

:func:`fine_tune` is the adaptation to a new setup: the same K plain steps of size alpha, on the
few trials (shots) given.

Both take ``loss_on(params, index)``: the loss of the model run with the weights ``params``
(a name -> tensor dict, as ``torch.func.functional_call`` takes) on the training trials at
``index``. The caller owns the data; this module only walks the episodes.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pandas as pd

from .base import ModelError

PURIFIER_OFF = "purifier off"
MIN_TASK_TRIALS = 2  # a task needs at least one support and one query trial


def tasks_by_purifier_row(conditions: pd.DataFrame) -> dict[str, np.ndarray]:
    """Trial indices of each meta-learning task: ``"purifier off"``, ``"purifier row 0"``, ...

    Tasks with fewer than two trials are left out (they cannot give a support and a query set).
    """
    rows = conditions["purifier_row"].to_numpy(dtype=int)
    tasks: dict[str, np.ndarray] = {}
    for row in sorted(set(rows.tolist())):
        index = np.flatnonzero(rows == row)
        if len(index) >= MIN_TASK_TRIALS:
            tasks[PURIFIER_OFF if row < 0 else f"purifier row {row}"] = index
    return tasks


def _inner_loop(torch: Any, params: dict, loss_on: Callable, index: np.ndarray,
                steps: int, lr: float, clip: float | None) -> dict:
    """K plain gradient steps from ``params`` (the step's norm clipped to ``lr * clip``);
    returns detached leaf tensors: first order, no graph through the steps."""
    fast = {name: p.detach().clone().requires_grad_(True) for name, p in params.items()}
    for _ in range(steps):
        loss = loss_on(fast, index)
        grads = torch.autograd.grad(loss, list(fast.values()), allow_unused=True)
        grads = [torch.zeros_like(p) if g is None else g
                 for p, g in zip(fast.values(), grads, strict=True)]
        if clip:
            norm = float(torch.linalg.vector_norm(torch.stack(
                [torch.linalg.vector_norm(g) for g in grads])))
            if norm > clip:
                grads = [g * (clip / norm) for g in grads]
        fast = {name: (p - lr * g).detach().requires_grad_(True)
                for (name, p), g in zip(fast.items(), grads, strict=True)}
    return fast


def _split(index: np.ndarray, support: int, query: int) -> tuple[np.ndarray, np.ndarray]:
    """Support and query of one episode from a shuffled task, ``support + query`` at most."""
    if len(index) < support + query:
        n_support = max(1, min(support, len(index) // 2))
        return index[:n_support], index[n_support:n_support + query]
    return index[:support], index[support:support + query]


def meta_train(net: Any, loss_on: Callable, tasks: dict[str, np.ndarray], *, epochs: int,
               inner_steps: int, inner_lr: float, meta_lr: float, support: int, query: int,
               seed: int, clip: float | None = 1.0,
               progress: Callable[[int, int, str], None] | None = None) -> list[float]:
    """FOMAML over ``tasks`` (name -> trial indices) for ``epochs``; updates ``net`` in place.

    An epoch is as many rounds (one episode per task each) as it takes to draw about every
    training trial once. Returns the mean query loss of each epoch.
    """
    import torch

    if not tasks:
        raise ModelError("meta-training needs a task with at least 2 trials; got none")
    rng = np.random.default_rng(seed)
    names = list(tasks)
    n_trials = sum(len(v) for v in tasks.values())
    rounds = max(1, math.ceil(n_trials / (len(names) * (support + query))))
    optimizer = torch.optim.Adam(net.parameters(), lr=meta_lr)
    params = dict(net.named_parameters())
    history = []
    for epoch in range(epochs):
        losses = []
        for _ in range(rounds):
            for p in params.values():
                p.grad = torch.zeros_like(p)
            for name in names:
                support_idx, query_idx = _split(rng.permutation(tasks[name]), support, query)
                fast = _inner_loop(torch, params, loss_on, support_idx, inner_steps, inner_lr,
                                   clip)
                loss = loss_on(fast, query_idx)
                grads = torch.autograd.grad(loss, list(fast.values()), allow_unused=True)
                for p, g in zip(params.values(), grads, strict=True):
                    if g is not None:
                        p.grad.add_(g, alpha=1.0 / len(names))
                losses.append(float(loss.detach()))
            if clip:
                torch.nn.utils.clip_grad_norm_(net.parameters(), clip)
            optimizer.step()
        history.append(float(np.mean(losses)))
        if progress is not None:
            progress(epoch + 1, epochs, f"meta epoch {epoch + 1}/{epochs}: "
                                        f"query loss {history[-1]:.4g}")
    return history


def fine_tune(net: Any, loss_on: Callable, index: np.ndarray, *, steps: int,
              lr: float, clip: float | None = 1.0) -> None:
    """Adapt ``net`` in place: ``steps`` plain gradient steps of size ``lr`` on the trials at
    ``index`` (the inner loop of meta-training, on the k shots of a new setup)."""
    import torch

    params = dict(net.named_parameters())
    fast = _inner_loop(torch, params, loss_on, index, steps, lr, clip)
    with torch.no_grad():
        for name, p in params.items():
            p.copy_(fast[name])
