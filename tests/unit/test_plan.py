"""Expanding protocols into plans: sweep order, seeds, repeats, blocking, prompts, estimates."""

from __future__ import annotations

import textwrap
from collections import Counter

import pytest

from aerosafe_daq.protocol import Prompt, estimate, load_protocol
from aerosafe_daq.protocol.plan import timeline
from tests.conftest import PROTOCOLS

HEADER = "name: t\ntestbed: testbeds/chamber-3x3.yaml\ndevices: devices/sim.yaml\n"


def plan_of(lab, body: str, header: str = HEADER):
    return load_protocol(lab.write("p.yaml", header + textwrap.dedent(body).lstrip("\n")))


def conditions(trial):
    return (trial.cough_cell, trial.orientation, trial.ac.label(), trial.purifier.label(),
            trial.repeat)


@pytest.mark.parametrize("name", sorted(p.name for p in PROTOCOLS.glob("*.yaml")))
def test_shipped_protocols_validate(name):
    plan = load_protocol(PROTOCOLS / name)
    assert plan.trials
    assert estimate(plan).duration_s > 0


def test_sweep_is_a_full_factorial_in_the_order_written(lab):
    plan = plan_of(lab, """
    trials:
      - sweep:
          orientation: [N, S]
          cough_cell: [[0, 0], [2, 1], [1, 1]]
    """)
    got = [(t.orientation, t.cough_cell) for t in plan.trials]
    assert got == [("N", (0, 0)), ("N", (2, 1)), ("N", (1, 1)),
                   ("S", (0, 0)), ("S", (2, 1)), ("S", (1, 1))]


def test_all_cells_and_orientations(lab):
    plan = plan_of(lab, """
    trials:
      - sweep: {cough_cell: all, orientation: all}
    """)
    assert len(plan.trials) == 36
    assert plan.trials[0].cough_cell == (0, 0) and plan.trials[0].orientation == "N"
    assert [t.orientation for t in plan.trials[:4]] == ["N", "E", "S", "W"]


def test_repeats_run_the_whole_sweep_again(lab):
    plan = plan_of(lab, """
    trials:
      - sweep: {cough_cell: [[0, 0], [1, 1]], orientation: N}
        repeats: 3
    """)
    assert [(t.cough_cell, t.repeat) for t in plan.trials] == [
        ((0, 0), 0), ((1, 1), 0), ((0, 0), 1), ((1, 1), 1), ((0, 0), 2), ((1, 1), 2)]
    assert [t.index for t in plan.trials] == list(range(6))


SHUFFLED = """
trials:
  - sweep: {cough_cell: all, orientation: all}
    repeats: 2
    order: shuffled
"""


def test_same_seed_same_order_other_seed_other_order_same_trials(lab):
    first = [conditions(t) for t in plan_of(lab, SHUFFLED, HEADER + "seed: 3\n").trials]
    again = [conditions(t) for t in plan_of(lab, SHUFFLED, HEADER + "seed: 3\n").trials]
    other = [conditions(t) for t in plan_of(lab, SHUFFLED, HEADER + "seed: 4\n").trials]
    listed = [conditions(t) for t in plan_of(lab, SHUFFLED.replace("shuffled", "as-listed"),
                                             HEADER + "seed: 3\n").trials]
    assert first == again
    assert first != other
    assert first != listed
    assert Counter(first) == Counter(other) == Counter(listed)


def test_blocked_order_groups_by_the_factor_and_shuffles_within(lab):
    body = """
    trials:
      - sweep:
          cough_cell: all
          ac: [{power: off}, {power: on, fan: high}, {power: on, fan: low}]
          orientation: W
        order: {blocked: ac}
    """
    plan = plan_of(lab, body, HEADER + "seed: 5\n")
    acs = [t.ac.label() for t in plan.trials]
    assert acs == ["off"] * 9 + ["high@north"] * 9 + ["low@north"] * 9
    cells = [t.cough_cell for t in plan.trials[:9]]
    assert sorted(cells) == [(r, c) for r in range(3) for c in range(3)]
    assert cells != sorted(cells)  # shuffled within the block
    # the YAML-friendly string spelling means the same
    same = plan_of(lab, body.replace("{blocked: ac}", '"blocked: ac"'), HEADER + "seed: 5\n")
    assert [conditions(t) for t in same.trials] == [conditions(t) for t in plan.trials]


def test_defaults_fill_what_a_trial_leaves_out(lab):
    plan = plan_of(lab, """
    defaults:
      baseline: 1 min
      record: 10 min
      cough: {count: 2, interval: 30 s}
      ac: {power: on, fan: high}
    trials:
      - trial: {cough_cell: [1, 1], orientation: N, cough: {count: 3}, record: 12 min}
    """)
    trial = plan.trials[0]
    assert trial.baseline_s == 60.0 and trial.record_s == 720.0
    assert (trial.cough.count, trial.cough.interval_s, trial.cough.duration_s,
            trial.cough.fog_s) == (3, 30.0, 0.95, 3.0)
    assert trial.ac.power and trial.ac.fan == "high"
    assert trial.ac.flow_m3_per_s == pytest.approx(400 / 3600)
    assert not trial.purifier.power


def test_purifier_levels_come_from_the_profile_model(lab):
    plan = plan_of(lab, """
    trials:
      - trial: {cough_cell: [1, 1], orientation: N, purifier: {cell: [0, 0]}}
      - trial: {cough_cell: [1, 1], orientation: N, purifier: {cell: policy, fan: 1}}
    """)
    top, policy = plan.trials
    assert top.purifier.fan == 3 and top.purifier.cadr_m3_per_s == pytest.approx(167 / 3600)
    assert policy.purifier.policy and policy.purifier.cell is None
    assert policy.purifier.cadr_m3_per_s < top.purifier.cadr_m3_per_s


def test_purifier_at_every_cell_but_the_cougher(lab):
    plan = plan_of(lab, """
    trials:
      - sweep:
          cough_cell: [[1, 1], [0, 0]]
          purifier: {cell: all, fan: 2}
          orientation: N
    """)
    assert len(plan.trials) == 16
    assert all(t.purifier.cell != t.cough_cell for t in plan.trials)
    assert not plan.skipped


def test_sweep_combinations_that_cannot_run_are_left_out_and_listed(lab):
    plan = plan_of(lab, """
    trials:
      - sweep:
          cough_cell: [[1, 1], [0, 0]]
          purifier: [{cell: [0, 0]}, {power: off}]
          orientation: N
      - sweep:
          layout: [base, furnished]
          cough_cell: [[1, 0], [0, 1]]
          orientation: N
    """)
    got = [(t.cough_cell, t.purifier.label(), t.layout) for t in plan.trials]
    assert ((0, 0), "0,0 f3", "base") not in got
    assert ((1, 0), "off", "furnished") not in got  # the cardboard box stands there
    assert ((0, 1), "off", "furnished") in got
    assert len(plan.trials) == 3 + 3
    reasons = [s.reason for s in plan.skipped]
    assert reasons == ["purifier and cougher both at [0, 0]",
                       "cough cell: cell [1, 0] is occupied by furniture 'cardboard-box' "
                       "in layout 'furnished'"]


def test_all_cells_leave_out_furniture_of_the_layout(lab):
    plan = plan_of(lab, """
    trials:
      - sweep: {cough_cell: all, orientation: N, layout: furnished}
    """)
    cells = {t.cough_cell for t in plan.trials}
    assert len(cells) == 7 and (1, 0) not in cells and (1, 2) not in cells


def test_prompts_stand_between_trials(lab):
    plan = plan_of(lab, """
    trials:
      - trial: {cough_cell: [1, 1], orientation: N}
        repeats: 2
      - prompt: Move the AC to the east wall
      - trial: {cough_cell: [1, 1], orientation: N, ac: {power: off, location: east}}
      - prompt: Done
    """)
    kinds = [type(s).__name__ for s in plan.steps]
    assert kinds == ["Trial", "Trial", "Prompt", "Trial", "Prompt"]
    assert plan.prompts[0] == Prompt("Move the AC to the east wall", 1, 2)
    assert plan.prompts[1].before_trial == 3
    assert plan.trials[2].ac.location == "east"


def test_estimate_adds_travel_baseline_fog_record_and_settle_timeout(lab):
    plan = plan_of(lab, """
    defaults:
      baseline: 60 s
      record: 10 min
      settle: {until: baseline, hold: 20 s, timeout: 5 min}
      cough: {fog: 4 s}
    trials:
      - trial: {cough_cell: [2, 2], orientation: N}
      - trial: {cough_cell: [2, 2], orientation: S, settle: {until: none}}
    """)
    first, second = estimate(plan).trials
    # cougher home [0, 2] -> [2, 2]: two 1 m cells north at 0.2 m/s
    assert first.travel_s == pytest.approx(10.0)
    assert first.max_s == pytest.approx(10 + 60 + 4 + 600 + 300)
    assert first.min_s == pytest.approx(10 + 60 + 4 + 600 + 20)
    assert second.travel_s == 0.0 and second.max_s == second.min_s == pytest.approx(664)
    assert estimate(plan).duration_s == pytest.approx(first.max_s + second.max_s)


def test_travel_goes_around_furniture(lab):
    plan = plan_of(lab, """
    trials:
      - trial: {cough_cell: [0, 0], orientation: N, layout: furnished}
      - trial: {cough_cell: [2, 0], orientation: N, layout: furnished}
    """)
    second = estimate(plan).trials[1]
    # [0,0] -> [2,0] with the box on [1,0]: around through [0,1], [1,1], [2,1]: 4 m
    assert second.travel_s == pytest.approx(4.0 / 0.2)


def test_timeline_fires_fog_then_valve_for_each_cough(lab):
    plan = plan_of(lab, """
    trials:
      - trial:
          cough_cell: [1, 1]
          orientation: E
          cough: {count: 2, interval: 30 s, duration: 1 s, fog: 3 s}
          purifier: {cell: [0, 0], fan: 2}
    """)
    actions = [(a.t_s, a.role, a.command) for a in timeline(plan.trials[0])
               if a.role.startswith("cougher.") and a.t_s is not None]
    assert actions == [
        (-3.0, "cougher.fog", "on"), (0.0, "cougher.fog", "off"),
        (0.0, "cougher.compressor", "on"), (1.0, "cougher.compressor", "off"),
        (27.0, "cougher.fog", "on"), (30.0, "cougher.fog", "off"),
        (30.0, "cougher.compressor", "on"), (31.0, "cougher.compressor", "off")]
    setup = [(a.role, a.detail) for a in timeline(plan.trials[0]) if a.t_s is None]
    assert ("purifier.rover", "cell [0, 0]") in setup
    assert ("cougher.rover", "cell [1, 1] heading E") in setup


def test_protocol_hash_changes_with_the_protocol(lab):
    one = plan_of(lab, "trials:\n  - trial: {cough_cell: [1, 1], orientation: N}\n")
    same = plan_of(lab, "trials:\n  - trial: {cough_cell: [1, 1], orientation: N}\n")
    other = plan_of(lab, "trials:\n  - trial: {cough_cell: [1, 1], orientation: E}\n")
    assert one.protocol_hash == same.protocol_hash != other.protocol_hash
    assert one.protocol_hash.startswith("sha256:")


def test_a_shuffled_order_is_the_same_in_every_process(lab):
    """The order is drawn from the protocol's seed only: another interpreter (another
    PYTHONHASHSEED, as a resumed run or a second host has) expands the same trials in the same
    order with the same protocol hash, or --resume would refuse the session."""
    import json
    import os
    import subprocess
    import sys

    path = lab.write("p.yaml", HEADER + textwrap.dedent("""
    seed: 7
    trials:
      - sweep:
          cough_cell: [[0, 0], [1, 1], [2, 2], [0, 2]]
          orientation: [N, E, S, W]
          ac: [{power: off}, {power: on, fan: low}]
        order: shuffled
    """).lstrip("\n"))
    code = ("import json, sys; from aerosafe_daq.protocol import load_protocol; "
            "p = load_protocol(sys.argv[1]); print(json.dumps([p.protocol_hash, "
            "[[list(t.cough_cell), t.orientation, t.ac.label()] for t in p.trials]]))")
    runs = [json.loads(subprocess.run([sys.executable, "-c", code, str(path)], check=True,
                                      capture_output=True, text=True,
                                      env={**os.environ, "PYTHONHASHSEED": seed}).stdout)
            for seed in ("0", "1", "4242")]
    assert runs[0] == runs[1] == runs[2]
    here = load_protocol(path)
    assert runs[0][0] == here.protocol_hash
    order = [(tuple(c), o, a) for c, o, a in runs[0][1]]
    assert len(set(order)) == 32  # the full factorial, each once
    as_listed = [(c, o, a) for c in ((0, 0), (1, 1), (2, 2), (0, 2))
                 for o in "NESW" for a in ("off", "low@north")]
    assert sorted(order) == sorted(as_listed) and order != as_listed  # shuffled, not listed
