"""What reaching devices through the broker costs: command round trip and remote sensors' CPU.

Everything runs against a real Mosquitto on loopback (``tests/mqtt_broker.Broker``, in a temp
folder, with ``set_tcp_nodelay true`` as docs/multi-host.md asks of a lab's broker), and each
node is a real ``aerosafe node`` child process (its own interpreter, so it does not share this
process's GIL):

(a) Command round trip. A node serving two sim relays; here, the engine's ``driver: node``
relay (``NodeRelay``, opened with ``open_device`` from an engine profile) switches
``cougher.fog`` on and off 2000 times (``--quick``: 200), each ``set()`` timed from the call to
its return: the health check, the command through the broker, the node's worker thread running
the sim relay, the answer back. Beside it, the least round trip of the clock probes (the wire
alone). ``--broker-nagle`` also runs it once on a broker without ``set_tcp_nodelay`` (what the
docs say it costs).

(b) 50 remote sensors at 1 Hz. A node serving 50 sim sensors of a generated 50-sensor testbed;
here, 50 ``NodeSensor`` opened with ``open_device`` and the engine's
``orchestrator.acquisition.Acquisition(..., threaded=True)`` over them, ``on_sample`` appending
to a list, for 30 s of wall time (``--quick``: 8 s) after a 3 s warm-up. Measured: this
process's CPU (``time.process_time``) over the window's wall time, as a percentage of one core;
the readings per sensor in the window, gaps (spacing over 1.5 s) and how old a reading is when
``on_sample`` gets it. The node's and mosquitto's CPU over the same window come from
``/proc``. Baselines, the same window and the same Acquisition in this process: 50 local
``driver: sim`` sensors (their physics included), and 50 trivial in-process sensors (the
Acquisition threads alone). The GIL switch interval is the engine's real-time one
(``engine.GIL_SWITCH_S``) throughout, as in ``aerosafe run``.

Prints one JSON object (exit 0 either way; ``pass`` says whether the targets were met).
Targets (the remote-nodes issue): round trip p99 < 20 ms; 50 remote sensors < 10 % of one
core in the engine's process.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import secrets
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from ruamel.yaml import YAML

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from aerosafe_daq.devices.base import DeviceBase, PmSample  # noqa: E402
from aerosafe_daq.devices.registry import context_for, open_device, profile_roles  # noqa: E402
from aerosafe_daq.orchestrator.acquisition import Acquisition  # noqa: E402
from aerosafe_daq.orchestrator.engine import GIL_SWITCH_S  # noqa: E402
from aerosafe_daq.protocol import load_profile, load_testbed  # noqa: E402
from aerosafe_daq.sim.emulators.sps30_model import BACKGROUND  # noqa: E402
from tests.mqtt_broker import Broker, NodeProcess, mosquitto_path, write_yaml  # noqa: E402

TESTBED = ROOT / "protocols" / "testbeds" / "chamber-3x3.yaml"
ROUND_TRIP_P99_MS = 20.0
REMOTE_CPU_PCT = 10.0
SENSORS = 50
WARMUP_S = 3.0
GAP_S = 1.5
TICK = os.sysconf("SC_CLK_TCK")


def _pct(values: np.ndarray, q: float) -> float:
    return round(float(np.percentile(values, q)), 3) if values.size else float("nan")


def _cpu_s(pid: int | None) -> float:
    """User + system CPU seconds of process ``pid`` so far (Linux /proc); NaN elsewhere."""
    if pid is None:
        return float("nan")
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / TICK  # utime, stime (fields 14 and 15)


def _broker_pid(broker: Broker) -> int | None:
    process = getattr(broker, "_process", None)
    return process.pid if process is not None else None


def _node_key(folder: Path) -> Path:
    """A fresh lab node key in ``folder/node.key`` (mode 600), for the node and the engine."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "node.key"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as out:
        out.write(secrets.token_hex(32) + "\n")
    return path


@contextlib.contextmanager
def _opened(profile_path: Path, testbed_path: Path | None, real_time: bool | None = None):
    """Every device of a profile, opened as ``aerosafe run`` opens them."""
    bed = load_testbed(testbed_path) if testbed_path is not None else None
    profile = load_profile(profile_path, bed)
    context = context_for(profile, bed, real_time=real_time)
    roles = profile_roles(profile, [s.id for s in bed.sensors] if bed else None)
    with contextlib.ExitStack() as stack:
        yield context, {role: stack.enter_context(open_device(role, entry, context))
                        for role, entry in roles}


@contextlib.contextmanager
def _engine_gil():
    previous = sys.getswitchinterval()
    sys.setswitchinterval(GIL_SWITCH_S)
    try:
        yield
    finally:
        sys.setswitchinterval(previous)


# ---- (a) the round trip ---------------------------------------------------------------------
def round_trip(folder: Path, commands: int, *, nagle: bool = False) -> dict:
    """``NodeRelay.set`` through the broker to an ``aerosafe node`` with sim relays."""
    broker = Broker(folder / "broker")
    if nagle:  # the same broker without set_tcp_nodelay (rewritten before it starts)
        text = broker.config_path.read_text().replace("set_tcp_nodelay true\n", "")
        broker.config_path.write_text(text)
    node_profile = write_yaml(folder / "node-relays.yaml", {
        "name": "bench-relays",
        "cougher": {"fog": {"driver": "sim"}, "compressor": {"driver": "sim"}}})
    key = _node_key(folder)
    with broker:
        engine_profile = write_yaml(folder / "engine-relays.yaml", {
            "name": "bench-engine", "broker": {"url": broker.url, "key_file": key.name},
            "cougher": {role: {"driver": "node", "node": "bench-relays",
                               "device": f"cougher.{role}"}
                        for role in ("fog", "compressor")}})
        with NodeProcess("bench-relays", node_profile, broker.url, "--testbed", str(TESTBED),
                         "--key-file", str(key)), \
                _opened(engine_profile, None) as (_, devices), _engine_gil():
            fog = devices["cougher.fog"]
            for k in range(50):  # warm-up: connections, the node's worker threads
                fog.set(k % 2 == 0)
            times = np.empty(commands)
            for k in range(commands):
                began = time.perf_counter_ns()
                fog.set(k % 2 == 0)
                times[k] = (time.perf_counter_ns() - began) / 1e6
            fog.set(False)
            node = fog.link.node("bench-relays")
            probe_ms = node.rtt_ns / 1e6 if node.rtt_ns is not None else float("nan")
            offset_ms = node.offset_ns / 1e6 if node.offset_ns is not None else float("nan")
    p99 = _pct(times, 99)
    return {"commands": commands, "op": "NodeRelay.set (cougher.fog, sim relay on the node)",
            "broker_tcp_nodelay": not nagle,
            "p50_ms": _pct(times, 50), "p90_ms": _pct(times, 90), "p99_ms": p99,
            "max_ms": round(float(times.max()), 3), "min_ms": round(float(times.min()), 3),
            "clock_probe_least_rtt_ms": round(probe_ms, 3),
            "clock_offset_ms": round(offset_ms, 3),
            "target_p99_ms": ROUND_TRIP_P99_MS, "pass": bool(p99 < ROUND_TRIP_P99_MS)}


# ---- (b) 50 sensors -------------------------------------------------------------------------
def write_testbed(path: Path, sensors: int) -> Path:
    """The chamber with ``sensors`` SPS30s spread over its cells at several heights."""
    reader = YAML(typ="safe", pure=True)
    bed = reader.load(TESTBED.read_text())
    rows, cols = bed["grid"]["rows"], bed["grid"]["cols"]
    cells = rows * cols
    bed["name"] = f"chamber-{sensors}-sensors"
    bed["sensors"] = [{"id": f"s{i:02d}", "cell": [i % cells // cols, i % cells % cols],
                       "height_m": round(0.3 + 0.3 * (i // cells), 2)}
                      for i in range(sensors)]
    return write_yaml(path, bed)


class FakeSensor(DeviceBase):
    """A sensor that costs nothing: room air, one new reading a second."""

    driver = "fake"

    def __init__(self, role: str):
        super().__init__(role)
        self._last = 0

    def read(self) -> PmSample | None:
        now = time.monotonic_ns()
        if now - self._last < 1_000_000_000 - 1_000:
            return None
        self._last = now
        return PmSample.from_values(BACKGROUND, now)


def acquire(sensors: dict[str, Any], clock: Any, window_s: float,
            extra_pids: dict[str, int | None] | None = None) -> dict:
    """The engine's Acquisition over ``sensors`` for ``window_s`` after the warm-up."""
    got: list[tuple[str, int, int]] = []  # (sensor, sample host_ns, arrival monotonic ns)

    def on_sample(sensor: str, sample: PmSample) -> None:
        got.append((sensor, sample.host_ns, time.monotonic_ns()))

    errors: list[tuple[str, str | None]] = []
    acq = Acquisition(sensors, clock, threaded=True, silent_limits={},
                      on_sample=on_sample, on_error=lambda s, m: errors.append((s, m)))
    pids = extra_pids or {}
    with _engine_gil():
        acq.start()
        try:
            time.sleep(WARMUP_S)
            others0 = {k: _cpu_s(p) for k, p in pids.items()}
            cpu0, wall0, mono0 = time.process_time(), time.perf_counter(), time.monotonic_ns()
            time.sleep(window_s)
            cpu1, wall1, mono1 = time.process_time(), time.perf_counter(), time.monotonic_ns()
            others1 = {k: _cpu_s(p) for k, p in pids.items()}
        finally:
            acq.stop()
    wall = wall1 - wall0
    inside = [g for g in got if mono0 <= g[2] < mono1]
    per_sensor = {s: 0 for s in sensors}
    stamps: dict[str, list[int]] = {s: [] for s in sensors}
    for sensor, host_ns, _ in inside:
        per_sensor[sensor] += 1
        stamps[sensor].append(host_ns)
    gaps = sum(int(np.sum(np.diff(sorted(v)) > GAP_S * 1e9)) for v in stamps.values())
    counts = np.array(list(per_sensor.values()))
    age = np.array([(arrived - host_ns) / 1e6 for _, host_ns, arrived in inside])
    pct = 100 * (cpu1 - cpu0) / wall
    return {
        "sensors": len(sensors), "window_s": round(wall, 2),
        "process_cpu_s": round(cpu1 - cpu0, 3), "process_cpu_pct_of_core": round(pct, 2),
        "other_processes_cpu_pct_of_core": {k: round(100 * (others1[k] - others0[k]) / wall, 2)
                                            for k in pids},
        "readings": len(inside),
        "readings_per_sensor": {"min": int(counts.min()), "max": int(counts.max()),
                                "mean": round(float(counts.mean()), 2)},
        "gaps_over_1_5_s": gaps, "sensor_errors": len([e for e in errors if e[1]]),
        "reading_age_at_on_sample_ms": {"p50": _pct(age, 50), "p99": _pct(age, 99),
                                        "max": round(float(age.max()), 3) if age.size
                                        else float("nan")},
    }


def sensors_remote(folder: Path, testbed: Path, window_s: float) -> dict:
    node_profile = write_yaml(folder / "node-sensors.yaml", {
        "name": "bench-sensors", "sensors": {"*": {"driver": "sim"}}})
    ids = [s.id for s in load_testbed(testbed).sensors]
    key = _node_key(folder)
    with Broker(folder / "broker-sensors") as broker:
        engine_profile = write_yaml(folder / "engine-sensors.yaml", {
            "name": "bench-engine", "broker": {"url": broker.url, "key_file": key.name},
            "sensors": {s: {"driver": "node", "node": "bench-sensors",
                            "device": f"sensors.{s}"} for s in ids}})
        node = NodeProcess("bench-sensors", node_profile, broker.url, "--testbed", str(testbed),
                           "--key-file", str(key))
        with node, _opened(engine_profile, testbed) as (context, devices):
            sensors = {role.partition(".")[2]: d for role, d in devices.items()}
            result = acquire(sensors, context.clock, window_s,
                             {"node": node.pid, "mosquitto": _broker_pid(broker)})
    return {"driver": "node (sim sensors in an aerosafe node child process)", **result}


def sensors_local_sim(folder: Path, testbed: Path, window_s: float) -> dict:
    profile = write_yaml(folder / "local-sim.yaml", {"name": "bench-local",
                                                 "sensors": {"*": {"driver": "sim"}}})
    with _opened(profile, testbed, real_time=True) as (context, devices):
        sensors = {role.partition(".")[2]: d for role, d in devices.items()}
        result = acquire(sensors, context.clock, window_s)
    return {"driver": "sim (in this process, physics included)", **result}


def sensors_local_fake(testbed: Path, window_s: float) -> dict:
    from aerosafe_daq.clock import RealClock

    sensors = {}
    for s in load_testbed(testbed).sensors:
        device = FakeSensor(f"sensors.{s.id}")
        device.connect()
        sensors[s.id] = device
    result = acquire(sensors, RealClock(), window_s)
    return {"driver": "trivial in-process sensors (the Acquisition threads alone)", **result}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="200 commands, 8 s windows")
    parser.add_argument("--commands", type=int, default=None)
    parser.add_argument("--window", type=float, default=None, help="seconds per sensor window")
    parser.add_argument("--broker-nagle", action="store_true",
                        help="also time the round trip on a broker without set_tcp_nodelay")
    args = parser.parse_args()
    if mosquitto_path() is None:
        raise SystemExit("bench_remote needs mosquitto (Debian: apt-get install mosquitto)")
    commands = args.commands or (200 if args.quick else 2000)
    window_s = args.window or (8.0 if args.quick else 30.0)
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="bench-remote-") as tmp:
        folder = Path(tmp)
        trip = round_trip(folder / "a", commands)
        nagle = (round_trip(folder / "a-nagle", min(commands, 500), nagle=True)
                 if args.broker_nagle else None)
        (folder / "b").mkdir()
        testbed = write_testbed(folder / "b" / "testbed-50.yaml", SENSORS)
        remote = sensors_remote(folder / "b", testbed, window_s)
        local_sim = sensors_local_sim(folder / "b", testbed, window_s)
        local_fake = sensors_local_fake(testbed, window_s)
    remote_pct = remote["process_cpu_pct_of_core"]
    expected = window_s - 1
    sensors_ok = bool(remote_pct < REMOTE_CPU_PCT and remote["gaps_over_1_5_s"] == 0
                      and remote["readings_per_sensor"]["min"] >= expected)
    result = {
        "benchmark": "remote devices through the broker",
        "quick": args.quick,
        "host": {"cpus": os.cpu_count(), "python": platform.python_version(),
                 "platform": platform.platform(),
                 "loadavg_1min_before_after": [round(load_before[0], 2),
                                               round(os.getloadavg()[0], 2)]},
        "round_trip": trip,
        **({"round_trip_broker_without_tcp_nodelay": nagle} if nagle else {}),
        "sensors_50": {
            "remote": remote, "local_sim": local_sim, "local_trivial": local_fake,
            "remote_minus_local_trivial_cpu_pct": round(
                remote_pct - local_fake["process_cpu_pct_of_core"], 2),
            "target_remote_cpu_pct": REMOTE_CPU_PCT,
            "expected_readings_per_sensor_at_least": expected,
            "pass": sensors_ok,
        },
        "pass": bool(trip["pass"] and sensors_ok),
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
