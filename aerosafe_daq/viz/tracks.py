"""What the session viewer shows, as plain arrays: no Rerun here, so it is testable without it.

Times are UTC epoch ns (``int64``), the recording's ``log_time`` and the tables' ``time``.
PM is ug/m3 (mass), #/cm3 (number) and um (typical size), as in ``pm.parquet``.

- :func:`pm_color` maps PM2.5 to a colour (log scale, :data:`COLOR_RANGE_UG_M3`);
- :func:`per_second` puts the samples of every sensor on whole seconds, :func:`cell_grid`
  makes them one 3x3 (rows x cols) frame a second, and :func:`grid_image` pixels of it;
- :func:`actuator_state` and :func:`event_line` read one ``/events`` message;
- :func:`audio_level_db` is the RMS level of an audio block, dB full scale.
"""

from __future__ import annotations

import copy
import math
import warnings
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from ..datatypes import PM_FIELDS
from ..protocol.testbed import Testbed
from ..recording.schema import LOG_LEVELS, event_level, event_text, parse_value
from ..recording.schema import trial_summary as trial_summary  # the viewer reads it here

FIELD_LABELS = {"pm1_0": "PM1.0 ug/m3", "pm2_5": "PM2.5 ug/m3", "pm4_0": "PM4.0 ug/m3",
                "pm10": "PM10 ug/m3", "nc0_5": "NC0.5 #/cm3", "nc1_0": "NC1.0 #/cm3",
                "nc2_5": "NC2.5 #/cm3", "nc4_0": "NC4.0 #/cm3", "nc10": "NC10 #/cm3",
                "typical_size": "typical size um"}
"""Every SPS30 field, in ``PM_FIELDS`` order, with its unit."""

COLOR_RANGE_UG_M3 = (2.0, 500.0)
"""PM2.5 mapped onto the colour scale, log-spaced; values outside are clipped to its ends."""

_RAMP = np.array([[49, 54, 149], [69, 117, 180], [116, 173, 209], [171, 217, 233],
                  [254, 224, 144], [253, 174, 97], [244, 109, 67], [215, 48, 39],
                  [165, 0, 38]], dtype=float)
"""Blue (clean air) through yellow to dark red (a thick plume): ColorBrewer RdYlBu, reversed."""

MISSING_RGBA = (128, 128, 128, 255)

RELAY_SOURCES = ("cougher.fog", "cougher.compressor")
LANES = ("cougher.fog", "cougher.compressor", "purifier.fan", "ac", "cougher.rover",
         "purifier.rover")
"""The actuator timelines, one lane each, under ``/actuators/<lane>``."""

RERUN_LEVELS = {LOG_LEVELS["DEBUG"]: "DEBUG", LOG_LEVELS["INFO"]: "INFO",
                LOG_LEVELS["WARNING"]: "WARN", LOG_LEVELS["ERROR"]: "ERROR",
                LOG_LEVELS["FATAL"]: "CRITICAL"}
"""Rerun's TextLog level of each foxglove.LogLevel."""


def pm_color(pm2_5: np.ndarray | float) -> np.ndarray:
    """RGBA ``uint8`` colours of PM2.5 values (any shape; one colour per value, grey for NaN)."""
    values = np.asarray(pm2_5, dtype=float)
    lo, hi = (math.log10(v) for v in COLOR_RANGE_UG_M3)
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (np.log10(np.clip(values, *COLOR_RANGE_UG_M3)) - lo) / (hi - lo)
    position = np.nan_to_num(x, nan=0.0) * (len(_RAMP) - 1)
    below = np.clip(np.floor(position).astype(int), 0, len(_RAMP) - 2)
    frac = (position - below)[..., None]
    rgb = _RAMP[below] * (1 - frac) + _RAMP[below + 1] * frac
    rgba = np.concatenate([rgb, np.full(values.shape + (1,), 255.0)], axis=-1)
    rgba[np.isnan(values)] = MISSING_RGBA
    return rgba.round().astype(np.uint8)


def per_second(pm: pd.DataFrame, field: str = "pm2_5") -> tuple[np.ndarray, pd.DataFrame]:
    """``field`` by whole second (rows) and sensor (columns), the last reading of each sensor
    in each second, NaN where it gave none; and the seconds as epoch ns of their start."""
    ns = time_ns(pm["time"])
    second = ns - ns % 1_000_000_000
    table = (pd.DataFrame({"second": second, "sensor": pm["sensor"].to_numpy(),
                           "value": pm[field].to_numpy(dtype=float)})
             .pivot_table(index="second", columns="sensor", values="value", aggfunc="last"))
    return table.index.to_numpy(dtype=np.int64), table


def sensor_values(table: pd.DataFrame, sensor_ids: list[str]) -> np.ndarray:
    """``(seconds, sensors)`` of a :func:`per_second` table, in ``sensor_ids`` order."""
    return table.reindex(columns=sensor_ids).to_numpy(dtype=float)


def value_labels(values: np.ndarray, names: list[str]) -> np.ndarray:
    """``<name> <value>`` for each value of ``(..., len(names))``; the name alone for NaN."""
    text = np.char.mod(" %.0f", np.nan_to_num(values))
    return np.char.add(np.array(names, dtype=str), np.where(np.isnan(values), "", text))


def cell_grid(table: pd.DataFrame, testbed: Testbed) -> np.ndarray:
    """``(seconds, rows, cols)`` of a :func:`per_second` table: the mean of each cell's sensors
    in each second; NaN where a cell has no sensor (or no reading). Row 0 is the south wall, as
    in the testbed's cells."""
    rows, cols = testbed.grid.rows, testbed.grid.cols
    grid = np.full((len(table), rows, cols), np.nan)
    cells: dict[tuple[int, int], list[str]] = {}
    for sensor in testbed.sensors:
        if sensor.id in table.columns:
            cells.setdefault(tuple(sensor.cell), []).append(sensor.id)
    for (row, col), ids in cells.items():
        with warnings.catch_warnings():  # a second with no reading in the cell: NaN, quietly
            warnings.simplefilter("ignore", RuntimeWarning)
            grid[:, row, col] = np.nanmean(table[ids].to_numpy(dtype=float), axis=1)
    return grid


def grid_image(grid: np.ndarray) -> np.ndarray:
    """RGB ``uint8`` pixels of PM2.5 grids ``(..., rows, cols)`` as :func:`pm_color` colours
    them, north row first (the top of an image): ``(..., rows, cols, 3)``."""
    return pm_color(np.flip(grid, axis=-2))[..., :3]


def grid_labels(grid: np.ndarray) -> np.ndarray:
    """The value of each cell as text (``-`` for none), in the order of :func:`grid_image`'s
    pixels, flattened per grid: ``(..., rows * cols)``."""
    flipped = np.flip(grid, axis=-2)
    text = np.char.mod("%.0f", np.nan_to_num(flipped))
    text = np.where(np.isnan(flipped), "-", text)
    return text.reshape(*grid.shape[:-2], -1)


def time_ns(column: pd.Series) -> np.ndarray:
    """A ``timestamp[ns, UTC]`` column as int64 epoch ns."""
    return pd.to_datetime(column, utc=True).dt.tz_convert(None).to_numpy("datetime64[ns]") \
        .astype(np.int64)


def pm_values(rows: pd.DataFrame) -> np.ndarray:
    """``(n, 10)`` float64 of every SPS30 field, in ``PM_FIELDS`` order."""
    return rows[list(PM_FIELDS)].to_numpy(dtype=float)


def actuator_state(source: str, kind: str, value: Any) -> tuple[str, str] | None:
    """The (lane, state) an event puts an actuator in, or ``None`` if it changes none.

    Relays: ``on``/``off``. Purifier fan and AC: what their device acknowledged (``off``,
    ``fan 3``, ``low@north``). Rovers: ``to <cell> <heading>`` from the order until the
    acknowledgement, then ``at <cell> <heading>``; ``error`` when the device failed.
    """
    value = parse_value(value)
    if source in RELAY_SOURCES and kind in ("on", "off"):
        return source, kind
    if source not in LANES:
        return None
    if kind == "error":
        return source, "error"
    text = str(value.get("detail", "")) if isinstance(value, dict) else str(value or "")
    if source.endswith(".rover") and kind in ("goto", "ack"):
        where = text.replace("cell ", "").replace("heading ", "")
        return source, f"{'to' if kind == 'goto' else 'at'} {where}"
    if kind == "ack":
        return source, text.replace("on, fan ", "fan ")
    return None


def event_line(source: str, kind: str, value: Any, trial: int | None) -> tuple[str, str]:
    """(text, level) of one event for the log: the line and level its ``/events`` message (a
    foxglove.Log) has, the level as Rerun names it: ``ERROR`` for device errors, ``WARN`` for
    interlocks, pauses and trials that did not end done, ``INFO`` otherwise."""
    level = event_level(kind, value)
    return event_text(source, kind, value, trial), RERUN_LEVELS.get(level, "INFO")


def audio_level_db(frames: np.ndarray) -> float:
    """RMS level of int16 PCM (any channels), dB relative to full scale; -120 for silence."""
    x = np.asarray(frames, dtype=np.float64)
    rms = math.sqrt(float(np.mean(x * x))) if x.size else 0.0
    return 20 * math.log10(max(rms / 32768.0, 1e-6))


@dataclass(frozen=True)
class CoughMark:
    """One cough valve opening: when, for how long, where from and which way (metres)."""

    time_ns: int
    duration_s: float
    mouth_m: tuple[float, float, float]
    direction: tuple[float, float, float]


MOUTH_HEIGHT_M = 1.2
"""The mannequin's mouth above the floor (the simulated testbed's ``MOUTH_HEIGHT_M``)."""
MOUTH_AHEAD_M = 0.15
"""The mouth forward of the rover's centre (the sim's ``MOUTH_AHEAD_M``)."""
HEADING_VECTORS = {"N": (0.0, 1.0, 0.0), "S": (0.0, -1.0, 0.0), "E": (1.0, 0.0, 0.0),
                   "W": (-1.0, 0.0, 0.0)}


def mouth_of(testbed: Testbed, cell: tuple[int, int], heading: str) -> tuple[float, float, float]:
    """The cougher's mouth when its rover stands on ``cell`` facing ``heading``."""
    x, y = testbed.cell_center_m(cell)
    dx, dy, _ = HEADING_VECTORS.get(heading[:1].upper(), (0.0, 1.0, 0.0))
    return (x + MOUTH_AHEAD_M * dx, y + MOUTH_AHEAD_M * dy, MOUTH_HEIGHT_M)


def session_testbed(meta: dict[str, Any]) -> Testbed:
    """The testbed of a session from its ``session.json``.

    session.json keeps the testbed with its quantities in SI floats (flows m3/s, leakage 1/s);
    the testbed model reads quantities with their unit, so the units go back on first.
    """
    from pydantic import ValidationError

    from ..recording.reader import SessionError

    try:
        data = copy.deepcopy(meta["testbed"])
        ac = data.get("ac") or {}
        ac["fans"] = {k: _with_unit(v, "m3/s") for k, v in (ac.get("fans") or {}).items()}
        if data.get("exhaust"):
            data["exhaust"]["flow"] = _with_unit(data["exhaust"]["flow"], "m3/s")
        if "leakage" in data:
            data["leakage"] = _with_unit(data["leakage"], "/s")
        return Testbed.model_validate(data)
    except (KeyError, TypeError, AttributeError, ValueError, ValidationError) as exc:
        what = "none" if isinstance(exc, KeyError) else f"{type(exc).__name__}"
        raise SessionError(f"session.json: the testbed it records cannot be read ({what}), "
                           "so the session cannot be drawn") from None


def _with_unit(value: Any, unit: str) -> Any:
    return f"{value!r} {unit}" if isinstance(value, int | float) else value
