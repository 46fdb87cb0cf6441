"""How fast the simulated testbed runs a trial, against the obvious explicit scheme.

One trial of 17 minutes (2 min baseline + 15 min record), the AC on low and the purifier on,
at the default 0.1 m grid, sensors sampled every second: its speed as a multiple of real
time, with the configuration's flow and transport already built (they are cached) and with
them built from scratch. Beside it, in the same run, the naive twin of REFERENCE.md section
7: explicit first-order upwind advection plus diffusion, four size bins, float32 numpy
slicing, at the advective time-step limit, on the same flow field. Then how the cost grows
at 0.2 / 0.1 / 0.05 m, and the peak memory of the default-resolution run.

Then what each piece of the twin's physics costs, at 0.1 m with the flow cached: the same
trial with everything on and with each piece switched off in turn (best of ``--repeats``
runs of each, interleaved so a busy machine slows them alike):

- the travelling cough puff (``PuffTrack.advance`` answers False: the puff is handed to the
  flow where the mouth leaves it);
- room-scale eddy mixing (``World.mixing_per_s`` set to 0 after each configuration; the
  mixing arithmetic of ``World._step`` still runs then, so its own cost is also timed on
  the trial's tracer array, ``arithmetic_share``);
- the AC's own sinks (``World._ac_take`` None after each configuration);
- the size-sectioned aerosol: the time spent inside ``Aerosol.per_particle`` and
  ``Aerosol.sections`` (a counter and timer around them, no profiler), checked against a
  loop of ``per_particle`` calls timed alone.

Each piece's ``cost_share`` is the share of the all-on trial's time it takes,
``x_real_time_without`` the speed with it off. ``--quick`` times the pieces only (no naive
twin, no other resolutions) with two repeats.

Prints one JSON object. Target (issue: the twin's physics): >= 1,000x real time at 0.1 m with
the flow cached (2,189x before this physics), peak memory under 1 GB; ``meets_target`` takes
the best of the all-on runs (``physics_costs.all_on``), ``default`` is a single run.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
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
from aerosafe_daq.sim.aerosol import Aerosol  # noqa: E402
from aerosafe_daq.sim.flow import solve_flow  # noqa: E402
from aerosafe_daq.sim.sources import PuffTrack  # noqa: E402
from aerosafe_daq.sim.trial import run_trial  # noqa: E402
from aerosafe_daq.sim.world import World  # noqa: E402

TARGET = 1000.0
BEFORE_PHYSICS = 2189.0
"""x real time at 0.1 m with the flow cached before the travelling puff, eddy mixing, the
AC's sinks and the sectioned aerosol (the issue's figure)."""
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


# ---- what each piece of the physics costs ---------------------------------------------------
@contextlib.contextmanager
def _patched(owner, name: str, replacement):
    original = getattr(owner, name)
    setattr(owner, name, replacement(original))
    try:
        yield
    finally:
        setattr(owner, name, original)


def _after(method, **attributes):
    """``method`` followed by setting ``attributes`` on the world (after each configuration)."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        out = method(self, *args, **kwargs)
        for key, value in attributes.items():
            setattr(self, key, value)
        return out

    return wrapper


PIECES = {
    "travelling cough puff": lambda: _patched(
        PuffTrack, "advance", lambda _original: lambda self, *a, **k: False),
    "room-scale eddy mixing": lambda: _patched(
        World, "_mixing", lambda original: _after(original, mixing_per_s=0.0)),
    "AC's own sinks": lambda: _patched(  # the share it takes per voxel (older: keeps)
        World, "_local_sinks", lambda original: _after(original, _ac_take=None,
                                                       _ac_keep=None)),
}


def _ac_sinks_active(world: World) -> bool:
    return any(getattr(world, name, None) is not None for name in ("_ac_take", "_ac_keep"))


class _Stopwatch:
    """Calls of and seconds inside the wrapped methods, outermost calls only (``per_particle``
    calls ``sections``)."""

    def __init__(self) -> None:
        self.calls: dict[str, int] = {}
        self.seconds = 0.0
        self._depth = 0

    def wrap(self, method):
        name = method.__name__
        self.calls[name] = 0

        @functools.wraps(method)
        def wrapper(*args, **kwargs):
            if self._depth:
                return method(*args, **kwargs)
            self.calls[name] += 1
            self._depth += 1
            began = time.perf_counter()
            try:
                return method(*args, **kwargs)
            finally:
                self.seconds += time.perf_counter() - began
                self._depth -= 1

        return wrapper


def _warm_trial() -> tuple[float, World]:
    """Seconds of the trial at 0.1 m on a fresh world, its configurations' flow cached."""
    world = World(TESTBED, resolution_m=0.1)
    start = time.perf_counter()
    run_trial(world, the_trial())
    return time.perf_counter() - start, world


def _per_particle_loop(calls: int = 2000) -> float:
    """Seconds per ``per_particle`` call as the sensors' reads make it (a fresh release)."""
    aerosol = World(TESTBED, resolution_m=0.1).aerosol
    ages = np.linspace(1.0, 900.0, calls)
    start = time.perf_counter()
    for age in ages:
        aerosol.per_particle(float(age), 2.0)
    return (time.perf_counter() - start) / calls


def _mixing_arithmetic_s(world: World, steps: int, repeats: int = 3) -> float:
    """The eddy-mixing update of ``World._step`` on one settled tracer, ``steps`` times."""
    part = np.full((world.room.n, 1), 1.0 / world.room.n)
    mixed = 1 - np.exp(-world.mixing_per_s * world.dt_s)
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(steps):
            part = (1 - mixed) * part + mixed * np.outer(world._fluid_share, part.sum(axis=0))
        best = min(best, time.perf_counter() - start)
    return best


def physics_costs(repeats: int) -> dict:
    """The trial with everything on and with each piece off, best of ``repeats`` each."""
    trial = the_trial()
    simulated = trial.baseline_s + trial.cough.fog_s + trial.record_s
    world_module._CACHE.clear()
    _, world = _warm_trial()  # builds (caches) the trial's configurations
    on = {"ac_sinks_active": _ac_sinks_active(world),
          "mixing_per_s": round(world.mixing_per_s, 5),
          "turbulence_m_per_s": round(world.turbulence_m_per_s, 4),
          "aerosol": world.aerosol.name}
    best = dict.fromkeys(["all on", *PIECES], np.inf)
    for _ in range(repeats):
        best["all on"] = min(best["all on"], _warm_trial()[0])
        for piece, switch_off in PIECES.items():
            with switch_off():
                best[piece] = min(best[piece], _warm_trial()[0])
    timed, inside, calls = np.inf, 0.0, {}
    for _ in range(repeats):
        stopwatch = _Stopwatch()
        with _patched(Aerosol, "per_particle", stopwatch.wrap), \
                _patched(Aerosol, "sections", stopwatch.wrap):
            seconds = _warm_trial()[0]
        if seconds < timed:
            timed, inside, calls = seconds, stopwatch.seconds, stopwatch.calls
    loop_s = _per_particle_loop()
    all_on = best["all on"]
    pieces = [{"piece": piece, "x_real_time_without": round(simulated / best[piece], 1),
               "cost_share": round((all_on - best[piece]) / all_on, 3)} for piece in PIECES]
    steps = int(trial.record_s / world.dt_s)
    pieces[1]["arithmetic_share"] = round(_mixing_arithmetic_s(world, steps) / all_on, 3)
    pieces.append({
        "piece": "size-sectioned aerosol",
        "x_real_time_without": round(simulated / (timed - inside), 1),
        "cost_share": round(inside / timed, 3),
        "calls_per_trial": calls,  # "sections": outside per_particle (merging pools)
        "us_per_per_particle_call_in_the_trial": round(
            inside / max(calls["per_particle"], 1) * 1e6, 1),
        "us_per_per_particle_call_in_a_loop": round(loop_s * 1e6, 1),
        "loop_estimate_share": round(calls["per_particle"] * loop_s / all_on, 3),
    })
    return {"resolution_m": 0.1, "flow_cached": True, "repeats": repeats,
            "simulated_s": simulated, "all_on": on | {
                "trial_s": round(all_on, 3), "x_real_time": round(simulated / all_on, 1)},
            "pieces": pieces}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="the pieces' costs only, two repeats")
    parser.add_argument("--repeats", type=int, default=None,
                        help="runs of each variant of the pieces' trial (default 5)")
    args = parser.parse_args()
    repeats = args.repeats or (2 if args.quick else 5)
    default, world = timed_trial(0.1)
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    physics = physics_costs(repeats)
    result = {
        "benchmark": "sim-trial",
        "quick": args.quick,
        "trial": "17 min (2 min baseline + 15 min), AC on low, Core 200S at fan 3",
        "default": default,
    }
    if not args.quick:
        naive = naive_speed(world)
        scaling = [timed_trial(0.2)[0], default, timed_trial(0.05, record_s=3 * 60)[0]]
        result |= {
            "naive_explicit_upwind": naive,
            "speedup_vs_naive": round(default["x_real_time"] / naive["x_real_time"], 1),
            "by_resolution": [{k: r[k] for k in ("resolution_m", "voxels", "step_s",
                                                 "nonzeros_per_voxel", "operator_mb",
                                                 "x_real_time", "x_real_time_with_build")}
                              for r in scaling],
        }
    result |= {
        "physics_costs": physics,
        "peak_memory_mb_at_default": round(peak_mb, 1),
        "target_x_real_time": TARGET,
        "x_real_time_before_this_physics": BEFORE_PHYSICS,
        "meets_target": physics["all_on"]["x_real_time"] >= TARGET and peak_mb < 1024,
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
