"""A whole run, composed: the plan, its devices, the clock, the recorder, the ledger, the engine.

This is what ``aerosafe run`` does and what a notebook calls::

    import aerosafe_daq as aero

    session = aero.run("quickstart", out="datasets/qs")     # a shipped protocol, on the sim
    session.pm.head()                                       # pandas frames: .pm .events .trials
    session = aero.resume("datasets/qs")                    # after a stop: the trials not done

:func:`run` and :func:`resume` return the recorded :class:`~aerosafe_daq.recording.Session`.
A run that was stopped (Ctrl-C, SIGTERM, SIGHUP, "abort" at a pause) raises
:class:`RunStopped`, which names the session folder: everything recorded up to the stop is
there. Trials an interlock aborted are not an exception: they show in ``session.trials`` and
:func:`resume` runs them again. Every relay is off on each of these ways out.

:func:`execute` is the layer underneath, for callers that show the run themselves (the CLI's
live panel): it takes a :class:`~aerosafe_daq.orchestrator.status.RunStatus` to update and
returns a :class:`RunReport` instead of raising.
"""

from __future__ import annotations

import contextlib
import getpass
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..errors import AerosafeError
from ..files import MAX_JSON_BYTES, FileProblem, output_dir, read_json_object
from .engine import EngineError, RunTerminated
from .ledger import LEDGER_NAME, Ledger
from .status import RunStatus

if TYPE_CHECKING:
    from ..protocol import Plan
    from ..recording import Session

CLOCKS = ("auto", "sim", "real")
ENDING_SIGNALS = tuple(getattr(signal, name) for name in ("SIGTERM", "SIGHUP", "SIGQUIT")
                       if hasattr(signal, name))
"""Signals that end a run with every relay off at once (SIGINT pauses or interrupts)."""


class RunError(AerosafeError, ValueError):
    """A run cannot start as asked (a bad option, a session folder in the way)."""


class RunStopped(AerosafeError, RuntimeError):
    """The run stopped before its end; ``session`` is the folder holding what was recorded."""

    def __init__(self, reason: str, session: Path, report: RunReport | None = None):
        self.reason, self.session, self.report = reason, Path(session), report
        super().__init__(f"run stopped ({reason}); what was recorded is in {session}; carry "
                         f"on with aerosafe run --resume {session}")


@dataclass
class RunReport:
    """How a run ended: the session folder, each trial's outcome, the ledger's state."""

    plan: Plan
    session: Path
    outcomes: list = field(default_factory=list)
    ledger: Ledger | None = None
    stopped: str | None = None
    """Why the run stopped before its end (None: it ran to the end)."""
    started: bool = True
    """False when it stopped before the first trial: nothing was recorded."""

    @property
    def done(self) -> int:
        status = self.ledger.state.status if self.ledger is not None else {}
        return sum(status.get(t.index) == "done" for t in self.plan.trials)

    @property
    def unfinished(self) -> list[int]:
        if self.ledger is None:
            return [t.index for t in self.plan.trials]
        return self.ledger.state.unfinished([t.index for t in self.plan.trials])


# -- the public calls ----------------------------------------------------------------------------
def run(protocol: str | Path | Plan, *, devices: str | Path | None = None,
        out: str | Path | None = None, clock: str = "auto", operator: str | None = None,
        placement_model: str | Path | None = None, cough_model: str | Path | None = None,
        view: bool = False, ask: Callable[[str], str] | None = None,
        confirm: Callable[[str], None] | None = None,
        progress: Callable[[str], None] | None = print) -> Session:
    """Run every trial of ``protocol`` (a file, a shipped protocol's name, or a loaded Plan)
    and return the recorded session.

    ``devices``: a device profile instead of the protocol's (a path or a shipped name, e.g.
    ``"sim"``). ``out``: the session folder (default ``datasets/<protocol>-<UTC time>``).
    ``clock``: ``auto`` (virtual when every device is simulated), ``sim`` or ``real``.
    ``ask(reason) -> "resume" | "skip" | "abort"`` answers a pause (default: ask at a
    terminal, abort without one); ``confirm(message)`` is a protocol's prompt (default: on the
    sim, say it and go on; on real devices, wait for Enter). ``progress`` gets each line the
    engine reports (None: quiet).
    """
    plan, given = prepare(protocol, devices=devices, clock=clock, operator=operator,
                          placement_model=placement_model, cough_model=cough_model)
    report = execute(plan, Path(out) if out is not None else None, clock, given,
                     resume=False, view=view, ask=ask, confirm=confirm, progress=progress)
    return _finished(report)


def resume(session: str | Path, *, view: bool = False, ask: Callable[[str], str] | None = None,
           confirm: Callable[[str], None] | None = None,
           progress: Callable[[str], None] | None = print) -> Session:
    """Carry on a stopped session at the trials its ledger does not show as done or skipped;
    returns the session (unchanged when nothing was left to run)."""
    plan, folder, clock, given = resumed(Path(session))
    report = execute(plan, folder, clock, given, resume=True, view=view, ask=ask,
                     confirm=confirm, progress=progress)
    return _finished(report)


def _finished(report: RunReport) -> Session:
    from ..recording import Session

    if report.stopped:
        raise RunStopped(report.stopped, report.session, report)
    return Session(report.session)


# -- the parts -----------------------------------------------------------------------------------
def prepare(protocol: str | Path | Plan, *, devices: str | Path | None = None,
            clock: str = "auto", operator: str | None = None,
            placement_model: str | Path | None = None,
            cough_model: str | Path | None = None) -> tuple[Plan, dict[str, Any]]:
    """The checked plan and what session.json records of how it was asked for."""
    from ..protocol import Plan, load_protocol

    if clock not in CLOCKS:
        raise RunError(f"clock {clock!r}: use one of {', '.join(CLOCKS)}")
    if isinstance(protocol, Plan):
        plan = protocol
        if devices is not None:
            raise RunError("devices: give a protocol file to load with another profile, or "
                           "load the Plan with load_protocol(path, devices)")
    else:
        plan = load_protocol(protocol, devices)
    given = {"protocol_file": plan.files.get("protocol_file"),
             "devices_file": plan.files.get("devices_file"), "clock_mode": clock,
             "operator": operator or _login(),
             "placement_model": str(Path(placement_model).resolve()) if placement_model
             else None,
             "cough_model": str(Path(cough_model).resolve()) if cough_model else None}
    return plan, given


def resumed(session: Path) -> tuple[Plan, Path, str, dict[str, Any]]:
    """The plan of a session to resume, checked to be the one it started with."""
    from ..protocol import load_protocol

    meta_path = session / "session.json"
    try:
        meta = read_json_object(meta_path, MAX_JSON_BYTES)
    except OSError as exc:  # FileProblem among them
        raise RunError(f"{meta_path}: not a session to resume ({exc})") from None
    if not (session / LEDGER_NAME).exists():
        raise RunError(f"{session}: this session has no ledger; it cannot be resumed")
    if not meta.get("protocol_file"):
        raise RunError(f"{session}: its session.json names no protocol file (a Plan built in "
                       "code, not loaded from a file); it cannot be reloaded to resume")
    for key in ("protocol_file", "devices_file", "clock_mode", "protocol_hash"):
        if meta.get(key) is not None and not isinstance(meta[key], str):
            raise RunError(f"{meta_path}: {key} is a {type(meta[key]).__name__}, not text; "
                           "not a session.json aerosafe wrote")
    plan = load_protocol(meta["protocol_file"], meta.get("devices_file"))
    if plan.protocol_hash != meta.get("protocol_hash"):
        raise RunError(f"{meta['protocol_file']}: the protocol, its testbed or its device "
                       "profile changed since the session started; resume needs them as "
                       "they were (or start a new session)")
    given = {k: meta.get(k) for k in ("protocol_file", "devices_file", "clock_mode",
                                      "placement_model", "cough_model")}
    return plan, session, meta.get("clock_mode") or "auto", given


def execute(plan: Plan, out: Path | None, clock_mode: str, given: dict, *, resume: bool,
            view: bool = False, ask: Callable[[str], str] | None = None,
            confirm: Callable[[str], None] | None = None,
            progress: Callable[[str], None] | None = print,
            status: RunStatus | None = None,
            shown: contextlib.AbstractContextManager | None = None,
            pause_on_interrupt: bool = False) -> RunReport:
    """Open the devices, record, run the engine; close everything, relays off, on any way out.

    ``status`` is updated as the run goes (a live panel reads it); ``shown`` is entered around
    the engine's run (the panel itself). ``pause_on_interrupt``: Ctrl-C pauses and asks
    (``ask``) instead of interrupting; a second Ctrl-C while paused interrupts.
    """
    from ..devices.registry import context_for, open_device, profile_roles
    from ..recording import Recorder
    from ..remote.client import links
    from .engine import Engine

    say = progress or (lambda line: None)
    if view:
        from ..viz.rerun_scene import rerun

        rerun()  # not installed: say so now, before any device moves
    profile, testbed = plan.profile, plan.testbed
    placement = _placement(plan, given.get("placement_model"))  # before anything moves
    cough_model = _cough_model(given.get("cough_model"), profile)
    roles = profile_roles(profile, [s.id for s in testbed.sensors])
    status = status if status is not None else RunStatus(protocol=plan.name)
    confirm = confirm or terminal_confirm(profile.all_simulated)
    ask = ask or terminal_ask
    context = replace(context_for(profile, testbed, plan.seed, real_time={
        "auto": None, "sim": False, "real": True}[clock_mode]), operator=_Operator(confirm))
    clock, world = context.clock, context.world
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(clock.time_ns() / 1e9))
    session = out or Path("datasets") / f"{plan.name}-{stamp}"
    if not resume and (session / LEDGER_NAME).exists():
        raise RunError(f"{session} already holds a session: resume it with "
                       f"aerosafe run --resume {session}, or choose another --out")
    ledger = Ledger(session)  # writes nothing until the run starts
    todo = ledger.state.unfinished([t.index for t in plan.trials])
    report = RunReport(plan, session, ledger=ledger)
    if resume and not todo:
        say(f"session {session}: every trial is done or skipped; nothing to resume")
        return report
    if resume:
        _continue_clock(clock, session)
    status.update(session=str(session))
    try:  # before any device opens: a run must not start without a place to record
        output_dir(session)
    except FileProblem as exc:
        raise RunError(f"--out {exc}") from None
    engine = None
    with _signals(lambda: engine, pause_on_interrupt), contextlib.ExitStack() as stack:
        try:
            opened = {}
            for role, entry in roles:
                opened[role] = stack.enter_context(open_device(role, entry, context))
            session.mkdir(parents=True, exist_ok=True)
            meta = {"protocol": plan.protocol.model_dump(mode="json"),
                    "protocol_hash": plan.protocol_hash, "seed": plan.seed, **given,
                    "testbed": testbed.model_dump(mode="json"),
                    "device_profile": profile.model_dump(mode="json"),
                    "sensors": {r: d.describe().to_dict() for r, d in opened.items()
                                if r.startswith("sensors.")},
                    "realised_order": [t.index for t in plan.trials]}
            remote = links(opened)
            if remote:
                meta["nodes"] = {name: {"broker": link.config.url, "boot": node.boot,
                                        "clock_offset_ns": node.offset_ns,
                                        "rtt_ns": node.rtt_ns}
                                 for link in remote for name, node in link.nodes.items()
                                 if node.users}
            live = _live_view(stack, testbed, session, "microphone" in opened, say) \
                if view else None
            recorder = stack.enter_context(Recorder(
                session, meta=meta, clock=clock, resume=resume,
                attempt_of=lambda trial: ledger.state.attempts.get(trial)))
            for link in remote:  # nodes going offline and back, clock probes: events
                link.listeners.append(lambda source, kind, value, host_ns, r=recorder:
                                      r.event(source, kind, value, host_ns=host_ns))
            for name, info in meta.get("nodes", {}).items():
                recorder.event(f"nodes.{name}", "clock", info)
            if live is not None:
                recorder.subscribe(live)
            ledger.run(resume=resume, trials=todo)
            limits = {role.partition(".")[2]: float(getattr(entry, "silent_limit", 10.0))
                      for role, entry in roles if role.startswith("sensors.")}
            engine = Engine(plan, opened, clock, recorder, world=world, ledger=ledger,
                            only=todo, confirm=confirm, ask=ask, progress=say,
                            silent_limits=limits, status=status, placement=placement,
                            node_wait_s=float(profile.broker.node_wait) if profile.broker
                            else 600.0,
                            cough_detector=_cough_detector(cough_model, opened, testbed,
                                                           recorder, clock))
            if resume:
                say(f"resuming {session}: {len(todo)} of {len(plan.trials)} trials to run "
                    f"(trials {', '.join(str(i) for i in todo)})")
            with shown if shown is not None else contextlib.nullcontext():
                engine.run()
        except EngineError as exc:  # an answer to a pause, a relay that failed, a signal
            report.stopped = str(exc)
        except KeyboardInterrupt:
            report.stopped = "interrupted"
    report.started = engine is not None
    if engine is not None:
        report.outcomes = list(engine.outcomes)
    return report


def _continue_clock(clock, session: Path) -> None:
    """A resumed session's virtual time goes on after its recording's last stamp (a fresh
    sim clock starts at the wall time, which the first run's virtual time ran ahead of).
    The real clock is the host's and is left as it is."""
    from ..clock import SimClock
    from ..recording.salvage import last_stamp_ns

    if isinstance(clock, SimClock):
        last = last_stamp_ns(session)
        if last is not None:
            clock.continue_after(last)


# -- the operator at a terminal ------------------------------------------------------------------
def terminal_ask(reason: str) -> str:
    """The operator's answer at a pause; an unattended run (no terminal) stops."""
    if not sys.stdin.isatty():
        print(f"paused: {reason}; no operator at a terminal, so the run stops",
              file=sys.stderr)
        return "abort"
    while True:
        try:
            answer = input(f"paused: {reason}. [r]esume, [s]kip trial, [a]bort? ").strip()
        except EOFError:
            return "abort"
        for choice in ("resume", "skip", "abort"):
            if answer and choice.startswith(answer.lower()):
                return choice


def terminal_confirm(simulated: bool) -> Callable[[str], None]:
    """A protocol's prompt: on the simulated testbed said and passed; else wait for Enter."""
    if simulated:
        return lambda message: print(f"prompt (simulated testbed, going on): {message}")

    def wait(message: str) -> None:
        input(f"{message} " if "Enter" in message else f"{message} [Enter] ")

    return wait


class _Operator:
    """The person at the testbed, for devices that need a hand (the manual AC)."""

    def __init__(self, confirm: Callable[[str], None]):
        self.confirm = confirm


def _login() -> str | None:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return None


# -- optional parts of a run ---------------------------------------------------------------------
def _live_view(stack: contextlib.ExitStack, testbed, session: Path, audio: bool, say):
    """A live Rerun view of the run, to subscribe to its recorder. Opened before the recorder,
    so it closes after it (everything recorded has been shown)."""
    from ..viz.live import open_live_view

    live, where = open_live_view(testbed, session, mics=["array"] if audio else [])
    say(where)
    stack.callback(live.close)
    return live


def _cough_model(model_dir: str | None, profile):
    """The classifier of ``cough_model`` (none: ``None``), loaded before anything moves or
    any session folder is made, so a bad run folder costs nothing."""
    if not model_dir:
        return None
    if profile.microphone is None:
        raise RunError("--cough-model needs a microphone in the device profile (e.g. "
                       "devices/sim-audio.yaml)")
    from ..audio.pretrained import load_detector

    return load_detector(Path(model_dir))


def _cough_detector(model, opened: dict, testbed, recorder, clock):
    """The live cough detector of ``cough_model`` on the microphone (none: ``None``)."""
    if model is None:
        return None
    from ..audio.live import LiveDetector
    from ..clock import SimClock

    return LiveDetector(model, opened["microphone"].samplerate, testbed=testbed,
                        recorder=recorder, threaded=not isinstance(clock, SimClock))


def _placement(plan, model_dir: str | None):
    """The live placement of the plan's ``purifier: {cell: policy}`` trials (none: ``None``)."""
    if not any(t.purifier.power and t.purifier.policy for t in plan.trials):
        return None
    from ..placement import live_placement

    return live_placement(plan, model_dir)


@contextlib.contextmanager
def _signals(engine: Callable[[], Any], pause_on_interrupt: bool) -> Iterator[None]:
    """SIGTERM, SIGHUP (a closed terminal, a dropped SSH session) and SIGQUIT switch every
    relay off at once and end the run, recording finished. Ctrl-C interrupts; with
    ``pause_on_interrupt`` it pauses the engine instead (a second Ctrl-C while paused, or one
    before the run starts, interrupts)."""
    from ..devices import relay

    def on_int(signum, frame):
        running = engine()
        if not pause_on_interrupt or running is None or running.status.phase == "paused":
            raise KeyboardInterrupt
        running.request_pause()

    def on_end(signum, frame):
        relay.all_off()  # first of all, wherever the engine is
        name = signal.Signals(signum).name
        running = engine()
        if running is None or running.status.phase in ("paused", "prompt"):
            raise RunTerminated(f"ended by {name}")  # not started, or waiting for an answer
        running.request_stop(f"ended by {name}")  # at its next look, between two steps

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {signal.SIGINT: signal.signal(signal.SIGINT, on_int)}
    for signum in ENDING_SIGNALS:
        old[signum] = signal.signal(signum, on_end)
    try:
        yield
    finally:
        for signum, handler in old.items():
            signal.signal(signum, handler)
