"""How well can any model place the purifier on the sim? Rescore the saved placement scenarios.

    .venv/bin/python analysis/placement_ceiling.py                         # the twin rows only
    .venv/bin/python analysis/placement_ceiling.py --model runs/dtr ...    # and trained models

The closed-loop evaluation (``analysis/placement_figure.py``) saved, for every scenario, the
true room MRT of every candidate cell (``analysis/results/placement-{single,multi}.json``). So
any other chooser can be scored without running the sim again: it picks a cell per scenario,
and the saved truth of that cell is compared with the fixed corner's and the random
neighbour's. Choosers:

- each ``--model`` run folder, through Algorithm 1 (``Placer``, tolerance ``--tolerance``),
  one static cell for the scenario's whole cough schedule;
- the **twin** at a coarser voxel (``--twin 0.15 0.2 0.3``): the simulator itself, the same
  physics as the truth (0.1 m), at another resolution, every candidate run and the lowest
  room MRT taken. It is the best a model of this physics could hope to be; where it falls
  short of a target, the target asks for more than the physics' own numerical error allows.

Writes ``analysis/results/placement-ceiling.{json,md}``. The twin rows take about 1 min per
resolution and panel on one core (0.06 to 1.5 s per run).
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

from aerosafe_daq.models.base import load_model  # noqa: E402
from aerosafe_daq.placement import Placer, Situation  # noqa: E402
from aerosafe_daq.placement.closedloop import SimSettings, run_path  # noqa: E402
from aerosafe_daq.protocol import load_testbed  # noqa: E402

RESULTS = ROOT / "analysis" / "results"
TESTBED = ROOT / "protocols" / "testbeds" / "chamber-3x3.yaml"
PANELS = ("single", "multi")


def situation(scenario: dict) -> Situation:
    ac = scenario["ac"]
    fan, where = ac.split("@") if ac != "off" else (None, None)
    return Situation(cough_cell=tuple(scenario["cough_cell"]),
                     orientation=scenario["orientation"],
                     purifier_cell=tuple(scenario["purifier_start"]),
                     cough_times_s=tuple(scenario["cough_times_s"]), ac_power=ac != "off",
                     ac_fan=fan, ac_location=where, purifier_fan=3)


def score(scenarios: list[dict], chosen: list[str]) -> dict:
    """The issue's two figures for one cell (``"r,c"``) chosen per scenario."""
    at_or_below, ratio = [], []
    for scenario, cell in zip(scenarios, chosen, strict=True):
        truth, strategies = scenario["true_mrt_s"], scenario["strategies"]
        mrt = truth[cell]
        at_or_below.append(mrt <= strategies["fixed-corner"]["mrt_s"]
                           and mrt <= strategies["random-neighbour"]["mrt_s"])
        ratio.append(mrt / strategies["oracle"]["mrt_s"])
    return {"at_or_below_both": round(float(np.mean(at_or_below)), 3),
            "mean_vs_oracle": round(float(np.mean(ratio)), 4), "scenarios": len(scenarios)}


def model_choices(run_dir: Path, scenarios: list[dict], bed, tolerance_s: float) -> list[str]:
    placer = Placer(load_model(run_dir), bed, tolerance_s=tolerance_s)
    out = []
    for scenario in scenarios:
        cell = placer.decide(situation(scenario)).cell
        out.append(f"{cell[0]},{cell[1]}")
    return out


def twin_choices(resolution_m: float, scenarios: list[dict], bed) -> list[str]:
    settings = SimSettings(resolution_m=resolution_m)
    out = []
    for scenario in scenarios:
        sit = situation(scenario)
        mrt = {key: run_path(bed, settings, (sit, ((None, tuple(map(int, key.split(",")))),)))[0]
               for key in sorted(scenario["true_mrt_s"])}
        out.append(min(mrt, key=lambda k: (mrt[k], k)))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, nargs="*", default=[], help="run folders")
    parser.add_argument("--twin", type=float, nargs="*", default=[0.15, 0.2, 0.3],
                        help="voxel sizes (m) of the twin rows")
    parser.add_argument("--tolerance", type=float, default=5.0)
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    bed = load_testbed(TESTBED)
    rows = []
    for panel in PANELS:
        scenarios = json.loads((RESULTS / f"placement-{panel}.json").read_text())["scenarios"]
        saved = [f"{s['strategies']['optimal']['cells'][-1][0]},"
                 f"{s['strategies']['optimal']['cells'][-1][1]}" for s in scenarios]
        rows.append({"panel": panel, "chooser": "saved optimal (last cell)",
                     **score(scenarios, saved)})
        for run_dir in args.model:
            began = time.perf_counter()
            chosen = model_choices(run_dir, scenarios, bed, args.tolerance)
            rows.append({"panel": panel, "chooser": f"model {run_dir.name}",
                         **score(scenarios, chosen),
                         "seconds": round(time.perf_counter() - began, 1)})
            print(json.dumps(rows[-1]), flush=True)
        for resolution in args.twin:
            began = time.perf_counter()
            chosen = twin_choices(resolution, scenarios, bed)
            rows.append({"panel": panel, "chooser": f"twin at {resolution:g} m",
                         **score(scenarios, chosen),
                         "seconds": round(time.perf_counter() - began, 1)})
            print(json.dumps(rows[-1]), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "placement-ceiling.json").write_text(json.dumps(rows, indent=1) + "\n")
    lines = ["| panel | chooser | optimal <= both | mean / oracle |", "|---|---|---:|---:|"]
    lines += [f"| {r['panel']} | {r['chooser']} | {100 * r['at_or_below_both']:.1f} % | "
              f"{r['mean_vs_oracle']:.3f} |" for r in rows]
    (args.out / "placement-ceiling.md").write_text(
        "# What any chooser reaches on the saved placement scenarios\n\n"
        "Written by `analysis/placement_ceiling.py` (see its docstring).\n\n"
        + "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
