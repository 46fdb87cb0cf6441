"""The device profile: which driver plays each role of the testbed, with its settings.

Roles: ``sensors.<id>`` (``"*"`` stands for every testbed sensor not named), ``cougher.rover``,
``cougher.fog``, ``cougher.compressor``, ``purifier.rover``, ``purifier.fan``, ``ac``,
``microphone``. Each entry is picked by its ``driver`` key; every driver has its own settings
model, so a typo in a port name is caught here, before anything moves. Secrets never live in a
profile: the VeSync credentials, the broker's login, the node key and the rover agent's token
come from environment variables or from files it names (their paths only).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Annotated, Any, Literal
from urllib.parse import urlsplit

from pydantic import Field, PositiveInt, field_validator, model_validator

from ..catalog import PURIFIERS, PurifierModel
from ..errors import Problem
from .fields import Duration, Flow, Model, PositiveDuration, Speed
from .source import Source
from .testbed import Testbed

ALL_SENSORS = "*"
DEFAULT_ROVER_SPEED = "0.2 m/s"
BROKER_PORTS = {"mqtt": 1883, "mqtts": 8883}


def role_kind(role: str) -> str | None:
    """``sensors.pm-11`` -> ``sensor``, ``cougher.fog`` -> ``relay``, ...; None for no role."""
    if role.startswith("sensors."):
        return "sensor"
    if role in ("cougher.fog", "cougher.compressor"):
        return "relay"
    if role in ("cougher.rover", "purifier.rover"):
        return "rover"
    if role == "purifier.fan":
        return "purifier"
    if role in ("ac", "microphone"):
        return role
    return None


def split_broker_url(url: str, username_env: str = "AEROSAFE_MQTT_USERNAME",
                     password_env: str = "AEROSAFE_MQTT_PASSWORD") -> tuple[str, str, int]:
    """``mqtt://HOST[:PORT]`` or ``mqtts://HOST[:PORT]`` -> (scheme, host, port); ValueError
    saying what is wrong otherwise. A user name or password in the URL is refused: it would
    end up in session files (they come from the environment variables named)."""
    parts = urlsplit(url)
    if parts.scheme not in BROKER_PORTS or not parts.hostname:
        raise ValueError(f"broker {url!r}: write mqtt://HOST:PORT (or mqtts:// for TLS)")
    if parts.username or parts.password:
        raise ValueError(f"broker {url!r}: credentials never go in the URL; set "
                         f"{username_env} and {password_env}")
    if parts.path not in ("", "/"):
        raise ValueError(f"broker {url!r}: no path after HOST:PORT")
    try:
        port = parts.port
    except ValueError:
        port = 0
    if port == 0:
        raise ValueError(f"broker {url!r}: the port is not a number from 1 to 65535")
    return parts.scheme, parts.hostname, port or BROKER_PORTS[parts.scheme]


class TwinSettings(Model):
    """What a sim entry may say about the simulated testbed; the twin takes one of each from
    all the profile's sim entries."""

    calibration: str | None = None
    """A twin calibration file (``aerosafe sim calibrate``)."""
    variability: str | dict[str, float] | None = None
    """Run-to-run spread: ``testbed`` (a real testbed's), ``none``, or a mapping of
    ``release_log_sd``, ``mixing_log_sd``, ``removal_log_sd``, ``heading_sd_deg``,
    ``position_sd_m`` (docs/simulation.md, Run-to-run spread)."""

    @field_validator("variability")
    @classmethod
    def _known_spread(cls, value: Any) -> Any:
        from ..sim.twin import variability_from

        variability_from(value)  # a CalibrationError is a ValueError: reported where written
        return value


class SensorSettings(Model):
    silent_limit: PositiveDuration = "10 s"
    """Longest gap between readings before the engine pauses the run."""


class SimSensor(SensorSettings, TwinSettings):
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


class SimRelay(RelaySettings, TwinSettings):
    driver: Literal["sim"]


class HardwareRelay(RelaySettings):
    """What the relay drivers on real hardware share."""

    guard: bool = Field(True, exclude=True)
    """Open the relay in the relay guard, a child process of the run that switches every relay
    off when the run dies, kill -9 included (docs/running.md). ``false`` opens it in the run's
    own process, as before the guard: relays on one LCUS board must then all say ``false``.
    How the relay is driven, not what the experiment is: left out of the protocol hash (a
    session resumes either way) and of ``session.json``."""


class LcusRelay(HardwareRelay):
    driver: Literal["relay-lcus"]
    port: str
    channel: Annotated[int, Field(ge=1, le=8)] = 1
    baudrate: PositiveInt = 9600


class GpioRelay(HardwareRelay):
    driver: Literal["relay-gpio"]
    pin: int | str
    """BCM number (17) or a gpiozero pin name ("GPIO17", "BOARD11")."""
    active_high: bool = False
    """Most relay modules switch on a low level."""


class SimRover(TwinSettings):
    driver: Literal["sim"]
    speed: Speed = DEFAULT_ROVER_SPEED


class AgentRover(Model):
    driver: Literal["rover-agent"]
    address: str
    """``host:port`` of ``aerosafe agent`` on the rover, or ``serial:/dev/ttyUSB0``."""
    speed: Speed = DEFAULT_ROVER_SPEED
    """Used for the duration estimate; the rover reports its own motion."""
    timeout: PositiveDuration = "60 s"
    token_file: str | None = Field(None, exclude=True)
    """The engine host's copy of the agent's token file (mode 600), relative to the profile or
    ``~/...``; wins over ``AEROSAFE_AGENT_TOKEN_FILE``/``AEROSAFE_AGENT_TOKEN``. Where a
    secret is, not what the experiment is: left out of the protocol hash and of
    ``session.json``, as ``guard`` is."""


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


class SimPurifier(PurifierSettings, TwinSettings):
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


class SimAc(TwinSettings):
    driver: Literal["sim"]


class SimMicrophone(TwinSettings):
    driver: Literal["sim"]


class SoundDeviceMicrophone(Model):
    driver: Literal["sounddevice"]
    device: str | int | None = None
    """PortAudio device name or index; the system default when unset."""
    channels: PositiveInt = 4
    samplerate: PositiveInt = 16000
    block: PositiveDuration = "0.1 s"
    latency: Duration = "0.1 s"


class NodeSettings(Model):
    """A device served by ``aerosafe node`` on another host, through the profile's broker."""

    driver: Literal["node"]
    node: Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")]
    """The node's ``--name``."""
    device: str
    """The role as the node's own profile names it (``sensors.pm-11``, ``cougher.fog``)."""
    timeout: PositiveDuration = "5 s"
    """How long a command waits for the node's answer (a goto: its own timeout on top)."""
    online: PositiveDuration = "10 s"
    """How long opening the device waits for the node to be online."""


class NodeSensor(NodeSettings, SensorSettings):
    pass


class NodeRelay(NodeSettings):
    pass


class NodeRover(NodeSettings):
    speed: Speed = DEFAULT_ROVER_SPEED
    """Used for the duration estimate; the rover reports its own motion."""
    goto_timeout: PositiveDuration = "60 s"


class NodePurifier(NodeSettings, PurifierSettings):
    pass


class NodeAc(NodeSettings):
    pass


class BrokerSettings(Model):
    """The MQTT broker that remote devices (``driver: node``) are reached through.

    A bare string is the URL. The user name and password come from the environment
    variables named here, never from the profile."""

    url: Annotated[str, Field(pattern=r"^mqtts?://")]
    """``mqtt://HOST:PORT``, or ``mqtts://HOST:PORT`` for TLS."""
    username_env: str = "AEROSAFE_MQTT_USERNAME"
    password_env: str = "AEROSAFE_MQTT_PASSWORD"
    ca_certs: str | None = None
    """CA bundle that signed the broker's certificate (TLS); the system's when unset."""
    certfile: str | None = None
    keyfile: str | None = None
    tls_insecure: bool = False
    """Accept a certificate for another host name (a test rig only)."""
    keepalive: PositiveDuration = "2 s"
    """The broker declares a silent client gone after 1.5 times this."""
    node_wait: PositiveDuration = "10 min"
    """How long a run paused by a node that went offline waits for it to come back (then it
    resumes by itself) before the operator is asked."""
    key_file: str | None = Field(None, exclude=True)
    """File of the lab's node key (mode 600), relative to the profile or ``~/...``; wins over
    ``AEROSAFE_NODE_KEY_FILE``/``AEROSAFE_NODE_KEY``. Where a secret is, not what the
    experiment is: left out of the protocol hash and of ``session.json``, as ``guard`` is."""

    @model_validator(mode="after")
    def _url(self) -> BrokerSettings:
        split_broker_url(self.url, self.username_env, self.password_env)
        return self

    @model_validator(mode="before")
    @classmethod
    def _url_alone(cls, data: Any) -> Any:
        if isinstance(data, str):
            return {"url": data}
        if isinstance(data, dict) and ({"password", "username"} & set(data)):
            raise ValueError("credentials never go in a profile: set the environment "
                             "variables named by username_env/password_env")
        return data


def _by_driver(union: Any) -> Any:
    return Annotated[union, Field(discriminator="driver")]


SensorEntry = _by_driver(SimSensor | Sps30Uart | Sps30I2c | NodeSensor)
RelayEntry = _by_driver(SimRelay | LcusRelay | GpioRelay | NodeRelay)
RoverEntry = _by_driver(SimRover | AgentRover | NodeRover)
PurifierEntry = _by_driver(SimPurifier | VesyncPurifier | NodePurifier)
AcEntry = _by_driver(SimAc | ManualAc | LcusRelay | GpioRelay | NodeAc)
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
    broker: BrokerSettings | None = None
    """The MQTT broker of the profile's ``driver: node`` devices (``aerosafe node``)."""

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


def check_profile(profile: DeviceProfile, source: Source, testbed: Testbed | None,
                  environ: Mapping[str, str] | None = None) -> list[Problem]:
    """Sensors the profile names must exist on the testbed; a ``driver: node`` entry must name
    a device of its own kind, and the profile a broker; the node key and the rover agents'
    token must be named by the profile or by ``environ`` (the process's environment when
    None): the run reads them from there."""
    env = os.environ if environ is None else environ
    problems = _check_nodes(profile, source) + _check_secrets(profile, source, env)
    if testbed is None:
        return problems
    ids = {s.id for s in testbed.sensors}
    for name in profile.sensors:
        if name != ALL_SENSORS and name not in ids:
            problems.append(source.problem(
                ("sensors", name), f"sensor {name!r} is not on testbed {testbed.name!r} "
                f"(its sensors: {', '.join(sorted(ids))})", key=True))
    return problems


def _entries(profile: DeviceProfile) -> list[tuple[tuple[str, ...], str, Any]]:
    """(path in the file, role, entry) of every entry of the profile."""
    out = [(("sensors", k), f"sensors.{k}", v) for k, v in profile.sensors.items()]
    for group in ("cougher", "purifier"):
        roles = getattr(profile, group)
        for name in type(roles).model_fields:
            entry = getattr(roles, name)
            if entry is not None:
                out.append(((group, name), f"{group}.{name}", entry))
    out += [((r,), r, getattr(profile, r)) for r in ("ac", "microphone")
            if getattr(profile, r) is not None]
    return out


def _check_nodes(profile: DeviceProfile, source: Source) -> list[Problem]:
    problems = []
    remote = [(path, role, e) for path, role, e in _entries(profile) if e.driver == "node"]
    if remote and profile.broker is None:
        problems.append(source.problem(remote[0][0], "a driver: node device needs the "
                                       "broker its node is on: add broker: mqtt://HOST:PORT "
                                       "at the top of the profile"))
    for path, role, entry in remote:
        if role == "sensors.*":
            problems.append(source.problem(path, 'sensors "*" cannot be one node device (every '
                                           "sensor would share its readings): name each "
                                           "remote sensor, e.g. pm-11: {driver: node, node: "
                                           "NAME, device: sensors.pm-11}", key=True))
            continue
        mine, theirs = role_kind(role), role_kind(entry.device)
        if theirs != mine:
            what = "no role of a node" if theirs is None else f"a {theirs}"
            problems.append(source.problem((*path, "device"), f"{role} is a {mine}, but "
                                           f"device {entry.device!r} is {what} (write the role "
                                           "as the node's profile names it, e.g. "
                                           "sensors.pm-11 or cougher.fog)"))
    return problems


def _check_secrets(profile: DeviceProfile, source: Source, environ: Mapping[str, str]
                   ) -> list[Problem]:
    """A profile with ``driver: node`` devices names its node key file (``broker: {key_file:
    ...}``) unless ``environ`` gives the key; each ``rover-agent`` entry its token file
    likewise. Only where the secret is found is checked: the file is read when the device
    opens, and never shown."""
    from ..agent import TOKEN_ENV, TOKEN_FILE_ENV
    from ..remote.wire import KEY_ENV, KEY_FILE_ENV

    problems = []
    entries = _entries(profile)
    broker = profile.broker
    if (broker is not None and broker.key_file is None and not environ.get(KEY_FILE_ENV)
            and not environ.get(KEY_ENV) and any(e.driver == "node" for _, _, e in entries)):
        problems.append(source.problem(
            ("broker",), "driver: node devices need the lab's node key: add key_file: "
            "~/.config/aerosafe/node.key to broker: (a file of mode 600, the same on every "
            f"host), or set {KEY_FILE_ENV} (docs/multi-host.md, The node key)", key=True))
    if not environ.get(TOKEN_FILE_ENV) and not environ.get(TOKEN_ENV):
        for path, role, entry in entries:
            if entry.driver == "rover-agent" and entry.token_file is None:
                problems.append(source.problem(
                    path, f"{role}: the rover agent takes only requests with its token: add "
                    "token_file: ~/.config/aerosafe/agent-token (this host's copy of the "
                    f"agent's, mode 600), or set {TOKEN_FILE_ENV} (docs/agent-protocol.md)",
                    key=True))
    return problems
