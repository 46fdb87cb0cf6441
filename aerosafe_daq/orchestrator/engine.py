"""Run a Plan's trials on a set of devices and record everything (DESIGN section 5).

Per trial: rovers to their cells and headings, AC and purifier set, the baseline, the cough
sequence on the relays (fog for the fog time, then the compressor valve for the cough's
duration, ``count`` times at ``interval``), the record, then the settle rule. Sensors are read
once a second by :class:`~.acquisition.Acquisition` (a thread per sensor in real time; on the
simulated clock the engine reads them at each virtual second, so the run goes as fast as the
physics); the microphone streams into the recorder from its own callback.

What ends a trial early, and what happens then (``docs/running.md``):

- a rover that does not arrive, or a purifier or AC that refuses its setting: the trial is
  ``aborted``, relays off, and the run goes on with the next trial;
- a sensor silent for longer than its ``silent_limit``: relays off, the trial is marked and the
  run pauses; the operator answers resume, skip (the trial ends ``skipped``) or abort (the run
  stops; ``--resume`` carries on later);
- a remote device (``driver: node``) whose node went offline, or the broker: relays off and
  the run pauses naming it; it resumes by itself once every remote device is back and each
  remote sensor has read again, or asks the operator after ``node_wait_s``
  (``docs/multi-host.md``);
- :meth:`Engine.request_pause` (the CLI's Ctrl-C): the same pause and question;
- :meth:`Engine.request_stop` (the CLI's SIGTERM, after it switched the relays off itself):
  the trial ends ``interrupted`` and :class:`RunTerminated` goes up, at the engine's next
  look (every 0.2 s at most, or when a device call under way returns);
- a relay that fails, or any other exception: every relay off, the trial ends ``aborted``
  or ``interrupted``, and the error goes up to the caller.

Whatever happens every relay is off when :meth:`Engine.run` returns or raises, and the
ledger says which trials ended how, so ``aerosafe run --resume`` runs the rest.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from ..clock import SimClock
from ..datatypes import PmSample
from ..devices.base import DeviceError
from ..errors import AerosafeError
from ..protocol.estimate import estimate
from ..protocol.plan import RELAY_ROLES, Plan, Prompt, Trial, relay_switches
from .acquisition import SAMPLE_PERIOD_S, Acquisition
from .ledger import Ledger
from .status import RunStatus, eta_s

SETUP_ROLES = ("cougher.rover", "purifier.rover", "purifier.fan", "ac")
ANSWERS = ("resume", "skip", "abort")
STALE_S = 2.5
"""A sensor without a reading for this long shows as silent on the live display."""
GIL_SWITCH_S = 0.0005
"""In real time, how long another thread (a sensor loop, the recorder) may hold the GIL
before the engine's thread gets it back (Python's default is 5 ms, the relay-edge budget)."""
SPIN_S = 0.002
"""In real time, the last part of a wait before a relay edge is spent polling the clock."""


class EngineError(AerosafeError, RuntimeError):
    """The run could not go on; the message names the trial and the device."""


class RunAborted(EngineError):
    """The run stopped early on the operator's (or an unattended run's) answer to a pause."""


class RunTerminated(EngineError):
    """The process was asked to end (SIGTERM): the trial ends ``interrupted``."""


def _unreachable(device: Any) -> str | None:
    """Why a remote device cannot be reached now (its node is offline), or None."""
    health = getattr(device, "health", None)
    return health() if callable(health) else None


def _why(exc: BaseException) -> str:
    """A trial note for what interrupted it: the message, not the exception's class."""
    if isinstance(exc, KeyboardInterrupt):
        return "interrupted by Ctrl-C"
    return str(exc) or "interrupted"


class _TrialEnd(Exception):
    def __init__(self, status: str, note: str):
        super().__init__(note)
        self.status, self.note = status, note


@dataclass
class TrialOutcome:
    index: int
    status: str
    settle_s: float = 0.0
    note: str = ""


@dataclass
class Engine:
    plan: Plan
    devices: dict[str, Any]
    clock: Any
    recorder: Any
    confirm: Callable[[str], None] = field(default=lambda message: None)
    """Asks the operator at a protocol's prompt; the sim run passes one that only records."""
    ask: Callable[[str], str] = field(default=lambda reason: "abort")
    """Asks the operator at a pause: returns one of :data:`ANSWERS`. Unattended: abort."""
    progress: Callable[[str], None] = field(default=lambda line: None)
    world: Any = None
    """The simulated testbed, when there is one: what the operator changes by hand on the real
    testbed (furniture layout, where the AC stands) is applied to it here."""
    ledger: Ledger | None = None
    status: RunStatus = field(default_factory=RunStatus)
    virtual: bool | None = None
    """True on the simulated clock; by default, whether the clock is a SimClock."""
    silent_limits: dict[str, float] = field(default_factory=dict)
    """Per sensor id, seconds without a reading before the run pauses (default 10 s)."""
    only: list[int] | None = None
    """Trial indexes to run (a resumed session); ``None``: all of them."""
    placement: Any = None
    """The live placement (:class:`aerosafe_daq.placement.LivePlacement`) of the trials whose
    purifier cell is ``policy``: Algorithm 1 at each cough heard, the rover driven there, the
    fan policy after. Without one, such a purifier stays where it stands."""
    node_wait_s: float = 600.0
    """How long a pause for a remote device's node that went offline waits for it to come
    back (and then resumes by itself) before the operator is asked."""
    cough_detector: Any = None
    """The live cough detector (:class:`aerosafe_daq.audio.live.LiveDetector`) fed the
    microphone's blocks; with one, a policy trial's placement follows the coughs it hears
    (``CoughHeard(source="microphone")``), not the engine's own cough events."""

    def __post_init__(self) -> None:
        if self.virtual is None:
            self.virtual = isinstance(self.clock, SimClock)
        self._pause_asked = False
        self._stop_asked: str | None = None
        self._relay_on: dict[str, bool] = {}
        self._sampling = False
        self._next_tick = 0.0
        self._origin = 0.0
        self._notes: list[str] = []
        self._estimates = {t.index: t for t in estimate(self.plan).trials}
        self._paused_s = self._done_plan_s = 0.0  # for the ETA: time paused, plan done
        self._live, self._placed, self._purifier_baseline = False, None, None
        self._watched = [(role, d) for role, d in self.devices.items()
                         if callable(getattr(d, "health", None))]
        """Devices that can tell they are unreachable (remote ones: their node is offline)."""
        self.outcomes: list[TrialOutcome] = []
        """The trials ended so far in this run (also when it stopped early)."""

    # ---- the run ---------------------------------------------------------------------------
    def request_pause(self) -> None:
        """Pause at the next moment the engine looks (safe to call from a signal handler)."""
        self._pause_asked = True

    def request_stop(self, reason: str) -> None:
        """End the run at the next moment the engine looks, within 0.2 s unless a device
        call is under way (safe from a signal handler; switch the relays off there first)."""
        self._stop_asked = reason

    def run(self) -> list[TrialOutcome]:
        """Every step of the plan in order; relays are off however it ends."""
        todo = set(self.only if self.only is not None else [t.index for t in self.plan.trials])
        sensors = {role.partition(".")[2]: d for role, d in self.devices.items()
                   if role.startswith("sensors.")}
        self._acq = Acquisition(sensors, self.clock, threaded=not self.virtual,
                                silent_limits=self.silent_limits, on_sample=self._on_sample,
                                on_error=self._on_sensor_error)
        self.status.update(trials_total=len(self.plan.trials), virtual=self.virtual,
                           trials_done=len(self.plan.trials) - len(todo), now_s=self.clock.now_s)
        self._began = self._run_began = self.clock.now_s
        self._paused_s = self._done_plan_s = 0.0
        self._update_eta(todo)
        self.outcomes = []
        ended = "done"
        mic = self.devices.get("microphone")
        switch = sys.getswitchinterval()
        if not self.virtual:  # a relay edge waits for the GIL at most this long, not 5 ms
            sys.setswitchinterval(GIL_SWITCH_S)
        try:
            self._acq.start()
            if mic is not None:
                if self.cough_detector is not None:
                    self.cough_detector.start()
                mic.start(lambda block: self._on_audio(block, mic.samplerate))
            for step in self.plan.steps:
                if isinstance(step, Prompt):
                    if step.before_trial in todo or (step.before_trial >= len(self.plan.trials)
                                                     and self.outcomes):
                        self._prompt(step)
                    continue
                if step.index not in todo:
                    continue
                self.outcomes.append(self._trial(step))
                todo.discard(step.index)
                self.status.update(trial=None, trials_done=self.status.trials_done + 1)
                self._update_eta(todo)
        except (KeyboardInterrupt, RunTerminated):
            ended = "interrupted"
            raise
        except BaseException:  # an abort at a pause, a device that failed, a bug
            ended = "stopped"
            raise
        finally:
            self._relays_off()
            if mic is not None:
                with contextlib.suppress(DeviceError):
                    mic.stop()
                if self.cough_detector is not None:
                    self.cough_detector.stop()
            self._acq.stop()
            sys.setswitchinterval(switch)
            self.status.update(phase=ended, trial=None, phase_ends_s=None, eta_s=None)
        return self.outcomes

    def _prompt(self, step: Prompt) -> None:
        self.status.update(phase="prompt", phase_ends_s=None, message=step.text)
        self.recorder.event("engine", "prompt", step.text)
        began = self.clock.now_s
        try:
            self.confirm(step.text)
        finally:  # the operator's time, not the run's pace
            self._paused_s += self.clock.now_s - began

    # ---- one trial -------------------------------------------------------------------------
    def _trial(self, trial: Trial) -> TrialOutcome:
        total = len(self.plan.trials)
        description = (f"cough at {list(trial.cough_cell)} {trial.orientation}, AC "
                       f"{trial.ac.label()}, purifier {trial.purifier.label()}")
        self.progress(f"trial {trial.index} ({trial.index + 1}/{total}): {description}")
        self.status.update(trial=trial.index, description=description, phase="setup",
                           phase_ends_s=None)
        if self.ledger is not None:
            self.ledger.trial_start(trial.index)
        self.recorder.begin_trial(trial)
        self._acq.begin_trial()
        self._began = self.clock.now_s
        self._eta_rest -= self._planned(trial.index)
        self._notes = []
        self._live = trial.purifier.policy and self.placement is not None
        self._placed, self._purifier_baseline = None, None
        if self._live:
            self.placement.begin(trial)
        settle_s, status = 0.0, "done"
        try:
            self._set_up(trial)
            baseline = self._record(trial)
            settle_s = self._settle(trial, baseline)
        except _TrialEnd as end:
            self._relays_off()
            status = end.status
            if end.note not in self._notes:
                self._notes.append(end.note)
            self.recorder.event("engine", status, end.note, trial=trial.index)
            self.progress(f"trial {trial.index} {status}: {end.note}")
            self.status.update(message=f"trial {trial.index} {status}: {end.note}")
        except RunAborted:
            self._end(trial, "aborted", "the run was stopped at this pause")
            raise
        except DeviceError as exc:
            self._end(trial, "aborted", str(exc))
            raise EngineError(f"trial {trial.index}: {exc}") from exc
        except BaseException as exc:  # SIGTERM, Ctrl-C twice, a bug: end the trial, go up
            self._end(trial, "interrupted", _why(exc))
            raise
        note = self._end(trial, status)
        return TrialOutcome(trial.index, status, settle_s, note)

    def _end(self, trial: Trial, status: str, why: str = "") -> str:
        """End the trial in the recorder and the ledger; its note (what happened on the way,
        then ``why`` it ended, once each)."""
        self._relays_off()
        self._sampling = False
        self._done_plan_s += self._planned(trial.index) - self._plan_left(self.clock.now_s)
        note = "; ".join([*self._notes, *([why] if why and why not in self._notes else [])])
        conditions = {"note": note} if note else {}
        if self._placed is not None:  # where the live placement left the purifier
            conditions.update(purifier_row=self._placed[0], purifier_col=self._placed[1])
        self.recorder.end_trial(trial.index, status, conditions=conditions or None)
        if self.ledger is not None:
            self.ledger.trial_end(trial.index, status, note)
        return note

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
        purifier = trial.purifier
        steps: list[tuple[str, str, Callable[[], Any]]] = [
            ("cougher.rover", f"cell {list(trial.cough_cell)} heading {trial.orientation}",
             lambda: self._goto("cougher", trial.cough_cell, trial.orientation))]
        if purifier.power and not purifier.policy:
            steps.append(("purifier.rover", f"cell {list(purifier.cell)}",
                          lambda: self._goto("purifier", purifier.cell, "N")))
        if "purifier.fan" in self.devices:
            steps.append(("purifier.fan", f"on, fan {purifier.fan}" if purifier.power else "off",
                          lambda: self._device("purifier.fan").set(purifier.power, purifier.fan)))
        if "ac" in self.devices:
            steps.append(("ac", trial.ac.label(),
                          lambda: self._device("ac").set(trial.ac.power, trial.ac.fan)))
        for role, detail, act in steps:
            command = "goto" if role.endswith("rover") else "set"
            self.recorder.event(role, command, detail, trial=trial.index)
            while True:
                try:
                    act()
                    break
                except DeviceError as exc:
                    self.recorder.event(role, "error", str(exc), trial=trial.index)
                    problem = _unreachable(self.devices.get(role))
                    if problem is None:
                        raise _TrialEnd("aborted", str(exc)) from exc
                    # its node went away: wait for it, then do this step again
                    self._pause(trial, f"{problem}: {role} unreachable",
                                waiting_for=self.devices[role])
            self.recorder.event(role, "ack", detail, trial=trial.index)
            self._check(trial)

    def _goto(self, agent: str, cell: tuple[int, int], heading: str) -> None:
        pose = self._device(f"{agent}.rover").goto(cell, heading)
        if pose.x_m is None or pose.y_m is None:  # a rover that knows only its cell
            x_m, y_m = self.plan.testbed.cell_center_m(tuple(pose.cell))
            pose = replace(pose, x_m=x_m, y_m=y_m)
        self.recorder.pose(agent, pose)

    # ---- baseline, cough sequence, record ----------------------------------------------------
    def _record(self, trial: Trial) -> dict[str, float]:
        """Baseline, cough sequence and record; the baseline PM2.5 median per sensor."""
        start = -trial.cough.fog_s - trial.baseline_s
        self._origin = self.clock.now_s - start  # clock time of t = 0, the first cough
        self._start_sampling(self._origin + start)
        fog_at = -trial.cough.fog_s
        self._phase("baseline", fog_at)
        for action in relay_switches(trial):
            self._advance(self._origin + action.t_s, trial, precise=True)
            if self.status.phase != "cough":
                self._phase("cough", trial.cough.span_s)
            self._switch(trial, action, self._origin + action.t_s)
            if trial.purifier.policy and action.role == "cougher.compressor" \
                    and action.command == "off" and self.cough_detector is None:
                self._cough_heard(trial)
        self._phase("record", trial.record_s)
        self._advance(self._origin + trial.record_s, trial)
        baseline = {}
        for sensor in self._acq.sensors:
            values = self._acq.readings(sensor, until_s=self._origin + fog_at)
            if values:
                baseline[sensor] = float(np.median(values))
        return baseline

    def _switch(self, trial: Trial, action: Any, scheduled_s: float) -> None:
        on = action.command == "on"
        sent = self.clock.monotonic_ns()
        # "on" from before the attempt, "off" only once it worked: a relay whose switching
        # failed either way may be on, so the safety switch-off sends it off and records it
        self._relay_on[action.role] = on or self._relay_on.get(action.role, False)
        device = self._device(action.role)
        try:
            device.set(on)
            self._relay_on[action.role] = on
        except DeviceError as exc:
            problem = _unreachable(device)
            if problem is None:
                raise
            self.recorder.event(action.role, "error", str(exc), trial=trial.index)
            self._pause(trial, f"{problem}: {action.role} unreachable", waiting_for=device)
            return  # the rest of the sequence goes on after the pause, later by its length
        value = {"detail": action.detail,
                 "scheduled_ns": self.recorder.epoch_ns(round(scheduled_s * 1e9)),
                 "sent_ns": self.recorder.epoch_ns(sent)}
        self.recorder.event(action.role, action.command, value, trial=trial.index)
        if action.role == "cougher.compressor" and on:
            self.recorder.mark_cough(host_ns=sent,
                                     number=int(action.detail.split()[1].split("/")[0]))

    # ---- the live placement (docs/placement.md) ---------------------------------------------
    def _cough_heard(self, trial: Trial, cough: Any = None) -> None:
        """A cough of a policy trial is over: Algorithm 1 chooses a cell, the purifier rover
        drives there, the fan is set; each recorded. ``cough`` is a
        :class:`~aerosafe_daq.placement.CoughHeard`; by default the engine's own cough (the
        seam for a microphone detector, which would pass its time and localized cell)."""
        if not self._live:
            if "no placement policy" not in "".join(self._notes):
                self._notes.append("no placement policy given: the purifier stayed in place")
                self.recorder.event("placement", "none", self._notes[-1], trial=trial.index)
            return
        from ..placement.live import CoughHeard

        live = self.placement
        if cough is None:
            cough = CoughHeard(self.clock.now_s - self._origin, tuple(trial.cough_cell),
                               trial.orientation, "event")
        if live.sensor is not None and self._purifier_baseline is None:
            values = self._acq.readings(live.sensor, until_s=self._origin - trial.cough.fog_s)
            self._purifier_baseline = float(np.median(values)) if values else None
        role = "purifier.rover"
        try:
            here = tuple(self._device(role).pose().cell)
            decision = live.heard(trial, cough, here)
            self.recorder.event("placement", "decision", {**decision.to_dict(),
                                "heard": cough.source, "t_s": round(cough.t_s, 3)},
                                trial=trial.index)
            if decision.cell != here:
                detail = f"cell {list(decision.cell)} (policy)"
                self.recorder.event(role, "goto", detail, trial=trial.index)
                self._goto("purifier", decision.cell, "N")
                self.recorder.event(role, "ack", detail, trial=trial.index)
                if self.virtual:  # the trip took virtual time with no sample: not a silence
                    self._acq.forgive()
            self._placed = decision.cell
        except DeviceError as exc:
            self.recorder.event(role, "error", str(exc), trial=trial.index)
            raise _TrialEnd("aborted", f"placement: {exc}") from exc
        except AerosafeError as exc:  # a model that cannot answer: keep recording
            self._notes.append(f"placement failed: {exc}")
            self.recorder.event("placement", "error", str(exc), trial=trial.index)
            return
        command = live.fan_after_cough()
        if command is not None:
            self._fan_set(trial, command)

    def _on_audio(self, block: Any, samplerate: int) -> None:
        """The microphone's callback: the block into the recording and the cough detector."""
        self.recorder.audio("array", block, samplerate)
        if self.cough_detector is not None:
            self.cough_detector.feed(block)

    def _heard_by_microphone(self, trial: Trial) -> None:
        """The coughs the detector heard since the last look: in a policy trial, each
        localized one goes to the live placement (the detector recorded them all)."""
        from ..placement.live import CoughHeard

        for cough in self.cough_detector.take():
            if not (trial.purifier.policy and self._sampling) or cough.cell is None:
                continue
            self._cough_heard(trial, CoughHeard(cough.t_s - self._origin, tuple(cough.cell),
                                                trial.orientation, "microphone"))

    def _fan_tick(self, trial: Trial) -> None:
        """The live placement's fan policy (each time the engine looks)."""
        live, excess = self.placement, None
        if live.sensor is not None and self._purifier_baseline is not None:
            value = self._acq.latest().get(live.sensor)
            excess = None if value is None else value - self._purifier_baseline
        command = live.fan(self.clock.now_s - self._origin, excess)
        if command is not None:
            self._fan_set(trial, command)

    def _fan_set(self, trial: Trial, command: Any) -> None:
        detail = f"on, fan {command.fan}" if command.power else "off"
        self.recorder.event("purifier.fan", "set", {"detail": detail, "reason": command.reason},
                            trial=trial.index)
        try:
            self._device("purifier.fan").set(command.power, command.fan)
        except DeviceError as exc:  # the fan policy saves power; the trial goes on
            self._notes.append(f"fan policy: {exc}")
            self.recorder.event("purifier.fan", "error", str(exc), trial=trial.index)
            return
        self.recorder.event("purifier.fan", "ack", detail, trial=trial.index)

    def _settle(self, trial: Trial, baseline: dict[str, float]) -> float:
        """Sample on until every sensor is back within the band for the hold, or timeout."""
        rule = trial.settle
        if rule.until == "none" or not baseline:
            return 0.0
        began = self.clock.now_s
        self._phase("settle", rule.timeout_s, relative_to=began)
        calm_since: float | None = None
        while self.clock.now_s - began < rule.timeout_s - 1e-9:
            self._advance(self.clock.now_s + SAMPLE_PERIOD_S, trial)
            latest = self._acq.latest()
            inside = all(abs(value - baseline.get(sensor, value)) <= rule.within_ug_m3
                         for sensor, value in latest.items())
            now = self.clock.now_s
            calm_since = (calm_since if calm_since is not None else now) if inside else None
            if calm_since is not None and now - calm_since >= rule.hold_s:
                self.recorder.event("engine", "settled", f"{now - began:.0f} s",
                                    trial=trial.index)
                return now - began
        self.recorder.event("engine", "settle timeout", f"{rule.timeout_s:g} s",
                            trial=trial.index)
        self._notes.append(f"settle timed out after {rule.timeout_s:g} s")
        return rule.timeout_s

    # ---- time, sampling and interlocks -------------------------------------------------------
    def _phase(self, name: str, until_s: float, relative_to: float | None = None) -> None:
        base = self._origin if relative_to is None else relative_to
        now = self.clock.now_s
        self.status.update(phase=name, phase_ends_s=base + until_s, now_s=now)
        self.status.update(eta_s=self._eta(now))

    def _start_sampling(self, first_tick_s: float) -> None:
        self._sampling = True
        self._next_tick = first_tick_s
        if self.virtual:  # virtual time stood still for the sensors during the setup
            self._acq.forgive()

    def _advance(self, when_s: float, trial: Trial, *, precise: bool = False) -> None:
        """Wait until ``when_s`` on the clock, sampling (virtual clock) and watching the
        interlocks on the way. A pause moves ``when_s`` on by its length."""
        while True:
            when_s += self._check(trial)
            now = self.clock.now_s
            if now >= when_s - 1e-9:
                return
            if self.virtual:
                if self._sampling and self._next_tick <= now + 1e-9:
                    self._acq.poll()
                    self._next_tick += SAMPLE_PERIOD_S
                    continue
                step = when_s - now
                if self._sampling:
                    step = min(step, self._next_tick - now)
                self.clock.sleep(step)
            else:
                wait = when_s - now  # in steps of at most 0.2 s, to notice a pause or stop
                if not precise:
                    self.clock.sleep(min(wait, 0.2))
                elif wait > SPIN_S:
                    self.clock.sleep(min(wait - SPIN_S, 0.2))
                else:
                    time.sleep(0)  # the last SPIN_S before a relay edge: poll the clock
            now = self.clock.now_s
            stale = ({s: now - st.last_seen_s for s, st in self._acq.sensors.items()
                      if now - st.last_seen_s > STALE_S} if self._sampling else {})
            self.status.update(now_s=now, eta_s=self._eta(now), stale=stale)
            if self._live and self._sampling:
                self._fan_tick(trial)
            if self.cough_detector is not None:
                self._heard_by_microphone(trial)

    def _check(self, trial: Trial) -> float:
        """Act on a stop or pause request or a silent sensor; the seconds the run paused."""
        if self._stop_asked:
            raise RunTerminated(self._stop_asked)
        if self._pause_asked:
            self._pause_asked = False
            return self._pause(trial, "paused by the operator")
        for role, device in self._watched:
            problem = device.health()
            if problem:
                why = f"{problem}: {role} unreachable"
                self.recorder.event("engine", "interlock", why, trial=trial.index)
                return self._pause(trial, why, waiting_for=device)
        if self._sampling:
            silent = self._acq.silent()
            if silent:
                sensor, seconds, error = silent[0]
                why = f"sensor {sensor} silent for {seconds:.0f} s" + (f" ({error})"
                                                                       if error else "")
                self.recorder.event("engine", "interlock", why, trial=trial.index)
                return self._pause(trial, why)
        return 0.0

    def _pause(self, trial: Trial, reason: str, waiting_for: Any = None) -> float:
        began = self.clock.now_s
        self._relays_off()
        phase = self.status.phase
        self._notes.append(reason + (" during the cough sequence (cut short)"
                                     if phase == "cough" else ""))
        self.recorder.event("engine", "paused", reason, trial=trial.index)
        self.status.update(phase="paused", message=reason)
        answer = self._wait_back(waiting_for) if waiting_for is not None else None
        if answer is None:
            answer = self.ask(reason)
        if answer not in ANSWERS:
            answer = "abort"
        self.recorder.event("engine", "pause answer", answer, trial=trial.index)
        self.status.update(phase=phase)
        paused = self.clock.now_s - began
        self._paused_s += paused  # the ETA's pace leaves the pause out
        if answer == "abort":
            raise RunAborted(f"trial {trial.index}: {reason}; the run was stopped")
        if answer == "skip":
            raise _TrialEnd("skipped", reason)
        silent = [sensor for sensor, _, _ in self._acq.silent()]
        self._acq.forgive()
        for sensor in silent:  # the operator goes on without it for this trial
            self._acq.excuse(sensor)
        self._origin += paused
        self._next_tick += paused
        return paused

    def _wait_back(self, device: Any) -> str | None:
        """Wait up to ``node_wait_s`` for a remote device to be reachable again: ``resume``
        when it is (every remote device, and a reading from each remote sensor since), None
        when it is not (the operator is asked then). A stop request ends the wait; a pause
        request (Ctrl-C) asks the operator at once."""
        deadline = self.clock.now_s + self.node_wait_s
        back_at: float | None = None
        while self.clock.now_s < deadline:
            if self._stop_asked:
                raise RunTerminated(self._stop_asked)
            if self._pause_asked:
                self._pause_asked = False
                return None
            if any(d.health() for _, d in self._watched):
                back_at = None
            elif back_at is None:
                back_at = self.clock.now_s
                self.recorder.event("engine", "device back",
                                    f"{getattr(device, 'role', 'the device')} reachable")
            elif self._remote_sensors_read_since(back_at):
                return "resume"
            self.clock.sleep(0.1)
        return None

    def _remote_sensors_read_since(self, since_s: float) -> bool:
        remote = {role.partition(".")[2] for role, _ in self._watched
                  if role.startswith("sensors.")}
        return all(self._acq.sensors[s].last_seen_s > since_s for s in remote
                   if s in self._acq.sensors)

    def _on_sample(self, sensor: str, sample: PmSample) -> None:
        self.recorder.pm(sensor, sample, device_ns=getattr(sample, "node_ns", None))
        self.status.reading(sensor, sample.pm2_5)

    def _on_sensor_error(self, sensor: str, message: str | None) -> None:
        self.recorder.event(f"sensors.{sensor}", "error" if message else "back", message)
        if message:
            self.status.update(message=f"{sensor}: {message}")

    def _update_eta(self, todo: set[int]) -> None:
        self._eta_rest = sum(self._planned(i) for i in todo)
        self.status.update(eta_s=self._eta(self.clock.now_s) if todo else 0.0)

    def _planned(self, index: int | None) -> float:
        """The plan's seconds for a trial (its upper bound: the settle to its timeout)."""
        planned = self._estimates.get(index) if index is not None else None
        return planned.max_s if planned is not None else 0.0

    def _plan_left(self, now: float) -> float:
        """The plan's seconds left of the running trial, from the phase it is in."""
        index = self.status.trial
        planned = self._estimates.get(index) if index is not None else None
        if planned is None:
            return 0.0
        phase = self.status.phase
        if phase == "settle":
            return max(0.0, (self.status.phase_ends_s or now) - now)
        if phase in ("baseline", "cough", "record"):  # on the clock from the first cough
            return max(0.0, self._origin + planned.record_s - now) + planned.settle_max_s
        return (max(0.0, planned.travel_s - (now - self._began)) + planned.baseline_s
                + planned.fog_s + planned.record_s + planned.settle_max_s)

    def _eta(self, now: float) -> float:
        """The rest of the run at the pace so far (:func:`~.status.eta_s`)."""
        left = self._plan_left(now)
        done = self._done_plan_s + self._planned(self.status.trial) - left
        elapsed = now - self._run_began - self._paused_s
        return eta_s(left + self._eta_rest, done, elapsed, at_least_s=left)

    def _relays_off(self) -> None:
        """Every relay off; the ones that were on are recorded as switched off for safety."""
        for role in RELAY_ROLES:
            device = self.devices.get(role)
            if device is None:
                continue
            try:
                device.set(False)
            except DeviceError as exc:
                with contextlib.suppress(Exception):
                    self.recorder.event(role, "error", f"could not switch off: {exc}")
                continue
            if self._relay_on.pop(role, False):
                with contextlib.suppress(Exception):  # the recorder may be gone already
                    self.recorder.event(role, "off", {"detail": "safety"})
