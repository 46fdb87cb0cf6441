"""How much faster than real time a whole session runs on the simulated testbed, end to end.

Runs ``aerosafe run PROTOCOL --out <tmp>`` as a user would (a fresh process: imports, the
flow fields of each configuration, the physics, the recorder writing the MCAP and the Parquet
tables at each trial's end) and divides the session's span on the simulated clock (first
trial start to last trial end, from trials.parquet) by the wall time of the command. The same
is reported for the engine alone (from the first trial's start to the last one's end, in the
process's own log) so start-up cost is visible.

Prints one JSON object. Target (issue: the engine and recorder): >= 100x real time end to
end, recording included. By default the quickstart (3 trials; start-up and flow fields weigh
most) and multi-cough (24 trials, about 9 simulated hours); name other protocols to run them
instead, e.g. ``protocols/grid-sweep.yaml`` (396 trials, about 118 simulated hours, 15 min).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
TARGET = 100.0


def run_session(protocol: Path, out: Path) -> dict:
    started = time.perf_counter()
    done = subprocess.run([sys.executable, "-m", "aerosafe_daq", "run", str(protocol),
                           "--out", str(out)], cwd=ROOT, capture_output=True, text=True,
                          check=False)
    wall = time.perf_counter() - started
    if done.returncode != 0:
        raise SystemExit(f"aerosafe run failed ({done.returncode}): {done.stderr[-2000:]}")
    trials = pd.read_parquet(out / "trials.parquet")
    span = (trials["end"].max() - trials["start"].min()).total_seconds()
    ledger = [json.loads(line) for line in (out / "ledger.jsonl").read_text().splitlines()]
    marks = [e["time"] for e in ledger if e["kind"] in ("trial_start", "trial_end")]
    engine_wall = max(marks) - min(marks)
    mcap_mb = (out / "recording.mcap").stat().st_size / 1e6
    pm_rows = len(pd.read_parquet(out / "pm.parquet", columns=["trial"]))
    return {"protocol": protocol.name, "trials": len(trials), "sim_span_s": round(span, 1),
            "wall_s": round(wall, 2), "engine_wall_s": round(engine_wall, 2),
            "x_real_time": round(span / wall, 1),
            "engine_x_real_time": round(span / engine_wall, 1),
            "pm_rows": pm_rows, "mcap_mb": round(mcap_mb, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("protocols", nargs="*", type=Path,
                        default=[ROOT / "protocols" / "quickstart.yaml",
                                 ROOT / "protocols" / "multi-cough.yaml"])
    args = parser.parse_args()
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        for i, protocol in enumerate(args.protocols):
            results.append(run_session(protocol.resolve(), Path(tmp) / f"s{i}"))
    worst = min(r["x_real_time"] for r in results)
    print(json.dumps({"benchmark": "engine on the simulated testbed, end to end",
                      "sessions": results, "target_x_real_time": TARGET,
                      "worst_x_real_time": worst, "pass": worst >= TARGET}, indent=2))


if __name__ == "__main__":
    main()
