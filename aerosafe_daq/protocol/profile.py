"""The device profile: which driver plays each role of the testbed, with its settings.

Roles: ``sensors.<id>`` (``"*"`` stands for every testbed sensor not named), ``cougher.rover``,
``cougher.fog``, ``cougher.compressor``, ``purifier.rover``, ``purifier.fan``, ``ac``,
``microphone``. Each entry is picked by its ``driver`` key; every driver has its own settings
model, so a typo in a port name is caught here, before anything moves. Secrets never live in a
profile: the VeSync credentials come from environment variables or a file it names.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field, PositiveInt, model_validator

from ..catalog import PURIFIERS, PurifierModel
from ..errors import Problem
from .fields import Duration, Flow, Model, PositiveDuration, Speed
from .source import Source
from .testbed import Testbed

ALL_SENSORS = "*"
DEFAULT_ROVER_SPEED = "0.2 m/s"


class SensorSettings(Model):
    silent_limit: PositiveDuration = "10 s"
    """Longest gap between readings before the engine pauses the run."""


class SimSensor(SensorSettings):
    driver: Literal["sim"]


class Sps30Uart(SensorSettings):
    driver: Literal["sps30-uart"]
    port: str
    """Serial device, best a stable name under /dev/serial/by-id/."""
    baudrate: PositiveInt = 115200
    address: Annotated[int, Field(ge=0, le=255)] = 0


class Sps30I2c(SensorSettings):
    driver: Literal["sps30-i2c"]
    bus: str = "/dev/i2c-1"
    address: Annotated[int, Field(ge=0, le=127)] = 0x69


class RelaySettings(Model):
    max_on: PositiveDuration = "30 s"
    """Watchdog: the relay is switched off after this long on, whatever the caller does."""


class SimRelay(RelaySettings):
    driver: Literal["sim"]


class LcusRelay(RelaySettings):
    driver: Literal["relay-lcus"]
    port: str
    channel: Annotated[int, Field(ge=1, le=8)] = 1
    baudrate: PositiveInt = 9600


class GpioRelay(RelaySettings):
    driver: Literal["relay-gpio"]
    pin: int | str
    """BCM number (17) or a gpiozero pin name ("GPIO17", "BOARD11")."""
    active_high: bool = False
    """Most relay modules switch on a low level."""


class SimRover(Model):
    driver: Literal["sim"]
    speed: Speed = DEFAULT_ROVER_SPEED


class AgentRover(Model):
    driver: Literal["rover-agent"]
    address: str
    """``host:port`` of ``aerosafe agent`` on the rover, or ``serial:/dev/ttyUSB0``."""
    speed: Speed = DEFAULT_ROVER_SPEED
    """Used for the duration estimate; the rover reports its own motion."""
    timeout: PositiveDuration = "60 s"


class PurifierSettings(Model):
    model: str = "core-200s"
    cadr: dict[int, Flow] | None = None
    """Override of the catalogue's clean-air delivery rate per fan level."""

    def purifier_model(self) -> PurifierModel:
        known = PURIFIERS[self.model]
        if self.cadr is None:
            return known
        return PurifierModel(known.name, dict(sorted(self.cadr.items())), known.modes)

    @model_validator(mode="after")
    def _known_model(self) -> PurifierSettings:
        if self.model not in PURIFIERS:
            raise ValueError(f"unknown purifier model {self.model!r} "
                             f"(known: {', '.join(PURIFIERS)}); give cadr: per level for others")
        return self


class SimPurifier(PurifierSettings):
    driver: Literal["sim"]


class VesyncPurifier(PurifierSettings):
    driver: Literal["vesync"]
    device_name: str | None = None
    """The name shown in the VeSync app; the first Core purifier on the account if unset."""
    email_env: str = "VESYNC_EMAIL"
    password_env: str = "VESYNC_PASSWORD"
    credentials_file: str | None = None
    """A file of two lines, e-mail then password, readable by the operator only."""
    country_code: str = "US"
    timeout: PositiveDuration = "10 s"
    base_url: Annotated[str, Field(pattern=r"^https?://")] | None = None
    """VeSync API root of a local emulator (``http://127.0.0.1:PORT``); the cloud if unset."""

    @model_validator(mode="before")
    @classmethod
    def _no_secrets(cls, data: Any) -> Any:
        if isinstance(data, dict) and ({"password", "email"} & set(data)):
            raise ValueError("credentials never go in a profile: set the environment variables "
                             "named by email_env/password_env or name a credentials_file")
        return data


class ManualAc(Model):
    driver: Literal["manual"]
    """The operator is asked to set the AC and confirms."""


class SimAc(Model):
    driver: Literal["sim"]


class SimMicrophone(Model):
    driver: Literal["sim"]


class SoundDeviceMicrophone(Model):
    driver: Literal["sounddevice"]
    device: str | int | None = None
    """PortAudio device name or index; the system default when unset."""
    channels: PositiveInt = 4
    samplerate: PositiveInt = 16000
    block: PositiveDuration = "0.1 s"
    latency: Duration = "0.1 s"


def _by_driver(union: Any) -> Any:
    return Annotated[union, Field(discriminator="driver")]


SensorEntry = _by_driver(SimSensor | Sps30Uart | Sps30I2c)
RelayEntry = _by_driver(SimRelay | LcusRelay | GpioRelay)
RoverEntry = _by_driver(SimRover | AgentRover)
PurifierEntry = _by_driver(SimPurifier | VesyncPurifier)
AcEntry = _by_driver(SimAc | ManualAc | LcusRelay | GpioRelay)
MicrophoneEntry = _by_driver(SimMicrophone | SoundDeviceMicrophone)


class CougherRoles(Model):
    rover: RoverEntry | None = None
    fog: RelayEntry | None = None
    """Relay of the fog machine's trigger."""
    compressor: RelayEntry | None = None
    """Relay of the compressor's valve: the cough itself."""


class PurifierRoles(Model):
    rover: RoverEntry | None = None
    fan: PurifierEntry | None = None


class DeviceProfile(Model):
    name: str
    description: str = ""
    sensors: dict[str, SensorEntry] = {}
    cougher: CougherRoles = CougherRoles()
    purifier: PurifierRoles = PurifierRoles()
    ac: AcEntry | None = None
    microphone: MicrophoneEntry | None = None

    def entry(self, role: str) -> Any:
        """The settings of ``role`` (``"cougher.fog"``, ``"sensors.pm-11"``), or ``None``."""
        group, _, name = role.partition(".")
        if group == "sensors":
            return self.sensors.get(name) or self.sensors.get(ALL_SENSORS)
        node: Any = getattr(self, group, None)
        return getattr(node, name, None) if name else node

    def purifier_model(self) -> PurifierModel | None:
        fan = self.purifier.fan
        return fan.purifier_model() if fan is not None else None

    @property
    def all_simulated(self) -> bool:
        entries = [*self.sensors.values(), self.cougher.rover, self.cougher.fog,
                   self.cougher.compressor, self.purifier.rover, self.purifier.fan,
                   self.ac, self.microphone]
        return all(e.driver == "sim" for e in entries if e is not None)


def check_profile(profile: DeviceProfile, source: Source, testbed: Testbed) -> list[Problem]:
    """Sensors the profile names must exist on the testbed."""
    ids = {s.id for s in testbed.sensors}
    problems = []
    for name in profile.sensors:
        if name != ALL_SENSORS and name not in ids:
            problems.append(source.problem(
                ("sensors", name), f"sensor {name!r} is not on testbed {testbed.name!r} "
                f"(its sensors: {', '.join(sorted(ids))})", key=True))
    return problems
