"""How well can any model place the purifier on the sim? Rescore the saved placement scenarios.

    .venv/bin/python analysis/placement_ceiling.py                         # the twin rows only
    .venv/bin/python analysis/placement_ceiling.py --model runs/dtr ...    # and trained models
    .venv/bin/python analysis/placement_ceiling.py \
        --results analysis/results/placement-respiratory                   # another aerosol

The closed-loop evaluation (``analysis/placement_figure.py``) saved, for every scenario, the
true room MRT and the true exposure of every candidate cell
(``<results>/placement-{single,multi}.json``). So any other chooser can be scored without
running the sim again: it picks a cell per scenario, and the saved truth of that cell is
compared with the fixed corner's and the random neighbour's and with the best cell's, by each
score. Choosers:

- the saved Algorithm 1 choices, by MRT and by exposure (the last cell of a moving path);
- each ``--model`` run folder, through Algorithm 1 (``Placer``, tolerance ``--tolerance`` s or
  ``--exposure-tolerance``) by each objective, one static cell for the whole cough schedule;
- the **twin** at a coarser voxel (``--twin 0.15 0.2 0.3``): the simulator itself, the same
  physics and aerosol as the truth (0.1 m), at another resolution, every candidate run and the
  lowest room MRT (or exposure) taken. It is the best a model of this physics could hope to
  be; where it falls short of a target, the target asks for more than the physics' own
  numerical error allows.

Writes ``<results>/placement-ceiling.{json,md}`` (``--append``: keeping the rows of an
earlier run that this one does not redo). The twin rows take about 1 min per resolution
and panel on one core (0.06 to 1.5 s per run).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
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
METRICS = {"mrt": "mrt_s", "exposure": "exposure"}


def situation(scenario: dict) -> Situation:
    ac = scenario["ac"]
    fan, where = ac.split("@") if ac != "off" else (None, None)
    return Situation(cough_cell=tuple(scenario["cough_cell"]),
                     orientation=scenario["orientation"],
                     purifier_cell=tuple(scenario["purifier_start"]),
                     cough_times_s=tuple(scenario["cough_times_s"]), ac_power=ac != "off",
                     ac_fan=fan, ac_location=where, purifier_fan=3)


def score(scenarios: list[dict], chosen: list[str]) -> dict:
    """The issue's two figures, by each score, for one cell (``"r,c"``) chosen per scenario:
    the share at or below both baselines, the mean ratio to the best cell."""
    out = {}
    for metric, key in METRICS.items():
        at_or_below, ratio = [], []
        for scenario, cell in zip(scenarios, chosen, strict=True):
            truth, strategies = scenario[f"true_{key}"], scenario["strategies"]
            value = truth[cell]
            at_or_below.append(value <= strategies["fixed-corner"][key] + 1e-9
                               and value <= strategies["random-neighbour"][key] + 1e-9)
            ratio.append(value / min(truth.values()))
        out[metric] = {"at_or_below_both": round(float(np.mean(at_or_below)), 3),
                       "mean_vs_oracle": round(float(np.mean(ratio)), 4)}
    return {**out, "scenarios": len(scenarios)}


def model_choices(run_dir: Path, scenarios: list[dict], bed, objective: str, tolerance_s: float,
                  exposure_tolerance: float) -> list[str]:
    placer = Placer(load_model(run_dir), bed, tolerance_s=tolerance_s, objective=objective,
                    exposure_tolerance=exposure_tolerance)
    out = []
    for scenario in scenarios:
        cell = placer.decide(situation(scenario)).cell
        out.append(f"{cell[0]},{cell[1]}")
    return out


def twin_choices(resolution_m: float, scenarios: list[dict], bed, settings: SimSettings
                 ) -> dict[str, list[str]]:
    """The lowest cell by each score, every candidate run at ``resolution_m``."""
    coarse = replace(settings, resolution_m=resolution_m)
    out: dict[str, list[str]] = {metric: [] for metric in METRICS}
    for scenario in scenarios:
        sit = situation(scenario)
        runs = {key: run_path(bed, coarse, (sit, ((None, tuple(map(int, key.split(",")))),)))
                for key in sorted(scenario["true_mrt_s"])}
        for metric, key in METRICS.items():
            out[metric].append(min(runs, key=lambda k, f=key: (getattr(runs[k], f), k)))
    return out


def last_cell(scenario: dict) -> str:
    row, col = scenario["strategies"]["optimal"]["cells"][-1]
    return f"{row},{col}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, nargs="*", default=[], help="run folders")
    parser.add_argument("--twin", type=float, nargs="*", default=[0.15, 0.2, 0.3],
                        help="voxel sizes (m) of the twin rows")
    parser.add_argument("--tolerance", type=float, default=5.0)
    parser.add_argument("--exposure-tolerance", type=float, default=0.05)
    parser.add_argument("--results", type=Path, default=RESULTS,
                        help="the folder placement_figure.py wrote (--out)")
    parser.add_argument("--append", action="store_true",
                        help="keep the rows of placement-ceiling.json this run does not redo "
                        "(e.g. the twin rows, with --twin and no sizes)")
    args = parser.parse_args()
    rows = []
    aerosol = None
    for panel in PANELS:
        if not (args.results / f"placement-{panel}.json").exists():
            continue
        saved = {objective: json.loads((args.results / f"placement-{panel}{suffix}.json")
                                       .read_text())
                 for objective, suffix in (("mrt", ""), ("exposure", "-exposure"))}
        summary = saved["mrt"]["summary"]
        aerosol = summary.get("aerosol")
        bed = load_testbed(TESTBED)
        if aerosol:
            bed = bed.model_copy(update={"aerosol": aerosol})
        settings = SimSettings(**summary["settings"])
        scenarios = saved["mrt"]["scenarios"]
        for objective, result in saved.items():
            chosen = [last_cell(s) for s in result["scenarios"]]
            rows.append({"panel": panel, "chooser": f"saved optimal by {objective} (last cell)",
                         **score(scenarios, chosen)})
        for run_dir in args.model:
            for objective in METRICS:
                began = time.perf_counter()
                chosen = model_choices(run_dir, scenarios, bed, objective, args.tolerance,
                                       args.exposure_tolerance)
                rows.append({"panel": panel, "chooser": f"model {run_dir.name} by {objective}",
                             **score(scenarios, chosen),
                             "seconds": round(time.perf_counter() - began, 1)})
                print(json.dumps(rows[-1]), flush=True)
        for resolution in args.twin:
            began = time.perf_counter()
            chosen = twin_choices(resolution, scenarios, bed, settings)
            seconds = round(time.perf_counter() - began, 1)
            for objective in METRICS:
                rows.append({"panel": panel, "chooser": f"twin at {resolution:g} m by {objective}",
                             **score(scenarios, chosen[objective]), "seconds": seconds})
                print(json.dumps(rows[-1]), flush=True)
    saved_path = args.results / "placement-ceiling.json"
    if args.append and saved_path.exists():
        redone = {(r["panel"], r["chooser"]) for r in rows}
        kept = [r for r in json.loads(saved_path.read_text())
                if (r["panel"], r["chooser"]) not in redone]
        order = {panel: i for i, panel in enumerate(PANELS)}
        kind = {"saved": 0, "model": 1, "twin": 2}
        rows = sorted(kept + rows, key=lambda r: (order[r["panel"]],
                                                  kind[r["chooser"].split()[0]]))
    saved_path.write_text(json.dumps(rows, indent=1) + "\n")
    lines = ["| panel | chooser | by MRT: optimal <= both | MRT / best | by exposure: optimal "
             "<= both | exposure / best |", "|---|---|---:|---:|---:|---:|"]
    lines += [f"| {r['panel']} | {r['chooser']} | {100 * r['mrt']['at_or_below_both']:.1f} % | "
              f"{r['mrt']['mean_vs_oracle']:.3f} | "
              f"{100 * r['exposure']['at_or_below_both']:.1f} % | "
              f"{r['exposure']['mean_vs_oracle']:.3f} |" for r in rows]
    (args.results / "placement-ceiling.md").write_text(
        "# What any chooser reaches on the saved placement scenarios\n\n"
        f"Written by `analysis/placement_ceiling.py` (see its docstring); aerosol "
        f"{aerosol or 'the testbed default'}. Each chooser is scored by both scores, whatever it "
        "minimized: the share of scenarios at or below fixed corner and random neighbour, and "
        "the mean ratio to the best candidate cell.\n\n" + "\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
