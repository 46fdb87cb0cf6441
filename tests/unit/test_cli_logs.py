"""A stalled device's repeated warning is shown once, then counted, not printed every second."""

from __future__ import annotations

import logging

from aerosafe_daq.cli.logs import Repeats


def test_a_repeated_warning_is_shown_once_then_counted():
    now = [0.0]
    shown: list[str] = []
    log = logging.getLogger("test.repeats")
    log.propagate = False
    handler = logging.Handler()
    handler.emit = lambda record: shown.append(record.getMessage())
    handler.addFilter(Repeats(every_s=60.0, clock=lambda: now[0]))
    log.addHandler(handler)
    try:
        for second in range(46):  # a stalled SPS30: one driver timeout a second
            now[0] = float(second)
            log.warning("pm-03: SPS30 read timed out")
        log.warning("pm-04: SPS30 read timed out")  # another message is its own
        now[0] = 61.0
        log.warning("pm-03: SPS30 read timed out")
        log.warning("\x1b[31mred\x1b[0m text")
    finally:
        log.removeHandler(handler)
    assert shown == ["pm-03: SPS30 read timed out", "pm-04: SPS30 read timed out",
                     "pm-03: SPS30 read timed out (and 45 more times in the last 61 s)",
                     "red text"]
