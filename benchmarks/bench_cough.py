"""Inference time of the cough detector per 0.96 s window on one core.

Times the two stages separately and together: the VGGish front end (15,600 samples to one
96 x 64 patch) and the CNN forward pass (batch 1, torch with one intra-op thread), median over
``--repeat`` windows after a warm-up. Uses a trained run folder when ``--model`` is given,
else freshly initialized weights (the cost does not depend on the weights). Prints one JSON
object; ``--out`` also writes it to a file.

Target (issue 9): under 20 ms per window on one core.

    .venv/bin/python benchmarks/bench_cough.py [--model RUN_DIR] [--repeat 200] [--out FILE]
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
os.environ.setdefault("OMP_NUM_THREADS", "1")

TARGET_MS = 20.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--repeat", type=int, default=200)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()

    import numpy as np
    import torch

    from aerosafe_daq.audio.classifier import CoughDetector, build_net
    from aerosafe_daq.audio.frontend import FrontEnd

    torch.set_num_threads(1)
    if args.model:
        model = CoughDetector.load(args.model)
    else:
        model = CoughDetector()
        model.net_, model.mean_, model.std_ = build_net().eval(), 0.0, 1.0
    fe: FrontEnd = model.frontend
    rng = np.random.default_rng(0)
    windows = [rng.standard_normal(fe.patch_samples) * 0.1 for _ in range(args.repeat)]

    def timed(fn, items) -> list[float]:
        for item in items[:10]:
            fn(item)
        out = []
        for item in items:
            start = time.perf_counter()
            fn(item)
            out.append((time.perf_counter() - start) * 1e3)
        return out

    patches = [fe.patches(w) for w in windows]
    frontend_ms = timed(fe.patches, windows)
    cnn_ms = timed(model.predict_patches, patches)
    total_ms = timed(model.predict_proba, windows)
    median = float(np.median(total_ms))
    result = {
        "benchmark": "cough_inference_per_window",
        "window_s": fe.patch_s,
        "threads": torch.get_num_threads(),
        "repeat": args.repeat,
        "frontend_ms_median": round(float(np.median(frontend_ms)), 3),
        "cnn_ms_median": round(float(np.median(cnn_ms)), 3),
        "total_ms_median": round(median, 3),
        "total_ms_p95": round(float(np.percentile(total_ms, 95)), 3),
        "parameters": sum(p.numel() for p in model.net_.parameters()),
        "target_ms": TARGET_MS,
        "meets_target": median < TARGET_MS,
        "model": str(args.model) if args.model else None,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "machine": platform.machine(),
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
