"""The simulated testbed against physics it must obey and against real measurements."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from aerosafe_daq.catalog import PURIFIERS
from aerosafe_daq.protocol import load_testbed
from aerosafe_daq.protocol.plan import AcState, CoughSequence, PurifierState, SettleRule, Trial
from aerosafe_daq.residence import fit_decay
from aerosafe_daq.sim.aerosol import SALT, Aerosol
from aerosafe_daq.sim.sources import Puff
from aerosafe_daq.sim.trial import run_trial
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


def return_time(mean: pd.Series, hold_s: int = 10) -> float:
    """Seconds from the release until the room mean is back within max(0.5 ug/m3, 2 % of
    the peak excess) of its pre-release level and stays there for ``hold_s``
    (REFERENCE.md section 7)."""
    base = float(mean[mean.index < -5].median())
    after = mean[mean.index >= 0] - base
    band = max(0.5, 0.02 * float(after.max()))
    inside = (after <= band).to_numpy()
    peak = int(np.argmax(after.to_numpy()))
    for i in range(peak, len(inside) - hold_s):
        if inside[i:i + hold_s].all():
            return float(after.index[i])
    return float("inf")


def test_sealed_room_keeps_its_mass_for_15_minutes():
    sealed = CHAMBER.model_copy(update={"exhaust": None, "leakage": 0.0})
    world = World(sealed, aerosol=INERT)
    world.set_ac(True, "high")
    world.place("cougher", (1, 1), "E")
    world.release(COUGH)
    start = world.airborne_mass_ug().sum()
    for _ in range(15):
        world.clock.advance(60)
        assert world.airborne_mass_ug().sum() == pytest.approx(start, rel=5e-3)
    assert start == pytest.approx(COUGH.mass_ug, rel=1e-9)


def test_well_mixed_decay_is_ventilation_plus_cadr_plus_deposition():
    world = World(CHAMBER, aerosol=SALT)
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
    expected = ((CHAMBER.exhaust.flow + CADR_200S) / volume + CHAMBER.leakage
                + SALT.deposition_per_s[2])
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


@pytest.mark.parametrize("ac", [None, "low"])
def test_fog_in_an_office_returns_to_baseline_in_70_to_220_s(ac):
    office = load_testbed(DATA / "testbeds" / "office.yaml")
    world = World(office, seed=5, mouth_height_m=1.5)  # a standing mannequin
    if ac:
        world.set_ac(True, ac)
    world.place("cougher", (0, 1), "N")
    readings = {}
    for second in range(-60, 400):
        if second == 0:
            world.release(COUGH)
        world.clock.advance(1)
        readings[second] = np.mean([r["pm2_5"] for r in world.read_sensors().values()])
    assert 70 <= return_time(pd.Series(readings)) <= 220


def test_with_the_ac_off_the_cough_cell_peaks_first_and_highest():
    frame = run_trial(World(CHAMBER), trial((0, 0), "N"))
    near = frame[frame.sensor == "pm-00"].set_index("t")["pm2_5"]
    far = frame[frame.sensor == "pm-22"].set_index("t")["pm2_5"]
    assert near.max() > 5 * far.max()
    assert near.idxmax() < far.idxmax()


def excess_after_cough(cough, heading, *, purifier=None, ac=None, seconds=600) -> pd.Series:
    """Noise-free room-mean PM2.5 excess after one cough, by second."""
    world = World(CHAMBER)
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


def test_a_purifier_next_to_the_cough_clears_the_room_faster_than_none():
    alone = excess_after_cough((1, 1), "N")
    helped = excess_after_cough((1, 1), "N", purifier=(2, 1))  # the cell it coughs towards
    assert helped.sum() < 0.5 * alone.sum()
    for second in (30, 60, 120, 180, 240, 300):
        assert helped[second] < alone[second]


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
