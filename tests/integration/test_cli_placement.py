"""``aerosafe place``, ``aerosafe evaluate placement`` and the live placement in ``aerosafe run``,
on the simulated testbed."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from aerosafe_daq.cli import app
from aerosafe_daq.models import save_model
from aerosafe_daq.placement import builtin_model, grid_of
from aerosafe_daq.protocol import load_testbed
from aerosafe_daq.recording import Session
from tests.conftest import PROTOCOLS

BED = load_testbed(PROTOCOLS / "testbeds" / "chamber-3x3.yaml")
TESTBED = str(PROTOCOLS / "testbeds" / "chamber-3x3.yaml")


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    run = tmp_path_factory.mktemp("models") / "compartment"
    save_model(builtin_model.build(grid_of(BED)), run)
    return run


def invoke(*args: str):
    return CliRunner().invoke(app, [str(a) for a in args])


def test_place_prints_the_grid_of_predicted_mrts_and_the_chosen_cell(model_dir):
    result = invoke("place", "--model", model_dir, "--cough-cell", "1,1", "--orientation", "N",
                    "--purifier-at", "0,0", "--ac", "low", "--testbed", TESTBED)
    assert result.exit_code == 0, result.output
    assert "predicted room MRT (s)" in result.output and "cough" in result.output
    assert "chosen cell [" in result.output and "(P)" in result.output
    decision = json.loads(invoke("place", "--model", model_dir, "--cough-cell", "1,1",
                                 "--orientation", "N", "--purifier-at", "0,0", "--ac", "low",
                                 "--testbed", TESTBED, "--json").output)
    assert len(decision["predicted_mrt_s"]) == 8 and "1,1" not in decision["predicted_mrt_s"]
    assert f"chosen cell {decision['cell']}" in result.output


def test_place_by_exposure_over_the_occupied_cells(model_dir, lab):
    seated = lab.write("testbeds/seated.yaml", (lab.root / "testbeds" / "chamber-3x3.yaml")
                       .read_text() + "occupied: [[2, 2]]\n")
    args = ["place", "--model", model_dir, "--cough-cell", "1,1", "--orientation", "N",
            "--purifier-at", "0,0", "--objective", "exposure"]
    result = invoke(*args, "--testbed", seated)
    assert result.exit_code == 0, result.output
    assert "predicted exposure over the occupied cells 2,2 (ug s/m3)" in result.output
    assert "lowest predicted occupied-cell exposure" in result.output
    room = json.loads(invoke(*args, "--testbed", TESTBED, "--json").output)
    seat = json.loads(invoke(*args, "--testbed", seated, "--json").output)
    assert room["objective"] == "exposure" and room["occupied"] is None
    assert seat["occupied"] == [[2, 2]] and seat["predicted_exposure"] != room[
        "predicted_exposure"]
    assert room["predicted_exposure"].keys() == room["predicted_mrt_s"].keys()
    assert room["cell"] == [2, 1]  # the cell the cough faces takes the plume first


@pytest.mark.parametrize(("args", "message"), [
    (["--objective", "dose"], "--objective 'dose': use one of mrt, exposure"),
    (["--exposure-tolerance", "-1"], "--exposure-tolerance -1: use 0 or more"),
    (["--cough-cell", "5,5"], "--cough-cell: cell [5, 5] is outside the 3 x 3 grid"),
    (["--cough-cell", "one"], "--cough-cell 'one': write ROW,COL"),
    (["--purifier-at", "1,9"], "--purifier-at: cell [1, 9] is outside"),
    (["--ac", "turbo"], "--ac 'turbo': use one of off, low, high"),
    (["--orientation", "up"], "--orientation: orientation 'up' is not one of"),
])
def test_place_reports_a_bad_value_in_one_line(model_dir, args, message):
    base = {"--cough-cell": "1,1", "--orientation": "N"}
    for key, value in zip(args[::2], args[1::2], strict=True):
        base[key] = value
    flat = [x for kv in base.items() for x in kv]
    result = invoke("place", "--model", model_dir, "--testbed", TESTBED, *flat)
    assert result.exit_code == 2
    assert result.output.strip().splitlines() == [f"error: {message}"] or \
        message in result.output.strip().splitlines()[0]
    assert "Traceback" not in result.output


def test_place_refuses_a_missing_run_folder_and_a_model_of_another_grid(model_dir, tmp_path):
    missing = invoke("place", "--model", tmp_path / "nothing", "--cough-cell", "1,1",
                     "--orientation", "N", "--testbed", TESTBED)
    assert missing.exit_code == 2 and "no such run folder" in missing.output
    other = tmp_path / "other"
    save_model(builtin_model.build(grid_of(BED)), other)
    meta = json.loads((other / "model.json").read_text())
    meta["grid"].update(testbed="big-room", rows=4, cols=4)
    (other / "model.json").write_text(json.dumps(meta))
    result = invoke("place", "--model", other, "--cough-cell", "1,1", "--orientation", "N",
                    "--testbed", TESTBED)
    assert result.exit_code == 2
    assert result.output.strip() == ("error: the model was trained for testbed big-room (4x4 "
                                     "cells); the testbed is from testbed chamber-3x3 (3x3 "
                                     "cells)")


def test_evaluate_placement_runs_the_strategies_in_the_sim(model_dir, tmp_path):
    result = invoke("evaluate", "placement", "--model", model_dir, "--scenarios", "1",
                    "--resolution", "0.3", "--json", "--out", tmp_path, "--testbed", TESTBED)
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["scenarios"] == 1 and summary["sim_runs"] == 8
    assert set(summary["strategies"]) == {"optimal", "fixed-corner", "random-neighbour", "oracle"}
    oracle = summary["strategies"]["oracle"]["mrt_s"]
    assert all(s["mrt_s"] >= oracle for s in summary["strategies"].values())
    assert (tmp_path / "placement-single.png").stat().st_size > 10_000
    saved = json.loads((tmp_path / "placement-single.json").read_text())
    assert len(saved["scenarios"][0]["true_mrt_s"]) == 8


def test_evaluate_placement_by_exposure_scores_each_strategy_by_both(model_dir, tmp_path):
    result = invoke("evaluate", "placement", "--model", model_dir, "--scenarios", "1",
                    "--resolution", "0.3", "--json", "--out", tmp_path, "--testbed", TESTBED,
                    "--objective", "exposure", "--aerosol", "respiratory")
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["objective"] == "exposure" and summary["aerosol"] == "respiratory"
    strategies = summary["strategies"]
    assert all({"mrt_s", "exposure"} <= set(s) for s in strategies.values())
    assert all(s["exposure"] >= strategies["oracle"]["exposure"] for s in strategies.values())
    assert all(s["mrt_s"] >= strategies["oracle"]["mrt_s"] for s in strategies.values())
    assert set(summary["metrics"]) == {"mrt", "exposure"}
    assert summary["optimal_at_or_below"] == summary["metrics"]["exposure"]["optimal_at_or_below"]
    saved = json.loads((tmp_path / "placement-single-exposure.json").read_text())
    assert len(saved["scenarios"][0]["true_exposure"]) == 8
    assert (tmp_path / "placement-single-exposure.png").exists()


def test_evaluate_placement_takes_one_or_three_coughs(model_dir, tmp_path):
    result = invoke("evaluate", "placement", "--model", model_dir, "--coughs", "2",
                    "--testbed", TESTBED)
    assert result.exit_code == 2 and "--coughs 2: use 1 or 3" in result.output


POLICY = """
    name: live-placement
    testbed: testbeds/chamber-3x3.yaml
    devices: devices/sim.yaml
    seed: 3
    defaults:
      baseline: 20 s
      record: 150 s
      settle: {until: none}
      cough: {count: 2, interval: 60 s, duration: 0.95 s, fog: 3 s}
    trials:
      - trial: {cough_cell: [1, 1], orientation: N, ac: {power: on, fan: low},
                purifier: {cell: policy, fan: 3}}
"""


def test_a_policy_trial_moves_the_purifier_where_algorithm_1_says(lab, model_dir, timing):
    protocol = lab.write("live.yaml", POLICY)
    out = lab.root / "session"
    result = invoke("run", protocol, "--out", out, "--placement-model", model_dir)
    assert result.exit_code == 0, result.output
    session = Session(out)
    events = session.events
    decisions = events[(events.source == "placement") & (events.kind == "decision")]
    assert len(decisions) == 2  # one per cough heard
    first = json.loads(decisions["value"].iloc[0])
    assert first["heard"] == "event" and first["t_s"] == pytest.approx(0.95)
    assert len(first["predicted_mrt_s"]) == 8
    timing("live placement decision", first["latency_s"], 1.0, 10.0, unit="s")
    moves = events[(events.source == "purifier.rover") & (events.kind == "goto")]
    cell = first["cell"]
    assert tuple(cell) != BED.agents["purifier"].home  # [0, 0]: it has to move
    assert list(moves["value"]) == [json.dumps(f"cell {cell} (policy)")]
    assert moves["time"].iloc[0] >= decisions["time"].iloc[0]
    trial = session.trials.iloc[0]
    assert bool(trial["purifier_policy"]) and trial["status"] == "done"
    assert [trial["purifier_row"], trial["purifier_col"]] == cell


def test_a_policy_trial_by_exposure_records_its_objective(lab, model_dir):
    protocol = lab.write("live.yaml", POLICY.replace("{cell: policy, fan: 3}",
                                                     "{cell: policy, fan: 3, objective: exposure}"))
    out = lab.root / "session"
    result = invoke("run", protocol, "--out", out, "--placement-model", model_dir)
    assert result.exit_code == 0, result.output
    events = Session(out).events
    decisions = events[(events.source == "placement") & (events.kind == "decision")]
    first = json.loads(decisions["value"].iloc[0])
    assert first["objective"] == "exposure" and len(first["predicted_exposure"]) == 8
    assert "exposure" in first["reason"]


def test_run_refuses_a_missing_placement_model_before_anything_moves(lab, tmp_path):
    protocol = lab.write("live.yaml", POLICY)
    result = invoke("run", protocol, "--out", lab.root / "s", "--placement-model",
                    tmp_path / "missing")
    assert result.exit_code == 2 and "no such run folder" in result.output
    assert not (lab.root / "s").exists()


def test_a_policy_run_without_a_model_uses_the_builtin_one(lab):
    protocol = lab.write("live.yaml", POLICY)
    result = invoke("run", protocol, "--out", lab.root / "s")
    assert result.exit_code == 0, result.output
    events = Session(lab.root / "s").events
    assert (events.source == "placement").sum() == 2


@pytest.mark.slow
def test_the_closed_loop_at_full_resolution_with_travel_and_three_coughs():
    from aerosafe_daq.placement import Placer, SimSettings, draw_scenarios, evaluate

    placer = Placer(builtin_model.build(grid_of(BED)), BED)
    scenarios = draw_scenarios(BED, 2, coughs=3, seed=5)
    result = evaluate(placer, scenarios, SimSettings(travel=True), jobs=2)
    summary = result.summary()
    assert summary["coughs"] == 3 and result.runs >= 16
    for row in result.rows:
        oracle = row["strategies"]["oracle"]["mrt_s"]
        assert min(row["true_mrt_s"].values()) == oracle
        assert all(s["mrt_s"] >= oracle or len(s["cells"]) > 1
                   for s in row["strategies"].values())
