"""``aerosafe analyze``, ``report`` and ``cadr`` from the command line, on a session the engine
recorded on the simulated testbed and on the real logs in tests/data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from aerosafe_daq.cli import app
from tests.conftest import PROTOCOLS

REAL = Path(__file__).resolve().parents[1] / "data" / "robwiss-sps30"


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("residence") / "quickstart"
    result = CliRunner().invoke(app, ["run", str(PROTOCOLS / "quickstart.yaml"),
                                      "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out


def test_analyze_a_sim_session_gives_mrts_per_sensor_and_room(session):
    result = CliRunner().invoke(app, ["analyze", str(session)])
    assert result.exit_code == 0, result.output
    assert "trial 0: PM2.5" in result.output and "wrote" in result.output
    table = pd.read_parquet(session / "residence.parquet")
    for column in ("trial", "sensor", "baseline", "noise", "peak", "t_peak_s", "mrt_s",
                   "t_mean_s", "tau_s", "decay_per_h", "returned"):
        assert column in table.columns
    assert len(table) == 3 * (9 + 1)
    room = table[table.sensor == "room"].set_index("trial")
    assert room["returned"].all()  # every quickstart trial settles back to its baseline
    assert ((room["mrt_s"] > 30) & (room["mrt_s"] < 600)).all()
    assert (room["peak"] > room["baseline"] + 10).all()
    near = table[(table.trial == 0) & (table.sensor == "pm-21")].iloc[0]  # the cell it faces
    far = table[(table.trial == 0) & (table.sensor == "pm-00")].iloc[0]
    assert near["peak"] > far["peak"] and near["t_peak_s"] <= far["t_peak_s"]
    assert np.isfinite(table["decay_per_h"]).mean() > 0.5


def test_report_draws_a_figure_per_trial_and_a_markdown_table(session):
    pytest.importorskip("matplotlib")
    out = session / "report"
    result = CliRunner().invoke(app, ["report", str(session), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in out.glob("*.png")) == [f"trial-000{i}.png" for i in range(3)]
    text = (out / "report.md").read_text()
    assert "| trial |" in text and text.count("\n| ") >= 4 and "trial-0002.png" in text


def test_analyze_refuses_an_unknown_size(session):
    result = CliRunner().invoke(app, ["analyze", str(session), "--size", "pm3"])
    assert result.exit_code == 2 and "--size 'pm3'" in result.output


def test_cadr_of_a_real_purifier_run_as_json():
    result = CliRunner().invoke(app, ["cadr", "--natural", str(REAL / "20220804_ACH_vd.csv"),
                                      "--with", str(REAL / "20220804b_Levoit400s_4_spd.csv"),
                                      "--volume", "4.154", "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert {"cadr_m3_per_h", "cadr_cfm", "k_natural_per_h", "k_with_per_h",
            "fit_points"} <= set(out)
    assert 0.85 * 442 <= out["cadr_m3_per_h"] <= 1.15 * 442
    assert out["k_with_per_h"] > out["k_natural_per_h"] > 0


def test_cadr_of_a_missing_file_is_one_line(tmp_path):
    result = CliRunner().invoke(app, ["cadr", "--natural", str(tmp_path / "nope.csv"),
                                      "--with", str(tmp_path / "nope.csv"), "--volume", "4"])
    assert result.exit_code == 2 and "nope.csv" in result.output
    assert "Traceback" not in result.output


def test_analyze_a_log_without_a_release_says_so(tmp_path):
    header = (REAL / "20220804_ACH_vd.csv").read_text().splitlines()[0]
    columns = header.split(",")
    rows = [",".join("3" if c != "time" else str(i) for c in columns) for i in range(600)]
    flat = tmp_path / "flat.csv"
    flat.write_text("\n".join([header, *rows]) + "\n")
    result = CliRunner().invoke(app, ["analyze", str(flat)])
    assert result.exit_code == 2 and "no release found" in result.output


def test_analyze_a_missing_path_says_so(tmp_path):
    result = CliRunner().invoke(app, ["analyze", str(tmp_path / "nope")])
    assert result.exit_code == 2 and "no such file or folder" in result.output


def test_cadr_with_the_logs_swapped_warns():
    result = CliRunner().invoke(app, ["cadr", "--with", str(REAL / "20220804_ACH_vd.csv"),
                                      "--natural", str(REAL / "20220804b_Levoit400s_4_spd.csv"),
                                      "--volume", "4.154"])
    assert result.exit_code == 0 and "swapped?" in result.output
