"""Our Table I (cough detection), both models beside the paper's, from aerosafe cough evaluate.

    .venv/bin/python analysis/table1.py --model yamnet=RUN --model cnn=RUN --data CLIPS
    .venv/bin/python analysis/table1.py --from yamnet=FILE --from cnn=FILE  # saved --json

Writes ``analysis/results/table1.md``, ``table1.json`` and ``table1.png``:

- recall, precision and F1 per synthetic condition (clean, speech, noise, all) on held-out
  clips, for each model, beside the paper's (its VGGish on recorded coughs);
- false alarms per hour on the *test* split of every real non-cough source
  (``docs/real-audio.md``), for each model, at the threshold it chose on its validation split;
- how many real recorded coughs each model found (a handful: a smoke test, not a recall);
- the issue's targets, each said met or not.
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
PAPER: dict[str, dict[str, float]] = {  # the paper's Table I: recall, precision, F1
    "clean": {"recall": 0.915, "precision": 0.915, "f1": 0.915},  # no background noise
    "speech": {"recall": 0.87, "precision": 0.855, "f1": 0.86},
    "noise": {"recall": 0.87, "precision": 0.88, "f1": 0.86},  # with hospital noise
    "all": {"recall": 0.895, "precision": 0.905, "f1": 0.895},  # with all augmentations
}
TARGET_FA_PER_H, TARGET_RECALL = 1.0, 0.9  # issue 19


def evaluate(model: Path, data: list[Path]) -> dict:
    cmd = [str(Path(sys.executable).parent / "aerosafe"), "cough", "evaluate", "--model",
           str(model), "--json"] + [a for d in data for a in ("--data", str(d))]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True, cwd=ROOT)
    return json.loads(out.stdout)


def wilson(k: float, n: int, z: float = 1.96) -> tuple[float, float]:
    """The 95 % Wilson interval of a proportion ``k / n``."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * ((p * (1 - p) / n + z * z / (4 * n * n)) ** 0.5) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def _f(v: float | None, digits: int = 3) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def markdown(docs: dict[str, dict]) -> str:
    names = list(docs)
    first = docs[names[0]]
    lines = ["# Table I: cough detection", "",
             f"{first.get('clips', '?')} held-out synthetic clips (aerosafe cough synth, sources "
             "never seen in training or validation); speech and noise mixed at 5 dB SNR. "
             "Each model's threshold was chosen on its validation split (the lowest at which "
             "no validation source of real non-cough audio gives more than 1 cough event per "
             "hour). The paper's figures are on recorded coughs; ours on synthetic ones.", "",
             "| condition | " + " | ".join(f"{n} recall | {n} precision | {n} F1"
                                           for n in names) + " | paper recall | paper F1 |",
             "|---|" + "---|---|---|" * len(names) + "---|---|"]
    for c in CONDITIONS:
        cells = []
        for n in names:
            s = docs[n]["conditions"].get(c, {})
            cells += [_f(s.get("recall")), _f(s.get("precision")), _f(s.get("f1"))]
        lines.append(f"| {c} | " + " | ".join(cells)
                     + f" | {_f(PAPER[c]['recall'])} | {_f(PAPER[c]['f1'])} |")
    coughs = first.get("coughs")
    if coughs:
        spans = []
        for n in names:
            r = docs[n]["conditions"]["clean"]["recall"]
            lo, hi = wilson(round(r * coughs), coughs)
            spans.append(f"{n} {r:.3f} ({lo:.3f}-{hi:.3f})")
        lines += ["", f"Clean recall with its 95 % Wilson interval over {coughs} held-out "
                  "coughs: " + "; ".join(spans) + "."]
    lines += ["", "Thresholds: " + ", ".join(f"{n} {_f(docs[n].get('threshold'), 4)}"
                                             for n in names) + ".", "",
              "## False alarms per hour on real non-cough audio (test split)", "",
              "The trivial detector beside them calls every onset a cough (what the event rule "
              "alone would report).", "",
              "| source | hours | every onset, per h | " + " | ".join(f"{n} per h" for n in names)
              + " |", "|---|---|---|" + "---|" * len(names)]
    sources = sorted({s for n in names for s in docs[n].get("false_alarms_per_h", {})})
    for s in sources:
        hours = first.get("false_alarm_hours", {}).get(s)
        onsets = first.get("onsets_per_h", {}).get(s)
        lines.append(f"| {s} | {_f(hours, 3)} | {_f(onsets, 0)} | "
                     + " | ".join(_f(docs[n]["false_alarms_per_h"].get(s), 1) for n in names)
                     + " |")
    total_h = sum(first.get("false_alarm_hours", {}).values())
    lines += ["", f"{len(sources)} sources, {total_h:.2f} h in all."]
    for n in names:
        hours = docs[n].get("false_alarm_hours", {})
        events = sum(docs[n]["false_alarms_per_h"][k] * hours[k] for k in hours
                     if docs[n]["false_alarms_per_h"].get(k) is not None)
        bound = (3.0 if round(events) == 0 else None)
        lines.append(f"- {n}: {round(events)} events in {sum(hours.values()):.2f} h pooled"
                     + (f"; with none, the 95 % upper bound on the pooled rate is "
                        f"{bound / sum(hours.values()):.1f} per h (rule of three): this much "
                        "test audio cannot show a rate under 1 per h" if bound else "") + ".")
    lines += ["", "## Real recorded coughs", ""]
    for n in names:
        real = docs[n].get("real_coughs", {})
        found = sum(v["detected"] for v in real.values())
        files = sum(v["files"] for v in real.values())
        per = ", ".join(f"{k} {v['detected']}/{v['files']}" for k, v in real.items())
        lines.append(f"- {n}: {found} of {files} files ({per or 'none fetched'})")
    lines += ["", "## Targets (issue 19)", ""]
    for n in names:
        d = docs[n]
        worst = max(d.get("false_alarms_per_h", {}).values(), default=None)
        recall = d["conditions"]["clean"]["recall"]
        fa_ok = worst is not None and worst < TARGET_FA_PER_H
        lines.append(f"- {n}: worst source {_f(worst, 1)} false alarms/h "
                     f"({'met' if fa_ok else 'NOT met'}: under {TARGET_FA_PER_H:g}); "
                     f"held-out recall {recall:.3f} "
                     f"({'met' if recall >= TARGET_RECALL else 'NOT met'}: >= "
                     f"{TARGET_RECALL}) at the same threshold")
    return "\n".join(lines) + "\n"


def figure(docs: dict[str, dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(docs)
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [1, 2]})
    width = 0.8 / (len(names) + 1)
    for i, n in enumerate(names + ["paper"]):
        f1 = [PAPER[c]["f1"] if n == "paper" else docs[n]["conditions"][c]["f1"]
              for c in CONDITIONS]
        a.bar([k + (i - len(names) / 2) * width for k in range(len(CONDITIONS))], f1, width,
              label=n)
    a.set_xticks(range(len(CONDITIONS)), CONDITIONS)
    a.set_ylim(0, 1.05)
    a.set_ylabel("F1 (cough), held-out synthetic clips")
    a.legend(fontsize=8)
    sources = sorted({s for n in names for s in docs[n].get("false_alarms_per_h", {})})
    width = 0.8 / len(names)
    for i, n in enumerate(names):
        fa = [docs[n]["false_alarms_per_h"].get(s) or 0.0 for s in sources]
        b.bar([k + (i - (len(names) - 1) / 2) * width for k in range(len(sources))],
              [max(v, 0.1) for v in fa], width, label=n)
    b.axhline(TARGET_FA_PER_H, color="k", lw=0.8, ls="--", label="target (1 per h)")
    b.set_yscale("log")
    b.set_xticks(range(len(sources)), sources, rotation=60, ha="right", fontsize=7)
    b.set_ylabel("false alarms per hour (0 drawn at 0.1)")
    b.legend(fontsize=8)
    fig.suptitle("Table I: cough detection; real non-cough audio by source")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _pairs(values: list[str], what: str) -> dict[str, Path]:
    out = {}
    for v in values:
        name, sep, path = v.partition("=")
        if not sep:
            raise SystemExit(f"{what} {v!r}: give NAME=PATH (e.g. yamnet=runs/cough)")
        out[name] = Path(path)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", action="append", default=[], help="NAME=RUN_DIR")
    parser.add_argument("--data", type=Path, nargs="+")
    parser.add_argument("--from", dest="saved", action="append", default=[],
                        help="NAME=FILE (aerosafe cough evaluate --json)")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    if args.saved:
        docs = {n: json.loads(p.read_text()) for n, p in _pairs(args.saved, "--from").items()}
    elif args.model and args.data:
        docs = {n: evaluate(p, args.data) for n, p in _pairs(args.model, "--model").items()}
    else:
        parser.error("give --from NAME=FILE..., or --model NAME=RUN_DIR... and --data DIR...")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table1.json").write_text(json.dumps(docs, indent=2) + "\n")
    (args.out / "table1.md").write_text(markdown(docs))
    figure(docs, args.out / "table1.png")
    print(markdown(docs))
    print(f"wrote {args.out / 'table1.md'} and {args.out / 'table1.png'}")


if __name__ == "__main__":
    main()
