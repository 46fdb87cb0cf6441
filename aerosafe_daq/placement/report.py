"""What a placement evaluation writes: per-scenario results (JSON), a Markdown table and the box
plots of true room MRT (the paper's placement figure) and exposure per strategy. matplotlib is
the ``plot`` extra."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from .closedloop import Evaluation
from .strategies import STRATEGIES

LABELS = {"optimal": "Optimal\n(Algorithm 1)", "fixed-corner": "Fixed\ncorner",
          "random-neighbour": "Random\nneighbour", "oracle": "Oracle\n(sim)"}
YLABELS = {"mrt": "true room MRT (s)", "exposure": "true exposure (ug s/m3)"}
COLOURS = {"optimal": "#2a9d8f", "fixed-corner": "#e76f51", "random-neighbour": "#f4a261",
           "oracle": "#8d99ae"}


def write_results(result: Evaluation, out_dir: str | Path, stem: str) -> list[Path]:
    """``stem.json`` (the summary and every scenario) and ``stem.md`` in ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = result.summary()
    paths = [out / f"{stem}.json", out / f"{stem}.md"]
    _write(paths[0], json.dumps({"summary": summary, "scenarios": result.rows}, indent=1) + "\n")
    _write(paths[1], markdown(summary))
    return paths


def markdown(summary: dict) -> str:
    """The summary as a Markdown table and the target figures, both scores."""
    objective = summary.get("objective", "mrt")
    unit = summary.get("exposure_unit", "ug s/m3")
    where = ("the occupied cells " + ", ".join(map(str, summary["occupied"]))
             if summary.get("occupied") else "the room")
    lines = [f"True room MRT (s) and exposure over {where} ({unit}, PM2.5) of "
             f"{summary['scenarios']} simulated scenarios, {summary['coughs']} cough(s) each "
             f"(aerosol {_aerosol(summary)}, model {summary['model']}, Algorithm 1 by "
             f"**{objective}**, tolerance "
             f"{_tolerance(summary)}, truth {summary['settings']['truth']}, sim "
             f"{summary['settings']['resolution_m']:g} m).", "",
             "| Strategy | MRT mean | median | std | min | max | censored | exposure mean | "
             "median | std |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, s in summary["strategies"].items():
        lines.append(f"| {name} | {s['mrt_s']:.1f} | {s['median_s']:.1f} | {s['std_s']:.1f} | "
                     f"{s['min_s']:.0f} | {s['max_s']:.0f} | {s['censored']} | "
                     f"{s['exposure']:.0f} | {s['exposure_median']:.0f} | "
                     f"{s['exposure_std']:.0f} |")
    lines.append("")
    metrics = summary["metrics"]
    for metric in (objective, *(m for m in metrics if m != objective)):
        m = metrics[metric]
        share, ci, oracle = (m["optimal_at_or_below"], m["optimal_at_or_below_ci95"],
                             m["optimal_vs_oracle"])
        gap = (f"{oracle['mean_gap']:.1f} s" if metric == "mrt"
               else f"{oracle['mean_gap']:.0f} {unit}")
        lines.append(
            f"By {metric}{' (the objective)' if metric == objective else ''}: optimal at or "
            f"below fixed corner in {share['fixed-corner']:.0%} of the scenarios, random "
            f"neighbour in {share['random-neighbour']:.0%}, both in {share['both']:.0%} (95 % "
            f"interval {ci['both'][0]:.0%}-{ci['both'][1]:.0%}); mean "
            f"{oracle['ratio_of_means']:.3f}x the oracle's (per scenario "
            f"{oracle['mean_ratio']:.3f} +- {oracle['ratio_std']:.3f}, mean gap {gap}; the "
            f"oracle's cell found in {oracle['oracle_found']:.0%}). The candidate cells' true "
            f"{metric} spreads {m['cells_spread']:.1%} (worst over best, mean); all tie in "
            f"{m['indistinct']:.0%} of the scenarios.")
        lines.append("")
    lines += [f"Decision latency {summary['latency_s']['mean'] * 1000:.1f} ms mean, "
              f"{summary['latency_s']['max'] * 1000:.1f} ms max.", ""]
    return "\n".join(lines)


def _aerosol(summary: dict) -> str:
    return Path(summary["aerosol"]).stem if summary.get("aerosol") else "the testbed's"


def _tolerance(summary: dict) -> str:
    if summary.get("objective", "mrt") == "mrt":
        return f"{summary['tolerance_s']:g} s"
    return f"{100 * summary.get('exposure_tolerance', 0.0):g} %"


def plot_strategies(result: Evaluation, path: str | Path, title: str | None = None) -> Path:
    """Box plots of the true room MRT and exposure per strategy (PNG)."""
    coughs = len(result.rows[0]["cough_times_s"]) if result.rows else 1
    return plot_panels([(title or ("single cough" if coughs == 1 else f"{coughs} coughs"),
                         result)], path)


def plot_panels(panels: Sequence[tuple[str, Evaluation]], path: str | Path,
                metrics: Sequence[str] = ("mrt", "exposure")) -> Path:
    """Side-by-side box plots, one column per ``(title, evaluation)`` (the paper's (a), (b)),
    one row per score in ``metrics``."""
    from ..viz.figures import pyplot

    plt = pyplot()
    fig, axes = plt.subplots(len(metrics), len(panels),
                             figsize=(4.6 * len(panels), 4.2 * len(metrics)), dpi=120,
                             squeeze=False)
    for row, metric in enumerate(metrics):
        for ax, (title, result) in zip(axes[row], panels, strict=True):
            data = [result.scores(name, metric) for name in STRATEGIES]
            boxes = ax.boxplot(data, patch_artist=True, widths=0.55, showmeans=True,
                               meanprops={"marker": "D", "markerfacecolor": "white",
                                          "markeredgecolor": "black", "markersize": 5})
            for patch, name in zip(boxes["boxes"], STRATEGIES, strict=True):
                patch.set_facecolor(COLOURS[name])
                patch.set_alpha(0.85)
            labels = [LABELS[n] for n in STRATEGIES]
            labels[0] = f"Optimal\n(Alg. 1, {result.objective})"
            ax.set_xticks(range(1, len(STRATEGIES) + 1), labels, fontsize=8)
            ax.set_title(f"{title} ({len(result.rows)} scenarios)", fontsize=10)
            ax.grid(axis="y", alpha=0.3)
        axes[row][0].set_ylabel(YLABELS[metric])
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.tmp")
    fig.savefig(temporary, format="png")
    plt.close(fig)
    temporary.replace(path)
    return path


def _write(path: Path, text: str) -> None:
    temporary = path.with_name(f".{path.name}.tmp")
    temporary.write_text(text)
    temporary.replace(path)
