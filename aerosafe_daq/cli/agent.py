"""``aerosafe agent``: serve the rover agent protocol on the robot (docs/agent-protocol.md)."""

from __future__ import annotations

import os
import signal
import threading
from pathlib import Path

import typer

from .common import ArgumentError, parse_duration, reporting
from .sim import DEFAULT_TESTBED


def register(root: typer.Typer) -> None:
    root.command("agent")(agent)


def agent(
    listen: str = typer.Option("127.0.0.1:7300", help="HOST:PORT to serve (0.0.0.0:7300 for "
                               "the whole LAN; port 0 picks a free one), or serial:/dev/ttyAMA0."),
    backend: str = typer.Option("sim", help="Motion backend: sim, or one a plug-in provides."),
    testbed: Path | None = typer.Option(None, help="Testbed file whose grid the rover drives "
                                        f"on (sim default: {DEFAULT_TESTBED})."),
    layout: str = typer.Option("base", help="Furniture layout of the testbed."),
    speed: float = typer.Option(0.2, help="Driving speed of the sim backend (m/s)."),
    start_cell: str = typer.Option("", help="ROW,COL where the rover starts (default: the "
                                   "home of --role, else the first accessible cell)."),
    role: str = typer.Option("", help="cougher or purifier: start at that agent's home cell."),
    goto_timeout: str = typer.Option("2 min", help="Longest goto when a request gives no "
                                     "timeout_s: a duration ('120 s')."),
    token_file: Path | None = typer.Option(None, help="File of the token every request must "
                                           "carry (written, mode 600, when missing; copy it to "
                                           "the engine's host). Default: the file "
                                           "AEROSAFE_AGENT_TOKEN_FILE names, else "
                                           "~/.config/aerosafe/agent-token."),
    max_connections: int = typer.Option(8, help="Clients served at once; more are refused."),
    idle_timeout: str = typer.Option("60 s", help="Close a connection after this long without "
                                     "an authorized request (a goto under way is not idle)."),
) -> None:
    """Serve goto/pose/stop/ping for one rover until Ctrl-C (or SIGTERM); the rover stops then.
    Only requests carrying the agent's token are carried out."""
    with reporting():
        from ..agent.server import BackendOptions, open_backend, open_server
        from ..protocol import load_testbed

        if testbed is None and backend == "sim":
            testbed = DEFAULT_TESTBED
        bed = load_testbed(testbed) if testbed is not None else None
        cell, heading = _start(bed, start_cell, role)
        goto_timeout_s = parse_duration(goto_timeout, "--goto-timeout")
        if not 0 < goto_timeout_s <= 3600:
            raise ArgumentError(f"--goto-timeout {goto_timeout_s:g} s: use more than 0 and at "
                                "most 3600 s")
        idle_timeout_s = parse_duration(idle_timeout, "--idle-timeout")
        if not 0 < idle_timeout_s <= 86400 or max_connections < 1:
            raise ArgumentError("--idle-timeout must be more than 0 s (at most a day) and "
                                "--max-connections at least 1")
        token = _token(token_file)
        motion = open_backend(backend, BackendOptions(
            testbed=bed, layout=layout, speed_m_per_s=speed, start_cell=cell,
            start_heading=heading))
        try:
            server = open_server(listen, motion, token=token, goto_timeout_s=goto_timeout_s,
                                 max_connections=max_connections,
                                 idle_timeout_s=idle_timeout_s)
            where = server.address
            where = f"{where[0]}:{where[1]}" if isinstance(where, tuple) else where
            print(f"aerosafe agent: {backend} backend serving on {where}"
                  f"{f' (testbed {bed.name})' if bed else ''}; Ctrl-C stops", flush=True)
            _serve_until_interrupted(server)
        finally:
            motion.close()
        print("aerosafe agent: stopped", flush=True)


def _token(token_file: Path | None) -> str:
    """The agent's token: from --token-file, else AEROSAFE_AGENT_TOKEN_FILE's file, else the
    default file; a missing file gets a new token (its path is printed, never the token)."""
    from ..agent import DEFAULT_TOKEN_FILE, TOKEN_FILE_ENV, agent_token

    path = Path(token_file or os.environ.get(TOKEN_FILE_ENV) or DEFAULT_TOKEN_FILE).expanduser()
    token, new = agent_token(path)
    if new:
        print(f"aerosafe agent: wrote a new token to {path}; copy that file to the engine's host "
              f"(mode 600) and point {TOKEN_FILE_ENV} at it", flush=True)
    return token


def _serve_until_interrupted(server) -> None:
    """Serve in this thread; SIGTERM (systemd, kill) ends it like Ctrl-C, rover halted."""
    previous = None
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _raise_interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _start(bed, start_cell: str, role: str) -> tuple[tuple[int, int] | None, str]:
    if start_cell:
        try:
            row, col = (int(v) for v in start_cell.split(","))
        except ValueError:
            raise ArgumentError(f"--start-cell {start_cell!r}: write ROW,COL, e.g. 0,2") from None
        return (row, col), "N"
    if role:
        agents = bed.agents if bed is not None else {}
        if role not in agents:
            raise ArgumentError(f"--role {role!r}: the testbed has homes for "
                                f"{', '.join(agents) or 'no agent'}")
        return agents[role].home, agents[role].heading
    return None, "N"
