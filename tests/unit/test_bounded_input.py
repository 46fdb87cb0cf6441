"""Input that would hang, exhaust memory or print what it should not is refused in one line.

Each case is one a hostile or unlucky user produced: a device file or FIFO given as the
protocol, a sweep or ``repeats`` that expands to millions of trials, ``record: 1e300 s``, a YAML
tag that was silently dropped, a password file given as a protocol, escape codes in a prompt.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading

import pytest

from aerosafe_daq.errors import Problem, ProtocolError, printable
from aerosafe_daq.files import FileProblem, read_bounded
from aerosafe_daq.protocol import load_protocol
from aerosafe_daq.protocol.source import MAX_BYTES
from tests.conftest import assert_problem, line_of, problems_of

HEADER = """
name: t
testbed: testbeds/chamber-3x3.yaml
devices: devices/sim.yaml
"""
TRIAL = "  - trial: {cough_cell: [1, 1], orientation: N}\n"


def protocol(lab, body: str, name: str = "p.yaml"):
    return lab.write(name, HEADER.lstrip("\n") + textwrap.dedent(body).strip("\n") + "\n")


def trials(*repeats: int) -> str:
    """A ``trials:`` list of one-cell trials, each repeated as given (unindented YAML)."""
    return "trials:\n" + "".join(f"{TRIAL}    repeats: {r}\n" for r in repeats)


def finishes(call, seconds: float = 20.0):
    """``call()``'s result or exception, failing the test if it does not return in time (a
    FIFO's open or a ten-million-trial expansion would never come back)."""
    out: dict = {}

    def target():
        try:
            out["value"] = call()
        except BaseException as exc:  # noqa: BLE001 - handed to the test as is
            out["error"] = exc

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), f"did not return within {seconds} s"
    if "error" in out:
        raise out["error"]
    return out.get("value")


# ---- files that are not files -----------------------------------------------------------
def test_a_character_device_is_refused_before_it_is_read():
    with pytest.raises(ProtocolError, match="/dev/zero:1:1: not a regular file"):
        finishes(lambda: load_protocol("/dev/zero"))


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="FIFOs are POSIX")
def test_a_fifo_is_refused_without_opening_it(tmp_path):
    fifo = tmp_path / "p.yaml"
    os.mkfifo(fifo)  # opening it for reading would block until a writer came
    with pytest.raises(ProtocolError, match=r"not a regular file \(a FIFO\)"):
        finishes(lambda: load_protocol(fifo))


def test_a_file_over_the_limit_is_refused_from_its_size_alone(tmp_path):
    big = tmp_path / "big.yaml"
    with big.open("wb") as handle:  # sparse: 8 MB + 1 byte that reading would have to page in
        handle.truncate(MAX_BYTES + 1)
    with pytest.raises(FileProblem, match=f"larger than {MAX_BYTES} bytes"):
        read_bounded(big, MAX_BYTES)
    assert read_bounded(big, MAX_BYTES + 1) == b"\0" * (MAX_BYTES + 1)


def test_a_directory_and_a_missing_file(tmp_path):
    assert "is a directory" in str(problems_of(load_protocol, tmp_path)[0])
    assert "file not found" in str(problems_of(load_protocol, tmp_path / "nope.yaml")[0])


# ---- YAML tags --------------------------------------------------------------------------
@pytest.mark.parametrize("value", ["!dur 3 s", "!!python/object:os.system {}", "!seq [1, 2]"])
def test_an_unknown_tag_is_an_error_not_dropped(lab, value):
    path = protocol(lab, f"""
    defaults:
      record: {value}
    trials:
    {TRIAL}""")
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "record:"), "unknown YAML tag")


# ---- limits -----------------------------------------------------------------------------
def test_repeats_past_the_trial_limit_are_refused_before_expanding(lab):
    # 200,000 rather than a billion: a check that came after the expansion must fail this test
    # in seconds (mutation testing runs it against such code), not exhaust the machine
    path = protocol(lab, trials(200_000))
    problems = finishes(lambda: problems_of(load_protocol, path))
    assert_problem(problems, path, line_of(path, "repeats"),
                   "200000 trials, more than limits.trials (10000)")


def test_a_sweep_whose_product_is_past_the_limit_is_refused_before_walking_it(lab):
    minutes = ", ".join(f"{m} min" for m in range(1, 11))
    path = protocol(lab, f"""
    trials:
      - sweep:
          cough_cell: all
          orientation: [N, E, S, W]
          purifier: [{{cell: all}}]
          baseline: [{minutes}]
          record: [{minutes}]
    """)
    problems = finishes(lambda: problems_of(load_protocol, path))
    # 9 cells x 4 x 9 x 10 x 10 = 32,400 combinations, checked without resolving one
    assert_problem(problems, path, line_of(path, "cough_cell: all"),
                   "this sweep has 32400 trials")


def test_the_trial_limit_counts_the_whole_protocol_and_can_be_raised(lab):
    body = trials(3, 3)
    path = protocol(lab, body + "limits: {trials: 5}\n")
    problems = problems_of(load_protocol, path)
    second = [n for n, line in enumerate(path.read_text().splitlines(), 1) if "repeats" in line][1]
    assert [p.line for p in problems] == [second]
    assert "more than the 2 left under limits.trials (5)" in problems[0].message
    assert len(load_protocol(protocol(lab, body + "limits: {trials: 6}\n")).trials) == 6


def test_a_phase_longer_than_the_duration_limit_is_refused(lab):
    path = protocol(lab, """
    trials:
      - trial: {cough_cell: [1, 1], orientation: N, record: 1e300 s}
      - trial: {cough_cell: [1, 1], orientation: N, baseline: 25 h}
    """)
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "1e300"),
                   "record 1e+300 s is longer than limits.duration (24 h 00 min)")
    assert_problem(problems, path, line_of(path, "25 h"), "baseline 25 h 00 min is longer")
    raised = protocol(lab, """
    limits: {duration: 2 d}
    trials:
      - trial: {cough_cell: [1, 1], orientation: N, baseline: 25 h}
    """, name="q.yaml")
    assert load_protocol(raised).trials[0].baseline_s == 25 * 3600


def test_a_settle_timeout_and_a_cough_count_past_their_limits(lab):
    path = protocol(lab, """
    trials:
      - trial:
          cough_cell: [1, 1]
          orientation: N
          settle: {until: baseline, timeout: 30 h}
      - trial:
          cough_cell: [1, 1]
          orientation: N
          cough: {count: 5000, interval: 2 s, duration: 0.5 s, fog: 0 s}
    """)
    problems = problems_of(load_protocol, path)
    assert_problem(problems, path, line_of(path, "timeout: 30 h"), "settle timeout 30 h")
    assert_problem(problems, path, line_of(path, "count: 5000"),
                   "cough count 5000 is more than limits.coughs (1000)")


def test_limits_left_at_their_defaults_do_not_change_the_protocol_hash(lab):
    """A session recorded before ``limits`` existed must still resume: its hash is the same."""
    body = trials(1)
    plain = load_protocol(protocol(lab, body, "a.yaml")).protocol_hash
    same = load_protocol(protocol(lab, body + "limits: {trials: 10000}\n", "b.yaml"))
    other = load_protocol(protocol(lab, body + "limits: {trials: 20000}\n", "c.yaml"))
    assert same.protocol_hash == plain and other.protocol_hash != plain


# ---- what gets printed ------------------------------------------------------------------
def test_a_file_that_is_not_a_protocol_is_refused_without_quoting_it(lab):
    secret = "".join(f"user{i}:$6$salt{i}$hashhashhash{i}:19000:0:99999:7:::\n"
                     for i in range(30))
    path = lab.write("shadow", secret)
    problems = problems_of(load_protocol, path)
    assert len(problems) == 1
    assert "expected a protocol: none of its 30 keys is one" in problems[0].message
    assert "salt" not in str(problems[0]) and "user" not in str(problems[0])


def test_a_long_list_of_problems_is_cut_per_file():
    error = ProtocolError([Problem("f.yaml", line, 1, "bad") for line in range(1, 31)])
    lines = str(error).splitlines()
    assert len(lines) == ProtocolError.MAX_PER_FILE + 1
    assert lines[-1].endswith("... and 10 more problems in this file")


def test_a_quoted_value_is_a_short_snippet(lab):
    long_key = "k" * 500
    path = protocol(lab, f"""
    {long_key}: 1
    trials:
    {TRIAL}""")
    (problem,) = problems_of(load_protocol, path)
    assert "unknown key 'kkkk" in problem.message and len(problem.message) < 200


def test_escape_codes_never_reach_the_terminal(lab):
    assert printable("a\x1b[2J\x1b]0;owned\x07b\x07\x9bc\nd") == "abc\nd"
    path = protocol(lab, f"""
    trials:
      - prompt: "move the \\e[31mtable\\e[0m\\e[2J now"
    {TRIAL}""")
    (prompt,) = load_protocol(path).prompts
    assert prompt.text == "move the table now"
    shown = Problem("f\x1b[31m.yaml", 1, 1, "bad \x1b[1mvalue\x1b[0m\r\nnext")
    assert str(shown) == "f.yaml:1:1: bad value next"


def test_the_cli_refuses_a_fifo_in_one_line_and_exits_2(tmp_path):
    fifo = tmp_path / "p.yaml"
    os.mkfifo(fifo)
    done = subprocess.run([sys.executable, "-m", "aerosafe_daq", "validate", str(fifo)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert f"{fifo}:1:1: not a regular file (a FIFO); refusing to read it" in done.stderr
    assert "Traceback" not in done.stderr


def test_a_testbed_naming_a_device_file_for_its_calibration_is_refused(lab):
    testbed = lab.root / "testbeds" / "chamber-3x3.yaml"
    testbed.write_text(testbed.read_text() + "calibration: /dev/zero\n")
    path = protocol(lab, f"trials:\n{TRIAL}")
    problems = finishes(lambda: problems_of(load_protocol, path))
    assert any("calibration /dev/zero: cannot read (not a regular file (a character device)"
               in p.message for p in problems), problems


def test_limits_left_at_their_defaults_are_not_hashed_at_all(lab, monkeypatch):
    """What makes an old session resumable: the hashed protocol has no ``limits`` entry unless
    the protocol sets one, so a future change of the defaults changes no old hash either."""
    from aerosafe_daq.protocol import loader

    hashed: list[dict] = []
    dumps = loader.json.dumps
    monkeypatch.setattr(loader.json, "dumps", lambda value, **kw: (hashed.append(value),
                                                                   dumps(value, **kw))[1])
    load_protocol(protocol(lab, trials(1), "a.yaml"))
    load_protocol(protocol(lab, trials(1) + "limits: {trials: 20000}\n", "b.yaml"))
    assert "limits" not in hashed[0]["protocol"]
    assert hashed[1]["protocol"]["limits"]["trials"] == 20000
