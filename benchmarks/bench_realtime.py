"""How well ``aerosafe run`` keeps real time, and what recording costs, on this host.

(a) A real-time session of the engine (a child process, unattended) on the emulated lab of
``tests/emulated_lab.py``: nine SPS30s on ptys fed by a sim World, the LCUS board, two rover
agents, the local VeSync cloud. Measured from what the emulators received, not from what the
engine says it did: each cough-sequence relay edge's arrival at the board minus its scheduled
time (the board stamps frames with the host's ``monotonic_ns``; ``session.json`` maps it to the
session epoch), and each sensor's sample spacing minus 1 s.

(b) The recorder's writer thread for 30 s of real time (``--quick``: 5 s): 9 sensors at 1 Hz
and a 4-channel 48 kHz int16 microphone in 0.1 s blocks, then ``finish()``. Its CPU is the
writer thread's ``time.thread_time()`` over the wall time; the whole process's CPU (the
producer encoding the audio, the Parquet export at the end) is given beside it.

Prints one JSON object. Targets (the engine issue), compared in the same run: relay edge error
p99 <= 5 ms; sample spacing within +-20 ms of 1 s at p1 and p99; recorder writer < 5 % of a
core. ``--quick`` runs one short trial and 5 s of recorder.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aerosafe_daq.clock import RealClock  # noqa: E402
from aerosafe_daq.devices.base import AudioBlock, PmSample  # noqa: E402
from aerosafe_daq.protocol import load_testbed  # noqa: E402
from aerosafe_daq.recording import Recorder, Session  # noqa: E402
from aerosafe_daq.sim.emulators.sps30_model import BACKGROUND  # noqa: E402
from aerosafe_daq.sim.world import World  # noqa: E402
from tests.emulated_lab import (  # noqa: E402
    TESTBED,
    EmulatedLab,
    relay_edges,
    run_engine,
    sample_spacing_s,
    write_protocol,
)

EDGE_P99_MS = 5.0
SPACING_MS = 20.0
RECORDER_CPU_PCT = 5.0
SENSORS = 9
AUDIO_RATE, AUDIO_CHANNELS, AUDIO_BLOCK_S = 48000, 4, 0.1


def _pct(values: np.ndarray, q: float) -> float:
    return round(float(np.percentile(values, q)), 3) if values.size else float("nan")


def realtime_session(quick: bool) -> dict:
    """One engine run on the emulated lab; relay edge errors and sample spacing."""
    shape = (dict(trials=1, baseline="3 s", record="6 s", count=2, interval="3 s") if quick
             else dict(trials=3, baseline="3 s", record="12 s", count=4, interval="3 s"))
    world = World(load_testbed(TESTBED), resolution_m=0.2, clock=RealClock())
    with tempfile.TemporaryDirectory(prefix="bench-realtime-") as tmp:
        folder = Path(tmp)
        protocol = write_protocol(folder / "bench-realtime.yaml", fog="1 s", duration="0.5 s",
                                  **shape)
        with EmulatedLab(folder / "lab", world=world) as lab:
            began = time.perf_counter()
            result = run_engine(protocol, lab, folder / "session", timeout_s=600)
            wall_s = time.perf_counter() - began
            log = lab.relay_log()
        if result.returncode != 0:
            raise SystemExit(f"aerosafe run failed (exit {result.returncode}):\n"
                             f"{result.stdout}\n{result.stderr}")
        session = Session(folder / "session")
        edges, unclaimed = relay_edges(session, log)
        spacing = sample_spacing_s(session, lab.sensor_ids)
        statuses = list(session.trials.status)
    errors = np.array([e.error_ms for e in edges if e.arrived_ns is not None])
    lag = np.array([(e.sent_ns - e.scheduled_ns) / 1e6 for e in edges])
    wire = np.array([(e.arrived_ns - e.sent_ns) / 1e6 for e in edges if e.arrived_ns])
    gaps = np.concatenate(list(spacing.values())) if spacing else np.array([])
    off_ms = (gaps - 1.0) * 1e3
    edge_p99 = _pct(np.abs(errors), 99)
    p1, p99 = _pct(off_ms, 1), _pct(off_ms, 99)
    return {
        "session": {"trials": statuses, "sensors": len(spacing), "wall_s": round(wall_s, 1),
                    "shape": shape},
        "relay_edge_error_ms": {
            "edges": len(edges), "missing": sum(e.arrived_ns is None for e in edges),
            "frames_not_in_schedule": len([f for f in unclaimed if f[2]]),
            "p50": _pct(errors, 50), "p99": _pct(errors, 99),
            "max": round(float(errors.max()), 3) if errors.size else float("nan"),
            "abs_p99": edge_p99,
            "scheduled_to_sent_p99": _pct(lag, 99), "sent_to_board_p99": _pct(wire, 99),
            "target_abs_p99": EDGE_P99_MS,
            "pass": bool(errors.size == len(edges) > 0 and edge_p99 <= EDGE_P99_MS),
        },
        "sample_spacing_minus_1s_ms": {
            "gaps": int(gaps.size), "p1": p1, "p99": p99,
            "min": round(float(off_ms.min()), 3) if off_ms.size else float("nan"),
            "max": round(float(off_ms.max()), 3) if off_ms.size else float("nan"),
            "per_sensor_p1_p99": {s: [_pct((g - 1.0) * 1e3, 1), _pct((g - 1.0) * 1e3, 99)]
                                  for s, g in spacing.items()},
            "target_abs": SPACING_MS,
            "pass": bool(gaps.size > 0 and abs(p1) <= SPACING_MS and abs(p99) <= SPACING_MS),
        },
    }


def recorder_cpu(seconds: float) -> dict:
    """Drive a Recorder in real time with 9 sensors and a 48 kHz array; its CPU share."""
    clock = RealClock()
    block_frames = round(AUDIO_RATE * AUDIO_BLOCK_S)
    rng = np.random.default_rng(7)
    audio = rng.normal(0, 300, (block_frames * 10, AUDIO_CHANNELS)).astype(np.int16)
    sensors = [f"pm-{i // 3}{i % 3}" for i in range(SENSORS)]
    with tempfile.TemporaryDirectory(prefix="bench-recorder-") as tmp:
        process0, wall0 = time.process_time(), time.perf_counter()
        recorder = Recorder(Path(tmp) / "session", clock=clock)
        start_ns = clock.monotonic_ns()
        blocks = round(seconds / AUDIO_BLOCK_S)
        per_second = round(1 / AUDIO_BLOCK_S)
        for k in range(blocks):
            due_ns = start_ns + round(k * AUDIO_BLOCK_S * 1e9)
            wait_s = (due_ns - clock.monotonic_ns()) / 1e9
            if wait_s > 0:
                time.sleep(wait_s)
            frames = audio[(k % 10) * block_frames:(k % 10 + 1) * block_frames]
            recorder.audio("array", AudioBlock(frames, due_ns, k * block_frames), AUDIO_RATE)
            if k % per_second == 0:
                now = clock.monotonic_ns()
                for sensor in sensors:
                    recorder.pm(sensor, PmSample.from_values(BACKGROUND, now))
        drive_s = time.perf_counter() - wall0
        recorder.finish()
        wall_s = time.perf_counter() - wall0
        process_s = time.process_time() - process0
        stats = recorder.stats
        mcap_mb = (Path(tmp) / "session" / "recording.mcap").stat().st_size / 2**20
    writer_pct = 100 * stats["cpu_s"] / wall_s
    return {
        "seconds": seconds, "drive_wall_s": round(drive_s, 2), "wall_s": round(wall_s, 2),
        "load": f"{SENSORS} sensors at 1 Hz, {AUDIO_CHANNELS} x {AUDIO_RATE} Hz int16 in "
                f"{AUDIO_BLOCK_S:g} s blocks",
        "writer_cpu_s": round(stats["cpu_s"], 3), "writer_cpu_pct": round(writer_pct, 2),
        "process_cpu_s": round(process_s, 3),
        "process_cpu_pct": round(100 * process_s / wall_s, 2),
        "messages": stats["written"], "dropped": stats["dropped"], "errors": stats["errors"],
        "mcap_mb": round(mcap_mb, 1),
        "target_writer_cpu_pct": RECORDER_CPU_PCT,
        "pass": bool(writer_pct < RECORDER_CPU_PCT and stats["dropped"] == 0),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="one short trial, 5 s recorder")
    args = parser.parse_args()
    engine = realtime_session(args.quick)
    recorder = recorder_cpu(5.0 if args.quick else 30.0)
    result = {
        "benchmark": "realtime",
        "quick": args.quick,
        "host": {"cpus": os.cpu_count(), "python": platform.python_version(),
                 "platform": platform.platform()},
        **engine,
        "recorder": recorder,
        "pass": bool(engine["relay_edge_error_ms"]["pass"]
                     and engine["sample_spacing_minus_1s_ms"]["pass"] and recorder["pass"]),
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
