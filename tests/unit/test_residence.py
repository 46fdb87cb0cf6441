"""Residence-time figures on analytic decays ``c = B + A exp(-k t)`` with SPS30-like noise."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from aerosafe_daq.residence.analyze import analyze_pm
from aerosafe_daq.residence.metrics import ResidenceParams, residence_metrics, rtd

T = np.arange(-60.0, 961.0)  # 60 s baseline, 16 min after the cough, 1 Hz
BASE = 5.0


def decays(amplitude, k_per_h, *, curves=40, t=T, noise_ug_m3=0.3, share=0.015, seed=0):
    """``curves`` noisy copies of ``BASE + A exp(-k t)`` (0 excess before t = 0)."""
    rng = np.random.default_rng(seed)
    clean = BASE + np.where(t >= 0, amplitude * np.exp(-k_per_h / 3600 * np.clip(t, 0, None)), 0)
    clean = np.broadcast_to(clean, (curves, t.size))
    sd = np.sqrt(noise_ug_m3**2 + (share * clean) ** 2)
    return clean + rng.normal(size=clean.shape) * sd


def ideal_mrt_s(amplitude, k_per_h, delta):
    return np.log(amplitude / delta) / (k_per_h / 3600)


@pytest.mark.parametrize(("amplitude", "k_per_h"), [(800, 60), (2000, 40), (3000, 75)])
def test_noisy_decay_gives_k_first_moment_and_tau_within_a_few_percent(amplitude, k_per_h):
    r = residence_metrics(T, decays(amplitude, k_per_h))
    np.testing.assert_allclose(r["decay_per_h"], k_per_h, rtol=0.02)
    np.testing.assert_allclose(r["t_mean_s"], 3600 / k_per_h, rtol=0.03)
    # tau divides by the peak, a single sample with 1.5 % noise of its own
    np.testing.assert_allclose(r["tau_s"], 3600 / k_per_h, rtol=0.05)
    assert np.median(r["tau_s"]) == pytest.approx(3600 / k_per_h, rel=0.02)
    assert (r["k_range"] == "sensor").all()
    assert (r["fit_points"] >= 5).all()


def test_baseline_and_noise_come_from_the_pre_cough_window():
    r = residence_metrics(T, decays(800, 60))
    np.testing.assert_allclose(r["baseline"], BASE, atol=0.15)
    sd = np.hypot(0.3, 0.015 * BASE)
    assert np.median(r["noise"]) == pytest.approx(sd, rel=0.1)  # MAD of 60 samples: +-15 %
    np.testing.assert_allclose(r["noise"], sd, rtol=0.5)
    np.testing.assert_allclose(r["delta"], np.maximum(3 * r["noise"], 1.0))


def test_mrt_is_the_time_for_the_excess_to_fall_below_delta():
    r = residence_metrics(T, decays(800, 60, noise_ug_m3=0.05, share=0.001))
    assert r["returned"].all()
    np.testing.assert_allclose(r["mrt_s"], ideal_mrt_s(800, 60, r["delta"]), rtol=0.03)


def test_sensor_noise_makes_the_return_later_never_earlier():
    # the noisy tail still crosses delta now and then: about half an e-folding time late
    r = residence_metrics(T, decays(800, 60))
    ratio = r["mrt_s"] / ideal_mrt_s(800, 60, r["delta"])
    assert (ratio > 1.0).all() and (ratio < 1.3).all()
    assert 1.0 < np.median(ratio) < 1.15


def test_mrt_scales_with_the_threshold():
    wide = residence_metrics(T, decays(800, 60, noise_ug_m3=0.05, share=0.001),
                             ResidenceParams(floor_ug_m3=4.0))
    np.testing.assert_allclose(wide["mrt_s"], ideal_mrt_s(800, 60, 4.0), rtol=0.03)


def test_curve_that_never_returns_within_the_record_is_marked_so():
    r = residence_metrics(T, decays(500, 5.0, curves=3))
    assert not r["returned"].any()
    assert np.isnan(r["mrt_s"]).all()
    np.testing.assert_allclose(r["decay_per_h"], 5.0, rtol=0.1)


def test_the_hold_must_fit_inside_the_record():
    t = np.arange(-60.0, 300.0)
    c = np.where(t >= 0, BASE + 100.0, BASE)
    c[t >= 280] = BASE  # back to baseline 20 s before the end: shorter than the 30 s hold
    r = residence_metrics(t, c)
    assert not r["returned"][0]
    assert residence_metrics(t, c, ResidenceParams(hold_s=10.0))["mrt_s"][0] == 280.0


def test_baseline_spike_does_not_move_the_baseline_or_noise_much():
    c = decays(800, 60, curves=20)
    spiked = c.copy()
    spiked[:, 30] = 50 * BASE  # one sample at 50x, 30 s before the cough
    clean, dirty = residence_metrics(T, c), residence_metrics(T, spiked)
    np.testing.assert_allclose(dirty["baseline"], clean["baseline"], atol=0.05)
    np.testing.assert_allclose(dirty["noise"], clean["noise"], rtol=0.1)
    np.testing.assert_allclose(dirty["mrt_s"], clean["mrt_s"], rtol=0.01)


def test_E_integrates_to_one_and_F_ends_at_one():
    c = decays(800, 60, curves=5)
    r = residence_metrics(T, c)
    e, f = rtd(T, c, r["baseline"])
    assert e.shape == f.shape == c.shape
    after = T >= 0
    np.testing.assert_allclose(np.trapezoid(e[:, after], T[after], axis=1), 1.0, rtol=1e-9)
    np.testing.assert_allclose(f[:, -1], 1.0, rtol=1e-12)
    assert (f[:, ~after] == 0).all() and (np.diff(f, axis=1) >= 0).all()
    # the first moment of E is t_mean
    np.testing.assert_allclose(np.trapezoid((T * e)[:, after], T[after], axis=1),
                               r["t_mean_s"], rtol=1e-9)


def test_rtd_of_one_curve_is_one_dimensional():
    e, f = rtd(T, decays(800, 60, curves=1)[0], BASE)
    assert e.ndim == f.ndim == 1 and f[-1] == pytest.approx(1.0)


def test_missing_samples_are_tolerated():
    c = decays(800, 60, curves=20)
    gappy = c.copy()
    rng = np.random.default_rng(3)
    gappy[rng.random(c.shape) < 0.1] = np.nan
    gappy[:, 200:215] = np.nan  # a 15 s drop-out in the decay
    gappy[0, :] = np.nan  # a sensor that recorded nothing
    full, r = residence_metrics(T, c), residence_metrics(T, gappy)
    np.testing.assert_allclose(r["decay_per_h"][1:], 60, rtol=0.03)
    np.testing.assert_allclose(r["t_mean_s"][1:], full["t_mean_s"][1:], rtol=0.02)
    np.testing.assert_allclose(r["mrt_s"][1:], full["mrt_s"][1:], rtol=0.1)
    assert r["returned"][1:].all()
    assert not r["returned"][0] and np.isnan(r["peak"][0]) and np.isnan(r["decay_per_h"][0])
    e, f = rtd(T, gappy[1:], r["baseline"][1:])
    np.testing.assert_allclose(f[:, -1], 1.0)


def test_peak_below_the_sensor_range_falls_back_to_a_range_from_the_peak():
    r = residence_metrics(T, decays(60, 40))
    assert (r["k_range"] == "peak").all()
    np.testing.assert_allclose(r["decay_per_h"], 40, rtol=0.05)


def test_curve_without_a_rise_has_no_decay_rate():
    r = residence_metrics(T, decays(0, 40, curves=3))
    assert (r["k_range"] == "none").all() and np.isnan(r["decay_per_h"]).all()


def test_many_curves_at_once_equal_one_curve_at_a_time():
    c = np.vstack([decays(a, k, curves=3, seed=i)
                   for i, (a, k) in enumerate([(800, 60), (60, 40), (500, 5), (3000, 75)])])
    c[2, 100:130] = np.nan
    together = residence_metrics(T, c)
    for i in range(c.shape[0]):
        alone = residence_metrics(T, c[i])
        for key, values in together.items():
            if values.dtype.kind == "f":
                np.testing.assert_allclose(values[i], alone[key][0], rtol=1e-10, err_msg=key)
            else:
                assert values[i] == alone[key][0], key


def test_unsorted_time_is_refused_with_a_reason():
    with pytest.raises(ValueError, match="strictly increasing"):
        residence_metrics(T[::-1], decays(800, 60, curves=1))


def pm_frame(trials=3, sensors=2, seed=1):
    """A pm table of ``trials`` x ``sensors`` decays, sensor clocks a fraction of a second apart."""
    rng = np.random.default_rng(seed)
    parts = []
    for trial in range(trials):
        for s in range(sensors):
            t = T + rng.uniform(-0.3, 0.3) + rng.normal(0, 0.02, T.size)
            c = decays(800 + 200 * s, 40 + 10 * trial, curves=1, t=t, seed=10 * trial + s)[0]
            parts.append(pd.DataFrame({"session": "lab", "trial": trial, "sensor": f"sps30-{s}",
                                       "time": 0, "t": t, "pm1_0": c, "pm2_5": c,
                                       "typical_size": 0.6}))
    return pd.concat(parts, ignore_index=True)


def test_analyze_pm_gives_each_trial_its_sensors_and_the_room():
    out = analyze_pm(pm_frame())
    assert list(out.columns[:13]) == ["session", "trial", "sensor", "baseline", "noise", "peak",
                                      "t_peak_s", "mrt_s", "t_mean_s", "tau_s", "decay_per_h",
                                      "returned", "fit_points"]
    assert len(out) == 3 * (2 + 1)
    assert out.groupby("trial")["sensor"].apply(list).tolist() == \
        [["sps30-0", "sps30-1", "room"]] * 3
    for trial in range(3):
        rows = out[out.trial == trial]
        np.testing.assert_allclose(rows["decay_per_h"], 40 + 10 * trial, rtol=0.03)
    assert out["returned"].all() and (out["session"] == "lab").all()


def test_analyze_pm_room_is_the_mean_of_the_sensors():
    out = analyze_pm(pm_frame(trials=1)).set_index("sensor")
    mean_peak = (800 + 1000) / 2 + BASE
    assert out.loc["room", "peak"] == pytest.approx(mean_peak, rel=0.03)
    assert out.loc["room", "baseline"] == pytest.approx(BASE, abs=0.15)


def test_analyze_pm_skips_trials_that_never_coughed_and_tolerates_missing_samples():
    pm = pm_frame()
    pm.loc[pm.trial == 1, "t"] = np.nan
    pm.loc[pm.index[::7], "pm2_5"] = np.nan
    out = analyze_pm(pm.drop(columns="session"))
    assert sorted(set(out.trial)) == [0, 2] and "session" not in out.columns
    assert out["decay_per_h"].notna().all()


def test_analyze_pm_names_the_missing_size_column():
    with pytest.raises(ValueError, match="pm10"):
        analyze_pm(pm_frame(trials=1), size="pm10")


def test_analyze_pm_averages_two_samples_of_one_sensor_in_one_second():
    pm = pm_frame(trials=1, sensors=1)
    doubled = pm.copy()
    doubled["t"] += 0.1  # the same grid second
    doubled["pm2_5"] += 2.0
    one, two = analyze_pm(pm), analyze_pm(pd.concat([pm, doubled], ignore_index=True))
    np.testing.assert_allclose(two["baseline"], one["baseline"] + 1.0, atol=0.05)
    np.testing.assert_allclose(two["peak"], one["peak"] + 1.0, atol=0.5)


def test_analyze_pm_is_the_same_whatever_the_column_types_and_row_order():
    later = pm_frame(trials=3, seed=2).assign(session="a-lab", trial=lambda f: f.trial + 5)
    pm = pd.concat([pm_frame(trials=2, seed=1).assign(session="b-lab"), later],
                   ignore_index=True)
    plain = analyze_pm(pm)
    typed = pm.astype({"session": "category", "sensor": "category"})
    typed["trial"] = typed["trial"].astype("int32")
    shuffled = typed.sample(frac=1.0, random_state=0)
    for other in (analyze_pm(typed), analyze_pm(shuffled)):
        pd.testing.assert_frame_equal(other, plain, check_dtype=False, check_categorical=False)
    assert plain[["session", "trial"]].drop_duplicates().values.tolist() == \
        [["a-lab", 5], ["a-lab", 6], ["a-lab", 7], ["b-lab", 0], ["b-lab", 1]]


def test_analyze_pm_says_when_the_size_column_holds_no_values():
    pm = pm_frame(trials=1).assign(pm10=np.nan)
    with pytest.raises(ValueError, match="'pm10' holds no values; these do: pm1_0, pm2_5"):
        analyze_pm(pm, size="pm10")


def test_a_record_shorter_than_the_hold_has_figures_but_no_return():
    t = np.arange(-60.0, 25.0)
    c = decays(800, 60, curves=2, t=t)
    out = residence_metrics(t, c)
    assert not out["returned"].any() and np.isnan(out["mrt_s"]).all()
    assert np.isfinite(out["peak"]).all() and np.isfinite(out["baseline"]).all()


DELAY_S = 40.0


def far_sensor(t, amplitude=40.0, rise_s=60.0, fall_s=150.0):
    """A sensor far from the cough: nothing for ``DELAY_S`` (the puff's travel), then
    ``A (exp(-u/fall) - exp(-u/rise))`` with ``u = t - DELAY_S``, peaking at ``DELAY_S + u_p``
    with ``u_p = ln(fall/rise) / (1/rise - 1/fall)`` (the derivative's zero)."""
    u = np.clip(t - DELAY_S, 0, None)
    return np.where(t >= DELAY_S, amplitude * (np.exp(-u / fall_s) - np.exp(-u / rise_s)), 0.0)


def far_sensor_return_s(delta, amplitude=40.0, rise_s=60.0, fall_s=150.0):
    """The peak time, and the time after it where the excess falls to ``delta``: the root,
    past the peak, of the analytic curve (after its peak it only falls)."""
    from scipy.optimize import brentq

    t_peak = DELAY_S + np.log(fall_s / rise_s) / (1 / rise_s - 1 / fall_s)
    f = lambda x: float(far_sensor(np.array([x]), amplitude, rise_s, fall_s)[0]) - delta  # noqa: E731
    return t_peak, brentq(f, t_peak, 5000.0)


@pytest.mark.parametrize("hold_s", [10.0, 30.0])
def test_mrt_counts_from_the_peak_not_from_a_slow_start(hold_s):
    """A far sensor whose excess is under delta for its first 40 s has not 'returned' at
    t = 0: the MRT is where the excess falls back below delta after its peak (the first 1 Hz
    sample past the analytic crossing), for the analysis and for the models' MRT alike."""
    from aerosafe_daq.models import mrt as model_mrt
    from aerosafe_daq.residence.metrics import time_to_baseline

    excess = far_sensor(T)
    delta = 1.0
    assert (excess[(T >= 0) & (T <= 40)] < delta).all()  # the slow start the bug took as MRT 0
    t_peak, crossing = far_sensor_return_s(delta)
    # t_p = 40 + ln(2.5) / (1/60 - 1/150) = 131.6 s; the crossing well inside the 960 s record
    assert 131.0 < t_peak < 132.0 and 500.0 < crossing < 900.0
    expected = float(np.ceil(crossing))
    got, back = time_to_baseline(T, excess[None], delta, hold_s)
    assert back[0] and got[0] == expected
    params = ResidenceParams(hold_s=hold_s)
    r = residence_metrics(T, (BASE + excess)[None], params)  # no noise: delta is the 1 ug/m3 floor
    assert r["delta"][0] == 1.0 and r["mrt_s"][0] == expected
    assert model_mrt(T, excess[None, None], np.array([[delta]]), hold_s)[0, 0] == expected
