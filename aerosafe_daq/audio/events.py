"""From window scores to cough events with times: one event per cough, even in a burst.

A classifier scores overlapping 0.96 s windows (a hop of :data:`DEFAULT_HOP_S`); that says
*there is coughing here*, not *where each cough starts*. Each cough starts with an explosive
phase, a jump of the sound level within a few tens of milliseconds, so the times come from the
level itself:

1. :func:`level_db`: the level of every 10 ms frame, dB re full scale (digital silence sits at
   the floor, -120 dB);
2. :func:`onsets`: frames where the level rose at least ``rise_db`` above the *loudest* of
   the previous 40 ms (a sound that starts, not a flicker in the reverberant tail of the last
   one), to at least ``above_floor_db`` over the recording's local floor (the 20th percentile
   over +-1.5 s), at least 0.15 s after the previous onset (a jump's first frame);
3. :func:`find_events`: an onset is a cough when a window that holds the onset and the
   0.2 s after it scored at least ``threshold``; the event's ``confidence`` is the highest
   such score, ``end_s`` where the level falls back (25 dB under the event's peak, within
   6 dB of the floor, or the next onset; at most 1 s). A run of windows above threshold
   with no such event in its span (a cough buried in loud noise) still gives one event, at
   the run's largest rise, if that rise is at least ``weak_rise_db``; steady sound never
   does.

Live, :class:`EventStream` applies the same rule to the stream, each event final once every
window that could move it has been scored (about one window after the cough's onset). A weak
event (a hot run's largest rise) is the exception: the stream cannot wait for the run to end,
so it gives the largest rise so far, with the run's best score so far, once a window past it
has been scored; a larger rise later in the same run then gives a second event where the whole
file gives one.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np

DEFAULT_HOP_S = 0.24
FRAME_S = 0.01
FLOOR_DB = -120.0
HOLD_S = 0.2  # the part of a cough a window must hold to vouch for it
TRIM_GUARD_S = 2.0  # the local floor looks 1.5 s around, a jump 0.4 s back


@dataclass(frozen=True)
class Detection:
    """One cough: onset ``t_s`` and offset ``end_s`` (seconds from the start), the cough
    probability and the estimated cell (``None`` until localization fills it)."""

    t_s: float
    confidence: float
    cell: tuple[int, int] | None = None
    end_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return event_dict(self)


def event_dict(event: Any) -> dict[str, Any]:
    """A cough event's JSON: ``{"t_s", "end_s", "confidence", "cell"}``, times to the ms."""
    return {"t_s": round(event.t_s, 3),
            "end_s": None if event.end_s is None else round(event.end_s, 3),
            "confidence": round(event.confidence, 4),
            "cell": list(event.cell) if event.cell is not None else None}


@dataclass(frozen=True)
class EventRule:
    """The onset and offset rule's parameters (see the module docstring)."""

    rise_db: float = 8.0
    weak_rise_db: float = 3.0
    above_floor_db: float = 10.0
    min_gap_s: float = 0.15
    max_length_s: float = 1.0
    fall_db: float = 25.0


def level_db(x: np.ndarray, rate: int, frame_s: float = FRAME_S) -> np.ndarray:
    """RMS level of each ``frame_s`` frame in dB re full scale, floored at -120 dB."""
    n = int(round(frame_s * rate))
    k = len(x) // n
    if k == 0:
        return np.zeros(0)
    power = np.mean(np.square(np.asarray(x[:k * n], np.float64)).reshape(k, n), axis=1)
    return np.maximum(10 * np.log10(power + 1e-30), FLOOR_DB)


def _local_floor(level: np.ndarray, half_frames: int = 150) -> np.ndarray:
    """The 20th percentile of the level over +-``half_frames`` (a strided estimate)."""
    if len(level) == 0:
        return level
    step = 10
    centres = np.arange(0, len(level), step)
    est = np.array([np.percentile(level[max(0, c - half_frames):c + half_frames + 1], 20)
                    for c in centres])
    return np.interp(np.arange(len(level)), centres, est)


def rises(level: np.ndarray, look: int = 4) -> np.ndarray:
    """How far each frame's level is above its minimum over the previous ``look`` frames."""
    out = np.zeros(len(level))
    for k in range(1, look + 1):
        out[k:] = np.maximum(out[k:], level[k:] - level[:-k])
    return out


def jumps(level: np.ndarray, look: int = 4) -> np.ndarray:
    """How far each frame's level is above the *loudest* of the previous ``look`` frames: a
    sound that starts, not a fluctuation of one that is going on."""
    out = np.full(len(level), np.inf)
    for k in range(1, look + 1):
        out[k:] = np.minimum(out[k:], level[k:] - level[:-k])
    out[:1] = 0.0
    return np.where(np.isfinite(out), out, level - FLOOR_DB)


def onsets(level: np.ndarray, rule: EventRule = EventRule(), frame_s: float = FRAME_S,
           floor: np.ndarray | None = None) -> np.ndarray:
    """Frame indices of the onsets in a level track (see the module docstring); ``floor``:
    its local floor, when the caller has it already."""
    if len(level) < 2:
        return np.zeros(0, int)
    jump = jumps(level)
    floor = _local_floor(level) if floor is None else floor
    cand = np.flatnonzero((jump >= rule.rise_db) & (level >= floor + rule.above_floor_db))
    gap = max(1, int(round(rule.min_gap_s / frame_s)))
    keep: list[int] = []
    for k in cand:  # one onset per jump: its first frame
        if not keep or k - keep[-1] >= gap:
            keep.append(int(k))
    return np.asarray(keep, int)


def _offset(level: np.ndarray, floor: np.ndarray, start: int, stop: int,
            rule: EventRule, frame_s: float) -> int:
    stop = min(stop, start + int(rule.max_length_s / frame_s), len(level))
    peak = level[start:stop].max() if stop > start else level[start]
    for k in range(start + 1, stop):
        if level[k] < peak - rule.fall_db or level[k] < floor[k] + 6.0:
            return k
    return stop


def find_events(scores: np.ndarray, starts_s: np.ndarray, window_s: float, x: np.ndarray,
                rate: int, threshold: float, rule: EventRule = EventRule()
                ) -> list[Detection]:
    """Cough events of audio ``x`` whose windows starting at ``starts_s`` (each
    ``window_s`` long) scored ``scores``; see the module docstring."""
    scores, starts_s = np.asarray(scores, float), np.asarray(starts_s, float)
    level = level_db(x, rate)
    if len(level) == 0 or len(scores) == 0:
        return []
    floor = _local_floor(level)
    found = onsets(level, rule, floor=floor)
    times = found * FRAME_S
    events: list[Detection] = []
    for i, (k, t) in enumerate(zip(found, times, strict=True)):
        hold = min(HOLD_S, max(FRAME_S, len(level) * FRAME_S - t))
        inside = (starts_s <= t + 1e-9) & (starts_s + window_s >= t + hold - 1e-9)
        if not inside.any():
            inside = (starts_s <= t) & (starts_s + window_s > t)
        if not inside.any():
            continue
        best = float(scores[inside].max())
        if best < threshold:
            continue
        nxt = int(found[i + 1]) if i + 1 < len(found) else len(level)
        end = _offset(level, floor, int(k), nxt, rule, FRAME_S)
        events.append(Detection(float(t), best, end_s=end * FRAME_S))
    # runs of windows above threshold with no onset event in them: one event at the largest rise
    hot = scores >= threshold
    rise = rises(level)
    i = 0
    while i < len(scores):
        if not hot[i]:
            i += 1
            continue
        j = i
        while j + 1 < len(scores) and hot[j + 1]:
            j += 1
        lo = int(round(starts_s[i] / FRAME_S))
        hi = min(len(level), int(round((starts_s[j] + window_s) / FRAME_S)))
        covered = any(starts_s[i] <= e.t_s <= starts_s[j] + window_s for e in events)
        if hi > lo and not covered:
            k = lo + int(np.argmax(rise[lo:hi]))
            if rise[k] >= rule.weak_rise_db and level[k] >= floor[k] + rule.weak_rise_db:
                end = _offset(level, floor, k, hi, rule, FRAME_S)
                events.append(Detection(k * FRAME_S, float(scores[i:j + 1].max()),
                                        end_s=end * FRAME_S))
        i = j + 1
    return sorted(events, key=lambda e: e.t_s)


def window_starts(n_samples: int, rate: int, hop_s: float) -> np.ndarray:
    """Window starts (s) that cover a recording to its end: ``0, hop, ...`` while a window
    still starts inside the recording (the last windows are zero-padded)."""
    duration = n_samples / rate
    count = max(1, int(np.ceil(duration / hop_s - 1e-9)))
    return np.arange(count) * hop_s


class EventStream:
    """:func:`find_events` over a live stream: feed windows' scores and the audio as it
    comes; :meth:`ready` returns each event once, when every window holding its onset has
    been scored (the newest window starts after the onset). The stream keeps the last
    ``keep_s`` seconds (at least about 5 s)."""

    def __init__(self, rate: int, window_s: float, threshold: float, *,
                 rule: EventRule = EventRule(), keep_s: float = 8.0):
        self.rate, self.window_s, self.threshold, self.rule = rate, window_s, threshold, rule
        # an event is final a window after its onset, the audio runs a window ahead of the
        # scores, and the oldest TRIM_GUARD_S are not trusted: keep at least all of that
        self.keep = int(max(keep_s, TRIM_GUARD_S + 2 * window_s + 1.0) * rate)
        self.audio = np.zeros(0)
        self.origin_s = 0.0  # time of self.audio[0]
        self.starts: list[float] = []
        self.scores: list[float] = []
        self.last_emitted_s = -np.inf

    def add_audio(self, x: np.ndarray) -> None:
        self.audio = np.concatenate([self.audio, np.asarray(x, np.float64)])
        drop = len(self.audio) - self.keep
        if drop > 0:
            drop -= drop % int(round(FRAME_S * self.rate))  # keep frames aligned
            self.audio = self.audio[drop:]
            self.origin_s += drop / self.rate
            while self.starts and self.starts[0] < self.origin_s:
                self.starts.pop(0)
                self.scores.pop(0)

    def add_score(self, start_s: float, score: float) -> list[Detection]:
        """Record the score of the window starting at ``start_s``; the events now final."""
        self.starts.append(float(start_s))
        self.scores.append(float(score))
        return self.ready()

    def ready(self, final: bool = False) -> list[Detection]:
        if not self.scores or max(self.scores) < self.threshold:
            return []  # no window vouches for anything: no event can come of the buffer
        starts = np.asarray(self.starts) - self.origin_s
        found = find_events(np.asarray(self.scores), starts, self.window_s, self.audio,
                            self.rate, self.threshold, self.rule)
        horizon = np.inf if final else self.starts[-1] - self.window_s
        # once the oldest audio is dropped, the first seconds of the buffer lack the context
        # the rule looks at (the level before a jump, the floor around it): events there were
        # final, and emitted, long before
        trusted = self.origin_s + (TRIM_GUARD_S if self.origin_s > 0 else 0.0)
        out = []
        for e in found:
            t = e.t_s + self.origin_s
            if t <= self.last_emitted_s + self.rule.min_gap_s / 2 or t > horizon \
                    or t < trusted:
                continue
            out.append(replace(e, t_s=t, end_s=None if e.end_s is None
                               else e.end_s + self.origin_s))
            self.last_emitted_s = t
        return out
