"""``aerosafe view``, ``aerosafe run --view`` and the report's overview page, on a short session
the engine recorded on the simulated testbed (microphones included). The Rerun recordings are
read back with ``rerun.chunk.RrdReader``."""

from __future__ import annotations

import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from aerosafe_daq.cli import app
from aerosafe_daq.devices.base import PM_FIELDS
from aerosafe_daq.recording import Session
from tests.conftest import Lab

SHORT = """
name: short
testbed: testbeds/chamber-3x3.yaml
devices: devices/sim-audio.yaml
seed: 3
defaults:
  baseline: 5 s
  record: 45 s
  settle: {until: none}
  cough: {count: 1, duration: 0.95 s, fog: 3 s}
trials:
  - trial: {cough_cell: [1, 1], orientation: N}
  - trial: {cough_cell: [0, 1], orientation: E, ac: {power: on, fan: low},
            purifier: {cell: [2, 2], fan: 2}}
"""


@pytest.fixture(scope="module")
def protocol(tmp_path_factory) -> Path:
    return Lab(tmp_path_factory.mktemp("lab")).write("short.yaml", SHORT)


@pytest.fixture(scope="module")
def session(protocol, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("view") / "short"
    result = CliRunner().invoke(app, ["run", str(protocol), "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out


class Recording:
    """What an .rrd holds, by entity: rows of each component, and each timeline's values."""

    def __init__(self, path: Path):
        from rerun.chunk import RrdReader

        reader = RrdReader(path)
        self.blueprints = reader.blueprints()
        self.data: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
        self.static: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
        self.timelines: set[str] = set()
        for chunk in reader.stream().to_chunks():
            self.timelines |= set(chunk.timeline_names)
            into = self.static if chunk.is_static else self.data
            for name, values in chunk.to_record_batch().to_pydict().items():
                if name != "rerun.controls.RowId":
                    into[chunk.entity_path][name] += values

    def entities(self) -> set[str]:
        return set(self.data) | set(self.static)

    def sorted(self, entity: str, component: str, timeline: str = "time") -> list:
        """The component's rows of ``entity`` in the order of ``timeline``."""
        rows = self.data[entity]
        keys = _ns(rows[timeline]) if timeline == "time" else [v.total_seconds()
                                                              for v in rows[timeline]]
        return [rows[component][i] for i in np.argsort(keys, kind="stable")]


def _ns(values) -> np.ndarray:
    """Timestamps as read back (pandas ``Timestamp``) to int64 epoch ns."""
    return pd.DatetimeIndex(values).asi8


def test_view_saves_the_session_with_every_entity_timeline_and_value(session, tmp_path):
    pytest.importorskip("rerun")
    path = tmp_path / "short.rrd"
    result = CliRunner().invoke(app, ["view", str(session), "--save", str(path)])
    assert result.exit_code == 0, result.output
    assert f"wrote {path}" in result.output
    rec = Recording(path)
    assert rec.blueprints, "the default blueprint travels with the recording"
    sensors = [f"pm-{r}{c}" for r in range(3) for c in range(3)]
    expected = {"/world/room", "/world/grid", "/world/furniture/base", "/world/sensors",
                "/world/ac", "/world/ac/jet", "/world/cougher", "/world/cougher/heading",
                "/world/purifier", "/world/cough", "/heatmap", "/events", "/trial",
                "/actuators/cougher.fog", "/actuators/cougher.compressor",
                "/actuators/purifier.fan", "/actuators/ac", "/actuators/cougher.rover",
                "/audio/array/level",
                *[f"/pm/{s}/{f}" for s in sensors for f in PM_FIELDS]}
    assert expected <= rec.entities()
    assert "time" in rec.timelines and "t" not in rec.timelines

    s = Session(session)
    own = s.pm[s.pm.sensor == "pm-11"].sort_values("time")
    rows = rec.data["/pm/pm-11/pm2_5"]
    assert np.array_equal(np.sort(_ns(rows["time"])), own["time"].astype("int64").to_numpy())
    got = [v[0] for v in rec.sorted("/pm/pm-11/pm2_5", "Scalars:scalars")]
    assert np.allclose(got, own["pm2_5"].to_numpy())
    seconds = own["time"].dt.floor("s").nunique()
    assert len(rec.data["/heatmap"]["Image:buffer"]) == seconds
    assert len(rec.data["/heatmap/values"]["Points2D:labels"]) == seconds
    assert len(rec.data["/events"]["TextLog:text"]) == len(s.events)

    fog = [v[0] for v in rec.sorted("/actuators/cougher.fog", "StateChange:state")]
    assert fog == ["off", "on", "off", "on", "off"]  # off at the start, then one cough a trial
    assert [v[0] for v in rec.sorted("/actuators/purifier.fan", "StateChange:state")] == \
        ["off", "fan 2"]
    cougher = rec.sorted("/world/cougher", "Transform3D:translation")
    assert [tuple(np.round(v[0], 3)) for v in cougher] == [(2.5, 0.5, 0.0), (1.5, 1.5, 0.0),
                                                           (1.5, 0.5, 0.0)]  # home, then cells
    coughs = rec.sorted("/world/cough", "Arrows3D:vectors")
    assert [len(v) for v in coughs] == [1, 0, 1, 0]  # shown while it flies, then cleared
    assert np.allclose(coughs[0][0], (0.0, 1.5, 0.0)) and np.allclose(coughs[2][0], (1.5, 0, 0))
    blocks = sum(1 for _ in s.messages("/audio/array"))
    levels = np.array([v[0] for v in rec.data["/audio/array/level"]["Scalars:scalars"]])
    assert len(levels) == blocks and np.all((levels < 0) & (levels > -120))  # dBFS


def test_view_of_one_trial_runs_on_its_own_t_axis_from_the_cough(session, tmp_path):
    pytest.importorskip("rerun")
    path = tmp_path / "trial-1.rrd"
    result = CliRunner().invoke(app, ["view", str(session), "--trial", "1", "--save", str(path)])
    assert result.exit_code == 0, result.output
    rec = Recording(path)
    assert {"time", "t"} <= rec.timelines
    s = Session(session)
    own = s.pm[(s.pm.trial == 1) & (s.pm.sensor == "pm-01")].sort_values("t")
    t = sorted(v.total_seconds() for v in rec.data["/pm/pm-01/pm10"]["t"])
    assert np.allclose(t, own["t"].to_numpy())
    assert {text[0].split(" |")[0] for text in rec.data["/events"]["TextLog:text"]} == {"trial 1"}
    assert [v[0] for v in rec.sorted("/trial", "StateChange:state")] == ["trial 1",
                                                                        "between trials"]


def test_view_without_a_display_saves_beside_the_session_and_says_how_to_open(session,
                                                                              monkeypatch):
    pytest.importorskip("rerun")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    result = CliRunner().invoke(app, ["view", str(session), "--trial", "0"])
    assert result.exit_code == 0, result.output
    assert (session / "trial-0000.rrd").is_file()
    assert f"open it with: rerun {session / 'trial-0000.rrd'}" in result.output
    assert f"aerosafe view {session} --web" in result.output


def test_view_without_rerun_says_how_to_install_it_in_one_line(session, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun raises ImportError
    result = CliRunner().invoke(app, ["view", str(session), "--save", "x.rrd"])
    assert result.exit_code == 2
    assert result.output.strip() == ("error: viewing in Rerun needs rerun-sdk: "
                                     "pip install 'aerosafe-daq[viz]'")


def test_run_view_without_rerun_refuses_before_anything_moves(protocol, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)
    out = tmp_path / "never"
    result = CliRunner().invoke(app, ["run", str(protocol), "--out", str(out), "--view"])
    assert result.exit_code == 2 and "pip install 'aerosafe-daq[viz]'" in result.output
    assert not out.exists()


def test_view_of_a_trial_the_session_lacks_names_the_ones_it_has(session):
    pytest.importorskip("rerun")
    result = CliRunner().invoke(app, ["view", str(session), "--trial", "5"])
    assert result.exit_code == 2 and "no trial 5 (trials: 0, 1)" in result.output


def test_run_view_streams_the_run_live_with_the_same_entities(protocol, tmp_path, monkeypatch):
    pytest.importorskip("rerun")
    from aerosafe_daq.viz import viewer

    monkeypatch.setattr(viewer, "has_display", lambda: False)  # the web viewer, never a window
    out = tmp_path / "live"
    result = CliRunner().invoke(app, ["run", str(protocol), "--out", str(out), "--view"])
    assert result.exit_code == 0, result.output
    assert "live view at http://127.0.0.1:" in result.output
    rec = Recording(out / "live.rrd")
    assert {"/world/sensors", "/heatmap", "/events", "/trial", "/world/cougher",
            "/actuators/cougher.compressor", "/pm/pm-22/nc0_5", "/audio/array/level"} \
        <= rec.entities()
    s = Session(out)
    assert len(rec.data["/events"]["TextLog:text"]) == len(s.events)
    live = np.sort([v[0] for v in rec.data["/pm/pm-11/pm2_5"]["Scalars:scalars"]])
    recorded = np.sort([m.data["pm2_5"] for m in s.messages("/pm/pm-11")])
    assert np.allclose(live, recorded)  # every sample the MCAP has, trial or not
    assert json.loads((out / "session.json").read_text())["recording"]["errors"] == 0


def test_report_adds_a_session_overview_page_with_its_figures(session, tmp_path):
    pytest.importorskip("matplotlib")
    out = tmp_path / "report"
    result = CliRunner().invoke(app, ["report", str(session), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "session overview" in result.output
    for name in ("layout.png", "curves.png", "residence-map.png"):
        assert (out / "overview" / name).stat().st_size > 10_000
    page = (out / "overview.html").read_text()
    md = (out / "overview.md").read_text()
    for text in (page, md):
        assert "overview/layout.png" in text and "overview/residence-map.png" in text
        assert "cough [0,1] E" in text and "purifier [2,2] f2" in text
    assert page.startswith("<!doctype html>") and page.count("<tr>") == 3  # head + 2 trials


@pytest.mark.parametrize("signum", ["SIGTERM", "SIGHUP"])
def test_view_web_stops_its_servers_on_sigterm_and_sighup(session, signum):
    """``aerosafe view --web`` as a service manager or a closed terminal ends it: the web and
    data servers go with it, nothing is left listening on their ports."""
    import re
    import signal
    import socket
    import subprocess
    import time

    pytest.importorskip("rerun_cli")
    child = subprocess.Popen([sys.executable, "-m", "aerosafe_daq", "view", str(session),
                              "--web"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True)
    try:
        lines = []
        for line in child.stdout:
            lines.append(line)
            if "web viewer at" in line:
                break
        found = re.search(r"http://127\.0\.0\.1:(\d+)/.*%3A(\d+)%2Fproxy", "".join(lines))
        assert found, "".join(lines)
        ports = [int(found[1]), int(found[2])]

        def listening(port: int) -> bool:
            with socket.socket() as s:
                return s.connect_ex(("127.0.0.1", port)) == 0

        deadline = time.monotonic() + 30
        while not all(map(listening, ports)) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert all(map(listening, ports)), ports
        child.send_signal(getattr(signal, signum))
        assert child.wait(timeout=15) == 0
        deadline = time.monotonic() + 5
        while any(map(listening, ports)) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(map(listening, ports)), f"still listening on {ports}"
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
