"""The value types every layer shares: a PM reading, a pose, a block of audio, a device's identity.

They sit at the bottom of the package (they import nothing of ours), so that devices, the
engine, recording, residence and the viewer speak the same types without importing each
other. Drivers produce them (:mod:`aerosafe_daq.devices`), the recorder writes them, the
readers and analyses read their fields back by the names in :data:`PM_FIELDS`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

__all__ = ["PM_FIELDS", "AudioBlock", "DeviceInfo", "PmSample", "Pose", "PurifierStatus"]

PM_FIELDS = ("pm1_0", "pm2_5", "pm4_0", "pm10", "nc0_5", "nc1_0", "nc2_5", "nc4_0", "nc10",
             "typical_size")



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
