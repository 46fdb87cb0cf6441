"""``aerosafe devices scan`` and ``aerosafe devices check``: bring-up of a lab's hardware."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import typer
from rich.table import Table

from ..devices.base import DeviceInfo, DeviceTimeoutError
from ..devices.registry import DeviceContext, context_for, kind_of, open_device, profile_roles
from ..errors import AerosafeError
from ..protocol import load_profile, load_testbed
from .common import console, reporting
from .sim import DEFAULT_TESTBED

app = typer.Typer(help="Find and check the lab's devices.", no_args_is_help=True)

FIRST_READING_S = 3.0
PULSE_S = 0.2


def register(root: typer.Typer) -> None:
    root.add_typer(app, name="devices")


@app.command("scan")
def scan() -> None:
    """List serial ports and say which answer as an SPS30."""
    with reporting():
        from ..devices.scan import scan_serial

        found = scan_serial()
    table = Table(title="serial ports")
    for column in ("port", "description", "hardware id", "device"):
        table.add_column(column)
    for port in found:
        table.add_row(port["port"], port["description"], port["hwid"], port["device"])
    console.print(table if found else "no serial ports found")


@app.command("check")
def check(
    profile: Path = typer.Argument(..., help="Device profile (any subset of roles)."),
    actuate: bool = typer.Option(False, "--actuate", help="Also pulse relays, set the "
                                 "purifier's fan and restore it, ping rovers."),
    testbed: Path | None = typer.Option(None, help="Testbed, for sim devices and '*' sensors."),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON."),
) -> None:
    """Connect every device the profile names, read each sensor once; exit 1 if any failed."""
    with reporting():
        bed = load_testbed(testbed) if testbed else None
        settings = load_profile(profile, bed)
        if bed is None and any(e.driver == "sim" for _, e in profile_roles(settings)):
            bed = load_testbed(DEFAULT_TESTBED)  # sim devices need a room to live in
        context = context_for(settings, bed)
        sensor_ids = [s.id for s in bed.sensors] if bed else []
        results = [_check_one(role, entry, context, actuate)
                   for role, entry in profile_roles(settings, sensor_ids)]
    if as_json:
        print(json.dumps({"devices": results}, indent=2))
    else:
        table = Table(title=f"devices of {profile}")
        for column in ("role", "driver", "ok", "detail / error"):
            table.add_column(column)
        for r in results:
            detail = r["error"] or ", ".join(f"{k}={v}" for k, v in r["detail"].items())
            table.add_row(r["role"], r["driver"], "yes" if r["ok"] else "[red]NO[/]", detail)
        console.print(table)
    if not all(r["ok"] for r in results):
        raise typer.Exit(1)


def _check_one(role: str, entry: Any, context: DeviceContext, actuate: bool) -> dict:
    result: dict[str, Any] = {"role": role, "driver": entry.driver, "ok": False, "detail": {},
                              "error": None}
    try:
        device = open_device(role, entry, context)
        start = time.perf_counter()
        with device:
            info: DeviceInfo = device.describe()
            result["detail"].update({k: v for k, v in (("serial", info.serial),
                                                       ("firmware", info.firmware),
                                                       ("product", info.product)) if v})
            result["detail"]["connect_s"] = round(time.perf_counter() - start, 3)
            _exercise(kind_of(role), device, context, actuate, result["detail"])
        result["ok"] = True
    except AerosafeError as exc:
        result["error"] = str(exc)
    return result


def _exercise(kind: str, device: Any, context: DeviceContext, actuate: bool,
              detail: dict) -> None:
    if kind == "sensor":
        start = time.perf_counter()
        deadline = context.clock.monotonic_ns() + int(FIRST_READING_S * 1e9)
        sample = device.read()
        while sample is None and context.clock.monotonic_ns() < deadline:
            context.clock.sleep(0.1)
            sample = device.read()
        if sample is None:
            raise DeviceTimeoutError(f"no reading within {FIRST_READING_S:g} s", role=device.role)
        detail.update(pm2_5=sample.pm2_5, status=sample.status,
                      latency_s=round(time.perf_counter() - start, 3))
    elif actuate and kind == "relay":
        device.pulse(PULSE_S)
        detail["pulsed_s"] = PULSE_S
    elif actuate and kind == "purifier":
        before = device.status()
        device.set(True, 1)
        after = device.status()
        device.set(before.power, before.fan, before.mode)
        detail.update(fan_set=after.fan, restored=before.fan)
    elif kind == "rover":
        if actuate:
            detail["rtt_s"] = round(device.ping(), 4)
        pose = device.pose()
        detail["cell"] = list(pose.cell)
