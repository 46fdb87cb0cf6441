"""Remote devices end to end through a real Mosquitto broker on loopback: a NodeServer in this
process serves small fake devices, and the engine opens them as a profile's ``driver: node``
devices (``open_device``), so what runs is what a lab runs across two hosts: the broker as
docs/multi-host.md sets a lab's up (no anonymous clients, a user per host, per-host ACLs) and
every command sealed with the lab's node key."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from pathlib import Path

import paho.mqtt.client as mqtt
import pytest

from aerosafe_daq.devices.base import (
    DeviceBase,
    DeviceError,
    DeviceInfo,
    DeviceNotConnectedError,
    DeviceTimeoutError,
    PmSample,
    Pose,
    PurifierStatus,
)
from aerosafe_daq.devices.registry import DeviceContext, open_device
from aerosafe_daq.protocol import load_profile, load_testbed
from aerosafe_daq.remote import wire
from aerosafe_daq.remote.client import NodeLink, RemotePmSample
from aerosafe_daq.remote.node import NodeServer
from tests.conftest import PROTOCOLS
from tests.mqtt_broker import ENGINE_USER, NODE_KEY, Broker, lab_broker, mosquitto_path


@pytest.fixture(autouse=True)
def node_key_in_the_environment(monkeypatch):
    """Profiles with node devices are refused at load without a node key; the devices here get
    their environment passed explicitly, so this only lets the profiles load."""
    monkeypatch.setenv(wire.KEY_ENV, NODE_KEY)


TESTBED = load_testbed(PROTOCOLS / "testbeds" / "chamber-3x3.yaml")
NODE = "bench"
OFFSET_NS = 5_000_000_000

pytestmark = pytest.mark.skipif(
    mosquitto_path() is None,
    reason="needs the mosquitto broker: install the Debian package mosquitto (CI does)")


# ---- fake devices on the node ---------------------------------------------------------------
class FakeRelay(DeviceBase):
    driver = "fake"

    def __init__(self, role: str):
        super().__init__(role)
        self.state = False
        self.calls: list[tuple] = []

    def describe(self) -> DeviceInfo:
        return DeviceInfo(self.driver, self.role, serial=f"R-{self.role}")

    def set(self, on: bool) -> None:
        self.calls.append(("set", on))
        self.state = bool(on)

    def pulse(self, seconds: float) -> None:
        self.calls.append(("pulse", seconds))
        self.state = True
        time.sleep(seconds)
        self.state = False


class FakeRover(DeviceBase):
    driver = "fake"

    def __init__(self, role: str = "cougher.rover"):
        super().__init__(role)
        self.calls: list[tuple] = []
        self.release = threading.Event()
        """Set to let a blocked ``pose`` return."""
        self.posing = threading.Event()
        """Set once a ``pose`` is under way on the node."""

    def goto(self, cell: tuple[int, int], heading: str, timeout_s: float | None = None) -> Pose:
        self.calls.append(("goto", cell, heading, timeout_s))
        if cell == (9, 9):
            raise DeviceTimeoutError("did not reach (9, 9) in time", role=self.role)
        if cell == (8, 8):
            raise DeviceNotConnectedError("agent went away", role=self.role)
        return Pose(cell, heading, False, x_m=cell[1] + 0.5, y_m=cell[0] + 0.5)

    def pose(self) -> Pose:
        self.posing.set()
        self.release.wait(10.0)  # longer than any profile timeout here
        return Pose((0, 0), "N")

    def stop(self) -> None:
        self.calls.append(("stop",))

    def ping(self) -> float:
        return 0.001


class FakePurifier(DeviceBase):
    driver = "fake"

    def __init__(self, role: str = "purifier.fan"):
        super().__init__(role)
        self.power, self.fan, self.mode = False, None, "manual"

    def set(self, power: bool, fan: int | None = None, mode: str | None = None) -> None:
        self.power, self.fan = power, fan if fan is not None else self.fan
        self.mode = mode or self.mode

    def status(self) -> PurifierStatus:
        return PurifierStatus(self.power, self.fan, self.mode, filter_life=87)


class FakeSensor(DeviceBase):
    """A new reading each call once a second has passed on ``clock``, stamped by it; its
    ``pm1_0`` is ``base`` plus its number (1, 2, ...), the node's sequence number."""

    driver = "fake"

    def __init__(self, clock, role: str = "sensors.pm-11", base: int = 0):
        super().__init__(role)
        self.clock, self.base, self.count, self._last_ns = clock, base, 0, None

    def read(self) -> PmSample | None:
        now = self.clock.monotonic_ns()
        if self._last_ns is not None and now - self._last_ns < 1_000_000_000:
            return None
        self._last_ns, self.count = now, self.count + 1
        return PmSample(float(self.base + self.count), 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 0.5,
                        host_ns=now)

    def clean(self) -> None:
        pass


class OffsetClock:
    """The node host's clock: ``offset_ns`` (5 s) ahead of ours."""

    def __init__(self, offset_ns: int = OFFSET_NS):
        self.offset_ns = offset_ns

    def monotonic_ns(self) -> int:
        return time.monotonic_ns() + self.offset_ns

    @property
    def now_s(self) -> float:
        return self.monotonic_ns() / 1e9

    def sleep(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)

    def time_ns(self) -> int:
        return time.time_ns()


# ---- the rig ----------------------------------------------------------------------------------
@pytest.fixture
def broker(tmp_path: Path):
    """A started lab broker (tests/mqtt_broker.py: passwords and per-host ACLs)."""
    with lab_broker(tmp_path / "broker") as started:
        yield started


def login(broker: Broker, user: str) -> dict[str, str]:
    """The environment of ``user`` on ``broker``: its password where it has users; the key."""
    return broker.login(user) if broker.users else {wire.KEY_ENV: NODE_KEY}


def raw_client(broker: Broker, client_id: str, user: str) -> mqtt.Client:
    """A bare paho client logged in as ``user`` (not connected)."""
    client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=client_id)
    env = broker.login(user)
    client.username_pw_set(env[wire.USERNAME_ENV], env[wire.PASSWORD_ENV])
    return client


ENTRY = "{{driver: node, node: {node}, device: {role}, timeout: {timeout}, online: {online}}}"


class Rig:
    """Starts nodes and opens the engine's remote devices; closes everything afterwards."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.servers: list[NodeServer] = []
        self.devices: list = []
        self.links: list[NodeLink] = []
        self.logs: list[str] = []
        self._profiles = 0
        self.engine_env: dict[str, str] = {}

    def serve(self, broker: Broker, devices: dict, *, name: str = NODE,
              environ: dict | None = None, **options) -> NodeServer:
        env = login(broker, name) if environ is None else environ
        config = wire.BrokerConfig.from_url(broker.url, environ=env,
                                            ca_certs=str(broker.ca_path) if broker.tls else None)
        server = NodeServer(name, devices, config, log=self.logs.append,
                            **{"grace_s": 1.0, **options})
        self.servers.append(server)
        server.start(timeout_s=5.0)
        return server

    def profile(self, broker: Broker, roles: list[str], *, node: str = NODE,
                timeout: str = "2 s", online: str = "3 s"):
        """A loaded profile whose ``roles`` are served by ``node`` under the same names."""
        groups: dict[str, list[str]] = {}
        for role in roles:
            group, _, name = role.partition(".")
            entry = ENTRY.format(node=node, role=role, timeout=timeout, online=online)
            if role.endswith(".rover"):
                entry = entry[:-1] + ", goto_timeout: 2 s}"
            groups.setdefault(group, []).append(f"  {name}: {entry}")
        ca = f", ca_certs: '{broker.ca_path}'" if broker.tls else ""
        text = f"name: remote\nbroker: {{url: '{broker.url}'{ca}}}\n"
        for group, lines in groups.items():
            text += f"{group}:\n" + "\n".join(lines) + "\n"
        self._profiles += 1
        path = self.folder / f"remote-{self._profiles}.yaml"
        path.write_text(text)
        self.engine_env = login(broker, ENGINE_USER)
        return load_profile(path, TESTBED)

    def open(self, profile, role: str, environ: dict | None = None):
        """The engine's device of ``role``, connected (``driver: node``)."""
        env = self.engine_env if environ is None else environ
        config = wire.BrokerConfig.from_settings(profile.broker, environ=env)
        context = DeviceContext(broker=config)
        device = open_device(role, profile.entry(role), context)
        assert device.describe().driver == "node"
        device.connect()
        self.devices.append(device)
        return device

    def link(self, broker: Broker) -> NodeLink:
        """A link of another engine (not the process's shared one)."""
        link = NodeLink(wire.BrokerConfig.from_url(broker.url, environ=login(broker,
                                                                             ENGINE_USER)))
        self.links.append(link)
        return link

    def close(self) -> None:
        """Everything closed, the engine's devices first (idempotent)."""
        for device in reversed(self.devices):
            with contextlib.suppress(Exception):
                device.close()
        for link in self.links:
            link.close()
        for server in self.servers:
            for dev in server.devices.values():
                if isinstance(dev, FakeRover):
                    dev.release.set()
            server.close()
        self.devices, self.links, self.servers = [], [], []
        with NodeLink._links_lock:  # a failed test may have left a shared link open
            left, NodeLink._links = list(NodeLink._links.values()), {}
        for link in left:
            link.close()


@pytest.fixture
def rig(tmp_path):
    made = Rig(tmp_path)
    yield made
    made.close()


def wait_for(predicate, timeout_s: float, what: str, every_s: float = 0.01):
    """Poll ``predicate`` until it is truthy (its value) or fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not within {timeout_s:g} s")
        time.sleep(every_s)


def next_reading(sensor, timeout_s: float = 3.0) -> tuple[RemotePmSample, int]:
    """The next remote reading and our monotonic_ns() as it was taken (polled every ms)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        sample = sensor.read()
        if sample is not None:
            return sample, time.monotonic_ns()
        time.sleep(0.001)
    raise AssertionError(f"no reading from {sensor.role} within {timeout_s:g} s")


# ---- commands -------------------------------------------------------------------------------
def test_relay_rover_and_purifier_commands_reach_the_node(broker, rig):
    fog, rover, fan = FakeRelay("cougher.fog"), FakeRover(), FakePurifier()
    rig.serve(broker, {"cougher.fog": fog, "cougher.rover": rover, "purifier.fan": fan})
    profile = rig.profile(broker, ["cougher.fog", "cougher.rover", "purifier.fan"])
    relay = rig.open(profile, "cougher.fog")
    info = relay.describe()
    assert (info.serial, info.detail["node"], info.detail["node_driver"]) == (
        "R-cougher.fog", NODE, "fake")
    assert relay.health() is None

    relay.set(True)
    assert fog.state and relay.state
    relay.set(False)
    assert not fog.state and not relay.state
    relay.pulse(0.2)
    assert fog.calls == [("set", True), ("set", False), ("pulse", 0.2)]
    assert not fog.state and not relay.state

    remote_rover = rig.open(profile, "cougher.rover")
    pose = remote_rover.goto((1, 2), "E")
    assert pose == Pose((1, 2), "E", False, x_m=2.5, y_m=1.5)
    assert isinstance(pose.cell, tuple)
    assert rover.calls[-1] == ("goto", (1, 2), "E", 2.0)  # the profile's goto_timeout
    remote_rover.stop()
    assert rover.calls[-1] == ("stop",)
    assert remote_rover.ping() < 2.0

    purifier = rig.open(profile, "purifier.fan")
    purifier.set(True, fan=2)
    status = purifier.status()
    assert status == PurifierStatus(True, 2, "manual", filter_life=87)
    assert isinstance(status, PurifierStatus)


@pytest.mark.parametrize(("cell", "error"), [((9, 9), DeviceTimeoutError),
                                             ((8, 8), DeviceNotConnectedError)])
def test_a_device_error_on_the_node_comes_back_as_the_same_class(broker, rig, cell, error):
    rig.serve(broker, {"cougher.rover": FakeRover()})
    rover = rig.open(rig.profile(broker, ["cougher.rover"]), "cougher.rover")
    with pytest.raises(error) as info:
        rover.goto(cell, "N")
    assert type(info.value) is error
    assert f"node {NODE}" in str(info.value)
    assert info.value.role == "cougher.rover"
    assert rover.goto((0, 1), "S").cell == (0, 1)  # the node goes on serving


def test_opening_a_device_of_a_node_that_is_not_online_fails_in_time(broker, rig):
    profile = rig.profile(broker, ["cougher.fog"], node="ghost", online="1 s")
    began = time.monotonic()
    with pytest.raises(DeviceNotConnectedError) as info:
        rig.open(profile, "cougher.fog")
    assert time.monotonic() - began < 3.0
    message = str(info.value)
    assert "'ghost'" in message and "aerosafe node --name ghost" in message
    assert broker.url in message


def test_opening_a_device_of_a_stopped_node_says_it_stopped(broker, rig):
    rig.serve(broker, {"cougher.fog": FakeRelay("cougher.fog")}).close()
    profile = rig.profile(broker, ["cougher.fog"], online="1 s")
    with pytest.raises(DeviceNotConnectedError, match=r"offline \(stopped\)"):
        rig.open(profile, "cougher.fog")


def test_asking_for_a_role_the_node_does_not_serve_names_what_it_serves(broker, rig):
    rig.serve(broker, {"cougher.fog": FakeRelay("cougher.fog"),
                       "purifier.fan": FakePurifier()})
    profile = rig.profile(broker, ["cougher.compressor"])
    began = time.monotonic()
    with pytest.raises(DeviceNotConnectedError) as info:
        rig.open(profile, "cougher.compressor")
    assert time.monotonic() - began < 2.0  # no waiting for a role that will not come
    message = str(info.value)
    assert "'cougher.compressor'" in message
    assert "cougher.fog" in message and "purifier.fan" in message


def test_a_command_the_node_does_not_answer_times_out(broker, rig):
    rig.serve(broker, {"cougher.rover": FakeRover()})
    rover = rig.open(rig.profile(broker, ["cougher.rover"], timeout="1 s"), "cougher.rover")
    began = time.monotonic()
    with pytest.raises(DeviceTimeoutError, match=f"node {NODE} did not answer pose"):
        rover.pose()
    took = time.monotonic() - began
    assert 0.9 <= took < 2.0
    rover.stop()  # a command stuck on the node does not block the next one


def test_a_node_that_stops_makes_its_devices_unhealthy_and_commands_fail_at_once(broker, rig):
    fog = FakeRelay("cougher.fog")
    server = rig.serve(broker, {"cougher.fog": fog})
    relay = rig.open(rig.profile(broker, ["cougher.fog"]), "cougher.fog")
    server.close()
    assert "offline" in wait_for(relay.health, 3.0, "the node's goodbye")
    began = time.monotonic()
    with pytest.raises(DeviceNotConnectedError, match="offline"):
        relay.set(True)
    assert time.monotonic() - began < 0.5
    assert not fog.state


def test_a_command_under_way_when_its_node_dies_fails_then_not_at_its_timeout(broker, rig):
    rover = FakeRover()
    server = rig.serve(broker, {"cougher.rover": rover})
    device = rig.open(rig.profile(broker, ["cougher.rover"], timeout="8 s"), "cougher.rover")
    failed: list[BaseException] = []

    def ask() -> None:
        try:
            device.pose()  # blocks on the node until released
        except DeviceError as exc:
            failed.append(exc)

    asking = threading.Thread(target=ask)
    asking.start()
    assert rover.posing.wait(3.0), "the command did not reach the node"
    began = time.monotonic()
    server.client.socket().shutdown(socket.SHUT_RDWR)  # the node dies: its will goes out
    asking.join(5.0)
    rover.release.set()
    assert failed and isinstance(failed[0], DeviceNotConnectedError), failed
    assert "during pose: no answer will come" in str(failed[0])
    assert time.monotonic() - began < 3.0  # not the 8 s of the profile's timeout


# ---- readings and clocks ----------------------------------------------------------------------
def test_readings_are_on_the_engine_clock_with_the_node_offset(broker, rig):
    clock = OffsetClock()
    rig.serve(broker, {"sensors.pm-11": FakeSensor(clock)}, clock=clock)
    sensor = rig.open(rig.profile(broker, ["sensors.pm-11"]), "sensors.pm-11")
    offset = sensor.describe().detail["clock_offset_ns"]
    assert abs(offset - OFFSET_NS) < 20e6

    lags = []
    for _ in range(3):
        sample, arrived_ns = next_reading(sensor)
        assert isinstance(sample, RemotePmSample) and sample.node == NODE
        assert abs(sample.node_ns - sample.host_ns - OFFSET_NS) < 20e6
        assert abs(sample.offset_ns - OFFSET_NS) < 20e6
        assert sample.node_ns - sample.host_ns == sample.offset_ns
        lag = arrived_ns - sample.host_ns
        assert -20e6 < lag < 200e6, f"host_ns {lag / 1e6:.1f} ms from its arrival"
        lags.append(lag)
    # latency on a busy machine comes and goes; a wrong offset would be there every time
    assert min(abs(lag) for lag in lags) < 20e6, [f"{lag / 1e6:.1f} ms" for lag in lags]


def test_no_reading_is_lost_or_doubled_across_a_broker_restart(broker, rig):
    clock, fog = OffsetClock(), FakeRelay("cougher.fog")
    fake = FakeSensor(clock)
    server = rig.serve(broker, {"sensors.pm-11": fake, "cougher.fog": fog}, clock=clock)
    profile = rig.profile(broker, ["sensors.pm-11", "cougher.fog"])
    sensor, relay = rig.open(profile, "sensors.pm-11"), rig.open(profile, "cougher.fog")
    got: list[float] = []

    def drain():
        while (sample := sensor.read()) is not None:
            got.append(sample.pm1_0)
        return got

    wait_for(lambda: len(drain()) >= 2, 5.0, "two readings before the restart")
    # broker.restart(), held down until the node has taken a reading it could not send
    broker.stop()
    wait_for(lambda: not server.client.is_connected(), 3.0, "the node to see the broker go")
    during = fake.count
    wait_for(lambda: fake.count >= during + 1, 3.0, "a reading taken with no broker")
    broker.start()
    taken = fake.count
    wait_for(lambda: drain() and max(got) >= taken + 2, 10.0,
             "readings after the broker came back")
    wait_for(lambda: len(set(drain())) == max(got) - min(got) + 1, 3.0, "the replay")
    numbers = sorted(got)
    assert numbers == list(range(int(numbers[0]), int(numbers[-1]) + 1)), numbers
    assert any("lost the broker" in line for line in rig.logs)
    assert wait_for(lambda: sensor.health() is None and relay.health() is None, 3.0,
                    "the node online again") is True
    relay.set(True)  # and commands go through again
    assert fog.state


def test_a_restarted_node_is_measured_again_and_its_readings_go_on(broker, rig):
    first_clock = OffsetClock()
    first = rig.serve(broker, {"sensors.pm-11": FakeSensor(first_clock)}, clock=first_clock)
    sensor = rig.open(rig.profile(broker, ["sensors.pm-11"]), "sensors.pm-11")
    before, _ = next_reading(sensor)
    assert abs(before.offset_ns - OFFSET_NS) < 20e6
    first.close()  # the node's host restarts its process: a new boot, another clock
    wait_for(sensor.health, 3.0, "the node's goodbye")
    clock = OffsetClock(7 * OFFSET_NS // 5)
    fake = FakeSensor(clock, base=1000)
    rig.serve(broker, {"sensors.pm-11": fake}, clock=clock)
    got: list[RemotePmSample] = []

    def drain():
        while (sample := sensor.read()) is not None:
            got.append(sample)
        return got

    wait_for(lambda: len(drain()) >= 3, 6.0, "three readings of the new boot")
    wait_for(lambda: len(drain()) >= fake.count - 1, 2.0, "the readings kept on the node")
    assert sensor.health() is None
    for sample in got:
        assert sample.pm1_0 > 1000
        assert abs(sample.offset_ns - 7 * OFFSET_NS // 5) < 20e6
    numbers = sorted(int(sample.pm1_0) - 1000 for sample in got)
    # every reading the new boot took once the engine was listening, its first included
    assert numbers == list(range(1, numbers[-1] + 1)), numbers


def test_a_reading_delivered_twice_is_read_once(broker, rig):
    clock = OffsetClock()
    rig.serve(broker, {"sensors.pm-11": FakeSensor(clock)}, clock=clock)
    sensor = rig.open(rig.profile(broker, ["sensors.pm-11"]), "sensors.pm-11")
    topic = wire.node_topic(NODE, "pm", "sensors.pm-11")
    heard: list[bytes] = []
    raw = raw_client(broker, "echo", ENGINE_USER)
    raw.on_message = lambda _c, _u, message: heard.append(message.payload)
    raw.connect(broker.host, broker.port)
    raw.subscribe(topic, qos=1)
    raw.loop_start()
    try:
        first, _ = next_reading(sensor)
        wait_for(lambda: heard, 3.0, "the raw client to hear a reading")
        second, _ = next_reading(sensor)
        # QoS 1 is at least once: the broker may hand the same reading over again
        raw.publish(topic, heard[-1], qos=1).wait_for_publish(3.0)
        third, _ = next_reading(sensor)
    finally:
        raw.disconnect()
        raw.loop_stop()
    assert [first.pm1_0 + 1, first.pm1_0 + 2] == [second.pm1_0, third.pm1_0]
    assert sensor.read() is None


def test_a_node_refuses_devices_it_cannot_serve_and_bad_names():
    config = wire.BrokerConfig.from_url("mqtt://127.0.0.1:1", environ={wire.KEY_ENV: NODE_KEY})
    with pytest.raises(DeviceError, match="microphone cannot be served"):
        NodeServer(NODE, {"microphone": DeviceBase("microphone")}, config, log=print)
    with pytest.raises(DeviceError, match="node name 'lab/bench'"):
        NodeServer("lab/bench", {"cougher.fog": FakeRelay("cougher.fog")}, config, log=print)


# ---- safety -----------------------------------------------------------------------------------
def test_relays_go_off_on_the_node_when_the_broker_is_gone_for_the_grace_time(broker, rig):
    fog = FakeRelay("cougher.fog")
    rig.serve(broker, {"cougher.fog": fog}, grace_s=1.0)
    relay = rig.open(rig.profile(broker, ["cougher.fog"]), "cougher.fog")
    relay.set(True)
    assert fog.state
    broker.kill()
    killed = time.monotonic()
    wait_for(lambda: not fog.state, 1.0 + 1.5, "the relay to go off on the node")
    off_ns = time.monotonic_ns()
    assert time.monotonic() - killed >= 0.8  # a blip shorter than the grace is ridden out
    assert any("no broker for 1 s" in line for line in rig.logs)
    # back on the broker, the engine learns of it: the relay's state, and the event at the
    # node's time of it (not at its late arrival)
    told = []
    relay.link.listeners.append(lambda *event: told.append(event))
    broker.start()
    wait_for(lambda: not relay.state, 5.0, "the engine's relay state to follow the node")
    source, kind, value, host_ns = next(e for e in told if e[1] == "relay off")
    assert (source, value["role"]) == (f"nodes.{NODE}", "cougher.fog")
    assert host_ns is not None and abs(host_ns - off_ns) < 0.2e9, (host_ns - off_ns) / 1e9


def test_a_relay_goes_off_when_the_engine_that_switched_it_on_dies(broker, rig):
    fog, compressor = FakeRelay("cougher.fog"), FakeRelay("cougher.compressor")
    rig.serve(broker, {"cougher.fog": fog, "cougher.compressor": compressor})
    relay = rig.open(rig.profile(broker, ["cougher.fog"]), "cougher.fog")
    other = rig.link(broker)  # a second engine, which lives on
    other.attach(NODE, "cougher.compressor", timeout_s=3.0)
    other.send(NODE, "cougher.compressor", "set", {"on": True})
    relay.set(True)
    assert fog.state and compressor.state
    # the engine's connection dies without a goodbye: the broker publishes its will
    relay.link.client.socket().shutdown(socket.SHUT_RDWR)
    wait_for(lambda: not fog.state, 3.0, "the dead engine's relay to go off")
    assert compressor.state, "another engine's relay went off too"
    assert any("went offline" in line for line in rig.logs)
    # the engine's link comes back by itself, and its relay can be switched on again
    wait_for(lambda: relay.link.client.is_connected() and relay.health() is None, 5.0,
             "the engine's link back")
    relay.set(True)
    assert fog.state


def test_a_second_node_of_the_same_name_is_refused_and_a_stale_status_is_not(broker, rig):
    rig.serve(broker, {"cougher.fog": FakeRelay("cougher.fog")})
    with pytest.raises(DeviceError, match=f"another node of that name is online on {broker.url}"):
        rig.serve(broker, {"cougher.fog": FakeRelay("cougher.fog")})
    # a retained "online" of a node that died unseen (no will) does not hold the name
    rig.close()
    stale = raw_client(broker, "stale", NODE)  # a node of that name, once
    stale.connect(broker.host, broker.port)
    stale.loop_start()
    stale.publish(wire.node_topic(NODE, "status"), wire.encode(
        {"state": "online", "boot": "deadbeef", "node": NODE}), qos=1, retain=True
    ).wait_for_publish(2.0)
    stale.disconnect()
    stale.loop_stop()
    rig.serve(broker, {"cougher.fog": FakeRelay("cougher.fog")})


def test_devices_nodes_lists_what_the_broker_knows_with_round_trips(broker, rig, timing):
    import json

    from typer.testing import CliRunner

    from aerosafe_daq.cli import app

    runner = CliRunner()
    env = login(broker, ENGINE_USER)  # the engine's login and the node key
    empty = runner.invoke(app, ["devices", "nodes", "--broker", broker.url, "--wait", "0.3 s"],
                          env=env)
    assert empty.exit_code == 1 and "no node has said anything" in empty.output
    rig.serve(broker, {"cougher.fog": FakeRelay("cougher.fog")}, name="pi-relays")
    rig.serve(broker, {"cougher.rover": FakeRover()}, name="pi-rover").close()  # says offline
    result = runner.invoke(app, ["devices", "nodes", "--broker", broker.url, "--wait", "0.5 s",
                                 "--json"], env=env)
    assert result.exit_code == 0, result.output
    rows = {r["node"]: r for r in json.loads(result.output)["nodes"]}
    assert rows["pi-relays"]["state"] == "online"
    assert rows["pi-relays"]["devices"] == ["cougher.fog"]
    assert rows["pi-relays"]["rtt_ms"] > 0  # measured, by clock probes
    timing("devices nodes round trip", rows["pi-relays"]["rtt_ms"], 100.0, 1000.0)
    timing("devices nodes clock offset (one host, one clock)",
           abs(rows["pi-relays"]["clock_offset_ms"]), 50.0, 500.0)
    assert (rows["pi-rover"]["state"], rows["pi-rover"]["reason"]) == ("offline", "stopped")


# ---- what the broker carries that it should not --------------------------------------------
def test_garbage_is_ignored_by_the_node_and_counted_by_the_link(broker, rig):
    fog = FakeRelay("cougher.fog")
    rig.serve(broker, {"cougher.fog": fog, "sensors.pm-11": FakeSensor(OffsetClock())})
    relay = rig.open(rig.profile(broker, ["cougher.fog"]), "cougher.fog")
    link = relay.link
    before = link.garbage
    raw = raw_client(broker, "vandal", NODE)  # a buggy program with the node's login
    raw.connect(broker.host, broker.port)
    raw.loop_start()
    try:
        for payload in (b"\xff\xfe not json", b"[1, 2]", b'{"op": "set"}',
                        b'{"id": "x", "from": "vandal", "role": "cougher.fog", "op": "boom"}'):
            raw.publish(wire.node_topic(NODE, "cmd"), payload, qos=1).wait_for_publish(3.0)
        for payload in (b"\x00\x01", b'"a string"', b'{"seq": "one"}'):
            raw.publish(wire.node_topic(NODE, "pm", "sensors.pm-11"), payload,
                        qos=1).wait_for_publish(3.0)
    finally:
        raw.disconnect()
        raw.loop_stop()
    # two are not JSON objects; the third is, but unsealed
    wait_for(lambda: link.garbage - before >= 2 and link.unauthenticated >= 1, 3.0,
             "the garbage counted")
    relay.set(True)  # the node still serves
    assert fog.state
    relay.set(False)
    assert any("ignored" in line for line in rig.logs)
    assert fog.calls == [("set", True), ("set", False)]


# ---- logging in, TLS ----------------------------------------------------------------------------
def test_a_wrong_password_is_refused_naming_the_environment_variables(tmp_path, rig):
    with Broker(tmp_path / "auth", users={"engine": "right", "node": "noderight"}) as broker:
        rig.serve(broker, {"cougher.fog": FakeRelay("cougher.fog")},
                  environ={wire.USERNAME_ENV: "node", wire.PASSWORD_ENV: "noderight",
                           wire.KEY_ENV: NODE_KEY})
        profile = rig.profile(broker, ["cougher.fog"])
        began = time.monotonic()
        with pytest.raises(DeviceNotConnectedError) as info:
            rig.open(profile, "cougher.fog",
                     environ={wire.USERNAME_ENV: "engine", wire.PASSWORD_ENV: "wrong",
                              wire.KEY_ENV: NODE_KEY})
        assert time.monotonic() - began < 5.0
        message = str(info.value)
        assert "Not authorized" in message
        assert wire.USERNAME_ENV in message and wire.PASSWORD_ENV in message
        assert "wrong" not in message
        relay = rig.open(profile, "cougher.fog",
                         environ={wire.USERNAME_ENV: "engine", wire.PASSWORD_ENV: "right",
                                  wire.KEY_ENV: NODE_KEY})
        relay.set(True)
        relay.set(False)
        rig.close()


def test_a_node_with_a_wrong_password_does_not_start(tmp_path, rig):
    with Broker(tmp_path / "auth", users={"node": "right"}) as broker:
        began = time.monotonic()
        with pytest.raises(DeviceNotConnectedError, match="Not authorized"):
            rig.serve(broker, {"cougher.fog": FakeRelay("cougher.fog")},
                      environ={wire.USERNAME_ENV: "node", wire.PASSWORD_ENV: "wrong",
                               wire.KEY_ENV: NODE_KEY})
        assert time.monotonic() - began < 5.0
        rig.servers.clear()


def test_a_link_over_tls(tmp_path, rig):
    with Broker(tmp_path / "tls", tls=True) as broker:
        fog = FakeRelay("cougher.fog")
        rig.serve(broker, {"cougher.fog": fog})
        relay = rig.open(rig.profile(broker, ["cougher.fog"]), "cougher.fog")
        assert relay.describe().detail["broker"] == broker.url
        relay.set(True)
        assert fog.state
        relay.set(False)
        assert not fog.state
        rig.close()
