"""AeroSafe DAQ: cough-aerosol experiments on a robotic testbed, from protocol to placement.

The Python API, for notebooks and scripts (the ``aerosafe`` command is a thin layer on it)::

    import aerosafe_daq as aero

    plan = aero.load_protocol("quickstart")          # a file, or a shipped protocol's name
    session = aero.run(plan, out="datasets/qs")      # on the simulated testbed by default
    session.pm, session.events, session.trials       # pandas frames
    session = aero.resume("datasets/qs")             # after a stop: what is not yet done
    aero.Session("datasets/qs")                      # read a recorded session back

The flow, one stage per sub-package: ``protocol`` (YAML -> Plan), ``devices`` (real and
simulated hardware), ``orchestrator`` (the engine and the run), ``recording`` (MCAP +
Parquet), ``residence`` (MRT), ``models``, ``placement``, ``audio``, ``viz``; ``cli`` is the
``aerosafe`` command. The names above are imported on first use, so ``import aerosafe_daq``
stays light (a node install has no pandas).
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

from .provenance import version as _version

__version__ = _version()
"""The installed version; built from git it carries the commit (``0.1.dev42+g1fa87a8``)."""

_API = {"run": ".orchestrator.runner", "resume": ".orchestrator.runner",
        "RunStopped": ".orchestrator.runner", "Session": ".recording",
        "Dataset": ".recording", "load_protocol": ".protocol"}

__all__ = ["Dataset", "RunStopped", "Session", "__version__", "load_protocol", "resume", "run"]

if TYPE_CHECKING:
    from .orchestrator.runner import RunStopped, resume, run
    from .protocol import load_protocol
    from .recording import Dataset, Session


def __getattr__(name: str) -> Any:
    if name in _API:
        return getattr(import_module(_API[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
