"""Reading files a user, a tool or an attacker may have put in the way: bounded, regular only.

Every file the toolkit reads whole (a protocol, a testbed, a profile, ``session.json``,
``model.json``, the ledger) goes through :func:`read_bounded`: it refuses what is not a
regular file *before opening it* (a FIFO would block the open forever, ``/dev/zero`` never
ends) and refuses a file larger than the limit before reading it, then reads at most the limit
in case the file grows while it is read.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from .errors import AerosafeError

MAX_JSON_BYTES = 64 * 1024 * 1024
"""session.json, model.json and the like: far past what the toolkit writes."""


class FileProblem(AerosafeError, OSError):
    """A file that cannot be read as asked; the message says why, in our words."""


def read_bounded(path: str | Path, limit: int) -> bytes:
    """The bytes of the regular file ``path``, of at most ``limit`` bytes."""
    path = Path(path)
    try:
        info = path.stat()
    except FileNotFoundError:
        raise FileProblem("file not found") from None
    except OSError as exc:
        raise FileProblem(f"cannot read: {exc.strerror or exc}") from None
    if stat.S_ISDIR(info.st_mode):
        raise FileProblem("is a directory, not a file")
    if not stat.S_ISREG(info.st_mode):
        raise FileProblem(f"not a regular file (a {_kind(info.st_mode)}); refusing to read it")
    if info.st_size > limit:
        raise FileProblem(f"file is larger than {limit} bytes ({info.st_size} bytes)")
    try:
        # O_NONBLOCK: if the path was swapped for a FIFO since the stat, the open still returns
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        raise FileProblem(f"cannot read: {exc.strerror or exc}") from None
    with os.fdopen(fd, "rb") as handle:
        if not stat.S_ISREG(os.fstat(handle.fileno()).st_mode):
            raise FileProblem("not a regular file; refusing to read it")
        data = handle.read(limit + 1)
    if len(data) > limit:
        raise FileProblem(f"file is larger than {limit} bytes")
    return data


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISFIFO, "FIFO"), (stat.S_ISCHR, "character device"),
                       (stat.S_ISBLK, "block device"), (stat.S_ISSOCK, "socket")):
        if test(mode):
            return name
    return "special file"


def output_dir(path: str | Path) -> Path:
    """``path`` made a folder to write into (with its parents), or a one-line FileProblem
    naming it: a file in the way, a parent that is a file, a read-only or virtual file system.
    Called before any work that would be lost if the folder then failed."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise FileProblem(f"{path}: a file is in the way (a folder is needed here)") from None
    except NotADirectoryError:
        raise FileProblem(f"{path}: a part of this path is a file, not a folder") from None
    except OSError as exc:
        raise FileProblem(f"{path}: cannot create this folder ({exc.strerror or exc})") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise FileProblem(f"{path}: this folder is not writable")
    probe = path / f".aerosafe-write-check-{os.getpid()}"
    try:  # /proc and read-only mounts can pass the access check
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise FileProblem(f"{path}: cannot write here ({exc.strerror or exc})") from None
    return path


def read_json_object(path: str | Path, limit: int) -> dict:
    """The JSON object in the regular file ``path`` (at most ``limit`` bytes)."""
    import json

    raw = read_bounded(path, limit)
    try:
        value = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise FileProblem(f"not UTF-8 text (byte {exc.start})") from None
    except ValueError as exc:
        raise FileProblem(f"not valid JSON ({str(exc)[:80]})") from None
    if not isinstance(value, dict):
        raise FileProblem(f"not a JSON object (a {type(value).__name__})")
    return value
