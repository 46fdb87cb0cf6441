"""The live display of ``aerosafe run``: trial i of N, phase and countdown, PM2.5 per sensor, ETA.

The ETA is the engine's (the plan left at the pace measured so far, see
:mod:`aerosafe_daq.orchestrator.status`); on the simulated clock it is virtual time, and says
so. Once the run has ended (done, stopped, interrupted) there is no ETA.

:class:`LiveDisplay` polls a :class:`~aerosafe_daq.orchestrator.status.RunStatus` from its own
thread at ``refresh_hz`` of wall time, whatever the engine's clock. On a terminal it draws
:func:`render` in a rich ``Live`` panel; elsewhere (a pipe, CI, a test) it prints one plain line
per change of trial or phase, and each new message, so logs stay readable.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

from rich.console import Console, Group, RenderableType
from rich.live import Live
from rich.panel import Panel
from rich.progress_bar import ProgressBar
from rich.table import Table
from rich.text import Text

from ..orchestrator.status import ENDED, RunStatus
from ..protocol.testbed import Testbed

GOOD_UG_M3, FAIR_UG_M3 = 12.0, 35.0  # PM2.5 colour bands: green below 12, yellow below 35


def grid_of(testbed: Testbed) -> list[list[str]]:
    """Sensor ids by cell as a plan view: north row first, west column first, ``""`` if empty.

    Sensors sharing a cell are listed in it separated by spaces.
    """
    rows = [[""] * testbed.grid.cols for _ in range(testbed.grid.rows)]
    for sensor in testbed.sensors:
        row, col = sensor.cell
        rows[row][col] = f"{rows[row][col]} {sensor.id}".strip()
    return rows[::-1]  # row 0 is the south wall: draw it at the bottom


def render(status: RunStatus, grid: list[list[str]] | None = None) -> RenderableType:
    """The panel for one snapshot of the run (``grid`` as from :func:`grid_of`)."""
    head = Table.grid(padding=(0, 1))
    head.add_row(Text(_counter(status), style="bold"),
                 ProgressBar(total=max(status.trials_total, 1), completed=status.trials_done,
                             width=24),
                 Text(f"{status.trials_done}/{status.trials_total} done"),
                 Text(_eta(status)))
    parts: list[RenderableType] = [head]
    if status.description and status.trial is not None:
        parts.append(Text(status.description))
    phase = Text(status.phase, style=_PHASE_STYLE.get(status.phase, "bold cyan"))
    if status.countdown_s is not None:
        phase.append(f" {_clock(status.countdown_s)} left")
    if status.virtual:
        phase.append("  (simulated clock)", style="dim")
    parts.append(phase)
    parts.append(_sensors(status, grid))
    if status.message:
        parts.append(Text(status.message, style="yellow"))
    title = " · ".join(x for x in (status.protocol, status.session) if x)
    return Panel(Group(*parts), title=title or None, title_align="left", expand=False)


def plain_line(status: RunStatus) -> str:
    """One log line for a trial or phase: ``trial 2/3 record (cough at [0, 1] E) ETA 0:04:10``
    (``... ETA 0:04:10 virtual`` on the simulated clock; no ETA once the run has ended)."""
    words = [_counter(status), status.phase]
    if status.description and status.trial is not None:
        words.append(f"({status.description})")
    return " ".join([*words, _eta(status)]).rstrip()


class LiveDisplay:
    """Shows a running engine's :class:`RunStatus` until closed; use as a context manager.

    Only :meth:`RunStatus.snapshot` touches the status, so the engine never waits on rendering.
    """

    def __init__(self, status: RunStatus, console: Console | None = None, *,
                 refresh_hz: float = 4, grid: list[list[str]] | None = None):
        self.status = status
        self.console = console or Console()
        self.refresh_hz = refresh_hz
        self.grid = grid
        self._live: Live | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._tick = threading.Lock()  # the display thread vs a refresh() from outside
        self._shown: tuple[int | None, str] | None = None
        self._message = ""
        self._held = False

    def _start_live(self) -> None:
        """A new rich ``Live``: one restarted after :meth:`suspended` would first move the
        cursor up over its old panel's height, tearing the lines the prompt printed."""
        self._live = Live(console=self.console, auto_refresh=False, transient=False)
        self._live.start()

    def __enter__(self) -> LiveDisplay:
        if self.console.is_terminal:
            self._start_live()
        self.refresh()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="aerosafe-display", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
            self._thread = None
        self.refresh()  # the final state (done, or where an error stopped it)
        if self._live is not None:
            self._live.stop()
            self._live = None

    @contextlib.contextmanager
    def suspended(self) -> Iterator[None]:
        """Hold the panel while the operator is asked something at the terminal: the panel is
        erased (the prompt says why the run waits), and drawn anew below the answer."""
        live = None
        with self._tick:
            self._held = True
            live, self._live = self._live, None
            if live is not None:
                live.transient = True  # stop() erases it and leaves the cursor where it began
                live.stop()
        try:
            yield
        finally:
            with self._tick:
                self._held = False
                if live is not None:
                    self._start_live()
            self.refresh()

    def refresh(self) -> None:
        """Draw the status now, as the display thread does each tick."""
        snap = self.status.snapshot()
        with self._tick:
            if self._held:
                return
            if self._live is not None:
                self._live.update(render(snap, self.grid), refresh=True)
                return
            if (snap.trial, snap.phase) != self._shown:
                self._shown = (snap.trial, snap.phase)
                self._print(plain_line(snap))
            if snap.message and snap.message != self._message:
                self._print(snap.message)
            self._message = snap.message

    def _run(self) -> None:
        while not self._stop.wait(1.0 / self.refresh_hz):
            self.refresh()

    def _print(self, line: str) -> None:
        self.console.print(Text(line), highlight=False, soft_wrap=True)


_PHASE_STYLE = {"paused": "bold red", "prompt": "bold yellow", "done": "bold green",
                "stopped": "bold red", "interrupted": "bold red"}


def _eta(status: RunStatus) -> str:
    """``ETA 0:04:10`` (``ETA 0:04:10 virtual`` on the simulated clock); ``""`` once ended."""
    if status.phase in ENDED:
        return ""
    if status.eta_s is None:
        return "ETA –"
    return f"ETA {_hms(status.eta_s)}" + (" virtual" if status.virtual else "")


def _counter(status: RunStatus) -> str:
    if status.trial is None:
        return f"trials {status.trials_done}/{status.trials_total}"
    return f"trial {status.trial + 1}/{status.trials_total}"


def _hms(seconds: float | None) -> str:
    if seconds is None:
        return "–"
    minutes, secs = divmod(round(seconds), 60)
    return f"{minutes // 60}:{minutes % 60:02d}:{secs:02d}"


def _clock(seconds: float) -> str:
    """mm:ss, or h:mm:ss past an hour."""
    text = _hms(seconds)
    return text[2:] if text.startswith("0:") else text


def _reading(status: RunStatus, sensor: str) -> Text:
    value = status.latest_pm2_5.get(sensor)
    shown = "–" if value is None else f"{value:.1f}"
    if sensor in status.stale:
        return Text(f"{sensor} {shown} silent {status.stale[sensor]:.0f} s", style="dim")
    if value is None:
        return Text(f"{sensor} –", style="dim")
    level = "green" if value < GOOD_UG_M3 else "yellow" if value < FAIR_UG_M3 else "red"
    return Text.assemble((sensor, "bold"), " ", (shown, level))


def _sensors(status: RunStatus, grid: list[list[str]] | None) -> RenderableType:
    known = sorted({*status.latest_pm2_5, *status.stale})
    title = Text("PM2.5 µg/m³", style="dim")
    if not grid:
        return Group(title, Text("   ").join(_reading(status, s) for s in known))
    table = Table.grid(padding=(0, 3))
    for row in grid:
        table.add_row(*(Text(" ").join(_reading(status, s) for s in cell.split())
                        for cell in row))
    placed = {s for row in grid for cell in row for s in cell.split()}
    extra = [s for s in known if s not in placed]  # readings from sensors off the grid
    parts: list[RenderableType] = [title, table]
    if extra:
        parts.append(Text("   ").join(_reading(status, s) for s in extra))
    return Group(*parts)
