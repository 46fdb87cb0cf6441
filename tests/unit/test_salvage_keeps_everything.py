"""``recover`` keeps everything a torn recording holds, and the helpers a resume relies on
(:mod:`aerosafe_daq.recording.salvage`) say what the session holds.

- the rebuilt MCAP has the torn one's profile, schemas, channels (their metadata too),
  messages (schemaless ones as well) and session.json as its ``session`` metadata record;
- a second recover (or a resume after a crashed one) never overwrites the first
  ``recording.mcap.torn``: they are numbered ``.torn``, ``.torn.1``, ``.torn.2``...;
- the last stamp of a session comes from its recording's summary, else from its chunks or
  messages up to the tear, and from session.json's ``end_ns``;
- the audio files are rebuilt per trial span, the spans taken from the engine's events in
  time order.

Each recording here is written by hand or by the recorder on a simulated clock, so the
expected values are known from what was written.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import shutil
import signal
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import soundfile as sf
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from aerosafe_daq.clock import SimClock
from aerosafe_daq.datatypes import PM_FIELDS, AudioBlock
from aerosafe_daq.protocol.plan import AcState, CoughSequence, PurifierState, SettleRule, Trial
from aerosafe_daq.recording import Recorder, SalvageError, recover
from aerosafe_daq.recording.salvage import (
    PREVIOUS_NAME,
    last_log_time_ns,
    last_stamp_ns,
    messages_of,
    previous_recording,
)
from aerosafe_daq.recording.schema import EVENT_SCHEMA, PM_SCHEMA, event_message, to_json

S = 10**9
EPOCH = 1_700_000_000 * S
DATA_END_BYTES = 1 + 8 + 4  # opcode, length, data section CRC (MCAP spec)
FOOTER_BYTES = 1 + 8 + 8 + 8 + 4  # opcode, length, summary start, summary offset start, CRC


@contextlib.contextmanager
def _at_most(seconds: int):
    """Fail instead of hanging (a loop that never ends)."""
    def fail(*_):
        raise TimeoutError(f"did not return within {seconds} s")

    old = signal.signal(signal.SIGALRM, fail)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def _trial(index: int) -> Trial:
    return Trial(index=index, entry=index, repeat=0, cough_cell=(1, 1), orientation="north",
                 ac=AcState(False), purifier=PurifierState(False),
                 cough=CoughSequence(1, 10.0, 1.0, 2.0), baseline_s=5.0, record_s=25.0,
                 settle=SettleRule("none"))


def _pm_body(value: float, trial: int | None) -> bytes:
    return to_json({**{k: value for k in PM_FIELDS}, "host_ns": 0, "status": 0,
                    "trial": trial})


def _event(source: str, kind: str, value, trial: int | None, log_ns: int) -> bytes:
    return to_json(event_message(source, kind, value, trial, 0, log_ns))


def _torn(data: bytes) -> bytes:
    """A finished MCAP without its DataEnd, summary and footer: killed after its last chunk."""
    footer = data[-8 - FOOTER_BYTES:-8]
    summary_start = int.from_bytes(footer[9:17], "little")
    assert summary_start > 0
    return data[:summary_start - DATA_END_BYTES]


# -- a recording written by hand: every kind of record recover must carry over ---------------

SESSION_JSON = {"schema_version": 1, "session": "abc-123", "start": "2023-11-14T22:13:21Z",
                "end": None, "seed": 7, "operator": "dana", "protocol": "grid.yaml"}
CHANNELS = {  # topic: (schema, message encoding, metadata)
    "/pm/pm-00": ("pm", "json", {"sensor": "sps30", "cell": "0,0"}),
    "/events": ("events", "json", {}),
    "/notes": (None, "json", {"why": "operator notes"}),  # no schema
    "/pm/pm-99": ("pm", "cbor", {}),  # an encoding that is not ours
}
SCHEMAS = {"pm": ("aerosafe.PmSample", "jsonschema", to_json(PM_SCHEMA)),
           "events": ("foxglove.Log", "jsonschema", to_json(EVENT_SCHEMA))}
TRIAL_0 = {**_trial(0).to_dict(), "attempt": 1}
OTHER_TOOLS_LOG = {"timestamp": {"sec": 1_700_000_003, "nsec": 0}, "level": 2,
                   "message": "valve check", "name": "valve-tool", "file": "", "line": 0}
MESSAGES = [  # (topic, log time, data) in file order; the latest log time is not the last
    ("/events", EPOCH + 1 * S, _event("engine", "trial_start", TRIAL_0, 0, EPOCH + 1 * S)),
    ("/pm/pm-00", EPOCH + 2 * S, _pm_body(2.0, 0)),
    ("/notes", EPOCH + 30 * S, b'{"text":"door opened"}'),
    ("/events", EPOCH + 3 * S, to_json(OTHER_TOOLS_LOG)),  # a foxglove.Log without our keys
    ("/pm/pm-00", EPOCH + 4 * S, _pm_body(4.0, 0)),
    ("/pm/pm-99", EPOCH + 5 * S, _pm_body(5.0, 0)),
    ("/pm/pm-00", EPOCH + 6 * S, _pm_body(6.0, 0)),
    ("/events", EPOCH + 7 * S, _event("engine", "trial_end", {"status": "done",
                                                              "conditions": {}},
                                      0, EPOCH + 7 * S)),
]


def _handmade(messages=MESSAGES, *, profile: str = "x-lab", chunk_size: int = 256,
              compression=CompressionType.ZSTD, use_chunking: bool = True) -> bytes:
    """A finished file of another writer (its own profile) holding ``messages``."""
    out = io.BytesIO()
    writer = Writer(out, chunk_size=chunk_size, compression=compression,
                    use_chunking=use_chunking)
    writer.start(profile=profile, library="aerosafe_daq 0.3")
    schema_ids = {k: writer.register_schema(*v) for k, v in SCHEMAS.items()}
    channel_ids = {topic: writer.register_channel(topic, encoding,
                                                  schema_ids[schema] if schema else 0, meta)
                   for topic, (schema, encoding, meta) in CHANNELS.items()}
    sequence = dict.fromkeys(CHANNELS, 0)
    for topic, log_ns, data in messages:
        writer.add_message(channel_ids[topic], log_time=log_ns, publish_time=log_ns + 1,
                           sequence=sequence[topic], data=data)
        sequence[topic] += 1
    writer.finish()
    return out.getvalue()


def _read_back(path: Path) -> dict:
    with open(path, "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        summary = reader.get_summary()
        messages = [(channel.topic, m.log_time, m.publish_time, m.sequence, m.data)
                    for _, channel, m in reader.iter_messages(log_time_order=False)]
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    schemas = {s.id: (s.name, s.encoding, s.data) for s in summary.schemas.values()}
    return {"profile": header.profile, "library": header.library,
            "channels": {c.topic: (schemas[c.schema_id][0] if c.schema_id else None,
                                   c.message_encoding, dict(c.metadata))
                         for c in summary.channels.values()},
            "schemas": sorted(schemas.values()),
            "compression": {c.compression for c in summary.chunk_indexes},
            "messages": messages, "metadata": metadata}


@pytest.fixture
def torn_handmade(tmp_path) -> Path:
    folder = tmp_path / "s"
    folder.mkdir()
    (folder / "recording.mcap").write_bytes(_torn(_handmade()))
    (folder / "session.json").write_text(json.dumps(SESSION_JSON))
    return folder


def test_the_recovered_recording_keeps_profile_schemas_channels_messages_and_session(
        torn_handmade):
    torn = (torn_handmade / "recording.mcap").read_bytes()
    summary = recover(torn_handmade)
    assert summary.torn_path == torn_handmade / "recording.mcap.torn"
    assert summary.torn_path.read_bytes() == torn
    got = _read_back(torn_handmade / "recording.mcap")
    assert got["profile"] == "x-lab"  # the torn file's own, not ours
    assert got["library"] == "aerosafe_daq recover"  # says who rebuilt it
    assert got["schemas"] == sorted(SCHEMAS.values())
    assert got["channels"] == {topic: (SCHEMAS[schema][0] if schema else None, encoding, meta)
                               for topic, (schema, encoding, meta) in CHANNELS.items()}
    sequences = {"/events": [0, 1, 2], "/pm/pm-00": [0, 1, 2], "/notes": [0], "/pm/pm-99": [0]}
    expected = [(topic, log_ns, log_ns + 1, sequences[topic].pop(0), data)
                for topic, log_ns, data in MESSAGES]
    assert got["messages"] == expected
    assert got["compression"] == {"lz4"}  # as the recorder writes its own
    session = got["metadata"]["session"]
    assert json.loads(session.pop("json")) == SESSION_JSON  # session.json as it was
    assert session == {"schema_version": "1", "session": "abc-123",
                       "start": "2023-11-14T22:13:21Z", "seed": "7", "operator": "dana"}


def test_recover_counts_what_it_read_and_reads_events_by_their_schema(torn_handmade):
    summary = recover(torn_handmade)
    assert summary.messages == {"/events": 3, "/pm/pm-00": 3, "/notes": 1, "/pm/pm-99": 1}
    assert summary.total == 8
    assert summary.last_log_time_ns == EPOCH + 30 * S  # the latest, not the last in the file
    assert summary.skipped == 1  # the cbor message: not guessed at as JSON
    assert summary.tear
    pm = pq.read_table(torn_handmade / "pm.parquet").to_pydict()
    assert pm["sensor"] == ["pm-00"] * 3 and pm["pm1_0"] == [2.0, 4.0, 6.0]
    assert set(pm["session"]) == {"abc-123"}  # session.json's id, not the folder's name
    events = pq.read_table(torn_handmade / "events.parquet").to_pydict()
    assert events["kind"] == ["trial_start", "log", "trial_end"]  # the Log read as one
    assert events["source"] == ["engine", "valve-tool", "engine"]
    meta = json.loads((torn_handmade / "session.json").read_text())
    assert {k: meta[k] for k in ("session", "operator", "protocol", "seed")} == {
        "session": "abc-123", "operator": "dana", "protocol": "grid.yaml", "seed": 7}
    assert meta["end"] == "2023-11-14T22:13:50+00:00"  # it had none: the last message's
    assert meta["recovered"] == {
        "messages": 8, "per_topic": summary.messages, "tear": summary.tear,
        "torn_file": "recording.mcap.torn", "last_log_time": "2023-11-14T22:13:50+00:00",
        "files": {"pm.parquet": "new", "events.parquet": "new", "trials.parquet": "new"},
        "previous": None}


def test_recover_keeps_the_end_session_json_already_has(torn_handmade):
    meta = {**SESSION_JSON, "end": "2023-11-14T23:00:00+00:00"}
    (torn_handmade / "session.json").write_text(json.dumps(meta))
    recover(torn_handmade)
    after = json.loads((torn_handmade / "session.json").read_text())
    assert after["end"] == "2023-11-14T23:00:00+00:00"  # not the last message's time


def test_an_unreadable_session_json_is_kept_aside_and_a_new_one_names_the_folder(
        torn_handmade):
    (torn_handmade / "session.json").write_bytes(b"{not json")
    recover(torn_handmade)
    assert (torn_handmade / "session.json.unreadable").read_bytes() == b"{not json"
    meta = json.loads((torn_handmade / "session.json").read_text())
    assert meta["schema_version"] == 1 and meta["session"] == "s"
    assert set(pq.read_table(torn_handmade / "pm.parquet").column("session").to_pylist()) \
        == {"s"}


def test_an_unreadable_session_json_set_aside_before_is_not_overwritten(torn_handmade):
    """A second recover of a folder whose session.json is unreadable again keeps both."""
    (torn_handmade / "session.json.unreadable").write_bytes(b"the first one")
    (torn_handmade / "session.json").write_bytes(b"{not json")
    recover(torn_handmade)
    assert (torn_handmade / "session.json.unreadable").read_bytes() == b"the first one"
    assert (torn_handmade / "session.json.unreadable.1").read_bytes() == b"{not json"
    assert json.loads((torn_handmade / "session.json").read_text())["session"] == "s"


def test_an_unreadable_session_json_that_cannot_be_moved_is_left_as_it_is(
        torn_handmade, monkeypatch):
    """The folder refuses the rename (a read-only mount, another owner): the file stays,
    byte for byte, the tables are still recovered, and the summary says why the note is
    missing."""
    (torn_handmade / "session.json").write_bytes(b"{not json")

    real = os.replace

    def refused(src, dst):
        if Path(src).name != "session.json":
            return real(src, dst)
        raise PermissionError(13, "Permission denied", str(src))

    monkeypatch.setattr("aerosafe_daq.recording.salvage.os.replace", refused)
    summary = recover(torn_handmade)
    assert (torn_handmade / "session.json").read_bytes() == b"{not json"
    assert summary.meta_problem == (f"{torn_handmade / 'session.json'} is unreadable and "
                                    "could not be moved aside")
    assert pq.read_table(torn_handmade / "pm.parquet").num_rows > 0


def test_each_recover_of_a_torn_file_keeps_it_under_a_new_number(tmp_path):
    folder = tmp_path / "s"
    folder.mkdir()
    torn = [_torn(_handmade(MESSAGES[:n])) for n in (3, 5, 8)]
    names = []
    with _at_most(20):
        for data in torn:
            (folder / "recording.mcap").write_bytes(data)
            names.append(recover(folder).torn_path.name)
    assert names == ["recording.mcap.torn", "recording.mcap.torn.1", "recording.mcap.torn.2"]
    assert [(folder / name).read_bytes() for name in names] == torn
    # the last recover replaced the tables of the one before (2 pm rows) and says where
    (kept,) = [p for p in (folder / "previous").iterdir()
               if pq.read_table(p / "pm.parquet").num_rows == 2]
    recovered = json.loads((folder / "session.json").read_text())["recovered"]
    assert recovered["previous"] == f"previous/{kept.name}"
    assert recovered["torn_file"] == "recording.mcap.torn.2"


# -- the last stamp of a session ---------------------------------------------------------------

def test_a_finished_recording_without_messages_has_no_last_stamp(tmp_path):
    path = tmp_path / "recording.mcap"
    path.write_bytes(_handmade([]))
    assert last_log_time_ns(path) is None


def test_a_finished_recordings_last_stamp_comes_from_its_summary(tmp_path):
    """Even when its data section is damaged past reading (the summary is whole)."""
    data = bytearray(_handmade())
    with io.BytesIO(bytes(data)) as f:
        first = make_reader(f).get_summary().chunk_indexes[0].chunk_start_offset
    data[first + 1:first + 9] = (2**62).to_bytes(8, "little")  # the first chunk's length
    path = tmp_path / "recording.mcap"
    path.write_bytes(bytes(data))
    assert last_log_time_ns(path) == EPOCH + 30 * S


def test_a_torn_unchunked_recordings_last_stamp_is_its_latest_message(tmp_path):
    path = tmp_path / "recording.mcap"
    path.write_bytes(_torn(_handmade(use_chunking=False)))
    assert last_log_time_ns(path) == EPOCH + 30 * S  # the third message of eight


def test_a_torn_recordings_last_stamp_is_read_from_chunk_headers_without_decompressing(
        tmp_path):
    """The last chunk's compressed bytes are garbage: its header still says its end time."""
    messages = [m for m in MESSAGES if m[0] != "/notes"]  # the latest is the last, at 7 s
    data = _handmade(messages, compression=CompressionType.LZ4)
    with io.BytesIO(data) as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    last = max(chunks, key=lambda c: c.chunk_start_offset)
    assert last.message_end_time == EPOCH + 7 * S
    assert len(chunks) > 1 and last.message_start_time > EPOCH + 5 * S
    records = last.chunk_start_offset + 1 + 8 + 8 + 8 + 8 + 4 + 4 + len("lz4") + 8
    end = last.chunk_start_offset + last.chunk_length
    damaged = bytearray(_torn(data))
    damaged[records:end] = bytes(end - records)
    path = tmp_path / "recording.mcap"
    path.write_bytes(bytes(damaged))
    assert last_log_time_ns(path) == EPOCH + 7 * S


def test_a_sessions_last_stamp_includes_session_json_end_ns_when_it_is_a_number(tmp_path):
    folder = tmp_path / "s"
    folder.mkdir()
    (folder / "recording.mcap").write_bytes(_handmade())
    (folder / "session.json").write_text(json.dumps({"end_ns": EPOCH + 40 * S}))
    assert last_stamp_ns(folder) == EPOCH + 40 * S
    (folder / "session.json").write_text(json.dumps({"end_ns": str(EPOCH + 40 * S)}))
    assert last_stamp_ns(folder) == EPOCH + 30 * S  # hand-edited text: not a stamp


# -- previous_recording: what a resume copies from --------------------------------------------

def test_a_resume_that_died_before_its_new_recording_finds_the_set_aside_one(tmp_path):
    folder = tmp_path / "s"
    folder.mkdir()
    (folder / PREVIOUS_NAME).write_bytes(_handmade())
    assert previous_recording(folder) == folder / PREVIOUS_NAME
    assert (folder / PREVIOUS_NAME).read_bytes() == _handmade()


def test_a_session_without_a_recording_has_none_to_resume_from(tmp_path):
    assert previous_recording(tmp_path) is None
    assert list(tmp_path.iterdir()) == []


def test_a_zero_byte_recording_is_dropped_not_kept(tmp_path):
    (tmp_path / "recording.mcap").write_bytes(b"")
    assert previous_recording(tmp_path) is None
    assert list(tmp_path.iterdir()) == []


def test_a_finished_recording_is_set_aside_as_it_is_without_a_recover(tmp_path):
    (tmp_path / "recording.mcap").write_bytes(_handmade())
    (tmp_path / "session.json").write_text(json.dumps(SESSION_JSON))
    before = (tmp_path / "session.json").read_bytes()
    assert previous_recording(tmp_path) == tmp_path / PREVIOUS_NAME
    assert (tmp_path / PREVIOUS_NAME).read_bytes() == _handmade()
    assert sorted(p.name for p in tmp_path.iterdir()) == [PREVIOUS_NAME, "session.json"]
    assert (tmp_path / "session.json").read_bytes() == before  # no "recovered" note


def test_a_resume_keeps_a_header_only_recording_beside_an_earlier_torn_one(tmp_path):
    header = _handmade([])[:40]
    (tmp_path / "recording.mcap.torn").write_bytes(b"the first")
    (tmp_path / "recording.mcap").write_bytes(header)
    with _at_most(20):
        assert previous_recording(tmp_path) is None
    assert (tmp_path / "recording.mcap.torn").read_bytes() == b"the first"
    assert (tmp_path / "recording.mcap.torn.1").read_bytes() == header


def test_messages_of_gives_schema_names_and_names_the_tear(tmp_path):
    path = tmp_path / "recording.mcap"
    path.write_bytes(_handmade(MESSAGES[:3]))
    assert [(m[0], m[1], m[2]) for m in messages_of(path)] == [
        ("foxglove.Log", "json", "/events"), ("aerosafe.PmSample", "json", "/pm/pm-00"),
        (None, "json", "/notes")]
    path.write_bytes(_torn(_handmade(MESSAGES[:3])))
    with pytest.raises(SalvageError, match="unreadable past byte") as info:
        list(messages_of(path))
    assert str(path) in str(info.value)


# -- audio, rebuilt per trial span ------------------------------------------------------------

BLOCK = 1600  # frames: 0.1 s at 16 kHz


def _blocks(rec: Recorder, clock: SimClock, n: int, samplerate: int = 16000) -> None:
    for _ in range(n):
        frames = np.ones((BLOCK, 1), dtype=np.int16)
        rec.audio("array", AudioBlock(frames, clock.monotonic_ns(), 0), samplerate)
        clock.advance(0.1)


@pytest.fixture(scope="module")
def audio_session(tmp_path_factory) -> Path:
    """Trial 1 runs before trial 0; audio is recorded between and after the trials too."""
    folder = tmp_path_factory.mktemp("audio") / "s"
    clock = SimClock(start_ns=S, epoch_ns=EPOCH)
    with Recorder(folder, clock=clock) as rec:
        rec.event("relay", "power_on")  # no trial, and the same stamp as trial 1's start
        rec.begin_trial(_trial(1))
        _blocks(rec, clock, 10)
        rec.mark_cough()  # an engine event inside the trial: the span goes on
        rec.event("operator", "trial_end", "pressed too early")  # not the engine's
        _blocks(rec, clock, 10)
        rec.end_trial(1)
        _blocks(rec, clock, 5)  # between the trials: no trial's
        rec.begin_trial(_trial(0))
        _blocks(rec, clock, 15)
        rec.end_trial(0)
        _blocks(rec, clock, 5)  # after the last trial
    return folder


def _frames(folder: Path) -> dict[str, int]:
    return {p.name: sf.info(str(p)).frames for p in sorted((folder / "audio").glob("*.flac"))}


def test_audio_is_rebuilt_per_trial_span_from_the_engines_events(audio_session, tmp_path):
    folder = tmp_path / "s"
    shutil.copytree(audio_session, folder)
    shutil.rmtree(folder / "audio")
    (folder / ".recover-audio").mkdir()  # left by a recover that died
    (folder / ".recover-audio" / "trial-0007.flac").write_bytes(b"half")
    summary = recover(folder)
    assert _frames(folder) == {"trial-0000.flac": 15 * BLOCK, "trial-0001.flac": 20 * BLOCK}
    assert sorted(summary.audio_files) == [folder / "audio" / "trial-0000.flac",
                                           folder / "audio" / "trial-0001.flac"]
    assert summary.audio_problem is None
    assert not (folder / ".recover-audio").exists()


def test_a_longer_audio_file_is_kept_and_not_listed_as_rebuilt(audio_session, tmp_path):
    folder = tmp_path / "s"
    shutil.copytree(audio_session, folder)
    longer = np.zeros((30 * BLOCK, 1), dtype=np.int16)
    sf.write(str(folder / "audio" / "trial-0000.flac"), longer, 16000, subtype="PCM_16")
    summary = recover(folder)
    outcome = {p.name: p.outcome for p in summary.placed if p.name.startswith("audio/")}
    assert outcome["audio/trial-0000.flac"] == "kept"
    assert outcome["audio/trial-0001.flac"] != "kept"
    assert summary.audio_files == [folder / "audio" / "trial-0001.flac"]
    assert _frames(folder)["trial-0000.flac"] == 30 * BLOCK


def test_an_audio_problem_is_reported_and_the_files_written_are_put_in_place(tmp_path):
    folder = tmp_path / "s"
    clock = SimClock(start_ns=S, epoch_ns=EPOCH)
    with Recorder(folder, clock=clock) as rec:
        rec.begin_trial(_trial(0))
        _blocks(rec, clock, 5)
        _blocks(rec, clock, 3, samplerate=8000)  # the format changes within the trial
        rec.end_trial(0)
    shutil.rmtree(folder / "audio")
    summary = recover(folder)
    assert summary.audio_problem.startswith(f"{folder}: audio export: ")
    assert "8000 Hz" in summary.audio_problem and ".recover-audio" not in summary.audio_problem
    assert summary.audio_files == [folder / "audio" / "trial-0000.flac"]
    assert _frames(folder) == {"trial-0000.flac": 5 * BLOCK}


def test_audio_recorded_outside_any_trial_gives_no_file_and_no_error(tmp_path):
    folder = tmp_path / "s"
    clock = SimClock(start_ns=S, epoch_ns=EPOCH)
    with Recorder(folder, clock=clock) as rec:
        _blocks(rec, clock, 3)  # the microphone ran; no trial ever started
    summary = recover(folder)
    assert summary.messages == {"/audio/array": 3}
    assert summary.audio_files == [] and summary.audio_problem is None
    assert _frames(folder) == {}


def test_a_finished_recording_s_tables_skip_each_message_of_an_encoding_not_ours(tmp_path):
    """An already finished file is only read for its tables: the two cbor-encoded pm
    messages are not guessed at as JSON (each counted as skipped), the one JSON pm message is
    the table's one row."""
    folder = tmp_path / "s"
    folder.mkdir()
    messages = [("/pm/pm-99", EPOCH + 1 * S, _pm_body(1.0, 0)),
                ("/pm/pm-00", EPOCH + 2 * S, _pm_body(2.0, 0)),
                ("/pm/pm-99", EPOCH + 3 * S, _pm_body(3.0, 0))]
    (folder / "recording.mcap").write_bytes(_handmade(messages))
    summary = recover(folder)
    assert summary.torn_path is None and summary.skipped == 2
    assert pq.read_table(folder / "pm.parquet").to_pydict()["pm1_0"] == [2.0]


def test_a_folder_without_a_recording_is_named_in_the_error(tmp_path):
    with pytest.raises(SalvageError) as info:
        recover(tmp_path)
    assert str(info.value) == (f"{tmp_path / 'recording.mcap'}: no recording here; is this a "
                               "session folder?")
