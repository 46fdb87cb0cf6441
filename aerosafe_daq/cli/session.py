"""``aerosafe recover``: make a torn session whole again."""

from __future__ import annotations

from pathlib import Path

import typer

from ..errors import AerosafeError
from ..files import MAX_JSON_BYTES, read_json_object
from .common import examples_epilog, reporting


def register(root: typer.Typer) -> None:
    root.command("recover", epilog=examples_epilog(
        "aerosafe recover datasets/qs    # after a kill: salvage the MCAP, rebuild the tables",
        "aerosafe run --resume datasets/qs    # then run the trials left"))(recover)


def recover(session: Path = typer.Argument(..., help="The session folder.")) -> None:
    """Salvage a torn recording.mcap (the run was killed) and rebuild the Parquet tables.

    A table the salvage would make worse (fewer rows, a done trial torn) is kept, the salvage
    left beside it as NAME.recovered.parquet; what is replaced is kept in previous/<time>/.
    Nothing readable in the recording: exit 2, nothing touched.
    """
    with reporting():
        from ..recording import recover as salvage

        summary = salvage(session)
    total = sum(summary.messages.values())
    topics = ", ".join(f"{t}: {n}" for t, n in sorted(summary.messages.items()))
    if summary.torn_path is None and not summary.tear:  # the recording was finished
        print(f"{summary.path} was already complete ({total} messages: {topics}); nothing "
              "needed recovering (the Parquet tables were rebuilt from it)")
    else:
        kept = f"; the torn file is kept as {summary.torn_path}" if summary.torn_path else ""
        print(f"recovered {total} messages from {summary.path} ({topics}){kept}")
    if summary.tear:
        print(f"the recording ended early: {summary.tear}")
    if summary.audio_files:
        print(f"rebuilt {len(summary.audio_files)} audio file(s) in {session / 'audio'}")
    if summary.audio_problem:
        print(f"audio: {summary.audio_problem}")
    if summary.meta_problem:
        print(f"session.json: {summary.meta_problem}")
    for placed in summary.placed:
        if placed.outcome == "kept":
            beside = f"; the salvage is in {placed.aside}" if placed.aside else ""
            print(f"kept {session / placed.name}: {placed.why}{beside}")
    if summary.previous is not None:
        replaced = ", ".join(p.name for p in summary.placed if p.outcome == "replaced")
        print(f"replaced {replaced}; the earlier copies are kept in {summary.previous}")
    ledger = session / "ledger.jsonl"
    if ledger.exists():
        from ..orchestrator import read_ledger

        try:
            trials = read_json_object(session / "session.json", MAX_JSON_BYTES)["realised_order"]
            left = read_ledger(ledger).unfinished(list(trials))
        except (OSError, ValueError, KeyError, TypeError, AerosafeError):
            left = []
        if left:
            print(f"next: aerosafe run --resume {session}  runs trials "
                  f"{', '.join(map(str, left))} (not finished)")
