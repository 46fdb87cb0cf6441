"""Run one trial on the simulated testbed straight from its conditions, without the engine.

Used by ``aerosafe sim trial`` and by the validation tests: it drives the world as the
engine will (place the agents, set AC and purifier, fire the cough sequence of the trial's
timeline on the relays) and samples every sensor once a second.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..protocol.plan import Trial, relay_switches
from .aerosol import FIELDS
from .world import RELAYS, SimError, World


def run_trial(world: World, trial: Trial, session: str = "sim") -> pd.DataFrame:
    """The PM table of one trial: a row per sensor per second, ``t`` from the first cough."""
    if trial.purifier.policy:
        raise SimError("purifier cell 'policy' needs the engine's live policy; give a cell")
    if world.layout != trial.layout:
        world.set_layout(trial.layout)
    world.place("cougher", trial.cough_cell, trial.orientation)
    world.set_ac(trial.ac.power, trial.ac.fan, trial.ac.location)
    if trial.purifier.power:
        world.place("purifier", trial.purifier.cell)
    world.set_purifier(trial.purifier.power, trial.purifier.cell, trial.purifier.cadr_m3_per_s,
                       trial.purifier.fan)
    pending = [(a.t_s, RELAYS[a.role], a.command == "on") for a in relay_switches(trial)]
    start = -trial.cough.fog_s - trial.baseline_s
    origin = world.clock.now_s - start  # clock time of t = 0
    samples = int(np.floor(trial.record_s - start)) + 1
    rows: list[dict] = []
    try:
        for k in range(samples):
            t = start + k
            while pending and pending[0][0] <= t + 1e-9:
                when, relay, on = pending.pop(0)
                world.clock.advance(max(0.0, origin + when - world.clock.now_s))
                world.set_relay(relay, on)
            world.clock.advance(max(0.0, origin + t - world.clock.now_s))
            stamp = world.clock.time_ns()
            for sensor, reading in world.read_sensors().items():
                rows.append({"session": session, "trial": trial.index, "sensor": sensor,
                             "time": stamp, "t": round(t, 6), **reading})
    finally:  # whatever happens, the emulator ends with its relays off
        for relay in RELAYS.values():
            world.set_relay(relay, False)
    frame = pd.DataFrame(rows, columns=["session", "trial", "sensor", "time", "t", *FIELDS])
    frame["time"] = pd.to_datetime(frame["time"], unit="ns", utc=True)
    frame["trial"] = frame["trial"].astype("int64")
    return frame


def room_mean(frame: pd.DataFrame, field: str = "pm2_5") -> pd.Series:
    """The mean over sensors of one field, indexed by ``t``."""
    return frame.groupby("t")[field].mean()
