"""The engine's interlocks and settle phase on the simulated clock, as a user sees them: each
trial's status in trials.parquet and the ledger, the events with their trial numbers, what the
live status shows (phase, its end, the trial's description), the progress line's "(k/N)", the
ETA with every pause left out, and the settle rule's edges (a sensor exactly ``within`` away
counts as settled; the phase ends at its timeout, no reading taken past it).

Every expected value comes from the protocols written here: their durations and timeouts and
the sim clock's exact times. One fake particle sensor (wrapping the sim's) stands for the
room, reading a constant before the fog and the constant plus ``offset`` from then on."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from aerosafe_daq.orchestrator import Engine, EngineError, RunStatus, RunTerminated
from aerosafe_daq.orchestrator.ledger import Ledger, read_ledger
from aerosafe_daq.protocol import load_protocol
from aerosafe_daq.recording import Recorder, Session
from tests.integration.test_engine_sim import RelayOnANode, sim_devices

BASELINE_S, FOG_S, RECORD_S = 3.0, 1.0, 4.0
ROOM_UG_M3 = 5.0
CELLS = [([1, 1], "N"), ([0, 1], "E"), ([2, 1], "S")]


def _protocol(lab, settle: str = "{until: none}"):
    lab.short_protocol(baseline="1 s", record="1 s", fog="1 s")  # writes devices/fast.yaml
    trials = "\n".join(f"  - trial: {{cough_cell: {cell}, orientation: {heading}}}"
                       for cell, heading in CELLS)
    return load_protocol(lab.write("interlocks.yaml", f"""
name: interlocks
testbed: testbeds/chamber-3x3.yaml
devices: devices/fast.yaml
defaults:
  baseline: {BASELINE_S:g} s
  record: {RECORD_S:g} s
  settle: {settle}
  cough: {{count: 1, duration: 0.5 s, fog: {FOG_S:g} s}}
trials:
{trials}
"""))


class RoomSensor:
    """The one particle sensor of the run: ``ROOM_UG_M3`` until the fog first goes on, then
    ``ROOM_UG_M3 + offset``. Notes the clock and the run's status at each reading, and calls
    ``at(status)`` then (to act mid-run)."""

    def __init__(self, inner, world, status: RunStatus, offset: float = 0.0, at=None):
        self.inner, self.world, self.status = inner, world, status
        self.offset, self.at, self.fogged = offset, at, False
        self.role = inner.role
        self.seen: list[tuple[float, RunStatus]] = []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def read(self):
        snap = self.status.snapshot()
        self.seen.append((self.world.clock.now_s, snap))
        if self.at is not None:
            self.at(snap)
        self.fogged |= self.world.relays["fog"]
        sample, value = self.inner.read(), ROOM_UG_M3 + (self.offset if self.fogged else 0.0)
        if sample is None:
            return None
        return replace(sample, pm1_0=value, pm2_5=value, pm4_0=value, pm10=value)


class WatchedRover:
    """A rover noting the run's status each time it is sent somewhere (the trial's setup)."""

    def __init__(self, inner, status: RunStatus):
        self.inner, self.status, self.seen = inner, status, []

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def goto(self, cell, heading):
        self.seen.append(self.status.snapshot())
        return self.inner.goto(cell, heading)


def _engine(plan, folder, *, offset=0.0, at=None, wrap=None, **options):
    """The engine on the sim testbed with one :class:`RoomSensor` (``pm-11``) and a ledger;
    ``wrap(devices, world)`` replaces some devices by fakes first."""
    world, devices = sim_devices(plan, resolution_m=0.3)
    if wrap is not None:
        wrap(devices, world)
    for role in [r for r in devices if r.startswith("sensors.") and r != "sensors.pm-11"]:
        del devices[role]
    status = RunStatus()
    sensor = RoomSensor(devices["sensors.pm-11"], world, status, offset, at)
    devices["sensors.pm-11"] = sensor
    devices["cougher.rover"] = WatchedRover(devices["cougher.rover"], status)
    recorder = Recorder(folder, clock=world.clock)
    engine = Engine(plan, devices, world.clock, recorder, world=world, status=status,
                    ledger=Ledger(folder), **options)
    return engine, recorder, sensor


def _run(engine, recorder):
    engine.ledger.path.parent.mkdir(parents=True, exist_ok=True)
    with recorder:
        engine.run()
    return Session(engine.ledger.path.parent)


def _engine_events(session, kind):
    events = session.events
    return events[(events.source == "engine") & (events.kind == kind)]


# ---- the progress line and the live status of each trial -----------------------------------
def test_the_progress_line_counts_k_of_n_and_the_status_shows_each_trial_from_its_setup(
        lab, tmp_path):
    plan = _protocol(lab)
    lines: list[str] = []
    engine, recorder, _ = _engine(plan, tmp_path / "s", progress=lines.append)
    _run(engine, recorder)
    starts = [line for line in lines if line.startswith("trial ") and "): " in line]
    assert [line.split(":")[0] for line in starts] == \
        ["trial 0 (1/3)", "trial 1 (2/3)", "trial 2 (3/3)"]
    seen = engine.devices["cougher.rover"].seen  # the status while each rover drive is sent
    assert [s.trial for s in seen] == [0, 1, 2]
    for snap, (cell, heading) in zip(seen, CELLS, strict=True):
        assert snap.phase == "setup"
        assert snap.phase_ends_s is None  # no countdown left over from the trial before
        assert snap.description.startswith(f"cough at {cell} {heading}, AC ")
    session = Session(tmp_path / "s")
    valve = session.events[(session.events.source == "cougher.compressor")
                           & (session.events.kind == "on")]
    assert [json.loads(v)["detail"].split()[:2] for v in valve.value] == [["cough", "1/1"]] * 3
    for v in map(json.loads, valve.value):  # on the sim clock a valve opens when scheduled
        assert abs(v["scheduled_ns"] - v["sent_ns"]) < 1_000_000


def test_each_cough_of_a_sequence_is_numbered_k_of_n_on_its_valve_event(lab, tmp_path):
    """Three coughs 2 s apart: the compressor's "on" events say cough 1/3, 2/3 and 3/3, each
    at its own time (the first fog-on plus the fog, then every interval)."""
    lab.short_protocol(baseline="1 s", record="1 s", fog="1 s")  # writes devices/fast.yaml
    plan = load_protocol(lab.write("burst.yaml", f"""
name: burst
testbed: testbeds/chamber-3x3.yaml
devices: devices/fast.yaml
defaults:
  baseline: {BASELINE_S:g} s
  record: 8 s
  settle: {{until: none}}
  cough: {{count: 3, duration: 0.5 s, fog: {FOG_S:g} s, interval: 2 s}}
trials:
  - trial: {{cough_cell: [1, 1], orientation: N}}
"""))
    engine, recorder, _ = _engine(plan, tmp_path / "s")
    session = _run(engine, recorder)
    events = session.events
    valve = events[(events.source == "cougher.compressor") & (events.kind == "on")]
    assert [json.loads(v)["detail"] for v in valve.value] == ["cough 1/3", "cough 2/3",
                                                              "cough 3/3"]
    gaps = valve.time.diff().dropna().dt.total_seconds().round(3).tolist()
    assert gaps == [2.0, 2.0]
    coughs = _engine_events(session, "cough")  # the marks the analysis counts from
    assert [json.loads(v)["number"] for v in coughs.value] == [1, 2, 3]


# ---- the settle rule's edges ------------------------------------------------------------------
def test_a_sensor_exactly_within_the_band_counts_as_settled(lab, tmp_path):
    plan = _protocol(lab, "{until: baseline, within: 3 ug/m3, hold: 2 s, timeout: 30 s}")
    plan.steps = plan.steps[:1]
    engine, recorder, _ = _engine(plan, tmp_path / "s", offset=3.0)  # 8 against 5 ug/m3
    session = _run(engine, recorder)
    (outcome,) = engine.outcomes
    assert outcome.status == "done"
    assert 2.0 <= outcome.settle_s <= 3.0  # the hold, within a sample: not the 30 s timeout
    settled = _engine_events(session, "settled")
    assert list(settled.trial) == [0]
    assert _engine_events(session, "settle timeout").empty


def test_the_settle_ends_at_its_timeout_with_no_reading_past_it(lab, tmp_path):
    timeout_s = 5.0
    plan = _protocol(lab, f"{{until: baseline, within: 3 ug/m3, hold: 2 s, "
                          f"timeout: {timeout_s:g} s}}")
    plan.steps = plan.steps[:1]
    engine, recorder, sensor = _engine(plan, tmp_path / "s", offset=50.0)  # never back
    session = _run(engine, recorder)
    (outcome,) = engine.outcomes
    assert outcome.settle_s == timeout_s and "settle timed out after 5 s" in outcome.note
    settle = [(now, snap) for now, snap in sensor.seen if snap.phase == "settle"]
    began = settle[0][0]
    # one reading a second from the settle's start, the last one a second before its timeout
    assert [now - began for now, _ in settle] == pytest.approx([0.0, 1.0, 2.0, 3.0, 4.0])
    # the live status counts down to the settle's start plus its timeout
    assert all(snap.phase_ends_s == pytest.approx(began + timeout_s) for _, snap in settle)
    pm = session.pm
    assert pm["t"].max() == pytest.approx(RECORD_S + timeout_s - 1.0)
    timeout = _engine_events(session, "settle timeout")
    assert list(timeout.trial) == [0] and list(timeout.value) == ['"5 s"']
    assert session.trials["status"].tolist() == ["done"]


# ---- pauses -----------------------------------------------------------------------------------
def _pause_in_the_record_of(trials: set[int], engine_ref: list):
    """``at``: ask for a pause at the first reading of each of ``trials``' record phase."""
    asked: set[int] = set()

    def at(snap):
        if snap.trial in trials and snap.phase == "record" and snap.trial not in asked:
            asked.add(snap.trial)
            engine_ref[0].request_pause()

    return at


def test_skip_at_a_pause_ends_that_trial_skipped_and_the_run_goes_on(lab, tmp_path):
    plan = _protocol(lab)
    ref: list = []
    shown = []

    def ask(reason):
        shown.append((engine.status.phase, engine.status.message, reason))
        return "skip"

    engine, recorder, _ = _engine(plan, tmp_path / "s", at=_pause_in_the_record_of({1}, ref),
                                  ask=ask)
    ref.append(engine)
    session = _run(engine, recorder)
    assert shown == [("paused", "paused by the operator", "paused by the operator")]
    assert [o.status for o in engine.outcomes] == ["done", "skipped", "done"]
    assert engine.outcomes[1].settle_s == 0.0  # it never reached its settle phase
    notes = session.trials.sort_values("trial")["note"].tolist()
    assert notes[1] == "paused by the operator"  # once, and as the operator was told
    assert session.trials.sort_values("trial")["status"].tolist() == ["done", "skipped", "done"]
    assert read_ledger(tmp_path / "s" / "ledger.jsonl").status == \
        {0: "done", 1: "skipped", 2: "done"}
    answers = _engine_events(session, "pause answer")
    assert list(answers.trial) == [1] and list(answers.value) == ['"skip"']
    assert list(_engine_events(session, "paused").trial) == [1]
    skipped = _engine_events(session, "skipped")
    assert list(skipped.trial) == [1] and list(skipped.value) == ['"paused by the operator"']
    # the next trial's setup still shows why the one before ended
    assert engine.devices["cougher.rover"].seen[2].message == \
        "trial 1 skipped: paused by the operator"


def test_the_eta_leaves_out_every_pause(lab, tmp_path):
    """The same plan with two pauses of 2 min (in trials 0 and 1) and without: at each
    reading of the run the ETA is the same, however long the run stood paused before it."""
    plan = _protocol(lab)
    plain, _, plain_sensor = _engine(plan, tmp_path / "plain")
    _run(plain, _)

    ref: list = []

    def ask(reason):
        ref[0].clock.sleep(120.0)  # the operator takes two minutes to answer
        return "resume"

    paused, recorder, paused_sensor = _engine(plan, tmp_path / "paused",
                                              at=_pause_in_the_record_of({0, 1}, ref), ask=ask)
    ref.append(paused)
    session = _run(paused, recorder)
    assert len(_engine_events(session, "pause answer")) == 2
    assert session.trials["status"].tolist() == ["done"] * 3
    etas = [snap.eta_s for _, snap in paused_sensor.seen]
    assert etas == pytest.approx([snap.eta_s for _, snap in plain_sensor.seen], abs=1e-6)


# ---- a remote device's node going away and coming back ----------------------------------------
BACK_S = 5.0  # the compressor's node is back this long after the engine first saw it gone


def test_the_run_resumes_within_a_tenth_of_a_second_of_the_node_being_back(lab, tmp_path):
    plan = _protocol(lab)
    plan.steps = plan.steps[:1]

    def wrap(devices, world):
        devices["cougher.compressor"] = RelayOnANode(devices["cougher.compressor"], world,
                                                     after_s=0.0, for_s=BACK_S)

    engine, recorder, _ = _engine(plan, tmp_path / "s", wrap=wrap, node_wait_s=60.0,
                                  ask=lambda reason: pytest.fail("the operator was asked"))
    session = _run(engine, recorder)
    assert session.trials["status"].tolist() == ["done"]
    events = session.events.set_index("kind")
    paused = events.loc["paused", "time"]
    back = events.loc["device back", "time"]
    resumed = events.loc["pause answer", "time"]
    assert json.loads(events.loc["device back", "value"]) == "cougher.compressor reachable"
    assert events.loc["pause answer", "trial"] == 0
    back_after_s = (back - paused).total_seconds()
    resumed_after_s = (resumed - paused).total_seconds()
    # the engine looks every 0.1 s while it waits
    assert BACK_S - 1e-6 <= back_after_s <= BACK_S + 0.1 + 1e-6
    assert back_after_s <= resumed_after_s <= back_after_s + 0.1 + 1e-6


# ---- relays off on the way out --------------------------------------------------------------
def test_a_run_stopped_while_the_fog_is_on_records_the_fog_switched_off_for_safety(
        lab, tmp_path):
    """A stop asked while the fog relay is on (the first reading after it went on): the run
    ends, the fog's last event is "off" with the detail "safety", and nothing is left on."""
    plan = _protocol(lab)
    holder = {}

    def stop_in_the_fog(snap):
        if holder["world"].relays["fog"]:
            holder["engine"].request_stop("stopped by the test")

    def keep_world(devices, world):
        holder["world"] = world

    engine, recorder, _ = _engine(plan, tmp_path / "s", at=stop_in_the_fog, wrap=keep_world)
    holder["engine"] = engine
    with pytest.raises(RunTerminated, match="stopped by the test"), recorder:
        engine.run()
    events = Session(tmp_path / "s").events
    fog = events[events.source == "cougher.fog"]
    assert fog.kind.tolist()[-1] == "off"
    assert json.loads(fog.value.tolist()[-1]) == {"detail": "safety"}
    assert not any(holder["world"].relays.values())
    end = engine.status.snapshot()  # what the UI shows last: no trial is under way
    assert (end.phase, end.trial) == ("interrupted", None)


# ---- the run's status from its start to its end -----------------------------------------------
@pytest.mark.parametrize("only", [None, {1, 2}])
def test_the_status_counts_the_trials_done_and_follows_the_clock(lab, tmp_path, only):
    """Three trials; run whole, or only 1 and 2 (a resume after trial 0): the status counts
    the trials already done from the first reading on, shows the clock's time at every
    reading, and ends with no trial and the phase "done"."""
    plan = _protocol(lab)
    engine, recorder, sensor = _engine(plan, tmp_path / "s", only=only)
    _run(engine, recorder)
    first_now, first = sensor.seen[0]
    assert (first.trials_total, first.trials_done) == (3, 0 if only is None else 1)
    assert all(snap.now_s == pytest.approx(now) for now, snap in sensor.seen)
    end = engine.status.snapshot()
    assert (end.phase, end.trial, end.trials_done) == ("done", None, 3)


def test_relays_are_switched_off_on_the_way_out_even_without_a_fog_relay(lab, tmp_path):
    """A profile whose fog relay is missing: the run stops at the first fog action, and the
    compressor (left on by whatever ran before) is still switched off on the way out."""
    plan = _protocol(lab)
    holder = {}

    def no_fog(devices, world):
        del devices["cougher.fog"]
        devices["cougher.compressor"].set(True)
        holder["world"] = world

    engine, recorder, _ = _engine(plan, tmp_path / "s", wrap=no_fog)
    with pytest.raises(EngineError, match="cougher.fog"), recorder:
        engine.run()
    assert holder["world"].relays["compressor"] is False
