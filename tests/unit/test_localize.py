"""Cough localization: GCC-PHAT delays, the least-squares direction, the grid cell; the render."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from aerosafe_daq.audio.localize import (
    MOUTH_HEIGHT_M,
    LocalizationError,
    cell_for_direction,
    gcc_phat,
    localize,
    mic_positions,
)
from aerosafe_daq.audio.render import RenderError, cough_burst, cough_source_m, render_at_array
from aerosafe_daq.protocol import load_testbed
from aerosafe_daq.sim import world as sim_world
from tests.conftest import PROTOCOLS

FS = 16000
needs_pyroomacoustics = pytest.mark.skipif(
    importlib.util.find_spec("pyroomacoustics") is None,
    reason="renders with pyroomacoustics (the audio extra)")


@pytest.fixture(scope="module")
def testbed():
    return load_testbed(PROTOCOLS / "testbeds" / "chamber-3x3.yaml")


def _true_direction(testbed, source_m) -> np.ndarray:
    u = np.asarray(source_m) - np.asarray(testbed.microphone.position_m)
    return u / np.linalg.norm(u)


def _angle_deg(u: np.ndarray, v: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(u @ v, -1.0, 1.0))))


def test_channels_lie_anticlockwise_from_east_on_the_array_circle(testbed):
    mics = mic_positions(testbed.microphone) - np.asarray(testbed.microphone.position_m)
    np.testing.assert_allclose(mics, 0.032 * np.array([[1, 0, 0], [0, 1, 0], [-1, 0, 0],
                                                       [0, -1, 0]]), atol=1e-12)


def test_gcc_phat_finds_a_fractional_delay():
    rng = np.random.default_rng(1)
    x = rng.standard_normal(4000)
    spectrum = np.fft.rfft(x)
    delay_samples = 1.25
    shifted = np.fft.irfft(spectrum * np.exp(-2j * np.pi * np.fft.rfftfreq(4000) * delay_samples),
                           4000)
    assert gcc_phat(shifted, x, FS, 5 / FS) == pytest.approx(delay_samples / FS, abs=0.5 / 16 / FS)


def test_mouth_height_matches_the_sim():
    assert sim_world.MOUTH_HEIGHT_M == MOUTH_HEIGHT_M


@needs_pyroomacoustics
def test_direction_error_is_small_at_the_room_centre(testbed):
    source = cough_source_m(testbed, (1, 1))
    audio = render_at_array(cough_burst(seed=3), source, testbed, seed=3)
    loc = localize(audio, FS, testbed)
    assert _angle_deg(loc.direction, _true_direction(testbed, source)) < 3.0
    assert loc.cell == (1, 1)


@needs_pyroomacoustics
def test_a_source_off_centre_gets_its_azimuth_and_elevation(testbed):
    source = cough_source_m(testbed, (2, 0))  # north-west of the array
    loc = localize(render_at_array(cough_burst(seed=4), source, testbed, seed=4), FS, testbed)
    assert loc.azimuth_deg == pytest.approx(135.0, abs=5.0)
    assert _angle_deg(loc.direction, _true_direction(testbed, source)) < 8.0


@needs_pyroomacoustics
def test_every_cell_of_the_3x3_testbed_is_localized_at_rt60_04_snr_20(testbed):
    # benchmarks/bench_localize.py, 4 renders per cell: 36/36 right, direction error median
    # 2.6 deg, max 6.5 deg (RT60 0.8 s, SNR 10 dB: 36/36, 2.8 and 7.1 deg)
    wrong, errors = [], []
    for cell in testbed.cells():
        source = cough_source_m(testbed, cell)
        audio = render_at_array(cough_burst(seed=sum(cell)), source, testbed, rt60_s=0.4,
                                snr_db=20.0, seed=10 + cell[0] * 3 + cell[1])
        loc = localize(audio, FS, testbed)
        errors.append(_angle_deg(loc.direction, _true_direction(testbed, source)))
        if loc.cell != cell:
            wrong.append((cell, loc.cell))
    assert wrong == []
    assert np.median(errors) < 5.0 and max(errors) < 10.0


@needs_pyroomacoustics
def test_int16_blocks_from_the_device_localize_like_floats(testbed):
    source = cough_source_m(testbed, (0, 2))
    audio = render_at_array(cough_burst(seed=5), source, testbed, seed=5)
    counts = np.round(audio / np.abs(audio).max() * 20000).astype(np.int16)
    assert localize(counts, FS, testbed).cell == (0, 2)


def test_cell_for_direction_crosses_mouth_height_and_clips_to_the_room(testbed):
    down = np.array([0.0, 0.0, -1.0])
    point, cell = cell_for_direction(down, testbed)
    assert point == pytest.approx((1.5, 1.5, MOUTH_HEIGHT_M)) and cell == (1, 1)
    level_east = np.array([1.0, 0.0, 0.0])  # never reaches the plane: goes to the east wall
    point, cell = cell_for_direction(level_east, testbed)
    assert point[0] == pytest.approx(3.0) and cell == (1, 2)
    shallow_north_east = np.array([0.7, 0.7, -0.1])
    assert cell_for_direction(shallow_north_east, testbed)[1] == (2, 2)


def test_wrong_channel_count_says_what_was_expected(testbed):
    with pytest.raises(LocalizationError, match=r"shape \(2, 8000\).*4 channels"):
        localize(np.ones((2, 8000)), FS, testbed)


def test_samples_by_channels_block_says_to_transpose(testbed):
    with pytest.raises(LocalizationError, match="transpose"):
        localize(np.ones((8000, 4)), FS, testbed)


def test_too_short_block_says_how_long_is_needed(testbed):
    with pytest.raises(LocalizationError, match=r"50 samples is too short.*at least 160"):
        localize(np.random.default_rng(0).standard_normal((4, 50)), FS, testbed)


def test_silent_channel_is_reported(testbed):
    block = np.random.default_rng(0).standard_normal((4, 1600))
    block[2] = 0
    with pytest.raises(LocalizationError, match="silent channel"):
        localize(block, FS, testbed)


def test_testbed_without_array_is_reported(testbed):
    bare = testbed.model_copy(update={"microphone": None})
    with pytest.raises(LocalizationError, match="no microphone array"):
        localize(np.ones((4, 1600)), FS, bare)
    with pytest.raises(RenderError, match="no microphone array"):
        render_at_array(cough_burst(), (1.5, 1.5, 1.2), bare)


@needs_pyroomacoustics
def test_render_rejects_a_source_outside_the_room(testbed):
    with pytest.raises(RenderError, match=r"not inside the room"):
        render_at_array(cough_burst(), (1.5, 3.5, 1.2), testbed)


@needs_pyroomacoustics
def test_render_is_seeded_and_sets_the_snr(testbed):
    source = cough_source_m(testbed, (0, 0))
    a = render_at_array(cough_burst(seed=1), source, testbed, seed=7, max_order=2)
    b = render_at_array(cough_burst(seed=1), source, testbed, seed=7, max_order=2)
    clean = render_at_array(cough_burst(seed=1), source, testbed, snr_db=None, max_order=2)
    np.testing.assert_array_equal(a, b)
    active = np.abs(clean) > 0.01 * np.abs(clean).max()
    snr_db = 10 * np.log10(np.mean(clean[active] ** 2) / np.mean((a - clean) ** 2))
    assert a.shape[0] == 4 and snr_db == pytest.approx(20.0, abs=0.3)


@needs_pyroomacoustics
def test_the_sim_microphone_carries_a_cough_that_localizes_to_the_cougher(testbed):
    from aerosafe_daq.devices.registry import DeviceContext, open_device, profile_roles
    from aerosafe_daq.protocol import load_profile
    from aerosafe_daq.sim.world import World

    world = World(testbed, resolution_m=0.2)
    profile = load_profile(PROTOCOLS / "devices" / "sim-audio.yaml", testbed)
    context = DeviceContext(clock=world.clock, world=world)
    opened = {role: open_device(role, s, context) for role, s in
              profile_roles(profile, world.sensor_ids)
              if role in ("microphone", "cougher.rover", "cougher.fog", "cougher.compressor")}
    for device in opened.values():
        device.connect()
    try:
        opened["cougher.rover"].goto((2, 0), "E")
        blocks = []
        opened["microphone"].start(blocks.append)
        world.clock.advance(0.5)
        opened["cougher.fog"].pulse(1.0)
        opened["cougher.compressor"].pulse(0.5)
        world.clock.advance(1.5)
        world.sync()
    finally:
        for device in opened.values():
            device.close()
    audio = np.concatenate([b.frames for b in blocks]).T
    assert np.abs(audio).max() > 1000  # the cough is there, well above the 30-count noise
    assert localize(audio, FS, testbed).cell == (2, 0)
