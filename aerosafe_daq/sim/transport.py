"""One time step of particle transport as a fixed sparse matrix: ``m(t + dt) = P m(t)``.

``m`` holds the particle content of every voxel. The flow is steady, so the step is the same
linear map every time and is built once per configuration. Two constructions:

``finite-volume`` (the reference). A generator ``G`` (``dm/dt = G m``) from the flow's face
velocities: donor-cell (upwind) advection through every face between two air voxels, eddy
diffusion ``D / h^2`` across the same faces, a vent's intake handing its content to the
vent's outlet at ``Q / V_intake`` (``1 - efficiency`` of it arriving), exhaust and leakage
removing theirs. Built from the same faces as the flow's ``div u = s``, a uniform
concentration stays uniform and mass is conserved exactly where nothing removes it. The
explicit step ``T = I + tau G`` (the largest ``tau`` that keeps it non-negative) is raised
to ``P = T^k`` by repeated squaring, pruned as it goes; exact, but ``P`` fills in with the
distance a jet travels in one step, so it is several times slower to apply.

``semi-lagrangian`` (the default). Each voxel takes the air that arrives at its centre: it
traces the flow back for ``dt`` (a trajectory integrated in sub-steps, stopping at walls and
furniture) and gathers from the 27 voxels around that departure point with the weights of a
Gaussian of variance ``2 D dt`` per axis (walls reflect it, furniture takes none), so each
row has 27 entries whatever the jet speed and a uniform field stays exactly uniform. Vent
outlets blow out what the intake drew in (less what the filter kept); leakage and
infiltration bring clean air. Gathering is not locally conservative, so each step ends by
scaling the field to the mass it must hold: what it held, less what the sinks took from
the voxels they act on (a global mass fixer, as in atmospheric transport models). The
correction is typically 1e-3 of the mass per step, a few per cent in the first seconds after
a puff, while the field is still sharp.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import sparse
from scipy.ndimage import map_coordinates
from scipy.special import ndtr

from .flow import FlowField, vent_cells

DEFAULT_DIFFUSIVITY = 2e-3
"""Small-scale eddy diffusivity of room air away from jets, m2/s (indoor values span 1e-3 to
1e-2); room-scale eddies are the world's mixing (``World``), jets add their own below."""
JET_EDDY = 0.03
"""Eddy diffusivity in a jet: ``JET_EDDY |u| JET_LENGTH_M`` (a round jet's turbulent
viscosity is about 0.028 of its centre-line speed times its half-width; Pope, ch. 5)."""
JET_LENGTH_M = 0.3
MAX_SIGMA_VOXELS = 0.7
"""The 27-voxel stencil holds a diffusion spread of at most this many voxels per step."""

DROP_BELOW = 1e-6
FLUSH_BELOW = 1e-30
METHODS = ("semi-lagrangian", "finite-volume")


@dataclass
class Transport:
    matrix: sparse.csr_matrix
    dt_s: float
    method: str
    diffusivity_m2_per_s: float
    keep: np.ndarray | None = None
    """Semi-Lagrangian only: share of each voxel's content that no sink takes in a step."""
    velocity: np.ndarray | None = None
    """The flow at voxel centres, shape (nx, ny, nz, 3), m/s (what carries a puff)."""

    def step(self, m: np.ndarray) -> np.ndarray:
        """Advance voxel contents ``m`` (shape ``(n,)`` or ``(n, k)``) by one step."""
        new = self.matrix @ m
        if self.keep is not None:
            # not `keep @ m`: a BLAS dot of this size starts threads, and threads that wait
            # on a busy second core cost more than the dot product itself
            held = np.einsum("i,i...->...", self.keep, m)
            now = new.sum(axis=0)
            new *= np.divide(held, now, out=np.ones_like(now), where=now > 0)
        # Far tails decay towards subnormal floats, which are a hundred times slower to
        # multiply; what is that small is nothing a sensor could see.
        new[new < FLUSH_BELOW] = 0.0
        return new


def step_for(resolution_m: float) -> float:
    """The default step: 1 s at 0.1 m and coarser, shorter on finer grids, so the diffusion
    spread per step stays within the neighbouring voxels."""
    return min(1.0, (resolution_m / 0.1) ** 2)


def build_transport(flow: FlowField, dt_s: float, diffusivity: float = DEFAULT_DIFFUSIVITY,
                    method: str = "semi-lagrangian") -> Transport:
    if method not in METHODS:
        raise ValueError(f"unknown transport method {method!r} (one of {', '.join(METHODS)})")
    if method == "finite-volume":
        explicit, k = _explicit_step(flow, dt_s, diffusivity)
        return Transport(_sorted(_power(explicit, k)), dt_s, method, diffusivity,
                         velocity=flow.centre_velocity())
    matrix, keep = _gather(flow, dt_s, diffusivity)
    return Transport(_sorted(matrix), dt_s, method, diffusivity, keep, flow.centre_velocity())


def _sorted(matrix: sparse.csr_matrix) -> sparse.csr_matrix:
    matrix.sum_duplicates()
    matrix.sort_indices()
    return matrix


def _explicit_step(flow: FlowField, dt_s: float,
                   diffusivity: float) -> tuple[sparse.csr_matrix, int]:
    generator = _generator(flow, diffusivity)
    outflow = -generator.diagonal()
    k = max(1, int(np.ceil(dt_s * float(outflow.max(initial=0.0)))))
    n = generator.shape[0]
    return (sparse.identity(n, format="csr") + (dt_s / k) * generator).tocsr(), k


def _generator(flow: FlowField, diffusivity: float) -> sparse.csr_matrix:
    room = flow.room
    n = room.n
    index = np.arange(n).reshape(room.shape)
    fluid = room.fluid
    rows, cols, rates = [], [], []

    def add(dest: np.ndarray, src: np.ndarray, rate: np.ndarray) -> None:
        keep = rate > 0
        rows.append(dest[keep])
        cols.append(src[keep])
        rates.append(rate[keep])

    for axis, face in enumerate(flow.faces):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        inner = [slice(None)] * 3
        inner[axis] = slice(1, -1)
        pair = fluid[tuple(lo)] & fluid[tuple(hi)]
        a, b = index[tuple(lo)][pair], index[tuple(hi)][pair]
        u = face[tuple(inner)][pair] / room.h[axis]
        d = np.full(len(a), diffusivity / room.h[axis] ** 2)
        add(b, a, np.maximum(u, 0) + d)   # a -> b: flow towards +axis, and diffusion
        add(a, b, np.maximum(-u, 0) + d)  # b -> a
    # `removal`: what leaves the air for good (filtered, exhausted, leaked)
    removal = np.full(n, flow.config.leakage_per_s)
    v = room.voxel_m3
    for vent in flow.config.vents:
        intake, outlet = vent_cells(room, vent)
        rate = vent.flow_m3_per_s / (len(intake) * v)
        removal[intake] += rate * vent.efficiency
        passed = rate * (1 - vent.efficiency) / len(outlet)
        add(np.repeat(outlet, len(intake)), np.tile(intake, len(outlet)),
            np.full(len(intake) * len(outlet), passed))
    for exhaust in flow.config.exhausts:
        cells = exhaust.cells(room)
        removal[cells] += exhaust.flow_m3_per_s / (len(cells) * v)
    moved = sparse.csr_matrix((np.concatenate(rates), (np.concatenate(rows),
                                                       np.concatenate(cols))), shape=(n, n))
    leaving = np.asarray(moved.sum(axis=0)).ravel() + removal
    leaving[~fluid.ravel()] = 0.0
    return (moved - sparse.diags(leaving)).tocsr()


def _power(step: sparse.csr_matrix, k: int) -> sparse.csr_matrix:
    """``step ** k`` by repeated squaring, kept sparse and exactly mass-conserving."""
    result = None
    square = step
    while True:
        if k & 1:
            result = square if result is None else _prune(square @ result)
        k >>= 1
        if not k:
            return result
        square = _prune(square @ square)


def _prune(matrix: sparse.csr_matrix) -> sparse.csr_matrix:
    matrix = matrix.tocsc()
    before = np.asarray(matrix.sum(axis=0)).ravel()
    matrix.data[np.abs(matrix.data) < DROP_BELOW] = 0.0
    matrix.eliminate_zeros()
    after = np.asarray(matrix.sum(axis=0)).ravel()
    scale = np.divide(before, after, out=np.ones_like(before), where=after > 0)
    return (matrix @ sparse.diags(scale)).tocsr()


def _gather(flow: FlowField, dt_s: float,
            diffusivity: float) -> tuple[sparse.csr_matrix, np.ndarray]:
    """The gathering matrix (rows sum to one, less clean air let in) and, per voxel, the
    share of its content left after the sinks."""
    room = flow.room
    n, v = room.n, room.voxel_m3
    cells = np.flatnonzero(room.fluid.ravel())
    departure = _trajectories(flow, cells, -dt_s)
    speed = np.sqrt((flow.centre_velocity() ** 2).sum(-1)).ravel()[cells]
    local = diffusivity + JET_EDDY * speed * JET_LENGTH_M
    sigma = np.minimum(np.sqrt(2 * local[:, None] * dt_s) / room.h,
                       np.maximum(MAX_SIGMA_VOXELS, np.sqrt(2 * diffusivity * dt_s) / room.h))
    src, weights = _spread(departure, sigma, room.shape, room.solid)
    fresh = np.full(n, np.exp(-flow.config.leakage_per_s * dt_s))  # clean air mixes in
    keep = fresh.copy()
    fluid_cells = len(cells)
    # A sink takes its flow's volume of air per step, at the concentration of the voxels it
    # draws from (they hold at least that volume, see VoxelRoom.region).
    for exhaust in flow.config.exhausts:
        out = exhaust.cells(room)
        keep[out] *= 1 - exhaust.flow_m3_per_s * dt_s / (len(out) * v)
        fresh[cells] *= np.exp(-exhaust.flow_m3_per_s / (fluid_cells * v) * dt_s)
    gathered = sparse.csr_matrix((weights.ravel(), (np.repeat(cells, 27), src.ravel())),
                                 shape=(n, n))
    blown = sparse.csr_matrix((n, n))
    renewed = np.zeros(n)
    for vent in flow.config.vents:
        intake, outlet = vent_cells(room, vent)
        keep[intake] *= 1 - vent.flow_m3_per_s * dt_s / (len(intake) * v) * vent.efficiency
        # the outlet's air is replaced at its own rate by what the intake drew in
        renew = 1 - np.exp(-vent.flow_m3_per_s / (len(outlet) * v) * dt_s)
        renewed[outlet] = renew
        blown = blown + sparse.csr_matrix(
            (np.full(len(intake) * len(outlet), renew * (1 - vent.efficiency) / len(intake)),
             (np.repeat(outlet, len(intake)), np.tile(intake, len(outlet)))), shape=(n, n))
    matrix = sparse.diags(fresh * (1 - renewed)) @ gathered + sparse.diags(fresh) @ blown
    return matrix.tocsr(), keep


def _trajectories(flow: FlowField, sources: np.ndarray, dt_s: float) -> np.ndarray:
    """Where the air at each voxel centre is ``dt_s`` later (earlier, for ``dt_s < 0``), in
    voxel-edge units (voxel i spans [i, i+1))."""
    room = flow.room
    velocity = flow.centre_velocity() / room.h  # voxels per second
    position = np.stack(np.unravel_index(sources, room.shape), axis=1) + 0.5
    substeps = max(1, int(np.ceil(float(np.abs(velocity).max(initial=0.0)) * abs(dt_s) / 0.5)))
    tau = dt_s / substeps
    upper = np.array(room.shape) - 1e-6
    for _ in range(substeps):  # midpoint rule; a step into furniture is not taken
        mid = np.clip(position + 0.5 * tau * _sample(velocity, position), 0, upper)
        new = np.clip(position + tau * _sample(velocity, mid), 0, upper)
        blocked = room.solid[tuple(np.floor(new).astype(int).T)]
        position = np.where(blocked[:, None], position, new)
    return position


def _sample(velocity: np.ndarray, position: np.ndarray) -> np.ndarray:
    coords = (position - 0.5).T  # map_coordinates puts sample k at voxel centre k
    return np.stack([map_coordinates(velocity[..., a], coords, order=1, mode="nearest")
                     for a in range(3)], axis=1)


def _spread(arrival: np.ndarray, sigma: np.ndarray, shape: tuple[int, ...],
            solid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 27 voxels around each point (flat indices) and their weights: the Gaussian's
    mass over each (``sigma``: per point and axis, in voxels), air voxels only, summing to
    one."""
    m = len(arrival)
    base = np.floor(arrival).astype(int)
    offsets = np.array([-1, 0, 1])
    axis_weights, axis_index = [], []
    for a in range(3):
        k = base[:, a, None] + offsets
        x = arrival[:, a, None]
        w = ndtr((k + 1 - x) / sigma[:, a, None]) - ndtr((k - x) / sigma[:, a, None])
        # a wall reflects: what would land beyond it lands in the voxel against it, so
        # diffusion has no flux through walls and a uniform field stays uniform there
        inside = np.clip(k, 0, shape[a] - 1)
        w = np.where(k == inside, w, 0.0) + _reflected(w, k, inside)
        axis_weights.append(w)
        axis_index.append(inside)
    w = (axis_weights[0][:, :, None, None] * axis_weights[1][:, None, :, None]
         * axis_weights[2][:, None, None, :]).reshape(m, 27)
    grid = (np.broadcast_to(axis_index[0][:, :, None, None], (m, 3, 3, 3)),
            np.broadcast_to(axis_index[1][:, None, :, None], (m, 3, 3, 3)),
            np.broadcast_to(axis_index[2][:, None, None, :], (m, 3, 3, 3)))
    dest = np.ravel_multi_index(grid, shape).reshape(m, 27)
    w = np.where(solid.ravel()[dest], 0.0, w)
    total = w.sum(axis=1, keepdims=True)
    stuck = total[:, 0] <= 0
    if stuck.any():  # walled in: stay in the voxel the trajectory ended in
        w[stuck] = 0.0
        w[stuck, 13] = 1.0
        total[stuck] = 1.0
    return dest, w / total


def _reflected(w: np.ndarray, k: np.ndarray, inside: np.ndarray) -> np.ndarray:
    """Weights that fell outside the room, moved onto the voxel they were clipped to."""
    outside = np.where(k != inside, w, 0.0)
    moved = np.zeros_like(w)
    for column in range(w.shape[1]):
        target = inside[:, column, None] == inside
        moved += np.where(target & (k == inside), outside[:, column, None], 0.0)
    return moved
