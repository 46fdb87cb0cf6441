"""The package as a user installs it: the built wheel in a fresh virtual environment, run from an
empty folder, with no checkout anywhere on its path.

The wheel is built here (setuptools and setuptools-scm, no build isolation, no network). Its
dependencies are the test environment's own (a ``.pth`` line puts that site-packages behind the
fresh one), so what is tested is the wheel's content: the package data (protocols, testbeds,
device profiles, the sample corpus, the YAMNet model), the entry point, the version with its
commit, and the README's tour run from an empty folder.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

pytest.importorskip("setuptools_scm")


def _sh(args: list[str], cwd: Path, env: dict[str, str], timeout: float = 300.0
        ) -> subprocess.CompletedProcess:
    proc = subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, f"{' '.join(args)} exited {proc.returncode}:\n" \
                                 f"{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    _sh([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
         "--wheel-dir", str(out), str(REPO)], cwd=out, env=dict(os.environ), timeout=600)
    (built,) = out.glob("aerosafe_daq-*.whl")
    return built


@pytest.fixture(scope="module")
def installed(wheel, tmp_path_factory) -> dict:
    """A fresh venv holding only the wheel; the test environment's libraries behind it."""
    root = tmp_path_factory.mktemp("venv")
    venv = root / "venv"
    _sh([sys.executable, "-m", "venv", "--without-pip", str(venv)], cwd=root,
        env=dict(os.environ))
    python = venv / "bin" / "python"
    _sh([sys.executable, "-m", "pip", "--python", str(python), "install", "--no-deps",
         "--no-index", "--quiet", str(wheel)], cwd=root, env=dict(os.environ))
    site = Path(_sh([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()"
                     "['purelib'])"], cwd=root, env=dict(os.environ)).stdout.strip())
    # the libraries, not our package: the test environment installs it editable through a
    # finder that only its own site-packages' .pth files start, and a plain path line does not
    (site / "zz-test-libraries.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.update(PATH=f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}", PYTHONUNBUFFERED="1",
               COLUMNS="120", HOME=str(root / "home"))
    empty = root / "lab"
    empty.mkdir()
    return {"python": python, "aerosafe": venv / "bin" / "aerosafe", "env": env, "cwd": empty,
            "site": site}


def test_the_wheel_ships_the_examples_the_sample_corpus_and_the_yamnet_model(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = {p.relative_to(REPO).as_posix() for p in (REPO / "aerosafe_daq").rglob("*")
               if p.is_file() and p.parent.name != "__pycache__"
               and p.suffix in (".yaml", ".parquet", ".json", ".onnx", ".csv")
               and "emulators" not in p.parts}
    assert shipped, "no data files found in the checkout"
    assert shipped <= names, sorted(shipped - names)
    for must in ("aerosafe_daq/examples/protocols/quickstart.yaml",
                 "aerosafe_daq/examples/protocols/testbeds/chamber-3x3.yaml",
                 "aerosafe_daq/examples/protocols/devices/sim.yaml",
                 "aerosafe_daq/examples/sample/README.md",
                 "aerosafe_daq/examples/sample/grid-sweep/pm.parquet",
                 "aerosafe_daq/audio/yamnet/yamnet.onnx", "aerosafe_daq/sim/aerosols.yaml"):
        assert must in names


def test_the_installed_package_is_the_wheel_and_its_version_names_the_commit(installed):
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True,
                          text=True).stdout.strip()
    code = ("import aerosafe_daq, json; from aerosafe_daq import provenance; "
            "print(json.dumps([aerosafe_daq.__file__, aerosafe_daq.__version__, "
            "provenance.source()]))")
    where, version, source = json.loads(_sh([str(installed["python"]), "-c", code],
                                            installed["cwd"], installed["env"]).stdout)
    assert Path(where).is_relative_to(installed["site"]), where  # not the checkout
    if head:  # built from a git checkout: setuptools-scm put the commit into the version
        assert f"g{head[:7]}" in version, (version, head)
        assert head.startswith(source["commit"]) and source["version"] == version
        assert isinstance(source["dirty"], bool)


def test_the_readme_tour_runs_from_an_empty_folder(installed):
    """The README's first steps, by name: nothing but the installed package is there."""
    run = lambda *args, timeout=300: _sh([str(installed["aerosafe"]), *args],  # noqa: E731
                                         installed["cwd"], installed["env"], timeout).stdout
    assert "ok quickstart: 3 trials" in run("validate", "quickstart")
    assert "ok chamber-3x3: testbed chamber-3x3, 9 sensors" in run("validate", "chamber-3x3")
    assert "trial" in run("plan", "quickstart")
    written = run("init", "mylab")
    assert "mylab/protocols/quickstart.yaml" in written
    assert (installed["cwd"] / "mylab/protocols/testbeds/chamber-3x3.yaml").is_file()
    assert "ok mylab/protocols/quickstart.yaml" in run("validate",
                                                       "mylab/protocols/quickstart.yaml")
    out = run("run", "quickstart", "--out", "qs")
    assert "3 of 3 trials done" in out
    assert {"recording.mcap", "pm.parquet", "events.parquet", "trials.parquet",
            "session.json", "ledger.jsonl"} <= {p.name for p in (installed["cwd"] / "qs").iterdir()}
    assert "pm-11" in run("analyze", "qs")
    run("devices", "check", "sim")
    run("sim", "trial", "--cough-cell", "1,1", "--orientation", "N", "--out", "t.parquet")
    assert (installed["cwd"] / "t.parquet").stat().st_size > 0
    assert "trained mean" in run("train", "--data", "sample", "--model", "mean", "--out", "m")
    assert "chosen cell" in run("place", "--model", "m", "--cough-cell", "1,1",
                                "--orientation", "N", "--purifier-at", "0,0")


def test_the_python_api_runs_a_shipped_protocol_and_reads_the_sample(installed):
    code = """
import json, aerosafe_daq as aero
session = aero.run("quickstart", out="api-qs", progress=None)
from aerosafe_daq.models import load_trials
trials = load_trials("sample")
print(json.dumps({"pm": len(session.pm), "done": int((session.trials.status == "done").sum()),
                  "software": session.meta["software"]["aerosafe-daq"],
                  "sample_trials": int(trials.y.shape[0])}))
"""
    got = json.loads(_sh([str(installed["python"]), "-c", code], installed["cwd"],
                         installed["env"]).stdout.strip().splitlines()[-1])
    assert got["done"] == 3
    assert got["pm"] > 0 and got["sample_trials"] > 0
    assert got["software"] == _sh([str(installed["python"]), "-c",
                                   "import aerosafe_daq; print(aerosafe_daq.__version__)"],
                                  installed["cwd"], installed["env"]).stdout.strip()
