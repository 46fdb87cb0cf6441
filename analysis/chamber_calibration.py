"""Calibrate the twin of the robwiss salt chamber on its real SPS30 logs (tests/data).

A room the twin has never seen, from a testbed file and foreign logs: the natural-decay run
and the Core 400S runs, each its own run, with what the logs cannot say in a
``conditions.yaml`` beside them (salt from the nebuliser, the mixing fan on, the purifier on
in the Levoit runs, switched on at the end of the fill). The fill's length is read from each
log: the seconds from the release to its peak. Then ``aerosafe sim calibrate`` with two
held-out folds by run, writing the calibration, its figure and the JSON to OUT.

    python analysis/chamber_calibration.py --out runs/chamber-calibration
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "robwiss-sps30"
TESTBED = ROOT / "tests" / "data" / "testbeds" / "robwiss-chamber.yaml"
RUNS = ("20220804_ACH_vd.csv", "20220804a_Levoit400s_4_spd.csv",
        "20220804c_Levoit400s_4_spd.csv", "20220804e_Levoit400s_4_spd.csv",
        "20220805a_Levoit400s_4_spd.csv", "20220809a_Levoit400s_4_spd.csv")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "chamber-calibration")
    parser.add_argument("--budget", type=int, default=120)
    args = parser.parse_args()
    logs = args.out / "logs"
    if logs.exists():
        shutil.rmtree(logs)
    logs.mkdir(parents=True)
    conditions = {"aerosol": "salt", "ac": "on:on", "cough_cell": [1, 0], "orientation": "E",
                  "fog_s": 25}
    lines = [f"{k}: {json.dumps(v)}" for k, v in conditions.items()]
    for name in RUNS:
        shutil.copy(DATA / name, logs / name)
        if "Levoit" in name:
            frame = pd.read_csv(DATA / name)
            peak = float(frame.loc[frame["mPM2.5"].idxmax(), "time"] - frame["time"].iloc[0])
            per = dict(conditions, purifier="0,1:4", purifier_model="core-400s",
                       release_s=round(peak), purifier_on_s=round(peak))
            lines.append(f"{name}: {json.dumps(per)}")
    (logs / "conditions.yaml").write_text("\n".join(lines) + "\n")
    command = [sys.executable, "-m", "aerosafe_daq", "sim", "calibrate",
               "--testbed", str(TESTBED), "--out", str(args.out / "calibration.yaml"),
               "--free", "natural_mixing_m_s,deposition_scale,source_scale",
               "--no-gains", "--budget", str(args.budget), "--resolution", "0.15",
               "--folds", "2", "--json"]
    for name in RUNS:
        command += ["--data", str(logs / name)]
    result = subprocess.run(command, capture_output=True, text=True, check=False)
    if result.returncode:
        sys.exit(result.stderr or result.stdout)
    body = json.loads(result.stdout.strip().splitlines()[-1])
    (args.out / "result.json").write_text(json.dumps(body, indent=2) + "\n")
    print(json.dumps(body, indent=2))


if __name__ == "__main__":
    main()
