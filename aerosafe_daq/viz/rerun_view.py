"""A recorded session as one Rerun recording (``aerosafe view``): entities in :mod:`.rerun_scene`.

Bulk data (every PM sample, the sensor colours, the heat map, audio levels, the event log, the
actuator timelines, the poses) goes through ``send_columns``: one call per entity. Only the
few changes of the 3-D scene (layouts, the AC, coughs) are logged row by row.

PM comes from ``pm.parquet`` (the samples of each trial), events from ``events.parquet``,
poses and audio from ``recording.mcap``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from dataclasses import field as dataclass_field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from mcap.reader import make_reader

from ..datatypes import PM_FIELDS
from ..errors import AerosafeError
from ..recording import Session
from ..recording.export import MCAP_NAME
from . import rerun_scene as scene
from . import tracks


class ViewError(AerosafeError, ValueError):
    """The session cannot be shown as asked (no such trial, no samples)."""


@dataclass(frozen=True)
class Window:
    """The part of the session shown: all of it, or one trial's ``[start, end]`` (epoch ns);
    ``cough_ns`` is the trial's first cough, ``t = 0`` of its ``t`` timeline."""

    trial: int | None = None
    start_ns: int | None = None
    end_ns: int | None = None
    cough_ns: int | None = None

    def keep(self, times_ns: np.ndarray) -> np.ndarray:
        """Mask of the times inside the window."""
        mask = np.ones(len(times_ns), dtype=bool)
        if self.start_ns is not None:
            mask &= times_ns >= self.start_ns
        if self.end_ns is not None:
            mask &= times_ns <= self.end_ns
        return mask

    def holds(self, time_ns: int) -> bool:
        """Whether one time is inside the window."""
        return ((self.start_ns is None or time_ns >= self.start_ns)
                and (self.end_ns is None or time_ns <= self.end_ns))


@dataclass(frozen=True)
class ViewSummary:
    """What :func:`save_session` wrote: the file, its size, how long it took, rows per entity."""

    path: Path
    bytes: int
    seconds: float
    rows: dict[str, int]
    notes: list[str] = dataclass_field(default_factory=list)
    """What could not be shown and why (a damaged recording.mcap)."""


def save_session(session: Session, path: Path, *, trial: int | None = None) -> ViewSummary:
    """Write ``session`` (or one ``trial`` of it) to the ``.rrd`` at ``path``, with the default
    blueprint."""
    rr = scene.rerun()
    began = time.perf_counter()
    testbed = tracks.session_testbed(session.meta)
    window = window_of(session, trial)
    pm, events = shown(session, window)
    summary, problem = _recording(session)  # the file's summary, read once
    mics = _mics(summary)
    recording_id = session.id if trial is None else f"{session.id}-trial-{trial}"
    rec = rr.RecordingStream(scene.APP_ID, recording_id=recording_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    times = tracks.time_ns(pm["time"]) - (window.cough_ns or 0)
    rec.save(path, default_blueprint=scene.blueprint(
        testbed, [s.id for s in testbed.sensors], mics=mics,
        span_ns=(int(times.min()), int(times.max())),
        timeline=scene.TRIAL_TIMELINE if trial is not None else scene.TIMELINE))
    notes = [problem] if problem else []
    rows = build(rec, session, testbed, window, pm, events, mics, recording=problem is None,
                 notes=notes)
    rec.flush()
    rec.disconnect()
    return ViewSummary(path, path.stat().st_size, time.perf_counter() - began, rows, notes)


def window_of(session: Session, trial: int | None) -> Window:
    """The whole session, or the span of one of its trials (from the trials table)."""
    if trial is None:
        return Window()
    trials = session.trials
    row = trials[trials["trial"] == trial]
    if row.empty:
        have = ", ".join(str(t) for t in sorted(trials["trial"])) or "none"
        raise ViewError(f"{session.path}: no trial {trial} (trials: {have})")
    r = row.iloc[0]

    def ns(value: Any) -> int | None:
        return None if pd.isna(value) else int(pd.Timestamp(value).value)

    return Window(trial, ns(r["start"]), ns(r["end"]), ns(r["cough_time"]))


def shown(session: Session, window: Window) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The PM samples and the events inside ``window``: for one trial, its own samples and
    events, and the session's own events (no trial) meanwhile."""
    pm, events = session.pm, session.events
    if window.trial is not None:
        pm = pm[pm["trial"] == window.trial]
        mine = (events["trial"] == window.trial) | events["trial"].isna()
        events = events[mine.to_numpy() & window.keep(tracks.time_ns(events["time"]))]
    if pm.empty:
        raise ViewError(f"{session.path}: no PM samples to show"
                        + (f" in trial {window.trial}" if window.trial is not None else ""))
    return pm, events


def _mics(summary: Any) -> list[str]:
    channels = summary.channels.values() if summary is not None else []
    return sorted(c.topic.removeprefix("/audio/") for c in channels
                  if c.topic.startswith("/audio/"))


def _recording(session: Session) -> tuple[Any, str | None]:
    """The recording's summary (None for none or a torn file) and why it cannot be read."""
    path = session.path / MCAP_NAME
    if not path.is_file():
        return None, None
    try:
        with open(path, "rb") as f:
            return make_reader(f).get_summary(), None
    except Exception as exc:  # noqa: BLE001 - any damage: empty, torn, bit-flipped, not MCAP
        return None, (f"{path}: cannot be read ({type(exc).__name__}), so the rovers' poses "
                      f"and the audio are left out; `aerosafe recover {session.path}` may "
                      "salvage them")


def build(rec: Any, session: Session, testbed: Any, window: Window, pm: pd.DataFrame,
          events: pd.DataFrame, mics: list[str], *, recording: bool = True,
          notes: list[str] | None = None) -> dict[str, int]:
    """Log ``pm`` and ``events`` (as :func:`shown` gives them), the poses and audio levels
    inside ``window`` and the static room into ``rec``; the rows sent per entity."""
    sensor_ids = [s.id for s in testbed.sensors]
    rec.set_log_time_enabled(False)  # only our own timelines
    rec.set_log_tick_enabled(False)
    scene.log_static(rec, testbed, sensor_ids, mics=mics)
    sender = _Sender(rec, window)
    start = window.start_ns if window.start_ns is not None else _first_ns(pm, events)
    _pm(sender, pm, sensor_ids, testbed, start)
    _events(sender, events, testbed)
    _recorded(sender, session, testbed, window, mics, start, recording=recording,
              notes=notes if notes is not None else [])
    return sender.rows


class _Sender:
    """``send_columns`` with the window's timelines: ``time``, and ``t`` for one trial."""

    def __init__(self, rec: Any, window: Window):
        self.rec, self.window = rec, window
        self.rr = scene.rerun()
        self.rows: dict[str, int] = {}

    def indexes(self, times_ns: np.ndarray) -> list[Any]:
        times_ns = np.asarray(times_ns, dtype=np.int64)
        out = [self.rr.TimeColumn(scene.TIMELINE, timestamp=times_ns.astype("datetime64[ns]"))]
        if self.window.cough_ns is not None:
            out.append(self.rr.TimeColumn(scene.TRIAL_TIMELINE,
                                          duration=(times_ns - self.window.cough_ns) / 1e9))
        return out

    def send(self, entity: str, times_ns: np.ndarray, columns: Any) -> None:
        if len(times_ns) == 0:
            return
        self.rec.send_columns(entity, indexes=self.indexes(times_ns), columns=columns)
        self.rows[entity] = self.rows.get(entity, 0) + len(times_ns)

    def at(self, time_ns: int) -> None:
        """Set the stream's own time, for the few things logged row by row."""
        self.rec.set_time(scene.TIMELINE, timestamp=np.datetime64(int(time_ns), "ns"))
        if self.window.cough_ns is not None:
            self.rec.set_time(scene.TRIAL_TIMELINE,
                              duration=(int(time_ns) - self.window.cough_ns) / 1e9)

    def log(self, entity: str, time_ns: int, archetype: Any) -> None:
        self.at(time_ns)
        self.rec.log(entity, archetype)
        self.rows[entity] = self.rows.get(entity, 0) + 1


def _pm(sender: _Sender, pm: pd.DataFrame, sensor_ids: list[str], testbed: Any,
        start_ns: int) -> None:
    """Every sample by field; each second, the sensors' colours and the heat map. Before the
    first sample the sensors are grey (no reading)."""
    rr = sender.rr
    pm = pm.sort_values("time", kind="stable")
    for sensor, rows in pm.groupby("sensor", sort=False):
        times = tracks.time_ns(rows["time"])
        for field, values in zip(PM_FIELDS, tracks.pm_values(rows).T, strict=True):
            sender.send(f"/pm/{sensor}/{field}", times, rr.Scalars.columns(scalars=values))
    times, table = tracks.per_second(pm, "pm2_5")
    grid = tracks.cell_grid(table, testbed)
    cells = grid.shape[1] * grid.shape[2]
    sender.send("/heatmap", times,
                rr.Image.columns(buffer=tracks.grid_image(grid).reshape(len(times), -1)))
    sender.send("/heatmap/values", times, [*rr.Points2D.columns(
        labels=tracks.grid_labels(grid).reshape(-1)).partition([cells] * len(times))])
    values = tracks.sensor_values(table, sensor_ids)
    if start_ns < times[0]:  # grey, no reading yet
        times = np.concatenate([[start_ns], times])
        values = np.concatenate([np.full((1, len(sensor_ids)), np.nan), values])
    sender.send("/world/sensors", times, [*rr.Points3D.columns(
        colors=tracks.pm_color(values).reshape(-1, 4),
        labels=tracks.value_labels(values, sensor_ids).reshape(-1))
        .partition([len(sensor_ids)] * len(times))])


def _events(sender: _Sender, events: pd.DataFrame, testbed: Any) -> None:
    rr = sender.rr
    if events.empty:
        return
    events = events.sort_values("time", kind="stable")
    times = tracks.time_ns(events["time"])
    lines = [tracks.event_line(r.source, r.kind, r.value, r.trial)
             for r in events.itertuples(index=False)]
    sender.send("/events", times, rr.TextLog.columns(text=[t for t, _ in lines],
                                                     level=[lv for _, lv in lines]))
    lanes: dict[str, tuple[list[int], list[str]]] = {}
    first = int(times[0])
    for relay in tracks.RELAY_SOURCES:  # relays are off until switched on
        lanes[relay] = ([first], ["off"])
    for t, r in zip(times, events.itertuples(index=False), strict=True):
        state = tracks.actuator_state(r.source, r.kind, r.value)
        if state is not None:
            lanes.setdefault(state[0], ([], []))[0].append(int(t))
            lanes[state[0]][1].append(state[1])
    for lane, (ts, states) in lanes.items():
        sender.send(f"/actuators/{lane}", np.array(ts), rr.StateChange.columns(state=states))
    _trial_lane(sender, events, times)
    _trial_scene(sender, events, times, testbed)


def _trial_lane(sender: _Sender, events: pd.DataFrame, times: np.ndarray) -> None:
    engine = (events["source"] == "engine").to_numpy()
    kinds = events["kind"].to_numpy()
    starts = engine & (kinds == "trial_start")
    ends = engine & (kinds == "trial_end")
    ts = np.concatenate([times[starts], times[ends]])
    states = ([f"trial {int(t)}" for t in events["trial"].to_numpy()[starts]]
              + ["between trials"] * int(ends.sum()))
    order = np.argsort(ts, kind="stable")
    sender.send("/trial", ts[order], sender.rr.StateChange.columns(
        state=[states[i] for i in order]))


def _trial_scene(sender: _Sender, events: pd.DataFrame, times: np.ndarray,
                 testbed: Any) -> None:
    """The room's changes through the session: layouts, the AC, the coughs."""
    follower = scene.EventScene(testbed)
    for t, r in zip(times, events.itertuples(index=False), strict=True):
        for entity, at, archetype in follower.changes(int(t), r.source, r.kind, r.value):
            sender.log(entity, at, archetype)


def _recorded(sender: _Sender, session: Session, testbed: Any, window: Window,
              mics: list[str], start_ns: int, *, recording: bool = True,
              notes: list[str]) -> None:
    """Poses and audio, from the MCAP in one pass; agents start at their home cells."""
    topics = [f"/pose/{agent}" for agent in scene.AGENT_COLORS] + [f"/audio/{m}" for m in mics]
    poses: dict[str, list[tuple[int, Any]]] = {a: [] for a in scene.AGENT_COLORS}
    levels: dict[str, tuple[list[int], list[float]]] = {m: ([], []) for m in mics}
    if recording and (session.path / MCAP_NAME).is_file():
        try:
            for message in session.messages(topics):
                kind, _, name = message.topic[1:].partition("/")
                if kind == "pose":
                    poses[name].append((message.log_time, message.data))
                elif window.holds(message.log_time):
                    levels[name][0].append(message.log_time)
                    levels[name][1].append(tracks.audio_level_db(message.data["frames"]))
        except Exception as exc:  # noqa: BLE001 - a damaged chunk: show what came before it
            notes.append(f"{session.path / MCAP_NAME}: damaged part way "
                         f"({type(exc).__name__}); poses and audio are shown up to the damage;"
                         f" `aerosafe recover {session.path}` may salvage more")
    for agent, history in poses.items():
        _poses(sender, testbed, agent, history, start_ns, window)
    for mic, (ts, db) in levels.items():
        sender.send(f"/audio/{mic}/level", np.array(ts),
                    sender.rr.Scalars.columns(scalars=np.array(db)))
    _detected_coughs(sender, session, window, mics, levels)


def _first_ns(pm: pd.DataFrame, events: pd.DataFrame) -> int:
    """When the session begins: its first sample or event."""
    first = tracks.time_ns(pm["time"]).min()
    return int(min(first, tracks.time_ns(events["time"]).min()) if not events.empty else first)


def _poses(sender: _Sender, testbed: Any, agent: str, history: list[tuple[int, Any]],
           start_ns: int, window: Window) -> None:
    """The agent's pose at the start (its last pose before, or its home), then each pose."""
    before = [p for t, p in history if t < start_ns]
    poses = [(t, p) for t, p in history if t >= start_ns and window.holds(t)]
    if before:
        poses.insert(0, (start_ns, before[-1]))
    elif (home := scene.home_pose(testbed, agent, start_ns)) is not None:
        poses.insert(0, (start_ns, home))
    if not poses:
        return
    times = np.array([t for t, _ in poses], dtype=np.int64)
    xyz = np.array([[p["pose"]["position"][k] for k in "xyz"] for _, p in poses])
    quat = np.array([[p["pose"]["orientation"][k] for k in "xyzw"] for _, p in poses])
    sender.send(f"/world/{agent}", times,
                sender.rr.Transform3D.columns(translation=xyz, quaternion=quat))


def _detected_coughs(sender: _Sender, session: Session, window: Window, mics: list[str],
                     levels: dict[str, tuple[list[int], list[float]]]) -> None:
    """Coughs a detector recorded (``cough_detected`` events), marked on the level plot."""
    if not mics:
        return
    events = session.events
    found = events[events["kind"] == "cough_detected"]
    times = tracks.time_ns(found["time"])
    times = times[window.keep(times)]
    if len(times) == 0:
        return
    mic = mics[0]
    level_t, level_db = levels.get(mic, ([], []))
    at = np.interp(times, np.array(level_t, dtype=float), np.array(level_db)) \
        if level_t else np.zeros(len(times))
    sender.send(f"/audio/{mic}/coughs", times, sender.rr.Scalars.columns(scalars=at))
