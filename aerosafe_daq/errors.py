"""The one exception tree of the toolkit.

Every error the toolkit raises on purpose is an :class:`AerosafeError`; each subclass also
inherits the builtin it resembles, so ``except ValueError`` keeps working for callers that
do not know us. The CLI prints these as one line each (no traceback unless ``--debug``).
"""

from __future__ import annotations

from dataclasses import dataclass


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

    def __str__(self) -> str:
        return f"{self.file}:{self.line}:{self.col}: {self.message}"


class ProtocolError(AerosafeError, ValueError):
    """A protocol, testbed or device-profile file has problems; all of them are listed."""

    def __init__(self, problems: list[Problem]):
        self.problems = sorted(set(problems))
        super().__init__("\n".join(str(p) for p in self.problems))


class ModelError(AerosafeError, ValueError):
    """Data or a saved model that a model cannot use; the message is one line."""


class MissingExtraError(AerosafeError, ImportError):
    """An optional dependency is not installed; the message names the extra that brings it."""
