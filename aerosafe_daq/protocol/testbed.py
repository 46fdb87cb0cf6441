"""The testbed file: the chamber's geometry, grid, sensors, AC, outlets, furniture and agents.

Coordinates are metres in the room frame: ``x`` east along the columns, ``y`` north along the
rows, ``z`` up, origin at the floor's south-west corner. Cell ``[row, col]`` has row 0 at the
south wall and column 0 at the west wall, so heading ``N`` is ``+y`` and ``E`` is ``+x``.
"""

from __future__ import annotations

from collections import deque
from typing import Annotated, Literal

from pydantic import Field, PositiveInt

from ..errors import Problem
from .fields import Cell, Flow, Model, Orientation, Rate
from .source import Source

BASE_LAYOUT = "base"

Vec3 = tuple[float, float, float]
PositiveVec3 = tuple[
    Annotated[float, Field(gt=0)], Annotated[float, Field(gt=0)], Annotated[float, Field(gt=0)]
]

HEADINGS = {"N": (1, 0), "S": (-1, 0), "E": (0, 1), "W": (0, -1)}  # (d_row, d_col)


class Room(Model):
    size_m: PositiveVec3
    """Inside dimensions (x east, y north, z up)."""


class Grid(Model):
    rows: PositiveInt
    cols: PositiveInt


class Sensor(Model):
    id: Annotated[str, Field(min_length=1)]
    cell: Cell
    height_m: Annotated[float, Field(ge=0)] = 1.2
    position_m: Vec3 | None = None
    """Exact position; defaults to the centre of ``cell`` at ``height_m``."""


class AcPlacement(Model):
    position_m: Vec3
    direction: Orientation
    """Where the supply jet blows."""


class AcUnit(Model):
    name: str = "ac"
    fans: Annotated[dict[str, Flow], Field(min_length=1)]
    """Supply flow at each fan level, e.g. ``{low: 250 m3/h, high: 400 m3/h}``."""
    outlet_m2: Annotated[float, Field(gt=0)] = 0.04
    locations: Annotated[dict[str, AcPlacement], Field(min_length=1)]
    location: str | None = None
    """Where the unit stands unless a trial moves it; defaults to the first of ``locations``."""
    filter_efficiency: Annotated[float, Field(ge=0, le=1)] | None = None
    """Share of the particles its coil and filter take from the air it draws in (a plain
    mixing fan: 0); unset, the simulated testbed's prior (``ac_filter_efficiency``)."""

    @property
    def default_location(self) -> str:
        return self.location or next(iter(self.locations))


class Exhaust(Model):
    flow: Flow
    position_m: Vec3


class Outlet(Model):
    name: str
    cell: Cell


class Furniture(Model):
    name: str
    min_m: Vec3
    max_m: Vec3


class Agent(Model):
    home: Cell
    heading: Orientation = "N"


class MicArray(Model):
    position_m: Vec3
    radius_m: Annotated[float, Field(gt=0)] = 0.032
    channels: PositiveInt = 4


class Testbed(Model):
    """One chamber. ``layouts`` name furniture added on top of ``furniture`` (the base layout)."""

    name: str
    description: str = ""
    room: Room
    grid: Grid
    sensors: Annotated[list[Sensor], Field(min_length=1)]
    ac: AcUnit | None = None
    exhaust: Exhaust | None = None
    leakage: Rate = "0 /h"
    """Air lost through the envelope, as a rate (``0.3 /h``); kept in 1/s."""
    outlets: list[Outlet] = []
    furniture: list[Furniture] = []
    layouts: dict[str, list[Furniture]] = {}
    accessible: Literal["all"] | list[Cell] = "all"
    occupied: list[Cell] = []
    """Cells where people sit or stand (desks, a bed): the exposure objective of the placement
    (``objective: exposure``) scores the excess over these cells, not the whole room. Empty:
    the whole room. A person may share a cell with furniture or a rover."""
    agents: dict[Literal["cougher", "purifier"], Agent] = {}
    microphone: MicArray | None = None
    aerosol: str = "fog"
    """What the simulated cough releases: ``fog``, ``salt``, ``respiratory`` or a YAML file
    describing an aerosol (relative to this file)."""
    calibration: str | None = None
    """A twin calibration (``aerosafe sim calibrate``) the simulated testbed takes, relative
    to this file."""

    # ---- geometry -------------------------------------------------------------------------
    @property
    def cell_size_m(self) -> tuple[float, float]:
        """(along x, along y) size of one cell."""
        return (self.room.size_m[0] / self.grid.cols, self.room.size_m[1] / self.grid.rows)

    @property
    def volume_m3(self) -> float:
        x, y, z = self.room.size_m
        return x * y * z

    @property
    def layout_names(self) -> list[str]:
        return [BASE_LAYOUT, *self.layouts]

    def cells(self) -> list[tuple[int, int]]:
        return [(r, c) for r in range(self.grid.rows) for c in range(self.grid.cols)]

    def in_grid(self, cell: tuple[int, int]) -> bool:
        return 0 <= cell[0] < self.grid.rows and 0 <= cell[1] < self.grid.cols

    def cell_center_m(self, cell: tuple[int, int]) -> tuple[float, float]:
        dx, dy = self.cell_size_m
        return ((cell[1] + 0.5) * dx, (cell[0] + 0.5) * dy)

    def sensor_position_m(self, sensor: Sensor) -> Vec3:
        if sensor.position_m is not None:
            return sensor.position_m
        x, y = self.cell_center_m(sensor.cell)
        return (x, y, sensor.height_m)

    def furniture_in(self, layout: str = BASE_LAYOUT) -> list[Furniture]:
        return [*self.furniture, *self.layouts.get(layout, [])]

    def blocker(self, cell: tuple[int, int], layout: str = BASE_LAYOUT) -> str | None:
        """Name of the furniture standing on the cell's centre in ``layout``, if any."""
        x, y = self.cell_center_m(cell)
        for item in self.furniture_in(layout):
            if item.min_m[0] <= x <= item.max_m[0] and item.min_m[1] <= y <= item.max_m[1]:
                return item.name
        return None

    def listed_accessible(self, cell: tuple[int, int]) -> bool:
        return self.accessible == "all" or cell in self.accessible

    def accessible_cells(self, layout: str = BASE_LAYOUT) -> list[tuple[int, int]]:
        """Cells an agent may stand on in ``layout``, in row-major order."""
        return [c for c in self.cells()
                if self.listed_accessible(c) and self.blocker(c, layout) is None]

    def why_inaccessible(self, cell: tuple[int, int], layout: str = BASE_LAYOUT) -> str | None:
        """``None`` if an agent may stand on ``cell``; otherwise the reason, for an error."""
        rows, cols = self.grid.rows, self.grid.cols
        if not self.in_grid(cell):
            return (f"cell {list(cell)} is outside the {rows} x {cols} grid "
                    f"(rows 0-{rows - 1}, cols 0-{cols - 1})")
        blocker = self.blocker(cell, layout)
        if blocker is not None:
            where = "" if layout == BASE_LAYOUT else f" in layout {layout!r}"
            return f"cell {list(cell)} is occupied by furniture {blocker!r}{where}"
        if not self.listed_accessible(cell):
            return f"cell {list(cell)} is not one of the testbed's accessible cells"
        return None

    def path_length_m(self, start: tuple[int, int], goal: tuple[int, int],
                      layout: str = BASE_LAYOUT) -> float | None:
        """Shortest 4-neighbour path between cell centres around furniture, or ``None``."""
        if start == goal:
            return 0.0
        free = set(self.accessible_cells(layout)) | {start}
        dx, dy = self.cell_size_m
        best = {start: 0.0}
        queue = deque([start])
        while queue:  # breadth first; steps along a row cost dx, along a column dy
            cell = queue.popleft()
            for d_row, d_col in HEADINGS.values():
                nxt = (cell[0] + d_row, cell[1] + d_col)
                if nxt not in free:
                    continue
                cost = best[cell] + (dy if d_row else dx)
                if cost < best.get(nxt, float("inf")):
                    best[nxt] = cost
                    queue.append(nxt)
        return best.get(goal)


def check_testbed(testbed: Testbed, source: Source) -> list[Problem]:
    """Problems that need the whole file: ids unique, cells in the grid, things in the room."""
    problems: list[Problem] = []
    seen: dict[str, int] = {}
    for i, sensor in enumerate(testbed.sensors):
        if sensor.id in seen:
            problems.append(source.problem(("sensors", i, "id"),
                                           f"sensor id {sensor.id!r} is used twice"))
        seen[sensor.id] = i
        if not testbed.in_grid(sensor.cell):
            problems.append(source.problem(("sensors", i, "cell"), _outside(testbed, sensor.cell)))
        if sensor.position_m is not None:
            problems += _check_inside(testbed, source, ("sensors", i, "position_m"),
                                      sensor.position_m)
    for i, outlet in enumerate(testbed.outlets):
        if not testbed.in_grid(outlet.cell):
            problems.append(source.problem(("outlets", i, "cell"), _outside(testbed, outlet.cell)))
    seen_cells: set[tuple[int, int]] = set()
    for i, cell in enumerate(testbed.occupied):
        if not testbed.in_grid(cell):
            problems.append(source.problem(("occupied", i), f"occupied {_outside(testbed, cell)}"))
        elif cell in seen_cells:
            problems.append(source.problem(("occupied", i),
                                           f"occupied cell {list(cell)} is listed twice"))
        seen_cells.add(cell)
    if isinstance(testbed.accessible, list):
        for i, cell in enumerate(testbed.accessible):
            if not testbed.in_grid(cell):
                problems.append(source.problem(("accessible", i), _outside(testbed, cell)))
    for where, items in [(("furniture",), testbed.furniture),
                         *((("layouts", k), v) for k, v in testbed.layouts.items())]:
        for i, item in enumerate(items):
            if any(lo >= hi for lo, hi in zip(item.min_m, item.max_m, strict=True)):
                problems.append(source.problem(
                    (*where, i, "max_m"), f"furniture {item.name!r}: max_m must exceed min_m"))
            problems += _check_inside(testbed, source, (*where, i, "min_m"), item.min_m)
            problems += _check_inside(testbed, source, (*where, i, "max_m"), item.max_m)
    if BASE_LAYOUT in testbed.layouts:
        problems.append(source.problem(("layouts", BASE_LAYOUT), f"layout name {BASE_LAYOUT!r} is "
                                       "reserved for the furniture list itself", key=True))
    if testbed.ac is not None:
        if testbed.ac.location is not None and testbed.ac.location not in testbed.ac.locations:
            problems.append(source.problem(
                ("ac", "location"), f"AC location {testbed.ac.location!r} is not one of "
                f"{', '.join(testbed.ac.locations)}"))
        for name, placement in testbed.ac.locations.items():
            problems += _check_inside(testbed, source, ("ac", "locations", name, "position_m"),
                                      placement.position_m)
    if testbed.exhaust is not None:
        problems += _check_inside(testbed, source, ("exhaust", "position_m"),
                                  testbed.exhaust.position_m)
    for role, agent in testbed.agents.items():
        reason = testbed.why_inaccessible(agent.home)
        if reason:
            problems.append(source.problem(("agents", role, "home"), f"{role} home: {reason}"))
    return problems


def _outside(testbed: Testbed, cell: tuple[int, int]) -> str:
    return testbed.why_inaccessible(cell) or ""


def _check_inside(testbed: Testbed, source: Source, loc: tuple, point: Vec3) -> list[Problem]:
    size = testbed.room.size_m
    if all(0 <= p <= s for p, s in zip(point, size, strict=True)):
        return []
    return [source.problem(loc, f"point {list(point)} is outside the room "
                                f"(0-{size[0]:g} x 0-{size[1]:g} x 0-{size[2]:g} m)")]

