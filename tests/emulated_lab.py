"""The whole lab on one host: byte-level emulators of every device, and a profile naming them.

:class:`EmulatedLab` starts, for the real drivers to talk to:

- one SPS30 per sensor on a pseudo-terminal (SHDLC, ``sps30_shdlc``), reachable by a stable
  link ``<folder>/dev/sps30-<id>`` as /dev/serial/by-id/ would give; its readings come from a
  sim :class:`~aerosafe_daq.sim.world.World` running in real time (so a cough shows), or are
  constant room air when no world is given;
- one LCUS-2 relay board on a pty (``lcus``): channel 1 the fog machine, channel 2 the
  compressor valve; what it switches reaches the world's cough emulator;
- two ``aerosafe agent`` servers on loopback (cougher and purifier) with the sim motion
  backend; where a rover arrives is where the world puts it;
- the local VeSync cloud with one Core 200S on an account whose credentials file it writes;
- optionally the fake ALSA microphone (``alsa_mic``). PortAudio reads ALSA's configuration at
  start-up, so only a child process started with :attr:`EmulatedLab.env` sees it. The device
  is not paced in real time: blocks come as fast as they are read, so it serves ``devices
  check``; a whole ``aerosafe run`` on it floods the recorder (about 100 MB and tens of
  thousands of dropped messages in a 4 s trial).

It writes ``<folder>/devices/emulated.yaml`` naming all of them (testbed sensors it does not
emulate and the AC are ``sim``), and offers the faults as methods::

    with EmulatedLab(tmp_path, sensors=3, world=world) as lab:
        subprocess.run([..., "--devices", str(lab.profile_path)], env=lab.env)
        lab.relay_log()        # [(monotonic_ns, channel, on), ...] as the board received them

Below it, what tests and ``benchmarks/bench_realtime.py`` share: :func:`write_protocol`,
:func:`run_engine` (``aerosafe run`` as a child process), :func:`relay_edges` (the engine's relay
events matched to the frames the board got) and :func:`sample_spacing_s`.

The purifier's fan is not coupled to the world: a new purifier state re-solves the room's
flow, which would hold every sensor's answer for tens of milliseconds.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from ruamel.yaml import YAML

from aerosafe_daq.agent import TOKEN_ENV
from aerosafe_daq.agent.backends import SimBackend
from aerosafe_daq.agent.server import AgentServer
from aerosafe_daq.protocol import load_testbed
from aerosafe_daq.protocol.testbed import Testbed
from aerosafe_daq.recording import Session
from aerosafe_daq.sim.emulators.alsa_mic import fake_alsa_mic, pattern
from aerosafe_daq.sim.emulators.lcus import LcusEmulator
from aerosafe_daq.sim.emulators.sps30_model import BACKGROUND
from aerosafe_daq.sim.emulators.sps30_shdlc import Sps30ShdlcEmulator
from aerosafe_daq.sim.emulators.vesync_cloud import VesyncCloud
from aerosafe_daq.sim.world import World

REPO = Path(__file__).resolve().parents[1]
TESTBED = REPO / "protocols" / "testbeds" / "chamber-3x3.yaml"
SIM_PROFILE = REPO / "protocols" / "devices" / "sim.yaml"
FOG_CHANNEL, VALVE_CHANNEL = 1, 2
RELAY_OF_CHANNEL = {FOG_CHANNEL: "fog", VALVE_CHANNEL: "compressor"}
CHANNEL_OF_ROLE = {"cougher.fog": FOG_CHANNEL, "cougher.compressor": VALVE_CHANNEL}
AGENTS = ("cougher", "purifier")
EMAIL = "lab.operator@example.org"
PASSWORD = "fake-password-for-the-local-emulator"
AGENT_TOKEN = "a9e7" * 16
"""The rover agents' token (both agents share it, as a lab's may); in :attr:`EmulatedLab.env`."""
PURIFIER_NAME = "Lab purifier"
MIC_SAMPLERATE, MIC_CHANNELS, MIC_SECONDS = 16000, 4, 10


class _WorldLink:
    """The emulators' one way into the world: a lock around it (it is not thread-safe), or
    constant room air and no physics when there is none."""

    def __init__(self, world: World | None):
        self.world = world
        self._lock = threading.Lock()

    def reading(self, sensor_id: str) -> dict[str, float] | tuple[float, ...]:
        if self.world is None:
            return BACKGROUND
        with self._lock:
            return self.world.read_sensor(sensor_id)

    def relay(self, channel: int, on: bool) -> None:
        if self.world is not None and channel in RELAY_OF_CHANNEL:
            with self._lock:
                self.world.set_relay(RELAY_OF_CHANNEL[channel], on)

    def place(self, agent: str, cell: tuple[int, int], heading: str) -> None:
        if self.world is not None:
            with self._lock:
                self.world.place(agent, cell, heading)


class _Board(LcusEmulator):
    """The LCUS emulator, telling the world each switch it makes (power loss included)."""

    def __init__(self, link: _WorldLink):
        super().__init__(channels=2)
        self._world_link = link

    def _switch(self, channel: int, on: bool, now_ns: int) -> None:
        changed = self._history[channel][-1].on != on
        super()._switch(channel, on, now_ns)
        if changed:
            self._world_link.relay(channel, on)


class _Rover(SimBackend):
    """The sim motion backend, placing the world's rover on arrival; ``stuck`` gotos never
    arrive (the rover drives on until the agent's timeout stops it)."""

    def __init__(self, testbed: Testbed, agent: str, link: _WorldLink, speed_m_per_s: float):
        home = testbed.agents[agent]
        super().__init__(testbed, speed_m_per_s=speed_m_per_s, start_cell=tuple(home.home),
                         start_heading=home.heading)
        self.agent, self._world_link = agent, link
        self.stuck: int | None = 0
        """Gotos left that never arrive; ``None``: all of them."""
        self._stuck_lock = threading.Lock()

    def goto(self, cell: tuple[int, int], heading: str) -> bool:
        if self._take_stuck():
            self._halt.clear()  # the agent repeats stop() until the drive ends
            self._halt.wait()
            return False
        arrived = super().goto(cell, heading)
        if arrived:
            self._world_link.place(self.agent, tuple(cell), heading)
        return arrived

    def _take_stuck(self) -> bool:
        with self._stuck_lock:
            if self.stuck is None:
                return True
            if self.stuck > 0:
                self.stuck -= 1
                return True
            return False


class EmulatedLab:
    """Every device of the lab emulated on this host; a context manager (see the module)."""

    def __init__(self, folder: Path, *, sensors: int | Sequence[str] | None = None,
                 mic: bool = False, world: World | None = None, testbed: Path = TESTBED,
                 silent_limit: str = "10 s", rover_timeout: str = "10 s",
                 rover_speed_m_per_s: float = 10.0, sensor_interval_s: float = 1.0):
        self.folder = Path(folder)
        self.testbed_path = Path(testbed)
        self.testbed: Testbed = world.testbed if world is not None else load_testbed(testbed)
        ids = [s.id for s in self.testbed.sensors]
        if sensors is None:
            chosen = ids
        elif isinstance(sensors, int):
            chosen = ids[:sensors]
        else:
            chosen = list(sensors)
        unknown = [s for s in chosen if s not in ids]
        if unknown or not chosen:
            raise ValueError(f"sensors {unknown or chosen}: pick from {', '.join(ids)}")
        self.sensor_ids: list[str] = chosen
        self.mic, self.world = mic, world
        self.silent_limit, self.rover_timeout = silent_limit, rover_timeout
        self.rover_speed_m_per_s = rover_speed_m_per_s
        self.sensor_interval_s = sensor_interval_s
        self.profile_path = self.folder / "devices" / "emulated.yaml"
        self.env: dict[str, str] = dict(os.environ)
        """The environment a child process (``aerosafe run``) needs to see every device."""
        self.sensors: dict[str, Sps30ShdlcEmulator] = {}
        self.board: LcusEmulator | None = None
        self.agents: dict[str, AgentServer] = {}
        self.cloud: VesyncCloud | None = None
        self.purifier_cid = ""
        self._rovers: dict[str, _Rover] = {}
        self._link = _WorldLink(world)
        self._stack = contextlib.ExitStack()

    # -- lifetime ---------------------------------------------------------------------------
    def __enter__(self) -> EmulatedLab:
        try:
            self._start()
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def _start(self) -> None:
        dev = self.folder / "dev"
        dev.mkdir(parents=True, exist_ok=True)
        for sensor_id in self.sensor_ids:
            emulator = Sps30ShdlcEmulator(lambda s=sensor_id: self._link.reading(s),
                                          serial=f"EMU{sensor_id.upper()}",
                                          interval_s=self.sensor_interval_s,
                                          link=dev / f"sps30-{sensor_id}")
            self.sensors[sensor_id] = self._stack.enter_context(emulator)
        self.board = self._stack.enter_context(_Board(self._link))
        for agent in AGENTS:
            rover = _Rover(self.testbed, agent, self._link, self.rover_speed_m_per_s)
            self._rovers[agent] = rover
            self.agents[agent] = self._stack.enter_context(
                AgentServer(rover, "127.0.0.1", 0, token=AGENT_TOKEN).start())
        self.cloud = self._stack.enter_context(VesyncCloud())
        self.cloud.add_account(EMAIL, PASSWORD)
        self.purifier_cid = self.cloud.add_purifier(EMAIL, name=PURIFIER_NAME).cid
        credentials = self.folder / "vesync-credentials"
        credentials.write_text(f"{EMAIL}\n{PASSWORD}\n")
        credentials.chmod(0o600)
        if self.mic:
            home = self.folder / "mic-home"
            home.mkdir(exist_ok=True)
            samples = pattern(MIC_SAMPLERATE * MIC_SECONDS, MIC_CHANNELS)
            self.env = self._stack.enter_context(fake_alsa_mic(home, samples)).env
        self.env = {**self.env, TOKEN_ENV: AGENT_TOKEN}
        self.profile_path.parent.mkdir(parents=True, exist_ok=True)
        with self.profile_path.open("w") as out:
            writer = YAML(typ="safe", pure=True)
            writer.default_flow_style, writer.width = False, 4096
            writer.dump(self.profile(credentials), out)

    def profile(self, credentials: Path) -> dict[str, Any]:
        """The device profile naming every emulated device (what ``emulated.yaml`` holds)."""
        assert self.board is not None and self.cloud is not None
        sensors: dict[str, Any] = {
            s: {"driver": "sps30-uart", "port": e.port, "silent_limit": self.silent_limit}
            for s, e in self.sensors.items()}
        if len(sensors) < len(self.testbed.sensors):
            sensors["*"] = {"driver": "sim", "silent_limit": self.silent_limit}
        rovers = {a: {"driver": "rover-agent", "address": self.address(a),
                      "speed": f"{self.rover_speed_m_per_s:g} m/s",
                      "timeout": self.rover_timeout} for a in AGENTS}
        relay = {"driver": "relay-lcus", "port": self.board.port}
        profile: dict[str, Any] = {
            "name": "emulated",
            "description": "every device emulated on this host (tests/emulated_lab.py)",
            "sensors": sensors,
            "cougher": {"rover": rovers["cougher"], "fog": {**relay, "channel": FOG_CHANNEL},
                        "compressor": {**relay, "channel": VALVE_CHANNEL}},
            "purifier": {"rover": rovers["purifier"],
                         "fan": {"driver": "vesync", "model": "core-200s",
                                 "device_name": PURIFIER_NAME,
                                 "credentials_file": str(credentials),
                                 "base_url": self.cloud.url, "timeout": "5 s"}},
            "ac": {"driver": "sim"},
        }
        if self.mic:
            profile["microphone"] = {"driver": "sounddevice", "device": "fakemic",
                                     "channels": MIC_CHANNELS, "samplerate": MIC_SAMPLERATE}
        return profile

    def address(self, agent: str) -> str:
        host, port = self.agents[agent].address
        return f"{host}:{port}"

    # -- what tests look at -----------------------------------------------------------------
    def relay_log(self) -> list[tuple[int, int, bool]]:
        """Every good relay frame the board received: (host monotonic ns at arrival, channel,
        on), oldest first; repeats of the same state included."""
        assert self.board is not None
        with self.board._cond:
            frames = list(self.board.frames)
        return [(ns, frame[1], bool(frame[2])) for ns, frame in frames]

    def relays_on(self) -> dict[int, bool]:
        """Each board channel's state now."""
        assert self.board is not None
        return {ch: self.board.is_on(ch) for ch in RELAY_OF_CHANNEL}

    # -- faults -----------------------------------------------------------------------------
    def unplug_sensor(self, sensor_id: str) -> None:
        """Pull the sensor's cable: its port (and stable link) vanish."""
        self.sensors[sensor_id].unplug()

    def replug_sensor(self, sensor_id: str) -> None:
        self.sensors[sensor_id].replug()

    def rover_stuck(self, agent: str, gotos: int | None = 1) -> None:
        """The next ``gotos`` gotos of ``agent`` never arrive (``None``: none ever does); the
        agent answers ``timeout`` when the driver's timeout runs out."""
        rover = self._rovers[agent]
        with rover._stuck_lock:
            rover.stuck = gotos

    def cloud_error(self, count: int = 1, status: int = 400) -> None:
        """The cloud answers the next ``count`` purifier commands with HTTP ``status`` (400:
        refused, not retried; 5xx are retried by the driver with backoff)."""
        assert self.cloud is not None
        self.cloud.fail_next(count, status, only="bypassV2")


# -- running the engine on the lab, and reading back what happened ----------------------------
def write_protocol(path: Path, *, trials: int = 2, baseline: str = "3 s", record: str = "6 s",
                   count: int = 2, interval: str = "3 s", duration: str = "0.5 s",
                   fog: str = "1 s", testbed: Path = TESTBED) -> Path:
    """A short protocol of ``trials`` coughs at [1, 1] (headings N, E, S, W in turn), settle
    ``until: none``. It names the sim profile: ``--devices`` must override it."""
    headings = "NESW"
    lines = [f"name: {Path(path).stem}", f"testbed: {testbed}", f"devices: {SIM_PROFILE}",
             "seed: 3", "defaults:", f"  baseline: {baseline}", f"  record: {record}",
             "  settle: {until: none}",
             f"  cough: {{count: {count}, interval: {interval}, duration: {duration}, "
             f"fog: {fog}}}", "trials:"]
    lines += [f"  - trial: {{cough_cell: [1, 1], orientation: {headings[i % 4]}}}"
              for i in range(trials)]
    Path(path).write_text("\n".join(lines) + "\n")
    return Path(path)


def engine_command(protocol: Path, lab: EmulatedLab, out: Path) -> list[str]:
    """``aerosafe run PROTOCOL --devices <the lab's profile> --out OUT`` in this Python."""
    return [sys.executable, "-m", "aerosafe_daq", "run", str(protocol), "--devices",
            str(lab.profile_path), "--out", str(out)]


def run_engine(protocol: Path, lab: EmulatedLab, out: Path,
               timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    """Run the engine to the end, unattended (no terminal, stdin closed)."""
    return subprocess.run(engine_command(protocol, lab, out), env=lab.env, cwd=REPO,
                          stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=timeout_s, check=False)


@dataclass(frozen=True)
class RelayEdge:
    """One relay command of the engine and the frame that carried it to the board (session
    epoch ns; ``arrived_ns`` None when no such frame arrived)."""

    trial: int
    role: str
    on: bool
    scheduled_ns: int
    sent_ns: int
    arrived_ns: int | None

    @property
    def error_ms(self) -> float:
        """Arrival at the board minus the scheduled time (ms)."""
        if self.arrived_ns is None:
            return float("nan")
        return (self.arrived_ns - self.scheduled_ns) / 1e6


def epoch_offset_ns(session: Session) -> int:
    """Session epoch ns minus host monotonic ns (one anchor, from session.json)."""
    return int(session.meta["clock"]["epoch_minus_monotonic_ns"])


def relay_edges(session: Session, relay_log: list[tuple[int, int, bool]]
                ) -> tuple[list[RelayEdge], list[tuple[int, int, bool]]]:
    """The engine's relay events matched to the board's frames, and the frames no event
    accounts for (session epoch ns). Each event takes the first unclaimed frame of its channel
    and state that arrived after it was sent."""
    offset = epoch_offset_ns(session)
    frames = [(ns + offset, channel, on) for ns, channel, on in relay_log]
    claimed = [False] * len(frames)
    events = session.events
    rows = events[events.source.isin(list(CHANNEL_OF_ROLE)) & events.kind.isin(["on", "off"])]
    edges = []
    for row in rows.sort_values("time").itertuples():
        value = json.loads(row.value)
        channel, on = CHANNEL_OF_ROLE[row.source], row.kind == "on"
        sent = int(value["sent_ns"])
        found = next((i for i, (ns, ch, state) in enumerate(frames) if not claimed[i]
                      and ch == channel and state == on and ns >= sent), None)
        if found is not None:
            claimed[found] = True
        edges.append(RelayEdge(int(row.trial), row.source, on, int(value["scheduled_ns"]), sent,
                               frames[found][0] if found is not None else None))
    left = [frame for frame, used in zip(frames, claimed, strict=True) if not used]
    return edges, left


def sample_spacing_s(session: Session, sensors: Sequence[str] | None = None
                     ) -> dict[str, np.ndarray]:
    """Per sensor, the gaps (s) between its consecutive samples inside each trial."""
    pm = session.pm
    out = {}
    for sensor in sensors if sensors is not None else sorted(pm.sensor.unique()):
        gaps = [np.diff(group.time.astype("int64").to_numpy()) / 1e9
                for _, group in pm[pm.sensor == sensor].sort_values("time").groupby("trial")]
        out[sensor] = np.concatenate(gaps) if gaps else np.array([])
    return out
