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
