"""A resume that itself crashed while copying the earlier recording: the set-aside copy
(``.recording.mcap.prev``) is whole and the partial ``recording.mcap`` is not, so the next
resume starts again from the set-aside one; nothing recorded is lost or doubled."""

from __future__ import annotations

import os

from aerosafe_daq.clock import SimClock
from aerosafe_daq.datatypes import PmSample
from aerosafe_daq.recording import Recorder, Session
from aerosafe_daq.recording.salvage import PREVIOUS_NAME


def readings(rec: Recorder, clock: SimClock, first: float, n: int) -> None:
    for k in range(n):
        rec.pm("pm-00", PmSample.from_values((first + k,) * 9 + (0.5,), clock.monotonic_ns()))
        clock.advance(1.0)


def pm1(folder) -> list[float]:
    return [m.data["pm1_0"] for m in Session(folder).messages("/pm/pm-00")]


def test_a_second_resume_copies_from_the_set_aside_recording_not_the_partial_one(tmp_path):
    folder = tmp_path / "s"
    clock = SimClock(start_ns=10**9)
    with Recorder(folder, clock=clock) as rec:  # the first run: 5 readings
        readings(rec, clock, 100.0, 5)
    assert pm1(folder) == [100.0, 101.0, 102.0, 103.0, 104.0]
    # a resume set the recording aside and died while copying it: 2 messages of 5 made it
    whole = folder / "recording.mcap"
    os.replace(whole, folder / PREVIOUS_NAME)
    with Recorder(tmp_path / "partial", clock=SimClock(start_ns=10**9)) as rec:
        readings(rec, SimClock(start_ns=10**9), 100.0, 2)
    os.replace(tmp_path / "partial" / "recording.mcap", whole)
    assert pm1(folder) == [100.0, 101.0]
    with Recorder(folder, clock=clock, resume=True) as rec:  # the resume after it
        readings(rec, clock, 200.0, 3)
    assert pm1(folder) == [100.0, 101.0, 102.0, 103.0, 104.0, 200.0, 201.0, 202.0]
    assert not (folder / PREVIOUS_NAME).exists()
