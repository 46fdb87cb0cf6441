"""Warnings on the terminal: each once, its repeats counted, nothing unprintable.

A device that stalls can make a driver (ours or the vendor's) log the same timeout every
second; printed as it comes, an hour's run buries the one line that matters. The ``aerosafe``
command therefore sends every warning through :class:`Repeats`: a message is shown the first
time, its repeats are counted, and the count is shown with the message once ``every_s`` has
passed and it comes again. Escape codes in a message (device text) are removed.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable

from ..errors import printable


class Repeats(logging.Filter):
    """Let each distinct message through once per ``every_s``, with how often it came since."""

    def __init__(self, every_s: float = 60.0, clock: Callable[[], float] = time.monotonic):
        super().__init__()
        self.every_s, self.clock = every_s, clock
        self.seen: dict[tuple[str, int, str], tuple[float, int]] = {}

    def filter(self, record: logging.LogRecord) -> bool:
        text = printable(record.getMessage())
        key = (record.name, record.levelno, text)
        now = self.clock()
        shown_at, since = self.seen.get(key, (None, 0))
        if shown_at is not None and now - shown_at < self.every_s:
            self.seen[key] = (shown_at, since + 1)
            return False
        if since:
            text += f" (and {since} more times in the last {now - shown_at:.0f} s)"
        record.msg, record.args = text, ()
        self.seen[key] = (now, 0)
        return True


def setup(level: int = logging.WARNING) -> logging.Handler:
    """Warnings and errors of every logger to stderr, one line each, repeats counted."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(message)s"))
    handler.addFilter(Repeats())
    handler.setLevel(level)
    root = logging.getLogger()
    root.addHandler(handler)
    if root.level == logging.NOTSET or root.level > level:
        root.setLevel(level)
    return handler
