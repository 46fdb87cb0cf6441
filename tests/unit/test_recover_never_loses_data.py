"""``recover`` never loses data: on a damaged copy of a complete session's recording it keeps
the whole tables (the salvage beside them), on a recording that gives back nothing it exits 2
and touches nothing, and on a genuinely torn session it rebuilds the tables as before,
keeping the ones it replaced under ``previous/``."""

from __future__ import annotations

import os
import random
import shutil
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from aerosafe_daq.cli import app
from aerosafe_daq.clock import SimClock
from aerosafe_daq.datatypes import PmSample
from aerosafe_daq.protocol.plan import AcState, CoughSequence, PurifierState, SettleRule, Trial
from aerosafe_daq.recording import Recorder, SalvageError, recover

TABLES = ("pm.parquet", "events.parquet", "trials.parquet")
SENSORS = ("pm-00", "pm-11")
SAMPLES = 30  # per trial and sensor, 1 Hz of virtual time


def _trial(index: int) -> Trial:
    return Trial(index=index, entry=index, repeat=0, cough_cell=(1, index % 3),
                 orientation="north", ac=AcState(False), purifier=PurifierState(False),
                 cough=CoughSequence(1, 10.0, 1.0, 2.0), baseline_s=5.0, record_s=25.0,
                 settle=SettleRule("none"))


def _run_trial(rec: Recorder, clock: SimClock, index: int, *, samples: int = SAMPLES,
               end: bool = True) -> None:
    rec.begin_trial(_trial(index))
    for k in range(samples):
        if k == 5:
            rec.mark_cough()
        for sensor in SENSORS:
            rec.pm(sensor, PmSample.from_values((float(k),) * 9 + (0.5,),
                                                clock.monotonic_ns()))
        clock.advance(1.0)
        if k % 10 == 9:
            rec.export()  # flushes the MCAP: several chunks per trial
    if end:
        rec.end_trial(index)


@pytest.fixture(scope="module")
def complete(tmp_path_factory) -> Path:
    """A finished session of 3 done trials."""
    folder = tmp_path_factory.mktemp("complete") / "s"
    clock = SimClock(start_ns=10**9, epoch_ns=1_700_000_000 * 10**9)
    with Recorder(folder, clock=clock) as rec:
        for index in range(3):
            _run_trial(rec, clock, index)
    return folder


def _copy(complete: Path, tmp_path: Path) -> Path:
    folder = tmp_path / "s"
    shutil.copytree(complete, folder)
    return folder


def _rows(folder: Path) -> dict[str, int]:
    return {name: pq.read_table(folder / name).num_rows for name in TABLES}


def _statuses(folder: Path) -> list[str]:
    return pq.read_table(folder / "trials.parquet").column("status").to_pylist()


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.relative_to(folder).as_posix(): p.read_bytes()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_recover_on_a_truncated_copy_of_a_complete_session_keeps_the_whole_tables(complete,
                                                                                   tmp_path):
    folder = _copy(complete, tmp_path)
    whole = _rows(folder)
    assert whole == {"pm.parquet": 3 * SAMPLES * len(SENSORS), "events.parquet": 9,
                     "trials.parquet": 3}
    mcap = folder / "recording.mcap"
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 3])  # a copy cut short: the first trial and a bit

    result = CliRunner().invoke(app, ["recover", str(folder)])
    assert result.exit_code == 0, result.output
    assert result.output.startswith("recovered ")
    assert _rows(folder) == whole and _statuses(folder) == ["done"] * 3
    salvage = pq.read_table(folder / "pm.recovered.parquet")
    assert 0 < salvage.num_rows < whole["pm.parquet"]  # the salvage, beside, to look at
    trials = pq.read_table(folder / "trials.recovered.parquet").column("status").to_pylist()
    assert "done" in trials and len(trials) < 3
    for name in TABLES:
        assert f"kept {folder / name}: the salvage has" in result.output
    assert not (folder / "previous").exists()
    assert (folder / "recording.mcap.torn").read_bytes() == data[: len(data) // 3]


def test_recover_keeps_trials_when_a_done_trial_would_become_torn(complete, tmp_path):
    """The salvage has as many rows but trial 2's end is lost: the table of 3 done trials
    stays (pm, which only gains, is replaced and its old copy kept)."""
    folder = _copy(complete, tmp_path)
    clock = SimClock(start_ns=10**9, epoch_ns=1_700_000_000 * 10**9)
    other = tmp_path / "other"
    with Recorder(other, clock=clock) as rec:  # the same session, but trial 2 never ended
        for index in range(3):
            _run_trial(rec, clock, index, end=index < 2, samples=SAMPLES + (index == 2))
    shutil.copy(other / "recording.mcap", folder / "recording.mcap")
    before = (folder / "trials.parquet").read_bytes()
    summary = recover(folder)
    outcome = {p.name: p.outcome for p in summary.placed}
    assert outcome == {"pm.parquet": "replaced", "events.parquet": "kept",
                       "trials.parquet": "kept"}
    assert (folder / "trials.parquet").read_bytes() == before
    assert "trial 2 is done in the table but torn in the salvage" in summary.placed[2].why
    assert pq.read_table(folder / "pm.parquet").num_rows == 3 * SAMPLES * 2 + 2
    kept = summary.previous / "pm.parquet"
    assert kept.exists() and pq.read_table(kept).num_rows == 3 * SAMPLES * 2
    assert summary.previous.parent == folder / "previous"


def _header_only(data: bytes) -> bytes:
    return data[:40]  # the magic and the header record: no message


def _flipped(data: bytes) -> bytes:
    """A bit flipped in every chunk's compressed data (a dying disk, a bad copy)."""
    from mcap.reader import make_reader

    flipped = bytearray(data)
    with open_bytes(data) as f:
        for index in make_reader(f).get_summary().chunk_indexes:
            flipped[index.chunk_start_offset + index.chunk_length - 5] ^= 0x01
    return bytes(flipped)


def _random(data: bytes) -> bytes:
    return data[:8] + random.Random(7).randbytes(len(data) - 8)  # the magic, then noise


def open_bytes(data: bytes):
    import io

    return io.BytesIO(data)


@pytest.mark.parametrize("damage", [_header_only, _flipped, _random],
                         ids=["header-only", "bit-flipped", "random-bytes"])
def test_recover_of_a_recording_that_gives_back_nothing_exits_2_and_touches_nothing(
        complete, tmp_path, damage):
    folder = _copy(complete, tmp_path)
    mcap = folder / "recording.mcap"
    mcap.write_bytes(damage(mcap.read_bytes()))
    before = _snapshot(folder)
    result = CliRunner().invoke(app, ["recover", str(folder)])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {mcap}: nothing could be salvaged")
    assert "left as they were" in lines[0]
    assert _snapshot(folder) == before  # the tables, the recording, session.json: all as they were


def test_a_bit_flip_late_in_the_recording_stops_the_salvage_there_and_keeps_the_tables(
        complete, tmp_path):
    """The chunk CRC catches the flip: the salvage is what came before it, not garbage."""
    from mcap.reader import make_reader

    folder = _copy(complete, tmp_path)
    mcap = folder / "recording.mcap"
    data = bytearray(mcap.read_bytes())
    with open(mcap, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    last = chunks[-1]
    data[last.chunk_start_offset + last.chunk_length - 5] ^= 0x01
    mcap.write_bytes(bytes(data))
    whole = _rows(folder)
    summary = recover(folder)
    assert summary.tear and summary.total > 0
    assert _rows(folder) == whole and _statuses(folder) == ["done"] * 3


def test_recover_of_a_genuinely_torn_session_rebuilds_its_tables_and_keeps_the_old(tmp_path):
    """Killed in trial 1: the tables on disk are those of its last export (at 20 s); the
    MCAP, flushed since, has 5 s more, so the salvage replaces them."""
    live = tmp_path / "live"
    clock = SimClock(start_ns=10**9, epoch_ns=1_700_000_000 * 10**9)
    rec = Recorder(live, clock=clock, flush_interval_s=0.02)
    _run_trial(rec, clock, 0)
    _run_trial(rec, clock, 1, samples=25, end=False)  # exported at 10 and 20 s
    from aerosafe_daq.recording.salvage import last_log_time_ns

    last = 1_700_000_000 * 10**9 + (1 + SAMPLES + 24) * 10**9  # trial 1's 25th sample
    deadline = time.monotonic() + 20
    while last_log_time_ns(live / "recording.mcap") != last:  # the writer's timed flush
        assert time.monotonic() < deadline, "the recorder never flushed its last samples"
        time.sleep(0.02)
    killed = tmp_path / "s"
    shutil.copytree(live, killed)  # what a kill -9 leaves: a torn MCAP, the tables so far
    rec.finish()
    assert not _finished_mcap(killed / "recording.mcap")
    before = _rows(killed)

    summary = recover(killed)
    assert {p.name: p.outcome for p in summary.placed} == {
        "pm.parquet": "replaced", "events.parquet": "same", "trials.parquet": "replaced"}
    after = _rows(killed)
    assert before["pm.parquet"] == (SAMPLES + 20) * len(SENSORS)
    assert after["pm.parquet"] == (SAMPLES + 25) * len(SENSORS)
    assert _statuses(killed) == ["done", "torn"]
    assert sorted(p.name for p in summary.previous.iterdir()) == ["pm.parquet",
                                                                  "trials.parquet"]
    assert pq.read_table(summary.previous / "pm.parquet").num_rows == before["pm.parquet"]
    assert not list(killed.glob("*.recovered.parquet"))
    again = recover(killed)  # now finished: the same tables, nothing more kept
    assert {p.outcome for p in again.placed} == {"same"} and again.previous is None
    assert len(list((killed / "previous").iterdir())) == 1


def test_recover_of_a_session_killed_before_any_table_writes_them(tmp_path):
    live = tmp_path / "live"
    clock = SimClock(start_ns=10**9, epoch_ns=1_700_000_000 * 10**9)
    rec = Recorder(live, clock=clock)
    _run_trial(rec, clock, 0, samples=20, end=False)
    killed = tmp_path / "s"
    shutil.copytree(live, killed)
    rec.finish()
    for name in TABLES:
        os.unlink(killed / name)  # killed before the first export wrote them
    summary = recover(killed)
    assert {p.outcome for p in summary.placed} == {"new"} and summary.previous is None
    assert _rows(killed)["pm.parquet"] == 20 * len(SENSORS)
    assert _statuses(killed) == ["torn"]


def test_the_library_call_raises_salvage_error_naming_the_file(complete, tmp_path):
    folder = _copy(complete, tmp_path)
    (folder / "recording.mcap").write_bytes(_header_only((folder / "recording.mcap")
                                                         .read_bytes()))
    with pytest.raises(SalvageError, match="nothing could be salvaged") as info:
        recover(folder)
    assert "\n" not in str(info.value) and str(folder / "recording.mcap") in str(info.value)


def _finished_mcap(path: Path) -> bool:
    from aerosafe_daq.recording.salvage import _finished

    return _finished(path)


def test_recover_keeps_a_trials_longer_audio_file_and_replaces_a_shorter_one(tmp_path):
    """Audio as the tables: a rebuilt FLAC with fewer frames leaves the file; one with more
    replaces it, the old copy kept under previous/."""
    import numpy as np
    import soundfile as sf

    from aerosafe_daq.datatypes import AudioBlock

    folder = tmp_path / "s"
    clock = SimClock(start_ns=10**9, epoch_ns=1_700_000_000 * 10**9)
    with Recorder(folder, clock=clock) as rec:
        for index in range(2):
            rec.begin_trial(_trial(index))
            for k in range(20):
                frames = np.full((1600, 1), k, dtype=np.int16)
                rec.audio("array", AudioBlock(frames, clock.monotonic_ns(), k * 1600), 16000)
                rec.pm("pm-00", PmSample.from_values((float(k),) * 9 + (0.5,),
                                                     clock.monotonic_ns()))
                clock.advance(0.1)
                if k % 5 == 4:
                    rec.export()
            rec.end_trial(index)
    audio = folder / "audio"
    full = {p.name: sf.info(str(p)).frames for p in audio.glob("*.flac")}
    assert full == {"trial-0000.flac": 32000, "trial-0001.flac": 32000}
    mcap = folder / "recording.mcap"
    data = mcap.read_bytes()
    from mcap.reader import make_reader

    with open(mcap, "rb") as f:  # trial 1's blocks from 1.5 s on (4.5 s of virtual time)
        cut = min(c.chunk_start_offset for c in make_reader(f).get_summary().chunk_indexes
                  if c.message_start_time >= 1_700_000_000 * 10**9 + 4_500_000_000)
    mcap.write_bytes(data[:cut + 10])  # trial 1's last half second cut off
    (audio / "trial-0000.flac").write_bytes(b"")  # and trial 0's file lost its contents
    summary = recover(folder)
    outcome = {p.name: p.outcome for p in summary.placed if p.name.startswith("audio/")}
    assert outcome == {"audio/trial-0000.flac": "replaced", "audio/trial-0001.flac": "kept"}
    assert {p.name: sf.info(str(p)).frames for p in audio.glob("*.flac")} == full
    assert (summary.previous / "audio" / "trial-0000.flac").read_bytes() == b""
    assert not (folder / ".recover-audio").exists()
