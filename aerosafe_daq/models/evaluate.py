"""Five-fold cross-validation of the model zoo (the paper's Table II) and the adaptation study
(Table III).

:func:`cross_validate` splits the trials into ``folds`` seeded folds *by trial* (all nine cells
and every time of a trial stay together), fits each named model on the other folds and scores
it on the held-out one with :func:`~aerosafe_daq.models.metrics.scores` (MAE, MSE, Pearson rho
on normalized concentration, MRTE in seconds). One :class:`CompartmentModel` is fitted per fold,
scored as ``compartment`` and handed to every hybrid as ``compartment=``; a model's row is the
mean over the folds, with the spread (standard deviation over folds) beside it.

:func:`adaptation` trains on the *reference* setup only (``conditions.setup``; by default the
most common one) and scores each changed setup: furniture added (``layout``), the AC moved
(``ac_location``), its fan speed changed (``ac_fan``). Zero-shot scores every trial of the
setup; k-shot adapts a copy of the model (:meth:`Estimator.adapt`) on k trials drawn from the
setup and scores the rest, averaged over ``repeats`` draws. A row per change is the mean over
the setups that make that change.

``config="tiny"`` shrinks every model (a few epochs, small networks, short fits) so that the
whole zoo runs in CI in seconds; ``"default"`` is the models' own defaults.
"""

from __future__ import annotations

import copy
import inspect
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

import numpy as np

from .base import REGISTRY, Estimator, ModelError, Progress, _load_all, make
from .data import Trials
from .metrics import scores

TRIVIAL = ("mean", "condition-mean")
"""The trivial predictors (:mod:`.trivial`) every model is judged against."""
NEURAL = ("lstm", "comp-lstm", "comp-lstm-res", "comp-gc-lstm", "comp-gc-lstm-res")
MODEL_NAMES = (*TRIVIAL, "compartment", "svr", "dtr", "gbr", *NEURAL)
"""The zoo: the trivial rows, then the paper's Table II in its order."""

METRICS = ("mae", "mse", "rho", "mrte_s")

LAYOUT = {  # (Base, ML module) as the paper's Table II names them
    "mean": ("Trivial", "mean curve"), "condition-mean": ("Trivial", "condition mean"),
    "compartment": ("Multi-compartment", "-"),
    "svr": ("-", "SVR"), "dtr": ("-", "DTR"), "gbr": ("-", "GBR"), "lstm": ("-", "LSTM"),
    "comp-lstm": ("Multi-compartment", "LSTM"), "comp-lstm-res": ("Multi-compartment", "LSTM"),
    "comp-gc-lstm": ("Multi-compartment", "GC-LSTM"),
    "comp-gc-lstm-res": ("Multi-compartment", "GC-LSTM"),
}

_TINY_NET = {"epochs": 2, "hidden": 8, "support": 4, "query": 4}
CONFIGS: dict[str, dict[str, dict[str, Any]]] = {
    "default": {},
    "tiny": {
        "compartment": {"maxiter": 3, "popsize": 4, "polish": False},
        "svr": {"max_samples": 400},
        "dtr": {"max_depth": 6},
        "gbr": {"max_iter": 15},
        **{name: dict(_TINY_NET) for name in NEURAL},
    },
}
"""Hyper-parameters by configuration and model name; a model not named takes its defaults."""

CHANGES = (("layout", "(+)Furniture"), ("ac_location", "AC location"),
           ("ac_fan", "AC fan speed"))
"""What the adaptation study changes: the condition column and the paper's label for it."""


def model_names(spec: str | Iterable[str]) -> list[str]:
    """``"all"``, ``"a,b"`` or a list, checked against the registry; raises ModelError naming
    the known models for an unknown one."""
    _load_all()
    names = list(MODEL_NAMES) if spec == "all" else (
        [s.strip() for s in spec.split(",") if s.strip()] if isinstance(spec, str)
        else list(spec))
    known = [n for n in MODEL_NAMES if n in REGISTRY]
    known += sorted(set(REGISTRY) - set(known))
    for name in names:
        if name not in REGISTRY:
            raise ModelError(f"unknown model {name!r}; choose one of {', '.join(known)}")
    if not names:
        raise ModelError(f"no model named; choose from {', '.join(known)} or all")
    return names


def check_extra(names: Iterable[str]) -> None:
    """Raise ModelError, saying how to install it, when a model's ``[ml]`` library is missing
    (checked before the data loads and the models fit, not after)."""
    from importlib import import_module

    for name in names:
        module = "sklearn" if name in ("svr", "dtr", "gbr") else (
            "torch" if name in NEURAL else None)
        if module is None:
            continue
        try:
            import_module(module)
        except ImportError:
            label = "scikit-learn" if module == "sklearn" else module
            raise ModelError(f"model {name!r} needs {label}, part of the ml extra: "
                             "pip install 'aerosafe-daq[ml]'") from None


def residual(name: str) -> bool:
    """Whether the model predicts the compartment model's error (the ``-res`` hybrids)."""
    return name.endswith("-res")


def build(name: str, config: str = "default", **extra: Any) -> Estimator:
    """A new model from the configuration's hyper-parameters; ``extra`` (``maml=``,
    ``compartment=``, ``seed=``) reaches only the models whose ``__init__`` takes it."""
    check_config(config)
    _load_all()
    if name not in REGISTRY:
        model_names([name])
    accepted = _accepted(REGISTRY[name])
    hyper = dict(CONFIGS[config].get(name, {}))
    hyper.update({k: v for k, v in extra.items() if accepted is None or k in accepted})
    return make(name, **hyper)


def _accepted(cls: type[Estimator]) -> set[str] | None:
    """The keyword names ``cls.__init__`` takes, following ``**hyper`` up to the parent
    classes; None when the chain ends in a bare ``**kwargs`` (the base Estimator)."""
    names: set[str] = set()
    for klass in cls.__mro__:
        if "__init__" not in vars(klass):
            continue
        if klass is Estimator:
            return None
        params = list(inspect.signature(vars(klass)["__init__"]).parameters.values())[1:]
        names |= {p.name for p in params if p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL)}
        if not any(p.kind is p.VAR_KEYWORD for p in params):
            return names
    return None


def takes(name: str, key: str) -> bool:
    """Whether model ``name``'s ``__init__`` takes the hyper-parameter ``key``."""
    accepted = _accepted(REGISTRY[name])
    return accepted is not None and key in accepted


def check_config(config: str) -> None:
    """Raise ModelError for a configuration that is not in :data:`CONFIGS`."""
    if config not in CONFIGS:
        raise ModelError(f"unknown configuration {config!r}; use one of {', '.join(CONFIGS)}")


def fold_indices(n_trials: int, folds: int, seed: int = 0) -> list[np.ndarray]:
    """Held-out trial indices of each fold: a seeded permutation cut into ``folds`` parts."""
    if folds < 2:
        raise ModelError(f"--folds {folds}: cross-validation needs at least 2 folds")
    if n_trials < folds:
        raise ModelError(f"{n_trials} trial(s) cannot make {folds} folds; use fewer folds "
                         "or more data")
    order = np.random.default_rng(seed).permutation(n_trials)
    return [np.sort(part) for part in np.array_split(order, folds)]


def cross_validate(trials: Trials, names: Sequence[str] | str = "all", folds: int = 5,
                   seed: int = 0, *, maml: bool = True, config: str = "default",
                   progress: Progress | None = None) -> list[dict[str, Any]]:
    """Table II: one dict per model, ``{model, residual, mae, mse, rho, mrte_s}`` (means over
    the folds) with ``<metric>_std`` (spread over folds), ``fit_s`` (seconds fitting, all
    folds) and ``folds`` (each fold's scores).

    ``maml`` trains the hybrids (the ``comp-*`` models) with first-order MAML, as the paper's
    Table II does; the LSTM baseline is trained plainly.
    """
    names = model_names(names)
    parts = fold_indices(len(trials), folds, seed)
    need_comp = any(n == "compartment" or takes(n, "compartment") for n in names)
    total = folds * (len(names) + (need_comp and "compartment" not in names))
    done = 0
    per_fold: dict[str, list[dict[str, float]]] = {n: [] for n in names}
    fit_s = dict.fromkeys(names, 0.0)
    for f, test_idx in enumerate(parts):
        train = trials.subset(np.setdiff1d(np.arange(len(trials)), test_idx))
        test = trials.subset(test_idx)
        tell = _teller(progress, f, folds)
        comp = None
        if need_comp:
            tell(done, total, "compartment")
            start = time.perf_counter()
            comp = build("compartment", config, seed=seed).fit(train)
            if "compartment" in names:
                fit_s["compartment"] += time.perf_counter() - start
                per_fold["compartment"].append(_score(test, comp))
            done += 1
        for name in names:
            if name == "compartment":
                continue
            tell(done, total, name)
            start = time.perf_counter()
            est = build(name, config, seed=seed, compartment=comp,
                        maml=maml and name.startswith("comp-")).fit(train)
            fit_s[name] += time.perf_counter() - start
            per_fold[name].append(_score(test, est))
            done += 1
    if progress:
        progress(total, total, "done")
    return [_summary(name, per_fold[name], fit_s=round(fit_s[name], 2)) for name in names]


def train(name: str, trials: Trials, *, config: str = "default", seed: int = 0,
          maml: bool = False, progress: Progress | None = None) -> Estimator:
    """One model fitted on every trial (``aerosafe train``); a hybrid gets a compartment model
    of the same configuration fitted first."""
    extra: dict[str, Any] = {"seed": seed, "maml": maml}
    if takes(name, "compartment"):
        tell = (lambda d, t, text: progress(d, t, f"compartment: {text}")) if progress else None
        extra["compartment"] = build("compartment", config, seed=seed).fit(trials,
                                                                          progress=tell)
    return build(name, config, **extra).fit(trials, progress=progress)


def _teller(progress: Progress | None, fold: int, folds: int) -> Callable[[int, int, str], None]:
    def tell(done: int, total: int, name: str) -> None:
        if progress:
            progress(done, total, f"fold {fold + 1}/{folds}: {name}")
    return tell


def _score(trials: Trials, est: Estimator) -> dict[str, float]:
    pred = est.predict(trials.conditions, trials.t_s)
    return {k: float(v) for k, v in scores(trials, pred).items()}


def _summary(name: str, runs: list[dict[str, float]], **extra: Any) -> dict[str, Any]:
    row: dict[str, Any] = {"model": name, "residual": residual(name)}
    for m in METRICS:
        values = np.array([r[m] for r in runs], dtype=float)
        row[m] = float(np.nanmean(values)) if np.isfinite(values).any() else float("nan")
    for m in METRICS:
        values = np.array([r[m] for r in runs], dtype=float)
        row[f"{m}_std"] = float(np.nanstd(values)) if np.isfinite(values).sum() > 1 else 0.0
    row.update(extra)
    row["folds"] = runs
    return row


def reference_setup(trials: Trials) -> str:
    """The most common ``setup`` of the trials (ties: the first in sorted order)."""
    counts = trials.conditions["setup"].value_counts()
    return str(sorted(counts[counts == counts.max()].index)[0])


def change_of(trials: Trials, setup: str, reference: str) -> str:
    """The paper's label for what ``setup`` changes from ``reference`` ("AC location", ...);
    several changes are joined with " + "."""
    conditions = trials.conditions
    ref = conditions[conditions["setup"] == reference].iloc[0]
    row = conditions[conditions["setup"] == setup].iloc[0]
    changed = [label for column, label in CHANGES if row[column] != ref[column]]
    return " + ".join(changed) or "other"


def adaptation(trials: Trials, names: Sequence[str] | str = ("comp-gc-lstm-res",),
               shots: Sequence[int] = (0, 2), *, reference: str | None = None,
               holdout: float = 0.2, repeats: int = 3, seed: int = 0, maml: bool = True,
               config: str = "default", progress: Progress | None = None
               ) -> list[dict[str, Any]]:
    """Table III: per model, a reference row (``change`` "-": scored on ``holdout`` of the
    reference trials, held out of training) and one row per change and k in ``shots``:
    ``{model, change, setups, k_shot, mae, mse, rho, mrte_s, n_trials}``.

    The model trains (with MAML where it can) on the rest of the reference trials. A model
    that cannot adapt (the compartment model and the scikit-learn baselines) gets only its
    zero-shot rows. A setup with no more than k trials gets no k-shot score.
    """
    names = model_names(names)
    conditions = trials.conditions
    reference = reference or reference_setup(trials)
    setups = sorted(set(conditions["setup"]))
    if reference not in setups:
        raise ModelError(f"reference setup {reference!r} is not in the data; its setups: "
                         f"{', '.join(setups)}")
    changed = [s for s in setups if s != reference]
    if not changed:
        raise ModelError(f"the data holds only the setup {reference!r}; adaptation needs "
                         "trials of a changed setup too (protocols/adaptation.yaml)")
    rng = np.random.default_rng(seed)
    ref_idx = np.flatnonzero((conditions["setup"] == reference).to_numpy())
    n_hold = max(1, round(holdout * len(ref_idx))) if holdout > 0 else 0
    hold = np.sort(rng.permutation(ref_idx)[:n_hold])
    train = trials.subset(np.setdiff1d(ref_idx, hold))
    groups = {s: np.flatnonzero((conditions["setup"] == s).to_numpy()) for s in changed}
    by_change: dict[str, list[str]] = {}
    for s in changed:
        by_change.setdefault(change_of(trials, s, reference), []).append(s)
    order = [label for _, label in CHANGES]  # the paper's order, then combined changes
    by_change = dict(sorted(by_change.items(), key=lambda kv: (
        order.index(kv[0]) if kv[0] in order else len(order), kv[0])))
    total, done = len(names), 0
    need_comp = any(n == "compartment" or takes(n, "compartment") for n in names)
    comp = build("compartment", config, seed=seed).fit(train) if need_comp else None
    rows: list[dict[str, Any]] = []
    for name in names:
        if progress:
            progress(done, total, f"{name}: training on {reference}")
        est = comp if name == "compartment" else build(
            name, config, seed=seed, compartment=comp, maml=maml).fit(train)
        can_adapt = type(est).adapt is not Estimator.adapt
        if len(hold):
            held = trials.subset(hold)
            rows.append({"model": name, "change": "-", "setups": [reference], "k_shot": None,
                         **_score(held, est), "n_trials": len(hold)})
        for change, members in by_change.items():
            for k in shots:
                if k > 0 and not can_adapt:
                    continue
                runs, n_scored = [], 0
                for s in members:
                    got = _adapted_scores(trials, groups[s], est, k, repeats, rng)
                    runs += got
                    n_scored += len(groups[s]) - k if got else 0
                if runs:
                    row = _summary(name, runs)
                    rows.append({"model": name, "change": change, "setups": members,
                                 "k_shot": k, **{m: row[m] for m in METRICS},
                                 "n_trials": n_scored})
        done += 1
    if progress:
        progress(total, total, "done")
    return rows


def _adapted_scores(trials: Trials, index: np.ndarray, est: Estimator, k: int, repeats: int,
                    rng: np.random.Generator) -> list[dict[str, float]]:
    """Scores of ``est`` on the setup's trials at ``index``: zero-shot on all of them (k 0),
    else after adapting a copy on k drawn trials, on the others, once per repeat (the mean of
    the repeats is one setup's score)."""
    if k == 0:
        return [_score(trials.subset(index), est)]
    if len(index) <= k:
        return []
    runs = []
    for _ in range(max(1, repeats)):
        order = rng.permutation(index)
        shots, rest = np.sort(order[:k]), np.sort(order[k:])
        tuned = copy.deepcopy(est).adapt(trials.subset(shots))
        runs.append(_score(trials.subset(rest), tuned))
    mean = {m: float(np.nanmean([r[m] for r in runs])) for m in METRICS}
    return [mean]


# ---- the tables as the paper lays them out --------------------------------------------------
TABLE2_HEADER = ("Base", "ML module", "Residual", "MAE", "MSE", "rho", "MRTE s")
TABLE3_HEADER = ("Model", "Change in setup", "k-shot", "MAE", "MSE", "rho", "MRTE s")
DISPLAY = {"mean": "Mean curve", "condition-mean": "Condition mean",
           "compartment": "Multi-compartment", "svr": "SVR", "dtr": "DTR", "gbr": "GBR",
           "lstm": "LSTM", "comp-lstm": "Comp-LSTM", "comp-lstm-res": "Comp-LSTM-Res",
           "comp-gc-lstm": "Comp-GC-LSTM", "comp-gc-lstm-res": "Comp-GC-LSTM-Res"}


def fmt(value: Any, digits: int, *, significant: bool = False) -> str:
    """A score for a table: ``digits`` decimals (or significant digits), "-" when missing."""
    if value is None or not np.isfinite(value):
        return "-"
    if significant and value != 0 and abs(value) < 10 ** -(digits - 1):
        return f"{value:.{digits}g}"
    return f"{value:.{digits}f}"


def _metric_cells(row: dict[str, Any]) -> list[str]:
    """MAE and MSE to 3 decimals as the paper prints them (3 significant digits when smaller),
    rho to 3 decimals, MRTE to 0.1 s; each with ``± sd`` over the folds when the row has it
    (``<metric>_std``)."""
    cells = []
    for metric, digits, significant in (("mae", 3, True), ("mse", 3, True), ("rho", 3, False),
                                        ("mrte_s", 1, False)):
        cell = fmt(row[metric], digits, significant=significant)
        spread = row.get(f"{metric}_std")
        if spread is not None and np.isfinite(spread) and spread > 0 and cell != "-":
            cell += f" ± {fmt(spread, digits, significant=significant)}"
        cells.append(cell)
    return cells


def table2_cells(result: dict[str, Any]) -> list[str]:
    """One :func:`cross_validate` result as the cells of a Table II row."""
    base, module = LAYOUT.get(result["model"], ("-", result["model"]))
    return [base, module, "yes" if result["residual"] else "-", *_metric_cells(result)]


def table3_cells(row: dict[str, Any]) -> list[str]:
    """One :func:`adaptation` row as the cells of a Table III row."""
    k = "-" if row["k_shot"] is None else str(row["k_shot"])
    return [DISPLAY.get(row["model"], row["model"]), row["change"], k, *_metric_cells(row)]


def markdown(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    """A GitHub Markdown table."""
    lines = ["| " + " | ".join(header) + " |",
             "|" + "|".join("---" if i < 3 else "---:" for i in range(len(header))) + "|"]
    lines += ["| " + " | ".join(cells) + " |" for cells in rows]
    return "\n".join(lines) + "\n"


def write_results(rows: list[dict[str, Any]], out_dir: Any, stem: str, text: str,
                  meta: dict[str, Any] | None = None) -> list[Any]:
    """``stem``.md (``text``), ``stem``.csv (one line per row, no per-fold detail) and
    ``stem``.json (every row with its folds, and ``meta``) in ``out_dir``."""
    import json
    from pathlib import Path

    import pandas as pd

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md, csv, js = (out / f"{stem}.{ext}" for ext in ("md", "csv", "json"))
    md.write_text(text)
    flat = [{k: (";".join(v) if isinstance(v, list) and k == "setups" else v)
             for k, v in r.items() if k != "folds"} for r in rows]
    pd.DataFrame(flat).to_csv(csv, index=False)
    js.write_text(json.dumps(plain({**(meta or {}), "results": rows}), indent=2) + "\n")
    return [md, csv, js]


def plain(value: Any) -> Any:
    """``value`` made JSON-safe: NaN and infinity become None, numpy scalars Python ones."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value
