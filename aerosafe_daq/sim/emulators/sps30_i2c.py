"""An SPS30 on an I2C bus, as a transceiver for Sensirion's I2C driver (transceiver API 1).

Pass it where ``LinuxI2cTransceiver("/dev/i2c-1")`` would go (``Sps30I2c(...,
transceiver=emulator)``): every command goes through ``sensirion-i2c-driver``'s real
framing, a CRC-8 (polynomial 0x31, init 0xFF) after every 2 data bytes both ways. The sensor
behind it is the same :class:`~.sps30_shdlc.Sps30Model` as the UART emulator's, so values come
from a callable or a replayed log just the same.

Faults: :meth:`Sps30I2cEmulator.inject_nack` (the sensor does not acknowledge),
:meth:`~Sps30I2cEmulator.inject_bad_crc`, :meth:`~Sps30I2cEmulator.unplug` (every transfer
NACKed) and :meth:`~Sps30I2cEmulator.replug` (a freshly powered, idle sensor).
"""

from __future__ import annotations

import struct
import threading
from typing import Self

from sensirion_i2c_driver import CrcCalculator

from ...clock import Clock
from .faults import Faults
from .sps30_model import IDLE, MEASURING, PRODUCT_TYPE, SLEEP, Source, Sps30Model

CRC8 = CrcCalculator(8, 0x31, 0xFF, 0x00)
STATUS_OK, STATUS_NACK = 0, 2
FLOAT_FORMAT, UINT16_FORMAT = 0x0300, 0x0500


def with_crc(data: bytes) -> bytes:
    """``data`` with a CRC-8 after every 2 bytes, as the sensor sends it."""
    out = bytearray()
    for i in range(0, len(data), 2):
        word = data[i:i + 2]
        out.extend(word)
        out.append(CRC8(word))
    return bytes(out)


def strip_crc(data: bytes) -> bytes | None:
    """The data words of a host write, or ``None`` when a CRC is wrong (the sensor NACKs)."""
    if len(data) % 3:
        return None
    out = bytearray()
    for i in range(0, len(data), 3):
        if CRC8(data[i:i + 2]) != data[i + 2]:
            return None
        out.extend(data[i:i + 2])
    return bytes(out)


class Sps30I2cEmulator:
    """An emulated SPS30 answering ``transceive`` calls at its I2C address (0x69)."""

    API_VERSION = 1
    channel_count = None  # a single-channel transceiver

    def __init__(self, source: Source | None = None, *, serial: str = "EMU0000000000001",
                 address: int = 0x69, interval_s: float = 1.0, clock: Clock | None = None,
                 model: Sps30Model | None = None):
        self.model = model or Sps30Model(source, serial=serial, interval_s=interval_s,
                                         clock=clock)
        self.address = address
        self.plugged = True
        self.transfers = 0
        self._faults = Faults()
        self._answer = b""
        self._interface_awake = True
        self._lock = threading.Lock()

    @property
    def description(self) -> str:
        return f"emulated SPS30 at I2C address 0x{self.address:02x}"

    def open(self) -> None:
        """Nothing to open: present for the transceiver interface."""

    def close(self) -> None:
        """Nothing to close: present for the transceiver interface."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- faults ------------------------------------------------------------------------------
    def inject_nack(self, answers: int | None = 1) -> None:
        """Do not acknowledge the next ``answers`` transfers (``None``: until cleared)."""
        with self._lock:
            self._faults["nack"] = answers

    def inject_bad_crc(self, answers: int | None = 1) -> None:
        """Spoil a CRC in the next ``answers`` reads."""
        with self._lock:
            self._faults["crc"] = answers

    def clear_faults(self) -> None:
        with self._lock:
            self._faults.clear()

    def unplug(self) -> None:
        """Disconnect the sensor: nothing acknowledges its address any more."""
        with self._lock:
            self.plugged = False

    def replug(self) -> None:
        """Reconnect it: freshly powered, idle, status register cleared."""
        with self._lock:
            if not self.plugged:
                self.model.power_on()
                self.plugged = True

    # ---- the bus -----------------------------------------------------------------------------
    def transceive(self, slave_address: int, tx_data: bytes | None, rx_length: int | None,
                   read_delay: float, timeout: float) -> tuple[int, object, bytes]:
        """One write and/or read: ``(status, error, rx_bytes)`` as transceiver API 1 says."""
        with self._lock:
            self.transfers += 1
            if slave_address != self.address or not self.plugged or self._faults.take("nack"):
                return STATUS_NACK, "no acknowledge", b""
            if tx_data:
                words = strip_crc(bytes(tx_data[2:]))
                answer = None if words is None else self._execute(
                    int.from_bytes(tx_data[:2], "big"), words)
                if answer is None:
                    return STATUS_NACK, "command not acknowledged", b""
                self._answer = answer
            if not rx_length:
                return STATUS_OK, None, b""
            rx = bytearray(with_crc(self._answer)[:rx_length].ljust(rx_length, b"\xff"))
            if self._faults.take("crc") and len(rx) >= 3:
                rx[2] ^= 0x5A
            return STATUS_OK, None, bytes(rx)

    def _execute(self, command: int, data: bytes) -> bytes | None:
        """The bytes the sensor offers for reading after ``command``, ``None`` for a NACK."""
        m = self.model
        if m.mode == SLEEP:
            if command == 0x1103 and self._interface_awake:
                m.mode = IDLE
                return b""
            self._interface_awake = True  # the first wake-up is NACKed but wakes the interface
            return None
        if command == 0x0010:
            fmt = int.from_bytes(data[:2], "big") if len(data) == 2 else None
            if fmt not in (FLOAT_FORMAT, UINT16_FORMAT):
                return None
            return b"" if m.start(uint16=fmt == UINT16_FORMAT) else None
        if command == 0x0104:
            return b"" if m.stop() else None
        if command == 0x0202:
            return struct.pack(">H", m.data_ready())
        if command == 0x0300:
            if m.mode != MEASURING:
                return None
            values = m.take_reading() or m.last_values  # no new data: the previous reading
            return m.pack_values(values) if values is not None else b""
        if command == 0x1001:
            if not m.sleep():
                return None
            self._interface_awake = False
            return b""
        if command == 0x1103:
            return b""
        if command == 0x5607:
            return b"" if m.clean() else None
        if command == 0x8004:
            if len(data) == 4:
                m.auto_clean_interval_s = struct.unpack(">I", data)[0]
                return b""
            return struct.pack(">I", m.auto_clean_interval_s)
        fixed = {0xD002: PRODUCT_TYPE.encode(),
                 0xD033: m.serial.encode()[:31].ljust(32, b"\0"),
                 0xD100: bytes(m.firmware),
                 0xD206: struct.pack(">I", m.status_register)}
        if command in fixed:
            return fixed[command]
        if command == 0xD210:
            m.read_status(clear=True)
            return b""
        if command == 0xD304:
            m.power_on()
            return b""
        return None  # an unknown command is not acknowledged
