"""``aerosafe run PROTOCOL``: run a protocol's trials and record a session.

``aerosafe run --resume SESSION`` carries on a session that crashed or was stopped, at the
first trial its ledger does not show as done. Ctrl-C pauses and asks (resume, skip the trial,
abort); SIGTERM ends the run with every relay off and the recording finished. ``--view``
streams the run to a Rerun viewer as it is recorded (and saves it as ``SESSION/live.rrd``).
"""

from __future__ import annotations

import contextlib
import json
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import typer

from ..devices.registry import context_for, open_device, profile_roles
from ..orchestrator.engine import EngineError, RunTerminated
from ..orchestrator.ledger import LEDGER_NAME, Ledger
from ..protocol import load_protocol
from ..remote.client import links
from .common import ArgumentError, console, reporting

CLOCKS = ("auto", "sim", "real")


def register(root: typer.Typer) -> None:
    root.command("run")(run)


def run(
    protocol: Path | None = typer.Argument(None, help="The protocol file (not with --resume)."),
    devices: Path | None = typer.Option(None, "--devices", help="Device profile to use instead "
                                        "of the protocol's."),
    out: Path | None = typer.Option(None, help="Session folder (default "
                                    "datasets/<protocol>-<UTC time>)."),
    clock: str = typer.Option("auto", help="auto: virtual when every device is simulated, "
                              "real otherwise; sim; real (run the sim at the lab's pace)."),
    resume: Path | None = typer.Option(None, "--resume", help="Carry on this session at its "
                                       "first unfinished trial."),
    operator: str | None = typer.Option(None, help="Who runs the experiment, for session.json "
                                        "(default: the login name)."),
    view: bool = typer.Option(False, "--view", help="Watch the run live in Rerun (needs the "
                              "viz extra)."),
    placement_model: Path | None = typer.Option(
        None, "--placement-model", help="Run folder of the model Algorithm 1 uses in the "
        "purifier: {cell: policy} trials (default: the built-in compartment model of "
        "chamber-3x3)."),
    cough_model: Path | None = typer.Option(
        None, "--cough-model", help="Run folder of aerosafe cough train: detect coughs live "
        "in the microphone's audio (events microphone/cough_detected) and place the policy "
        "trials' purifier from the cells they are heard from."),
) -> None:
    """Run every trial of a protocol on its devices and record the session."""
    with reporting():
        if clock not in CLOCKS:
            raise ArgumentError(f"--clock {clock!r}: use one of {', '.join(CLOCKS)}")
        if resume is not None:
            if protocol is not None or out is not None or devices is not None \
                    or placement_model is not None or cough_model is not None:
                raise ArgumentError("--resume takes the session folder only: the protocol, "
                                    "devices and clock are the session's own")
            code = _run(*_resumed(resume), resume=True, view=view)
        elif protocol is None:
            raise ArgumentError("name a protocol file (or --resume SESSION)")
        else:
            plan = load_protocol(protocol, devices)
            code = _run(plan, out, clock, {"protocol_file": str(protocol.resolve()),
                                           "devices_file": str(devices.resolve())
                                           if devices else None, "clock_mode": clock,
                                           "operator": operator or _login(),
                                           "placement_model": str(placement_model.resolve())
                                           if placement_model else None,
                                           "cough_model": str(cough_model.resolve())
                                           if cough_model else None},
                        resume=False, view=view)
    if code:
        raise typer.Exit(code)


def _login() -> str | None:
    import getpass

    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return None


def _resumed(session: Path):
    meta_path = session / "session.json"
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError) as exc:
        raise ArgumentError(f"{meta_path}: not a session to resume ({exc})") from None
    if not (session / LEDGER_NAME).exists() or not meta.get("protocol_file"):
        raise ArgumentError(f"{session}: this session has no ledger; it cannot be resumed")
    plan = load_protocol(meta["protocol_file"], meta.get("devices_file"))
    if plan.protocol_hash != meta.get("protocol_hash"):
        raise ArgumentError(f"{meta['protocol_file']}: the protocol, its testbed or its device "
                            "profile changed since the session started; resume needs them as "
                            "they were (or start a new session)")
    given = {k: meta.get(k) for k in ("protocol_file", "devices_file", "clock_mode",
                                      "placement_model", "cough_model")}
    return plan, session, meta.get("clock_mode") or "auto", given


def _run(plan, out: Path | None, clock_mode: str, given: dict, *, resume: bool,
         view: bool = False) -> int:
    from ..orchestrator import Engine, RunStatus
    from ..recording import Recorder
    from .display import LiveDisplay, grid_of

    if view:
        from ..viz.rerun_scene import rerun

        rerun()  # not installed: say so now, before any device moves

    profile, testbed = plan.profile, plan.testbed
    placement = _placement(plan, given.get("placement_model"))  # before anything moves
    cough_model = _cough_model(given.get("cough_model"), profile)
    roles = profile_roles(profile, [s.id for s in testbed.sensors])
    status = RunStatus(protocol=plan.name)
    display = LiveDisplay(status, console, grid=grid_of(testbed))
    operator = _Operator(_held(display, _confirm(profile.all_simulated)))
    context = replace(context_for(profile, testbed, plan.seed, real_time={
        "auto": None, "sim": False, "real": True}[clock_mode]), operator=operator)
    clock, world = context.clock, context.world
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(clock.time_ns() / 1e9))
    session = out or Path("datasets") / f"{plan.name}-{stamp}"
    if not resume and (session / LEDGER_NAME).exists():
        raise ArgumentError(f"{session} already holds a session: resume it with "
                            f"aerosafe run --resume {session}, or choose another --out")
    ledger = Ledger(session)  # writes nothing until the run starts
    todo = ledger.state.unfinished([t.index for t in plan.trials])
    if resume and not todo:
        print(f"session {session}: every trial is done or skipped; nothing to resume")
        return 0
    status.update(session=str(session))
    stopped, engine = None, None
    with _signals(lambda: engine), contextlib.ExitStack() as stack:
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
            live = _live_view(stack, testbed, session, "microphone" in opened) if view else None
            recorder = stack.enter_context(Recorder(session, meta=meta, clock=clock,
                                                    resume=resume))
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
                            only=todo, confirm=operator.confirm, ask=_held(display, _ask),
                            progress=print, silent_limits=limits, status=status,
                            placement=placement, node_wait_s=float(
                                profile.broker.node_wait) if profile.broker else 600.0,
                            cough_detector=_cough_detector(cough_model, opened, testbed,
                                                           recorder, clock))
            if resume:
                print(f"resuming {session}: {len(todo)} of {len(plan.trials)} trials to run "
                      f"(trials {', '.join(str(i) for i in todo)})")
            with display if console.is_terminal else contextlib.nullcontext():
                engine.run()
        except EngineError as exc:  # an answer to a pause, a relay that failed, SIGTERM
            stopped = str(exc)
            if engine is None:  # SIGTERM before the first trial: nothing was recorded
                print(f"run {stopped} before it started", file=sys.stderr)
                return 1
        except KeyboardInterrupt:
            stopped = "interrupted"
            if engine is None:  # before the first trial: nothing was recorded
                print(f"run {stopped} before it started", file=sys.stderr)
                return 1
    return _summary(plan, session, engine, stopped)


def _live_view(stack: contextlib.ExitStack, testbed, session: Path, audio: bool):
    """A live Rerun view of the run, to subscribe to its recorder. Opened before the recorder,
    so it closes after it (everything recorded has been shown)."""
    from ..viz.live import open_live_view

    live, where = open_live_view(testbed, session, mics=["array"] if audio else [])
    print(where)
    stack.callback(live.close)
    return live


def _cough_model(model_dir: str | None, profile):
    """The classifier of ``--cough-model`` (none: ``None``), loaded before anything moves or
    any session folder is made, so a bad run folder costs nothing."""
    if not model_dir:
        return None
    if profile.microphone is None:
        raise ArgumentError("--cough-model needs a microphone in the device profile (e.g. "
                            "devices/sim-audio.yaml)")
    from ..audio.pretrained import load_detector

    return load_detector(Path(model_dir))


def _cough_detector(model, opened: dict, testbed, recorder, clock):
    """The live cough detector of ``--cough-model`` on the microphone (none: ``None``)."""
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


def _summary(plan, session: Path, engine, stopped: str | None) -> int:
    """What happened, where it is, and what to do next; the exit code."""
    state = engine.ledger.state
    done = sum(state.status.get(t.index) == "done" for t in plan.trials)
    print(f"session {session}: {done} of {len(plan.trials)} trials done "
          f"(pm.parquet, events.parquet, trials.parquet, recording.mcap)")
    for outcome in engine.outcomes:
        if outcome.status != "done":
            print(f"  trial {outcome.index}: {outcome.status} ({outcome.note})")
    if stopped:
        print(f"run stopped: {stopped}\ncarry on with: aerosafe run --resume {session}",
              file=sys.stderr)
        return 1
    unfinished = state.unfinished([t.index for t in plan.trials])
    if unfinished:  # aborted by an interlock: the operator fixes the cause and resumes
        print(f"to run trials {', '.join(map(str, unfinished))} again: "
              f"aerosafe run --resume {session}")
        return 1
    print(f"next: read it in Python with aerosafe_daq.recording.Session('{session}')"
          " (.pm, .events, .trials; see docs/running.md)")
    return 0


class _Operator:
    """The person at the testbed, for devices that need a hand (the manual AC)."""

    def __init__(self, confirm):
        self.confirm = confirm


def _held(display, ask):
    """``ask`` with the live panel held while the operator answers at the terminal. Off a
    terminal the panel is not shown: the engine's progress lines are the log."""
    def held(message: str):
        if not console.is_terminal:
            return ask(message)
        with display.suspended():
            return ask(message)

    return held


@contextlib.contextmanager
def _signals(engine) -> Iterator[None]:
    """Ctrl-C pauses the engine (``engine()`` gives it; a second Ctrl-C while paused, or one
    before the run starts, interrupts); SIGTERM switches every relay off at once and ends the
    run, recording finished."""
    from ..devices import relay

    def on_int(signum, frame):
        running = engine()
        if running is None or running.status.phase == "paused":
            raise KeyboardInterrupt
        running.request_pause()

    def on_term(signum, frame):
        relay.all_off()  # first of all, wherever the engine is
        running = engine()
        if running is None or running.status.phase in ("paused", "prompt"):
            raise RunTerminated("ended by SIGTERM")  # not started, or waiting for an answer
        running.request_stop("ended by SIGTERM")  # at its next look, between two steps

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = signal.signal(signal.SIGINT, on_int), signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old[0])
        signal.signal(signal.SIGTERM, old[1])


def _ask(reason: str) -> str:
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


def _confirm(simulated: bool):
    if simulated:
        return lambda message: print(f"prompt (simulated testbed, going on): {message}")

    def ask(message: str) -> None:
        # the CLI, not a driver, asks the operator
        input(f"{message} " if "Enter" in message else f"{message} [Enter] ")

    return ask
