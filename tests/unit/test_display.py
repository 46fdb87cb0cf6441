"""The live display of ``aerosafe run``: what the panel shows, plain log lines, thread lifetime;
the ETA's pace arithmetic; the panel around a pause on a terminal."""

from __future__ import annotations

import io
import re
import threading
import time

import pytest
from rich.console import Console

from aerosafe_daq.cli.display import LiveDisplay, grid_of, plain_line, render
from aerosafe_daq.orchestrator.status import MIN_ETA_S, RunStatus, eta_s, pace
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
    assert "ETA 0:41:10 virtual" in text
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
        status.update(trial=None, trials_done=3, phase="done", eta_s=None)
    assert out.getvalue().splitlines() == [
        "trials 0/3 setup ETA 0:04:10",
        "trial 2/3 baseline (cough at [0, 1] E, AC on:low) ETA 0:04:10",
        "trial 2/3 record (cough at [0, 1] E, AC on:low) ETA 0:04:10",
        "interlock: door open",
        "trials 3/3 done",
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


# ---- the ETA: the plan left at the pace so far ------------------------------------------------
def test_pace_is_clock_seconds_per_planned_second_of_the_work_done():
    assert pace(20.0, 24.0) == pytest.approx(1.2)  # 20 s of plan took 24 s
    assert pace(40.0, 30.0) == pytest.approx(0.75)
    assert pace(0.0, 5.0) == 1.0  # nothing done yet (setup): the plan's own pace
    assert pace(0.5, 5.0) == 1.0  # under MIN_MEASURED_S of plan: not measured yet


def test_eta_is_the_plan_left_at_the_measured_pace():
    # a 48.3 s plan, 20 s of it done in 24 s: 28.3 s left at 1.2 = 33.96 s, shown as 34 s
    eta = eta_s(48.3 - 20.0, 20.0, 24.0)
    assert eta == pytest.approx(33.96)
    assert "ETA 0:00:34" in shown(RunStatus(trials_total=3, trial=1, phase="record",
                                            eta_s=eta))
    assert eta_s(100.0, 0.0, 3.0) == 100.0  # no pace measured: the plan
    assert eta_s(10.0, 50.0, 40.0, at_least_s=9.0) == pytest.approx(9.0)  # 10 x 0.8 = 8 < 9
    assert eta_s(0.0, 48.3, 58.6) == MIN_ETA_S  # the plan ran out, the run did not: not 0


def test_eta_is_labelled_virtual_on_the_simulated_clock_only():
    status = RunStatus(trials_total=3, trial=1, phase="record", eta_s=70.0)
    assert "ETA 0:01:10" in shown(status) and "virtual" not in shown(status)
    status.virtual = True
    assert "ETA 0:01:10 virtual" in shown(status)
    assert plain_line(status) == "trial 2/3 record ETA 0:01:10 virtual"


@pytest.mark.parametrize("phase", ["done", "stopped", "interrupted"])
def test_an_ended_run_shows_no_eta(phase):
    status = RunStatus(trials_total=3, trials_done=1, phase=phase, eta_s=32.0)
    assert plain_line(status) == f"trials 1/3 {phase}"
    text = shown(status)
    assert phase in text and "ETA" not in text


# ---- the panel around a pause, on a terminal ---------------------------------------------------
_CONTROL = re.compile(r"\x1b\[(\??)(\d*)([A-Za-z])")


def terminal_lines(ansi: str) -> list[str]:
    """What a terminal holds (screen and scrollback) after ``ansi``: text with the cursor moves
    and line erases rich writes applied (cursor up, erase line, carriage return, new line)."""
    lines, row, col, i = [""], 0, 0, 0
    while i < len(ansi):
        if ansi[i] == "\x1b":
            match = _CONTROL.match(ansi, i)
            assert match is not None, repr(ansi[i:i + 10])
            _, n, command = match.groups()
            i = match.end()
            if command == "A":
                row = max(0, row - int(n or 1))
            elif command == "K":
                lines[row] = ""
            elif command == "G":
                col = int(n or 1) - 1
            else:
                assert command in "hlm", command  # cursor shown or hidden, colours
            continue
        char, i = ansi[i], i + 1
        if char == "\r":
            col = 0
        elif char == "\n":
            row, col = row + 1, 0
            lines += [""] * (row + 1 - len(lines))
        else:
            line = lines[row].ljust(col)
            lines[row] = line[:col] + char + line[col + 1:]
            col += 1
    return [line.rstrip() for line in lines]


def test_a_pause_leaves_one_whole_panel_and_the_prompt_in_the_scrollback():
    console = Console(file=io.StringIO(), width=80, force_terminal=True, color_system=None)
    status = RunStatus(protocol="p", trials_total=2, trial=0, phase="record",
                       phase_ends_s=30.0, now_s=0.0, eta_s=90.0, latest_pm2_5={"s00": 3.0})
    with LiveDisplay(status, console, refresh_hz=0.001) as display:
        display.refresh()
        status.update(phase="paused", message="paused by the operator")
        display.refresh()
        with display.suspended():  # the operator answers at the terminal
            console.file.write("paused: paused by the operator. [r]esume, [s]kip trial, "
                               "[a]bort? r\n")
        status.update(phase="record", now_s=1.0, message="")
        display.refresh()
    lines = terminal_lines(console.file.getvalue())
    prompt = [i for i, line in enumerate(lines) if line.startswith("paused: paused by")]
    assert len(prompt) == 1, lines
    assert lines[prompt[0]].endswith("[a]bort? r")
    headers = [i for i, line in enumerate(lines) if "trial 1/2" in line]
    assert len(headers) == 1 and headers[0] > prompt[0], "\n".join(lines)
    top = [i for i, line in enumerate(lines) if line.startswith("╭")]
    assert top == [headers[0] - 1], "\n".join(lines)  # the one panel, whole, after the answer
    assert any("record 00:29 left" in line for line in lines)
