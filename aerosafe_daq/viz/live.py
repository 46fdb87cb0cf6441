"""The live view of ``aerosafe run --view``: the session's entities streamed as it is recorded.

A :class:`LiveView` is a :meth:`Recorder.subscribe <aerosafe_daq.recording.Recorder.subscribe>`
callback: it sees each message once it is in ``recording.mcap`` and logs the same entities as
``aerosafe view`` (:mod:`.rerun_scene`). PM samples and audio levels are buffered and sent as
columns every :data:`FLUSH_S` of wall time (and at the end), so a fast simulated run does not
wait for the viewer; events, poses and the scene are logged as they come. The engine knows
nothing of this: the CLI subscribes the view to the recorder.
"""

from __future__ import annotations

import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from ..datatypes import PM_FIELDS
from ..protocol.testbed import Testbed
from ..recording import Message
from . import rerun_scene as scene
from . import tracks

FLUSH_S = 0.25
"""Buffered samples go to the viewer at least this often (wall time)."""
LIVE_NAME = "live.rrd"
"""The live stream is also saved in the session folder under this name."""


class LiveView:
    """Streams one run to ``rec`` (a ``rerun.RecordingStream`` with its sinks set)."""

    def __init__(self, rec: Any, testbed: Testbed, *, mics: list[str], server: Any = None):
        self.rec, self.testbed, self.mics = rec, testbed, list(mics)
        self.server = server
        """The web viewer's process when we serve one: it ends with the view."""
        self.rr = scene.rerun()
        self.sensor_ids = [s.id for s in testbed.sensors]
        self._cells = {s.id: tuple(s.cell) for s in testbed.sensors}
        self._scene = scene.EventScene(testbed)
        self._columns: dict[str, tuple[list[int], list[float]]] = defaultdict(lambda: ([], []))
        self._second: int | None = None
        self._latest: dict[str, float] = {}
        self._flushed = time.monotonic()
        self._started = False
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        scene.log_static(rec, testbed, self.sensor_ids, mics=mics)

    def __call__(self, message: Message) -> None:
        kind, _, name = message.topic[1:].partition("/")
        if not self._started:
            self._start(message.log_time)
        if kind == "pm":
            self._pm(name, message.log_time, message.data)
        elif kind == "events":
            self._event(message.log_time, message.data)
        elif kind == "pose":
            self._pose(name, message.log_time, message.data)
        elif kind == "audio":
            self._columns[f"/audio/{name}/level"][0].append(message.log_time)
            self._columns[f"/audio/{name}/level"][1].append(
                tracks.audio_level_db(message.data["frames"]))
        if time.monotonic() - self._flushed >= FLUSH_S:
            self.flush()

    def _start(self, time_ns: int) -> None:
        self._started = True
        for relay in tracks.RELAY_SOURCES:
            self._log(f"/actuators/{relay}", time_ns, self.rr.StateChange(state="off"))
        for agent in scene.AGENT_COLORS:
            home = scene.home_pose(self.testbed, agent, time_ns)
            if home is not None:
                self._pose(agent, time_ns, home)

    def _log(self, entity: str, time_ns: int, archetype: Any) -> None:
        self.rec.set_time(scene.TIMELINE, timestamp=np.datetime64(int(time_ns), "ns"))
        self.rec.log(entity, archetype)

    def _pm(self, sensor: str, time_ns: int, data: dict[str, Any]) -> None:
        for field in PM_FIELDS:
            entity = f"/pm/{sensor}/{field}"
            self._columns[entity][0].append(time_ns)
            self._columns[entity][1].append(float(data[field]))
        second = time_ns - time_ns % 1_000_000_000
        if self._second is not None and second > self._second:
            self._room(self._second)  # the second just completed
        self._second = second
        self._latest[sensor] = float(data["pm2_5"])

    def _room(self, second_ns: int) -> None:
        """The sensors' colours and the heat map of the latest PM2.5 of each sensor."""
        values = np.array([self._latest.get(s, np.nan) for s in self.sensor_ids])
        self._log("/world/sensors", second_ns, self.rr.Points3D.from_fields(
            colors=tracks.pm_color(values),
            labels=list(tracks.value_labels(values, self.sensor_ids))))
        grid = np.full((self.testbed.grid.rows, self.testbed.grid.cols), np.nan)
        sums: dict[tuple[int, int], list[float]] = defaultdict(list)
        for sensor, value in zip(self.sensor_ids, values, strict=True):
            if np.isfinite(value):
                sums[self._cells[sensor]].append(value)
        for (row, col), cell in sums.items():
            grid[row, col] = float(np.mean(cell))
        self._log("/heatmap", second_ns, self.rr.Image.from_fields(
            buffer=tracks.grid_image(grid).tobytes()))
        self._log("/heatmap/values", second_ns, self.rr.Points2D.from_fields(
            labels=list(tracks.grid_labels(grid))))

    def _event(self, time_ns: int, body: dict[str, Any]) -> None:
        source, kind, value, trial = (body.get("source", ""), body.get("kind", ""),
                                      body.get("value"), body.get("trial"))
        text, level = tracks.event_line(source, kind, value, trial)
        self._log("/events", time_ns, self.rr.TextLog(text, level=level))
        state = tracks.actuator_state(source, kind, value)
        if state is not None:
            self._log(f"/actuators/{state[0]}", time_ns, self.rr.StateChange(state=state[1]))
        if source == "engine" and kind in ("trial_start", "trial_end"):
            label = f"trial {trial}" if kind == "trial_start" else "between trials"
            self._log("/trial", time_ns, self.rr.StateChange(state=label))
        if kind == "cough_detected" and self.mics:
            self._log(f"/audio/{self.mics[0]}/coughs", time_ns, self.rr.Scalars(0.0))
        for entity, at, archetype in self._scene.changes(time_ns, source, kind, value):
            self._log(entity, at, archetype)

    def _pose(self, agent: str, time_ns: int, data: dict[str, Any]) -> None:
        position = data["pose"]["position"]
        orientation = data["pose"]["orientation"]
        self._log(f"/world/{agent}", time_ns, self.rr.Transform3D(
            translation=[position[k] for k in "xyz"],
            quaternion=self.rr.Quaternion(xyzw=[orientation[k] for k in "xyzw"])))

    def flush(self) -> None:
        """Send every buffered sample now."""
        for entity, (times, values) in self._columns.items():
            if times:
                self.rec.send_columns(
                    entity, indexes=[self.rr.TimeColumn(
                        scene.TIMELINE, timestamp=np.array(times, dtype="datetime64[ns]"))],
                    columns=self.rr.Scalars.columns(scalars=np.array(values)))
                times.clear()
                values.clear()
        self._flushed = time.monotonic()

    def close(self) -> None:
        """Send what is left (and the last second of the room) and end the stream."""
        if self._second is not None:
            self._room(self._second)
        self.flush()
        self.rec.flush()
        self.rec.disconnect()
        if self.server is not None:
            self.server.terminate()
            self.server.wait(timeout=10)


def open_live_view(testbed: Testbed, session_dir: Path, *, mics: list[str],
                   viewer: bool = True) -> tuple[LiveView, str]:
    """A live view of a run into ``session_dir``: saved as ``live.rrd`` there and, with
    ``viewer``, streamed to a viewer we start: the native one where a display exists (it stays
    open after the run), else the web viewer on 127.0.0.1 (it stops with the run). Returns the
    view and a line that says where to look."""
    rr = scene.rerun()
    from . import viewer as viewers

    sinks: list[Any] = [rr.FileSink(str(session_dir / LIVE_NAME))]
    server, where = None, f"live view saved as {session_dir / LIVE_NAME}"
    if viewer and viewers.has_display():
        _, url = viewers.spawn_native()
        sinks.insert(0, rr.GrpcSink(url))
        where = "live view in the Rerun viewer"
    elif viewer:
        server, page, url = viewers.serve_web()
        sinks.insert(0, rr.GrpcSink(url))
        where = f"live view at {page} (it stops with the run)"
    rec = rr.RecordingStream(scene.APP_ID, recording_id=session_dir.name)
    rec.set_sinks(*sinks, default_blueprint=scene.blueprint(testbed, [s.id for s in
                                                                     testbed.sensors],
                                                           mics=mics))
    return LiveView(rec, testbed, mics=mics, server=server), where
