"""Regenerate the figures the docs quote from running the code, between markers.

A figure in README.md or docs/*.md is written ``<!-- figure: NAME -->TEXT<!-- /figure -->``
(TEXT may span lines, e.g. a table). This script computes each NAME it knows by running the
code (the quickstart protocol on the simulated testbed and its residence analysis: about
15 s) and rewrites TEXT in place; ``--check`` rewrites nothing, lists the stale figures and
exits 1 if any is. A marker with a name the script does not know is an error.

Without ``--check`` it also redraws the images drawn from the same run (:data:`IMAGES`; a PNG's
bytes depend on the matplotlib version, so ``--check`` does not compare them). The expensive
results (Tables I, II and III, the placement figure) are not made here: the docs name the
analysis/ script that writes each into analysis/results/.

    .venv/bin/python scripts/doc_figures.py            # rewrite the stale figures
    .venv/bin/python scripts/doc_figures.py --check    # exit 1 and list them
"""

from __future__ import annotations

import argparse
import functools
import re
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MARKER = re.compile(r"<!-- figure: (?P<name>[\w.-]+) -->(?P<text>.*?)<!-- /figure -->", re.DOTALL)


def documents() -> list[Path]:
    return [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


@functools.cache
def quickstart() -> Path:
    """protocols/quickstart.yaml run with ``aerosafe run``, as the docs run it."""
    folder = Path(tempfile.mkdtemp(prefix="doc-figures-")) / "qs"
    aerosafe = Path(sys.executable).parent / "aerosafe"
    subprocess.run([str(aerosafe), "run", str(REPO / "protocols" / "quickstart.yaml"),
                    "--out", str(folder)], check=True, stdout=subprocess.DEVNULL)
    return folder


@functools.cache
def residence():
    """``aerosafe analyze``'s rows for the quickstart, one per trial and sensor."""
    from aerosafe_daq.residence.analyze import analyze_pm
    from aerosafe_daq.residence.importers import read_pm

    log = read_pm(quickstart())
    return analyze_pm(log.pm, size="pm2_5", next_release_s=log.next_release_s)


def row(trial: int, sensor: str):
    res = residence()
    return res[(res.trial == trial) & (res.sensor == sensor)].iloc[0]


def mrt(trial: int, sensor: str) -> str:
    return f"{row(trial, sensor).mrt_s:.0f} s"


def peak(trial: int, sensor: str) -> str:
    return f"{row(trial, sensor).peak:,.0f} ug/m3"


def k_range_of(trial: int, sensors: list[str]) -> str:
    res = residence()
    k = res[(res.trial == trial) & res.sensor.isin(sensors)].decay_per_h.dropna()
    return f"{k.min():.0f} to {k.max():.0f} /h"


def record_s() -> str:
    """How far trial 0's record goes past its cough (the analysis' last ``t``)."""
    from aerosafe_daq.recording import Session

    pm = Session(quickstart()).pm
    return f"{pm[pm.trial == 0].t.max():.0f} s"


def virtual_minutes() -> str:
    from aerosafe_daq.recording import Session

    events = Session(quickstart()).events
    return f"{(events.time.max() - events.time.min()).total_seconds() / 60:.0f} minutes"


def peaks_table() -> str:
    """docs/running.md's ``pm[pm.t >= 0].groupby(...).pm2_5.max().unstack()``."""
    from aerosafe_daq.recording import Session

    pm = Session(quickstart()).pm
    table = pm[pm.t >= 0].groupby(["trial", "sensor"]).pm2_5.max().unstack()
    lines = (line.rstrip() for line in table.to_string().splitlines())
    return "\n```\n" + "\n".join(lines) + "\n```\n"


def sensors(trial: int, sensors: list[str], what: str) -> Callable[[], str]:
    def figure() -> str:
        res = residence()
        rows = res[(res.trial == trial) & res.sensor.isin(sensors)]
        return ", ".join(f"{r.sensor} {getattr(r, what):.0f}" for r in rows.itertuples())
    return figure


SOUTH = ["pm-00", "pm-01", "pm-02"]
# name -> what computes its text
FIGURES: dict[str, Callable[[], str]] = {
    "quickstart-virtual-time": virtual_minutes,
    "quickstart-record": record_s,
    "quickstart-t0-pm21-peak": lambda: peak(0, "pm-21"),
    "quickstart-t0-pm11-peak": lambda: peak(0, "pm-11"),
    "quickstart-t0-pm00-mrt": lambda: mrt(0, "pm-00"),
    "quickstart-t0-room-mrt": lambda: mrt(0, "room"),
    "quickstart-t0-south-peaks": sensors(0, SOUTH, "peak"),
    "quickstart-t1-room-k": lambda: f"{row(1, 'room').decay_per_h:.0f} /h",
    "quickstart-t1-room-k-points": lambda: f"{row(1, 'room').fit_points:.0f} points",
    "quickstart-t1-sensor-k": lambda: k_range_of(
        1, [f"pm-{r}{c}" for r in range(3) for c in range(3)]),
    "quickstart-peaks-table": peaks_table,
}


def residence_trial_png() -> Path:
    """``aerosafe report``'s figure of the quickstart's trial 0."""
    out = quickstart().parent / "report"
    aerosafe = Path(sys.executable).parent / "aerosafe"
    subprocess.run([str(aerosafe), "report", str(quickstart()), "--out", str(out)], check=True,
                   stdout=subprocess.DEVNULL)
    return out / "trial-0000.png"


IMAGES: dict[str, Callable[[], Path]] = {
    "docs/images/residence-trial.png": residence_trial_png,
}
"""Images in the docs, by path, and how each is drawn."""


def stale(paths: list[Path]) -> list[tuple[Path, int, str, str, str]]:
    """(file, line, name, text in the doc, text computed) of every figure that differs."""
    out = []
    for path in paths:
        text = path.read_text()
        for m in MARKER.finditer(text):
            name = m.group("name")
            if name not in FIGURES:
                raise SystemExit(f"{path.relative_to(REPO)}: unknown figure {name!r}")
            new = FIGURES[name]()
            if new != m.group("text"):
                line = text.count("\n", 0, m.start()) + 1
                out.append((path, line, name, m.group("text"), new))
    return out


def rewrite(path: Path) -> None:
    """Put the computed text between each marker pair (the file re-read just before)."""
    text = path.read_text()
    new = MARKER.sub(lambda m: f"<!-- figure: {m.group('name')} -->"
                               f"{FIGURES[m.group('name')]()}<!-- /figure -->", text)
    if new != text:
        path.write_text(new)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true",
                        help="rewrite nothing; list the stale figures and exit 1 if any")
    args = parser.parse_args(argv)
    found = stale(documents())
    for path, line, name, old, new in found:
        print(f"{path.relative_to(REPO)}:{line}: {name}: {old.strip()!r} -> {new.strip()!r}")
    if args.check:
        return 1 if found else 0
    for path in sorted({f[0] for f in found}):
        rewrite(path)
    print(f"rewrote {len(found)} figure(s)" if found else "every figure is up to date")
    for target, draw in IMAGES.items():
        shutil.copyfile(draw(), REPO / target)
        print(f"drew {target}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
