"""The testbed's portable AC unit: set by the operator, or its power switched by a relay.

- :class:`ManualAc` asks the :class:`~aerosafe_daq.devices.base.Operator` to set the AC and
  waits for the confirmation (the driver never reads the keyboard itself).
- :class:`RelayAc` switches the AC's power through an LCUS or GPIO relay
  (:mod:`aerosafe_daq.devices.relay`). A relay cannot pick a fan level, so a level other than
  ``None`` is left to the operator.

Like the cougher's relays, the AC's goes through the relay guard when the context asks for it
(:func:`~aerosafe_daq.devices.registry.guarded`). The relay watchdog, meant for the fog
machine, does not apply to the AC unless its profile entry gives ``max_on`` explicitly: an AC
runs for whole trials.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .base import DeviceBase, DeviceError, DeviceInfo, Operator
from .registry import guarded
from .relay import GpioRelay, LcusRelay

if TYPE_CHECKING:
    from .registry import DeviceContext

RELAY_DRIVERS = {"relay-lcus": LcusRelay, "relay-gpio": GpioRelay}


def ac_instruction(power: bool, fan: str | None) -> str:
    """What the operator is asked: ``Set the AC: power on, fan high; press Enter when done``."""
    what = f"power {'on' if power else 'off'}"
    if fan is not None:
        what += f", fan {fan}"
    return f"Set the AC: {what}; press Enter when done"


class ManualAc(DeviceBase):
    """An AC that the operator sets by hand when asked; needs ``context.operator``."""

    driver = "manual"

    def __init__(self, role: str, settings: Any, context: DeviceContext):
        super().__init__(role)
        self.settings = settings
        self._operator = context.operator
        self.power: bool | None = None
        """What the operator last confirmed (``None``: not asked yet)."""
        self.fan: str | None = None

    def connect(self) -> None:
        """Fails early, before a run starts, when nobody can be asked."""
        self._operator_or_raise()
        super().connect()

    def set(self, power: bool, fan: str | None = None) -> None:
        """Ask the operator to set the AC and return once they confirmed."""
        operator = self._operator_or_raise()
        operator.confirm(ac_instruction(power, fan))
        self.power, self.fan = power, fan

    def describe(self) -> DeviceInfo:
        return DeviceInfo(self.driver, self.role, product="AC set by the operator",
                          detail={"power": self.power, "fan": self.fan})

    def _operator_or_raise(self) -> Operator:
        if self._operator is None:
            raise DeviceError("the manual AC needs an operator to set it: run from the "
                              "interactive CLI, or give the AC a relay or sim driver in the "
                              "device profile", role=self.role)
        return self._operator


class RelayAc(DeviceBase):
    """An AC whose power is switched by a relay (settings of ``relay-lcus`` or ``relay-gpio``)."""

    def __init__(self, role: str, settings: Any, context: DeviceContext):
        super().__init__(role)
        self.settings = settings
        self.driver = settings.driver
        self._operator = context.operator
        relay_cls = RELAY_DRIVERS.get(settings.driver)
        if relay_cls is None:
            raise DeviceError(f"no relay driver {settings.driver!r} for the AC (known: "
                              f"{', '.join(RELAY_DRIVERS)})", role=role)
        if guarded(settings, context):
            from .guard import GuardedRelay

            relay_cls = GuardedRelay
        self.relay = relay_cls(role, settings, context,
                               watchdog="max_on" in settings.model_fields_set)
        self.fan: str | None = None

    @property
    def power(self) -> bool:
        return self.relay.state

    def connect(self) -> None:
        """Open the relay (the AC starts off)."""
        self.relay.connect()
        self.connected = True

    def close(self) -> None:
        """Switch the AC off and let go of the relay; closing twice is harmless."""
        self.relay.close()
        self.connected = False

    def set(self, power: bool, fan: str | None = None) -> None:
        """Switch the power; a fan level other than ``None`` is asked of the operator."""
        if fan is not None and self._operator is None:
            raise DeviceError(f"a relay cannot set the AC fan to {fan!r} and there is no "
                              "operator to ask: leave fan unset in the protocol, or run from "
                              "the interactive CLI", role=self.role)
        self._require()
        self.relay.set(power)
        if fan is not None and self._operator is not None:
            self._operator.confirm(f"Set the AC fan to {fan}; press Enter when done")
        self.fan = fan

    def describe(self) -> DeviceInfo:
        inner = self.relay.describe()
        return DeviceInfo(self.driver, self.role, product=f"AC switched by a {inner.product}",
                          detail={**inner.detail, "fan": self.fan})
