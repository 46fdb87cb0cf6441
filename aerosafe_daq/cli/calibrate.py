"""``aerosafe sim calibrate``: fit a room's twin to its own recordings."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ..protocol import load_testbed
from .common import ArgumentError, parse_duration, reporting


def register(app: typer.Typer) -> None:
    app.command("calibrate")(calibrate)


def calibrate(
    testbed: Path = typer.Option(..., help="Testbed file of the room recorded."),
    data: list[Path] = typer.Option(
        ..., help="A session folder, or a folder (or file) of per-sensor EDF/CSV logs; "
        "repeat for more. A conditions.yaml beside logs says what they cannot."),
    out: Path = typer.Option(..., help="Calibration file to write (YAML)."),
    folds: int = typer.Option(2, help="Held-out folds by run for the before/after figures "
                              "(0 or 1: none)."),
    free: str = typer.Option("", help="Comma-separated parameters to fit (default: the "
                             "ones the data can inform; see docs/simulation.md)."),
    budget: int = typer.Option(240, help="Twin evaluations per fit (each runs every case)."),
    resolution: float = typer.Option(0.2, help="Voxel size (m) of the twin while fitting."),
    workers: int = typer.Option(0, help="Local worker processes (0: one per core)."),
    scheduler: str | None = typer.Option(
        None, help="A Dask scheduler to run the twins on instead: tcp://HOST:8786."),
    aerosol: str | None = typer.Option(None, help="The aerosol of the recordings (default: "
                                       "the testbed's, or a conditions.yaml's)."),
    max_record: str = typer.Option("30 min", help="How long after each release is compared: "
                                   "a duration."),
    gains: bool = typer.Option(True, help="Fit a gain per sensor as well."),
    plot: Path | None = typer.Option(None, help="Figure of real against twin curves "
                                     "(default: beside --out, .png)."),
    seed: int = typer.Option(0, help="Seed of the search."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """Fit the twin's free parameters to recorded per-sensor curves and write a calibration
    file that sim trial, aerosafe run's sim devices and evaluate placement take."""
    with reporting():
        from ..sim.calibrate import FREE_DEFAULT, Problem, cases_from
        from ..sim.calibrate import calibrate as run
        from ..sim.parallel import mapper
        from ..sim.twin import DEFAULTS, PARAMETERS, save_calibration

        bed = load_testbed(testbed)
        if not 0.05 <= resolution <= 0.5:
            raise ArgumentError(f"--resolution {resolution} m: use 0.05 to 0.5 m")
        if budget < 8:
            raise ArgumentError(f"--budget {budget}: at least 8 twin evaluations")
        cases = cases_from(data, bed, max_record_s=parse_duration(max_record, "--max-record"),
                           aerosol=aerosol)
        chosen = _free(free, cases, FREE_DEFAULT, PARAMETERS)
        say = (lambda m: None) if as_json else (lambda m: print(m, flush=True))
        say(f"{len(cases)} releases from {len({c.run for c in cases})} runs; fitting "
            f"{', '.join(chosen)}")
        problem = Problem(bed, cases, chosen, DEFAULTS, resolution, gains)
        with mapper(scheduler, workers or None) as map_:
            result = run(problem, map_, folds=folds, budget=budget, seed=seed, progress=say)
        body = result["result"]
        save_calibration(out, result["params"], testbed=bed.name,
                         extra={"holdout": body["holdout"], "fit": body["fit"],
                                "data": [str(p) for p in data]})
        figure = plot or out.with_suffix(".png")
        if result["curves"]:
            from ..viz.figures import plot_calibration

            plot_calibration(result["curves"], figure)
        if as_json:
            print(json.dumps({"parameters": body["parameters"],
                              "sensor_gains": body["sensor_gains"],
                              "holdout": body["holdout"], "fit": body["fit"]}))
            return
        _print(body, DEFAULTS, PARAMETERS)
        print(f"wrote {out}")
        if result["curves"]:
            print(f"wrote {figure}")


def _free(text: str, cases, default, parameters) -> tuple[str, ...]:
    if text:
        names = tuple(n.strip() for n in text.split(",") if n.strip())
        for name in names:
            if name not in parameters:
                raise ArgumentError(f"--free: unknown parameter {name!r} (one of "
                                    f"{', '.join(parameters)})")
        return names
    from ..sim.aerosol import load_aerosol

    names = list(default)
    if not any(c.trial.ac.power for c in cases):  # nothing can tell the AC's share
        names = [n for n in names if n not in ("jet_mixing", "ac_filter_efficiency")]
    if all(load_aerosol(c.aerosol).volatile_fraction == 0 for c in cases):
        names = [n for n in names if n not in ("volatile_fraction", "evaporation_s")]
    return tuple(names)


def _print(body: dict, defaults, parameters) -> None:
    print(f"{'parameter':<24} {'default':>9} {'fitted':>9}  bounds")
    for name, value in body["parameters"].items():
        spec = parameters[name]
        prior = getattr(defaults, name)
        prior_text = "aerosol" if prior is None else f"{prior:.4g}"
        print(f"{name:<24} {prior_text:>9} {value:>9.4g}  [{spec.low:g}, {spec.high:g}] "
              f"{spec.unit}")
    if body["sensor_gains"]:
        gains = ", ".join(f"{k} {v:.3f}" for k, v in body["sensor_gains"].items())
        print(f"sensor gains: {gains}")
    hold = body["holdout"]
    if hold["before"]:
        print(f"held out ({hold['folds']} folds by {hold['by']}, {hold['after']['cases']} "
              "releases):")
        print(f"{'':<17} {'curve error':>14} {'peak time (s)':>16} {'MRT error (s)':>16}")
        rows = (("before", "twin, defaults"), ("after", "twin, calibrated"),
                ("mean_curve", "mean curve"), ("nothing", "no excess"))
        for label, text in rows:
            s = hold[label]
            print(f"{text:<17} {s['curve_error']:>6.3f} +- {s['curve_error_sd']:<5.3f}"
                  f"{s['peak_time_error_s']:>8.1f} +- {s['peak_time_error_s_sd']:<5.1f}"
                  f"{s['mrt_error_s']:>8.1f} +- {s['mrt_error_s_sd']:<5.1f}")
        print("(+- the spread over held-out releases; mean curve: each sensor's mean over the "
              "training runs; no excess: the room at its baseline throughout, curve error 1 "
              "by definition)")
    fit = body["fit"]
    print(f"fit on all {fit['cases']} releases: objective {fit['objective']:.4f}, "
          f"{fit['evaluations']} twin evaluations in {fit['seconds']:.0f} s")
