"""The MRT of curves that are already an excess (model predictions), against its definition.

The MRT is the time of the first sample at or after the peak from which the excess stays
below ``delta`` for ``hold_s``, the record reaching that far (residence.metrics docstring).
For a decay ``A exp(-k t)`` sampled every second the crossing is ``ln(A / delta) / k``,
rounded up to the next sample; the cases below are worked out by hand from that.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from aerosafe_daq.residence.metrics import time_to_baseline

T = np.arange(0.0, 1201.0)  # 20 min at 1 Hz


def decay(a: float, k: float, t: np.ndarray = T) -> np.ndarray:
    return a * np.exp(-k * t)


def test_each_curve_crosses_its_own_delta_where_the_decay_says():
    curves = np.stack([decay(100.0, 0.01), decay(100.0, 0.02), decay(50.0, 0.01)])
    deltas = np.array([3.0, 3.0, 5.0])
    mrt, back = time_to_baseline(T, curves, deltas, hold_s=30.0)
    expected = [math.ceil(math.log(100 / 3) / 0.01), math.ceil(math.log(100 / 3) / 0.02),
                math.ceil(math.log(50 / 5) / 0.01)]
    assert back.all() and list(mrt) == expected  # 351, 176, 231 s


def test_the_excess_before_the_peak_does_not_count():
    """A far sensor stays under delta while the puff travels to it: its MRT starts at its peak."""
    rise = np.where(T < 60, 0.0, 80.0 * np.exp(-0.01 * (T - 60)))
    mrt, back = time_to_baseline(T, rise[None], 3.0, hold_s=30.0)
    assert back[0] and mrt[0] == 60 + math.ceil(math.log(80 / 3) / 0.01)


def test_a_dip_under_delta_shorter_than_the_hold_is_not_a_return():
    curve = decay(100.0, 0.01).copy()
    curve[100:110] = 1.0  # ten samples under delta, then up again
    mrt, _ = time_to_baseline(T, curve[None], 3.0, hold_s=30.0)
    assert mrt[0] == math.ceil(math.log(100 / 3) / 0.01)


def test_no_return_within_the_record_or_the_hold_is_nan():
    slow = decay(100.0, 0.001)  # crosses 3 at about 3507 s, past the 1200 s record
    late = decay(100.0, 0.01)
    cut = np.where(T <= 370, late, np.nan)  # the record ends 19 s into the hold of 351 s
    mrt, back = time_to_baseline(T, np.stack([slow, cut]), 3.0, hold_s=30.0)
    assert not back.any() and np.isnan(mrt).all()
    short = time_to_baseline(T[:20], late[None, :20], 3.0, hold_s=30.0)
    assert np.isnan(short[0][0]) and not short[1][0]  # a record shorter than the hold


def test_missing_samples_are_skipped_and_times_before_the_release_ignored():
    t = np.concatenate([np.arange(-60.0, 0.0), T])
    curve = np.concatenate([np.full(60, 500.0), decay(100.0, 0.01)])  # before: not the trial
    curve[60 + 351] = np.nan  # the sample that would return: the next one does
    mrt, back = time_to_baseline(t, curve[None], 3.0, hold_s=30.0)
    assert back[0] and mrt[0] == 352


def test_an_uneven_time_base_gives_the_first_sample_past_the_crossing():
    t = np.concatenate([np.arange(0.0, 300.0), np.arange(300.0, 1201.0, 7.0)])
    mrt, back = time_to_baseline(t, decay(100.0, 0.01, t)[None], 3.0, hold_s=30.0)
    crossing = math.log(100 / 3) / 0.01
    assert back[0] and mrt[0] == t[np.searchsorted(t, crossing)]  # 356 s, the 7 s grid's
    assert mrt[0] == pytest.approx(356.0)


def test_a_record_whose_last_step_is_shorter_still_gives_the_crossing():
    """8 s steps ending on a 4 s one (896 s, then 900 s): every hold of 30 s spans 4 steps
    where it fits, but more windows fit than holds; 100 exp(-t/100) crosses 0.5 at
    100 ln 200 = 529.8 s, the first sample past it 536 s. A curve that stays up does not
    return (it crashed on such a record)."""
    t = np.append(np.arange(0.0, 900.0, 8.0), 900.0)
    curves = np.stack([100.0 * np.exp(-t / 100.0), np.ones_like(t)])
    mrt, back = time_to_baseline(t, curves, 0.5, hold_s=30.0)
    assert back.tolist() == [True, False]
    assert mrt[0] == 536.0 and np.isnan(mrt[1])
