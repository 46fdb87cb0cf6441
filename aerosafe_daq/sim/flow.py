"""A steady, mass-consistent air-flow field for one configuration of the room.

What moves the air is a list of :class:`Vent` (a unit that draws air in at an intake and
blows it out as a jet: the AC, the purifier, a mixing fan) and :class:`Exhaust` (air leaving
the room, made up by infiltration everywhere). The jets are prescribed as free round jets
(centre-line speed decaying as ``6.2 D / s``, spreading at about 6 degrees half-angle); a
pressure projection on a staggered (MAC) grid then makes the field exactly satisfy
``div u = s`` with ``s`` the sources and sinks, and zero flow through walls and furniture.
The projection is what turns a jet hitting a wall into a room-scale circulation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import cg
from threadpoolctl import threadpool_limits

from .room import Box, VoxelRoom

JET_DECAY = 6.2          # round free jet: U_c / U_0 = 6.2 D / s past the potential core
JET_SPREAD = 0.1         # velocity half-width grows by 0.1 m per m along the jet

DIRECTIONS = {"N": (0.0, 1.0, 0.0), "S": (0.0, -1.0, 0.0), "E": (1.0, 0.0, 0.0),
              "W": (-1.0, 0.0, 0.0), "U": (0.0, 0.0, 1.0)}


@dataclass(frozen=True)
class Vent:
    """A unit that takes air in at ``intake`` and blows it from ``jet_origin`` along
    ``jet_direction``; ``efficiency`` is the fraction of particles it removes on the way."""

    name: str
    flow_m3_per_s: float
    intake: Box
    outlet: Box
    jet_origin: tuple[float, float, float]
    jet_direction: tuple[float, float, float]
    jet_area_m2: float
    efficiency: float = 0.0


SINK_STEP_S = 1.5
"""A sink's voxels hold at least this many seconds of its flow (see ``VoxelRoom.region``)."""


def vent_cells(room: VoxelRoom, vent: Vent) -> tuple[np.ndarray, np.ndarray]:
    """The air voxels a vent draws from and blows into. A filtering vent's intake holds at
    least ``SINK_STEP_S`` of its flow; one that filters nothing only moves air."""
    volume = vent.flow_m3_per_s * SINK_STEP_S if vent.efficiency > 0 else 0.0
    return room.region(vent.intake, volume), room.box_cells(vent.outlet)


@dataclass(frozen=True)
class Exhaust:
    flow_m3_per_s: float
    box: Box

    def cells(self, room: VoxelRoom) -> np.ndarray:
        return room.region(self.box, self.flow_m3_per_s * SINK_STEP_S)


@dataclass(frozen=True)
class AirConfig:
    """Everything that shapes the flow: hashable, so a field is computed once per config."""

    vents: tuple[Vent, ...] = ()
    exhausts: tuple[Exhaust, ...] = ()
    leakage_per_s: float = 0.0


@dataclass
class FlowField:
    room: VoxelRoom
    config: AirConfig
    faces: tuple[np.ndarray, np.ndarray, np.ndarray]
    """Normal velocity on x-, y- and z-faces, shapes (nx+1, ny, nz), (nx, ny+1, nz), ..."""
    source_per_s: np.ndarray
    """``div u`` the field was made to satisfy, per voxel (1/s)."""

    def divergence(self) -> np.ndarray:
        return _divergence(self.faces, self.room.h)

    def centre_velocity(self) -> np.ndarray:
        """Velocity at voxel centres, shape (nx, ny, nz, 3), m/s."""
        ux, uy, uz = self.faces
        return np.stack([(ux[1:] + ux[:-1]) / 2, (uy[:, 1:] + uy[:, :-1]) / 2,
                         (uz[:, :, 1:] + uz[:, :, :-1]) / 2], axis=-1)

    @property
    def max_speed_m_per_s(self) -> float:
        return float(np.sqrt((self.centre_velocity() ** 2).sum(-1)).max())


def solve_flow(room: VoxelRoom, config: AirConfig) -> FlowField:
    """The projected flow field of ``config`` in ``room``."""
    source = _sources(room, config)
    faces = _prescribed_jets(room, config)
    _close_walls(room, faces)
    rhs = _divergence(faces, room.h) - source
    phi = _solve_pressure(room, rhs)
    _project(room, faces, phi)
    return FlowField(room, config, faces, source)


def _sources(room: VoxelRoom, config: AirConfig) -> np.ndarray:
    source = np.zeros(room.n)
    v = room.voxel_m3
    for vent in config.vents:
        intake, outlet = vent_cells(room, vent)
        source[intake] -= vent.flow_m3_per_s / (len(intake) * v)
        source[outlet] += vent.flow_m3_per_s / (len(outlet) * v)
    fluid = np.flatnonzero(room.fluid.ravel())
    for exhaust in config.exhausts:
        cells = exhaust.cells(room)
        source[cells] -= exhaust.flow_m3_per_s / (len(cells) * v)
        source[fluid] += exhaust.flow_m3_per_s / (len(fluid) * v)  # infiltration makes it up
    return source.reshape(room.shape)


def _face_points(room: VoxelRoom, axis: int) -> np.ndarray:
    shape = list(room.shape)
    shape[axis] += 1
    axes = []
    for a, (n, h) in enumerate(zip(shape, room.h, strict=True)):
        axes.append(np.arange(n) * h if a == axis else (np.arange(n) + 0.5) * h)
    grid = np.meshgrid(*axes, indexing="ij")
    return np.stack(grid, axis=-1)


def _jet_velocity(points: np.ndarray, vent: Vent) -> np.ndarray:
    direction = np.asarray(vent.jet_direction, float)
    direction /= np.linalg.norm(direction)
    rel = points - np.asarray(vent.jet_origin, float)
    along = rel @ direction
    radial = np.linalg.norm(rel - along[..., None] * direction, axis=-1)
    r0 = np.sqrt(vent.jet_area_m2 / np.pi)
    u0 = vent.flow_m3_per_s / vent.jet_area_m2
    s = np.maximum(along, 0.0)
    centre = u0 * np.minimum(1.0, JET_DECAY * 2 * r0 / np.maximum(s, 1e-6))
    width = r0 + JET_SPREAD * s
    speed = np.where(along > -r0, centre * np.exp(-(radial / width) ** 2), 0.0)
    return speed[..., None] * direction


def _prescribed_jets(room: VoxelRoom, config: AirConfig) -> list[np.ndarray]:
    faces = []
    for axis in range(3):
        points = _face_points(room, axis)
        u = np.zeros(points.shape[:-1])
        for vent in config.vents:
            u += _jet_velocity(points, vent)[..., axis]
        faces.append(u)
    return faces


def _close_walls(room: VoxelRoom, faces: list[np.ndarray]) -> None:
    """No flow through the walls or into furniture."""
    solid = room.solid
    ux, uy, uz = faces
    ux[0], ux[-1] = 0, 0
    uy[:, 0], uy[:, -1] = 0, 0
    uz[:, :, 0], uz[:, :, -1] = 0, 0
    ux[1:-1][solid[1:] | solid[:-1]] = 0
    uy[:, 1:-1][solid[:, 1:] | solid[:, :-1]] = 0
    uz[:, :, 1:-1][solid[:, :, 1:] | solid[:, :, :-1]] = 0


def _divergence(faces, h) -> np.ndarray:
    ux, uy, uz = faces
    return ((ux[1:] - ux[:-1]) / h[0] + (uy[:, 1:] - uy[:, :-1]) / h[1]
            + (uz[:, :, 1:] - uz[:, :, :-1]) / h[2])


def _laplacian(room: VoxelRoom) -> tuple[sparse.csr_matrix, np.ndarray]:
    """Minus the graph Laplacian over air voxels (walls and furniture: no flux)."""
    fluid = room.fluid
    index = -np.ones(room.shape, dtype=np.int64)
    cells = np.flatnonzero(fluid.ravel())
    index.ravel()[cells] = np.arange(len(cells))
    rows, cols, vals = [], [], []
    diag = np.zeros(len(cells))
    for axis in range(3):
        w = 1.0 / room.h[axis] ** 2
        a = [slice(None)] * 3
        b = [slice(None)] * 3
        a[axis], b[axis] = slice(None, -1), slice(1, None)
        pair = fluid[tuple(a)] & fluid[tuple(b)]
        i = index[tuple(a)][pair]
        j = index[tuple(b)][pair]
        rows += [i, j]
        cols += [j, i]
        vals += [np.full(len(i), -w), np.full(len(i), -w)]
        np.add.at(diag, i, w)
        np.add.at(diag, j, w)
    rows.append(np.arange(len(cells)))
    cols.append(np.arange(len(cells)))
    vals.append(diag)
    matrix = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows),
                                                       np.concatenate(cols))))
    return matrix, cells


def _solve_pressure(room: VoxelRoom, rhs: np.ndarray) -> np.ndarray:
    matrix, cells = _laplacian(room)
    b = -rhs.ravel()[cells]
    b -= b.mean()  # the Neumann problem is solvable only for zero net source
    diag = matrix.diagonal()
    precondition = sparse.diags(1.0 / np.where(diag > 0, diag, 1.0))
    scale = max(np.abs(b).max(), 1e-30)
    with threadpool_limits(1):  # BLAS threads only slow vector operations of this size
        solution, info = cg(matrix, b / scale, rtol=1e-10, maxiter=20 * len(cells),
                            M=precondition)
    if info != 0:
        raise RuntimeError(f"pressure projection did not converge (cg info {info})")
    phi = np.zeros(room.n)
    phi[cells] = solution * scale
    return phi.reshape(room.shape)


def _project(room: VoxelRoom, faces: list[np.ndarray], phi: np.ndarray) -> None:
    """Subtract the pressure gradient on every face between two air voxels."""
    fluid = room.fluid
    ux, uy, uz = faces
    pair = fluid[1:] & fluid[:-1]
    ux[1:-1] -= np.where(pair, (phi[1:] - phi[:-1]) / room.h[0], 0)
    pair = fluid[:, 1:] & fluid[:, :-1]
    uy[:, 1:-1] -= np.where(pair, (phi[:, 1:] - phi[:, :-1]) / room.h[1], 0)
    pair = fluid[:, :, 1:] & fluid[:, :, :-1]
    uz[:, :, 1:-1] -= np.where(pair, (phi[:, :, 1:] - phi[:, :, :-1]) / room.h[2], 0)
