"""What every command shares: the --debug flag and turning our errors into exit code 2."""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator

import typer
from rich.console import Console

from ..errors import AerosafeError, ProtocolError, printable

EXIT_USAGE = 2

console = Console()
if not console.is_terminal:  # piped to a file or a log: do not squeeze tables into 80 columns
    console.width = max(console.width, 120)
state = {"debug": False}
HELP_MARKUP = None
"""Every ``typer.Typer`` of the CLI takes this ``rich_markup_mode``: click's plain help. Typer's
rich help (its default with rich installed) shows ``<bool>`` after every flag, ``--help``
included, and reads ``[hw]`` in a help text as markup and drops it."""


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
    else:  # one printable line: messages can quote device replies and file names
        text = " ".join(printable(str(exc)).split("\n"))
        print(f"error: {text}", file=sys.stderr)


def parse_duration(text: str, option: str) -> float:
    """Seconds of a duration option, read as a protocol's durations are (``"2 min"``, ``"30 s"``);
    a bare number is refused with the protocol's message, the option named."""
    from ..errors import UnitError
    from ..units import parse

    try:
        return parse(text, "duration")
    except UnitError as exc:
        raise ArgumentError(f"{option}: {exc}") from None


def examples_epilog(*lines: str) -> str:
    """A command's help epilog: ``Examples:`` and the command lines, kept as written."""
    return "Examples:\n\n\b\n" + "\n".join(f"  {line}" for line in lines)


def parse_cell(text: str, what: str) -> tuple[int, int]:
    """``ROW,COL`` from the command line; ``what`` names the option in the error."""
    try:
        row, col = (int(v) for v in text.split(","))
    except ValueError:
        raise ArgumentError(f"{what} {text!r}: write ROW,COL, e.g. 1,2") from None
    return (row, col)


def parse_cough(bed, cough_cell: str, orientation: str, layout: str) -> tuple[tuple[int, int], str]:
    """The cough cell (one the cougher can stand on in ``layout``) and heading of the options
    ``--layout``, ``--cough-cell`` and ``--orientation``, each error naming its option."""
    from ..protocol.fields import read_orientation

    if layout not in bed.layout_names:
        raise ArgumentError(f"--layout {layout!r} is not one of {', '.join(bed.layout_names)}")
    cell = parse_cell(cough_cell, "--cough-cell")
    reason = bed.why_inaccessible(cell, layout)
    if reason:
        raise ArgumentError(f"--cough-cell: {reason}")
    try:
        return cell, read_orientation(orientation)
    except ValueError as exc:
        raise ArgumentError(f"--orientation: {exc}") from None
