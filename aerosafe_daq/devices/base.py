"""One small typed interface per kind of device, whatever drives it (real, emulated, sim).

Every device is a context manager with ``connect()``, ``close()`` and ``describe()``.
Nothing below the engine knows whether a device is real: the engine talks to these
protocols only. Rules every driver keeps:

- readings carry the host's monotonic time of the reading (``host_ns``, from the clock the
  driver was given) and the device's own status;
- a relay is off after ``close()``, however the program ends; the fog relay is never on for
  longer than its watchdog allows;
- waits have a timeout; a device that does not answer raises :class:`DeviceTimeoutError`;
- drivers never ask the operator themselves (no ``input()``): a manual device calls the
  :class:`Operator` it was given, which the engine or CLI provides.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol, runtime_checkable

from ..datatypes import PM_FIELDS, AudioBlock, DeviceInfo, PmSample, Pose, PurifierStatus
from ..errors import AerosafeError

__all__ = [  # the value types are re-exported: drivers written against this module keep working
    "PM_FIELDS", "Ac", "AudioBlock", "Device", "DeviceBase", "DeviceError", "DeviceInfo",
    "DeviceNotConnectedError", "DeviceTimeoutError", "Microphone", "Operator", "ParticleSensor",
    "PmSample", "Pose", "Purifier", "PurifierStatus", "Relay", "Rover",
]


class DeviceError(AerosafeError, RuntimeError):
    """A device failed. ``code`` and ``meaning`` are the device's own, when it gave one."""

    def __init__(self, message: str, *, role: str = "", code: int | str | None = None,
                 meaning: str = ""):
        self.role, self.code, self.meaning = role, code, meaning
        where = f"{role}: " if role else ""
        if code is None:
            detail = ""
        elif isinstance(code, int):
            detail = f" (device code 0x{code:02x}: {meaning})"
        else:
            detail = f" (code {code}{': ' + meaning if meaning else ''})"
        super().__init__(f"{where}{message}{detail}")


class DeviceNotConnectedError(DeviceError, ConnectionError):
    """The device is not there, or went away; the message says what to check."""


class DeviceTimeoutError(DeviceError, TimeoutError):
    """The device did not answer in time."""


class Operator(Protocol):
    """Someone who can do by hand what a device cannot (set the AC, move furniture)."""

    def confirm(self, message: str) -> None:
        """Show ``message`` and return once the operator has done it."""


@runtime_checkable
class Device(Protocol):
    def connect(self) -> None: ...

    def close(self) -> None: ...

    def describe(self) -> DeviceInfo: ...

    def __enter__(self) -> Device: ...

    def __exit__(self, *exc: object) -> None: ...


@runtime_checkable
class ParticleSensor(Device, Protocol):
    def read(self) -> PmSample | None:
        """The newest reading, or ``None`` when the sensor has none new yet."""

    def clean(self) -> None:
        """Start fan cleaning (about 10 s of invalid readings)."""


@runtime_checkable
class Relay(Device, Protocol):
    @property
    def state(self) -> bool: ...

    def set(self, on: bool) -> None: ...

    def pulse(self, seconds: float) -> None:
        """On for ``seconds``, then off, whatever happens in between."""


@runtime_checkable
class Rover(Device, Protocol):
    def goto(self, cell: tuple[int, int], heading: str,
             timeout_s: float | None = None) -> Pose: ...

    def pose(self) -> Pose: ...

    def stop(self) -> None: ...

    def ping(self) -> float:
        """Round-trip time in seconds."""


@runtime_checkable
class Purifier(Device, Protocol):
    def set(self, power: bool, fan: int | None = None, mode: str | None = None) -> None: ...

    def status(self) -> PurifierStatus: ...


@runtime_checkable
class Microphone(Device, Protocol):
    samplerate: int
    channels: int

    def start(self, callback: Callable[[AudioBlock], None]) -> None: ...

    def stop(self) -> None: ...


@runtime_checkable
class Ac(Device, Protocol):
    def set(self, power: bool, fan: str | None = None) -> None: ...


class DeviceBase:
    """Shared plumbing: context management and the role name used in errors."""

    driver = ""

    def __init__(self, role: str):
        self.role = role
        self.connected = False

    def connect(self) -> None:
        self.connected = True

    def close(self) -> None:
        self.connected = False

    def describe(self) -> DeviceInfo:
        return DeviceInfo(self.driver, self.role)

    def __enter__(self):
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _require(self) -> None:
        if not self.connected:
            raise DeviceNotConnectedError("not connected: call connect() first", role=self.role)
