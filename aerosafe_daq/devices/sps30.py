"""Sensirion SPS30 particle sensors: ``sps30-uart`` (SHDLC) and ``sps30-i2c`` drivers.

Both sit on Sensirion's own drivers (``sensirion-uart-sps30`` over ``ShdlcSerialPort``,
``sensirion-i2c-sps30`` over an I2C transceiver) and keep the :class:`ParticleSensor`
contract: ``connect()`` identifies the unit and starts measuring in float format, ``read()``
returns the newest reading or ``None`` when the sensor has none new, stamped on the clock the
driver was given, with the device status register. A garbled or missing answer is retried
:data:`ATTEMPTS` times, then raised as a typed error naming the port. A sensor that went away
(USB unplugged) is reopened by the next ``read()``; the unit on the port must be the same one.

The serial port is opened with pyserial's ``exclusive=True`` (an advisory ``flock``): a second
program on the same sensor fails at once instead of stealing answers. ``ShdlcSerialPort`` has
no option for it, so the driver sets it on the port's pyserial object before opening.
"""

from __future__ import annotations

import errno
import logging
import struct
import termios
import threading
from collections.abc import Callable
from contextlib import suppress
from typing import Any

from sensirion_driver_adapters.i2c_adapter.i2c_channel import I2cChannel
from sensirion_driver_adapters.shdlc_adapter.shdlc_channel import ShdlcChannel
from sensirion_i2c_driver import CrcCalculator, I2cConnection, LinuxI2cTransceiver
from sensirion_i2c_driver.errors import I2cChecksumError, I2cError, I2cNackError, I2cTimeoutError
from sensirion_i2c_sps30.commands import OutputFormat as I2cOutputFormat
from sensirion_i2c_sps30.device import Sps30Device as I2cSps30Device
from sensirion_shdlc_driver import ShdlcSerialPort
from sensirion_shdlc_driver.errors import ShdlcDeviceError, ShdlcResponseError, ShdlcTimeoutError
from sensirion_uart_sps30.commands import OutputFormat as UartOutputFormat
from sensirion_uart_sps30.device import Sps30Device as UartSps30Device

from .base import (
    DeviceBase,
    DeviceError,
    DeviceInfo,
    DeviceNotConnectedError,
    DeviceTimeoutError,
    PmSample,
)
from .registry import DeviceContext

log = logging.getLogger(__name__)

ATTEMPTS = 3
"""Tries per command before a garbled line or a silent sensor becomes an error."""
PRODUCT_TYPE = "00080000"
NOT_ALLOWED = 0x43
ERROR_MEANINGS = {
    0x01: "wrong data length for this command",
    0x02: "unknown command",
    0x03: "no access right for this command",
    0x04: "illegal command parameter or parameter out of range",
    0x28: "internal function argument out of range",
    NOT_ALLOWED: "command not allowed in the current state",
}
STATUS_FAN_SPEED = 1 << 21
STATUS_LASER = 1 << 5
STATUS_FAN = 1 << 4
STATUS_BITS = {
    STATUS_FAN_SPEED: "fan speed out of range",
    STATUS_LASER: "laser failure",
    STATUS_FAN: "fan failure (fan stopped or blocked)",
}
STATUS_ERROR_MASK = STATUS_FAN_SPEED | STATUS_LASER | STATUS_FAN


def status_faults(status: int) -> list[str]:
    """What the set bits of an SPS30 device status register mean, highest bit first."""
    return [meaning for bit, meaning in STATUS_BITS.items() if status & bit]


class _LinkLost(DeviceNotConnectedError):
    """The port or bus itself failed (unplugged): reopen before the next command."""


class _Sps30(DeviceBase):
    """What both interfaces share: identify, start, read with status, recover."""

    where = ""

    def __init__(self, role: str, context: DeviceContext):
        super().__init__(role)
        self.clock = context.clock
        self.serial = self.firmware = self.product = ""
        self.detail: dict[str, Any] = {}
        self.last_status = 0
        self._status_supported = True
        self._lost = False
        self._dev: Any = None
        self._lock = threading.RLock()

    # ---- the interface's part ----------------------------------------------------------------
    def _open_link(self) -> None:
        raise NotImplementedError

    def _close_link(self) -> None:
        raise NotImplementedError

    def _call(self, what: str, fn: Callable[..., Any], *args: Any) -> Any:
        raise NotImplementedError

    def _identify(self) -> tuple[str, str, str]:
        """Product type, serial number, firmware version."""
        raise NotImplementedError

    def _start(self) -> None:
        raise NotImplementedError

    def _read_values(self) -> tuple | None:
        raise NotImplementedError

    def _read_status(self) -> int:
        raise NotImplementedError

    # ---- the contract ------------------------------------------------------------------------
    def connect(self) -> None:
        """Open the port, read product, serial and firmware, start measuring (float)."""
        with self._lock:
            if self.connected:
                return
            self._open_link()
            try:
                self._initialise()
            except BaseException:
                self._close_link()
                raise
            self._lost = False
            self.connected = True

    def read(self) -> PmSample | None:
        """The newest reading, or ``None`` when the sensor has made none since the last one."""
        self._require()
        with self._lock:
            for attempt in range(2):
                if self._lost:
                    self._recover()
                try:
                    return self._sample()
                except _LinkLost:
                    if attempt:
                        raise
        return None

    def clean(self) -> None:
        """Start fan cleaning: about 10 s at full fan speed, readings invalid meanwhile."""
        self._require()
        with self._lock:
            if self._lost:
                self._recover()
            self._call("fan cleaning", self._dev.start_fan_cleaning)

    def close(self) -> None:
        """Stop measuring and release the port; never raises, even when it is gone."""
        with self._lock:
            if self._dev is not None and not self._lost:
                try:
                    self._dev.stop_measurement()
                except Exception as exc:  # noqa: BLE001 - closing must not fail on a dead line
                    log.debug("%s: stop on close failed: %s", self.where, exc)
            self._close_link()
            self.connected = False

    def describe(self) -> DeviceInfo:
        return DeviceInfo(self.driver, self.role, serial=self.serial, firmware=self.firmware,
                          product=self.product, detail=dict(self.detail))

    # ---- shared steps ------------------------------------------------------------------------
    def _initialise(self) -> None:
        product, serial, firmware = self._identify()
        if not product.startswith(PRODUCT_TYPE[:4]):
            raise DeviceError(f"the device on {self.where} reports product type {product!r}, "
                              f"not an SPS30 ({PRODUCT_TYPE}): check the profile", role=self.role)
        if self.serial and serial != self.serial:
            raise DeviceError(f"{self.where} now has SPS30 {serial}, not {self.serial}: a "
                              "different sensor was plugged in; put it back or reconnect",
                              role=self.role)
        self.product, self.serial, self.firmware = product, serial, firmware
        self._start()

    def _recover(self) -> None:
        self._close_link()
        self._lost = True
        self._open_link()  # DeviceNotConnectedError while the sensor is still away
        self._initialise()
        self._lost = False
        log.info("%s: SPS30 %s reconnected", self.where, self.serial)

    def _sample(self) -> PmSample | None:
        values = self._read_values()
        if values is None:
            return None
        host_ns = self.clock.monotonic_ns()
        return PmSample.from_values(values, host_ns, self._status())

    def _status(self) -> int:
        if not self._status_supported:
            return 0
        try:
            status = self._read_status()
        except DeviceError as exc:
            if exc.code is None:
                raise
            if exc.code in (0x01, 0x02):  # firmware before 2.2 has no status register
                self._status_supported = False
            return self.last_status
        appeared = status & ~self.last_status
        if appeared & STATUS_ERROR_MASK:
            log.warning("%s: SPS30 %s reports %s", self.where, self.serial,
                        ", ".join(status_faults(appeared)))
        self.last_status = status
        return status

    def _lost_error(self, what: str, exc: BaseException) -> _LinkLost:
        self._lost = True
        return _LinkLost(f"SPS30 on {self.where} went away during {what} ({exc}): check the "
                         "cable; the next read tries to reopen it", role=self.role)


class Sps30Uart(_Sps30):
    """An SPS30 on a serial port (USB-UART adapter), SHDLC at ``settings.baudrate``."""

    driver = "sps30-uart"

    def __init__(self, role: str, settings: Any, context: DeviceContext):
        super().__init__(role, context)
        self.port, self.baudrate, self.address = settings.port, settings.baudrate, \
            settings.address
        self.where = f"port {self.port}"
        self._port: Any = None

    def _open_link(self) -> None:
        self._port = open_port(self.port, self.baudrate, self.role)
        self._dev = UartSps30Device(ShdlcChannel(self._port, shdlc_address=self.address))

    def _close_link(self) -> None:
        if self._port is not None:
            try:
                self._port.close()
            except (OSError, termios.error) as exc:
                log.debug("%s: close failed: %s", self.where, exc)
        self._port = self._dev = None

    def _call(self, what: str, fn: Callable[..., Any], *args: Any) -> Any:
        garbled = ""
        for _ in range(ATTEMPTS):
            try:
                return fn(*args)
            except ShdlcDeviceError as exc:
                code = exc.error_code
                raise DeviceError(f"SPS30 on {self.where} refused {what}", role=self.role,
                                  code=code, meaning=ERROR_MEANINGS.get(code, "unknown error")
                                  ) from None
            except ShdlcTimeoutError:
                garbled = ""
            except ShdlcResponseError as exc:
                garbled = str(exc).rpartition(": ")[2]
            except (OSError, termios.error) as exc:  # pyserial's errors are OSErrors
                raise self._lost_error(what, exc) from None
        if garbled:
            raise DeviceError(f"SPS30 on {self.where}: {what} got {ATTEMPTS} garbled answers "
                              f"(last: {garbled}): check the cable and that nothing else uses "
                              "the port", role=self.role)
        raise DeviceTimeoutError(f"SPS30 on {self.where} did not answer {what} ({ATTEMPTS} "
                                 "tries): check its power and the TX/RX wiring", role=self.role)

    def _identify(self) -> tuple[str, str, str]:
        product = self._call("read product type", self._dev.read_product_type)
        serial = self._call("read serial number", self._dev.read_serial_number)
        version = self._call("read version", self._dev.read_version)
        self.detail = {"port": self.port, "hardware": str(version[3]),
                       "shdlc": f"{version[5]}.{version[6]}"}
        return product, serial, f"{version[0]}.{version[1]}"

    def _start(self) -> None:
        start = self._dev.start_measurement
        try:
            self._call("start measurement", start, UartOutputFormat.OUTPUT_FORMAT_FLOAT)
        except DeviceError as exc:
            if exc.code != NOT_ALLOWED:
                raise
            try:  # still measuring from an earlier run: stop, then start afresh
                self._call("stop measurement", self._dev.stop_measurement)
            except DeviceError:
                raise exc from None
            self._call("start measurement", start, UartOutputFormat.OUTPUT_FORMAT_FLOAT)

    def _read_values(self) -> tuple | None:
        def read_float() -> tuple | None:
            try:
                return self._dev.read_measurement_values_float()
            except struct.error:  # the driver's way of saying "empty answer: no new data"
                return None
        try:
            return self._call("read values", read_float)
        except DeviceError as exc:
            if exc.code != NOT_ALLOWED:
                raise
        log.warning("%s: SPS30 %s is not measuring (reset or brown-out?): restarting",
                    self.where, self.serial)
        self._start()
        return None

    def _read_status(self) -> int:
        return self._call("read status register", self._dev.read_device_status_register,
                          False)[0]


def open_port(port: str, baudrate: int, role: str = "",
              additional_response_time_s: float = 0.1) -> Any:
    """An open, exclusively locked ``ShdlcSerialPort``, or DeviceNotConnectedError saying why."""
    shdlc = ShdlcSerialPort(port=port, baudrate=baudrate, do_open=False,
                            additional_response_time=additional_response_time_s)
    shdlc._serial.exclusive = True  # ShdlcSerialPort has no option for pyserial's flock
    try:
        shdlc.open()
    except OSError as exc:  # serial.SerialException is an OSError
        if exc.errno in (errno.EAGAIN, errno.EWOULDBLOCK) or "lock" in str(exc):
            raise DeviceNotConnectedError(f"SPS30 port {port} is in use by another program: "
                                          "stop it (another aerosafe run, a serial monitor) "
                                          "and retry", role=role) from None
        reason = exc.strerror or str(exc)
        raise DeviceNotConnectedError(f"SPS30 port {port} cannot be opened ({reason}): plug "
                                      "the sensor in or fix the profile's port (ls -l "
                                      "/dev/serial/by-id/)", role=role) from None
    return shdlc


def probe_product(port: str, timeout_s: float = 0.5) -> tuple[str, str]:
    """Product type and serial number of an SPS30 answering on ``port``, without starting it.
    Raises whatever the port or the sensor raise when nothing answers."""
    shdlc = open_port(port, 115200, additional_response_time_s=max(0.0, timeout_s - 0.05))
    try:
        device = UartSps30Device(ShdlcChannel(shdlc))
        return device.read_product_type(), device.read_serial_number()
    finally:
        shdlc.close()


class Sps30I2c(_Sps30):
    """An SPS30 on an I2C bus (Linux ``/dev/i2c-N``). ``transceiver`` replaces the bus (an
    emulator in tests); the driver never closes a transceiver it was given."""

    driver = "sps30-i2c"

    def __init__(self, role: str, settings: Any, context: DeviceContext,
                 transceiver: Any = None):
        super().__init__(role, context)
        self.bus, self.address = settings.bus, settings.address
        self.where = f"I2C {self.bus} address 0x{self.address:02x}"
        self._given = transceiver
        self._transceiver: Any = None

    def _open_link(self) -> None:
        if self._given is not None:
            self._transceiver = self._given
        else:
            try:
                self._transceiver = LinuxI2cTransceiver(self.bus)
            except OSError as exc:
                raise DeviceNotConnectedError(f"I2C bus {self.bus} cannot be opened "
                                              f"({exc.strerror}): enable I2C and check the "
                                              "profile's bus", role=self.role) from None
        channel = I2cChannel(I2cConnection(self._transceiver), slave_address=self.address,
                             crc=CrcCalculator(8, 0x31, 0xFF, 0x00))
        self._dev = I2cSps30Device(channel)

    def _close_link(self) -> None:
        if self._transceiver is not None and self._transceiver is not self._given:
            try:
                self._transceiver.close()
            except (OSError, TypeError) as exc:
                log.debug("%s: close failed: %s", self.where, exc)
        self._transceiver = self._dev = None

    def _call(self, what: str, fn: Callable[..., Any], *args: Any) -> Any:
        failure = ""
        for _ in range(ATTEMPTS):
            try:
                return fn(*args)
            except I2cNackError:
                failure = "nack"
            except I2cChecksumError:
                failure = "checksum"
            except I2cTimeoutError:
                failure = "timeout"
            except I2cError as exc:
                failure = str(exc)
            except OSError as exc:  # the bus itself went away
                raise self._lost_error(what, exc) from None
        if failure == "nack":
            self._lost = True
            raise DeviceNotConnectedError(f"SPS30 on {self.where} does not acknowledge {what} "
                                          f"({ATTEMPTS} tries): check its power, SDA/SCL and "
                                          "the SEL pin (to GND for I2C)", role=self.role)
        if failure == "timeout":
            raise DeviceTimeoutError(f"SPS30 on {self.where} did not answer {what} "
                                     f"({ATTEMPTS} tries): check the wiring", role=self.role)
        raise DeviceError(f"SPS30 on {self.where}: {what} failed {ATTEMPTS} times ({failure}): "
                          "check the wiring and pull-ups, keep the cable short", role=self.role)

    def _identify(self) -> tuple[str, str, str]:
        product = self._call("read product type", self._dev.read_product_type)
        serial = self._call("read serial number", self._dev.read_serial_number)
        major, minor = self._call("read firmware version", self._dev.read_firmware_version)
        self.detail = {"bus": self.bus, "address": self.address}
        return product, serial, f"{major}.{minor}"

    def _start(self) -> None:
        # I2C has no error codes: a start while still measuring is refused with a NACK, so
        # stop first (a stop while idle is refused just as harmlessly).
        with suppress(I2cError):
            self._dev.stop_measurement()
        self._call("start measurement", self._dev.start_measurement,
                   I2cOutputFormat.OUTPUT_FORMAT_FLOAT)

    def _read_values(self) -> tuple | None:
        if not self._call("read data-ready flag", self._dev.read_data_ready_flag):
            return None
        return self._call("read values", self._dev.read_measurement_values_float)

    def _read_status(self) -> int:
        return self._call("read status register", self._dev.read_device_status_register)
