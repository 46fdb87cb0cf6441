"""Run a Plan's trials on a set of devices and record everything (DESIGN section 5).

Per trial: rovers to their cells and headings, AC and purifier set, the baseline, the cough
sequence on the relays (fog for the fog time, then the compressor valve for the cough's
duration, ``count`` times at ``interval``), the record, then the settle rule. One scheduler
loop on the clock takes every sensor's reading once a second and switches the relays at
their scheduled times; with the simulated testbed the clock is virtual and the loop runs as
fast as the physics. Whatever happens, every relay is off when :meth:`Engine.run` returns
or raises.

Not here yet (the rest of the engine issue): interlocks (a silent sensor pausing the run, a
rover that does not arrive), Ctrl-C handling, the ledger and ``--resume``, a sensor loop per
sensor in real time, the live display.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..devices.base import Device, DeviceError
from ..errors import AerosafeError
from ..protocol.plan import RELAY_ROLES, Plan, Prompt, Trial, relay_switches, timeline

SAMPLE_PERIOD_S = 1.0


class EngineError(AerosafeError, RuntimeError):
    """The run could not go on; the message names the trial and the device."""


@dataclass
class TrialOutcome:
    index: int
    status: str
    settle_s: float = 0.0


@dataclass
class Engine:
    plan: Plan
    devices: dict[str, Device]
    clock: Any
    recorder: Any
    confirm: Callable[[str], None] = field(default=lambda message: None)
    """Asks the operator (prompts); the sim run passes one that only records."""
    progress: Callable[[str], None] = field(default=lambda line: None)
    world: Any = None
    """The simulated testbed, when there is one: what the operator changes by hand on the real
    testbed (furniture layout, where the AC stands) is applied to it here."""

    def run(self) -> list[TrialOutcome]:
        """Every step of the plan in order; relays are off however it ends."""
        outcomes = []
        try:
            for step in self.plan.steps:
                if isinstance(step, Prompt):
                    self.recorder.event("engine", "prompt", step.text)
                    self.confirm(step.text)
                    continue
                outcomes.append(self._trial(step))
        finally:
            self._relays_off()
        return outcomes

    # ---- one trial -------------------------------------------------------------------------
    def _trial(self, trial: Trial) -> TrialOutcome:
        total = len(self.plan.trials)
        self.progress(f"trial {trial.index + 1}/{total}: cough at {list(trial.cough_cell)} "
                      f"{trial.orientation}, AC {trial.ac.label()}, "
                      f"purifier {trial.purifier.label()}")
        self.recorder.begin_trial(trial)
        try:
            self._set_up(trial)
            baseline = self._record(trial)
            settle_s = self._settle(trial, baseline)
        except DeviceError as exc:
            self._relays_off()
            self.recorder.event("engine", "abort", str(exc), trial=trial.index)
            self.recorder.end_trial(trial.index, "aborted")
            raise EngineError(f"trial {trial.index}: {exc}") from exc
        self.recorder.end_trial(trial.index, "done")
        return TrialOutcome(trial.index, "done", settle_s)

    def _device(self, role: str) -> Any:
        device = self.devices.get(role)
        if device is None:
            raise EngineError(f"the run needs {role!r} but no device plays it")
        return device

    def _set_up(self, trial: Trial) -> None:
        if self.world is not None:
            if self.world.layout != trial.layout:
                self.world.set_layout(trial.layout)
            if trial.ac.location and self.world.ac.location != trial.ac.location:
                self.world.set_ac(self.world.ac.power, self.world.ac.fan, trial.ac.location)
        for action in timeline(trial):
            if action.t_s is not None:
                continue
            if action.role == "cougher.rover":
                pose = self._device(action.role).goto(trial.cough_cell, trial.orientation)
                self.recorder.pose("cougher", pose)
            elif action.role == "purifier.rover":
                pose = self._device(action.role).goto(trial.purifier.cell, "N")
                self.recorder.pose("purifier", pose)
            elif action.role == "purifier.fan" and "purifier.fan" in self.devices:
                self._device(action.role).set(trial.purifier.power, trial.purifier.fan)
            elif action.role == "ac" and "ac" in self.devices:
                self._device("ac").set(trial.ac.power, trial.ac.fan)
            else:
                continue
            self.recorder.event(action.role, action.command, action.detail, trial=trial.index)

    def _sensors(self) -> dict[str, Any]:
        return {role.partition(".")[2]: d for role, d in self.devices.items()
                if role.startswith("sensors.")}

    def _sample(self, sensors: dict[str, Any], into: dict[str, list[float]] | None) -> None:
        for sensor_id, device in sensors.items():
            sample = device.read()
            if sample is None:
                continue
            self.recorder.pm(sensor_id, sample)
            if into is not None:
                into.setdefault(sensor_id, []).append(sample.pm2_5)

    def _record(self, trial: Trial) -> dict[str, float]:
        """Baseline, cough sequence and record; the baseline PM2.5 median per sensor."""
        sensors = self._sensors()
        start = -trial.cough.fog_s - trial.baseline_s
        origin = self.clock.now_s - start  # clock time of t = 0, the first cough
        switches = [(a.t_s, a.role, a.command == "on", a.detail) for a in relay_switches(trial)]
        baseline: dict[str, list[float]] = {}
        t = start
        while t <= trial.record_s + 1e-9:
            while switches and switches[0][0] <= t + 1e-9:
                when, role, on, detail = switches.pop(0)
                self._until(origin + when)
                self._device(role).set(on)
                self.recorder.event(role, "on" if on else "off", detail, trial=trial.index)
                if role == "cougher.compressor" and on:
                    self.recorder.mark_cough(number=int(detail.split()[1].split("/")[0]))
            self._until(origin + t)
            self._sample(sensors, baseline if t < -trial.cough.fog_s else None)
            t += SAMPLE_PERIOD_S
        return {k: float(np.median(v)) for k, v in baseline.items() if v}

    def _settle(self, trial: Trial, baseline: dict[str, float]) -> float:
        """Sample on until every sensor is back within the band for the hold, or timeout."""
        rule = trial.settle
        if rule.until == "none" or not baseline:
            return 0.0
        sensors = self._sensors()
        began = self.clock.now_s
        calm_since: float | None = None
        while self.clock.now_s - began < rule.timeout_s:
            self._until(self.clock.now_s + SAMPLE_PERIOD_S)
            latest: dict[str, list[float]] = {}
            self._sample(sensors, latest)
            inside = all(abs(values[-1] - baseline.get(sensor_id, values[-1])) <= rule.within_ug_m3
                         for sensor_id, values in latest.items())
            now = self.clock.now_s
            calm_since = (calm_since if calm_since is not None else now) if inside else None
            if calm_since is not None and now - calm_since >= rule.hold_s:
                self.recorder.event("engine", "settled", f"{now - began:.0f} s", trial=trial.index)
                return now - began
        self.recorder.event("engine", "settle timeout", f"{rule.timeout_s:g} s",
                            trial=trial.index)
        return rule.timeout_s

    def _until(self, when_s: float) -> None:
        wait = when_s - self.clock.now_s
        if wait > 0:
            self.clock.sleep(wait)

    def _relays_off(self) -> None:
        for role in RELAY_ROLES:
            device = self.devices.get(role)
            if device is not None:
                with contextlib.suppress(DeviceError):
                    device.set(False)
