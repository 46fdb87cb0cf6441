"""``aerosafe run`` in real time, on the real drivers, against byte-level emulators of every
device (:mod:`tests.emulated_lab`): SPS30s on ptys fed by a sim World, an LCUS board, two rover
agents, the local VeSync cloud.

The engine runs as a child process, unattended; what the session folder says is compared
with what the emulators actually received. Times: the board stamps each frame with the host's
``monotonic_ns`` at arrival, mapped to the session epoch with ``session.json``'s
``clock.epoch_minus_monotonic_ns`` (both processes read the same CLOCK_MONOTONIC).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("sensirion_uart_sps30")
pytest.importorskip("pyvesync")

from aerosafe_daq.clock import RealClock  # noqa: E402
from aerosafe_daq.protocol import load_testbed  # noqa: E402
from aerosafe_daq.recording import Session  # noqa: E402
from aerosafe_daq.sim.world import World  # noqa: E402
from tests.emulated_lab import (  # noqa: E402
    CHANNEL_OF_ROLE,
    REPO,
    TESTBED,
    EmulatedLab,
    engine_command,
    epoch_offset_ns,
    relay_edges,
    run_engine,
    sample_spacing_s,
    write_protocol,
)

SENSORS = ["pm-01", "pm-11", "pm-21"]
"""A column of the grid through the cough cell [1, 1]."""
EDGE_LIMIT_MS = 50.0
"""The target for a relay frame's arrival after its scheduled time (benchmarks/bench_realtime.py
holds it); here it is reported, and only an edge a whole sample period off fails."""
EDGE_BROKEN_MS = 1000.0
SPACING_S, SPACING_TOLERANCE_S = 1.0, 0.1
EDGES_PER_COUGH = [("cougher.fog", True), ("cougher.fog", False),
                   ("cougher.compressor", True), ("cougher.compressor", False)]


@pytest.fixture(autouse=True)
def no_threads_left():
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 2.0
    while (left := [t.name for t in threading.enumerate() if t not in before
                    and t.is_alive()]) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not left, f"threads still running after the test: {left}"


@pytest.fixture
def world():
    return World(load_testbed(TESTBED), resolution_m=0.2, clock=RealClock())


def _ran(result: subprocess.CompletedProcess) -> str:
    return f"exit {result.returncode}\nstdout:\n{result.stdout}\nstderr:\n{result.stderr}"


def _statuses(session: Session) -> dict[int, str]:
    trials = session.trials
    return dict(zip(trials.trial.astype(int), trials.status, strict=True))


def _events(session: Session, source: str | None = None, kind: str | None = None):
    events = session.events
    if source is not None:
        events = events[events.source == source]
    if kind is not None:
        events = events[events.kind == kind]
    return events


# -- the emulated lab itself ---------------------------------------------------------------------
def test_emulated_lab_answers_devices_check_and_leaves_nothing_behind(tmp_path):
    fds_before = len(os.listdir("/proc/self/fd"))
    with EmulatedLab(tmp_path, sensors=2, mic=True) as lab:
        result = subprocess.run(
            [sys.executable, "-m", "aerosafe_daq", "devices", "check", str(lab.profile_path),
             "--testbed", str(TESTBED), "--json", "--actuate"],
            env=lab.env, cwd=REPO, capture_output=True, text=True, timeout=60, check=False)
        assert result.returncode == 0, _ran(result)
        checked = {d["role"]: d for d in json.loads(result.stdout)["devices"]}
        log = lab.relay_log()
        links = [Path(e.port) for e in lab.sensors.values()]
    assert {r for r, d in checked.items() if d["driver"] != "sim"} == {
        "sensors.pm-00", "sensors.pm-01", "cougher.rover", "cougher.fog",
        "cougher.compressor", "purifier.rover", "purifier.fan", "microphone"}
    assert checked["sensors.pm-00"]["detail"]["serial"] == "EMUPM-00"
    assert checked["purifier.fan"]["detail"]["product"] == "Levoit Core200S"
    assert checked["microphone"]["detail"]["product"] == "fakemic"
    assert [(ch, on) for _, ch, on in log if on] == [(1, True), (2, True)]  # one pulse each
    assert not any(link.is_symlink() for link in links)
    assert len(os.listdir("/proc/self/fd")) == fds_before, "a pty or socket was left open"


# -- a whole run ---------------------------------------------------------------------------------
def test_realtime_run_samples_at_1_hz_and_switches_relays_on_schedule(tmp_path, world, timing):
    protocol = write_protocol(tmp_path / "realtime.yaml", trials=2)
    with EmulatedLab(tmp_path / "lab", sensors=SENSORS, world=world) as lab:
        result = run_engine(protocol, lab, tmp_path / "session")
        log = lab.relay_log()
        relays_after = lab.relays_on()
    assert result.returncode == 0, _ran(result)
    session = Session(tmp_path / "session")

    trials = session.trials
    assert list(trials.trial) == [0, 1] and list(trials.status) == ["done", "done"], \
        trials.to_string()

    # every emulated sensor, every trial: 1 Hz from the baseline to the end of the record
    pm = session.pm
    for sensor, gaps in sample_spacing_s(session, SENSORS).items():
        assert len(gaps) >= 2 * 8, f"{sensor}: {len(gaps) + 2} samples in 2 trials"
        off = gaps[np.abs(gaps - SPACING_S) > SPACING_TOLERANCE_S]
        assert not off.size, f"{sensor}: gaps of {off} s between samples"
    for trial in trials.itertuples():
        cough_s = trial.cough_time.value / 1e9
        for sensor in SENSORS:
            seen = pm[(pm.trial == trial.trial) & (pm.sensor == sensor)].time
            first, last = seen.min().value / 1e9, seen.max().value / 1e9
            assert first <= cough_s - 4.0 + 1.1 and last >= cough_s + 6.0 - 1.1, \
                f"trial {trial.trial} {sensor}: samples from {first - cough_s:+.1f} s to " \
                f"{last - cough_s:+.1f} s around the first cough"
    # the cough reached the sensors: trial 0 coughs north from [1, 1], towards pm-21
    faced = pm[(pm.sensor == "pm-21") & (pm.trial == 0)]
    assert faced[faced.t > 0].pm2_5.max() > 3 * faced[faced.t < -1].pm2_5.median()

    # the board received exactly the schedule's frames, each within 50 ms of its time
    edges, unclaimed = relay_edges(session, log)
    assert [(e.trial, e.role, e.on) for e in edges] == [
        (trial, role, on) for trial in (0, 1) for _ in range(2) for role, on in EDGES_PER_COUGH]
    timing("relay frame vs its schedule, worst", max(abs(e.error_ms) for e in edges),
           EDGE_LIMIT_MS, EDGE_BROKEN_MS)
    for trial in (0, 1):
        span = [e.scheduled_ns for e in edges if e.trial == trial]
        inside = [f for f in unclaimed if min(span) - 500_000_000 <= f[0] <= max(span)]
        assert not inside, f"trial {trial}: frames outside the schedule: {inside}"
    assert not [f for f in unclaimed if f[2]], f"an on frame the engine did not record: " \
        f"{[f for f in unclaimed if f[2]]}"
    assert relays_after == {1: False, 2: False}

    # cough 1 of each trial is t = 0 of its samples, at the valve's scheduled time
    first_valve = [e for e in edges if e.role == "cougher.compressor" and e.on][::2]
    for trial, edge in zip(trials.itertuples(), first_valve, strict=True):
        timing("cough t = 0 vs the valve's schedule", abs(trial.cough_time.value
                                                           - edge.scheduled_ns) / 1e6,
               EDGE_LIMIT_MS, EDGE_BROKEN_MS)


# -- faults --------------------------------------------------------------------------------------
def test_sensor_unplugged_mid_run_pauses_and_unattended_run_stops_with_relays_off(tmp_path,
                                                                                    world):
    protocol = write_protocol(tmp_path / "unplug.yaml", trials=2, baseline="2 s", record="4 s",
                              count=1)
    with EmulatedLab(tmp_path / "lab", sensors=SENSORS, world=world,
                     silent_limit="2 s") as lab:
        engine = subprocess.Popen(engine_command(protocol, lab, tmp_path / "session"),
                                  env=lab.env, cwd=REPO, stdin=subprocess.DEVNULL,
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            deadline = time.monotonic() + 30
            while not any(on for _, _, on in lab.relay_log()) and engine.poll() is None:
                assert time.monotonic() < deadline, "no fog relay within 30 s"
                time.sleep(0.01)
            unplugged_ns = time.monotonic_ns()
            lab.unplug_sensor("pm-21")
            output, _ = engine.communicate(timeout=60)
        finally:
            if engine.poll() is None:
                engine.kill()
                engine.wait()
        relays_after, log = lab.relays_on(), lab.relay_log()
    assert engine.returncode != 0, output
    session = Session(tmp_path / "session")
    assert _statuses(session) == {0: "aborted"}, session.trials.to_string()
    note = session.trials.note.iloc[0] or ""
    assert "pm-21" in note and "silent" in note, note
    interlock = _events(session, "engine", "interlock")
    assert len(interlock) == 1 and "pm-21" in interlock.value.iloc[0]
    # no relay left on, on the board and by the engine's account
    assert relays_after == {1: False, 2: False}
    assert log[-1][2] is False and all(ch in (1, 2) for _, ch, _ in log)
    # everything before the unplug is kept, the sensor's own readings included
    unplugged = unplugged_ns + epoch_offset_ns(session)
    pm = session.pm
    before = pm[pm.time.astype("int64") < unplugged]
    assert set(SENSORS) <= set(before.sensor) and (before.sensor == "pm-21").sum() >= 2
    assert not (pm[pm.sensor == "pm-21"].time.astype("int64") > unplugged + 1_000_000_000).any()


def test_rover_that_never_arrives_aborts_its_trial_and_the_run_goes_on(tmp_path, world):
    protocol = write_protocol(tmp_path / "stuck.yaml", trials=2, baseline="1 s", record="2 s",
                              count=1)
    with EmulatedLab(tmp_path / "lab", sensors=SENSORS, world=world,
                     rover_timeout="1 s") as lab:
        lab.rover_stuck("cougher", gotos=1)
        result = run_engine(protocol, lab, tmp_path / "session")
        relays_after = lab.relays_on()
    session = Session(tmp_path / "session")
    assert _statuses(session) == {0: "aborted", 1: "done"}, _ran(result)
    errors = _events(session, "cougher.rover", "error")
    assert list(errors.trial) == [0] and "not there within 1 s" in errors.value.iloc[0]
    assert list(_events(session, "engine", "aborted").trial) == [0]
    relays = _events(session)[_events(session).source.isin(list(CHANNEL_OF_ROLE))]
    assert set(relays.trial) == {1}, "the aborted trial switched a relay"
    assert relays_after == {1: False, 2: False}


def test_cloud_error_setting_the_purifier_aborts_its_trial_and_the_run_goes_on(tmp_path, world):
    protocol = write_protocol(tmp_path / "cloud.yaml", trials=2, baseline="1 s", record="2 s",
                              count=1)
    with EmulatedLab(tmp_path / "lab", sensors=SENSORS, world=world) as lab:
        lab.cloud_error(count=1, status=400)
        result = run_engine(protocol, lab, tmp_path / "session")
        commands = lab.cloud.commands(lab.purifier_cid)
    session = Session(tmp_path / "session")
    assert _statuses(session) == {0: "aborted", 1: "done"}, _ran(result)
    errors = _events(session, "purifier.fan", "error")
    assert list(errors.trial) == [0] and "400" in errors.value.iloc[0]
    assert list(_events(session, "engine", "aborted").trial) == [0]
    assert [c.method for c in commands] == ["setSwitch"]  # trial 1's "off", accepted
