"""The cough event rule of ``audio/events.py``, pinned to the frame on signals whose levels are
known by construction: a 1 kHz sine at 16 kHz has exactly 10 periods in a 10 ms frame, so a
frame of amplitude ``a`` has the level 20*log10(a) - 3.01 dBFS (a full-scale sine is -3.01),
and a sine whose amplitude changes only at frame edges gives each frame the level asked for.
The window scores are constructed, so which window vouches for which onset is known too."""

from __future__ import annotations

import numpy as np
import pytest

from aerosafe_daq.audio import events
from aerosafe_daq.audio.events import Detection, EventRule, EventStream, find_events

FS = 16000
FRAME = 160  # samples in a 10 ms frame
WINDOW_S = 0.96
HOP_S = 0.24
SILENCE = None  # a frame of digital silence: the -120 dB floor


def tone(levels_db) -> np.ndarray:
    """A 1 kHz sine whose 10 ms frame ``i`` has the level ``levels_db[i]`` dBFS (None: zeros)."""
    amp = np.array([0.0 if v is None else 10 ** ((v + 10 * np.log10(2)) / 20) for v in levels_db])
    t = np.arange(len(amp) * FRAME) / FS
    return np.repeat(amp, FRAME) * np.sin(2 * np.pi * 1000 * t)


def levels(seconds: float, background, *spans) -> list:
    """Frame levels: ``background`` dBFS, then each ``(from_s, to_s, level)`` painted over it."""
    out = [background] * int(round(seconds * 100))
    for lo, hi, v in spans:
        for k in range(int(round(lo * 100)), int(round(hi * 100))):
            out[k] = v
    return out


def windows(seconds: float, score: float = 1.0, hop_s: float = HOP_S):
    starts = events.window_starts(int(seconds * FS), FS, hop_s)
    return np.full(len(starts), score), starts


def times(found) -> list[float]:
    return [round(e.t_s, 3) for e in found]


def test_a_tone_frame_has_its_level_in_dbfs():
    # full scale: -3.01 dBFS; amplitude 0.1: 20*log10(0.1) - 3.01 = -23.01; zeros: the floor
    t = np.arange(3 * FRAME) / FS
    x = np.sin(2 * np.pi * 1000 * t) * np.repeat([1.0, 0.1, 0.0], FRAME)
    assert events.level_db(x, FS) == pytest.approx([-3.0103, -23.0103, -120.0], abs=1e-3)


def test_an_event_is_written_with_times_to_the_ms_and_confidence_to_4_places():
    e = Detection(t_s=1.23456, confidence=0.987654, cell=(2, 3), end_s=1.56789)
    assert e.to_dict() == {"t_s": 1.235, "end_s": 1.568, "confidence": 0.9877, "cell": [2, 3]}
    assert Detection(t_s=0.5, confidence=0.5).to_dict() == {
        "t_s": 0.5, "end_s": None, "confidence": 0.5, "cell": None}


def test_an_onset_can_be_the_second_frame_but_never_the_first():
    """The first frame has nothing before it to rise over, whatever the rule's rise; the
    second rises over the first. Room tone at -80 dB (the floor), a burst to -30 from frame 1:
    an onset at frame 1; a recording that starts in the burst: no onset."""
    level = np.full(300, -80.0)
    level[1:6] = -30.0
    assert events.onsets(level).tolist() == [1]
    assert events.onsets(level[1:], EventRule(rise_db=1.0)).tolist() == []


def test_onsets_of_short_level_tracks():
    # two frames: the floor (20th percentile) of -80 and -30 is -70, and -30 jumped 50 dB
    assert events.onsets(np.array([-80.0, -30.0])).tolist() == [1]
    for level in (np.zeros(0), np.array([-30.0])):  # one frame or none: nothing can rise
        assert events.onsets(level).tolist() == []
    x = tone([-30.0])  # 10 ms of audio, however loud, is no event
    assert find_events([1.0], [0.0], WINDOW_S, x, FS, 0.5) == []


def test_onsets_index_the_level_even_when_there_are_none():
    level = np.full(300, -60.0)
    assert level[events.onsets(level)].tolist() == []
    level[100:105] = -30.0
    assert level[events.onsets(level)].tolist() == [-30.0]


def test_onsets_closer_than_the_minimum_gap_are_one_event():
    """Two 50 ms bursts 30 dB over room tone: 0.15 s apart they are two events (each one ends
    where its burst does, 50 ms on, the level back within 6 dB of the floor); 0.14 s apart the
    second is under the 0.15 s gap and is no new onset; a rule with a 0.3 s gap merges even
    0.15 s."""
    def bursts(second_s):
        return tone(levels(4.0, -60, (1.0, 1.05, -30), (second_s, second_s + 0.05, -30)))
    x = bursts(1.15)
    scores, starts = windows(4.0)
    found = find_events(scores, starts, WINDOW_S, x, FS, 0.5)
    assert times(found) == [1.0, 1.15]
    assert [e.end_s for e in found] == pytest.approx([1.05, 1.20])
    assert times(find_events(scores, starts, WINDOW_S, bursts(1.14), FS, 0.5)) == [1.0]
    merged = find_events(scores, starts, WINDOW_S, x, FS, 0.5, EventRule(min_gap_s=0.3))
    assert times(merged) == [1.0]


def test_an_event_lasts_at_most_the_maximum_length():
    """A tone at -23 dBFS from 1.0 s to 3.0 s over digital silence: it never falls back (a
    third of +-1.5 s around 2.0 s is still silence, so the floor stays at -120), so the event
    ends at the 1 s cap, 2.0 s; a rule with no length ends it at its onset."""
    x = tone(levels(5.0, SILENCE, (1.0, 3.0, -23.0)))
    scores, starts = windows(5.0)
    found = find_events(scores, starts, WINDOW_S, x, FS, 0.5)
    assert [(e.t_s, e.end_s) for e in found] == [pytest.approx((1.0, 2.0))]
    found = find_events(scores, starts, WINDOW_S, x, FS, 0.5, EventRule(max_length_s=0.0))
    assert [(e.t_s, e.end_s) for e in found] == [pytest.approx((1.0, 1.0))]


def test_an_event_ends_within_6_db_of_the_floor():
    """Room tone at -60 dBFS; a cough to -35 for 0.1 s, then a tail at -53.5 (6.5 dB over the
    floor, 18.5 under the peak: not yet fallen back) for 0.2 s: it ends at 1.8 s, where the
    level is back at the floor."""
    x = tone(levels(4.0, -60, (1.5, 1.6, -35), (1.6, 1.8, -53.5)))
    scores, starts = windows(4.0)
    found = find_events(scores, starts, WINDOW_S, x, FS, 0.5)
    assert [(e.t_s, e.end_s) for e in found] == [pytest.approx((1.5, 1.8))]


def test_an_event_ends_25_db_under_its_peak():
    """Room tone at -100 dBFS; a cough to -40 for 0.1 s, then -64 (24 dB under the peak) for
    0.2 s, then -66 (26 under) for 0.2 s: it ends at 1.8 s."""
    x = tone(levels(4.0, -100, (1.5, 1.6, -40), (1.6, 1.8, -64), (1.8, 2.0, -66)))
    scores, starts = windows(4.0)
    found = find_events(scores, starts, WINDOW_S, x, FS, 0.5)
    assert [(e.t_s, e.end_s) for e in found] == [pytest.approx((1.5, 1.8))]


def test_a_score_at_the_threshold_vouches_for_an_onset():
    """"At least threshold": three bursts, every window scored exactly 0.5 with a threshold of
    0.5, are three events at their onsets, with that confidence."""
    x = tone(levels(4.0, -60, (0.5, 0.6, -30), (1.0, 1.1, -30), (1.6, 1.7, -30)))
    scores, starts = windows(4.0, score=0.5)
    found = find_events(scores, starts, WINDOW_S, x, FS, 0.5)
    assert times(found) == [0.5, 1.0, 1.6]
    assert [e.confidence for e in found] == [0.5, 0.5, 0.5]


def test_a_window_vouches_only_for_an_onset_it_holds_with_the_next_200_ms():
    """Only the window [1.20, 2.16] s is hot. It holds the onset at 1.40 s and the 0.2 s after
    it: an event. It holds the onset at 2.05 s but not 2.05-2.25 s, and the windows that do
    (from 1.44, 1.68, 1.92 s) scored 0.1: no event there."""
    x = tone(levels(4.0, -70, (1.40, 1.45, -30), (2.05, 2.10, -30)))
    scores, starts = windows(4.0, score=0.1)
    scores[np.isclose(starts, 1.2)] = 0.9
    found = find_events(scores, starts, WINDOW_S, x, FS, 0.5)
    assert times(found) == [1.4]
    assert found[0].confidence == 0.9


def test_with_windows_that_do_not_overlap_the_window_an_onset_falls_in_vouches():
    """Windows back to back (hop = window = 0.96 s): an onset at 1.80 s, 0.12 s before its
    window [0.96, 1.92] ends, is held by no window with the 0.2 s after it; its own window
    (0.7) vouches, not the next one (0.95), so the confidence is 0.7."""
    x = tone(levels(3.84, -70, (1.80, 1.85, -30)))
    starts = np.arange(4) * 0.96
    scores = np.array([0.1, 0.7, 0.95, 0.1])
    found = find_events(scores, starts, 0.96, x, FS, 0.5)
    assert times(found) == [1.8]
    assert found[0].confidence == 0.7


def test_near_the_end_the_windows_that_hold_the_onset_to_the_end_vouch():
    """Windows every 0.1 s, the last [3.04, 4.00] ending with the 4 s recording (no padding).
    An onset at 3.85 s has only 0.15 s after it: the window that holds it to the end (0.7)
    vouches; the one from 2.94 s (0.95) holds the onset but not the 0.15 s after it."""
    x = tone(levels(4.0, -70, (3.85, 3.95, -30)))
    starts = 3.04 - 0.1 * np.arange(31)[::-1]
    scores = np.full(len(starts), 0.1)
    scores[-1], scores[-2] = 0.7, 0.95
    found = find_events(scores, starts, WINDOW_S, x, FS, 0.5)
    assert times(found) == [3.85]
    assert found[0].confidence == 0.7


def test_a_weak_rise_is_an_event_at_the_top_of_its_40_ms_rise():
    """A tone at -40 dBFS rises 1 dB a frame from 0.50 s to -36 at 0.53 s and holds there to
    0.7 s. No frame jumps 8 dB, so there is no onset; the first window is hot, and its largest
    rise over the previous 40 ms is 4 dB (-36 over -40) at 0.53 s, at least the 3 dB weak
    rise, and 4 dB over the floor (-40): one event at 0.53 s with the window's score."""
    x = tone(levels(4.0, -40, (0.50, 0.51, -39), (0.51, 0.52, -38), (0.52, 0.53, -37),
                    (0.53, 0.70, -36)))
    scores, starts = windows(4.0, score=0.1)
    scores[0] = 0.8
    found = find_events(scores, starts, WINDOW_S, x, FS, 0.5)
    assert times(found) == [0.53]
    assert found[0].confidence == 0.8


def test_a_weak_rise_of_exactly_the_weak_rise_over_the_floor_counts():
    """A step from digital silence (-120 dB, the floor) to a constant level L under the 8 dB
    of an onset, with ``weak_rise_db`` set to exactly L + 120: "at least" holds, one event."""
    c = 10 ** (-115 / 20)
    step = events.level_db(np.full(FRAME, c), FS)[0] + 120.0  # about 5 dB
    x = np.zeros(4 * FS)
    x[2 * FS:int(2.1 * FS)] = c
    scores, starts = windows(4.0)
    found = find_events(scores, starts, WINDOW_S, x, FS, 0.5, EventRule(weak_rise_db=step))
    assert times(found) == [2.0]


def test_an_event_at_the_end_of_a_hot_run_accounts_for_the_run():
    """Windows of 1 s every 0.25 s; hot: [0.5, 1.5] and [1.0, 2.0]. A burst at 1.5 s, held by
    [1.0, 2.0], is an event, exactly at the end of the first run's span, so that run gives no
    second, weak event (for the 4 dB ramp to 0.93 s in it)."""
    x = tone(levels(4.0, -60, (0.90, 0.91, -59), (0.91, 0.92, -58), (0.92, 0.93, -57),
                    (0.93, 1.10, -56), (1.5, 1.55, -30)))
    starts = np.arange(13) * 0.25
    scores = np.full(len(starts), 0.1)
    scores[[2, 4]] = 0.9
    found = find_events(scores, starts, 1.0, x, FS, 0.5)
    assert times(found) == [1.5]


def test_a_hot_window_that_starts_where_the_audio_ends_gives_nothing():
    x = tone(levels(2.0, -60))
    starts = np.array([0.0, 0.5, 1.0, 1.5, 2.0])
    scores = np.array([0.1, 0.1, 0.1, 0.1, 0.9])
    assert find_events(scores, starts, WINDOW_S, x, FS, 0.5) == []


def test_the_floor_is_the_20th_percentile_of_the_level():
    """Room tone alternating -80 and -50 dBFS frames; a burst to -41 jumps 9 dB over the
    loudest of the previous 40 ms. With a quarter of the frames at -80, the 20th percentile is
    -80 and the burst is 39 dB over it: an onset. With a seventh, it is -50, and -41 is under
    the 10 dB over the floor an onset needs."""
    def room(period):
        lv = [-80 if k % period == period - 1 else -50 for k in range(400)]
        lv[200:205] = [-41] * 5
        return events.level_db(tone(lv), FS)
    assert events.onsets(room(4)).tolist() == [200]
    assert events.onsets(room(7)).tolist() == []


def test_the_floor_looks_1_5_s_either_way():
    """Room tone at -50 dBFS with single quiet frames at -80, and a burst to -41 at frame 300,
    9 dB over the loudest of the previous 40 ms. Over +-1.5 s (frames 150-450, 301 of them)
    the 20th percentile is the 61st lowest: with 60 quiet frames in there it is -50 (the burst
    is under the 10 dB over the floor), the quiet frames at +-1.51 s do not count; with 61 it
    is -80: an onset."""
    level = np.full(600, -50.0)
    quiet = [k for k in range(150, 451, 5) if k != 300]  # 60 frames, none in the last 40 ms
    level[quiet + [149, 451]] = -80.0
    level[300:305] = -41.0
    assert events.onsets(level).tolist() == []
    level[152] = -80.0
    assert events.onsets(level).tolist() == [300]


def test_the_floor_follows_the_room():
    """Room tone at -80 dBFS that is 30 dB louder from frame 300 on (itself a start, 30 dB over
    the quiet room). A burst 15 dB over the quiet room is an onset; one 9 dB over the loud room,
    2 s later, is not 10 dB over the floor there."""
    level = np.full(600, -80.0)
    level[300:] = -50.0
    level[100:105] = -65.0
    level[500:505] = -41.0
    assert events.onsets(level).tolist() == [100, 300]


@pytest.mark.parametrize("block_s, window_s, rule, expected", [
    (0.05, 0.96, EventRule(), [0.5, 0.8, 1.6, 3.3, 6.1, 6.4]),
    (0.24, 0.96, EventRule(min_gap_s=0.35), [0.5, 1.6, 3.3, 6.1]),  # 0.8 and 6.4: too close
    (0.37, 2.0, EventRule(), [0.5, 0.8, 1.6, 3.3, 6.1, 6.4])])
def test_the_stream_in_blocks_gives_the_events_of_the_whole(block_s, window_s, rule, expected):
    """Bursts 30 dB over room tone at known onsets with known gaps, every window above
    threshold (scores drawn from 0.5-1), fed to the stream (4 s asked for) in blocks with each
    window's score once its audio is in: the same onsets, ends and confidences as the whole
    recording, with a custom rule and with 2 s windows too."""
    onsets_s = [0.5, 0.8, 1.6, 3.3, 6.1, 6.4]
    x = tone(levels(9.0, -60, *[(t, t + 0.1, -30) for t in onsets_s]))
    starts = events.window_starts(len(x), FS, HOP_S)
    scores = np.random.default_rng(7).uniform(0.5, 1.0, len(starts))
    whole = find_events(scores, starts, window_s, x, FS, 0.5, rule)
    assert times(whole) == expected
    stream = EventStream(FS, window_s, 0.5, rule=rule, keep_s=4.0)
    got, fed, step = [], 0, int(block_s * FS)
    for start, score in zip(starts, scores, strict=True):
        while fed < min(len(x), int(round((start + window_s) * FS))):
            stream.add_audio(x[fed:fed + step])
            fed += step
        got += stream.add_score(start, score)
    got += stream.ready(final=True)
    assert [(round(e.t_s, 3), round(e.end_s, 3), e.confidence) for e in got] == \
        [(round(e.t_s, 3), round(e.end_s, 3), e.confidence) for e in whole]


def test_the_stream_frames_the_audio_as_the_file_does():
    """A burst whose first sample is the last one of frame 199: that frame holds it (1/160 of
    0.25, 32 dB over the -60 dBFS room), so the onset is 1.99 s, in the file and the stream."""
    x = tone(levels(5.0, -60))
    x[2 * FS - 1:2 * FS + 799] += 0.5
    scores, starts = windows(5.0)
    assert times(find_events(scores, starts, WINDOW_S, x, FS, 0.5)) == [1.99]
    stream = EventStream(FS, WINDOW_S, 0.5)
    got = []
    for start, score in zip(starts, scores, strict=True):
        stream.add_audio(x[int(round(start * FS)):int(round((start + HOP_S) * FS))])
        got += stream.add_score(start, score)
    got += stream.ready(final=True)
    assert times(got) == [1.99]


def test_a_stream_with_no_window_scored_has_no_events():
    stream = EventStream(FS, WINDOW_S, 0.5)
    stream.add_audio(tone(levels(0.5, -60, (0.2, 0.3, -30))))
    assert stream.ready() == [] and stream.ready(final=True) == []


def test_the_stream_gives_a_weak_event_with_its_runs_score():
    """A steady -40 dBFS tone (no onset anywhere) with a 4 dB weak rise to 6.03 s; the first
    window scored 1.0, the second 0.1, all later ones 0.6: the file has one event, at 6.03 s,
    with its run's 0.6 (the 1.0 belongs to another run, which has no rise). The stream, keeping
    about 5 s, drops the early windows long before: the same event, the same confidence."""
    x = tone(levels(12.0, -40, (6.00, 6.01, -39), (6.01, 6.02, -38), (6.02, 6.03, -37),
                    (6.03, 6.20, -36)))
    scores, starts = windows(12.0, score=0.6)
    scores[:2] = [1.0, 0.1]
    whole = find_events(scores, starts, WINDOW_S, x, FS, 0.5)
    assert [(e.t_s, e.confidence) for e in whole] == [(pytest.approx(6.03), 0.6)]
    stream = EventStream(FS, WINDOW_S, 0.5, keep_s=4.0)
    got, fed = [], 0
    for start, score in zip(starts, scores, strict=True):
        while fed < min(len(x), int(round((start + WINDOW_S) * FS))):
            stream.add_audio(x[fed:fed + 1600])
            fed += 1600
        got += stream.add_score(start, score)
    got += stream.ready(final=True)
    assert [(e.t_s, e.confidence) for e in got] == [(pytest.approx(6.03), 0.6)]
