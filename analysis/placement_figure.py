"""The paper's placement figure on the sim: true room MRT per strategy, single and three coughs.

    .venv/bin/python analysis/placement_figure.py                    # built-in model, 40 + 20
    .venv/bin/python analysis/placement_figure.py --model RUN_DIR    # a trained model
    .venv/bin/python analysis/placement_figure.py --from             # redraw the saved runs

For each panel, random scenarios (cough cell, orientation, AC state; seed 0) are run closed-loop
on the simulated testbed (:func:`aerosafe_daq.placement.evaluate`): Algorithm 1's cell, the fixed
corner (the first outlet), a random neighbour of the cough and the oracle (every candidate cell
run), each scored by the true room MRT. Writes into ``analysis/results/``:
``placement.png`` (both panels), ``placement-single.{json,md}``, ``placement-multi.{json,md}``
and ``placement.md`` (both tables and how the issue's targets came out). About 8 sim trials per
scenario, some 1.5 s each on one core at the default 0.1 m resolution: 10 to 15 min on 2 cores
(``--jobs 2``) for the defaults.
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None,
                        help="run folder (default: the built-in compartment model)")
    parser.add_argument("--scenarios", type=int, nargs=2, default=(40, 20),
                        metavar=("SINGLE", "MULTI"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--tolerance", type=float, default=5.0)
    parser.add_argument("--resolution", type=float, default=0.1)
    parser.add_argument("--truth", default="clean", choices=("clean", "sensors"))
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--from", dest="saved", action="store_true",
                        help="redraw from the JSON files in --out, no sim runs")
    args = parser.parse_args()

    results = []
    if args.saved:
        for stem, _, _ in PANELS:
            saved = json.loads((args.out / f"placement-{stem}.json").read_text())
            results.append(Evaluation.from_dict(saved))
    else:
        placer = _placer(args.model, args.tolerance)
        settings = SimSettings(resolution_m=args.resolution, truth=args.truth)
        for (stem, coughs, title), n in zip(PANELS, args.scenarios, strict=True):
            scenarios = draw_scenarios(placer.testbed, n, coughs=coughs, seed=args.seed)
            result = evaluate(placer, scenarios, settings, seed=args.seed, jobs=args.jobs,
                              progress=_progress(title))
            write_results(result, args.out, f"placement-{stem}")
            results.append(result)
    figure = plot_panels([(title, r) for (_, _, title), r in zip(PANELS, results, strict=True)],
                         args.out / "placement.png")
    text = "\n".join(["# Purifier placement on the simulated testbed", "",
                      *(f"## {title}\n\n{markdown(r.summary())}"
                        for (_, _, title), r in zip(PANELS, results, strict=True)),
                      targets(results)])
    (args.out / "placement.md").write_text(text)
    print(text)
    print(f"wrote {figure} and {args.out / 'placement.md'}")


def targets(results: list[Evaluation]) -> str:
    """How the issue's two placement targets came out, whatever the result."""
    lines = ["## Targets (issue 8)", ""]
    for (_, _, title), result in zip(PANELS, results, strict=True):
        s = result.summary()
        both, ratio = s["optimal_at_or_below"]["both"], s["optimal_vs_oracle"]["ratio_of_means"]
        lines.append(f"- {title}: optimal at or below fixed corner and random neighbour in "
                     f"{both:.0%} of {s['scenarios']} scenarios (target >= 90 %: "
                     f"{'met' if both >= 0.9 else 'not met'}); mean MRT {ratio:.3f}x the "
                     f"oracle's (target <= 1.10: {'met' if ratio <= 1.10 else 'not met'}).")
    return "\n".join(lines) + "\n"


def _placer(model_dir: Path | None, tolerance: float) -> Placer:
    from aerosafe_daq.models import load_model
    from aerosafe_daq.placement import builtin_model
    from aerosafe_daq.protocol import load_testbed

    testbed = load_testbed(TESTBED)
    model = (builtin_model.build(grid_of(testbed)) if model_dir is None
             else load_model(model_dir))
    return Placer(model, testbed, tolerance_s=tolerance)


def _progress(title: str):
    def tell(done: int, total: int, text: str) -> None:
        if done % 20 == 0 or done == total:
            print(f"{title}: {text}", file=sys.stderr, flush=True)

    return tell


if __name__ == "__main__":
    main()
