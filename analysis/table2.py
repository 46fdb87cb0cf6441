"""Our Table II on the sim corpus, beside the paper's: five-fold cross-validation of the zoo.

    .venv/bin/python analysis/table2.py                 # cross-validate on corpus/ (minutes)
    .venv/bin/python analysis/table2.py --from FILE     # draw a saved run: the JSON of
        # benchmarks/bench_models.py --out, or table2.json of aerosafe evaluate models --out

Writes ``analysis/results/table2.md`` (every model's MAE, MSE, rho and MRTE, ours and the
paper's, and how the issue's targets came out) and ``analysis/results/table2.png`` (MRTE and
rho per model, ours against the paper's), plus ``table2.json`` with the full results.

Our MAE and MSE are on our normalization (excess over the 99th percentile of the trials'
peaks, :class:`aerosafe_daq.models.data.Normalization`); the paper does not state its scale,
so compare those two columns by their ordering, not their size. rho and MRTE (seconds) are
scale-free.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aerosafe_daq.models import evaluate as ev  # noqa: E402

RESULTS = ROOT / "analysis" / "results"
PAPER = {  # the paper's Table II: MAE, MSE, rho, MRTE s (hybrids trained with MAML)
    "compartment": (0.090, 0.039, 0.487, 181.950),
    "svr": (0.111, 0.024, 0.812, 353.26),
    "dtr": (0.078, 0.019, 0.820, 270.55),
    "gbr": (0.071, 0.019, 0.831, 216.249),
    "lstm": (0.143, 0.055, 0.021, 479.783),
    "comp-lstm": (0.066, 0.017, 0.843, 92.325),
    "comp-lstm-res": (0.062, 0.017, 0.846, 79.365),
    "comp-gc-lstm": (0.057, 0.015, 0.870, 75.663),
    "comp-gc-lstm-res": (0.061, 0.016, 0.850, 34.191),
}
PAPER_BEST_MRTE_S = 34.191
HYBRIDS = ("comp-lstm", "comp-lstm-res", "comp-gc-lstm", "comp-gc-lstm-res")
BASELINES = ("svr", "dtr", "gbr", "lstm")
TRIVIAL = ev.TRIVIAL
FOG_SESSIONS = ("grid-sweep", "adaptation")
"""The corpus sessions of Table II: the fog ones (risk-sweep's respiratory aerosol is another
physics that no condition column tells the models about)."""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, nargs="+",
                        default=[ROOT / "corpus" / name for name in FOG_SESSIONS])
    parser.add_argument("--models", default="all")
    parser.add_argument("--from", dest="saved", type=Path, default=None,
                        help="Draw the results in this JSON instead of cross-validating.")
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--config", default="default")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.saved:
        doc = json.loads(args.saved.read_text())
    else:
        from aerosafe_daq.models import load_trials

        trials = load_trials(args.data)
        start = time.perf_counter()
        results = ev.cross_validate(trials, args.models, args.folds, args.seed,
                                    config=args.config,
                                    progress=lambda d, t, s: print(f"{d}/{t} {s}",
                                                                   file=sys.stderr))
        doc = {"n_trials": len(trials), "folds": args.folds, "config": args.config,
               "seed": args.seed, "evaluate_s": round(time.perf_counter() - start, 1),
               "sessions": sorted(set(trials.conditions["session"])), "results": results}
    if "repeat_floor" not in doc and all(p.exists() for p in args.data):
        from aerosafe_daq.models import load_trials

        doc["repeat_floor"] = repeat_floor(load_trials(args.data))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table2.json").write_text(json.dumps(ev.plain(doc), indent=2) + "\n")
    (args.out / "table2.md").write_text(markdown(doc))
    draw(doc["results"], args.out / "table2.png")
    print(f"wrote {args.out / 'table2.md'}, {args.out / 'table2.png'}")


def repeat_floor(trials) -> dict:
    """The MRTE of predicting each repeated trial by the mean curve of its other repeats (the
    same conditions in every :data:`~aerosafe_daq.models.trivial.LEVELS` key): what the
    run-to-run spread leaves to a model that knew each condition's mean curve from as many
    repeats. Empty when the data repeat no condition."""
    import numpy as np

    from aerosafe_daq.models import make, scores
    from aerosafe_daq.models.trivial import condition_keys

    groups: dict[tuple, list[int]] = {}
    for i, key in enumerate(map(tuple, condition_keys(trials.conditions))):
        groups.setdefault(key, []).append(i)
    errors = []
    for members in groups.values():
        for i in members if len(members) > 1 else ():
            others = trials.subset([j for j in members if j != i])
            held = trials.subset([i])
            pred = make("mean").fit(others).predict(held.conditions, held.t_s)
            errors.append(scores(held, pred)["mrte_s"])
    if not errors:
        return {}
    sizes = [len(m) for m in groups.values() if len(m) > 1]
    return {"mrte_s": float(np.mean(errors)), "mrte_s_std": float(np.std(errors)),
            "trials": len(errors), "conditions": len(sizes), "repeats": max(sizes)}


def markdown(doc: dict) -> str:
    results = doc["results"]
    head = ("Base", "ML module", "Residual", "MAE", "paper", "MSE", "paper", "rho", "paper",
            "MRTE s", "paper")
    rows = []
    for r in results:
        base, module, res, *ours = ev.table2_cells(r)
        paper = PAPER.get(r["model"])
        theirs = ([ev.fmt(paper[0], 3), ev.fmt(paper[1], 3), ev.fmt(paper[2], 3),
                   ev.fmt(paper[3], 1)] if paper else ["-"] * 4)
        rows.append([base, module, res, *(x for pair in zip(ours, theirs, strict=True)
                                          for x in pair)])
    lines = [
        "# Table II on the sim corpus",
        "",
        f"{doc.get('folds', 5)}-fold cross-validation by trial on {doc.get('n_trials', '?')} "
        f"trials ({', '.join(doc.get('sessions', []))}), configuration "
        f"{doc.get('config', 'default')!r}, seed {doc.get('seed', 0)}; hybrids meta-trained "
        "with first-order MAML. Ours first (mean ± sd over the folds), the paper's beside it. "
        "MAE and MSE are on normalized concentration, each on its own scale (ours: the 99th "
        "percentile of the trials' peak excess), so compare their ordering; rho and MRTE (s) "
        "compare directly. The first two rows are the trivial predictors every model is "
        "judged against: each sensor's mean curve over the training trials (`mean`) and the "
        "mean curve of the training trials that share the held-out trial's conditions "
        "(`condition-mean`, models/trivial.py); the paper has no such rows.",
        "",
        ev.markdown(head, rows),
        "## Against the trivial rows",
        "",
        "Folds (of the same split) on which each model's MRTE and MSE are below both trivial "
        "rows'.",
        "",
        *against_trivial(results),
        "",
        "## Ordered by MRTE",
        "",
        " < ".join(f"{ev.DISPLAY.get(r['model'], r['model'])} ({ev.fmt(r['mrte_s'], 1)} s)"
                   for r in sorted(results, key=_mrte)),
        "",
        "## The issue's targets",
        "",
        *targets(results),
        "",
    ]
    floor = doc.get("repeat_floor") or {}
    if floor:
        lines += ["## The run-to-run floor", "",
                  f"Predicting each of the {floor['trials']} trials of the "
                  f"{floor['conditions']} conditions the corpus repeats ({floor['repeats']} "
                  "runs each) by the mean curve of its other repeats scores an MRTE of "
                  f"{floor['mrte_s']:.1f} ± {floor['mrte_s_std']:.1f} s (sd over those "
                  "trials): what the run-to-run spread leaves even to a model that knows "
                  "each condition's mean curve from as many runs. No model's MRTE can be "
                  "expected far below it.", ""]
    if "evaluate_s" in doc:
        lines += [f"Evaluation time: {doc['evaluate_s']:.0f} s.", ""]
    return "\n".join(lines)


def _mrte(r: dict) -> float:
    value = r.get("mrte_s")
    return float("inf") if value is None else float(value)


def _fold_wins(model: dict, rivals: list[dict], metric: str) -> tuple[int, int]:
    """Folds on which ``model``'s ``metric`` is below every rival's, and the folds compared."""
    folds = model.get("folds") or []
    wins = sum(all(f[metric] is not None and r["folds"][k][metric] is not None
                   and f[metric] < r["folds"][k][metric] for r in rivals)
               for k, f in enumerate(folds) if all(len(r.get("folds") or []) > k
                                                   for r in rivals))
    return wins, len(folds)


def against_trivial(results: list[dict]) -> list[str]:
    by = {r["model"]: r for r in results}
    trivial = [by[n] for n in TRIVIAL if n in by]
    if not trivial:
        return ["- no trivial row in the results"]
    lines = []
    for r in results:
        if r["model"] in TRIVIAL:
            continue
        mrte, n = _fold_wins(r, trivial, "mrte_s")
        mse, _ = _fold_wins(r, trivial, "mse")
        beats = _mrte(r) < min(_mrte(t) for t in trivial)
        lines.append(f"- {ev.DISPLAY.get(r['model'], r['model'])}: MRTE {mrte}/{n} folds, "
                     f"MSE {mse}/{n}; mean MRTE below both: {_yes(beats)}.")
    return lines


def targets(results: list[dict]) -> list[str]:
    """The issue's targets, each met or not, from the results."""
    by = {r["model"]: r for r in results}
    hybrids = [by[n] for n in HYBRIDS if n in by]
    if not hybrids:
        return ["- no hybrid in the results"]
    best = min(hybrids, key=_mrte)
    name, mrte = ev.DISPLAY[best["model"]], _mrte(best)
    lines = []
    trivial = [by[n] for n in TRIVIAL if n in by]
    if trivial:
        floor = min(_mrte(t) for t in trivial)
        losers = [ev.DISPLAY[h["model"]] for h in hybrids if not _mrte(h) < floor]
        lines.append(f"- Every hybrid's MRTE below both trivial rows' (best trivial "
                     f"{floor:.1f} s): {_yes(not losers)}"
                     + (f" (not: {', '.join(losers)})." if losers else "."))
    if "compartment" in by:
        comp = _mrte(by["compartment"])
        losers = [ev.DISPLAY[h["model"]] for h in hybrids if not _mrte(h) < comp]
        lines.append(f"- Every hybrid's MRTE below the compartment model's ({comp:.1f} s): "
                     f"{_yes(not losers)}" + (f" (not: {', '.join(losers)})." if losers
                                              else "."))
    lines.append(f"- Best hybrid MRTE at or below the paper's best ({PAPER_BEST_MRTE_S:.1f} "
                 f"s): {_yes(mrte <= PAPER_BEST_MRTE_S)} ({name}, {mrte:.1f} s).")
    baselines = [by[n] for n in BASELINES if n in by]
    if baselines:
        rival = min(baselines, key=_mrte)
        lines.append(f"- Best hybrid ({name}) better than every ML baseline on MRTE (best: "
                     f"{ev.DISPLAY[rival['model']]}, {_mrte(rival):.1f} s): "
                     f"{_yes(mrte < _mrte(rival))}.")
    return lines


def _yes(ok: bool) -> str:
    return "yes" if ok else "**no**"


def draw(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    names = [r["model"] for r in results]
    labels = [ev.DISPLAY.get(n, n) for n in names]
    x = np.arange(len(names))
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), dpi=110)
    for ax, key, k, title in ((axes[0], "mrte_s", 3, "MRTE (s, lower is better)"),
                              (axes[1], "rho", 2, "Pearson rho (higher is better)")):
        ours = [np.nan if r.get(key) is None else r[key] for r in results]
        spread = [r.get(f"{key}_std") or 0.0 for r in results]
        theirs = [PAPER.get(n, (np.nan,) * 4)[k] for n in names]
        ax.bar(x - 0.2, ours, 0.4, yerr=spread, capsize=2, label="ours (sim corpus)")
        ax.bar(x + 0.2, theirs, 0.4, label="paper", color="grey")
        ax.set_xticks(x, labels, rotation=40, ha="right", fontsize=8)
        ax.set_title(title)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend()
    fig.suptitle("Table II: cross-validation, ours against the paper's")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    main()
