"""``aerosafe place`` (Algorithm 1 for one cough) and ``aerosafe evaluate placement`` (the
strategies side by side, closed-loop on the simulated testbed)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer
from rich.table import Table

from .common import (
    ArgumentError,
    console,
    examples_epilog,
    parse_cell,
    parse_cough,
    parse_duration,
    reporting,
)

DEFAULT_TESTBED = Path("chamber-3x3")  # the shipped testbed, by name (aerosafe_daq.examples)
MODEL_HELP = "A run folder written by aerosafe train --out."
TESTBED_HELP = ("The testbed file (furniture, outlets, accessible cells, occupied cells) the model "
                "was trained on.")
OBJECTIVE_HELP = ("What Algorithm 1 minimizes: mrt (the paper's room residence time) or exposure "
                  "(the time-integrated excess over the room, or the testbed's occupied cells).")
EXPOSURE_TOLERANCE_HELP = ("Tau of the exposure objective, a fraction of the lowest predicted "
                           "exposure (0.05: cells within 5 % count as best).")


def register(root: typer.Typer) -> None:
    """``place`` on the root; ``placement`` under the ``evaluate`` group (made if missing)."""
    root.command("place", epilog=examples_epilog(
        "aerosafe place --model runs/compartment --cough-cell 0,0 --orientation N "
        "--purifier-at 2,2 --ac low",
        "aerosafe place --model runs/compartment --cough-cell 1,1 --orientation E "
        "--objective exposure --tolerance '10 s'"))(place)
    for info in root.registered_groups:
        group = info.typer_instance
        if "evaluate" in (info.name, group.info.name):
            break
    else:
        group = typer.Typer(name="evaluate", no_args_is_help=True, help="Score models and "
                            "placement strategies.")
        root.add_typer(group)
    group.command("placement")(evaluate_placement)


def place(
    model: Path = typer.Option(..., "--model", help=MODEL_HELP),
    cough_cell: str = typer.Option(..., "--cough-cell", help="Where the cough came from: ROW,COL."),
    orientation: str = typer.Option(..., help="Heading of the cough: N, E, S or W."),
    purifier_at: str | None = typer.Option(None, "--purifier-at", help="Where the purifier is "
                                           "now, ROW,COL (the tie-break: the nearest wins)."),
    ac: str = typer.Option("off", help="off, or a fan level of the testbed's AC (low, high)."),
    ac_location: str | None = typer.Option(None, help="Where the AC stands (default: the "
                                           "testbed's)."),
    tolerance: str = typer.Option("5 s", help="Tau, a duration: cells this close to the best "
                                  "count as best (the mrt objective)."),
    objective: str = typer.Option("mrt", help=OBJECTIVE_HELP),
    exposure_tolerance: float = typer.Option(0.05, help=EXPOSURE_TOLERANCE_HELP),
    fan: int | None = typer.Option(None, help="Purifier fan level (default: the top one)."),
    layout: str = typer.Option("base", help="Furniture layout of the testbed."),
    testbed: Path = typer.Option(DEFAULT_TESTBED, help=TESTBED_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the decision as JSON."),
) -> None:
    """Algorithm 1 for one cough: the predicted residence time (or exposure) with the purifier
    at each cell, and the cell chosen."""
    with reporting():
        placer, bed = _placer(model, testbed, parse_duration(tolerance, "--tolerance"),
                             objective, exposure_tolerance)
        situation = _situation(bed, placer, cough_cell, orientation, purifier_at, ac,
                               ac_location, fan, layout)
        decision = placer.decide(situation)
    if as_json:
        print(json.dumps(decision.to_dict()))
        return
    what = ("room MRT (s)" if objective == "mrt" else
            f"exposure over {_where(placer)} (ug s/m3)")
    print(f"predicted {what} with the purifier at each cell, model {placer.model.name}; "
          f"cough at {list(situation.cough_cell)} facing {situation.orientation}, AC {ac}")
    console.print(_grid_table(bed, situation, decision))
    print("* chosen, + within tolerance, (P) the purifier now, - no place for it")
    print(f"chosen cell {list(decision.cell)} (predicted MRT {decision.mrt_s:.0f} s, exposure "
          f"{decision.exposure:.0f} ug s/m3): {decision.reason}; decided in "
          f"{decision.latency_s * 1000:.0f} ms")


def evaluate_placement(
    model: Path = typer.Option(..., "--model", help=MODEL_HELP),
    scenarios: int = typer.Option(20, help="Random scenarios (cough cell, orientation, AC)."),
    coughs: int = typer.Option(1, help="Coughs per scenario, 60 s apart: 1 or 3."),
    seed: int = typer.Option(0, help="Seed of the scenarios and the random neighbours."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON only."),
    out: Path = typer.Option(Path("evaluation"), help="Folder for the box plot (PNG) and the "
                             "per-scenario results (JSON)."),
    tolerance: str = typer.Option("5 s", help="Algorithm 1's tau, a duration (the mrt "
                                  "objective)."),
    objective: str = typer.Option("mrt", help=OBJECTIVE_HELP),
    exposure_tolerance: float = typer.Option(0.05, help=EXPOSURE_TOLERANCE_HELP),
    resolution: float = typer.Option(0.1, help="Sim voxel size, m (0.2: about 4x faster, a "
                                     "coarser flow than the models were trained on)."),
    truth: str = typer.Option("clean", help="clean: the true aerosol at the sensors; sensors: "
                              "the simulated SPS30 readings (noisier)."),
    travel: bool = typer.Option(False, "--travel", help="Start the purifier at the scenario's "
                                "cell and drive it after the cough, instead of standing there."),
    jobs: int = typer.Option(1, help="Sim trials run in this many processes."),
    testbed: Path = typer.Option(DEFAULT_TESTBED, help=TESTBED_HELP),
    calibration: Path | None = typer.Option(
        None, help="Twin calibration the sim's truth runs with (aerosafe sim calibrate; "
        "default: the testbed's)."),
    aerosol: str | None = typer.Option(
        None, help="What the simulated coughs release: fog, salt, respiratory (default: the "
        "testbed's)."),
) -> None:
    """Closed loop on the sim: each strategy's cell run in the world and scored by the true
    room MRT and exposure (optimal = Algorithm 1 by --objective, fixed corner, random
    neighbour, oracle)."""
    with reporting():
        from ..placement.closedloop import SimSettings, draw_scenarios, evaluate
        from ..placement.report import plot_strategies, write_results
        from .models import progress_bar

        if coughs not in (1, 3):
            raise ArgumentError(f"--coughs {coughs}: use 1 or 3")
        if scenarios < 1 or jobs < 1:
            raise ArgumentError("--scenarios and --jobs must be 1 or more")
        placer, bed = _placer(model, testbed, parse_duration(tolerance, "--tolerance"),
                             objective, exposure_tolerance)
        bed = _twin_of(bed, calibration, aerosol)
        placer.testbed = bed
        settings = SimSettings(resolution_m=resolution, truth=truth, travel=travel)
        drawn = draw_scenarios(bed, scenarios, coughs=coughs, seed=seed)
        with progress_bar(f"placement ({scenarios} scenarios)") as tick:
            result = evaluate(placer, drawn, settings, seed=seed, jobs=jobs, progress=tick)
        stem = "placement-single" if coughs == 1 else "placement-multi"
        stem += "" if objective == "mrt" else f"-{objective}"
        written = write_results(result, out, stem)
        written.append(plot_strategies(result, out / f"{stem}.png"))
    summary = result.summary()
    if as_json:
        print(json.dumps(summary))
        print(f"wrote {', '.join(map(str, written))}", file=sys.stderr)
        return
    console.print(_summary_table(summary))
    for metric in (objective, *(m for m in summary["metrics"] if m != objective)):
        share = summary["metrics"][metric]["optimal_at_or_below"]
        oracle = summary["metrics"][metric]["optimal_vs_oracle"]
        print(f"by {metric}{' (the objective)' if metric == objective else ''}: optimal at or "
              f"below fixed corner in {share['fixed-corner']:.0%} of scenarios, random "
              f"neighbour in {share['random-neighbour']:.0%}, both in {share['both']:.0%}; "
              f"{oracle['ratio_of_means']:.3f}x the oracle's mean")
    print(f"decisions took {summary['latency_s']['mean'] * 1000:.0f} ms on average")
    print(f"wrote {', '.join(map(str, written))}")


# ---- helpers ------------------------------------------------------------------------------
def _twin_of(bed, calibration: Path | None, aerosol: str | None):
    """The testbed with the twin's calibration and aerosol the options name, checked."""
    from ..sim.aerosol import load_aerosol
    from ..sim.twin import load_calibration

    update = {}
    if calibration is not None:
        load_calibration(calibration)
        update["calibration"] = str(calibration.resolve())
    if aerosol is not None:
        load_aerosol(aerosol)
        update["aerosol"] = aerosol
    return bed.model_copy(update=update) if update else bed


def _placer(run_dir: Path, testbed_path: Path, tolerance: float, objective: str,
            exposure_tolerance: float):
    from ..models import load_model
    from ..placement import OBJECTIVES, Placer
    from ..protocol import load_testbed

    if objective not in OBJECTIVES:
        raise ArgumentError(f"--objective {objective!r}: use one of {', '.join(OBJECTIVES)}")
    if not exposure_tolerance >= 0:
        raise ArgumentError(f"--exposure-tolerance {exposure_tolerance:g}: use 0 or more (a "
                            "fraction of the lowest exposure)")
    if not run_dir.exists():
        raise ArgumentError(f"--model {run_dir}: no such run folder (aerosafe train --out "
                            "writes one)")
    bed = load_testbed(testbed_path)
    return Placer(load_model(run_dir), bed, tolerance_s=tolerance, objective=objective,
                  exposure_tolerance=exposure_tolerance), bed


def _where(placer) -> str:
    occupied = placer.occupied
    return ("the occupied cells " + " ".join(f"{r},{c}" for r, c in occupied) if occupied
            else "the room")


def _situation(bed, placer, cough_cell: str, orientation: str, purifier_at: str | None,
               ac: str, ac_location: str | None, fan: int | None, layout: str):
    from ..placement import Situation
    cough, heading = parse_cough(bed, cough_cell, orientation, layout)
    here = None
    if purifier_at is not None:
        here = parse_cell(purifier_at, "--purifier-at")
        reason = bed.why_inaccessible(here, layout)
        if reason:
            raise ArgumentError(f"--purifier-at: {reason}")
    from .sim import ac_level

    power = ac_level(bed, ac) is not None
    if ac_location is not None and (bed.ac is None or ac_location not in bed.ac.locations):
        raise ArgumentError(f"--ac-location {ac_location!r}: use one of "
                            f"{', '.join(bed.ac.locations) if bed.ac else '(no AC)'}")
    levels = placer.grid.purifier_cadr_m3_h
    if fan is not None and fan not in levels:
        raise ArgumentError(f"--fan {fan}: the purifier has levels "
                            f"{', '.join(map(str, sorted(levels)))}")
    return Situation(cough_cell=cough, orientation=heading, purifier_cell=here,
                     ac_power=power, ac_fan=ac if power else None, ac_location=ac_location,
                     purifier_fan=fan, layout=layout)


def _grid_table(bed, situation, decision) -> Table:
    """The grid as the room is seen from above: north (the last row) at the top."""
    table = Table(show_lines=True)
    table.add_column("row \\ col", justify="right")
    for col in range(bed.grid.cols):
        table.add_column(str(col), justify="center")
    for row in reversed(range(bed.grid.rows)):
        cells = []
        for col in range(bed.grid.cols):
            cell = (row, col)
            if cell == tuple(situation.cough_cell):
                text = "cough"
            elif cell in decision.predicted_mrt_s:
                values = (decision.predicted_mrt_s if decision.objective == "mrt"
                          else decision.predicted_exposure)
                text = f"{values[cell]:.0f}"
                if cell == decision.cell:
                    text = f"[bold]{text} *[/bold]"
                elif cell in decision.candidates:
                    text += " +"
            else:
                text = "-"
            if situation.purifier_cell is not None and cell == tuple(situation.purifier_cell):
                text += " (P)"
            cells.append(text)
        table.add_row(f"{row}{' N' if row == bed.grid.rows - 1 else ''}", *cells)
    return table


def _summary_table(summary: dict) -> Table:
    table = Table(title=f"true room MRT (s) and exposure ({summary['exposure_unit']}) over "
                        f"{summary['scenarios']} scenario(s), {summary['coughs']} cough(s) "
                        f"each; Algorithm 1 by {summary['objective']}", title_justify="left")
    for name in ("strategy", "MRT mean", "median", "std", "min", "max", "censored",
                 "exposure mean", "median", "std"):
        table.add_column(name, justify="left" if name == "strategy" else "right")
    for name, s in summary["strategies"].items():
        table.add_row(name, f"{s['mrt_s']:.1f}", f"{s['median_s']:.1f}", f"{s['std_s']:.1f}",
                      f"{s['min_s']:.0f}", f"{s['max_s']:.0f}", str(s["censored"]),
                      f"{s['exposure']:.0f}", f"{s['exposure_median']:.0f}",
                      f"{s['exposure_std']:.0f}")
    return table
