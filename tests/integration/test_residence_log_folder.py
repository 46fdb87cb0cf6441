"""Folders of per-sensor logs built from the real robwiss SPS30 files (MIT; see
tests/data/robwiss-sps30/LICENSE), ``aerosafe analyze`` and ``report`` on them, and the log
that starts at its release."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from aerosafe_daq.cli import app
from aerosafe_daq.residence.importers import LogImportError, read_pm
from tests.conftest import REPO

DATA = REPO / "tests" / "data" / "robwiss-sps30"
TWO_FILLS = "20220809b_Levoit400s_4_spd.csv"
EDF = "2022-09-26_14-28-02-P14Wall_MkI-LennoxX7935.edf"
EDF_SERIAL = "AE8B4EE783812236"
MASS = ["mPM1.0", "mPM2.5", "mPM4.0", "mPM10"]


def farther_copy(src, dst, *, shift_s: float, share: float) -> None:
    """A second sensor of the same room: the log's readings times ``share`` (farther from the
    nebuliser), sampled ``shift_s`` later."""
    raw = pd.read_csv(src)
    raw["time"] += shift_s
    raw[MASS] = (raw[MASS] * share).round(1)
    raw.to_csv(dst, index=False)


@pytest.fixture(scope="module")
def chamber(tmp_path_factory):
    """The 0809b run (two fills) as sensor s00 and a farther copy as s01, mapped in
    sensors.yaml by file name and by stem."""
    folder = tmp_path_factory.mktemp("chamber")
    shutil.copy(DATA / TWO_FILLS, folder / TWO_FILLS)
    farther_copy(DATA / TWO_FILLS, folder / "20220809b-far.csv", shift_s=0.37, share=0.6)
    (folder / "sensors.yaml").write_text(f"{TWO_FILLS}: s00\n20220809b-far: s01\n")
    return folder


def test_a_real_log_and_a_farther_copy_get_the_rooms_two_fills(chamber):
    alone, room = read_pm(DATA / TWO_FILLS), read_pm(chamber)
    assert set(room.pm.sensor) == {"s00", "s01"}
    assert len(room.releases) == len(alone.releases) == 2
    for found, single in zip(room.releases, alone.releases, strict=True):
        assert abs((found - single).total_seconds()) <= 1.5
    # the second fill of 0809b comes about 815 s after the first (test_residence_real)
    gap = (room.releases[1] - room.releases[0]).total_seconds()
    assert gap == pytest.approx(815, abs=20)
    assert room.pm.groupby("sensor").trial.unique().map(list).to_dict() == \
        {"s00": [0, 1], "s01": [0, 1]}
    release = room.pm.time - pd.to_timedelta(room.pm.t, unit="s")
    for trial, rows in release.groupby(room.pm.trial):
        assert (rows.max() - rows.min()).total_seconds() < 1e-3, trial  # one t = 0 for both


def test_an_edf_and_a_csv_log_merge_with_the_edf_serial(tmp_path):
    shutil.copy(DATA / EDF, tmp_path / EDF)
    alone = read_pm(DATA / EDF)
    samples = alone.pm
    epoch = (samples.time - pd.Timestamp(0, tz="UTC")).dt.total_seconds() + 0.5
    pd.DataFrame({"time": epoch.round(3), "PM2.5": (0.8 * samples.pm2_5).round(2)}).to_csv(
        tmp_path / "2022-09-26-wall-b.csv", index=False)
    (tmp_path / "sensors.yaml").write_text(f'"{EDF}": s00\n2022-09-26-wall-b: s01\n')
    log = read_pm(tmp_path)
    assert log.serials == [EDF_SERIAL]
    assert log.files == {"s00": tmp_path / EDF, "s01": tmp_path / "2022-09-26-wall-b.csv"}
    assert len(log.releases) == 1
    assert abs((log.releases[0] - alone.releases[0]).total_seconds()) <= 1.5


def test_three_edf_logs_of_one_day_at_different_hours_are_not_one_session(tmp_path):
    for path in DATA.glob("*.edf"):
        shutil.copy(path, tmp_path / path.name)
    with pytest.raises(LogImportError, match=r"09-28-11-P14Wall_MkI-LennoxX7935\.edf: its "
                                             r"samples \(2022-09-26 13:28:12 UTC"):
        read_pm(tmp_path)


def test_aerosafe_analyze_a_log_folder(chamber):
    result = CliRunner().invoke(app, ["analyze", str(chamber)])
    assert result.exit_code == 0, result.output
    assert "trial 0: PM2.5" in result.output and "trial 1: PM2.5" in result.output
    note = re.search(r"not returned, s00, s01, room: no baseline window: the log starts at "
                     r"the release; cut short by the next release at t = (\d+) s",
                     result.output)
    assert note and abs(int(note.group(1)) - 815) <= 20, result.output
    table = pd.read_parquet(chamber / "residence.parquet")
    assert set(table.sensor) == {"s00", "s01", "room"} and "reason" in table.columns
    assert len(table) == 2 * 3


def test_aerosafe_analyze_json_and_report_carry_the_reason(chamber, tmp_path):
    result = CliRunner().invoke(app, ["analyze", str(chamber), "--json",
                                      "--out", str(tmp_path / "r.parquet")])
    assert result.exit_code == 0, result.output
    rows = json.loads(result.stdout)
    first = {r["sensor"]: r for r in rows if r["trial"] == 0}
    assert first["s01"]["returned"] is False and first["s01"]["baseline"] is None
    assert "cut short by the next release" in first["s01"]["reason"]
    pytest.importorskip("matplotlib")
    report = CliRunner().invoke(app, ["report", str(chamber), "--out", str(tmp_path / "rep")])
    assert report.exit_code == 0, report.output
    text = (tmp_path / "rep" / "report.md").read_text()
    assert "| no: no baseline window: the log starts at the release; cut short" in text


def test_a_log_that_starts_at_its_release_says_so_and_keeps_its_k(tmp_path):
    path = DATA / "20220804_ACH_vd.csv"
    result = CliRunner().invoke(app, ["analyze", str(path), "--json",
                                      "--out", str(tmp_path / "ach.parquet")])
    assert result.exit_code == 0, result.output
    row = next(r for r in json.loads(result.stdout) if r["sensor"] == "sps30")
    assert row["reason"] == "no baseline window: the log starts at the release"
    for figure in ("baseline", "noise", "delta", "mrt_s", "t_mean_s", "tau_s"):
        assert row[figure] is None, figure
    # the upstream method: ln(mPM2.5) on its fall from 1000 to 100 ug/m3 after the peak
    raw = pd.read_csv(path)
    c, t = raw["mPM2.5"].to_numpy(float), raw["time"].to_numpy(float)
    after = np.arange(c.size) >= np.argmax(c)
    end = np.flatnonzero(after & (c < 100))[0]
    use = after & (np.arange(c.size) < end) & (c <= 1000) & (c >= 100)
    k_per_h = -np.polyfit(t[use], np.log(c[use]), 1)[0] * 3600
    assert 1.0 < k_per_h < 4.0  # the natural decay of SOURCE.md: about 2 /h
    assert row["decay_per_h"] == pytest.approx(k_per_h, rel=0.01)
    table = CliRunner().invoke(app, ["analyze", str(path), "--out", str(tmp_path / "a.parquet")])
    assert "no baseline window: the log starts at the release" in table.output
    assert "-0.0" not in table.output


def test_aerosafe_analyze_a_folder_without_session_or_logs_says_both(tmp_path):
    result = CliRunner().invoke(app, ["analyze", str(tmp_path)])
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert "pm.parquet: missing" in result.output
    assert "a folder of per-sensor logs" in result.output
