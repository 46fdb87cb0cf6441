"""The engine: runs a Plan on devices and hands everything to the recorder."""

from .engine import Engine, EngineError, RunAborted, RunTerminated, TrialOutcome
from .ledger import Ledger, read_ledger
from .status import RunStatus

__all__ = ["Engine", "EngineError", "Ledger", "RunAborted", "RunStatus", "RunTerminated",
           "TrialOutcome",
           "read_ledger"]
