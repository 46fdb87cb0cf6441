"""Calibrate the twin of the robwiss salt chamber on its real SPS30 logs (tests/data).

A room the twin has never seen, from a testbed file and foreign logs: the natural-decay run
and the Core 400S runs, each its own run, with what the logs cannot say in a
``conditions.yaml`` beside them (salt from the nebuliser, the mixing fan on, the purifier on
in the Levoit runs). What is read from each log: the fill's length (the seconds from the
release to its peak) and when the purifier was switched on (the first time after the peak
that PM2.5 falls faster than 20 /h over 20 s, ten times the chamber's natural loss); a run
in which it never does is left out, said so. Then ``aerosafe sim calibrate`` with two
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

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "robwiss-sps30"
TESTBED = ROOT / "tests" / "data" / "testbeds" / "robwiss-chamber.yaml"
RUNS = ("20220804_ACH_vd.csv", "20220804a_Levoit400s_4_spd.csv",
        "20220804b_Levoit400s_4_spd.csv", "20220804c_Levoit400s_4_spd.csv",
        "20220804d_Levoit400s_4_spd.csv", "20220804e_Levoit400s_4_spd.csv",
        "20220804f_Levoit400s_4_spd.csv")
"""The natural decay and the Levoit runs of 4 August whose purifier is switched on within
the 1800 s the calibration compares (the later days' fills last 10-20 minutes)."""


def fill_and_switch(frame: pd.DataFrame) -> tuple[float, float | None]:
    """Seconds from the first sample to the fill's peak, and to the purifier's switch-on."""
    t = frame["time"].to_numpy(float) - float(frame["time"].iloc[0])
    c = frame["mPM2.5"].to_numpy(float)
    top = int(c.argmax())
    for i in range(top, len(t)):
        j = int(np.searchsorted(t, t[i] + 20.0))
        if j >= len(t) or c[j] <= 0 or c[i] <= 0:
            break
        if (np.log(c[i]) - np.log(c[j])) / (t[j] - t[i]) * 3600 > 20.0:
            return t[top], t[i]
    return t[top], None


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
            peak, switched = fill_and_switch(frame)
            if switched is None:
                print(f"{name}: the purifier is never seen switched on; left out",
                      file=sys.stderr)
                (logs / name).unlink()
                continue
            per = dict(conditions, purifier="0,1:4", purifier_model="core-400s",
                       release_s=round(peak), purifier_on_s=round(switched))
            lines.append(f"{name}: {json.dumps(per)}")
    (logs / "conditions.yaml").write_text("\n".join(lines) + "\n")
    command = [sys.executable, "-m", "aerosafe_daq", "sim", "calibrate",
               "--testbed", str(TESTBED), "--out", str(args.out / "calibration.yaml"),
               "--free", "natural_mixing_m_s,deposition_scale,source_scale",
               "--no-gains", "--budget", str(args.budget), "--resolution", "0.2",
               "--folds", "2", "--json"]
    for name in RUNS:
        if (logs / name).exists():
            command += ["--data", str(logs / name)]
    result = subprocess.run(command, capture_output=True, text=True, check=False)
    if result.returncode:
        sys.exit(result.stderr or result.stdout)
    body = json.loads(result.stdout.strip().splitlines()[-1])
    (args.out / "result.json").write_text(json.dumps(body, indent=2) + "\n")
    print(json.dumps(body, indent=2))


if __name__ == "__main__":
    main()
