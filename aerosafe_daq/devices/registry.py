"""Drivers by name: the ``driver:`` of a profile entry picks the class that opens the device.

Built-in drivers are imported only when a profile uses them, so a Raspberry Pi without the
``hw`` extra can still run the simulated testbed. Other packages add drivers through the
entry-point group ``aerosafe_daq.drivers``: each entry point is a callable that receives
:func:`register` and calls it for its drivers.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from typing import Any

from ..clock import Clock, RealClock, SimClock
from ..protocol.profile import role_kind
from .base import Device, DeviceError, Operator

ENTRY_POINT_GROUP = "aerosafe_daq.drivers"

BUILTIN: dict[tuple[str, str], str] = {
    ("sensor", "sim"): "aerosafe_daq.devices.sim:SimParticleSensor",
    ("sensor", "sps30-uart"): "aerosafe_daq.devices.sps30:Sps30Uart",
    ("sensor", "sps30-i2c"): "aerosafe_daq.devices.sps30:Sps30I2c",
    ("relay", "sim"): "aerosafe_daq.devices.sim:SimRelay",
    ("relay", "relay-lcus"): "aerosafe_daq.devices.relay:LcusRelay",
    ("relay", "relay-gpio"): "aerosafe_daq.devices.relay:GpioRelay",
    ("rover", "sim"): "aerosafe_daq.devices.sim:SimRover",
    ("rover", "rover-agent"): "aerosafe_daq.devices.rover:AgentRover",
    ("purifier", "sim"): "aerosafe_daq.devices.sim:SimPurifier",
    ("purifier", "vesync"): "aerosafe_daq.devices.vesync:VesyncPurifier",
    ("ac", "sim"): "aerosafe_daq.devices.sim:SimAc",
    ("ac", "manual"): "aerosafe_daq.devices.ac:ManualAc",
    ("ac", "relay-lcus"): "aerosafe_daq.devices.ac:RelayAc",
    ("ac", "relay-gpio"): "aerosafe_daq.devices.ac:RelayAc",
    ("microphone", "sim"): "aerosafe_daq.devices.sim:SimMicrophone",
    ("microphone", "sounddevice"): "aerosafe_daq.devices.microphone:SoundDeviceMicrophone",
    ("sensor", "node"): "aerosafe_daq.remote.client:NodeSensor",
    ("relay", "node"): "aerosafe_daq.remote.client:NodeRelay",
    ("rover", "node"): "aerosafe_daq.remote.client:NodeRover",
    ("purifier", "node"): "aerosafe_daq.remote.client:NodePurifier",
    ("ac", "node"): "aerosafe_daq.remote.client:NodeAc",
}

GUARDED_DRIVERS = ("relay-lcus", "relay-gpio")
"""The relay drivers the relay guard can run."""

Factory = Callable[[str, Any, "DeviceContext"], Device]
_REGISTERED: dict[tuple[str, str], Factory | str] = dict(BUILTIN)
_PLUGINS_LOADED = False


@dataclass
class DeviceContext:
    """What a driver may need besides its own settings."""

    clock: Clock = field(default_factory=RealClock)
    world: Any = None
    """The simulated testbed (``sim.World``) for ``sim`` drivers."""
    operator: Operator | None = None
    environ: Mapping[str, str] = field(default_factory=lambda: dict(os.environ))
    """Where credentials are looked up (environment variables by default)."""
    broker: Any = None
    """The profile's MQTT broker for ``node`` devices: its ``BrokerSettings``, or a
    ``remote.wire.BrokerConfig``."""
    guard: bool = False
    """Open ``relay-lcus`` and ``relay-gpio`` relays (the AC's too) in the relay guard process
    (:mod:`.guard`), which switches them off when this process dies, kill -9 included; an
    entry's ``guard: false`` opens it here all the same. :func:`context_for` (the engine,
    ``aerosafe node``, ``aerosafe devices check``) sets it; a context built by hand (tests,
    scripts) opens relays in-process, where a gpiozero mock pin factory can see them."""


def kind_of(role: str) -> str:
    """``sensors.pm-11`` -> ``sensor``, ``cougher.fog`` -> ``relay``, ..."""
    kind = role_kind(role)
    if kind is None:
        raise DeviceError(f"unknown device role {role!r}")
    return kind


def register(kind: str, driver: str, factory: Factory | str) -> None:
    """Make ``driver`` usable for devices of ``kind`` (a class or ``"module:attr"``)."""
    _REGISTERED[(kind, driver)] = factory


def drivers(kind: str | None = None) -> list[str]:
    _load_plugins()
    return sorted({d for k, d in _REGISTERED if kind is None or k == kind})


def guarded(settings: Any, context: DeviceContext) -> bool:
    """Whether a relay entry is opened in the relay guard process: the context asks for it,
    the driver is one the guard runs, and the entry does not say ``guard: false``."""
    return (context.guard and settings.driver in GUARDED_DRIVERS
            and getattr(settings, "guard", True))


def open_device(role: str, settings: Any, context: DeviceContext) -> Device:
    """Build the device of ``role`` from its profile settings (not yet connected)."""
    _load_plugins()
    kind = kind_of(role)
    factory = _REGISTERED.get((kind, settings.driver))
    if factory is None:
        known = ", ".join(drivers(kind))
        raise DeviceError(f"no {kind} driver {settings.driver!r} (known: {known})", role=role)
    if kind == "relay" and guarded(settings, context):
        from .guard import GuardedRelay

        return GuardedRelay(role, settings, context)
    if isinstance(factory, str):
        module, _, attr = factory.partition(":")
        try:
            factory = getattr(importlib.import_module(module), attr)
        except ImportError as exc:
            raise DeviceError(f"driver {settings.driver!r} needs {exc.name}: install the "
                              "hardware extra, pip install 'aerosafe-daq[hw]'",
                              role=role) from None
    return factory(role, settings, context)


def _load_plugins() -> None:
    global _PLUGINS_LOADED
    if _PLUGINS_LOADED:
        return
    _PLUGINS_LOADED = True
    for entry in entry_points(group=ENTRY_POINT_GROUP):
        entry.load()(register)


def profile_roles(profile: Any, sensor_ids: list[str] | None = None) -> list[tuple[str, Any]]:
    """Every (role, settings) a device profile names, ``sensors."*"`` expanded over
    ``sensor_ids`` (the testbed's) when given."""
    roles: list[tuple[str, Any]] = []
    named = {k: v for k, v in profile.sensors.items() if k != "*"}
    for sensor_id in sensor_ids or []:
        entry = profile.entry(f"sensors.{sensor_id}")
        if entry is not None and sensor_id not in named:
            named[sensor_id] = entry
    roles += [(f"sensors.{k}", v) for k, v in named.items()]
    groups = (("cougher", ("rover", "fog", "compressor")), ("purifier", ("rover", "fan")))
    for group, names in groups:
        for name in names:
            entry = profile.entry(f"{group}.{name}")
            if entry is not None:
                roles.append((f"{group}.{name}", entry))
    for role in ("ac", "microphone"):
        entry = profile.entry(role)
        if entry is not None:
            roles.append((role, entry))
    return roles


def _twin_setting(entries: list, key: str) -> Any:
    """The one value of a twin setting (``calibration``, ``variability``) the profile's sim
    entries give, None when none does; DeviceError when they give different ones."""
    given = {repr(v): v for e in entries if (v := getattr(e, key, None)) not in (None, "")}
    if len(given) > 1:
        raise DeviceError(f"the profile's sim entries name {len(given)} {key} settings "
                          f"({', '.join(sorted(given))}); one twin takes one")
    return next(iter(given.values()), None)


def context_for(profile: Any, testbed: Any, seed: int = 0, *,
                real_time: bool | None = None, guard: bool = True) -> DeviceContext:
    """The context a profile's devices run in: virtual time when every device is simulated,
    real time as soon as one is real; the simulated testbed when any device is ``sim``.

    ``real_time`` overrides the choice: True runs an all-sim profile in real time (a rehearsal
    at the lab's pace); False is refused when a device is real (it cannot run faster).
    ``guard``: real relays go through the relay guard process (``DeviceContext.guard``).
    """
    if real_time is False and not profile.all_simulated:
        real = [role for role, entry in profile_roles(profile) if entry.driver != "sim"]
        raise DeviceError(f"a simulated clock needs every device simulated; "
                          f"{', '.join(real)} {'is' if len(real) == 1 else 'are'} real")
    simulated = profile.all_simulated if real_time is None else not real_time
    clock: Clock = SimClock() if simulated else RealClock()
    world = None
    entries = [*profile.sensors.values(), *(entry for _, entry in profile_roles(profile))]
    if any(entry.driver == "sim" for entry in entries):  # sensors "*" included
        from ..sim.world import World

        if testbed is None:
            raise DeviceError("sim devices need a testbed to simulate (none was given)")
        world = World.for_testbed(testbed, clock=clock, seed=seed,
                                  calibration=_twin_setting(entries, "calibration"),
                                  variability=_twin_setting(entries, "variability"))
    context = DeviceContext(clock=clock, world=world, guard=guard)
    context.broker = getattr(profile, "broker", None)
    return context
