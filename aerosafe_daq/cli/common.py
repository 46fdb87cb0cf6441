"""What every command shares: the --debug flag and turning our errors into exit code 2."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator

import typer
from rich.console import Console

from ..errors import AerosafeError, ProtocolError

EXIT_USAGE = 2

console = Console()
if not console.is_terminal:  # piped to a file or a log: do not squeeze tables into 80 columns
    console.width = max(console.width, 120)
state = {"debug": False}


@contextlib.contextmanager
def reporting() -> Iterator[None]:
    """Print an AerosafeError as plain lines on stderr and exit 2; ``--debug`` re-raises."""
    try:
        yield
    except AerosafeError as exc:
        if state["debug"]:
            raise
        print_error(exc)
        raise typer.Exit(EXIT_USAGE) from None


class ArgumentError(AerosafeError, ValueError):
    """A command-line value that cannot be used."""


def print_error(exc: AerosafeError) -> None:
    if isinstance(exc, ProtocolError):
        for problem in exc.problems:
            print(problem, file=sys.stderr)
    else:
        print(f"error: {exc}", file=sys.stderr)
