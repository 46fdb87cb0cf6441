"""Shared fixtures: a scratch folder laid out like ``protocols/`` for writing test files, a
Mosquitto broker on loopback, and ``timing`` (timings measured and reported, not failed on)."""

from __future__ import annotations

import shutil
import textwrap
from pathlib import Path

import pytest

from aerosafe_daq.errors import ProtocolError
from tests.mqtt_broker import Broker, mosquitto_path

REPO = Path(__file__).resolve().parents[1]
PROTOCOLS = REPO / "protocols"


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--hardware", action="store_true",
                     help="also run tests/hardware against real devices")


TIMINGS: list[tuple[str, str, float, float, str]] = []
"""(test, what, measured, target, unit) of every timing a test reported."""


@pytest.fixture
def timing(request):
    """``timing(what, measured, target, broken, unit="ms")``: report a timing against its
    target. A loaded machine may miss the target (the benchmarks in benchmarks/ hold it, on a
    quiet one), so only ``broken`` fails the test: a bound no scheduling jitter reaches, only a
    bug (an edge a whole sample late, a lost sample)."""
    def report(what: str, measured: float, target: float, broken: float, unit: str = "ms"):
        TIMINGS.append((request.node.nodeid, what, float(measured), float(target), unit))
        assert measured <= broken, f"{what}: {measured:.3g} {unit}, beyond {broken:g} {unit}"
        return measured

    return report


def pytest_terminal_summary(terminalreporter, exitstatus, config) -> None:
    if not TIMINGS:
        return
    terminalreporter.section("timings (measured against their targets; benchmarks/ hold them)")
    for node, what, measured, target, unit in TIMINGS:
        flag = "" if measured <= target else "  (over target on this machine)"
        terminalreporter.write_line(f"{what}: {measured:.3g} {unit} (target {target:g}){flag}"
                                    f"  [{node.split('::')[-1]}]")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if config.getoption("--hardware"):
        return
    skip = pytest.mark.skip(reason="needs real devices: run with --hardware")
    for item in items:
        if "hardware" in item.keywords:
            item.add_marker(skip)


class Lab:
    """A temporary protocols/ folder with the shipped testbeds and device profiles."""

    def __init__(self, root: Path):
        self.root = root
        shutil.copytree(PROTOCOLS / "testbeds", root / "testbeds")
        shutil.copytree(PROTOCOLS / "devices", root / "devices")

    def write(self, name: str, text: str | bytes) -> Path:
        path = self.root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(text, bytes):
            path.write_bytes(text)
        else:
            path.write_text(textwrap.dedent(text).lstrip("\n"))
        return path

    def short_protocol(self, *, baseline: str, record: str, fog: str) -> Path:
        """``short.yaml``: three sim trials with fast rovers (``devices/fast.yaml``), no
        settle, the given baseline, record and fog, for engine tests on either clock."""
        self.write("devices/fast.yaml", """
        name: fast
        sensors:
          "*": {driver: sim}
        cougher:
          rover: {driver: sim, speed: 20 m/s}
          fog: {driver: sim}
          compressor: {driver: sim}
        purifier:
          rover: {driver: sim, speed: 20 m/s}
          fan: {driver: sim, model: core-200s}
        ac: {driver: sim}
        """)
        return self.write("short.yaml", f"""
        name: short
        testbed: testbeds/chamber-3x3.yaml
        devices: devices/fast.yaml
        defaults:
          baseline: {baseline}
          record: {record}
          settle: {{until: none}}
          cough: {{count: 1, duration: 0.5 s, fog: {fog}}}
        trials:
          - trial: {{cough_cell: [1, 1], orientation: N}}
          - trial: {{cough_cell: [0, 1], orientation: E}}
          - trial: {{cough_cell: [2, 1], orientation: S}}
        """)


@pytest.fixture
def lab(tmp_path: Path) -> Lab:
    return Lab(tmp_path)


@pytest.fixture
def broker(tmp_path: Path):
    """A started anonymous :class:`~tests.mqtt_broker.Broker` on 127.0.0.1, stopped after."""
    if mosquitto_path() is None:
        pytest.skip("needs the mosquitto broker: install the Debian package mosquitto (CI does)")
    with Broker(tmp_path / "broker") as started:
        yield started


def line_of(path: Path, snippet: str) -> int:
    """1-based line of the first line of ``path`` containing ``snippet``."""
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if snippet in line:
            return number
    raise AssertionError(f"{snippet!r} not in {path}")


def problems_of(load, *args) -> list:
    with pytest.raises(ProtocolError) as info:
        load(*args)
    return info.value.problems


def assert_problem(problems: list, path: Path, line: int, fragment: str) -> None:
    """One problem is in ``path`` at ``line`` and its message contains ``fragment``."""
    hits = [p for p in problems if p.file == str(path) and p.line == line and fragment in p.message]
    shown = "\n".join(str(p) for p in problems)
    assert hits, f"no problem at {path}:{line} containing {fragment!r}; got:\n{shown}"
