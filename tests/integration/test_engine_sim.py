"""``aerosafe run`` on the simulated testbed: a whole protocol into a session folder."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from aerosafe_daq.cli import app
from aerosafe_daq.protocol import load_protocol
from aerosafe_daq.recording import Session
from tests.conftest import PROTOCOLS

PM_COLUMNS = ["session", "trial", "sensor", "time", "t", "pm1_0", "pm2_5", "pm4_0", "pm10",
              "nc0_5", "nc1_0", "nc2_5", "nc4_0", "nc10", "typical_size"]


def test_quickstart_runs_on_the_sim_into_a_session(tmp_path):
    out = tmp_path / "session"
    result = CliRunner().invoke(app, ["run", str(PROTOCOLS / "quickstart.yaml"), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "3 of 3 trials done" in result.output
    plan = load_protocol(PROTOCOLS / "quickstart.yaml")
    session = Session(out)

    trials = session.trials.sort_values("trial")
    assert list(trials["trial"]) == [t.index for t in plan.trials]
    for row, trial in zip(trials.itertuples(), plan.trials, strict=True):
        assert (row.cough_row, row.cough_col, row.orientation) == (*trial.cough_cell,
                                                                    trial.orientation)
        assert bool(row.ac_power) == trial.ac.power and row.status == "done"
        if trial.purifier.power:
            assert (row.purifier_row, row.purifier_col) == trial.purifier.cell
        else:
            assert pd.isna(row.purifier_row)

    pm = session.pm
    assert list(pm.columns) == PM_COLUMNS
    assert str(pm["time"].dtype) == "datetime64[ns, UTC]"
    for (_, _), rows in pm.groupby(["trial", "sensor"]):
        assert np.allclose(np.diff(rows["t"].to_numpy()), 1.0)  # 1 Hz, no gap, no duplicate
        assert rows["t"].min() == -33.0  # the 30 s baseline before the 3 s of fog
        assert rows["t"].max() >= 180.0  # the 3 min record, then the settle
    assert pm["sensor"].nunique() == 9

    first = pm[pm.trial == 0]
    peak = first.loc[first["pm2_5"].idxmax()]
    assert peak["t"] > 0 and peak["pm2_5"] > 50  # the cough, seen after it fired

    events = session.events
    relays = events[events.source.isin(["cougher.fog", "cougher.compressor"])]
    assert list(relays[relays.trial == 0]["kind"]) == ["on", "off", "on", "off"]
    assert set(events[events.source == "engine"]["kind"]) >= {"trial_start", "cough",
                                                              "trial_end"}
    pose = next(session.messages("/pose/cougher")).data  # trial 0: cell [1, 1], facing N
    assert pose["cell"] == [1, 1] and pose["heading"] == "N"
    x, y = plan.testbed.cell_center_m((1, 1))
    assert (pose["pose"]["position"]["x"], pose["pose"]["position"]["y"]) == (x, y)
    assert np.isclose(pose["pose"]["orientation"]["z"], np.sin(np.pi / 4))  # yaw 90 deg: north


def sim_devices(plan, **world_options):
    """A simulated testbed for ``plan`` and every device of its profile, connected."""
    from aerosafe_daq.devices.registry import DeviceContext, open_device, profile_roles
    from aerosafe_daq.sim.world import World

    world = World(plan.testbed, **world_options)
    context = DeviceContext(clock=world.clock, world=world)
    devices = {role: open_device(role, entry, context)
               for role, entry in profile_roles(plan.profile, world.sensor_ids)}
    for device in devices.values():
        device.connect()
    return world, devices


class SensorThatDies:
    """A particle sensor that stops answering for good once the fog machine is on (a fake
    device wrapping the sim's)."""

    def __init__(self, inner, world):
        self.inner, self.world = inner, world
        self.role = inner.role

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def read(self):
        self.dead = getattr(self, "dead", False) or self.world.relays["fog"]
        if self.dead:
            from aerosafe_daq.devices.base import DeviceNotConnectedError

            raise DeviceNotConnectedError("unplugged", role=self.role)
        return self.inner.read()


def test_a_sensor_dying_mid_cough_pauses_and_an_unattended_run_stops_with_relays_off(tmp_path):
    import pytest

    from aerosafe_daq.orchestrator import Engine, EngineError
    from aerosafe_daq.recording import Recorder

    plan = load_protocol(PROTOCOLS / "quickstart.yaml")
    world, devices = sim_devices(plan, resolution_m=0.2)
    devices["sensors.pm-11"] = SensorThatDies(devices["sensors.pm-11"], world)
    with Recorder(tmp_path / "s", clock=world.clock) as recorder:
        engine = Engine(plan, devices, world.clock, recorder, world=world)
        with pytest.raises(EngineError, match=r"trial 0: sensor pm-11 silent for 1[01] s "
                                              r"\(sensors.pm-11: unplugged\)"):
            engine.run()
    assert world.relays == {"fog": False, "compressor": False}
    session = Session(tmp_path / "s")
    assert list(session.trials["status"]) == ["aborted"]
    pm = session.pm[session.pm.trial == 0]
    kept = pm.groupby("sensor")["t"].agg(["min", "max", "count"])
    assert (kept["min"] == -33.0).all()  # every sensor's baseline, gathered before, is kept
    assert kept.loc["pm-11", "max"] < -3.0  # silent from the fog on
    others = kept.drop("pm-11")
    assert (others["max"] >= 6.0).all() and (others["count"] >= 40).all()  # up to the pause
    events = session.events
    engine = list(events[events.source == "engine"]["kind"])
    assert engine[-4:] == ["interlock", "paused", "pause answer", "trial_end"]
    assert '"abort"' in list(events[events.kind == "pause answer"]["value"])
    assert "silent" in session.trials["note"].iloc[0]


class SensorStuckHigh:
    """A particle sensor (wrapping the sim's) that reads 50 ug/m3 high from the fog on: its
    optics fouled by the cough, it never comes back to its baseline."""

    def __init__(self, inner, world):
        self.inner, self.world, self.fouled = inner, world, False
        self.role = inner.role

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def read(self):
        from dataclasses import replace

        self.fouled |= self.world.relays["fog"]
        sample = self.inner.read()
        if sample is None or not self.fouled:
            return sample
        return replace(sample, pm1_0=sample.pm1_0 + 50, pm2_5=sample.pm2_5 + 50,
                       pm4_0=sample.pm4_0 + 50, pm10=sample.pm10 + 50)


@pytest.mark.parametrize("stuck", [False, True])
def test_the_settle_waits_for_every_sensor_to_be_back(tmp_path, stuck):
    """quickstart's settle: every sensor within 3 ug/m3 of its baseline for 10 s, at most
    2 min. One sensor that never comes back holds it to its timeout, however calm the other
    eight; without it the room settles, after at least the hold."""
    from aerosafe_daq.orchestrator import Engine
    from aerosafe_daq.recording import Recorder

    plan = load_protocol(PROTOCOLS / "quickstart.yaml")
    plan.steps = plan.steps[:1]
    rule = plan.trials[0].settle
    assert (rule.until, rule.within_ug_m3, rule.hold_s, rule.timeout_s) == \
        ("baseline", 3.0, 10.0, 120.0)
    world, devices = sim_devices(plan, resolution_m=0.2)
    if stuck:
        devices["sensors.pm-00"] = SensorStuckHigh(devices["sensors.pm-00"], world)
    with Recorder(tmp_path / "s", clock=world.clock) as recorder:
        engine = Engine(plan, devices, world.clock, recorder, world=world)
        engine.run()
    (outcome,) = engine.outcomes
    kinds = list(Session(tmp_path / "s").events.query("source == 'engine'")["kind"])
    if stuck:
        assert outcome.settle_s == 120.0 and "settle timeout" in kinds
        assert "settle timed out after 120 s" in outcome.note
    else:
        assert 10.0 <= outcome.settle_s < 120.0 and "settled" in kinds
        assert "settle timeout" not in kinds


class RelayThatFails:
    """A relay (wrapping the sim's) that cannot be switched while ``failing()`` says so."""

    def __init__(self, inner, failing):
        self.inner, self.failing = inner, failing
        self.role = inner.role

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def set(self, on: bool) -> None:
        if self.failing(on):
            from aerosafe_daq.devices.base import DeviceNotConnectedError

            raise DeviceNotConnectedError("board gone", role=self.role)
        self.inner.set(on)


def test_switching_off_goes_on_to_the_compressor_when_the_fog_relay_fails(tmp_path):
    """The compressor sticks once at the end of its pulse (the run stops, its trial aborted)
    and by then the fog's board is gone: the safety switch-off records the fog's failure and
    still switches the compressor off."""
    from aerosafe_daq.orchestrator import Engine, EngineError
    from aerosafe_daq.recording import Recorder

    plan = load_protocol(PROTOCOLS / "quickstart.yaml")
    world, devices = sim_devices(plan, resolution_m=0.2)
    state = {"fog dead": False, "stuck once": True}

    def fog_fails(on: bool) -> bool:
        state["fog dead"] |= world.relays["compressor"]
        return state["fog dead"]

    def compressor_sticks(on: bool) -> bool:
        if not on and state["stuck once"]:
            state["stuck once"] = False
            return True
        return False

    devices["cougher.fog"] = RelayThatFails(devices["cougher.fog"], fog_fails)
    devices["cougher.compressor"] = RelayThatFails(devices["cougher.compressor"],
                                                   compressor_sticks)
    with Recorder(tmp_path / "s", clock=world.clock) as recorder, \
            pytest.raises(EngineError, match="cougher.compressor: board gone"):
        Engine(plan, devices, world.clock, recorder, world=world).run()
    assert world.relays == {"fog": False, "compressor": False}
    session = Session(tmp_path / "s")
    assert list(session.trials["status"]) == ["aborted"]
    events = session.events
    first = events[events.trial == 0]
    fog = first[first.source == "cougher.fog"]
    assert "could not switch off" in " ".join(fog[fog.kind == "error"]["value"].astype(str))
    valve = first[first.source == "cougher.compressor"]
    assert list(valve["kind"])[-1] == "off"  # switched off for safety after the fog failed


@pytest.mark.slow
def test_the_grid_sweep_runs_every_planned_trial_with_its_conditions(tmp_path):
    """All 372 trials of protocols/grid-sweep.yaml through the engine and the recorder, each
    trial's baseline and record shortened (the full sweep is days of simulated time) and the
    twin on a coarse grid; every other part of each trial as planned."""
    from dataclasses import replace

    from aerosafe_daq.orchestrator import Engine
    from aerosafe_daq.protocol.plan import SettleRule
    from aerosafe_daq.recording import Recorder

    plan = load_protocol(PROTOCOLS / "grid-sweep.yaml")
    short = SettleRule(until="none")
    plan.steps = [replace(s, baseline_s=2.0, record_s=3.0, settle=short)
                  if hasattr(s, "cough_cell") else s for s in plan.steps]
    world, devices = sim_devices(plan, resolution_m=0.3, seed=plan.seed)
    with Recorder(tmp_path / "s", clock=world.clock) as recorder:
        outcomes = Engine(plan, devices, world.clock, recorder, world=world).run()
    assert [o.status for o in outcomes] == ["done"] * 372
    trials = Session(tmp_path / "s").trials.sort_values("trial")
    assert len(trials) == len(plan.trials) == 372
    for row, trial in zip(trials.itertuples(), plan.trials, strict=True):
        assert (row.cough_row, row.cough_col, row.orientation) == (*trial.cough_cell,
                                                                    trial.orientation)
        assert bool(row.ac_power) == trial.ac.power
        assert (row.ac_fan if trial.ac.power else None) == trial.ac.fan
        if trial.purifier.power:
            assert (row.purifier_row, row.purifier_col, row.purifier_fan) == (
                *trial.purifier.cell, trial.purifier.fan)
        else:
            assert pd.isna(row.purifier_row)
    pm = Session(tmp_path / "s").pm
    assert pm.groupby("trial")["sensor"].nunique().eq(9).all()


def test_resume_at_a_silent_sensor_goes_on_without_it_and_the_note_says_so_once(tmp_path):
    from aerosafe_daq.orchestrator import Engine
    from aerosafe_daq.recording import Recorder

    plan = load_protocol(PROTOCOLS / "quickstart.yaml")
    plan.steps = plan.steps[:1]
    world, devices = sim_devices(plan, resolution_m=0.2)
    devices["sensors.pm-11"] = SensorThatDies(devices["sensors.pm-11"], world)
    asked = []
    with Recorder(tmp_path / "s", clock=world.clock) as recorder:
        engine = Engine(plan, devices, world.clock, recorder, world=world,
                        ask=lambda reason: asked.append(reason) or "resume")
        outcomes = engine.run()
    assert len(asked) == 1 and "pm-11 silent" in asked[0]  # excused for the rest of the trial
    assert outcomes[0].status == "done"
    note = Session(tmp_path / "s").trials["note"].iloc[0]
    assert note == outcomes[0].note and note.count("pm-11 silent") == 1
    pm = Session(tmp_path / "s").pm
    assert pm[pm.sensor != "pm-11"]["t"].max() >= 180  # the others recorded the whole trial


class RelayOnANode:
    """A relay whose node goes away ``after_s`` after the fog machine first switches on, for
    ``for_s`` seconds (virtual): ``health()`` says so and commands fail meanwhile, as a
    ``driver: node`` relay does (a fake device wrapping the sim's)."""

    def __init__(self, inner, world, *, after_s: float, for_s: float):
        self.inner, self.world, self.role = inner, world, inner.role
        self.after_s, self.for_s = after_s, for_s
        self.gone_at: float | None = None

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def health(self):
        now = self.world.clock.now_s
        if self.gone_at is None and self.world.relays["fog"]:
            self.gone_at = now + self.after_s
        away = self.gone_at is not None and self.gone_at <= now < self.gone_at + self.for_s
        return "node pi-cougher offline (lost)" if away else None

    def set(self, on):
        if self.health():
            from aerosafe_daq.devices.base import DeviceNotConnectedError

            raise DeviceNotConnectedError("node pi-cougher offline (lost): set not sent",
                                          role=self.role)
        self.inner.set(on)


def _node_gone_run(tmp_path, for_s: float, node_wait_s: float,
                   ctrl_c_after_s: float | None = None):
    from aerosafe_daq.orchestrator import Engine
    from aerosafe_daq.recording import Recorder

    plan = load_protocol(PROTOCOLS / "quickstart.yaml")
    plan.steps = plan.steps[:1]
    world, devices = sim_devices(plan, resolution_m=0.2)
    relay = RelayOnANode(devices["cougher.compressor"], world, after_s=1.0, for_s=for_s)
    devices["cougher.compressor"] = relay
    asked = []

    def ask(why: str) -> str:
        asked.append((why, world.clock.now_s - relay.gone_at))
        return "abort"

    with Recorder(tmp_path / "s", clock=world.clock) as recorder:
        engine = Engine(plan, devices, world.clock, recorder, world=world,
                        node_wait_s=node_wait_s, ask=ask)
        if ctrl_c_after_s is not None:  # the operator presses Ctrl-C while the run waits
            health = relay.health

            def health_then_ctrl_c():
                problem = health()
                if problem and world.clock.now_s - relay.gone_at >= ctrl_c_after_s:
                    engine.request_pause()
                return problem

            relay.health = health_then_ctrl_c
        try:
            engine.run()
        finally:
            assert world.relays == {"fog": False, "compressor": False}
    return Session(tmp_path / "s"), asked


def test_a_node_gone_mid_cough_pauses_naming_it_and_the_run_resumes_when_it_is_back(tmp_path):
    session, asked = _node_gone_run(tmp_path, for_s=20.0, node_wait_s=60.0)
    assert asked == []  # back within node_wait: nobody was asked
    assert list(session.trials["status"]) == ["done"]
    events = session.events
    engine = events[events.source == "engine"]
    assert [k for k in engine.kind if k in ("interlock", "paused", "device back",
                                            "pause answer")] == \
        ["interlock", "paused", "device back", "pause answer"]
    assert "node pi-cougher offline (lost): cougher.compressor unreachable" in \
        engine[engine.kind == "interlock"].value.iloc[0]
    assert list(engine[engine.kind == "pause answer"].value) == ['"resume"']
    # the node went during the fog: the cough fired after the pause, later by its length
    valve = events[(events.source == "cougher.compressor") & events.kind.isin(["on", "off"])]
    assert list(valve.kind) == ["on", "off"]
    back = engine[engine.kind == "device back"].time.iloc[0]
    assert (valve.time >= back).all()
    assert "cut short" in session.trials["note"].iloc[0]


def test_a_node_that_stays_gone_past_node_wait_asks_and_unattended_stops(tmp_path):
    from aerosafe_daq.orchestrator import RunAborted

    with pytest.raises(RunAborted, match="node pi-cougher offline"):
        _node_gone_run(tmp_path, for_s=1e9, node_wait_s=5.0)
    session = Session(tmp_path / "s")
    assert list(session.trials["status"]) == ["aborted"]


def test_ctrl_c_while_the_run_waits_for_a_node_asks_at_once(tmp_path):
    from aerosafe_daq.orchestrator import RunAborted

    with pytest.raises(RunAborted):
        _node_gone_run(tmp_path, for_s=1e9, node_wait_s=600.0, ctrl_c_after_s=3.0)
    # the question came at the Ctrl-C, 3 s into the wait, not after node_wait's 600 s
    events = Session(tmp_path / "s").events
    waited = events[events.kind.isin(["paused", "pause answer"])].time.diff().iloc[-1]
    assert waited.total_seconds() < 5.0
