"""``aerosafe validate`` and ``aerosafe plan``: check protocols and dry-run them."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer
from rich import box
from rich.markup import escape
from rich.table import Table

from .. import examples
from ..errors import ProtocolError
from ..protocol import Plan, estimate, load_profile, load_protocol, load_testbed
from ..protocol.plan import timeline
from ..protocol.source import read_yaml
from ..units import format_duration, short_duration
from .common import EXIT_USAGE, console, examples_epilog, print_error, reporting


def register(app: typer.Typer) -> None:
    app.command("validate", epilog=examples_epilog(
        "aerosafe validate protocols/quickstart.yaml",
        "aerosafe validate protocols/*.yaml"))(validate)
    app.command("plan", epilog=examples_epilog(
        "aerosafe plan protocols/grid-sweep.yaml",
        "aerosafe plan protocols/quickstart.yaml --json"))(plan)


def validate(
    files: list[Path] = typer.Argument(..., help="Protocol, testbed or device-profile files."),
) -> None:
    """Check files and report every problem as file:line:col (exit 2 if any)."""
    failed = 0
    for path in files:
        try:
            print(f"ok {path}: {_check(path)}")
        except ProtocolError as exc:
            failed += 1
            print_error(exc)
    if failed:
        print(f"{failed} of {len(files)} file(s) have problems", file=sys.stderr)
        raise typer.Exit(EXIT_USAGE)


def _shipped(path: Path) -> Path:
    if path.exists() or not examples.looks_like_name(path):
        return path
    for kind in examples.KINDS:
        found = examples.shipped(kind, str(path))
        if found is not None:
            return found
    return examples.resolve("protocol", path)  # raises, listing the shipped protocols


def _check(path: Path) -> str:
    """Validate one file of whichever kind it is (told apart by its keys); a bare name is a
    shipped protocol, testbed or device profile."""
    path = _shipped(path)
    data = read_yaml(path).data
    keys = set(data) if isinstance(data, dict) else set()
    if "trials" not in keys and "grid" in keys:
        testbed = load_testbed(path)
        return f"testbed {testbed.name}, {len(testbed.sensors)} sensors"
    if "trials" not in keys and keys & {"sensors", "cougher", "purifier", "microphone"}:
        profile = load_profile(path)
        return f"device profile {profile.name}"
    plan = load_protocol(path)
    return (f"{len(plan.trials)} trials, {len(plan.prompts)} prompts, "
            f"at most {format_duration(estimate(plan).duration_s)}")


def plan(
    protocol: Path = typer.Argument(..., help="The protocol file."),
    as_json: bool = typer.Option(False, "--json", help="Print the plan as JSON."),
) -> None:
    """Expand a protocol into its trials, with the duration estimate; nothing moves."""
    with reporting():
        the_plan = load_protocol(protocol)
    if as_json:
        print(json.dumps(plan_json(the_plan), indent=2))
    else:
        print_plan(the_plan)


def plan_json(plan: Plan) -> dict:
    est = estimate(plan)
    trials = []
    for trial, trial_est in zip(plan.trials, est.trials, strict=True):
        trials.append({**trial.to_dict(), "travel_s": trial_est.travel_s,
                       "estimate_max_s": trial_est.max_s, "estimate_min_s": trial_est.min_s})
    return {
        "protocol": plan.name,
        "seed": plan.seed,
        "protocol_hash": plan.protocol_hash,
        "trials": trials,
        "prompts": [{"before_trial": p.before_trial, "text": p.text} for p in plan.prompts],
        "skipped": [{"entry": s.entry, "reason": s.reason} for s in plan.skipped],
        "duration_s": est.duration_s,
        "duration_min_s": est.duration_min_s,
    }


def print_plan(plan: Plan) -> None:
    est = estimate(plan)
    table = Table(title=escape(f"{plan.name}: {len(plan.trials)} trials (seed {plan.seed})"),
                  box=box.SIMPLE_HEAD)
    layouts = any(t.layout != plan.trials[0].layout for t in plan.trials)
    columns = ["#", "cough", "AC", "purifier", "coughs", "base/rec", "settle",
               *(["layout"] if layouts else []), "at most"]
    for column in columns:
        table.add_column(column, justify="right" if column == "#" else "left", no_wrap=True)
    prompts = {p.before_trial: p for p in plan.prompts}
    for trial, trial_est in zip(plan.trials, est.trials, strict=True):
        cough = trial.cough
        coughs = f"{cough.count}x{cough.duration_s:g}s" + (
            f" /{short_duration(cough.interval_s)}" if cough.count > 1 else "")
        settle = trial.settle
        row = [("> " if trial.index in prompts else "") + str(trial.index),
               f"{trial.cough_cell[0]},{trial.cough_cell[1]} {trial.orientation}",
               trial.ac.label(), trial.purifier.label(), coughs,
               f"{short_duration(trial.baseline_s)}/{short_duration(trial.record_s)}",
               "none" if settle.until == "none" else f"<={short_duration(settle.timeout_s)}",
               *([trial.layout] if layouts else []), short_duration(trial_est.max_s)]
        table.add_row(*map(escape, row))
    console.print(table)
    for prompt in plan.prompts:
        console.print(f"> prompt before trial {prompt.before_trial}: {prompt.text}",
                      markup=False)
    if plan.skipped:
        console.print(f"{len(plan.skipped)} sweep combination(s) left out, e.g. "
                      f"{plan.skipped[0].reason}", markup=False)
    console.print(f"Estimate: at most {format_duration(est.duration_s)} "
                  f"(every settle to its timeout), at least {format_duration(est.duration_min_s)}")
    console.print(f"Protocol hash {plan.protocol_hash}")
    if plan.trials:
        actions = Table(title="Device actions of trial 0")
        for column in ("t (s)", "role", "action", "detail"):
            actions.add_column(column)
        for action in timeline(plan.trials[0]):
            t = "setup" if action.t_s is None else f"{action.t_s:+g}"
            actions.add_row(*map(escape, (t, action.role, action.command, action.detail)))
        console.print(actions)
