"""The Python API a notebook uses: ``aerosafe_daq.run`` returns the recorded session, a stop
raises ``RunStopped`` naming the folder with what was recorded, ``resume`` runs the rest, and
session.json keeps each run's software."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import aerosafe_daq as aero
from aerosafe_daq import examples, provenance

PROTOCOL = """\
name: two-with-a-prompt
testbed: chamber-3x3
devices: sim
seed: 3
defaults:
  baseline: 20 s
  record: 2 min
  settle: {until: baseline, within: 5 ug/m3, hold: 5 s, timeout: 1 min}
  cough: {count: 1, duration: 0.95 s, fog: 2 s}
trials:
  - trial: {cough_cell: [1, 1], orientation: N}
  - prompt: "Move the chair; press Enter"
  - trial: {cough_cell: [0, 2], orientation: S}
"""


@pytest.fixture
def protocol(tmp_path) -> Path:
    path = tmp_path / "two.yaml"
    path.write_text(PROTOCOL)
    return path


def test_run_returns_the_recorded_session_of_a_shipped_protocol(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    session = aero.run("quickstart", out="qs", progress=None)
    assert isinstance(session, aero.Session)
    assert Path(session.path).resolve() == (tmp_path / "qs").resolve()
    assert list(session.trials.status) == ["done"] * 3
    assert set(session.pm.sensor) == {s.id for s in aero.load_protocol("quickstart")
                                      .testbed.sensors}
    meta = json.loads((tmp_path / "qs" / "session.json").read_text())
    assert meta["protocol_file"] == str(examples.resolve("protocol", "quickstart").resolve())
    assert meta["software"]["source"] == provenance.source()
    assert meta["software"]["aerosafe-daq"] == aero.__version__


@pytest.mark.parametrize("given", ["path", "plan"])
def test_a_stop_raises_naming_the_folder_and_resume_runs_the_rest(protocol, tmp_path, given):
    """A file or the Plan loaded from it: the session names the file, so resume reloads it."""
    seen: list[str] = []

    def walk_away(message: str) -> None:  # the operator interrupts at the prompt
        seen.append(message)
        raise KeyboardInterrupt

    out = tmp_path / "s"
    with pytest.raises(aero.RunStopped) as stopped:
        aero.run(protocol if given == "path" else aero.load_protocol(protocol), out=out,
                 confirm=walk_away, progress=None)
    assert seen == ["Move the chair; press Enter"]
    assert stopped.value.session == out
    assert stopped.value.reason == "interrupted"
    assert str(out) in str(stopped.value)
    first = aero.Session(out)
    assert list(first.trials.status) == ["done"]  # the first trial is kept whole

    session = aero.resume(out, confirm=lambda message: None, progress=None)
    assert list(session.trials.sort_values("trial").status) == ["done", "done"]
    meta = json.loads((out / "session.json").read_text())
    assert len(meta["runs"]) == 2 and meta["runs"][1]["resume"] is True
    for run in meta["runs"]:  # each run says which code made its part of the data
        assert run["software"]["aerosafe-daq"] == aero.__version__
        assert "scipy" in run["software"]


def test_a_plan_with_another_profile_is_refused_with_a_clear_error(protocol):
    plan = aero.load_protocol(protocol)
    with pytest.raises(aero.errors.AerosafeError, match="give a protocol file"):
        aero.run(plan, devices="sim", progress=None)
