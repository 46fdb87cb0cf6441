"""The live display of ``aerosafe run``: what the panel shows, plain log lines, thread lifetime."""

from __future__ import annotations

import io
import threading
import time

from rich.console import Console

from aerosafe_daq.cli.display import LiveDisplay, grid_of, render
from aerosafe_daq.orchestrator.status import RunStatus
from aerosafe_daq.protocol import load_testbed
from tests.conftest import REPO

TESTBEDS = REPO / "tests" / "data" / "testbeds"


def running() -> RunStatus:
    return RunStatus(protocol="office-ac", session="office-ac-20250101T120000Z", trials_total=12,
                     trial=2, trials_done=2, description="cough at [0, 1] E, AC on:low",
                     phase="record", phase_ends_s=261.0, now_s=100.0, eta_s=2470.0,
                     latest_pm2_5={"s00": 3.2, "s01": 20.5, "s02": 40.1, "s10": 7.0},
                     stale={"s10": 12.0}, message="door opened", virtual=True)


def shown(status: RunStatus, **kw) -> str:
    console = Console(record=True, width=100, file=io.StringIO())
    console.print(render(status, **kw))
    return console.export_text()


def test_render_shows_trial_counter_countdown_sensors_silent_and_eta():
    text = shown(running())
    assert "trial 3/12" in text
    assert "2/12 done" in text
    assert "record 02:41 left" in text
    assert "(simulated clock)" in text
    assert "ETA 0:41:10" in text
    assert "cough at [0, 1] E, AC on:low" in text
    for sensor, value in [("s00", "3.2"), ("s01", "20.5"), ("s02", "40.1")]:
        assert f"{sensor} {value}" in text
    assert "s10 7.0 silent 12 s" in text
    assert "door opened" in text
    assert "office-ac" in text


def test_render_without_eta_or_countdown_shows_dash():
    text = shown(RunStatus(trials_total=3, phase="setup"))
    assert "trials 0/3" in text and "ETA –" in text and "left" not in text


def test_render_colours_pm_by_level():
    console = Console(record=True, width=100, file=io.StringIO(), color_system="standard")
    console.print(render(running()))
    ansi = console.export_text(styles=True)
    green, yellow, red = "\x1b[32m3.2", "\x1b[33m20.5", "\x1b[31m40.1"
    assert green in ansi and yellow in ansi and red in ansi


def test_grid_of_is_a_plan_view_north_up():
    assert grid_of(load_testbed(TESTBEDS / "office.yaml")) == [["s10", "s11", "s12"],
                                                               ["s00", "s01", "s02"]]
    assert grid_of(load_testbed(TESTBEDS / "robwiss-chamber.yaml")) == [["", "sps30"], ["", ""]]


def test_render_lays_sensors_out_as_the_testbed_grid():
    status = running()
    status.latest_pm2_5 |= {"s11": 1.0, "s12": 2.0, "off-grid": 5.5}
    lines = shown(status, grid=grid_of(load_testbed(TESTBEDS / "office.yaml"))).splitlines()
    north = next(i for i, line in enumerate(lines) if "s10" in line)
    south = next(i for i, line in enumerate(lines) if "s00" in line)
    assert north < south
    assert "s11 1.0" in lines[north] and "s12 2.0" in lines[north]
    assert "s01 20.5" in lines[south] and "s02 40.1" in lines[south]
    assert any("off-grid 5.5" in line for line in lines)


def test_not_a_terminal_prints_one_line_per_phase_change_not_per_reading():
    out = io.StringIO()
    status = RunStatus(protocol="p", trials_total=3, eta_s=250.0)
    with LiveDisplay(status, Console(file=out, width=100), refresh_hz=0.001) as display:
        status.update(trial=1, phase="baseline", description="cough at [0, 1] E, AC on:low")
        display.refresh()
        for i in range(20):
            status.reading("s00", float(i))
            status.update(now_s=float(i))
            display.refresh()
        status.update(phase="record", message="interlock: door open")
        display.refresh()
        display.refresh()
        status.update(trial=None, trials_done=3, phase="done", eta_s=0.0)
    assert out.getvalue().splitlines() == [
        "trials 0/3 setup ETA 0:04:10",
        "trial 2/3 baseline (cough at [0, 1] E, AC on:low) ETA 0:04:10",
        "trial 2/3 record (cough at [0, 1] E, AC on:low) ETA 0:04:10",
        "interlock: door open",
        "trials 3/3 done ETA 0:00:00",
    ]


def test_display_thread_follows_the_status_and_stops_on_exit():
    for console in (Console(file=io.StringIO(), width=100),
                    Console(file=io.StringIO(), width=100, force_terminal=True)):
        status = RunStatus(trials_total=2)
        with LiveDisplay(status, console, refresh_hz=50):
            assert [t for t in threading.enumerate() if t.name == "aerosafe-display"]
            status.update(trial=0, phase="cough")
            deadline = time.monotonic() + 5
            while "trial 1/2" not in console.file.getvalue() and time.monotonic() < deadline:
                time.sleep(0.01)
            assert "trial 1/2" in console.file.getvalue()
        assert not [t for t in threading.enumerate() if t.name == "aerosafe-display"]
