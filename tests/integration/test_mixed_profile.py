"""A lab in bring-up: real SPS30 drivers (over emulated sensors on ptys) beside simulated
actuators, one profile, one clock."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from aerosafe_daq.clock import RealClock
from aerosafe_daq.devices.registry import DeviceContext, open_device, profile_roles
from aerosafe_daq.protocol import load_profile, load_testbed
from aerosafe_daq.sim.world import World
from tests.conftest import PROTOCOLS, REPO

pytest.importorskip("sensirion_uart_sps30")
from aerosafe_daq.sim.emulators.sps30_shdlc import Sps30ShdlcEmulator  # noqa: E402


def test_real_sensor_drivers_and_sim_actuators_share_one_testbed(lab):
    testbed = load_testbed(PROTOCOLS / "testbeds" / "chamber-3x3.yaml")
    world = World(testbed, resolution_m=0.2, clock=RealClock())  # the twin runs in real time
    with Sps30ShdlcEmulator(lambda: world.read_sensor("pm-21"), serial="EMU21",
                            interval_s=0.5) as sensor_21:
        profile_path = lab.write("devices/bring-up.yaml", f"""
        name: bring-up
        sensors:
          pm-21: {{driver: sps30-uart, port: {sensor_21.port}}}
          "*": {{driver: sim}}
        cougher:
          rover: {{driver: sim, speed: 5 m/s}}
          fog: {{driver: sim}}
          compressor: {{driver: sim}}
        """)
        profile = load_profile(profile_path, testbed)
        context = DeviceContext(clock=world.clock, world=world)
        devices = {role: open_device(role, s, context)
                   for role, s in profile_roles(profile, world.sensor_ids)}
        assert devices["sensors.pm-21"].describe().driver == "sps30-uart"
        assert devices["sensors.pm-11"].describe().driver == "sim"
        for device in devices.values():
            device.connect()
        try:
            assert devices["sensors.pm-21"].describe().serial == "EMU21"
            devices["cougher.rover"].goto((1, 1), "N")  # coughing towards pm-21
            before = _next_reading(devices["sensors.pm-21"]).pm2_5
            devices["cougher.fog"].pulse(0.5)
            devices["cougher.compressor"].pulse(0.3)
            time.sleep(2.2)
            after = max(_next_reading(devices["sensors.pm-21"]).pm2_5 for _ in range(2))
        finally:
            for device in devices.values():
                device.close()
        assert before < 10 < after
        assert world.relays == {"fog": False, "compressor": False}


def _next_reading(sensor, timeout_s: float = 3.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        sample = sensor.read()
        if sample is not None:
            return sample
        time.sleep(0.05)
    raise AssertionError("no reading from the sensor")


def test_sim_sps30_command_serves_sensors_a_real_driver_can_read(tmp_path):
    process = subprocess.Popen([sys.executable, "-m", "aerosafe_daq", "sim", "sps30",
                                "--count", "2"], cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        lines = [process.stdout.readline().split() for _ in range(2)]
        from aerosafe_daq.devices.sps30 import Sps30Uart
        from aerosafe_daq.protocol.profile import Sps30Uart as Settings

        for port, kind, serial in lines:
            assert kind == "SPS30"
            with Sps30Uart("sensors.x", Settings(driver="sps30-uart", port=port),
                           DeviceContext(clock=RealClock())) as sensor:
                assert sensor.describe().serial == serial
                assert 0 < _next_reading(sensor).pm2_5 < 50
    finally:
        process.terminate()
        process.wait(timeout=10)
