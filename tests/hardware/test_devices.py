"""Real devices, one test per driver, for the day a lab runs them: ``pytest tests/hardware
--hardware`` (skipped otherwise). Each test checks its device the way the lab does it, through
``aerosafe devices check PROFILE --json`` on a one-device profile, and says in its skip line
what to plug in and which environment variable names it.

    AEROSAFE_HW_SPS30_UART=/dev/ttyUSB0            an SPS30 on a USB-UART adapter (SHDLC)
    AEROSAFE_HW_SPS30_I2C=/dev/i2c-1               an SPS30 on a Pi's I2C bus (SEL to GND), 0x69
    AEROSAFE_HW_LCUS=/dev/ttyUSB1                  an LCUS relay board, channel 1 free to click
    AEROSAFE_HW_GPIO_PIN=17                        a relay module on this BCM pin (a Pi)
    AEROSAFE_HW_VESYNC=1                           a Core 200S on the VeSync account of
                                                   VESYNC_EMAIL / VESYNC_PASSWORD
    AEROSAFE_HW_MIC="ReSpeaker 4 Mic Array"        a sound card's name, 4 channels at 16 kHz

The relay tests pulse the relay once (``--actuate``): keep the fog machine unplugged.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.hardware

REPO = Path(__file__).resolve().parents[2]


def _needs(variable: str, plug: str) -> str:
    value = os.environ.get(variable, "")
    if not value:
        pytest.skip(f"{plug}, and set {variable}")
    return value


def _check(tmp_path: Path, profile: str, *, actuate: bool = False) -> list[dict]:
    path = tmp_path / "hardware.yaml"
    path.write_text(profile)
    args = [sys.executable, "-m", "aerosafe_daq", "devices", "check", str(path), "--json"]
    proc = subprocess.run(args + (["--actuate"] if actuate else []), cwd=REPO, text=True,
                          capture_output=True, timeout=120)
    devices = json.loads(proc.stdout)["devices"]
    failed = [d for d in devices if not d["ok"]]
    assert proc.returncode == 0 and not failed, f"{failed or proc.stderr}"
    return devices


def _sane_reading(detail: dict) -> None:
    """A reading an SPS30 in room air gives: 0 to 1000 ug/m3 (its range), a serial, no error
    bit in its status register (datasheet section 4.4: bits 4, 5 and 21)."""
    assert 0.0 <= detail["pm2_5"] <= 1000.0, detail
    assert detail["serial"], detail
    assert detail["status"] & ((1 << 4) | (1 << 5) | (1 << 21)) == 0, detail


def test_sps30_on_uart(tmp_path):
    port = _needs("AEROSAFE_HW_SPS30_UART", "plug an SPS30 into a USB-UART adapter")
    (device,) = _check(tmp_path, f"name: hw\nsensors:\n  pm-00: {{driver: sps30-uart, "
                                 f"port: {port}}}\n")
    _sane_reading(device["detail"])


def test_sps30_on_i2c(tmp_path):
    bus = _needs("AEROSAFE_HW_SPS30_I2C", "wire an SPS30 to the Pi's I2C bus (SEL to GND)")
    (device,) = _check(tmp_path, f"name: hw\nsensors:\n  pm-00: {{driver: sps30-i2c, bus: {bus}, "
                                 "address: 0x69}\n")
    _sane_reading(device["detail"])


def test_lcus_relay_board_pulses_and_ends_off(tmp_path):
    port = _needs("AEROSAFE_HW_LCUS", "plug an LCUS relay board in (nothing on channel 1)")
    devices = _check(tmp_path, f"name: hw\ncougher:\n  fog: {{driver: relay-lcus, port: {port}, "
                               "channel: 1, max_on: 5 s}\n", actuate=True)
    assert [d["role"] for d in devices] == ["cougher.fog"]


def test_gpio_relay_pulses_and_ends_off(tmp_path):
    pin = _needs("AEROSAFE_HW_GPIO_PIN", "on a Pi, wire a relay module to a GPIO pin")
    devices = _check(tmp_path, f"name: hw\ncougher:\n  fog: {{driver: relay-gpio, pin: {pin}, "
                               "active_high: true, max_on: 5 s}\n", actuate=True)
    assert [d["role"] for d in devices] == ["cougher.fog"]


def test_vesync_purifier_answers_and_takes_a_fan_level(tmp_path):
    _needs("AEROSAFE_HW_VESYNC", "put a Core 200S on a VeSync account (VESYNC_EMAIL, "
                                 "VESYNC_PASSWORD)")
    devices = _check(tmp_path, "name: hw\npurifier:\n  fan: {driver: vesync, model: core-200s}\n",
                     actuate=True)
    assert [d["role"] for d in devices] == ["purifier.fan"]


def test_sound_card_records_four_channels(tmp_path):
    name = _needs("AEROSAFE_HW_MIC", "plug the 4-microphone array in")
    (device,) = _check(tmp_path, f"name: hw\nmicrophone: {{driver: sounddevice, device: {name!r}, "
                                 "channels: 4, samplerate: 16000}\n")
    assert device["role"] == "microphone"
