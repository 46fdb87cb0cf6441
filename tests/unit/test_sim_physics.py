"""The pieces of the simulated testbed: flow, transport, aerosol bins, the SPS30 model."""

from __future__ import annotations

import numpy as np
import pytest

from aerosafe_daq.protocol import load_testbed
from aerosafe_daq.sim.aerosol import FIELDS, FOG, N_BINS, SALT, sps30_fields
from aerosafe_daq.sim.flow import AirConfig, solve_flow
from aerosafe_daq.sim.room import VoxelRoom
from aerosafe_daq.sim.sources import Puff, ac_vent, purifier_vent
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
    assert np.all(np.diff(FOG.particle_diameter_um) > 0)
    numbers = FOG.numbers_for_mass(1e6) * 1e-6  # 1 g in a m3... per cm3
    fields = sps30_fields(numbers, numbers * 1e6 * FOG.particle_mass_ug,
                          numbers * FOG.particle_diameter_um)
    assert list(fields) == list(FIELDS)
    pm = [fields[k] for k in ("pm1_0", "pm2_5", "pm4_0", "pm10")]
    nc = [fields[k] for k in ("nc0_5", "nc1_0", "nc2_5", "nc4_0", "nc10")]
    assert pm == sorted(pm) and nc == sorted(nc)
    assert fields["pm10"] == pytest.approx(1e6, rel=1e-9)
    assert 0.3 < fields["typical_size"] < 2.5


def test_fog_evaporates_fast_then_slowly_and_salt_does_not():
    fog = FOG.survival(np.array([15.0, 60.0, 600.0]))[:, 2]
    assert 0.3 < fog[0] < 0.6 and fog[1] < 0.1 and fog[2] < 1e-3
    salt = SALT.survival(np.array([600.0]))[0]  # no evaporation: deposition alone
    assert np.allclose(salt, np.exp(-600 * np.array(SALT.deposition_per_s)))
    assert np.all(np.diff(salt) < 0)  # the bigger the particle, the faster it deposits


def truth(mass_ug_m3: float, units: int = 1):
    numbers = np.tile(FOG.numbers_for_mass(mass_ug_m3) * 1e-6, (units, 1))
    return numbers, numbers * 1e6 * FOG.particle_mass_ug, numbers * FOG.particle_diameter_um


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


def test_the_cough_puff_reaches_about_two_metres():
    assert 1.0 <= Puff(0.0018, 0.95, 1.0).reach_m <= 2.5
    assert 1.0 <= Puff(0.0024, 0.95, 1.0).reach_m <= 2.5
    assert N_BINS == 5


def test_spent_puffs_are_forgotten_without_changing_what_a_sensor_sees(monkeypatch):
    """A long sweep releases a puff per trial; one that has decayed below a thousandth of the
    SPS30's resolution everywhere is dropped (each kept puff costs every transport step)."""
    from aerosafe_daq.sim import world as world_module

    def sweep(spent_ug_m3):
        monkeypatch.setattr(world_module, "SPENT_UG_M3", spent_ug_m3)
        world = World(CHAMBER, resolution_m=0.3)
        world.set_ac(True, "high")
        world.place("cougher", (1, 1), "N")
        kept, truth = [], []
        for _ in range(12):  # a puff every 20 simulated minutes, 4 hours
            world.release(Puff(0.0025, 0.95, 3000.0))
            world.clock.advance(20 * 60)
            kept.append(len(world.releases))
            truth.append(world.bins_at_sensors()[1].sum(axis=1))  # true mass, ug/m3
        return kept, np.array(truth)

    spent = world_module.SPENT_UG_M3
    kept_all, truth_all = sweep(0.0)
    kept, truth = sweep(spent)
    assert kept_all[-1] == 12 and max(kept) <= 4  # without pruning every puff stays
    assert np.abs(truth - truth_all).max() < 1e-3  # what the sensors see does not change
