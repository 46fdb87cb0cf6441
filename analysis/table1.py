"""Our Table I (cough detection per condition), beside the paper's, from aerosafe cough evaluate.

    .venv/bin/python analysis/table1.py --model RUN_DIR --data CLIPS   # evaluate now
    .venv/bin/python analysis/table1.py --from FILE    # the JSON of aerosafe cough evaluate --json

Writes ``analysis/results/table1.md`` (recall, precision, F1 per condition, ours and the
paper's, and the false alarms per hour) and ``analysis/results/table1.png`` (F1 per condition),
plus ``table1.json``. :data:`PAPER` holds the paper's Table I (its VGGish model's recall,
precision and F1 per testing sound type, as fractions); its FluSense-dataset row has no
counterpart here.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "analysis" / "results"
CONDITIONS = ("clean", "speech", "noise", "all")
PAPER: dict[str, dict[str, float | None]] = {  # the paper's Table I: recall, precision, F1
    "clean": {"recall": 0.915, "precision": 0.915, "f1": 0.915},  # no background noise
    "speech": {"recall": 0.87, "precision": 0.855, "f1": 0.86},
    "noise": {"recall": 0.87, "precision": 0.88, "f1": 0.86},  # with hospital noise
    "all": {"recall": 0.895, "precision": 0.905, "f1": 0.895},  # with all augmentations
}
TARGETS = {"clean": 0.9, "speech": 0.8, "noise": 0.8}  # issue 9: F1 on held-out data


def evaluate(model: Path, data: list[Path]) -> dict:
    cmd = [str(Path(sys.executable).parent / "aerosafe"), "cough", "evaluate", "--model",
           str(model), "--json"] + [a for d in data for a in ("--data", str(d))]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=ROOT)
    return json.loads(out.stdout)


def _cell(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def markdown(doc: dict) -> str:
    lines = ["# Table I: cough detection", "",
             f"{doc.get('clips', '?')} held-out clips, threshold {doc.get('threshold', '?')}; "
             "speech and noise mixed at 5 dB SNR (aerosafe cough evaluate). Our clips are "
             "synthetic (aerosafe cough synth, sources never seen in training): the figures "
             "show the pipeline works, not how it does on real coughs; the paper's are "
             "measured on recorded coughs. The false alarms below are on real audio.", "",
             "| condition | recall | precision | F1 | paper recall | paper precision | "
             "paper F1 | target F1 |", "|---|---|---|---|---|---|---|---|"]
    for c in CONDITIONS:
        ours, paper = doc["conditions"].get(c, {}), PAPER[c]
        target = TARGETS.get(c)
        met = "" if target is None else (f">= {target} " + ("met" if ours.get("f1", 0) >= target
                                                          else "NOT met"))
        lines.append(f"| {c} | {_cell(ours.get('recall'))} | {_cell(ours.get('precision'))} | "
                     f"{_cell(ours.get('f1'))} | {_cell(paper['recall'])} | "
                     f"{_cell(paper['precision'])} | {_cell(paper['f1'])} | {met} |")
    fa = doc.get("false_alarms_per_h")
    lines += ["", "False alarms per hour on real non-cough audio "
              f"({', '.join(doc.get('negatives', [])) or 'none'}): "
              + ("not measured" if fa is None else f"{fa:.1f}") + " (aim: under 1).", ""]
    if all(v is None for p in PAPER.values() for v in p.values()):
        lines += ["The paper's values are not in our references: the paper columns read n/a.",
                  ""]
    return "\n".join(lines)


def figure(doc: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = range(len(CONDITIONS))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.bar([i - 0.2 for i in x], [doc["conditions"][c]["f1"] for c in CONDITIONS], 0.4,
           label="ours")
    paper = [PAPER[c]["f1"] for c in CONDITIONS]
    if any(v is not None for v in paper):
        ax.bar([i + 0.2 for i in x], [v or 0.0 for v in paper], 0.4, label="paper")
    ax.set_xticks(list(x), CONDITIONS)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("F1 (cough)")
    ax.set_title("Table I: cough detection per condition")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path)
    parser.add_argument("--data", type=Path, nargs="+")
    parser.add_argument("--from", dest="saved", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.saved:
        doc = json.loads(args.saved.read_text())
    elif args.model and args.data:
        doc = evaluate(args.model, args.data)
    else:
        parser.error("give --from FILE, or --model RUN_DIR and --data DIR...")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table1.json").write_text(json.dumps(doc, indent=2) + "\n")
    (args.out / "table1.md").write_text(markdown(doc))
    figure(doc, args.out / "table1.png")
    print(markdown(doc))
    print(f"wrote {args.out / 'table1.md'} and {args.out / 'table1.png'}")


if __name__ == "__main__":
    main()
