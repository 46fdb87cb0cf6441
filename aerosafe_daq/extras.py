"""Optional dependencies: import one, or fail in one line that names the extra to install.

The core install stays light (a Raspberry Pi running ``aerosafe node`` needs no pandas, scipy
or torch); everything heavier is imported where it is used, through :func:`need`.
"""

from __future__ import annotations

from importlib import import_module
from types import ModuleType

from .errors import AerosafeError, MissingExtraError

PACKAGE = "aerosafe-daq"

EXTRA_OF = {
    # the lab workstation: run, record, analyse, simulate, train (not needed by a node)
    "pandas": ("lab", "pandas"), "pyarrow": ("lab", "pyarrow"), "scipy": ("lab", "scipy"),
    "mcap": ("lab", "mcap"), "cma": ("lab", "cma"), "soundfile": ("lab", "soundfile"),
    "threadpoolctl": ("lab", "threadpoolctl"),
    # drivers
    "serial": ("node", "pyserial"), "sensirion_uart_sps30": ("node", "sensirion-uart-sps30"),
    "sensirion_i2c_sps30": ("node", "sensirion-i2c-sps30"),
    "sensirion_shdlc_driver": ("node", "sensirion-uart-sps30"),
    "sensirion_i2c_driver": ("node", "sensirion-i2c-sps30"),
    "sensirion_driver_adapters": ("node", "sensirion-uart-sps30"),
    "gpiozero": ("node", "gpiozero"), "pyvesync": ("hw", "pyvesync"),
    "sounddevice": ("hw", "sounddevice"),
    # models, audio, figures, viewer, clusters
    "torch": ("ml", "torch"), "sklearn": ("ml", "scikit-learn"), "joblib": ("ml", "scikit-learn"),
    "onnxruntime": ("cough", "onnxruntime"), "pyroomacoustics": ("audio", "pyroomacoustics"),
    "matplotlib": ("plot", "matplotlib"), "rerun": ("viz", "rerun-sdk"),
    "distributed": ("dask", "distributed"),
}
"""Top-level module -> (the extra that brings it, the distribution pip installs)."""


def install_hint(extra: str) -> str:
    """The pip command that brings ``extra``, quoted for a POSIX shell."""
    return f"pip install '{PACKAGE}[{extra}]'"


def missing_extra(exc: ImportError) -> MissingExtraError | None:
    """The one-line error for an ImportError of an optional dependency, or None when the
    missing module is not one (a real bug, to be shown as such)."""
    name = (exc.name or "").split(".")[0]
    if name not in EXTRA_OF:
        return None
    extra, distribution = EXTRA_OF[name]
    return MissingExtraError(f"this needs {distribution}, part of the {extra} extra: "
                             f"{install_hint(extra)}")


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
