"""The SPS30 drivers against their emulators, over the real byte stream.

UART: the production driver (sensirion-uart-sps30 on pyserial) opens a pseudo-terminal the
emulator answers on, so framing, retries and unplugging are the real code paths. I2C: the
production driver (sensirion-i2c-sps30) talks to the emulated transceiver.
"""

from __future__ import annotations

import os
import struct
import threading
import time

import pandas as pd
import pytest
from sensirion_driver_adapters.shdlc_adapter.shdlc_channel import ShdlcChannel
from sensirion_shdlc_driver import ShdlcSerialPort
from sensirion_shdlc_driver.serial_frame_builder import (
    ShdlcSerialMisoFrameBuilder,
    ShdlcSerialMosiFrameBuilder,
)
from sensirion_uart_sps30.device import Sps30Device

from aerosafe_daq.clock import RealClock, SimClock
from aerosafe_daq.devices.base import (
    DeviceError,
    DeviceNotConnectedError,
    DeviceTimeoutError,
    ParticleSensor,
)
from aerosafe_daq.devices.registry import DeviceContext, open_device
from aerosafe_daq.devices.sps30 import (
    STATUS_FAN,
    STATUS_FAN_SPEED,
    STATUS_LASER,
    Sps30I2c,
    probe_product,
    status_faults,
)
from aerosafe_daq.protocol import load_testbed
from aerosafe_daq.protocol.profile import Sps30I2c as I2cSettings
from aerosafe_daq.protocol.profile import Sps30Uart as UartSettings
from aerosafe_daq.sim.emulators.sps30_i2c import Sps30I2cEmulator
from aerosafe_daq.sim.emulators.sps30_shdlc import (
    IDLE,
    MEASURING,
    EmulatorError,
    LogReplay,
    Sps30ShdlcEmulator,
    decode_request,
    encode_response,
    serve_emulated_sensors,
)
from aerosafe_daq.sim.world import World
from tests.conftest import PROTOCOLS, REPO

CSV = REPO / "tests" / "data" / "robwiss-sps30" / "20220804a_Levoit400s_4_spd.csv"
SERIAL = "8A2F3C71E0B94D12"
VECTOR_VALUES = (1.0, 2.5, 4.0, 10.0, 0.5, 1.0, 2.5, 4.0, 10.0, 0.6)
START = bytes.fromhex("7E 00 00 02 01 03 F9 7E")
STOP = bytes.fromhex("7E 00 01 00 FE 7E")
READ = bytes.fromhex("7E 00 03 00 FC 7E")
WAKE = bytes.fromhex("7E 00 7D 31 00 EE 7E")
ACK = bytes.fromhex("7E 00 00 00 00 FF 7E")
EMPTY = bytes.fromhex("7E 00 03 00 00 FC 7E")
ERROR_43 = bytes.fromhex("7E 00 56 43 00 66 7E")
READ_ANSWER = bytes.fromhex(
    "7E 00 03 00 28 3F 80 00 00 40 20 00 00 40 80 00 00 41 20 00 00 3F 00 00 00 3F 80 00 00"
    " 40 20 00 00 40 80 00 00 41 20 00 00 3F 19 99 9A 8A 7E")


def csv_rows() -> list[tuple[float, ...]]:
    """The log's readings, read independently of the emulator (typical size nm -> um)."""
    frame = pd.read_csv(CSV)
    frame["typical"] = frame["typical"] / 1000.0
    columns = ["mPM1.0", "mPM2.5", "mPM4.0", "mPM10", "nPM0.5", "nPM1.0", "nPM2.5", "nPM4.0",
               "nPM10", "typical"]
    return [tuple(row) for row in frame[columns].itertuples(index=False)]


def values(sample) -> tuple[float, ...]:
    return tuple(sample.values().values())


def uart(port: str, clock, role: str = "sensors.pm-11") -> ParticleSensor:
    """The UART driver as the engine gets it: from the registry, not yet connected."""
    return open_device(role, UartSettings(driver="sps30-uart", port=port),
                       DeviceContext(clock=clock))


def i2c(emulator: Sps30I2cEmulator, clock) -> Sps30I2c:
    return Sps30I2c("sensors.pm-22", I2cSettings(driver="sps30-i2c"),
                    DeviceContext(clock=clock), transceiver=emulator)


def next_sample(sensor: ParticleSensor, clock: SimClock, tries: int = 3):
    """The next reading, letting a second of virtual time pass before each try."""
    for _ in range(tries):
        clock.advance(1.0)
        sample = sensor.read()
        if sample is not None:
            return sample
    raise AssertionError(f"no reading in {tries} s")


@pytest.fixture
def clock() -> SimClock:
    return SimClock()


@pytest.fixture
def emulator(clock):
    with Sps30ShdlcEmulator(LogReplay(CSV), serial=SERIAL, clock=clock) as emu:
        yield emu


@pytest.fixture
def sensor(emulator, clock):
    with uart(emulator.port, clock) as connected:
        yield connected


# ---- framing -----------------------------------------------------------------------------------
def test_reference_request_frames_are_what_the_library_sends_and_the_emulator_reads():
    for (command, data), frame in [((0x00, b"\x01\x03"), START), ((0x01, b""), STOP),
                                   ((0x03, b""), READ), ((0x11, b""), WAKE)]:
        assert ShdlcSerialMosiFrameBuilder(0, command, data).to_bytes() == frame
        assert decode_request(frame[1:-1]) == (0, command, data)
    assert decode_request(START[1:-2] + b"\x00") is None  # a wrong checksum is ignored


def test_reference_answer_frames_are_what_the_emulator_sends_and_the_library_reads():
    cases = [(0x00, 0, b"", ACK), (0x03, 0, b"", EMPTY), (0x56, 0x43, b"", ERROR_43),
             (0x03, 0, struct.pack(">10f", *VECTOR_VALUES), READ_ANSWER)]
    for command, state, data, frame in cases:
        assert encode_response(0, command, state, data) == frame
        builder = ShdlcSerialMisoFrameBuilder()
        assert builder.add_data(frame)
        assert builder.interpret_data() == (0, command, state, data)


def test_the_drivers_bytes_on_the_wire_are_the_reference_frames(clock):
    with Sps30ShdlcEmulator(lambda: VECTOR_VALUES, clock=clock) as emu, \
            uart(emu.port, clock) as sensor:
        assert START in emu.frames("rx") and ACK in emu.frames("tx")
        assert sensor.read() is None
        assert emu.frames("rx")[-1] == READ and emu.frames("tx")[-1] == EMPTY
        sample = next_sample(sensor, clock)
        assert READ_ANSWER in emu.frames("tx")
        assert values(sample) == pytest.approx(VECTOR_VALUES)
    assert emu.frames("rx")[-1] == STOP


def test_the_wake_frame_is_not_answered(emulator):
    with ShdlcSerialPort(port=emulator.port, baudrate=115200) as port:
        device = Sps30Device(ShdlcChannel(port))
        device.sleep()
        device.wake_up_sequence()  # a 0xFF frame (no answer expected), then wake-up
        assert device.read_product_type() == "00080000"
        device.wake_up_communication()  # awake: still not answered
    assert emulator.frames("rx").count(bytes.fromhex("7E 00 FF 00 00 7E")) == 2
    assert all(frame[2] != 0xFF for frame in emulator.frames("tx"))
    assert emulator.model.mode == IDLE


# ---- UART driver -------------------------------------------------------------------------------
def test_connect_reads_product_serial_and_firmware_and_starts_float_output(sensor, emulator):
    info = sensor.describe()
    assert (info.driver, info.product, info.serial, info.firmware) == \
        ("sps30-uart", "00080000", SERIAL, "2.2")
    assert info.detail["port"] == emulator.port
    assert emulator.model.mode == MEASURING and not emulator.model.uint16


def test_readings_are_the_replayed_csv_rows_with_all_ten_values(sensor, clock):
    for row in csv_rows()[:3]:
        sample = next_sample(sensor, clock)
        assert values(sample) == pytest.approx(row, rel=1e-6)
        assert sample.host_ns == clock.monotonic_ns()


def test_readings_are_what_the_sim_world_measured():
    world = World(load_testbed(PROTOCOLS / "testbeds" / "chamber-3x3.yaml"), resolution_m=0.2)
    measured = []

    def pm_11():
        measured.append(world.read_sensor("pm-11"))
        return measured[-1]

    with Sps30ShdlcEmulator(pm_11, clock=world.clock) as emu, \
            uart(emu.port, world.clock) as sensor:
        for _ in range(2):
            sample = next_sample(sensor, world.clock)
            assert sample.values() == pytest.approx(measured[-1], rel=1e-6)
            assert sample.host_ns == world.clock.monotonic_ns()
    assert len(measured) == 2


def test_read_is_none_until_the_sensor_has_a_new_reading(sensor, clock):
    assert sensor.read() is None  # just started: the first reading comes after a second
    clock.advance(0.5)
    assert sensor.read() is None
    clock.advance(0.5)
    assert sensor.read() is not None
    assert sensor.read() is None
    clock.advance(3.0)
    assert values(sensor.read()) == pytest.approx(csv_rows()[1], rel=1e-6)
    assert sensor.read() is None


def test_junk_before_answers_is_survived(emulator, clock):
    emulator.inject_junk(b"\x7e\x00\x7e", answers=2)  # a broken frame before two answers
    with uart(emulator.port, clock) as sensor:
        assert sensor.describe().serial == SERIAL
        emulator.inject_junk(b"\x00\xaa\x13\x11\xff", answers=None)  # noise without markers
        for row in csv_rows()[:2]:
            assert values(next_sample(sensor, clock)) == pytest.approx(row, rel=1e-6)


def test_bad_checksums_are_retried_then_reported_with_the_port(emulator, clock):
    emulator.inject_bad_checksum(answers=2)
    with uart(emulator.port, clock) as sensor:
        assert sensor.describe().serial == SERIAL
        emulator.inject_bad_checksum(answers=None)
        clock.advance(1.0)
        with pytest.raises(DeviceError, match="garbled") as info:
            sensor.read()
        assert emulator.port in str(info.value)
        assert not isinstance(info.value, DeviceTimeoutError)
        emulator.clear_faults()
        replay = emulator.model.source
        sample = next_sample(sensor, clock)
        assert values(sample) == pytest.approx(replay.rows[replay.index - 1], rel=1e-6)


def test_a_silent_sensor_raises_timeout_within_a_second(sensor, emulator, clock):
    emulator.inject_silence()
    clock.advance(1.0)
    started = time.monotonic()
    with pytest.raises(DeviceTimeoutError) as info:
        sensor.read()
    assert time.monotonic() - started < 1.5
    assert emulator.port in str(info.value)
    emulator.clear_faults()
    assert values(sensor.read()) == pytest.approx(csv_rows()[0], rel=1e-6)


def test_error_state_becomes_device_error_with_code_and_meaning(sensor, emulator, clock):
    emulator.inject_error(0x43, answers=None)
    with pytest.raises(DeviceError) as info:
        sensor.clean()
    assert info.value.code == 0x43
    assert "not allowed" in info.value.meaning and "0x43" in str(info.value)
    assert ERROR_43 in emulator.frames("tx")
    clock.advance(1.0)
    with pytest.raises(DeviceError) as info:
        sensor.read()
    assert info.value.code == 0x43
    emulator.clear_faults()
    assert sensor.read() is not None


def test_a_sensor_fallen_back_to_idle_is_restarted(sensor, emulator, clock):
    emulator.model.power_on()  # a brown-out: idle again, reads refused with 0x43
    clock.advance(1.0)
    assert sensor.read() is None
    assert emulator.model.mode == MEASURING
    assert next_sample(sensor, clock) is not None


def test_unplug_then_replug_reconnects(tmp_path, clock):
    link = tmp_path / "usb-Sensirion_SPS30-if00-port0"  # a stable name, like /dev/serial/by-id
    with Sps30ShdlcEmulator(LogReplay(CSV), serial=SERIAL, clock=clock, link=link) as emu, \
            uart(str(link), clock) as sensor:
        next_sample(sensor, clock)
        emu.unplug()
        assert not link.exists()
        for _ in range(2):  # the first read finds the port gone, the next one cannot reopen
            clock.advance(1.0)
            with pytest.raises(DeviceNotConnectedError, match=str(link)):
                sensor.read()
        emu.replug()
        starts_before = emu.frames("rx").count(START)
        sample = next_sample(sensor, clock)
        assert emu.frames("rx").count(START) == starts_before + 1
        assert emu.model.mode == MEASURING and sensor.describe().serial == SERIAL
        replay = emu.model.source
        assert values(sample) == pytest.approx(replay.rows[replay.index - 1], rel=1e-6)


def test_another_sensor_plugged_into_the_port_is_refused(tmp_path, clock):
    link = tmp_path / "sps30"
    with Sps30ShdlcEmulator(serial=SERIAL, clock=clock, link=link) as emu, \
            uart(str(link), clock) as sensor:
        emu.unplug()
        emu.model.serial = "0000000000000BAD"
        emu.replug()
        with pytest.raises(DeviceError, match="0000000000000BAD"):
            sensor.read()


def test_a_missing_port_raises_not_connected_naming_the_port(clock):
    port = "/dev/serial/by-id/usb-no-such-sps30"
    with pytest.raises(DeviceNotConnectedError, match=port):
        uart(port, clock).connect()


def test_a_second_program_on_the_port_is_refused(sensor, emulator, clock):
    with pytest.raises(DeviceNotConnectedError, match="in use"):
        uart(emulator.port, clock, role="sensors.pm-12").connect()
    assert next_sample(sensor, clock) is not None


def test_status_register_bits_are_reported_and_named(sensor, emulator, clock):
    emulator.model.status_register = STATUS_FAN_SPEED | STATUS_LASER | STATUS_FAN
    sample = next_sample(sensor, clock)
    assert sample.status == (1 << 21) | (1 << 5) | (1 << 4)
    assert status_faults(sample.status) == [
        "fan speed out of range", "laser failure", "fan failure (fan stopped or blocked)"]
    assert status_faults(STATUS_LASER) == ["laser failure"] and status_faults(0) == []
    assert emulator.frames("tx")[-1][3] & 0x80  # the state byte's device error flag
    emulator.model.status_register = 0
    assert next_sample(sensor, clock).status == 0


def test_fan_cleaning_is_accepted(sensor, emulator):
    sensor.clean()
    assert emulator.model.fan_cleanings == 1
    assert emulator.frames("rx")[-1] == bytes.fromhex("7E 00 56 00 A9 7E")
    assert emulator.frames("tx")[-1] == bytes.fromhex("7E 00 56 00 00 A9 7E")


def test_close_stops_the_sensor_and_never_raises_on_a_vanished_port(emulator, clock):
    sensor = uart(emulator.port, clock)
    sensor.connect()
    sensor.close()
    assert emulator.model.mode == IDLE
    sensor.connect()
    emulator.unplug()
    sensor.close()
    sensor.close()


def test_probe_identifies_a_sensor_without_starting_it(emulator):
    assert probe_product(emulator.port, timeout_s=0.2) == ("00080000", SERIAL)
    assert emulator.model.mode == IDLE


def test_nothing_is_left_open(tmp_path, clock):
    fds, threads = set(os.listdir("/proc/self/fd")), set(threading.enumerate())
    link = tmp_path / "sps30"
    with Sps30ShdlcEmulator(LogReplay(CSV), clock=clock, link=link) as emu, \
            uart(str(link), clock) as sensor:
        next_sample(sensor, clock)
        emu.unplug()
        with pytest.raises(DeviceNotConnectedError):
            sensor.read()
        emu.replug()
        next_sample(sensor, clock)
    assert set(os.listdir("/proc/self/fd")) == fds
    assert set(threading.enumerate()) == threads
    assert not link.exists()


# ---- logs and serving --------------------------------------------------------------------------
def test_an_edf_log_is_replayed_with_its_sensor_serial(tmp_path, clock):
    names = ["MassConc_1p0", "MassConc_2p5", "MassConc_4p0", "MassConc_10p", "NumbConc_0p5",
             "NumbConc_1p0", "NumbConc_2p5", "NumbConc_4p0", "NumbConc_10p", "TypPartSize"]
    rows = [(9.359846, 9.897679, 9.897674, 9.897685, 64.674156, 74.435402, 74.699486,
             74.727814, 74.742516, 0.479946),
            (25.210814, 31.073313, 34.645527, 35.359982, 164.987625, 195.952164, 200.917099,
             201.850266, 202.010971, 0.570199)]
    lines = ["# EdfVersion=4.0", "# ApplicationName=ControlCenter", "# SensorId=AE8B4EE783812236",
             "\t".join(["Epoch_UTC", "Local_Date_Time"]
                       + [f"{n}_SPS3x_AE8B4EE783812236" for n in names])]
    lines += ["\t".join([f"{1664198893.8 + i}", "2022-09-26T09:28:13"] + [f"{v:.6f}" for v in row])
              for i, row in enumerate(rows)]
    path = tmp_path / "run.edf"
    path.write_text("\n".join(lines) + "\n")
    replay = LogReplay(path)
    assert replay.serial == "AE8B4EE783812236" and replay.rows == rows
    with Sps30ShdlcEmulator(replay, serial=replay.serial, clock=clock) as emu, \
            uart(emu.port, clock) as sensor:
        assert sensor.describe().serial == "AE8B4EE783812236"
        for row in rows:
            assert values(next_sample(sensor, clock)) == pytest.approx(row, rel=1e-6)


def test_a_bad_log_is_reported_with_file_and_line(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("time,mPM1.0\n1,2\n")
    with pytest.raises(EmulatorError, match=f"{path}:1: no column mPM2.5"):
        LogReplay(path)
    header = CSV.read_text().splitlines()[0]
    path.write_text(f"{header}\n{CSV.read_text().splitlines()[1]}\n1,x,2,3,4,5,6,7,8,9,10,1,1,1\n")
    with pytest.raises(EmulatorError, match=f"{path}:3: "):
        LogReplay(path)


def test_serve_emulated_sensors_starts_n_sensors_on_their_own_ports(tmp_path):
    emulators = serve_emulated_sensors(2, CSV, link_dir=tmp_path, interval_s=0)
    try:
        assert [emu.port for emu in emulators] == [str(tmp_path / "sps30-00"),
                                                    str(tmp_path / "sps30-01")]
        serials = set()
        for emu in emulators:
            with uart(emu.port, RealClock()) as sensor:
                serials.add(sensor.describe().serial)
                assert values(sensor.read()) == pytest.approx(csv_rows()[0], rel=1e-6)
        assert len(serials) == 2
    finally:
        for emu in emulators:
            emu.close()
    assert not any(tmp_path.iterdir())
    with pytest.raises(EmulatorError, match="--count 0"):
        serve_emulated_sensors(0, None)


# ---- I2C driver --------------------------------------------------------------------------------
@pytest.fixture
def i2c_emulator(clock) -> Sps30I2cEmulator:
    return Sps30I2cEmulator(LogReplay(CSV), serial=SERIAL, clock=clock)


def test_i2c_driver_identifies_and_reads_the_same_values(i2c_emulator, clock):
    with i2c(i2c_emulator, clock) as sensor:
        info = sensor.describe()
        assert (info.driver, info.product, info.serial, info.firmware) == \
            ("sps30-i2c", "00080000", SERIAL, "2.2")
        assert sensor.read() is None
        for row in csv_rows()[:2]:
            sample = next_sample(sensor, clock)
            assert values(sample) == pytest.approx(row, rel=1e-6)
            assert sample.host_ns == clock.monotonic_ns()
        assert sensor.read() is None
    assert i2c_emulator.model.mode == IDLE


def _datasheet_crc8(data: bytes) -> int:
    """The SPS30 datasheet's CRC-8 (section 6.2), bit by bit: polynomial 0x31, init 0xFF."""
    crc = 0xFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x31) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
    return crc


def test_i2c_crc_and_the_start_frame_are_the_datasheets(i2c_emulator, clock):
    """Datasheet vectors, not the emulator's own constructor: CRC(0xBEEF) = 0x92, and Start
    Measurement (float output) is the write 0x00 0x10 0x03 0x00 0xAC. The production driver
    must put exactly that frame on the bus."""
    from aerosafe_daq.sim.emulators.sps30_i2c import strip_crc, with_crc

    assert _datasheet_crc8(b"\xbe\xef") == 0x92 and _datasheet_crc8(b"\x03\x00") == 0xAC
    assert with_crc(b"\xbe\xef") == bytes.fromhex("be ef 92")
    assert strip_crc(bytes.fromhex("03 00 ac")) == b"\x03\x00"
    assert strip_crc(bytes.fromhex("03 00 ad")) is None  # a wrong CRC is NACKed
    written: list[bytes] = []
    transceive = i2c_emulator.transceive

    def bus(slave_address, tx_data, rx_length, read_delay, timeout):  # the wire, as driven
        if tx_data:
            written.append(bytes(tx_data))
        return transceive(slave_address, tx_data, rx_length, read_delay, timeout)

    i2c_emulator.transceive = bus
    with i2c(i2c_emulator, clock):
        pass
    assert bytes.fromhex("00 10 03 00 ac") in written, [w.hex(" ") for w in written]


def test_i2c_nacks_are_retried_then_raise_not_connected_then_recover(i2c_emulator, clock):
    with i2c(i2c_emulator, clock) as sensor:
        i2c_emulator.inject_nack(answers=2)
        assert values(next_sample(sensor, clock)) == pytest.approx(csv_rows()[0], rel=1e-6)
        i2c_emulator.inject_nack(answers=None)
        clock.advance(1.0)
        with pytest.raises(DeviceNotConnectedError, match="0x69"):
            sensor.read()
        i2c_emulator.clear_faults()
        assert next_sample(sensor, clock) is not None


def test_i2c_bad_crcs_are_retried_then_reported(i2c_emulator, clock):
    i2c_emulator.inject_bad_crc(answers=2)
    with i2c(i2c_emulator, clock) as sensor:
        assert sensor.describe().serial == SERIAL
        i2c_emulator.inject_bad_crc(answers=None)
        clock.advance(1.0)
        with pytest.raises(DeviceError, match="checksum") as info:
            sensor.read()
        assert not isinstance(info.value, DeviceNotConnectedError)
        i2c_emulator.clear_faults()
        assert sensor.read() is not None


def test_i2c_status_bits_and_fan_cleaning(i2c_emulator, clock):
    with i2c(i2c_emulator, clock) as sensor:
        i2c_emulator.model.status_register = STATUS_FAN
        assert next_sample(sensor, clock).status == STATUS_FAN
        sensor.clean()
        assert i2c_emulator.model.fan_cleanings == 1


def test_i2c_unplug_then_replug_reconnects(i2c_emulator, clock):
    with i2c(i2c_emulator, clock) as sensor:
        next_sample(sensor, clock)
        i2c_emulator.unplug()
        clock.advance(1.0)
        with pytest.raises(DeviceNotConnectedError):
            sensor.read()
        i2c_emulator.replug()
        assert i2c_emulator.model.mode == IDLE
        assert next_sample(sensor, clock) is not None
        assert i2c_emulator.model.mode == MEASURING


def test_i2c_missing_bus_raises_not_connected_naming_the_bus(clock):
    settings = I2cSettings(driver="sps30-i2c", bus="/dev/i2c-no-such-bus")
    with pytest.raises(DeviceNotConnectedError, match="/dev/i2c-no-such-bus"):
        Sps30I2c("sensors.pm-22", settings, DeviceContext(clock=clock)).connect()
