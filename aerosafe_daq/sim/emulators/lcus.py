"""An LCUS-1/2/4/8 USB relay board on a pseudo-terminal, for testing the real relay driver.

The board takes 4-byte frames ``A0 <channel> <0|1> <(A0 + channel + state) & FF>`` and answers
nothing. The emulator reads the pty's master side in a thread, parses byte by byte
(resynchronising after garbage or a bad checksum), and keeps each channel's switching history
stamped with the host's ``time.monotonic_ns()`` at arrival::

    with LcusEmulator(channels=2) as board:
        relay = LcusRelay("cougher.fog", settings(port=board.port), context)
        ...
        board.wait_for(lambda: not board.is_on(1))
        board.states(1)      # [Switch(monotonic_ns=..., on=False), Switch(..., on=True), ...]

Faults: :meth:`drop` makes the port vanish (the board unplugged), ``ignore_frames = True``
makes the board deaf (frames counted in ``ignored_frames``), and malformed input is counted in
``checksum_errors``, ``garbage_bytes`` and ``bad_frames``.
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty
from collections.abc import Callable
from typing import NamedTuple

START = 0xA0
FRAME_BYTES = 4


class Switch(NamedTuple):
    """One change of a channel: host monotonic time (ns) and the new state."""

    monotonic_ns: int
    on: bool


class LcusEmulator:
    """An LCUS relay board with ``channels`` relays, all off, on a fresh pseudo-terminal."""

    def __init__(self, channels: int = 4):
        self.channels = channels
        self.port = ""
        """The slave side's path (``/dev/pts/N``): what a driver opens."""
        self.ignore_frames = False
        """Fault: take frames off the wire but do not switch (a deaf board)."""
        self.checksum_errors = 0
        self.garbage_bytes = 0
        """Bytes skipped while looking for a frame start (``A0``)."""
        self.bad_frames = 0
        """Frames with a good checksum but an unknown channel or state byte."""
        self.ignored_frames = 0
        self.frames: list[tuple[int, bytes]] = []
        """Every frame with a good checksum, with its arrival time (ns), in order."""
        self.dropped = False
        self._raw = bytearray()
        self._buf = bytearray()
        self._history: dict[int, list[Switch]] = {}
        self._cond = threading.Condition()
        self._master = self._slave = -1
        self._wake_r = self._wake_w = -1
        self._stop = self._drop = False
        self._power_loss = True
        self._thread: threading.Thread | None = None

    # -- lifetime
    def start(self) -> LcusEmulator:
        """Open the pty and start listening; returns ``self``."""
        self._master, self._slave = os.openpty()
        # Raw mode: no echo, no CR/LF translation of the frame bytes. The emulator keeps the
        # slave open so the master never reads EIO between two driver sessions.
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        now = time.monotonic_ns()
        self._history = {ch: [Switch(now, False)] for ch in range(1, self.channels + 1)}
        self._thread = threading.Thread(target=self._run, name=f"lcus-emulator {self.port}",
                                        daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread and close the pty; closing twice is harmless."""
        self._stop = True
        self._join()
        for fd in (self._wake_r, self._wake_w):
            if fd >= 0:
                os.close(fd)
        self._wake_r = self._wake_w = -1

    def drop(self, power_loss: bool = True) -> None:
        """Fault: the board is unplugged. The port vanishes; drivers get I/O errors.

        With ``power_loss`` (USB-powered boards) every relay drops off, as a real one does.
        """
        self._drop, self._power_loss = True, power_loss
        self._join()

    def __enter__(self) -> LcusEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- what tests look at
    def states(self, channel: int) -> list[Switch]:
        """The channel's history: the initial off, then every change, oldest first."""
        with self._cond:
            return list(self._history[channel])

    def is_on(self, channel: int) -> bool:
        with self._cond:
            return self._history[channel][-1].on

    def received(self) -> bytes:
        """Every byte that arrived, garbage included."""
        with self._cond:
            return bytes(self._raw)

    def wait_for(self, predicate: Callable[[], bool], timeout_s: float = 2.0) -> bool:
        """Wait until ``predicate()`` holds after some input arrived; False on timeout."""
        with self._cond:
            return self._cond.wait_for(predicate, timeout_s)

    def wait_for_bytes(self, count: int, timeout_s: float = 2.0) -> bool:
        """Wait until at least ``count`` bytes have arrived in all."""
        return self.wait_for(lambda: len(self._raw) >= count, timeout_s)

    # -- the board
    def feed(self, data: bytes, now_ns: int | None = None) -> None:
        """Parse ``data`` as if it arrived on the wire (the thread calls this)."""
        now_ns = time.monotonic_ns() if now_ns is None else now_ns
        with self._cond:
            self._raw += data
            pending = list(data)
            i = 0
            while i < len(pending):
                byte = pending[i]
                i += 1
                if not self._buf and byte != START:
                    self.garbage_bytes += 1
                    continue
                self._buf.append(byte)
                if len(self._buf) < FRAME_BYTES:
                    continue
                frame = bytes(self._buf)
                self._buf.clear()
                if sum(frame[:3]) & 0xFF != frame[3]:
                    # A false start: look for the real one in the bytes after it.
                    self.checksum_errors += 1
                    pending[i:i] = frame[1:]
                    continue
                self._accept(frame, now_ns)
            self._cond.notify_all()

    def _accept(self, frame: bytes, now_ns: int) -> None:
        self.frames.append((now_ns, frame))
        if self.ignore_frames:
            self.ignored_frames += 1
            return
        channel, state = frame[1], frame[2]
        if channel not in self._history or state not in (0, 1):
            self.bad_frames += 1
            return
        self._switch(channel, bool(state), now_ns)

    def _switch(self, channel: int, on: bool, now_ns: int) -> None:
        if self._history[channel][-1].on != on:
            self._history[channel].append(Switch(now_ns, on))

    def _run(self) -> None:
        try:
            while not (self._stop or self._drop):
                ready, _, _ = select.select([self._master, self._wake_r], [], [])
                if self._master in ready:
                    try:
                        data = os.read(self._master, 1024)
                    except OSError:
                        break
                    if data:
                        self.feed(data)
        finally:
            self._shut_pty()

    def _shut_pty(self) -> None:
        for fd in (self._master, self._slave):
            if fd >= 0:
                os.close(fd)
        self._master = self._slave = -1
        with self._cond:
            if self._drop and not self.dropped:
                self.dropped = True
                if self._power_loss:
                    now = time.monotonic_ns()
                    for channel in self._history:
                        self._switch(channel, False, now)
            self._cond.notify_all()

    def _join(self) -> None:
        thread = self._thread
        if thread is None:
            return
        if self._wake_w >= 0:
            os.write(self._wake_w, b"x")
        thread.join(timeout=5.0)
        if thread.is_alive():
            raise RuntimeError(f"the LCUS emulator thread on {self.port} did not stop")
        self._thread = None
