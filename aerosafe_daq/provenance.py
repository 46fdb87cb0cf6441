"""Which code made a recording or a model: the package's version and commit, and every library
that shaped the data.

- The version comes from the installed metadata. A wheel built from a git checkout carries its
  commit in the version (setuptools-scm: ``0.1.dev42+g1fa87a8``, and ``.d20261222`` when the
  tree had uncommitted changes).
- When the code runs from a checkout (an editable install), :func:`source` also reads the
  commit and whether tracked files differ from it, straight from git.
- :func:`software` lists the versions of the libraries the data depends on, by distribution
  name; a library that is not installed is recorded as ``None``, so a table says what was absent.
"""

from __future__ import annotations

import platform
import re
import shutil
import subprocess
from functools import cache
from importlib import metadata
from pathlib import Path
from typing import Any

PACKAGE = "aerosafe-daq"

LIBRARIES = (
    # recording and tables
    "mcap", "pyarrow", "pandas", "numpy", "pydantic", "ruamel.yaml", "lz4", "soundfile",
    # the simulated testbed, calibration, residence fits
    "scipy", "cma", "pyroomacoustics",
    # models and cough detection
    "torch", "scikit-learn", "onnxruntime",
    # drivers
    "pyserial", "sensirion-uart-sps30", "sensirion-i2c-sps30", "gpiozero", "pyvesync",
    "sounddevice", "paho-mqtt",
)
"""Distributions whose version can change what a recording, a table or a model holds."""

_SCM_COMMIT = re.compile(r"[+.]g([0-9a-f]{7,40})(?:\.d\d{8})?$")


def version() -> str:
    try:
        return metadata.version(PACKAGE)
    except metadata.PackageNotFoundError:  # a source tree that was never installed
        return "0.0.0+unknown"


@cache
def source() -> dict[str, Any]:
    """``{"version", "commit", "dirty"}`` of the running code.

    ``commit`` and ``dirty`` come from git when the package's folder is in a checkout (dirty:
    tracked files differ from the commit), else from the version a wheel was built with (dirty
    when setuptools-scm marked it so); ``None`` where neither says.
    """
    ver = version()
    out: dict[str, Any] = {"version": ver, "commit": None, "dirty": None}
    checkout = _git_checkout()
    if checkout is not None:
        out.update(checkout)
        return out
    match = _SCM_COMMIT.search(ver)
    if match:
        out.update(commit=match.group(1), dirty=".d" in ver.rsplit("+", 1)[1])
    return out


def _git_checkout() -> dict[str, Any] | None:
    folder = Path(__file__).resolve().parent
    git = shutil.which("git")
    if git is None or not (folder.parent / ".git").exists():
        return None
    try:
        commit = subprocess.run([git, "-C", str(folder), "rev-parse", "HEAD"],
                                capture_output=True, text=True, timeout=5, check=True)
        status = subprocess.run([git, "-C", str(folder.parent), "status", "--porcelain",
                                 "--untracked-files=no"],
                                capture_output=True, text=True, timeout=5, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit.stdout.strip(), "dirty": bool(status.stdout.strip())}


def software() -> dict[str, Any]:
    """What session.json and model.json record under ``software``."""
    out: dict[str, Any] = {"python": platform.python_version(), PACKAGE: version(),
                           "source": dict(source())}
    for dist in LIBRARIES:
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out
