"""How fast the simulated testbed runs a trial, against the obvious explicit scheme.

One trial of 17 minutes (2 min baseline + 15 min record), the AC on low and the purifier on,
at the default 0.1 m grid, sensors sampled every second: its speed as a multiple of real
time, with the configuration's flow and transport already built (they are cached) and with
them built from scratch. Beside it, in the same run, the naive twin of REFERENCE.md section
7: explicit first-order upwind advection plus diffusion, four size bins, float32 numpy
slicing, at the advective time-step limit, on the same flow field. Then how the cost grows
at 0.2 / 0.1 / 0.05 m, and the peak memory of the default-resolution run.

Prints one JSON object. Target (issue: the simulated testbed): >= 300x real time at 0.1 m,
peak memory under 1 GB.
"""

from __future__ import annotations

import json
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aerosafe_daq.catalog import PURIFIERS  # noqa: E402
from aerosafe_daq.protocol import load_testbed  # noqa: E402
from aerosafe_daq.protocol.plan import (  # noqa: E402
    AcState,
    CoughSequence,
    PurifierState,
    SettleRule,
    Trial,
)
from aerosafe_daq.sim import world as world_module  # noqa: E402
from aerosafe_daq.sim.flow import solve_flow  # noqa: E402
from aerosafe_daq.sim.trial import run_trial  # noqa: E402
from aerosafe_daq.sim.world import World  # noqa: E402

TARGET = 300.0
TRIAL_S = 17 * 60
TESTBED = load_testbed(ROOT / "protocols" / "testbeds" / "chamber-3x3.yaml")


def the_trial(record_s: float = 15 * 60, baseline_s: float = 2 * 60) -> Trial:
    cadr = PURIFIERS["core-200s"].cadr_m3_per_s[3]
    return Trial(0, 0, 0, (1, 1), "N", AcState(True, "low", "north", TESTBED.ac.fans["low"]),
                 PurifierState(True, (0, 1), False, 3, cadr), CoughSequence(1, 60.0, 0.95, 3.0),
                 baseline_s, record_s, SettleRule("none"))


def timed_trial(resolution_m: float, record_s: float = 15 * 60) -> dict:
    world_module._CACHE.clear()
    trial = the_trial(record_s)
    simulated = trial.baseline_s + trial.cough.fog_s + trial.record_s
    start = time.perf_counter()
    run_trial(World(TESTBED, resolution_m=resolution_m), trial)  # builds the configuration
    cold = time.perf_counter() - start
    world = World(TESTBED, resolution_m=resolution_m)
    start = time.perf_counter()
    frame = run_trial(world, trial)
    warm = time.perf_counter() - start
    matrix = world.transport.matrix
    return {
        "resolution_m": resolution_m,
        "voxels": int(world.room.n),
        "step_s": world.dt_s,
        "nonzeros_per_voxel": round(matrix.nnz / world.room.n, 1),
        "operator_mb": round((matrix.data.nbytes + matrix.indices.nbytes
                              + matrix.indptr.nbytes) / 2**20, 1),
        "simulated_s": simulated,
        "trial_s": round(warm, 3),
        "trial_with_build_s": round(cold, 3),
        "x_real_time": round(simulated / warm, 1),
        "x_real_time_with_build": round(simulated / cold, 1),
        "rows": len(frame),
    }, world


def naive_speed(world: World, simulated_s: float = 30.0) -> dict:
    """The explicit upwind twin on the same flow: per step cost x steps for 17 minutes."""
    flow = solve_flow(world.room, world.air)
    h = float(world.room.h[0])
    ux, uy, uz = (f.astype(np.float32) for f in flow.faces)
    speed = float(max(np.abs(ux).max(), np.abs(uy).max(), np.abs(uz).max()))
    dt = 0.8 * h / speed / 3  # the CFL limit of an explicit 3-D upwind step
    diffusivity = world.diffusivity_m2_per_s
    dt = min(dt, h * h / (6 * diffusivity) * 0.9)
    c = np.zeros((4, *world.room.shape), dtype=np.float32)
    c[:, 15, 15, 12] = 1.0
    steps = int(simulated_s / dt)
    start = time.perf_counter()
    for _ in range(steps):
        c = _naive_step(c, ux, uy, uz, np.float32(dt / h), np.float32(diffusivity * dt / h**2))
    elapsed = time.perf_counter() - start
    per_step = elapsed / steps
    full = per_step * TRIAL_S / dt
    return {"step_s": round(dt, 4), "ms_per_step": round(per_step * 1e3, 3),
            "trial_s": round(full, 2), "x_real_time": round(TRIAL_S / full, 1)}


def _naive_step(c, ux, uy, uz, courant, diffusion):
    out = c.copy()
    for axis, u in ((1, ux), (2, uy), (3, uz)):
        lo = [slice(None)] * 4
        hi = [slice(None)] * 4
        lo[axis], hi[axis] = slice(None, -1), slice(1, None)
        inner = [slice(None)] * 3
        inner[axis - 1] = slice(1, -1)
        face = u[tuple(inner)][None]
        flux = np.maximum(face, 0) * c[tuple(lo)] + np.minimum(face, 0) * c[tuple(hi)]
        grad = c[tuple(hi)] - c[tuple(lo)]
        out[tuple(lo)] -= courant * flux - diffusion * grad
        out[tuple(hi)] += courant * flux - diffusion * grad
    return out


def main() -> None:
    default, world = timed_trial(0.1)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    naive = naive_speed(world)
    scaling = [timed_trial(0.2)[0], default, timed_trial(0.05, record_s=3 * 60)[0]]
    result = {
        "benchmark": "sim-trial",
        "trial": "17 min (2 min baseline + 15 min), AC on low, Core 200S at fan 3",
        "default": default,
        "naive_explicit_upwind": naive,
        "speedup_vs_naive": round(default["x_real_time"] / naive["x_real_time"], 1),
        "by_resolution": [{k: r[k] for k in ("resolution_m", "voxels", "step_s",
                                             "nonzeros_per_voxel", "operator_mb",
                                             "x_real_time", "x_real_time_with_build")}
                          for r in scaling],
        "peak_memory_mb_at_default": round(peak_mb, 1),
        "target_x_real_time": TARGET,
        "meets_target": default["x_real_time"] >= TARGET and peak_mb < 1024,
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
