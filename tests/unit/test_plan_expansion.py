"""How a protocol's entries expand into trials: defaults, ``all``, sample, limits, messages.

Expected counts come from the chamber's layout (tests/README: the shipped ``chamber-3x3``):
the base layout has all 9 cells accessible; ``furnished`` puts the cardboard box on [1, 0] and
the file cabinet on [1, 2], leaving 7.
"""

from __future__ import annotations

import textwrap
from collections import Counter

from aerosafe_daq.protocol import load_protocol
from tests.conftest import assert_problem, line_of, problems_of

HEADER = """
name: t
testbed: testbeds/chamber-3x3.yaml
devices: devices/sim.yaml
"""
FURNISHED = [(0, 0), (0, 1), (0, 2), (1, 1), (2, 0), (2, 1), (2, 2)]


def protocol(lab, body: str, name: str = "p.yaml"):
    return lab.write(name, HEADER.lstrip("\n") + textwrap.dedent(body).strip("\n") + "\n")


def test_the_default_layout_decides_which_cells_all_means(lab):
    plan = load_protocol(protocol(lab, """
    defaults: {layout: furnished, orientation: N}
    trials:
      - sweep: {cough_cell: all}
    """))
    assert [t.cough_cell for t in plan.trials] == FURNISHED
    assert {t.layout for t in plan.trials} == {"furnished"}


def test_a_layout_factor_decides_all_for_the_purifier_too(lab):
    plan = load_protocol(protocol(lab, """
    defaults: {orientation: N}
    trials:
      - sweep:
          layout: [furnished]
          cough_cell: [[1, 1]]
          purifier: [{cell: all}]
    """))
    assert sorted(t.purifier.cell for t in plan.trials) == [c for c in FURNISHED if c != (1, 1)]
    assert not plan.skipped  # 'all' offers only the layout's free cells: nothing to skip


def test_all_keeps_the_other_values_of_its_list(lab):
    plan = load_protocol(protocol(lab, """
    defaults: {orientation: N}
    trials:
      - sweep:
          cough_cell: [[2, 2], all]
          purifier: [{cell: [0, 0]}, {cell: all}]
    """))
    cells = Counter(t.cough_cell for t in plan.trials)
    # [2, 2] twice over (written, and in all), every other cell once; each with 1 + 8 purifiers
    # less the combination that puts the purifier on the cougher's cell
    assert cells[(2, 2)] == 2 * (1 + 8) and cells[(0, 1)] == 1 + 8
    assert cells[(0, 0)] == 0 + 8  # the purifier's written [0, 0] is its own cell: skipped
    assert any(t.purifier.cell == (0, 0) for t in plan.trials if t.cough_cell == (2, 2))


def test_a_purifier_all_before_the_cough_cell_sees_no_stale_cell(lab):
    """Factors expand in the order written; ``all`` for the purifier leaves out only the cough
    cell already chosen, so every orientation gets the same combinations."""
    plan = load_protocol(protocol(lab, """
    trials:
      - sweep:
          orientation: [N, E]
          purifier: [{cell: all}]
          cough_cell: all
    """))
    per = Counter(t.orientation for t in plan.trials)
    assert per == {"N": 9 * 8, "E": 9 * 8}


def test_sweep_trials_and_skips_name_their_entry(lab):
    plan = load_protocol(protocol(lab, """
    defaults: {orientation: N}
    trials:
      - trial: {cough_cell: [0, 0]}
      - sweep: {cough_cell: [[1, 1], [2, 2]], purifier: [{cell: [2, 2]}]}
        repeats: 2
    """))
    assert [(t.entry, t.repeat) for t in plan.trials] == [(0, 0), (1, 0), (1, 1)]
    assert [s.entry for s in plan.skipped] == [1]
    assert "purifier and cougher both at [2, 2]" in plan.skipped[0].reason


def test_a_sample_may_take_every_runnable_combination(lab):
    body = """
    defaults: {orientation: N}
    trials:
      - sweep: {cough_cell: all}
        sample: %d
    """
    assert len(load_protocol(protocol(lab, body % 9)).trials) == 9
    path = protocol(lab, body % 10, "q.yaml")
    assert_problem(problems_of(load_protocol, path), path, line_of(path, "sample"),
                   "sample 10 is more than the sweep's 9 runnable combinations")


def test_a_problem_inside_a_sweep_is_reported_at_the_sweep(lab):
    path = protocol(lab, """
    trials:
      - sweep: {cough_cell: [[1, 1]]}
    """)
    assert_problem(problems_of(load_protocol, path), path, line_of(path, "sweep"),
                   "no orientation: give it in the trial, the sweep or defaults")


def test_blocking_on_a_missing_factor_lists_the_sweeps_factors(lab):
    path = protocol(lab, """
    defaults: {orientation: N}
    trials:
      - sweep: {cough_cell: [[1, 1]], baseline: [1 min, 2 min]}
        order: {blocked: ac}
    """)
    (problem,) = problems_of(load_protocol, path)
    assert problem.message == ("cannot block on 'ac': it is not a factor of this sweep "
                               "(factors: cough_cell, baseline)")


# ---- limits at their edges ----------------------------------------------------------------
def test_a_sweep_exactly_at_the_trial_limit_runs(lab):
    """Only ``all`` counts as every cell: a sweep of one written cell by four orientations is
    four trials, within ``limits.trials: 4``."""
    plan = load_protocol(protocol(lab, """
    limits: {trials: 4}
    trials:
      - sweep: {cough_cell: [[1, 1]], orientation: [N, E, S, W], purifier: [{cell: [0, 0]}]}
    """))
    assert len(plan.trials) == 4


def test_repeats_of_a_sweep_count_against_the_limit(lab):
    path = protocol(lab, """
    limits: {trials: 8}
    trials:
      - sweep: {cough_cell: [[1, 1]], orientation: [N, E, S, W]}
        repeats: 3
    """)
    (problem,) = problems_of(load_protocol, path)
    assert (problem.line, problem.message) == (line_of(path, "sweep"), (
        "this sweep expands to 12 trials, more than limits.trials (8) allows; raise "
        "limits.trials if the campaign is meant to be this large"))


def test_the_limit_left_after_earlier_entries_is_named(lab):
    path = protocol(lab, """
    limits: {trials: 5}
    trials:
      - trial: {cough_cell: [1, 1], orientation: N}
        repeats: 5
      - trial: {cough_cell: [1, 1], orientation: N}
    """)
    (problem,) = problems_of(load_protocol, path)
    assert problem.message == ("this entry repeats to 1 trials, more than the 0 left under "
                               "limits.trials (5); raise limits.trials if the campaign is "
                               "meant to be this large")


def test_a_phase_exactly_at_the_duration_limit_runs(lab):
    plan = load_protocol(protocol(lab, """
    limits: {duration: 2 h}
    trials:
      - trial: {cough_cell: [1, 1], orientation: N, record: 2 h, baseline: 2 h}
    """))
    assert plan.trials[0].record_s == 7200.0
    path = protocol(lab, """
    limits: {duration: 2 h}
    trials:
      - trial: {cough_cell: [1, 1], orientation: N, record: 2 h 1 s}
    """, "q.yaml")
    (problem,) = problems_of(load_protocol, path)
    assert (problem.line, problem.message) == (line_of(path, "record"), (
        "record 7201 s is longer than limits.duration (2 h 00 min); raise "
        "limits.duration if it is meant to be"))


def test_a_built_in_default_past_the_duration_limit_is_reported_at_the_trial(lab):
    """The built-in record is 15 min; a limit below it is reported where the trial is, since
    nothing in the file says record."""
    path = protocol(lab, """
    limits: {duration: 10 min}
    trials:
      - trial: {cough_cell: [1, 1], orientation: N, baseline: 1 min, settle: {until: none}}
    """)
    (problem,) = problems_of(load_protocol, path)
    assert (problem.line, problem.message) == (line_of(path, "- trial"), (
        "record 15 min is longer than limits.duration (10 min); raise limits.duration if it "
        "is meant to be"))


def test_a_duration_just_over_a_minute_is_shown_in_seconds(lab):
    path = protocol(lab, """
    limits: {duration: 1 min}
    trials:
      - trial: {cough_cell: [1, 1], orientation: N, baseline: 30 s, record: 60.5 s,
                settle: {until: none}}
    """)
    (problem,) = problems_of(load_protocol, path)
    assert problem.message.startswith("record 60.5 s is longer than limits.duration (1 min)")
