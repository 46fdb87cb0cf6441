"""The exact words and place of each kind of validation problem, as docs/protocols.md shows them.

A problem reads ``file:line:col: [dotted.path: ]message``: the path names where in the
document the bad value sits (``trials[0].trial.cough.count``), the message says what was
expected and quotes what was written. A value the field's own reader refuses (a unit, a
compass point, a purifier without power) is said in that reader's words, with no pydantic
prefix. Positions are 1-based; an unknown key is placed at the key, other problems at the value.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

import pytest

from aerosafe_daq.protocol import load_protocol
from aerosafe_daq.protocol.loader import _problem
from aerosafe_daq.protocol.source import parse_yaml
from tests.conftest import problems_of

HEADER = """
name: t
testbed: testbeds/chamber-3x3.yaml
devices: devices/sim.yaml
"""


def protocol(lab, body: str):
    return lab.write("p.yaml", HEADER.lstrip("\n") + textwrap.dedent(body).strip("\n") + "\n")


def shown(lab, body: str) -> list[tuple[int, int, str]]:
    return [(p.line, p.col, p.message) for p in problems_of(load_protocol, protocol(lab, body))]


def test_each_kind_of_problem_in_its_words_and_place(lab):
    assert shown(lab, """
    seed: abc
    defaults:
      baseline: -5 s
      orientation: N
    trials:
      - trial: {cough_cell: [1, 1], cough: {count: 2.5}, settle: {until: bogus}}
      - trial: {cough_cell: [1, 1], ac: {power: maybe}, purifier: {power: off, fan: 2}}
      - sweep: {cough_cell: [[1, 1]], orientation: [N, Q]}
        order: sideways
    """) == [
        (4, 7, "seed: expected a whole number, got 'abc'"),
        (6, 13, "'-5 s' is negative; a duration here must be zero or more"),
        (9, 48, "trials[0].trial.cough.count: expected a whole number, got 2.5"),
        (9, 62, "trials[0].trial.settle: until 'bogus' is not one of 'baseline', 'none'"),
        (10, 45, "power is 'on' or 'off', got 'maybe'"),
        (10, 63, "purifier cell or fan given but power is off"),
        (11, 52, "orientation 'Q' is not one of N, E, S, W"),
        (12, 12, "order is as-listed, shuffled or {blocked: FACTOR}, got 'sideways'"),
    ]


def test_entry_level_keys_are_placed_at_their_own_line(lab):
    assert shown(lab, """
    trials:
      - trial: {cough_cell: [1, 1], orientation: N}
        repeats: 0
      - prompt: ""
      - sweep: {cough_cell: [[1, 1]], orientation: N}
        sample: -1
      - {trial: {}, sweep: {}}
    """) == [
        (6, 14, "trials[0].repeats: must be more than 0, got 0"),
        (7, 13, "trials[1].prompt: must not be empty, got ''"),
        (9, 13, "trials[2].sample: must be more than 0, got -1"),
        (10, 5, "trials[3]: each entry of trials has exactly one of sweep:, trial: or prompt:"),
    ]


def test_the_header_fields_in_words(lab):
    problems = problems_of(load_protocol, lab.write("p.yaml", textwrap.dedent("""\
    name: "t t"
    testbed: testbeds/chamber-3x3.yaml
    devices: devices/sim.yaml
    trials: []
    """)))
    assert [(p.line, p.col, p.message) for p in problems] == [
        (1, 7, "name: expected letters, digits, '.', '_' and '-', starting with a letter or "
               "digit, got 't t'"),
        (4, 9, "trials: needs at least 1 item(s), got []"),
    ]


def test_an_unknown_key_is_placed_at_the_key_and_lists_what_is_allowed(lab):
    assert shown(lab, """
    defaults:
      baselin: 2 min
    trials:
      - trial: {cough_cell: [1, 1], orientation: N, zzz: 1}
    """) == [
        (5, 3, "unknown key 'baselin' (did you mean 'baseline'?)"),
        (7, 49, "unknown key 'zzz' (allowed here: cough_cell, orientation, ac, purifier, cough, "
                "baseline, record, settle, layout)"),
    ]


def test_a_bad_default_drops_only_itself_when_the_trials_are_checked(lab):
    """The header does not validate, yet the trials are still checked against the testbed,
    with the defaults that were valid (orientation here): all problems come at once."""
    assert shown(lab, """
    seed: abc
    description: [not, text]
    defaults:
      orientation: N
      baseline: -5 s
    trials:
      - trial: {cough_cell: [7, 7]}
    """) == [
        (4, 7, "seed: expected a whole number, got 'abc'"),
        (5, 14, "description: expected text, got ['not', 'text']"),
        (8, 13, "'-5 s' is negative; a duration here must be zero or more"),
        (10, 25, "cough cell: cell [7, 7] is outside the 3 x 3 grid (rows 0-2, cols 0-2)"),
    ]


def test_any_failing_header_key_but_the_files_is_dropped_for_the_check_of_the_trials(lab):
    assert shown(lab, """
    aerosol: 5
    limits: {trials: 0}
    defaults: [1]
    trials:
      - trial: {cough_cell: [7, 7], orientation: N}
    """) == [
        (4, 10, "aerosol: expected text, got 5"),
        (5, 18, "limits.trials: must be more than 0, got 0"),
        (6, 11, "defaults: expected a mapping (key: value), got [1]"),
        (8, 25, "cough cell: cell [7, 7] is outside the 3 x 3 grid (rows 0-2, cols 0-2)"),
    ]


def test_blocking_a_sweep_without_factors_says_it_has_none(lab):
    assert shown(lab, """
    defaults: {cough_cell: [1, 1], orientation: N}
    trials:
      - sweep: {}
        order: {blocked: ac}
    """) == [(7, 12, "cannot block on 'ac': it is not a factor of this sweep (factors: none)")]


@pytest.mark.parametrize(("error", "message"), [
    ({"type": "assertion_error", "loc": ("seed",), "msg": "Assertion failed, seed must be odd"},
     "seed must be odd"),
    ({"type": "value_error", "loc": ("seed",), "msg": "no comma here"}, "no comma here"),
    ({"type": "union_tag_not_found", "loc": ("defaults", "settle"), "msg": "",
      "ctx": {"discriminator": "'until'"}}, "defaults.settle: missing 'until'"),
    ({"type": "union_tag_not_found", "loc": ("defaults", "settle"), "msg": ""},
     "defaults.settle: missing 'tag'"),
    ({"type": "union_tag_invalid", "loc": ("defaults",), "msg": "",
      "ctx": {"tag": "x", "expected_tags": "'a', 'b'"}},
     "defaults: tag 'x' is not one of 'a', 'b'"),
    ({"type": "string_pattern_mismatch", "loc": ("name",), "msg": "", "input": "y",
      "ctx": {"pattern": "^x$"}}, "name: expected text matching ^x$, got 'y'"),
    ({"type": "extra_forbidden", "loc": ("zzz",), "msg": ""}, "unknown key 'zzz'"),
    ({"type": "some_new_kind", "loc": (), "msg": "said by pydantic"}, "said by pydantic"),
])
def test_every_kind_of_error_pydantic_can_give_is_put_in_words(error, message):
    """What the formatter does with the error kinds our models do not raise today, so that a
    new field or a pydantic upgrade still gives a readable line (not "None", not a crash)."""
    source = parse_yaml("name: t\nseed: 1\ndefaults: {settle: {}}\nzzz: 1\n", Path("p.yaml"),
                        "p.yaml")
    assert _problem(source, error, notes={}).message == message


def test_a_choice_outside_its_list_and_a_trial_missing_a_field(lab):
    assert shown(lab, """
    trials:
      - trial: {cough_cell: [1, 1], orientation: N,
                purifier: {cell: policy, objective: fastest}}
      - trial: {cough_cell: [1, 1]}
    """) == [
        (6, 49, "trials[0].trial.purifier.objective: 'fastest' is not 'mrt' or 'exposure'"),
        (7, 12, "no orientation: give it in the trial, the sweep or defaults"),
    ]
