"""``rover-agent``: a rover driven by ``aerosafe agent``, over TCP or a serial port.

The wire protocol is ``docs/agent-protocol.md``; framing and message vocabulary come from
:mod:`aerosafe_daq.agent`, shared with the agent itself. One background thread reads the
agent's answers and hands each to the request with the same id, so ``stop()`` from one thread
preempts a ``goto()`` blocked in another. Timeouts are real time (the network is), whatever
clock the engine runs on. Every request carries the agent's token, read from the entry's
``token_file``, else from the file ``AEROSAFE_AGENT_TOKEN_FILE`` names (or
``AEROSAFE_AGENT_TOKEN``) in the device context's environment.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import os
import socket
import threading
import time
from typing import Any

from ..agent import (
    SERIAL_BAUDRATE,
    TOKEN_FILE_ENV,
    AgentConfigError,
    LineSplitter,
    encode,
    load_token,
    pose_from_wire,
)
from .base import (
    DeviceBase,
    DeviceError,
    DeviceInfo,
    DeviceNotConnectedError,
    DeviceTimeoutError,
    Pose,
)

CONNECT_TIMEOUT_S = 3.0
QUICK_TIMEOUT_S = 3.0
"""How long ``ping``, ``pose`` and ``stop`` may take to be answered."""

_HINTS = {
    "unreachable_cell": "pick an accessible cell of the testbed",
    "blocked": "clear the rover's path or pick another cell",
    "busy": "wait for the running goto or send stop first",
    "timeout": "raise the rover's timeout in the device profile or check its path",
    "stopped": "a stop command or the agent halted it; send goto again to go on",
    "bad_request": "this toolkit and the agent disagree on the protocol: run the same version",
    "unknown_cmd": "this toolkit and the agent disagree on the protocol: run the same version",
    "internal": "see the agent's log on the rover",
    "unauthorized": f"point {TOKEN_FILE_ENV} at a copy of the agent's token file (aerosafe "
                    "agent says where it is on the rover)",
    "too_many_clients": "another program holds the agent's connections; close it or raise the "
                        "agent's --max-connections",
}


class _LinkLost(Exception):
    """The byte stream to the agent ended while a request waited."""


class _TcpLink:
    def __init__(self, host: str, port: int):
        self._sock = socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S)
        self._sock.settimeout(None)
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.alive = True

    def read(self) -> bytes | None:
        try:
            return self._sock.recv(4096) or None
        except OSError:
            return None

    def write(self, data: bytes) -> None:
        self._sock.sendall(data)

    def interrupt(self) -> None:
        with contextlib.suppress(OSError):
            self._sock.shutdown(socket.SHUT_RDWR)

    def close(self) -> None:
        self._sock.close()


class _SerialLink:
    def __init__(self, url: str):
        try:
            import serial
        except ImportError:
            raise DeviceError("a serial: rover address needs pyserial: pip install "
                              "'aerosafe-daq[hw]'") from None
        self._port = serial.serial_for_url(url, baudrate=SERIAL_BAUDRATE, timeout=0.05,
                                           write_timeout=CONNECT_TIMEOUT_S)
        self._stopped = False
        self.alive = True
        self.write(b"\n")  # ends any partial line left in the agent's buffer

    def read(self) -> bytes | None:
        if self._stopped:
            return None
        try:
            return self._port.read(self._port.in_waiting or 1)
        except Exception:  # pyserial raises SerialException or OSError when the port goes
            return None

    def write(self, data: bytes) -> None:
        self._port.write(data)

    def interrupt(self) -> None:
        self._stopped = True

    def close(self) -> None:
        self._port.close()


class AgentRover(DeviceBase):
    """A :class:`~aerosafe_daq.devices.base.Rover` whose agent listens at ``settings.address``.

    ``goto`` waits ``settings.timeout`` seconds (the agent is told the same and stops the rover
    when it is up); a dropped connection is reopened once per request before giving up."""

    driver = "rover-agent"
    GOTO_GRACE_S = 2.0
    """Extra wait for a goto answer beyond its timeout (network, halting) before giving up."""

    def __init__(self, role: str, settings: Any, context: Any = None):
        super().__init__(role)
        self.address: str = settings.address
        self.timeout_s = float(settings.timeout)
        self.speed_m_per_s = float(settings.speed)
        self.clock = getattr(context, "clock", None)
        environ = getattr(context, "environ", None)
        self._environ = os.environ if environ is None else environ
        self._token: str | None = None
        self._token_file: str | None = getattr(settings, "token_file", None)
        """A profile entry that names its token file (a later schema) wins over the
        environment."""
        self._refused: str = ""
        """The agent's last word before it closed a connection of ours (id null)."""
        self._ids = itertools.count(1)
        self._cond = threading.Condition()
        self._answers: dict[int, dict[str, Any] | None] = {}
        self._link: _TcpLink | _SerialLink | None = None
        self._reader: threading.Thread | None = None
        self._link_lock = threading.Lock()
        self._agent: dict[str, Any] = {}

    # ---- Device ---------------------------------------------------------------------------
    def connect(self) -> None:
        try:
            self._token = load_token(self._environ, self._token_file)
        except AgentConfigError as exc:
            raise DeviceNotConnectedError(str(exc), role=self.role) from None
        if self._token is None:
            raise DeviceNotConnectedError(
                f"rover agent at {self.address}: no token to send it; {_HINTS['unauthorized']}",
                role=self.role)
        with self._link_lock:
            self._open()
        self.connected = True
        try:
            self.ping()
        except DeviceError:
            self.close()
            raise

    def close(self) -> None:
        """Hang up; the agent stops a goto of this connection that is still running."""
        self.connected = False
        with self._link_lock:
            link, reader, self._link, self._reader = self._link, self._reader, None, None
        if link is not None:
            link.interrupt()
            if reader is not None:
                reader.join()
            link.close()

    def describe(self) -> DeviceInfo:
        agent = self._agent
        return DeviceInfo(self.driver, self.role, firmware=str(agent.get("software", "")),
                          product=f"aerosafe agent, {agent['backend']} backend"
                          if "backend" in agent else "",
                          detail={"address": self.address, "agent": agent})

    # ---- Rover ----------------------------------------------------------------------------
    def ping(self) -> float:
        began = time.perf_counter()
        answer = self._call("ping", {}, QUICK_TIMEOUT_S)
        rtt_s = time.perf_counter() - began
        if isinstance(answer.get("agent"), dict):
            self._agent = answer["agent"]
        return rtt_s

    def pose(self) -> Pose:
        return self._pose_of(self._call("pose", {}, QUICK_TIMEOUT_S), "pose")

    def stop(self) -> None:
        self._call("stop", {}, QUICK_TIMEOUT_S)

    def goto(self, cell: tuple[int, int], heading: str, timeout_s: float | None = None) -> Pose:
        """Drive to ``cell`` facing ``heading``; the pose on arrival.

        Raises :class:`DeviceTimeoutError` (after sending stop) when not there in time."""
        limit_s = self.timeout_s if timeout_s is None else float(timeout_s)
        target = [int(cell[0]), int(cell[1])]
        what = f"goto {target} {heading}"
        try:
            answer = self._call("goto", {"cell": target, "heading": heading,
                                         "timeout_s": limit_s}, limit_s + self.GOTO_GRACE_S)
        except DeviceTimeoutError as exc:
            stopped = self._stop_quietly()
            then = (f"stopped at {list(stopped.cell)}" if stopped is not None
                    else "stop was not acknowledged: cut its power")
            late = DeviceTimeoutError(f"{what}: not there within {limit_s:g} s (rover agent at "
                                      f"{self.address}); {then}; raise timeout in the device "
                                      "profile or check the rover's path", role=self.role)
            late.code, late.meaning = "timeout", str(exc)
            raise late from exc
        return self._pose_of(answer, what)

    # ---- requests -------------------------------------------------------------------------
    def _call(self, cmd: str, args: dict[str, Any], wait_s: float) -> dict[str, Any]:
        answer = self._request(cmd, args, wait_s)
        if answer.get("ok") is True:
            return answer
        error = answer.get("error") if isinstance(answer.get("error"), dict) else {}
        code = str(error.get("code", "internal"))
        message = str(error.get("message", "no message"))
        hint = _HINTS.get(code, "see the agent's log on the rover")
        kind = {"timeout": DeviceTimeoutError, "unauthorized": DeviceNotConnectedError}.get(
            code, DeviceError)
        exc = kind(f"{cmd}: the rover agent at {self.address} answered {code}: {message}; "
                   f"{hint}", role=self.role)
        exc.code, exc.meaning = code, message  # the protocol's codes are words, not numbers
        raise exc

    def _request(self, cmd: str, args: dict[str, Any], wait_s: float) -> dict[str, Any]:
        self._require()
        reopened = False
        while True:
            with self._link_lock:
                link = self._link
                if link is None or not link.alive:
                    if reopened:
                        raise self._gone("the connection dropped again right after reopening")
                    self._open()
                    reopened, link = True, self._link
            try:
                return self._exchange(link, cmd, args, wait_s)
            except _LinkLost as exc:
                if reopened:
                    raise self._gone(str(exc)) from None

    def _exchange(self, link: _TcpLink | _SerialLink, cmd: str, args: dict[str, Any],
                  wait_s: float) -> dict[str, Any]:
        rid = next(self._ids)
        with self._cond:
            self._answers[rid] = None
        try:
            try:
                with self._link_lock:
                    link.write(encode({"id": rid, "cmd": cmd, **args, "token": self._token}))
            except OSError as exc:
                link.alive = False
                raise _LinkLost(f"sending {cmd} failed: {exc}") from None
            deadline = time.monotonic() + wait_s
            with self._cond:
                while (answer := self._answers[rid]) is None:
                    if not link.alive:
                        raise _LinkLost(f"the connection closed while waiting for {cmd}")
                    left_s = deadline - time.monotonic()
                    if left_s <= 0:
                        raise DeviceTimeoutError(f"no answer to {cmd} from the rover agent at "
                                                 f"{self.address} within {wait_s:g} s; check "
                                                 "that the agent runs", role=self.role)
                    self._cond.wait(left_s)
                return answer
        finally:
            with self._cond:
                self._answers.pop(rid, None)

    def _open(self) -> None:
        """Open the link and start its reader (caller holds ``_link_lock``)."""
        if self._link is not None:  # the dead one: its reader has ended or is ending
            self._link.interrupt()
            if self._reader is not None:
                self._reader.join()
            self._link.close()
            self._link = self._reader = None
        self._refused = ""
        try:
            if self.address.startswith("serial:"):
                link: _TcpLink | _SerialLink = _SerialLink(self.address.removeprefix("serial:"))
            else:
                link = _TcpLink(*_host_port(self.address, self.role))
        except DeviceError:
            raise
        except Exception as exc:  # OSError, serial.SerialException, ValueError from a bad URL
            raise self._gone(str(exc)) from None
        self._link = link
        self._reader = threading.Thread(target=self._read_loop, args=(link,), daemon=True,
                                        name=f"rover-agent-{self.role}")
        self._reader.start()

    def _read_loop(self, link: _TcpLink | _SerialLink) -> None:
        splitter = LineSplitter()
        try:
            while (chunk := link.read()) is not None:
                for line in splitter.feed(chunk):
                    self._deliver(line)
        finally:
            with self._cond:
                link.alive = False
                self._cond.notify_all()

    def _deliver(self, line: bytes | None) -> None:
        try:
            answer = json.loads(line) if line else None
        except ValueError:
            return  # noise on a serial line; the agent never sends it on purpose
        if not isinstance(answer, dict):
            return
        rid = answer.get("id")
        if rid is None and isinstance(answer.get("error"), dict):
            self._refused = str(answer["error"].get("message", ""))[:200]
        with self._cond:
            if isinstance(rid, int) and rid in self._answers:  # late answers are dropped
                self._answers[rid] = answer
                self._cond.notify_all()

    def _stop_quietly(self) -> Pose | None:
        try:
            return self._pose_of(self._call("stop", {}, QUICK_TIMEOUT_S), "stop")
        except DeviceError:
            return None

    def _pose_of(self, answer: dict[str, Any], what: str) -> Pose:
        try:
            return pose_from_wire(answer.get("pose"))
        except ValueError as exc:
            raise DeviceError(f"{what}: the rover agent at {self.address} sent {exc}; run the "
                              "same version of aerosafe on both sides", role=self.role) from None

    def _gone(self, reason: str) -> DeviceNotConnectedError:
        check = ("the cable and that `aerosafe agent --listen serial:...` runs on the rover"
                 if self.address.startswith("serial:")
                 else "that `aerosafe agent` runs on the rover and listens there")
        if self._refused:  # it answered, then hung up: say what it said
            reason, check = f"{reason}; it said: {self._refused}", "that no other client " \
                "holds its connections"
        return DeviceNotConnectedError(f"rover agent at {self.address} is not reachable "
                                       f"({reason}); check {check}", role=self.role)


def _host_port(address: str, role: str) -> tuple[str, int]:
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise DeviceError(f"address {address!r}: write HOST:PORT (e.g. 192.168.1.20:7300) or "
                          "serial:/dev/ttyUSB0", role=role)
    return host.strip("[]"), int(port)
