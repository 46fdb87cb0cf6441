"""The viewer's parts, in-process and fast: what the tracks compute, the recorder's subscriber
hook, and the live view streaming messages into an .rrd that is read back."""

from __future__ import annotations

import json
import math
from collections import defaultdict

import numpy as np
import pandas as pd
import pytest

from aerosafe_daq.clock import SimClock
from aerosafe_daq.devices.base import PM_FIELDS, AudioBlock, PmSample, Pose
from aerosafe_daq.protocol.loader import load_testbed
from aerosafe_daq.recording import Message, Recorder
from aerosafe_daq.recording.schema import pose_message
from aerosafe_daq.viz import tracks
from tests.conftest import PROTOCOLS

TESTBED = load_testbed(PROTOCOLS / "testbeds" / "chamber-3x3.yaml")
T0 = 1_797_292_176_000_000_000  # epoch ns of the first second


def pm_frame(values: dict[str, list[float]], start_ns: int = T0) -> pd.DataFrame:
    """A pm table with one PM2.5 a second per sensor (NaN: no reading that second)."""
    rows = []
    for sensor, series in values.items():
        for k, v in enumerate(series):
            if not math.isnan(v):
                rows.append({"sensor": sensor, "time": pd.Timestamp(start_ns + k * 10**9 + 400,
                                                                    tz="UTC"), "pm2_5": v})
    return pd.DataFrame(rows)


def test_pm_color_runs_from_blue_in_clean_air_to_dark_red_in_a_plume_and_grey_when_missing():
    colors = tracks.pm_color(np.array([0.5, 2.0, 30.0, 500.0, 5000.0, np.nan]))
    assert colors.shape == (6, 4) and colors.dtype == np.uint8
    assert (colors[0] == colors[1]).all()  # clipped below the scale
    assert colors[1][2] > colors[1][0]  # blue
    assert (colors[3] == colors[4]).all() and colors[3][0] > 150 > colors[3][2]  # dark red
    assert tuple(colors[5]) == tracks.MISSING_RGBA
    assert tracks.pm_color(12.0).shape == (4,)


def test_cell_grid_is_one_frame_a_second_each_sensor_in_its_cell_nan_where_none_read():
    pm = pm_frame({"pm-00": [1.0, 2.0, 3.0], "pm-22": [10.0, np.nan, 30.0]})
    times, table = tracks.per_second(pm)
    assert list(times) == [T0, T0 + 10**9, T0 + 2 * 10**9]  # whole seconds
    grid = tracks.cell_grid(table, TESTBED)
    assert grid.shape == (3, 3, 3)
    assert list(grid[:, 0, 0]) == [1.0, 2.0, 3.0]  # row 0 is the south row
    assert grid[0, 2, 2] == 10.0 and math.isnan(grid[1, 2, 2])
    assert np.isnan(grid[:, 1, 1]).all()  # no sensor of this table in the middle
    pixels = tracks.grid_image(grid)
    assert pixels.shape == (3, 3, 3, 3) and pixels.dtype == np.uint8
    assert (pixels[0, 0, 2] == tracks.pm_color(10.0)[:3]).all()  # north-east at the top right
    assert (pixels[0, 2, 0] == tracks.pm_color(1.0)[:3]).all()  # south-west at the bottom left
    assert list(tracks.grid_labels(grid)[1]) == ["-", "-", "-", "-", "-", "-", "2", "-", "-"]
    values = tracks.sensor_values(table, ["pm-22", "pm-11"])
    assert list(tracks.value_labels(values, ["pm-22", "pm-11"])[0]) == ["pm-22 10", "pm-11"]


def test_actuator_states_of_relays_purifier_ac_and_rovers():
    assert tracks.actuator_state("cougher.fog", "on", {"detail": "cough 1/1"}) == \
        ("cougher.fog", "on")
    assert tracks.actuator_state("purifier.fan", "ack", "on, fan 3") == ("purifier.fan", "fan 3")
    assert tracks.actuator_state("purifier.fan", "set", "on, fan 3") is None  # asked, not done
    assert tracks.actuator_state("ac", "ack", json.dumps("low@north")) == ("ac", "low@north")
    assert tracks.actuator_state("cougher.rover", "goto", "cell [1, 1] heading N") == \
        ("cougher.rover", "to [1, 1] N")
    assert tracks.actuator_state("cougher.rover", "ack", "cell [1, 1] heading N") == \
        ("cougher.rover", "at [1, 1] N")
    assert tracks.actuator_state("ac", "error", "no answer") == ("ac", "error")
    assert tracks.actuator_state("engine", "cough", {"number": 1}) is None


def test_event_lines_say_the_trial_and_flag_errors_and_interlocks():
    start = {"cough_cell": [0, 1], "orientation": "E", "layout": "base",
             "ac": {"power": True, "fan": "low", "location": "north"},
             "purifier": {"power": True, "cell": [2, 2], "fan": 2}}
    text, level = tracks.event_line("engine", "trial_start", json.dumps(start), 3)
    assert text == ("trial 3 | engine trial_start: cough at [0, 1] E, AC low@north, "
                    "purifier [2, 2] fan 2, layout base") and level == "INFO"
    assert tracks.event_line("engine", "interlock", "sensor pm-11 silent", 0)[1] == "WARN"
    assert tracks.event_line("ac", "error", "timeout", 0)[1] == "ERROR"
    end = tracks.event_line("engine", "trial_end", {"status": "aborted",
                                                    "conditions": {"note": "rover stuck"}}, 2)
    assert end == ("trial 2 | engine trial_end: aborted (rover stuck)", "WARN")
    assert tracks.event_line("engine", "prompt", "move the AC", None) == \
        ("engine prompt: move the AC", "INFO")


def test_the_testbed_comes_back_from_session_json_with_its_units():
    meta = {"testbed": TESTBED.model_dump(mode="json")}
    back = tracks.session_testbed(meta)
    assert back == TESTBED


def test_audio_level_of_a_full_scale_sine_is_minus_3_dbfs_and_silence_is_the_floor():
    sine = (32767 * np.sin(np.linspace(0, 200 * np.pi, 16000))).astype(np.int16)
    assert tracks.audio_level_db(np.stack([sine] * 4, axis=1)) == pytest.approx(-3.0, abs=0.05)
    assert tracks.audio_level_db(np.zeros((1600, 4), dtype=np.int16)) == -120.0


def test_the_recorder_hands_each_written_message_to_a_subscriber_and_drops_one_that_raises(
        tmp_path):
    clock = SimClock()
    seen: list[Message] = []
    calls = []

    def broken(message: Message) -> None:
        calls.append(message)
        raise RuntimeError("viewer gone")

    with Recorder(tmp_path / "s", clock=clock) as recorder:
        recorder.subscribe(seen.append)
        recorder.subscribe(broken)
        recorder.pm("pm-00", PmSample.from_values(tuple(range(10)), clock.monotonic_ns()))
        recorder.event("ac", "ack", "low@north")
        recorder.pose("cougher", Pose((1, 1), "N", x_m=1.5, y_m=1.5))
        recorder.audio("array", AudioBlock(np.ones((160, 4), dtype=np.int16), 0, 0), 16000)
    assert [m.topic for m in seen] == ["/pm/pm-00", "/events", "/pose/cougher", "/audio/array"]
    assert seen[0].data["pm2_5"] == 1.0 and seen[1].data["kind"] == "ack"
    assert seen[2].data["cell"] == [1, 1] and seen[3].data["frames"].shape == (160, 4)
    assert seen[0].log_time == seen[0].publish_time == recorder.epoch_ns(seen[0].data["host_ns"])
    assert len(calls) == 1  # called once, then no more
    assert recorder.stats["errors"] == 1 and "viewer gone" in recorder.stats["last_error"]


def _read(path) -> dict[str, dict[str, list]]:
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for chunk in RrdReader(path).stream().to_chunks():
        for name, values in chunk.to_record_batch().to_pydict().items():
            out[chunk.entity_path][name] += values
    return out


def test_the_live_view_logs_each_message_as_it_comes_into_the_same_entities(tmp_path):
    rr = pytest.importorskip("rerun")
    from aerosafe_daq.viz.live import LiveView
    from aerosafe_daq.viz.rerun_scene import blueprint

    rec = rr.RecordingStream("aerosafe", recording_id="unit")
    path = tmp_path / "live.rrd"
    rec.save(path, default_blueprint=blueprint(TESTBED, ["pm-00"], mics=["array"]))
    view = LiveView(rec, TESTBED, mics=["array"])
    start = {"cough_cell": [1, 1], "orientation": "N", "layout": "furnished",
             "ac": {"power": False, "location": "east"}, "purifier": {"power": False}}
    messages = [("/events", T0, {"source": "engine", "kind": "trial_start", "value": start,
                                 "trial": 0}),
                *[(f"/pm/{s}", T0 + k * 10**9, {**{f: float(k) for f in PM_FIELDS},
                                                 "trial": 0})
                  for k in range(3) for s in ("pm-00", "pm-11")],
                ("/pose/cougher", T0 + 5 * 10**8,
                 pose_message(Pose((1, 1), "N", x_m=1.5, y_m=1.5), T0 + 5 * 10**8, 0)),
                ("/events", T0 + 10**9, {"source": "cougher.compressor", "kind": "on",
                                         "value": {"detail": "cough 1/1"}, "trial": 0}),
                ("/audio/array", T0, {"frames": np.full((1600, 4), 3277, dtype=np.int16)})]
    for topic, t, data in messages:
        view(Message(topic, t, t, 0, data))
    view.close()
    got = _read(path)
    assert [v[0] for v in got["/pm/pm-11/nc10"]["Scalars:scalars"]] == [0.0, 1.0, 2.0]
    assert len(got["/heatmap"]["Image:buffer"]) == 3  # one frame a second, the last at close
    assert got["/heatmap/values"]["Points2D:labels"][-1][4] == "2"  # the middle cell, pm-11
    assert len(got["/world/sensors"]["Points3D:colors"]) == 3
    assert got["/trial"]["StateChange:state"] == [["trial 0"]]
    assert len(got["/world/furniture/layout"]["Boxes3D:half_sizes"][0]) == 4  # furnished
    assert got["/world/cough"]["Arrows3D:vectors"][0] == [[0.0, 1.5, 0.0]]  # north, 1.5 m
    assert got["/events"]["TextLog:level"] == [["INFO"], ["INFO"]]
    assert got["/audio/array/level"]["Scalars:scalars"][0][0] == pytest.approx(-20.0, abs=0.01)
    assert got["/world/cougher"]["Transform3D:translation"][-1] == [[1.5, 1.5, 0.0]]
