"""The validate and plan commands as a user meets them: exit codes, messages, JSON."""

from __future__ import annotations

import json
import subprocess
import sys

from typer.testing import CliRunner

from aerosafe_daq.cli import app
from tests.conftest import PROTOCOLS, REPO

runner = CliRunner()


def aerosafe(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "aerosafe_daq", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=120)


def test_validate_passes_every_shipped_protocol():
    files = sorted(str(p) for p in PROTOCOLS.glob("*.yaml"))
    result = runner.invoke(app, ["validate", *files])
    assert result.exit_code == 0, result.output
    assert result.output.count("ok ") == len(files)


def test_validate_also_checks_testbeds_and_profiles():
    result = runner.invoke(app, ["validate", str(PROTOCOLS / "testbeds" / "chamber-3x3.yaml"),
                                 str(PROTOCOLS / "devices" / "lab.yaml")])
    assert result.exit_code == 0, result.output
    assert "testbed chamber-3x3, 9 sensors" in result.output
    assert "device profile lab" in result.output


def test_validate_bad_file_exits_2_with_file_line_and_no_traceback(lab):
    bad = lab.write("bad.yaml", "name: t\ntestbed: testbeds/chamber-3x3.yaml\n"
                                "devices: devices/sim.yaml\ntrials:\n"
                                "  - trial: {cough_cell: [4, 0], orientation: N}\n")
    result = aerosafe("validate", str(bad), str(PROTOCOLS / "quickstart.yaml"))
    assert result.returncode == 2
    assert f"{bad}:5:" in result.stderr and "outside the 3 x 3 grid" in result.stderr
    assert "Traceback" not in result.stderr
    assert "ok protocols/quickstart.yaml" in result.stdout.replace(str(REPO) + "/", "")


def test_plan_bad_file_exits_2_and_debug_shows_the_traceback(lab):
    bad = lab.write("bad.yaml", "name: t\n")
    result = aerosafe("plan", str(bad))
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "missing required key 'testbed'" in result.stderr
    debug = aerosafe("--debug", "plan", str(bad))
    assert debug.returncode != 0 and "Traceback" in debug.stderr


def test_missing_protocol_file_is_one_line(tmp_path):
    result = aerosafe("plan", str(tmp_path / "nope.yaml"))
    assert result.returncode == 2
    assert result.stderr.strip() == f"{tmp_path / 'nope.yaml'}:1:1: file not found"


def test_plan_prints_the_sweep_and_its_estimate():
    result = runner.invoke(app, ["plan", str(PROTOCOLS / "grid-sweep.yaml")])
    assert result.exit_code == 0, result.output
    assert "grid-sweep: 372 trials (seed 7)" in result.output
    assert "Estimate: at most" in result.output
    assert "Device actions of trial 0" in result.output


def test_plan_json_has_the_documented_shape():
    result = runner.invoke(app, ["plan", str(PROTOCOLS / "quickstart.yaml"), "--json"])
    assert result.exit_code == 0, result.output
    data = json.loads(result.output)
    assert set(data) >= {"trials", "duration_s"}
    first = data["trials"][0]
    assert set(first) >= {"index", "cough_cell", "orientation", "ac", "purifier", "cough",
                          "baseline_s", "record_s"}
    assert first["cough_cell"] == [1, 1] and first["orientation"] == "N"
    assert first["baseline_s"] == 30.0 and first["record_s"] == 360.0
    assert data["trials"][2]["purifier"] == {"power": True, "cell": [0, 1], "policy": False,
                                             "fan": 3, "cadr_m3_per_s": 167 / 3600,
                                             "objective": None}
    assert data["duration_s"] == sum(t["estimate_max_s"] for t in data["trials"])


def test_version():
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.output.startswith("aerosafe ")
