"""Every kind of bad input is an error at the file and line where it was written."""

from __future__ import annotations

import textwrap

from aerosafe_daq.errors import AerosafeError, ProtocolError
from aerosafe_daq.protocol import load_protocol
from tests.conftest import assert_problem, line_of, problems_of

HEADER = """
name: t
testbed: testbeds/chamber-3x3.yaml
devices: devices/sim.yaml
"""


def protocol(lab, body: str, header: str = HEADER):
    """Write p.yaml: the header, then ``body`` (dedented)."""
    return lab.write("p.yaml", header.lstrip("\n") + textwrap.dedent(body).strip("\n") + "\n")


def test_validate_reports_unknown_key_with_did_you_mean(lab):
    path = protocol(lab, """
    defaults:
      baselin: 2 min
    trials:
      - trial: {cough_cell: [1, 1], orientation: N}
    """)
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "baselin"), "unknown key 'baselin'")
    assert_problem(problems, path, line_of(path, "baselin"), "did you mean 'baseline'?")


def test_unknown_key_far_from_any_lists_the_allowed_keys(lab):
    path = protocol(lab, """
    trials:
      - trial: {cough_cell: [1, 1], orientation: N, zzz: 1}
    """)
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "zzz"), "allowed here: cough_cell")


def test_validate_reports_cell_outside_grid_with_line(lab):
    path = protocol(lab, """
    trials:
      - trial: {cough_cell: [1, 1], orientation: N}
      - trial: {cough_cell: [3, 1], orientation: N}
    """)
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "[3, 1]"), "outside the 3 x 3 grid")
    assert len(problems) == 1


def test_negative_cells_are_outside_the_grid_wherever_a_cell_is_written(lab):
    """Cells count from 0: -1 would index from the far wall in numpy, and must be refused."""
    path = protocol(lab, """
    trials:
      - trial: {cough_cell: [-1, 0], orientation: N}
      - trial: {cough_cell: [1, 1], orientation: N, purifier: {cell: [0, -2], fan: 2}}
      - sweep:
          cough_cell: [[1, 1], [2, -1]]
          orientation: [N]
    """)
    problems = problems_of(load_protocol, path)
    for snippet, cell in (("[-1, 0]", "[-1, 0]"), ("[0, -2]", "[0, -2]"), ("[2, -1]", "[2, -1]")):
        assert_problem(problems, path, line_of(path, snippet),
                       f"cell {cell} is outside the 3 x 3 grid (rows 0-2, cols 0-2)")
    assert len(problems) == 3


def test_cell_outside_grid_in_a_sweep_points_at_the_item(lab):
    path = protocol(lab, """
    trials:
      - sweep:
          cough_cell:
            - [0, 0]
            - [1, 7]
          orientation: N
    """)
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "[1, 7]"), "cell [1, 7] is outside")


def test_purifier_cell_under_furniture_is_an_error(lab):
    path = protocol(lab, """
    trials:
      - trial:
          cough_cell: [0, 0]
          orientation: N
          layout: furnished
          purifier: {cell: [1, 2], fan: 3}
    """)
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "purifier:"),
                   "occupied by furniture 'file-cabinet' in layout 'furnished'")


def test_cougher_cell_not_accessible_is_an_error(lab):
    testbed = (lab.root / "testbeds" / "chamber-3x3.yaml").read_text()
    lab.write("testbeds/small.yaml", testbed.replace("accessible: all",
                                                     "accessible: [[0, 0], [1, 1], [0, 2]]"))
    path = protocol(lab, """
    trials:
      - trial: {cough_cell: [2, 2], orientation: N}
    """, header=HEADER.replace("chamber-3x3", "small"))
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "[2, 2]"), "not one of the testbed's accessible")


def test_purifier_and_cougher_cannot_share_a_cell(lab):
    path = protocol(lab, """
    trials:
      - trial: {cough_cell: [1, 1], orientation: N, purifier: {cell: [1, 1]}}
    """)
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "purifier"), "cannot share cell [1, 1]")


def test_orientation_must_be_a_compass_point(lab):
    path = protocol(lab, """
    trials:
      - trial:
          cough_cell: [1, 1]
          orientation: NE
    """)
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "NE"), "orientation 'NE' is not one of N, E, S, W")


def test_negative_and_unitless_durations_are_errors(lab):
    path = protocol(lab, """
    defaults:
      record: -5 min
      baseline: 30
    trials:
      - trial: {cough_cell: [1, 1], orientation: N}
    """)
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "-5 min"), "negative")
    assert_problem(problems, path, line_of(path, "baseline: 30"), "30 has no unit")


def test_fan_levels_the_devices_do_not_have(lab):
    path = protocol(lab, """
    trials:
      - trial:
          cough_cell: [1, 1]
          orientation: N
          ac: {power: on, fan: turbo}
      - trial:
          cough_cell: [1, 1]
          orientation: N
          purifier: {cell: [0, 0], fan: 5}
    """)
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "turbo"), "AC fan level 'turbo'")
    assert_problem(problems, path, line_of(path, "fan: 5"),
                   "purifier fan level 5 is not one the core-200s has (1, 2, 3)")


def test_missing_testbed_and_profile_files(lab):
    path = protocol(lab, """
    trials:
      - trial: {cough_cell: [1, 1], orientation: N}
    """, header="name: t\ntestbed: testbeds/none.yaml\ndevices: devices/gone.yaml\n")
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, 2, "testbed file 'testbeds/none.yaml' not found")
    assert_problem(problems, path, 3, "devices file 'devices/gone.yaml' not found")


def test_profile_lacking_a_role_the_trial_needs(lab):
    lab.write("devices/bare.yaml", """
    name: bare
    sensors: {"*": {driver: sim}}
    cougher:
      rover: {driver: sim}
      fog: {driver: sim}
      compressor: {driver: sim}
    """)
    path = protocol(lab, """
    trials:
      - trial: {cough_cell: [1, 1], orientation: N}
      - trial:
          cough_cell: [1, 1]
          orientation: N
          purifier: {cell: [0, 0]}
    """, header=HEADER.replace("sim.yaml", "bare.yaml"))
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "purifier:"),
                   "lacks 'purifier.rover' and 'purifier.fan'")
    assert len(problems) == 1


def test_profile_without_the_cougher_is_reported_at_devices(lab):
    lab.write("devices/sensors-only.yaml", 'name: s\nsensors: {"*": {driver: sim}}\n')
    path = protocol(lab, """
    trials:
      - trial: {cough_cell: [1, 1], orientation: N}
    """, header=HEADER.replace("sim.yaml", "sensors-only.yaml"))
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, 3, "lacks 'cougher.rover', 'cougher.fog', 'cougher.compressor'")


def test_profile_missing_a_sensor_of_the_testbed(lab):
    lab.write("devices/one.yaml", """
    name: one
    sensors: {pm-11: {driver: sim}}
    cougher: {rover: {driver: sim}, fog: {driver: sim}, compressor: {driver: sim}}
    """)
    path = protocol(lab, """
    trials:
      - trial: {cough_cell: [1, 1], orientation: N}
    """, header=HEADER.replace("sim.yaml", "one.yaml"))
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, 3, "no driver for sensor 'pm-00'")


def test_problems_in_the_testbed_are_reported_in_the_testbed(lab):
    testbed = lab.write("testbeds/broken.yaml", """
    name: broken
    room: {size_m: [3, 3, 2.4]}
    grid: {rows: 3, cols: 3}
    sensors:
      - {id: pm-00, cell: [0, 0]}
      - {id: pm-00, cell: [5, 0]}
    """)
    path = protocol(lab, """
    trials:
      - trial: {cough_cell: [1, 1], orientation: N}
    """, header=HEADER.replace("chamber-3x3", "broken"))
    problems = problems_of(load_protocol, path)
    assert_problem(problems, testbed, 6, "sensor id 'pm-00' is used twice")
    assert_problem(problems, testbed, 6, "cell [5, 0] is outside the 3 x 3 grid")


def test_profile_driver_typo_and_secret_are_reported(lab):
    profile = lab.write("devices/typo.yaml", """
    name: typo
    sensors:
      "*": {driver: sps30-usb, port: /dev/ttyUSB0}
    cougher: {rover: {driver: sim}, fog: {driver: sim}, compressor: {driver: sim}}
    purifier:
      rover: {driver: sim}
      fan: {driver: vesync, password: hunter2}
    """)
    path = protocol(lab, """
    trials:
      - trial: {cough_cell: [1, 1], orientation: N}
    """, header=HEADER.replace("sim.yaml", "typo.yaml"))
    problems = problems_of(load_protocol, path)
    assert_problem(problems, profile, 3, "driver 'sps30-usb' is not one of 'sim', 'sps30-uart'")
    assert_problem(problems, profile, 7, "credentials never go in a profile")
    assert not any("hunter2" in p.message for p in problems)


def test_empty_file(lab):
    path = lab.write("p.yaml", "")
    assert_problem(problems_of(load_protocol, path), path, 1, "the file is empty")


def test_yaml_syntax_error_has_its_line(lab):
    path = lab.write("p.yaml", "name: t\ntrials:\n  - trial: {cough_cell: [1, 1]\n")
    assert_problem(problems_of(load_protocol, path), path, 4, "YAML syntax error")


def test_duplicate_key_is_an_error(lab):
    path = lab.write("p.yaml", "name: t\nname: u\n")
    assert_problem(problems_of(load_protocol, path), path, 2, "duplicate key")


def test_binary_junk(lab):
    path = lab.write("p.yaml", b"name: t\n\x89PNG\r\n\x1a\n\xff\xfe")
    assert_problem(problems_of(load_protocol, path), path, 2, "not a UTF-8 text file")
    nul = lab.write("q.yaml", b"name: t\ntrials: \x00\x00\n")
    assert_problem(problems_of(load_protocol, nul), nul, 2, "NUL byte")


def test_top_level_must_be_a_mapping(lab):
    path = lab.write("p.yaml", "- just\n- a list\n")
    assert_problem(problems_of(load_protocol, path), path, 1, "expected a protocol: a mapping")


def test_missing_required_keys_and_bad_entry(lab):
    path = lab.write("p.yaml", "name: t\ntrials:\n  - {sweep: {}, trial: {}}\n  - 5\n")
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, 1, "missing required key 'testbed'")
    assert_problem(problems, path, 1, "missing required key 'devices'")
    assert_problem(problems, path, 3, "exactly one of sweep:, trial: or prompt:")
    assert_problem(problems, path, 4, "exactly one of sweep:, trial: or prompt:")


def test_all_problems_of_a_file_come_at_once(lab):
    path = protocol(lab, """
    defaults:
      record: 15
    trials:
      - trial: {cough_cell: [1, 1], orientation: X}
      - trial: {cough_cell: [9, 9], orientation: N}
      - sweep: {cough_cell: all, orientation: all}
        order: {blocked: purifier}
    """)
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "record: 15"), "no unit")
    assert_problem(problems, path, line_of(path, "orientation: X"), "orientation 'X'")
    assert_problem(problems, path, line_of(path, "[9, 9]"), "outside the 3 x 3 grid")
    assert_problem(problems, path, line_of(path, "blocked"), "cannot block on 'purifier'")
    assert len(problems) == 4


def test_block_on_a_factor_the_sweep_lacks(lab):
    path = protocol(lab, """
    trials:
      - sweep: {cough_cell: all, orientation: all}
        order: {blocked: purifier}
    """)
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "blocked"), "cannot block on 'purifier'")


def test_cough_sequence_that_does_not_fit(lab):
    path = protocol(lab, """
    trials:
      - trial:
          cough_cell: [1, 1]
          orientation: N
          cough: {count: 3, interval: 2 s, fog: 3 s}
      - trial:
          cough_cell: [1, 1]
          orientation: N
          cough: {count: 3, interval: 60 s}
          record: 90 s
    """)
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "interval: 2 s"), "interval 2 s is shorter")
    assert_problem(problems, path, line_of(path, "record: 90 s"), "shorter than the cough sequence")


def test_missing_cough_cell_and_orientation(lab):
    path = protocol(lab, """
    trials:
      - trial: {layout: base}
    """)
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "layout"), "no cough_cell")
    assert_problem(problems, path, line_of(path, "layout"), "no orientation")


def test_purifier_all_belongs_in_a_sweep(lab):
    path = protocol(lab, """
    trials:
      - trial: {cough_cell: [1, 1], orientation: N, purifier: {cell: all}}
    """)
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "cell: all"), "belongs in a sweep")


def test_protocol_error_is_our_error_and_a_value_error(lab):
    path = lab.write("p.yaml", "")
    try:
        load_protocol(path)
    except ProtocolError as exc:
        assert isinstance(exc, AerosafeError) and isinstance(exc, ValueError)
        assert str(exc) == f"{path}:1:1: the file is empty"


def test_cough_longer_than_the_relay_watchdog_allows(lab):
    path = protocol(lab, """
    trials:
      - trial:
          cough_cell: [1, 1]
          orientation: N
          cough: {fog: 45 s}
    """)
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "fog: 45 s"),
                   "cough fog 45 s is longer than the fog relay may stay on (its max_on is 30 s")
