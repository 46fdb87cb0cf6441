"""Twin calibration: it recovers parameters it did not see, predicts held-out runs, runs on a
process pool and on a Dask cluster, and every consumer of the simulator takes its file."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from aerosafe_daq.catalog import PURIFIERS
from aerosafe_daq.protocol import load_testbed
from aerosafe_daq.protocol.plan import AcState, CoughSequence, PurifierState, SettleRule, Trial
from aerosafe_daq.sim.calibrate import (
    Case,
    Problem,
    case_scores,
    cases_from,
    fit,
    folds_of,
    simulate_case,
)
from aerosafe_daq.sim.parallel import mapper
from aerosafe_daq.sim.twin import (
    CalibrationError,
    TwinParameters,
    load_calibration,
    save_calibration,
)
from aerosafe_daq.sim.world import World
from tests.conftest import PROTOCOLS, REPO

CHAMBER = load_testbed(PROTOCOLS / "testbeds" / "chamber-3x3.yaml")
CADR = PURIFIERS["core-200s"].cadr_m3_per_s[3]
SENSORS = [s.id for s in CHAMBER.sensors]
RESOLUTION = 0.3
HIDDEN = TwinParameters(natural_mixing_m_s=0.015, volatile_fraction=0.7, evaporation_s=200.0)
"""Unlike the defaults (0.05 m/s, 0.99, 40 s): a still room, a fog that keeps a third."""
FREE = ("natural_mixing_m_s", "volatile_fraction", "evaporation_s")


def trial(cell, heading, ac=None, purifier=None) -> Trial:
    a = AcState(True, ac, "north", CHAMBER.ac.fans[ac]) if ac else AcState(False)
    p = PurifierState(True, purifier, False, 3, CADR) if purifier else PurifierState(False)
    return Trial(0, 0, 0, cell, heading, a, p, CoughSequence(1, 60, 0.95, 3.0), 0.0, 400.0,
                 SettleRule("none"))


def synthetic(specs, params, seconds=400, seed=0) -> list[Case]:
    """Recordings of a room whose twin has ``params``: the noise-free twin plus an SPS30's
    1.5 % and 0.3 ug/m3 of noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds + 1)
    cases = []
    for i, spec in enumerate(specs):
        case = Case(f"run{i}", f"run{i}#0", trial(*spec), "fog", SENSORS, t,
                    np.zeros((len(SENSORS), len(t))), np.ones(len(SENSORS)))
        x = simulate_case(CHAMBER, case, params, RESOLUTION)
        case.excess = x * (1 + 0.015 * rng.standard_normal(x.shape)) \
            + 0.3 * rng.standard_normal(x.shape)
        cases.append(case)
    return cases


SPECS = [((1, 1), "N"), ((0, 0), "E", None, (2, 2)), ((2, 1), "S"), ((0, 2), "W", None, (2, 0))]


@pytest.fixture(scope="module")
def recovered():
    cases = synthetic(SPECS, HIDDEN)
    problem = Problem(CHAMBER, cases, FREE, resolution_m=RESOLUTION, fit_gains=False)
    with mapper(workers=2) as run:
        result = fit(problem, run, budget=96, seed=1)
    return problem, result


def test_calibration_recovers_parameters_unlike_the_defaults(recovered):
    _, result = recovered
    got = result.params
    assert got.natural_mixing_m_s == pytest.approx(HIDDEN.natural_mixing_m_s, rel=0.3)
    assert got.volatile_fraction == pytest.approx(HIDDEN.volatile_fraction, abs=0.08)
    assert got.evaporation_s == pytest.approx(HIDDEN.evaporation_s, rel=0.35)
    assert result.evaluations <= 96 + 16


def test_the_calibrated_twin_predicts_runs_it_was_not_fitted_on(recovered):
    problem, result = recovered
    held = synthetic([((1, 0), "E"), ((2, 2), "W", None, (0, 0))], HIDDEN, seed=7)
    before = [case_scores(c, simulate_case(CHAMBER, c, problem.base, RESOLUTION))
              for c in held]
    after = [case_scores(c, simulate_case(CHAMBER, c, result.params, RESOLUTION))
             for c in held]
    for b, a in zip(before, after, strict=True):
        assert a["curve_error"] < 0.5 * b["curve_error"]
        assert a["mrt_error_s"] < b["mrt_error_s"]
    # doing nothing (predicting no excess) scores 1; the fitted twin is far better
    assert max(a["curve_error"] for a in after) < 0.3


def test_scores_are_zero_for_a_perfect_twin_and_one_for_predicting_nothing():
    case = synthetic([((1, 1), "N")], HIDDEN)[0]
    truth = simulate_case(CHAMBER, case, HIDDEN, RESOLUTION)
    case.excess = truth.copy()
    perfect = case_scores(case, truth)
    assert perfect["curve_error"] == pytest.approx(0.0, abs=1e-12)
    assert perfect["peak_time_error_s"] == 0.0 and perfect["mrt_error_s"] == 0.0
    assert case_scores(case, np.zeros_like(truth))["curve_error"] == pytest.approx(1.0)


def test_folds_keep_each_run_on_one_side():
    cases = synthetic([((1, 1), "N")] * 4, HIDDEN, seconds=60)
    for case, run in zip(cases, ("a", "a", "b", "c"), strict=True):
        case.run = run
    folds = folds_of(cases, 2)
    assert len(folds) == 2
    assert sorted(i for _, held in folds for i in held) == [0, 1, 2, 3]  # each held out once
    for train, held in folds:
        assert not {cases[i].run for i in train} & {cases[i].run for i in held}


def test_a_dask_local_cluster_gives_what_the_process_pool_gives():
    distributed = pytest.importorskip("distributed")
    cases = synthetic(SPECS[:2], HIDDEN, seconds=200)
    problem = Problem(CHAMBER, cases, FREE, resolution_m=RESOLUTION, fit_gains=False)
    with mapper(workers=2) as run:
        pool = fit(problem, run, budget=16, seed=3)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0") as cluster, mapper(cluster) as run:
        dask = fit(problem, run, budget=16, seed=3)
    assert dask.loss == pytest.approx(pool.loss, rel=1e-9)  # same candidates, same twin
    assert dask.params.values() == pool.params.values()


def test_calibration_files_round_trip_and_bad_ones_say_what_is_wrong(tmp_path):
    params = TwinParameters(natural_mixing_m_s=0.02, ac_filter_efficiency=0.25,
                            sensor_gains={"pm-00": 1.1})
    path = tmp_path / "cal.yaml"
    save_calibration(path, params, testbed="chamber-3x3")
    back = load_calibration(path)
    assert back.values() == params.values()
    assert back.sensor_gains == {"pm-00": 1.1}
    (tmp_path / "bad.yaml").write_text("parameters: {mixing: 2}\n")
    with pytest.raises(CalibrationError, match="unknown parameter 'mixing'"):
        load_calibration(tmp_path / "bad.yaml")
    (tmp_path / "out.yaml").write_text("parameters: {natural_mixing_m_s: 9}\n")
    with pytest.raises(CalibrationError, match="outside"):
        load_calibration(tmp_path / "out.yaml")


def test_every_consumer_of_the_twin_takes_a_calibration(tmp_path):
    """The testbed's calibration: key, the profile's sim entries and sim trial's flag all
    reach the world: a still room (hidden parameters) leaves the cough's far sensor lower a
    minute on than the default room does."""
    from aerosafe_daq.devices.registry import context_for
    from aerosafe_daq.protocol import load_profile

    path = tmp_path / "cal.yaml"
    save_calibration(path, HIDDEN, testbed="chamber-3x3")
    bed = CHAMBER.model_copy(update={"calibration": str(path)})
    assert World.for_testbed(bed).params.natural_mixing_m_s == HIDDEN.natural_mixing_m_s
    profile_file = tmp_path / "sim.yaml"
    profile_file.write_text("name: sim\nsensors:\n  '*': {driver: sim, calibration: cal.yaml}\n"
                            "cougher:\n  rover: {driver: sim}\n  fog: {driver: sim}\n"
                            "  compressor: {driver: sim}\npurifier:\n  rover: {driver: sim}\n"
                            "  fan: {driver: sim, model: core-200s}\nac: {driver: sim}\n")
    profile = load_profile(profile_file, CHAMBER)
    context = context_for(profile, CHAMBER)
    assert context.world.params.evaporation_s == HIDDEN.evaporation_s
    # a testbed file's relative calibration is taken from the testbed's folder
    text = (PROTOCOLS / "testbeds" / "chamber-3x3.yaml").read_text()
    (tmp_path / "bed.yaml").write_text(text + "\ncalibration: cal.yaml\n")
    assert load_testbed(tmp_path / "bed.yaml").calibration == str(path.resolve())
    (tmp_path / "bad-bed.yaml").write_text(text + "\ncalibration: missing.yaml\n")
    from aerosafe_daq.errors import ProtocolError

    with pytest.raises(ProtocolError, match="missing.yaml"):
        load_testbed(tmp_path / "bad-bed.yaml")


def test_sim_calibrate_cli_on_a_recorded_session_writes_a_usable_file(tmp_path):
    """From the README's path: record a session on the sim with hidden parameters, calibrate
    a twin on it from the CLI, and run sim trial with the file."""
    from typer.testing import CliRunner

    from aerosafe_daq.cli import app

    runner = CliRunner()

    def main(args):
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output
        return result.output

    hidden = tmp_path / "hidden.yaml"
    save_calibration(hidden, HIDDEN, testbed="chamber-3x3")
    session = tmp_path / "session"
    protocol = tmp_path / "p.yaml"
    protocol.write_text(
        f"name: cal\ntestbed: {PROTOCOLS / 'testbeds' / 'chamber-3x3.yaml'}\n"
        f"devices: {tmp_path / 'sim.yaml'}\n"
        "defaults: {baseline: 60 s, record: 300 s, settle: {until: none}}\n"
        "trials:\n  - trial: {cough_cell: [1, 1], orientation: N}\n"
        "  - trial: {cough_cell: [0, 0], orientation: E}\n"
        "  - trial: {cough_cell: [2, 1], orientation: S}\n")
    (tmp_path / "sim.yaml").write_text(
        f"name: sim\nsensors:\n  '*': {{driver: sim, calibration: {hidden}}}\n"
        "cougher:\n  rover: {driver: sim}\n  fog: {driver: sim}\n  compressor: {driver: sim}\n"
        "purifier:\n  rover: {driver: sim}\n  fan: {driver: sim, model: core-200s}\n"
        "ac: {driver: sim}\n")
    main(["run", str(protocol), "--out", str(session)])
    out = tmp_path / "cal.yaml"
    output = main(["sim", "calibrate", "--testbed", str(PROTOCOLS / "testbeds" /
                                                       "chamber-3x3.yaml"),
                 "--data", str(session), "--out", str(out), "--free",
                 "natural_mixing_m_s,volatile_fraction,evaporation_s", "--budget", "64",
                 "--resolution", "0.3", "--workers", "2", "--folds", "2", "--json"])
    body = json.loads(output.strip().splitlines()[-1])
    assert set(body) >= {"parameters", "holdout"}
    for side in ("before", "after"):
        assert set(body["holdout"][side]) >= {"curve_error", "peak_time_error_s",
                                              "mrt_error_s"}
        assert all(math.isfinite(v) for v in body["holdout"][side].values())
    hold = body["holdout"]
    assert hold["after"]["curve_error"] < hold["before"]["curve_error"]
    # beside the trivial twins that would embarrass it
    assert hold["nothing"]["curve_error"] == pytest.approx(1.0)
    assert hold["after"]["curve_error"] < min(hold["mean_curve"]["curve_error"], 1.0)
    assert load_calibration(out).natural_mixing_m_s == pytest.approx(
        body["parameters"]["natural_mixing_m_s"], rel=1e-5)  # the file keeps 6 digits
    assert out.with_suffix(".png").stat().st_size > 10_000
    trial_out = tmp_path / "trial.parquet"
    main(["sim", "trial", "--cough-cell", "1,1", "--orientation", "N", "--record", "60 s",
          "--baseline", "10 s", "--calibration", str(out), "--out", str(trial_out)])
    assert trial_out.exists()


def test_cases_from_a_log_folder_take_their_conditions_file(tmp_path):
    import shutil

    data = REPO / "tests" / "data" / "robwiss-sps30"
    shutil.copy(data / "20220804_ACH_vd.csv", tmp_path / "natural.csv")
    (tmp_path / "conditions.yaml").write_text(
        "aerosol: salt\nac: 'on:on'\ncough_cell: [1, 0]\norientation: E\nfog_s: 25\n")
    bed = load_testbed(REPO / "tests" / "data" / "testbeds" / "robwiss-chamber.yaml")
    cases = cases_from([tmp_path], bed)
    assert len(cases) == 1
    case = cases[0]
    assert case.aerosol == "salt" and case.trial.ac.power and case.sensors == ["sps30"]
    assert case.t[-1] == 1800  # compared for max_record_s
    # the twin with the defaults already follows the real chamber's natural decay
    pred = simulate_case(bed, case, TwinParameters(), 0.25)
    late = (case.t >= 300) & np.isfinite(case.excess[0])
    k_real = -np.polyfit(case.t[late], np.log(case.excess[0, late]), 1)[0]
    k_twin = -np.polyfit(case.t[late], np.log(pred[0, late]), 1)[0]
    assert k_twin == pytest.approx(k_real, rel=0.35)


def test_a_fill_is_spread_over_its_seconds_and_the_purifier_starts_when_told():
    from aerosafe_daq.sim.calibrate import CalibrationDataError, conditions_trial

    bed = load_testbed(REPO / "tests" / "data" / "testbeds" / "robwiss-chamber.yaml")
    fill = conditions_trial(bed, {"fog_s": 25, "release_s": 100, "purifier": "0,1:4",
                                  "purifier_model": "core-400s"})
    assert fill.cough.count == 10 and fill.cough.interval_s == 10.0
    assert fill.cough.fog_s * fill.cough.count == pytest.approx(25.0)  # the same mass
    assert fill.purifier.cadr_m3_per_s == PURIFIERS["core-400s"].cadr_m3_per_s[4]
    with pytest.raises(CalibrationDataError, match="unknown key 'fan'"):
        conditions_trial(bed, {"fan": 3})
    # the purifier switched on later leaves the first part of the curve as it was
    t = np.arange(0.0, 301)
    case = Case("r", "r#0", fill, "salt", ["sps30"], t, np.zeros((1, len(t))), np.ones(1))
    early = simulate_case(bed, case, TwinParameters(), 0.25)  # on from the release
    case.purifier_on_s = 200.0
    switched = simulate_case(bed, case, TwinParameters(), 0.25)
    assert early[0, 150] < 0.5 * switched[0, 150]
    assert switched[0, 299] < 0.5 * switched[0, 199]  # falls fast once it runs
