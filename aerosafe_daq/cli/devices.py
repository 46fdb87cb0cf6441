"""``aerosafe devices scan`` and ``aerosafe devices check``: bring-up of a lab's hardware."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import typer
from rich.markup import escape
from rich.table import Table

from ..datatypes import DeviceInfo
from ..devices.base import DeviceTimeoutError
from ..devices.registry import DeviceContext, context_for, kind_of, open_device, profile_roles
from ..errors import AerosafeError
from ..protocol import load_profile, load_testbed
from .common import console, examples_epilog, parse_duration, reporting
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
        table.add_row(*(escape(port[k]) for k in ("port", "description", "hwid", "device")))
    console.print(table if found else "no serial ports found")


@app.command("check", epilog=examples_epilog(
    "aerosafe devices check protocols/devices/lab.yaml",
    "aerosafe devices check protocols/devices/lab.yaml --actuate"))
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
        table = Table(title=escape(f"devices of {profile}"))
        for column in ("role", "driver", "ok", "detail / error"):
            table.add_column(column)
        for r in results:
            detail = r["error"] or ", ".join(f"{k}={v}" for k, v in r["detail"].items())
            table.add_row(escape(r["role"]), escape(r["driver"]),
                          "yes" if r["ok"] else "[red]NO[/]", escape(detail))  # [hw] is text
        console.print(table)
    if not all(r["ok"] for r in results):
        raise typer.Exit(1)


@app.command("nodes")
def nodes(
    broker: str = typer.Option(..., help="mqtt://HOST:PORT (mqtts:// for TLS); user and "
                               "password from AEROSAFE_MQTT_USERNAME / AEROSAFE_MQTT_PASSWORD."),
    ca_certs: str = typer.Option("", help="TLS: CA bundle that signed the broker's "
                                 "certificate."),
    wait: str = typer.Option("1 s", help="How long to listen for the nodes' statuses: a "
                             "duration."),
    as_json: bool = typer.Option(False, "--json", help="Print the results as JSON."),
) -> None:
    """The ``aerosafe node`` processes a broker knows of: online or not, their devices, and
    the round trip and clock offset of each online one; exit 1 if none is online."""
    with reporting():
        from ..remote.client import NodeLink
        from ..remote.wire import BrokerConfig

        wait_s = parse_duration(wait, "--wait")
        link = NodeLink(BrokerConfig.from_url(broker, ca_certs=ca_certs or None))
        try:
            time.sleep(max(0.1, wait_s))  # retained statuses come at once; a late one within
            found = []
            for name, node in sorted(link.nodes.items()):
                row = {"node": name, "state": node.state, "reason": node.reason,
                       "boot": node.boot, "devices": sorted(node.devices),
                       "rtt_ms": None, "clock_offset_ms": None}
                if node.state == "online":
                    try:
                        offset, rtt = link.probe(name, n=4)
                        row.update(rtt_ms=round(rtt / 1e6, 3),
                                   clock_offset_ms=round(offset / 1e6, 3))
                    except AerosafeError as exc:
                        row["reason"] = f"online, but: {exc}"
                found.append(row)
        finally:
            link.close()
    if as_json:
        print(json.dumps({"broker": broker, "nodes": found}, indent=2))
    elif not found:
        print(f"no node has said anything on {broker} (start `aerosafe node` on the hosts, "
              "with the same broker)")
    else:
        table = Table(title=escape(f"nodes on {broker}"))
        for column in ("node", "state", "devices", "round trip", "clock offset"):
            table.add_column(column)
        for r in found:
            state = escape(r["state"] + (f" ({r['reason']})" if r["reason"] else ""))
            table.add_row(escape(r["node"]),
                          state if r["state"] == "online" else f"[red]{state}[/]",
                          escape(", ".join(r["devices"])),
                          "" if r["rtt_ms"] is None else f"{r['rtt_ms']:.2f} ms",
                          "" if r["clock_offset_ms"] is None else f"{r['clock_offset_ms']:+.2f} ms")
        console.print(table)
    if not any(r["state"] == "online" for r in found):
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
