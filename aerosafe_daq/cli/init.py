"""``aerosafe init DIR``: a lab folder with the shipped protocols, testbeds and profiles to edit."""

from __future__ import annotations

from pathlib import Path

import typer

from .common import reporting


def register(root: typer.Typer) -> None:
    root.command("init")(init)


def init(
    folder: Path = typer.Argument(..., help="The lab folder to make (or fill)."),
    force: bool = typer.Option(False, "--force", help="Overwrite files already there."),
) -> None:
    """Copy the shipped protocols (with their testbeds and device profiles) into FOLDER.

    The copies keep their relative references, so `aerosafe run FOLDER/protocols/quickstart.yaml`
    runs as shipped; edit `protocols/testbeds/chamber-3x3.yaml` to describe your room and
    `protocols/devices/lab.yaml` to name your hardware. Files already there are kept.
    """
    from .. import examples

    with reporting():
        written = examples.copy_examples(folder, force=force)
    kept = sum(1 for p in (examples.root() / "protocols").rglob("*.yaml")) - len(written)
    for path in written:
        print(f"wrote {path}")
    if kept:
        print(f"kept {kept} file(s) already in {folder} (--force overwrites them)")
    print(f"next: aerosafe validate {folder}/protocols/*.yaml, then "
          f"aerosafe run {folder}/protocols/quickstart.yaml")
