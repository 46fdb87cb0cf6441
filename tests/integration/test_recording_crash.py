"""A recorder killed with SIGKILL mid-trial loses at most its last second, and recover() brings
back a finished, indexed MCAP and the Parquet tables from what reached the disk."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pyarrow as pa
import pyarrow.parquet as pq
from mcap.reader import make_reader

from aerosafe_daq.devices.base import PM_FIELDS
from aerosafe_daq.recording import Session, recover
from tests.conftest import REPO

COUGH_TICK = 10
# The child records 1 Hz samples of 9 sensors on a virtual clock (log_time = session epoch of
# virtual time) but paces them at 20 Hz of wall time, so the recorder's wall-time flush cadence
# is what decides what survives. It prints each tick's wall time once its samples are queued.
CHILD = textwrap.dedent(f"""
    import sys, time
    from aerosafe_daq.clock import SimClock
    from aerosafe_daq.devices.base import PmSample
    from aerosafe_daq.protocol.plan import (AcState, CoughSequence, PurifierState,
                                            SettleRule, Trial)
    from aerosafe_daq.recording import Recorder

    clock = SimClock(start_ns=0, epoch_ns=1_700_000_000 * 10**9)
    trial = Trial(index=0, entry=0, repeat=0, cough_cell=(1, 1), orientation="north",
                  ac=AcState(False), purifier=PurifierState(False),
                  cough=CoughSequence(1, 10.0, 1.0, 2.0), baseline_s=5.0, record_s=600.0,
                  settle=SettleRule("none"))
    rec = Recorder(sys.argv[1], clock=clock, meta={{"seed": 1}})
    rec.begin_trial(trial)
    print("ready", flush=True)
    start = time.monotonic()
    for k in range(100_000):
        if k == {COUGH_TICK}:
            rec.mark_cough()
        for i in range(9):
            rec.pm(f"pm-{{i}}", PmSample(float(k), float(i), 2, 3, 4, 5, 6, 7, 8, 0.5,
                                         host_ns=clock.monotonic_ns()))
        print(k, time.time_ns(), flush=True)
        clock.advance(1.0)
        time.sleep(max(0.0, start + (k + 1) * 0.05 - time.monotonic()))
""")


def test_kill_during_trial_loses_at_most_one_second(tmp_path):
    folder = tmp_path / "session"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(folder)], stdout=subprocess.PIPE,
                            text=True, env=env, cwd=REPO)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(3.0)
        kill_wall_ns = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == -signal.SIGKILL
    # the kill may cut the child's last line short: keep whole "index wall_ns" lines only
    queued = dict(tuple(map(int, fields)) for fields in
                  (line.split() for line in proc.stdout.read().splitlines()) if len(fields) == 2)
    proc.stdout.close()
    must_survive = {k for k, wall in queued.items() if wall < kill_wall_ns - 10**9}
    assert len(must_survive) > 20

    path = folder / "recording.mcap"
    torn_size = path.stat().st_size
    assert torn_size > 0
    summary = recover(folder)
    assert (folder / "recording.mcap.torn").stat().st_size == torn_size

    pm = pq.read_table(folder / "pm.parquet")
    assert pm.schema.names == ["session", "trial", "sensor", "time", "t", *PM_FIELDS]
    assert pm.schema.field("time").type == pa.timestamp("ns", tz="UTC")
    assert pm.schema.field("trial").type == pa.int64()
    assert pm.schema.field("t").type == pa.float64()
    frame = pm.to_pandas()
    keys = list(zip(frame.sensor, frame.pm1_0.astype(int), strict=True))
    assert len(keys) == len(set(keys)), "a sample was duplicated"
    got_ticks = {k for _, k in keys}
    assert got_ticks <= set(queued)
    missing = {(f"pm-{i}", k) for k in must_survive for i in range(9)} - set(keys)
    assert not missing, f"lost samples older than 1 s before the kill: {sorted(missing)[:5]}"
    assert (frame.t == frame.pm1_0 - COUGH_TICK).all()
    assert (frame.pm2_5 == frame.sensor.str[3:].astype(float)).all()

    with open(path, "rb") as f:
        reader = make_reader(f)
        stats = reader.get_summary().statistics
        assert stats.message_count == summary.total == len(keys) + 2  # trial start + cough
        counts = {reader.get_summary().channels[c].topic: n
                  for c, n in stats.channel_message_counts.items()}
        assert counts == summary.messages
        assert sum(1 for _ in reader.iter_messages(topics=["/pm/pm-3"])) == len(got_ticks)
    assert Session(folder).trials.status.tolist() == ["torn"]
    lost_ticks = len(queued) - len(got_ticks)
    print(f"\nqueued {len(queued)} ticks, recovered {len(got_ticks)}, lost {lost_ticks} "
          f"({lost_ticks * 0.05:.2f} s of wall time); torn file {torn_size} B")
