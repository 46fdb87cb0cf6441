"""Regenerate the models' training corpus on the simulated testbed, then its shipped sample.

    python analysis/make_corpus.py [--out corpus] [--sample datasets/sample] [--no-sample]
    make corpus

Runs ``aerosafe run protocols/grid-sweep.yaml`` (372 trials, about 15 min on 2 cores),
``aerosafe run protocols/adaptation.yaml`` (16 trials under four setups) and ``aerosafe run
protocols/risk-sweep.yaml`` (72 trials of the respiratory aerosol) into ``OUT/grid-sweep``,
``OUT/adaptation`` and ``OUT/risk-sweep``, on the sim profile with a real testbed's run-to-run
spread (``variability: testbed``, written to ``OUT/devices-corpus.yaml``). The adaptation
protocol's ``prompt:`` steps (furniture added, AC moved, fan changed) go on by themselves on the
all-simulated testbed: ``aerosafe run`` prints ``prompt (simulated testbed, going on): ...``
(docs/running.md, Prompts).

Idempotent: a session whose ledger shows every trial done is skipped; one that was stopped or
crashed is carried on with ``aerosafe run --resume`` (which also recovers a torn recording);
a folder that holds something else is refused. Then the sample is written from the corpus
(``--sample-only`` writes only that): the chosen trials' rows of each session, PM2.5 kept and
the other PM columns nulled, no MCAP; see datasets/sample/README.md.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

REPO = Path(__file__).resolve().parents[1]
PROTOCOLS = ("grid-sweep", "adaptation", "risk-sweep")
SAMPLED = ("grid-sweep", "adaptation")
"""The sessions the shipped sample cuts: the fog ones (the models take no aerosol feature, so
risk-sweep's respiratory trials stay in the full corpus)."""
SPREAD = "testbed"
"""The run-to-run spread the corpus is made with (sim.twin.TESTBED_SPREAD)."""
OPERATOR = "analysis/make_corpus.py"
KEPT_PM = ("pm2_5",)
"""PM columns the sample keeps; the others are null (the models use PM2.5)."""
SAMPLE_SEED = 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=REPO / "corpus",
                    help="corpus folder (default: corpus/ in the repository, git-ignored)")
    ap.add_argument("--sample", type=Path, default=REPO / "aerosafe_daq" / "examples" / "sample",
                    help="where to write the sample (default: aerosafe_daq/examples/sample, "
                    "which datasets/sample links to)")
    ap.add_argument("--no-sample", action="store_true", help="run the corpus only")
    ap.add_argument("--sample-only", action="store_true",
                    help="write the sample from an existing corpus, run nothing")
    ap.add_argument("--per-purifier-cell", type=int, default=4,
                    help="grid-sweep purifier trials kept per purifier cell (default 4)")
    ap.add_argument("--calibration", type=Path, default=None,
                    help="a twin calibration (aerosafe sim calibrate) the sim runs with")
    args = ap.parse_args(argv)
    try:
        if not args.sample_only:
            code = make_corpus(args.out, args.calibration)
            if code:
                return code
        if not args.no_sample:
            write_sample(args.out, args.sample, per_purifier_cell=args.per_purifier_cell)
    except CorpusError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


class CorpusError(Exception):
    """Something in the way of the corpus, said in one line."""


# --- the corpus -----------------------------------------------------------------------------

def session_state(folder: Path, n_trials: int) -> str:
    """``new``, ``complete`` or ``partial`` (a session to resume); CorpusError otherwise."""
    from aerosafe_daq.orchestrator.ledger import LEDGER_NAME, Ledger

    if not folder.exists() or (folder.is_dir() and not any(folder.iterdir())):
        return "new"
    if not (folder / LEDGER_NAME).is_file():
        raise CorpusError(f"{folder} exists but holds no session (no {LEDGER_NAME}); move it "
                          "away or choose another --out")
    todo = Ledger(folder).state.unfinished(list(range(n_trials)))
    return "partial" if todo or not (folder / "trials.parquet").is_file() else "complete"


def corpus_profile(out: Path, calibration: Path | None) -> Path:
    """protocols/devices/sim.yaml with the twin taking the corpus' run-to-run spread (and
    ``calibration`` when given), in ``out``."""
    from ruamel.yaml import YAML

    from aerosafe_daq.sim.twin import CalibrationError, load_calibration

    yaml = YAML()
    profile = yaml.load((REPO / "protocols" / "devices" / "sim.yaml").read_text())
    profile["sensors"]["*"]["variability"] = SPREAD
    if calibration is not None:
        try:
            load_calibration(calibration)
        except CalibrationError as exc:
            raise CorpusError(str(exc)) from None
        profile["sensors"]["*"]["calibration"] = str(calibration.resolve())
    path = out / "devices-corpus.yaml"
    with path.open("w") as handle:
        yaml.dump(profile, handle)
    return path


def make_corpus(out: Path, calibration: Path | None = None) -> int:
    from aerosafe_daq.protocol import load_protocol

    out.mkdir(parents=True, exist_ok=True)
    aerosafe = [sys.executable, "-m", "aerosafe_daq"]
    devices = ["--devices", str(corpus_profile(out, calibration))]
    for k, name in enumerate(PROTOCOLS, 1):
        protocol, folder = REPO / "protocols" / f"{name}.yaml", out / name
        n = len(load_protocol(protocol).trials)
        state = session_state(folder, n)
        head = f"[{k}/{len(PROTOCOLS)}] {name} ({n} trials) -> {folder}"
        if state == "complete":
            print(f"{head}: complete, skipped", flush=True)
            continue
        if state == "partial":
            print(f"{head}: unfinished, resuming", flush=True)
            cmd = [*aerosafe, "run", "--resume", str(folder)]
        else:
            print(f"{head}: running", flush=True)
            cmd = [*aerosafe, "run", str(protocol), "--out", str(folder),
                   "--operator", OPERATOR, *devices]
        began = time.monotonic()
        code = subprocess.call(cmd, cwd=REPO)
        took = time.monotonic() - began
        if code:
            print(f"{head}: aerosafe run exited {code} after {_dur(took)}; run this script "
                  "again to carry on", file=sys.stderr)
            return code
        print(f"{head}: done in {_dur(took)}", flush=True)
    return 0


def _dur(seconds: float) -> str:
    m, s = divmod(round(seconds), 60)
    return f"{m} min {s:02d} s" if m else f"{s} s"


# --- the sample ------------------------------------------------------------------------------

def _done(trials) -> list[dict]:
    return [r for r in trials.to_pylist() if r["status"] == "done" and r["cough_time"]]


def choose_grid_sweep(rows: list[dict], per_purifier_cell: int) -> list[int]:
    """Every purifier-off trial (each AC state, cell and orientation), and per purifier cell
    ``per_purifier_cell`` purifier trials spread over cough cells and orientations (seeded)."""
    rng = np.random.default_rng(SAMPLE_SEED)
    chosen = [r["trial"] for r in rows if r["purifier_row"] is None]
    on = [r for r in rows if r["purifier_row"] is not None]
    used_cells: dict[tuple, int] = {}
    for pcell in sorted({(r["purifier_row"], r["purifier_col"]) for r in on}):
        pool = [on[i] for i in rng.permutation(len(on))
                if (on[i]["purifier_row"], on[i]["purifier_col"]) == pcell]
        used_orient: dict[str, int] = {}
        for _ in range(min(per_purifier_cell, len(pool))):
            best = min(pool, key=lambda r: (used_cells.get((r["cough_row"], r["cough_col"]), 0),
                                            used_orient.get(r["orientation"], 0)))
            pool.remove(best)
            chosen.append(best["trial"])
            cell = (best["cough_row"], best["cough_col"])
            used_cells[cell] = used_cells.get(cell, 0) + 1
            used_orient[best["orientation"]] = used_orient.get(best["orientation"], 0) + 1
    return sorted(chosen)


def choose_adaptation(rows: list[dict]) -> list[int]:
    """Every trial: four per setup, so a 2-shot adaptation still has two to test on."""
    return sorted(r["trial"] for r in rows)


def write_sample(corpus: Path, out: Path, *, per_purifier_cell: int = 4) -> None:
    """The chosen trials of each corpus session as session folders under ``out``."""
    from aerosafe_daq.protocol import load_protocol
    from aerosafe_daq.recording.export import (
        EVENTS_NAME,
        EVENTS_TABLE,
        PM_NAME,
        PM_TABLE,
        SESSION_NAME,
        TRIALS_NAME,
        TRIALS_TABLE,
    )

    print(f"sample from {corpus} -> {out}", flush=True)
    for name in SAMPLED:
        src, dst = corpus / name, out / name
        n = len(load_protocol(REPO / "protocols" / f"{name}.yaml").trials)
        if session_state(src, n) != "complete" or not (src / PM_NAME).is_file():
            raise CorpusError(f"{src}: no finished session to take the sample from; run "
                              "without --sample-only first")
        trials = pq.read_table(src / TRIALS_NAME).cast(TRIALS_TABLE)
        rows = _done(trials)
        chosen = (choose_grid_sweep(rows, per_purifier_cell) if name == "grid-sweep"
                  else choose_adaptation(rows))
        keep = pa.array(chosen, pa.int64())
        trials = trials.filter(pc.is_in(trials["trial"], keep))
        pm = pq.read_table(src / PM_NAME, filters=[("trial", "in", chosen)]).cast(PM_TABLE)
        nulled = [f for f in PM_TABLE.names[5:] if f not in KEPT_PM]
        for field in nulled:
            pm = pm.set_column(pm.schema.get_field_index(field), PM_TABLE.field(field),
                               pa.nulls(len(pm), pa.float64()))
        events = pq.read_table(src / EVENTS_NAME).cast(EVENTS_TABLE)
        events = events.filter(pc.or_kleene(pc.is_in(events["trial"], keep),
                                            pc.is_null(events["trial"])))
        meta = json.loads((src / SESSION_NAME).read_text())
        # the sample is shipped: no path or host of the machine that made it
        for key in ("protocol_file", "devices_file"):
            if meta.get(key):
                meta[key] = Path(meta[key]).name
        meta["host"] = {"name": "(left out of the sample)"}
        meta["sample"] = {
            "of": f"{corpus.name}/{name}", "made_by": "python analysis/make_corpus.py",
            "trials": chosen, "of_trials": len(rows), "pm_columns": list(KEPT_PM),
            "nulled_columns": nulled, "left_out": ["recording.mcap", "ledger.jsonl"],
            "note": "a subset of the session: only the listed trials' rows; 'order' and "
                    "'recording' describe the whole original run"}
        if dst.exists():
            shutil.rmtree(dst)
        dst.mkdir(parents=True)
        for table, fname in ((pm, PM_NAME), (events, EVENTS_NAME), (trials, TRIALS_NAME)):
            pq.write_table(table, dst / fname, compression="zstd", compression_level=19)
        (dst / SESSION_NAME).write_text(json.dumps(meta, indent=2, default=str) + "\n")
        size = sum(f.stat().st_size for f in dst.iterdir())
        print(f"  {name}: {len(chosen)} of {len(rows)} trials, {pm.num_rows} pm rows, "
              f"{size / 1e6:.2f} MB", flush=True)
        _counts(trials)


def _counts(trials: pa.Table) -> None:
    """Trial counts by condition, for the dataset card."""
    df = trials.to_pandas()
    df["ac"] = np.where(df.ac_power, df.ac_fan.astype(str) + "@" + df.ac_location.astype(str),
                        "off")
    df["purifier"] = np.where(df.purifier_row.isna(), "off", "on")
    for by in (["layout", "ac", "purifier"],):
        print(df.groupby(by).size().to_string().replace("\n", "\n    ").join(("    ", "")))
    on = df[df.purifier == "on"]
    if len(on):
        cells = (on.purifier_row.astype(int).astype(str) + "," + on.purifier_col.astype(int)
                 .astype(str)).value_counts().sort_index()
        print("    purifier cells: " + ", ".join(f"{k}: {v}" for k, v in cells.items()))
        cough = (on.cough_row.astype(str) + "," + on.cough_col.astype(str)).value_counts()
        print("    cough cells (purifier on): " + ", ".join(
            f"{k}: {v}" for k, v in cough.sort_index().items()))
        print("    orientations (purifier on): " + ", ".join(
            f"{k}: {v}" for k, v in on.orientation.value_counts().sort_index().items()))


if __name__ == "__main__":
    sys.exit(main())
