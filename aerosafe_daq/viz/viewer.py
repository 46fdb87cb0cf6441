"""Starting a Rerun viewer: the native one where a display exists, the web one otherwise.

Every viewer we start binds to 127.0.0.1 (Rerun's own default is 0.0.0.0, every interface).
The viewer is the ``rerun`` executable that the rerun-sdk wheel ships; ``RERUN_CLI_PATH``
overrides where it is, as for ``python -m rerun_cli``.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path
from urllib.parse import quote

from ..errors import AerosafeError
from .figures import MissingExtraError
from .rerun_scene import INSTALL_HINT

BIND = "127.0.0.1"
WEB_PORT = 9090
"""Where ``--web`` serves the web viewer (HTTP), unless taken."""
GRPC_PORT = 9876
"""Where the viewer's data server listens (gRPC), unless taken."""


class ViewerError(AerosafeError, OSError):
    """The Rerun viewer could not be started, or stopped on its own."""


def has_display() -> bool:
    """Whether a native window can open: always on macOS and Windows; on Linux and the BSDs,
    when ``DISPLAY`` or ``WAYLAND_DISPLAY`` is set."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def executable() -> str:
    """Path of the ``rerun`` viewer executable."""
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return override
    try:
        import rerun_cli
    except ImportError:
        found = shutil.which("rerun")
        if found:
            return found
        raise MissingExtraError(f"the Rerun viewer is not installed: {INSTALL_HINT}") from None
    folder = Path(rerun_cli.__file__).parent
    suffix = ".exe" if sys.platform == "win32" else ""
    bundled = folder / "Rerun.app" / "Contents" / "MacOS" / "Rerun"
    return str(bundled if bundled.exists() else folder / f"rerun{suffix}")


def free_port(preferred: int) -> int:
    """``preferred`` if nothing listens there on 127.0.0.1, else a free port the OS picks."""
    for port in (preferred, 0):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind((BIND, port))
            except OSError:
                continue
            return s.getsockname()[1]
    raise OSError("no free TCP port on 127.0.0.1")


def proxy_url(grpc_port: int) -> str:
    """The address an SDK or a viewer connects to, for a viewer's data server."""
    return f"rerun+http://{BIND}:{grpc_port}/proxy"


def web_url(web_port: int, grpc_port: int) -> str:
    """The page to open for the web viewer showing that data server."""
    return f"http://{BIND}:{web_port}/?url={quote(proxy_url(grpc_port), safe='')}"


def _start(args: list[str], *, detach: bool) -> subprocess.Popen:
    """The viewer executable with ``args``, quiet; ``detach``: in its own session, so that it
    outlives us."""
    command = [executable(), *args]
    try:
        return subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL, start_new_session=detach)
    except OSError as exc:
        raise ViewerError(f"cannot start the Rerun viewer {command[0]}: {exc}") from exc


def open_native(rrd: Path) -> subprocess.Popen:
    """The native viewer on ``rrd``, detached: it stays open after this command returns."""
    return _start(["--bind", BIND, "--port", str(free_port(GRPC_PORT)), str(rrd)], detach=True)


def serve_web(rrd: Path | None = None) -> tuple[subprocess.Popen, str, str]:
    """The web viewer (HTTP) and its data server (gRPC), both on 127.0.0.1: showing ``rrd``,
    or, with none, whatever an SDK streams to it. Returns the process, the page to open and the
    address to stream to."""
    web_port, grpc_port = free_port(WEB_PORT), free_port(GRPC_PORT)
    process = _start(["--web-viewer", "--bind", BIND, "--web-viewer-port", str(web_port),
                      "--port", str(grpc_port), *([str(rrd)] if rrd else [])], detach=False)
    return process, web_url(web_port, grpc_port), proxy_url(grpc_port)


def spawn_native() -> tuple[subprocess.Popen, str]:
    """An empty native viewer for a live stream, detached; the address to stream to."""
    grpc_port = free_port(GRPC_PORT)
    process = _start(["--bind", BIND, "--port", str(grpc_port), "--expect-data-soon"],
                     detach=True)
    return process, proxy_url(grpc_port)
