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
