"""Mutation testing of the science and safety core, one module at a time (``make mutate``).

Each module in ``[tool.aerosafe.mutation]`` of ``pyproject.toml`` names the tests that pin it.
mutmut runs a mutant only against the selected tests that reach the function it changed, and a
surviving mutant runs all of them, so one wide selection for every module costs hours on two
cores; a module's own tests cost minutes. For each module this clones the last commit into
``mutants-work/<module>/``, narrows ``[tool.mutmut]`` there to that module and its tests, runs
mutmut, and then prints every module's kill rate against the 85 % target
(``scripts/mutation_report.py``).

    .venv/bin/python scripts/mutate.py                     # every module
    .venv/bin/python scripts/mutate.py residence.metrics   # the modules whose name holds it
    .venv/bin/python scripts/mutate.py engine --mutants 'aerosafe_daq.orchestrator.engine.x*_check*'
    .venv/bin/python scripts/mutate.py compartment --sample 300   # a random 300 of its mutants
    .venv/bin/python scripts/mutate.py --report            # the report of the last runs only

A sample's kill rate is printed with its 95 % interval (Wilson), the rest counted as not run.

Uncommitted changes are not tested (the clone is of HEAD): commit first.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import random
import re
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
WORK = ROOT / "mutants-work"
sys.path.insert(0, str(ROOT / "scripts"))
from mutation_report import print_report, report_of  # noqa: E402


def modules() -> dict[str, list[str]]:
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return config["tool"]["aerosafe"]["mutation"]["modules"]


def dotted(path: str) -> str:
    return path.removesuffix(".py").replace("/", ".")


def toml_list(items: list[str]) -> str:
    return "[" + ", ".join(f'"{item}"' for item in items) + "]"


def narrowed(pyproject: str, module: str, tests: list[str]) -> str:
    """``pyproject.toml`` with ``[tool.mutmut]`` mutating ``module`` against ``tests`` only."""
    for key, value in (("only_mutate", [module]),
                       ("pytest_add_cli_args_test_selection", tests)):
        pyproject, found = re.subn(rf"(?ms)^{key} = \[.*?\]$", f"{key} = {toml_list(value)}",
                                   pyproject)
        if found != 1:
            raise SystemExit(f"error: pyproject.toml: [tool.mutmut] has no one-line-list {key}")
    return pyproject


def prepare(module: str, tests: list[str]) -> Path:
    missing = [t for t in tests if not (ROOT / t.split("::")[0]).exists()]
    if missing:
        raise SystemExit(f"error: pyproject.toml [tool.aerosafe.mutation] {module}: no such "
                         f"test file {missing[0]}")
    folder = WORK / dotted(module).removeprefix("aerosafe_daq.")
    shutil.rmtree(folder, ignore_errors=True)
    folder.parent.mkdir(exist_ok=True)
    subprocess.run(["git", "clone", "--quiet", str(ROOT), str(folder)], check=True)
    (folder / ".venv").symlink_to(ROOT / ".venv")
    pyproject = folder / "pyproject.toml"
    pyproject.write_text(narrowed(pyproject.read_text(), module, tests))
    return folder


def mutant_names(folder: Path) -> list[str]:
    """Every mutant mutmut generated in ``folder`` (from its ``mutants/**/*.meta`` files)."""
    names: list[str] = []
    for meta in sorted((folder / "mutants").rglob("*.meta")):
        names += json.loads(meta.read_text())["exit_code_by_key"]
    return names


def sampled(folder: Path, children: int, patterns: list[str], size: int, seed: int) -> list[str]:
    """``size`` mutants drawn at random (``seed``) from those matching ``patterns`` (all when
    none). mutmut generates the mutants and collects which tests reach them first: a run for a
    name that matches nothing does that and stops."""
    mutmut = str(Path(sys.executable).with_name("mutmut"))
    subprocess.run([mutmut, "run", "--max-children", str(children), "no.such.mutant"], cwd=folder,
                   capture_output=True)
    names = [n for n in mutant_names(folder)
             if not patterns or any(fnmatch.fnmatch(n, p) for p in patterns)]
    if not names:
        raise SystemExit(f"error: {folder.name}: no mutant matches {patterns or 'anything'}")
    return sorted(random.Random(seed).sample(names, min(size, len(names))))


def run(folder: Path, children: int, names: list[str]) -> float:
    start = time.monotonic()
    mutmut = str(Path(sys.executable).with_name("mutmut"))
    subprocess.run([mutmut, "run", "--max-children", str(children), *names], cwd=folder,
                   check=True)
    return time.monotonic() - start


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("only", nargs="*", help="run the modules whose dotted name holds one of "
                    "these (default: every module)")
    ap.add_argument("--mutants", nargs="*", default=[],
                    help="mutant names or globs to run (default: every mutant of the module)")
    ap.add_argument("--sample", type=int, metavar="N",
                    help="run N mutants drawn at random from each module (or from --mutants)")
    ap.add_argument("--seed", type=int, default=0, help="the sample's seed (default 0)")
    ap.add_argument("--children", type=int, default=2, help="mutants run at once (default 2)")
    ap.add_argument("--report", action="store_true", help="print the last runs' report only")
    args = ap.parse_args()
    chosen = {m: t for m, t in modules().items()
              if not args.only or any(o in dotted(m) for o in args.only)}
    if not chosen:
        raise SystemExit(f"error: no module in [tool.aerosafe.mutation] matches {args.only}")
    if not args.report:
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=ROOT, capture_output=True, text=True).stdout
        if dirty:
            print("warning: uncommitted changes are not tested (mutants-work/ clones HEAD)",
                  file=sys.stderr)
        for module, tests in chosen.items():
            print(f"== {dotted(module)}: {len(tests)} test files", flush=True)
            folder = prepare(module, tests)
            names = (sampled(folder, args.children, args.mutants, args.sample, args.seed)
                     if args.sample else args.mutants)
            seconds = run(folder, args.children, names)
            print(f"== {dotted(module)}: {seconds / 60:.1f} min", flush=True)
    folders = [WORK / dotted(m).removeprefix("aerosafe_daq.") for m in chosen]
    print_report(report_of([f for f in folders if (f / "mutants").is_dir()]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
