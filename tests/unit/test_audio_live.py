"""The live cough detector: overlapping windows (a hop of 0.24 s), a worker thread, one event
per cough stamped at its onset, localized coughs, and the engine's sim session with
``aerosafe run --cough-model`` (the model is a stub with the classifier's interface: loud
patch = cough, so no training is needed)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from aerosafe_daq.audio import pretrained
from aerosafe_daq.audio.frontend import FrontEnd
from aerosafe_daq.audio.live import LiveDetector
from aerosafe_daq.cli import app
from aerosafe_daq.devices.base import AudioBlock
from aerosafe_daq.protocol import load_testbed
from tests.conftest import PROTOCOLS, Lab

FS = 16000


class LoudIsCough:
    """A test double of the cough model: ``predict_patches`` says 1 for a patch whose log-mel
    peak is above ``level`` (room noise peaks near -1.9, a cough near +2.7)."""

    threshold = 0.5

    def __init__(self, level: float = 0.5):
        self.frontend, self.level, self.calls = FrontEnd(), level, 0

    def predict_patches(self, patches: np.ndarray) -> np.ndarray:
        self.calls += len(patches)
        return (patches.reshape(len(patches), -1).max(axis=1) > self.level).astype(float)


@pytest.fixture(scope="module")
def testbed():
    return load_testbed(PROTOCOLS / "testbeds" / "chamber-3x3.yaml")


def blocks_of(audio: np.ndarray, block: int = 1600, t0_ns: int = 0):
    """``(frames, channels)`` int16 audio as the microphone's blocks."""
    for i in range(0, len(audio) - block + 1, block):
        yield AudioBlock(audio[i:i + block], t0_ns + round(i / FS * 1e9), i)


def cough_recording(testbed, cell, at_s: float = 2.0, seconds: float = 5.0) -> np.ndarray:
    pytest.importorskip("pyroomacoustics")
    from aerosafe_daq.audio.render import cough_burst, cough_source_m, render_at_array

    sound = render_at_array(cough_burst(seed=5), cough_source_m(testbed, cell), testbed,
                            snr_db=None).T
    sound *= 8000 / np.abs(sound).max()
    x = np.random.default_rng(0).normal(0, 30, (round(seconds * FS), 4))
    lo = round(at_s * FS)
    n = min(len(sound), len(x) - lo)
    x[lo:lo + n] += sound[:n]
    return x.astype(np.int16)


class Events:
    def __init__(self):
        self.rows = []

    def event(self, source, kind, value=None, *, trial=None, host_ns=None):
        self.rows.append((source, kind, value, host_ns))


@pytest.mark.parametrize("threaded", [False, True])
def test_one_cough_is_one_event_with_its_cell(testbed, threaded):
    recorder = Events()
    det = LiveDetector(LoudIsCough(), FS, testbed=testbed, recorder=recorder,
                       threaded=threaded, max_pending=64)  # 5 s fed at once, none dropped
    det.start()
    for block in blocks_of(cough_recording(testbed, (0, 2)), t0_ns=10**9):
        det.feed(block)
    det.stop()
    heard = det.take()
    assert len(heard) == 1 and heard[0].cell == (0, 2)
    # stamped at the cough's onset: the clock starts at 1 s, the sound at 2 s into the
    # recording after the render's 0.05 s lead and about 1.4 m of flight (4 ms)
    assert heard[0].t_s == pytest.approx(1 + 2.05 + 0.004, abs=0.011)
    assert heard[0].confidence == 1.0 and heard[0].t_s < heard[0].end_s < heard[0].t_s + 1.0
    source, kind, value, host_ns = recorder.rows[0]
    assert (source, kind, value["cell"]) == ("microphone", "cough_detected", [0, 2])
    assert value["t_s"] == round(heard[0].t_s, 3) and host_ns == heard[0].adc_ns
    # 5 s: a window every 0.24 s while a whole one fits: 0, 0.24 ... 3.84 s
    assert det.model.calls == 17 and det.dropped == 0
    # at the end, how the detector did, for the recording
    assert recorder.rows[1][:3] == ("microphone", "detector", {
        "windows_scored": 17, "windows_dropped": 0, "coughs": 1, "errors": []})
    assert len(recorder.rows) == 2


def test_windows_overlap_at_the_models_hop_across_blocks(testbed):
    det = LiveDetector(LoudIsCough(), FS, threaded=False)
    assert (det.window, det.hop) == (15600, 3840)  # 0.975 s, a new one every 0.24 s
    for block in blocks_of(np.zeros((15600 + 3840 - 1, 4), np.int16), block=7):
        det.feed(block)
    assert det.model.calls == 1


def test_a_slow_model_drops_windows_but_never_blocks_the_callback(testbed):
    import threading
    import time

    gate = threading.Event()

    class Stuck(LoudIsCough):
        def predict_patches(self, patches):
            gate.wait()
            return super().predict_patches(patches)

    recorder = Events()
    det = LiveDetector(Stuck(), FS, threaded=True, max_pending=2, recorder=recorder)
    det.start()
    began = time.perf_counter()
    for block in blocks_of(np.zeros((10 * FS, 4), np.int16)):
        det.feed(block)
    assert time.perf_counter() - began < 2.0 and det.dropped >= 5
    gate.set()
    det.stop()
    summary = [value for source, kind, value, _ in recorder.rows if kind == "detector"]
    assert summary and summary[0]["windows_dropped"] == det.dropped  # the recording says so
    # every window of 10 s accounted: (10 - 0.975) / 0.24 + 1 = 38
    assert summary[0]["windows_scored"] + det.dropped == 38


def test_a_window_that_cannot_be_localized_has_no_cell(testbed):
    recorder = Events()
    det = LiveDetector(LoudIsCough(), FS, testbed=testbed, recorder=recorder, threaded=False)
    loud = np.zeros((2 * FS, 4), np.int16)
    loud[4000:9000, 0] = np.random.default_rng(0).normal(0, 5000, 5000)  # 3 silent channels
    for block in blocks_of(loud):
        det.feed(block)
    det.stop()  # the event is final one window after its onset, or when the stream ends
    assert [c.cell for c in det.take()] == [None]
    assert recorder.rows[0][2]["cell"] is None


SHORT = """
name: short
testbed: testbeds/chamber-3x3.yaml
devices: devices/sim-audio.yaml
seed: 3
defaults:
  baseline: 5 s
  record: 15 s
  settle: {until: none}
  cough: {count: 1, duration: 0.95 s, fog: 3 s}
trials:
  - trial: {cough_cell: [0, 2], orientation: N}
  - trial: {cough_cell: [2, 0], orientation: E, purifier: {cell: policy, fan: 2}}
"""


def test_run_with_a_cough_model_records_cough_events_and_places_from_them(tmp_path,
                                                                           monkeypatch):
    pytest.importorskip("pyroomacoustics")
    protocol = Lab(tmp_path / "lab").write("short.yaml", SHORT)
    loaded = []

    def load(run_dir):
        loaded.append(Path(run_dir))
        return LoudIsCough()

    monkeypatch.setattr(pretrained, "load_detector", load)
    out = tmp_path / "session"
    result = CliRunner().invoke(app, ["run", str(protocol), "--out", str(out),
                                      "--cough-model", str(tmp_path / "model")])
    assert result.exit_code == 0, result.output
    assert loaded == [(tmp_path / "model").resolve()]
    meta = json.loads((out / "session.json").read_text())
    assert meta["cough_model"] == str((tmp_path / "model").resolve())
    events = pd.read_parquet(out / "events.parquet")
    heard = events[(events.source == "microphone") & (events.kind == "cough_detected")]
    assert heard.trial.tolist() == [0, 1]
    assert [json.loads(v)["cell"] for v in heard.value] == [[0, 2], [2, 0]]
    decision = events[(events.source == "placement") & (events.kind == "decision")]
    assert len(decision) == 1 and json.loads(decision.value.iloc[0])["heard"] == "microphone"


def test_a_cough_model_that_cannot_be_loaded_stops_the_run_before_any_session_is_made(tmp_path):
    protocol = Lab(tmp_path / "lab").write("short.yaml", SHORT)
    out = tmp_path / "session"
    result = CliRunner().invoke(app, ["run", str(protocol), "--out", str(out),
                                      "--cough-model", str(tmp_path / "no-such-model")])
    assert result.exit_code == 2, result.output
    assert "no-such-model" in result.output
    assert not out.exists()  # nothing made, nothing moved
