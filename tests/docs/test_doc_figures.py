"""The figures the docs quote from running the code are the code's (scripts/doc_figures.py)."""

from __future__ import annotations

import subprocess
import sys

from .examples import REPO


def test_every_quoted_figure_is_what_the_code_computes_now() -> None:
    proc = subprocess.run([sys.executable, str(REPO / "scripts" / "doc_figures.py"), "--check"],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, (
        "stale figures; run .venv/bin/python scripts/doc_figures.py to rewrite them:\n"
        + proc.stdout + proc.stderr)
