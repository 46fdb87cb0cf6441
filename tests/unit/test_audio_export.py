"""Per-trial FLAC export of the microphone audio: live writer, rebuild from messages, trial_of."""

from __future__ import annotations

import numpy as np
import pytest
import soundfile as sf

from aerosafe_daq.devices.base import AudioBlock
from aerosafe_daq.errors import AerosafeError
from aerosafe_daq.recording.audio import AudioExportError, TrialAudio, export_audio, trial_of
from aerosafe_daq.recording.schema import encode_audio

RATE = 16000


def _blocks(n_blocks: int, frames: int, channels: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(-32768, 32768, size=(frames, channels), dtype=np.int16)
            for _ in range(n_blocks)]


def _read(path) -> tuple[np.ndarray, int]:
    data, rate = sf.read(path, dtype="int16", always_2d=True)
    return data, rate


def _leftovers(session):
    return sorted(p.name for p in (session / "audio").glob(".*"))


def test_frames_come_back_bit_exact_over_several_blocks(tmp_path):
    blocks = _blocks(5, 1600, 1)
    with TrialAudio(tmp_path) as audio:
        for b in blocks:
            audio.write("mic", 3, b, RATE)
        assert audio.end_trial(3) == [tmp_path / "audio" / "trial-0003.flac"]
    data, rate = _read(tmp_path / "audio" / "trial-0003.flac")
    assert rate == RATE
    np.testing.assert_array_equal(data, np.concatenate(blocks))
    assert sf.info(tmp_path / "audio" / "trial-0003.flac").format == "FLAC"


def test_mono_blocks_may_be_one_dimensional(tmp_path):
    blocks = [b[:, 0] for b in _blocks(3, 100, 1)]
    with TrialAudio(tmp_path) as audio:
        for b in blocks:
            audio.write("mic", 0, b, RATE)
    data, _ = _read(tmp_path / "audio" / "trial-0000.flac")
    np.testing.assert_array_equal(data[:, 0], np.concatenate(blocks))


def test_four_channels_at_48_khz(tmp_path):
    blocks = _blocks(4, 4800, 4)
    with TrialAudio(tmp_path) as audio:
        for b in blocks:
            audio.write("array", 1, b, 48000)
        audio.end_trial(1)
    info = sf.info(tmp_path / "audio" / "trial-0001.flac")
    assert (info.channels, info.samplerate, info.frames) == (4, 48000, 4 * 4800)
    np.testing.assert_array_equal(_read(tmp_path / "audio" / "trial-0001.flac")[0],
                                  np.concatenate(blocks))


def test_two_trials_give_two_files(tmp_path):
    first, second = _blocks(2, 500, 2, seed=1), _blocks(3, 500, 2, seed=2)
    with TrialAudio(tmp_path) as audio:
        for b in first:
            audio.write("mic", 0, b, RATE)
        audio.end_trial(0)
        for b in second:
            audio.write("mic", 1, b, RATE)
        audio.end_trial(1)
    assert sorted(p.name for p in (tmp_path / "audio").iterdir()) == [
        "trial-0000.flac", "trial-0001.flac"]
    np.testing.assert_array_equal(_read(tmp_path / "audio" / "trial-0000.flac")[0],
                                  np.concatenate(first))
    np.testing.assert_array_equal(_read(tmp_path / "audio" / "trial-0001.flac")[0],
                                  np.concatenate(second))


def test_second_mic_gets_its_name_in_the_file_and_the_first_keeps_the_plain_name(tmp_path):
    room, door = _blocks(2, 300, 1, seed=3), _blocks(2, 300, 2, seed=4)
    with TrialAudio(tmp_path) as audio:
        for a, b in zip(room, door, strict=True):
            audio.write("room", 7, a, RATE)
            audio.write("door", 7, b, 8000)
        paths = audio.end_trial(7)
    assert sorted(p.name for p in paths) == ["trial-0007-door.flac", "trial-0007.flac"]
    np.testing.assert_array_equal(_read(tmp_path / "audio" / "trial-0007.flac")[0],
                                  np.concatenate(room))
    data, rate = _read(tmp_path / "audio" / "trial-0007-door.flac")
    assert rate == 8000
    np.testing.assert_array_equal(data, np.concatenate(door))


def test_primary_mic_keeps_the_plain_name_in_every_trial(tmp_path):
    with TrialAudio(tmp_path, primary_mic="room") as audio:
        audio.write("door", 0, _blocks(1, 10, 1)[0], RATE)
        audio.write("room", 0, _blocks(1, 10, 1)[0], RATE)
        audio.end_trial(0)
        audio.write("door", 1, _blocks(1, 10, 1)[0], RATE)
    assert sorted(p.name for p in (tmp_path / "audio").iterdir()) == [
        "trial-0000-door.flac", "trial-0000.flac", "trial-0001-door.flac"]


def test_close_with_an_open_trial_keeps_the_audio_and_leaves_no_tmp(tmp_path):
    blocks = _blocks(3, 1000, 2)
    audio = TrialAudio(tmp_path)
    for b in blocks:
        audio.write("mic", 12, b, RATE)
    assert _leftovers(tmp_path) == [".trial-0012.flac.tmp"]
    assert not (tmp_path / "audio" / "trial-0012.flac").exists()
    assert audio.close() == [tmp_path / "audio" / "trial-0012.flac"]
    assert _leftovers(tmp_path) == []
    np.testing.assert_array_equal(_read(tmp_path / "audio" / "trial-0012.flac")[0],
                                  np.concatenate(blocks))


def test_samplerate_change_mid_file_raises_and_keeps_what_was_written(tmp_path):
    before = _blocks(2, 400, 1)
    audio = TrialAudio(tmp_path)
    for b in before:
        audio.write("mic", 2, b, RATE)
    with pytest.raises(AudioExportError, match=r"mic trial 2.*48000 Hz") as caught:
        audio.write("mic", 2, _blocks(1, 400, 1)[0], 48000)
    assert isinstance(caught.value, AerosafeError)
    audio.write("mic", 2, _blocks(1, 400, 1)[0], 48000)  # later blocks: dropped, no raise
    assert audio.dropped_blocks == 1
    assert audio.close() == []
    data, rate = _read(tmp_path / "audio" / "trial-0002.flac")
    assert rate == RATE
    np.testing.assert_array_equal(data, np.concatenate(before))
    assert _leftovers(tmp_path) == []


def test_channel_change_mid_file_raises(tmp_path):
    with TrialAudio(tmp_path) as audio:
        audio.write("mic", 0, _blocks(1, 10, 2)[0], RATE)
        with pytest.raises(AudioExportError, match="1 ch"):
            audio.write("mic", 0, _blocks(1, 10, 1)[0], RATE)
    assert sf.info(tmp_path / "audio" / "trial-0000.flac").channels == 2


def test_bad_block_is_dropped_and_counted_not_raised(tmp_path):
    good = _blocks(1, 50, 1)[0]
    with TrialAudio(tmp_path) as audio:
        audio.write("mic", 0, good, RATE)
        audio.write("mic", 0, good.astype(np.float32), RATE)
        audio.write("mic", 0, np.zeros((2, 2, 2), np.int16), RATE)
        audio.write("mic", 0, np.zeros((0, 1), np.int16), RATE)
    assert audio.dropped_blocks == 2
    assert "float32" not in audio.last_error  # the last one was the 3-D block
    np.testing.assert_array_equal(_read(tmp_path / "audio" / "trial-0000.flac")[0], good)


def test_block_after_its_trial_ended_does_not_replace_the_file(tmp_path):
    blocks = _blocks(2, 200, 1)
    with TrialAudio(tmp_path) as audio:
        for b in blocks:
            audio.write("mic", 0, b, RATE)
        audio.end_trial(0)
        audio.write("mic", 0, _blocks(1, 5, 1)[0], RATE)
    assert audio.dropped_blocks == 1
    np.testing.assert_array_equal(_read(tmp_path / "audio" / "trial-0000.flac")[0],
                                  np.concatenate(blocks))


def test_a_trial_begun_again_replaces_its_file_with_the_last_attempt(tmp_path):
    last = _blocks(1, 70, 1, seed=2)[0]
    with TrialAudio(tmp_path) as audio:
        audio.write("mic", 3, _blocks(1, 100, 1, seed=1)[0], RATE)
        audio.end_trial(3)
        audio.write("mic", 4, _blocks(1, 100, 1, seed=3)[0], RATE)
        audio.end_trial(4)
        audio.begin_trial(3)
        audio.write("mic", 3, last, RATE)
    assert audio.dropped_blocks == 0
    np.testing.assert_array_equal(_read(tmp_path / "audio" / "trial-0003.flac")[0], last)


def test_a_resumed_session_rerunning_a_trial_replaces_its_file(tmp_path):
    with TrialAudio(tmp_path) as audio:
        audio.write("mic", 4, _blocks(1, 100, 1, seed=1)[0], RATE)
    rerun = _blocks(1, 60, 1, seed=2)[0]
    with TrialAudio(tmp_path) as audio:
        audio.write("mic", 4, rerun, RATE)
    np.testing.assert_array_equal(_read(tmp_path / "audio" / "trial-0004.flac")[0], rerun)


def test_mic_name_unfit_for_a_file_name_raises_at_open(tmp_path):
    with TrialAudio(tmp_path, primary_mic="room") as audio, \
            pytest.raises(AudioExportError, match="cannot be part of a file name"):
        audio.write("../door", 0, _blocks(1, 10, 1)[0], RATE)
    assert list(tmp_path.rglob("*.flac*")) == []


def test_unopenable_file_raises_audio_export_error(tmp_path):
    (tmp_path / "audio").write_text("not a folder")
    audio = TrialAudio(tmp_path)
    with pytest.raises(AudioExportError, match="cannot open"):
        audio.write("mic", 0, _blocks(1, 10, 1)[0], RATE)


def _messages(plan):
    """``(topic, trial, data)`` from ``[(mic, trial, frames, samplerate), ...]``."""
    out, first = [], {}
    for mic, trial, frames, rate in plan:
        start = first.get(mic, 0)
        first[mic] = start + len(frames)
        block = AudioBlock(frames=frames, adc_ns=start * 1000, first_frame=start)
        out.append((f"/audio/{mic}", trial, encode_audio(block, rate)))
    return out


def test_export_audio_from_messages_equals_the_direct_path(tmp_path):
    blocks = _blocks(9, 480, 4, seed=5)
    door = _blocks(4, 160, 1, seed=6)
    plan = [("array", None, blocks[0], 48000)]
    plan += [("array", 0, b, 48000) for b in blocks[1:4]]
    plan += [("door", 0, door[0], RATE), ("door", 0, door[1], RATE)]
    plan += [("array", None, blocks[4], 48000)]
    plan += [("array", 1, b, 48000) for b in blocks[5:]]
    plan += [("door", 1, d, RATE) for d in door[2:]]

    direct = tmp_path / "direct"
    with TrialAudio(direct) as audio:
        for mic, trial, frames, rate in plan:
            if trial is not None:
                audio.write(mic, trial, frames, rate)
    messages = _messages(plan) + [("/events", 1, b"{}")]
    paths = export_audio(tmp_path / "rebuilt", messages)

    names = sorted(p.name for p in paths)
    assert names == ["trial-0000-door.flac", "trial-0000.flac", "trial-0001-door.flac",
                     "trial-0001.flac"]
    assert sorted(p.name for p in (direct / "audio").iterdir()) == names
    for name in names:
        rebuilt, rate = _read(tmp_path / "rebuilt" / "audio" / name)
        expected, expected_rate = _read(direct / "audio" / name)
        assert rate == expected_rate
        np.testing.assert_array_equal(rebuilt, expected)
    np.testing.assert_array_equal(_read(tmp_path / "rebuilt" / "audio" / "trial-0001.flac")[0],
                                  np.concatenate(blocks[5:]))


def test_export_audio_keeps_the_last_attempt_of_a_trial_run_twice(tmp_path):
    first, other, last = _blocks(3, 100, 1, seed=7)
    messages = _messages([("mic", 2, first, RATE), ("mic", 3, other, RATE),
                          ("mic", 2, last, RATE)])
    paths = export_audio(tmp_path, messages)
    assert sorted(p.name for p in paths) == ["trial-0002.flac", "trial-0003.flac"]
    np.testing.assert_array_equal(_read(tmp_path / "audio" / "trial-0002.flac")[0], last)


def test_export_audio_reports_problems_after_writing_what_it_can(tmp_path):
    good = _blocks(2, 100, 1)
    messages = _messages([("mic", 0, good[0], RATE), ("mic", 0, good[1], RATE)])
    messages.insert(1, ("/audio/mic", 0, b"\x05\x00\x00\x00{bad}"))
    with pytest.raises(AudioExportError, match="does not decode") as caught:
        export_audio(tmp_path, messages)
    assert caught.value.paths == [tmp_path / "audio" / "trial-0000.flac"]
    np.testing.assert_array_equal(_read(caught.value.paths[0])[0], np.concatenate(good))


SPANS = [(0, 100, 200), (1, 300, 400), (2, 500, None)]


@pytest.mark.parametrize(("log_ns", "trial"), [
    (99, None),     # before the first span
    (100, 0),       # a span holds its start ...
    (199, 0),
    (200, None),    # ... but not its end
    (250, None),    # between spans
    (300, 1),
    (499, None),
    (500, 2),       # the open last span runs on
    (10**18, 2),
])
def test_trial_of(log_ns, trial):
    assert trial_of(log_ns, SPANS) == trial


def test_trial_of_an_open_span_that_is_not_last_runs_until_the_next_start():
    spans = [(0, 100, None), (1, 300, 400)]
    assert trial_of(299, spans) == 0
    assert trial_of(300, spans) == 1
    assert trial_of(5, []) is None
