"""trials.parquet records where the AC unit is (``ac_location``); sessions recorded before that
column existed still read, alone and in a Dataset with newer ones."""

from __future__ import annotations

import pyarrow.parquet as pq
import pytest

from aerosafe_daq.clock import SimClock
from aerosafe_daq.protocol.loader import load_protocol
from aerosafe_daq.protocol.plan import AcState, CoughSequence, PurifierState, SettleRule, Trial
from aerosafe_daq.recording import Dataset, Recorder, Session
from aerosafe_daq.recording.export import TRIALS_TABLE, trial_records
from tests.conftest import PROTOCOLS


@pytest.fixture
def clock() -> SimClock:
    return SimClock(start_ns=10**9, epoch_ns=1_700_000_000 * 10**9)


def make_trial(index: int, ac: AcState) -> Trial:
    return Trial(index=index, entry=0, repeat=0, cough_cell=(1, 1), orientation="N", ac=ac,
                 purifier=PurifierState(False), cough=CoughSequence(1, 10.0, 1.0, 2.0),
                 baseline_s=1.0, record_s=2.0, settle=SettleRule("none"))


def record(folder, clock: SimClock, acs: list[AcState]) -> None:
    with Recorder(folder, clock=clock) as rec:
        for i, ac in enumerate(acs):
            rec.begin_trial(make_trial(i, ac))
            rec.mark_cough()
            clock.advance(1.0)
            rec.end_trial(i)


def test_trials_table_has_ac_location_on_and_off(tmp_path, clock):
    record(tmp_path / "s", clock, [AcState(True, "low", "east"), AcState(False, None, "north"),
                                   AcState(False)])
    schema = pq.read_schema(tmp_path / "s" / "trials.parquet")
    assert schema.field("ac_location").type == TRIALS_TABLE.field("ac_location").type
    trials = Session(tmp_path / "s").trials
    # the unit stays where it is when it is off; a trial dict without one gives null
    assert trials.ac_location.tolist()[:2] == ["east", "north"]
    assert trials.ac_location.isna().tolist() == [False, False, True]
    assert trials.ac_fan[0] == "low" and trials.ac_fan.isna()[1]


def test_each_adaptation_setup_gets_its_ac_location():
    plan = load_protocol(PROTOCOLS / "adaptation.yaml")
    rows = trial_records([(i, t.index, "engine", "trial_start", t.to_dict())
                          for i, t in enumerate(plan.trials)])
    seen = {(r["layout"], r["ac_location"], r["ac_fan"]) for r in rows.values()}
    assert seen == {("base", "north", "low"), ("furnished", "north", "low"),
                    ("base", "east", "low"), ("base", "north", "high")}


def test_a_session_without_the_column_still_reads(tmp_path, clock):
    record(tmp_path / "new", clock, [AcState(True, "high", "north")])
    record(tmp_path / "old", clock, [AcState(True, "high", "north")])
    path = tmp_path / "old" / "trials.parquet"
    pq.write_table(pq.read_table(path).drop(["ac_location"]), path)  # as recorded before
    assert "ac_location" not in Session(tmp_path / "old").trials.columns
    both = Dataset([tmp_path / "old", tmp_path / "new"]).trials
    assert both.ac_location.isna().tolist() == [True, False]
    assert both.ac_fan.tolist() == ["high", "high"]
