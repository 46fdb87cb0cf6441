"""Cough events from window scores: one event per cough, even in a burst, with its onset and
offset; no event without a jump in level; the tail scored; the live stream agrees with the
file. The window scores are given here (a classifier's output), so every expectation follows
from the rule in ``audio/events.py`` and the test signal's construction."""

from __future__ import annotations

import numpy as np
import pytest

from aerosafe_daq.audio import events
from aerosafe_daq.audio.events import EventStream, find_events, window_starts

FS = 16000
WINDOW_S = 0.96


def burst(rng, seconds: float, level: float = 0.5, decay_s: float = 0.06) -> np.ndarray:
    t = np.arange(int(seconds * FS)) / FS
    return level * rng.standard_normal(len(t)) * np.exp(-t / decay_s)


def recording(onsets_s, seconds: float = 4.0, floor: float = 1e-3, seed: int = 0,
              length_s: float = 0.25, decay_s: float = 0.06):
    """Quiet room noise at ``floor`` rms and a noise burst at each onset."""
    rng = np.random.default_rng(seed)
    x = rng.normal(0.0, floor, int(seconds * FS))
    for t in onsets_s:
        b = burst(rng, length_s, decay_s=decay_s)
        lo = int(t * FS)
        x[lo:lo + len(b)] += b[:len(x) - lo]
    return x


def all_windows(x, score: float = 1.0, hop_s: float = 0.24):
    starts = window_starts(len(x), FS, hop_s)
    return np.full(len(starts), score), starts


def test_window_starts_cover_the_tail():
    # 2.0 s at a 0.24 s hop: starts 0, 0.24, ..., 1.92 (9 windows; the last ones padded)
    assert np.allclose(window_starts(2 * FS, FS, 0.24), np.arange(9) * 0.24)
    assert len(window_starts(100, FS, 0.24)) == 1  # a short file still gets one window


def test_a_burst_of_three_coughs_is_three_events_at_their_onsets():
    x = recording([0.50, 0.95, 1.60])
    scores, starts = all_windows(x)
    found = find_events(scores, starts, WINDOW_S, x, FS, 0.5)
    assert [round(e.t_s, 2) for e in found] == pytest.approx([0.50, 0.95, 1.60], abs=0.011)
    for e, nxt in zip(found, [0.95, 1.60, 4.0], strict=True):
        # the burst decays 1/e in 60 ms: 25 dB below its peak (or the floor) in 0.1-0.25 s
        assert e.t_s + 0.05 < e.end_s <= min(nxt, e.t_s + 0.26) + 1e-9
        assert e.confidence == 1.0


def test_no_event_without_a_jump_in_level():
    """A classifier that calls everything a cough still gives no event in digital silence,
    steady noise, or hum: nothing starts."""
    t = np.arange(5 * FS) / FS
    quiet = np.random.default_rng(1).normal(0, 0.05, len(t))
    for x in (np.zeros(5 * FS), quiet, 0.3 * np.sin(2 * np.pi * 50 * t) + quiet):
        scores, starts = all_windows(x)
        assert find_events(scores, starts, WINDOW_S, x, FS, 0.5) == []


def test_a_level_step_is_an_event_only_when_the_classifier_says_cough():
    x = np.random.default_rng(2).normal(0, 0.01, 5 * FS)
    x[2 * FS:] *= 10  # +20 dB
    scores, starts = all_windows(x, score=0.2)
    assert find_events(scores, starts, WINDOW_S, x, FS, 0.5) == []
    scores, starts = all_windows(x, score=0.9)
    found = find_events(scores, starts, WINDOW_S, x, FS, 0.5)
    assert len(found) == 1 and found[0].t_s == pytest.approx(2.0, abs=0.011)


def test_only_windows_that_hold_the_cough_vouch_for_it():
    """The windows that hold [onset, onset + 0.2 s] decide; a hot window elsewhere does not."""
    x = recording([2.0], seconds=5.0)
    scores, starts = all_windows(x, score=0.1)
    holds = (starts <= 2.0) & (starts + WINDOW_S >= 2.2)
    scores[~holds & (starts > 3.0)] = 0.99  # hot, but after the cough
    found = [e for e in find_events(scores, starts, WINDOW_S, x, FS, 0.5) if e.t_s < 3.0]
    assert found == []
    scores[np.flatnonzero(holds)[0]] = 0.8
    found = [e for e in find_events(scores, starts, WINDOW_S, x, FS, 0.5) if e.t_s < 3.0]
    assert len(found) == 1 and found[0].confidence == 0.8


def test_a_cough_at_the_very_end_is_scored():
    x = recording([3.7], seconds=4.0)
    scores, starts = all_windows(x)
    scores[starts + WINDOW_S < 3.75] = 0.0  # only the padded tail windows hold it
    found = find_events(scores, starts, WINDOW_S, x, FS, 0.5)
    assert len(found) == 1 and found[0].t_s == pytest.approx(3.7, abs=0.011)


def test_a_cough_buried_in_noise_is_one_event_at_its_rise():
    """At about 0 dB SNR the rise is under the onset rule's 8 dB; the run of hot windows
    still gives one event, at the largest rise."""
    rng = np.random.default_rng(3)
    x = rng.normal(0, 0.05, 4 * FS)
    b = burst(rng, 0.25, level=0.1, decay_s=0.1)
    x[int(1.5 * FS):int(1.5 * FS) + len(b)] += b
    scores, starts = all_windows(x, score=0.0)
    scores[(starts <= 1.5) & (starts + WINDOW_S >= 1.7)] = 0.9
    found = find_events(scores, starts, WINDOW_S, x, FS, 0.5)
    assert len(found) == 1 and found[0].t_s == pytest.approx(1.5, abs=0.03)


def test_an_onset_is_the_first_frame_of_a_jump():
    level = np.full(100, -60.0)
    level[40:] = -20.0
    level[41] = -10.0  # the jump continues one frame: still one onset
    assert events.onsets(level).tolist() == [40]


@pytest.mark.parametrize("block_s, decay_s", [(0.24, 0.06), (0.1, 0.06), (0.1, 0.2)])
def test_the_stream_gives_each_event_once_and_as_the_file_does(block_s, decay_s):
    """Also with long reverberant tails, which the stream's 4 s buffer cuts through."""
    x = recording([0.50, 1.45, 2.40, 5.1, 9.3], seconds=12.0, length_s=1.2, decay_s=decay_s)
    scores, starts = all_windows(x)
    whole = find_events(scores, starts, WINDOW_S, x, FS, 0.5)
    stream = EventStream(FS, WINDOW_S, 0.5, keep_s=4.0)
    got, fed = [], 0
    for i, start in enumerate(starts):  # audio arrives ahead of the window it completes
        while fed < min(len(x), int(start * FS) + int(WINDOW_S * FS)):
            step = int(block_s * FS)
            stream.add_audio(x[fed:fed + step])
            fed += step
        got += stream.add_score(start, scores[i])
    got += stream.ready(final=True)
    assert [round(e.t_s, 2) for e in got] == [round(e.t_s, 2) for e in whole]


def test_a_reverberant_tail_is_not_a_new_cough_but_a_bouts_next_cough_is():
    """Flickers in a cough's decaying tail (10 ms frames of noise vary by several dB) give no
    onset; the next cough of a bout, 2 dB quieter, does."""
    rng = np.random.default_rng(4)
    x = rng.normal(0, 0.002, 3 * FS)
    t = np.arange(int(1.2 * FS)) / FS
    tail = rng.standard_normal(len(t)) * 0.4 * np.exp(-t / 0.15)  # 1/e in 150 ms
    x[FS // 2:FS // 2 + len(tail)] += tail
    assert (events.onsets(events.level_db(x, FS)) * events.FRAME_S).tolist() == [0.5]
    second = rng.standard_normal(len(t)) * 0.32 * np.exp(-t / 0.15)  # -2 dB, 0.45 s later
    lo = FS // 2 + int(0.45 * FS)
    x[lo:lo + len(second)] += second[:len(x) - lo]
    found = events.onsets(events.level_db(x, FS)) * events.FRAME_S
    assert found.tolist() == pytest.approx([0.5, 0.95])


def test_sound_coming_back_after_a_dropout_is_not_an_onset():
    """Steady room noise with 50 ms dropouts of digital silence: each time the noise comes
    back the level jumps 40 dB, but only back to the room's floor, not 10 dB over it."""
    rng = np.random.default_rng(5)
    x = rng.normal(0, 1e-3, 4 * FS)
    for at in (1.0, 2.5):
        x[int(at * FS):int((at + 0.05) * FS)] = 0.0
    assert events.onsets(events.level_db(x, FS)).tolist() == []
    x[int(3.2 * FS):int(3.2 * FS) + 480] = rng.normal(0, 1e-2, 480)  # +20 dB: a real start
    assert (events.onsets(events.level_db(x, FS)) * events.FRAME_S).tolist() == [3.2]
