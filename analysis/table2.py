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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, nargs="+", default=[ROOT / "corpus"])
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
        results = ev.cross_validate(trials, "all", args.folds, args.seed, config=args.config,
                                    progress=lambda d, t, s: print(f"{d}/{t} {s}",
                                                                   file=sys.stderr))
        doc = {"n_trials": len(trials), "folds": args.folds, "config": args.config,
               "seed": args.seed, "evaluate_s": round(time.perf_counter() - start, 1),
               "sessions": sorted(set(trials.conditions["session"])), "results": results}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table2.json").write_text(json.dumps(ev.plain(doc), indent=2) + "\n")
    (args.out / "table2.md").write_text(markdown(doc))
    draw(doc["results"], args.out / "table2.png")
    print(f"wrote {args.out / 'table2.md'}, {args.out / 'table2.png'}")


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
        "with first-order MAML. Ours first, the paper's beside it. MAE and MSE are on "
        "normalized concentration, each on its own scale (ours: the 99th percentile of the "
        "trials' peak excess), so compare their ordering; rho and MRTE (s) compare directly.",
        "",
        ev.markdown(head, rows),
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
    if "evaluate_s" in doc:
        lines += [f"Evaluation time: {doc['evaluate_s']:.0f} s.", ""]
    return "\n".join(lines)


def _mrte(r: dict) -> float:
    value = r.get("mrte_s")
    return float("inf") if value is None else float(value)


def targets(results: list[dict]) -> list[str]:
    """The issue's targets, each met or not, from the results."""
    by = {r["model"]: r for r in results}
    hybrids = [by[n] for n in HYBRIDS if n in by]
    if not hybrids:
        return ["- no hybrid in the results"]
    best = min(hybrids, key=_mrte)
    name, mrte = ev.DISPLAY[best["model"]], _mrte(best)
    lines = [f"- Best hybrid MRTE at or below the paper's best ({PAPER_BEST_MRTE_S:.1f} s): "
             f"{_yes(mrte <= PAPER_BEST_MRTE_S)} ({name}, {mrte:.1f} s)."]
    if "compartment" in by:
        comp = _mrte(by["compartment"])
        lines.append(f"- Better than the compartment model alone ({comp:.1f} s): "
                     f"{_yes(mrte < comp)}.")
    baselines = [by[n] for n in BASELINES if n in by]
    if baselines:
        rival = min(baselines, key=_mrte)
        lines.append(f"- Better than every ML baseline (best: {ev.DISPLAY[rival['model']]}, "
                     f"{_mrte(rival):.1f} s): {_yes(mrte < _mrte(rival))}.")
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
