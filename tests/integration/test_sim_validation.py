"""The simulated testbed against physics it must obey and against real measurements."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from aerosafe_daq.catalog import PURIFIERS
from aerosafe_daq.protocol import load_testbed
from aerosafe_daq.protocol.plan import AcState, CoughSequence, PurifierState, SettleRule, Trial
from aerosafe_daq.residence import fit_decay
from aerosafe_daq.sim.aerosol import RESPIRATORY, SALT, Aerosol
from aerosafe_daq.sim.room import VoxelRoom
from aerosafe_daq.sim.sources import Puff
from aerosafe_daq.sim.trial import run_trial
from aerosafe_daq.sim.twin import TwinParameters
from aerosafe_daq.sim.world import World
from tests.conftest import PROTOCOLS, REPO

DATA = REPO / "tests" / "data"
CHAMBER = load_testbed(PROTOCOLS / "testbeds" / "chamber-3x3.yaml")
CADR_200S = PURIFIERS["core-200s"].cadr_m3_per_s[3]
COUGH = Puff(0.00247, 0.95, 3000.0)  # 2.6 L/s for 0.95 s, 3 s of fog
INERT = Aerosol("inert", cmd_um=1.0, gsd=1.8, density_g_cm3=1.0, deposition_per_s=(0,) * 5)


def excess_pm25(world: World) -> float:
    """Noise-free room mean of the puffs' PM2.5 (background left out)."""
    _, mass, _ = world.bins_at_sensors()
    return float(mass[:, :3].sum(axis=1).mean())


def sensor_pm25(world: World) -> np.ndarray:
    _, mass, _ = world.bins_at_sensors()
    return mass[:, :3].sum(axis=1)


def trial(cough, heading, *, ac=None, purifier=None, record=600.0, baseline=60.0) -> Trial:
    ac_state = AcState(True, ac, "north", CHAMBER.ac.fans[ac]) if ac else AcState(False)
    pur = PurifierState(True, purifier, False, 3, CADR_200S) if purifier else PurifierState(False)
    return Trial(0, 0, 0, cough, heading, ac_state, pur, CoughSequence(1, 60, 0.95, 3.0),
                 baseline, record, SettleRule("none"))


def test_sealed_room_keeps_its_mass_for_15_minutes():
    sealed = CHAMBER.model_copy(update={"exhaust": None, "leakage": 0.0})
    world = World(sealed, aerosol=INERT, params=TwinParameters(ac_filter_efficiency=0.0))
    world.set_ac(True, "high")
    world.place("cougher", (1, 1), "E")
    world.release(COUGH)
    start = world.airborne_mass_ug().sum()
    for _ in range(15):
        world.clock.advance(60)
        assert world.airborne_mass_ug().sum() == pytest.approx(start, rel=5e-3)
    assert start == pytest.approx(COUGH.mass_ug, rel=1e-9)


UNIFORM = Aerosol("uniform", cmd_um=1.0, gsd=1.8, density_g_cm3=1.0,
                  deposition_per_s=(1 / 3600,) * 5)  # 1 /h whatever the size


def test_well_mixed_decay_is_ventilation_plus_cadr_plus_ac_filter_plus_deposition():
    world = World(CHAMBER, aerosol=UNIFORM)
    world.set_ac(True, "high")  # 400 m3/h recirculating through 21 m3: well mixed
    world.place("purifier", (2, 0))
    world.set_purifier(True, (2, 0), CADR_200S, 3)
    world.place("cougher", (0, 2), "N")
    background = world.bins_at_sensors()[1][:, 2].mean()
    world.release(COUGH)
    t, excess = [], []
    for second in range(1, 901):
        world.clock.advance(1)
        if second >= 180:
            t.append(second)
            excess.append(world.bins_at_sensors()[1][:, 2].mean() - background)  # 1-2.5 um
    k = -np.polyfit(t, np.log(excess), 1)[0]
    volume = world.room.air_volume_m3
    ac_flow = CHAMBER.ac.fans["high"]
    expected = ((CHAMBER.exhaust.flow + CADR_200S + world.ac_filter_efficiency * ac_flow)
                / volume + CHAMBER.leakage + world.deposition_factor / 3600)
    assert k == pytest.approx(expected, rel=0.05)


SEALED = CHAMBER.model_copy(update={"exhaust": None, "leakage": 0.0})
NO_DEPOSITION = Aerosol("inert", cmd_um=1.0, gsd=1.8, density_g_cm3=1.0,
                        deposition_per_s=(0,) * 5)


@pytest.mark.parametrize("sink", ["none", "leakage", "exhaust", "purifier", "ac filter",
                                  "ac outdoor air", "deposition"])
def test_each_sink_takes_exactly_its_share_of_the_mass(sink):
    """Mass balance per sink: in a room stirred by the AC, each sink alone removes the
    airborne mass at its own rate (flow over volume, or its first-order rate)."""
    bed, aerosol, params = SEALED, NO_DEPOSITION, {"ac_filter_efficiency": 0.0}
    ac_flow = CHAMBER.ac.fans["high"]
    volume = VoxelRoom(CHAMBER, 0.1).air_volume_m3
    expected = 0.0
    if sink == "leakage":
        bed = SEALED.model_copy(update={"leakage": 2 / 3600})
        expected = 2 / 3600
    elif sink == "exhaust":
        bed = SEALED.model_copy(update={"exhaust": CHAMBER.exhaust.model_copy(
            update={"flow": 100 / 3600})})
        expected = 100 / 3600 / volume
    elif sink == "ac filter":
        params = {"ac_filter_efficiency": 0.3}
        expected = 0.3 * ac_flow / volume
    elif sink == "ac outdoor air":
        params = {"ac_filter_efficiency": 0.0, "ac_fresh_air_fraction": 0.2}
        expected = 0.2 * ac_flow / volume
    elif sink == "deposition":
        aerosol = UNIFORM
    world = World(bed, aerosol=aerosol, params=TwinParameters(**params))
    world.set_ac(True, "high")
    if sink == "purifier":
        world.place("purifier", (2, 0))
        world.set_purifier(True, (2, 0), CADR_200S, 3)
        expected = CADR_200S / volume
    if sink == "deposition":
        expected = world.deposition_factor / 3600
    world.place("cougher", (0, 2), "N")
    world.release(COUGH)
    world.clock.advance(120)  # the puff has spread through the room
    m0 = world.airborne_mass_ug().sum()
    world.clock.advance(600)
    m1 = world.airborne_mass_ug().sum()
    k = -np.log(m1 / m0) / 600
    if sink == "none":
        assert m1 == pytest.approx(m0, rel=2e-3)
        assert m0 == pytest.approx(COUGH.mass_ug * world.aerosol.per_particle(0.0)[1].sum()
                                   / world.aerosol.mean_particle_mass_ug, rel=5e-3)
    else:
        assert k == pytest.approx(expected, rel=0.05)


def real_decay_rates(pattern: str) -> list[float]:
    rates = []
    for path in sorted((DATA / "robwiss-sps30").glob(pattern)):
        frame = pd.read_csv(path)
        rates.append(fit_decay(frame["time"].to_numpy(), frame["mPM2.5"].to_numpy()).rate_per_h)
    return rates


def test_real_chamber_decay_with_a_core_400s():
    real = np.median(real_decay_rates("*Levoit400s*.csv"))
    assert 100 < real < 125  # the data as fitted upstream (one outlier run among them)
    testbed = load_testbed(DATA / "testbeds" / "robwiss-chamber.yaml")
    world = World(testbed, aerosol=SALT, seed=2)
    world.set_ac(True, "on")
    world.place("cougher", (1, 0), "E")
    world.release(Puff(0.002, 0.95, 18_000.0))  # the nebuliser's fill
    world.clock.advance(60)  # mixed by the fan before the purifier starts
    world.place("purifier", (0, 1))
    world.set_purifier(True, (0, 1), PURIFIERS["core-400s"].cadr_m3_per_s[4], 4)
    t, pm = [], []
    for second in range(240):
        world.clock.advance(1)
        t.append(second)
        pm.append(world.read_sensors()["sps30"]["pm2_5"])
    simulated = fit_decay(np.array(t), np.array(pm)).rate_per_h
    assert simulated == pytest.approx(real, rel=0.15)


def test_real_chamber_natural_decay_is_slow():
    natural = real_decay_rates("*ACH_vd.csv")[0]
    assert 1.0 < natural < 4.0


OFFICE = load_testbed(DATA / "testbeds" / "office.yaml")


def office_cough(ac: str | None, seconds: int = 600, aerosol=None) -> np.ndarray:
    """Noise-free PM2.5 excess at the office's six sensors (sensors x seconds from 0)."""
    world = World(OFFICE, mouth_height_m=1.5, **({"aerosol": aerosol} if aerosol else {}))
    if ac:
        world.set_ac(True, ac)
    world.place("cougher", (0, 1), "N")
    background = sensor_pm25(world)
    world.release(COUGH)
    rows = []
    for second in range(seconds + 1):
        if second:
            world.clock.advance(1)
        rows.append(sensor_pm25(world) - background)
    return np.array(rows).T


def test_the_cough_arrives_where_it_points_seconds_later_not_everywhere_at_once():
    excess = office_cough(None, 120)
    ids = [s.id for s in OFFICE.sensors]
    ahead, behind = ids.index("s11"), ids.index("s00")  # the cell it faces; a back corner
    mean = excess.mean(axis=0)
    assert mean.argmax() >= 2  # the room mean peaks once the puff has travelled
    assert excess[:, 0].max() < 0.05 * mean.max()  # nothing has arrived at t = 0
    assert excess[ahead].argmax() < excess[behind].argmax()
    assert excess[ahead].max() > 2 * excess[behind].max()


def test_the_ac_mixes_the_room_and_changes_how_fast_it_returns():
    from aerosafe_daq.residence.metrics import time_to_baseline

    spread, back = {}, {}
    t = np.arange(601.0)
    for ac in (None, "low", "high"):
        excess = office_cough(ac)
        spread[ac] = excess[:, 60].std() / excess[:, 60].mean()
        back[ac] = time_to_baseline(t, excess.mean(axis=0)[None], 1.0)[0][0]
    # a minute after the cough the sensors disagree less the harder the AC blows
    assert spread["high"] < spread["low"] < spread[None]
    assert spread["high"] < 0.05
    # the AC's coil and filter take their share: the room is back sooner
    assert back["high"] < back["low"] < back[None]
    assert back["high"] < 0.9 * back[None]


def test_with_the_ac_off_the_cell_the_cough_faces_peaks_first_and_highest():
    frame = run_trial(World(CHAMBER), trial((0, 0), "N"))
    faced = frame[frame.sensor == "pm-10"].set_index("t")["pm2_5"]  # the puff's way
    far = frame[frame.sensor == "pm-22"].set_index("t")["pm2_5"]
    assert faced.max() > 5 * far.max()
    assert faced.idxmax() < far.idxmax()


def excess_after_cough(cough, heading, *, purifier=None, ac=None, seconds=600,
                       aerosol=None) -> pd.Series:
    """Noise-free room-mean PM2.5 excess after one cough, by second."""
    world = World(CHAMBER, **({"aerosol": aerosol} if aerosol else {}))
    if ac:
        world.set_ac(True, ac)
    if purifier:
        world.place("purifier", purifier)
        world.set_purifier(True, purifier, CADR_200S, 3)
    world.place("cougher", cough, heading)
    background = excess_pm25(world)
    world.release(COUGH)
    series = {}
    for second in range(1, seconds + 1):
        world.clock.advance(1)
        series[second] = excess_pm25(world) - background
    return pd.Series(series)


@pytest.mark.parametrize("ac", [None, "low"])
def test_with_respiratory_nuclei_the_purifier_is_the_lever(ac):
    """Non-volatile droplet nuclei stay until something removes them: without a purifier
    the room is not back within 30 min; a purifier in any cell brings it back and cuts the
    exposure (the integral of the room-mean excess) by more than half."""
    from aerosafe_daq.residence.metrics import time_to_baseline

    t = np.arange(1, 1801, dtype=float)
    alone = excess_after_cough((0, 0), "E", ac=ac, seconds=1800, aerosol=RESPIRATORY)
    assert not time_to_baseline(t, alone.to_numpy()[None], 1.0)[1][0]
    for cell in ((0, 2), (1, 1), (2, 2)):
        helped = excess_after_cough((0, 0), "E", purifier=cell, ac=ac, seconds=1800,
                                    aerosol=RESPIRATORY)
        mrt, back = time_to_baseline(t, helped.to_numpy()[None], 1.0)
        assert back[0] and mrt[0] < 1800
        assert helped.sum() < 0.5 * alone.sum()


def test_mirrored_configurations_give_mirrored_fields():
    bare = CHAMBER.model_copy(update={"furniture": [], "layouts": {}, "exhaust": None})
    series = {}
    for cell, heading in (((0, 0), "E"), ((0, 2), "W")):
        world = World(bare)
        world.set_ac(True, "low")  # on the north wall's centre, blowing south: symmetric
        world.place("cougher", cell, heading)
        world.release(COUGH)
        rows = []
        for _ in range(300):
            world.clock.advance(1)
            rows.append(sensor_pm25(world))
        series[cell] = np.array(rows)
    ids = [s.id for s in bare.sensors]
    mirror = [ids.index(f"pm-{i[3]}{2 - int(i[4])}") for i in ids]  # pm-rc -> pm-r(2-c)
    left, right = series[(0, 0)], series[(0, 2)][:, mirror]
    assert np.allclose(left, right, rtol=0.02, atol=0.002 * left.max())


def test_with_the_ac_on_the_best_purifier_cell_need_not_be_next_to_the_cough():
    # A cough along the south wall, the AC blowing down the room from the north wall: the
    # puff and the AC's wall flow carry the aerosol to the far end of the wall, and a
    # purifier there beats every cell next to the cough (the paper's finding, by brute force).
    cough = (0, 0)
    exposure = {cell: excess_after_cough(cough, "E", purifier=cell, ac="low").sum()
                for cell in CHAMBER.accessible_cells() if cell != cough}
    best = min(exposure, key=exposure.get)
    neighbours = [c for c in exposure if abs(c[0] - cough[0]) + abs(c[1] - cough[1]) == 1]
    assert best not in neighbours
    assert exposure[best] < 0.95 * min(exposure[c] for c in neighbours)
    assert exposure[best] < 0.95 * excess_after_cough(cough, "E", ac="low").sum()


def test_the_robwiss_chamber_from_the_cli_with_salt_gives_the_core_400s_cadr(tmp_path):
    """The chamber's CADR test reproduced from the command line: a nebulised salt fill with
    the mixing fan on, once without the purifier (natural decay, an hour) and once with a
    Core 400S at speed 4, then ``aerosafe cadr`` on the two simulated logs, as on the real
    ones: within 10 % of the 442 m3/h rating."""
    from typer.testing import CliRunner

    from aerosafe_daq.cli import app

    runner = CliRunner()
    chamber = str(DATA / "testbeds" / "robwiss-chamber.yaml")
    common = ["sim", "trial", "--testbed", chamber, "--cough-cell", "1,0", "--orientation",
              "E", "--ac", "on", "--aerosol", "salt", "--fog", "25 s", "--baseline", "60 s"]
    natural, cleaned = tmp_path / "natural.parquet", tmp_path / "with.parquet"
    for args in ([*common, "--record", "4500 s", "--out", str(natural)],
                 [*common, "--record", "600 s", "--purifier", "0,1:4", "--purifier-model",
                  "core-400s", "--out", str(cleaned)]):
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["cadr", "--natural", str(natural), "--with", str(cleaned),
                                 "--volume", "4.154", "--json"])
    assert result.exit_code == 0, result.output
    body = json.loads(result.output)
    rated = PURIFIERS["core-400s"].cadr_m3_per_s[4] * 3600
    assert body["cadr_m3_per_h"] == pytest.approx(rated, rel=0.10)
    assert 1.0 < body["k_natural_per_h"] < 4.0  # the real chamber's 2.0 /h, leakage and deposition
