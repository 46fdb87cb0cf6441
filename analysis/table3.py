"""Our Table III on the sim corpus, beside the paper's: zero- and k-shot adaptation.

    .venv/bin/python analysis/table3.py                 # adapt on corpus/ (minutes)
    .venv/bin/python analysis/table3.py --models comp-gc-lstm-res,comp-lstm
    .venv/bin/python analysis/table3.py --from FILE     # draw a saved run (table3.json of
                                                        # aerosafe evaluate adaptation --out)

The model meta-trains (FOMAML) on the reference setup (the most common one: the grid sweep's
AC on low at the north wall, no added furniture) less a held-out fifth, which gives the "-"
row; each changed setup of protocols/adaptation.yaml (and the grid sweep's other AC fan
settings) is then scored zero-shot and after adapting on k = 2 of its trials (on the rest;
the mean of ``--repeats`` draws). Writes ``analysis/results/table3.md``, ``table3.png`` (MRTE
by change and k, ours against the paper's) and ``table3.json``.

As in Table II, MAE and MSE are on our normalization; rho and MRTE (s) compare directly.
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
PAPER = {  # the paper's Table III (Comp-GC-LSTM, MAML-trained): MAE, MSE, rho, MRTE s
    ("-", None): (0.061, 0.016, 0.85, 34.191),
    ("(+)Furniture", 0): (0.122, 0.043, 0.822, 106.07),
    ("(+)Furniture", 2): (0.092, 0.038, 0.834, 64.34),
    ("AC location", 0): (0.211, 0.054, 0.786, 208.16),
    ("AC location", 2): (0.144, 0.044, 0.811, 135.232),
    ("AC fan speed", 0): (0.31, 0.134, 0.664, 131.776),
    ("AC fan speed", 2): (0.092, 0.041, 0.822, 72.84),
}
PAPER_MODEL = "comp-gc-lstm-res"  # the paper's row 1 is Table II's Comp-GC-LSTM-Res (34.191 s)
DEFAULT_MODELS = f"mean,condition-mean,compartment,{PAPER_MODEL}"
"""The paper's model beside the trivial rows (k-shot: the mean of the shots, or the shots
added to the condition lookup) and the compartment model it builds on."""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, nargs="+",
                        default=[ROOT / "corpus" / name for name in ("grid-sweep", "adaptation")])
    parser.add_argument("--from", dest="saved", type=Path, default=None,
                        help="Draw the results in this JSON instead of running.")
    parser.add_argument("--models", default=DEFAULT_MODELS)
    parser.add_argument("--shots", default="0,2")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--config", default="default")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.saved:
        doc = json.loads(args.saved.read_text())
    else:
        from aerosafe_daq.models import load_trials

        trials = load_trials(args.data)
        shots = tuple(int(k) for k in args.shots.split(","))
        start = time.perf_counter()
        rows = ev.adaptation(trials, args.models, shots, repeats=args.repeats, seed=args.seed,
                             config=args.config,
                             progress=lambda d, t, s: print(f"{d}/{t} {s}", file=sys.stderr))
        doc = {"n_trials": len(trials), "reference": ev.reference_setup(trials),
               "shots": list(shots), "repeats": args.repeats, "config": args.config,
               "seed": args.seed, "elapsed_s": round(time.perf_counter() - start, 1),
               "results": rows}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table3.json").write_text(json.dumps(ev.plain(doc), indent=2) + "\n")
    (args.out / "table3.md").write_text(markdown(doc))
    draw(doc["results"], args.out / "table3.png")
    print(f"wrote {args.out / 'table3.md'}, {args.out / 'table3.png'}")


def markdown(doc: dict) -> str:
    head = ("Model", "Change in setup", "k-shot", "trials scored", "MAE", "paper", "MSE",
            "paper", "rho", "paper", "MRTE s", "paper")
    rows = []
    for r in doc["results"]:
        model, change, k, *ours = ev.table3_cells(r)
        paper = PAPER.get((r["change"], r["k_shot"])) if r["model"] == PAPER_MODEL else None
        theirs = ([ev.fmt(paper[0], 3), ev.fmt(paper[1], 3), ev.fmt(paper[2], 3),
                   ev.fmt(paper[3], 1)] if paper else ["-"] * 4)
        rows.append([model, change, k, str(r.get("n_trials", "-")),
                     *(x for pair in zip(ours, theirs, strict=True) for x in pair)])
    setups = {r["change"]: ", ".join(r["setups"]) for r in doc["results"]}
    lines = [
        "# Table III on the sim corpus",
        "",
        f"Trained on the reference setup {doc.get('reference', '?')!r} "
        f"({doc.get('n_trials', '?')} trials in all; configuration "
        f"{doc.get('config', 'default')!r}, seed {doc.get('seed', 0)}, k-shot rows the mean of "
        f"{doc.get('repeats', '?')} draw(s) of the shots). The paper's numbers are its "
        "Comp-GC-LSTM's (its row '-' is Table II's Comp-GC-LSTM-Res). MAE and MSE are on "
        "each one's own normalization; rho and MRTE (s) compare directly. `Mean curve` and "
        "`Condition mean` are the trivial rows (models/trivial.py): zero-shot they are the "
        "reference trials' mean curve and condition lookup, k-shot the mean of the k shots and "
        "the lookup with the shots added.",
        "",
        ev.markdown(head, rows),
        "## Against the trivial rows",
        "",
        *against_trivial(doc["results"]),
        "",
        "Setups behind each change:",
        "",
        *(f"- {change}: {names}" for change, names in setups.items()),
        "",
    ]
    if "elapsed_s" in doc:
        lines += [f"Run time: {doc['elapsed_s']:.0f} s.", ""]
    return "\n".join(lines)


def against_trivial(rows: list[dict]) -> list[str]:
    """Per change and k, whether each model's MRTE is below both trivial rows'."""
    trivial = {(r["change"], r["k_shot"]): r for r in rows if r["model"] == "mean"}
    lookup = {(r["change"], r["k_shot"]): r for r in rows if r["model"] == "condition-mean"}
    lines = []
    for r in rows:
        key = (r["change"], r["k_shot"])
        if r["model"] in ev.TRIVIAL or key not in trivial or key not in lookup:
            continue
        floor = min(trivial[key]["mrte_s"], lookup[key]["mrte_s"])
        k = "" if r["k_shot"] is None else f", k={r['k_shot']}"
        verdict = "yes" if r["mrte_s"] is not None and r["mrte_s"] < floor else "**no**"
        lines.append(f"- {ev.DISPLAY.get(r['model'], r['model'])}, {r['change']}{k}: "
                     f"{ev.fmt(r['mrte_s'], 1)} s against {ev.fmt(floor, 1)} s: {verdict}.")
    return lines or ["- no trivial rows in the results"]


def draw(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    models = list(dict.fromkeys(r["model"] for r in rows))
    keys = list(dict.fromkeys((r["change"], r["k_shot"]) for r in rows))
    labels = [change if k is None else f"{change}\nk={k}" for change, k in keys]
    x = np.arange(len(keys))
    width = 0.8 / (len(models) + 1)
    fig, ax = plt.subplots(figsize=(max(7, 1.2 * len(keys)), 4.5), dpi=110)
    for i, model in enumerate(models):
        mine = {(r["change"], r["k_shot"]): r["mrte_s"] for r in rows if r["model"] == model}
        values = [np.nan if mine.get(key) is None else mine[key] for key in keys]
        ax.bar(x + (i - len(models) / 2) * width, values, width,
               label=f"{ev.DISPLAY.get(model, model)} (ours)")
    paper = [PAPER.get(key, (np.nan,) * 4)[3] for key in keys]
    ax.bar(x + (len(models) / 2) * width, paper, width, color="grey",
           label="Comp-GC-LSTM (paper)")
    ax.set_xticks(x, labels, fontsize=8)
    ax.set_ylabel("MRTE (s)")
    ax.set_title("Table III: adaptation to changed setups, ours against the paper's")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


if __name__ == "__main__":
    main()
