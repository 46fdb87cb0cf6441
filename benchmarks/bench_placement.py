"""Decision latency of Algorithm 1, from the cough to the chosen cell, on one core.

The model: ``--model RUN_DIR`` (a run folder of ``aerosafe train``), else the best hybrid of the
paper, ``comp-gc-lstm-res``, trained here (default hyper-parameters, no MAML) on ``--data``
(default ``corpus/grid-sweep``, else ``datasets/sample``), and the built-in compartment model
beside it. The process is pinned to one CPU, torch to one thread, BLAS/OpenMP to one thread.

For each model and each objective of Algorithm 1 (``mrt``, the paper's, and ``exposure``, the
time-integrated excess): the first decision (cold: the first forward pass builds torch's
kernels) and ``--repeats`` (100) decisions of random scenarios (cough cell, orientation, AC
state, purifier cell), single and three coughs, each timed by ``Decision.latency_s`` (one
batched prediction for the 8 candidate cells, the MRTs and exposures, the choice) and by the
wall clock around ``Placer.decide``. Both objectives run the same scenarios in the same
process, alternating decision by decision, so the machine's load falls on both alike; a
decision by exposure computes the MRTs too (the fan policy runs on them).

Target (issue 8): under 1 s with the best hybrid model, by either objective. Prints one JSON
object: ``models.<name>.mrt`` and ``models.<name>.exposure`` side by side.
"""

from __future__ import annotations

import os
import sys

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_name] = "1"
if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, sorted(os.sched_getaffinity(0))[:1])

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aerosafe_daq.placement import (  # noqa: E402
    OBJECTIVES,
    Placer,
    builtin_model,
    draw_scenarios,
    grid_of,
)
from aerosafe_daq.protocol import load_testbed  # noqa: E402

TESTBED = ROOT / "protocols" / "testbeds" / "chamber-3x3.yaml"
TARGET_S = 1.0
HYBRID = "comp-gc-lstm-res"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--data", type=Path, nargs="+", default=None)
    parser.add_argument("--repeats", type=int, default=100)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()

    import torch

    torch.set_num_threads(1)
    testbed = load_testbed(TESTBED)
    report = {"target_s": TARGET_S, "cores": 1, "python": platform.python_version(),
              "torch": torch.__version__, "machine": platform.machine(), "models": {}}
    hybrid, how = _hybrid(args.model, args.data)
    report["hybrid"] = how
    for label, model in ((hybrid.name, hybrid),
                         ("compartment (built-in)", builtin_model.build(grid_of(testbed)))):
        report["models"][label] = _time(model, testbed, args.repeats)
    best = report["models"][hybrid.name]
    report["target_met"] = bool(all(best[o]["max_s"] < TARGET_S and best[o]["cold_s"] < TARGET_S
                                    for o in OBJECTIVES))
    text = json.dumps(report, indent=1)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")


def _hybrid(run_dir: Path | None, data: list[Path] | None):
    from aerosafe_daq.models import load_model, load_trials, make

    if run_dir is not None:
        model = load_model(run_dir)
        return model, f"loaded from {run_dir}"
    sources = data or [p for p in (ROOT / "corpus" / "grid-sweep", ROOT / "datasets" / "sample")
                       if p.is_dir()][:1]
    trials = load_trials(sources)
    start = time.perf_counter()
    model = make(HYBRID, threads=1).fit(trials)
    return model, (f"{HYBRID} trained here on {len(trials)} trials of "
                   f"{', '.join(map(str, sources))} in {time.perf_counter() - start:.0f} s")


def _time(model, testbed, repeats: int) -> dict:
    """Each objective's latencies on the same scenarios, decisions interleaved."""
    placers = {o: Placer(model, testbed, objective=o) for o in OBJECTIVES}
    scenarios = [s.situation for s in draw_scenarios(testbed, repeats, seed=1)]
    multi = [s.situation for s in draw_scenarios(testbed, repeats, coughs=3, seed=2)]
    out: dict = {o: {} for o in OBJECTIVES}
    for objective, placer in placers.items():  # the first one pays torch's kernels
        start = time.perf_counter()
        placer.decide(scenarios[0])
        out[objective]["cold_s"] = time.perf_counter() - start
    for label, batch in (("single", scenarios), ("three_coughs", multi)):
        wall: dict = {o: [] for o in OBJECTIVES}
        inner: dict = {o: [] for o in OBJECTIVES}
        for situation in batch:
            for objective, placer in placers.items():
                start = time.perf_counter()
                decision = placer.decide(situation)
                wall[objective].append(time.perf_counter() - start)
                inner[objective].append(decision.latency_s)
        for objective in OBJECTIVES:
            wall_a = np.array(wall[objective])
            out[objective][label] = {
                "mean_s": float(wall_a.mean()), "median_s": float(np.median(wall_a)),
                "p95_s": float(np.percentile(wall_a, 95)), "max_s": float(wall_a.max()),
                "decision_latency_median_s": float(np.median(inner[objective])),
                "n": len(wall_a)}
    for objective in OBJECTIVES:
        mine = out[objective]
        mine["max_s"] = max(mine["single"]["max_s"], mine["three_coughs"]["max_s"])
    out["exposure_over_mrt_median"] = {
        label: out["exposure"][label]["median_s"] / out["mrt"][label]["median_s"]
        for label in ("single", "three_coughs")}
    return out


if __name__ == "__main__":
    main()
