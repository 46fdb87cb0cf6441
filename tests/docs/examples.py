"""The code blocks of README.md and docs/*.md as tests, parsed with Sybil.

A ```console block is a terminal session: a line ``$ COMMAND`` (continued by a trailing
``\\``) runs in bash, and the lines up to the next ``$`` are its expected output (stdout and
stderr together, as a terminal shows them), compared with ``...`` matching any text (doctest's
ELLIPSIS) and trailing spaces ignored. A command with no lines under it has its output
unchecked. A ```sh block is commands only. The exit status must be 0, or 2 (the CLI's status
for an error) when the shown output has an ``error:`` line, or N when the command's comment
says ``exit N``. ``pip install -e '.[EXTRAS]'`` is not run (the tests run in the installed
venv); its extras must exist in pyproject.toml. A ```python block runs in the document's
namespace (Sybil's PythonEvaluator), its working folder the document's.

Every block of a document runs in document order in one temporary folder per document, set up
by ``prepare`` (the repository's protocols/, datasets/sample and tests/data copied or linked,
plus any file a document's examples need). An HTML comment on the line before a block marks
it: ``<!-- skip: REASON -->`` skips it (hardware, network, a GPU, a process that serves until
Ctrl-C), ``<!-- slow: REASON -->`` puts it under the ``slow`` marker (pytest -m slow).
"""

from __future__ import annotations

import doctest
import os
import re
import shutil
import subprocess
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from sybil import Document, Example, Region
from sybil.parsers.markdown import PythonCodeBlockParser
from sybil.parsers.markdown.lexers import FencedCodeBlockLexer

REPO = Path(__file__).resolve().parents[2]
DOCUMENTS = ["README.md", *sorted(p.relative_to(REPO).as_posix()
                                  for p in (REPO / "docs").glob("*.md"))]
MARK = re.compile(r"^<!--\s*(skip|slow):\s*(.+?)\s*-->$")
EXIT_COMMENT = re.compile(r"#.*\bexit (\d+)\b")
COMMAND_TIMEOUT_S = 900


@dataclass
class Command:
    line: int  # 1-based line in the document
    text: str
    expected: list[str] = field(default_factory=list)

    def expected_status(self) -> int:
        m = EXIT_COMMENT.search(self.text)
        if m:
            return int(m.group(1))
        return 2 if any(ln.startswith("error:") for ln in self.expected) else 0


def parse_commands(source: str, first_line: int, console: bool) -> list[Command]:
    commands: list[Command] = []
    lines = source.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if console and not line.startswith("$ "):
            if not commands:
                raise ValueError(f"line {first_line + i}: output before any '$ ' command")
            commands[-1].expected.append(line)
            i += 1
            continue
        text = line[2:] if console else line
        start = i
        while text.endswith("\\") and i + 1 < len(lines):
            i += 1
            text = text + "\n" + lines[i]
        if text.strip() and not text.lstrip().startswith("#"):
            commands.append(Command(first_line + start, text))
        i += 1
    return commands


def shell_env(cwd: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env.get('PATH', '')}"
    env["COLUMNS"] = "120"  # rich's width off a terminal (the CLI's own floor is 120 too)
    env["NO_COLOR"] = "1"
    env["PWD"] = str(cwd)
    env.pop("FORCE_COLOR", None)
    return env


def check_pip(command: Command) -> None:
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]
    for spec in re.findall(r"(?:\.|aerosafe-daq)\[([a-z,\-]+)\]", command.text):
        missing = [e for e in spec.split(",") if e not in extras]
        assert not missing, f"line {command.line}: no extra {missing} in pyproject.toml"


def matches(expected: list[str], output: str) -> bool:
    want = "\n".join(ln.rstrip() for ln in expected).strip("\n") + "\n"
    got = "\n".join(ln.rstrip() for ln in output.splitlines()).strip("\n") + "\n"
    return doctest.OutputChecker().check_output(want, got, doctest.ELLIPSIS)


def run_command(command: Command, cwd: Path) -> None:
    __tracebackhide__ = True
    if re.match(r"\s*(\.venv/bin/)?pip install ", command.text) and "&&" not in command.text:
        check_pip(command)
        return
    proc = subprocess.run(["bash", "-c", command.text], cwd=cwd, env=shell_env(cwd),
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          timeout=COMMAND_TIMEOUT_S)
    status = command.expected_status()
    where = f"line {command.line}: $ {command.text}"
    if proc.returncode != status:
        raise AssertionError(f"{where}\nexit status {proc.returncode}, the doc shows {status}; "
                             f"output:\n{proc.stdout}")
    if command.expected and not matches(command.expected, proc.stdout):
        raise AssertionError(f"{where}\nthe doc shows:\n" + "\n".join(command.expected)
                             + f"\n--- the command printed:\n{proc.stdout}")


class ShellBlockParser:
    """```console and ```sh blocks: the commands and their expected output."""

    lexer = FencedCodeBlockLexer(language=r"console|sh")

    def __call__(self, document: Document):
        for region in self.lexer(document):
            console = region.lexemes["language"] == "console"
            first = document.text.count("\n", 0, region.start) + 2
            region.parsed = parse_commands(region.lexemes["source"], first, console)
            region.evaluator = self.evaluate
            yield region

    @staticmethod
    def evaluate(example: Example) -> None:
        for command in example.parsed:
            run_command(command, example.namespace["cwd"])


PARSERS = [ShellBlockParser(), PythonCodeBlockParser()]


def parse(name: str) -> Document:
    return Document.parse(str(REPO / name), *PARSERS)


def mark_of(document: Document, region: Region) -> tuple[str, str] | None:
    """(``skip`` or ``slow``, reason) from the comment on the line before a block."""
    before = document.text[: region.start].rstrip("\n").rsplit("\n", 1)[-1].strip()
    m = MARK.match(before)
    return (m.group(1), m.group(2)) if m else None


def prepare(folder: Path) -> None:
    """What the examples expect in their working folder (a fresh copy: examples write)."""
    shutil.copytree(REPO / "protocols", folder / "protocols", symlinks=False)
    (folder / "datasets").mkdir()
    (folder / "datasets" / "sample").symlink_to(REPO / "datasets" / "sample")
    shutil.copytree(REPO / "tests" / "data" / "robwiss-sps30",
                    folder / "tests" / "data" / "robwiss-sps30")
    for name, text in FILES.items():
        path = folder / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    (folder / "empty").mkdir()
    office_logs(folder / "office-2024-03-01")
    office_logs(folder / "logs" / "office")  # the README's folder of per-sensor logs
    robwiss = folder / "tests" / "data" / "robwiss-sps30"  # the README's off.csv and on.csv
    shutil.copy(robwiss / "20220804_ACH_vd.csv", folder / "off.csv")
    shutil.copy(robwiss / "20220804b_Levoit400s_4_spd.csv", folder / "on.csv")
    tiny_rehearsal(folder)


# Files the examples take as given.
FILES: dict[str, str] = {
    # the README's protocol with two mistakes, at the line and column it shows
    "my-protocol.yaml": (Path(__file__).parent / "my-protocol.yaml").read_text(),
    # docs/residence.md's folder of per-sensor logs: what it shows of sensors.yaml
    "office-2024-03-01/sensors.yaml": "a.csv: s00\nb: s01\nc: s11\n",
}


def office_logs(folder: Path) -> None:
    """docs/residence.md's office-2024-03-01/: the synthetic logs its text says
    tests/unit/test_residence_logs.py builds (two releases 15 min apart, 12 /h)."""
    from tests.unit.test_residence_logs import write_csv

    folder.mkdir(parents=True, exist_ok=True)
    write_csv(folder / "a.csv", "2024-03-01T10:00:00.3Z", 1.0, 800, 4.0, 1)
    write_csv(folder / "b.csv", "2024-03-01T10:05:30.7Z", 1.0, 500, 6.0, 2)
    write_csv(folder / "c.csv", "2024-03-01T09:59:59.9Z", 2.0, 300, 3.0, 3, tz="Europe/Berlin")


def tiny_rehearsal(folder: Path) -> None:
    """docs/running.md's tiny.yaml (its yaml block, as shown) next to copies of
    protocols/testbeds/ and protocols/devices/, the rovers at 20 m/s as its comment says."""
    text = (REPO / "docs" / "running.md").read_text()
    m = re.search(r"```yaml\n(# tiny\.yaml.*?)```", text, re.DOTALL)
    if m is None:
        return
    (folder / "tiny.yaml").write_text(m.group(1))
    shutil.copytree(REPO / "protocols" / "testbeds", folder / "testbeds")
    shutil.copytree(REPO / "protocols" / "devices", folder / "devices")
    sim = folder / "devices" / "sim.yaml"
    sim.write_text(sim.read_text().replace("speed: 0.2 m/s", "speed: 20 m/s"))
