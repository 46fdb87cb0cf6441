"""A run killed mid-trial: ``recover`` brings back what was flushed, ``--resume`` finishes the
rest, no trial runs twice, no sample is duplicated. Also SIGTERM and Ctrl-C on a live run.

The sim devices run in real time here (``--clock real``), so the recording's times are the
host's and "one second before the kill" means what it says.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from aerosafe_daq.orchestrator import read_ledger
from aerosafe_daq.recording import Session, recover
from tests.conftest import REPO

SENSORS = ["pm-00", "pm-11", "pm-22"]


@pytest.fixture
def protocol(lab) -> Path:
    return lab.short_protocol(baseline="2 s", record="3 s", fog="0.5 s")


def _start(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "aerosafe_daq", "run", *args], cwd=REPO,
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _wait_for(session: Path, trial: int, kind: str, timeout_s: float = 60.0) -> None:
    ledger = session / "ledger.jsonl"
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if ledger.exists() and any(
                (e := json.loads(line))["kind"] == kind and e.get("trial") == trial
                for line in ledger.read_text().splitlines() if line.strip()):
            return
        time.sleep(0.05)
    raise AssertionError(f"trial {trial} never reached {kind}")


def _pm_log_times(path: Path) -> dict[str, np.ndarray]:
    with open(path, "rb") as f:
        out: dict[str, list[int]] = {}
        for _, channel, msg in make_reader(f).iter_messages(topics=[f"/pm/{s}"
                                                                    for s in SENSORS]):
            out.setdefault(channel.topic[4:], []).append(msg.log_time)
    return {k: np.array(sorted(v)) for k, v in out.items()}


def test_sigkill_mid_trial_then_recover_then_resume_finishes_without_repeats(protocol,
                                                                             tmp_path):
    session = tmp_path / "session"
    child = _start(str(protocol), "--out", str(session), "--clock", "real")
    _wait_for(session, 1, "trial_start")
    time.sleep(2.0)  # inside trial 1's baseline and cough
    kill_ns = time.time_ns()
    child.send_signal(signal.SIGKILL)
    child.wait(10)

    summary = recover(session)
    assert summary.torn_path is not None and summary.torn_path.exists()
    recovered = _pm_log_times(session / "recording.mcap")
    for sensor in SENSORS:
        times = recovered[sensor]
        assert np.diff(times).max() < 1.5e9  # 1 Hz from the start, no sample lost on the way
        assert times[-1] >= kill_ns - 1.0e9  # everything older than 1 s before the kill
    assert read_ledger(session / "ledger.jsonl").status == {0: "done", 1: "running"}

    resumed = subprocess.run([sys.executable, "-m", "aerosafe_daq", "run", "--resume",
                              str(session)], cwd=REPO, stdin=subprocess.DEVNULL,
                             capture_output=True, text=True, timeout=120)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert "resuming" in resumed.stdout and "trials 1, 2" in resumed.stdout
    assert "3 of 3 trials done" in resumed.stdout

    state = read_ledger(session / "ledger.jsonl")
    assert state.status == {0: "done", 1: "done", 2: "done"}
    assert state.attempts == {0: 1, 1: 2, 2: 1}  # trial 0 never ran again
    finished = Session(session)
    trials = finished.trials.sort_values("trial")
    assert list(trials["status"]) == ["done"] * 3 and list(trials["attempts"]) == [1, 2, 1]
    assert trials[["start", "cough_time", "end"]].notna().all().all()
    pm = finished.pm
    assert not pm.duplicated(["sensor", "time"]).any()
    starts = trials.set_index("trial")["start"]
    for (trial, _), rows in pm.groupby(["trial", "sensor"]):
        t = rows["t"].to_numpy()
        # each trial whole, at 1 Hz: from its baseline (-2.5 s) to its record's end (3 s)
        assert t.min() <= -1.5 and t.max() >= 2.0 and len(t) >= 5
        assert rows["t"].is_monotonic_increasing and t.min() >= -3.5  # its last attempt's
        assert (rows["time"] >= starts[trial]).all()
    after = _pm_log_times(session / "recording.mcap")  # the one MCAP holds both runs
    for sensor in SENSORS:
        assert set(recovered[sensor]) <= set(after[sensor])
        assert len(after[sensor]) == len(set(after[sensor]))
    starts = finished.events.query("source == 'engine' and kind == 'trial_start'")
    assert sorted(starts["trial"]) == [0, 1, 1, 2]
    meta = json.loads((session / "session.json").read_text())
    assert len(meta["runs"]) == 2 and meta["end"] is not None


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGHUP", "SIGQUIT"])
def test_an_ending_signal_ends_the_trial_with_relays_off_and_a_finished_recording(
        protocol, tmp_path, signame):
    """SIGTERM (a service stopping), SIGHUP (the terminal closed, the SSH session dropped),
    SIGQUIT (Ctrl-\\): each ends the run at once with the relays off."""
    session = tmp_path / "session"
    child = _start(str(protocol), "--out", str(session), "--clock", "real")
    _wait_for(session, 0, "trial_start")
    time.sleep(2.6)  # the fog is on from 2.0 s to 2.5 s, the valve from 2.5 s to 3.0 s
    child.send_signal(getattr(signal, signame))
    output, _ = child.communicate(timeout=30)
    assert child.returncode == 1, output
    assert f"ended by {signame}" in output and f"aerosafe run --resume {session}" in output
    with open(session / "recording.mcap", "rb") as f:
        assert make_reader(f).get_summary() is not None  # finished, not torn
    recorded = Session(session)
    assert list(recorded.trials["status"]) == ["interrupted"]
    relays = recorded.events[recorded.events.source.isin(["cougher.fog",
                                                          "cougher.compressor"])]
    last = relays.groupby("source")["kind"].last()
    assert (last == "off").all()  # the valve, on at the signal, was switched off and recorded


def test_ctrl_c_pauses_and_with_no_operator_the_run_stops_cleanly(protocol, tmp_path):
    session = tmp_path / "session"
    child = _start(str(protocol), "--out", str(session), "--clock", "real")
    _wait_for(session, 0, "trial_start")
    time.sleep(1.0)
    child.send_signal(signal.SIGINT)
    output, _ = child.communicate(timeout=30)
    assert child.returncode == 1, output
    assert "paused by the operator" in output and "no operator" in output
    recorded = Session(session)
    assert list(recorded.trials["status"]) == ["aborted"]
    kinds = list(recorded.events.query("source == 'engine'")["kind"])
    assert kinds[-3:] == ["paused", "pause answer", "trial_end"]
    assert os.path.exists(session / "ledger.jsonl")


def _read_until(fd: int, needle: bytes, timeout_s: float = 30.0) -> bytes:
    import select

    seen = b""
    deadline = time.monotonic() + timeout_s
    while needle not in seen:
        if time.monotonic() > deadline:
            raise AssertionError(f"no {needle!r} in the terminal; got {seen[-800:]!r}")
        ready, _, _ = select.select([fd], [], [], 0.2)
        if ready:
            try:
                chunk = os.read(fd, 65536)
            except OSError:  # the child closed the terminal
                return seen
            if not chunk:
                return seen
            seen += chunk
    return seen


def test_ctrl_c_at_a_terminal_asks_and_skip_ends_the_trial_and_the_run_goes_on(protocol,
                                                                               tmp_path):
    """The operator's own view: the live panel, Ctrl-C, the question, an answer."""
    import pty

    session = tmp_path / "session"
    pid, fd = pty.fork()
    if pid == 0:  # the child: aerosafe run on this terminal
        os.chdir(REPO)
        os.execv(sys.executable, [sys.executable, "-m", "aerosafe_daq", "run", str(protocol),
                                  "--out", str(session), "--clock", "real"])
    try:
        _read_until(fd, b"trial 1/3")
        time.sleep(1.0)
        os.write(fd, b"\x03")  # Ctrl-C: the terminal sends SIGINT
        _read_until(fd, b"[r]esume, [s]kip trial, [a]bort?")
        os.write(fd, b"s\n")
        rest = _read_until(fd, b"\x00 the end", timeout_s=60)  # all of it, to the exit
        _, status = os.waitpid(pid, 0)
    finally:
        os.close(fd)
    assert b"2 of 3 trials done" in rest and b"trial 0: skipped (paused by the operator)" in rest
    assert os.waitstatus_to_exitcode(status) == 0  # skipping is the operator's decision
    recorded = Session(session)
    assert list(recorded.trials.sort_values("trial")["status"]) == ["skipped", "done", "done"]
    answers = recorded.events.query("kind == 'pause answer'")["value"]
    assert list(answers) == ['"skip"']
    assert read_ledger(session / "ledger.jsonl").unfinished([0, 1, 2]) == []  # skip is final


def test_a_manual_ac_asks_the_operator_at_the_terminal_and_waits(lab, tmp_path):
    import pty

    lab.write("devices/manual-ac.yaml", """
    name: manual-ac
    sensors: {"*": {driver: sim}}
    cougher: {rover: {driver: sim, speed: 20 m/s}, fog: {driver: sim},
              compressor: {driver: sim}}
    ac: {driver: manual}
    """)
    protocol = lab.write("ac.yaml", """
    name: ac
    testbed: testbeds/chamber-3x3.yaml
    devices: devices/manual-ac.yaml
    defaults: {baseline: 1 s, record: 2 s, settle: {until: none},
               cough: {count: 1, duration: 0.5 s, fog: 0.5 s}}
    trials:
      - trial: {cough_cell: [1, 1], orientation: N, ac: {power: on, fan: low}}
    """)
    session = tmp_path / "session"
    pid, fd = pty.fork()
    if pid == 0:
        os.chdir(REPO)
        os.execv(sys.executable, [sys.executable, "-m", "aerosafe_daq", "run", str(protocol),
                                  "--out", str(session)])
    try:
        _read_until(fd, b"Set the AC: power on, fan low; press Enter when done")
        asked = time.monotonic()
        time.sleep(1.0)  # the operator walks to the AC
        os.write(fd, b"\n")
        rest = _read_until(fd, b"\x00 the end", timeout_s=60)
        _, status = os.waitpid(pid, 0)
    finally:
        os.close(fd)
    assert os.waitstatus_to_exitcode(status) == 0, rest[-2000:]
    events = Session(session).events
    ac = events[events.source == "ac"]
    assert list(ac["kind"]) == ["set", "ack"]
    waited = (ac["time"].iloc[1] - ac["time"].iloc[0]).total_seconds()
    assert waited >= 0.9 and time.monotonic() - asked >= 1.0  # the run waited for the answer
