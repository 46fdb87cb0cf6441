"""``--help`` as a user reads it: flags shown as flags, an Examples section on the main
commands, help text with brackets kept (``[hw]``)."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from aerosafe_daq.cli import app

runner = CliRunner()

MAIN = [["run"], ["validate"], ["plan"], ["analyze"], ["sim", "trial"], ["place"], ["train"],
        ["cough", "train"], ["cough", "detect"], ["view"], ["devices", "check"], ["node"],
        ["recover"]]


def helped(*command: str) -> str:
    result = runner.invoke(app, [*command, "--help"], terminal_width=100)
    assert result.exit_code == 0, result.output
    return result.output


@pytest.mark.parametrize("command", MAIN, ids=" ".join)
def test_main_commands_show_examples_of_themselves(command):
    text = helped(*command)
    assert "Examples:" in text
    examples = text.split("Examples:", 1)[1]
    assert f"aerosafe {' '.join(command)}" in examples or command == ["cough", "train"] \
        and "aerosafe cough train" in examples


@pytest.mark.parametrize("command", [[], ["run"], ["plan"], ["place"], ["devices", "check"],
                                     ["sim", "calibrate"], ["cough", "detect"], ["node"]],
                         ids=lambda c: " ".join(c) or "aerosafe")
def test_flags_are_shown_as_flags_not_as_bool_values(command):
    text = helped(*command)
    assert "<bool>" not in text
    assert "--help " in text or text.rstrip().endswith("--help")


def test_flag_pairs_and_plain_flags_read_as_such():
    assert "--gains / --no-gains" in helped("sim", "calibrate")
    view = next(line for line in helped("run").splitlines() if "--view" in line)
    assert view.split()[0] == "--view" and "Watch the run live" in view


def test_durations_say_they_take_units():
    text = " ".join(helped("sim", "trial").split())
    assert "--baseline <str> Recorded before the cough: a duration" in text
    assert "[default: 2 min]" in text
