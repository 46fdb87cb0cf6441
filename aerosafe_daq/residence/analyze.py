"""Residence-time figures of every trial and sensor of a pm table, and of the room mean.

The pm table is the one a session writes (``session, trial, sensor, time, t, pm1_0, pm2_5,
..., typical_size``) or an importer builds; ``t`` is seconds from the trial's first cough and NaN
where the trial never coughed (those rows are left out). Samples are put on a grid of
``period_s`` (1 s): ``t`` is rounded to it, so sensors whose clocks differ by a fraction of a
sample line up; two samples of one sensor in one grid cell are averaged. The room mean
(``sensor = "room"``) is the mean, at each grid time, over the sensors that have a sample there.
The figures and their definitions are those of :mod:`aerosafe_daq.residence.metrics`.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .metrics import KEYS, ResidenceError, ResidenceParams, residence_metrics

ROOM = "room"
TRIALS_PER_PASS = 64  # trials whose grids are stacked into one (curves x samples) matrix


def analyze_pm(pm: pd.DataFrame, *, size: str = "pm2_5",
               params: ResidenceParams = ResidenceParams(),
               period_s: float = 1.0) -> pd.DataFrame:
    """One row per trial and sensor plus one per trial for the room mean (``sensor = "room"``).

    Columns: ``session`` (when ``pm`` has it), ``trial, sensor, baseline, noise, peak,
    t_peak_s, mrt_s, t_mean_s, tau_s, decay_per_h, returned, fit_points, delta, k_range``;
    ``size`` names the pm column analysed (ug/m3).
    """
    _check(pm, size)
    keys = ["session", "trial"] if "session" in pm.columns else ["trial"]
    t = pm["t"].to_numpy(dtype=float)
    keep = np.isfinite(t)
    if not keep.all():
        pm, t = pm[keep], t[keep]
    if t.size == 0:
        return _empty(keys)
    value = pm[size].to_numpy(dtype=float)
    trial, trial_labels = _trial_codes(pm, keys)
    sensor, sensor_labels = pd.factorize(pm["sensor"], sort=True)
    sensor_labels = np.asarray(sensor_labels, dtype=object)
    if ROOM in set(sensor_labels):
        raise ResidenceError(f'a sensor is named "{ROOM}", the name of the room mean; '
                             "rename it before the analysis")
    tick = np.rint(t / period_s).astype(np.int64)
    n_trials, n_sensors = len(trial_labels), len(sensor_labels)
    curves = n_sensors + 1  # the sensors, then the room mean

    extremes = pd.Series(tick).groupby(trial).agg(["min", "max"])  # every code has rows
    lo, hi = extremes["min"].to_numpy(), extremes["max"].to_numpy()

    # trials in passes of similar start, each pass on its own grid
    order = np.lexsort((hi, lo))
    passes = [order[i:i + TRIALS_PER_PASS] for i in range(0, n_trials, TRIALS_PER_PASS)]
    pass_of = np.empty(n_trials, np.int64)
    slot = np.empty(n_trials, np.int64)
    starts, widths, bases = [], [], [0]
    for p, members in enumerate(passes):
        pass_of[members] = p
        slot[members] = np.arange(members.size)
        starts.append(int(lo[members].min()))
        widths.append(int(hi[members].max()) - starts[-1] + 1)
        bases.append(bases[-1] + members.size * curves * widths[-1])
    starts_a, widths_a, bases_a = np.array(starts), np.array(widths), np.array(bases[:-1])

    p = pass_of[trial]
    pos = bases_a[p] + (slot[trial] * curves + sensor) * widths_a[p] + (tick - starts_a[p])
    ok = np.isfinite(value)
    total = bases[-1]
    sums = np.bincount(pos[ok], weights=value[ok], minlength=total)
    counts = np.bincount(pos[ok], minlength=total)
    with np.errstate(invalid="ignore", divide="ignore"):
        grid = np.where(counts > 0, sums / counts, np.nan)
    present = np.bincount(trial * n_sensors + sensor, minlength=n_trials * n_sensors) > 0

    parts = []
    for p, members in enumerate(passes):
        block = grid[bases[p]:bases[p + 1]].reshape(members.size, curves, widths[p])
        block[:, n_sensors] = _room_mean(block[:, :n_sensors])
        t_grid = (starts[p] + np.arange(widths[p])) * period_s
        result = residence_metrics(t_grid, block.reshape(-1, widths[p]), params)
        result["_trial"] = np.repeat(members, curves)
        result["_sensor"] = np.tile(np.arange(curves), members.size)
        parts.append(result)
    merged = {k: np.concatenate([r[k] for r in parts]) for k in (*KEYS, "_trial", "_sensor")}

    tr, se = merged["_trial"], merged["_sensor"]
    room = se == n_sensors
    has = room.copy()
    has[~room] = present[tr[~room] * n_sensors + se[~room]]
    rank = np.lexsort((se, tr))
    rank = rank[has[rank]]
    out = {}
    labels = trial_labels.take(tr[rank])
    for i, key in enumerate(keys):
        out[key] = labels.get_level_values(i) if isinstance(labels, pd.MultiIndex) else labels
    out["sensor"] = np.append(sensor_labels, ROOM)[se[rank]]
    for key in KEYS:
        out[key] = merged[key][rank]
    return pd.DataFrame({k: np.asarray(v) for k, v in out.items()})


def _check(pm: pd.DataFrame, size: str) -> None:
    missing = [c for c in ("trial", "sensor", "t") if c not in pm.columns]
    if missing:
        raise ResidenceError(f"the pm table has no column {', '.join(missing)}; it needs "
                             "trial, sensor, t (s from the first cough) and the pm columns")
    if size not in pm.columns:
        have = [c for c in pm.columns if c.startswith(("pm", "nc"))]
        raise ResidenceError(f"the pm table has no column {size!r}; choose one of "
                             f"{', '.join(have) or '(none)'}")


def _trial_codes(pm: pd.DataFrame, keys: list[str]) -> tuple[np.ndarray, pd.Index]:
    """A code per row for its trial (per session when there is one), and the trials in order."""
    if len(keys) == 1:
        codes, labels = pd.factorize(pm["trial"], sort=True)
        return codes, pd.Index(labels, name="trial")
    s_codes, s_labels = pd.factorize(pm["session"], sort=True)
    t_codes, t_labels = pd.factorize(pm["trial"], sort=True)
    codes, combined = pd.factorize(s_codes.astype(np.int64) * len(t_labels) + t_codes,
                                   sort=True)
    labels = pd.MultiIndex.from_arrays([np.asarray(s_labels).take(combined // len(t_labels)),
                                        np.asarray(t_labels).take(combined % len(t_labels))],
                                       names=keys)
    return codes, labels


def _room_mean(sensors: np.ndarray) -> np.ndarray:
    """Mean over axis 1 of the sensors with a value; NaN where none has one."""
    ok = np.isfinite(sensors)
    count = ok.sum(axis=1)
    total = np.where(ok, sensors, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _empty(keys: list[str]) -> pd.DataFrame:
    return pd.DataFrame({k: [] for k in (*keys, "sensor", *KEYS)})
