"""Residence-time figures of every trial and sensor of a pm table, and of the room mean.

The pm table is the one a session writes (``session, trial, sensor, time, t, pm1_0, pm2_5,
..., typical_size``) or an importer builds; ``t`` is seconds from the trial's first cough and NaN
where the trial never coughed (those rows are left out). Samples are put on a grid of
``period_s`` (1 s): ``t`` is rounded to it, so sensors whose clocks differ by a fraction of a
sample line up; two samples of one sensor in one grid cell are averaged. The room mean
(``sensor = "room"``) is the mean, at each grid time, over the sensors that have a sample there
(a sensor's lone empty cell between two samples is bridged by the mean of its neighbours).
The figures and their definitions are those of :mod:`aerosafe_daq.residence.metrics`.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from .metrics import KEYS, ResidenceError, ResidenceParams, residence_metrics

ROOM = "room"
TRIALS_PER_PASS = 64  # trials whose grids are stacked into one (curves x samples) matrix


def analyze_pm(pm: pd.DataFrame, *, size: str = "pm2_5",
               params: ResidenceParams = ResidenceParams(),
               period_s: float = 1.0,
               next_release_s: Mapping[int, float] | None = None) -> pd.DataFrame:
    """One row per trial and sensor plus one per trial for the room mean (``sensor = "room"``).

    Columns: ``session`` (when ``pm`` has it), ``trial, sensor, baseline, noise, peak,
    t_peak_s, mrt_s, t_mean_s, tau_s, decay_per_h, returned, fit_points, delta, k_range,
    reason``; ``size`` names the pm column analysed (ug/m3). ``reason`` is empty where the
    curve returned and else says why not (:func:`reason`). ``next_release_s`` maps the
    trials whose window the next release ended to that release's ``t`` (s), as
    :attr:`~aerosafe_daq.residence.importers.ImportedLog.next_release_s` does for one log.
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
    if not np.isfinite(value).any():
        have = [c for c in pm.columns if c.startswith(("pm", "nc"))
                and pm[c].notna().any()]
        raise ResidenceError(f"the pm column {size!r} holds no values; these do: "
                             f"{', '.join(have) or '(none)'}")
    trial, trial_labels = _trial_codes(pm, keys)
    sensor, sensor_labels = _codes(pm["sensor"])
    sensor_labels = np.asarray(sensor_labels, dtype=object)
    if ROOM in set(sensor_labels):
        raise ResidenceError(f'a sensor is named "{ROOM}", the name of the room mean; '
                             "rename it before the analysis")
    tick = np.rint(t / period_s).astype(np.int64)
    n_trials, n_sensors = len(trial_labels), len(sensor_labels)
    curves = n_sensors + 1  # the sensors, then the room mean

    lo = np.full(n_trials, np.iinfo(np.int64).max)  # every code has rows
    hi = np.full(n_trials, np.iinfo(np.int64).min)
    np.minimum.at(lo, trial, tick)
    np.maximum.at(hi, trial, tick)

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

    pos = _positions(trial, sensor, tick, curves, pass_of, slot, starts_a, widths_a, bases_a)
    grid = _scatter(pos, value, bases[-1])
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
    out = pd.DataFrame({k: np.asarray(v) for k, v in out.items()})
    starts = _starts(tr[rank], se[rank], out["baseline"].to_numpy(), trial, sensor, tick, value,
                     present.reshape(n_trials, n_sensors), trial_labels, period_s)
    following = dict(next_release_s or {})
    out["reason"] = [reason(r, s, following.get(int(r.trial)), period_s) if not r.returned
                     else "" for r, s in zip(out.itertuples(), starts, strict=True)]
    return out


def reason(row, starts: tuple[bool, float] | None = None, next_release_t_s: float | None = None,
           period_s: float = 1.0) -> str:
    """Why a curve did not return, for the ``reason`` column (``row`` has ``baseline, peak``):

    - ``no sample after the release``;
    - ``no baseline window: the log starts at the release`` (or ``N s after`` it), or ``...: no
      sample before the release`` when the sensor has samples in an earlier trial: baseline,
      delta, MRT, t mean and tau are NaN, and only the sensor-range k is fitted (of ``ln c``);
    - ``cut short by the next release at t = N s``: the next release found in the log ended
      the trial's window (``pre_s`` before it, where the next trial's baseline starts);
    - else ``not back to baseline by the end of the record``.

    ``starts`` is (whether the curve's sensor has samples in an earlier trial, the ``t`` of its
    first sample), needed for a curve without a baseline.
    """
    if not np.isfinite(row.peak):
        return "no sample after the release"
    parts = []
    if not np.isfinite(row.baseline):
        earlier, first_t = starts if starts is not None else (False, 0.0)
        parts.append("no baseline window: " + (
            "no sample before the release" if earlier
            else "the log starts at the release" if first_t <= period_s
            else f"the log starts {first_t:.0f} s after the release"))
    if next_release_t_s is not None:
        parts.append(f"cut short by the next release at t = {next_release_t_s:.0f} s")
    return "; ".join(parts) or "not back to baseline by the end of the record"


def _starts(tr, se, baseline, trial, sensor, tick, value, present, trial_labels, period_s
            ) -> list[tuple[bool, float] | None]:
    """For each result row without a baseline: whether its sensor (any sensor, for the room)
    has samples in an earlier trial of the session, and the ``t`` of its first sample; None
    for the other rows. Only the trials with such a row are looked at."""
    n_trials, n_sensors = present.shape
    out: list[tuple[bool, float] | None] = [None] * len(tr)
    bad = np.flatnonzero(~np.isfinite(baseline))
    if not bad.size:
        return out
    if isinstance(trial_labels, pd.MultiIndex):
        session = pd.factorize(trial_labels.get_level_values(0))[0]
        first_of = np.searchsorted(session, session, side="left")  # codes sorted by session
    else:
        first_of = np.zeros(n_trials, np.int64)
    rows = np.isin(trial, np.unique(tr[bad])) & np.isfinite(value)
    first = np.full(n_trials * n_sensors, np.iinfo(np.int64).max)
    np.minimum.at(first, trial[rows] * n_sensors + sensor[rows], tick[rows])
    first = first.reshape(n_trials, n_sensors)
    for i in bad:
        k, s = int(tr[i]), int(se[i])
        cols = slice(None) if s == n_sensors else slice(s, s + 1)  # the room: every sensor
        earlier = bool(present[first_of[k]:k, cols].any())
        out[i] = (earlier, float(first[k, cols].min()) * period_s)
    return out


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
    t_codes, t_labels = _codes(pm["trial"])
    if len(keys) == 1:
        return t_codes, pd.Index(t_labels, name="trial")
    s_codes, s_labels = _codes(pm["session"])
    if len(s_labels) == 1:  # one session: the trial codes are the codes
        return t_codes, pd.MultiIndex.from_arrays(
            [np.repeat(np.asarray(s_labels), len(t_labels)), np.asarray(t_labels)], names=keys)
    codes, combined = pd.factorize(s_codes.astype(np.int64) * len(t_labels) + t_codes,
                                   sort=True)
    labels = pd.MultiIndex.from_arrays([np.asarray(s_labels).take(combined // len(t_labels)),
                                        np.asarray(t_labels).take(combined % len(t_labels))],
                                       names=keys)
    return codes, labels


def _codes(column: pd.Series) -> tuple[np.ndarray, np.ndarray]:
    """``pd.factorize(column, sort=True)``, without hashing where the column allows: a
    categorical has its codes, a small range of integers is its own code, and Arrow strings
    are dictionary-encoded by Arrow."""
    if isinstance(column.dtype, pd.CategoricalDtype):
        codes = column.cat.codes.to_numpy()
        used = np.bincount(codes[codes >= 0], minlength=len(column.cat.categories)) > 0
        categories = np.asarray(column.cat.categories, dtype=object)
        order = np.argsort(categories, kind="stable")
        order = order[used[order]]
        remap = np.full(len(categories), -1, np.int64)
        remap[order] = np.arange(order.size)
        if not (codes >= 0).all():
            return pd.factorize(column, sort=True)
        return remap[codes], categories[order]
    values = column.to_numpy() if column.dtype.kind in "iu" else None
    if values is not None and values.size:
        low, high = int(values.min()), int(values.max())
        if high - low <= 4 * values.size + 1024:  # a bincount over the range is cheap
            present = np.bincount(values - low, minlength=high - low + 1) > 0
            remap = np.cumsum(present) - 1
            return remap[values - low], np.flatnonzero(present) + low
    if hasattr(column.array, "__arrow_array__") and column.dtype.kind in "OUT":
        encoded = pc.dictionary_encode(pa.chunked_array(pa.array(column.array))).combine_chunks()
        if encoded.null_count == 0:
            labels = np.asarray(encoded.dictionary.to_pylist(), dtype=object)
            order = np.argsort(labels, kind="stable")
            remap = np.empty(order.size, np.int64)
            remap[order] = np.arange(order.size)
            return remap[encoded.indices.to_numpy(zero_copy_only=False)], labels[order]
    return pd.factorize(column, sort=True)


def _positions(trial, sensor, tick, curves, pass_of, slot, starts, widths, bases) -> np.ndarray:
    """Each row's index in the stacked grids: pass base + (slot, curve, time) in the pass."""
    p = pass_of[trial]
    pos = slot[trial]
    pos *= curves
    pos += sensor
    pos *= widths[p]
    pos += tick
    pos -= starts[p]
    pos += bases[p]
    return pos


def _scatter(pos: np.ndarray, value: np.ndarray, total: int) -> np.ndarray:
    """The grid of values at ``pos`` (NaN where none); two samples in one cell are averaged.

    Most tables have one sample per sensor and grid time: then it is one assignment. That is
    checked by the positions rising (a table sorted by trial, sensor and time), or else by
    writing each row's number and reading it back (a repeated cell keeps only its last).
    """
    ok = np.isfinite(value)
    if not ok.all():
        pos, value = pos[ok], value[ok]
    if pos.size < 2 or (np.diff(pos) > 0).all():
        unique = True  # a table sorted by trial, sensor and time: one cheap pass says so
    else:
        owner = np.empty(total, np.int64)
        rows = np.arange(pos.size)
        owner[pos] = rows
        unique = bool((owner[pos] == rows).all())
    if unique:  # no cell written twice
        grid = np.full(total, np.nan)
        grid[pos] = value
        return grid
    sums = np.bincount(pos, weights=value, minlength=total)
    counts = np.bincount(pos, minlength=total)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / counts, np.nan)


def _room_mean(sensors: np.ndarray) -> np.ndarray:
    """Mean over axis 1 of the sensors with a value; NaN where none has one. A sensor's lone
    empty grid cell between two samples (a clock a little slower than the grid, such as an
    SPS30 logging every 1.02 s) counts as the mean of its neighbours, so that the room mean
    does not jump to the other sensors' mean there."""
    ok = np.isfinite(sensors)
    if not ok.all() and sensors.shape[-1] > 2:
        mid, left, right = sensors[..., 1:-1], sensors[..., :-2], sensors[..., 2:]
        lone = ~ok[..., 1:-1] & ok[..., :-2] & ok[..., 2:]
        if lone.any():
            sensors = sensors.copy()
            sensors[..., 1:-1] = np.where(lone, 0.5 * (left + right), mid)
            ok = np.isfinite(sensors)
    count = ok.sum(axis=1)
    total = np.where(ok, sensors, 0.0).sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _empty(keys: list[str]) -> pd.DataFrame:
    return pd.DataFrame({k: [] for k in (*keys, "sensor", *KEYS, "reason")})
