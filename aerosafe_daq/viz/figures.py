"""Matplotlib figures. matplotlib is an optional extra: ``pip install 'aerosafe-daq[plot]'``."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from ..errors import MissingExtraError
from ..extras import need

__all__ = ["MissingExtraError", "pyplot", "plot_calibration", "plot_trial"]


def pyplot():
    """matplotlib.pyplot on the Agg backend, or a one-line error naming the plot extra."""
    matplotlib = need("matplotlib", "plot", "drawing figures")
    matplotlib.use("Agg")
    return need("matplotlib.pyplot", "plot", "drawing figures")


def plot_trial(frame: pd.DataFrame, path: Path, field: str = "pm2_5", title: str = "") -> None:
    """Every sensor's ``field`` against time from the cough, and the room mean, to a PNG."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(9, 5), dpi=110)
    for sensor, rows in frame.groupby("sensor"):
        ax.plot(rows["t"], rows[field], lw=1.0, label=sensor)
    mean = frame.groupby("t")[field].mean()
    ax.plot(mean.index, mean.values, color="black", lw=2.0, ls="--", label="room mean")
    ax.axvline(0, color="grey", lw=0.8)
    ax.set_yscale("log")
    ax.set_ylim(bottom=max(0.5, float(frame[field].min()) * 0.8))
    ax.set_xlabel("time from the cough (s)")
    ax.set_ylabel(f"{field.replace('_', '.').upper()} (ug/m3)")
    ax.set_title(title, fontsize=10)
    ax.legend(ncol=5, fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_calibration(curves: list, path: Path, *, max_cases: int = 6) -> None:
    """Real against twin curves of held-out cases: for each, every sensor's recorded PM2.5
    excess (thin grey), the twin with the default parameters (dashed) and calibrated
    (solid), as the room mean over sensors; ``curves`` is ``[(case, before, after)]`` with
    ``before`` and ``after`` the predictions (sensors, seconds)."""
    import numpy as np

    plt = pyplot()
    shown = curves[:max_cases]
    cols = min(3, max(1, len(shown)))
    rows = max(1, -(-len(shown) // cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.2 * rows), squeeze=False,
                             sharex=True)
    for ax, (case, before, after) in zip(axes.ravel(), shown, strict=False):
        for row in case.excess:
            ax.plot(case.t, row, color="0.75", lw=0.6)
        ax.plot(case.t, np.nanmean(case.excess, axis=0), color="k", lw=1.4, label="real")
        ax.plot(case.t, before.mean(axis=0), "--", color="tab:orange", lw=1.2,
                label="twin, defaults")
        ax.plot(case.t, after.mean(axis=0), color="tab:blue", lw=1.4, label="twin, calibrated")
        ax.set_yscale("symlog", linthresh=1.0)
        ax.set_title(case.label, fontsize=9)
        ax.set_xlabel("s from the release")
        ax.set_ylabel("PM2.5 excess (ug/m3)")
    for ax in axes.ravel()[len(shown):]:
        ax.axis("off")
    if shown:
        axes[0, 0].legend(fontsize=7, loc="upper right")
    fig.suptitle("held-out runs: real sensors (grey, their mean black) and the twin", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
