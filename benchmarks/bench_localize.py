"""How well and how fast a cough is localized on the sim's 3 x 3 chamber, cell by cell.

For every cell and seed: a cough-like burst (0.3-0.6 s) from the sim cougher's mouth (the
cell's centre at 1.2 m, 0.15 m ahead along a heading that turns N, E, S, W with the seed),
rendered by pyroomacoustics to the ceiling-centre array at each condition (RT60, SNR), then
localized (GCC-PHAT over all six pairs, 16x interpolation, least-squares direction, crossing
of the mouth-height plane). Reported per condition and per cell: cell accuracy, 3-D direction
error and azimuth error (median, 90th percentile, max, degrees), and the time per
localization; beside it the same delays taken over the whole render instead of the onset
window, which the room's echoes bias.

Prints one JSON object (``--out FILE`` also writes it). Target (issue 9): cell accuracy
>= 90 % with the ceiling-centre array.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aerosafe_daq.audio.localize import MOUTH_HEIGHT_M, localize  # noqa: E402
from aerosafe_daq.audio.render import SAMPLERATE_HZ, cough_burst, render_at_array  # noqa: E402
from aerosafe_daq.protocol import load_testbed  # noqa: E402
from aerosafe_daq.sim.sources import mouth_position  # noqa: E402

TESTBED = ROOT / "protocols" / "testbeds" / "chamber-3x3.yaml"
CONDITIONS = [(0.4, 20.0), (0.8, 10.0)]
HEADINGS = "NESW"
METHODS = {"onset": 0.02, "whole_block": None}


def _angle_deg(u: np.ndarray, v: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(u @ v, -1.0, 1.0))))


def _azimuth_error_deg(u: np.ndarray, v: np.ndarray) -> float:
    d = np.degrees(np.arctan2(u[1], u[0]) - np.arctan2(v[1], v[0]))
    return float(abs((d + 180.0) % 360.0 - 180.0))


def _stats(values: list[float]) -> dict[str, float]:
    a = np.asarray(values)
    return {"median": round(float(np.median(a)), 2),
            "p90": round(float(np.percentile(a, 90)), 2), "max": round(float(a.max()), 2)}


def evaluate(testbed, rt60_s: float, snr_db: float, seeds: int) -> dict:
    """Per-cell and overall accuracy and errors of each method at one condition."""
    array_m = np.asarray(testbed.microphone.position_m)
    rows: dict[str, list[dict]] = {m: [] for m in METHODS}
    render_s = []
    for cell in testbed.cells():
        for seed in range(seeds):
            rng = np.random.default_rng(1000 * seed + 10 * cell[0] + cell[1])
            heading = HEADINGS[seed % 4]
            source = mouth_position(testbed, cell, heading, MOUTH_HEIGHT_M)
            burst = cough_burst(SAMPLERATE_HZ, float(rng.uniform(0.3, 0.6)),
                                seed=int(rng.integers(1 << 30)))
            t0 = time.perf_counter()
            audio = render_at_array(burst, tuple(source), testbed, rt60_s=rt60_s,
                                    snr_db=snr_db, seed=int(rng.integers(1 << 30)))
            render_s.append(time.perf_counter() - t0)
            truth = (source - array_m) / np.linalg.norm(source - array_m)
            for method, window_s in METHODS.items():
                t0 = time.perf_counter()
                loc = localize(audio, SAMPLERATE_HZ, testbed, window_s=window_s)
                elapsed = time.perf_counter() - t0
                rows[method].append({
                    "cell": cell, "estimated": loc.cell, "elapsed_s": elapsed,
                    "point_m": [round(v, 3) for v in loc.point_m[:2]],
                    "source_m": [round(float(v), 3) for v in source[:2]],
                    "direction_error_deg": _angle_deg(loc.direction, truth),
                    "azimuth_error_deg": _azimuth_error_deg(loc.direction, truth)})
    out: dict = {"rt60_s": rt60_s, "snr_db": snr_db, "seeds_per_cell": seeds,
                 "render_s_median": round(float(np.median(render_s)), 3)}
    for method, results in rows.items():
        per_cell = {}
        for cell in testbed.cells():
            mine = [r for r in results if r["cell"] == cell]
            per_cell[f"{cell[0]}{cell[1]}"] = {
                "accuracy": round(float(np.mean([r["estimated"] == cell for r in mine])), 3),
                "estimated": [list(r["estimated"]) for r in mine],
                "sources_m": [r["source_m"] for r in mine],
                "points_m": [r["point_m"] for r in mine],
                "direction_error_deg": _stats([r["direction_error_deg"] for r in mine]),
                "azimuth_error_deg": _stats([r["azimuth_error_deg"] for r in mine])}
        out[method] = {
            "cell_accuracy": round(float(np.mean([r["estimated"] == r["cell"]
                                                  for r in results])), 3),
            "direction_error_deg": _stats([r["direction_error_deg"] for r in results]),
            "azimuth_error_deg": _stats([r["azimuth_error_deg"] for r in results]),
            "ms_per_localization": round(float(np.median([r["elapsed_s"] for r in results]))
                                         * 1e3, 2),
            "per_cell": per_cell}
    return out


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=4, help="renders per cell and condition")
    parser.add_argument("--conditions", default=",".join(f"{r:g}:{s:g}" for r, s in CONDITIONS),
                        help="RT60_S:SNR_DB pairs, comma-separated (default %(default)s)")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    conditions = [tuple(float(v) for v in c.split(":")) for c in args.conditions.split(",")]
    testbed = load_testbed(TESTBED)
    report = {"testbed": testbed.name, "array_m": list(testbed.microphone.position_m),
              "radius_m": testbed.microphone.radius_m, "samplerate_hz": SAMPLERATE_HZ,
              "mouth_height_m": MOUTH_HEIGHT_M, "target_cell_accuracy": 0.9,
              "conditions": [evaluate(testbed, rt60, snr, args.seeds) for rt60, snr in conditions]}
    text = json.dumps(report, indent=1)
    print(text)
    if args.out is not None:
        args.out.write_text(text + "\n")
    return report


if __name__ == "__main__":
    main()
