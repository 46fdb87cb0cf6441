"""Importers, release detection and CADR on the real robwiss SPS30 chamber logs (MIT; the
copies in tests/data/robwiss-sps30 keep their LICENSE beside them)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from aerosafe_daq.recording.export import PM_TABLE
from aerosafe_daq.residence.cadr import cadr
from aerosafe_daq.residence.importers import (
    LogImportError,
    find_releases,
    read_csv_log,
    read_edf,
    read_pm,
)
from tests.conftest import REPO

DATA = REPO / "tests" / "data" / "robwiss-sps30"
VOLUME_M3 = 4.154  # 59 x 59 x 72.8 in (SOURCE.md)
RATED_M3_PER_H = 442.0  # Levoit Core 400S, 260 cfm
LEVOIT = sorted(DATA.glob("*Levoit400s_4_spd.csv"))
EDF_SERIAL = "AE8B4EE783812236"


@pytest.fixture(scope="module")
def natural():
    return read_pm(DATA / "20220804_ACH_vd.csv")


@pytest.fixture(scope="module")
def levoit():
    return {path.name[:9]: read_pm(path) for path in LEVOIT}


def test_the_fourteen_levoit_runs_are_all_there():
    assert len(LEVOIT) == 14
    assert (DATA / "LICENSE").is_file()


def test_cadr_of_a_core_400s_is_within_15_percent_of_its_rating_in_at_least_12_of_14_runs(natural,
                                                                                  levoit):
    results = {run: cadr(natural, log, VOLUME_M3) for run, log in levoit.items()}
    close = [run for run, r in results.items()
             if abs(r.cadr_m3_per_h / RATED_M3_PER_H - 1) <= 0.15]
    assert len(close) >= 12, {run: round(r.cadr_m3_per_h) for run, r in results.items()}
    assert set(results) - set(close) <= {"20220804h"}  # the purifier came on late
    assert 1.0 < results["20220804a"].k_natural_per_h < 4.0


def test_cadr_dict_has_the_numbers_the_cli_prints(natural, levoit):
    result = cadr(natural, levoit["20220804f"], VOLUME_M3)
    d = json.loads(json.dumps(result.to_dict()))
    assert d["cadr_m3_per_h"] == pytest.approx(442, rel=0.05)
    assert d["cadr_cfm"] == pytest.approx(d["cadr_m3_per_h"] / 1.699)
    assert d["cadr_m3_per_h"] == pytest.approx(
        VOLUME_M3 * (d["k_with_per_h"] - d["k_natural_per_h"]))
    assert 0 < d["cadr_uncertainty_m3_per_h"] < 0.05 * d["cadr_m3_per_h"]
    assert d["fit_points"]["natural"] > 1000 and d["fit_points"]["with"] > 50
    assert d["fit_range_ug_m3"] == [1000.0, 100.0] and d["volume_m3"] == VOLUME_M3


def test_cadr_uncertainty_is_the_slope_errors_in_quadrature_times_volume():
    t = np.arange(0.0, 600.0)
    rng = np.random.default_rng(3)
    curves = {"natural": 900 * np.exp(-2 / 3600 * t) * np.exp(rng.normal(0, 0.02, t.size)),
              "with": 900 * np.exp(-100 / 3600 * t) * np.exp(rng.normal(0, 0.02, t.size))}
    time = pd.Timestamp("2024-01-01", tz="UTC") + pd.to_timedelta(t, unit="s")
    frames = {k: pd.DataFrame({"time": time, "sensor": "a", "pm2_5": c})
              for k, c in curves.items()}
    result = cadr(frames["natural"], frames["with"], 10.0)
    assert result.cadr_m3_per_h == pytest.approx(10 * 98, rel=0.02)
    for name, fit, se in (("natural", result.natural, result.k_natural_se_per_h),
                          ("with", result.with_, result.k_with_se_per_h)):
        c = curves[name]
        keep = (t >= fit.t_start_s) & (t <= fit.t_end_s) & (c >= 100) & (c <= 1000)
        assert keep.sum() == fit.points
        coef, cov = np.polyfit(t[keep], np.log(c[keep]), 1, cov="unscaled")
        residual = np.log(c[keep]) - np.polyval(coef, t[keep])
        ols_se = np.sqrt(cov[0, 0] * (residual**2).sum() / (keep.sum() - 2))
        assert se == pytest.approx(ols_se * 3600, rel=1e-6)
    assert result.uncertainty_m3_per_h == pytest.approx(
        10 * np.hypot(result.k_natural_se_per_h, result.k_with_se_per_h))


def test_release_detection_finds_the_fill_in_every_levoit_run(levoit):
    for run, log in levoit.items():
        assert log.releases, run
        pm25 = log.pm.loc[log.pm.trial == 0].set_index("t")["pm2_5"]
        at = pm25.index[np.argmin(np.abs(pm25.index))]
        assert at == pytest.approx(0.0, abs=1e-6), run
        before, after = pm25[pm25.index <= 0], pm25[(pm25.index > 0) & (pm25.index <= 60)]
        assert after.max() > before.max() + 100, run  # the rise is right after the release
        assert len(log.releases) == (2 if run in ("20220809a", "20220809b") else 1), run


def test_second_fill_becomes_trial_1_with_its_own_pre_window(levoit):
    log = levoit["20220809b"]
    second = log.pm[log.pm.trial == 1]
    assert second.t.min() == pytest.approx(-120, abs=1.5)
    assert (log.releases[1] - log.releases[0]).total_seconds() == pytest.approx(815, abs=20)
    assert log.pm[log.pm.trial == 0].time.max() < second.time.min()


def test_natural_decay_and_noise_give_one_release_each(natural):
    assert len(natural.releases) == 1  # the fill was under way when logging began
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 3600.0)
    quiet = 5 + rng.normal(0, 1.5, t.size)
    quiet[[500, 1500, 2500]] += 60  # one-sample spikes are not releases
    assert find_releases(t, quiet).size == 0
    puffs = quiet + sum(80 * np.exp(-(t - s) / 90) * (t >= s) for s in (600, 1800))
    assert list(find_releases(t, puffs)) == [599, 1799]


def test_edf_logs_import_with_their_serial_numbers():
    paths = sorted(DATA.glob("*.edf"))
    assert len(paths) == 3
    for path in paths:
        log = read_edf(path)
        assert log.serials == [EDF_SERIAL]
        assert set(log.pm.sensor) == {EDF_SERIAL}
        assert list(log.pm.columns) == PM_TABLE.names
        assert log.meta["ApplicationName"] == "ControlCenter"
        assert len(log.releases) == 1
        assert 0.2 < log.pm.typical_size.median() < 3  # um
        assert log.pm.time.iloc[0].tzinfo is not None
    first = read_pm(paths[0]).pm
    assert first.time.iloc[0] == pd.Timestamp("2022-09-26T13:28:12.8Z")
    assert first.pm2_5.iloc[0] == pytest.approx(2.374286)


def test_edf_with_two_sensors_gives_one_sensor_column_each(tmp_path):
    names = ["Epoch_UTC", "Local_Date_Time"]
    for serial in ("AAAA1111", "BBBB2222"):
        names += [f"MassConc_{s}_SPS3x_{serial}" for s in ("1p0", "2p5", "4p0", "10p")]
    lines = ["# EdfVersion=4.0", "# SensorId=AAAA1111,BBBB2222", "\t".join(names)]
    for i in range(300):
        level = 5.0 if i < 150 else 500.0
        lines.append("\t".join([f"{1.7e9 + i:.1f}", "x"] + [f"{level:.3f}"] * 8))
    path = tmp_path / "two.edf"
    path.write_text("\r\n".join(lines) + "\r\n")
    log = read_pm(path)
    assert log.serials == ["AAAA1111", "BBBB2222"]
    assert log.pm.groupby("sensor").size().to_dict() == {"AAAA1111": 271, "BBBB2222": 271}
    assert log.releases == [pd.Timestamp(1.7e9 + 149, unit="s", tz="UTC")]
    assert log.pm.nc0_5.isna().all()


def test_csv_columns_map_to_ours_and_time_is_utc_from_the_file_date():
    log = read_csv_log(DATA / "20220804a_Levoit400s_4_spd.csv")
    raw = pd.read_csv(DATA / "20220804a_Levoit400s_4_spd.csv")
    assert log.pm.pm2_5.sum() == raw["mPM2.5"].iloc[-len(log.pm):].sum()
    assert log.pm.nc10.iloc[-1] == raw["nPM10"].iloc[-1]
    assert log.pm.typical_size.iloc[-1] == raw["typical"].iloc[-1] / 1000  # nm -> um
    start = pd.Timestamp("2022-08-04", tz="UTC")
    assert log.pm.time.iloc[-1] == start + pd.to_timedelta(raw.time.iloc[-1], unit="s")


def test_csv_with_date_time_text_and_other_names(tmp_path):
    path = tmp_path / "log.csv"
    rows = ["timestamp,PM2.5 (ug/m3),pm10,NC0.5,temperature"]
    rows += [f"2024-03-01T10:{i // 60:02d}:{i % 60:02d},{3 if i < 200 else 300},1,2,21"
             for i in range(400)]
    path.write_text("\n".join(rows) + "\n")
    log = read_pm(path)
    assert log.pm.time.iloc[0] == pd.Timestamp("2024-03-01T10:01:19Z")  # t >= -120 s
    assert log.releases == [pd.Timestamp("2024-03-01T10:03:19Z")]
    assert log.pm.pm1_0.isna().all() and (log.pm.nc0_5 == 2).all()


def test_parquet_and_session_tables_keep_their_trials(tmp_path, levoit):
    log = levoit["20220809a"]
    path = tmp_path / "pm.parquet"
    pq.write_table(pa.Table.from_pandas(log.pm, schema=PM_TABLE, preserve_index=False), path)
    back = read_pm(path)
    assert back.pm.equals(log.pm)
    assert back.releases == log.releases
    assert read_pm(tmp_path).pm.equals(log.pm)  # a session folder: its pm.parquet
    empty = tmp_path / "empty-session"
    empty.mkdir()
    with pytest.raises(LogImportError, match=r"empty-session/pm\.parquet: missing"):
        read_pm(empty)


def test_a_garbage_file_gives_a_one_line_error_naming_it(tmp_path):
    garbage = tmp_path / "garbage.csv"
    garbage.write_bytes(bytes(range(256)) * 4)
    with pytest.raises(LogImportError, match="garbage.csv") as info:
        read_pm(garbage)
    assert "\n" not in str(info.value)
    text = tmp_path / "notes.csv"
    text.write_text("when,what\n1,coffee\n")
    with pytest.raises(LogImportError, match=r"notes\.csv:1: no PM column"):
        read_pm(text)
    bad = tmp_path / "bad.csv"
    bad.write_text("time,mPM2.5\n1,3\n2,oops\n")
    with pytest.raises(LogImportError, match=r"bad\.csv:3: mPM2\.5 is 'oops'"):
        read_pm(bad)
    with pytest.raises(LogImportError, match=r"nothing\.edf: no such file"):
        read_pm(tmp_path / "nothing.edf")
    with pytest.raises(LogImportError, match=r"garbage\.edf"):
        read_edf(garbage.rename(tmp_path / "garbage.edf"))
