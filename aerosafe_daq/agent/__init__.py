"""The rover agent protocol: what both sides share (``docs/agent-protocol.md`` specifies it).

Newline-delimited JSON over TCP or a serial port. This module holds the framing and the
message vocabulary used by the agent (:mod:`aerosafe_daq.agent.server`, ``aerosafe agent``)
and by the client (:class:`aerosafe_daq.devices.rover.AgentRover`), so the two cannot drift:

>>> parse_request(b'{"id": 7, "cmd": "goto", "cell": [1, 2], "heading": "N", "token": "t"}')
Request(id=7, cmd='goto', args={'cell': (1, 2), 'heading': 'N'})

Every request carries the agent's token, a shared secret: the agent writes one (readable by
its user only) the first time it runs, and the engine's host reads a copy of it from the file
``AEROSAFE_AGENT_TOKEN_FILE`` names (or the token itself from ``AEROSAFE_AGENT_TOKEN``).

The server itself lives in :mod:`aerosafe_daq.agent.server` (imported on demand).
"""

from __future__ import annotations

import json
import math
import os
import secrets
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..datatypes import Pose
from ..errors import AerosafeError

MAX_LINE_BYTES = 4096
"""Longest line either side sends or accepts, newline included."""
SERIAL_BAUDRATE = 115200
DEFAULT_PORT = 7300
HEADINGS = ("N", "E", "S", "W")
MAX_TIMEOUT_S = 3600.0
ERROR_CODES = ("bad_request", "unknown_cmd", "unreachable_cell", "blocked", "timeout", "busy",
               "stopped", "internal", "unauthorized", "too_many_clients")
TOKEN_ENV, TOKEN_FILE_ENV = "AEROSAFE_AGENT_TOKEN", "AEROSAFE_AGENT_TOKEN_FILE"
DEFAULT_TOKEN_FILE = "~/.config/aerosafe/agent-token"
"""Where ``aerosafe agent`` keeps its token (written, mode 600, when missing)."""
MIN_TOKEN_CHARS = 32
_ARGS: dict[str, dict[str, bool]] = {  # command -> {argument: required}
    "goto": {"cell": True, "heading": True, "timeout_s": False},
    "pose": {},
    "stop": {},
    "ping": {},
}
COMMANDS = tuple(_ARGS)


class AgentConfigError(AerosafeError, ValueError):
    """The agent cannot start as configured (unknown backend, bad start cell or address)."""


class CommandError(AerosafeError, RuntimeError):
    """A request the agent refuses; ``code`` is one of :data:`ERROR_CODES`."""

    def __init__(self, code: str, message: str, request_id: int | None = None):
        self.code, self.request_id = code, request_id
        super().__init__(message)


@dataclass(frozen=True)
class Request:
    """One checked request: ``args`` hold the command's arguments (cell as a tuple)."""

    id: int
    cmd: str
    args: dict[str, Any] = field(default_factory=dict)
    token: str | None = field(default=None, repr=False)
    """The token the request carried (checked by the agent, never shown)."""


def parse_request(line: bytes | None) -> Request | None:
    """Read one request line (no newline); ``None`` for an empty line (ignored).

    ``line=None`` stands for a line over :data:`MAX_LINE_BYTES`. Raises :class:`CommandError`
    whose ``request_id`` is the request's id when it could be read, else ``None``."""
    if line is None:
        raise CommandError("bad_request", f"line longer than {MAX_LINE_BYTES} bytes; discarded")
    if not line.strip():
        return None
    try:
        message = json.loads(line.decode("utf-8"))
    except UnicodeDecodeError:
        raise CommandError("bad_request", "line is not UTF-8") from None
    except json.JSONDecodeError as exc:
        raise CommandError("bad_request", f"line is not JSON: {exc.msg} at column "
                           f"{exc.colno}") from None
    if not isinstance(message, dict):
        raise CommandError("bad_request", "a request is one JSON object per line")
    rid = message.get("id")
    if not _is_int(rid):
        raise CommandError("bad_request", f"id must be an integer, got {_show(rid)}")
    cmd = message.get("cmd")
    if not isinstance(cmd, str):
        raise CommandError("bad_request", f"cmd must be a string, got {_show(cmd)}", rid)
    if cmd not in _ARGS:
        known = ", ".join(COMMANDS)
        raise CommandError("unknown_cmd", f"unknown cmd {_show(cmd)} (known: {known})", rid)
    allowed = _ARGS[cmd]
    token = message.get("token")
    args = {k: v for k, v in message.items() if k not in ("id", "cmd", "token")}
    extra = sorted(set(args) - set(allowed))
    if extra:
        raise CommandError("bad_request", f"{cmd} takes no argument {', '.join(extra)} "
                           f"(its arguments: {', '.join(allowed) or 'none'})", rid)
    missing = [k for k, required in allowed.items() if required and k not in args]
    if missing:
        raise CommandError("bad_request", f"{cmd} needs {', '.join(missing)}", rid)
    if cmd == "goto":
        args = _goto_args(args, rid)
    return Request(rid, cmd, args, token if isinstance(token, str) else None)


def _goto_args(args: dict[str, Any], rid: int) -> dict[str, Any]:
    cell = args["cell"]
    if not (isinstance(cell, list) and len(cell) == 2 and all(_is_int(v) for v in cell)):
        raise CommandError("bad_request", f"cell must be [row, col] of integers, got {_show(cell)}",
                           rid)
    if args["heading"] not in HEADINGS:
        raise CommandError("bad_request", f"heading must be one of {', '.join(HEADINGS)}, got "
                           f"{_show(args['heading'])}", rid)
    checked = {"cell": (cell[0], cell[1]), "heading": args["heading"]}
    if "timeout_s" in args:
        timeout_s = args["timeout_s"]
        if (not isinstance(timeout_s, (int, float)) or isinstance(timeout_s, bool)
                or not math.isfinite(timeout_s) or not 0 < timeout_s <= MAX_TIMEOUT_S):
            raise CommandError("bad_request", f"timeout_s must be a number of seconds above 0 "
                               f"and at most {MAX_TIMEOUT_S:g}, got {_show(timeout_s)}", rid)
        checked["timeout_s"] = float(timeout_s)
    return checked


def load_token(environ: Mapping[str, str], token_file: str | None = None) -> str | None:
    """The client's copy of the agent token: ``token_file``, else the file
    ``AEROSAFE_AGENT_TOKEN_FILE`` names, else ``AEROSAFE_AGENT_TOKEN``; None when none is."""
    path = token_file or environ.get(TOKEN_FILE_ENV)
    if path:
        return read_token_file(Path(path).expanduser())
    token = (environ.get(TOKEN_ENV) or "").strip()
    return token or None


def agent_token(path: Path) -> tuple[str, bool]:
    """The agent's token from ``path``, written there first (a new random one, mode 600, its
    folder 700) when there is none; (token, whether it was new)."""
    if path.exists():
        return read_token_file(path), False
    try:
        path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as exc:
        raise AgentConfigError(f"cannot write the agent token to {path}: {exc.strerror}; "
                               "give --token-file a path this user may write") from None
    token = secrets.token_hex(32)
    with os.fdopen(fd, "w") as out:
        out.write(token + "\n")
    return token, True


def read_token_file(path: Path) -> str:
    """A token file's text; AgentConfigError when others may read it, it is too short or
    cannot be read (the token is never shown)."""
    try:
        mode = path.stat().st_mode & 0o777
        text = path.read_text().strip()
    except OSError as exc:
        raise AgentConfigError(f"agent token file {path}: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise AgentConfigError(f"agent token file {path} is not text") from None
    if mode & 0o077:
        raise AgentConfigError(f"agent token file {path} can be read by other users (mode "
                               f"{mode:o}); chmod 600 {path}")
    if len(text) < MIN_TOKEN_CHARS:
        raise AgentConfigError(f"agent token file {path}: the token is shorter than "
                               f"{MIN_TOKEN_CHARS} characters (make one: openssl rand -hex 32)")
    return text


def _show(value: Any) -> str:
    """repr of a client's value, cut short so an error answer stays within a line."""
    text = repr(value)
    return text if len(text) <= 60 else f"{text[:57]}..."


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def answer_ok(request_id: int, **fields: Any) -> dict[str, Any]:
    return {"id": request_id, "ok": True, **fields}


def answer_error(request_id: int | None, code: str, message: str,
                 pose: dict[str, Any] | None = None) -> dict[str, Any]:
    answer: dict[str, Any] = {"id": request_id, "ok": False,
                              "error": {"code": code, "message": message}}
    if pose is not None:
        answer["pose"] = pose
    return answer


def pose_to_wire(pose: Pose) -> dict[str, Any]:
    return {"cell": list(pose.cell), "heading": pose.heading, "moving": pose.moving,
            "x_m": pose.x_m, "y_m": pose.y_m}


def pose_from_wire(data: Any) -> Pose:
    """The ``pose`` object of an answer -> :class:`Pose`; ValueError when malformed."""
    try:
        row, col = data["cell"]
        return Pose(cell=(int(row), int(col)), heading=str(data["heading"]),
                    moving=bool(data.get("moving", False)), x_m=_float_or_none(data.get("x_m")),
                    y_m=_float_or_none(data.get("y_m")))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"malformed pose {data!r}: {exc}") from None


def _float_or_none(value: Any) -> float | None:
    return None if value is None else float(value)


def encode(message: dict[str, Any]) -> bytes:
    """One message as one line: compact JSON, UTF-8, ``\\n``-terminated."""
    line = json.dumps(message, ensure_ascii=False, separators=(", ", ": ")).encode("utf-8")
    if len(line) + 1 > MAX_LINE_BYTES:
        raise ValueError(f"message of {len(line) + 1} bytes is over {MAX_LINE_BYTES}")
    return line + b"\n"


class LineSplitter:
    """Bytes in, complete lines out (without ``\\n`` or ``\\r``); ``None`` for an overlong one.

    The rest of an overlong line, up to its newline, is discarded."""

    def __init__(self, limit_bytes: int = MAX_LINE_BYTES):
        self.limit_bytes = limit_bytes
        self._buffer = bytearray()
        self._discarding = False

    def feed(self, data: bytes) -> list[bytes | None]:
        self._buffer += data
        lines: list[bytes | None] = []
        while True:
            end = self._buffer.find(b"\n")
            if end < 0:
                if not self._discarding and len(self._buffer) >= self.limit_bytes:
                    lines.append(None)
                    self._discarding = True
                if self._discarding:
                    self._buffer.clear()
                return lines
            line = bytes(self._buffer[:end]).rstrip(b"\r")
            del self._buffer[:end + 1]
            if self._discarding:
                self._discarding = False
            elif end + 1 > self.limit_bytes:
                lines.append(None)
            else:
                lines.append(line)
