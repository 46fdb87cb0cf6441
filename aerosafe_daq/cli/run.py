"""``aerosafe run PROTOCOL``: run a protocol's trials and record a session.

``aerosafe run --resume SESSION`` carries on a session that crashed or was stopped, at the
first trial its ledger does not show as done. Ctrl-C pauses and asks (resume, skip the trial,
abort); SIGTERM, SIGHUP or SIGQUIT ends the run with every relay off and the recording
finished. ``--view`` streams the run to a Rerun viewer as it is recorded (and saves it as
``SESSION/live.rrd``). The run itself is the library's (``aerosafe_daq.run``, in
:mod:`aerosafe_daq.orchestrator.runner`); this module adds the live panel, the operator's
questions at the terminal and the summary.
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from ..orchestrator import runner
from .common import ArgumentError, console, examples_epilog, reporting


def register(root: typer.Typer) -> None:
    root.command("run", epilog=examples_epilog(
        "aerosafe run quickstart --out datasets/qs      # a shipped protocol, by name",
        "aerosafe run mylab/protocols/grid-sweep.yaml --clock real --view",
        "aerosafe run --resume datasets/qs"))(run)


def run(
    protocol: Path | None = typer.Argument(
        None, help="The protocol file, or a shipped protocol's name (quickstart, grid-sweep "
        "...; not with --resume)."),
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
        if clock not in runner.CLOCKS:  # named as the option, before any file is read
            raise ArgumentError(f"--clock {clock!r}: use one of {', '.join(runner.CLOCKS)}")
        if resume is not None:
            if protocol is not None or out is not None or devices is not None \
                    or placement_model is not None or cough_model is not None:
                raise ArgumentError("--resume takes the session folder only: the protocol, "
                                    "devices and clock are the session's own")
            code = _run(*runner.resumed(resume), resume=True, view=view)
        elif protocol is None:
            raise ArgumentError("name a protocol file or a shipped protocol (or --resume "
                                "SESSION)")
        else:
            plan, given = runner.prepare(protocol, devices=devices, clock=clock,
                                         operator=operator, placement_model=placement_model,
                                         cough_model=cough_model)
            code = _run(plan, out, clock, given, resume=False, view=view)
    if code:
        raise typer.Exit(code)


def _run(plan, out: Path | None, clock_mode: str, given: dict, *, resume: bool,
         view: bool = False) -> int:
    """The library's run with the live panel on a terminal; the summary and the exit code."""
    from ..orchestrator import RunStatus
    from .display import LiveDisplay, grid_of

    status = RunStatus(protocol=plan.name)
    display = LiveDisplay(status, console, grid=grid_of(plan.testbed))
    report = runner.execute(
        plan, out, clock_mode, given, resume=resume, view=view, status=status,
        ask=_held(display, runner.terminal_ask),
        confirm=_held(display, runner.terminal_confirm(plan.profile.all_simulated)),
        progress=print, shown=display if console.is_terminal else None,
        pause_on_interrupt=True)
    if not report.started:
        if report.stopped:  # before the first trial: nothing was recorded
            print(f"run {report.stopped} before it started", file=sys.stderr)
            return 1
        return 0  # nothing left to resume
    return _summary(report)


def _summary(report: runner.RunReport) -> int:
    """What happened, where it is, and what to do next; the exit code."""
    plan, session, stopped = report.plan, report.session, report.stopped
    print(f"session {session}: {report.done} of {len(plan.trials)} trials done "
          f"(pm.parquet, events.parquet, trials.parquet, recording.mcap)")
    for outcome in report.outcomes:
        if outcome.status != "done":
            print(f"  trial {outcome.index}: {outcome.status} ({outcome.note})")
    if stopped:
        print(f"run stopped: {stopped}\ncarry on with: aerosafe run --resume {session}",
              file=sys.stderr)
        return 1
    unfinished = report.unfinished
    if unfinished:  # aborted by an interlock: the operator fixes the cause and resumes
        print(f"to run trials {', '.join(map(str, unfinished))} again: "
              f"aerosafe run --resume {session}")
        return 1
    print(f"next: read it in Python with aerosafe_daq.Session('{session}')"
          " (.pm, .events, .trials; see docs/running.md)")
    return 0


def _held(display, ask):
    """``ask`` with the live panel held while the operator answers at the terminal. Off a
    terminal the panel is not shown: the engine's progress lines are the log."""
    def held(message: str):
        if not console.is_terminal:
            return ask(message)
        with display.suspended():
            return ask(message)

    return held
