"""The session overview of ``aerosafe report``: one page, as Markdown and as HTML, with PNGs.

In the report folder: ``overview.md`` and ``overview.html`` (the same page; the HTML opens in
any browser), and under ``overview/``:

- ``layout.png``: the testbed from above (grid cells, sensors, furniture of every layout, the
  AC at each of its places with its jet, outlets, the exhaust, the microphones, the rovers at
  home with their heading);
- ``curves.png``: one panel per trial, every sensor's curve and the room mean (log scale)
  against the time from the cough;
- ``residence-map.png``: one 3 x 3 map per trial of each cell's MRT (the time from the cough
  until its curve stays back within its baseline band), the cough cell and heading in red, the
  purifier's cell marked ``P``; ``not back`` where the curve never returned in its record.
"""

from __future__ import annotations

import html
import math
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..protocol.testbed import Testbed
from .figures import pyplot
from .rerun_scene import AGENT_COLORS, SENSOR_COLORS
from .residence import fmt_number
from .tracks import HEADING_VECTORS

FIGURES_DIR = "overview"
PANEL_COLUMNS = 3
"""Trials side by side in the per-trial figures."""
_FURNITURE = "#96704a"
_CONDITION_COLUMNS = ("trial", "cough", "AC", "purifier", "layout", "status", "peak ug/m3",
                      "MRT s", "returned")


def write_overview(meta: dict[str, Any], trials: pd.DataFrame, pm: pd.DataFrame,
                   result: pd.DataFrame, folder: Path, *, size: str = "pm2_5") -> list[Path]:
    """The three figures (in ``folder/overview/``), then ``overview.md`` and ``overview.html``
    in ``folder``; returns their paths.

    ``meta`` is the session's ``session.json``, ``trials`` its trials table, ``pm`` its samples
    and ``result`` their residence table (``aerosafe analyze``); ``size`` the PM field shown.
    """
    from .tracks import session_testbed

    images = folder / FIGURES_DIR
    images.mkdir(parents=True, exist_ok=True)
    testbed = session_testbed(meta)
    figures = [plot_layout(testbed, images / "layout.png"),
               plot_trial_curves(pm, trials, images / "curves.png", size=size),
               plot_residence_maps(result, trials, testbed, images / "residence-map.png")]
    blocks = _page(meta, testbed, trials, result, figures, size)
    md, page = folder / "overview.md", folder / "overview.html"
    md.write_text(_markdown(blocks))
    page.write_text(_html(blocks, title=f"Session {meta.get('session', '')}"))
    return [*figures, md, page]


# ---- figures --------------------------------------------------------------------------------
def plot_layout(testbed: Testbed, path: Path) -> Path:
    """The testbed seen from above, north up, to a PNG."""
    plt = pyplot()
    from matplotlib.patches import Rectangle

    x, y, _ = testbed.room.size_m
    fig, ax = plt.subplots(figsize=(6.4, 6.4 * y / x + 0.6), dpi=110)
    ax.add_patch(Rectangle((0, 0), x, y, fill=False, lw=2, color="black"))
    dx, dy = testbed.cell_size_m
    for c in range(1, testbed.grid.cols):
        ax.axvline(c * dx, color="grey", lw=0.6, ls="--")
    for r in range(1, testbed.grid.rows):
        ax.axhline(r * dy, color="grey", lw=0.6, ls="--")
    for row, col in testbed.cells():
        ax.text(col * dx + 0.04, row * dy + 0.04, f"[{row},{col}]", fontsize=7, color="grey")
    for layout in testbed.layout_names:
        extra = layout != "base"
        for item in (testbed.layouts[layout] if extra else testbed.furniture):
            w, h = item.max_m[0] - item.min_m[0], item.max_m[1] - item.min_m[1]
            ax.add_patch(Rectangle(item.min_m[:2], w, h, color=_FURNITURE, alpha=0.35 if extra
                                   else 0.8, hatch="//" if extra else None, fill=True))
            ax.text(item.min_m[0] + w / 2, item.min_m[1] + h / 2,
                    item.name + (f"\n({layout})" if extra else ""), ha="center", va="center",
                    fontsize=6.5)
    _draw_ac(ax, testbed)
    for i, sensor in enumerate(testbed.sensors):
        sx, sy, _ = testbed.sensor_position_m(sensor)
        ax.plot(sx, sy, "o", color="#1f77b4", ms=7, label="PM sensor" if i == 0 else None)
        ax.text(sx, sy - 0.13, sensor.id, ha="center", fontsize=7)
    for i, outlet in enumerate(testbed.outlets):
        ox, oy = testbed.cell_center_m(tuple(outlet.cell))
        ax.plot(ox, oy + 0.28, "s", color="#3c3cc8", ms=6,
                label="wall outlet (its cell)" if i == 0 else None)
        ax.text(ox, oy + 0.36, outlet.name, ha="center", fontsize=6.5, color="#3c3cc8")
    if testbed.exhaust is not None:
        ex, ey, _ = testbed.exhaust.position_m
        ax.plot(ex, ey, "x", color="black", ms=8, label="exhaust")
    if testbed.microphone is not None:
        mx, my, _ = testbed.microphone.position_m
        ax.plot(mx, my, "o", mfc="none", color="black", ms=11, label="microphone array")
    _draw_agents(ax, testbed)
    ax.set_xlim(-0.1, x + 0.1)
    ax.set_ylim(-0.1, y + 0.1)
    ax.set_aspect("equal")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, fontsize=7,
              frameon=False)
    ax.set_xlabel("x, east (m)")
    ax.set_ylabel("y, north (m)")
    ax.set_title(f"{testbed.name}: {x:g} x {y:g} x {testbed.room.size_m[2]:g} m, "
                 f"{testbed.grid.rows} x {testbed.grid.cols} cells", fontsize=10)
    return _save(plt, fig, path)


def _draw_ac(ax, testbed: Testbed) -> None:
    if testbed.ac is None:
        return
    for name, place in testbed.ac.locations.items():
        px, py, _ = place.position_m
        vx, vy, _ = HEADING_VECTORS[place.direction]
        default = name == testbed.ac.default_location
        ax.plot(px, py, "s", color="#4682b4", ms=12, alpha=1.0 if default else 0.45,
                label="AC and its jet (faint: another place)" if default else None)
        ax.annotate("", xy=(px + 0.5 * vx, py + 0.5 * vy), xytext=(px, py),
                    arrowprops={"arrowstyle": "->", "color": "#4682b4", "lw": 1.5})
        ax.text(px + 0.1 * vy + 0.1 * vx, py - 0.1 * vx + 0.1 * vy, name, fontsize=6.5,
                color="#4682b4", ha="left", va="center")


def _draw_agents(ax, testbed: Testbed) -> None:
    for agent, home in testbed.agents.items():
        hx, hy = testbed.cell_center_m(tuple(home.home))
        vx, vy, _ = HEADING_VECTORS[home.heading]
        rgb = tuple(v / 255 for v in AGENT_COLORS.get(agent, (0, 0, 0)))
        ax.plot(hx - 0.22, hy - 0.2, "D", color=rgb, ms=8, label=f"{agent} rover at home")
        ax.annotate("", xy=(hx - 0.22 + 0.25 * vx, hy - 0.2 + 0.25 * vy),
                    xytext=(hx - 0.22, hy - 0.2), arrowprops={"arrowstyle": "->", "color": rgb})


def plot_trial_curves(pm: pd.DataFrame, trials: pd.DataFrame, path: Path, *,
                      size: str = "pm2_5") -> Path:
    """One panel per trial: each sensor's ``size`` and the room mean against ``t``."""
    plt = pyplot()
    rows = pm.dropna(subset=["t"])
    numbers = sorted(rows["trial"].unique())
    fig, axes = _panels(plt, len(numbers), height=2.6)
    sensors = sorted(rows["sensor"].unique())
    conditions = trials.set_index("trial") if not trials.empty else None
    for ax, trial in zip(axes, numbers, strict=False):
        curve = rows[rows["trial"] == trial]
        for sensor, own in curve.groupby("sensor"):
            rgb = tuple(v / 255 for v in SENSOR_COLORS[sensors.index(sensor)
                                                        % len(SENSOR_COLORS)])
            ax.plot(own["t"], own[size].clip(lower=0.1), lw=0.7, color=rgb,
                    label=str(sensor) if trial == numbers[0] else None)
        mean = curve.assign(t=curve["t"].round()).groupby("t")[size].mean()
        ax.plot(mean.index, mean.clip(lower=0.1).values, color="black", lw=1.6,
                label="room mean" if trial == numbers[0] else None)
        ax.axvline(0, color="grey", lw=0.6)
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.set_title(_title(trial, conditions), fontsize=7.5)
        ax.tick_params(labelsize=7)
    for ax in axes[len(numbers):]:
        ax.set_visible(False)
    label = size.replace("_", ".").upper()
    fig.supxlabel("time from the cough (s)", fontsize=9)
    fig.supylabel(f"{label} (ug/m3, log)", fontsize=9)
    if numbers:
        axes[0].legend(loc="upper right", ncol=2, fontsize=6)
    fig.tight_layout()
    return _save(plt, fig, path)


def plot_residence_maps(result: pd.DataFrame, trials: pd.DataFrame, testbed: Testbed,
                        path: Path) -> Path:
    """One 3 x 3 map of MRT (s) by cell per trial, north up, on one colour scale."""
    plt = pyplot()
    numbers = sorted(result["trial"].unique())
    fig, axes = _panels(plt, len(numbers), height=2.9, width=3.0)
    cell_of = {s.id: tuple(s.cell) for s in testbed.sensors}
    rows, cols = testbed.grid.rows, testbed.grid.cols
    top = float(np.nanmax(result["mrt_s"].to_numpy(dtype=float))) \
        if result["mrt_s"].notna().any() else 1.0
    conditions = trials.set_index("trial") if not trials.empty else None
    cmap = plt.get_cmap("viridis").with_extremes(bad="#dddddd")  # a curve that never came back
    image = None
    for ax, trial in zip(axes, numbers, strict=False):
        grid, text = _mrt_grid(result[result["trial"] == trial], cell_of, rows, cols)
        image = ax.imshow(grid, origin="lower", cmap=cmap, vmin=0, vmax=top,
                          extent=(-0.5, cols - 0.5, -0.5, rows - 0.5))
        for (row, col), label in text.items():
            light = math.isnan(grid[row, col]) or grid[row, col] < 0.6 * top
            ax.text(col, row, label, ha="center", va="center", fontsize=7.5,
                    color="white" if light and not math.isnan(grid[row, col]) else "black")
        _mark_conditions(ax, conditions, trial)
        ax.set_xticks(range(cols))
        ax.set_yticks(range(rows))
        ax.tick_params(labelsize=7)
        ax.set_title(_title(trial, conditions), fontsize=7.5)
    for ax in axes[len(numbers):]:
        ax.set_visible(False)
    fig.supxlabel("column (west to east)", fontsize=9)
    fig.supylabel("row (south to north)", fontsize=9)
    fig.tight_layout(rect=(0, 0, 0.9, 1))
    if image is not None:
        bar = fig.add_axes((0.92, 0.15, 0.02, 0.7))
        fig.colorbar(image, cax=bar).set_label("MRT (s)", fontsize=8)
    return _save(plt, fig, path)


def _mrt_grid(rows: pd.DataFrame, cell_of: dict[str, tuple[int, int]], n_rows: int,
              n_cols: int) -> tuple[np.ndarray, dict[tuple[int, int], str]]:
    """MRT by cell (the mean where a cell has several sensors) and each cell's label."""
    grid = np.full((n_rows, n_cols), np.nan)
    text: dict[tuple[int, int], str] = {}
    by_cell: dict[tuple[int, int], list[Any]] = {}
    for r in rows.itertuples():
        if r.sensor in cell_of:
            by_cell.setdefault(cell_of[r.sensor], []).append(r)
    for (row, col), found in by_cell.items():
        back = [float(r.mrt_s) for r in found if r.returned and not pd.isna(r.mrt_s)]
        if back:
            grid[row, col] = float(np.mean(back))
            text[(row, col)] = f"{grid[row, col]:.0f} s"
        else:
            text[(row, col)] = "not back"
    return grid, text


def _mark_conditions(ax, conditions: pd.DataFrame | None, trial: int) -> None:
    if conditions is None or trial not in conditions.index:
        return
    c = conditions.loc[trial]
    if not pd.isna(c.get("cough_row")):
        row, col = int(c["cough_row"]), int(c["cough_col"])
        ax.add_patch(_square(row, col, "#d62728"))
        vx, vy, _ = HEADING_VECTORS.get(str(c["orientation"])[:1], (0.0, 1.0, 0.0))
        ax.annotate("", xy=(col + 0.42 * vx, row + 0.42 * vy), xytext=(col, row),
                    arrowprops={"arrowstyle": "->", "color": "#d62728", "lw": 1.4})
    if not pd.isna(c.get("purifier_row")):
        ax.text(int(c["purifier_col"]) + 0.32, int(c["purifier_row"]) + 0.3, "P",
                fontsize=8, fontweight="bold", color="#14a096", ha="center", va="center")


def _square(row: int, col: int, color: str):
    from matplotlib.patches import Rectangle

    return Rectangle((col - 0.5, row - 0.5), 1, 1, fill=False, lw=2, color=color)


def _panels(plt, count: int, *, height: float, width: float = 4.0):
    cols = max(1, min(PANEL_COLUMNS, count))
    rows = max(1, math.ceil(count / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, height * rows + 0.6), dpi=100,
                             squeeze=False)
    return fig, list(axes.ravel())


def _title(trial: int, conditions: pd.DataFrame | None) -> str:
    if conditions is None or trial not in conditions.index:
        return f"trial {trial}"
    return f"trial {trial}: " + ", ".join(_condition(conditions.loc[trial])[:3])


def _condition(c: pd.Series) -> list[str]:
    """cough, AC, purifier, layout of a trials-table row, as short texts."""
    cough = (f"cough [{int(c['cough_row'])},{int(c['cough_col'])}] {c['orientation']}"
             if not pd.isna(c.get("cough_row")) else "no cough")
    ac = f"AC {c['ac_fan']}" if bool(c.get("ac_power")) else "AC off"
    if bool(c.get("ac_power")) and isinstance(c.get("ac_location"), str):
        ac += f"@{c['ac_location']}"
    purifier = (f"purifier [{int(c['purifier_row'])},{int(c['purifier_col'])}] "
                f"f{int(c['purifier_fan'])}" if not pd.isna(c.get("purifier_row"))
                else "purifier off")
    return [cough, ac, purifier, str(c.get("layout") or "base")]


def _save(plt, fig, path: Path) -> Path:
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


# ---- the page -------------------------------------------------------------------------------
def _page(meta: dict[str, Any], testbed: Testbed, trials: pd.DataFrame, result: pd.DataFrame,
          figures: list[Path], size: str) -> list[tuple]:
    """The page as blocks: ("h1" | "h2" | "p", text), ("img", file, alt), ("table", head,
    rows)."""
    session = meta.get("session", "")
    protocol = (meta.get("protocol") or {}).get("name", "")
    done = int((trials["status"] == "done").sum()) if "status" in trials else 0
    label = size.replace("_", ".").upper()
    room = result[result["sensor"] == "room"].set_index("trial")
    rows = []
    for _, c in trials.sort_values("trial").iterrows():
        r = room.loc[c["trial"]] if c["trial"] in room.index else None
        rows.append([str(c["trial"]), *_condition(c), str(c.get("status", "")),
                     fmt_number(None if r is None else float(r["peak"]), 0),
                     fmt_number(None if r is None else float(r["mrt_s"]), 0),
                     "-" if r is None else ("yes" if r["returned"] else "no")])
    return [
        ("h1", f"Session {session}"),
        ("p", f"Protocol {protocol or '-'} on testbed {testbed.name}; {done} of {len(trials)} "
              f"trials done; from {_when(meta.get('start'))} to {_when(meta.get('end'))}; "
              f"operator {meta.get('operator') or '-'}, seed {meta.get('seed', '-')}."),
        ("h2", "The testbed"),
        ("img", f"{FIGURES_DIR}/{figures[0].name}", "testbed layout from above"),
        ("h2", f"Every trial's {label}"),
        ("p", "Each sensor's curve (colours) and the room mean (black), log scale, against the "
              "time from the trial's first cough."),
        ("img", f"{FIGURES_DIR}/{figures[1].name}", f"{label} curves per trial"),
        ("h2", "Residence time by cell"),
        ("p", "MRT: the time from the cough until the cell's curve stays within its baseline "
              "band (baseline +- delta, the paper's definition); 'not back' where it never "
              "did in the record. Red: the cough's cell and heading; P: the purifier."),
        ("img", f"{FIGURES_DIR}/{figures[2].name}", "MRT map per trial"),
        ("h2", "Trials"),
        ("p", f"Peak and MRT of the room mean ({label})."),
        ("table", list(_CONDITION_COLUMNS), rows),
    ]


def _when(iso: str | None) -> str:
    """``2026-12-14T23:48:49.421075787+00:00`` as ``2026-12-14 23:48:49 UTC``."""
    return f"{iso[:19].replace('T', ' ')} UTC" if iso else "-"


def _markdown(blocks: list[tuple]) -> str:
    lines: list[str] = []
    for block in blocks:
        kind = block[0]
        if kind in ("h1", "h2"):
            lines += [("# " if kind == "h1" else "## ") + block[1], ""]
        elif kind == "p":
            lines += [block[1], ""]
        elif kind == "img":
            lines += [f"![{block[2]}]({block[1]})", ""]
        elif kind == "table":
            lines += ["| " + " | ".join(block[1]) + " |", "|---" * len(block[1]) + "|"]
            lines += ["| " + " | ".join(row) + " |" for row in block[2]] + [""]
    return "\n".join(lines)


_CSS = ("body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;"
        "color:#222}img{max-width:100%;border:1px solid #ddd}table{border-collapse:collapse;"
        "font-size:0.9em}td,th{border:1px solid #ccc;padding:0.25em 0.6em;text-align:left}"
        "th{background:#f2f2f2}h2{margin-top:1.6em}")


def _html(blocks: list[tuple], *, title: str) -> str:
    out = [f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}"
           f"</title><style>{_CSS}</style></head><body>"]
    for block in blocks:
        kind = block[0]
        if kind in ("h1", "h2", "p"):
            out.append(f"<{kind}>{html.escape(block[1])}</{kind}>")
        elif kind == "img":
            out.append(f"<p><img src='{html.escape(block[1])}' alt='{html.escape(block[2])}'>"
                       "</p>")
        elif kind == "table":
            head = "".join(f"<th>{html.escape(h)}</th>" for h in block[1])
            body = "".join("<tr>" + "".join(f"<td>{html.escape(v)}</td>" for v in row)
                           + "</tr>" for row in block[2])
            out.append(f"<table><tr>{head}</tr>{body}</table>")
    out.append("</body></html>")
    return "\n".join(out)
