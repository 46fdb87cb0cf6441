"""Relay and AC drivers end to end: LCUS boards over a pty emulator, GPIO over gpiozero's mock."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
import time

import pytest

from aerosafe_daq.clock import RealClock, SimClock
from aerosafe_daq.devices import relay as relay_module
from aerosafe_daq.devices.ac import ManualAc, RelayAc
from aerosafe_daq.devices.base import DeviceError, DeviceNotConnectedError, Relay
from aerosafe_daq.devices.registry import DeviceContext, open_device
from aerosafe_daq.devices.relay import GpioRelay, LcusRelay, all_off
from aerosafe_daq.protocol import profile
from aerosafe_daq.sim.emulators.lcus import LcusEmulator

serial = pytest.importorskip("serial", reason="needs the hw extra (pyserial)")
Device = pytest.importorskip("gpiozero", reason="needs the hw extra (gpiozero)").Device
MockFactory = pytest.importorskip("gpiozero.pins.mock").MockFactory

ON_1, OFF_1 = bytes.fromhex("A0 01 01 A2"), bytes.fromhex("A0 01 00 A1")
ON_2, OFF_2 = bytes.fromhex("A0 02 01 A3"), bytes.fromhex("A0 02 00 A2")


def lcus(port: str, channel: int = 1, max_on: str | None = None) -> profile.LcusRelay:
    extra = {"max_on": max_on} if max_on else {}
    return profile.LcusRelay(driver="relay-lcus", port=port, channel=channel, **extra)


def gpio(pin: int = 17, active_high: bool = False, max_on: str = "30 s") -> profile.GpioRelay:
    return profile.GpioRelay(driver="relay-gpio", pin=pin, active_high=active_high,
                             max_on=max_on)


class RecordingOperator:
    """Does what it is asked at once and remembers what that was."""

    def __init__(self) -> None:
        self.messages: list[str] = []

    def confirm(self, message: str) -> None:
        self.messages.append(message)


class InterruptingClock(RealClock):
    """A real clock whose sleep is cut short by Ctrl-C."""

    def sleep(self, seconds: float) -> None:
        raise KeyboardInterrupt


@pytest.fixture(autouse=True)
def no_leaks():
    """Every test closes its relays and leaves no watchdog or emulator thread behind."""
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 1.0
    while set(threading.enumerate()) - before and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not set(threading.enumerate()) - before
    assert not relay_module._OPEN


@pytest.fixture
def board():
    with LcusEmulator(channels=2) as emulator:
        yield emulator


@pytest.fixture
def pins():
    previous = Device.pin_factory
    Device.pin_factory = MockFactory()
    yield Device.pin_factory
    Device.pin_factory.reset()
    Device.pin_factory = previous


def sent(board: LcusEmulator, *frames: bytes) -> bytes:
    """What the board received once ``frames`` arrived in all."""
    expected = b"".join(frames)
    board.wait_for_bytes(len(expected))
    return board.received()


def on_durations_s(board: LcusEmulator, channel: int) -> list[float]:
    history = board.states(channel)
    return [(off.monotonic_ns - on.monotonic_ns) / 1e9
            for on, off in zip(history, history[1:], strict=False) if on.on and not off.on]


# -- LCUS over the emulator

def test_lcus_channel_1_sends_exact_on_and_off_frames(board):
    with LcusRelay("cougher.fog", lcus(board.port), DeviceContext()) as fog:
        fog.set(True)
        assert board.wait_for(lambda: board.is_on(1))
        assert fog.state is True
        fog.set(False)
    # connect switches off first; close switches off again
    assert sent(board, OFF_1, ON_1, OFF_1, OFF_1) == OFF_1 + ON_1 + OFF_1 + OFF_1
    assert [s.on for s in board.states(1)] == [False, True, False]
    assert board.checksum_errors == board.garbage_bytes == 0


def test_lcus_channels_1_and_2_share_one_exclusive_port(board):
    context = DeviceContext()
    with LcusRelay("cougher.fog", lcus(board.port, 1), context) as fog, \
            LcusRelay("cougher.compressor", lcus(board.port, 2), context) as valve:
        valve.set(True)
        assert board.wait_for(lambda: board.is_on(2))
        assert not board.is_on(1)
        valve.set(False)
        assert fog.state is False
    expected = (OFF_1, OFF_2, ON_2, OFF_2, OFF_2, OFF_1)
    assert sent(board, *expected) == b"".join(expected)


def test_registry_opens_lcus_relay_for_the_fog_role(board):
    fog = open_device("cougher.fog", lcus(board.port), DeviceContext())
    assert isinstance(fog, LcusRelay) and isinstance(fog, Relay)
    assert fog.describe().detail["port"] == board.port


def test_pulse_keeps_relay_on_for_its_duration(board):
    with LcusRelay("cougher.compressor", lcus(board.port, 2), DeviceContext()) as valve:
        valve.pulse(0.2)
        assert valve.state is False
    assert board.wait_for(lambda: len(board.states(2)) == 3)
    (duration_s,) = on_durations_s(board, 2)
    assert 0.15 < duration_s < 0.4


def test_relay_is_off_after_close(board):
    fog = LcusRelay("cougher.fog", lcus(board.port), DeviceContext())
    fog.connect()
    fog.set(True)
    fog.close()
    assert board.wait_for(lambda: len(board.states(1)) == 3)
    assert not board.is_on(1)
    assert fog.state is False
    fog.close()  # twice is harmless
    with pytest.raises(DeviceNotConnectedError, match="connect"):
        fog.set(True)


def test_relay_is_off_after_an_exception_inside_with(board):
    with pytest.raises(ValueError, match="mid-trial"), \
            LcusRelay("cougher.fog", lcus(board.port), DeviceContext()) as fog:
        fog.set(True)
        raise ValueError("mid-trial")
    assert board.wait_for(lambda: len(board.states(1)) == 3)
    assert not board.is_on(1)


def test_pulse_interrupted_by_ctrl_c_still_switches_off(board):
    with LcusRelay("cougher.fog", lcus(board.port), DeviceContext(InterruptingClock())) as fog:
        with pytest.raises(KeyboardInterrupt):
            fog.pulse(5.0)
        assert fog.state is False
        assert board.wait_for(lambda: len(board.states(1)) == 3)


def test_pulse_longer_than_the_watchdog_allows_is_refused_before_switching(board):
    with LcusRelay("cougher.fog", lcus(board.port, max_on="1 s"), DeviceContext()) as fog, \
            pytest.raises(DeviceError, match="longer than the watchdog allows"):
        fog.pulse(2.0)
    assert board.wait_for_bytes(8)
    assert ON_1 not in board.received()


def test_watchdog_switches_fog_off_after_max_on_real_clock(board, caplog):
    with LcusRelay("cougher.fog", lcus(board.port, max_on="0.3 s"), DeviceContext()) as fog:
        fog.set(True)
        assert board.wait_for(lambda: len(board.states(1)) == 3, timeout_s=2.0)
        (duration_s,) = on_durations_s(board, 1)
        assert 0.25 < duration_s < 0.7
        assert fog.state is False
        assert fog.watchdog_trips == 1 and fog.watchdog_tripped
    assert "watchdog switched the relay off" in caplog.text


def test_watchdog_with_sim_clock_trips_on_next_use_and_is_not_extended(board):
    clock = SimClock()
    with LcusRelay("cougher.fog", lcus(board.port, max_on="0.3 s"), DeviceContext(clock)) as fog:
        fog.set(True)
        clock.advance(0.2)
        fog.set(True)  # switching on again does not restart the countdown
        assert fog.state is True
        clock.advance(0.2)
        assert fog.state is False
        assert fog.watchdog_trips == 1
        assert board.wait_for(lambda: len(board.states(1)) == 3)
        fog.pulse(0.3)  # a pulse of exactly max_on is allowed and not a trip
        assert fog.watchdog_trips == 1


def test_missing_port_names_it_and_suggests_ls_by_id():
    fog = LcusRelay("cougher.fog", lcus("/dev/serial/by-id/usb-nothing-here"), DeviceContext())
    with pytest.raises(DeviceNotConnectedError) as info:
        fog.connect()
    message = str(info.value)
    assert "/dev/serial/by-id/usb-nothing-here" in message
    assert "ls /dev/serial/by-id/" in message and "\n" not in message
    fog.close()


def test_port_held_by_another_program_is_reported_as_in_use(board):
    with serial.Serial(board.port, exclusive=True):
        fog = LcusRelay("cougher.fog", lcus(board.port), DeviceContext())
        with pytest.raises(DeviceNotConnectedError, match="in use by another program"):
            fog.connect()


def test_port_vanishing_mid_run_raises_on_next_set_and_close_still_works(board, caplog):
    fog = LcusRelay("cougher.fog", lcus(board.port), DeviceContext())
    fog.connect()
    fog.set(True)
    board.drop()
    assert not os.path.exists(board.port)
    with pytest.raises(DeviceNotConnectedError, match="lost serial port"):
        fog.set(False)
    with pytest.raises(DeviceNotConnectedError, match="lost serial port"):
        fog.set(True)
    with caplog.at_level(logging.ERROR):
        fog.close()
        fog.close()
    assert "switch it off by hand" in caplog.text


def test_all_off_switches_off_every_open_relay(board):
    context = DeviceContext()
    with LcusRelay("cougher.fog", lcus(board.port, 1), context) as fog, \
            LcusRelay("cougher.compressor", lcus(board.port, 2), context) as valve:
        fog.set(True)
        valve.set(True)
        assert board.wait_for(lambda: board.is_on(1) and board.is_on(2))
        assert all_off() == []
        assert board.wait_for(lambda: not board.is_on(1) and not board.is_on(2))
        assert fog.state is False and valve.state is False
        assert fog.connected  # still usable
        fog.set(True)
        board.drop(power_loss=False)
        assert sorted(all_off()) == ["cougher.compressor", "cougher.fog"]


def test_all_off_goes_on_to_the_next_relay_when_one_cannot_be_switched(board):
    """The fog's board is gone (unplugged): the compressor, on another board, still goes off,
    and only the fog is named for the operator to switch off by hand."""
    context = DeviceContext()
    with LcusEmulator(channels=2) as other, \
            LcusRelay("cougher.fog", lcus(board.port, 1), context) as fog, \
            LcusRelay("cougher.compressor", lcus(other.port, 1), context) as valve:
        fog.set(True)
        valve.set(True)
        assert board.wait_for(lambda: board.is_on(1)) and other.wait_for(lambda: other.is_on(1))
        board.drop(power_loss=False)  # the first relay's off will fail
        assert all_off() == ["cougher.fog"]
        assert other.wait_for(lambda: not other.is_on(1))
        assert valve.state is False


def test_relay_left_on_when_the_interpreter_exits_is_switched_off(board):
    script = ("from aerosafe_daq.devices.registry import DeviceContext\n"
              "from aerosafe_daq.devices.relay import LcusRelay\n"
              "from aerosafe_daq.protocol.profile import LcusRelay as S\n"
              f"r = LcusRelay('cougher.fog', S(driver='relay-lcus', port={board.port!r}), "
              "DeviceContext())\n"
              "r.connect(); r.set(True)\n")
    subprocess.run([sys.executable, "-c", script], check=True, timeout=20)
    assert board.wait_for(lambda: len(board.states(1)) == 3)
    assert sent(board, OFF_1, ON_1, OFF_1) == OFF_1 + ON_1 + OFF_1


# -- the emulator's own parsing and faults

def test_emulator_resynchronises_after_garbage_and_counts_checksum_errors(board):
    with serial.Serial(board.port) as port:
        port.write(b"\x55\xa0\x02" + ON_1 + b"\xa0\x01\x01\x00" + ON_2)
        assert board.wait_for(lambda: board.is_on(2))
    assert board.is_on(1)
    assert board.garbage_bytes >= 1
    assert board.checksum_errors == 2  # the false start A0 02 A0 and the bad sum 00
    assert [frame for _, frame in board.frames] == [ON_1, ON_2]


def test_deaf_board_ignores_frames_while_driver_state_is_what_was_commanded(board):
    board.ignore_frames = True
    with LcusRelay("cougher.fog", lcus(board.port), DeviceContext()) as fog:
        fog.set(True)
        assert board.wait_for(lambda: board.ignored_frames == 2)
        assert fog.state is True  # nothing echoes: the driver cannot tell
        assert not board.is_on(1)


# -- GPIO over gpiozero's MockFactory

def test_gpio_active_low_relay_is_on_when_pin_is_low(pins):
    with GpioRelay("cougher.fog", gpio(17), DeviceContext()) as fog:
        pin = pins.pin(17)
        assert pin.state is True  # off: the module's input is pulled high
        fog.set(True)
        assert pin.state is False
        fog.set(False)
        assert pin.state is True


def test_gpio_active_high_relay_is_on_when_pin_is_high(pins):
    with GpioRelay("cougher.fog", gpio(27, active_high=True), DeviceContext()) as fog:
        fog.set(True)
        assert pins.pin(27).state is True


def test_gpio_pulse_shows_on_then_off_in_pin_history(pins):
    with GpioRelay("cougher.compressor", gpio(22), DeviceContext()) as valve:
        pin = pins.pin(22)
        pin.clear_states()
        valve.pulse(0.2)
        # mock pin timestamps are seconds since the previous change
        assert [s.state for s in pin.states] == [True, False, True]
        assert 0.15 < pin.states[2].timestamp < 0.4


def test_gpio_relay_is_off_and_pin_released_after_close(pins):
    fog = GpioRelay("cougher.fog", gpio(17), DeviceContext())
    fog.connect()
    fog.set(True)
    fog.close()
    fog.close()
    assert pins.pin(17).state is True
    assert pins.pin(17).function == "input"
    with GpioRelay("cougher.fog", gpio(17), DeviceContext()):  # the pin is free again
        pass


def test_gpio_watchdog_switches_off_after_max_on(pins):
    with GpioRelay("cougher.fog", gpio(17, max_on="0.3 s"), DeviceContext()) as fog:
        pin = pins.pin(17)
        pin.clear_states()
        fog.set(True)
        deadline = time.monotonic() + 2.0
        while fog.watchdog_trips == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert [s.state for s in pin.states] == [True, False, True]
        assert 0.25 < pin.states[2].timestamp < 0.7
        assert fog.state is False


def test_gpio_pin_used_twice_is_not_connected_error(pins):
    with GpioRelay("cougher.fog", gpio(17), DeviceContext()):
        valve = GpioRelay("cougher.compressor", gpio(17), DeviceContext())
        with pytest.raises(DeviceNotConnectedError, match="already in use"):
            valve.connect()


# -- the AC

def test_manual_ac_asks_the_operator_and_never_reads_the_keyboard(monkeypatch):
    monkeypatch.setattr("builtins.input", lambda *a: pytest.fail("input() called"))
    operator = RecordingOperator()
    settings = profile.ManualAc(driver="manual")
    with open_device("ac", settings, DeviceContext(operator=operator)) as ac:
        assert isinstance(ac, ManualAc)
        ac.set(True, "high")
        ac.set(False)
    assert operator.messages == ["Set the AC: power on, fan high; press Enter when done",
                                 "Set the AC: power off; press Enter when done"]


def test_manual_ac_without_operator_is_an_error_saying_so():
    ac = ManualAc("ac", profile.ManualAc(driver="manual"), DeviceContext())
    with pytest.raises(DeviceError, match="manual AC needs an operator"):
        ac.set(True, "high")
    with pytest.raises(DeviceError, match="manual AC needs an operator"):
        ac.connect()


def test_relay_ac_switches_power_through_the_board(board):
    clock = SimClock()
    ac = open_device("ac", lcus(board.port, 2), DeviceContext(clock))
    assert isinstance(ac, RelayAc)
    with ac:
        ac.set(True)
        assert board.wait_for(lambda: board.is_on(2))
        clock.advance(3600)  # no fog watchdog for the AC unless its profile asks
        assert ac.power is True
        ac.set(False)
        assert board.wait_for(lambda: not board.is_on(2))


def test_relay_ac_fan_level_goes_to_the_operator_or_fails_before_switching(board):
    operator = RecordingOperator()
    with RelayAc("ac", lcus(board.port, 1), DeviceContext(operator=operator)) as ac:
        ac.set(True, "high")
        assert operator.messages == ["Set the AC fan to high; press Enter when done"]
    with RelayAc("ac", lcus(board.port, 1), DeviceContext()) as ac:
        with pytest.raises(DeviceError, match="cannot set the AC fan"):
            ac.set(True, "high")
        assert ac.power is False
    assert board.wait_for(lambda: len(board.frames) == 5)
    assert [s.on for s in board.states(1)] == [False, True, False]
