"""``aerosafe analyze``, ``aerosafe cadr`` and ``aerosafe report``: residence time from PM data.

Each reads a session folder, a folder of per-sensor logs, or a single PM file (our Parquet,
a Sensirion ControlCenter EDF log, a CSV log); logs without events get their releases found
automatically, each becoming a trial.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer
from rich.markup import escape
from rich.table import Table

from .common import ArgumentError, console, examples_epilog, reporting

RESIDENCE_NAME = "residence.parquet"
MASS_FIELDS = ("pm1_0", "pm2_5", "pm4_0", "pm10")
_CELLS = (("baseline", 1), ("noise", 2), ("peak", 1), ("t_peak_s", 0), ("mrt_s", 0),
          ("t_mean_s", 0), ("tau_s", 0), ("decay_per_h", 1))


def register(root: typer.Typer) -> None:
    root.command("analyze", epilog=examples_epilog(
        "aerosafe analyze datasets/qs",
        "aerosafe analyze logs/office    # a folder of per-sensor .edf/.csv logs"))(analyze)
    root.command("cadr")(cadr)
    root.command("report")(report)


def analyze(
    source: Path = typer.Argument(..., help="A session folder, a folder of per-sensor logs "
                                  "(.edf, .csv), or one PM file (.parquet, .edf, .csv)."),
    size: str = typer.Option("pm2_5", help=f"Which mass size: {', '.join(MASS_FIELDS)}."),
    out: Path | None = typer.Option(None, help="Where residence.parquet goes (default: the "
                                    "session folder, or beside the file)."),
    as_json: bool = typer.Option(False, "--json", help="Print the rows as JSON instead of "
                                 "tables."),
) -> None:
    """Baseline, peak, MRT, first moment, tau and decay rate per trial and sensor."""
    with reporting():
        _, result, path = _analyze(source, size, out)
    if as_json:
        print(result.to_json(orient="records", indent=2))
        print(f"wrote {path} ({len(result)} rows)", file=sys.stderr)
        return
    _print_tables(result, size)
    print(f"wrote {path} ({len(result)} rows)")


def _analyze(source: Path, size: str, out: Path | None):
    """The imported log, its residence table, and where the table was written."""
    import pyarrow as pa

    from ..recording.export import write_table_atomic
    from ..residence.analyze import analyze_pm
    from ..residence.importers import read_pm

    if size not in MASS_FIELDS:
        raise ArgumentError(f"--size {size!r}: use one of {', '.join(MASS_FIELDS)}")
    _exists(source)
    log = read_pm(source)
    result = analyze_pm(log.pm, size=size, next_release_s=log.next_release_s)
    if result.empty:
        raise ArgumentError(f"{source}: no trial to analyse: no cough recorded, and no release "
                            "found in the log (a rise of at least 10 ug/m3 within 30 s)")
    result.attrs = {}
    path = out or (source / RESIDENCE_NAME if source.is_dir()
                   else source.with_name(f"{source.stem}.residence.parquet"))
    write_table_atomic(pa.Table.from_pandas(result, preserve_index=False), path)
    return log, result, path


def _print_tables(result, size: str) -> None:
    from ..viz.residence import fmt_number

    for trial, rows in result.groupby("trial", sort=True):
        table = Table(title=f"trial {trial}: {size.replace('_', '.').upper()}",
                      title_justify="left")
        for name in ("sensor", "baseline", "noise", "peak", "t peak s", "MRT s", "t mean s",
                     "tau s", "k /h", "returned"):
            table.add_column(name, justify="left" if name == "sensor" else "right")
        for r in rows.itertuples():
            cells = [fmt_number(getattr(r, field), digits) for field, digits in _CELLS]
            table.add_row(escape(str(r.sensor)), *cells, "yes" if r.returned else "no")
        console.print(table)
        notes = rows[rows.reason != ""].groupby("reason", sort=False)["sensor"]
        for why, sensors in notes:
            console.print(f"  not returned, {', '.join(map(str, sensors))}: {why}",
                          highlight=False, soft_wrap=True, markup=False)


def _exists(path: Path) -> None:
    if not path.exists():
        raise ArgumentError(f"{path}: no such file or folder")


def cadr(
    natural: Path = typer.Option(..., "--natural", help="A natural-decay log (no purifier)."),
    with_: Path = typer.Option(..., "--with", help="A decay log with the purifier running."),
    volume: float = typer.Option(..., "--volume", help="Room volume, m3."),
    size: str = typer.Option("pm2_5", help=f"Which mass size: {', '.join(MASS_FIELDS)}."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """Clean-air delivery rate, AHAM style: CADR = V (k_with - k_natural)."""
    with reporting():
        from ..residence.cadr import cadr as compute
        from ..residence.importers import read_pm

        if volume <= 0:
            raise ArgumentError(f"--volume {volume:g}: a room volume is positive (m3)")
        if size not in MASS_FIELDS:
            raise ArgumentError(f"--size {size!r}: use one of {', '.join(MASS_FIELDS)}")
        _exists(natural)
        _exists(with_)
        result = compute(read_pm(natural), read_pm(with_), volume, size=size).to_dict()
    if result["cadr_m3_per_h"] <= 0:
        print("warning: the decay with the purifier is not faster than the natural one: "
              "are --natural and --with swapped?", file=sys.stderr)
    if as_json:
        print(json.dumps(result, indent=2))
        return
    print(f"CADR {result['cadr_m3_per_h']:.0f} +- {result['cadr_uncertainty_m3_per_h']:.0f} "
          f"m3/h ({result['cadr_cfm']:.0f} cfm): k with {result['k_with_per_h']:.2f} /h, "
          f"natural {result['k_natural_per_h']:.2f} /h, V {volume:g} m3")


def report(
    source: Path = typer.Argument(..., help="A session folder, a folder of per-sensor logs, "
                                  "or one PM file."),
    size: str = typer.Option("pm2_5", help=f"Which mass size: {', '.join(MASS_FIELDS)}."),
    out: Path | None = typer.Option(None, help="Folder for the figures and report.md "
                                    "(default: SESSION/report)."),
) -> None:
    """A PNG per trial (curves, baseline band, MRT marker, room mean) and a Markdown table;
    for a session folder also an overview page (layout, every trial's curves, MRT maps)."""
    with reporting():
        from ..viz.residence import write_report

        log, result, _ = _analyze(source, size, None)
        folder = out or ((source if source.is_dir() else source.parent) / "report")
        written = write_report(log.pm, result, folder, size=size)
        overview = _overview(source, log.pm, result, folder, size)
    print(f"wrote {len(written) - 1} figure(s) and {written[-1]}")
    if overview:
        print(f"wrote the session overview: {overview[-1]} (and {overview[-2].name})")


def _overview(source: Path, pm, result, folder: Path, size: str) -> list[Path]:
    """The session overview page, when ``source`` is a session folder."""
    from ..recording import Session
    from ..viz.overview import write_overview

    if not (source.is_dir() and (source / "session.json").is_file()):
        return []
    session = Session(source)
    return write_overview(session.meta, session.trials, pm, result, folder, size=size)
