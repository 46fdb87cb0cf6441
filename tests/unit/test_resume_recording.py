"""A resume that itself crashed while copying the earlier recording: the set-aside copy
(``.recording.mcap.prev``) is whole and the partial ``recording.mcap`` is not, so the next
resume starts again from the set-aside one; nothing recorded is lost or doubled."""

from __future__ import annotations

import os

import pytest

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


def test_recover_keeps_one_copy_of_a_record_written_twice(tmp_path):
    """A torn file can hold the same message twice (a chunk written again after a flush that
    was cut): the same topic, sequence and log time. The salvage keeps one; every other
    message stays, in order."""
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer

    from aerosafe_daq.recording import recover

    folder = tmp_path / "s"
    clock = SimClock(start_ns=10**9)
    with Recorder(folder, clock=clock) as rec:
        readings(rec, clock, 100.0, 6)
    original = folder / "recording.mcap"
    with open(original, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [(channel, schema, message) for schema, channel, message
                    in reader.iter_messages()]
    assert len(messages) == 6
    doubled = tmp_path / "doubled.mcap"
    with open(doubled, "wb") as out:
        writer = Writer(out, chunk_size=1, compression=CompressionType.NONE)  # a chunk each
        writer.start(profile="aerosafe", library="test")
        (schema,) = summary.schemas.values()
        sid = writer.register_schema(schema.name, schema.encoding, schema.data)
        (channel,) = summary.channels.values()
        cid = writer.register_channel(channel.topic, channel.message_encoding, sid)
        order = [0, 1, 2, 3, 2, 3, 4, 5]  # messages 2 and 3 written again
        for k in order:
            _, _, m = messages[k]
            writer.add_message(cid, log_time=m.log_time, publish_time=m.publish_time,
                               sequence=m.sequence, data=m.data)
        writer.finish()
    data = doubled.read_bytes()
    original.write_bytes(data[: len(data) - 200])  # torn: the summary and footer are gone
    result = recover(folder)
    assert result.messages == {"/pm/pm-00": 6}
    assert pm1(folder) == [100.0, 101.0, 102.0, 103.0, 104.0, 105.0]


# -- attempts: ordered by number, not by time ------------------------------------------------
def _trial_dict(index: int, attempt: int | None) -> dict:
    from aerosafe_daq.protocol.plan import AcState, CoughSequence, PurifierState, SettleRule, Trial

    trial = Trial(index=index, entry=0, repeat=0, cough_cell=(1, 1), orientation="north",
                  ac=AcState(False), purifier=PurifierState(False),
                  cough=CoughSequence(1, 10.0, 1.0, 2.0), baseline_s=5.0, record_s=20.0,
                  settle=SettleRule("none"))
    return {**trial.to_dict(), **({"attempt": attempt} if attempt is not None else {})}


def _attempt(trial: int, attempt: int | None, start_s: int, status: str | None) -> tuple:
    """Engine events and pm rows of one attempt: start, cough 5 s in, samples each second
    from its start, its end at 25 s (None: cut, no end)."""
    s = 10**9
    events = [(start_s * s, trial, "engine", "trial_start", _trial_dict(trial, attempt)),
              ((start_s + 5) * s, trial, "engine", "cough", {"number": 1})]
    last = 25 if status else 12
    if status:
        events.append(((start_s + 25) * s, trial, "engine", "trial_end",
                       {"status": status, "conditions": {}}))
    pm = [("pm-00", trial, (start_s + k) * s, (float(attempt or 0),) * 10) for k in range(last)]
    return events, pm


@pytest.mark.parametrize("numbered", [True, False])
def test_a_resumed_attempt_stamped_before_the_first_is_the_trials_row(numbered):
    """The first run's attempt at 1000 s was cut; the resumed one ran at 100 s (a clock that
    went back): the table keeps the second, by its number (or, unnumbered, by file order)."""
    from aerosafe_daq.recording.export import build_tables

    first_events, first_pm = _attempt(0, 1 if numbered else None, 1000, None)
    second_events, second_pm = _attempt(0, 2 if numbered else None, 100, "done")
    pm, _, trials = build_tables("s", first_pm + second_pm, first_events + second_events)
    row = trials.to_pylist()[0]
    assert row["status"] == "done" and row["attempts"] == 2
    assert row["start"].timestamp() == 100 and row["end"] is not None
    frame = pm.to_pandas()
    assert len(frame) == 25 and frame["t"].tolist() == [k - 5.0 for k in range(25)]


def test_a_sim_clock_continues_after_a_stamp_and_never_goes_back():
    clock = SimClock(start_ns=5 * 10**9, epoch_ns=1_000 * 10**9)
    clock.continue_after(2_000 * 10**9)
    assert clock.time_ns() == 2_001 * 10**9 and clock.monotonic_ns() == 5 * 10**9
    clock.continue_after(10 * 10**9)  # already after it: unchanged
    assert clock.time_ns() == 2_001 * 10**9


def test_last_stamp_of_a_finished_and_of_a_torn_recording(tmp_path):
    from aerosafe_daq.recording.salvage import last_log_time_ns, last_stamp_ns

    folder = tmp_path / "s"
    clock = SimClock(start_ns=10**9, epoch_ns=1_700_000_000 * 10**9)
    rec = Recorder(folder, clock=clock)
    readings(rec, clock, 100.0, 5)  # stamped 1 s .. 5 s of virtual time
    rec.export()  # flushed: one chunk on disk
    torn = (folder / "recording.mcap").read_bytes()
    readings(rec, clock, 200.0, 3)
    rec.finish()
    epoch = 1_700_000_000 * 10**9
    assert last_log_time_ns(folder / "recording.mcap") == epoch + 8 * 10**9
    assert last_stamp_ns(folder) >= epoch + 8 * 10**9  # session.json's end_ns too
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "recording.mcap").write_bytes(torn + b"\x05partial")
    assert last_stamp_ns(tmp_path / "t") == epoch + 5 * 10**9
    assert last_stamp_ns(tmp_path) is None


def test_resume_refuses_a_recording_with_nothing_to_salvage_when_the_folder_has_tables(
        tmp_path):
    from aerosafe_daq.recording import SalvageError

    folder = tmp_path / "s"
    clock = SimClock(start_ns=10**9)
    with Recorder(folder, clock=clock) as rec:
        readings(rec, clock, 100.0, 5)
    mcap = folder / "recording.mcap"
    mcap.write_bytes(mcap.read_bytes()[:40])  # only the header survived
    tables = {p.name: p.read_bytes() for p in folder.glob("*.parquet")}
    with pytest.raises(SalvageError, match="nothing could be salvaged"):
        Recorder(folder, clock=clock, resume=True)
    assert {p.name: p.read_bytes() for p in folder.glob("*.parquet")} == tables
    assert mcap.stat().st_size == 40


def test_resume_of_a_header_only_recording_and_no_tables_keeps_it_and_records_anew(tmp_path):
    folder = tmp_path / "s"
    folder.mkdir()
    clock = SimClock(start_ns=10**9)
    with Recorder(tmp_path / "other", clock=clock) as rec:
        pass
    header = (tmp_path / "other" / "recording.mcap").read_bytes()[:40]
    (folder / "recording.mcap").write_bytes(header)  # killed before its first flush
    with Recorder(folder, clock=clock, resume=True) as rec:
        readings(rec, clock, 200.0, 2)
    assert pm1(folder) == [200.0, 201.0]
    assert (folder / "recording.mcap.torn").read_bytes() == header
