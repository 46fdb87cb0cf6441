"""A sim run stopped mid-trial (SIGTERM, kill -9) and resumed gives the tables an
uninterrupted run of the same protocol gives: every trial done once in ``trials``, its
samples from its last attempt, ``t`` from that attempt's cough, the session's time going on
after the first run instead of back to the wall clock."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

import aerosafe_daq as aero
from aerosafe_daq.orchestrator import RunStatus, read_ledger, runner
from aerosafe_daq.recording import Session
from tests.conftest import REPO

BASELINE_S, RECORD_S = 20.0, 40.0


@pytest.fixture(scope="module")
def protocol(tmp_path_factory) -> Path:
    from tests.conftest import Lab

    lab = Lab(tmp_path_factory.mktemp("lab"))
    return lab.short_protocol(baseline=f"{BASELINE_S:g} s", record=f"{RECORD_S:g} s",
                              fog="0.5 s")


@pytest.fixture(scope="module")
def uninterrupted(protocol, tmp_path_factory) -> Session:
    return aero.run(protocol, out=tmp_path_factory.mktemp("full") / "s", clock="sim",
                    progress=None)


class _SigtermDuring(RunStatus):
    """A run status that sends this process SIGTERM once ``trial`` enters ``phase``."""

    def __init__(self, trial: int, phase: str, **kwargs):
        super().__init__(**kwargs)
        self._at, self._sent = (trial, phase), False

    def update(self, **changes: object) -> None:
        super().update(**changes)
        if not self._sent and (self.trial, self.phase) == self._at:
            self._sent = True
            os.kill(os.getpid(), signal.SIGTERM)


def assert_like_uninterrupted(resumed: Session, full: Session) -> None:
    trials = resumed.trials.sort_values("trial").reset_index(drop=True)
    reference = full.trials.sort_values("trial").reset_index(drop=True)
    assert list(trials["trial"]) == list(reference["trial"]) == [0, 1, 2]
    assert list(trials["status"]) == list(reference["status"]) == ["done"] * 3
    assert trials[["start", "cough_time", "end"]].notna().all().all()
    assert (trials["start"] < trials["cough_time"]).all()
    assert (trials["cough_time"] < trials["end"]).all()
    # the session's time goes on: each trial (its last attempt) after the one before
    assert (trials["start"].iloc[1:].to_numpy() >= trials["end"].iloc[:-1].to_numpy()).all()
    assert set(resumed.pm["sensor"]) == set(full.pm["sensor"])
    for trial, row in trials.iterrows():
        mine = resumed.pm[resumed.pm["trial"] == trial]
        theirs = full.pm[full.pm["trial"] == trial]
        assert mine["t"].notna().all()
        assert (mine["time"] >= row["start"]).all() and (mine["time"] <= row["end"]).all()
        assert mine["t"].min() >= -BASELINE_S - 1.5  # nothing from before its start
        assert abs(mine["t"].min() - theirs["t"].min()) <= 1.5
        assert abs(mine["t"].max() - theirs["t"].max()) <= 1.5
        assert abs(len(mine) - len(theirs)) <= 2 * mine["sensor"].nunique()
        for _, samples in mine.groupby("sensor"):
            assert samples["t"].is_monotonic_increasing
            assert samples["t"].diff().dropna().between(0.5, 1.5).all()  # 1 Hz, no gaps


def test_sigterm_mid_trial_then_resume_on_the_sim_clock_gives_the_uninterrupted_tables(
        protocol, uninterrupted, tmp_path):
    session = tmp_path / "s"
    plan, given = runner.prepare(protocol, clock="sim")
    report = runner.execute(plan, session, "sim", given, resume=False, progress=None,
                            status=_SigtermDuring(1, "record", protocol=plan.name))
    assert report.stopped == "ended by SIGTERM"
    first = Session(session)
    assert list(first.trials.sort_values("trial")["status"]) == ["done", "interrupted"]
    first_end = first.trials["end"].max()

    resumed = aero.resume(session, progress=None)
    assert read_ledger(session / "ledger.jsonl").attempts == {0: 1, 1: 2, 2: 1}
    trials = resumed.trials.sort_values("trial")
    assert list(trials["attempts"]) == [1, 2, 1]
    assert trials.set_index("trial").loc[1, "start"] > first_end  # after the first run
    assert_like_uninterrupted(resumed, uninterrupted)
    starts = resumed.events.query("source == 'engine' and kind == 'trial_start'")
    assert list(starts["trial"]) == [0, 1, 1, 2]
    assert [json.loads(v)["attempt"] for v in starts["value"]] == [1, 1, 2, 1]
    assert starts["time"].is_monotonic_increasing


def test_kill_9_mid_trial_then_resume_on_the_sim_clock_gives_the_uninterrupted_tables(
        protocol, uninterrupted, tmp_path):
    session = tmp_path / "s"
    child = subprocess.Popen([sys.executable, "-m", "aerosafe_daq", "run", str(protocol),
                              "--out", str(session), "--clock", "sim"], cwd=REPO,
                             stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                             stderr=subprocess.STDOUT)
    try:
        ledger = session / "ledger.jsonl"
        deadline = time.monotonic() + 60
        while not (ledger.exists() and '"trial_start", "trial": 1' in ledger.read_text()):
            assert child.poll() is None and time.monotonic() < deadline, "never reached trial 1"
            time.sleep(0.01)
        child.send_signal(signal.SIGKILL)
        child.wait(10)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait(10)
    assert read_ledger(session / "ledger.jsonl").status.get(1) == "running"

    resumed = aero.resume(session, progress=None)  # recovers the torn recording itself
    trials = resumed.trials.sort_values("trial")
    assert list(trials["attempts"]) == [1, 2, 1]
    assert_like_uninterrupted(resumed, uninterrupted)
    meta = json.loads((session / "session.json").read_text())
    torn_last = pd.Timestamp(meta["recovered"]["last_log_time"])
    assert trials.set_index("trial").loc[1, "start"] > torn_last  # after the torn run
