"""The pieces of the simulated testbed: flow, transport, aerosol bins, the SPS30 model."""

from __future__ import annotations

import numpy as np
import pytest

from aerosafe_daq.protocol import load_testbed
from aerosafe_daq.sim.aerosol import FIELDS, FOG, N_BINS, RESPIRATORY, SALT, sps30_fields
from aerosafe_daq.sim.flow import AirConfig, solve_flow
from aerosafe_daq.sim.room import VoxelRoom
from aerosafe_daq.sim.sources import (
    PUFF_COEFFICIENT,
    Puff,
    ac_vent,
    purifier_vent,
    start_puff,
)
from aerosafe_daq.sim.sps30 import Sps30Bank
from aerosafe_daq.sim.transport import build_transport
from aerosafe_daq.sim.world import World
from tests.conftest import PROTOCOLS

CHAMBER = load_testbed(PROTOCOLS / "testbeds" / "chamber-3x3.yaml")


def flow_with(room, *, ac="high", purifier=(0, 0)):
    vents = [ac_vent(CHAMBER, ac)] if ac else []
    if purifier:
        vents.append(purifier_vent(CHAMBER, purifier, 167 / 3600))
    return solve_flow(room, AirConfig(tuple(vents)))


@pytest.fixture(scope="module")
def furnished_flow():
    return flow_with(VoxelRoom(CHAMBER, 0.1, "furnished"))


def test_flow_is_mass_consistent_with_its_sources(furnished_flow):
    flow = furnished_flow
    fluid = flow.room.fluid
    error = np.abs(flow.divergence() - flow.source_per_s)[fluid]
    assert error.max() < 1e-6 * np.abs(flow.source_per_s).max()
    away = fluid & (flow.source_per_s == 0)
    assert np.abs(flow.divergence()[away]).max() < 1e-6
    assert flow.max_speed_m_per_s > 1.0  # the AC's jet is there


def test_no_air_moves_through_walls_or_furniture(furnished_flow):
    ux, uy, uz = furnished_flow.faces
    assert not ux[0].any() and not ux[-1].any() and not uz[:, :, 0].any()
    solid = furnished_flow.room.solid
    assert solid.any()
    inner = ux[1:-1]
    assert not inner[solid[1:] | solid[:-1]].any()


@pytest.mark.parametrize("method", ["semi-lagrangian", "finite-volume"])
def test_transport_keeps_mass_and_a_uniform_field(method):
    room = VoxelRoom(CHAMBER, 0.2)
    transport = build_transport(flow_with(room, purifier=None), 1.0, method=method)
    fluid = room.fluid.ravel().astype(float)
    uniform = fluid.copy()
    puff = np.zeros(room.n)
    puff[room.nearest_air(np.array([1.5, 1.5, 1.2]))] = 1.0
    for _ in range(300):
        uniform, puff = transport.step(uniform), transport.step(puff)
    assert abs(puff.sum() - 1) < 1e-9
    assert puff.min() >= 0
    assert np.abs(uniform - fluid)[fluid > 0].max() < 2e-3


def test_gathering_is_nearly_conservative_before_the_mass_fixer():
    room = VoxelRoom(CHAMBER, 0.1)
    transport = build_transport(flow_with(room), 1.0)
    m = np.zeros(room.n)
    m[room.nearest_air(np.array([1.5, 1.2, 1.2]))] = 1.0
    corrections = []
    for _ in range(300):
        raw = transport.matrix @ m
        corrections.append(abs(raw.sum() / (transport.keep @ m) - 1))
        m = transport.step(m)
    assert np.median(corrections) < 2e-3
    assert max(corrections) < 0.06  # the first seconds, while the puff is one voxel


def test_both_transport_methods_tell_the_same_story():
    room = VoxelRoom(CHAMBER, 0.2)
    probe = room.probe(np.array([[0.5, 0.5, 1.0], [1.5, 1.5, 1.0], [2.5, 2.5, 1.0]]))
    curves, decay = {}, {}
    for method in ("semi-lagrangian", "finite-volume"):
        mixing = build_transport(flow_with(room, purifier=None), 1.0, method=method)
        cleaning = build_transport(flow_with(room), 1.0, method=method)
        m = np.zeros(room.n)
        m[room.nearest_air(np.array([1.5, 1.0, 1.2]))] = 1.0
        uniform = room.fluid.ravel() / room.fluid.sum()
        series, totals = [], []
        for _ in range(600):
            m, uniform = mixing.step(m), cleaning.step(uniform)
            series.append(probe @ m)
            totals.append(uniform.sum())
        curves[method] = np.array(series)
        decay[method] = -np.polyfit(np.arange(100, 600), np.log(totals[100:]), 1)[0]
    a, b = curves["semi-lagrangian"], curves["finite-volume"]
    # upwind fluxes diffuse more than gathering, so the early plume differs; the mixing does not
    assert np.allclose(a[300:], b[300:], rtol=0.1)
    assert decay["semi-lagrangian"] == pytest.approx(decay["finite-volume"], rel=0.05)
    assert decay["semi-lagrangian"] == pytest.approx(167 / 3600 / room.air_volume_m3, rel=0.1)


def test_bins_make_consistent_sps30_outputs():
    assert FOG.number_fraction.sum() == pytest.approx(1.0)
    count = FOG.count_for_mass(1e6)  # 1 g of fresh fog in a m3
    numbers, mass, dsum = (count * part for part in FOG.per_particle(0.0))
    fields = sps30_fields(numbers * 1e-6, mass, dsum * 1e-6)
    assert list(fields) == list(FIELDS)
    pm = [fields[k] for k in ("pm1_0", "pm2_5", "pm4_0", "pm10")]
    nc = [fields[k] for k in ("nc0_5", "nc1_0", "nc2_5", "nc4_0", "nc10")]
    assert pm == sorted(pm) and nc == sorted(nc)
    assert fields["pm10"] == pytest.approx(1e6, rel=1e-9)
    assert 0.3 < fields["typical_size"] < 2.5


def test_shipped_aerosols_have_the_size_mix_an_sps30_reports():
    def ratio(aerosol, a, b):
        n, m, d = aerosol.per_particle(0.0)
        f = sps30_fields(n, m, d)
        return float(f[a] / f[b])
    # fog: most of the PM2.5 mass below 1 um (REFERENCE section 7)
    assert ratio(FOG, "pm1_0", "pm2_5") > 0.7
    # salt: the robwiss chamber's SPS30 mass ratios (PM1/PM2.5 0.43, PM10/PM2.5 1.53)
    assert ratio(SALT, "pm1_0", "pm2_5") == pytest.approx(0.43, abs=0.05)
    assert ratio(SALT, "pm10", "pm2_5") == pytest.approx(1.53, rel=0.1)
    # dried respiratory nuclei: mostly above 1 um
    assert ratio(RESPIRATORY, "pm1_0", "pm2_5") < 0.3
    assert {a.name for a in (FOG, SALT, RESPIRATORY)} == {"fog", "salt", "respiratory"}
    assert SALT.volatile_fraction == RESPIRATORY.volatile_fraction == 0.0


def visible_mass(aerosol, age, scale=1.0):
    return float(aerosol.per_particle(age, scale)[1].sum())


def test_fog_loses_its_volatile_share_smallest_droplets_first_and_keeps_a_residue():
    fog = FOG.with_changes(volatile_fraction=0.8, evaporation_s=40.0)
    # a 0.5 um droplet evaporates 4x faster than a 1 um one (d squared): the mass between
    # 0.3 and 1 um goes first, so PM1 falls faster than PM2.5
    early = fog.per_particle(10.0)[1]
    start = fog.per_particle(0.0)[1]
    assert early[:2].sum() / start[:2].sum() < early[2] / start[2]
    # in the end each particle is its residue, 0.2 of its mass and 0.2^(1/3) of its
    # diameter; what shrank below 0.3 um the SPS30 no longer sees, the rest stays
    from aerosafe_daq.sim.aerosol import _SECTION_D

    still_seen = _SECTION_D * 0.2 ** (1 / 3) >= 0.3
    expected = 0.2 * float((fog.number_fraction * fog.particle_mass_ug)[still_seen].sum())
    assert visible_mass(fog, 1e5, 0.0) == pytest.approx(expected, rel=1e-6)
    assert visible_mass(fog, 2e5, 0.0) == pytest.approx(expected, rel=1e-6)
    assert visible_mass(fog, 0.0) == pytest.approx(
        float(fog.number_fraction @ fog.particle_mass_ug))


def test_salt_only_deposits_and_the_bigger_the_faster():
    n0 = SALT.per_particle(0.0)[0]
    n = SALT.per_particle(3600.0)[0]
    survival = n / n0
    assert np.all(np.diff(survival) < 0)
    # the 1-2.5 um bin decays at about its still-air rate (0.9 /h)
    assert survival[2] == pytest.approx(np.exp(-0.9), rel=0.15)
    # twice the deposition factor squares the survival
    assert SALT.per_particle(3600.0, 2.0)[0][2] / n0[2] == pytest.approx(
        survival[2] ** 2, rel=0.05)


def truth(mass_ug_m3: float, units: int = 1):
    count = FOG.count_for_mass(mass_ug_m3)
    n, m, d = (count * part for part in FOG.per_particle(0.0))
    return np.tile(n * 1e-6, (units, 1)), np.tile(m, (units, 1)), np.tile(d * 1e-6, (units, 1))


def test_sps30_noise_is_a_few_tenths_at_background_and_percent_at_high_levels():
    bank = Sps30Bank(["X"], np.random.default_rng(3))
    def readings(mass):
        return np.array([bank.measure(*truth(mass))[0]["pm2_5"] for _ in range(400)])
    low, high = readings(3.0), readings(1000.0)
    assert 0.05 < low.std() < 1.0
    assert 0.005 < high.std() / high.mean() < 0.05
    for _ in range(50):
        r = bank.measure(*truth(50.0))[0]
        assert r["pm1_0"] <= r["pm2_5"] <= r["pm4_0"] <= r["pm10"]
        assert r["nc0_5"] <= r["nc1_0"] <= r["nc2_5"] <= r["nc4_0"] <= r["nc10"]


def test_each_sensor_unit_has_its_own_calibration():
    bank = Sps30Bank([f"U{i}" for i in range(9)], np.random.default_rng(0))
    means = np.mean([[r["pm2_5"] for r in bank.measure(*truth(500.0, units=9))]
                     for _ in range(50)], axis=0)
    assert 0.005 < means.std() / means.mean() < 0.1  # a few per cent, the datasheet's spread


def test_the_same_seed_gives_the_same_readings():
    def run(seed):
        world = World(CHAMBER, resolution_m=0.2, seed=seed)
        world.place("cougher", (1, 1), "N")
        world.release(Puff(0.0025, 0.95, 3000.0))
        world.clock.advance(10)
        return world.read_sensors()
    assert run(1) == run(1)
    assert run(1) != run(2)


def test_a_configuration_is_computed_once():
    one = World(CHAMBER, resolution_m=0.2)
    one.set_ac(True, "low")
    two = World(CHAMBER, resolution_m=0.2)
    two.set_ac(True, "low")
    assert one.transport is two.transport
    two.set_ac(True, "high")
    assert one.transport is not two.transport


def test_the_paper_cough_reaches_2_5_m_in_still_air_and_less_in_a_stirred_room():
    cough = Puff(0.0021, 0.0021 / 2.6e-3, 1.0)  # the mannequin: 2.6 L/s, 2.1 L
    assert cough.exit_speed_m_per_s == pytest.approx(2.6e-3 / 3.8e-4)
    assert cough.reach_m(0.03) == pytest.approx(2.5, rel=1e-6)
    # measured from the puff's virtual origin s_v (behind the mouth), s* + s_v ~ (u')^(-1/3)
    k = PUFF_COEFFICIENT * cough.impulse_m4_per_s ** 0.25
    s_v = k * (k / 4 / cough.exit_speed_m_per_s) ** (1 / 3)
    assert cough.reach_m(0.3) + s_v == pytest.approx((2.5 + s_v) / 10 ** (1 / 3), rel=1e-6)
    assert cough.reach_m(0.3) < cough.reach_m(0.1) < cough.reach_m(0.03)
    assert Puff(0.0018, 0.7, 1.0).reach_m() < cough.reach_m() < Puff(0.0024, 0.92, 1).reach_m()
    assert N_BINS == 5


def test_the_puff_travels_slows_and_grows_before_the_flow_takes_it():
    room = VoxelRoom(CHAMBER.model_copy(update={"furniture": [], "layouts": {}}), 0.1)
    cough = Puff(0.0021, 0.0021 / 2.6e-3, 1.0)
    track = start_puff(np.array([0.3, 1.5, 1.2]), "E", cough)
    positions, speeds = [0.3], []
    while track.advance(0.5, np.zeros(3), room, 0.03):
        positions.append(track.centre_m[0])
        speeds.append(track.speed())
    travelled = positions[-1] - 0.3
    assert travelled == pytest.approx(cough.reach_m(0.03), rel=0.1)  # the 3 m room is long enough
    assert np.all(np.diff(speeds) < 0) and np.all(np.diff(positions) > 0)
    assert track.sigma_m > 0.1 * travelled  # it entrained room air on the way
    # s + s_v = C (I t)^(1/4) from the virtual origin: four times the time, sqrt(2) times
    # the distance once t >> t0
    s_v = track.coefficient * track.impulse ** 0.25 * track.t0 ** 0.25
    assert (track._along(8.0) + s_v) / (track._along(2.0) + s_v) == pytest.approx(
        2 ** 0.5, rel=0.01)
    # a wall ahead stops it: heading west from 0.3 m off the west wall
    blocked = start_puff(np.array([0.3, 1.5, 1.2]), "W", cough)
    for _ in range(3):
        moving = blocked.advance(0.5, np.zeros(3), room, 0.03)
    assert not moving and blocked.centre_m[0] > 0.0


def test_spent_and_old_puffs_are_forgotten_or_merged_without_changing_what_a_sensor_sees(
        monkeypatch):
    """A long sweep releases a puff per trial. One that has decayed below a thousandth of
    the SPS30's resolution everywhere is dropped; evaporated ones that have mixed through the
    room are merged into one pool per aerosol (each kept puff costs every transport step, and
    a fog residue that stays would otherwise keep one per cough)."""
    from aerosafe_daq.sim import world as world_module

    def sweep(prune):
        if not prune:
            monkeypatch.setattr(world_module, "SPENT_UG_M3", 0.0)
            monkeypatch.setattr(world_module, "MERGE_AFTER_S", float("inf"))
        world = World(CHAMBER, resolution_m=0.3)
        world.set_ac(True, "high")
        world.place("cougher", (1, 1), "N")
        kept, truth = [], []
        for _ in range(12):  # a puff every 20 simulated minutes, 4 hours
            world.release(Puff(0.0025, 0.95, 3000.0))
            world.clock.advance(20 * 60)
            kept.append(len(world.releases))
            truth.append(world.bins_at_sensors()[1].sum(axis=1))  # true mass, ug/m3
        return kept, np.array(truth), world.airborne_mass_ug().sum()

    kept, truth, mass = sweep(True)
    kept_all, truth_all, mass_all = sweep(False)
    assert kept_all[-1] == 12 and max(kept) <= 5  # without pruning every puff stays
    assert np.abs(truth - truth_all).max() < 1e-3 * truth_all.max()
    # the pool's column is the mass-weighted mean of clouds that have mixed through the
    # room; the sinks see it as they saw them to the clouds' remaining unevenness
    assert mass == pytest.approx(mass_all, rel=5e-3)
