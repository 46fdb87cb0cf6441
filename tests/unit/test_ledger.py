"""The write-ahead ledger, read as its docstring specifies: what resume runs again, a torn last
line, attempts; written by hand here, line by line, as a crash leaves it."""

from __future__ import annotations

import json

import pytest

from aerosafe_daq.orchestrator.ledger import Ledger, LedgerError, read_ledger


def lines(*entries: dict) -> str:
    return "".join(json.dumps({**e, "time": 1.0}) + "\n" for e in entries)


def start(i: int, attempt: int = 1) -> dict:
    return {"kind": "trial_start", "trial": i, "attempt": attempt}


def end(i: int, status: str, attempt: int = 1) -> dict:
    return {"kind": "trial_end", "trial": i, "attempt": attempt, "status": status, "note": ""}


def test_resume_runs_again_every_trial_not_done_or_skipped(tmp_path):
    """An interlock's abort, an interruption, a trial cut by a crash (started, never ended) and
    one never started all run again; done and skipped never do."""
    path = tmp_path / "ledger.jsonl"
    path.write_text(lines({"kind": "run", "resume": False, "plan": [0, 1, 2, 3, 4, 5]},
                          start(0), end(0, "done"), start(1), end(1, "aborted"),
                          start(2), end(2, "skipped"), start(3), end(3, "interrupted"),
                          start(4)))
    state = read_ledger(path)
    assert state.status == {0: "done", 1: "aborted", 2: "skipped", 3: "interrupted",
                            4: "running"}
    assert state.unfinished([0, 1, 2, 3, 4, 5]) == [1, 3, 4, 5]
    assert state.runs == 1


def test_a_torn_last_line_is_ignored_and_a_torn_middle_line_is_an_error(tmp_path):
    path = tmp_path / "ledger.jsonl"
    whole = lines({"kind": "run", "resume": False}, start(0), end(0, "done"), start(1))
    path.write_text(whole + '{"kind": "trial_end", "trial": 1, "att')  # died mid-write
    state = read_ledger(path)
    assert state.status == {0: "done", 1: "running"}  # trial 1's end never made it
    assert state.unfinished([0, 1]) == [1]
    path.write_text(lines(start(0)) + "{not json\n" + lines(end(0, "done")))
    with pytest.raises(LedgerError, match=r"ledger.jsonl:2: not a ledger line"):
        read_ledger(path)


def test_attempts_count_each_start_across_runs_and_a_resumed_ledger_appends(tmp_path):
    ledger = Ledger(tmp_path)
    ledger.run(resume=False, trials=[0, 1])
    assert ledger.trial_start(0) == 1
    ledger.trial_end(0, "aborted", "interlock: sensor pm-11 silent")
    again = Ledger(tmp_path)  # a resume reads what is there and appends
    assert again.state.unfinished([0, 1]) == [0, 1]
    again.run(resume=True, trials=[0, 1])
    assert again.trial_start(0) == 2
    again.trial_end(0, "done")
    state = read_ledger(tmp_path / "ledger.jsonl")
    assert state.attempts == {0: 2} and state.status == {0: "done"} and state.runs == 2
    written = [json.loads(line) for line in (tmp_path / "ledger.jsonl").read_text().splitlines()]
    assert [w["kind"] for w in written] == ["run", "trial_start", "trial_end", "run",
                                            "trial_start", "trial_end"]
    assert written[2]["note"] == "interlock: sensor pm-11 silent" and written[3]["resume"]


def test_every_line_written_is_the_documented_object_and_the_state_follows_it(tmp_path):
    """The lines, field by field (the module docstring's format), the state kept in memory as
    it goes, and the same state read back from the file."""
    ledger = Ledger(tmp_path)
    ledger.run(resume=False, plan=[3, 4])
    assert ledger.state.runs == 1
    assert ledger.trial_start(3) == 1 and ledger.state.attempts == {3: 1}
    assert ledger.state.status == {3: "running"}
    ledger.trial_end(3, "interrupted", "ended by SIGTERM")
    assert ledger.state.status == {3: "interrupted"}
    ledger.run(resume=True, plan=[3, 4])
    assert ledger.state.runs == 2 and ledger.trial_start(3) == 2
    ledger.trial_end(3, "done")
    written = [json.loads(line) for line in (tmp_path / "ledger.jsonl").read_text().splitlines()]
    for line in written:
        assert isinstance(line.pop("time"), float)
    assert written == [
        {"kind": "run", "resume": False, "plan": [3, 4]},
        {"kind": "trial_start", "trial": 3, "attempt": 1},
        {"kind": "trial_end", "trial": 3, "attempt": 1, "status": "interrupted",
         "note": "ended by SIGTERM"},
        {"kind": "run", "resume": True, "plan": [3, 4]},
        {"kind": "trial_start", "trial": 3, "attempt": 2},
        {"kind": "trial_end", "trial": 3, "attempt": 2, "status": "done", "note": ""},
    ]
    state = read_ledger(tmp_path / "ledger.jsonl")
    assert (state.runs, state.attempts, state.status) == (2, {3: 2}, {3: "done"})


def test_lines_without_their_optional_fields_read_with_the_documented_defaults(tmp_path):
    """A trial_start without ``attempt`` counts one more than before; a trial_end without
    ``status`` is done; unknown kinds and lines without a trial are passed over."""
    path = tmp_path / "ledger.jsonl"
    path.write_text(lines({"kind": "run"}, {"kind": "trial_start", "trial": 0},
                          {"kind": "trial_start", "trial": 0}, {"kind": "trial_end", "trial": 0},
                          {"kind": "trial_start", "trial": "x"}, {"kind": "note", "trial": 1},
                          {"kind": "trial_start", "trial": 2, "attempt": 5}))
    state = read_ledger(path)
    assert state.attempts == {0: 2, 2: 5}
    assert state.status == {0: "done", 2: "running"} and state.runs == 1
    with pytest.raises(LedgerError, match="cannot read the ledger"):
        read_ledger(tmp_path / "missing" / "ledger.jsonl")


def test_a_trial_ended_without_starting_and_values_that_are_not_json(tmp_path):
    """A trial skipped before it started ends at attempt 0; a path among a run's fields is
    written as its text; a blank line (an editor's, a filesystem's) is passed over."""
    from pathlib import Path

    ledger = Ledger(tmp_path)
    ledger.run(resume=False, out=Path("/data/s"))
    ledger.trial_end(7, "skipped", "skipped at the prompt")
    written = [json.loads(line) for line in (tmp_path / "ledger.jsonl").read_text().splitlines()]
    assert written[0]["out"] == "/data/s"
    assert (written[1]["trial"], written[1]["attempt"], written[1]["status"]) == (7, 0, "skipped")
    path = tmp_path / "ledger.jsonl"
    path.write_text(path.read_text() + "\n\n" + lines(start(8)))
    assert read_ledger(path).status == {7: "skipped", 8: "running"}


@pytest.mark.parametrize(("line", "why"), [
    ('[1, 2]', "not a ledger line (not a JSON object)"),
    ('{"kind": "trial_start", "trial": 0, "attempt": "2"}',
     "not a ledger line (attempt '2' is not a whole number)"),
    ('{"kind": "trial_start", "trial": 0, "attempt": true}',
     "not a ledger line (attempt True is not a whole number)"),
    (b"\xff\xfe".decode("latin-1"), "not a ledger line (not JSON)"),
])
def test_a_bad_line_before_the_last_is_named_by_its_number(tmp_path, line, why):
    path = tmp_path / "ledger.jsonl"
    path.write_bytes(lines(start(0)).encode() + line.encode("latin-1") + b"\n"
                     + lines(end(0, "done")).encode())
    with pytest.raises(LedgerError) as info:
        read_ledger(path)
    assert str(info.value) == f"{path}:2: {why}"


def test_a_status_is_kept_printable_and_short(tmp_path):
    """A status is shown on the terminal (``recover`` names what is left to run)."""
    path = tmp_path / "ledger.jsonl"
    path.write_text(lines(start(0), end(0, "\x1b[2J" + "x" * 60), start(1), end(1, "y" * 40)))
    status = read_ledger(path).status
    assert status[0] == "x" * 39 + "\u2026" and status[1] == "y" * 40
