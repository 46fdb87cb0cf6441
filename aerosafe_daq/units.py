"""Quantities written with units, read into floats in one canonical unit per kind.

Protocols and testbeds say ``"15 min"``, ``"0.95 s"``, ``"170 m3/h"``, ``"3 ug/m3"``; code behind
the edge only ever sees floats whose unit is in the name (``record_s``, ``flow_m3_per_s``).

=============  ===============  ==================================================
kind           canonical unit   accepted units (case-sensitive where it matters)
=============  ===============  ==================================================
duration       s                ms, s, min, h, d (and sec, second(s), minute(s), hour(s), day(s))
flow           m3/s             m3/s, m3/min, m3/h, L/s, L/min, L/h, cfm
volume         m3               m3, L, mL, cm3, ft3
concentration  ug/m3            ug/m3 (also µg/m3), ng/m3, mg/m3
length         m                m, cm, mm
speed          m/s              m/s, cm/s, m/min, m/h
rate           1/s              /s, /min, /h, 1/s, 1/min, 1/h, ACH (= 1/h)
=============  ===============  ==================================================

A duration may be written as several terms (``"1 h 30 min"``). A bare number is an error: the
unit is what says whether ``15`` means seconds or minutes.
"""

from __future__ import annotations

import difflib
import math
import re

from .errors import UnitError

_CFM_M3_PER_S = 0.3048**3 / 60.0

UNITS: dict[str, dict[str, float]] = {
    "duration": {
        "ms": 1e-3,
        "s": 1.0, "sec": 1.0, "secs": 1.0, "second": 1.0, "seconds": 1.0,
        "min": 60.0, "mins": 60.0, "minute": 60.0, "minutes": 60.0,
        "h": 3600.0, "hr": 3600.0, "hrs": 3600.0, "hour": 3600.0, "hours": 3600.0,
        "d": 86400.0, "day": 86400.0, "days": 86400.0,
    },
    "flow": {
        "m3/s": 1.0, "m3/min": 1 / 60, "m3/h": 1 / 3600,
        "L/s": 1e-3, "l/s": 1e-3, "L/min": 1e-3 / 60, "l/min": 1e-3 / 60,
        "L/h": 1e-3 / 3600, "l/h": 1e-3 / 3600,
        "cfm": _CFM_M3_PER_S, "CFM": _CFM_M3_PER_S,
    },
    "volume": {
        "m3": 1.0, "L": 1e-3, "l": 1e-3, "mL": 1e-6, "ml": 1e-6, "cm3": 1e-6,
        "ft3": 0.3048**3,
    },
    "concentration": {"ug/m3": 1.0, "ng/m3": 1e-3, "mg/m3": 1e3},
    "length": {"m": 1.0, "cm": 1e-2, "mm": 1e-3},
    "speed": {"m/s": 1.0, "cm/s": 1e-2, "m/min": 1 / 60, "m/h": 1 / 3600},
    "rate": {
        "/s": 1.0, "1/s": 1.0, "/min": 1 / 60, "1/min": 1 / 60,
        "/h": 1 / 3600, "1/h": 1 / 3600, "ACH": 1 / 3600,
    },
}

CANONICAL = {
    "duration": "s", "flow": "m3/s", "volume": "m3", "concentration": "ug/m3",
    "length": "m", "speed": "m/s", "rate": "1/s",
}

EXAMPLES = {
    "duration": "'30 s' or '15 min'", "flow": "'170 m3/h' or '2.6 L/s'",
    "volume": "'2 L' or '21.6 m3'", "concentration": "'3 ug/m3'",
    "length": "'0.5 m'", "speed": "'0.2 m/s'", "rate": "'0.5 /h'",
}

_NUMBER = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?"
_TERM = re.compile(rf"\s*({_NUMBER})\s*(1/\S+|[^\s\d+\-.]\S*)?")
_SPELLINGS = str.maketrans({"³": "3", "µ": "u", "μ": "u", "−": "-"})


def parse(text: object, kind: str, *, allow_negative: bool = False) -> float:
    """Read ``text`` (e.g. ``"15 min"``) as a quantity of ``kind``, in the canonical unit.

    Raises :class:`UnitError` naming the text when the number, the unit or the sign is wrong.
    """
    if kind not in UNITS:
        raise ValueError(f"unknown quantity kind {kind!r}")
    what = f"a {kind} like {EXAMPLES[kind]}"
    if isinstance(text, bool) or not isinstance(text, (str, int, float)):
        raise UnitError(f"expected {what}, got {_show(text)}")
    if not isinstance(text, str):
        raise UnitError(f"{_show(text)} has no unit: write {what}")
    clean = text.translate(_SPELLINGS).strip()
    if not clean:
        raise UnitError(f"expected {what}, got an empty string")
    total, pos, terms = 0.0, 0, 0
    while pos < len(clean):
        match = _TERM.match(clean, pos)
        if match is None or match.end() == pos:
            raise UnitError(f"cannot read {text!r} as {what}")
        number, unit = match.groups()
        if unit is None:
            raise UnitError(f"{text!r} has no unit: write {what}")
        factor = UNITS[kind].get(unit)
        if factor is None:
            raise UnitError(f"unknown {kind} unit {unit!r} in {text!r}{_suggest(unit, kind)}")
        total += float(number) * factor
        terms += 1
        pos = match.end()
        if terms > 1 and kind != "duration":
            raise UnitError(f"cannot read {text!r} as {what}: one number and one unit")
    if not math.isfinite(total):
        raise UnitError(f"{text!r} is not a finite {kind}")
    if total < 0 and not allow_negative:
        raise UnitError(f"{text!r} is negative; a {kind} here must be zero or more")
    return total


def format_duration(seconds: float) -> str:
    """A short human form of a duration: ``"45 s"``, ``"2 min 30 s"``, ``"3 h 05 min"``."""
    seconds = float(seconds)
    if not math.isfinite(seconds) or seconds >= 1e8:  # past three years: a number, not days
        return f"{seconds:.3g} s"
    if seconds < 60:
        return f"{seconds:.3g} s"
    minutes, sec = divmod(round(seconds), 60)
    if minutes < 60:
        return f"{minutes} min" + (f" {sec:02d} s" if sec else "")
    hours, minutes = divmod(minutes, 60)
    if hours < 48:
        return f"{hours} h {minutes:02d} min"
    days, hours = divmod(hours, 24)
    return f"{days} d {hours:02d} h"


def short_duration(seconds: float) -> str:
    """A compact duration for tables: ``"30s"``, ``"15m"``, ``"2m30s"``, ``"1h05"``."""
    seconds = round(float(seconds), 2)
    if seconds < 60:
        return f"{seconds:g}s"
    minutes, sec = divmod(round(seconds), 60)
    if minutes < 60:
        return f"{minutes}m" + (f"{sec:02d}s" if sec else "")
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h{minutes:02d}"


def _suggest(unit: str, kind: str) -> str:
    close = difflib.get_close_matches(unit, UNITS[kind], n=1, cutoff=0.5)
    if close:
        return f" (did you mean {close[0]!r}?)"
    return f" (use one of: {', '.join(sorted(set(UNITS[kind])))})"


def _show(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."
