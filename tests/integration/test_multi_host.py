"""A lab across hosts on one machine: Mosquitto on loopback, two ``aerosafe node`` processes,
the engine as a third (docs/multi-host.md).

- node ``pi-sensors``: three SPS30s on ptys (byte-level emulators, the real UART driver);
- node ``pi-cougher``: the LCUS relay board emulator (fog machine, compressor valve) and a sim
  rover;
- the engine's profile reaches all of them with ``driver: node`` (the other six sensors and the
  AC are sim on the engine's host).

What the emulators received is compared with what the session says; every process reads the
same CLOCK_MONOTONIC, so the board's arrival stamps map to the session epoch with
``session.json``'s anchor, and the nodes' clock offsets should come out near zero.

The broker is set up as docs/multi-host.md sets a lab's (no anonymous clients, a user per host,
per-host ACLs); each process logs in as its host and holds the lab's node key.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("sensirion_uart_sps30")

from aerosafe_daq.recording import Session  # noqa: E402
from tests.emulated_lab import (  # noqa: E402
    FOG_CHANNEL,
    REPO,
    TESTBED,
    VALVE_CHANNEL,
    EmulatedLab,
    relay_edges,
    sample_spacing_s,
    write_protocol,
)
from tests.mqtt_broker import ENGINE_USER, NODE_KEY, NodeProcess, lab_broker, write_yaml  # noqa: E402

SENSORS = ["pm-01", "pm-11", "pm-21"]
GRACE_S = 2.0
EDGE_LIMIT_MS = 50.0
"""Scheduled relay edge to the frame at the board, through the broker and the node: the target
(benchmarks/bench_remote.py holds it), reported here; only a whole sample period late fails."""


@pytest.fixture
def broker(tmp_path: Path):
    """A started lab broker: passwords and per-host ACLs (tests/mqtt_broker.py)."""
    with lab_broker(tmp_path / "broker") as started:
        yield started


@pytest.fixture
def lab_hosts(tmp_path, broker):
    """The emulated devices, both nodes online, and the engine's profile."""
    with EmulatedLab(tmp_path / "lab", sensors=SENSORS, silent_limit="10 s") as lab:
        sensors = {s: {"driver": "sps30-uart", "port": lab.sensors[s].port} for s in SENSORS}
        relay = {"driver": "relay-lcus", "port": lab.board.port}
        pi_sensors = write_yaml(tmp_path / "pi-sensors.yaml", {"name": "pi-sensors",
                                                          "sensors": sensors})
        pi_cougher = write_yaml(tmp_path / "pi-cougher.yaml", {
            "name": "pi-cougher",
            "cougher": {"rover": {"driver": "sim", "speed": "10 m/s"},
                        "fog": {**relay, "channel": FOG_CHANNEL},
                        "compressor": {**relay, "channel": VALVE_CHANNEL}}})
        remote = {"driver": "node", "timeout": "3 s"}
        engine = write_yaml(tmp_path / "engine.yaml", {
            "name": "two-nodes", "broker": broker.url,
            "sensors": {**{s: {**remote, "node": "pi-sensors", "device": f"sensors.{s}"}
                           for s in SENSORS}, "*": {"driver": "sim"}},
            "cougher": {role: {**remote, "node": "pi-cougher", "device": f"cougher.{role}"}
                        for role in ("rover", "fog", "compressor")},
            "ac": {"driver": "sim"}})
        args = ("--testbed", str(TESTBED), "--grace", f"{GRACE_S:g} s")
        # the sensors' node runs as the node install would (no pandas, pyarrow, scipy, torch);
        # the cougher's serves a sim rover, which needs the twin (scipy): the full install
        nodes = {"pi-sensors": NodeProcess("pi-sensors", pi_sensors, broker.url, *args,
                                           light=True, env=broker.login("pi-sensors")),
                 "pi-cougher": NodeProcess("pi-cougher", pi_cougher, broker.url, *args,
                                           env=broker.login("pi-cougher"))}
        try:
            for node in nodes.values():
                node.start()
            yield lab, nodes, engine
        finally:
            for node in nodes.values():
                node.stop()


def _engine(protocol: Path, profile: Path, out: Path, env: dict[str, str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "aerosafe_daq", "run", str(protocol),
                             "--devices", str(profile), "--out", str(out)], cwd=REPO,
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, **env, "PYTHONUNBUFFERED": "1"})


def _finish(proc: subprocess.Popen, timeout_s: float = 120.0) -> str:
    out, _ = proc.communicate(timeout=timeout_s)
    assert proc.returncode == 0, out
    return out


def _events(session: Session, source: str, kind: str | None = None):
    ev = session.events
    rows = ev[ev.source == source]
    return rows if kind is None else rows[rows.kind == kind]


def test_a_run_through_two_nodes_samples_each_remote_sensor_at_1_hz_and_switches_on_time(
        tmp_path, lab_hosts, broker, timing):
    lab, nodes, engine = lab_hosts
    protocol = write_protocol(tmp_path / "two-nodes.yaml", trials=1, record="8 s")
    out = tmp_path / "session"
    _finish(_engine(protocol, engine, out, {**lab.env, **broker.login(ENGINE_USER)}))
    session = Session(out)
    assert session.trials.status.tolist() == ["done"]

    spacing = sample_spacing_s(session, SENSORS)
    for sensor in SENSORS:
        gaps = spacing[sensor]
        # baseline 3 s, fog 1 s, record 8 s: 12 s of trial, a reading every second
        assert len(gaps) >= 10, f"{sensor}: {len(gaps) + 1} samples in a 12 s trial"
        # a reading every second: off by 0.1 s at most on a quiet machine; 0.5 s is a lost or
        # doubled sample
        timing(f"{sensor} sample spacing off 1 s, worst", np.abs(gaps - 1.0).max(), 0.1, 0.5,
               unit="s")

    edges, stray = relay_edges(session, lab.relay_log())
    assert len(edges) == 8 and all(e.arrived_ns is not None for e in edges), edges
    timing("remote relay frame vs its schedule, worst", max(e.error_ms for e in edges),
           EDGE_LIMIT_MS, 1000.0)

    # each remote reading keeps the node's stamp and the offset that mapped it to ours
    remote = list(session.messages(f"/pm/{SENSORS[0]}"))
    assert remote and all(m.data["node"] == "pi-sensors" for m in remote)
    for m in remote:
        assert m.publish_time == m.log_time  # the node's stamp less its offset, on the epoch
        assert m.data["host_ns"] == m.data["node_ns"] - m.data["clock_offset_ns"]
    local = next(iter(session.messages("/pm/pm-00")))
    assert "node_ns" not in local.data

    meta = json.loads((out / "session.json").read_text())
    for name in nodes:
        clock = meta["nodes"][name]
        # one machine, one CLOCK_MONOTONIC: the measured offset is the probe's error only
        assert clock["rtt_ns"] > 0, clock
        timing(f"{name} clock offset (one host: the probe's error)",
               abs(clock["clock_offset_ns"]) / 1e6, 5.0, 500.0)
        timing(f"{name} round trip", clock["rtt_ns"] / 1e6, 50.0, 1000.0)
        assert len(_events(session, f"nodes.{name}", "clock")) >= 1


def test_a_killed_node_pauses_the_run_naming_it_and_its_restart_resumes_it(tmp_path,
                                                                          lab_hosts, broker):
    lab, nodes, engine = lab_hosts
    protocol = write_protocol(tmp_path / "kill.yaml", trials=1, record="30 s", count=1)
    out = tmp_path / "session"
    proc = _engine(protocol, engine, out, {**lab.env, **broker.login(ENGINE_USER)})
    lines: list[str] = []
    started = threading.Event()

    def read() -> None:
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("trial 0"):
                started.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    assert started.wait(60), "".join(lines)
    time.sleep(10.0)  # past the baseline and the cough: in the record
    nodes["pi-sensors"].kill()
    time.sleep(4.0)
    nodes["pi-sensors"].start()
    time.sleep(4.0)
    broker.restart()  # mid-record: the readings of the restart's gap are sent again
    proc.wait(timeout=120)
    reader.join(5)
    assert proc.returncode == 0, "".join(lines)

    session = Session(out)
    assert session.trials.status.tolist() == ["done"]
    # two pauses, each resumed by itself: the node gone, then the broker restarting
    interlocks = _events(session, "engine", "interlock").value.tolist()
    assert len(interlocks) == 2, interlocks
    assert "node pi-sensors offline (lost)" in interlocks[0], interlocks
    assert f"broker {broker.url} unreachable" in interlocks[1], interlocks
    answers = _events(session, "engine", "pause answer").value.tolist()
    assert answers == ['"resume"', '"resume"'], answers
    offline = _events(session, "nodes.pi-sensors", "offline")
    assert len(offline) >= 1 and len(_events(session, "nodes.pi-sensors", "online")) >= 1
    pm = session.pm
    restarted_ns = _events(session, "engine", "device back").time.min()
    for sensor in SENSORS:
        rows = pm[(pm.sensor == sensor)].sort_values("time")
        after = rows[rows.time > restarted_ns]
        assert len(after) >= 10, f"{sensor}: {len(after)} samples after the node came back"
        # the broker's restart left no hole: every reading after the node came back is there
        gaps = np.diff(after.time.astype("int64").to_numpy()) / 1e9
        assert gaps.max() < 1.5, f"{sensor}: a {gaps.max():.1f} s hole after the restart"


def test_node_relays_go_off_by_themselves_when_the_broker_disappears(tmp_path, lab_hosts,
                                                                     broker, monkeypatch):
    from aerosafe_daq.devices.registry import DeviceContext, open_device
    from aerosafe_daq.protocol import load_profile
    from aerosafe_daq.remote.wire import KEY_ENV, BrokerConfig

    lab, nodes, engine = lab_hosts
    monkeypatch.setenv(KEY_ENV, NODE_KEY)  # the profile loads only with a key to hand
    profile = load_profile(engine)
    context = DeviceContext(broker=BrokerConfig.from_url(
        broker.url, environ=broker.login(ENGINE_USER)))
    fog = open_device("cougher.fog", profile.entry("cougher.fog"), context)
    with fog:
        fog.set(True)
        deadline = time.monotonic() + 5
        while not lab.relays_on()[FOG_CHANNEL] and time.monotonic() < deadline:
            time.sleep(0.01)
        assert lab.relays_on()[FOG_CHANNEL]
        broker.kill()
        killed = time.monotonic()
        while lab.relays_on()[FOG_CHANNEL] and time.monotonic() < killed + GRACE_S + 5:
            time.sleep(0.02)
        took = time.monotonic() - killed
        assert not lab.relays_on()[FOG_CHANNEL], "the fog relay stayed on without the broker"
        assert GRACE_S - 0.2 <= took <= GRACE_S + 1.5, took
        assert nodes["pi-cougher"].said("cougher.fog off (no broker for")
