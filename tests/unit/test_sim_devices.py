"""The ``sim`` drivers keep the device contracts on the simulated testbed."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from aerosafe_daq.cli import app
from aerosafe_daq.devices.base import (
    DeviceError,
    DeviceNotConnectedError,
    DeviceTimeoutError,
    Microphone,
    ParticleSensor,
    Purifier,
    Relay,
    Rover,
)
from aerosafe_daq.devices.registry import DeviceContext, open_device, profile_roles
from aerosafe_daq.protocol import load_profile, load_testbed
from aerosafe_daq.sim.world import World
from tests.conftest import PROTOCOLS

TESTBED = load_testbed(PROTOCOLS / "testbeds" / "chamber-3x3.yaml")
PROFILE = load_profile(PROTOCOLS / "devices" / "sim-audio.yaml", TESTBED)


@pytest.fixture
def devices():
    world = World(TESTBED, resolution_m=0.2)
    context = DeviceContext(clock=world.clock, world=world)
    opened = {role: open_device(role, s, context) for role, s in
              profile_roles(PROFILE, world.sensor_ids)}
    for device in opened.values():
        device.connect()
    yield world, opened
    for device in opened.values():
        device.close()


def test_every_role_of_the_sim_profile_has_its_interface(devices):
    _, opened = devices
    assert len([r for r in opened if r.startswith("sensors.")]) == 9
    assert isinstance(opened["sensors.pm-11"], ParticleSensor)
    assert isinstance(opened["cougher.fog"], Relay)
    assert isinstance(opened["cougher.rover"], Rover)
    assert isinstance(opened["purifier.fan"], Purifier)
    assert isinstance(opened["microphone"], Microphone)


def test_relays_fire_a_cough_the_sensors_then_see(devices):
    world, opened = devices
    opened["cougher.rover"].goto((1, 1), "N")
    opened["cougher.fog"].pulse(3.0)
    opened["cougher.compressor"].pulse(0.95)
    assert [e[1] for e in world.events if e[1] in ("fog", "compressor", "cough")] == [
        "fog", "fog", "compressor", "compressor", "cough"]
    world.clock.advance(3)
    sample = opened["sensors.pm-21"].read()
    assert sample.pm2_5 > 50 and sample.host_ns == world.clock.monotonic_ns()
    assert opened["sensors.pm-21"].read() is None  # nothing new within the same second
    world.clock.advance(1)
    assert opened["sensors.pm-21"].read() is not None


def test_the_fog_relay_watchdog_switches_it_off(devices):
    world, opened = devices
    fog = opened["cougher.fog"]
    fog.set(True)
    world.clock.advance(PROFILE.cougher.fog.max_on + 1)
    assert fog.state is False
    assert any(e[1] == "fog.watchdog" for e in world.events)


def test_relays_are_off_after_close(devices):
    world, opened = devices
    opened["cougher.compressor"].set(True)
    opened["cougher.compressor"].close()
    assert world.relays["compressor"] is False


def test_rover_travel_takes_virtual_time_and_respects_furniture(devices):
    world, opened = devices
    rover = opened["cougher.rover"]
    start = world.clock.now_s
    pose = rover.goto((2, 2), "W")  # home [0, 2] -> [2, 2]: 2 m at 0.2 m/s
    assert pose.cell == (2, 2) and pose.heading == "W"
    assert world.clock.now_s - start == pytest.approx(10.0)
    with pytest.raises(DeviceTimeoutError):
        rover.goto((0, 0), "N", timeout_s=1.0)
    with pytest.raises(DeviceError, match="outside the 3 x 3 grid"):
        rover.goto((5, 5), "N")


def test_purifier_fan_levels_and_status(devices):
    world, opened = devices
    opened["purifier.rover"].goto((0, 1), "N")
    fan = opened["purifier.fan"]
    fan.set(True, 2)
    assert fan.status().power and fan.status().fan == 2
    assert world.purifier.cell == (0, 1)
    with pytest.raises(DeviceError, match="fan level 4"):
        fan.set(True, 4)
    fan.set(False)
    assert not world.purifier.power


def test_the_microphone_delivers_blocks_as_virtual_time_passes(devices):
    world, opened = devices
    blocks = []
    opened["microphone"].start(blocks.append)
    world.clock.advance(1.0)
    world.sync()
    assert len(blocks) == 10 and blocks[0].frames.shape == (1600, 4)
    assert [b.first_frame for b in blocks] == list(range(0, 16000, 1600))
    opened["microphone"].stop()
    world.clock.advance(1.0)
    world.sync()
    assert len(blocks) == 10


def test_a_sim_device_needs_the_world():
    with pytest.raises(DeviceNotConnectedError, match="needs the simulated testbed"):
        open_device("cougher.fog", PROFILE.cougher.fog, DeviceContext())


def test_devices_check_reports_every_device_as_json():
    profile = PROTOCOLS / "devices" / "sim-audio.yaml"
    result = CliRunner().invoke(app, ["devices", "check", str(profile),
                                      "--testbed", str(PROTOCOLS / "testbeds" / "chamber-3x3.yaml"),
                                      "--actuate", "--json"])
    assert result.exit_code == 0, result.output
    devices = json.loads(result.output)["devices"]
    assert len(devices) == 16 and all(d["ok"] for d in devices)
    sensor = next(d for d in devices if d["role"] == "sensors.pm-11")
    assert sensor["detail"]["serial"].startswith("SIM") and sensor["error"] is None
