"""Motion backends of the agent: the interface, the registry by name, and ``sim``.

A backend is what actually drives the rover. ``aerosafe agent --backend NAME`` builds one with
:func:`open_backend` from the built-in table, :func:`register_backend`, or an entry point of the
group ``aerosafe_daq.agent_backends`` (entry-point name = backend name, value = a factory taking
:class:`BackendOptions`).

The ``sim`` backend moves in real time, so a client cannot tell it from a robot: it follows the
shortest 4-neighbour path between cell centres around the furniture of one layout (the path
:meth:`Testbed.path_length_m` measures), at a constant speed, in small sleeps that ``stop()``
interrupts at once. It turns in place instantly (no turning time).
"""

from __future__ import annotations

import heapq
import importlib
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib.metadata import entry_points
from typing import Any, Protocol

from ..datatypes import Pose
from ..protocol.testbed import BASE_LAYOUT, HEADINGS, Testbed
from . import AgentConfigError, CommandError

BACKEND_ENTRY_POINT_GROUP = "aerosafe_daq.agent_backends"


class MotionBackend(Protocol):
    """What drives the rover. Every method may be called from any thread."""

    name: str

    def goto(self, cell: tuple[int, int], heading: str) -> bool:
        """Drive to ``cell`` facing ``heading``: True on arrival, False once stopped.

        Raise :class:`CommandError` (``unreachable_cell``, ``blocked``) to refuse."""

    def pose(self) -> Pose: ...

    def stop(self) -> None:
        """Halt now; makes a running ``goto`` return False. Harmless when standing still."""

    def describe(self) -> dict[str, Any]:
        """Facts for a ping answer (model, testbed, speed)."""

    def close(self) -> None: ...


@dataclass(frozen=True)
class BackendOptions:
    """What ``aerosafe agent`` hands a backend factory."""

    testbed: Testbed | None = None
    layout: str = BASE_LAYOUT
    speed_m_per_s: float = 0.2
    start_cell: tuple[int, int] | None = None
    start_heading: str = "N"


BackendFactory = Callable[[BackendOptions], MotionBackend]
_BACKENDS: dict[str, BackendFactory | str] = {}


def register_backend(name: str, factory: BackendFactory | str) -> None:
    """Make ``name`` usable as ``aerosafe agent --backend NAME`` (a callable or "module:attr")."""
    _BACKENDS[name] = factory


def backend_names() -> list[str]:
    return sorted({*_BACKENDS, *(e.name for e in entry_points(group=BACKEND_ENTRY_POINT_GROUP))})


def open_backend(name: str, options: BackendOptions) -> MotionBackend:
    """Build the backend called ``name`` (built-in, registered or from an entry point)."""
    factory = _BACKENDS.get(name)
    if factory is None:
        found = [e for e in entry_points(group=BACKEND_ENTRY_POINT_GROUP) if e.name == name]
        if not found:
            raise AgentConfigError(f"no agent backend {name!r} (known: "
                                   f"{', '.join(backend_names())}); install the package that "
                                   f"provides it")
        factory = found[0].load()
    if isinstance(factory, str):
        module, _, attr = factory.partition(":")
        factory = getattr(importlib.import_module(module), attr)
    return factory(options)


STEP_S = 0.01
"""Longest sleep between two position updates: how late a stop can be noticed."""

Cell = tuple[int, int]


class SimBackend:
    """A rover on ``testbed``'s grid at ``speed_m_per_s``, starting at ``start_cell``."""

    name = "sim"

    def __init__(self, testbed: Testbed, *, speed_m_per_s: float = 0.2,
                 start_cell: Cell | None = None, start_heading: str = "N",
                 layout: str = BASE_LAYOUT):
        if not speed_m_per_s > 0:
            raise AgentConfigError(f"sim backend: speed {speed_m_per_s:g} m/s must be more than "
                                   "zero")
        if layout not in testbed.layout_names:
            raise AgentConfigError(f"sim backend: layout {layout!r} is not one of testbed "
                                   f"{testbed.name!r}'s ({', '.join(testbed.layout_names)})")
        if start_heading not in HEADINGS:
            raise AgentConfigError(f"sim backend: start heading {start_heading!r} is not one of "
                                   f"{', '.join(HEADINGS)}")
        accessible = testbed.accessible_cells(layout)
        if not accessible:
            raise AgentConfigError(f"sim backend: testbed {testbed.name!r} has no accessible cell")
        start = start_cell if start_cell is not None else accessible[0]
        reason = testbed.why_inaccessible(start, layout)
        if reason:
            raise AgentConfigError(f"sim backend: start cell: {reason}; pick another with "
                                   "--start-cell ROW,COL")
        self.testbed, self.layout, self.speed_m_per_s = testbed, layout, float(speed_m_per_s)
        self._x_m, self._y_m = testbed.cell_center_m(start)
        self._heading = start_heading
        self._moving = False
        self._lock = threading.Lock()
        self._halt = threading.Event()

    @classmethod
    def from_options(cls, options: BackendOptions) -> SimBackend:
        if options.testbed is None:
            raise AgentConfigError("the sim backend needs a testbed file: pass --testbed FILE")
        return cls(options.testbed, speed_m_per_s=options.speed_m_per_s,
                   start_cell=options.start_cell, start_heading=options.start_heading,
                   layout=options.layout)

    # ---- MotionBackend --------------------------------------------------------------------
    def goto(self, cell: Cell, heading: str) -> bool:
        """Drive to ``cell`` and face ``heading``; False when stopped before arriving."""
        reason = self.testbed.why_inaccessible(cell, self.layout)
        if reason:
            raise CommandError("unreachable_cell", reason)
        with self._lock:
            here = self._cell_at(self._x_m, self._y_m)
            route = self.route(here, cell)
            if route is None:
                raise CommandError("blocked", f"no path from {list(here)} to {list(cell)} "
                                   f"around the furniture of layout {self.layout!r}")
            self._halt.clear()
            self._moving = True
            points = [(self._x_m, self._y_m), *(self.testbed.cell_center_m(c) for c in route)]
        try:
            for start, end in zip(points, points[1:], strict=False):
                if not self._drive(start, end):
                    return False
            with self._lock:
                self._heading = heading
            return True
        finally:
            with self._lock:
                self._moving = False

    def pose(self) -> Pose:
        with self._lock:
            return Pose(cell=self._cell_at(self._x_m, self._y_m), heading=self._heading,
                        moving=self._moving, x_m=round(self._x_m, 4), y_m=round(self._y_m, 4))

    def stop(self) -> None:
        self._halt.set()

    def describe(self) -> dict[str, Any]:
        return {"testbed": self.testbed.name, "layout": self.layout,
                "speed_m_per_s": self.speed_m_per_s}

    def close(self) -> None:
        self.stop()

    # ---- geometry -------------------------------------------------------------------------
    def route(self, start: Cell, goal: Cell) -> list[Cell] | None:
        """Cells from ``start`` to ``goal`` (both included) along the shortest path, or None."""
        free = set(self.testbed.accessible_cells(self.layout)) | {start}
        dx, dy = self.testbed.cell_size_m
        best: dict[Cell, float] = {start: 0.0}
        came: dict[Cell, Cell] = {}
        queue: list[tuple[float, Cell]] = [(0.0, start)]
        while queue:
            cost, cell = heapq.heappop(queue)
            if cell == goal:
                break
            if cost > best[cell]:
                continue
            for d_row, d_col in HEADINGS.values():
                nxt = (cell[0] + d_row, cell[1] + d_col)
                step = cost + (dy if d_row else dx)
                if nxt in free and step < best.get(nxt, math.inf):
                    best[nxt], came[nxt] = step, cell
                    heapq.heappush(queue, (step, nxt))
        if goal not in best:
            return None
        path = [goal]
        while path[-1] != start:
            path.append(came[path[-1]])
        return path[::-1]

    def _cell_at(self, x_m: float, y_m: float) -> Cell:
        dx, dy = self.testbed.cell_size_m
        rows, cols = self.testbed.grid.rows, self.testbed.grid.cols
        return (min(max(int(y_m // dy), 0), rows - 1), min(max(int(x_m // dx), 0), cols - 1))

    def _drive(self, start: tuple[float, float], end: tuple[float, float]) -> bool:
        length_m = math.dist(start, end)
        if length_m == 0:
            return True
        with self._lock:
            self._heading = _heading_of(end[0] - start[0], end[1] - start[1]) or self._heading
        began = time.monotonic()
        while True:
            done_m = min(length_m, self.speed_m_per_s * (time.monotonic() - began))
            share = done_m / length_m
            with self._lock:
                self._x_m = start[0] + share * (end[0] - start[0])
                self._y_m = start[1] + share * (end[1] - start[1])
            if done_m >= length_m:
                return True
            left_s = (length_m - done_m) / self.speed_m_per_s
            if self._halt.wait(min(STEP_S, left_s)):
                return False


def _heading_of(dx_m: float, dy_m: float) -> str | None:
    if abs(dx_m) > abs(dy_m):
        return "E" if dx_m > 0 else "W"
    if dy_m:
        return "N" if dy_m > 0 else "S"
    return None


def sim_backend(options: BackendOptions) -> SimBackend:
    """Factory of the ``sim`` backend (what the backend registry calls)."""
    return SimBackend.from_options(options)


register_backend("sim", sim_backend)
