"""Logs from outside a session: releases on PM2.5, one room for a folder of per-sensor logs,
and the reasons a curve did not return (cut short by the next release, no baseline window).
The logs are synthetic, with known release times, offset clocks and sampling instants."""

from __future__ import annotations

import re

import numpy as np
import pandas as pd
import pytest

from aerosafe_daq.residence.analyze import analyze_pm
from aerosafe_daq.residence.importers import LogImportError, read_pm
from aerosafe_daq.residence.logfolder import is_log_folder, read_log_folder
from aerosafe_daq.residence.metrics import residence_metrics

K_PER_S = 1 / 300  # 12 /h
FIRST = pd.Timestamp("2024-03-01T10:05:00Z")
SECOND = FIRST + pd.Timedelta(seconds=900)
END = SECOND + pd.Timedelta(seconds=3000)


def room(times: pd.DatetimeIndex, amplitude: float, base: float, seed: int,
         releases=(FIRST, SECOND)) -> np.ndarray:
    """``base + amplitude exp(-k (t - release))`` summed over the releases, 0.4 ug/m3 noise."""
    c = np.full(len(times), base)
    for release in releases:
        dt = (times - release).total_seconds().to_numpy()
        c += np.where(dt >= 0, amplitude * np.exp(-K_PER_S * np.clip(dt, 0, None)), 0.0)
    return c + np.random.default_rng(seed).normal(0, 0.4, len(times))


def write_csv(path, start: str, period_s: float, amplitude: float, base: float, seed: int, *,
              tz: str = "UTC", pm1_0=None) -> pd.DatetimeIndex:
    """A per-sensor CSV with ISO time stamps in ``tz`` (their offset written) from ``start``."""
    times = pd.date_range(pd.Timestamp(start), END, freq=pd.Timedelta(seconds=period_s))
    pm2_5 = room(times, amplitude, base, seed)
    pm1 = 0.3 * pm2_5 if pm1_0 is None else pm1_0(times)
    stamps = times.tz_convert(tz).strftime("%Y-%m-%dT%H:%M:%S.%f%z")
    frame = pd.DataFrame({"timestamp": stamps, "PM1.0": pm1.round(2),
                          "PM2.5": pm2_5.round(2), "PM10": (1.4 * pm2_5).round(2)})
    frame.to_csv(path, index=False)
    return times


@pytest.fixture()
def folder(tmp_path):
    """Three sensors of one room: ``a`` at 1 s, ``b`` at 1 s from 0.7 s past the second and
    starting 30 s after the first release (no baseline window for it), ``c`` at 2 s, its
    time stamps written in Berlin time (+01:00)."""
    logs = tmp_path / "office"
    logs.mkdir()
    write_csv(logs / "a.csv", "2024-03-01T10:00:00.3Z", 1.0, 800, 4.0, 1)
    write_csv(logs / "b.csv", "2024-03-01T10:05:30.7Z", 1.0, 500, 6.0, 2)
    write_csv(logs / "c.csv", "2024-03-01T09:59:59.9Z", 2.0, 300, 3.0, 3, tz="Europe/Berlin")
    return logs


def test_a_folder_of_per_sensor_csvs_is_one_session_merged_on_utc_time(folder):
    assert is_log_folder(folder)
    log = read_pm(folder)
    pm = log.pm
    assert set(pm.sensor) == {"a", "b", "c"} and (pm.session == "office").all()
    assert log.files == {s: folder / f"{s}.csv" for s in "abc"}
    assert pm.time.is_monotonic_increasing and str(pm.time.dt.tz) == "UTC"
    c = pm[pm.sensor == "c"]
    # written as 10:59:59.9+01:00 on: the UTC instants of a 2 s log from 09:59:59.9 UTC
    offset = (c.time - pd.Timestamp("2024-03-01T09:59:59.9Z")).dt.total_seconds()
    np.testing.assert_allclose(offset % 2.0, 0.0, atol=1e-3)
    assert c.time.min() >= log.releases[0] - pd.Timedelta(seconds=120)  # trial 0's window
    assert pm[pm.sensor == "b"].time.min() == pd.Timestamp("2024-03-01T10:05:30.7Z")


def test_every_sensor_of_the_folder_gets_the_rooms_releases_trials_and_t0(folder):
    log = read_log_folder(folder)
    assert len(log.releases) == 2
    for found, true in zip(log.releases, (FIRST, SECOND), strict=True):
        assert abs((found - true).total_seconds()) <= 3.0  # one 2 s grid step, and the rise
    pm = log.pm
    assert pm.groupby("sensor").trial.unique().map(list).to_dict() == \
        {"a": [0, 1], "b": [0, 1], "c": [0, 1]}
    release = pm.time - pd.to_timedelta(pm.t, unit="s")  # t = 0 of each row's trial
    spread = release.groupby(pm.trial).agg(lambda r: (r.max() - r.min()).total_seconds())
    assert (spread < 1e-3).all()
    for trial, true in ((0, FIRST), (1, SECOND)):
        rows = pm[pm.trial == trial]
        assert rows.t.min() == pytest.approx(-120, abs=2.1) or trial == 0
        assert abs((release[rows.index[0]] - true).total_seconds()) <= 3.0
    assert log.next_release_s == {0: pytest.approx(900, abs=3.0)}


def test_a_trial_ended_by_the_next_release_says_so(folder):
    log = read_log_folder(folder)
    out = analyze_pm(log.pm, next_release_s=log.next_release_s).set_index(["trial", "sensor"])
    first, second = out.loc[0], out.loc[1]
    # 780 s of trial 0 before the next baseline window; back to baseline takes ~2000 s
    assert not first.returned.any()
    for sensor in ("a", "c", "room"):
        m = re.fullmatch(r"cut short by the next release at t = (\d+) s",
                         first.loc[sensor, "reason"])
        assert m and abs(int(m.group(1)) - 900) <= 3, first.loc[sensor, "reason"]
    assert second.returned.all() and (second.reason == "").all()
    for sensor in ("a", "c"):  # a trial cut short keeps the k of its decay: the room's 12 /h
        assert first.loc[sensor, "decay_per_h"] == pytest.approx(12, rel=0.03)


def test_a_sensor_that_starts_after_the_release_has_no_baseline_window(folder):
    log = read_log_folder(folder)
    out = analyze_pm(log.pm, next_release_s=log.next_release_s).set_index(["trial", "sensor"])
    b = out.loc[(0, "b")]
    m = re.fullmatch(r"no baseline window: the log starts (\d+) s after the release; "
                     r"cut short by the next release at t = \d+ s", b.reason)
    assert m and abs(int(m.group(1)) - 30) <= 3, b.reason
    for figure in ("baseline", "noise", "delta", "mrt_s", "t_mean_s", "tau_s"):
        assert np.isnan(b[figure]), figure
    assert b.decay_per_h == pytest.approx(12, rel=0.05)  # ln(c) on 1000..100: base 6 ug/m3
    assert np.isfinite(out.loc[(0, "room"), "baseline"])  # a and c were logging before it
    assert out.loc[(1, "b"), "returned"]  # its second trial has a baseline window


def test_a_folder_with_one_log_finds_what_the_file_alone_finds(tmp_path):
    logs = tmp_path / "one"
    logs.mkdir()
    write_csv(logs / "2024-03-01-s00.csv", "2024-03-01T10:00:00.3Z", 1.0, 800, 4.0, 1)
    alone, folder = read_pm(logs / "2024-03-01-s00.csv"), read_pm(logs)
    assert folder.releases == alone.releases
    assert folder.pm.drop(columns=["session", "sensor"]).equals(
        alone.pm.drop(columns=["session", "sensor"]))
    assert set(folder.pm.sensor) == {"2024-03-01-s00"}


def test_releases_are_found_on_pm2_5_not_pm1_0(tmp_path):
    # a coarse aerosol: PM2.5 rises at each release, PM1.0 only at 10:12, between them
    path = tmp_path / "coarse.csv"
    write_csv(path, "2024-03-01T10:00:00Z", 1.0, 800, 4.0, 1,
              pm1_0=lambda times: room(times, 400, 2.0, 9,
                                       releases=(pd.Timestamp("2024-03-01T10:12:00Z"),)))
    log = read_pm(path)
    assert len(log.releases) == 2
    for found, true in zip(log.releases, (FIRST, SECOND), strict=True):
        assert abs((found - true).total_seconds()) <= 1.5


def test_sensors_yaml_maps_file_names_and_stems_to_testbed_ids(folder):
    (folder / "c.csv").rename(folder / "2024-03-01.csv")  # a stem YAML would read as a date
    (folder / "sensors.yaml").write_text("# the office testbed\na.csv: s00\nb: s01\n"
                                         "2024-03-01: 011\n")
    log = read_pm(folder)
    assert set(log.pm.sensor) == {"s00", "s01", "011"}
    assert log.files == {"s00": folder / "a.csv", "s01": folder / "b.csv",
                         "011": folder / "2024-03-01.csv"}


@pytest.mark.parametrize(("text", "error"), [
    ("a.csv: s00\nb: s01\nd.csv: s02\nc: s11\n", r"sensors\.yaml:3: d\.csv: no such log in "),
    ("a.csv: s00\nc: s11\n", r"/b\.csv: not in sensors\.yaml, which must name every log"),
    ("a.csv: s00\nb: s00\nc: s11\n", r"a\.csv and b\.csv both give the sensor name 's00'"),
    ("a.csv: s00\na: s01\nb: s02\nc: s11\n", r"sensors\.yaml:2: a\.csv is mapped twice"),
    ("a.csv: [s00]\n", r"sensors\.yaml:1: a\.csv: no sensor id"),
    ("a.csv: s00\nb:\nc: s11\n", r"sensors\.yaml:2: b: no sensor id"),
    ("", r"sensors\.yaml:1: not a map of log file names"),
    ("- a.csv\n", r"sensors\.yaml:1: not a map of log file names"),
    ("a.csv: s00\n  b: [\n", r"sensors\.yaml:\d+: YAML syntax error"),
])
def test_a_bad_sensors_yaml_is_one_line_naming_the_file(folder, text, error):
    (folder / "sensors.yaml").write_text(text)
    with pytest.raises(LogImportError, match=error) as info:
        read_pm(folder)
    assert "\n" not in str(info.value)


def test_two_logs_with_one_stem_or_a_log_named_room_are_refused(folder):
    (folder / "a.CSV").write_bytes((folder / "a.csv").read_bytes())
    with pytest.raises(LogImportError, match=r"a\.CSV.*both give the sensor name 'a'|"
                                             r"a\.csv.*both give the sensor name 'a'"):
        read_pm(folder)
    (folder / "a.CSV").rename(folder / "room.csv")
    with pytest.raises(LogImportError, match=r"room\.csv: its sensor would be named 'room'"):
        read_pm(folder)


def test_a_log_whose_clock_misses_the_others_is_named(folder):
    # seconds since its start and no date in the name: it lands on 1970-01-01
    (folder / "d.csv").write_text("time,PM2.5\n" + "".join(f"{i},5\n" for i in range(300)))
    with pytest.raises(LogImportError, match=r"d\.csv: its samples \(1970-01-01 00:00:00 UTC "
                                             r"to .*overlap no other log"):
        read_pm(folder)


def test_a_folder_with_neither_session_nor_logs_says_what_is_missing(tmp_path):
    (tmp_path / "notes.txt").write_text("nothing here\n")
    assert not is_log_folder(tmp_path)
    with pytest.raises(LogImportError, match=r"pm\.parquet: missing, and no \.edf or \.csv "
                                             r"log in .*: give a session folder, or a folder "
                                             r"of per-sensor logs \(one \.edf or \.csv file "
                                             r"a sensor\)$"):
        read_pm(tmp_path)
    (tmp_path / "session.json").write_text("{}")  # a session without its tables: recover it
    with pytest.raises(LogImportError, match=r"pm\.parquet: missing; run `aerosafe recover"):
        read_pm(tmp_path)


def test_a_session_folder_is_never_a_log_folder(folder):
    (folder / "session.json").write_text("{}")
    assert not is_log_folder(folder)


def test_analyze_pm_says_why_a_curve_did_not_return():
    t = np.arange(-60.0, 400.0)
    c = 5 + np.where(t >= 0, 900 * np.exp(-np.clip(t, 0, None) / 600), 0.0)
    quick = 5 + np.where(t >= 0, 900 * np.exp(-np.clip(t, 0, None) / 30), 0.0)
    rows = [pd.DataFrame({"trial": trial, "sensor": "s", "t": t, "pm2_5": curve})
            for trial, curve in ((0, c), (1, c), (2, quick))]
    out = analyze_pm(pd.concat(rows, ignore_index=True), next_release_s={0: 520.0})
    out = out.set_index(["trial", "sensor"])
    assert out.loc[(0, "s"), "reason"] == "cut short by the next release at t = 520 s"
    assert out.loc[(1, "s"), "reason"] == "not back to baseline by the end of the record"
    assert out.loc[(2, "s"), "returned"] and out.loc[(2, "s"), "reason"] == ""


def test_a_curve_without_a_baseline_window_keeps_its_log_linear_k():
    t = np.arange(0.0, 900.0)  # the log starts at the release
    r = residence_metrics(t, 1500 * np.exp(-t / 360))  # k = 10 /h
    assert np.isnan(r["baseline"][0]) and not r["returned"][0]
    assert r["k_range"][0] == "sensor"
    assert r["decay_per_h"][0] == pytest.approx(10.0, rel=1e-6)


def test_first_moment_of_a_curve_that_stops_early_counts_only_its_own_record():
    # a sensor of the room stops logging at 200 s while the others go on to 400 s
    t = np.arange(-60.0, 401.0)
    tau, base, stop = 60.0, 100.0, 200.0
    c = base + np.where(t >= 0, 800 * np.exp(-np.clip(t, 0, None) / tau), 0.0)
    c[t > stop] = np.nan
    x = stop / tau  # first moment of A exp(-t / tau) over [0, stop]
    expected = tau * (1 - np.exp(-x) * (1 + x)) / (1 - np.exp(-x))
    r = residence_metrics(t, c)
    assert r["t_mean_s"][0] == pytest.approx(expected, rel=0.01)
    assert r["tau_s"][0] == pytest.approx(tau * (1 - np.exp(-x)), rel=0.01)


def test_the_room_mean_bridges_a_sensors_lone_empty_second():
    # b logs every 1.024 s, as the robwiss SPS30 does: one grid second in about 40 is empty
    curves = []
    for sensor, t, amplitude in (("a", np.arange(-60.0, 600.0), 1000.0),
                                 ("b", 0.3 + 1.024 * np.arange(-58, 585), 200.0)):
        c = 5 + np.where(t >= 0, amplitude * np.exp(-np.clip(t, 0, None) / 200), 0.0)
        curves.append(pd.DataFrame({"trial": 0, "sensor": sensor, "t": t, "pm2_5": c}))
    out = analyze_pm(pd.concat(curves, ignore_index=True)).set_index("sensor")
    # the mean of the two at t = 0 (b's first high sample is 0.3 s late, in the same second);
    # without the bridge, the first second b misses (near t = 40 s) holds a alone: 824
    assert out.loc["room", "peak"] == pytest.approx(5 + (1000 + 200 * np.exp(-0.3 / 200)) / 2,
                                                    rel=1e-3)
    assert out.loc["room", "t_peak_s"] == 0
