"""The examples that ship with the package: protocols, testbeds, device profiles, the sample corpus.

They are package data, so an installed ``aerosafe`` finds them from any folder: wherever a
command takes a protocol, testbed or device-profile file it also takes a shipped one's name
(``aerosafe run quickstart``, ``--testbed chamber-3x3``, ``--devices sim``), and ``--data
sample`` is the sample corpus. ``aerosafe init DIR`` copies them into a lab's own folder to
edit. A path that exists always wins over a name.

Layout (inside the package)::

    examples/protocols/*.yaml            protocols
    examples/protocols/testbeds/*.yaml   testbeds (protocols name them relative to themselves)
    examples/protocols/devices/*.yaml    device profiles
    examples/sample/                     the sample corpus (sessions of Parquet tables)
"""

from __future__ import annotations

import shutil
from importlib.resources import files
from pathlib import Path

from ..errors import Problem, ProtocolError

__all__ = ["KINDS", "copy_examples", "looks_like_name", "names", "resolve", "root", "sample_corpus",
           "shipped"]

KINDS = {"protocol": "protocols", "testbed": "protocols/testbeds",
         "devices": "protocols/devices"}
"""Each kind of YAML file and the folder of the shipped ones, relative to :func:`root`."""

SUFFIXES = (".yaml", ".yml")


def root() -> Path:
    """The folder the examples are installed in (a real folder: the package is not zipped)."""
    return Path(str(files(__name__)))


def names(kind: str) -> list[str]:
    """The shipped files of ``kind`` (``protocol``, ``testbed``, ``devices``) by name."""
    folder = root() / KINDS[kind]
    return sorted(p.stem for p in folder.iterdir() if p.suffix in SUFFIXES and p.is_file())


def looks_like_name(ref: str | Path) -> bool:
    """A bare name (``quickstart``), as opposed to a path (``./quickstart``, ``a/b.yaml``)."""
    text = str(ref)
    return bool(text) and "/" not in text and "\\" not in text and not text.startswith(".") \
        and not text.endswith(SUFFIXES)


def resolve(kind: str, ref: str | Path) -> Path:
    """The file ``ref`` names: itself when it exists or looks like a path, else the shipped one.

    A name that is neither a file here nor a shipped example raises :class:`ProtocolError`
    that lists the shipped names, so a typo says what there is.
    """
    path = Path(ref)
    if path.exists() or not looks_like_name(ref):
        return path
    found = shipped(kind, str(ref))
    if found is not None:
        return found
    raise ProtocolError([Problem(str(ref), 1, 1,
                                 f"no such file, and no shipped {_label(kind)} of that name "
                                 f"(shipped: {', '.join(names(kind))})")])


def shipped(kind: str, name: str) -> Path | None:
    """The shipped file of ``kind`` called ``name``, or None."""
    path = root() / KINDS[kind] / f"{name}.yaml"
    return path if looks_like_name(name) and path.is_file() else None


def _label(kind: str) -> str:
    return {"devices": "device profile"}.get(kind, kind)


def sample_corpus() -> Path:
    """The folder of the shipped sample corpus (``--data sample``)."""
    return root() / "sample"


def copy_examples(dest: str | Path, *, force: bool = False) -> list[Path]:
    """Copy the shipped protocols (with their testbeds and device profiles) into ``dest``.

    ``dest/protocols/...`` keeps the layout, so the copies' relative references still hold.
    Files already there are kept unless ``force``; returns the files written.
    """
    dest = Path(dest)
    if dest.exists() and not dest.is_dir():
        raise ProtocolError([Problem(str(dest), 1, 1, "exists and is not a folder")])
    source = root() / "protocols"
    written: list[Path] = []
    for src in sorted(source.rglob("*")):
        if not src.is_file() or src.suffix not in SUFFIXES:
            continue
        target = dest / "protocols" / src.relative_to(source)
        if target.exists() and not force:
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, target)
        written.append(target)
    return written
