"""The engine: runs a Plan on devices and hands everything to the recorder."""

from .engine import Engine, EngineError, TrialOutcome

__all__ = ["Engine", "EngineError", "TrialOutcome"]
