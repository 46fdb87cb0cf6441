"""Matplotlib figures. matplotlib is an optional extra: ``pip install 'aerosafe-daq[plot]'``."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from ..errors import AerosafeError


class MissingExtraError(AerosafeError, ImportError):
    """An optional dependency is not installed; the message says which extra brings it."""


def _pyplot():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise MissingExtraError("drawing figures needs matplotlib: "
                                "pip install 'aerosafe-daq[plot]'") from None
    return plt


def plot_trial(frame: pd.DataFrame, path: Path, field: str = "pm2_5", title: str = "") -> None:
    """Every sensor's ``field`` against time from the cough, and the room mean, to a PNG."""
    plt = _pyplot()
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
