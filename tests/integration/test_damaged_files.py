"""Damaged session files and model folders get a one-line error, never a traceback.

A hypothesis fuzz over what a crash, a bad disk or a hostile hand leaves behind: a truncated,
bit-flipped or foreign ``recording.mcap``; a ledger with bad lines; a ``session.json`` that is
any JSON value; torn Parquet tables; a ``model.json`` that is any JSON value. Every command a
user would then run (``view``, ``recover``, ``analyze``, ``report``, ``run --resume``, ``place``)
must end with exit 0, 1 or 2 and its own words; an exception escaping the command fails the test.
Also the ``--out`` paths that cannot be written, before any device opens or any model trains.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from aerosafe_daq.cli import app
from tests.conftest import Lab

SHORT = """
name: short
testbed: testbeds/chamber-3x3.yaml
devices: devices/sim.yaml
defaults:
  baseline: 20 s
  record: 60 s
  settle: {until: none}
  cough: {count: 1, duration: 0.95 s, fog: 3 s}
trials:
  - trial: {cough_cell: [1, 1], orientation: N}
  - trial: {cough_cell: [0, 1], orientation: E}
"""
FUZZ = settings(max_examples=25, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])
"""The fuzz runs with the slow checks (``make test-all``); the fast set runs the damage each
kind of file is known to suffer, the same checks on fixed cases."""
KNOWN_DAMAGE = [("truncate", 0.0), ("truncate", 8 / 1e6), ("truncate", 0.33),
                ("truncate", 0.97), ("flip", [0.5]), ("flip", [0.02, 0.6, 0.99]),
                ("replace", b"\x89MCAP0\r\n"), ("replace", bytes(range(256)))]
runner = CliRunner()


def case_id(value) -> str:
    """A test id of letters, digits and dashes: a case's repr holds brackets, spaces, quotes
    and escapes, which a test id passed back to pytest (``file::test[id]``) cannot select."""
    return re.sub(r"[^A-Za-z0-9_.]+", "-", repr(value)).strip("-")[:48]


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    protocol = Lab(tmp_path_factory.mktemp("lab")).write("short.yaml", SHORT)
    out = tmp_path_factory.mktemp("sessions") / "short"
    result = runner.invoke(app, ["run", str(protocol), "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("models") / "mean"
    result = runner.invoke(app, ["train", "--data", "sample", "--model", "mean",
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output
    return out


def fresh_copy(folder: Path, tmp_path: Path, name: str) -> Path:
    target = tmp_path / name
    if target.exists():
        shutil.rmtree(target)
    shutil.copytree(folder, target)
    return target


def no_traceback(args: list[str]) -> str:
    """Run the CLI in-process; any exception that is not an exit is a failure."""
    result = runner.invoke(app, args)
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise AssertionError(f"aerosafe {' '.join(args)} raised "
                             f"{type(result.exception).__name__}: {result.exception}")
    assert result.exit_code in (0, 1, 2), (args, result.exit_code, result.output)
    if result.exit_code == 2:
        errors = [line for line in result.output.splitlines() if line.startswith("error:")]
        assert len(errors) <= 1, result.output  # one line says what and where
    return result.output


# ---- recording.mcap -----------------------------------------------------------------------
damage = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0.0, 0.999)),
    st.tuples(st.just("flip"), st.lists(st.floats(0.0, 0.999), min_size=1, max_size=8)),
    st.tuples(st.just("replace"), st.binary(max_size=256)),
)


def damaged(data: bytes, how: tuple) -> bytes:
    kind, arg = how
    if kind == "truncate":
        return data[: int(len(data) * arg)]
    if kind == "flip":
        out = bytearray(data)
        for at in arg:
            out[int(len(out) * at)] ^= 0xFF
        return bytes(out)
    return arg


@pytest.mark.slow
@FUZZ
@given(how=damage)
def test_a_damaged_recording_never_ends_in_a_traceback(finished, tmp_path, how):
    check_recording(finished, tmp_path, how)


@pytest.mark.parametrize("how", KNOWN_DAMAGE, ids=case_id)
def test_a_recording_damaged_as_crashes_and_disks_do(finished, tmp_path, how):
    check_recording(finished, tmp_path, how)


def check_recording(finished: Path, tmp_path: Path, how: tuple) -> None:
    session = fresh_copy(finished, tmp_path, "mcap")
    mcap = session / "recording.mcap"
    mcap.write_bytes(damaged(mcap.read_bytes(), how))
    rows_before = {n: (session / n).stat().st_size for n in ("pm.parquet", "trials.parquet")}
    no_traceback(["view", str(session), "--save", str(tmp_path / "v.rrd")])
    no_traceback(["recover", str(session)])
    for name, size in rows_before.items():  # recover keeps the complete tables (or a copy)
        kept = session / name
        assert kept.exists() and (kept.stat().st_size == size or any(
            (session / "previous").rglob(name))), name
    no_traceback(["analyze", str(session)])


# ---- ledger.jsonl -------------------------------------------------------------------------
ledger_lines = st.lists(st.one_of(
    st.binary(max_size=40),
    st.builds(lambda v: json.dumps(v).encode(),
              st.recursive(st.none() | st.booleans() | st.integers() | st.text(max_size=8),
                           lambda kids: st.lists(kids, max_size=3)
                           | st.dictionaries(st.sampled_from(["kind", "trial", "attempt",
                                                             "status"]), kids, max_size=4),
                           max_leaves=6))), min_size=1, max_size=4)


@pytest.mark.slow
@FUZZ
@given(lines=ledger_lines)
def test_a_damaged_ledger_never_ends_in_a_traceback(finished, tmp_path, lines):
    check_ledger(finished, tmp_path, lines)


@pytest.mark.parametrize("lines", [[b"\xff\xfe"], [b"[1, 2]"], [b'{"kind": "trial_start", '
                                   b'"trial": 0, "attempt": "2"}', b"{}"], [b'"text"', b"nul\0"]],
                         ids=case_id)
def test_a_ledger_damaged_by_hand(finished, tmp_path, lines):
    check_ledger(finished, tmp_path, lines)


def check_ledger(finished: Path, tmp_path: Path, lines: list[bytes]) -> None:
    session = fresh_copy(finished, tmp_path, "ledger")
    with (session / "ledger.jsonl").open("ab") as handle:
        handle.write(b"\n".join(lines) + b"\n")
    no_traceback(["run", "--resume", str(session)])
    no_traceback(["recover", str(session)])


# ---- session.json -------------------------------------------------------------------------
json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda kids: st.lists(kids, max_size=3) | st.dictionaries(
        st.sampled_from(["testbed", "sensors", "session", "protocol_file", "realised_order",
                         "clock", "end", "start"]), kids, max_size=4),
    max_leaves=8)


@pytest.mark.slow
@FUZZ
@given(value=json_values)
def test_a_damaged_session_json_never_ends_in_a_traceback(finished, tmp_path, value):
    check_session_json(finished, tmp_path, value)


@pytest.mark.parametrize("value", [[1, 2], "text", None, {"testbed": [1]},
                                   {"testbed": {"sensors": 3}, "protocol_file": 7},
                                   {"realised_order": "x", "session": {}}], ids=case_id)
def test_a_session_json_of_the_wrong_shape(finished, tmp_path, value):
    check_session_json(finished, tmp_path, value)


def check_session_json(finished: Path, tmp_path: Path, value) -> None:
    session = fresh_copy(finished, tmp_path, "meta")
    (session / "session.json").write_text(json.dumps(value))
    for args in (["analyze", str(session)], ["report", str(session)],
                 ["view", str(session), "--save", str(tmp_path / "v.rrd")],
                 ["run", "--resume", str(session)], ["recover", str(session)]):
        no_traceback(args)


# ---- the tables -------------------------------------------------------------------------
@pytest.mark.slow
@FUZZ
@given(table=st.sampled_from(["pm.parquet", "trials.parquet", "events.parquet"]), how=damage)
def test_a_damaged_table_never_ends_in_a_traceback(finished, tmp_path, table, how):
    check_table(finished, tmp_path, table, how)


@pytest.mark.parametrize("table", ["pm.parquet", "trials.parquet", "events.parquet"])
@pytest.mark.parametrize("how", [("truncate", 0.5), ("flip", [0.5])], ids=case_id)
def test_a_torn_table(finished, tmp_path, table, how):
    check_table(finished, tmp_path, table, how)


def check_table(finished: Path, tmp_path: Path, table: str, how: tuple) -> None:
    session = fresh_copy(finished, tmp_path, "tables")
    path = session / table
    path.write_bytes(damaged(path.read_bytes(), how))
    for args in (["analyze", str(session)], ["report", str(session)],
                 ["view", str(session), "--save", str(tmp_path / "v.rrd")]):
        no_traceback(args)


# ---- model folders ------------------------------------------------------------------------
@pytest.mark.slow
@FUZZ
@given(value=json_values)
def test_a_damaged_model_json_is_refused_in_one_line(model, tmp_path, value):
    check_model_json(model, tmp_path, value)


@pytest.mark.parametrize("value", [[1], "x", {"model": 3}, {"model": "mean", "params": []}],
                         ids=case_id)
def test_a_model_json_of_the_wrong_shape(model, tmp_path, value):
    check_model_json(model, tmp_path, value)


def check_model_json(model: Path, tmp_path: Path, value) -> None:
    folder = fresh_copy(model, tmp_path, "model")
    (folder / "model.json").write_text(json.dumps(value))
    output = no_traceback(["place", "--model", str(folder), "--cough-cell", "1,1",
                           "--orientation", "N"])
    assert "error:" in output


# ---- where output goes --------------------------------------------------------------------
@pytest.mark.parametrize("where", ["a-file", "a-file/below", "/proc/aerosafe-test"], ids=case_id)
def test_an_out_that_cannot_be_written_fails_before_anything_runs(finished, tmp_path, where):
    (tmp_path / "a-file").write_text("in the way")
    out = Path(where) if where.startswith("/") else tmp_path / where
    protocol = Path(json.loads((finished / "session.json").read_text())["protocol_file"])
    result = runner.invoke(app, ["run", str(protocol), "--out", str(out)])
    assert result.exit_code == 2 and result.exception is None or isinstance(
        result.exception, SystemExit), result.output
    assert f"error: --out {out}" in result.output
    trained = runner.invoke(app, ["train", "--data", "sample", "--model", "mean",
                                  "--out", str(out)])
    assert trained.exit_code == 2 and "training" not in trained.output, trained.output
    assert f"error: {out}" in trained.output


def test_a_resume_over_a_damaged_recording_keeps_the_longer_tables(finished, tmp_path):
    """``recover`` keeps whole tables beside a damaged recording; the resumed run rebuilds its
    tables from that recording, so the longer ones it would drop are kept under previous/."""
    import pyarrow.parquet as pq

    session = fresh_copy(finished, tmp_path, "resume")
    ledger = session / "ledger.jsonl"
    lines = ledger.read_text().splitlines()
    last_end = max(i for i, line in enumerate(lines) if '"trial_end"' in line)
    ledger.write_text("\n".join(lines[:last_end]) + "\n")  # the last trial did not end
    rows = pq.ParquetFile(session / "pm.parquet").metadata.num_rows
    mcap = session / "recording.mcap"
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    result = runner.invoke(app, ["run", "--resume", str(session)])
    assert result.exit_code == 0, result.output
    (kept,) = (session / "previous").glob("*/pm.parquet")
    assert pq.ParquetFile(kept).metadata.num_rows == rows
    assert {p.name for p in kept.parent.iterdir()} == {"pm.parquet", "events.parquet",
                                                       "trials.parquet"}
