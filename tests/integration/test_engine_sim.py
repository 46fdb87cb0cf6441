"""``aerosafe run`` on the simulated testbed: a whole protocol into a session folder."""

from __future__ import annotations

import numpy as np
import pandas as pd
from typer.testing import CliRunner

from aerosafe_daq.cli import app
from aerosafe_daq.protocol import load_protocol
from aerosafe_daq.recording import Session
from tests.conftest import PROTOCOLS

PM_COLUMNS = ["session", "trial", "sensor", "time", "t", "pm1_0", "pm2_5", "pm4_0", "pm10",
              "nc0_5", "nc1_0", "nc2_5", "nc4_0", "nc10", "typical_size"]


def test_quickstart_runs_on_the_sim_into_a_session(tmp_path):
    out = tmp_path / "session"
    result = CliRunner().invoke(app, ["run", str(PROTOCOLS / "quickstart.yaml"), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "3 of 3 trials done" in result.output
    plan = load_protocol(PROTOCOLS / "quickstart.yaml")
    session = Session(out)

    trials = session.trials.sort_values("trial")
    assert list(trials["trial"]) == [t.index for t in plan.trials]
    for row, trial in zip(trials.itertuples(), plan.trials, strict=True):
        assert (row.cough_row, row.cough_col, row.orientation) == (*trial.cough_cell,
                                                                    trial.orientation)
        assert bool(row.ac_power) == trial.ac.power and row.status == "done"
        if trial.purifier.power:
            assert (row.purifier_row, row.purifier_col) == trial.purifier.cell
        else:
            assert pd.isna(row.purifier_row)

    pm = session.pm
    assert list(pm.columns) == PM_COLUMNS
    assert str(pm["time"].dtype) == "datetime64[ns, UTC]"
    for (_, _), rows in pm.groupby(["trial", "sensor"]):
        assert np.allclose(np.diff(rows["t"].to_numpy()), 1.0)  # 1 Hz, no gap, no duplicate
        assert rows["t"].min() == -33.0  # the 30 s baseline before the 3 s of fog
        assert rows["t"].max() >= 180.0  # the 3 min record, then the settle
    assert pm["sensor"].nunique() == 9

    first = pm[pm.trial == 0]
    peak = first.loc[first["pm2_5"].idxmax()]
    assert peak["t"] > 0 and peak["pm2_5"] > 50  # the cough, seen after it fired

    events = session.events
    relays = events[events.source.isin(["cougher.fog", "cougher.compressor"])]
    assert list(relays[relays.trial == 0]["kind"]) == ["on", "off", "on", "off"]
    assert set(events[events.source == "engine"]["kind"]) >= {"trial_start", "cough",
                                                              "trial_end"}
