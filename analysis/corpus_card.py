"""The corpus' spread for its dataset card: the MRT distribution and what the conditions explain.

    python analysis/corpus_card.py [--corpus corpus] [--card datasets/sample/README.md]

For every session of the corpus (``make corpus``): each trial's mean residence time per sensor
and for the room mean (``aerosafe analyze``'s, PM2.5), then

- the distribution per sensor and for the room (median, 5-95 % and quartiles, how many
  curves returned to baseline within the record);
- the share of the room MRT's variance the conditions explain, two ways:
  ``repeats``: over the conditions run more than once, 1 - (pooled variance between repeats
  of one condition) / (variance over all those trials), the share a perfect model of the
  conditions could explain; ``additive``: R2 (and adjusted) of a least-squares fit on one-hot
  conditions (AC setting, purifier cell, purifier fan, furniture, cough cell, heading), which
  a model without interactions reaches.

Writes ``analysis/results/corpus.{md,json,png}`` and rewrites the card's section between
``<!-- corpus-stats -->`` and ``<!-- /corpus-stats -->``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "analysis" / "results"
MARK = ("<!-- corpus-stats -->", "<!-- /corpus-stats -->")
FACTORS = ("ac", "purifier", "purifier_fan", "layout", "cough_cell", "orientation")


def residence(session_dir: Path) -> pd.DataFrame:
    """One row per (trial, sensor incl. room): ``mrt_s`` and whether the curve returned,
    with the trial's conditions."""
    from aerosafe_daq.recording import Session
    from aerosafe_daq.residence.analyze import analyze_pm

    session = Session(session_dir)
    pm = session.pm[["session", "trial", "sensor", "t", "pm2_5"]]
    rows = analyze_pm(pm)[["trial", "sensor", "mrt_s", "returned"]]
    trials = session.trials
    trials = trials[trials["status"] == "done"].copy()
    trials["ac"] = np.where(trials["ac_power"], trials["ac_fan"].astype(str) + "@"
                            + trials["ac_location"].astype(str), "off")
    trials["purifier"] = np.where(trials["purifier_row"].isna(), "off",
                                  trials["purifier_row"].astype("Int64").astype(str) + ","
                                  + trials["purifier_col"].astype("Int64").astype(str))
    trials["purifier_fan"] = trials["purifier_fan"].fillna(0).astype(int).astype(str)
    trials["cough_cell"] = (trials["cough_row"].astype(str) + ","
                            + trials["cough_col"].astype(str))
    trials["condition"] = trials[list(FACTORS)].astype(str).agg("|".join, axis=1)
    keep = ["trial", "condition", *FACTORS]
    out = rows.merge(trials[keep], on="trial")
    out.insert(0, "session", session_dir.name)
    return out


def distribution(values: pd.Series) -> dict[str, float]:
    v = values.dropna().to_numpy(dtype=float)
    if v.size == 0:
        return {"n": 0}
    q = np.percentile(v, [5, 25, 50, 75, 95])
    return {"n": int(v.size), "mean": float(v.mean()), "sd": float(v.std(ddof=1)) if v.size > 1
            else 0.0, "p5": q[0], "p25": q[1], "median": q[2], "p75": q[3], "p95": q[4]}


def repeat_share(room: pd.DataFrame) -> dict[str, float]:
    """Share of the MRT variance of repeated conditions that lies between conditions."""
    groups = room.dropna(subset=["mrt_s"]).groupby("condition")["mrt_s"]
    sizes = groups.size()
    repeated = sizes[sizes > 1].index
    if len(repeated) < 2:
        return {"conditions": int(len(repeated))}
    sub = room[room["condition"].isin(repeated)].dropna(subset=["mrt_s"])
    within = sub.groupby("condition")["mrt_s"].var(ddof=1)
    dof = sub.groupby("condition").size() - 1
    pooled = float((within * dof).sum() / dof.sum())
    total = float(sub["mrt_s"].var(ddof=1))
    return {"conditions": int(len(repeated)), "trials": int(len(sub)),
            "repeat_sd_s": pooled ** 0.5, "total_sd_s": total ** 0.5,
            "share_explained": 1 - pooled / total if total > 0 else float("nan")}


def additive_share(room: pd.DataFrame) -> dict[str, float]:
    """R2 of room MRT on one-hot conditions (least squares), and adjusted for their number."""
    sub = room.dropna(subset=["mrt_s"])
    x = pd.get_dummies(sub[list(FACTORS)].astype(str), drop_first=True).to_numpy(float)
    x = np.column_stack([np.ones(len(sub)), x])
    y = sub["mrt_s"].to_numpy(float)
    beta, *_ = np.linalg.lstsq(x, y, rcond=None)
    resid = y - x @ beta
    ss_res, ss_tot = float(resid @ resid), float(((y - y.mean()) ** 2).sum())
    n, p = x.shape
    r2 = 1 - ss_res / ss_tot
    adjusted = 1 - (1 - r2) * (n - 1) / (n - p) if n > p else float("nan")
    return {"trials": int(n), "terms": int(p - 1), "r2": r2, "r2_adjusted": adjusted}


def summarize(frame: pd.DataFrame) -> dict:
    out: dict = {}
    for session, part in frame.groupby("session", sort=False):
        room = part[part["sensor"] == "room"]
        sensors = {s: distribution(g["mrt_s"]) for s, g in part.groupby("sensor")
                   if s != "room"}
        out[session] = {
            "trials": int(room["trial"].nunique()),
            "room": distribution(room["mrt_s"]),
            "returned_share": float(part["returned"].mean()),
            "sensors": sensors,
            "by_ac": {k: distribution(g["mrt_s"]) for k, g in room.groupby("ac")},
            "repeats": repeat_share(room),
            "additive": additive_share(room) if room["mrt_s"].notna().sum() > 20 else {},
        }
    return out


def _f(x, digits=0) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def markdown(stats: dict) -> str:
    lines = []
    for session, s in stats.items():
        r = s["room"]
        lines += [f"**{session}** ({s['trials']} trials; {s['returned_share']:.0%} of the "
                  "curves back to baseline within the record). Room MRT: median "
                  f"{_f(r.get('median'))} s, quartiles {_f(r.get('p25'))}-{_f(r.get('p75'))} s, "
                  f"5-95 % {_f(r.get('p5'))}-{_f(r.get('p95'))} s.", ""]
        lines += ["| | trials | median MRT s | 5-95 % s |", "|---|---:|---:|---:|"]
        for name, d in [*(("AC " + k, v) for k, v in s["by_ac"].items()),
                        *s["sensors"].items()]:
            lines.append(f"| {name} | {d.get('n', 0)} | {_f(d.get('median'))} | "
                         f"{_f(d.get('p5'))}-{_f(d.get('p95'))} |")
        rep, add = s["repeats"], s["additive"]
        if "share_explained" in rep:
            lines += ["", f"Repeats: {rep['conditions']} conditions run more than once "
                      f"({rep['trials']} trials) differ by {_f(rep['repeat_sd_s'])} s (sd) "
                      f"between repeats against {_f(rep['total_sd_s'])} s over them: the "
                      f"conditions explain {rep['share_explained']:.0%} of their room-MRT "
                      "variance, the run-to-run spread the rest."]
        if add:
            lines += ["", f"An additive fit of room MRT on the conditions ({add['terms']} "
                      f"one-hot terms, {add['trials']} trials) explains R2 = {add['r2']:.2f} "
                      f"(adjusted {add['r2_adjusted']:.2f})."]
        lines.append("")
    return "\n".join(lines)


def figure(frame: pd.DataFrame, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sessions = list(dict.fromkeys(frame["session"]))
    fig, axes = plt.subplots(1, len(sessions), figsize=(4.2 * len(sessions), 3.4),
                             squeeze=False)
    for ax, session in zip(axes[0], sessions, strict=True):
        room = frame[(frame["session"] == session) & (frame["sensor"] == "room")]
        for ac, g in room.groupby("ac"):
            ax.hist(g["mrt_s"].dropna(), bins=20, alpha=0.55, label=f"AC {ac}")
        ax.set(title=session, xlabel="room MRT (s)", ylabel="trials")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_card(card: Path, text: str) -> None:
    body = card.read_text()
    start, end = body.find(MARK[0]), body.find(MARK[1])
    if start < 0 or end < start:
        raise SystemExit(f"error: {card} has no {MARK[0]} ... {MARK[1]} section to fill")
    card.write_text(body[:start + len(MARK[0])] + "\n" + text + body[end:])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--corpus", type=Path, default=ROOT / "corpus")
    ap.add_argument("--card", type=Path, default=ROOT / "datasets" / "sample" / "README.md")
    ap.add_argument("--no-card", action="store_true", help="leave the card as it is")
    args = ap.parse_args(argv)
    sessions = sorted(p.parent for p in args.corpus.glob("*/trials.parquet"))
    if not sessions:
        print(f"error: {args.corpus} holds no session; run make corpus first", file=sys.stderr)
        return 2
    frame = pd.concat([residence(s) for s in sessions], ignore_index=True)
    stats = summarize(frame)
    text = markdown(stats)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "corpus.md").write_text("# The corpus' spread\n\n" + text)
    (RESULTS / "corpus.json").write_text(json.dumps(stats, indent=2, default=float) + "\n")
    figure(frame, RESULTS / "corpus.png")
    if not args.no_card:
        write_card(args.card, text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
