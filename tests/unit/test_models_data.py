"""Trial tensors from sim sessions, the normalization, the features and the model metrics."""

from __future__ import annotations

import json
import shutil
import textwrap
from dataclasses import replace

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from aerosafe_daq.cli import app
from aerosafe_daq.models import (
    CONDITION_COLUMNS,
    ModelError,
    Normalization,
    global_features,
    load_trials,
    mrt,
    node_features,
    scores,
)
from tests.conftest import PROTOCOLS

PROTOCOL = """
    name: models-small
    testbed: testbeds/chamber-3x3.yaml
    devices: devices/sim.yaml
    seed: 3
    defaults:
      baseline: 30 s
      record: 3 min
      settle: {until: none}
      cough: {count: 1, duration: 0.95 s, fog: 3 s}
    trials:
      - trial: {cough_cell: [1, 1], orientation: N}
      - trial: {cough_cell: [0, 1], orientation: E, ac: {power: on, fan: low, location: east},
                cough: {count: 2, interval: 40 s}}
      - trial: {cough_cell: [2, 1], orientation: S, purifier: {cell: [0, 1], fan: 3}}
"""
STEP_S, HORIZON_S = 10.0, 180.0


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A three-trial sim session (a few seconds to record)."""
    root = tmp_path_factory.mktemp("models")
    shutil.copytree(PROTOCOLS / "testbeds", root / "testbeds")
    shutil.copytree(PROTOCOLS / "devices", root / "devices")
    (root / "small.yaml").write_text(textwrap.dedent(PROTOCOL).lstrip())
    out = root / "session"
    result = CliRunner().invoke(app, ["run", str(root / "small.yaml"), "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="module")
def trials(session):
    return load_trials(session, step_s=STEP_S, horizon_s=HORIZON_S)


def test_load_trials_gives_nine_cells_on_the_time_base_from_the_cough(trials):
    t = int(HORIZON_S / STEP_S) + 1
    assert trials.t_s[0] == 0.0 and trials.t_s[-1] == HORIZON_S and trials.t_s.size == t
    assert trials.y.shape == (3, 9, t) and trials.y.dtype == np.float64
    assert trials.delta.shape == trials.mrt_s.shape == (3, 9)
    assert np.isfinite(trials.y).all() and (trials.delta > 0).all()
    assert len(trials) == 3 and tuple(trials.conditions.columns) == CONDITION_COLUMNS
    assert trials.grid.n_cells == 9 and trials.grid.testbed == "chamber-3x3"
    assert trials.grid.purifier_cadr_m3_h[3] == pytest.approx(167.0)
    # the puff from cell [1, 1] travels north: the cell it faces ([2, 1]) peaks highest,
    # and before the cells behind the cougher (row 0)
    first = trials.y[0]
    assert int(np.argmax(first.max(axis=1))) == 7
    assert first[7].argmax() < min(first[c].argmax() for c in (0, 1, 2))
    assert first.max() > 0.1 and np.abs(first[:, -1]).max() < 0.05


def test_conditions_say_ac_purifier_and_coughs_as_the_contract_does(trials):
    c = trials.conditions
    assert list(c["ac_fan"]) == ["off", "low", "off"]
    assert list(c["ac_location"]) == ["north", "east", "north"]  # default: north
    assert list(c["purifier_row"]) == [-1, -1, 0]
    assert list(c["purifier_fan"]) == [0, 0, 3]
    assert c["setup"][1] == "base|ac-east|fan-low"
    assert c["cough_times_s"][0] == (0.0,)
    assert c["cough_times_s"][1] == pytest.approx((0.0, 40.0), abs=0.01)


def test_a_session_recorded_before_the_ac_location_column_still_has_it(session, tmp_path):
    old = tmp_path / "old"
    shutil.copytree(session, old)
    table = pd.read_parquet(old / "trials.parquet")
    table.drop(columns=["ac_location"], errors="ignore").to_parquet(old / "trials.parquet")
    conditions = load_trials(old, step_s=STEP_S, horizon_s=HORIZON_S).conditions
    assert list(conditions["ac_location"]) == ["north", "east", "north"]  # from trial_start


def test_normalization_round_trips_and_a_given_one_is_kept(session, trials):
    norm = trials.norm
    assert norm.size == "pm2_5" and norm.scale_ug_m3 > 100
    assert Normalization.from_dict(norm.to_dict()) == norm
    np.testing.assert_allclose(norm.apply(norm.invert(trials.y)), trials.y)
    other = Normalization("pm2_5", norm.scale_ug_m3 * 2)
    again = load_trials(session, step_s=STEP_S, horizon_s=HORIZON_S, norm=other)
    np.testing.assert_allclose(again.y * 2, trials.y)
    np.testing.assert_allclose(again.delta * 2, trials.delta)


def test_normalization_scale_is_the_99th_percentile_of_trial_peaks():
    excess = np.zeros((200, 9, 5))
    excess[:, 3, 2] = np.arange(1, 201)
    assert Normalization.fit(excess).scale_ug_m3 == pytest.approx(np.percentile(
        np.arange(1, 201), 99))


def test_subset_keeps_rows_together(trials):
    part = trials.subset([2, 0])
    assert list(part.conditions["trial"]) == [2, 0]
    np.testing.assert_array_equal(part.y[1], trials.y[0])
    assert len(trials.subset(trials.conditions["purifier_fan"].to_numpy() == 0)) == 2


def test_grid_mismatch_is_one_clear_error(session, trials):
    other = replace(trials.grid, rows=4, cols=4)
    with pytest.raises(ModelError, match=r"trained for testbed chamber-3x3 \(3x3 cells\); "
                                         r"the data is 4x4"):
        trials.grid.check_matches(other)
    with pytest.raises(ModelError, match="trained for testbed chamber-3x3"):
        load_trials(session, grid=replace(trials.grid, rows=4, cols=4))


def test_not_a_session_no_trials_and_mixed_testbeds_are_model_errors(session, tmp_path):
    with pytest.raises(ModelError, match="not a session folder"):
        load_trials(tmp_path)
    aborted = tmp_path / "aborted"
    shutil.copytree(session, aborted)
    table = pd.read_parquet(aborted / "trials.parquet").assign(status="aborted")
    table.to_parquet(aborted / "trials.parquet")
    _retag(aborted, session="aborted")
    with pytest.raises(ModelError, match="no usable trials"):
        load_trials(aborted)
    other = tmp_path / "other"
    shutil.copytree(session, other)
    _retag(other, session="other", testbed="chamber-b")
    with pytest.raises(ModelError, match="different testbeds"):
        load_trials([session, other])


def _retag(folder, **changes):
    meta = json.loads((folder / "session.json").read_text())
    if "testbed" in changes:
        meta["testbed"]["name"] = changes.pop("testbed")
    meta.update(changes)
    (folder / "session.json").write_text(json.dumps(meta))


def test_features_have_the_documented_layout(trials):
    g = global_features(trials.conditions, trials.grid, trials.t_s)
    n = node_features(trials.conditions, trials.grid, trials.t_s)
    c, t = 9, trials.t_s.size
    assert g.shape == (3, t, 2 * c + 4 + 3 + 2 + 2) and g.dtype == np.float32
    assert n.shape == (3, t, c, 4 + g.shape[2]) and n.dtype == np.float32
    assert g[0, 0, :c].sum() == 1 and g[0, 0, 4] == 1  # cough cell [1, 1]
    assert g[2, 0, c + 4 + 1] == 1 and g[2, 0, 2 * c + 4] == 1  # purifier [0, 1], fan 3/3
    assert g[1, 0, 2 * c + 6] == pytest.approx(250 / 400)  # AC low / high
    np.testing.assert_allclose(g[0, :, -2], trials.t_s / HORIZON_S, rtol=1e-6)
    since = g[1, :, -1] * HORIZON_S
    assert since[3] == pytest.approx(30.0, abs=0.1) and since[5] == pytest.approx(10.0, abs=0.1)
    assert n[0, 0, 7, 1] == 1 and n[0, 0, :, 1].sum() == 1  # faces north: [2, 1]
    np.testing.assert_array_equal(n[:, :, 3, 4:], g)


def test_mrt_of_an_exponential_is_log_of_peak_over_delta_over_k():
    t = np.arange(0.0, 901.0)
    k, amplitude, delta = 0.02, 1.0, 1e-3
    y = (amplitude * np.exp(-k * t))[None, None, :]
    got = mrt(t, y, np.array([[delta]]))
    assert got[0, 0] == pytest.approx(np.log(amplitude / delta) / k, abs=1.0)
    censored = mrt(t, y, np.array([[1e-12]]))
    assert censored[0, 0] == 900.0  # never returns: counts as the horizon


def test_scores_of_a_perfect_and_a_shifted_prediction(trials):
    perfect = scores(trials, trials.y)
    assert perfect["mae"] == 0 and perfect["mse"] == 0 and perfect["mrte_s"] == 0
    assert perfect["rho"] == pytest.approx(1.0)
    worse = scores(trials, trials.y + 0.01)
    assert worse["mae"] == pytest.approx(0.01) and worse["mse"] == pytest.approx(1e-4)
    assert worse["mrte_s"] > 0
