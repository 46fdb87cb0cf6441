"""Optional dependencies: import one, or fail in one line that names the extra to install.

The core install stays light (a Raspberry Pi running ``aerosafe node`` needs no pandas, scipy
or torch); everything heavier is imported where it is used, through :func:`need`.
"""

from __future__ import annotations

from importlib import import_module
from types import ModuleType

from .errors import AerosafeError, MissingExtraError

PACKAGE = "aerosafe-daq"


def install_hint(extra: str) -> str:
    """The pip command that brings ``extra``, quoted for a POSIX shell."""
    return f"pip install '{PACKAGE}[{extra}]'"


def need(module: str, extra: str, purpose: str, *, distribution: str | None = None,
         error: type[AerosafeError] = MissingExtraError) -> ModuleType:
    """Import ``module`` or raise ``error``: "<purpose> needs <distribution>: pip install ...".

    ``distribution`` is the name people install (``scikit-learn`` for ``sklearn``); it
    defaults to the top-level module's name.
    """
    try:
        return import_module(module)
    except ImportError:
        name = distribution or module.split(".")[0]
        raise error(f"{purpose} needs {name}, part of the {extra} extra: "
                    f"{install_hint(extra)}") from None
