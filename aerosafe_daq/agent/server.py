"""The agent's side of the rover agent protocol (``docs/agent-protocol.md``, the specification).

One :class:`Agent` per rover holds the protocol's logic and its motion backend (see
:mod:`aerosafe_daq.agent.backends`); a transport feeds it lines: :class:`AgentServer` (TCP, a
thread per connection, at most ``max_connections`` of them) or :class:`SerialAgentServer` (one
serial port). A ``goto`` runs in its own thread so the connection keeps reading: ``stop``,
``pose`` and ``ping`` are answered while the rover drives.

Only a request that carries the agent's token is carried out (compared in constant time); one
without it is answered ``unauthorized`` and its TCP connection closed. A connection with no
authorized request for ``idle_timeout_s`` (and no goto of its own under way) is closed, so a
silent client cannot hold one of the few places.
"""

from __future__ import annotations

import contextlib
import hmac
import socket
import socketserver
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

from .. import __version__
from . import (
    DEFAULT_PORT,
    SERIAL_BAUDRATE,
    AgentConfigError,
    CommandError,
    LineSplitter,
    Request,
    answer_error,
    answer_ok,
    encode,
    parse_request,
    pose_to_wire,
)
from .backends import BackendOptions, MotionBackend, open_backend

__all__ = ["Agent", "AgentServer", "BackendOptions", "MotionBackend", "SerialAgentServer",
           "open_backend", "open_server", "serve_lines"]

DEFAULT_HOST = "127.0.0.1"
DEFAULT_GOTO_TIMEOUT_S = 120.0
DEFAULT_MAX_CONNECTIONS = 8
"""Clients served at once: the engine needs one per rover; more are refused at once."""
DEFAULT_IDLE_TIMEOUT_S = 60.0
"""A connection without an authorized request for this long is closed (the engine's client
opens it again on its next request)."""
HALT_LIMIT_S = 5.0
"""How long a backend may take to halt after ``stop()`` before the agent reports ``internal``."""


class Connection(Protocol):
    """One client's byte stream, as the agent sees it."""

    peer: str

    def send(self, answer: dict[str, Any]) -> None:
        """Write one answer line; never raises (a gone client just misses it)."""


class Agent:
    """The protocol's logic for one rover, shared by all of its connections; ``token`` is the
    shared secret every request must carry."""

    def __init__(self, backend: MotionBackend, *, token: str,
                 goto_timeout_s: float = DEFAULT_GOTO_TIMEOUT_S):
        if not token:
            raise AgentConfigError("the agent needs a token (a shared secret): none given")
        self.backend = backend
        self.goto_timeout_s = goto_timeout_s
        self._token = token.encode()
        self._lock = threading.Lock()
        self._move: _Move | None = None

    def handle_line(self, line: bytes | None, conn: Connection) -> bool | None:
        """Answer one line (``None``: a line over the length limit). True when it was an
        authorized request, False when it lacked the token (the connection should end), None
        for anything else (an empty or malformed line)."""
        try:
            request = parse_request(line)
        except CommandError as exc:
            conn.send(answer_error(exc.request_id, exc.code, str(exc)))
            return None
        if request is None:  # an empty line
            return None
        given = (request.token or "").encode()
        if not hmac.compare_digest(given, self._token):
            why = "carries a wrong token" if request.token else "carries no token"
            conn.send(answer_error(request.id, "unauthorized", f"{request.cmd} {why}; nothing "
                                   "done (send the agent's token in each request)"))
            return False
        try:
            self._dispatch(request, conn)
        except CommandError as exc:
            conn.send(answer_error(request.id, exc.code, str(exc), self._pose_or_none()))
        except Exception as exc:  # a backend bug must not cost the connection
            conn.send(answer_error(request.id, "internal", f"{type(exc).__name__}: {exc}"))
        return True

    def driving_for(self, conn: Connection) -> bool:
        """Whether a goto that ``conn`` asked for is under way."""
        move = self._current()
        return move is not None and move.conn is conn

    def disconnected(self, conn: Connection) -> None:
        """The client went away: a goto it asked for is stopped (a rover is never left driving
        for a controller that is gone)."""
        move = self._current()
        if move is not None and move.conn is conn:
            move.halt("disconnect")

    def halt(self) -> None:
        """Stop any motion (at shutdown)."""
        move = self._current()
        if move is not None:
            move.halt("shutdown")
        else:
            self.backend.stop()

    def info(self) -> dict[str, Any]:
        return {"software": f"aerosafe-daq {__version__}", "backend": self.backend.name,
                "detail": self.backend.describe()}

    def _dispatch(self, request: Request, conn: Connection) -> None:
        if request.cmd == "ping":
            conn.send(answer_ok(request.id, time_ns=time.time_ns(), agent=self.info()))
        elif request.cmd == "pose":
            conn.send(answer_ok(request.id, pose=self._pose_or_none()))
        elif request.cmd == "stop":
            move = self._current()
            if move is not None and not move.halt("stop"):
                raise CommandError("internal", f"the rover did not halt within {HALT_LIMIT_S:g} s "
                                   "of stop: cut its motor power")
            self.backend.stop()
            conn.send(answer_ok(request.id, pose=pose_to_wire(self.backend.pose())))
        else:
            self._start_goto(request, conn)

    def _start_goto(self, request: Request, conn: Connection) -> None:
        cell, heading = request.args["cell"], request.args["heading"]
        timeout_s = request.args.get("timeout_s", self.goto_timeout_s)
        with self._lock:
            current = self._move
            if current is not None:
                raise CommandError("busy", f"the rover is driving to {list(current.cell)} "
                                   f"(goto id {current.request_id} from {current.conn.peer}); "
                                   "send stop first or wait for that answer")
            move = _Move(self, conn, request.id, cell, heading, timeout_s)
            move.start()
            self._move = move

    def _current(self) -> _Move | None:
        with self._lock:
            return self._move

    def _finished(self, move: _Move) -> None:
        with self._lock:
            if self._move is move:
                self._move = None

    def _pose_or_none(self) -> dict[str, Any] | None:
        """The pose for an answer; ``moving`` is true from the moment a goto is accepted."""
        try:
            pose = pose_to_wire(self.backend.pose())
        except Exception:
            return None
        if self._move is not None:
            pose["moving"] = True
        return pose


_HALT_MESSAGES = {
    "stop": "stopped by a stop command",
    "disconnect": "stopped: the client that sent it disconnected",
    "shutdown": "stopped: the agent is shutting down",
}


class _Move:
    """One goto: the backend drives in ``_drive``; ``_run`` watches the timeout and answers."""

    def __init__(self, agent: Agent, conn: Connection, request_id: int, cell: tuple[int, int],
                 heading: str, timeout_s: float):
        self.agent, self.conn, self.request_id = agent, conn, request_id
        self.cell, self.heading, self.timeout_s = cell, heading, timeout_s
        self.reason: str | None = None
        self.thread = threading.Thread(target=self._run, name=f"agent-goto-{request_id}",
                                       daemon=True)
        self._driver = threading.Thread(target=self._drive, name=f"agent-drive-{request_id}",
                                        daemon=True)
        self._outcome: dict[str, Any] = {}
        self._reason_lock = threading.Lock()

    def halt(self, reason: str) -> bool:
        """Stop the drive (first reason wins) and wait until answered; False if it won't halt."""
        with self._reason_lock:
            self.reason = self.reason or reason
        deadline = time.monotonic() + HALT_LIMIT_S
        while self._driver.is_alive() and time.monotonic() < deadline:
            self.agent.backend.stop()  # again and again: a stop may land before goto begins
            self._driver.join(0.02)
        if threading.current_thread() is not self.thread:
            self.thread.join(HALT_LIMIT_S)
        return not self._driver.is_alive()

    def _drive(self) -> None:
        try:
            self._outcome["arrived"] = self.agent.backend.goto(self.cell, self.heading)
        except CommandError as exc:
            self._outcome["refused"] = exc
        except Exception as exc:
            self._outcome["crash"] = exc

    def start(self) -> None:
        self._driver.start()  # before any halt() can look at it
        self.thread.start()

    def _run(self) -> None:
        self._driver.join(self.timeout_s)
        if self._driver.is_alive():
            self.halt("timeout")
        answer = self._answer()
        self.agent._finished(self)
        self.conn.send(answer)

    def _answer(self) -> dict[str, Any]:
        try:
            pose: dict[str, Any] | None = pose_to_wire(self.agent.backend.pose())
        except Exception:
            pose = None
        rid, where = self.request_id, f"goto {list(self.cell)} {self.heading}"
        if self._driver.is_alive():
            return answer_error(rid, "internal", f"{where}: the rover did not halt within "
                                f"{HALT_LIMIT_S:g} s of stop: cut its motor power", pose)
        if "refused" in self._outcome:
            exc = self._outcome["refused"]
            return answer_error(rid, exc.code, str(exc), pose)
        if "crash" in self._outcome:
            exc = self._outcome["crash"]
            return answer_error(rid, "internal", f"{where}: {type(exc).__name__}: {exc}", pose)
        if self._outcome.get("arrived"):
            return answer_ok(rid, pose=pose)
        if self.reason == "timeout":
            return answer_error(rid, "timeout", f"{where}: not there within {self.timeout_s:g} s; "
                                "stopped", pose)
        if self.reason in _HALT_MESSAGES:
            return answer_error(rid, "stopped", f"{where}: {_HALT_MESSAGES[self.reason]}", pose)
        return answer_error(rid, "blocked", f"{where}: the rover stopped short (obstacle)", pose)


def serve_lines(agent: Agent, conn: Connection, read: Callable[[], bytes | None], *,
                on_request: Callable[[bool | None], bool] | None = None) -> None:
    """Feed ``agent`` the lines read from a stream until ``read`` returns None (end), or
    ``on_request`` (given what :meth:`Agent.handle_line` said) returns False."""
    splitter = LineSplitter()
    try:
        while (chunk := read()) is not None:
            for line in splitter.feed(chunk):
                outcome = agent.handle_line(line, conn)
                if on_request is not None and not on_request(outcome):
                    return
    finally:
        agent.disconnected(conn)


class _StreamConnection:
    def __init__(self, peer: str, write: Callable[[bytes], Any]):
        self.peer = peer
        self._write = write
        self._lock = threading.Lock()

    def send(self, answer: dict[str, Any]) -> None:
        # A failed write means the client is gone; its reader notices and ends the connection.
        with self._lock, contextlib.suppress(Exception):
            self._write(encode(answer))


class _Handler(socketserver.BaseRequestHandler):
    def handle(self) -> None:
        owner: AgentServer = self.server.owner  # type: ignore[attr-defined]
        sock: socket.socket = self.request
        host, port = self.client_address[:2]
        conn = _StreamConnection(f"{host}:{port}", sock.sendall)
        agent, idle_s = owner.agent, owner.idle_timeout_s
        deadline = time.monotonic() + idle_s

        def read() -> bytes | None:
            nonlocal deadline
            while True:
                sock.settimeout(max(0.01, deadline - time.monotonic()))
                try:
                    return sock.recv(4096) or None
                except TimeoutError:
                    if not agent.driving_for(conn):  # idle: the place goes to another client
                        return None
                    deadline = time.monotonic() + idle_s  # its goto will answer: not idle
                except OSError:
                    return None

        def on_request(outcome: bool | None) -> bool:
            nonlocal deadline
            if outcome:
                deadline = time.monotonic() + idle_s
            return outcome is not False

        try:
            serve_lines(agent, conn, read, on_request=on_request)
        finally:
            owner._untrack(sock)


class _TcpServer(socketserver.ThreadingTCPServer):
    allow_reuse_address = True
    request_queue_size = 64  # a burst of clients waits to be refused, not for SYN retries

    def process_request(self, request, client_address) -> None:
        """A thread for the connection while there is a place; else refused at once."""
        owner: AgentServer = self.owner  # type: ignore[attr-defined]
        refusal = owner._track(request)
        if refusal is None:
            super().process_request(request, client_address)
            return
        with contextlib.suppress(OSError):
            request.setblocking(False)
            request.send(encode(answer_error(None, "too_many_clients", refusal)))
        self.shutdown_request(request)


class AgentServer:
    """Serves ``backend`` on ``host:port`` (port 0 picks a free one) until :meth:`close`."""

    def __init__(self, backend: MotionBackend, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 *, token: str, goto_timeout_s: float = DEFAULT_GOTO_TIMEOUT_S,
                 max_connections: int = DEFAULT_MAX_CONNECTIONS,
                 idle_timeout_s: float = DEFAULT_IDLE_TIMEOUT_S):
        if max_connections < 1 or idle_timeout_s <= 0:
            raise AgentConfigError(f"max_connections {max_connections} and idle timeout "
                                   f"{idle_timeout_s:g} s: use at least 1 and more than 0 s")
        self.agent = Agent(backend, token=token, goto_timeout_s=goto_timeout_s)
        self.max_connections, self.idle_timeout_s = max_connections, float(idle_timeout_s)
        try:
            self._server = _TcpServer((host, port), _Handler)
        except OSError as exc:
            raise AgentConfigError(f"cannot listen on {host}:{port}: {exc.strerror}; pick "
                                   "another --listen address") from None
        self._server.owner = self  # type: ignore[attr-defined]
        self._socks: set[socket.socket] = set()
        self._lock = threading.Lock()
        self._closing = False
        self._serving = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def address(self) -> tuple[str, int]:
        host, port = self._server.server_address[:2]
        return (host, port)

    def serve_forever(self) -> None:
        """Answer clients until :meth:`close` (from another thread) or Ctrl-C."""
        self._serving.set()
        try:
            self._server.serve_forever(poll_interval=0.05)
        finally:
            self._serving.clear()

    def start(self) -> AgentServer:
        """Serve in a background thread; returns self."""
        self._thread = threading.Thread(target=self.serve_forever, name="agent-server")
        self._thread.start()
        self._serving.wait(5)
        return self

    def close(self) -> None:
        """Stop the rover, drop every client, stop listening; joins every thread it started."""
        with self._lock:
            self._closing = True
            socks = list(self._socks)
        if self._serving.is_set() and threading.current_thread() is not self._thread:
            self._server.shutdown()
        self.agent.halt()
        for sock in socks:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
        self._server.server_close()  # joins the connection threads
        if self._thread is not None:
            self._thread.join()

    def _track(self, sock: socket.socket) -> str | None:
        """Take a place for ``sock``; None when taken, else why not."""
        with self._lock:
            if self._closing:
                return "the agent is shutting down"
            if len(self._socks) >= self.max_connections:
                return (f"the agent serves at most {self.max_connections} connections at once "
                        "and all are taken; close one (or raise --max-connections)")
            self._socks.add(sock)
            return None

    def _untrack(self, sock: socket.socket) -> None:
        with self._lock:
            self._socks.discard(sock)

    def __enter__(self) -> AgentServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SerialAgentServer:
    """Serves ``backend`` on one serial port (8N1, :data:`SERIAL_BAUDRATE`) until closed."""

    def __init__(self, backend: MotionBackend, port: str, *, token: str,
                 baudrate: int = SERIAL_BAUDRATE,
                 goto_timeout_s: float = DEFAULT_GOTO_TIMEOUT_S):
        try:
            import serial
        except ImportError:
            raise AgentConfigError("serving on a serial port needs pyserial: pip install "
                                   "'aerosafe-daq[hw]'") from None
        self.agent = Agent(backend, token=token, goto_timeout_s=goto_timeout_s)
        try:
            self._port = serial.serial_for_url(port, baudrate=baudrate, timeout=0.05)
        except (serial.SerialException, ValueError) as exc:
            raise AgentConfigError(f"cannot open serial port {port}: {exc}") from None
        self.address = port
        self._closed = threading.Event()
        self._thread: threading.Thread | None = None

    def serve_forever(self) -> None:
        conn = _StreamConnection(self.address, self._port.write)

        def read() -> bytes | None:
            if self._closed.is_set():
                return None
            try:
                return self._port.read(self._port.in_waiting or 1)
            except Exception:
                return None

        serve_lines(self.agent, conn, read)

    def start(self) -> SerialAgentServer:
        self._thread = threading.Thread(target=self.serve_forever, name="agent-serial")
        self._thread.start()
        return self

    def close(self) -> None:
        self._closed.set()
        self.agent.halt()
        if self._thread is not None:
            self._thread.join()
        self._port.close()

    def __enter__(self) -> SerialAgentServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_server(listen: str, backend: MotionBackend, *, token: str,
                goto_timeout_s: float = DEFAULT_GOTO_TIMEOUT_S,
                max_connections: int = DEFAULT_MAX_CONNECTIONS,
                idle_timeout_s: float = DEFAULT_IDLE_TIMEOUT_S
                ) -> AgentServer | SerialAgentServer:
    """``host:port`` -> a TCP server, ``serial:PORT`` -> a serial one (not yet serving)."""
    if listen.startswith("serial:"):
        return SerialAgentServer(backend, listen.removeprefix("serial:"), token=token,
                                 goto_timeout_s=goto_timeout_s)
    host, port = split_host_port(listen)
    return AgentServer(backend, host, port, token=token, goto_timeout_s=goto_timeout_s,
                       max_connections=max_connections, idle_timeout_s=idle_timeout_s)


def split_host_port(address: str) -> tuple[str, int]:
    """``"127.0.0.1:7300"`` or ``"[::1]:7300"`` -> (host, port)."""
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise AgentConfigError(f"address {address!r}: write HOST:PORT (e.g. 127.0.0.1:7300) or "
                               "serial:/dev/ttyUSB0")
    return host.strip("[]"), int(port)
