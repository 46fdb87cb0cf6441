"""A local VeSync cloud: the endpoints pyvesync 3.6 calls, served over real HTTP on 127.0.0.1.

It lets the real ``vesync`` purifier driver run end to end without the Internet::

    with VesyncCloud() as cloud:
        cloud.add_account("lab@example.org", "s3cret")
        fan = cloud.add_purifier("lab@example.org", name="Purifier")
        ...  # point the driver at cloud.url (its base_url, or pyvesync_pointed_at(cloud.url))
        assert cloud.device(fan.cid).level == 2

Endpoints (all POST JSON): the two login steps (``authByPWDOrOTM``, then
``loginByAuthorizeCode4Vesync``), the device list, and ``bypassV2`` with the Core 200S methods
``getPurifierStatus``, ``setSwitch``, ``setLevel`` and ``setPurifierMode``. Answers carry the
cloud's codes and, for bypassV2, its double wrapping (``result: {code, result: {...}}``).

Faults for tests: HTTP 5xx for the next N requests, rate-limit answers (code -11003000, which
pyvesync raises as ``VeSyncRateLimitError``), slow answers, a device that goes offline, and
tokens that expire once. Every request is logged as an :class:`Event` with its monotonic time.
The server runs on its own event loop in a background thread; leaving the ``with`` block stops
it, slow answers included.
"""

from __future__ import annotations

import asyncio
import hashlib
import secrets
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from typing import Any

from aiohttp import web

OK = 0
RATE_LIMITED = -11003000
"""REQUEST_HIGH: pyvesync raises ``VeSyncRateLimitError`` for it."""
TOKEN_EXPIRED = -11001000
PASSWORD_ERROR = -11201022
ACCOUNT_NOT_EXIST = -11202022
DEVICE_OFFLINE = -11300030
DEVICE_NOT_EXIST = -11301000
METHOD_NOT_FOUND = -11004000
PARAMETER_INVALID = 11000000
"""Inner (device) code for a bypass command with bad data."""

AUTH_PATH = "/globalPlatform/api/accountAuth/v1/authByPWDOrOTM"
LOGIN_PATH = "/user/api/accountManage/v1/loginByAuthorizeCode4Vesync"
DEVICES_PATH = "/cloud/v1/deviceManaged/devices"
BYPASS_PATH = "/cloud/v2/deviceManaged/bypassV2"
ENDPOINTS = {AUTH_PATH: "auth", LOGIN_PATH: "login", DEVICES_PATH: "devices",
             BYPASS_PATH: "bypassV2"}

CORE_200S_LEVELS = (1, 2, 3)
CORE_200S_MODES = ("manual", "sleep")
SET_METHODS = ("setSwitch", "setLevel", "setPurifierMode")


@dataclass
class Account:
    email: str
    password: str
    account_id: str
    cids: list[str] = field(default_factory=list)


@dataclass
class EmulatedPurifier:
    """One Core 200S as the cloud sees it; its state changes with the commands it gets."""

    cid: str
    uuid: str
    name: str
    device_type: str = "Core200S"
    online: bool = True
    enabled: bool = False
    level: int = 1
    mode: str = "manual"
    filter_life: int = 95
    display: bool = True
    child_lock: bool = False
    night_light: str = "off"
    firmware: str = "2.0.11"


@dataclass(frozen=True)
class Event:
    """One request the cloud received and how it answered."""

    t_s: float
    """``time.monotonic()`` when the request arrived."""
    endpoint: str
    """``auth``, ``login``, ``devices``, ``bypassV2`` (or the path when unknown)."""
    method: str = ""
    """The bypassV2 payload method (``setLevel``, ...)."""
    data: dict[str, Any] = field(default_factory=dict)
    cid: str = ""
    status: int = 200
    code: int = OK
    """The outer cloud code of the answer (0 when it was accepted)."""


@dataclass
class _Fault:
    remaining: int
    only: str | None
    value: float = 0.0

    def take(self, endpoint: str) -> bool:
        if self.remaining <= 0 or (self.only is not None and self.only != endpoint):
            return False
        self.remaining -= 1
        return True


class VesyncCloud:
    """The local cloud; a context manager whose ``url`` is ``http://127.0.0.1:PORT``."""

    def __init__(self, host: str = "127.0.0.1"):
        self.host = host
        self.url = ""
        self._lock = threading.Lock()
        self._accounts: dict[str, Account] = {}
        self._devices: dict[str, EmulatedPurifier] = {}
        self._codes: dict[str, str] = {}  # authorizeCode -> e-mail
        self._tokens: dict[str, str] = {}  # token -> e-mail
        self._events: list[Event] = []
        self._faults: list[tuple[str, _Fault]] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stopping: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    # -- accounts and devices --------------------------------------------------------------

    def add_account(self, email: str, password: str) -> Account:
        with self._lock:
            account = Account(email, password, str(1000000 + len(self._accounts)))
            self._accounts[email] = account
            return account

    def add_purifier(self, email: str, name: str = "Lab purifier", *, cid: str | None = None,
                     device_type: str = "Core200S", online: bool = True) -> EmulatedPurifier:
        """Put a purifier on the account of ``email``."""
        with self._lock:
            cid = cid or "vs" + secrets.token_hex(14)
            device = EmulatedPurifier(cid, secrets.token_hex(16), name, device_type, online)
            self._devices[cid] = device
            self._accounts[email].cids.append(cid)
            return device

    def device(self, cid: str) -> EmulatedPurifier:
        """A copy of the device's state now."""
        with self._lock:
            return EmulatedPurifier(**vars(self._devices[cid]))

    @property
    def events(self) -> list[Event]:
        with self._lock:
            return list(self._events)

    def commands(self, cid: str | None = None) -> list[Event]:
        """The accepted bypassV2 set commands, in order (for ``cid`` only when given)."""
        return [e for e in self.events if e.endpoint == "bypassV2" and e.method in SET_METHODS
                and e.code == OK and e.status == 200 and (cid is None or e.cid == cid)]

    # -- faults -----------------------------------------------------------------------------

    def fail_next(self, count: int, status: int = 503, *, only: str | None = None) -> None:
        """Answer the next ``count`` requests (to endpoint ``only`` if given) with ``status``."""
        self._add_fault("status", _Fault(count, only, status))

    def rate_limit_next(self, count: int, *, only: str | None = None) -> None:
        """Answer the next ``count`` requests with the cloud's rate-limit code."""
        self._add_fault("rate", _Fault(count, only))

    def delay_next(self, delay_s: float, count: int = 1, *, only: str | None = None) -> None:
        """Hold the answers to the next ``count`` requests for ``delay_s``."""
        self._add_fault("delay", _Fault(count, only, delay_s))

    def expire_tokens(self) -> None:
        """Every token issued so far is rejected once; a fresh login gets a working one."""
        with self._lock:
            self._tokens.clear()

    def set_online(self, cid: str, online: bool) -> None:
        with self._lock:
            self._devices[cid].online = online

    def _add_fault(self, kind: str, fault: _Fault) -> None:
        with self._lock:
            self._faults.append((kind, fault))

    def _take_fault(self, kind: str, endpoint: str) -> _Fault | None:
        with self._lock:
            return next((f for k, f in self._faults if k == kind and f.take(endpoint)), None)

    # -- lifecycle --------------------------------------------------------------------------

    def __enter__(self) -> VesyncCloud:
        self._thread = threading.Thread(target=self._serve_in_thread, name="vesync-cloud",
                                        daemon=True)
        self._thread.start()
        if not self._ready.wait(10.0) or self._error is not None:
            self.__exit__()
            raise RuntimeError(f"the VeSync emulator did not start: {self._error}")
        return self

    def __exit__(self, *exc: object) -> None:
        if self._loop is not None and self._stopping is not None and self._loop.is_running():
            self._loop.call_soon_threadsafe(self._stopping.set)
        if self._thread is not None:
            self._thread.join(10.0)
            self._thread = None

    def _serve_in_thread(self) -> None:
        loop = asyncio.new_event_loop()
        self._loop = loop
        try:
            loop.run_until_complete(self._serve())
        except BaseException as exc:  # reported to __enter__
            self._error = exc
            self._ready.set()
        finally:
            loop.close()

    async def _serve(self) -> None:
        self._stopping = asyncio.Event()
        app = web.Application()
        app.router.add_post("/{path:.*}", self._handle)
        runner = web.AppRunner(app, access_log=None, shutdown_timeout=1.0)
        await runner.setup()
        try:
            site = web.TCPSite(runner, self.host, 0)
            await site.start()
            port = runner.addresses[0][1]
            self.url = f"http://{self.host}:{port}"
            self._ready.set()
            await self._stopping.wait()
        finally:
            await runner.cleanup()

    # -- requests ---------------------------------------------------------------------------

    async def _handle(self, request: web.Request) -> web.Response:
        arrived_s = time.monotonic()
        endpoint = ENDPOINTS.get(request.path, request.path)
        try:
            body = await request.json()
        except ValueError:
            body = {}
        payload = body.get("payload") if isinstance(body.get("payload"), dict) else {}
        method, data = str(payload.get("method", "")), dict(payload.get("data") or {})
        cid = str(body.get("cid", ""))

        def log(status: int, code: int) -> None:
            with self._lock:
                self._events.append(Event(arrived_s, endpoint, method, data, cid, status, code))

        delay = self._take_fault("delay", endpoint)
        if delay is not None:
            with suppress(TimeoutError):  # the wait ends early when the cloud stops
                await asyncio.wait_for(self._stopping.wait(), delay.value)
        failure = self._take_fault("status", endpoint)
        if failure is not None:
            log(int(failure.value), OK)
            return web.Response(status=int(failure.value), text="emulated server error")
        if self._take_fault("rate", endpoint) is not None:
            log(200, RATE_LIMITED)
            return web.json_response(_answer(RATE_LIMITED, "request too frequent"))
        handler = {"auth": self._auth, "login": self._login, "devices": self._device_list,
                   "bypassV2": self._bypass}.get(endpoint)
        if handler is None:
            log(404, OK)
            return web.Response(status=404, text="no such endpoint")
        with self._lock:
            answer = handler(body, method, data)
        log(200, answer["code"])
        return web.json_response(answer)

    def _auth(self, body: dict, method: str, data: dict) -> dict:
        account = self._accounts.get(str(body.get("email", "")))
        if account is None:
            return _answer(ACCOUNT_NOT_EXIST, "account does not exist")
        if body.get("password") != hashlib.md5(account.password.encode()).hexdigest():  # noqa: S324
            return _answer(PASSWORD_ERROR, "password error")
        code = secrets.token_hex(8)
        self._codes[code] = account.email
        return _answer(OK, "request success",
                       {"accountID": account.account_id, "authorizeCode": code})

    def _login(self, body: dict, method: str, data: dict) -> dict:
        email = self._codes.pop(str(body.get("authorizeCode", "")), None)
        if email is None:
            return _answer(-11000000, "authorize code invalid")
        token = secrets.token_hex(16)
        self._tokens[token] = email
        account = self._accounts[email]
        return _answer(OK, "request success", {
            "accountID": account.account_id, "token": token, "countryCode": "US",
            "acceptLanguage": "en", "currentRegion": "US"})

    def _account_of(self, body: dict) -> Account | None:
        email = self._tokens.get(str(body.get("token", "")))
        account = self._accounts.get(email) if email else None
        if account is None or str(body.get("accountID", "")) != account.account_id:
            return None
        return account

    def _device_list(self, body: dict, method: str, data: dict) -> dict:
        account = self._account_of(body)
        if account is None:
            return _answer(TOKEN_EXPIRED, "token expired")
        items = [_list_item(self._devices[cid]) for cid in account.cids]
        return _answer(OK, "request success",
                       {"total": len(items), "pageSize": 100, "pageNo": 1, "list": items})

    def _bypass(self, body: dict, method: str, data: dict) -> dict:
        account = self._account_of(body)
        if account is None:
            return _answer(TOKEN_EXPIRED, "token expired")
        cid = str(body.get("cid", ""))
        if cid not in account.cids:
            return _answer(DEVICE_NOT_EXIST, "device does not exist")
        device = self._devices[cid]
        if not device.online:
            return _answer(DEVICE_OFFLINE, "device offline")
        if method == "getPurifierStatus":
            return _bypass_answer(OK, _status_of(device))
        if method == "setSwitch":
            device.enabled = bool(data.get("enabled"))
        elif method == "setLevel":
            if data.get("level") not in CORE_200S_LEVELS or data.get("type") != "wind":
                return _bypass_answer(PARAMETER_INVALID, {})
            device.enabled, device.level, device.mode = True, int(data["level"]), "manual"
        elif method == "setPurifierMode":
            if data.get("mode") not in CORE_200S_MODES:
                return _bypass_answer(PARAMETER_INVALID, {})
            device.enabled, device.mode = True, str(data["mode"])
        else:
            return _answer(METHOD_NOT_FOUND, f"method {method!r} not found")
        return _bypass_answer(OK, {})


def _answer(code: int, msg: str, result: dict | None = None) -> dict:
    answer: dict[str, Any] = {"traceId": str(time.time_ns()), "code": code, "msg": msg,
                              "module": None, "stacktrace": None}
    if result is not None:
        answer["result"] = result
    return answer


def _bypass_answer(inner_code: int, inner: dict) -> dict:
    """bypassV2 wraps twice: the cloud's code outside, the device's code and result inside."""
    return _answer(OK, "request success", {"traceId": str(time.time_ns()), "code": inner_code,
                                           "result": inner})


def _list_item(device: EmulatedPurifier) -> dict:
    return {
        "deviceRegion": "US", "isOwner": True, "deviceName": device.name, "deviceImg": "",
        "cid": device.cid, "uuid": device.uuid, "macID": "", "subDeviceNo": None,
        "deviceType": device.device_type, "type": "wifi-air",
        "configModule": f"WiFiBTOnboardingNotify_AirPurifier_{device.device_type}_US",
        "connectionType": "WiFi+BTOnboarding+BTNotify", "currentFirmVersion": device.firmware,
        "deviceStatus": "on" if device.enabled else "off",
        "connectionStatus": "online" if device.online else "offline",
        "mode": device.mode, "speed": None, "extension": None,
    }


def _status_of(device: EmulatedPurifier) -> dict:
    return {
        "enabled": device.enabled, "filter_life": device.filter_life, "mode": device.mode,
        "level": device.level if device.enabled else 0, "device_error_code": 0,
        "display": device.display, "child_lock": device.child_lock,
        "night_light": device.night_light,
        "configuration": {"display": device.display, "display_forever": False},
    }


@contextmanager
def pyvesync_pointed_at(url: str) -> Iterator[None]:
    """Send every pyvesync region to ``url`` inside the block; the real cloud again after.

    pyvesync 3.6 ignores ``const.API_BASE_URL`` and reads ``const.REGION_API_MAP``, which its
    ``vesync`` module holds by reference, so the dict is changed in place, never replaced.
    """
    from pyvesync import const

    saved = dict(const.REGION_API_MAP)
    for region in saved:
        const.REGION_API_MAP[region] = url.rstrip("/")
    try:
        yield
    finally:
        const.REGION_API_MAP.clear()
        const.REGION_API_MAP.update(saved)
