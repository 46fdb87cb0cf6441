"""How long the five-fold evaluation of the whole model zoo takes on the bundled sim corpus.

Loads the corpus' fog sessions (``corpus/grid-sweep`` and ``corpus/adaptation``), then runs
:func:`aerosafe_daq.models.evaluate.cross_validate` on the zoo (the two trivial rows and the
paper's nine models) with their default
hyper-parameters (the hybrids meta-trained with FOMAML, as the paper's Table II), one
compartment fit per fold shared by the hybrids, on ``--threads`` cores (torch's intra-op
threads and the OpenMP/BLAS pools). Prints one JSON object: the load and evaluation times,
each model's fitting time over the folds and its scores (the results are Table II's, so
``analysis/table2.py --from`` can draw them); ``--out`` also writes it to a file.

Target (issue 7): the whole evaluation under 20 minutes on 2 cores. Baseline: the same
evaluation before the trivial rows and the regenerated corpus, 894 s for 412 trials (five
folds, 2 cores); the JSON gives both totals and the time per trial beside them.
``--config tiny`` shrinks every model for a quick look (about a minute).

    .venv/bin/python benchmarks/bench_models.py [--data corpus] [--threads 2] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

TARGET_S = 20 * 60.0
BASELINE = {"evaluate_s": 894.0, "n_trials": 412, "folds": 5, "config": "default"}
"""The last measured Table II run before this corpus (2 cores)."""


def _shown(path) -> str:
    """A data path as the results show it: relative to the repository when inside it."""
    path = Path(path).resolve()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, nargs="+",
                        default=[ROOT / "corpus" / "grid-sweep", ROOT / "corpus" / "adaptation"])
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--models", default="all")
    parser.add_argument("--config", default="default")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = str(args.threads)

    import torch
    from threadpoolctl import threadpool_limits

    from aerosafe_daq import __version__
    from aerosafe_daq.models import evaluate, load_trials

    torch.set_num_threads(args.threads)
    start = time.perf_counter()
    trials = load_trials(args.data)
    load_s = time.perf_counter() - start

    def progress(done: int, total: int, text: str) -> None:
        print(f"[{time.perf_counter() - start:7.1f} s] {done}/{total} {text}", file=sys.stderr,
              flush=True)

    start_cv = time.perf_counter()
    with threadpool_limits(limits=args.threads):
        results = evaluate.cross_validate(trials, args.models, args.folds, args.seed,
                                          config=args.config, progress=progress)
    evaluate_s = time.perf_counter() - start_cv
    report = {
        "benchmark": "bench_models", "package_version": __version__,
        "python": platform.python_version(), "torch": torch.__version__,
        "machine": platform.machine(), "cpu_count": os.cpu_count(), "threads": args.threads,
        "data": [_shown(p) for p in args.data], "n_trials": len(trials),
        "sessions": sorted(set(trials.conditions["session"])), "folds": args.folds,
        "config": args.config, "seed": args.seed,
        "load_s": round(load_s, 1), "evaluate_s": round(evaluate_s, 1),
        "target_s": TARGET_S, "meets_target": evaluate_s < TARGET_S,
        "s_per_trial": round(evaluate_s / len(trials), 3),
        "baseline": {**BASELINE, "s_per_trial": round(BASELINE["evaluate_s"]
                                                      / BASELINE["n_trials"], 3)},
        "vs_baseline": (round(evaluate_s / BASELINE["evaluate_s"], 2)
                        if args.config == BASELINE["config"] and args.folds == BASELINE["folds"]
                        else None),
        "fit_s": {r["model"]: r["fit_s"] for r in results},
        "results": results,
    }
    text = json.dumps(evaluate.plain(report), indent=2)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
