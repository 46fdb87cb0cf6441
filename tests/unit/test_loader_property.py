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
    try:
        result = load_protocol(path)
    except ProtocolError as exc:
        assert exc.problems, "a ProtocolError always lists its problems"
        for problem in exc.problems:
            assert problem.line >= 1 and problem.col >= 1 and problem.message
        return
    assert isinstance(result, Plan)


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
