import math

import pytest

from aerosafe_daq import units
from aerosafe_daq.errors import AerosafeError, UnitError


@pytest.mark.parametrize(("text", "kind", "expected"), [
    ("15 min", "duration", 900.0),
    ("0.95 s", "duration", 0.95),
    ("1 h 30 min", "duration", 5400.0),
    ("250ms", "duration", 0.25),
    ("170 m3/h", "flow", 170 / 3600),
    ("2.6 L/s", "flow", 2.6e-3),
    ("260 cfm", "flow", 260 * 0.3048**3 / 60),
    ("2 m³/h", "flow", 2 / 3600),
    ("2 L", "volume", 2e-3),
    ("4.154 m3", "volume", 4.154),
    ("3 ug/m3", "concentration", 3.0),
    ("3 µg/m3", "concentration", 3.0),
    ("0.2 mg/m3", "concentration", 200.0),
    ("0.5 /h", "rate", 0.5 / 3600),
    ("0.5 1/h", "rate", 0.5 / 3600),
    ("0.2 m/s", "speed", 0.2),
])
def test_quantities_read_into_the_canonical_unit(text, kind, expected):
    assert math.isclose(units.parse(text, kind), expected, rel_tol=1e-12)


@pytest.mark.parametrize(("value", "fragment"), [
    ("15", "'15' has no unit"),
    (15, "15 has no unit"),
    ("-3 s", "negative"),
    ("15 mn", "did you mean 'min'?"),
    ("abc", "cannot read 'abc'"),
    ("", "empty"),
    ("inf s", "cannot read"),
    ("1e999 s", "not a finite"),
    (True, "expected a duration"),
    ([1, "s"], "expected a duration"),
])
def test_bad_durations_name_the_text(value, fragment):
    with pytest.raises(UnitError) as info:
        units.parse(value, "duration")
    assert fragment in str(info.value)
    assert isinstance(info.value, ValueError) and isinstance(info.value, AerosafeError)


def test_a_flow_unit_is_not_a_speed():
    with pytest.raises(UnitError, match="unknown flow unit 'm/s'"):
        units.parse("3 m/s", "flow")


def test_only_durations_take_several_terms():
    assert units.parse("2 min 30 s", "duration") == 150.0
    with pytest.raises(UnitError, match="one number and one unit"):
        units.parse("1 m3 2 m3", "volume")


def test_negative_allowed_when_asked():
    assert units.parse("-2 s", "duration", allow_negative=True) == -2.0


def test_durations_print_for_people():
    assert units.format_duration(5) == "5 s"
    assert units.format_duration(150) == "2 min 30 s"
    assert units.format_duration(3 * 3600 + 300) == "3 h 05 min"
    assert units.format_duration(5 * 86400 + 7200) == "5 d 02 h"
    assert units.short_duration(2233) == "37m13s"
    assert units.short_duration(900) == "15m"
