"""``aerosafe view SESSION``: the session as one Rerun recording, in the viewer.

Writes ``SESSION/session.rrd`` (``trial-NNNN.rrd`` with ``--trial``; ``--save`` picks the file),
then opens the native viewer on it where a display exists, or says how to open it. ``--web``
serves the web viewer on 127.0.0.1 until Ctrl-C.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
from pathlib import Path

import typer

from .common import ArgumentError, examples_epilog, reporting

BIG_BYTES = 250e6
"""Above this, ``view`` suggests looking at one trial at a time."""


def register(root: typer.Typer) -> None:
    root.command("view", epilog=examples_epilog(
        "aerosafe view datasets/qs",
        "aerosafe view datasets/qs --trial 0",
        "aerosafe view datasets/qs --web    # the web viewer; Ctrl-C stops it"))(view)


def view(
    session_dir: Path = typer.Argument(..., help="A session folder."),
    trial: int | None = typer.Option(None, "--trial", help="Show this trial only, on its own "
                                     "time axis t (seconds from its first cough)."),
    save: Path | None = typer.Option(None, "--save", help="Write the recording here (.rrd) "
                                     "and open no viewer."),
    web: bool = typer.Option(False, "--web", help="Serve the web viewer on 127.0.0.1 (for a "
                             "machine without a display; stop with Ctrl-C)."),
) -> None:
    """Look at a session in Rerun: the room in 3-D, PM curves, heat map, actuators, events."""
    with reporting():
        from ..recording import Session
        from ..viz import viewer
        from ..viz.rerun_view import save_session

        if not session_dir.is_dir():
            raise ArgumentError(f"{session_dir}: no such session folder")
        if save is not None and save.suffix != ".rrd":
            raise ArgumentError(f"--save {save}: a Rerun recording ends in .rrd")
        path = save or session_dir / ("session.rrd" if trial is None
                                      else f"trial-{trial:04d}.rrd")
        summary = save_session(Session(session_dir), path, trial=trial)
        for note in summary.notes:
            print(f"warning: {note}", file=sys.stderr)
        print(f"wrote {path} ({summary.bytes / 1e6:.1f} MB, {summary.seconds:.1f} s)")
        if summary.bytes > BIG_BYTES and trial is None:
            print("a big recording: the viewer needs several times its size in memory; "
                  "--trial N shows one trial")
        if web:
            _serve(viewer, path)
        elif save is None and viewer.has_display():
            viewer.open_native(path)
            print("opened it in the Rerun viewer")
        else:
            print(f"open it with: rerun {path}\n"
                  f"or, on a machine without a display: aerosafe view {session_dir} --web")


class _Stopped(Exception):
    """SIGTERM or SIGHUP while the web viewer serves."""


def _serve(viewer, path: Path) -> None:
    """The web viewer until Ctrl-C, SIGTERM or SIGHUP (a closed terminal, systemd): each
    stops the viewer's web and data servers, so nothing is left listening on their ports."""
    process, url, _ = viewer.serve_web(path)
    print(f"web viewer at {url} (Ctrl-C to stop)", flush=True)

    def stop(signum, frame):
        raise _Stopped(signum)

    ending = [signal.SIGTERM, *([signal.SIGHUP] if hasattr(signal, "SIGHUP") else [])]
    main = threading.current_thread() is threading.main_thread()
    before = {s: signal.signal(s, stop) for s in ending} if main else {}
    try:
        code = process.wait()
    except (KeyboardInterrupt, _Stopped):
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        return
    finally:
        for number, handler in before.items():
            signal.signal(number, handler)
    if code:
        raise viewer.ViewerError(f"the Rerun web viewer stopped (exit {code}); is another "
                                 "one using its ports?")
