"""The Rerun side of the session viewer: entity paths, the static room, the default blueprint.

Entities (DESIGN section 12), in the testbed frame (metres; x east, y north, z up, origin at
the floor's south-west corner):

- ``/world/room``, ``/world/grid``, ``/world/furniture/base`` and ``/world/furniture/layout``,
  ``/world/outlets``, ``/world/exhaust``, ``/world/microphone``: the chamber;
- ``/world/sensors``: one point per SPS30, coloured by its PM2.5 (:func:`.tracks.pm_color`);
- ``/world/ac`` (the unit) and ``/world/ac/jet`` (its supply jet while it runs);
- ``/world/cougher`` and ``/world/purifier``: each rover's pose; ``body`` and ``heading``
  below it; ``/world/cough``: an arrow from the mouth along the cough while the valve is open;
- ``/pm/<sensor>/<field>``: every sample of each of the ten SPS30 fields (``pm2_5``...);
- ``/heatmap``: PM2.5 by grid cell, a pixel a cell, north row at the top, coloured as the
  sensors, one frame a second; ``/heatmap/values`` the value in each cell;
- ``/actuators/<role>`` and ``/trial``: state timelines; ``/events``: the event log as text;
- ``/audio/<mic>/level``: RMS level of each audio block, dBFS; ``/audio/<mic>/coughs``: coughs
  a detector recorded (``cough_detected`` events).

Timelines: ``time`` (UTC); a single trial's recording also has ``t``, seconds from its first
cough (negative in the baseline), the ``t`` of ``pm.parquet``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..datatypes import PM_FIELDS, Pose
from ..protocol.testbed import Testbed
from ..recording.schema import pose_message
from . import tracks
from .figures import MissingExtraError
from .tracks import FIELD_LABELS, HEADING_VECTORS, LANES, RELAY_SOURCES

INSTALL_HINT = "pip install 'aerosafe-daq[viz]'"
APP_ID = "aerosafe"
TIMELINE = "time"
TRIAL_TIMELINE = "t"
AGENT_COLORS = {"cougher": (230, 120, 30), "purifier": (20, 160, 150)}
AGENT_BODY_M = {"cougher": (0.4, 0.4, 1.0), "purifier": (0.35, 0.35, 0.45)}
"""Size of each rover with what it carries (the mannequin; the purifier), metres."""
SENSOR_COLORS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
                 (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34),
                 (23, 190, 207)]
"""Line colour of each sensor's series, in testbed order (matplotlib's tab10, cycled)."""
COUGH_REACH_M = 1.5
"""Length of the cough arrow: the middle of a puff's 1-2.5 m reach (DESIGN section 7)."""
JET_M = 1.2
"""Length of the AC jet arrow at the unit's highest fan; lower fans scale with their flow."""
FURNITURE_RGB = (150, 110, 70)


def rerun() -> Any:
    """The ``rerun`` module; a :class:`MissingExtraError` that says how to install it."""
    try:
        import rerun as rr
    except ImportError:
        raise MissingExtraError(f"viewing in Rerun needs rerun-sdk: {INSTALL_HINT}") from None
    return rr


def sensor_color(index: int) -> tuple[int, int, int]:
    return SENSOR_COLORS[index % len(SENSOR_COLORS)]


def blueprint(testbed: Testbed, sensor_ids: list[str], *, mics: list[str],
              timeline: str = TIMELINE, span_ns: tuple[int, int] | None = None) -> Any:
    """The default layout: the room and the heat map and the event log on the left; PM per
    sensor (a tab per field), the actuator timelines and the audio level on the right.

    ``span_ns`` is what the plots show at first, in ``timeline``'s own ns (epoch ns for
    ``time``, ns from the cough for ``t``); all of it when ``None`` (a live run)."""
    rr = rerun()
    import rerun.blueprint as rrb

    x, y, z = testbed.room.size_m
    room = rrb.Spatial3DView(
        origin="/world", name="Room (sensors coloured by PM2.5)",
        eye_controls=rrb.EyeControls3D(position=(0.1 * x, -0.9 * y, 1.9 * z),
                                       look_target=(x / 2, 0.55 * y, 0.2 * z), eye_up=(0, 0, 1)))
    heatmap = rrb.Spatial2DView(origin="/heatmap", name="PM2.5 by cell, north up")
    axis = _time_axis(rr, rrb, span_ns)
    tabs = [rrb.TimeSeriesView(origin="/pm", name=FIELD_LABELS[field], axis_x=axis,
                               contents=[f"/pm/{sensor}/{field}" for sensor in sensor_ids])
            for field in ("pm2_5", *[f for f in PM_FIELDS if f != "pm2_5"])]
    events = rrb.TextLogView(origin="/events", name="Events", columns=rrb.TextLogColumns(
        timeline_columns=[rrb.encodings.TimelineColumn(timeline)],
        text_log_columns=[rrb.encodings.TextLogColumn("EntityPath", visible=False),
                          rrb.encodings.TextLogColumn("LogLevel"),
                          rrb.encodings.TextLogColumn("Body")]))
    right: list[Any] = [rrb.Tabs(*tabs),
                        rrb.StateTimelineView(origin="/", contents=["/actuators/**", "/trial"],
                                              name="Actuators and trials", time_view=axis)]
    shares = [3.0, 2.0]
    if mics:
        right.append(rrb.TimeSeriesView(origin="/audio", name="Audio level (dBFS) and coughs",
                                        axis_x=axis))
        shares.append(1.0)
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(room, rrb.Horizontal(heatmap, events, column_shares=[1.0, 2.0]),
                         row_shares=[3.0, 2.0]),
            rrb.Vertical(*right, row_shares=shares),
            column_shares=[1.1, 1.0]),
        rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=timeline, play_state="paused", state="collapsed"))


def _time_axis(rr: Any, rrb: Any, span_ns: tuple[int, int] | None) -> Any:
    """The plots' time axis, showing ``span_ns`` (or everything) at first."""
    if span_ns is None:
        start, end = rrb.TimeRangeBoundary.infinite(), rrb.TimeRangeBoundary.infinite()
    else:
        start, end = (rrb.TimeRangeBoundary.absolute(nanos=int(ns)) for ns in span_ns)
    return rrb.TimeAxis(view_range=rr.TimeRange(start=start, end=end))


def log_static(rec: Any, testbed: Testbed, sensor_ids: list[str], *, mics: list[str]) -> None:
    """Everything that does not change: the chamber, the sensors' places, styles of series."""
    rr = rerun()
    x, y, z = testbed.room.size_m
    rec.log("/world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    rec.log("/world/room", rr.Boxes3D(centers=[(x / 2, y / 2, z / 2)],
                                      half_sizes=[(x / 2, y / 2, z / 2)], colors=[(90, 90, 90)]),
            static=True)
    rec.log("/world/grid", rr.LineStrips3D(_grid_lines(testbed), colors=[(120, 120, 120)],
                                           radii=0.005), static=True)
    rec.log("/world/furniture/base", furniture(testbed, list(testbed.furniture)), static=True)
    if testbed.outlets:
        points = [(*testbed.cell_center_m(tuple(o.cell)), 0.02) for o in testbed.outlets]
        rec.log("/world/outlets", rr.Points3D(points, radii=0.05, colors=[(60, 60, 200)],
                                              labels=[f"outlet {o.name}" for o in
                                                      testbed.outlets]), static=True)
    if testbed.exhaust is not None:
        rec.log("/world/exhaust", rr.Points3D([testbed.exhaust.position_m], radii=0.05,
                                              colors=[(100, 100, 100)], labels=["exhaust"]),
                static=True)
    if testbed.microphone is not None:
        rec.log("/world/microphone", rr.Points3D([testbed.microphone.position_m], radii=0.05,
                                                 colors=[(40, 40, 40)], labels=["microphones"]),
                static=True)
    rows, cols = testbed.grid.rows, testbed.grid.cols
    rec.log("/heatmap", rr.Image.from_fields(format=rr.components.ImageFormat(
        width=cols, height=rows, color_model="RGB", channel_datatype="U8")), static=True)
    rec.log("/heatmap/values", rr.Points2D([(c + 0.5, r + 0.5) for r in range(rows)
                                            for c in range(cols)], radii=0.02,
                                           colors=[(255, 255, 255)]), static=True)
    by_id = {s.id: s for s in testbed.sensors}
    rec.log("/world/sensors", rr.Points3D([testbed.sensor_position_m(by_id[s])
                                           for s in sensor_ids], radii=0.09), static=True)
    for agent, rgb in AGENT_COLORS.items():
        sx, sy, sz = AGENT_BODY_M[agent]
        rec.log(f"/world/{agent}/body", rr.Boxes3D(centers=[(0, 0, sz / 2)],
                                                   half_sizes=[(sx / 2, sy / 2, sz / 2)],
                                                   colors=[rgb], labels=[agent]), static=True)
        rec.log(f"/world/{agent}/heading", rr.Arrows3D(vectors=[(0.45, 0, 0)],
                                                       origins=[(0, 0, 0.05)], colors=[rgb],
                                                       radii=0.025), static=True)
    for i, sensor in enumerate(sensor_ids):
        for field in PM_FIELDS:
            rec.log(f"/pm/{sensor}/{field}", rr.SeriesLines(names=[sensor],
                                                            colors=[sensor_color(i)]),
                    static=True)
    for lane in LANES:
        if lane in RELAY_SOURCES:
            config = rr.StateConfiguration(values=["on", "off"], colors=[0xD62728FF, 0xB0B0B0FF])
        else:
            config = rr.StateConfiguration(values=["off", "error"],
                                           colors=[0xB0B0B0FF, 0xD62728FF])
        rec.log(f"/actuators/{lane}", config, static=True)
    for mic in mics:
        rec.log(f"/audio/{mic}/level", rr.SeriesLines(names=[f"{mic} level dBFS"],
                                                      colors=[(60, 60, 60)]), static=True)
        rec.log(f"/audio/{mic}/coughs", rr.SeriesPoints(names=[f"{mic} cough detected"],
                                                        colors=[(214, 39, 40)], markers=["Cross"],
                                                        marker_sizes=[6.0]), static=True)


def _grid_lines(testbed: Testbed) -> list[list[tuple[float, float, float]]]:
    x, y, _ = testbed.room.size_m
    dx, dy = testbed.cell_size_m
    lines = [[(c * dx, 0.0, 0.0), (c * dx, y, 0.0)] for c in range(testbed.grid.cols + 1)]
    lines += [[(0.0, r * dy, 0.0), (x, r * dy, 0.0)] for r in range(testbed.grid.rows + 1)]
    return lines


def home_pose(testbed: Testbed, agent: str, time_ns: int) -> dict[str, Any] | None:
    """The ``/pose/<agent>`` message of an agent waiting at its home cell (``None`` without
    one): where it is before its first move."""
    home = testbed.agents.get(agent)
    if home is None:
        return None
    x, y = testbed.cell_center_m(tuple(home.home))
    return pose_message(Pose(cell=tuple(home.home), heading=home.heading, x_m=x, y_m=y),
                        time_ns, 0)


def furniture(testbed: Testbed, items: list[Any]) -> Any:
    """Solid boxes of ``items`` (empty when there are none: clears the entity)."""
    rr = rerun()
    return rr.Boxes3D(mins=[i.min_m for i in items],
                      sizes=[tuple(b - a for a, b in zip(i.min_m, i.max_m, strict=True))
                             for i in items],
                      colors=[FURNITURE_RGB] * len(items), labels=[i.name for i in items],
                      fill_mode="solid")


def layout_extra(testbed: Testbed, layout: str) -> Any:
    """The furniture a named layout adds to the base one."""
    return furniture(testbed, list(testbed.layouts.get(layout, [])))


def ac_unit(testbed: Testbed, location: str | None) -> Any:
    """The AC unit standing at ``location`` (its default one if ``None``)."""
    rr = rerun()
    place = _ac_place(testbed, location)
    if place is None:
        return rr.Boxes3D(centers=np.zeros((0, 3)), half_sizes=np.zeros((0, 3)))
    return rr.Boxes3D(centers=[place.position_m], half_sizes=[(0.2, 0.15, 0.35)],
                      colors=[(70, 130, 180)], labels=[testbed.ac.name])


def ac_jet(testbed: Testbed, location: str | None, state: str) -> Any:
    """The supply jet of the AC in ``state`` (``off`` or ``<fan>@<location>``): an arrow as long
    as its fan's flow against the strongest fan's, none when it is off."""
    rr = rerun()
    fan, _, where = state.partition("@")
    place = _ac_place(testbed, where or location)
    if state in ("off", "error") or place is None or testbed.ac is None:
        return rr.Arrows3D(vectors=np.zeros((0, 3)))
    flows = testbed.ac.fans
    length = JET_M * flows.get(fan, max(flows.values())) / max(flows.values())
    direction = np.asarray(HEADING_VECTORS[place.direction]) * length
    return rr.Arrows3D(vectors=[direction], origins=[place.position_m], colors=[(70, 130, 180)],
                       radii=0.03, labels=[f"AC {fan}"])


def _ac_place(testbed: Testbed, location: str | None) -> Any:
    if testbed.ac is None:
        return None
    return testbed.ac.locations.get(location or testbed.ac.default_location)


def cough_arrow(mouth_m: tuple[float, float, float], direction: tuple[float, float, float],
                number: int = 1) -> Any:
    """The cough leaving the mouth along the heading."""
    rr = rerun()
    return rr.Arrows3D(vectors=[tuple(COUGH_REACH_M * d for d in direction)], origins=[mouth_m],
                       colors=[(214, 39, 40)], radii=0.04, labels=[f"cough {number}"])


def no_arrow() -> Any:
    return rerun().Arrows3D(vectors=np.zeros((0, 3)))


COUGH_SHOWN_S = 3.0
"""The cough arrow stays this long after the valve closes (a cough lasts about 1 s, shorter
than one PM sample)."""


class EventScene:
    """Follows ``/events`` in order and says what changes in the 3-D room: each trial's
    furniture layout and where the AC stands (``trial_start``), the AC jet as the unit is set
    (``ac`` ``ack``), the cough arrow while the valve is open (``cougher.compressor``)."""

    def __init__(self, testbed: Testbed):
        self.testbed = testbed
        self.location = testbed.ac.default_location if testbed.ac else None
        self.trial: dict[str, Any] = {}
        """The running trial's ``trial_start`` value (its conditions)."""

    def changes(self, time_ns: int, source: str, kind: str, value: Any
                ) -> list[tuple[str, int, Any]]:
        """(entity, time ns, archetype) to log for one event; none for most events."""
        value = tracks.parse_value(value)
        if source == "engine" and kind == "trial_start" and isinstance(value, dict):
            self.trial = value
            self.location = (value.get("ac") or {}).get("location") or self.location
            return [("/world/furniture/layout", time_ns,
                     layout_extra(self.testbed, value.get("layout") or "base")),
                    ("/world/ac", time_ns, ac_unit(self.testbed, self.location))]
        if source == "ac" and kind == "ack":
            return [("/world/ac/jet", time_ns, ac_jet(self.testbed, self.location, str(value)))]
        if source == "cougher.compressor" and kind == "off":
            return [("/world/cough", time_ns + round(COUGH_SHOWN_S * 1e9), no_arrow())]
        if source == "cougher.compressor" and kind == "on" and self.trial.get("cough_cell"):
            cell = tuple(self.trial["cough_cell"])
            heading = str(self.trial.get("orientation") or "N")[:1].upper()
            detail = str(value.get("detail", "")) if isinstance(value, dict) else ""
            return [("/world/cough", time_ns, cough_arrow(
                tracks.mouth_of(self.testbed, cell, heading),
                tracks.HEADING_VECTORS.get(heading, (0.0, 1.0, 0.0)), _cough_number(detail)))]
        return []


def _cough_number(detail: str) -> int:
    """The cough's number in its trial, from a relay detail like ``cough 2/3``."""
    try:
        return int(detail.split()[1].split("/")[0])
    except (IndexError, ValueError):
        return 1
