"""``aerosafe train`` and ``aerosafe evaluate models | adaptation | score``: the digital-twin
concentration models on recorded sessions.

``--data`` takes a session folder or a folder of session folders, and may be given several
times. Progress goes to stderr (a bar on a terminal, one line per step elsewhere), so
``--json`` output on stdout stays clean.
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from .common import ArgumentError, console, examples_epilog, reporting

DATA_HELP = ("A session folder or a folder of sessions ('sample': the shipped sample "
             "corpus); repeat --data for more.")
CONFIG_HELP = "Hyper-parameters: default, or tiny (a few epochs, small nets: a quick look, CI)."
JSON_KEYS = ("model", "residual", "mae", "mse", "rho", "mrte_s")

evaluate_app = typer.Typer(name="evaluate", no_args_is_help=True,
                           help="Score the concentration models: cross-validation (Table II), "
                                "adaptation to changed setups (Table III), a trained model.")


def register(root: typer.Typer) -> None:
    root.command("train", epilog=examples_epilog(
        "aerosafe train --data datasets/sample --model compartment --out runs/compartment",
        "aerosafe train --data datasets/sample --model comp-lstm-res --maml --out runs/res"))(
        train)
    root.add_typer(evaluate_app)


def train(
    data: list[Path] = typer.Option(..., "--data", help=DATA_HELP),
    model: str = typer.Option(..., "--model", help="compartment, svr, dtr, gbr, lstm, comp-lstm, "
                              "comp-lstm-res, comp-gc-lstm or comp-gc-lstm-res."),
    maml: bool = typer.Option(False, "--maml", help="Meta-train with first-order MAML "
                              "(episodes by purifier row; the neural models)."),
    out: Path = typer.Option(..., "--out", help="The run folder: model.json and weights."),
    config: str = typer.Option("default", help=CONFIG_HELP),
    seed: int = typer.Option(0, help="Seed of every random draw."),
    size: str = typer.Option("pm2_5", help="Which mass size to model."),
) -> None:
    """Fit one model on every trial of the data and save it into a run folder."""
    with reporting():
        from ..models import evaluate, save_model
        from ..models.base import prepare_run_dir

        names = evaluate.model_names([model])
        evaluate.check_extra(names)
        if maml and not evaluate.takes(model, "maml"):
            raise ArgumentError(f"--maml: model {model!r} has no meta-training; use it with "
                                "lstm or the comp-* hybrids")
        evaluate.check_config(config)
        prepare_run_dir(out)  # a folder that cannot take the model fails now, not after training
        trials = _load(data, size)
        start = time.perf_counter()
        with progress_bar(f"training {model}") as tick:
            est = evaluate.train(model, trials, config=config, seed=seed, maml=maml,
                                 progress=tick)
        path = save_model(est, out)
    sessions = trials.conditions["session"].nunique()
    print(f"trained {model} on {len(trials)} trials of {sessions} session(s) in "
          f"{time.perf_counter() - start:.1f} s; wrote {path}")


@evaluate_app.command("models")
def models(
    data: list[Path] = typer.Option(..., "--data", help=DATA_HELP),
    names: str = typer.Option("all", "--models", help="all, or names separated by commas."),
    folds: int = typer.Option(5, help="Cross-validation folds (by trial)."),
    as_json: bool = typer.Option(False, "--json", help="Print {\"results\": [...]} only."),
    out: Path = typer.Option(Path("evaluation"), help="Folder for table2.md, .csv, .json."),
    maml: bool = typer.Option(True, "--maml/--no-maml", help="Meta-train the hybrids (as the "
                              "paper's Table II)."),
    config: str = typer.Option("default", help=CONFIG_HELP),
    seed: int = typer.Option(0, help="Seed of the folds and the models."),
    size: str = typer.Option("pm2_5", help="Which mass size to model."),
) -> None:
    """Five-fold cross-validation of the models: the paper's Table II (MAE, MSE, rho, MRTE)."""
    with reporting():
        from ..models import evaluate

        chosen = _chosen(evaluate, names, config)
        trials = _load(data, size)
        start = time.perf_counter()
        with progress_bar("cross-validating") as tick:
            results = evaluate.cross_validate(trials, chosen, folds, seed, maml=maml,
                                              config=config, progress=tick)
        meta = _meta(trials, folds=folds, seed=seed, maml=maml, config=config,
                     elapsed_s=round(time.perf_counter() - start, 1))
        text = (f"{folds}-fold cross-validation on {len(trials)} trials ({size}, normalized "
                "excess; MRTE in s).\n\n"
                + evaluate.markdown(evaluate.TABLE2_HEADER, map(evaluate.table2_cells, results)))
        written = evaluate.write_results(results, out, "table2", text, meta)
    _report(evaluate, [{k: r[k] for k in JSON_KEYS} for r in results] if as_json else None,
            written, evaluate.TABLE2_HEADER, map(evaluate.table2_cells, results),
            f"Table II: {folds}-fold cross-validation, {len(trials)} trials")


@evaluate_app.command("adaptation")
def adaptation(
    data: list[Path] = typer.Option(..., "--data", help=DATA_HELP),
    names: str = typer.Option("comp-gc-lstm-res", "--models", help="all, or names separated "
                              "by commas."),
    shots: str = typer.Option("0,2", help="k of the k-shot rows, separated by commas."),
    reference: str | None = typer.Option(None, help="The setup to train on (default: the "
                                         "most common), as layout|ac-LOCATION|fan-FAN."),
    repeats: int = typer.Option(3, help="Draws of the k shots per setup."),
    as_json: bool = typer.Option(False, "--json", help="Print {\"results\": [...]} only."),
    out: Path = typer.Option(Path("evaluation"), help="Folder for table3.md, .csv, .json."),
    maml: bool = typer.Option(True, "--maml/--no-maml", help="Meta-train before adapting."),
    config: str = typer.Option("default", help=CONFIG_HELP),
    seed: int = typer.Option(0, help="Seed of the held-out trials, the shots and the models."),
    size: str = typer.Option("pm2_5", help="Which mass size to model."),
) -> None:
    """Zero- and k-shot adaptation to changed setups: the paper's Table III."""
    with reporting():
        from ..models import evaluate

        chosen = _chosen(evaluate, names, config)
        ks = _shots(shots)
        trials = _load(data, size)
        with progress_bar("adapting") as tick:
            rows = evaluate.adaptation(trials, chosen, ks, reference=reference, repeats=repeats,
                                       seed=seed, maml=maml, config=config, progress=tick)
        meta = _meta(trials, shots=ks, repeats=repeats, seed=seed, maml=maml, config=config,
                     reference=reference or evaluate.reference_setup(trials))
        text = (f"Adaptation from the setup {meta['reference']} ({len(trials)} trials).\n\n"
                + evaluate.markdown(evaluate.TABLE3_HEADER, map(evaluate.table3_cells, rows)))
        written = evaluate.write_results(rows, out, "table3", text, meta)
    _report(evaluate, rows if as_json else None, written, evaluate.TABLE3_HEADER,
            map(evaluate.table3_cells, rows), f"Table III: adaptation from {meta['reference']}")


def _chosen(evaluate, names: str, config: str) -> list[str]:
    """The models named on the command line, checked for their extra and the config."""
    chosen = evaluate.model_names(names)
    evaluate.check_extra(chosen)
    evaluate.check_config(config)
    return chosen


def _report(evaluate, json_rows: list | None, written, header, cells, title: str) -> None:
    """``{"results": json_rows}`` alone on stdout when given, else the table; then the files."""
    files = f"wrote {', '.join(map(str, written))}"
    if json_rows is not None:
        print(json.dumps(evaluate.plain({"results": json_rows})))
        print(files, file=sys.stderr)
        return
    _print(header, cells, title)
    print(files)


@evaluate_app.command("score")
def score(
    run_dir: Path = typer.Argument(..., help="A run folder written by aerosafe train --out."),
    data: list[Path] = typer.Option(..., "--data", help=DATA_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the scores as JSON."),
) -> None:
    """Score a trained model on sessions (MAE, MSE, rho, MRTE), no refitting."""
    with reporting():
        from ..models import load_model, scores

        _exists(run_dir)
        est = load_model(run_dir)
        trials = _load(data, est.norm_.size, norm=est.norm_, grid=est.grid_, t_s=est.t_s_)
        result = {"model": est.name, "n_trials": len(trials),
                  **scores(trials, est.predict(trials.conditions, trials.t_s))}
    if as_json:
        from ..models.evaluate import plain

        print(json.dumps(plain(result)))
        return
    print(f"{est.name} on {len(trials)} trials: MAE {result['mae']:.3f}, MSE "
          f"{result['mse']:.3f}, rho {result['rho']:.3f}, MRTE {result['mrte_s']:.1f} s")


def _load(data: list[Path], size: str, *, t_s=None, **kwargs):
    from ..models import load_trials

    for path in data:
        _exists(path)
    if t_s is not None and len(t_s) > 1:
        kwargs.update(step_s=float(t_s[1] - t_s[0]), horizon_s=float(t_s[-1]))
    with progress_bar("loading") as tick:
        return load_trials(data, size=size, progress=tick, **kwargs)


def _exists(path: Path) -> None:
    from ..models.data import SAMPLE

    if not path.exists() and str(path) != SAMPLE:
        raise ArgumentError(f"{path}: no such file or folder ({SAMPLE!r} is the shipped "
                            "sample corpus)")


def _shots(text: str) -> tuple[int, ...]:
    try:
        ks = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        ks = ()
    if not ks or min(ks) < 0:
        raise ArgumentError(f"--shots {text!r}: give k values such as 0,2 (whole numbers >= 0)")
    return ks


def _meta(trials, **extra) -> dict:
    return {"n_trials": len(trials), "testbed": trials.grid.testbed,
            "sessions": sorted(set(trials.conditions["session"])), **extra}


def _print(header, rows, title: str) -> None:
    from rich.markup import escape

    table = Table(title=escape(title), title_justify="left")
    for i, name in enumerate(header):
        table.add_column(escape(name), justify="left" if i < 3 else "right")
    for cells in rows:
        table.add_row(*(escape(str(c)) for c in cells))
    console.print(table)


@contextlib.contextmanager
def progress_bar(label: str) -> Iterator:
    """A ``progress(done, total, text)`` callback: a rich bar on a terminal's stderr, else one
    plain stderr line per new text."""
    err = Console(stderr=True)
    if not err.is_terminal:
        last: list[str] = []

        def line(done: int, total: int, text: str) -> None:
            if not last or text != last[-1]:
                last[:] = [text]
                print(f"{label} [{done}/{total}] {text}", file=sys.stderr, flush=True)

        yield line
        return
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
    )

    with Progress(TextColumn(label), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TextColumn("{task.description}"), console=err, transient=True) as bar:
        task = bar.add_task("", total=None)

        def update(done: int, total: int, text: str) -> None:
            bar.update(task, completed=done, total=total, description=text)

        yield update
