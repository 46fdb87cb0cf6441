"""``aerosafe devices check`` and ``scan`` against emulated hardware."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from aerosafe_daq.cli import app

pytest.importorskip("sensirion_uart_sps30")
from aerosafe_daq.devices.scan import identify  # noqa: E402
from aerosafe_daq.sim.emulators.lcus import LcusEmulator  # noqa: E402
from aerosafe_daq.sim.emulators.sps30_shdlc import Sps30ShdlcEmulator  # noqa: E402

runner = CliRunner()


def test_check_reads_real_sensors_and_pulses_real_relays(lab):
    with Sps30ShdlcEmulator(serial="EMU77", interval_s=0.2) as sensor, LcusEmulator() as board:
        profile = lab.write("devices/bench.yaml", f"""
        name: bench
        sensors:
          pm-11: {{driver: sps30-uart, port: {sensor.port}}}
        cougher:
          fog: {{driver: relay-lcus, port: {board.port}, channel: 1}}
        """)
        result = runner.invoke(app, ["devices", "check", str(profile), "--actuate", "--json"])
        assert result.exit_code == 0, result.output
        devices = {d["role"]: d for d in json.loads(result.output)["devices"]}
        assert devices["sensors.pm-11"]["ok"]
        assert devices["sensors.pm-11"]["detail"]["serial"] == "EMU77"
        assert devices["cougher.fog"]["detail"]["pulsed_s"] == 0.2
        # connect (off), pulse on, pulse off, close (off): four frames of four bytes
        assert board.wait_for_bytes(16)
        assert [switch.on for switch in board.states(1)].count(True) == 1
        assert not board.is_on(1)


def test_check_exits_1_and_names_the_device_that_failed(lab):
    profile = lab.write("devices/gone.yaml", """
    name: gone
    sensors:
      pm-11: {driver: sps30-uart, port: /dev/serial/by-id/not-plugged-in}
    """)
    result = runner.invoke(app, ["devices", "check", str(profile), "--json"])
    assert result.exit_code == 1
    device = json.loads(result.output)["devices"][0]
    assert not device["ok"] and "/dev/serial/by-id/not-plugged-in" in device["error"]


def test_scan_identifies_an_sps30_by_its_product_type():
    with Sps30ShdlcEmulator(serial="EMU42") as sensor:
        assert identify(sensor.port) == "SPS30 EMU42"
    assert identify("/dev/null").startswith("cannot open")
    result = runner.invoke(app, ["devices", "scan"])
    assert result.exit_code == 0, result.output


def test_check_prints_brackets_in_errors_as_written(lab):
    """Rich markup must not eat ``[hw]`` from an install hint or a port a profile names."""
    profile = lab.write("devices/odd.yaml", """
    name: odd
    cougher:
      fog: {driver: relay-lcus, port: "/dev/no-such-board[hw]", channel: 1}
    """)
    result = runner.invoke(app, ["devices", "check", str(profile)], terminal_width=200)
    assert result.exit_code == 1
    assert "/dev/no-such-board[hw]" in result.output


def test_scan_says_per_port_what_happened_and_keeps_driver_logs_off_stderr(capfd):
    import os

    main, silent = os.openpty()  # a serial port where nothing answers
    try:
        assert identify(os.ttyname(silent)) == "no SPS30 answered"
    finally:
        os.close(main)
        os.close(silent)
    assert identify("/dev/null").startswith("cannot open (")
    assert capfd.readouterr().err == ""  # no "ShdlcSerialPort timed out" from the driver
