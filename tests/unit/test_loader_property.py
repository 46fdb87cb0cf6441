"""Whatever bytes or YAML the loader is fed, it returns a Plan or raises ProtocolError."""

from __future__ import annotations

import json
import shutil

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aerosafe_daq.errors import ProtocolError
from aerosafe_daq.protocol import Plan, load_protocol
from tests.conftest import PROTOCOLS

KEYS = ["name", "testbed", "devices", "seed", "defaults", "trials", "sweep", "trial", "prompt",
        "repeats", "order", "blocked", "cough_cell", "orientation", "ac", "purifier", "cough",
        "baseline", "record", "settle", "layout", "power", "fan", "cell", "location", "count",
        "interval", "duration", "fog", "until", "within", "hold", "timeout", "description"]
WORDS = ["all", "policy", "on", "off", "N", "E", "S", "W", "low", "high", "base", "furnished",
         "baseline", "none", "shuffled", "as-listed", "blocked: ac", "15 min", "0.95 s",
         "-3 s", "3 ug/m3", "30", "testbeds/chamber-3x3.yaml", "devices/sim.yaml",
         "devices/lab.yaml", "north", "east"]

scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-5, 12), st.floats(allow_nan=False, width=32),
    st.sampled_from(WORDS), st.text(max_size=12),
    st.lists(st.integers(-1, 4), min_size=2, max_size=2),
)
values = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=4),
        st.dictionaries(st.sampled_from(KEYS), inner, max_size=5),
    ),
    max_leaves=25,
)
protocol_like = st.fixed_dictionaries(
    {"name": st.sampled_from(["t", "x y", "", "ok-1"]),
     "testbed": st.sampled_from(["testbeds/chamber-3x3.yaml", "nope.yaml", "devices/sim.yaml"]),
     "devices": st.sampled_from(["devices/sim.yaml", "devices/lab.yaml", "testbeds"])},
    optional={"defaults": values, "seed": scalars,
              "trials": st.lists(st.dictionaries(st.sampled_from(KEYS), values, max_size=4),
                                 max_size=4)},
)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    root = tmp_path_factory.mktemp("prop")
    shutil.copytree(PROTOCOLS / "testbeds", root / "testbeds")
    shutil.copytree(PROTOCOLS / "devices", root / "devices")
    return root


def _only_plan_or_protocol_error(path):
    """A ProtocolError that lists its problems at real positions, or a Plan that is valid."""
    try:
        result = load_protocol(path)
    except ProtocolError as exc:
        assert exc.problems, "a ProtocolError always lists its problems"
        for problem in exc.problems:
            assert problem.line >= 1 and problem.col >= 1 and problem.message
        return None
    assert isinstance(result, Plan)
    assert_valid(result)
    return result


def assert_valid(plan: Plan) -> None:
    """What every accepted plan holds, whatever it was written as: cells in the grid, a known
    heading, finite non-negative times, distinct trial indexes, a hash that reproduces."""
    grid = plan.testbed.grid
    inside = lambda cell: 0 <= cell[0] < grid.rows and 0 <= cell[1] < grid.cols  # noqa: E731
    for trial in plan.trials:
        assert inside(trial.cough_cell), trial.cough_cell
        assert trial.orientation in ("N", "E", "S", "W")
        if trial.purifier.power and trial.purifier.cell is not None:
            assert inside(trial.purifier.cell), trial.purifier.cell
        assert 0.0 <= trial.baseline_s < float("inf") and 0.0 < trial.record_s < float("inf")
    indexes = [t.index for t in plan.trials]
    assert len(set(indexes)) == len(indexes)
    assert plan.protocol_hash.startswith("sha256:")


SETTINGS = settings(max_examples=150, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])


@SETTINGS
@given(data=protocol_like)
def test_protocol_shaped_yaml(folder, data):
    path = folder / "p.yaml"
    path.write_text(json.dumps(data))  # JSON is YAML
    _only_plan_or_protocol_error(path)


@SETTINGS
@given(data=values)
def test_any_yaml_document(folder, data):
    path = folder / "p.yaml"
    path.write_text(json.dumps(data))
    _only_plan_or_protocol_error(path)


@SETTINGS
@given(text=st.text(alphabet=st.sampled_from(list("abN: -[]{},'\"&*!|>#%@`\t\n0123456789.")),
                    max_size=80))
def test_yaml_like_text(folder, text):
    path = folder / "p.yaml"
    path.write_text(text)
    _only_plan_or_protocol_error(path)


@SETTINGS
@given(raw=st.binary(max_size=200))
def test_arbitrary_bytes(folder, raw):
    path = folder / "p.yaml"
    path.write_bytes(raw)
    _only_plan_or_protocol_error(path)


cells = st.lists(st.integers(-2, 4), min_size=2, max_size=2)
simple_protocol = st.fixed_dictionaries({
    "name": st.just("t"), "testbed": st.just("testbeds/chamber-3x3.yaml"),
    "devices": st.just("devices/sim.yaml"),
    "trials": st.lists(st.fixed_dictionaries({"trial": st.fixed_dictionaries({
        "cough_cell": cells, "orientation": st.sampled_from(["N", "E", "S", "W"])},
        optional={"purifier": st.fixed_dictionaries({"cell": cells, "fan": st.integers(1, 3)})},
    )}), min_size=1, max_size=4)})


@SETTINGS
@given(data=simple_protocol)
def test_a_protocol_is_accepted_exactly_when_its_cells_are_in_the_grid(folder, data):
    """The property that matters to a lab: validity, not just 'no traceback'. Cells drawn from
    -2..4 on the 3 x 3 grid: accepted if and only if every cough and purifier cell is in it
    and no purifier shares its trial's cough cell, and then the plan has exactly those
    trials."""
    path = folder / "p.yaml"
    path.write_text(json.dumps(data))
    written = [t["trial"] for t in data["trials"]]
    every = [t["cough_cell"] for t in written] + [t["purifier"]["cell"] for t in written
                                                  if "purifier" in t]
    valid = all(0 <= r <= 2 and 0 <= c <= 2 for r, c in every) and not any(
        t["purifier"]["cell"] == t["cough_cell"] for t in written if "purifier" in t)
    plan = _only_plan_or_protocol_error(path)
    assert (plan is not None) == valid
    if plan is not None:
        assert [list(t.cough_cell) for t in plan.trials] == [t["cough_cell"] for t in written]
