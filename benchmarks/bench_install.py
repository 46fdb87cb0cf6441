"""How heavy an install is: the node install (`[node]`, a Pi serving SPS30s and relays) against
the workstation (`[lab]`, which holds what the core install held before the split).

Each is installed from this checkout's wheel (built once) into a fresh virtual environment with
pip (its dependencies from the package index pip is configured with), timed, and measured on
disk (the environment's folder, pip's cache excluded). Then the node environment runs
`aerosafe node --help` and imports the modules a node uses, to show it works with what it
has, and lists which heavy libraries it lacks. Prints one JSON object.

    python benchmarks/bench_install.py [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("pandas", "pyarrow", "scipy", "torch", "mcap", "matplotlib", "sklearn")
NODE_IMPORTS = ("aerosafe_daq.cli.node", "aerosafe_daq.remote.node", "aerosafe_daq.devices.sps30",
                "aerosafe_daq.devices.relay", "aerosafe_daq.protocol")


def _size_mb(folder: Path) -> float:
    total = 0
    for root, _dirs, files in os.walk(folder):
        for name in files:
            path = Path(root) / name
            if not path.is_symlink():
                total += path.stat().st_size
    return round(total / 1e6, 1)


def build_wheel(where: Path) -> Path:
    """This checkout as the wheel users install (built once, with pip's build isolation)."""
    out = where / "wheel"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps",
                    "--wheel-dir", str(out), str(REPO)], check=True)
    (wheel,) = out.glob("aerosafe_daq-*.whl")
    return wheel


def install(extra: str, where: Path, wheel: Path) -> dict:
    venv = where / extra
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    pip = [str(venv / "bin" / "python"), "-m", "pip"]
    subprocess.run([*pip, "install", "--quiet", "--upgrade", "pip"], check=True)
    base = _size_mb(venv)
    env = {**os.environ, "PIP_NO_CACHE_DIR": "1"}
    start = time.perf_counter()
    subprocess.run([*pip, "install", "--quiet", f"{wheel}[{extra}]"], check=True, env=env)
    seconds = time.perf_counter() - start
    have = subprocess.run([str(venv / "bin" / "python"), "-c",
                           "import importlib.util, json; print(json.dumps([m for m in "
                           f"{HEAVY!r} if importlib.util.find_spec(m)]))"],
                          capture_output=True, text=True, check=True)
    return {"extra": extra, "install_s": round(seconds, 1), "size_mb": _size_mb(venv),
            "empty_venv_mb": base, "heavy_libraries": json.loads(have.stdout), "venv": venv}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--keep", type=Path, help="keep the environments in this folder")
    args = ap.parse_args()
    where = args.keep or Path(tempfile.mkdtemp(prefix="aerosafe-install-"))
    where.mkdir(parents=True, exist_ok=True)
    try:
        wheel = build_wheel(where)
        node, lab = install("node", where, wheel), install("lab", where, wheel)
        python = str(node["venv"] / "bin" / "python")
        works = subprocess.run([str(node["venv"] / "bin" / "aerosafe"), "node", "--help"],
                               capture_output=True, text=True).returncode == 0
        imports = subprocess.run([python, "-c", "import importlib; "
                                  + "; ".join(f"importlib.import_module({m!r})"
                                              for m in NODE_IMPORTS)],
                                 capture_output=True, text=True)
        result = {
            "python": sys.version.split()[0],
            "node": {k: v for k, v in node.items() if k != "venv"},
            "lab (the core before the split)": {k: v for k, v in lab.items() if k != "venv"},
            "node_vs_lab_size": round(node["size_mb"] / lab["size_mb"], 3),
            "node_vs_lab_install_time": round(node["install_s"] / lab["install_s"], 3),
            "node_runs_aerosafe_node": works and imports.returncode == 0,
            "node_import_error": imports.stderr.strip().splitlines()[-1:] or None,
            "issue_baseline": {"core_install_mb": 564, "core_install_s": 143},
        }
        print(json.dumps(result, indent=2))
    finally:
        if args.keep is None:
            shutil.rmtree(where, ignore_errors=True)


if __name__ == "__main__":
    main()
