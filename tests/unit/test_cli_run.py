"""``aerosafe run``: the options, and the one-line errors of what it refuses to do."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from aerosafe_daq.cli import app

QUICK = """
name: tiny
testbed: testbeds/chamber-3x3.yaml
devices: devices/sim.yaml
defaults:
  baseline: 5 s
  record: 10 s
  settle: {until: none}
  cough: {count: 1, duration: 0.5 s, fog: 1 s}
trials:
  - trial: {cough_cell: [1, 1], orientation: N}
  - trial: {cough_cell: [0, 1], orientation: E}
"""


def invoke(*args: str):
    return CliRunner().invoke(app, ["run", *args])


@pytest.fixture
def tiny(lab):
    return lab.write("tiny.yaml", QUICK)


def test_a_sim_run_records_each_trial_and_says_where_and_what_next(tiny, tmp_path):
    out = tmp_path / "s"
    result = invoke(str(tiny), "--out", str(out))
    assert result.exit_code == 0, result.output
    assert f"session {out}: 2 of 2 trials done" in result.output
    assert "Session(" in result.output  # what to do next
    ledger = [json.loads(line) for line in (out / "ledger.jsonl").read_text().splitlines()]
    assert [(e["kind"], e.get("trial"), e.get("status")) for e in ledger] == [
        ("run", None, None), ("trial_start", 0, None), ("trial_end", 0, "done"),
        ("trial_start", 1, None), ("trial_end", 1, "done")]
    meta = json.loads((out / "session.json").read_text())
    assert meta["protocol_file"] == str(tiny.resolve()) and meta["clock_mode"] == "auto"
    assert not any(p.name.startswith(".") for p in out.iterdir())  # no temporary left


def test_resume_of_a_finished_session_has_nothing_to_do(tiny, tmp_path):
    out = tmp_path / "s"
    assert invoke(str(tiny), "--out", str(out)).exit_code == 0
    result = invoke("--resume", str(out))
    assert result.exit_code == 0 and "nothing to resume" in result.output


def test_a_new_run_into_an_existing_session_is_refused(tiny, tmp_path):
    out = tmp_path / "s"
    assert invoke(str(tiny), "--out", str(out)).exit_code == 0
    result = invoke(str(tiny), "--out", str(out))
    assert result.exit_code == 2
    assert f"{out} already holds a session: resume it with aerosafe run --resume" in (
        result.output)


def test_resume_refuses_a_protocol_changed_since(tiny, tmp_path):
    out = tmp_path / "s"
    assert invoke(str(tiny), "--out", str(out)).exit_code == 0
    tiny.write_text(QUICK.replace("record: 10 s", "record: 20 s"))
    result = invoke("--resume", str(out))
    assert result.exit_code == 2 and "changed since the session started" in result.output


@pytest.mark.parametrize(("args", "message"), [
    (["--clock", "fast"], "--clock 'fast': use one of auto, sim, real"),
    (["--resume", "X", "P.yaml"], "--resume takes the session folder only"),
    ([], "name a protocol file or a shipped protocol (or --resume SESSION)"),
])
def test_bad_arguments_are_one_line_errors(args, message):
    result = invoke(*args)
    assert result.exit_code == 2 and message in result.output
    assert "Traceback" not in result.output


def test_resume_of_a_folder_that_is_no_session_says_so(tmp_path):
    result = invoke("--resume", str(tmp_path))
    assert result.exit_code == 2 and "not a session to resume" in result.output


def test_a_simulated_clock_is_refused_beside_a_real_device(lab, tiny, tmp_path):
    profile = lab.write("devices/one-real.yaml", """
    name: one-real
    sensors:
      pm-00: {driver: sps30-uart, port: /dev/does-not-exist}
      "*": {driver: sim}
    cougher: {rover: {driver: sim}, fog: {driver: sim}, compressor: {driver: sim}}
    """)
    result = invoke(str(tiny), "--devices", str(profile), "--clock", "sim",
                    "--out", str(tmp_path / "s"))
    assert result.exit_code == 2
    assert "a simulated clock needs every device simulated; sensors.pm-00 is real" in (
        result.output)


def test_devices_option_replaces_the_protocols_profile(lab, tiny, tmp_path):
    profile = lab.write("devices/no-ac.yaml", """
    name: no-ac
    sensors: {"*": {driver: sim}}
    cougher: {rover: {driver: sim, speed: 1 m/s}, fog: {driver: sim},
              compressor: {driver: sim}}
    """)
    out = tmp_path / "s"
    result = invoke(str(tiny), "--devices", str(profile), "--out", str(out))
    assert result.exit_code == 0, result.output
    meta = json.loads((out / "session.json").read_text())
    assert meta["device_profile"]["name"] == "no-ac"
    assert meta["devices_file"] == str(profile.resolve())
