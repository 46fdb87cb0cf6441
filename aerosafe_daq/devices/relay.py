"""Relays that switch the fog machine's trigger and the compressor's valve (the cough).

Two drivers implement :class:`~aerosafe_daq.devices.base.Relay`:

- :class:`LcusRelay`: an LCUS-1/2/4 USB relay board (CH340, 9600 8N1) over pyserial. The
  board answers nothing reliable, so ``state`` is what was last written. Several relays on one
  board (fog on channel 1, compressor on channel 2) share one exclusive serial connection.
- :class:`GpioRelay`: a relay module on a Raspberry Pi pin, through ``gpiozero.OutputDevice``
  (most modules switch on a low level: ``active_high: false``).

Safety rules both keep: off after ``connect()``, after ``close()`` and on every error path;
``pulse()`` switches off even when its wait is interrupted (``KeyboardInterrupt`` included);
a :class:`Watchdog` switches a relay off ``max_on`` seconds after it went on, whatever the
caller does. :func:`all_off` switches off every relay this process opened (for the engine's
SIGTERM handler); it also runs at interpreter exit.

What no code in a process can do, the relay guard (:mod:`.guard`) does: the engine's relays are
opened by these drivers in a child process that switches them off when the engine dies, kill -9
included. The registry picks it (``DeviceContext.guard``, a profile's ``guard: false``).
"""

from __future__ import annotations

import atexit
import errno
import logging
import os
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from ..clock import Clock, RealClock
from .base import DeviceBase, DeviceError, DeviceInfo, DeviceNotConnectedError, DeviceTimeoutError

if TYPE_CHECKING:
    from .registry import DeviceContext

log = logging.getLogger(__name__)

LCUS_START = 0xA0
LCUS_WRITE_TIMEOUT_S = 1.0
BY_ID_HINT = "`ls /dev/serial/by-id/` lists the boards plugged in"

_OPEN: set[_RelayBase] = set()
_OPEN_LOCK = threading.Lock()


def lcus_frame(channel: int, on: bool) -> bytes:
    """The 4-byte LCUS command ``A0 <channel> <0|1> <sum & FF>`` (relay 1 on: ``A0 01 01 A2``)."""
    state = 1 if on else 0
    return bytes((LCUS_START, channel, state, (LCUS_START + channel + state) & 0xFF))


class Watchdog:
    """Switches a relay off ``max_on_s`` after it went on, whatever the caller does.

    With a :class:`~aerosafe_daq.clock.RealClock` a ``threading.Timer`` fires at the deadline.
    Virtual time (``SimClock``) does not run by itself, so the deadline is also checked lazily
    by :meth:`check`, which the relay calls on every use. ``max_on_s=None`` disables it.
    """

    def __init__(self, role: str, max_on_s: float | None, clock: Clock,
                 switch_off: Callable[[], None], lock: threading.RLock):
        self.role, self.max_on_s, self._clock = role, max_on_s, clock
        self._switch_off, self._lock = switch_off, lock
        self._deadline_ns: int | None = None
        self._generation = 0
        self._timer: threading.Timer | None = None
        self.trips = 0
        """How many times the watchdog had to switch the relay off."""

    @property
    def armed(self) -> bool:
        return self._deadline_ns is not None

    def arm(self) -> None:
        """Start counting ``max_on_s`` from now (the relay just went on)."""
        if self.max_on_s is None:
            return
        with self._lock:
            self.disarm()
            self._deadline_ns = self._clock.monotonic_ns() + round(self.max_on_s * 1e9)
            if isinstance(self._clock, RealClock):
                self._timer = threading.Timer(self.max_on_s, self._trip, (self._generation,))
                self._timer.name = f"watchdog {self.role}"
                self._timer.daemon = True
                self._timer.start()

    def disarm(self) -> None:
        """Stop counting (the relay went off)."""
        with self._lock:
            self._generation += 1
            self._deadline_ns = None
            if self._timer is not None:
                self._timer.cancel()
                self._timer = None

    def check(self) -> None:
        """Switch off now if the deadline has passed (virtual time moves only when asked)."""
        with self._lock:
            if self._deadline_ns is not None and self._clock.monotonic_ns() > self._deadline_ns:
                self._trip(self._generation)

    def _trip(self, generation: int) -> None:
        with self._lock:
            if self._deadline_ns is None or generation != self._generation:
                return  # switched off (or re-armed) meanwhile
            self.disarm()
            self.trips += 1
            log.warning("%s: watchdog switched the relay off after %g s on (max_on): raise "
                        "max_on in the device profile if that was meant", self.role, self.max_on_s)
            try:
                self._switch_off()
            except Exception as exc:
                log.error("%s: watchdog could not switch the relay off (%s): switch it off by "
                          "hand", self.role, exc)


class _RelayBase(DeviceBase):
    """What both relay drivers share: state, pulse, watchdog, off on close and on errors."""

    product = ""

    def __init__(self, role: str, settings: Any, context: DeviceContext, *,
                 watchdog: bool = True):
        super().__init__(role)
        self.settings = settings
        self._clock = context.clock
        self._lock = threading.RLock()
        self._state = False
        self.watchdog = Watchdog(role, settings.max_on if watchdog else None, context.clock,
                                 self._off_by_watchdog, self._lock)

    # -- what a driver provides
    def _open(self) -> None:
        raise NotImplementedError

    def _write(self, on: bool) -> None:
        raise NotImplementedError

    def _release(self) -> None:
        raise NotImplementedError

    # -- the Relay protocol
    @property
    def state(self) -> bool:
        """What the relay was last switched to (after the watchdog had its say)."""
        with self._lock:
            self.watchdog.check()
            return self._state

    @property
    def watchdog_trips(self) -> int:
        """How many times the watchdog switched this relay off."""
        return self.watchdog.trips

    @property
    def watchdog_tripped(self) -> bool:
        return self.watchdog.trips > 0

    def connect(self) -> None:
        """Open the relay and switch it off, so it starts in a known state."""
        with self._lock:
            if self.connected:
                return
            self._open()
            try:
                self._write(False)
            except BaseException:
                self._release_quietly()
                raise
            self._state = False
            self.connected = True
        _track(self)

    def set(self, on: bool) -> None:
        """Switch on or off. Switching on again while on does not extend the watchdog."""
        with self._lock:
            self._require()
            self.watchdog.check()
            try:
                self._write(on)
            except BaseException:
                if on:
                    self._off_quietly()
                raise
            was_on, self._state = self._state, on
            if on and not was_on:
                self.watchdog.arm()
            elif not on:
                self.watchdog.disarm()

    def pulse(self, seconds: float) -> None:
        """On for ``seconds`` (on the context's clock), then off, whatever happens in between."""
        max_on_s = self.watchdog.max_on_s
        if seconds < 0:
            raise DeviceError(f"a pulse cannot last {seconds:g} s: give a duration of 0 s or "
                              "more", role=self.role)
        if max_on_s is not None and seconds > max_on_s:
            raise DeviceError(f"a {seconds:g} s pulse is longer than the watchdog allows "
                              f"(max_on {max_on_s:g} s): shorten it or raise max_on in the "
                              "device profile", role=self.role)
        try:
            self.set(True)
            self._clock.sleep(seconds)
        except BaseException:
            self._off_quietly()
            raise
        self.set(False)

    def close(self) -> None:
        """Switch off and let go of the hardware; closing twice is harmless."""
        with self._lock:
            if not self.connected:
                return
            self.watchdog.disarm()
            self._off_quietly()
            self._release_quietly()
            self.connected = False
        with _OPEN_LOCK:
            _OPEN.discard(self)

    def describe(self) -> DeviceInfo:
        detail = {"max_on_s": self.watchdog.max_on_s, "watchdog_trips": self.watchdog.trips,
                  "state": self._state, **self._detail()}
        return DeviceInfo(self.driver, self.role, product=self.product, detail=detail)

    def _detail(self) -> dict[str, Any]:
        return {}

    # -- safety helpers
    def _off_by_watchdog(self) -> None:
        self._write(False)
        self._state = False

    def _off_quietly(self) -> bool:
        """Try to switch off; log instead of raising (used on error paths). True if it worked."""
        with self._lock:
            self.watchdog.disarm()
            try:
                self._write(False)
            except Exception as exc:
                log.error("%s: could not switch the relay off (%s): switch it off by hand",
                          self.role, exc)
                return False
            self._state = False
            return True

    def _release_quietly(self) -> None:
        try:
            self._release()
        except Exception as exc:
            log.warning("%s: closing the relay failed (%s)", self.role, exc)


def all_off() -> list[str]:
    """Switch off every relay this process opened; never raises.

    For the engine's SIGTERM handler and interpreter exit. Returns the roles that could not be
    switched off (their board is gone): the operator has to check those by hand.
    """
    with _OPEN_LOCK:
        relays = list(_OPEN)
    return [relay.role for relay in relays if not relay._off_quietly()]


def _track(relay: _RelayBase) -> None:
    # Re-registered at every connect, after gpiozero registered its own exit hook, so ours runs
    # first (atexit is last in, first out) while the pins can still be driven.
    with _OPEN_LOCK:
        _OPEN.add(relay)
    atexit.unregister(all_off)
    atexit.register(all_off)


class _LcusBoard:
    """One exclusive serial connection to an LCUS board, shared by the relays on its channels."""

    _boards: dict[str, _LcusBoard] = {}
    _boards_lock = threading.Lock()

    def __init__(self, key: str, port: str, baudrate: int, serial_port: Any):
        self.key, self.port, self.baudrate, self.serial = key, port, baudrate, serial_port
        self.users = 0
        self.lost = ""
        """Why the connection is gone ("" while it works)."""
        self.lock = threading.Lock()

    @classmethod
    def acquire(cls, port: str, baudrate: int, role: str) -> _LcusBoard:
        key = os.path.realpath(port)
        with cls._boards_lock:
            board = cls._boards.get(key)
            if board is not None and board.lost:
                board = None  # a re-plugged board is a new device: open it afresh
            if board is None:
                board = cls(key, port, baudrate, _open_serial(port, baudrate, role))
                cls._boards[key] = board
            elif board.baudrate != baudrate:
                raise DeviceError(f"serial port {port} is already open at {board.baudrate} baud "
                                  f"for another relay, not {baudrate}: give every relay on one "
                                  "board the same baudrate", role=role)
            board.users += 1
            return board

    def release(self) -> None:
        with self._boards_lock:
            self.users -= 1
            if self.users > 0:
                return
            if self._boards.get(self.key) is self:
                del self._boards[self.key]
        try:
            self.serial.close()
        except Exception as exc:
            log.debug("closing %s: %s", self.port, exc)

    def write(self, frame: bytes, role: str) -> None:
        import serial

        with self.lock:
            if self.lost:
                raise DeviceNotConnectedError(self.lost, role=role)
            try:
                self.serial.write(frame)
                self.serial.flush()
            except serial.SerialTimeoutException:
                raise DeviceTimeoutError(f"serial port {self.port} took more than "
                                         f"{LCUS_WRITE_TIMEOUT_S:g} s to take a command: check "
                                         "the board and its cable", role=role) from None
            except (serial.SerialException, OSError) as exc:
                self.lost = (f"lost serial port {self.port} ({exc}): check the USB cable, "
                             f"{BY_ID_HINT}, then connect again")
                raise DeviceNotConnectedError(self.lost, role=role) from None


def _open_serial(port: str, baudrate: int, role: str) -> Any:
    try:
        import serial
    except ImportError:
        raise DeviceError("the relay-lcus driver needs pyserial: pip install "
                          "'aerosafe-daq[hw]'", role=role) from None
    try:
        return serial.Serial(port, baudrate=baudrate, timeout=0.1,
                             write_timeout=LCUS_WRITE_TIMEOUT_S, exclusive=True)
    except (serial.SerialException, OSError) as exc:
        code = exc.errno
        if code == errno.ENOENT or not os.path.exists(port):
            message = f"no serial port {port}: is the relay board plugged in? {BY_ID_HINT}"
        elif code in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EBUSY):
            message = (f"serial port {port} is in use by another program: close it "
                       f"(`fuser {port}` names it)")
        elif code == errno.EACCES:
            message = (f"no permission to open {port}: add your user to the dialout group "
                       "(sudo usermod -aG dialout $USER) and log in again")
        else:
            message = f"cannot open serial port {port} ({exc}): {BY_ID_HINT}"
        raise DeviceNotConnectedError(message, role=role) from None


class LcusRelay(_RelayBase):
    """One channel of an LCUS-1/2/4 USB relay board (frames ``A0 <ch> <0|1> <sum>``)."""

    driver = "relay-lcus"
    product = "LCUS USB relay board"

    def __init__(self, role: str, settings: Any, context: DeviceContext, *,
                 watchdog: bool = True):
        super().__init__(role, settings, context, watchdog=watchdog)
        self._board: _LcusBoard | None = None

    def _open(self) -> None:
        self._board = _LcusBoard.acquire(self.settings.port, self.settings.baudrate, self.role)

    def _write(self, on: bool) -> None:
        if self._board is None:
            raise DeviceNotConnectedError("not connected: call connect() first", role=self.role)
        self._board.write(lcus_frame(self.settings.channel, on), self.role)

    def _release(self) -> None:
        board, self._board = self._board, None
        if board is not None:
            board.release()

    def _detail(self) -> dict[str, Any]:
        return self.detail_of(self.settings)

    @staticmethod
    def detail_of(settings: Any) -> dict[str, Any]:
        """What ``describe()`` tells of the hardware (the guard's relays tell the same)."""
        return {"port": settings.port, "channel": settings.channel,
                "baudrate": settings.baudrate}


class GpioRelay(_RelayBase):
    """A relay module on a GPIO pin, through ``gpiozero.OutputDevice`` (default pin factory)."""

    driver = "relay-gpio"
    product = "GPIO relay module"

    def __init__(self, role: str, settings: Any, context: DeviceContext, *,
                 watchdog: bool = True):
        super().__init__(role, settings, context, watchdog=watchdog)
        self._device: Any = None

    def _open(self) -> None:
        try:
            import gpiozero
        except ImportError:
            raise DeviceError("the relay-gpio driver needs gpiozero: pip install "
                              "'aerosafe-daq[hw]'", role=self.role) from None
        pin = self.settings.pin
        try:
            self._device = gpiozero.OutputDevice(pin, active_high=self.settings.active_high,
                                                 initial_value=False)
        except gpiozero.GPIOPinInUse:
            raise DeviceNotConnectedError(f"GPIO pin {pin} is already in use by another relay "
                                          "or program: give each relay its own pin",
                                          role=self.role) from None
        except gpiozero.PinInvalidPin:
            raise DeviceError(f"{pin!r} is not a GPIO pin of this board: write a BCM number "
                              "(17) or a name like GPIO17 in the device profile",
                              role=self.role) from None
        except gpiozero.BadPinFactory:
            raise DeviceNotConnectedError(f"no GPIO pins to drive pin {pin} here: run on a "
                                          "Raspberry Pi, or set GPIOZERO_PIN_FACTORY=mock to "
                                          "try without one", role=self.role) from None
        except gpiozero.GPIOZeroError as exc:
            raise DeviceNotConnectedError(f"cannot drive GPIO pin {pin} ({exc}): check the "
                                          "wiring and the pin number", role=self.role) from None

    def _write(self, on: bool) -> None:
        import gpiozero

        if self._device is None:
            raise DeviceNotConnectedError("not connected: call connect() first", role=self.role)
        try:
            if on:
                self._device.on()
            else:
                self._device.off()
        except gpiozero.GPIOZeroError as exc:
            raise DeviceNotConnectedError(f"cannot switch GPIO pin {self.settings.pin} ({exc}):"
                                          " connect again", role=self.role) from None

    def _release(self) -> None:
        device, self._device = self._device, None
        if device is not None:
            device.close()

    def _detail(self) -> dict[str, Any]:
        return self.detail_of(self.settings)

    @staticmethod
    def detail_of(settings: Any) -> dict[str, Any]:
        """What ``describe()`` tells of the hardware (the guard's relays tell the same)."""
        return {"pin": settings.pin, "active_high": settings.active_high}
