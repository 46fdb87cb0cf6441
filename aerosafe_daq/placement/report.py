"""What a placement evaluation writes: per-scenario results (JSON), a Markdown table and the box
plot of true room MRT per strategy (the paper's placement figure). matplotlib is the ``plot``
extra."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from .closedloop import Evaluation
from .strategies import STRATEGIES

LABELS = {"optimal": "Optimal\n(Algorithm 1)", "fixed-corner": "Fixed\ncorner",
          "random-neighbour": "Random\nneighbour", "oracle": "Oracle\n(sim)"}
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
    """The summary as a Markdown table and the target figures."""
    lines = [f"True room MRT (s) of {summary['scenarios']} simulated scenarios, "
             f"{summary['coughs']} cough(s) each (model {summary['model']}, tolerance "
             f"{summary['tolerance_s']:g} s, truth {summary['settings']['truth']}, sim "
             f"{summary['settings']['resolution_m']:g} m).", "",
             "| Strategy | Mean | Median | Std | Min | Max |", "|---|---:|---:|---:|---:|---:|"]
    for name, s in summary["strategies"].items():
        lines.append(f"| {name} | {s['mrt_s']:.1f} | {s['median_s']:.1f} | {s['std_s']:.1f} | "
                     f"{s['min_s']:.0f} | {s['max_s']:.0f} |")
    share, oracle = summary["optimal_at_or_below"], summary["optimal_vs_oracle"]
    lines += ["", f"Optimal at or below fixed corner in {share['fixed-corner']:.0%} of the "
              f"scenarios, random neighbour in {share['random-neighbour']:.0%}, both in "
              f"{share['both']:.0%}; mean MRT {oracle['ratio_of_means']:.3f}x the oracle's "
              f"(mean gap {oracle['mean_gap_s']:.1f} s; the oracle's cell found in "
              f"{oracle['oracle_found']:.0%}). Decision latency "
              f"{summary['latency_s']['mean'] * 1000:.1f} ms mean, "
              f"{summary['latency_s']['max'] * 1000:.1f} ms max.", ""]
    return "\n".join(lines)


def plot_strategies(result: Evaluation, path: str | Path, title: str | None = None) -> Path:
    """One box plot of the true room MRT per strategy (PNG)."""
    coughs = len(result.rows[0]["cough_times_s"]) if result.rows else 1
    return plot_panels([(title or ("single cough" if coughs == 1 else f"{coughs} coughs"),
                         result)], path)


def plot_panels(panels: Sequence[tuple[str, Evaluation]], path: str | Path) -> Path:
    """Side-by-side box plots, one panel per ``(title, evaluation)`` (the paper's (a), (b))."""
    from ..viz.figures import MissingExtraError

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise MissingExtraError("drawing figures needs matplotlib: "
                                "pip install 'aerosafe-daq[plot]'") from None
    fig, axes = plt.subplots(1, len(panels), figsize=(4.6 * len(panels), 4.2), dpi=120,
                             squeeze=False)
    for ax, (title, result) in zip(axes[0], panels, strict=True):
        data = [result.mrts(name) for name in STRATEGIES]
        boxes = ax.boxplot(data, patch_artist=True, widths=0.55, showmeans=True,
                           meanprops={"marker": "D", "markerfacecolor": "white",
                                      "markeredgecolor": "black", "markersize": 5})
        for patch, name in zip(boxes["boxes"], STRATEGIES, strict=True):
            patch.set_facecolor(COLOURS[name])
            patch.set_alpha(0.85)
        ax.set_xticks(range(1, len(STRATEGIES) + 1), [LABELS[n] for n in STRATEGIES],
                      fontsize=8)
        ax.set_title(f"{title} ({len(result.rows)} scenarios)", fontsize=10)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("true room MRT (s)")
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
