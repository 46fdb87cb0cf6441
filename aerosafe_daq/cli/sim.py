"""``aerosafe sim ...``: the simulated testbed on its own."""

from __future__ import annotations

import threading
from pathlib import Path

import typer

from ..catalog import PURIFIERS
from ..extras import need
from ..protocol import load_testbed
from ..protocol.plan import AcState, CoughSequence, PurifierState, SettleRule, Trial
from ..protocol.testbed import Testbed
from .common import (
    ArgumentError,
    examples_epilog,
    parse_cell,
    parse_cough,
    parse_duration,
    reporting,
)

app = typer.Typer(help="The simulated testbed on its own.", no_args_is_help=True)

DEFAULT_TESTBED = Path("chamber-3x3")  # the shipped testbed, by name (aerosafe_daq.examples)


def register(root: typer.Typer) -> None:
    from . import calibrate

    calibrate.register(app)
    root.add_typer(app, name="sim")


@app.command("trial", epilog=examples_epilog(
    "aerosafe sim trial --cough-cell 1,1 --orientation N --ac low --purifier 0,1:3 "
    "--out trial.parquet --plot trial.png",
    "aerosafe sim trial --cough-cell 0,1 --orientation E --baseline '1 min' --record '10 min' "
    "--out t.parquet"))
def trial(
    cough_cell: str = typer.Option(..., help="Cell of the cougher: ROW,COL."),
    orientation: str = typer.Option(..., help="Heading of the cough: N, E, S or W."),
    out: Path = typer.Option(..., help="PM table to write (Parquet)."),
    ac: str = typer.Option("off", help="off, or a fan level of the testbed's AC (low, high)."),
    purifier: str = typer.Option("", help="ROW,COL:FAN to run the purifier there."),
    purifier_model: str = typer.Option("core-200s", help=f"One of {', '.join(PURIFIERS)}."),
    baseline: str = typer.Option("2 min", help="Recorded before the cough: a duration "
                                 "('120 s', '2 min')."),
    record: str = typer.Option("15 min", help="Recorded from the cough: a duration."),
    testbed: Path = typer.Option(DEFAULT_TESTBED, help="Testbed file."),
    layout: str = typer.Option("base", help="Furniture layout of the testbed."),
    resolution: float = typer.Option(0.1, help="Voxel size (m)."),
    seed: int = typer.Option(0, help="Seed of the sensors' noise."),
    aerosol: str | None = typer.Option(
        None, help="fog, salt, respiratory or an aerosol YAML file (default: the testbed's)."),
    calibration: Path | None = typer.Option(
        None, help="Twin calibration file (aerosafe sim calibrate; default: the testbed's)."),
    fog: str = typer.Option("3 s", help="How long the fog machine (or nebuliser) loads the "
                            "release, its mass: a duration."),
    plot: Path | None = typer.Option(None, help="Also draw the sensors' PM2.5 (PNG)."),
) -> None:
    """Simulate one trial and write its PM table: a row per sensor per second."""
    with reporting():
        fog_s = parse_duration(fog, "--fog")
        baseline_s, record_s = parse_duration(baseline, "--baseline"), parse_duration(
            record, "--record")
        if plot is not None:  # before simulating: the figure would fail only after it
            need("matplotlib", "plot", "sim trial --plot")
        bed = load_testbed(testbed)
        if not 0 < fog_s <= 600:
            raise ArgumentError(f"--fog {fog_s:g} s: use more than 0 and at most 600 s")
        conditions = _conditions(bed, cough_cell, orientation, ac, purifier, purifier_model,
                                 baseline_s, record_s, layout, fog_s)
        if not 0.02 <= resolution <= 0.5:
            raise ArgumentError(f"--resolution {resolution} m: use 0.02 to 0.5 m")
        if calibration is not None and not calibration.is_file():
            raise ArgumentError(f"--calibration {calibration}: no such file")
        from ..sim.trial import room_mean, run_trial
        from ..sim.world import World

        world = World.for_testbed(bed, aerosol=aerosol, calibration=calibration,
                                  resolution_m=resolution, seed=seed)
        frame = run_trial(world, conditions)
        out.parent.mkdir(parents=True, exist_ok=True)
        temporary = out.with_name(f".{out.name}.tmp")
        frame.to_parquet(temporary, index=False)
        temporary.replace(out)
        mean = room_mean(frame)
        print(f"wrote {out}: {frame['sensor'].nunique()} sensors x {mean.size} s; room-mean "
              f"PM2.5 peak {mean.max():.1f} ug/m3 at t = {mean.idxmax():g} s, "
              f"{mean.iloc[-1]:.1f} ug/m3 at the end")
        if plot is not None:
            from ..viz.figures import plot_trial

            plot_trial(frame, plot, title=f"cough at {list(conditions.cough_cell)} "
                       f"{conditions.orientation}, AC {conditions.ac.label()}, "
                       f"purifier {conditions.purifier.label()}")
            print(f"wrote {plot}")


@app.command("sps30")
def sps30(
    replay: Path | None = typer.Option(None, help="CSV or EDF log to replay, a row a second."),
    count: int = typer.Option(1, help="How many emulated sensors."),
    link_dir: Path | None = typer.Option(None, help="Also name them DIR/sps30-NN."),
) -> None:
    """Emulate SPS30s on pseudo-terminals until Ctrl-C, printing their ports (bring-up)."""
    with reporting():
        from ..sim.emulators.sps30_shdlc import serve_emulated_sensors

        emulators = serve_emulated_sensors(count, replay, link_dir=link_dir)
    try:
        for emulator in emulators:
            print(f"{emulator.port}  SPS30 {emulator.model.serial}", flush=True)
        threading.Event().wait()
    except KeyboardInterrupt:
        pass
    finally:
        for emulator in emulators:
            emulator.close()


def _conditions(bed: Testbed, cough_cell: str, orientation: str, ac: str, purifier: str,
                model_name: str, baseline: float, record: float, layout: str,
                fog_s: float = 3.0) -> Trial:
    cell, heading = parse_cough(bed, cough_cell, orientation, layout)
    for name, value in (("--baseline", baseline), ("--record", record)):
        if not value > 0:
            raise ArgumentError(f"{name} {value:g} s: a duration must be more than zero")
    ac_state = _ac(bed, ac)
    purifier_state = _purifier(bed, purifier, model_name, cell, layout)
    return Trial(index=0, entry=0, repeat=0, cough_cell=cell, orientation=heading,
                 ac=ac_state, purifier=purifier_state,
                 cough=CoughSequence(1, 60.0, 0.95, fog_s), baseline_s=baseline,
                 record_s=record, settle=SettleRule("none"), layout=layout)


def _ac(bed: Testbed, text: str) -> AcState:
    fan = ac_level(bed, text)
    if fan is None:
        return AcState(False)
    return AcState(True, fan, bed.ac.default_location, bed.ac.fans[fan])


def ac_level(bed: Testbed, text: str) -> str | None:
    """The AC fan level of ``--ac`` (``None``: off), as ``sim trial`` and ``place`` take it:
    ``off`` or a level of the testbed's AC (``low``); ``on:low`` is refused, saying so."""
    if text == "off":
        return None
    levels = ", ".join(["off", *(bed.ac.fans if bed.ac else [])])
    power, colon, fan = text.partition(":")
    if colon and power == "on" and fan:
        raise ArgumentError(f"--ac {text!r}: write the fan level alone, --ac {fan} "
                            f"(one of {levels})")
    if bed.ac is None:
        raise ArgumentError(f"--ac: testbed {bed.name!r} has no AC unit (use off)")
    if text not in bed.ac.fans:
        raise ArgumentError(f"--ac {text!r}: use one of {levels}")
    return text


def _purifier(bed: Testbed, text: str, model_name: str, cough: tuple[int, int],
              layout: str) -> PurifierState:
    if not text:
        return PurifierState(False)
    if model_name not in PURIFIERS:
        raise ArgumentError(f"--purifier-model {model_name!r} is not one of "
                            f"{', '.join(PURIFIERS)}")
    model = PURIFIERS[model_name]
    where, _, fan_text = text.partition(":")
    cell = parse_cell(where, "--purifier")
    reason = bed.why_inaccessible(cell, layout)
    if reason:
        raise ArgumentError(f"--purifier: {reason}")
    if cell == cough:
        raise ArgumentError(f"--purifier: the purifier and the cougher cannot share {list(cell)}")
    try:
        fan = int(fan_text) if fan_text else max(model.levels)
    except ValueError:
        raise ArgumentError(f"--purifier {text!r}: write ROW,COL:FAN, e.g. 0,0:3") from None
    if fan not in model.cadr_m3_per_s:
        raise ArgumentError(f"--purifier: fan level {fan} is not one the {model.name} has "
                            f"({', '.join(map(str, model.levels))})")
    return PurifierState(True, cell, False, fan, model.cadr_m3_per_s[fan])
