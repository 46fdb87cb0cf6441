"""An SPS30 on a pseudo-terminal, speaking SHDLC (its UART protocol) as the real sensor does.

The real driver opens :attr:`Sps30ShdlcEmulator.port` like any serial device, so everything
from pyserial up is the production path. The sensor itself (``sps30_model.Sps30Model``: modes,
one new reading per ``interval_s``, registers) is shared with the I2C emulator. Its values come
from a callable, e.g. a sim World's sensor ``lambda: world.read_sensor("pm-11")``, or from a
replayed log (:class:`LogReplay`: the robwiss CSV files or Sensirion ControlCenter EDF files).

Fault switches: :meth:`~Sps30ShdlcEmulator.inject_junk` (bytes before answers),
:meth:`~Sps30ShdlcEmulator.inject_bad_checksum`, :meth:`~Sps30ShdlcEmulator.inject_silence`,
:meth:`~Sps30ShdlcEmulator.inject_error` (error-state answers such as 0x43),
:meth:`~Sps30ShdlcEmulator.unplug` (the port vanishes) and :meth:`~Sps30ShdlcEmulator.replug`
(a fresh, idle sensor; with ``link=`` the stable path points at it again, like
/dev/serial/by-id/). ``answers=None`` keeps a fault on until :meth:`clear_faults`.

    with Sps30ShdlcEmulator(LogReplay(path), interval_s=1.0) as emulator:
        print(emulator.port)
"""

from __future__ import annotations

import contextlib
import os
import select
import struct
import threading
import tty
from collections import deque
from pathlib import Path
from typing import Self

from ...clock import Clock
from .faults import Faults
from .sps30_model import (
    ERROR_BITS,
    IDLE,
    MEASURING,
    PRODUCT_TYPE,
    SLEEP,
    EmulatorError,
    LogReplay,
    Source,
    Sps30Model,
    steady_background,
)

FRAME, ESCAPE = 0x7E, 0x7D
STUFFED = {0x7E: 0x5E, 0x7D: 0x5D, 0x11: 0x31, 0x13: 0x33}
WAKE_FRAME = 0xFF  # the library's wake-up pulse: pulls RX low, never answered
WRONG_LENGTH, UNKNOWN_COMMAND, BAD_PARAMETER, NOT_ALLOWED = 0x01, 0x02, 0x04, 0x43
DATA_LENGTHS = {0x00: (2,), 0x01: (0,), 0x03: (0,), 0x10: (0,), 0x11: (0,), 0x56: (0,),
                0x80: (1, 5), 0xD0: (1,), 0xD1: (0,), 0xD2: (1,), 0xD3: (0,)}


def checksum(content: bytes) -> int:
    """SHDLC checksum: the inverted low byte of the sum of the unstuffed frame content."""
    return ~sum(content) & 0xFF


def stuff(content: bytes) -> bytes:
    out = bytearray()
    for b in content:
        out.extend((ESCAPE, STUFFED[b]) if b in STUFFED else (b,))
    return bytes(out)


def unstuff(raw: bytes) -> bytes:
    out, escaped = bytearray(), False
    for b in raw:
        if b == ESCAPE:
            escaped = True
        else:
            out.append(b ^ 0x20 if escaped else b)
            escaped = False
    return bytes(out)


def encode_response(address: int, command: int, state: int, data: bytes = b"", *,
                    corrupt: bool = False) -> bytes:
    """A MISO frame ``7E ADDR CMD STATE LEN DATA CHK 7E``; ``corrupt`` spoils the checksum."""
    content = bytes([address, command, state, len(data)]) + bytes(data)
    check = checksum(content) ^ (0x5A if corrupt else 0)
    return bytes([FRAME]) + stuff(content + bytes([check])) + bytes([FRAME])


def decode_request(raw: bytes) -> tuple[int, int, bytes] | None:
    """``(address, command, data)`` of a MOSI frame given without its 7E markers, or ``None``
    when it is damaged (wrong checksum or length): the sensor ignores those."""
    content = unstuff(raw)
    if len(content) < 4:
        return None
    body, check = content[:-1], content[-1]
    if checksum(body) != check or body[2] != len(body) - 3:
        return None
    return body[0], body[1], bytes(body[3:])


# ---- the emulator ----------------------------------------------------------------------------
class Sps30ShdlcEmulator:
    """An SPS30 on a pseudo-terminal, answering the real driver in a thread."""

    def __init__(self, source: Source | None = None, *, serial: str = "EMU0000000000001",
                 address: int = 0, interval_s: float = 1.0, clock: Clock | None = None,
                 link: Path | None = None, model: Sps30Model | None = None):
        self.model = model or Sps30Model(source, serial=serial, interval_s=interval_s,
                                         clock=clock)
        self.address = address
        self.link = Path(link) if link is not None else None
        self.wire: deque[tuple[str, bytes]] = deque(maxlen=512)
        """The frames received (``"rx"``) and sent (``"tx"``, junk included), newest last."""
        self._faults = Faults()
        self._junk, self._error_code = b"", NOT_ALLOWED
        self._lock = threading.Lock()
        self._master: int | None = None
        self._slave: int | None = None
        self._pts, self._generation = "", 0
        self._rx = bytearray()
        self._interface_awake = True
        self._wake_pipe: tuple[int, int] | None = None
        self._thread: threading.Thread | None = None
        self._stopping = False

    @property
    def port(self) -> str:
        """The path a driver opens: ``link`` when given, else the pseudo-terminal."""
        return str(self.link) if self.link is not None else self._pts

    @property
    def plugged(self) -> bool:
        return self._master is not None

    def frames(self, direction: str) -> list[bytes]:
        """The frames seen so far, ``"rx"`` (from the host) or ``"tx"`` (to it), oldest first."""
        with self._lock:
            return [frame for way, frame in self.wire if way == direction]

    def start(self) -> Self:
        if self._thread is None:
            self._wake_pipe = os.pipe()
            with self._lock:
                self._plug()
            self._stopping = False
            self._thread = threading.Thread(target=self._serve, daemon=True,
                                            name=f"sps30-emulator {self._pts}")
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread and close every file descriptor (the port vanishes)."""
        self._stopping = True
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        with self._lock:
            self._unplug()
        if self._wake_pipe is not None:
            for fd in self._wake_pipe:
                os.close(fd)
            self._wake_pipe = None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- faults ------------------------------------------------------------------------------
    def inject_junk(self, junk: bytes = b"\x00\xaa\x13\xff", answers: int | None = 1) -> None:
        """Send ``junk`` before the next ``answers`` answers (``None``: until cleared)."""
        with self._lock:
            self._junk = bytes(junk)
            self._faults["junk"] = answers

    def inject_bad_checksum(self, answers: int | None = 1) -> None:
        with self._lock:
            self._faults["checksum"] = answers

    def inject_silence(self, answers: int | None = None) -> None:
        """Leave the next ``answers`` requests unanswered."""
        with self._lock:
            self._faults["silence"] = answers

    def inject_error(self, code: int = NOT_ALLOWED, answers: int | None = 1) -> None:
        """Answer the next ``answers`` requests with error ``code`` in the state byte."""
        with self._lock:
            self._error_code = code
            self._faults["error"] = answers

    def clear_faults(self) -> None:
        with self._lock:
            self._faults.clear()

    def unplug(self) -> None:
        """Pull the cable: the port vanishes and the sensor loses power."""
        with self._lock:
            self._unplug()
        self._wake()

    def replug(self) -> None:
        """Plug it back in: a new port (``link`` follows it) and a freshly powered, idle sensor."""
        with self._lock:
            if self._master is None:
                self.model.power_on()
                self._plug()
        self._wake()

    # ---- the pseudo-terminal -----------------------------------------------------------------
    def _plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no XON/XOFF, no CR translation: a byte stream like a UART
        os.set_blocking(master, False)
        # The slave fd stays open here: once every slave fd is closed, the master reads EIO.
        self._master, self._slave, self._pts = master, slave, os.ttyname(slave)
        self._generation += 1
        self._rx.clear()
        self._interface_awake = True
        if self.link is not None:
            self.link.unlink(missing_ok=True)
            self.link.symlink_to(self._pts)

    def _unplug(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                os.close(fd)
        self._master = self._slave = None
        self._generation += 1
        if self.link is not None and self.link.is_symlink():
            self.link.unlink()

    def _wake(self) -> None:
        if self._wake_pipe is not None:
            os.write(self._wake_pipe[1], b"x")

    def _serve(self) -> None:
        assert self._wake_pipe is not None
        wake = self._wake_pipe[0]
        while not self._stopping:
            with self._lock:
                fd, generation = self._master, self._generation
            try:
                ready = select.select([wake] if fd is None else [wake, fd], [], [], 0.5)[0]
            except (OSError, ValueError):
                continue  # unplugged while waiting
            if wake in ready:
                os.read(wake, 64)
            if fd is None or fd not in ready:
                continue
            with self._lock:
                if generation != self._generation:
                    continue
                try:
                    chunk = os.read(fd, 4096)
                except OSError:
                    continue
                self._feed(chunk)

    def _feed(self, chunk: bytes) -> None:
        self._rx.extend(chunk)
        while True:
            start = self._rx.find(FRAME)
            end = self._rx.find(FRAME, start + 1) if start >= 0 else -1
            if end < 0:
                del self._rx[:start if start >= 0 else len(self._rx)]
                del self._rx[:-600]  # endless rubbish without a closing marker
                return
            raw = bytes(self._rx[start + 1:end])
            if not raw:
                del self._rx[:end]  # back-to-back markers: the second one opens a frame
                continue
            del self._rx[:end + 1]
            self.wire.append(("rx", bytes([FRAME]) + raw + bytes([FRAME])))
            request = decode_request(raw)
            answer = self._respond(*request) if request is not None else None
            if answer is not None and self._master is not None:
                if self._faults.take("junk"):
                    answer = self._junk + answer
                self.wire.append(("tx", answer))
                with contextlib.suppress(OSError):  # a full buffer loses it, as a line would
                    os.write(self._master, answer)

    def _respond(self, address: int, command: int, data: bytes) -> bytes | None:
        if address != self.address:
            return None
        if command == WAKE_FRAME:
            self._interface_awake = True
            return None
        if self.model.mode == SLEEP and (command != 0x11 or not self._interface_awake):
            self._interface_awake = True  # a first wake-up only wakes the interface
            return None
        if self._faults.take("silence"):
            return None
        if self._faults.take("error"):
            state, payload = self._error_code, b""
        else:
            state, payload = self._execute(command, data)
        if self.model.status_register & ERROR_BITS:
            state |= 0x80  # the device error flag: look at the status register
        return encode_response(self.address, command, state, payload,
                               corrupt=self._faults.take("checksum"))

    def _execute(self, command: int, data: bytes) -> tuple[int, bytes]:
        m, ok, refused = self.model, (0, b""), (NOT_ALLOWED, b"")
        if command not in DATA_LENGTHS:
            return UNKNOWN_COMMAND, b""
        if len(data) not in DATA_LENGTHS[command]:
            return WRONG_LENGTH, b""
        if command == 0x00:
            if data[0] != 0x01 or data[1] not in (0x03, 0x05):
                return BAD_PARAMETER, b""
            return ok if m.start(uint16=data[1] == 0x05) else refused
        if command == 0x01:
            return ok if m.stop() else refused
        if command == 0x03:
            if m.mode != MEASURING:
                return refused
            values = m.take_reading()
            return 0, m.pack_values(values) if values is not None else b""
        if command == 0x10:
            if not m.sleep():
                return refused
            self._interface_awake = False
            return ok
        if command == 0x11:
            m.mode = IDLE if m.mode == SLEEP else m.mode
            return ok
        if command == 0x56:
            return ok if m.clean() else refused
        if command == 0x80:
            if len(data) == 5:
                m.auto_clean_interval_s = struct.unpack(">I", data[1:])[0]
                return ok
            return 0, struct.pack(">I", m.auto_clean_interval_s)
        if command == 0xD0:
            text = {0x00: PRODUCT_TYPE, 0x03: m.serial}.get(data[0])
            return (0, text.encode() + b"\0") if text is not None else (BAD_PARAMETER, b"")
        if command == 0xD1:
            return 0, bytes([*m.firmware, 0, 7, 0, 2, 0])  # fw, -, hardware 7, -, SHDLC 2.0
        if command == 0xD2:
            return 0, struct.pack(">IB", m.read_status(clear=bool(data[0])), 0)
        m.power_on()  # 0xD3 reset: the answer goes out, then the sensor restarts idle
        return ok


def serve_emulated_sensors(count: int, replay: Path | None = None, *,
                           link_dir: Path | None = None,
                           interval_s: float = 1.0) -> list[Sps30ShdlcEmulator]:
    """Start ``count`` emulated SPS30s (replaying ``replay`` or steady room air); the caller
    prints their ``.port`` and closes them. ``link_dir`` gives them stable names sps30-00...
    """
    if count < 1:
        raise EmulatorError(f"--count {count}: start at least one sensor")
    emulators: list[Sps30ShdlcEmulator] = []
    try:
        for i in range(count):
            source: Source = LogReplay(replay) if replay is not None else steady_background(i)
            serial = getattr(source, "serial", "") or f"EMU{i:013d}"
            if count > 1 and replay is not None:
                serial = f"{serial[:12]}{i:04d}"
            link = Path(link_dir) / f"sps30-{i:02d}" if link_dir is not None else None
            emulators.append(Sps30ShdlcEmulator(source, serial=serial, interval_s=interval_s,
                                                link=link).start())
    except BaseException:
        for emulator in emulators:
            emulator.close()
        raise
    return emulators
