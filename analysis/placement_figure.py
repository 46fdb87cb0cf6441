"""The paper's placement figure on the sim: true room MRT and exposure per strategy, single and
three coughs, with Algorithm 1 by MRT (the paper's) and by exposure.

    .venv/bin/python analysis/placement_figure.py                    # built-in model, 40 + 20
    .venv/bin/python analysis/placement_figure.py --model RUN_DIR    # a trained model
    .venv/bin/python analysis/placement_figure.py --aerosol respiratory \
        --out analysis/results/placement-respiratory                 # another aerosol
    .venv/bin/python analysis/placement_figure.py --from             # redraw the saved runs

For each panel, random scenarios (cough cell, orientation, AC state; seed 0) are run closed-loop
on the simulated testbed (:func:`aerosafe_daq.placement.evaluate`): Algorithm 1's cell, the fixed
corner (the first outlet), a random neighbour of the cough and the oracle (every candidate cell
run), each scored by the true room MRT and the true exposure (the room's time-integrated
excess). Algorithm 1 runs twice, by each objective, on the same scenarios and the same sim
runs (only a three-cough path that moves differently costs a run of its own). Writes into
``--out`` (``analysis/results/``): ``placement.png`` and ``placement-exposure.png`` (both
panels, MRT above exposure, Algorithm 1 by MRT and by exposure),
``placement-{single,multi}.{json,md}`` (by MRT), ``placement-{single,multi}-exposure.{json,md}``
and ``placement.md`` (every table and how the issue's targets came out). About 8 sim trials
per scenario, some 1.5 s each on one core at the default 0.1 m resolution: 10 to 15 min on 2
cores (``--jobs 2``) for the defaults, 30 min when they are shared with other heavy work; the
exposure evaluations reuse the MRT ones' runs. ``--record 3600`` takes four times as long.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aerosafe_daq.placement import (  # noqa: E402
    Evaluation,
    Placer,
    SimSettings,
    draw_scenarios,
    evaluate,
    grid_of,
)
from aerosafe_daq.placement.report import markdown, plot_panels, write_results  # noqa: E402

RESULTS = ROOT / "analysis" / "results"
TESTBED = ROOT / "protocols" / "testbeds" / "chamber-3x3.yaml"
PANELS = (("single", 1, "(a) single cough"), ("multi", 3, "(b) three coughs, 60 s apart"))
OBJECTIVES = (("mrt", ""), ("exposure", "-exposure"))
"""Each objective of Algorithm 1 and the suffix of its files."""
VACUOUS = (" (so the share counts ties: every cell scores the same, here a room MRT censored at "
           "the record's end)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None,
                        help="run folder (default: the built-in compartment model)")
    parser.add_argument("--scenarios", type=int, nargs=2, default=(40, 20),
                        metavar=("SINGLE", "MULTI"), help="per panel (0: leave it out)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tolerance", type=float, default=5.0)
    parser.add_argument("--exposure-tolerance", type=float, default=0.05)
    parser.add_argument("--resolution", type=float, default=0.1)
    parser.add_argument("--truth", default="clean", choices=("clean", "sensors"))
    parser.add_argument("--aerosol", default=None,
                        help="what the coughs release (default: the testbed's, fog)")
    parser.add_argument("--record", type=float, default=900.0,
                        help="s recorded after the last cough (a room that has not returned by "
                        "then scores this, censored)")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--from", dest="saved", action="store_true",
                        help="redraw from the JSON files in --out, no sim runs")
    args = parser.parse_args()

    results: dict[str, list[Evaluation]] = {objective: [] for objective, _ in OBJECTIVES}
    if args.saved:
        panels = [p for p in PANELS if (args.out / f"placement-{p[0]}.json").exists()]
        for objective, suffix in OBJECTIVES:
            for stem, _, _ in panels:
                saved = json.loads((args.out / f"placement-{stem}{suffix}.json").read_text())
                results[objective].append(Evaluation.from_dict(saved))
    else:
        panels = [p for p, n in zip(PANELS, args.scenarios, strict=True) if n > 0]
        settings = SimSettings(resolution_m=args.resolution, truth=args.truth,
                               record_after_last_s=args.record)
        for (stem, coughs, title), n in zip(PANELS, args.scenarios, strict=True):
            if n == 0:
                continue
            cache: dict = {}  # the runs of this panel, shared by both objectives
            for objective, suffix in OBJECTIVES:
                placer = _placer(args.model, args.tolerance, objective, args.exposure_tolerance,
                                 args.aerosol)
                scenarios = draw_scenarios(placer.testbed, n, coughs=coughs, seed=args.seed)
                result = evaluate(placer, scenarios, settings, seed=args.seed, jobs=args.jobs,
                                  progress=_progress(f"{title}, by {objective}"), cache=cache)
                write_results(result, args.out, f"placement-{stem}{suffix}")
                results[objective].append(result)
    figures = [plot_panels([(title, r) for (_, _, title), r in
                            zip(panels, results[objective], strict=True)],
                           args.out / f"placement{suffix}.png")
               for objective, suffix in OBJECTIVES]
    aerosol = results["mrt"][0].extra.get("aerosol", "the testbed's")
    parts = ["# Purifier placement on the simulated testbed", "",
             f"Aerosol: {aerosol}. Algorithm 1 by MRT (the paper's) and by exposure, on the same "
             "scenarios and sim runs.", ""]
    for objective, _ in OBJECTIVES:
        for (_, _, title), r in zip(panels, results[objective], strict=True):
            parts.append(f"## {title}, Algorithm 1 by {objective}\n\n{markdown(r.summary())}")
    parts.append(targets(panels, results))
    text = "\n".join(parts)
    (args.out / "placement.md").write_text(text)
    print(text)
    print(f"wrote {', '.join(map(str, figures))} and {args.out / 'placement.md'}")


def targets(panels: list, results: dict[str, list[Evaluation]]) -> str:
    """How the issue's two placement targets came out, whatever the result: optimal at or
    below both baselines in >= 90 % of the scenarios and within 10 % of the oracle, by each
    objective's own score, with the other score beside it."""
    lines = ["## Targets", "",
             "Optimal at or below fixed corner and random neighbour in >= 90 % of the "
             "scenarios, mean within 10 % of the oracle's (ratio of means <= 1.10).", ""]
    for objective, runs in results.items():
        for (_, _, title), result in zip(panels, runs, strict=True):
            s = result.summary()
            for metric in (objective, *(m for m in s["metrics"] if m != objective)):
                m = s["metrics"][metric]
                both = m["optimal_at_or_below"]["both"]
                low, high = m["optimal_at_or_below_ci95"]["both"]
                ratio = m["optimal_vs_oracle"]["ratio_of_means"]
                own = metric == objective
                lines.append(
                    f"- {title}, by {objective}, scored by {metric}"
                    f"{'' if own else ' (beside it)'}: at or below both in {both:.0%} of "
                    f"{s['scenarios']} (95 % {low:.0%}-{high:.0%}; >= 90 %: "
                    f"{'met' if both >= 0.9 else 'not met'}), {ratio:.3f}x the oracle "
                    f"(<= 1.10: {'met' if ratio <= 1.10 else 'not met'}); all candidates tie "
                    f"in {m['indistinct']:.0%}{VACUOUS if m['indistinct'] >= 0.5 else ''}.")
    return "\n".join(lines) + "\n"


def _placer(model_dir: Path | None, tolerance: float, objective: str,
            exposure_tolerance: float, aerosol: str | None) -> Placer:
    from aerosafe_daq.models import load_model
    from aerosafe_daq.placement import builtin_model
    from aerosafe_daq.protocol import load_testbed

    testbed = load_testbed(TESTBED)
    if aerosol is not None:
        testbed = testbed.model_copy(update={"aerosol": aerosol})
    model = (builtin_model.build(grid_of(testbed)) if model_dir is None
             else load_model(model_dir))
    return Placer(model, testbed, tolerance_s=tolerance, objective=objective,
                  exposure_tolerance=exposure_tolerance)


def _progress(title: str):
    def tell(done: int, total: int, text: str) -> None:
        if done % 20 == 0 or done == total:
            print(f"{title}: {text}", file=sys.stderr, flush=True)

    return tell


if __name__ == "__main__":
    main()
