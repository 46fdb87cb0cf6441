"""Residence-time figures of release curves, vectorized over curves (pure numpy).

Every function takes ``t`` (n_samples,), seconds from the release (the first cough), strictly
increasing, negative in the pre-release (baseline) window, and ``c`` (n_curves, n_samples) in
ug/m3, NaN where a sample is missing (a 1-D ``c`` is one curve). Curves are handled
256 at a time as one matrix, never one by one.
The defaults live in :class:`ResidenceParams`.

Definitions (``e = c - baseline`` is the excess):

- ``baseline``, ``noise`` (ug/m3): from the samples with ``t < 0``. The window is
  Hampel-filtered once: a sample further than ``hampel_k`` (3) scaled MADs (1.4826 MAD) from the
  window's median is replaced by that median. Then ``baseline`` is the median of the filtered
  window and ``noise = 1.4826 * MAD`` of it (a robust standard deviation). NaN without a window.
- ``delta`` (ug/m3): the return threshold, ``max(k_sd * noise, floor_ug_m3)`` (3 sd, 1 ug/m3).
- ``peak`` (ug/m3), ``t_peak_s``: the highest concentration (not excess) at ``t >= 0`` and its
  time; the first such sample if it repeats.
- ``mrt_s`` (the paper's MRT, time to return to baseline): the time from ``t = 0`` of the first
  valid sample at or after the peak from which the excess stays below ``delta`` for ``hold_s``
  (30 s): every valid sample from ``t_j`` to ``t_j + hold_s`` is below ``delta`` (missing
  samples are skipped) and the curve has a valid sample at or after ``t_j + hold_s`` (the hold
  must fit inside its record). ``returned`` is False and ``mrt_s`` NaN when that never happens.
  With single-zone decay and no noise it is ``ln(peak excess / delta) / k``. Sensor noise makes
  it later, never earlier: the noisy tail still crosses ``delta`` now and then, so the last
  crossing comes about half an e-folding time late (with 0.3 ug/m3 + 1.5 % noise, k = 60 /h
  and a 800 ug/m3 peak: 4 to 17 % later than the noise-free value).
- ``t_mean_s`` (first moment): ``integral(t e+ dt) / integral(e+ dt)`` over ``t >= 0``, with
  ``e+`` the excess clipped at 0, trapezoids between valid samples (a gap is bridged by a
  straight line) from the first sample at ``t >= 0`` to the end of the record. For
  ``c = B + A exp(-k t)`` it is ``1/k`` when the record is long beside ``1/k``.
- ``tau_s`` (area-based): ``integral(e+ dt) / (peak - baseline)``, over the same span.
- ``E(t) = e+ / integral(e+ dt)`` and ``F(t) = integral_0^t E dt`` (from :func:`rtd`); both 0
  before ``t = 0``; E is NaN at missing samples and F holds its last value there; F ends at 1.
- ``decay_per_h`` (k, per hour): ``-slope * 3600`` of the least-squares line of ``ln(e)`` on
  ``t``, over the stretch from the peak up to the first valid sample below the range's lower
  end (like ``fit_decay``), using the samples inside the range. The range (``k_range``):
  ``"sensor"``: ``fit_lower <= c <= fit_upper`` (100 to 1000 ug/m3), where the SPS30's error is
  a share of the reading (REFERENCE.md section 7), so every point of the log fit weighs alike;
  the same range as :func:`aerosafe_daq.residence.decay.fit_decay`, applied to the reading ``c``;
  ``"peak"``: when the sensor range holds fewer than 5 points (a peak below or barely into it),
  the excess from ``0.8 * (peak - baseline)`` down to ``max(5 * delta, 0.1 * (peak - baseline))``;
  ``"none"``: fewer than 5 points there too, and ``decay_per_h`` is NaN.
  ``fit_points`` is the number of samples in the fit. A curve without a baseline (no sample
  before ``t = 0``) gets the sensor-range fit of ``ln(c)``, its baseline taken as 0 (small
  beside 100 ug/m3 in a room that was clean before the release, as in ``fit_decay``); the
  peak range needs the baseline and is not tried for it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import AerosafeError

MAD_TO_SD = 1.4826
MIN_FIT_POINTS = 5
PEAK_RANGE_UPPER = 0.8  # share of the peak excess
PEAK_RANGE_LOWER_DELTAS = 5.0  # the lower end, in deltas ...
PEAK_RANGE_LOWER_SHARE = 0.1  # ... or in shares of the peak excess, whichever is higher
BLOCK_CURVES = 256  # curves per pass: the temporaries stay in cache, about 4x faster than all

KEYS = ("baseline", "noise", "peak", "t_peak_s", "mrt_s", "t_mean_s", "tau_s", "decay_per_h",
        "returned", "fit_points", "delta", "k_range")


class ResidenceError(AerosafeError, ValueError):
    """Input the residence-time analysis cannot use; the message says which and why."""


@dataclass(frozen=True)
class ResidenceParams:
    """Thresholds of the residence-time figures (see the module docstring).

    hold_s: how long the excess must stay below delta to count as returned (s).
    k_sd, floor_ug_m3: ``delta = max(k_sd * noise, floor_ug_m3)``.
    fit_upper, fit_lower: the SPS30 multiplicative-error range of the decay fit (ug/m3).
    hampel_k: baseline samples beyond this many scaled MADs are replaced by the median.
    """

    hold_s: float = 30.0
    k_sd: float = 3.0
    floor_ug_m3: float = 1.0
    fit_upper: float = 1000.0
    fit_lower: float = 100.0
    hampel_k: float = 3.0


def residence_metrics(t: np.ndarray, c: np.ndarray,
                      params: ResidenceParams = ResidenceParams()) -> dict[str, np.ndarray]:
    """The residence-time figures of each curve of ``c`` (n_curves, n_samples) sampled at ``t``.

    Returns arrays of length n_curves under ``baseline, noise, peak, t_peak_s, mrt_s, t_mean_s,
    tau_s, decay_per_h, returned, fit_points`` plus ``delta`` (the return threshold) and
    ``k_range`` (``"sensor"``, ``"peak"`` or ``"none"``); units and definitions in the module
    docstring.
    """
    t, c = _check(t, c)
    blocks = [_block_metrics(t, c[i:i + BLOCK_CURVES], params)
              for i in range(0, c.shape[0], BLOCK_CURVES)] or [_block_metrics(t, c, params)]
    return {key: np.concatenate([b[key] for b in blocks]) for key in KEYS}


def _block_metrics(t: np.ndarray, c: np.ndarray, params: ResidenceParams) -> dict:
    c = np.ascontiguousarray(c)  # row-major blocks gather by flat index; a no-op for most
    m = c.shape[0]
    baseline, noise = _baseline(c[:, :int(np.searchsorted(t, 0.0))], params.hampel_k)
    delta = np.maximum(params.k_sd * noise, params.floor_ug_m3)

    j0 = int(np.searchsorted(t, 0.0, side="left"))
    ta, ca = t[j0:], c[:, j0:]
    n = ta.size
    if n == 0 or m == 0:
        nan = np.full(m, np.nan)
        return {"baseline": baseline, "noise": noise, "peak": nan, "t_peak_s": nan,
                "mrt_s": nan, "t_mean_s": nan, "tau_s": nan, "decay_per_h": nan,
                "returned": np.zeros(m, bool), "fit_points": np.zeros(m, np.int64),
                "delta": delta, "k_range": np.full(m, "none")}
    complete = np.isfinite(ca.sum(axis=1))  # one read-only pass; most rows have no gap
    ip = _peak_index(c, j0)
    if complete.all():
        has, last_valid = complete, np.full(m, n - 1)
    else:
        has, last_valid = complete.copy(), np.full(m, n - 1)
        gappy = np.flatnonzero(~complete)  # only these rows pay for the NaN handling
        valid = np.isfinite(ca[gappy])
        has[gappy] = valid.any(axis=1)
        ip[gappy] = np.where(valid, ca[gappy], -np.inf).argmax(axis=1)
        last_valid[gappy] = n - 1 - valid[:, ::-1].argmax(axis=1)
    peak = np.where(has, ca[np.arange(m), ip], np.nan)
    t_peak = np.where(has, ta[ip], np.nan)

    # the excess c - baseline is never formed whole: compare c with baseline + delta, and
    # integrate max(c, baseline), taking the baseline's own area off
    mrt, returned = _time_to_baseline(ta, ca, ip, last_valid, baseline + delta, params.hold_s,
                                      gap_free=bool(complete.all()))
    returned &= has & np.isfinite(baseline)

    area, moment, span, span_t = _integrals(ta, np.maximum(ca, baseline[:, None]), complete)
    area -= baseline * span  # NaN stays NaN; a row with a gap takes off its own span only
    moment -= baseline * span_t
    peak_excess = peak - baseline
    with np.errstate(invalid="ignore", divide="ignore"):
        # no excess (peak at the baseline): 0 / 0, whatever the rounding leaves in the area
        some = (area > 0) & (peak_excess > 0)
        t_mean = np.where(some, moment / area, np.nan)
        tau = np.where(some, area / peak_excess, np.nan)

    k, points, k_range = _decay(ta, c, j0, ip, baseline, peak_excess, delta, params)
    return {"baseline": baseline, "noise": noise, "peak": peak, "t_peak_s": t_peak,
            "mrt_s": np.where(returned, mrt, np.nan), "t_mean_s": t_mean, "tau_s": tau,
            "decay_per_h": k, "returned": returned, "fit_points": points, "delta": delta,
            "k_range": k_range}


def _peak_index(c: np.ndarray, j0: int) -> np.ndarray:
    """Column (from ``j0``) of each row's highest sample at or after ``j0``: one pass over
    the whole contiguous rows (several times faster than over the column slice), the slice
    only for rows whose maximum lies before ``j0`` (a spike or a NaN in the baseline)."""
    ip = c.argmax(axis=1) - j0
    early = np.flatnonzero(ip < 0)
    if early.size:
        ip[early] = c[early, j0:].argmax(axis=1)
    return ip


def time_to_baseline(t: np.ndarray, excess: np.ndarray, delta: np.ndarray | float,
                     hold_s: float = ResidenceParams.hold_s) -> tuple[np.ndarray, np.ndarray]:
    """The paper's MRT of curves that are already an excess over their baseline.

    ``t`` (n_samples,) from the release (only ``t >= 0`` is used), ``excess`` (n_curves,
    n_samples), ``delta`` a threshold per curve or one for all. Returns ``(mrt_s, returned)``
    with the definition of ``mrt_s`` in the module docstring (the first sample at or after the
    peak from which the excess stays below ``delta`` for ``hold_s``); NaN and False where the
    curve does not return within its record. For model predictions, which have no noise and no
    pre-release window.
    """
    t, e = _check(t, excess)
    j0 = int(np.searchsorted(t, 0.0, side="left"))
    t, e = t[j0:], e[:, j0:]
    m, n = e.shape
    d = np.broadcast_to(np.asarray(delta, dtype=float), (m,))
    if n == 0 or m == 0:
        return np.full(m, np.nan), np.zeros(m, bool)
    valid = np.isfinite(e)
    has = valid.any(axis=1)
    ip = np.where(valid, e, -np.inf).argmax(axis=1)
    last_valid = n - 1 - valid[:, ::-1].argmax(axis=1)
    mrt, returned = _time_to_baseline(t, e, ip, last_valid, d, hold_s,
                                      gap_free=bool(valid.all()))
    returned &= has
    return np.where(returned, mrt, np.nan), returned


def rtd(t: np.ndarray, c: np.ndarray, baseline: np.ndarray | float
        ) -> tuple[np.ndarray, np.ndarray]:
    """Residence time distribution ``E(t)`` (1/s) and its cumulative ``F(t)`` of each curve.

    Both have the shape of ``c`` (a 1-D ``c`` gives 1-D arrays): 0 before ``t = 0``; from
    there ``E = max(c - baseline, 0) / integral`` and ``F = integral_0^t E dt``, which ends at 1.
    A curve with no positive excess is all NaN.
    """
    one = np.ndim(c) == 1
    t, c = _check(t, c)
    b = np.broadcast_to(np.asarray(baseline, dtype=float), (c.shape[0],))
    j0 = int(np.searchsorted(t, 0.0, side="left"))
    positive = np.clip(c[:, j0:] - b[:, None], 0.0, None)
    cum = _cumulative_integral(t[j0:], positive)
    area = cum[:, -1:] if cum.shape[1] else np.zeros((c.shape[0], 1))
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(area > 0, 1.0 / area, np.nan)
    e_out = np.zeros_like(c)
    f_out = np.zeros_like(c)
    e_out[:, j0:] = positive * scale
    f_out[:, j0:] = cum * scale
    e_out[~np.isfinite(scale[:, 0])] = np.nan
    f_out[~np.isfinite(scale[:, 0])] = np.nan
    return (e_out[0], f_out[0]) if one else (e_out, f_out)


def _check(t, c) -> tuple[np.ndarray, np.ndarray]:
    t = np.asarray(t, dtype=float)
    c = np.atleast_2d(np.asarray(c, dtype=float))
    if t.ndim != 1 or c.ndim != 2 or c.shape[1] != t.size:
        raise ResidenceError(f"t must be (n_samples,) and c (n_curves, n_samples); got t "
                             f"{t.shape} and c {c.shape}")
    if not np.isfinite(t).all() or (np.diff(t) <= 0).any():
        raise ResidenceError("t must be finite and strictly increasing (seconds from the "
                             "release); sort the samples and drop those without a time")
    return t, c


def _nanmedian(x: np.ndarray) -> np.ndarray:
    """Median of each row over its non-NaN values (NaN for a row without any)."""
    m, n = x.shape
    if n == 0:
        return np.full(m, np.nan)
    ordered = np.sort(x, axis=1)  # NaN sorts last
    count = n - np.isnan(x).sum(axis=1)
    lo = np.take_along_axis(ordered, np.maximum((count - 1) // 2, 0)[:, None], axis=1)[:, 0]
    hi = np.take_along_axis(ordered, np.minimum(count // 2, n - 1)[:, None], axis=1)[:, 0]
    return np.where(count > 0, 0.5 * (lo + hi), np.nan)


def _baseline(window: np.ndarray, hampel_k: float) -> tuple[np.ndarray, np.ndarray]:
    med = _nanmedian(window)
    dev = np.abs(window - med[:, None])
    scaled = MAD_TO_SD * _nanmedian(dev)
    with np.errstate(invalid="ignore"):
        spike = dev > hampel_k * scaled[:, None]
    filtered = np.where(spike, med[:, None], window)
    baseline = _nanmedian(filtered)
    noise = MAD_TO_SD * _nanmedian(np.abs(filtered - baseline[:, None]))
    return baseline, noise


def _time_to_baseline(t, level, ip, last_valid, threshold, hold_s, *, gap_free=False
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Time of the first valid sample after the peak from which every valid sample for
    ``hold_s`` is below ``threshold`` (per row), the curve's record reaching that far; NaN
    where none. ``gap_free``: no row has a missing sample."""
    n = level.shape[1]
    with np.errstate(invalid="ignore"):
        below = level < threshold[:, None]  # NaN compares False both ways: neither below nor
        breaks = ~below if gap_free else level >= threshold[:, None]  # a break
    idx = np.arange(n)
    end = np.searchsorted(t, t + hold_s - 1e-9, side="left")  # first sample a hold later
    starts = int(np.searchsorted(end, n))  # samples whose hold ends inside the record
    if starts == 0:  # the record is shorter than the hold: no curve can return in it
        return np.full(level.shape[0], np.nan), np.zeros(level.shape[0], bool)
    end = end[:starts]
    span = int(end[0])
    # held at j: no break from j to end[j] (j itself is below, so it is no break)
    if (end - idx[:starts] == span).all():  # evenly sampled (at least where a hold fits)
        held = ~_window_any(breaks, span + 1)[:, :starts]  # a shorter last step fits more
    else:
        seen = np.cumsum(breaks, axis=1, dtype=np.int64)
        held = seen[:, end] == seen[:, :starts]
    held &= below[:, :starts]
    first, last = int(ip.min()), min(int(ip.max()), starts)  # the peaks lie in first:last
    held[:, :first] = False
    held[:, first:last] &= idx[None, first:last] >= ip[:, None]
    if (last_valid < n - 1).any():
        held &= end[None, :] <= last_valid[:, None]
    returned = held.any(axis=1)
    return np.where(returned, t[held.argmax(axis=1)], np.nan), returned


def _window_any(flags: np.ndarray, width: int) -> np.ndarray:
    """``out[:, j] = flags[:, j:j + width].any(axis=1)`` for every full window, by doubling."""
    cover, size = flags, 1
    while 2 * size <= width:
        cover = cover[:, :-size] | cover[:, size:]
        size *= 2
    count = flags.shape[1] - width + 1
    return cover[:, :count] | cover[:, width - size:width - size + count]


def _trapezoid_weights(t: np.ndarray) -> np.ndarray:
    """Weights ``w`` with ``f @ w`` the trapezoid integral over ``t`` of gap-free rows."""
    w = np.zeros(t.size)
    if t.size > 1:
        dt = np.diff(t)
        w[:-1] += 0.5 * dt
        w[1:] += 0.5 * dt
    return w


def _gappy_weights(t: np.ndarray, valid: np.ndarray) -> np.ndarray:
    m, n = valid.shape
    idx = np.arange(n)
    prev = np.maximum.accumulate(np.where(valid, idx, -1), axis=1)
    prev = np.concatenate([np.full((m, 1), -1), prev[:, :-1]], axis=1)
    nxt = np.minimum.accumulate(np.where(valid, idx, n)[:, ::-1], axis=1)[:, ::-1]
    nxt = np.concatenate([nxt[:, 1:], np.full((m, 1), n)], axis=1)
    tp = np.concatenate([t, [np.nan]])
    left = np.where(prev >= 0, t[None, :] - tp[prev], 0.0)
    right = np.where(nxt < n, tp[np.minimum(nxt, n)] - t[None, :], 0.0)
    return np.where(valid, 0.5 * (left + right), 0.0)


def _integrals(t: np.ndarray, f: np.ndarray, complete: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Trapezoid integrals over ``t`` of each row of ``f`` and of ``t * f``, across gaps, and
    those of 1 and ``t`` over the same samples (the span a row with a gap covers: from its
    first valid sample to its last, not the whole ``t``)."""
    w = _trapezoid_weights(t)
    both = np.stack([w, w * t], axis=1)  # one pass over f for both integrals
    first, second = (f @ both).T.copy()  # a row with a gap comes out NaN: done again below
    span, span_t = np.full(f.shape[0], w.sum()), np.full(f.shape[0], w @ t)
    if complete.all():
        return first, second, span, span_t
    gappy = ~complete
    sub = f[gappy]
    valid = np.isfinite(sub)
    weights = _gappy_weights(t, valid)
    weighted = weights * np.where(valid, sub, 0.0)
    first[gappy] = weighted.sum(axis=1)
    second[gappy] = weighted @ t
    span[gappy] = weights.sum(axis=1)
    span_t[gappy] = weights @ t
    return first, second, span, span_t


def _cumulative_integral(t: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Running trapezoid integral of each row over its valid samples, held over gaps."""
    m, n = f.shape
    if n == 0:
        return np.zeros_like(f)
    valid = np.isfinite(f)
    idx = np.arange(n)
    prev = np.maximum.accumulate(np.where(valid, idx, -1), axis=1)
    prev = np.concatenate([np.full((m, 1), -1), prev[:, :-1]], axis=1)
    p = np.maximum(prev, 0)
    seg = 0.5 * (np.take_along_axis(f, p, axis=1) + f) * (t[None, :] - t[p])
    return np.cumsum(np.where(valid & (prev >= 0), seg, 0.0), axis=1)


def _fit_window(level, ip, lower, upper) -> tuple[np.ndarray, int, int]:
    """Samples from the peak ``ip`` up to the first valid one below ``lower`` that lie in
    ``[lower, upper]`` (both per row), as a mask over the columns ``a:b`` that can hold any.

    Before that first low sample every valid sample is at or above ``lower`` already, so the
    mask is the stretch ``ip <= j < stop`` where ``level <= upper`` (NaN compares False).
    """
    n = level.shape[1]
    a = int(ip.min())
    after = np.arange(a, n)[None, :] >= ip[:, None]
    with np.errstate(invalid="ignore"):
        low = level[:, a:] < _bound(lower)
        low &= after
        found = low.any(axis=1)
        stop = np.where(found, low.argmax(axis=1) + a, n)
        b = int(stop.max())
        inside = level[:, a:b] <= _bound(upper)
    inside &= after[:, :b - a]
    if found.any():
        inside &= np.arange(a, b)[None, :] < stop[:, None]
    return inside, a, b


def _bound(per_row: np.ndarray) -> np.ndarray | float:
    """A per-row bound to compare a matrix with: one number when every row has the same
    (a scalar comparison is several times faster than a broadcast one)."""
    first = per_row[0] if per_row.size else 0.0
    return float(first) if (per_row == first).all() else per_row[:, None]


def _log_slope(t, c, col0, baseline, use) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares slope of ``ln(c - baseline)`` on ``t`` over the ``use`` samples of each
    row, and how many there were; ``use`` covers the columns from ``col0`` of the contiguous
    ``c``. Only those samples are gathered (a fraction of the window),
    so the logarithm and the sums run over them alone: rows in order, each row's samples one
    run, summed by ``reduceat`` over the rows that have any."""
    m, width = use.shape
    points = np.count_nonzero(use, axis=1)
    flat = np.flatnonzero(use)
    if flat.size == 0:
        return np.full(m, np.nan), points
    rows = np.repeat(np.arange(m), points)
    cols = flat - rows * width
    tc = t[cols] - (t.mean() if t.size else 0.0)  # centred for the sums' precision
    with np.errstate(invalid="ignore", divide="ignore"):
        at = flat + rows * (c.shape[1] - width) + col0  # the same samples in the whole rows
        y = np.log(np.fmax(c.ravel()[at] - baseline[rows], np.finfo(float).tiny))
        some = points > 0
        starts = (np.cumsum(points) - points)[some]  # strictly increasing: one run per row
        st, stt, sy, sty = (np.zeros(m) for _ in range(4))
        for total, values in ((st, tc), (stt, tc * tc), (sy, y), (sty, y * tc)):
            total[some] = np.add.reduceat(values, starts)
        return (points * sty - st * sy) / (points * stt - st * st), points


def _decay(t, c, j0, ip, baseline, peak_excess, delta, params: ResidenceParams):
    """The decay rate of each row; ``c`` is the whole contiguous block and ``t``, ``ip`` count
    from its column ``j0`` (the release)."""
    m = c.shape[0]
    # without a baseline the sensor range fits ln(c): its baseline, unknown, is taken as 0
    base = np.where(np.isfinite(baseline), baseline, 0.0)
    # the reading in the sensor range and above the baseline (so the log is defined)
    lower = np.fmax(np.full(m, params.fit_lower), np.nextafter(base, np.inf))
    use, a, b = _fit_window(c[:, j0:], ip, lower, np.full(m, params.fit_upper))
    slope, points = _log_slope(t[a:b], c, j0 + a, base, use)
    use_sensor = points >= MIN_FIT_POINTS
    if not use_sensor.all():
        rows = ~use_sensor
        share, base, sub = peak_excess[rows], baseline[rows], c[rows]
        low = np.maximum(PEAK_RANGE_LOWER_DELTAS * delta[rows], PEAK_RANGE_LOWER_SHARE * share)
        use, a, b = _fit_window(sub[:, j0:], ip[rows], base + np.maximum(low, np.finfo(float).tiny),
                                base + PEAK_RANGE_UPPER * share)
        slope[rows], points[rows] = _log_slope(t[a:b], sub, j0 + a, base, use)
    ok = points >= MIN_FIT_POINTS
    k = np.where(ok, -slope * 3600.0, np.nan)
    k_range = np.where(use_sensor, "sensor", np.where(ok, "peak", "none"))
    return k, points.astype(np.int64), k_range
