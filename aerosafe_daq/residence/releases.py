"""Where a PM log without events has its releases (a fill, a cough, a fog puff).

- :func:`room_curve`: the curve releases are looked for on, the sensors' mean PM2.5 (one
  curve for the room, so every sensor gets the same releases);
- :func:`find_releases`: where that curve rises.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

RELEASE_SIGNALS = ("pm2_5", "pm1_0", "pm4_0", "pm10")  # PM2.5 first, as documented


def find_releases(t_s: np.ndarray, pm2_5: np.ndarray, *, pre_s: float = 120.0,
                  level_s: float = 10.0, rise_window_s: float = 30.0, min_rise: float = 10.0,
                  min_rise_share: float = 0.05, noise_factor: float = 5.0,
                  rearm_fraction: float = 0.8, min_gap_s: float = 120.0) -> np.ndarray:
    """Indices of the samples where releases start, for a log that records none (ug/m3, s).

    The rule. At sample ``i`` the level is the median over ``(t_i - level_s, t_i]``, the noise
    ``sd = 1.4826 MAD(diff x) / sqrt 2`` over the pre-window ``(t_i - pre_s, t_i]`` (first
    differences, so a slow decay or drift does not count as noise), and the rise the median
    over ``(t_i, t_i + rise_window_s]`` minus the level. Sample ``i`` opens a release when the
    rise exceeds ``threshold = max(min_rise, noise_factor * sd, min_rise_share * level)``
    (the last term because an SPS30's error is a share of its reading: at 2000 ug/m3 its
    PM2.5 wanders by tens of ug/m3 within a minute); the release is the last sample before
    the first one above ``level + max(min_rise, noise_factor * sd)`` (the sample before the
    rise, placed without the share so that a fill on top of a high level is not placed late).
    The medians want a rise that lasts half the look-ahead, so a spike does not count.
    A later release needs ``min_gap_s`` since the previous one and the previous one's excess
    (over its level) to have fallen below ``rearm_fraction`` of its highest value since: a
    climb that pauses and goes on (a nebuliser's uneven output) stays one release, a second
    fill after a decay is another. At the start of a log the windows hold what there is.

    Tuned on the PM2.5 of the robwiss SPS30 chamber logs (1 Hz): each nebuliser fill is
    found, the second fills of the 2022-08-09 a and b runs too, and neither noise, nor a
    purifier switching on, nor the pauses inside a fill count. ``min_rise_share`` 0.05 sits
    between the shares that find a wobble of the natural decay's PM2.5 as a release (0.02
    and below) and those that miss the second fill of the 0809a run (0.15 and above).
    """
    t = np.asarray(t_s, dtype=float)
    x = np.asarray(pm2_5, dtype=float)
    if t.shape != x.shape or t.ndim != 1:
        raise ValueError("t_s and pm2_5 must be 1-D arrays of the same length")
    ok = np.isfinite(t) & np.isfinite(x)
    index = np.flatnonzero(ok)
    if index.size < 3:
        return np.array([], dtype=int)
    t, x = t[ok], x[ok]
    past = pd.Series(x, index=pd.to_timedelta(t - t[0], unit="s"))
    level = past.rolling(pd.Timedelta(seconds=level_s), min_periods=1).median().to_numpy()
    steps = past.diff()
    sd = (steps.rolling(pd.Timedelta(seconds=pre_s), min_periods=1).apply(_mad, raw=True)
          .fillna(0.0).to_numpy() * 1.4826 / np.sqrt(2))
    ahead = pd.Series(x[::-1], index=pd.to_timedelta(t[-1] - t[::-1], unit="s"))
    future = (ahead.rolling(pd.Timedelta(seconds=rise_window_s), closed="left", min_periods=3)
              .median().to_numpy()[::-1])
    place = np.maximum(min_rise, noise_factor * sd)
    threshold = np.maximum(place, min_rise_share * level)
    candidate = np.flatnonzero(future - level > threshold)
    releases: list[int] = []
    pos = 0
    while pos < candidate.size:
        i = int(candidate[pos])
        above = np.flatnonzero(x[i + 1:] - level[i] > place[i])
        start = i + int(above[0]) if above.size else i
        releases.append(start)
        base, peak = level[start], np.maximum.accumulate(x[start:])
        armed = np.flatnonzero((t[start:] >= t[start] + min_gap_s)
                               & (peak - base > threshold[i])
                               & (level[start:] - base <= rearm_fraction * (peak - base)))
        if not armed.size:
            break
        pos = int(np.searchsorted(candidate, start + int(armed[0]), side="left"))
    return index[np.array(releases, dtype=int)]


def _mad(values: np.ndarray) -> float:
    values = values[np.isfinite(values)]
    return float(np.median(np.abs(values - np.median(values)))) if values.size else 0.0


def release_signal(samples: pd.DataFrame) -> str:
    """The mass column releases are found on: PM2.5, or, in a log without it, the first
    other mass size that has values."""
    return next((k for k in RELEASE_SIGNALS if samples[k].notna().any()), "pm2_5")


def room_curve(samples: pd.DataFrame, signal: str | None = None) -> pd.Series:
    """The room's curve of ``signal`` (:func:`release_signal` by default; ug/m3) against UTC
    time, on which releases are found: the mean over sensors at each time stamp when every
    sensor has the same time stamps (one sensor, or one EDF log of several); else, for
    sensors sampling at their own instants, the mean on a common grid (the slowest sensor's
    median interval, from the first sample to the last) of each sensor's readings linearly
    interpolated, a sensor holding its first and last reading outside its own record (so a
    sensor that starts or stops logging does not step the mean)."""
    signal = signal or release_signal(samples)
    valid = samples.dropna(subset=["time", signal])
    per_sensor = {name: group.groupby("time", sort=True)[signal].mean()
                  for name, group in valid.groupby("sensor", sort=True)}
    stamps = [s.index for s in per_sensor.values()]
    if len(stamps) <= 1 or all(s.equals(stamps[0]) for s in stamps[1:]):
        return valid.groupby("time", sort=True)[signal].mean()
    ns = {name: s.index.as_unit("ns").asi8 for name, s in per_sensor.items()}
    steps = [float(np.median(np.diff(x))) for x in ns.values() if x.size > 1]
    period = max(max(steps, default=1e9), 1e6)  # at least 1 ms
    first = min(int(x[0]) for x in ns.values())
    last = max(int(x[-1]) for x in ns.values())
    n = int((last - first) // period) + 1
    offset = np.arange(n) * period  # ns from the first sample: small enough to be exact
    total = np.zeros(n)
    for name, s in per_sensor.items():
        total += np.interp(offset, (ns[name] - first).astype(float), s.to_numpy())
    index = pd.to_datetime(first + np.rint(offset).astype(np.int64), utc=True)
    return pd.Series(total / len(per_sensor), index=index, name=signal)
