"""``aerosafe run PROTOCOL``: run a protocol's trials and record a session."""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

import typer

from .. import __version__
from ..devices.registry import context_for, open_device, profile_roles
from ..protocol import load_protocol
from .common import reporting


def register(root: typer.Typer) -> None:
    root.command("run")(run)


def run(
    protocol: Path = typer.Argument(..., help="The protocol file."),
    out: Path | None = typer.Option(None, help="Session folder (default "
                                    "datasets/<protocol>-<UTC time>)."),
) -> None:
    """Run every trial of a protocol on its devices and record the session."""
    with reporting():
        plan = load_protocol(protocol)
        profile, testbed = plan.profile, plan.testbed
        roles = profile_roles(profile, [s.id for s in testbed.sensors])
        context = context_for(profile, testbed, plan.seed)
        clock, world = context.clock, context.world
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(clock.time_ns() / 1e9))
        session = out or Path("datasets") / f"{plan.name}-{stamp}"
        from ..orchestrator import Engine
        from ..recording import Recorder

        with contextlib.ExitStack() as stack:
            devices = {}
            for role, entry in roles:
                devices[role] = stack.enter_context(open_device(role, entry, context))
            meta = {"protocol": plan.protocol.model_dump(mode="json"),
                    "protocol_hash": plan.protocol_hash, "seed": plan.seed,
                    "testbed": testbed.model_dump(mode="json"),
                    "device_profile": profile.model_dump(mode="json"),
                    "sensors": {r: d.describe().to_dict() for r, d in devices.items()
                                if r.startswith("sensors.")},
                    "realised_order": [t.index for t in plan.trials],
                    "software": {"aerosafe-daq": __version__}}
            recorder = stack.enter_context(Recorder(session, meta=meta, clock=clock))
            engine = Engine(plan, devices, clock, recorder, world=world,
                            confirm=_confirm(profile.all_simulated), progress=print)
            outcomes = engine.run()
    done = sum(o.status == "done" for o in outcomes)
    print(f"session {session}: {done} of {len(plan.trials)} trials done "
          f"(pm.parquet, events.parquet, trials.parquet, recording.mcap)")


def _confirm(simulated: bool):
    if simulated:
        return lambda message: print(f"prompt (simulated testbed, going on): {message}")

    def ask(message: str) -> None:
        input(f"{message} ")  # the CLI, not a driver, asks the operator

    return ask
