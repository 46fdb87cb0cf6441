"""Residence-time figures at the edges of their definitions (residence.metrics docstring).

Every expected number is worked out by hand from the module docstring: trapezoids summed by
hand, medians of a few samples, the crossing ``ln(A / delta) / k`` of a decay rounded up to the
next 1 Hz sample, ``1/k`` for the first moment and tau of ``B + A exp(-k t)``. The curves are
noise-free with a constant pre-release window, so ``noise`` is 0 and ``delta`` the 1 ug/m3 floor
unless a test says otherwise.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from aerosafe_daq.residence.metrics import (
    ResidenceError,
    ResidenceParams,
    residence_metrics,
    rtd,
    time_to_baseline,
)

KEYS = ("baseline", "noise", "peak", "t_peak_s", "mrt_s", "t_mean_s", "tau_s", "decay_per_h",
        "returned", "fit_points", "delta", "k_range")
FLOAT_KEYS = ("baseline", "noise", "peak", "t_peak_s", "mrt_s", "t_mean_s", "tau_s",
              "decay_per_h", "delta")
T = np.arange(-60.0, 601.0)  # 60 s before the release, 10 min after, 1 Hz
BASE = 5.0
MAD = 1.4826  # scaled MAD of a window whose absolute deviations have median 1


def decay(amplitude, k_per_s, t=T, base=BASE, start_s=0.0):
    """``base + A exp(-k (t - start))`` from ``start``, the bare baseline before."""
    u = np.clip(t - start_s, 0.0, None)
    return base + np.where(t >= start_s, amplitude * np.exp(-k_per_s * u), 0.0)


def step(t, high_until, base=BASE, height=100.0):
    """``height`` over the baseline from t = 0 until ``high_until`` (excluded), then baseline."""
    return np.where((t >= 0) & (t < high_until), base + height, base)


def assert_dtypes(r, m):
    assert set(r) == set(KEYS)
    for key in KEYS:
        assert r[key].shape == (m,), key
    for key in FLOAT_KEYS:
        assert r[key].dtype == np.float64, key
    assert r["returned"].dtype == np.bool_
    assert r["fit_points"].dtype.kind == "i"
    assert r["k_range"].dtype.kind == "U"


# --- records that hold (almost) nothing after the release ---------------------------------

def test_a_record_without_a_sample_after_the_release_has_only_its_baseline():
    t = np.arange(-60.0, 0.0)
    flat = np.full(t.size, BASE)
    wobbly = np.where(np.arange(t.size) % 2, 6.0, 4.0)  # median 5, every |deviation| 1
    r = residence_metrics(t, np.stack([flat, wobbly]))
    assert_dtypes(r, 2)
    np.testing.assert_array_equal(r["baseline"], [5.0, 5.0])
    np.testing.assert_allclose(r["noise"], [0.0, MAD])
    np.testing.assert_allclose(r["delta"], [1.0, 3 * MAD])  # max(3 sd, 1 ug/m3)
    for key in ("peak", "t_peak_s", "mrt_s", "t_mean_s", "tau_s", "decay_per_h"):
        assert np.isnan(r[key]).all(), key
    assert not r["returned"].any()
    np.testing.assert_array_equal(r["fit_points"], [0, 0])
    assert list(r["k_range"]) == ["none", "none"]

    mrt, back = time_to_baseline(t, np.zeros((3, t.size)), 1.0)
    assert mrt.shape == back.shape == (3,)
    assert mrt.dtype == np.float64 and back.dtype == np.bool_
    assert np.isnan(mrt).all() and not back.any()

    e, f = rtd(t, np.stack([flat, wobbly, flat]), 5.0)  # nothing to integrate: all NaN
    assert e.shape == f.shape == (3, t.size)
    assert np.isnan(e).all() and np.isnan(f).all()


def test_one_sample_after_the_release_gives_the_peak_and_nothing_integrated():
    t = np.array([-3.0, -2.0, -1.0, 0.0])
    r = residence_metrics(t, [5.0, 5.0, 5.0, 105.0])
    assert_dtypes(r, 1)
    assert r["peak"][0] == 105.0 and r["t_peak_s"][0] == 0.0 and r["baseline"][0] == 5.0
    # a single sample spans no time: no area, so neither a first moment nor tau
    assert np.isnan(r["t_mean_s"][0]) and np.isnan(r["tau_s"][0])
    assert not r["returned"][0] and np.isnan(r["mrt_s"][0])  # no room for the 30 s hold
    assert r["k_range"][0] == "none" and np.isnan(r["decay_per_h"][0])
    assert r["fit_points"][0] == 0  # 105 is above 0.8 of the 100 ug/m3 peak excess


def test_two_samples_after_the_release_are_one_trapezoid():
    t = np.array([-2.0, -1.0, 0.0, 10.0])
    r = residence_metrics(t, [5.0, 5.0, 105.0, 55.0])
    # excess 100, 50 over 10 s: area 10 (100 + 50) / 2 = 750; t e: 0, 500 -> 2500
    assert r["t_mean_s"][0] == pytest.approx(2500 / 750)
    assert r["tau_s"][0] == pytest.approx(750 / 100)


def test_an_uneven_time_base_is_integrated_by_hand():
    t = np.array([-2.0, -1.0, 0.0, 2.0, 6.0])
    c = BASE + np.array([0.0, 0.0, 8.0, 4.0, 0.0])
    r = residence_metrics(t, c)
    # area: 2 (8 + 4) / 2 + 4 (4 + 0) / 2 = 20; t e = 0, 8, 0: 2 (0 + 8) / 2 + 4 (8 + 0) / 2 = 24
    assert r["t_mean_s"][0] == pytest.approx(24 / 20)
    assert r["tau_s"][0] == pytest.approx(20 / 8)
    e, f = rtd(t, c, BASE)
    np.testing.assert_allclose(e, [0, 0, 8 / 20, 4 / 20, 0])
    # F: 0 at t = 0, then 2 (0.4 + 0.2) / 2 = 0.6, then 0.6 + 4 (0.2 + 0) / 2 = 1
    np.testing.assert_allclose(f, [0, 0, 0, 0.6, 1.0])


def test_a_small_curve_still_gets_its_first_moment_and_tau():
    """Peak excess 0.02 ug/m3 and area 0.4 (A / k): t_mean = tau = 1/k = 20 s (the 1 s
    trapezoids are off by k^2 h^2 / 12, about 2e-4)."""
    c = decay(0.02, 0.05)
    r = residence_metrics(T, c)
    assert r["t_mean_s"][0] == pytest.approx(20.0, rel=1e-3)
    assert r["tau_s"][0] == pytest.approx(20.0, rel=1e-3)
    e, f = rtd(T, c, BASE)
    after = T >= 0
    assert np.trapezoid(e[after], T[after]) == pytest.approx(1.0)
    assert f[-1] == pytest.approx(1.0)


# --- the peak and the return ---------------------------------------------------------------

def test_pre_release_samples_above_the_peak_are_not_the_peak():
    # one baseline sample at 2000, above either peak (the Hampel filter replaces it)
    near = decay(800.0, 0.01)
    far = decay(300.0, 0.01, start_s=20.0)  # the puff reaches it 20 s after the release
    c = np.stack([near, far])
    c[:, 30] = 2000.0
    r = residence_metrics(T, c)
    np.testing.assert_array_equal(r["peak"], [805.0, 305.0])
    np.testing.assert_array_equal(r["t_peak_s"], [0.0, 20.0])
    np.testing.assert_array_equal(r["baseline"], [BASE, BASE])


def test_time_to_baseline_ignores_a_return_before_the_release():
    """500 until t = -40, then under delta for 40 s before t = 0: counting that window the
    curve would 'return' at -40. From t = 0 it is ``100 exp(-0.01 t)``: ln(100/3)/0.01 =
    350.7 s, the sample at 351 s."""
    excess = np.where(T < -40, 500.0, np.where(T < 0, 0.0, 100.0 * np.exp(-0.01 * T)))
    mrt, back = time_to_baseline(T, excess[None], 3.0, hold_s=30.0)
    assert back[0] and mrt[0] == 351.0


def test_a_missing_sample_before_the_peak_is_not_the_peak():
    t = np.arange(0.0, 601.0)
    excess = np.where(t < 60, 0.0, 80.0 * np.exp(-0.01 * (t - 60)))
    excess[5] = np.nan  # during the puff's travel
    mrt, back = time_to_baseline(t, excess[None], 3.0, hold_s=30.0)
    # 60 + ln(80/3) / 0.01 = 60 + 328.3: the sample at 389 s
    assert back[0] and mrt[0] == 60 + math.ceil(math.log(80 / 3) / 0.01) == 389


def test_a_curve_that_never_reaches_delta_returns_at_its_peak():
    """The first sample at or after the peak from which the excess stays below delta is the
    peak itself when the peak is below delta."""
    t = np.arange(0.0, 31.0)  # the record holds exactly one 30 s hold
    mrt, back = time_to_baseline(t, np.zeros((1, t.size)), 1.0, hold_s=30.0)
    assert back[0] and mrt[0] == 0.0
    t = np.arange(0.0, 601.0)
    bump = np.where(t == 5, 0.5, 0.0)  # a puff that barely reaches this sensor, at 5 s
    late = np.where(t < 50, 0.0, 100.0 * np.exp(-0.01 * (t - 50)))
    mrt, back = time_to_baseline(t, np.stack([bump, late]), 3.0, hold_s=30.0)
    assert back.all()
    np.testing.assert_array_equal(mrt, [5.0, 50 + math.ceil(math.log(100 / 3) / 0.01)])


def test_an_excess_equal_to_delta_is_not_below_it():
    """Below means strictly below: one sample exactly at delta breaks a hold."""
    t = np.arange(0.0, 201.0)
    excess = np.where(t == 0, 10.0, 1.0)
    excess[20] = 3.0  # exactly delta
    mrt, _ = time_to_baseline(t, excess[None], 3.0, hold_s=30.0)
    assert mrt[0] == 21.0
    gappy = excess.copy()
    gappy[150] = np.nan  # a missing sample long after the return
    mrt, _ = time_to_baseline(t, gappy[None], 3.0, hold_s=30.0)
    assert mrt[0] == 21.0


def test_a_dip_one_sample_shorter_than_the_hold_is_not_a_return():
    """Under delta from 100 s to 129 s, above at 130 s: the samples from 100 to 100 + 30 s are
    not all below, so the return is at 131 s."""
    t = np.arange(0.0, 601.0)
    excess = np.where((t >= 100) & (t < 130) | (t >= 131), 1.0, 10.0)
    mrt, back = time_to_baseline(t, excess[None], 3.0, hold_s=30.0)
    assert back[0] and mrt[0] == 131.0


def test_a_hold_may_end_on_the_last_sample_but_not_in_a_missing_tail():
    t = np.arange(-60.0, 301.0)
    ends_on_last = step(t, 270.0)  # back at 270 s, the hold ends on the record's last sample
    r = residence_metrics(t, ends_on_last)
    assert r["returned"][0] and r["mrt_s"][0] == 270.0
    tail_fits = step(t, 220.0)
    tail_fits[t > 250] = np.nan  # the sensor stopped at 250 s: the 220 s hold ends on it
    tail_short = step(t, 222.0)
    tail_short[t > 250] = np.nan  # back at 222 s, its hold would end at 252 s, not recorded
    silent = np.where(t < 0, BASE, np.nan)  # recorded nothing after the release
    r = residence_metrics(t, np.stack([ends_on_last, tail_fits, tail_short, silent]))
    np.testing.assert_array_equal(r["returned"], [True, True, False, False])
    np.testing.assert_array_equal(r["mrt_s"], [270.0, 220.0, np.nan, np.nan])
    np.testing.assert_array_equal(r["peak"], [105.0, 105.0, 105.0, np.nan])
    np.testing.assert_array_equal(r["t_peak_s"], [0.0, 0.0, 0.0, np.nan])
    np.testing.assert_array_equal(r["baseline"], [BASE] * 4)
    for key in ("t_mean_s", "tau_s", "decay_per_h"):
        assert np.isnan(r[key][3]), key
    assert r["k_range"][3] == "none"


def test_time_to_baseline_hold_at_the_end_of_the_record_or_of_the_valid_samples():
    t = np.arange(0.0, 301.0)
    ends_on_last = np.where(t < 270, 10.0, 0.0)
    last_missing = ends_on_last.copy()
    last_missing[-1] = np.nan  # the hold from 270 s would end on this missing sample
    mrt, back = time_to_baseline(t, np.stack([ends_on_last, last_missing]), 3.0, hold_s=30.0)
    np.testing.assert_array_equal(back, [True, False])
    np.testing.assert_array_equal(mrt, [270.0, np.nan])
    fits = np.where(t < 220, 10.0, np.where(t <= 250, 0.0, np.nan))  # last valid at 250 s
    short = np.where(t < 222, 10.0, np.where(t <= 250, 0.0, np.nan))
    mrt, back = time_to_baseline(t, np.stack([fits, short]), 3.0, hold_s=30.0)
    np.testing.assert_array_equal(back, [True, False])
    np.testing.assert_array_equal(mrt, [220.0, np.nan])


def mrt_by_definition(t, excess, delta, hold_s):
    """The docstring's MRT, one sample at a time."""
    keep = t >= 0
    t, e = t[keep], excess[keep]
    valid = np.isfinite(e)
    if not valid.any():
        return np.nan
    peak = np.flatnonzero(valid & (e == np.nanmax(e)))[0]
    last = t[valid][-1]
    for j in range(peak, t.size):
        if not valid[j] or e[j] >= delta:
            continue
        if last < t[j] + hold_s:
            return np.nan
        window = valid & (t >= t[j]) & (t <= t[j] + hold_s)
        if (e[window] < delta).all():
            return t[j]
    return np.nan


@pytest.mark.parametrize("gaps", [False, True])
def test_the_return_agrees_with_the_definition_sample_by_sample(gaps):
    """Random excesses that cross delta now and then, for holds of many sample counts, on a 1 Hz
    grid and on one that turns to 0.5 s (where every ``t_j + hold`` is a sample)."""
    rng = np.random.default_rng(7)
    grids = [np.arange(0.0, 400.0), np.concatenate([np.arange(0.0, 200.0),
                                                    np.arange(200.0, 400.0, 0.5)])]
    outcomes = set()
    for t in grids:
        above = rng.uniform(0.005, 0.1, (40, 1))  # each curve its own share above delta
        excess = np.where(rng.random((40, t.size)) < above, 5.0, 0.5)
        excess[:, 0] = 10.0
        if gaps:
            excess[rng.random(excess.shape) < 0.05] = np.nan
        for hold_s in (1.0, 2.0, 3.0, 5.0, 8.0, 16.0, 20.0, 31.0, 32.0, 40.0, 47.0, 64.0):
            mrt, back = time_to_baseline(t, excess, 3.0, hold_s=hold_s)
            expected = [mrt_by_definition(t, row, 3.0, hold_s) for row in excess]
            np.testing.assert_array_equal(mrt, expected, err_msg=f"hold {hold_s}")
            np.testing.assert_array_equal(back, np.isfinite(expected))
            outcomes.update(back)
    assert outcomes == {True, False}  # some return, some do not


# --- the baseline window -------------------------------------------------------------------

def with_window(window, after=(105.0, 55.0)):
    t = np.arange(-len(window), len(after), dtype=float)
    return residence_metrics(t, np.concatenate([window, after]))


def test_the_hampel_filter_replaces_baseline_spikes_by_the_median():
    """Window 3, 4, 6, 7, 40, 41: median 6.5, deviations 3.5 2.5 0.5 0.5 33.5 34.5, MAD 3, so
    beyond 3 * 1.4826 * 3 = 13.3: 40 and 41 become 6.5. Filtered: 3 4 6 6.5 6.5 7, median 6.25;
    deviations 3.25 2.25 0.25 0.25 0.25 0.75, median 0.5: noise 0.7413."""
    r = with_window([3.0, 4.0, 6.0, 7.0, 40.0, 41.0])
    assert r["baseline"][0] == pytest.approx(6.25)
    assert r["noise"][0] == pytest.approx(0.5 * MAD)
    assert r["delta"][0] == pytest.approx(1.5 * MAD)


def test_a_sample_exactly_hampel_k_mads_away_is_kept():
    """Window 4 8 8 12 x: median 8, MAD 4; x = 8 + 3 * (1.4826 * 4) is not *further* than
    3 scaled MADs, so it stays: noise 1.4826 * median(4 0 0 4 17.8) = 1.4826 * 4."""
    x = 8.0 + 3.0 * (MAD * 4.0)
    assert x - 8.0 == 3.0 * (MAD * 4.0)  # the deviation is exactly the threshold
    r = with_window([4.0, 8.0, 8.0, 12.0, x])
    assert r["baseline"][0] == 8.0
    assert r["noise"][0] == pytest.approx(4 * MAD)


@pytest.mark.parametrize(("window", "baseline", "noise"), [
    ([4.0, 5.0, 9.0], 5.0, MAD),  # odd: the middle one; deviations 1 0 4, 9 is no spike
    ([4.0, 6.0], 5.0, MAD),  # even: the mean of the middle two; deviations 1 1
    ([7.0], 7.0, 0.0),  # one sample
    ([np.nan, 7.0, np.nan], 7.0, 0.0),  # missing samples do not count
    ([4.0, np.nan, 6.0, np.nan], 5.0, MAD),
    ([np.nan, np.nan], np.nan, np.nan),  # no baseline at all
])
def test_the_baseline_is_the_median_of_the_valid_window(window, baseline, noise):
    r = with_window(window)
    np.testing.assert_allclose(r["baseline"][0], baseline)
    np.testing.assert_allclose(r["noise"][0], noise)


# --- integrals over gaps -------------------------------------------------------------------

def test_gaps_are_bridged_and_a_gappy_curve_spans_its_valid_samples_only():
    """Excess over the 5 ug/m3 baseline at t = 0..4 s (- missing), by hand:
    10 8 - 4 2: area 9 + 12 + 3 = 24, t e: 0 8 - 12 8 -> 4 + 20 + 10 = 34;
    - - 10 6 2: area 8 + 4 = 12, t e: 20 18 8 -> 19 + 13 = 32;
    10 6 2 - -: area 12, t e: 0 6 4 -> 3 + 5 = 8."""
    t = np.array([-2.0, -1.0, 0.0, 1.0, 2.0, 3.0, 4.0])
    nan = np.nan
    excess = np.array([[10, 8, nan, 4, 2], [nan, nan, 10, 6, 2], [10, 6, 2, nan, nan]])
    c = np.hstack([np.zeros((3, 2)), excess]) + BASE
    r = residence_metrics(t, c)
    np.testing.assert_allclose(r["t_mean_s"], [34 / 24, 32 / 12, 8 / 12])
    np.testing.assert_allclose(r["tau_s"], [24 / 10, 12 / 10, 12 / 10])
    e, f = rtd(t, c, BASE)
    np.testing.assert_allclose(f[:, -1], [1.0, 1.0, 0.5 * (6 + 2) / 12 + 0.5 * (10 + 6) / 12])


# --- the decay fit -------------------------------------------------------------------------

def test_a_fit_of_exactly_five_points_both_range_ends_included():
    """``1600 * 2^-t`` with the sensor range 100..1600: 1600 800 400 200 100, five points,
    the range ends included; k = ln 2 per second. ``150 * 2^-t`` has one point in the sensor
    range and three (75 37.5 18.75) between 0.8 and 0.1 of its peak: no fit."""
    t = np.arange(-10.0, 121.0)
    after = np.clip(t, 0, None)
    five = np.where(t >= 0, 1600.0 * 0.5 ** after, 0.0)
    one = np.where(t >= 0, 150.0 * 0.5 ** after, 0.0)
    r = residence_metrics(t, np.stack([five, one]),
                          ResidenceParams(fit_upper=1600.0, fit_lower=100.0))
    assert list(r["k_range"]) == ["sensor", "none"]
    np.testing.assert_array_equal(r["fit_points"], [5, 3])
    assert r["fit_points"].dtype.kind == "i"
    assert r["decay_per_h"][0] == pytest.approx(math.log(2) * 3600, rel=1e-9)
    assert np.isnan(r["decay_per_h"][1])


@pytest.mark.parametrize(("amplitude", "floor", "points"), [
    # 60 e^-0.1t, delta 2: from 0.8 * 60 = 48 (t = 3) down to max(5 * 2, 6) = 10 (t = 17)
    (60.0, 2.0, 15),
    # 90 e^-0.1t, delta 1: from 72 (t = 3) down to max(5 * 1, 9) = 9 (t = 23)
    (90.0, 1.0, 21),
])
def test_the_peak_range_runs_from_0_8_of_the_peak_to_5_deltas_or_0_1_of_it(amplitude, floor,
                                                                          points):
    r = residence_metrics(T, decay(amplitude, 0.1), ResidenceParams(floor_ug_m3=floor))
    assert r["delta"][0] == floor
    assert r["k_range"][0] == "peak" and r["fit_points"][0] == points
    assert r["decay_per_h"][0] == pytest.approx(360.0, rel=1e-9)


# --- no warnings, any input type, any number of curves -------------------------------------

def test_flat_and_empty_curves_raise_no_warning():
    t = np.concatenate([np.arange(-60.0, 0.0),
                        np.sort(np.random.default_rng(1).uniform(0.0, 600.0, 500))])
    good = decay(800.0, 0.01, t)
    silent = np.where(t < 0, BASE, np.nan)
    flat = np.full(t.size, 0.1)  # at its own baseline: no excess anywhere
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = residence_metrics(t, np.stack([good, silent, flat]))
        e, f = rtd(t, np.stack([good, flat]), [BASE, 0.1])
        e_one, f_one = rtd(T, np.full(T.size, BASE), BASE)
    assert np.isfinite(r["tau_s"][0]) and np.isnan(r["tau_s"][1:]).all()
    assert list(r["k_range"]) == ["sensor", "none", "none"]
    assert np.isnan(e[1]).all() and np.isnan(f[1]).all()
    assert np.isnan(e_one).all() and np.isnan(f_one).all()
    after = t >= 0
    assert np.trapezoid(e[0, after], t[after]) == pytest.approx(1.0, rel=1e-12)
    assert f[0, -1] == pytest.approx(1.0, rel=1e-15)


@pytest.mark.parametrize("level", [0.1, 0.3, 1.1, 5.0, 17.3])
def test_a_flat_curve_has_no_first_moment(level):
    """No excess: integral(t e+) / integral(e+) is 0 / 0, whatever the rounding of the
    baseline's own area."""
    uneven = np.concatenate([np.arange(-60.0, 0.0),
                             np.sort(np.random.default_rng(1).uniform(0.0, 600.0, 500))])
    for t in (T, uneven):
        r = residence_metrics(t, np.full(t.size, level))
        assert np.isnan(r["t_mean_s"][0]) and np.isnan(r["tau_s"][0])


def test_integer_input_gives_the_figures_of_float_input():
    t = list(range(-10, 300))
    c = [[5] * 10 + [5 + int(900 * math.exp(-0.02 * s)) for s in range(300)],
         [5] * 10 + [5 + int(60 * math.exp(-0.02 * s)) for s in range(300)]]
    floats = residence_metrics(np.array(t, float), np.array(c, float))
    ints = residence_metrics(t, c)
    for key in KEYS:
        np.testing.assert_array_equal(ints[key], floats[key], err_msg=key)
    for got, want in zip(rtd(t, c, 5), rtd(np.array(t, float), np.array(c, float), 5.0),
                         strict=True):
        np.testing.assert_array_equal(got, want)
    excess = [[int(100 * math.exp(-0.02 * s)) for s in range(300)]]
    np.testing.assert_array_equal(time_to_baseline(t[10:], excess, 3),
                                  time_to_baseline(np.array(t[10:], float),
                                                   np.array(excess, float), 3.0))


def test_more_than_one_block_of_curves_equals_one_curve_at_a_time():
    rng = np.random.default_rng(5)
    amplitude = rng.uniform(40.0, 3000.0, 300)
    k = rng.uniform(0.005, 0.03, 300)
    c = BASE + np.where(T >= 0, amplitude[:, None] * np.exp(-k[:, None] * np.clip(T, 0, None)), 0)
    c += rng.normal(0.0, 0.3, c.shape)
    c[rng.random(c.shape) < 0.02] = np.nan
    c[::7] = np.where(np.isnan(c[::7]), BASE, c[::7])  # every 7th curve without a gap
    together = residence_metrics(T, c)
    assert_dtypes(together, 300)
    for i in range(c.shape[0]):
        alone = residence_metrics(T, c[i])
        for key in KEYS:  # the same up to the rounding of a longer matrix product
            if key in FLOAT_KEYS:
                np.testing.assert_allclose(together[key][i], alone[key][0], rtol=1e-10,
                                           err_msg=key)
            else:
                assert together[key][i] == alone[key][0], key


def test_more_curves_than_samples_gives_a_figure_for_every_curve():
    """Blocks are counted in curves, not samples: 600 curves of a 100-sample record (10 s
    steps, 30 s before the release) are 3 blocks, each curve its own decay."""
    t = np.arange(-30.0, 970.0, 10.0)
    k = np.linspace(0.005, 0.02, 600)
    c = BASE + np.where(t >= 0, 500.0 * np.exp(-k[:, None] * np.clip(t, 0, None)), 0.0)
    r = residence_metrics(t, c)
    assert r["peak"].shape == (600,) and np.all(r["peak"] == BASE + 500.0)
    # no noise: delta is the 1 ug/m3 floor, and the return the first 10 s step past
    # ln(500 / 1) / k; the slowest curves' 30 s hold does not fit in the record: not returned
    crossing = np.log(500.0) / k
    fits = np.ceil(crossing / 10.0) * 10.0 + 30.0 <= t[-1]
    assert fits.any() and not fits.all()
    np.testing.assert_array_equal(r["returned"], fits)
    np.testing.assert_array_equal(r["mrt_s"][fits], np.ceil(crossing[fits] / 10.0) * 10.0)


def test_zero_curves_give_empty_figures():
    r = residence_metrics(T, np.empty((0, T.size)))
    assert_dtypes(r, 0)
    mrt, back = time_to_baseline(T, np.empty((0, T.size)), 1.0)
    assert mrt.shape == back.shape == (0,)
    e, f = rtd(T, np.empty((0, T.size)), 1.0)
    assert e.shape == f.shape == (0, T.size)


# --- input checks --------------------------------------------------------------------------

@pytest.mark.parametrize(("t", "c", "shapes"), [
    (np.arange(11.0), np.zeros((2, 10)), r"got t \(11,\) and c \(2, 10\)"),
    (np.arange(10.0)[None], np.zeros((1, 10)), r"got t \(1, 10\) and c \(1, 10\)"),
    (np.arange(10.0), np.zeros((1, 2, 10)), r"got t \(10,\) and c \(1, 2, 10\)"),
])
def test_a_bad_shape_is_refused_naming_both_shapes(t, c, shapes):
    for call in (lambda: residence_metrics(t, c), lambda: time_to_baseline(t, c, 1.0),
                 lambda: rtd(t, c, 0.0)):
        with pytest.raises(ResidenceError,
                           match=r"^t must be \(n_samples,\) and c \(n_curves, n_samples\); "
                                 + shapes + "$"):
            call()


@pytest.mark.parametrize("t", [
    [0.0, 1.0, 1.0, 2.0],  # a repeated time
    [0.0, 2.0, 1.0, 3.0],  # out of order
    [0.0, np.nan, 2.0, 3.0],  # a missing time
])
def test_times_must_be_finite_and_strictly_increasing(t):
    with pytest.raises(ResidenceError, match=r"^t must be finite and strictly increasing \("
                                             r"seconds from the release\); sort the samples "
                                             r"and drop those without a time$"):
        residence_metrics(t, np.ones(4))
