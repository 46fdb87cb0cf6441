"""The root of the ``aerosafe`` command."""

from __future__ import annotations

import typer

from .. import __version__
from . import agent as agent_commands
from . import cough as cough_commands
from . import devices as devices_commands
from . import init as init_commands
from . import models as models_commands
from . import node as node_commands
from . import placement as placement_commands
from . import plan as plan_commands
from . import residence as residence_commands
from . import run as run_commands
from . import session as session_commands
from . import sim as sim_commands
from . import view as view_commands
from .common import EXIT_USAGE, HELP_MARKUP, print_error, state

app = typer.Typer(
    name="aerosafe",
    help="Cough-aerosol experiments on a robotic testbed: protocol, run, analyse, place.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    rich_markup_mode=HELP_MARKUP,
)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"aerosafe {__version__}")
        raise typer.Exit()


@app.callback()
def root(
    debug: bool = typer.Option(False, "--debug", help="Show tracebacks for errors."),
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                 help="Print the version and exit."),
) -> None:
    state["debug"] = debug


init_commands.register(app)
plan_commands.register(app)
run_commands.register(app)
sim_commands.register(app)
devices_commands.register(app)
agent_commands.register(app)
node_commands.register(app)
session_commands.register(app)
residence_commands.register(app)
models_commands.register(app)
placement_commands.register(app)
view_commands.register(app)
cough_commands.register(app)


def main() -> None:
    """The ``aerosafe`` command. A light install (the core, or ``[node]`` on a Pi) lacks the
    workstation's libraries; a command that needs one says which extra brings it, in one line."""
    from ..extras import missing_extra
    from .logs import setup

    setup()
    try:
        app()
    except ImportError as exc:
        error = missing_extra(exc)
        if error is None or state["debug"]:
            raise
        print_error(error)
        raise SystemExit(EXIT_USAGE) from None
