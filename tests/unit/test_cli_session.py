"""``aerosafe recover``: a finished session is said to be complete; a torn one is recovered."""

from __future__ import annotations

from typer.testing import CliRunner

from aerosafe_daq.cli import app
from aerosafe_daq.clock import SimClock
from aerosafe_daq.datatypes import PmSample
from aerosafe_daq.protocol.plan import AcState, CoughSequence, PurifierState, SettleRule, Trial
from aerosafe_daq.recording import Recorder


def _session(folder):
    clock = SimClock(start_ns=10**9, epoch_ns=1_700_000_000 * 10**9)
    trial = Trial(index=0, entry=0, repeat=0, cough_cell=(1, 2), orientation="north",
                  ac=AcState(False), purifier=PurifierState(False),
                  cough=CoughSequence(1, 10.0, 1.0, 2.0), baseline_s=5.0, record_s=20.0,
                  settle=SettleRule("none"))
    with Recorder(folder, clock=clock) as recorder:
        recorder.begin_trial(trial)
        for k in range(8):
            recorder.pm("s00", PmSample.from_values(tuple(float(k + v) for v in range(10)),
                                                    clock.monotonic_ns()))
            clock.advance(1.0)
        recorder.end_trial(0)


def test_recover_on_a_finished_session_says_nothing_needed_recovering(tmp_path):
    _session(tmp_path / "s")
    result = CliRunner().invoke(app, ["recover", str(tmp_path / "s")])
    assert result.exit_code == 0, result.output
    assert "was already complete" in result.output
    assert "nothing needed recovering" in result.output
    assert "recovered" not in result.output.replace("recovering", "")


def test_recover_on_a_torn_recording_says_recovered(tmp_path):
    _session(tmp_path / "s")
    mcap = tmp_path / "s" / "recording.mcap"
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) * 2 // 3])  # the process was killed mid-write
    result = CliRunner().invoke(app, ["recover", str(tmp_path / "s")])
    assert result.exit_code == 0, result.output
    assert result.output.startswith("recovered ")
    assert "already complete" not in result.output
