"""``aerosafe sim trial`` as a user meets it."""

from __future__ import annotations

import pandas as pd
import pytest
from typer.testing import CliRunner

from aerosafe_daq.cli import app
from aerosafe_daq.sim.aerosol import FIELDS
from tests.conftest import PROTOCOLS

runner = CliRunner()
TESTBED = str(PROTOCOLS / "testbeds" / "chamber-3x3.yaml")


def sim(*args: str):
    return runner.invoke(app, ["sim", "trial", "--testbed", TESTBED, *args])


def test_sim_trial_writes_one_row_per_sensor_per_second(tmp_path):
    out = tmp_path / "trial.parquet"
    result = sim("--cough-cell", "1,1", "--orientation", "N", "--ac", "low",
                 "--purifier", "0,1:3", "--baseline", "20 s", "--record", "1 min",
                 "--resolution", "0.2", "--out", str(out), "--plot", str(tmp_path / "t.png"))
    assert result.exit_code == 0, result.output
    assert "room-mean PM2.5 peak" in result.output
    frame = pd.read_parquet(out)
    assert list(frame.columns) == ["session", "trial", "sensor", "time", "t", *FIELDS]
    assert frame["sensor"].nunique() == 9
    per_sensor = frame.groupby("sensor")["t"]
    assert (per_sensor.count() == 20 + 3 + 60 + 1).all()
    assert frame["t"].min() == -23.0 and frame["t"].max() == 60.0
    assert (frame.groupby("sensor")["time"].diff().dropna() == pd.Timedelta(seconds=1)).all()
    assert str(frame["time"].dtype) == "datetime64[ns, UTC]"
    assert (frame["pm2_5"] <= frame["pm10"]).all() and (frame["nc0_5"] <= frame["nc10"]).all()
    peak = frame.loc[frame["pm2_5"].idxmax()]
    assert peak["t"] >= 0  # the cough, not the baseline
    assert (tmp_path / "t.png").stat().st_size > 10_000
    assert not list(tmp_path.glob(".*.tmp"))


@pytest.mark.parametrize(("args", "message"), [
    (["--cough-cell", "3,1"], "--cough-cell: cell [3, 1] is outside the 3 x 3 grid"),
    (["--cough-cell", "1,0", "--layout", "furnished"],
     "occupied by furniture 'cardboard-box'"),
    (["--cough-cell", "one"], "--cough-cell 'one': write ROW,COL"),
    (["--orientation", "NE"], "--orientation: orientation 'NE' is not one of N, E, S, W"),
    (["--record", "0 s"], "--record 0 s: a duration must be more than zero"),
    (["--baseline", "-5 s"], "--baseline: '-5 s' is negative"),
    # the protocol's unit parser and its message: a bare number says nothing of its unit
    (["--baseline", "120"], "--baseline: '120' has no unit: write a duration like '30 s' or "
                            "'15 min'"),
    (["--record", "15"], "--record: '15' has no unit"),
    (["--fog", "3"], "--fog: '3' has no unit"),
    (["--record", "15 mn"], "--record: unknown duration unit 'mn' in '15 mn'"),
    (["--purifier", "0,1:5"], "fan level 5 is not one the core-200s has (1, 2, 3)"),
    (["--purifier", "1,1:3"], "cannot share [1, 1]"),
    (["--ac", "turbo"], "--ac 'turbo': use one of off, low, high"),
    (["--ac", "on:low"], "--ac 'on:low': write the fan level alone, --ac low (one of off, "
                         "low, high)"),
])
def test_sim_trial_bad_input_is_one_line_and_exit_2(tmp_path, args, message):
    base = {"--cough-cell": "1,1", "--orientation": "N"}
    for flag, value in zip(args[::2], args[1::2], strict=True):
        base[flag] = value
    flat = [item for pair in base.items() for item in pair]
    result = sim(*flat, "--out", str(tmp_path / "x.parquet"))
    assert result.exit_code == 2
    assert message in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not (tmp_path / "x.parquet").exists()


def test_sim_trial_durations_read_as_the_protocol_reads_them(tmp_path):
    out = tmp_path / "trial.parquet"
    result = sim("--cough-cell", "1,1", "--orientation", "N", "--baseline", "0.2 min",
                 "--record", "1 min 30 s", "--fog", "2 s", "--resolution", "0.3",
                 "--out", str(out))
    assert result.exit_code == 0, result.output
    frame = pd.read_parquet(out)
    assert frame["t"].min() == -14.0 and frame["t"].max() == 90.0  # 12 s + 2 s of fog, 90 s


def test_sim_trial_plot_without_matplotlib_fails_before_simulating(tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "matplotlib", None)  # not installed: import fails
    out = tmp_path / "trial.parquet"
    result = sim("--cough-cell", "1,1", "--orientation", "N", "--out", str(out),
                 "--plot", str(tmp_path / "t.png"))
    assert result.exit_code == 2
    assert "sim trial --plot needs matplotlib, part of the plot extra: pip install " \
           "'aerosafe-daq[plot]'" in result.output
    assert "wrote" not in result.output and not out.exists()  # nothing simulated first
