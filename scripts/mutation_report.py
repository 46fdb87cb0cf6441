"""The kill rate per module of the last ``mutmut run`` (``make mutate``), as JSON and a table.

mutmut names each mutant ``<module>.<function>__mutmut_<n>``; this groups ``mutmut results
--all true`` by module and prints killed / total against the 85 % target (a mutant that hangs
its tests counts as killed: they never pass), then the surviving mutants' names
(``mutmut show NAME`` prints each diff).

    .venv/bin/python scripts/mutation_report.py [--json]
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

TARGET = 0.85
LINE = re.compile(r"^\s*(?P<name>\S+): (?P<status>.+)$")


def results(mutmut: str, folder: Path | None = None) -> list[tuple[str, str]]:
    out = subprocess.run([mutmut, "results", "--all", "true"], capture_output=True, text=True,
                         check=True, cwd=folder).stdout
    return [(m["name"], m["status"].strip()) for m in map(LINE.match, out.splitlines()) if m]


def module_of(name: str) -> str:
    """``aerosafe_daq.orchestrator.ledger.xǁLedgerǁrun__mutmut_1`` -> its module."""
    head = name.split("__mutmut_")[0]
    parts = head.split(".")
    return ".".join(p for p in parts[:-1]) if len(parts) > 1 else head


def wilson(killed: int, checked: int, z: float = 1.96) -> tuple[float, float]:
    """The 95 % Wilson score interval of a kill rate measured on ``checked`` mutants: the
    spread of a rate measured on a random sample (exact, 0 wide, when every mutant ran)."""
    if not checked:
        return (0.0, 1.0)
    p = killed / checked
    centre = (p + z * z / (2 * checked)) / (1 + z * z / checked)
    half = z * (p * (1 - p) / checked + z * z / (4 * checked ** 2)) ** 0.5 / (1 + z * z / checked)
    return (round(max(0.0, centre - half), 3), round(min(1.0, centre + half), 3))


def report_of(folders: list[Path | None]) -> dict[str, dict]:
    """Killed / checked per module over the mutmut runs in ``folders`` (None: this one)."""
    mutmut = str(Path(sys.executable).with_name("mutmut"))
    by_module: dict[str, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    for folder in folders:
        for name, status in results(mutmut, folder):
            by_module[module_of(name)][status].append(name)
    report = {}
    for module, statuses in sorted(by_module.items()):
        unchecked = len(statuses.get("not checked", []))
        checked = sum(len(v) for v in statuses.values()) - unchecked
        # a mutant that makes its tests hang is caught too: the run never passes
        killed = len(statuses.get("killed", [])) + len(statuses.get("timeout", []))
        report[module] = {"killed": killed, "checked": checked, "not_checked": unchecked,
                          "kill_rate": round(killed / checked, 3) if checked else None,
                          "interval": wilson(killed, checked),
                          "target": TARGET,
                          "not_killed": {s: names for s, names in statuses.items()
                                         if s not in ("killed", "timeout", "not checked")}}
    return report


def print_report(report: dict[str, dict]) -> None:
    for module, r in report.items():
        if not r["checked"]:
            print(f"{module}: not run ({r['not_checked']} mutants)")
            continue
        flag = "" if r["kill_rate"] >= TARGET else "  BELOW TARGET"
        low, high = r["interval"]
        sample = (f", a sample: {r['not_checked']} not run, 95 % interval {low:.1%} to "
                  f"{high:.1%}" if r["not_checked"] else "")
        print(f"{module}: {r['killed']}/{r['checked']} killed ({r['kill_rate']:.1%}){flag}"
              + sample)
        for status, names in r["not_killed"].items():
            for name in names:
                print(f"    {status}: {name}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print JSON only")
    args = ap.parse_args()
    report = report_of([None])
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print_report(report)
    return 0


if __name__ == "__main__":
    sys.exit(main())
