"""The one exception tree of the toolkit.

Every error the toolkit raises on purpose is an :class:`AerosafeError`; each subclass also
inherits the builtin it resembles, so ``except ValueError`` keeps working for callers that
do not know us. The CLI prints these as one line each (no traceback unless ``--debug``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

MAX_MESSAGE = 240
"""The longest one problem's message may be: a message quotes what was written, and a file
that is not what it was named as (a secret, a binary) must not be echoed to the terminal."""
MAX_SNIPPET = 40

# ANSI/VT escape sequences (CSI ... final byte, OSC ... BEL/ST), then any other C0/C1 control
_ESCAPES = re.compile(r"\x1b\[[0-?]*[ -/]*[@-~]|\x1b\][^\x07\x1b]*(?:\x07|\x1b\\)?|\x1b.?")
_CONTROLS = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f]")


def printable(text: str, limit: int | None = None) -> str:
    """``text`` safe to print on a terminal: escape sequences and control characters removed
    (newlines and tabs kept), cut to ``limit`` characters with an ellipsis."""
    text = _CONTROLS.sub("", _ESCAPES.sub("", str(text)))
    if limit is not None and len(text) > limit:
        text = text[: limit - 1] + "\u2026"
    return text


def snippet(value: Any, limit: int = MAX_SNIPPET) -> str:
    """``repr(value)`` of at most ``limit`` characters: how a message quotes what was written."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


class AerosafeError(Exception):
    """Root of every error the toolkit raises deliberately."""


class UnitError(AerosafeError, ValueError):
    """A quantity such as ``"15 min"`` could not be read: bad number, missing or unknown unit."""


@dataclass(frozen=True, order=True)
class Problem:
    """One problem found in a file, at a 1-based line and column."""

    file: str
    line: int
    col: int
    message: str

    def __post_init__(self) -> None:  # one printable line, however odd the file
        object.__setattr__(self, "file", printable(self.file, MAX_MESSAGE))
        object.__setattr__(self, "message",
                           printable(self.message, MAX_MESSAGE).replace("\n", " "))

    def __str__(self) -> str:
        return f"{self.file}:{self.line}:{self.col}: {self.message}"


class ProtocolError(AerosafeError, ValueError):
    """A protocol, testbed or device-profile file has problems; all of them are listed."""

    MAX_PER_FILE = 20
    """Problems listed per file; past that, one line says how many more (a file that is not a
    protocol at all would otherwise be echoed key by key)."""

    def __init__(self, problems: list[Problem]):
        self.problems = _capped(sorted(set(problems)), self.MAX_PER_FILE)
        super().__init__("\n".join(str(p) for p in self.problems))


def _capped(problems: list[Problem], most: int) -> list[Problem]:
    out: list[Problem] = []
    by_file: dict[str, int] = {}
    for problem in problems:
        by_file[problem.file] = by_file.get(problem.file, 0) + 1
        if by_file[problem.file] <= most:
            out.append(problem)
    for file, count in by_file.items():
        if count > most:
            last = [p for p in out if p.file == file][-1]
            out.append(Problem(file, last.line, last.col,
                               f"... and {count - most} more problems in this file"))
    return out


class ModelError(AerosafeError, ValueError):
    """Data or a saved model that a model cannot use; the message is one line."""


class MissingExtraError(AerosafeError, ImportError):
    """An optional dependency is not installed; the message names the extra that brings it."""
