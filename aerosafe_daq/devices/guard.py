"""The relay guard: a child process that owns the relay hardware, so that the relays go off
when the engine dies in a way it cannot act on (kill -9, a segfault, the OOM killer).

The engine starts one guard per process (``python -m aerosafe_daq.devices.guard``) when it
connects its first guarded relay, and stops it when it closes its last. The guard opens the
real :class:`~.relay.LcusRelay` and :class:`~.relay.GpioRelay` itself, each with its
:class:`~.relay.Watchdog` on the real clock, so ``max_on`` holds even while the engine hangs;
relays on one LCUS board share one serial connection there, as they do in-process.
They talk one JSON object a line, the engine on the guard's stdin, the guard on its stdout::

    {"id": 1, "cmd": "open", "relay": 1, "role": "cougher.fog", "driver": "relay-lcus",
     "settings": {"port": "/dev/ttyUSB0", "channel": 1, "baudrate": 9600, "max_on": 30.0},
     "watchdog": true}
    {"id": 1, "ok": true, "state": false, "trips": 0}
    {"id": 2, "cmd": "set", "relay": 1, "on": true}          (also "state" and "close")
    {"id": 2, "ok": false, "error": "DeviceNotConnectedError", "message": "lost serial ..."}

An error answer becomes, on the engine's side, the same :class:`~.base.DeviceError` the driver
raised in the guard. When the guard's stdin reaches end of file (the engine is gone: the
kernel closes a dead process's pipes, kill -9 included) or its parent process changes, it
switches every relay off at once, closes the hardware, says so in one line on stderr and exits.
It is started in a session of its own and ignores SIGINT, SIGHUP and SIGQUIT: a terminal's
signals go to the engine, which switches off through the guard. SIGTERM switches off and exits.

If the guard dies while the engine lives, :class:`GuardedRelay` tries to switch the relays off
from the engine's process itself, and every later switching on raises :class:`GuardError`
(a :class:`~.base.DeviceNotConnectedError`: the engine stops the run as for a board unplugged).
What no process can do: a host that loses power leaves a USB board as its power leaves it.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import itertools
import json
import logging
import os
import select
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any, ClassVar

from ..clock import Clock, RealClock
from .base import DeviceError, DeviceNotConnectedError, DeviceTimeoutError
from .relay import GpioRelay, LcusRelay, _RelayBase, _track

if TYPE_CHECKING:
    from .registry import DeviceContext

log = logging.getLogger(__name__)

MODULE = "aerosafe_daq.devices.guard"
DIRECT: dict[str, type[_RelayBase]] = {"relay-lcus": LcusRelay, "relay-gpio": GpioRelay}
"""The in-process drivers the guard runs, by profile driver name."""
START_TIMEOUT_S = 20.0
"""How long the guard may take to start (a Python start and the relay imports: ~0.4 s)."""
OPEN_TIMEOUT_S = 10.0
"""How long opening a relay may take in the guard (gpiozero picks its pin factory)."""
ANSWER_TIMEOUT_S = 5.0
"""How long any other command may take (an LCUS write gives up after 1 s)."""
PARENT_CHECK_S = 0.1
"""How often the guard checks that its parent is still the engine that started it."""
ERRORS: dict[str, type[DeviceError]] = {
    cls.__name__: cls for cls in (DeviceError, DeviceNotConnectedError, DeviceTimeoutError)}
FALLBACK_HINT = "set guard: false on the relay in the device profile to open it in-process"


class GuardError(DeviceNotConnectedError):
    """The relay guard could not start, or died: the relays it held are lost to the engine."""


# -- the engine's side ---------------------------------------------------------------------------
class _GuardWatchdog:
    """The engine's view of a relay's watchdog, which runs in the guard: ``max_on_s`` for
    the pulse check and ``trips`` as the guard last counted them; arming is the guard's."""

    armed = False

    def __init__(self, max_on_s: float | None):
        self.max_on_s = max_on_s
        self.trips = 0

    def arm(self) -> None:
        pass

    def disarm(self) -> None:
        pass

    def check(self) -> None:
        pass


class GuardedRelay(_RelayBase):
    """A ``relay-lcus`` or ``relay-gpio`` relay whose hardware the relay guard process owns.

    Same interface and rules as the direct driver (off after connect and close, ``pulse``,
    ``max_on``); each command is a round trip to the guard (``docs/running.md`` has the cost).
    """

    def __init__(self, role: str, settings: Any, context: DeviceContext, *,
                 watchdog: bool = True):
        super().__init__(role, settings, context, watchdog=False)
        direct = DIRECT[settings.driver]
        self.driver, self.product = direct.driver, direct.product
        self.watchdog = _GuardWatchdog(settings.max_on if watchdog else None)  # type: ignore
        self._guard: _Guard | None = None
        self._handle = 0
        self.off_after_loss = False
        """The guard died and this process switched the relay off itself."""

    @property
    def state(self) -> bool:
        """What the guard says the relay is (its watchdog may have switched it off)."""
        with self._lock:
            if self.connected:
                # on an error, the last known state; switching says why the guard is gone
                with contextlib.suppress(DeviceError):
                    self._ask("state")
            return self._state

    @property
    def watchdog_trips(self) -> int:
        self.state  # noqa: B018 -- asks the guard, which counts the trips
        return self.watchdog.trips

    @property
    def watchdog_tripped(self) -> bool:
        return self.watchdog_trips > 0

    @property
    def guard_pid(self) -> int | None:
        return self._guard.pid if self._guard is not None else None

    def connect(self) -> None:
        """Open the relay in the guard, which switches it off (the guard starts if needed)."""
        with self._lock:
            if self.connected:
                return
            guard = _Guard.acquire(self.role)
            self._guard, self._handle = guard, guard.add(self)
            settings = self.settings.model_dump(mode="json") \
                if hasattr(self.settings, "model_dump") else dict(vars(self.settings))
            try:
                self._ask("open", timeout_s=OPEN_TIMEOUT_S, role=self.role,
                          driver=self.driver, settings=settings,
                          watchdog=self.watchdog.max_on_s is not None)
            except BaseException:
                self._leave_guard()
                raise
            self._state, self.off_after_loss = False, False
            self.connected = True
        _track(self)

    def close(self) -> None:
        """The guard switches the relay off and lets go of it; closing twice is harmless."""
        from .relay import _OPEN, _OPEN_LOCK

        with self._lock:
            if not self.connected:
                return
            try:
                self._ask("close")  # the guard logs it if the relay would not switch off
            except DeviceError as exc:
                if not self.off_after_loss:
                    log.error("%s: could not switch the relay off (%s): switch it off by hand",
                              self.role, exc)
            self._leave_guard()
            self.connected = False
        with _OPEN_LOCK:
            _OPEN.discard(self)

    def _write(self, on: bool) -> None:
        guard = self._guard
        if guard is None:
            raise DeviceNotConnectedError("not connected: call connect() first", role=self.role)
        try:
            self._ask("set", on=on)
        except GuardError:
            if on or not self.off_after_loss:
                raise
            self._state = False  # switched off from here when the guard died: known off

    def _release(self) -> None:
        self._leave_guard()

    def _detail(self) -> dict[str, Any]:
        return {**DIRECT[self.driver].detail_of(self.settings), "guard_pid": self.guard_pid}

    def _ask(self, cmd: str, timeout_s: float = ANSWER_TIMEOUT_S, **fields: Any) -> dict:
        assert self._guard is not None
        answer = self._guard.ask({"cmd": cmd, "relay": self._handle, **fields}, self.role,
                                 timeout_s)
        self._state = bool(answer.get("state", self._state))
        self.watchdog.trips = int(answer.get("trips", self.watchdog.trips))
        return answer

    def _leave_guard(self) -> None:
        guard, self._guard = self._guard, None
        if guard is not None:
            guard.remove(self._handle)

    def _switch_off_directly(self) -> None:
        """The guard is gone: open the hardware here and switch the relay off (best effort)."""
        from .registry import DeviceContext

        direct = DIRECT[self.driver](self.role, self.settings, DeviceContext(), watchdog=False)
        try:
            direct.connect()  # switches off
            direct.close()
        except DeviceError as exc:
            log.error("%s: the relay guard died and the relay could not be switched off from "
                      "the engine either (%s): switch it off by hand", self.role, exc)
            return
        self._state, self.off_after_loss = False, True


class _Guard:
    """The engine's end of one guard process, shared by every guarded relay of the process."""

    _current: ClassVar[_Guard | None] = None
    _current_lock: ClassVar[threading.Lock] = threading.Lock()

    def __init__(self, role: str):
        self.lost = ""
        """Why the guard is gone ("" while it works)."""
        self.relays: dict[int, GuardedRelay] = {}
        self._ids = itertools.count(1)
        self._handles = itertools.count(1)
        self._answers: dict[int, dict] = {}
        self._cond = threading.Condition()
        self._stopping = self._going = False
        root = str(Path(__file__).resolve().parents[2])  # this package, whatever the cwd
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            p for p in (root, os.environ.get("PYTHONPATH", "")) if p)}
        command = [sys.executable, "-m", MODULE, "--parent", str(os.getpid())]
        try:
            self.proc = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                         start_new_session=True, env=env)
        except OSError as exc:
            raise GuardError(f"cannot start the relay guard ({exc}): {FALLBACK_HINT}",
                             role=role) from None
        self.pid = self.proc.pid
        self._reader = threading.Thread(target=self._read, name=f"relay guard {self.pid}",
                                        daemon=True)
        self._reader.start()
        with self._cond:
            self._cond.wait_for(lambda: 0 in self._answers or self.lost, START_TIMEOUT_S)
        if 0 not in self._answers:
            code = self.proc.poll()
            why = (f"no word from it within {START_TIMEOUT_S:g} s" if code is None
                   else f"it exited with code {code}")
            self.stop()
            raise GuardError(f"the relay guard did not start ({why}; its own error, if any, "
                             f"is on stderr): {FALLBACK_HINT}", role=role)

    @classmethod
    def acquire(cls, role: str) -> _Guard:
        """The process's guard, started if there is none (or the last one died)."""
        with cls._current_lock:
            if cls._current is None or cls._current.lost:
                cls._current = cls(role)
                atexit.register(cls._current.stop)
            return cls._current

    def add(self, relay: GuardedRelay) -> int:
        handle = next(self._handles)
        with self._cond:
            self.relays[handle] = relay
        return handle

    def remove(self, handle: int) -> None:
        """Forget a relay; the guard stops once it holds none."""
        with self._cond:
            self.relays.pop(handle, None)
            last = not self.relays
        if last:
            with _Guard._current_lock:
                if _Guard._current is self:
                    _Guard._current = None
            self.stop()

    def ask(self, command: dict, role: str, timeout_s: float) -> dict:
        """Send one command and wait for its answer; an error answer is raised as the driver's
        own DeviceError. Safe from a signal handler interrupting another ask (each command is
        one atomic pipe write; answers are matched by id)."""
        if self.lost:
            raise GuardError(self.lost, role=role)
        request = next(self._ids)
        line = json.dumps({"id": request, **command}).encode() + b"\n"
        try:
            os.write(self.proc.stdin.fileno(), line)  # type: ignore[union-attr]
        except (OSError, ValueError):
            self._gone()
        with self._cond:
            self._cond.wait_for(lambda: request in self._answers or self.lost, timeout_s)
            answer = self._answers.pop(request, None)
        if answer is None:
            if self.lost:
                raise GuardError(self.lost, role=role)
            raise DeviceTimeoutError(f"the relay guard (pid {self.pid}) did not answer "
                                     f"{command['cmd']} within {timeout_s:g} s: check the "
                                     "relay board; the guard's own watchdog still runs",
                                     role=role)
        if not answer.get("ok"):
            cls = ERRORS.get(answer.get("error", ""), DeviceError)
            raise cls(answer.get("message", "the relay guard gave no reason"), role=role)
        return answer

    def stop(self) -> None:
        """Close the guard's stdin: it switches off what it still holds and exits."""
        self._stopping = True
        if self.proc.stdin is not None:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
        try:
            self.proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            log.warning("the relay guard (pid %d) did not stop within 5 s: killed", self.pid)
            self.proc.kill()
            self.proc.wait()
        if threading.current_thread() is not self._reader:
            self._reader.join(timeout=5.0)
        if self.proc.stdout is not None:
            self.proc.stdout.close()

    def _read(self) -> None:
        stdout = self.proc.stdout
        assert stdout is not None
        try:
            for line in stdout:
                try:
                    answer = json.loads(line)
                except ValueError:
                    log.warning("relay guard: unreadable answer %r", line[:80])
                    continue
                with self._cond:
                    self._answers[int(answer.get("id", -1))] = answer
                    self._cond.notify_all()
        except (OSError, ValueError):
            pass
        self._gone()

    def _gone(self) -> None:
        """The guard's pipe closed: stopped by us, or it died. If it died, the relays are
        lost: switch them off from here if we can, and fail every later command."""
        with self._cond:
            if self._going:
                return
            self._going = True
            if self._stopping:
                self.lost = "the relay guard was stopped"
                self._cond.notify_all()
                return
        try:
            code = self.proc.wait(timeout=1.0)
        except subprocess.TimeoutExpired:
            code = None
        how = ("closed its pipe" if code is None else f"was killed by "
               f"{signal.Signals(-code).name}" if code < 0 else f"exited with code {code}")
        lost = (f"the relay guard (pid {self.pid}) {how}: the relays it held are lost; "
                "check them, then run again (aerosafe run --resume SESSION)")
        log.error("%s", lost)
        with self._cond:
            relays = list(self.relays.values())
        for relay in relays:  # before anyone is told: their switching off then knows it is
            relay._switch_off_directly()
        with self._cond:
            self.lost = lost
            self._cond.notify_all()


# -- the guard's side ----------------------------------------------------------------------------
@dataclass
class _GuardContext:
    """What the relay drivers take of a DeviceContext. The guard does not import the registry
    (nor pydantic, through the profile models): it starts faster without."""

    clock: Clock = field(default_factory=RealClock)


class _Stop(BaseException):
    """SIGTERM reached the guard (not an Exception: no command's error handling catches it)."""


def _answer(request: dict, relay: _RelayBase | None = None) -> dict:
    answer: dict[str, Any] = {"id": request.get("id", -1), "ok": True}
    if relay is not None:
        answer.update(state=relay._state, trips=relay.watchdog.trips)
    return answer


def _error(request: dict, exc: BaseException) -> dict:
    if isinstance(exc, DeviceError):
        message = str(exc)
        prefix = f"{exc.role}: " if exc.role else ""
        if prefix and message.startswith(prefix):
            message = message[len(prefix):]
        kind = type(exc).__name__ if type(exc).__name__ in ERRORS else "DeviceError"
    else:
        kind, message = "DeviceError", f"the relay guard failed: {type(exc).__name__}: {exc}"
    return {"id": request.get("id", -1), "ok": False, "error": kind, "message": message}


class _Server:
    """The guard's loop: commands in on ``stdin_fd``, answers out on ``out_fd``."""

    def __init__(self, stdin_fd: int, out_fd: int, parent: int):
        self.stdin_fd, self.out_fd, self.parent = stdin_fd, out_fd, parent
        self.relays: dict[int, _RelayBase] = {}

    def serve(self) -> str:
        """Until the engine is gone; returns how it went."""
        self._send({"id": 0, "ok": True, "pid": os.getpid()})
        pending = b""
        while True:
            ready, _, _ = select.select([self.stdin_fd], [], [], PARENT_CHECK_S)
            if os.getppid() != self.parent:
                return f"the engine (pid {self.parent}) is gone"
            if not ready:
                continue
            chunk = os.read(self.stdin_fd, 65536)
            if not chunk:  # the engine closed its end, or died and the kernel did
                return f"the engine (pid {self.parent}) is gone"
            pending += chunk
            while b"\n" in pending:
                line, pending = pending.split(b"\n", 1)
                if not line.strip():
                    continue
                try:
                    self._send(self._handle(line))
                except BrokenPipeError:  # it died before reading the answer
                    return f"the engine (pid {self.parent}) is gone"

    def _handle(self, line: bytes) -> dict:
        request: dict = {}
        try:
            request = json.loads(line)
            cmd, handle = request["cmd"], int(request["relay"])
            if cmd == "open":
                driver = DIRECT[request["driver"]]
                settings = SimpleNamespace(**request["settings"])
                relay = driver(request["role"], settings, _GuardContext(),  # type: ignore
                               watchdog=bool(request.get("watchdog", True)))
                relay.connect()
                self.relays[handle] = relay
                return _answer(request, relay)
            relay = self.relays[handle]
            if cmd == "set":
                relay.set(bool(request["on"]))
            elif cmd == "close":
                del self.relays[handle]
                relay.close()
            elif cmd != "state":
                raise ValueError(f"unknown command {cmd!r}")
            return _answer(request, relay)
        except Exception as exc:
            return _error(request, exc)

    def _send(self, answer: dict) -> None:
        os.write(self.out_fd, json.dumps(answer).encode() + b"\n")

    def switch_all_off(self) -> list[str]:
        """Every relay off first, then every one closed; the roles switched off."""
        relays = list(self.relays.values())
        done = [relay.role for relay in relays if relay._off_quietly()]
        for relay in relays:
            relay.close()
        self.relays.clear()
        return done


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=f"python -m {MODULE}",
                                     description="The relay guard an engine starts for itself.")
    parser.add_argument("--parent", type=int, default=os.getppid(),
                        help="the engine's pid: when it is no longer the parent, switch off")
    args = parser.parse_args(argv)
    for signum in (signal.SIGINT, signal.SIGHUP, signal.SIGQUIT):
        signal.signal(signum, signal.SIG_IGN)

    def on_term(signum: int, frame: Any) -> None:
        raise _Stop

    signal.signal(signal.SIGTERM, on_term)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr,
                        format="aerosafe relay guard: %(message)s")
    out_fd = os.dup(1)
    os.dup2(2, 1)  # a stray print from a library must not garble the answers
    server = _Server(0, out_fd, args.parent)
    why = "the guard was interrupted"
    try:
        why = server.serve()
    except _Stop:
        why = "SIGTERM came"
    except Exception as exc:  # a bug here must not leave a relay on
        why = f"the guard failed ({type(exc).__name__}: {exc})"
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second one must not cut this short
        began = time.perf_counter()
        held = list(server.relays.values())
        done = server.switch_all_off()
        if held:
            off = ", ".join(done) or "none"
            failed = [r.role for r in held if r.role not in done]
            log.warning("%s with relays open: switched %s off in %.1f ms%s", why, off,
                        (time.perf_counter() - began) * 1e3,
                        f"; could not switch {', '.join(failed)} off: do it by hand"
                        if failed else "")
    return 0


if __name__ == "__main__":
    sys.exit(main())
