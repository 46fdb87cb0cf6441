"""How fast the residence-time analysis runs, against per-curve Python loops over the same data.

1,000 trials x 9 sensors x 1,020 samples (t from -60 to 959 s at 1 Hz) of synthetic releases
``c = 5 + A exp(-k t)`` with SPS30-like noise (0.3 ug/m3 + 1.5 %): peaks A log-uniform from 50
to 3,000 ug/m3 (so some fall below the 100-1000 fit range), k from 20 to 100 /h with one curve
in ten at 3 to 10 /h (those do not return within the record), each sensor's clock a fraction
of a second off, and one curve in fifty with a 10 s drop-out. Timed on one core:

- ``analyze_pm`` on the pm table (the pandas path included: 9.18 M rows), against the
  straightforward loop: ``groupby`` over (trial, sensor) and over trial for the room mean,
  ``residence_metrics`` on one curve at a time;
- ``residence_metrics`` on the (10,000 curves x 1,020 samples) matrix (the 9 sensors and the
  room mean of each trial), against calling it on one row at a time (checked to agree).

The vectorized timings are the best of 3; each loop runs once. Prints one JSON object.
Targets (issue: residence-time analysis): the analysis under 10 s, at least 20x a per-curve
loop over the same data (``residence_metrics`` against its row loop); the end-to-end
``analyze_pm`` against the groupby loop is reported beside it.
"""

from __future__ import annotations

import os

os.environ["OPENBLAS_NUM_THREADS"] = "1"  # one core, before numpy is imported
os.environ["OMP_NUM_THREADS"] = "1"
os.environ["MKL_NUM_THREADS"] = "1"

import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aerosafe_daq.residence.analyze import analyze_pm  # noqa: E402
from aerosafe_daq.residence.metrics import residence_metrics  # noqa: E402

TRIALS, SENSORS = 1000, 9
T = np.arange(-60.0, 960.0)
TARGET_S = 10.0
TARGET_SPEEDUP = 20.0


def synthetic(seed: int = 0) -> tuple[pd.DataFrame, np.ndarray]:
    """The pm table and the (curves x samples) matrix of the same releases."""
    rng = np.random.default_rng(seed)
    shape = (TRIALS, SENSORS)
    amplitude = np.exp(rng.uniform(np.log(50), np.log(3000), shape))
    k_per_h = np.where(rng.random(shape) < 0.1, rng.uniform(3, 10, shape),
                       rng.uniform(20, 100, shape))
    offset = rng.uniform(-0.3, 0.3, shape)
    clean = 5.0 + np.where(T >= 0, amplitude[..., None]
                           * np.exp(-(k_per_h / 3600)[..., None] * np.clip(T, 0, None)), 0.0)
    c = clean + rng.normal(size=clean.shape) * np.sqrt(0.09 + (0.015 * clean) ** 2)
    gaps = np.flatnonzero(rng.random(TRIALS * SENSORS) < 0.02)
    start = rng.integers(0, T.size - 10, gaps.size)
    flat = c.reshape(-1, T.size)
    for row, s in zip(gaps, start, strict=True):
        flat[row, s:s + 10] = np.nan
    t = T[None, None, :] + offset[..., None]
    names = np.array([f"sps30-{i}" for i in range(SENSORS)])
    pm = pd.DataFrame({
        "session": "bench",
        "trial": np.repeat(np.arange(TRIALS), SENSORS * T.size),
        "sensor": np.tile(np.repeat(names, T.size), TRIALS),
        "t": t.ravel(),
        "pm2_5": c.ravel(),
    })
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(c)
        room = np.where(ok, c, 0).sum(axis=1) / ok.sum(axis=1)
    matrix = np.concatenate([c, room[:, None, :]], axis=1).reshape(-1, T.size)
    return pm, matrix


def best_of(runs: int, fn) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(runs):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def groupby_loop(pm: pd.DataFrame) -> int:
    """The straightforward full path: one curve at a time out of pandas, room mean included."""
    done = 0
    for _, curve in pm.groupby(["trial", "sensor"], sort=True):
        curve = curve.sort_values("t")
        residence_metrics(curve["t"].to_numpy(), curve["pm2_5"].to_numpy())
        done += 1
    second = pm.assign(second=pm["t"].round())
    for _, trial in second.groupby("trial", sort=True):
        room = trial.groupby("second")["pm2_5"].mean()
        residence_metrics(room.index.to_numpy(float), room.to_numpy())
        done += 1
    return done


def row_loop(matrix: np.ndarray) -> list[dict]:
    return [residence_metrics(T, row) for row in matrix]


def agree(together: dict, alone: list[dict]) -> bool:
    for key, values in together.items():
        single = np.concatenate([a[key] for a in alone])
        if values.dtype.kind == "f":
            if not np.allclose(values, single, rtol=1e-9, equal_nan=True):
                return False
        elif not (values == single).all():
            return False
    return True


def main() -> None:
    pm, matrix = synthetic()
    analyze_s, table = best_of(3, lambda: analyze_pm(pm))
    metrics_s, together = best_of(3, lambda: residence_metrics(T, matrix))
    start = time.perf_counter()
    alone = row_loop(matrix)
    row_loop_s = time.perf_counter() - start
    start = time.perf_counter()
    groupby_curves = groupby_loop(pm)
    groupby_loop_s = time.perf_counter() - start

    speedup_metrics = row_loop_s / metrics_s
    speedup_analyze = groupby_loop_s / analyze_s
    result = {
        "benchmark": "residence-analysis",
        "data": f"{TRIALS} trials x {SENSORS} sensors x {T.size} samples (t -60..959 s, 1 Hz)",
        "pm_rows": len(pm),
        "curves": int(matrix.shape[0]),
        "threads": 1,
        "analyze_pm": {
            "seconds": round(analyze_s, 3),
            "rows_out": len(table),
            "groupby_loop_seconds": round(groupby_loop_s, 3),
            "groupby_loop_curves": groupby_curves,
            "speedup": round(speedup_analyze, 1),
        },
        "residence_metrics": {
            "seconds": round(metrics_s, 3),
            "us_per_curve": round(metrics_s / matrix.shape[0] * 1e6, 1),
            "row_loop_seconds": round(row_loop_s, 3),
            "row_loop_us_per_curve": round(row_loop_s / matrix.shape[0] * 1e6, 1),
            "speedup": round(speedup_metrics, 1),
            "same_results_as_row_loop": agree(together, alone),
        },
        "returned_share": round(float(together["returned"].mean()), 3),
        "k_range_counts": {k: int((together["k_range"] == k).sum())
                           for k in ("sensor", "peak", "none")},
        "timing": "vectorized: best of 3; loops: one run each",
        "target_analyze_s": TARGET_S,
        "target_speedup": TARGET_SPEEDUP,
        "meets_time_target": analyze_s < TARGET_S,
        "meets_speedup_target_analyze_pm": speedup_analyze >= TARGET_SPEEDUP,
        "meets_speedup_target_residence_metrics": speedup_metrics >= TARGET_SPEEDUP,
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
