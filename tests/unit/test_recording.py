"""The recorder, its Parquet export, salvage and the session readers, in-process and fast."""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from mcap.reader import make_reader

from aerosafe_daq.clock import SimClock
from aerosafe_daq.devices.base import PM_FIELDS, AudioBlock, PmSample, Pose
from aerosafe_daq.errors import AerosafeError
from aerosafe_daq.protocol.loader import load_profile
from aerosafe_daq.protocol.plan import AcState, CoughSequence, PurifierState, SettleRule, Trial
from aerosafe_daq.recording import (
    SESSION_KEYS,
    Dataset,
    Recorder,
    RecordingError,
    SalvageError,
    Session,
    SessionError,
    recover,
)
from aerosafe_daq.recording import export as export_module
from tests.conftest import PROTOCOLS

TS = pa.timestamp("ns", tz="UTC")
PM_COLUMNS = [("session", pa.string()), ("trial", pa.int64()), ("sensor", pa.string()),
              ("time", TS), ("t", pa.float64()), *((k, pa.float64()) for k in PM_FIELDS)]
EVENT_COLUMNS = [("time", TS), ("trial", pa.int64()), ("source", pa.string()),
                 ("kind", pa.string()), ("value", pa.string())]
TRIAL_CONDITIONS = ["cough_row", "cough_col", "orientation", "ac_power", "ac_fan",
                    "purifier_row", "purifier_col", "purifier_fan", "cough_count", "repeat",
                    "status", "start", "cough_time", "end"]
SENSORS = [f"pm-{r}{c}" for r in range(3) for c in range(3)]


def make_trial(index: int = 0, purifier: bool = True, ac: bool = False) -> Trial:
    return Trial(index=index, entry=0, repeat=index, cough_cell=(1, 2), orientation="north",
                 ac=AcState(ac, "high" if ac else None),
                 purifier=PurifierState(purifier, (0, 2) if purifier else None,
                                        fan=3 if purifier else None),
                 cough=CoughSequence(1, 10.0, 1.0, 2.0), baseline_s=5.0, record_s=20.0,
                 settle=SettleRule("none"))


def sample(k: float, clock: SimClock, sensor: int = 0) -> PmSample:
    values = [k, sensor, *range(2, 10)]
    return PmSample.from_values(tuple(float(v) for v in values), clock.monotonic_ns())


def record_trial(rec: Recorder, clock: SimClock, trial: Trial, seconds: int = 12,
                 cough_at: int = 5) -> None:
    rec.begin_trial(trial)
    for k in range(seconds):
        if k == cough_at:
            rec.mark_cough()
        for i, sensor in enumerate(SENSORS):
            assert rec.pm(sensor, sample(k, clock, i))
        clock.advance(1.0)
    rec.end_trial(trial.index)


@pytest.fixture
def clock() -> SimClock:
    return SimClock(start_ns=10**9, epoch_ns=1_700_000_000 * 10**9)


def test_tables_have_the_documented_columns_and_dtypes(tmp_path, clock):
    with Recorder(tmp_path / "s", clock=clock) as rec:
        record_trial(rec, clock, make_trial(0))
        assert (tmp_path / "s" / "pm.parquet").is_file()  # exported at the trial's end
    folder = tmp_path / "s"
    pm = pq.read_schema(folder / "pm.parquet")
    assert [(f.name, f.type) for f in pm] == PM_COLUMNS
    events = pq.read_schema(folder / "events.parquet")
    assert [(f.name, f.type) for f in events] == EVENT_COLUMNS
    trials = pq.read_schema(folder / "trials.parquet")
    assert set(TRIAL_CONDITIONS) <= set(trials.names)
    for name in ("start", "cough_time", "end"):
        assert trials.field(name).type == TS
    table = pq.read_table(folder / "pm.parquet").to_pandas()
    assert len(table) == 12 * 9
    first = table[table.pm1_0 == 0.0]
    assert first.t.tolist() == [-5.0] * 9  # baseline is before the first cough
    assert table[table.pm1_0 == 5.0].t.tolist() == [0.0] * 9
    row = pq.read_table(folder / "trials.parquet").to_pylist()[0]
    assert (row["cough_row"], row["cough_col"], row["purifier_row"], row["purifier_col"]) \
        == (1, 2, 0, 2)
    assert row["ac_power"] is False and row["ac_fan"] is None and row["purifier_fan"] == 3
    assert row["status"] == "done" and row["cough_count"] == 1


def test_purifier_off_gives_null_cell_and_live_conditions_override(tmp_path, clock):
    with Recorder(tmp_path / "s", clock=clock) as rec:
        record_trial(rec, clock, make_trial(0, purifier=False, ac=True))
        rec.begin_trial(make_trial(1))
        rec.end_trial(1, "aborted", conditions={"purifier_row": 2, "purifier_col": 1})
    rows = Session(tmp_path / "s").trials
    assert rows.purifier_row.isna()[0] and rows.purifier_col.isna()[0]
    assert rows.ac_fan[0] == "high"
    assert (rows.purifier_row[1], rows.purifier_col[1], rows.status[1]) == (2, 1, "aborted")


def test_parquet_write_is_atomic_and_leaves_no_temp_file(tmp_path, monkeypatch):
    path = tmp_path / "pm.parquet"
    pq.write_table(pa.table({"old": [1, 2, 3]}), path)
    seen = {}
    real_replace = os.replace

    def replace(src, dst):
        # at the moment of the rename the new file is whole and the old one still in place
        seen["tmp"] = Path(src).name
        seen["new_rows"] = pq.read_table(src).num_rows
        seen["old_cols"] = pq.read_schema(dst).names
        real_replace(src, dst)

    monkeypatch.setattr(export_module.os, "replace", replace)
    export_module.write_table_atomic(pa.table({"new": list(range(5000))}), path)
    assert seen == {"tmp": ".pm.parquet.tmp", "new_rows": 5000, "old_cols": ["old"]}
    assert pq.read_table(path).column_names == ["new"]
    assert [p.name for p in tmp_path.iterdir()] == ["pm.parquet"]

    def broken(table, where, **kw):
        Path(where).write_bytes(b"PAR1 half a file")
        raise OSError("disk full")

    monkeypatch.setattr(export_module.pq, "write_table", broken)
    with pytest.raises(OSError):
        export_module.write_table_atomic(pa.table({"x": [1]}), path)
    assert pq.read_table(path).column_names == ["new"]  # the old table survives whole
    assert [p.name for p in tmp_path.iterdir()] == ["pm.parquet"]


def test_full_queue_drops_and_counts_without_blocking_the_producer(tmp_path, clock):
    rec = Recorder(tmp_path / "s", clock=clock, queue_size=8)
    release = threading.Event()
    real_handle = rec._handle

    def stalled(item):
        release.wait(10)  # a disk that stopped answering
        real_handle(item)

    rec._handle = stalled
    rec.begin_trial(make_trial(0))  # the control call gets in; the writer now stalls on it
    started = time.perf_counter()
    accepted = sum(rec.pm("pm-00", sample(k, clock)) for k in range(500))
    elapsed = time.perf_counter() - started
    assert elapsed < 0.5, f"producer blocked for {elapsed:.3f} s"
    assert accepted in (7, 8) and rec.dropped == 500 - accepted
    release.set()
    rec.end_trial(0)
    rec.finish()
    s = Session(tmp_path / "s")
    drops = s.events[s.events.kind == "dropped"]
    assert json.loads(drops.value.iloc[-1])["total"] == 500 - accepted
    assert len(s.pm) == accepted
    assert s.meta["recording"]["dropped"] == 500 - accepted


def test_a_failing_write_is_counted_and_the_writer_goes_on(tmp_path, clock):
    rec = Recorder(tmp_path / "s", clock=clock)
    real_add = rec._mcap.add_message
    calls = {"n": 0}

    def flaky(*args, **kw):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError("I/O error")
        return real_add(*args, **kw)

    rec._mcap.add_message = flaky
    for k in range(5):
        rec.pm("pm-00", sample(k, clock))
    rec.finish()
    assert rec.errors == 1 and "I/O error" in rec.last_error
    assert len(list(Session(tmp_path / "s").messages("/pm/pm-00"))) == 4


def test_audio_blocks_round_trip_bit_exact(tmp_path, clock):
    rng = np.random.default_rng(7)
    blocks = [rng.integers(-32768, 32768, size=(1024, 4), dtype=np.int16) for _ in range(5)]
    blocks[0][0] = [-32768, 32767, 0, -1]
    with Recorder(tmp_path / "s", clock=clock) as rec:
        for k, frames in enumerate(blocks):
            rec.audio("array", AudioBlock(frames, clock.monotonic_ns(), k * 1024,
                                          overflow=k == 3), 16000)
            clock.advance(0.064)
        rec.audio("mono", AudioBlock(blocks[1][:, 0], clock.monotonic_ns(), 0), 8000)
    got = list(Session(tmp_path / "s").messages("/audio/array"))
    assert len(got) == 5
    for k, (msg, frames) in enumerate(zip(got, blocks, strict=True)):
        assert msg.data["frames"].dtype == np.int16
        assert np.array_equal(msg.data["frames"], frames)
        assert (msg.data["first_frame"], msg.data["overflow"]) == (k * 1024, k == 3)
        assert msg.data["samplerate"] == 16000
        assert msg.publish_time == clock.epoch_ns + msg.data["adc_ns"] == msg.log_time
    mono = next(Session(tmp_path / "s").messages("/audio/mono")).data["frames"]
    assert mono.shape == (1024, 1) and np.array_equal(mono[:, 0], blocks[1][:, 0])
    with open(tmp_path / "s" / "recording.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert {c.compression for c in summary.chunk_indexes} == {"lz4"}


def test_events_and_poses_round_trip(tmp_path, clock):
    values = [{"on": True}, [1, 2.5], "cell 2,1", None, 3]
    with Recorder(tmp_path / "s", clock=clock) as rec:
        rec.begin_trial(make_trial(0))
        for k, value in enumerate(values):
            rec.event("cougher.fog", f"kind{k}", value)
            clock.advance(0.5)
        rec.pose("cougher", Pose((1, 2), "north", moving=True, x_m=0.5))
        rec.end_trial(0)
        rec.event("ac", "set", {"power": False})  # between trials
    s = Session(tmp_path / "s")
    mine = s.events[s.events.source == "cougher.fog"]
    assert [json.loads(v) for v in mine.value] == values
    assert mine.trial.tolist() == [0] * 5
    outside = s.events[s.events.source == "ac"]
    assert outside.trial.isna().all()
    msgs = [m.data for m in s.messages("/events") if m.data["source"] == "cougher.fog"]
    assert [m["value"] for m in msgs] == values
    message = next(s.messages("/pose/cougher"))
    pose = message.data
    assert pose["cell"] == [1, 2] and pose["moving"] is True and pose["x_m"] == 0.5
    # also a Foxglove PoseInFrame, so the rovers show in its 3D panel
    assert pose["frame_id"] == "testbed" and pose["pose"]["position"]["x"] == 0.5
    stamp = pose["timestamp"]
    assert stamp["sec"] * 1_000_000_000 + stamp["nsec"] == message.log_time
    q = pose["pose"]["orientation"]
    assert abs(q["z"] ** 2 + q["w"] ** 2 - 1) < 1e-12
    times = [m.log_time for m in s.messages("/events")]
    assert times == sorted(times) and s.events.time.is_monotonic_increasing


def test_log_and_publish_time_are_epoch_and_the_monotonic_stamp_stays_in_the_message(
        tmp_path, clock):
    with Recorder(tmp_path / "s", clock=clock) as rec:
        rec.pm("pm-00", sample(0, clock), device_ns=42)  # a device stamp on the session clock
        rec.pm("pm-01", sample(0, clock))
    s = Session(tmp_path / "s")
    a, b = next(s.messages("/pm/pm-00")), next(s.messages("/pm/pm-01"))
    # the clock's epoch is 1_700_000_000 s at monotonic 0; the samples were taken at 1 s
    assert a.log_time == 1_700_000_001 * 10**9 and a.publish_time == 1_700_000_000 * 10**9 + 42
    assert b.publish_time == b.log_time == 1_700_000_001 * 10**9 and b.data["host_ns"] == 10**9


def test_session_and_dataset_readers(tmp_path, clock):
    for name, trials in (("a", 1), ("b", 2)):
        with Recorder(tmp_path / name, clock=clock) as rec:
            for i in range(trials):
                record_trial(rec, clock, make_trial(i), seconds=3)
    s = Session(tmp_path / "b")
    assert s.id == "b" and list(s.trials.trial) == [0, 1] and len(s.pm) == 2 * 3 * 9
    assert str(s.pm.time.dtype) == "datetime64[ns, UTC]"
    ds = Dataset([tmp_path / "a", tmp_path / "b"])
    assert len(ds) == 2 and len(ds.pm) == 9 * 9
    assert ds.pm.groupby("session").size().to_dict() == {"a": 27, "b": 54}
    assert ds.trials[["session", "trial"]].values.tolist() == [["a", 0], ["b", 0], ["b", 1]]
    assert ds.events.columns[0] == "session" and set(ds.events.session) == {"a", "b"}
    with pytest.raises(SessionError, match="twice"):
        Dataset([tmp_path / "a", tmp_path / "a"])
    (tmp_path / "c").mkdir()
    with pytest.raises(SessionError, match="recover"):
        _ = Session(tmp_path / "c").pm


def test_recorder_refuses_to_overwrite_a_recording(tmp_path, clock):
    Recorder(tmp_path / "s", clock=clock).finish()
    with pytest.raises(RecordingError, match="already exists"):
        Recorder(tmp_path / "s", clock=clock)


@pytest.mark.parametrize("content", [b"", b"definitely not an mcap file\n" * 40,
                                     b"\x89MCA"], ids=["empty", "text", "a-torn-magic"])
def test_recover_a_file_that_is_not_a_recording_says_so_in_one_line(tmp_path, content):
    (tmp_path / "recording.mcap").write_bytes(content)
    with pytest.raises(SalvageError) as info:
        recover(tmp_path)
    message = str(info.value)
    assert isinstance(info.value, AerosafeError) and "\n" not in message
    assert str(tmp_path / "recording.mcap") in message
    assert (tmp_path / "recording.mcap").read_bytes() == content  # never touched


def test_recover_in_process_tear_keeps_complete_chunks(tmp_path, clock):
    rec = Recorder(tmp_path / "s", clock=clock)
    rec.begin_trial(make_trial(0))
    for k in range(4):
        rec.pm("pm-00", sample(k, clock))
        clock.advance(1)
    rec.export()  # flushes: one complete chunk on disk
    flushed = (tmp_path / "s" / "recording.mcap").stat().st_size
    rec.finish()
    torn = (tmp_path / "s" / "recording.mcap").read_bytes()[:flushed + 30]
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "recording.mcap").write_bytes(torn)
    summary = recover(tmp_path / "t")
    assert summary.messages == {"/events": 1, "/pm/pm-00": 4} and summary.tear
    assert (tmp_path / "t" / "recording.mcap.torn").read_bytes() == torn
    s = Session(tmp_path / "t")
    assert len(list(s.messages())) == 5 and s.trials.status.tolist() == ["torn"]
    assert s.meta["recovered"]["messages"] == 5
    again = recover(tmp_path / "t")  # a finished file is left alone
    assert again.torn_path is None and again.total == 5


def test_session_json_has_documented_keys_and_no_secrets(tmp_path, clock, monkeypatch):
    monkeypatch.setenv("VESYNC_PASSWORD", "hunter2-from-env")
    profile = load_profile(PROTOCOLS / "devices" / "lab.yaml")
    extra = {"vesync": {"driver": "vesync", "email": "me@example.org", "password": "hunter2",
                        "token": "abc123", "password_env": "VESYNC_PASSWORD",
                        "note": "hunter2-from-env"}}
    meta = {"protocol": {"name": "grid-sweep"}, "protocol_hash": "sha256:00", "seed": 7,
            "operator": "kim", "testbed": {"name": "sim"}, "device_profile": profile,
            "sensors": {"pm-00": {"serial": "ABC", "firmware": "2.2"}}, "extra": extra}
    with Recorder(tmp_path / "s", clock=clock, meta=meta) as rec:
        record_trial(rec, clock, make_trial(3), seconds=2)
    text = (tmp_path / "s" / "session.json").read_text()
    data = json.loads(text)
    assert list(data)[:len(SESSION_KEYS)] == list(SESSION_KEYS)
    for secret in ("hunter2", "abc123", "me@example.org"):
        assert secret not in text
    assert data["extra"]["vesync"]["password_env"] == "VESYNC_PASSWORD"
    assert data["device_profile"]["purifier"]["fan"]["driver"] == "vesync"
    assert data["order"] == [3] and data["seed"] == 7 and data["end"] and data["start"]
    assert data["software"]["mcap"] and data["software"]["python"]
    assert [p.name for p in (tmp_path / "s").iterdir() if p.name.startswith(".")] == []


def test_recover_command_says_what_is_wrong_in_one_line(tmp_path):
    from typer.testing import CliRunner

    from aerosafe_daq.cli import app

    (tmp_path / "recording.mcap").write_bytes(b"not an mcap at all")
    result = CliRunner().invoke(app, ["recover", str(tmp_path)])
    assert result.exit_code == 2
    assert len(result.output.strip().splitlines()) == 1
    assert "recording.mcap" in result.output
