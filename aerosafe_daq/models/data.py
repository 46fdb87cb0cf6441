"""Trial tensors for the concentration models: the grid sensors' excess on a common time base.

Definitions (units in the names):

- Cells are indexed ``i = row * cols + col`` (row 0 at the south wall, col 0 at the west).
- The time base ``t_s = 0, step_s, ..., horizon_s`` is seconds from a trial's first cough
  (defaults 10 s and 900 s, so T = 91).
- The *excess* of a sensor is its reading minus its pre-cough baseline in that trial (the
  median of the Hampel-filtered pre-cough window, :func:`aerosafe_daq.residence.analyze_pm`);
  at each ``t_s[k]`` it is the mean of the 1 Hz samples with ``t_s[k] - step_s/2 <= t <
  t_s[k] + step_s/2``; a cell with several sensors gets their mean. Models work on *normalized*
  excess, ``excess / Normalization.scale_ug_m3``; NaN where a cell has no sample.
- ``delta`` is the residence analysis' return threshold ``max(3 noise, 1 ug/m3)`` of each
  trial and cell, normalized the same way; ``mrt_s`` the measured MRT on this time base
  (:func:`aerosafe_daq.models.metrics.mrt`).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..catalog import PURIFIERS
from ..examples import sample_corpus
from ..recording.export import SESSION_NAME
from ..recording.reader import Session, SessionError
from .base import ModelError

SAMPLE = "sample"
"""The name ``--data`` takes for the sample corpus shipped with the package."""

FEATURE_VERSION = 1
"""Layout of :func:`global_features` and :func:`node_features`; bump when it changes."""

CONDITION_COLUMNS = ("session", "trial", "setup", "layout", "cough_row", "cough_col",
                     "orientation", "ac_power", "ac_fan", "ac_location", "purifier_row",
                     "purifier_col", "purifier_fan", "cough_times_s")
"""One row per trial. ``ac_fan`` is ``"off"`` when the AC is off; ``purifier_row/col`` are -1
and ``purifier_fan`` 0 when the purifier is off; ``cough_times_s`` a tuple of seconds from the
first cough (the first is 0.0); ``setup`` ``f"{layout}|ac-{ac_location}|fan-{ac_fan}"``."""

ORIENTATIONS = ("N", "E", "S", "W")
HEADINGS = {"N": (1, 0), "S": (-1, 0), "E": (0, 1), "W": (0, -1)}  # (d_row, d_col)
DEFAULT_PURIFIER = "core-200s"
M3_H_PER_M3_S = 3600.0


@dataclass(frozen=True)
class GridSpec:
    """The testbed a model was trained for: its grid, volumes, AC and purifier.

    ``ac_fans_m3_h`` is the AC's supply flow per fan level, ``purifier_cadr_m3_h`` the clean-air
    delivery rate of the profile's purifier per fan level. ``room_m`` (x, y, z),
    ``ac_positions_m`` ((x, y) of each AC location) and ``ac_directions`` (where its jet blows,
    N/E/S/W) locate the AC for the features and the compartment model.
    """

    testbed: str
    rows: int
    cols: int
    volume_m3: float
    cell_volume_m3: float
    ac_locations: tuple[str, ...] = ()
    ac_fans_m3_h: dict[str, float] = field(default_factory=dict)
    purifier_cadr_m3_h: dict[int, float] = field(default_factory=dict)
    room_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    ac_positions_m: dict[str, tuple[float, float]] = field(default_factory=dict)
    ac_directions: dict[str, str] = field(default_factory=dict)
    default_ac_location: str = ""

    @property
    def n_cells(self) -> int:
        return self.rows * self.cols

    @property
    def purifier_levels(self) -> int:
        """The purifier's top fan level (3 for a Core 200S)."""
        return max(self.purifier_cadr_m3_h, default=3)

    def cell(self, row: int, col: int) -> int:
        return int(row) * self.cols + int(col)

    def faced_cell(self, row: int, col: int, orientation: str) -> int | None:
        """The cell next to ``[row, col]`` along ``orientation``; ``None`` at a wall."""
        d_row, d_col = HEADINGS[orientation]
        r, c = int(row) + d_row, int(col) + d_col
        return self.cell(r, c) if 0 <= r < self.rows and 0 <= c < self.cols else None

    def cell_center_m(self, i: int) -> tuple[float, float]:
        row, col = divmod(i, self.cols)
        return ((col + 0.5) * self.room_m[0] / self.cols, (row + 0.5) * self.room_m[1] / self.rows)

    def adjacency(self) -> np.ndarray:
        """(C, C) bool: True between 4-neighbours (no diagonals, not the cell itself)."""
        n = self.n_cells
        a = np.zeros((n, n), bool)
        for i in range(n):
            row, col = divmod(i, self.cols)
            if col + 1 < self.cols:
                a[i, i + 1] = a[i + 1, i] = True
            if row + 1 < self.rows:
                a[i, i + self.cols] = a[i + self.cols, i] = True
        return a

    def to_dict(self) -> dict[str, Any]:
        return {"testbed": self.testbed, "rows": self.rows, "cols": self.cols,
                "volume_m3": self.volume_m3, "cell_volume_m3": self.cell_volume_m3,
                "ac_locations": list(self.ac_locations), "ac_fans_m3_h": dict(self.ac_fans_m3_h),
                "purifier_cadr_m3_h": {str(k): v for k, v in self.purifier_cadr_m3_h.items()},
                "room_m": list(self.room_m),
                "ac_positions_m": {k: list(v) for k, v in self.ac_positions_m.items()},
                "ac_directions": dict(self.ac_directions),
                "default_ac_location": self.default_ac_location}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> GridSpec:
        return cls(testbed=str(d["testbed"]), rows=int(d["rows"]), cols=int(d["cols"]),
                   volume_m3=float(d["volume_m3"]), cell_volume_m3=float(d["cell_volume_m3"]),
                   ac_locations=tuple(d.get("ac_locations", ())),
                   ac_fans_m3_h={k: float(v) for k, v in d.get("ac_fans_m3_h", {}).items()},
                   purifier_cadr_m3_h={int(k): float(v)
                                       for k, v in d.get("purifier_cadr_m3_h", {}).items()},
                   room_m=tuple(float(x) for x in d.get("room_m", (0.0, 0.0, 0.0))),
                   ac_positions_m={k: (float(v[0]), float(v[1]))
                                   for k, v in d.get("ac_positions_m", {}).items()},
                   ac_directions=dict(d.get("ac_directions", {})),
                   default_ac_location=str(d.get("default_ac_location", "")))

    @classmethod
    def from_testbed(cls, testbed: dict[str, Any], profile: dict[str, Any] | None = None
                     ) -> GridSpec:
        """From session.json's ``testbed`` (SI units: flows m3/s) and ``device_profile``."""
        x, y, z = (float(v) for v in testbed["room"]["size_m"])
        rows, cols = int(testbed["grid"]["rows"]), int(testbed["grid"]["cols"])
        ac = testbed.get("ac") or {}
        locations = ac.get("locations") or {}
        default = ac.get("location") or next(iter(locations), "")
        return cls(testbed=str(testbed["name"]), rows=rows, cols=cols, volume_m3=x * y * z,
                   cell_volume_m3=x * y * z / (rows * cols),
                   ac_locations=tuple(sorted(locations)),
                   ac_fans_m3_h={k: float(v) * M3_H_PER_M3_S
                                 for k, v in (ac.get("fans") or {}).items()},
                   purifier_cadr_m3_h=_purifier_cadr_m3_h(profile or {}),
                   room_m=(x, y, z),
                   ac_positions_m={k: (float(v["position_m"][0]), float(v["position_m"][1]))
                                   for k, v in locations.items()},
                   ac_directions={k: str(v["direction"]) for k, v in locations.items()},
                   default_ac_location=str(default))

    def check_matches(self, other: GridSpec, what: str = "data") -> None:
        """Raise :class:`ModelError` unless ``other`` is the same testbed and grid."""
        if (self.testbed, self.rows, self.cols) == (other.testbed, other.rows, other.cols):
            return
        theirs = (f"{other.rows}x{other.cols}" if other.testbed == self.testbed
                  else f"from testbed {other.testbed} ({other.rows}x{other.cols} cells)")
        raise ModelError(f"the model was trained for testbed {self.testbed} "
                         f"({self.rows}x{self.cols} cells); the {what} is {theirs}")


def _purifier_cadr_m3_h(profile: dict[str, Any]) -> dict[int, float]:
    """CADR per fan level of the profile's purifier (its ``cadr:`` override, else the catalog's
    figures for its ``model``, else a Core 200S)."""
    fan = ((profile.get("purifier") or {}).get("fan") or {})
    if fan.get("cadr"):
        return {int(k): float(v) * M3_H_PER_M3_S for k, v in sorted(fan["cadr"].items())}
    model = PURIFIERS.get(str(fan.get("model") or DEFAULT_PURIFIER), PURIFIERS[DEFAULT_PURIFIER])
    return {k: v * M3_H_PER_M3_S for k, v in model.cadr_m3_per_s.items()}


@dataclass(frozen=True)
class Normalization:
    """Concentrations in models are ``excess_ug_m3 / scale_ug_m3`` of the ``size`` column."""

    size: str = "pm2_5"
    scale_ug_m3: float = 1.0

    @classmethod
    def fit(cls, excess_ug_m3: np.ndarray, size: str = "pm2_5") -> Normalization:
        """Scale = the 99th percentile of the per-trial peaks (max over cells and times) of
        ``excess_ug_m3`` (N, C, T), so one outlier trial does not squash the rest."""
        x = np.asarray(excess_ug_m3, dtype=float).reshape(len(excess_ug_m3), -1)
        with np.errstate(all="ignore"):
            ok = np.isfinite(x).any(axis=1)
            peaks = np.nanmax(np.where(np.isfinite(x[ok]), x[ok], -np.inf), axis=1) \
                if ok.any() else np.array([])
        peaks = peaks[np.isfinite(peaks) & (peaks > 0)]
        scale = float(np.percentile(peaks, 99)) if peaks.size else 1.0
        return cls(size=size, scale_ug_m3=scale)

    def apply(self, x_ug: np.ndarray) -> np.ndarray:
        return np.asarray(x_ug, dtype=float) / self.scale_ug_m3

    def invert(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=float) * self.scale_ug_m3

    def to_dict(self) -> dict[str, Any]:
        return {"size": self.size, "scale_ug_m3": self.scale_ug_m3}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalization:
        return cls(size=str(d["size"]), scale_ug_m3=float(d["scale_ug_m3"]))


@dataclass
class Trials:
    """Trial tensors: ``y`` (N, C, T) normalized excess (NaN where no sample) at ``t_s`` (T,);
    ``delta`` and ``mrt_s`` (N, C); ``conditions`` one row per trial (CONDITION_COLUMNS)."""

    t_s: np.ndarray
    y: np.ndarray
    delta: np.ndarray
    mrt_s: np.ndarray
    conditions: pd.DataFrame
    grid: GridSpec
    norm: Normalization

    def __len__(self) -> int:
        return int(self.y.shape[0])

    def subset(self, index: np.ndarray | Sequence[int]) -> Trials:
        """The trials at ``index`` (positions or a boolean mask)."""
        idx = np.asarray(index)
        if idx.dtype == bool:
            idx = np.flatnonzero(idx)
        return Trials(t_s=self.t_s, y=self.y[idx], delta=self.delta[idx],
                      mrt_s=self.mrt_s[idx],
                      conditions=self.conditions.iloc[idx].reset_index(drop=True),
                      grid=self.grid, norm=self.norm)


# ---- loading ------------------------------------------------------------------------------
Progress = Callable[[int, int, str], None]


def load_trials(paths: str | Path | Iterable[str | Path | Session], *, size: str = "pm2_5",
                step_s: float = 10.0, horizon_s: float = 900.0,
                norm: Normalization | None = None, grid: GridSpec | None = None,
                progress: Progress | None = None) -> Trials:
    """The done, coughed trials of session folders as tensors (module docstring).

    ``paths``: session folders, or folders holding session folders; ``"sample"`` (when no such
    folder exists here) is the sample corpus shipped with the package. ``norm`` is fitted on the
    loaded excess when ``None``; ``grid`` (a trained model's) must match the sessions' testbed.
    Trials whose purifier follows the live policy are left out (its cell changes mid-trial).
    """
    from ..residence.analyze import analyze_pm
    from .metrics import mrt

    sessions = _sessions(paths)
    t_s = np.arange(0.0, horizon_s + step_s / 2, step_s)
    found = grid
    excess, deltas, conditions = [], [], []
    for done, session in enumerate(sessions):
        spec = GridSpec.from_testbed(session.testbed_meta, session.meta.get("device_profile"))
        if found is None:
            found = spec
        elif grid is not None:
            grid.check_matches(spec)
        elif (spec.testbed, spec.rows, spec.cols) != (found.testbed, found.rows, found.cols):
            raise ModelError(f"the sessions are of different testbeds: {found.testbed} "
                             f"({found.rows}x{found.cols}) and {spec.testbed} in {session.path}; "
                             "load one testbed at a time")
        table = _usable_trials(session, spec)
        if len(table):
            stats = analyze_pm(_trial_pm(session, table), size=size)
            e, d = _tensors(session, table, stats, spec, size, t_s, step_s)
            excess.append(e)
            deltas.append(d)
            conditions.append(table)
        if progress is not None:
            progress(done + 1, len(sessions), session.id)
    if not conditions:
        where = ", ".join(str(s.path) for s in sessions[:3]) + (" ..." if len(sessions) > 3 else "")
        raise ModelError(f"no usable trials in {where}: none is done with a cough recorded")
    excess_ug = np.concatenate(excess)
    norm = norm or Normalization.fit(excess_ug, size)
    if norm.size != size:
        raise ModelError(f"the normalization is of {norm.size}, the data asked for {size}")
    y = norm.apply(excess_ug)
    delta = norm.apply(np.concatenate(deltas))
    frame = pd.concat(conditions, ignore_index=True)[list(CONDITION_COLUMNS)]
    return Trials(t_s=t_s, y=y, delta=delta, mrt_s=mrt(t_s, y, delta), conditions=frame,
                  grid=found, norm=norm)


def _sessions(paths: str | Path | Iterable[str | Path | Session]) -> list[Session]:
    if isinstance(paths, str | Path | Session):
        paths = [paths]
    out: list[Session] = []
    for p in paths:
        if isinstance(p, Session):
            out.append(p)
            continue
        path = Path(p)
        if str(p) == SAMPLE and not path.exists():  # ``--data sample``: the shipped sample
            path = sample_corpus()
        if (path / SESSION_NAME).is_file():
            out.append(Session(path))
        elif path.is_dir() and (inner := sorted(q.parent for q in path.glob(f"*/{SESSION_NAME}"))):
            out.extend(Session(q) for q in inner)
        else:
            raise ModelError(f"{path}: not a session folder (no {SESSION_NAME}) nor a folder "
                             f"of sessions ({SAMPLE!r} is the shipped sample corpus)")
    if not out:
        raise ModelError("no session given")
    ids = [s.id for s in out]
    if len(set(ids)) != len(ids):
        twice = sorted({i for i in ids if ids.count(i) > 1})
        raise ModelError(f"session ids appear twice: {', '.join(twice)}")
    return out


def _usable_trials(session: Session, grid: GridSpec) -> pd.DataFrame:
    """One CONDITION_COLUMNS row per done, coughed, fixed-purifier trial of ``session``."""
    try:
        trials, events = session.trials, session.events
    except SessionError as exc:
        raise ModelError(str(exc)) from None
    ok = (trials["status"] == "done") & trials["cough_time"].notna()
    if "purifier_policy" in trials.columns:
        ok &= ~trials["purifier_policy"].fillna(False).astype(bool)
    trials = trials[ok]
    if trials.empty:
        return pd.DataFrame(columns=list(CONDITION_COLUMNS))
    coughs = events[(events["kind"] == "cough") & (events["source"] == "engine")]
    starts = events[(events["kind"] == "trial_start") & (events["source"] == "engine")]
    rows = []
    for r in trials.itertuples(index=False):
        ac_power = bool(r.ac_power)
        ac_fan = str(r.ac_fan) if ac_power and pd.notna(r.ac_fan) else "off"
        location = _ac_location(r, starts, grid)
        on = pd.notna(r.purifier_row) and pd.notna(r.purifier_fan) and r.purifier_fan > 0
        mine = coughs[(coughs["trial"] == r.trial) & (coughs["time"] >= r.start)]["time"]
        times = tuple(sorted((mine - r.cough_time).dt.total_seconds().round(3)))
        layout = str(r.layout) if pd.notna(r.layout) else "base"
        rows.append({"session": session.id, "trial": int(r.trial),
                     "setup": f"{layout}|ac-{location}|fan-{ac_fan}", "layout": layout,
                     "cough_row": int(r.cough_row), "cough_col": int(r.cough_col),
                     "orientation": str(r.orientation), "ac_power": ac_power, "ac_fan": ac_fan,
                     "ac_location": location,
                     "purifier_row": int(r.purifier_row) if on else -1,
                     "purifier_col": int(r.purifier_col) if on else -1,
                     "purifier_fan": int(r.purifier_fan) if on else 0,
                     "cough_times_s": times or (0.0,)})
    return pd.DataFrame(rows, columns=list(CONDITION_COLUMNS))


def _ac_location(row: Any, starts: pd.DataFrame, grid: GridSpec) -> str:
    """The trials table's ``ac_location``, else the trial's start event, else the default."""
    value = getattr(row, "ac_location", None)
    if isinstance(value, str) and value:
        return value
    mine = starts[(starts["trial"] == row.trial) & (starts["time"] <= row.cough_time)]
    if len(mine):
        try:
            value = (json.loads(mine["value"].iloc[-1]).get("ac") or {}).get("location")
        except (TypeError, ValueError):
            value = None
        if value:
            return str(value)
    return grid.default_ac_location


def _trial_pm(session: Session, table: pd.DataFrame) -> pd.DataFrame:
    pm = session.pm
    return pm[pm["trial"].isin(table["trial"]) & np.isfinite(pm["t"])]


def _tensors(session: Session, table: pd.DataFrame, stats: pd.DataFrame, grid: GridSpec,
             size: str, t_s: np.ndarray, step_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Excess (N, C, T) and delta (N, C), ug/m3, of the trials of one session."""
    cells = {s["id"]: grid.cell(*s["cell"]) for s in session.testbed_meta["sensors"]}
    n, c, t = len(table), grid.n_cells, t_s.size
    slot = pd.Series(np.arange(n), index=table["trial"].to_numpy())
    stats = stats[stats["sensor"].isin(cells)]
    baseline = stats.set_index(["trial", "sensor"])["baseline"]

    pm = _trial_pm(session, table)
    pm = pm[pm["sensor"].isin(cells)]
    where = pd.MultiIndex.from_arrays([pm["trial"].to_numpy(), pm["sensor"].to_numpy()])
    value = pm[size].to_numpy(dtype=float) - baseline.reindex(where).to_numpy(dtype=float)
    k = np.floor((pm["t"].to_numpy() + step_s / 2) / step_s).astype(np.int64)
    i = pm["trial"].map(slot).to_numpy()
    j = pm["sensor"].map(cells).to_numpy()
    excess = _bin_mean((i * c + j) * t + k, value, (k >= 0) & (k < t), n * c * t)

    i = stats["trial"].map(slot).to_numpy()
    j = stats["sensor"].map(cells).to_numpy()
    delta = _bin_mean(i * c + j, stats["delta"].to_numpy(dtype=float), np.ones(len(i), bool),
                      n * c)
    return excess.reshape(n, c, t), delta.reshape(n, c)


def _bin_mean(pos: np.ndarray, value: np.ndarray, keep: np.ndarray, size: int) -> np.ndarray:
    """Mean of ``value`` per bin ``pos`` (finite values where ``keep``); NaN for empty bins."""
    ok = keep & np.isfinite(value)
    sums = np.bincount(pos[ok], weights=value[ok], minlength=size)
    counts = np.bincount(pos[ok], minlength=size)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


# ---- features -----------------------------------------------------------------------------
def global_features(conditions: pd.DataFrame, grid: GridSpec, t_s: np.ndarray) -> np.ndarray:
    """(N, T, Fg) float32 per trial and time: one-hot cough cell (C), orientation (4: N, E, S,
    W), one-hot purifier cell (C, zeros when off), purifier fan / top level, AC power (0/1),
    AC fan flow / the top fan's flow, one-hot AC location (sorted ``grid.ac_locations``),
    ``t / t_s[-1]`` and the time since the last cough so far / ``t_s[-1]``."""
    static = _static_global(conditions, grid)
    time = _time_features(conditions, np.asarray(t_s, dtype=float))
    n, t = time.shape[:2]
    return np.concatenate([np.broadcast_to(static[:, None, :], (n, t, static.shape[1])), time],
                          axis=2).astype(np.float32)


def node_features(conditions: pd.DataFrame, grid: GridSpec, t_s: np.ndarray) -> np.ndarray:
    """(N, T, C, Fn) float32 per trial, time and cell: is-cough-cell, is the cell the cough
    faces, is-purifier-cell * fan / top level, distance from the cell centre to the AC outlet /
    the room's floor diagonal, then the :func:`global_features` broadcast over cells."""
    per_cell = _node_static(conditions, grid)  # (N, C, 4)
    g = global_features(conditions, grid, t_s)  # (N, T, Fg)
    n, t, fg = g.shape
    c = grid.n_cells
    return np.concatenate([np.broadcast_to(per_cell[:, None], (n, t, c, per_cell.shape[2])),
                           np.broadcast_to(g[:, :, None, :], (n, t, c, fg))],
                          axis=3).astype(np.float32)


def _static_global(conditions: pd.DataFrame, grid: GridSpec) -> np.ndarray:
    n, c = len(conditions), grid.n_cells
    locations = list(grid.ac_locations)
    top_fan = max(grid.ac_fans_m3_h.values(), default=1.0)
    out = np.zeros((n, 2 * c + 4 + 3 + len(locations)), np.float64)
    for k, r in enumerate(conditions.itertuples(index=False)):
        out[k, grid.cell(r.cough_row, r.cough_col)] = 1.0
        out[k, c + ORIENTATIONS.index(r.orientation)] = 1.0
        if r.purifier_fan > 0:
            out[k, c + 4 + grid.cell(r.purifier_row, r.purifier_col)] = 1.0
        base = 2 * c + 4
        out[k, base] = r.purifier_fan / grid.purifier_levels
        out[k, base + 1] = float(r.ac_power)
        out[k, base + 2] = grid.ac_fans_m3_h.get(r.ac_fan, 0.0) / top_fan if r.ac_power else 0.0
        if r.ac_location in locations:
            out[k, base + 3 + locations.index(r.ac_location)] = 1.0
    return out


def _time_features(conditions: pd.DataFrame, t_s: np.ndarray) -> np.ndarray:
    horizon = float(t_s[-1]) if t_s.size and t_s[-1] > 0 else 1.0
    n = len(conditions)
    out = np.zeros((n, t_s.size, 2))
    out[:, :, 0] = t_s / horizon
    for k, times in enumerate(conditions["cough_times_s"]):
        coughs = np.sort(np.asarray(times, dtype=float))
        last = np.searchsorted(coughs, t_s, side="right") - 1
        since = np.where(last >= 0, t_s - coughs[np.maximum(last, 0)], 0.0)
        out[k, :, 1] = since / horizon
    return out


def _node_static(conditions: pd.DataFrame, grid: GridSpec) -> np.ndarray:
    n, c = len(conditions), grid.n_cells
    out = np.zeros((n, c, 4))
    centres = np.array([grid.cell_center_m(i) for i in range(c)])
    diagonal = float(np.hypot(grid.room_m[0], grid.room_m[1])) or 1.0
    for k, r in enumerate(conditions.itertuples(index=False)):
        out[k, grid.cell(r.cough_row, r.cough_col), 0] = 1.0
        faced = grid.faced_cell(r.cough_row, r.cough_col, r.orientation)
        if faced is not None:
            out[k, faced, 1] = 1.0
        if r.purifier_fan > 0:
            out[k, grid.cell(r.purifier_row, r.purifier_col), 2] = \
                r.purifier_fan / grid.purifier_levels
        xy = grid.ac_positions_m.get(r.ac_location)
        if xy is not None:
            out[k, :, 3] = np.hypot(centres[:, 0] - xy[0], centres[:, 1] - xy[1]) / diagonal
    return out
