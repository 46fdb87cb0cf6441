"""The rules of a protocol's expansion and loading, each pinned at the line and column it is
reported at and in the words docs/protocols.md gives it.

Positions are counted by hand from the protocol written here: the header is lines 1-3, so the
body starts on line 4, and in ``  - trial: {cough_cell: [1, 1], ...`` the mapping opens at
column 12, the cell at 25 and the next key at 33. The chamber (``chamber-3x3``) has the layouts
``base`` and ``furnished`` and its AC the locations ``north`` and ``east``.
"""

from __future__ import annotations

import textwrap
import time

import pytest

from aerosafe_daq.protocol import load_profile, load_protocol, load_testbed
from aerosafe_daq.protocol.plan import CoughSequence, SettleRule
from aerosafe_daq.protocol.testbed import Testbed as Bed
from tests.conftest import PROTOCOLS, line_of, problems_of

HEADER = """
name: t
testbed: testbeds/chamber-3x3.yaml
devices: {devices}
"""


def protocol(lab, body: str, devices: str = "devices/sim.yaml"):
    head = HEADER.lstrip("\n").format(devices=devices)
    return lab.write("p.yaml", head + textwrap.dedent(body).strip("\n") + "\n")


def shown(lab, body: str, **kw) -> list[tuple[int, int, str]]:
    return [(p.line, p.col, p.message)
            for p in problems_of(load_protocol, protocol(lab, body, **kw))]


# ---- the trial's fields ---------------------------------------------------------------------
def test_an_unknown_layout_is_reported_at_its_value_with_the_testbeds_layouts(lab):
    assert shown(lab, """
    defaults: {orientation: N}
    trials:
      - trial: {cough_cell: [1, 1], layout: cluttered}
    """) == [(6, 41, "layout 'cluttered' is not one of the testbed's layouts (base, furnished)")]


def test_a_purifier_cell_problem_is_reported_at_the_cell(lab):
    assert shown(lab, """
    defaults: {orientation: N}
    trials:
      - trial: {cough_cell: [1, 1], purifier: {cell: [5, 5]}}
      - trial: {cough_cell: [1, 1], purifier: {cell: [1, 1]}}
    """) == [
        (6, 50, "purifier cell: cell [5, 5] is outside the 3 x 3 grid (rows 0-2, cols 0-2)"),
        (7, 50, "purifier and cougher cannot share cell [1, 1]"),
    ]


def test_an_unknown_ac_location_is_reported_at_it_with_the_units_locations(lab):
    assert shown(lab, """
    defaults: {orientation: N}
    trials:
      - trial: {cough_cell: [1, 1], ac: {power: on, location: south}}
    """) == [(6, 59, "AC location 'south' is not one of north, east")]


def test_settle_until_none_is_a_rule_of_none(lab):
    plan = load_protocol(protocol(lab, """
    defaults: {orientation: N}
    trials:
      - trial: {cough_cell: [1, 1], settle: {until: none}}
    """))
    assert plan.trials[0].settle == SettleRule("none")
    assert plan.trials[0].settle.label() == "none"


# ---- the cough sequence ---------------------------------------------------------------------
def test_a_single_cough_needs_no_interval_covering_its_fog(lab):
    """Only the coughs after the first are ``interval`` apart: with one cough it is unused."""
    plan = load_protocol(protocol(lab, """
    defaults: {orientation: N}
    trials:
      - trial: {cough_cell: [1, 1], cough: {count: 1, interval: 3 s}}
    """))
    assert plan.trials[0].cough == CoughSequence(1, 3.0, 0.95, 3.0)


def test_an_interval_of_exactly_fog_plus_duration_covers_them(lab):
    plan = load_protocol(protocol(lab, """
    defaults: {orientation: N}
    trials:
      - trial: {cough_cell: [1, 1], cough: {count: 2, interval: 4 s, fog: 3 s, duration: 1 s}}
    """))
    assert plan.trials[0].cough == CoughSequence(2, 4.0, 1.0, 3.0)
    assert shown(lab, """
    defaults: {orientation: N}
    trials:
      - trial: {cough_cell: [1, 1], cough: {count: 2, interval: 3.9 s, fog: 3 s, duration: 1 s}}
    """) == [(6, 61, "cough interval 3.9 s is shorter than fog + duration (4 s)")]


def test_a_default_cough_problem_is_reported_at_the_default_key(lab):
    assert shown(lab, """
    defaults:
      orientation: N
      cough: {count: 1001}
    trials:
      - trial: {cough_cell: [1, 1]}
    """) == [(6, 18, "cough count 1001 is more than limits.coughs (1000)")]


def test_a_built_in_record_shorter_than_the_default_cough_is_reported_at_the_cough(lab):
    """Nothing in the file says record (15 min built in): the cough sequence that outgrows it,
    3 coughs 10 min apart (1200.95 s), is where the problem is shown."""
    assert shown(lab, """
    defaults:
      orientation: N
      cough: {count: 3, interval: 10 min}
    trials:
      - trial: {cough_cell: [1, 1]}
    """) == [(6, 10, "record 900 s is shorter than the cough sequence (1200.95 s)")]


def test_a_cough_longer_than_its_relay_may_stay_on_names_the_relay(lab):
    lab.write("devices/relays.yaml", """
    name: relays
    sensors:
      "*": {driver: sim}
    cougher:
      rover: {driver: sim}
      fog: {driver: sim, max_on: 5 s}
      compressor: {driver: sim, max_on: 1 s}
    """)
    assert shown(lab, """
    defaults: {orientation: N}
    trials:
      - trial: {cough_cell: [1, 1], cough: {duration: 1.5 s}}
      - trial: {cough_cell: [1, 1], cough: {fog: 6 s}}
    """, devices="devices/relays.yaml") == [
        (6, 51, "cough duration 1.5 s is longer than the compressor relay may stay on (its "
                "max_on is 1 s in the device profile)"),
        (7, 46, "cough fog 6 s is longer than the fog relay may stay on (its max_on is 5 s in "
                "the device profile)"),
    ]


# ---- phases against limits.duration ---------------------------------------------------------
def test_a_settle_hold_past_the_duration_limit_is_reported_at_the_hold(lab):
    assert shown(lab, """
    limits: {duration: 10 min}
    defaults: {orientation: N, record: 5 min}
    trials:
      - trial: {cough_cell: [1, 1], settle: {until: baseline, hold: 11 min, timeout: 10 min}}
    """) == [(7, 65, "settle hold 11 min is longer than limits.duration (10 min); raise "
                     "limits.duration if it is meant to be")]


def test_a_cough_sequence_past_the_duration_limit_is_named_so(lab):
    """Two coughs an hour apart span 3600.95 s; the record must cover them, so it is past the
    limit too."""
    assert shown(lab, """
    limits: {duration: 1 h}
    defaults: {orientation: N, settle: {until: none}}
    trials:
      - trial: {cough_cell: [1, 1], record: 2 h, cough: {count: 2, interval: 1 h}}
    """) == [
        (7, 41, "record 2 h 00 min is longer than limits.duration (1 h 00 min); raise "
                "limits.duration if it is meant to be"),
        (7, 53, "cough sequence 3600.95 s is longer than limits.duration (1 h 00 min); raise "
                "limits.duration if it is meant to be"),
    ]


# ---- loading the files a protocol names -----------------------------------------------------
def test_a_testbeds_aerosol_file_and_calibration_problems_are_at_their_lines(lab):
    cal = lab.write("testbeds/cal.yaml", "[1, 2]\n")
    bed = lab.write("testbeds/odd.yaml", (PROTOCOLS / "testbeds" / "chamber-3x3.yaml").read_text()
                    + "aerosol: haze.yaml\ncalibration: cal.yaml\n")
    haze = (lab.root / "testbeds" / "haze.yaml").resolve()  # both relative to the testbed
    assert [(p.line, p.col, p.message) for p in problems_of(load_testbed, bed)] == [
        (line_of(bed, "aerosol: haze.yaml"), 10, f"aerosol file {haze}: no such file"),
        (line_of(bed, "calibration: cal.yaml"), 14,
         f"calibration {cal.resolve()}: expected 'parameters:' mapping"),
    ]


def test_an_unknown_aerosol_name_in_a_testbed_is_quoted_as_written(lab):
    """As in a protocol: only a .yaml file is taken relative to the testbed, a name is not."""
    bed = lab.write("testbeds/odd.yaml", (PROTOCOLS / "testbeds" / "chamber-3x3.yaml").read_text()
                    + "aerosol: smoke\n")
    assert [(p.line, p.col, p.message) for p in problems_of(load_testbed, bed)] == [
        (line_of(bed, "aerosol: smoke"), 10, "unknown aerosol 'smoke': one of fog, salt, "
                                             "respiratory, or a .yaml file describing one")]


def test_a_device_profile_that_is_a_list_is_refused_under_the_name_it_was_given(lab):
    path = lab.write("devices/list.yaml", "- sim\n")
    (problem,) = problems_of(load_profile, path, None, "lab-profile")
    assert (problem.file, problem.line, problem.col, problem.message) == (
        "lab-profile", 1, 1, "expected a device profile: a mapping of keys, found a list")


def test_a_profile_lacking_a_cougher_role_is_named_as_the_protocol_names_it(lab):
    lab.write("devices/nocomp.yaml", """
    name: nocomp
    sensors:
      "*": {driver: sim}
    cougher:
      rover: {driver: sim}
      fog: {driver: sim}
    """)
    assert shown(lab, """
    trials:
      - trial: {cough_cell: [1, 1], orientation: N}
    """, devices="devices/nocomp.yaml") == [
        (3, 10, "device profile 'devices/nocomp.yaml' lacks 'cougher.compressor', which every "
                "trial needs")]


def test_the_plan_carries_each_rovers_speed_and_the_profiles_purifier(lab):
    lab.write("devices/speeds.yaml", """
    name: speeds
    sensors:
      "*": {driver: sim}
    cougher:
      rover: {driver: sim, speed: 0.5 m/s}
      fog: {driver: sim}
      compressor: {driver: sim}
    purifier:
      rover: {driver: sim, speed: 0.25 m/s}
      fan: {driver: sim, model: core-200s, cadr: {1: 72 m3/h, 2: 144 m3/h}}
    """)
    plan = load_protocol(protocol(lab, """
    trials:
      - trial: {cough_cell: [1, 1], orientation: N, purifier: {cell: [0, 0], fan: 2}}
    """, devices="devices/speeds.yaml"))
    assert plan.rover_speed_m_per_s == {"cougher": 0.5, "purifier": 0.25}
    assert plan.purifier_model.name == "core-200s"
    assert plan.purifier_model.cadr_m3_per_s == pytest.approx({1: 0.02, 2: 0.04})
    assert plan.trials[0].purifier.cadr_m3_per_s == pytest.approx(0.04)


def test_the_plan_names_the_files_a_resumed_session_reloads(lab):
    path = protocol(lab, """
    trials:
      - trial: {cough_cell: [1, 1], orientation: N}
    """)
    assert load_protocol(path).files == {"protocol_file": str(path.resolve()),
                                         "devices_file": None}
    devices = lab.root / "devices" / "sim.yaml"
    assert load_protocol(path, devices).files == {"protocol_file": str(path.resolve()),
                                                  "devices_file": str(devices.resolve())}



# ---- the testbed ----------------------------------------------------------------------------
ODD_TESTBED = """
name: odd
room: {size_m: [4.0, 3.0, 2.5]}
grid: {rows: 3, cols: 4}
sensors:
  - {id: pm-a, cell: [0, 0]}
  - {id: pm-a, cell: [5, 0]}
  - {id: pm-c, cell: [0, 1], position_m: [4.5, 1.0, 1.0]}
outlets:
  - {name: wall, cell: [0, 9]}
occupied: [[1, 1], [1, 1], [7, 7]]
accessible: [[0, 0], [0, 1], [1, 1], [3, 0]]
furniture:
  - {name: flat, min_m: [1.0, 1.0, 0.0], max_m: [1.5, 1.0, 0.5]}
  - {name: tall, min_m: [3.0, 2.0, 0.0], max_m: [3.5, 2.5, 3.0]}
layouts:
  base: []
  crowded:
    - {name: wide, min_m: [0.0, 0.0, 0.0], max_m: [5.0, 0.5, 1.0]}
ac:
  fans: {low: 250 m3/h}
  locations:
    north: {position_m: [2.0, 3.5, 0.75], direction: S}
  location: west
exhaust: {flow: 10 m3/h, position_m: [2.0, 3.0, 2.6]}
agents:
  cougher: {home: [0, 3]}
  purifier: {home: [4, 0]}
"""


def test_every_problem_of_a_testbed_is_reported_at_once_where_it_was_written(lab):
    """A 4 x 3 x 2.5 m room on a 3 x 4 grid with one of each problem only the whole file
    shows, listed in the order they were written."""
    bed = lab.write("testbeds/odd.yaml", ODD_TESTBED)
    outside_grid = "is outside the 3 x 4 grid (rows 0-2, cols 0-3)"
    room = "is outside the room (0-4 x 0-3 x 0-2.5 m)"
    assert [(p.line, p.col, p.message) for p in problems_of(load_testbed, bed)] == [
        (6, 10, "sensor id 'pm-a' is used twice"),
        (6, 22, f"cell [5, 0] {outside_grid}"),
        (7, 42, f"point [4.5, 1.0, 1.0] {room}"),
        (9, 24, f"cell [0, 9] {outside_grid}"),
        (10, 20, "occupied cell [1, 1] is listed twice"),
        (10, 28, f"occupied cell [7, 7] {outside_grid}"),
        (11, 38, f"cell [3, 0] {outside_grid}"),
        (13, 49, "furniture 'flat': max_m must exceed min_m"),
        (14, 49, f"point [3.5, 2.5, 3.0] {room}"),
        (16, 3, "layout name 'base' is reserved for the furniture list itself"),
        (18, 51, f"point [5.0, 0.5, 1.0] {room}"),
        (22, 25, f"point [2.0, 3.5, 0.75] {room}"),
        (23, 13, "AC location 'west' is not one of north"),
        (24, 38, f"point [2.0, 3.0, 2.6] {room}"),
        (26, 19, "cougher home: cell [0, 3] is not one of the testbed's accessible cells"),
        (27, 20, f"purifier home: cell [4, 0] {outside_grid}"),
    ]


def bed_of(**fields) -> Bed:
    """A 3 x 3 m room on a 3 x 3 grid (1 m cells, centres at 0.5, 1.5, 2.5 m) with ``fields``."""
    return Bed.model_validate({"name": "b", "room": {"size_m": [3.0, 3.0, 2.4]},
                               "grid": {"rows": 3, "cols": 3},
                               "sensors": [{"id": "pm", "cell": [0, 0]}], **fields})


def test_furniture_whose_edge_passes_through_a_cell_centre_covers_the_cell():
    bed = bed_of(furniture=[
        {"name": "min-x", "min_m": [0.5, 0.2, 0.0], "max_m": [0.9, 0.8, 1.0]},  # [0, 0]
        {"name": "max-y", "min_m": [2.2, 2.0, 0.0], "max_m": [2.8, 2.5, 1.0]},  # [2, 2]
        {"name": "max-x-min-y", "min_m": [0.2, 1.5, 0.0], "max_m": [0.5, 1.8, 1.0]},  # [1, 0]
    ])
    assert [bed.blocker(c) for c in [(0, 0), (2, 2), (1, 0)]] == ["min-x", "max-y", "max-x-min-y"]
    assert bed.accessible_cells() == [(0, 1), (0, 2), (1, 1), (1, 2), (2, 0), (2, 1)]


def test_a_sensor_stands_over_its_cell_centre_unless_placed_exactly():
    bed = bed_of(sensors=[{"id": "a", "cell": [1, 2], "height_m": 0.8},
                          {"id": "b", "cell": [0, 0], "position_m": [0.1, 0.2, 0.3]}])
    assert [bed.sensor_position_m(s) for s in bed.sensors] == [(2.5, 1.5, 0.8), (0.1, 0.2, 0.3)]


def test_a_path_across_a_large_grid_is_found_at_once(timing):
    """Each cell is settled once, not once per shortest path that reaches it: a 12 x 12 grid
    has 2.7 million of those from one corner."""
    bed = Bed.model_validate({"name": "big", "room": {"size_m": [6.0, 6.0, 2.4]},
                              "grid": {"rows": 12, "cols": 12},
                              "sensors": [{"id": "pm", "cell": [0, 0]}]})
    start = time.perf_counter()
    assert bed.path_length_m((0, 0), (11, 11)) == pytest.approx(22 * 0.5)
    timing("path across a 12 x 12 grid", (time.perf_counter() - start) * 1e3, 10, 2000)
