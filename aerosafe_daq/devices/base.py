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
from dataclasses import asdict, dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..errors import AerosafeError

PM_FIELDS = ("pm1_0", "pm2_5", "pm4_0", "pm10", "nc0_5", "nc1_0", "nc2_5", "nc4_0", "nc10",
             "typical_size")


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


@dataclass(frozen=True)
class PmSample:
    """One SPS30 reading: mass (ug/m3), number (#/cm3), typical size (um)."""

    pm1_0: float
    pm2_5: float
    pm4_0: float
    pm10: float
    nc0_5: float
    nc1_0: float
    nc2_5: float
    nc4_0: float
    nc10: float
    typical_size: float
    host_ns: int
    """The host clock's ``monotonic_ns()`` when the reading arrived."""
    status: int = 0
    """The sensor's device status register (SPS30: bit 21 fan speed, 5 laser, 4 fan)."""

    @classmethod
    def from_values(cls, values: dict[str, float] | tuple, host_ns: int,
                    status: int = 0) -> PmSample:
        if isinstance(values, dict):
            return cls(**{k: float(values[k]) for k in PM_FIELDS}, host_ns=host_ns,
                       status=status)
        return cls(*(float(v) for v in values), host_ns=host_ns, status=status)

    def values(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in PM_FIELDS}


@dataclass(frozen=True)
class DeviceInfo:
    """What ``describe()`` returns: enough to say in a recording which unit this was."""

    driver: str
    role: str
    serial: str = ""
    firmware: str = ""
    product: str = ""
    detail: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class Pose:
    cell: tuple[int, int]
    heading: str
    moving: bool = False
    x_m: float | None = None
    y_m: float | None = None


@dataclass(frozen=True)
class PurifierStatus:
    power: bool
    fan: int | None
    mode: str = "manual"
    filter_life: int | None = None
    """Per cent, as the purifier reports it."""


@dataclass(frozen=True)
class AudioBlock:
    """A block of interleaved int16 frames, shape ``(frames, channels)``."""

    frames: np.ndarray
    adc_ns: int
    """Host monotonic time of the block's first frame at the converter."""
    first_frame: int
    """Index of the first frame since the stream started (gaps show as jumps)."""
    overflow: bool = False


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
