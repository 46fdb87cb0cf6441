"""The chamber as a voxel grid: which cells are air, where things are, how to read a point.

Voxel ``(i, j, k)`` spans ``[i h, (i+1) h] x [j h, (j+1) h] x [k h, (k+1) h]`` in the testbed
frame (x east, y north, z up). Furniture voxels are solid: no air moves through them. The
grid spacing is chosen so that a whole number of voxels spans each wall.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import sparse

from ..protocol.testbed import BASE_LAYOUT, Testbed

Box = tuple[tuple[float, float, float], tuple[float, float, float]]


@dataclass
class VoxelRoom:
    testbed: Testbed
    resolution_m: float = 0.1
    layout: str = BASE_LAYOUT
    shape: tuple[int, int, int] = field(init=False)
    h: np.ndarray = field(init=False)
    """Voxel size along x, y, z (close to ``resolution_m``; a whole number fits each wall)."""
    solid: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        size = np.asarray(self.testbed.room.size_m, dtype=float)
        counts = np.maximum(2, np.round(size / self.resolution_m)).astype(int)
        self.shape = tuple(int(n) for n in counts)
        self.h = size / counts
        self.solid = np.zeros(self.shape, dtype=bool)
        for item in self.testbed.furniture_in(self.layout):
            self.solid[self.box_slices((item.min_m, item.max_m))] = True

    # ---- sizes ----------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return int(np.prod(self.shape))

    @property
    def voxel_m3(self) -> float:
        return float(np.prod(self.h))

    @property
    def fluid(self) -> np.ndarray:
        return ~self.solid

    @property
    def air_volume_m3(self) -> float:
        return float(self.fluid.sum()) * self.voxel_m3

    # ---- places ---------------------------------------------------------------------------
    def box_slices(self, box: Box) -> tuple[slice, slice, slice]:
        """Voxels whose centres lie inside the box (at least one along each axis)."""
        lo, hi = np.asarray(box[0], float), np.asarray(box[1], float)
        # a centre on the box's face counts as inside (1e-9: rounding must not decide it)
        start = np.clip(np.ceil(lo / self.h - 0.5 - 1e-9), 0, np.array(self.shape) - 1)
        stop = np.clip(np.floor(hi / self.h - 0.5 + 1e-9), 0, np.array(self.shape) - 1)
        start, stop = start.astype(int), stop.astype(int)
        stop = np.maximum(stop, start)
        return tuple(slice(a, b + 1) for a, b in zip(start, stop, strict=True))

    def box_cells(self, box: Box) -> np.ndarray:
        """Flat indices of the air voxels inside a box (the nearest air voxel if none)."""
        mask = np.zeros(self.shape, dtype=bool)
        mask[self.box_slices(box)] = True
        mask &= self.fluid
        if not mask.any():
            centre = (np.asarray(box[0]) + np.asarray(box[1])) / 2
            return np.array([self.nearest_air(centre)])
        return np.flatnonzero(mask)

    def region(self, box: Box, min_volume_m3: float = 0.0) -> np.ndarray:
        """Air voxels of a box, grown by neighbours until they hold ``min_volume_m3``.

        A sink must be able to draw its flow for a whole step from the voxels it acts on;
        on a coarse grid the box alone may be too small.
        """
        cells = self.box_cells(box)
        mask = np.zeros(self.shape, dtype=bool)
        mask.ravel()[cells] = True
        fluid = self.fluid
        while mask.sum() * self.voxel_m3 < min_volume_m3 and mask.sum() < fluid.sum():
            grown = mask.copy()
            for axis in range(3):
                grown |= np.roll(mask, 1, axis) & _not_wrapped(self.shape, axis, 1)
                grown |= np.roll(mask, -1, axis) & _not_wrapped(self.shape, axis, -1)
            mask = grown & fluid
        return np.flatnonzero(mask)

    def voxel_of(self, point: np.ndarray) -> tuple[int, int, int]:
        index = np.floor(np.asarray(point, float) / self.h).astype(int)
        index = np.clip(index, 0, np.array(self.shape) - 1)
        return tuple(int(i) for i in index)

    def nearest_air(self, point: np.ndarray) -> int:
        """Flat index of the air voxel closest to ``point``."""
        ijk = self.voxel_of(point)
        if not self.solid[ijk]:
            return int(np.ravel_multi_index(ijk, self.shape))
        centres = self.centres()[self.fluid.ravel()]
        best = np.argmin(((centres - np.asarray(point)) ** 2).sum(axis=1))
        return int(np.flatnonzero(self.fluid.ravel())[best])

    def centres(self) -> np.ndarray:
        """Centre of every voxel, shape ``(n, 3)``, in flat (C) order."""
        axes = [(np.arange(s) + 0.5) * h for s, h in zip(self.shape, self.h, strict=True)]
        grid = np.meshgrid(*axes, indexing="ij")
        return np.stack([g.ravel() for g in grid], axis=1)

    def cell_floor_box(self, cell: tuple[int, int], z0: float, z1: float,
                       half_width_m: float | None = None) -> Box:
        """A box standing on grid cell ``cell`` (centred, ``half_width_m`` across)."""
        x, y = self.testbed.cell_center_m(cell)
        if half_width_m is None:
            dx, dy = self.testbed.cell_size_m
            half_width_m = min(dx, dy) / 2
        return ((x - half_width_m, y - half_width_m, z0), (x + half_width_m, y + half_width_m, z1))

    def probe(self, points: np.ndarray) -> sparse.csr_matrix:
        """Matrix ``W`` with ``W @ field`` the trilinear value of a voxel field at each point.

        Solid neighbours are left out and the weights renormalised, so a sensor next to a
        cabinet reads the air beside it.
        """
        points = np.atleast_2d(np.asarray(points, dtype=float))
        rows, cols, vals = [], [], []
        shape = np.array(self.shape)
        fluid = self.fluid
        for r, point in enumerate(points):
            u = point / self.h - 0.5
            base = np.floor(u).astype(int)
            frac = u - base
            entries = []
            for corner in np.ndindex(2, 2, 2):
                idx = np.clip(base + corner, 0, shape - 1)
                w = np.prod(np.where(corner, frac, 1 - frac))
                if w > 0 and fluid[tuple(idx)]:
                    entries.append((int(np.ravel_multi_index(tuple(idx), self.shape)), w))
            if not entries:
                entries = [(self.nearest_air(point), 1.0)]
            total = sum(w for _, w in entries)
            for index, w in entries:
                rows.append(r)
                cols.append(index)
                vals.append(w / total)
        return sparse.csr_matrix((vals, (rows, cols)), shape=(len(points), self.n))


def _not_wrapped(shape: tuple[int, int, int], axis: int, shift: int) -> np.ndarray:
    """Mask that removes what ``np.roll`` carried round from the opposite face."""
    keep = np.ones(shape, dtype=bool)
    index = [slice(None)] * 3
    index[axis] = 0 if shift > 0 else -1
    keep[tuple(index)] = False
    return keep
