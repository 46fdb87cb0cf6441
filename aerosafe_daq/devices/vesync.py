"""Levoit Core purifiers over the VeSync cloud, through pyvesync, for the synchronous engine.

pyvesync is async (aiohttp); the driver runs it on a private event loop in a background thread
and waits for each call with the profile's ``timeout``. What it adds on top of pyvesync:

- credentials from the environment variables the profile names, or from a two-line file
  (e-mail, password) that only its owner may read; they never appear in a message or a log;
- the device picked by name, else the first purifier of the profile's model family;
- calls retried with exponential backoff (bounded in tries and in total time) when the cloud
  rate-limits, answers 5xx or cannot be reached; everything else fails at once;
- pyvesync's ``False`` answers turned into :class:`DeviceError` with the cloud's reason, an
  offline purifier into :class:`DeviceNotConnectedError`, a slow one into
  :class:`DeviceTimeoutError`.

``base_url`` (constructor keyword, or the profile's ``base_url`` where it has one) points the
driver at another server, such as ``aerosafe_daq.sim.emulators.vesync_cloud``.
"""

from __future__ import annotations

import asyncio
import logging
import os
import re
import stat
import threading
import time
from collections.abc import Awaitable, Callable, Iterable
from concurrent.futures import Future
from pathlib import Path
from typing import Any, TypeVar

from pyvesync import VeSync
from pyvesync.utils.errors import (
    ErrorTypes,
    VeSyncAPIStatusCodeError,
    VeSyncError,
    VeSyncInvalidCredentialsError,
    VeSyncLoginError,
    VeSyncRateLimitError,
    VeSyncServerError,
)

from .base import (
    DeviceBase,
    DeviceError,
    DeviceInfo,
    DeviceNotConnectedError,
    DeviceTimeoutError,
    PurifierStatus,
)

log = logging.getLogger(__name__)
T = TypeVar("T")

MODEL_DEVICE_TYPES: dict[str, tuple[str, ...]] = {
    "core-200s": ("Core200S", "LAP-C201S-AUSR", "LAP-C202S-WUSR"),
    "core-300s": ("Core300S", "LAP-C301S-WJP", "LAP-C302S-WUSB", "LAP-C301S-WAAA",
                  "LAP-C302S-WGC"),
    "core-400s": ("Core400S", "LAP-C401S-WJP", "LAP-C401S-WUSR", "LAP-C401S-WAAA"),
}
"""VeSync ``deviceType`` values of each catalogue model (as pyvesync's device map has them)."""

_STATUS_CODE = re.compile(r"status code (\d+)")


class PurifierSettingError(DeviceError, ValueError):
    """A fan level or mode the purifier model does not have; nothing was sent."""


class _LoopThread:
    """An asyncio loop running in a daemon thread; ``run`` waits for a coroutine on it."""

    def __init__(self, name: str):
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name=name, daemon=True)
        self.thread.start()

    def run(self, coro: Awaitable[T], timeout_s: float) -> T:
        """The coroutine's result; ``TimeoutError`` (and the coroutine cancelled) after
        ``timeout_s``."""
        future: Future = asyncio.run_coroutine_threadsafe(
            asyncio.wait_for(coro, timeout_s), self.loop)
        try:
            return future.result(timeout_s + 2.0)  # the loop's own timeout comes first
        except TimeoutError:
            future.cancel()
            raise

    def stop(self) -> None:
        """Cancel what is left on the loop, end the thread and close the loop."""
        if self.loop.is_running():
            try:
                asyncio.run_coroutine_threadsafe(self._drain(), self.loop).result(3.0)
            except Exception as exc:  # stopping goes on regardless
                log.debug("draining the VeSync loop failed: %s", exc)
            self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(5.0)
        if not self.thread.is_alive():
            self.loop.close()

    async def _drain(self) -> None:
        tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        await self.loop.shutdown_asyncgens()
        await self.loop.shutdown_default_executor()  # aiohttp's DNS lookups run there


class _VeSyncAt(VeSync):
    """pyvesync's manager sending every request to one base URL instead of the region's."""

    __slots__ = ("_base_url",)

    def __init__(self, *args: Any, base_url: str, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self._base_url = base_url

    def _api_base_url_for_current_region(self) -> str:
        return self._base_url


class VesyncPurifier(DeviceBase):
    """A Levoit Core purifier on a VeSync account (driver ``vesync``).

    ``base_url`` sends pyvesync to another server (an emulator) instead of the region's cloud.
    A failed call is tried at most ``retry_attempts`` times, waiting ``backoff_s`` and then
    twice as long each time (at most ``backoff_max_s``), and never starts a wait that would
    take the whole call past ``retry_total_s``. Each try waits ``settings.timeout``.
    """

    driver = "vesync"

    def __init__(self, role: str, settings: Any, context: Any = None, *,
                 base_url: str | None = None, retry_attempts: int = 4,
                 backoff_s: float = 1.0, backoff_max_s: float = 8.0,
                 retry_total_s: float = 30.0):
        super().__init__(role)
        self.settings = settings
        self.model = settings.purifier_model()
        self.context = context
        self.base_url = base_url or getattr(settings, "base_url", None)
        self.timeout_s = float(settings.timeout)
        self.retry_attempts = max(1, retry_attempts)
        self.backoff_s, self.backoff_max_s = backoff_s, backoff_max_s
        self.retry_total_s = retry_total_s
        self._lock = threading.RLock()
        self._loop: _LoopThread | None = None
        self._manager: VeSync | None = None
        self._core: Any = None
        self._scrub: Callable[[str], str] = str
        self._source = ""
        self._info: DeviceInfo | None = None

    def __repr__(self) -> str:
        name = self._core.device_name if self._core is not None else self.settings.device_name
        return f"VesyncPurifier(role={self.role!r}, device={name!r}, connected={self.connected})"

    # -- lifecycle --------------------------------------------------------------------------

    def connect(self) -> None:
        """Log in, find the purifier and check that it is online."""
        with self._lock:
            if self.connected:
                return
            email, password, self._source = self._credentials()
            self._scrub = _scrubber(email, password)
            self._loop = _LoopThread(f"aerosafe-vesync-{self.role}")
            try:
                self._manager = self._loop.run(self._new_manager(email, password), 5.0)
                self._call("login", self._manager.login)
                self._call("the device list", self._manager.get_devices)
                self._core = self._pick(list(self._manager.devices))
                if self._core.state.connection_status != "online":
                    raise DeviceNotConnectedError(
                        f"purifier {self._core.device_name!r} is offline in the VeSync cloud: "
                        "check its power and Wi-Fi (the VeSync app shows it)", role=self.role)
            except BaseException:
                self._shutdown()
                raise
            self.connected = True
            self.describe()
            log.info("%s: VeSync purifier %r (%s) connected", self.role,
                     self._core.device_name, self._core.device_type)

    def close(self) -> None:
        """Stop the loop thread and drop the session; the purifier keeps its last setting."""
        with self._lock:
            self._shutdown()
            self.connected = False

    def describe(self) -> DeviceInfo:
        """The purifier found at ``connect()`` (kept after ``close()``): cid as the serial."""
        core = self._core
        if core is None:
            return self._info or DeviceInfo(self.driver, self.role, product=self.model.name)
        self._info = DeviceInfo(
            self.driver, self.role, serial=core.cid, firmware=core.current_firm_version or "",
            product=f"Levoit {core.device_type}",
            detail={"uuid": core.uuid or "", "device_name": core.device_name,
                    "device_type": core.device_type, "model": self.model.name})
        return self._info

    # -- the Purifier protocol --------------------------------------------------------------

    def set(self, power: bool, fan: int | None = None, mode: str | None = None) -> None:
        """Power on or off; with power on, a fan level (manual mode) or a mode.

        ``fan`` and ``mode`` are checked against the catalogue model before anything is sent;
        with ``power`` off they are checked and then ignored.
        """
        if fan is not None and fan not in self.model.levels:
            levels = ", ".join(map(str, self.model.levels))
            raise PurifierSettingError(f"fan level {fan!r} is not one of {self.model.name}'s "
                                       f"levels {levels}: fix the protocol step", role=self.role)
        if mode is not None and mode not in self.model.modes:
            raise PurifierSettingError(f"mode {mode!r} is not one of {self.model.name}'s modes "
                                       f"{', '.join(self.model.modes)}: fix the protocol step",
                                       role=self.role)
        if fan is not None and mode not in (None, "manual"):
            raise PurifierSettingError(f"fan level {fan} needs manual mode, not {mode!r}: give "
                                       "one of them", role=self.role)
        with self._lock:
            self._require()
            core = self._core
            if not power:
                self._command("power off", core.turn_off)
                return
            self._command("power on", core.turn_on)
            if fan is not None:
                self._command(f"fan level {fan}", lambda: core.set_fan_speed(fan))
            elif mode is not None:
                self._command(f"{mode} mode", lambda: core.set_mode(mode))

    def status(self) -> PurifierStatus:
        """The purifier's state as the cloud reports it now."""
        with self._lock:
            self._require()
            core = self._core
            self._call("the status", core.update)
            self._check_answer("the status")
            state = core.state
            power = str(state.device_status) == "on"
            fan = state.fan_level if power and state.fan_level in self.model.levels else None
            return PurifierStatus(power=power, fan=fan, mode=str(state.mode or "manual"),
                                  filter_life=state.filter_life)

    # -- internals --------------------------------------------------------------------------

    def _credentials(self) -> tuple[str, str, str]:
        path = self.settings.credentials_file
        if path:
            return (*_read_credentials_file(Path(path).expanduser(), self.role),
                    f"from the credentials file {path}")
        environ = os.environ if self.context is None else self.context.environ
        names = (self.settings.email_env, self.settings.password_env)
        email, password = (environ.get(n, "").strip() for n in names)
        if not email or not password:
            missing = " and ".join(n for n, v in zip(names, (email, password), strict=True)
                                   if not v)
            raise DeviceError(f"no VeSync credentials: set {missing} or name a "
                              "credentials_file in the device profile", role=self.role)
        return email, password, f"from the environment variables {names[0]}/{names[1]}"

    async def _new_manager(self, email: str, password: str) -> VeSync:
        kwargs: dict[str, Any] = {"country_code": self.settings.country_code, "redact": True}
        if not self.base_url:
            return VeSync(email, password, **kwargs)
        if not hasattr(VeSync, "_api_base_url_for_current_region"):
            raise DeviceError("this pyvesync cannot be pointed at base_url: install "
                              "pyvesync 3.6, or use the real cloud", role=self.role)
        return _VeSyncAt(email, password, base_url=self.base_url.rstrip("/"), **kwargs)

    def _pick(self, devices: list[Any]) -> Any:
        family = MODEL_DEVICE_TYPES.get(self.model.name, ())
        name = self.settings.device_name
        if name:
            found = next((d for d in devices if d.device_name == name), None)
            if found is not None and found.device_type not in family:
                raise DeviceNotConnectedError(
                    f"VeSync device {name!r} is a {found.device_type}, not a {self.model.name}: "
                    "fix model or device_name in the device profile", role=self.role)
        else:
            found = next((d for d in devices if d.device_type in family), None)
        if found is None:
            wanted = f"no device named {name!r}" if name else f"no {self.model.name} purifier"
            raise DeviceNotConnectedError(
                f"{wanted} on the VeSync account (it has: {_listing(devices)}): fix "
                "device_name in the device profile or add the purifier in the VeSync app",
                role=self.role)
        return found

    def _command(self, what: str, send: Callable[[], Awaitable[bool]]) -> None:
        if not self._call(what, send):
            self._check_answer(what, failed=True)

    def _check_answer(self, what: str, failed: bool = False) -> None:
        answer = self._core.last_response
        ok = answer is not None and answer.error_type == ErrorTypes.SUCCESS
        if ok and not failed:
            return
        name = self._core.device_name
        if answer is not None and (answer.error_type == ErrorTypes.DEVICE_OFFLINE
                                   or answer.device_online is False):
            raise DeviceNotConnectedError(f"purifier {name!r} is offline in the VeSync cloud "
                                          f"({what} not done): check its power and Wi-Fi",
                                          role=self.role)
        reason = "no reason given" if answer is None else self._scrub(
            f"{answer.message} (VeSync code {answer.code})")
        raise DeviceError(f"VeSync refused {what} for {name!r}: {reason}", role=self.role)

    def _call(self, what: str, make: Callable[[], Awaitable[T]]) -> T:
        """``make()`` awaited on the loop, retried with backoff on rate limits and 5xx."""
        assert self._loop is not None
        started_s = time.monotonic()
        delay_s = self.backoff_s
        for attempt in range(1, self.retry_attempts + 1):
            try:
                return self._loop.run(make(), self.timeout_s)
            except TimeoutError:
                raise DeviceTimeoutError(
                    f"the VeSync cloud did not answer {what} within {self.timeout_s:g} s: check "
                    "the network, or raise timeout in the device profile",
                    role=self.role) from None
            except VeSyncInvalidCredentialsError:
                raise DeviceError(f"VeSync rejected the e-mail or password {self._source}: "
                                  "fix them; a rejected login is not retried",
                                  role=self.role) from None
            except VeSyncError as exc:
                reason = _retry_reason(exc)
                detail = self._scrub(f"{type(exc).__name__}: {exc}")
                if reason is None:
                    raise DeviceError(f"VeSync failed {what}: {detail}", role=self.role) from None
                spent_s = time.monotonic() - started_s
                if attempt == self.retry_attempts or spent_s + delay_s > self.retry_total_s:
                    kind = DeviceNotConnectedError if reason == "unreachable" else DeviceError
                    raise kind(f"VeSync cloud {reason} for {what} after {attempt} tries in "
                               f"{spent_s:.1f} s ({detail}): try again later",
                               role=self.role) from None
                log.warning("%s: VeSync cloud %s for %s, try %d of %d again in %.2f s",
                            self.role, reason, what, attempt + 1, self.retry_attempts, delay_s)
                time.sleep(delay_s)
                delay_s = min(delay_s * 2, self.backoff_max_s)
            except Exception as exc:  # anything else pyvesync or aiohttp let through
                detail = self._scrub(f"{type(exc).__name__}: {exc}")
                raise DeviceError(f"VeSync failed {what}: {detail}", role=self.role) from None
        raise AssertionError("unreachable")  # pragma: no cover

    def _shutdown(self) -> None:
        loop, manager = self._loop, self._manager
        self._loop = self._manager = self._core = None
        if loop is None:
            return
        if manager is not None and manager.session is not None:
            try:
                loop.run(manager.session.close(), 2.0)
            except Exception as exc:  # closing must not hide the error that led here
                log.debug("%s: closing the VeSync session failed: %s", self.role, exc)
        loop.stop()


def _read_credentials_file(path: Path, role: str) -> tuple[str, str]:
    try:
        mode = path.stat().st_mode
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise DeviceError(f"credentials file {path} is open to group or others (mode "
                              f"{stat.S_IMODE(mode):04o}): run chmod 600 {path}", role=role)
        lines = [line.strip() for line in path.read_text(encoding="utf-8").splitlines()]
    except OSError as exc:
        raise DeviceError(f"cannot read credentials file {path}: {exc.strerror}: check "
                          "credentials_file in the device profile", role=role) from None
    lines = [line for line in lines if line]
    if len(lines) != 2:
        raise DeviceError(f"credentials file {path} must hold two lines, the e-mail then the "
                          f"password (it has {len(lines)})", role=role)
    return lines[0], lines[1]


def _scrubber(*secrets: str) -> Callable[[str], str]:
    """A function that blanks every secret out of a text (for messages from pyvesync)."""
    found = sorted((s for s in secrets if s), key=len, reverse=True)

    def scrub(text: str) -> str:
        for secret in found:
            text = text.replace(secret, "***")
        return text

    return scrub


def _retry_reason(exc: BaseException) -> str | None:
    """Why ``exc`` is worth another try, or ``None`` when it is not.

    During login pyvesync wraps rate limits and HTTP errors in ``VeSyncLoginError``, so the
    chain of causes is searched.
    """
    seen: BaseException | None = exc
    while seen is not None:
        if isinstance(seen, VeSyncInvalidCredentialsError):
            return None
        if isinstance(seen, VeSyncRateLimitError):
            return "rate limited"
        if isinstance(seen, VeSyncAPIStatusCodeError):
            match = _STATUS_CODE.search(str(seen))
            status = int(match.group(1)) if match else 0
            return f"answered HTTP {status}" if status >= 500 or status == 429 else None
        if isinstance(seen, VeSyncServerError):
            return "unreachable" if "connecting" in str(seen) else "server error"
        if not isinstance(seen, VeSyncLoginError) and seen is not exc:
            return None
        seen = seen.__cause__
    return None


def _listing(devices: Iterable[Any]) -> str:
    shown = [f"{d.device_name!r} ({d.device_type}, {d.state.connection_status})"
             for d in devices]
    return ", ".join(shown) or "no devices"
