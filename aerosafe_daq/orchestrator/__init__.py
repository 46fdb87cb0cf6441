"""The engine: runs a Plan on devices and hands everything to the recorder."""

from .engine import Engine, EngineError, RunAborted, TrialOutcome
from .ledger import Ledger, read_ledger
from .status import RunStatus

__all__ = ["Engine", "EngineError", "Ledger", "RunAborted", "RunStatus", "TrialOutcome",
           "read_ledger"]
