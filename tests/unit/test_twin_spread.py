"""Run-to-run spread of the twin (what makes a repeat differ), and the fractional sweeps that
spread a corpus over many conditions."""

from __future__ import annotations

import numpy as np
import pytest

from aerosafe_daq.devices.base import DeviceError
from aerosafe_daq.devices.registry import context_for
from aerosafe_daq.protocol import load_protocol, load_testbed
from aerosafe_daq.protocol.loader import load_profile
from aerosafe_daq.sim.sources import Puff, facing
from aerosafe_daq.sim.twin import (
    TESTBED_SPREAD,
    CalibrationError,
    Variability,
    variability_from,
)
from aerosafe_daq.sim.world import World
from tests.conftest import PROTOCOLS, assert_problem, line_of, problems_of

CHAMBER = load_testbed(PROTOCOLS / "testbeds" / "chamber-3x3.yaml")
COUGH = Puff(0.00247, 0.95, 3000.0)


def _mass_factors(world: World, n: int) -> np.ndarray:
    """The release-mass factor of each of ``n`` coughs (particles released over those a
    release of the puff's mass holds)."""
    world.place("cougher", (1, 1), "N")
    out = []
    for _ in range(n):
        world.release(COUGH)
        expected = world.aerosol.count_for_mass(COUGH.mass_ug * world.params.source_scale)
        out.append(world.releases[-1].count / expected)
    return np.array(out)


def test_without_spread_every_release_carries_the_puffs_mass():
    np.testing.assert_allclose(_mass_factors(World(CHAMBER), 3), 1.0)


def test_a_release_varies_log_normally_by_the_spread_it_is_given():
    world = World(CHAMBER, variability=Variability(release_log_sd=0.2))
    logs = np.log(_mass_factors(world, 300))
    # 300 draws: the sd of a sample sd is about 0.2 / sqrt(600) = 0.008
    assert abs(logs.std(ddof=1) - 0.2) < 0.03
    assert abs(logs.mean()) < 0.04  # median 1


def test_the_same_seed_draws_the_same_spread_and_another_seed_another():
    first = _mass_factors(World(CHAMBER, seed=3, variability=TESTBED_SPREAD), 4)
    again = _mass_factors(World(CHAMBER, seed=3, variability=TESTBED_SPREAD), 4)
    other = _mass_factors(World(CHAMBER, seed=4, variability=TESTBED_SPREAD), 4)
    np.testing.assert_array_equal(first, again)
    assert not np.allclose(first, other)


def test_the_rooms_turbulence_is_redrawn_at_each_release():
    world = World(CHAMBER, variability=Variability(mixing_log_sd=0.5))
    assert world.turbulence_m_per_s == pytest.approx(world.params.natural_mixing_m_s)
    seen = set()
    world.place("cougher", (1, 1), "N")
    for _ in range(3):
        world.release(COUGH)
        seen.add(round(world.turbulence_m_per_s, 6))
        # AC and purifier off: u' is the natural mixing times the draw
        assert world.mixing_per_s == pytest.approx(
            world.turbulence_m_per_s / world.room.air_volume_m3 ** (1 / 3))
    assert len(seen) == 3


def test_a_turned_heading_rotates_counter_clockwise_seen_from_above():
    np.testing.assert_allclose(facing("N", 90.0), facing("W"), atol=1e-12)
    np.testing.assert_allclose(facing("E", -90.0), facing("S"), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(facing("N", 17.0)), 1.0)


def test_a_pose_error_moves_the_puff_off_the_heading():
    world = World(CHAMBER, variability=Variability(heading_sd_deg=10.0, position_sd_m=0.05))
    world.place("cougher", (1, 1), "N")
    world.release(COUGH)
    track = world.releases[-1].track
    assert track is not None and not np.allclose(track.direction, facing("N"))
    # a 10 deg spread stays a northward cough
    assert track.direction @ facing("N") > np.cos(np.radians(45))


@pytest.mark.parametrize(("value", "fragment"), [
    ({"release_log_sd": 9}, "release_log_sd = 9 is outside [0, 1.5]"),
    ({"heading_sd": 5}, "unknown key 'heading_sd'"),
    ("lab", "'lab' is not a preset"),
    (3, "expected a preset name or a mapping"),
])
def test_a_bad_variability_says_what_is_wrong(value, fragment):
    with pytest.raises(CalibrationError, match=fragment.replace("[", r"\[").replace(
            "]", r"\]")):
        variability_from(value)


def test_presets_and_mappings_give_the_variability():
    assert variability_from("testbed") == TESTBED_SPREAD
    assert not variability_from("none").any and not variability_from(None).any
    assert variability_from({"mixing_log_sd": 0.1}) == Variability(mixing_log_sd=0.1)


def _profile(lab, sensors: str, ac: str = "{driver: sim}"):
    text = (PROTOCOLS / "devices" / "sim.yaml").read_text()
    text = text.replace('"*": {driver: sim}', f'"*": {sensors}').replace(
        "ac: {driver: sim}", f"ac: {ac}")
    return lab.write("devices/spread.yaml", text)


def test_a_profile_gives_the_twin_its_spread(lab):
    path = _profile(lab, "{driver: sim, variability: testbed}")
    context = context_for(load_profile(path, CHAMBER), CHAMBER)
    assert context.world.variability == TESTBED_SPREAD


def test_a_profile_with_a_bad_or_a_second_spread_is_refused(lab):
    path = _profile(lab, "{driver: sim, variability: {release_log_sd: 9}}")
    problems = problems_of(load_profile, path, CHAMBER)
    assert_problem(problems, path, line_of(path, "release_log_sd: 9"), "release_log_sd = 9")
    path = _profile(lab, "{driver: sim, variability: testbed}",
                    ac="{driver: sim, variability: none}")
    with pytest.raises(DeviceError, match="one twin takes one"):
        context_for(load_profile(path, CHAMBER), CHAMBER)


SWEEP = """
name: t
testbed: testbeds/chamber-3x3.yaml
devices: devices/sim.yaml
seed: {seed}
trials:
  - sweep:
      cough_cell: all
      orientation: all
      purifier: {{cell: all, fan: 3}}
    sample: {sample}
"""


def _plan(lab, seed: int, sample: int):
    return load_protocol(lab.write("p.yaml", SWEEP.format(seed=seed, sample=sample)))


def test_a_sampled_sweep_runs_that_many_distinct_combinations_of_the_factorial(lab):
    plan = _plan(lab, 7, 20)
    combos = {(t.cough_cell, t.orientation, t.purifier.cell) for t in plan.trials}
    assert len(plan.trials) == len(combos) == 20
    assert all(t.purifier.cell != t.cough_cell for t in plan.trials)  # still runnable ones
    again = {(t.cough_cell, t.orientation, t.purifier.cell) for t in _plan(lab, 7, 20).trials}
    other = {(t.cough_cell, t.orientation, t.purifier.cell) for t in _plan(lab, 8, 20).trials}
    assert again == combos and other != combos


def test_a_sample_larger_than_the_sweep_is_an_error_at_its_line(lab):
    path = lab.write("p.yaml", SWEEP.format(seed=7, sample=400))  # 9 x 4 x 8 = 288 runnable
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "sample: 400"),
                   "sample 400 is more than the sweep's 288 runnable combinations")
