"""The per-cell cough localization map of the sim's 3 x 3 chamber (issue 9).

For each condition of ``benchmarks/bench_localize.py`` (RT60, SNR): the grid seen from above,
each cell shaded by its cell accuracy and labelled with it and its median direction error,
the true mouth positions (crosses) and the estimated mouth-height points (dots, red when in
the wrong cell), the array at the ceiling centre. Writes ``localization_map.png``,
``localization_map.json`` and ``localization_map.md`` into ``analysis/results/``.

``--from FILE`` draws a saved ``bench_localize.py --out FILE``; otherwise the benchmark runs
(about 3.5 min on one core with ``--seeds 4``). Needs the ``[plot]`` extra and pyroomacoustics.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "analysis" / "results"


def _markdown(report: dict) -> str:
    lines = ["# Cough localization on the sim (ceiling-centre array, mouth-height plane)", "",
             "| RT60 (s) | SNR (dB) | cell accuracy | direction error median / p90 / max (deg) "
             "| azimuth error median (deg) | ms per localization | whole block: accuracy |",
             "|---|---|---|---|---|---|---|"]
    for c in report["conditions"]:
        on, whole = c["onset"], c["whole_block"]
        d = on["direction_error_deg"]
        lines.append(f"| {c['rt60_s']:g} | {c['snr_db']:g} | {on['cell_accuracy']:.1%} | "
                     f"{d['median']} / {d['p90']} / {d['max']} | "
                     f"{on['azimuth_error_deg']['median']} | {on['ms_per_localization']} | "
                     f"{whole['cell_accuracy']:.1%} |")
    lines += ["", f"Target: cell accuracy >= {report['target_cell_accuracy']:.0%}. "
              f"{report['conditions'][0]['seeds_per_cell']} seeded renders per cell.", ""]
    for c in report["conditions"]:
        lines += [f"Per cell at RT60 {c['rt60_s']:g} s, SNR {c['snr_db']:g} dB "
                  "(accuracy, median direction error):", ""]
        for row in range(2, -1, -1):  # north at the top
            cells = [c["onset"]["per_cell"][f"{row}{col}"] for col in range(3)]
            lines.append("| " + " | ".join(f"{x['accuracy']:.0%}, "
                                           f"{x['direction_error_deg']['median']} deg"
                                           for x in cells) + " |")
            if row == 2:
                lines.append("|---|---|---|")
        lines.append("")
    return "\n".join(lines)


def _figure(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    conditions = report["conditions"]
    fig, axes = plt.subplots(1, len(conditions), figsize=(4.6 * len(conditions), 4.6),
                             squeeze=False)
    for ax, c in zip(axes[0], conditions, strict=True):
        on = c["onset"]
        for key, cell in on["per_cell"].items():
            row, col = int(key[0]), int(key[1])
            ax.add_patch(plt.Rectangle((col, row), 1, 1, color=plt.cm.RdYlGn(cell["accuracy"]),
                                       alpha=0.35, lw=0))
            ax.text(col + 0.5, row + 0.88, f"{cell['accuracy']:.0%}  "
                    f"{cell['direction_error_deg']['median']:.1f} deg", ha="center", fontsize=8)
            for source, point, est in zip(cell["sources_m"], cell["points_m"],
                                          cell["estimated"], strict=True):
                ax.plot(source[0], source[1], "kx", ms=5)
                ax.plot(point[0], point[1], "o", ms=3,
                        color="tab:blue" if est == [row, col] else "tab:red")
        ax.plot(*report["array_m"][:2], "s", color="0.3", ms=6)
        ax.set_xticks(range(4))
        ax.set_yticks(range(4))
        ax.grid(True, color="0.4")
        ax.set_xlim(0, 3)
        ax.set_ylim(0, 3)
        ax.set_aspect("equal")
        ax.set_xlabel("x (m, east)")
        ax.set_ylabel("y (m, north)")
        ax.set_title(f"RT60 {c['rt60_s']:g} s, SNR {c['snr_db']:g} dB: "
                     f"{on['cell_accuracy']:.0%} of cells", fontsize=10)
    fig.suptitle("x true mouth, o estimate at mouth height\n(red: wrong cell), square: array",
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--from", dest="saved", type=Path, default=None,
                        help="a JSON written by benchmarks/bench_localize.py --out")
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    if args.saved is not None:
        report = json.loads(args.saved.read_text())
    else:
        from benchmarks.bench_localize import main as bench

        report = bench(["--seeds", str(args.seeds)])
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "localization_map.json").write_text(json.dumps(report, indent=1) + "\n")
    (args.out / "localization_map.md").write_text(_markdown(report) + "\n")
    _figure(report, args.out / "localization_map.png")
    print(_markdown(report))


if __name__ == "__main__":
    main()
