"""recording.mcap as Foxglove reads it: the well-known schemas, JSON messages that validate,
epoch times, session.json as a metadata record, the header profile; and the older layout
still read. Files are read with the ``mcap`` library itself (no decoder of ours), and the
expected layouts are Foxglove's published schemas (docs.foxglove.dev/docs/sdk/schemas),
written out here, not taken from the code."""

from __future__ import annotations

import base64
import binascii
import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from mcap.reader import make_reader
from typer.testing import CliRunner

from aerosafe_daq.cli import app
from aerosafe_daq.clock import RealClock, SimClock
from aerosafe_daq.datatypes import PM_FIELDS, AudioBlock, PmSample, Pose
from aerosafe_daq.recording import Recorder, Session, recover
from tests.conftest import Lab

ROOT = Path(__file__).resolve().parents[2]
V1 = ROOT / "tests" / "data" / "recordings" / "v1-session"

# -- Foxglove's schemas (JSON encoding), from its documentation ------------------------------
_TIME = {"type": "object", "required": ["sec", "nsec"],
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}}}
FOXGLOVE_LOG = {  # foxglove.Log; level is foxglove.LogLevel: UNKNOWN 0 .. FATAL 5
    "type": "object",
    "required": ["timestamp", "level", "message", "name", "file", "line"],
    "properties": {"timestamp": _TIME,
                   "level": {"oneOf": [{"const": v} for v in range(6)]},
                   "message": {"type": "string"}, "name": {"type": "string"},
                   "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}}}
FOXGLOVE_RAW_AUDIO = {
    "type": "object",
    "required": ["timestamp", "data", "format", "sample_rate", "number_of_channels"],
    "properties": {"timestamp": _TIME,
                   "data": {"type": "string", "contentEncoding": "base64"},
                   "format": {"const": "pcm-s16"},  # "Only 'pcm-s16' is currently supported"
                   "sample_rate": {"type": "integer", "minimum": 0},
                   "number_of_channels": {"type": "integer", "minimum": 0}}}
_XYZ = {"type": "object", "required": ["x", "y", "z"],
        "properties": {k: {"type": "number"} for k in "xyz"}}
FOXGLOVE_POSE_IN_FRAME = {
    "type": "object", "required": ["timestamp", "frame_id", "pose"],
    "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                   "pose": {"type": "object", "required": ["position", "orientation"],
                            "properties": {"position": _XYZ, "orientation": {
                                "type": "object", "required": list("xyzw"),
                                "properties": {k: {"type": "number"} for k in "xyzw"}}}}}}
PLOTTABLE_PM = {"type": "object", "required": list(PM_FIELDS),  # every field a plain number
                "properties": {k: {"type": "number"} for k in PM_FIELDS}}
EXPECTED = {"/events": ("foxglove.Log", FOXGLOVE_LOG),
            "/audio/": ("foxglove.RawAudio", FOXGLOVE_RAW_AUDIO),
            "/pose/": ("foxglove.PoseInFrame", FOXGLOVE_POSE_IN_FRAME),
            "/pm/": ("aerosafe.PmSample", PLOTTABLE_PM)}
LEVEL = {"INFO": 2, "WARNING": 3, "ERROR": 4}  # foxglove.LogLevel values


def problems(value, schema: dict, where: str = "$") -> list[str]:
    """What in ``value`` breaks ``schema``: the part of JSON Schema these schemas use (type,
    properties, required, items, const, enum, oneOf, minimum, maximum, contentEncoding)."""
    out: list[str] = []
    kinds = schema.get("type")
    if kinds is not None:
        ok = {"object": lambda v: isinstance(v, dict), "array": lambda v: isinstance(v, list),
              "string": lambda v: isinstance(v, str), "boolean": lambda v: isinstance(v, bool),
              "null": lambda v: v is None,
              "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
              "number": lambda v: isinstance(v, int | float) and not isinstance(v, bool)}
        if not any(ok[k](value) for k in ([kinds] if isinstance(kinds, str) else kinds)):
            return [f"{where}: {value!r:.60} is not {kinds}"]
    if "const" in schema and (value != schema["const"] or type(value) is not
                              type(schema["const"])):
        out.append(f"{where}: {value!r:.60} is not {schema['const']!r}")
    if "enum" in schema and value not in schema["enum"]:
        out.append(f"{where}: {value!r:.60} not in {schema['enum']}")
    if "oneOf" in schema and sum(not problems(value, s, where) for s in schema["oneOf"]) != 1:
        out.append(f"{where}: {value!r:.60} matches not exactly one of oneOf")
    if "minimum" in schema and isinstance(value, int | float) and value < schema["minimum"]:
        out.append(f"{where}: {value} < {schema['minimum']}")
    if "maximum" in schema and isinstance(value, int | float) and value > schema["maximum"]:
        out.append(f"{where}: {value} > {schema['maximum']}")
    if schema.get("contentEncoding") == "base64" and isinstance(value, str):
        try:
            base64.b64decode(value, validate=True)
        except binascii.Error:
            out.append(f"{where}: not base64")
    if isinstance(value, dict):
        out += [f"{where}: no {k!r}" for k in schema.get("required", []) if k not in value]
        for key, sub in schema.get("properties", {}).items():
            if key in value:
                out += problems(value[key], sub, f"{where}.{key}")
    if isinstance(value, list) and "items" in schema:
        for i, item in enumerate(value):
            out += problems(item, schema["items"], f"{where}[{i}]")
    return out


def expected_for(topic: str) -> tuple[str, dict]:
    return next(v for prefix, v in EXPECTED.items() if topic.startswith(prefix))


def raw_messages(path: Path):
    """``(schema, channel, message)`` of every message, read by mcap with no decoder."""
    with open(path, "rb") as f:
        yield from make_reader(f).iter_messages(log_time_order=False)


def epoch_stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 10**9, "nsec": ns % 10**9}


SHORT = """
name: foxglove
testbed: testbeds/chamber-3x3.yaml
devices: devices/sim-audio.yaml
seed: 5
defaults:
  baseline: 3 s
  record: 8 s
  settle: {until: none}
  cough: {count: 1, duration: 0.95 s, fog: 2 s}
trials:
  - trial: {cough_cell: [1, 1], orientation: N, purifier: {cell: [2, 2], fan: 2}}
"""
SIM_SPAN_NS = 10 * 60 * 10**9
"""The session's virtual time runs ahead of the wall clock: its trial (rover moves, baseline,
fog, record) takes well under this."""


@pytest.fixture(scope="module")
def sim_session(tmp_path_factory) -> tuple[Path, int, int]:
    """A session the engine recorded on the simulated testbed (microphones included), and
    the wall clock (epoch ns) just before and after the run."""
    protocol = Lab(tmp_path_factory.mktemp("lab")).write("short.yaml", SHORT)
    out = tmp_path_factory.mktemp("fox") / "short"
    before = time.time_ns()
    result = CliRunner().invoke(app, ["run", str(protocol), "--out", str(out)])
    after = time.time_ns()
    assert result.exit_code == 0, result.output
    return out, before, after


def test_channels_use_foxglove_schema_names_in_json(sim_session):
    folder, _, _ = sim_session
    with open(folder / "recording.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.topic for c in summary.channels.values()}
    assert "/events" in topics and any(t.startswith("/audio/") for t in topics)
    assert any(t.startswith("/pm/") for t in topics) and any(t.startswith("/pose/")
                                                             for t in topics)
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        name, _ = expected_for(channel.topic)
        assert (schema.name, schema.encoding, channel.message_encoding) == \
            (name, "jsonschema", "json"), channel.topic
        assert json.loads(schema.data)["title"] == name


def test_every_message_validates_against_its_channel_schema_and_foxglove_s(sim_session):
    folder, _, _ = sim_session
    counts: dict[str, int] = {}
    for schema, channel, message in raw_messages(folder / "recording.mcap"):
        body = json.loads(message.data)
        _, spec = expected_for(channel.topic)
        assert problems(body, json.loads(schema.data)) == [], channel.topic
        assert problems(body, spec) == [], channel.topic
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
        if "timestamp" in body:  # Foxglove's stamp is the message's log time
            assert body["timestamp"] == epoch_stamp(message.log_time), channel.topic
    assert counts["/events"] > 3 and sum(n for t, n in counts.items() if t.startswith("/pm/"))


def test_times_are_on_the_epoch_within_the_run(sim_session):
    folder, before, after = sim_session
    for _schema, channel, message in raw_messages(folder / "recording.mcap"):
        for name in ("log_time", "publish_time"):
            stamp = getattr(message, name)
            assert before <= stamp <= after + SIM_SPAN_NS, (channel.topic, name, stamp)


def test_real_clock_times_fall_in_the_wall_clock_window_and_stamps_stay_monotonic(tmp_path):
    before = time.time_ns()
    with Recorder(tmp_path / "s", clock=RealClock()) as rec:
        host = time.monotonic_ns()
        rec.pm("pm-00", PmSample.from_values(tuple(float(v) for v in range(10)), host))
        rec.event("ac", "set", {"power": False}, host_ns=host)
        rec.audio("array", AudioBlock(np.zeros((160, 2), dtype=np.int16), host, 0), 16000)
        rec.pose("cougher", Pose((1, 1), "N", x_m=1.5, y_m=1.5), host_ns=host)
    after = time.time_ns()
    seen = 0
    for _schema, channel, message in raw_messages(tmp_path / "s" / "recording.mcap"):
        assert before <= message.publish_time <= after, channel.topic
        assert before <= message.log_time <= after, channel.topic
        body = json.loads(message.data)
        assert body.get("host_ns", body.get("adc_ns")) == host  # the monotonic stamp, kept
        seen += 1
    assert seen == 4


def _strict(text: bytes):
    def refuse(name: str):
        raise ValueError(f"{name} is not JSON")

    return json.loads(text, parse_constant=refuse)


def test_a_reading_with_nan_is_strict_json_and_reads_back_as_nan(tmp_path):
    """NaN is not JSON (RFC 8259): Foxglove refuses the message. It is written as null."""
    nan, inf = float("nan"), float("inf")
    with Recorder(tmp_path / "s", clock=SimClock(start_ns=10**9)) as rec:
        rec.pm("pm-00", PmSample.from_values((1.0, nan, 3.0, inf, 5, 6, 7, 8, 9, 0.5), 10**9))
        rec.event("engine", "note", {"mrt_s": nan})
    bodies = {channel.topic: _strict(message.data)
              for _schema, channel, message in raw_messages(tmp_path / "s" / "recording.mcap")}
    assert bodies["/pm/pm-00"]["pm2_5"] is None and bodies["/pm/pm-00"]["pm10"] is None
    assert bodies["/pm/pm-00"]["pm1_0"] == 1.0
    assert bodies["/events"]["value"] == {"mrt_s": None}
    (reading,) = [m.data for m in Session(tmp_path / "s").messages("/pm/pm-00")]
    assert reading["pm1_0"] == 1.0 and reading["pm2_5"] is None


def test_session_json_is_the_session_metadata_record_and_the_profile_is_set(sim_session):
    folder, _, _ = sim_session
    with open(folder / "recording.mcap", "rb") as f:
        reader = make_reader(f)
        header = reader.get_header()
        records = list(reader.iter_metadata())
    assert header.profile == "aerosafe" and header.library.startswith("aerosafe_daq")
    assert [r.name for r in records] == ["session"]
    data = records[0].metadata
    assert all(isinstance(v, str) for v in data.values())
    meta = json.loads((folder / "session.json").read_text())
    assert json.loads(data["json"]) == meta
    assert data["session"] == meta["session"] and data["start"] == meta["start"]
    assert data["end"] == meta["end"] and meta["end"] is not None


def test_raw_audio_decodes_to_the_frames_fed_in_and_events_carry_log_levels(tmp_path):
    clock = SimClock(start_ns=10**9, epoch_ns=1_700_000_000 * 10**9)
    rng = np.random.default_rng(11)
    blocks = [rng.integers(-32768, 32768, size=(480, 3), dtype=np.int16) for _ in range(3)]
    blocks[0][0] = [-32768, 32767, -1]
    with Recorder(tmp_path / "s", clock=clock) as rec:
        for k, frames in enumerate(blocks):
            rec.audio("array", AudioBlock(frames, clock.monotonic_ns(), 480 * k + 7 * (k == 2),
                                          overflow=k == 1), 48000)
            clock.advance(0.01)
        rec.event("purifier.fan", "error", {"detail": "no answer"})
        rec.event("engine", "interlock", "sensor pm-11 silent")
        rec.event("cougher.fog", "on")
        rec.event("engine", "trial_end", {"status": "aborted", "conditions": {}}, trial=2)
    audio, events = [], []
    for _schema, channel, message in raw_messages(tmp_path / "s" / "recording.mcap"):
        (audio if channel.topic == "/audio/array" else events).append(
            (message, json.loads(message.data)))
    assert len(audio) == len(blocks)
    for k, ((message, body), frames) in enumerate(zip(audio, blocks, strict=True)):
        pcm = np.frombuffer(base64.b64decode(body["data"]), dtype="<i2")
        assert np.array_equal(pcm.reshape(-1, body["number_of_channels"]), frames)
        assert (body["format"], body["sample_rate"], body["number_of_channels"]) == \
            ("pcm-s16", 48000, 3)
        adc = 10**9 + k * 10**7
        assert body["timestamp"] == epoch_stamp(1_700_000_000 * 10**9 + adc)
        assert message.log_time == message.publish_time == 1_700_000_000 * 10**9 + adc
        assert (body["adc_ns"], body["first_frame"], body["overflow"]) == \
            (adc, 480 * k + 7 * (k == 2), k == 1)
    by_source = {body["source"]: body for _, body in events}
    assert {s: b["level"] for s, b in by_source.items()} == {
        "purifier.fan": LEVEL["ERROR"], "engine": LEVEL["WARNING"], "cougher.fog": LEVEL["INFO"]}
    assert [b["kind"] for _, b in events] == ["error", "interlock", "on", "trial_end"]
    assert events[1][1]["level"] == LEVEL["WARNING"] and events[3][1]["level"] == LEVEL["WARNING"]
    assert all(b["name"] == b["source"] for _, b in events)
    assert by_source["purifier.fan"]["value"] == {"detail": "no answer"}
    assert "purifier.fan error" in by_source["purifier.fan"]["message"]
    assert "no answer" in by_source["purifier.fan"]["message"]
    assert events[3][1]["trial"] == 2 and events[3][1]["message"].startswith("trial 2 |")
    # our reader gives the same frames back
    got = [m.data["frames"] for m in Session(tmp_path / "s").messages("/audio/array")]
    assert all(np.array_equal(a, b) for a, b in zip(got, blocks, strict=True))


def test_the_validator_is_not_vacuous():
    log = {"timestamp": {"sec": 1, "nsec": 2}, "level": 2, "message": "m", "name": "n",
           "file": "", "line": 0}
    assert problems(log, FOXGLOVE_LOG) == []
    assert problems({**log, "level": 7}, FOXGLOVE_LOG)
    assert problems({**log, "level": "INFO"}, FOXGLOVE_LOG)
    assert problems({**log, "timestamp": {"sec": 1, "nsec": 10**9}}, FOXGLOVE_LOG)
    assert problems({k: v for k, v in log.items() if k != "file"}, FOXGLOVE_LOG)
    audio = {"timestamp": {"sec": 1, "nsec": 0}, "data": "AAAA", "format": "pcm-s16",
             "sample_rate": 8000, "number_of_channels": 1}
    assert problems(audio, FOXGLOVE_RAW_AUDIO) == []
    assert problems({**audio, "format": "pcm-s16le"}, FOXGLOVE_RAW_AUDIO)
    assert problems({**audio, "data": "not base64!"}, FOXGLOVE_RAW_AUDIO)
    assert problems({"pm2_5": "3"}, PLOTTABLE_PM)


# -- the older layout ---------------------------------------------------------------------

def v1_frames(k: int) -> np.ndarray:
    """The audio block fed in at step ``k`` of the v1 fixture (its README)."""
    return (np.arange(512).reshape(256, 2) * (k + 1) - 300).astype(np.int16)


def test_a_recording_in_the_older_layout_still_reads_and_recovers(tmp_path):
    folder = tmp_path / "v1"
    shutil.copytree(V1, folder)
    with open(folder / "recording.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert {summary.schemas[c.schema_id].name for c in summary.channels.values()
            if c.topic == "/events"} == {"aerosafe.Event"}  # it is the old layout
    assert {c.message_encoding for c in summary.channels.values()
            if c.topic.startswith("/audio/")} == {"x-aerosafe-pcm"}
    result = recover(folder)  # a finished file: only the tables are rebuilt
    assert result.torn_path is None and result.skipped == 0 and result.audio_problem is None
    s = Session(folder)
    blocks = list(s.messages("/audio/array"))
    assert [m.data["first_frame"] for m in blocks] == [0, 256, 512, 1024]
    assert [m.data["overflow"] for m in blocks] == [False, True, False, False]
    for k, m in enumerate(blocks):
        assert np.array_equal(m.data["frames"], v1_frames(k)) and m.data["samplerate"] == 8000
    flac, rate = sf.read(folder / "audio" / "trial-0000.flac", dtype="int16")
    assert rate == 8000 and np.array_equal(flac, np.concatenate([v1_frames(k) for k in range(4)]))
    pm = s.pm.sort_values(["sensor", "time"])
    assert pm[pm.sensor == "pm-01"].pm1_0.tolist() == [1.0, 11.0, 21.0, 31.0]
    assert pm[pm.sensor == "pm-00"].t.tolist() == [-2.0, -1.0, 0.0, 1.0]  # cough at step 2
    ev = s.events
    assert ev.source.tolist().count("cougher.fog") == 4 and ev.trial.isna().sum() == 1
    error = ev[ev.kind == "error"].iloc[0]
    assert (error.source, json.loads(error.value)) == ("purifier.fan", {"detail": "no answer"})
    events = [m.data for m in s.messages("/events")]
    assert [e["kind"] for e in events][:3] == ["set", "trial_start", "on"]
    assert events[-2]["level"] == LEVEL["ERROR"] and events[0]["level"] == LEVEL["INFO"]
    assert s.trials.status.tolist() == ["done"]


def test_resuming_a_session_in_the_older_layout_rewrites_it_in_foxglove_s(tmp_path):
    folder = tmp_path / "v1"
    shutil.copytree(V1, folder)
    clock = SimClock(start_ns=10**9, epoch_ns=1_700_000_100 * 10**9)
    with Recorder(folder, clock=clock, resume=True) as rec:
        rec.event("ac", "set", {"power": True})
    counts: dict[str, int] = {}
    for schema, channel, message in raw_messages(folder / "recording.mcap"):
        name, spec = expected_for(channel.topic)
        body = json.loads(message.data)
        assert schema.name == name and channel.message_encoding == "json"
        assert problems(body, json.loads(schema.data)) == [] and problems(body, spec) == []
        assert message.publish_time >= 1_700_000_000 * 10**9  # none left on the monotonic clock
        counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert counts == {"/events": 10, "/pose/cougher": 1, "/pm/pm-00": 4, "/pm/pm-01": 4,
                      "/audio/array": 4}
    s = Session(folder)
    blocks = [m.data for m in s.messages("/audio/array")]
    assert all(np.array_equal(b["frames"], v1_frames(k)) for k, b in enumerate(blocks))
    assert [b["first_frame"] for b in blocks] == [0, 256, 512, 1024]
    assert s.events.kind.tolist()[-1] == "set" and len(s.events) == 10


def test_the_viewer_shows_a_recording_in_the_older_layout(tmp_path):
    pytest.importorskip("rerun")
    from aerosafe_daq.protocol import load_protocol
    from aerosafe_daq.recording.export import plain
    from aerosafe_daq.viz.rerun_view import save_session
    from tests.conftest import PROTOCOLS

    folder = tmp_path / "v1"
    shutil.copytree(V1, folder)
    recover(folder)
    meta = json.loads((folder / "session.json").read_text())
    meta["testbed"] = plain(load_protocol(PROTOCOLS / "quickstart.yaml").testbed)  # it had none
    (folder / "session.json").write_text(json.dumps(meta))
    summary = save_session(Session(folder), tmp_path / "v1.rrd")
    assert summary.rows["/audio/array/level"] == 4  # its four x-aerosafe-pcm blocks
    assert summary.rows["/events"] == 9  # from events.parquet, rebuilt from aerosafe.Event
    assert summary.rows["/world/cougher"] == 2  # home at the start, then its recorded pose
