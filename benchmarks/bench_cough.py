"""Cough detection cost: per-window latency on one core, and the live detector's CPU share.

1. **Per window** (target: p95 <= 20 ms on one core): the front end (15,600 samples to one
   96 x 64 log-mel patch) and the network, batch 1, for the default model (YAMNet through
   onnxruntime with one thread, then the head in numpy) and, as the baseline of the same run,
   the from-scratch CNN (torch, one thread). Median and p95 over ``--repeat`` windows after a
   warm-up. Run folders from ``--model`` / ``--cnn-model`` are used when given, else an
   untrained head and freshly initialized CNN weights (the cost does not depend on the
   weights).
2. **Live share**: :class:`~aerosafe_daq.audio.live.LiveDetector` fed ``--live-s`` seconds of
   4-channel 48 kHz int16 audio in 0.1 s blocks, unthreaded (every window scored in the
   call): process CPU seconds per second of audio, i.e. the share of one core the detector
   needs in real time, with the windows scored (one every 0.24 s).

Prints one JSON object; ``--out`` also writes it to a file.

    .venv/bin/python benchmarks/bench_cough.py [--model RUN] [--cnn-model RUN] [--repeat 300]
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

TARGET_P95_MS = 20.0


def timed(fn, items) -> list[float]:
    for item in items[:10]:
        fn(item)
    out = []
    for item in items:
        start = time.perf_counter()
        fn(item)
        out.append((time.perf_counter() - start) * 1e3)
    return out


def stats(ms: list[float]) -> dict:
    import numpy as np

    return {"median_ms": round(float(np.median(ms)), 3),
            "p95_ms": round(float(np.percentile(ms, 95)), 3)}


def yamnet_model(run: Path | None):
    import numpy as np

    from aerosafe_daq.audio.pretrained import YamnetCoughDetector, load_detector

    if run:
        return load_detector(run)
    model = YamnetCoughDetector()
    rng = np.random.default_rng(0)
    model.mean_, model.scale_ = np.zeros(1024), np.ones(1024)
    model.layers_ = [(rng.standard_normal((1024, 64)).astype(np.float32) * 0.03,
                      np.zeros(64, np.float32)),
                     (rng.standard_normal((64, 1)).astype(np.float32) * 0.1,
                      np.zeros(1, np.float32))]
    model.head_shift_ = model.prior_shift_ = 0.0
    return model


def cnn_model(run: Path | None):
    from aerosafe_daq.audio.classifier import CoughDetector, build_net

    if run:
        return CoughDetector.load(run)
    model = CoughDetector()
    model.net_, model.mean_, model.std_ = build_net().eval(), 0.0, 1.0
    return model


def per_window(model, windows) -> dict:
    fe = model.frontend
    patches = [fe.patches(w)[:1] for w in windows]
    return {"frontend": stats(timed(lambda w: fe.patches(w)[:1], windows)),
            "network": stats(timed(model.predict_patches, patches)),
            "total": stats(timed(lambda w: model.predict_patches(fe.patches(w)[:1]), windows))}


def live_share(model, seconds: float) -> dict:
    import numpy as np

    from aerosafe_daq.audio.live import LiveDetector
    from aerosafe_daq.devices.base import AudioBlock

    rate, block = 48000, 4800
    rng = np.random.default_rng(1)
    audio = rng.normal(0, 300, (int(seconds * rate), 4)).astype(np.int16)
    det = LiveDetector(model, rate, threaded=False)
    cpu = time.process_time()
    wall = time.perf_counter()
    for i in range(0, len(audio) - block + 1, block):
        det.feed(AudioBlock(audio[i:i + block], round(i / rate * 1e9), i))
    cpu = time.process_time() - cpu
    wall = time.perf_counter() - wall
    return {"audio_s": seconds, "channels": 4, "samplerate_hz": rate,
            "windows_scored": det.scored, "cpu_s": round(cpu, 3), "wall_s": round(wall, 3),
            "cpu_share_of_one_core": round(cpu / seconds, 4)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None, help="a yamnet run folder")
    parser.add_argument("--cnn-model", type=Path, default=None, help="a cnn run folder")
    parser.add_argument("--repeat", type=int, default=300)
    parser.add_argument("--live-s", type=float, default=60.0)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()

    import numpy as np
    import onnxruntime
    import torch

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    yam, cnn = yamnet_model(args.model), cnn_model(args.cnn_model)
    windows = [rng.standard_normal(yam.frontend.patch_samples) * 0.1
               for _ in range(args.repeat)]
    ours, base = per_window(yam, windows), per_window(cnn, windows)
    live = live_share(yam, args.live_s)
    result = {
        "benchmark": "cough_detection_cost",
        "window_s": yam.frontend.patch_s,
        "hop_s": yam.hop_s,
        "repeat": args.repeat,
        "yamnet_head": ours,
        "cnn_baseline": base,
        "yamnet_vs_cnn_total_median": round(ours["total"]["median_ms"]
                                            / base["total"]["median_ms"], 2),
        "target_p95_ms": TARGET_P95_MS,
        "meets_target": ours["total"]["p95_ms"] <= TARGET_P95_MS,
        "live": live,
        "model": str(args.model) if args.model else None,
        "python": platform.python_version(),
        "onnxruntime": onnxruntime.__version__,
        "torch": torch.__version__,
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
    }
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
