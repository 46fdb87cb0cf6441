"""The residence-time report: one PNG per trial and a Markdown summary (``aerosafe report``).

Each figure shows every sensor's curve against time from the cough (log scale), the room
mean in black, the band ``baseline +- delta`` of the room mean that the MRT waits for (none
when the room has no baseline window), and a marker at each curve's MRT. ``report.md``
tabulates the room-mean figures of every trial, with why a trial did not return, and links
the figures.
"""

from __future__ import annotations

import math
from pathlib import Path

import pandas as pd

from .figures import pyplot

COLUMNS = (("baseline", "baseline ug/m3", 1), ("peak", "peak ug/m3", 0),
           ("t_peak_s", "t peak s", 0), ("mrt_s", "MRT s", 0), ("t_mean_s", "t mean s", 0),
           ("tau_s", "tau s", 0), ("decay_per_h", "k /h", 1))


def write_report(pm: pd.DataFrame, result: pd.DataFrame, folder: Path, *,
                 size: str = "pm2_5", delta_sd: float = 3.0,
                 delta_floor: float = 1.0) -> list[Path]:
    """The figures (``trial-NNNN.png``) then ``report.md``; returns their paths."""
    plt = pyplot()
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for trial, rows in pm.dropna(subset=["t"]).groupby("trial", sort=True):
        metrics = result[result.trial == trial].set_index("sensor")
        fig, ax = plt.subplots(figsize=(9, 5), dpi=110)
        for sensor, curve in rows.groupby("sensor"):
            line, = ax.plot(curve["t"], curve[size], lw=0.9, label=str(sensor))
            _mark(ax, metrics, sensor, curve, size, line.get_color())
        mean = rows.assign(t=rows["t"].round()).groupby("t")[size].mean()
        ax.plot(mean.index, mean.values, color="black", lw=2.0, label="room mean")
        if "room" in metrics.index and math.isfinite(metrics.loc["room", "baseline"]):
            room = metrics.loc["room"]
            delta = (float(room["delta"]) if "delta" in metrics.columns  # the analysis's own
                     else max(delta_sd * float(room["noise"]), delta_floor))
            ax.axhspan(max(room["baseline"] - delta, 0.1), room["baseline"] + delta,
                       color="grey", alpha=0.2, label="baseline +- delta (room)")
            _mark(ax, metrics, "room", mean.rename(size).reset_index(), size, "black")
        ax.axvline(0, color="grey", lw=0.8)
        ax.set_yscale("log")
        ax.set_xlabel("time from the cough (s)")
        ax.set_ylabel(f"{size.replace('_', '.').upper()} (ug/m3)")
        ax.set_title(f"trial {trial}: MRT markers where each curve is back at its baseline")
        ax.legend(fontsize=7, ncol=2, loc="upper right")
        path = folder / f"trial-{int(trial):04d}.png"
        fig.tight_layout()
        fig.savefig(path)
        plt.close(fig)
        written.append(path)
    written.append(_markdown(result, folder, written))
    return written


def _mark(ax, metrics: pd.DataFrame, sensor, curve: pd.DataFrame, size: str, color) -> None:
    if sensor not in metrics.index:
        return
    mrt = metrics.loc[sensor, "mrt_s"]
    if mrt is None or (isinstance(mrt, float) and math.isnan(mrt)):
        return
    at = curve.iloc[(curve["t"] - mrt).abs().argmin()]
    ax.plot([mrt], [at[size]], marker="v", color=color, ms=7, ls="none")


def _markdown(result: pd.DataFrame, folder: Path, figures: list[Path]) -> Path:
    room = result[result.sensor == "room"].sort_values("trial")
    lines = ["# Residence time", "",
             "Room mean of every trial. MRT: time from the cough until the excess stays within "
             "the baseline band; t mean: first moment of the excess; tau: area / peak excess; "
             "k: log-linear decay rate.", "",
             "| trial | " + " | ".join(label for _, label, _ in COLUMNS) + " | returned |",
             "|---" * (len(COLUMNS) + 2) + "|"]
    for r in room.itertuples():
        cells = [fmt_number(getattr(r, name), digits) for name, _, digits in COLUMNS]
        why = getattr(r, "reason", "")
        lines.append(f"| {r.trial} | " + " | ".join(cells) +
                     f" | {'yes' if r.returned else 'no'}{f': {why}' if why else ''} |")
    lines += ["", *[f"![trial figure]({p.name})" for p in figures]]
    path = folder / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def fmt_number(value, digits: int) -> str:
    """``value`` with ``digits`` decimals; ``-`` for a missing one (None, NaN)."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.{digits}f}"
