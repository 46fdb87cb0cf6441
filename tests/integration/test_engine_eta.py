"""The engine's ETA on the simulated clock: the plan left at the pace measured so far, never 0
while work remains, the time paused left out, and none once the run has ended or was
interrupted. A slow rover (a fake device wrapping the sim's, 10 s late at every goto) makes
the testbed slower than its plan, as a real one is."""

from __future__ import annotations

import pytest

from aerosafe_daq.orchestrator import Engine, RunStatus
from aerosafe_daq.protocol import load_protocol
from aerosafe_daq.protocol.estimate import estimate
from aerosafe_daq.recording import Recorder, Session
from tests.integration.test_engine_sim import sim_devices

LATE_S = 10.0


@pytest.fixture
def protocol(lab):
    return lab.short_protocol(baseline="4 s", record="6 s", fog="1 s")


class SlowRover:
    """A rover that arrives ``LATE_S`` (virtual) after the sim's would."""

    def __init__(self, inner, clock):
        self.inner, self.clock = inner, clock

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def goto(self, cell, heading):
        self.clock.sleep(LATE_S)
        return self.inner.goto(cell, heading)


class Watched:
    """A particle sensor that notes what the run's status says at each of its readings, and
    can act then (``at(status) -> None``)."""

    def __init__(self, inner, clock, status: RunStatus, at=None):
        self.inner, self.clock, self.status, self.at = inner, clock, status, at
        self.seen: list[tuple[float, RunStatus]] = []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def read(self):
        snap = self.status.snapshot()
        self.seen.append((self.clock.now_s, snap))
        if self.at is not None:
            self.at(snap)
        return self.inner.read()


def _engine(plan, tmp_path, at=None, **options):
    world, devices = sim_devices(plan, resolution_m=0.3)
    devices["cougher.rover"] = SlowRover(devices["cougher.rover"], world.clock)
    status = RunStatus()
    watched = Watched(devices["sensors.pm-11"], world.clock, status, at)
    devices["sensors.pm-11"] = watched
    recorder = Recorder(tmp_path / "s", clock=world.clock)
    engine = Engine(plan, devices, world.clock, recorder, world=world, status=status, **options)
    return engine, recorder, watched


def test_the_eta_is_the_plan_left_at_the_pace_so_far_and_never_zero_before_the_end(
        protocol, tmp_path):
    plan = load_protocol(protocol)
    planned = estimate(plan).trials
    engine, recorder, watched = _engine(plan, tmp_path)
    began = engine.clock.now_s
    with recorder:
        engine.run()
    running = [(now, s) for now, s in watched.seen if s.phase not in ("done", "setup")]
    assert running and all(s.eta_s is not None and s.eta_s >= 1.0 for _, s in running)
    # a reading in the last trial's baseline: two trials done, each rover drive 10 s late
    now, snap = [(now, s) for now, s in running if s.trial == 2 and s.phase == "baseline"][2]
    last = planned[2]
    into = now - (snap.phase_ends_s - last.baseline_s)  # seconds of its baseline done
    done_plan = planned[0].max_s + planned[1].max_s + last.travel_s + into
    left_plan = last.max_s - last.travel_s - into
    pace = (now - began) / done_plan
    assert pace > 1.5  # the late rover shows in the pace
    assert snap.eta_s == pytest.approx(left_plan * pace, abs=0.01)
    assert snap.eta_s > left_plan + 5  # the plan alone says less than the run will take
    assert engine.status.phase == "done" and engine.status.eta_s is None


def test_a_pause_is_left_out_of_the_pace(protocol, tmp_path):
    plan = load_protocol(protocol)
    paused = []

    def at(snap):
        if snap.trial == 1 and snap.phase == "record" and not paused:
            paused.append(len(watched.seen) - 1)
            engine.request_pause()

    def ask(reason):
        engine.clock.sleep(120.0)  # the operator takes two minutes to answer
        return "resume"

    engine, recorder, watched = _engine(plan, tmp_path, at, ask=ask)
    with recorder:
        engine.run()
    (at_pause_s, before), (after_s, after) = watched.seen[paused[0]:paused[0] + 2]
    assert after_s - at_pause_s > 120  # the next reading came after the pause
    assert after.phase == "record"
    # a second of record later, the ETA is a few seconds less (not 120 s of pause slower)
    assert before.eta_s - 5 < after.eta_s < before.eta_s
    assert Session(tmp_path / "s").trials["status"].tolist() == ["done"] * 3


def test_an_interrupted_run_ends_interrupted_with_no_eta_and_a_plain_note(protocol, tmp_path):
    plan = load_protocol(protocol)

    def at(snap):
        if snap.trial == 1 and snap.phase == "record":
            raise KeyboardInterrupt

    engine, recorder, _ = _engine(plan, tmp_path, at)
    with recorder, pytest.raises(KeyboardInterrupt):
        engine.run()
    assert engine.status.phase == "interrupted" and engine.status.eta_s is None
    trials = Session(tmp_path / "s").trials.sort_values("trial")
    assert trials["status"].tolist() == ["done", "interrupted"]
    assert trials["note"].iloc[1] == "interrupted by Ctrl-C"  # no exception class names
