"""Who may switch a node's relay: only an engine holding the lab's node key, through a broker
set up as docs/multi-host.md says (no anonymous clients, a user per host, per-host ACLs).

Each test tries what the security review did (issue 22): a plain MQTT client that publishes a
well-formed command to ``aerosafe/node/<name>/cmd``. Unsealed, sealed with another key, or a
sealed command captured and sent again: the relay stays off and the node says why in one line.
"""

from __future__ import annotations

import queue
import threading
import time

import paho.mqtt.client as mqtt
import pytest

from aerosafe_daq.devices.base import DeviceError
from aerosafe_daq.devices.registry import DeviceContext, open_device
from aerosafe_daq.remote import wire
from aerosafe_daq.remote.client import NodeLink
from tests.integration.test_remote_link import (
    NODE,
    FakeRelay,
    FakeSensor,
    OffsetClock,
    Rig,
    raw_client,
    wait_for,
)
from tests.mqtt_broker import ENGINE_USER, NODE_KEY, lab_broker, mosquitto_path

pytestmark = pytest.mark.skipif(
    mosquitto_path() is None,
    reason="needs the mosquitto broker: install the Debian package mosquitto (CI does)")

CMD = wire.node_topic(NODE, "cmd")
SETTLE_S = 0.5
"""How long a command that would run is given to run (a real one takes about 1 ms)."""


@pytest.fixture(autouse=True)
def node_key_in_the_environment(monkeypatch):
    """The rig's profiles name no key_file: the key is in this process's environment, as in a
    lab shell, so they load (each device and node still gets the environment it is given)."""
    monkeypatch.setenv(wire.KEY_ENV, NODE_KEY)


@pytest.fixture
def broker(tmp_path):
    """A started lab broker (passwords, per-host ACLs)."""
    with lab_broker(tmp_path / "broker") as started:
        yield started


@pytest.fixture
def rig(tmp_path):
    made = Rig(tmp_path)
    yield made
    made.close()


def attacker(broker, user: str, client_id: str = "attacker") -> mqtt.Client:
    """A bare paho client logged in as ``user``, connected, its loop running."""
    client = raw_client(broker, client_id, user)
    connected = queue.Queue()
    client.on_connect = lambda *args: connected.put(args[3])
    client.connect(broker.host, broker.port)
    client.loop_start()
    assert not connected.get(timeout=5).is_failure
    return client


def publish(client: mqtt.Client, topic: str, payload: bytes) -> None:
    client.publish(topic, payload, qos=1).wait_for_publish(3.0)


def command(boot: str, seq: int = 1, on: bool = True, **fields) -> dict:
    return {"id": f"x{seq}", "from": "engine-intruder", "role": "cougher.fog", "op": "set",
            "args": {"on": on}, "boot": boot, "seq": seq, **fields}


def stop(client: mqtt.Client) -> None:
    client.disconnect()
    client.loop_stop()


@pytest.fixture
def served(broker, rig):
    """A node serving a fake fog relay, and the engine's relay on it (one command went)."""
    fog = FakeRelay("cougher.fog")
    server = rig.serve(broker, {"cougher.fog": fog})
    relay = rig.open(rig.profile(broker, ["cougher.fog"]), "cougher.fog")
    relay.set(False)
    return fog, server, relay


def test_an_unsealed_command_does_not_switch_the_relay(broker, rig, served):
    fog, server, relay = served
    client = attacker(broker, ENGINE_USER)  # even with the engine's broker login
    try:
        publish(client, CMD, wire.encode(command(server.boot)))
        wait_for(lambda: any("has no MAC" in line for line in rig.logs), 3.0, "the refusal")
        time.sleep(SETTLE_S)
    finally:
        stop(client)
    assert not fog.state and fog.calls == [("set", False)]
    refusals = [line for line in rig.logs if "has no MAC" in line]
    assert len(refusals) == 1 and "ignored" in refusals[0]
    relay.set(True)  # the engine's own commands still go through
    assert fog.state


def test_a_command_sealed_with_another_key_does_not_switch_the_relay(broker, rig, served):
    fog, server, _ = served
    client = attacker(broker, ENGINE_USER)
    try:
        forged = wire.seal(b"not the lab key, but long enough!", CMD, command(server.boot))
        publish(client, CMD, forged)
        tampered = wire.decode(wire.seal(NODE_KEY.encode(), CMD, command(server.boot, on=False)))
        tampered["args"] = {"on": True}  # a sealed "off" turned into "on"
        publish(client, CMD, wire.encode(tampered))
        wait_for(lambda: sum("wrong MAC" in line for line in rig.logs) == 2, 3.0,
                 "both refusals")
        time.sleep(SETTLE_S)
    finally:
        stop(client)
    assert not fog.state and fog.calls == [("set", False)]
    assert not any(NODE_KEY in line for line in rig.logs)


def test_a_captured_command_sent_again_does_not_run_again(broker, rig, served):
    fog, server, relay = served
    heard: queue.Queue = queue.Queue()
    spy = attacker(broker, NODE, "spy")  # who can read the node's commands: its own login
    spy.on_message = lambda _c, _u, message: heard.put(message.payload)
    subscribed = threading.Event()
    spy.on_subscribe = lambda *_: subscribed.set()
    spy.subscribe(CMD, qos=1)
    assert subscribed.wait(3.0)
    try:
        relay.set(True)
        captured = heard.get(timeout=3.0)
        assert wire.decode(captured)["args"] == {"on": True}
        relay.set(False)
        assert not fog.state
        publish(spy, CMD, captured)
        wait_for(lambda: any("repeats seq" in line for line in rig.logs), 3.0, "the refusal")
        time.sleep(SETTLE_S)
        assert not fog.state, "a replayed command switched the relay on"
        # a restarted node (a new boot) refuses what was sealed for the one before
        server.close()
        fog2 = FakeRelay("cougher.fog")
        rig.serve(broker, {"cougher.fog": fog2})
        publish(spy, CMD, captured)
        wait_for(lambda: any("for another run of this node" in line for line in rig.logs), 3.0,
                 "the refusal of a command of another boot")
        time.sleep(SETTLE_S)
        assert fog2.calls == [] and not fog2.state
    finally:
        stop(spy)


def test_the_lab_broker_refuses_anonymous_clients_and_wrong_passwords(broker):
    for options in ({}, {"username": NODE, "password": "wrong"}):
        client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id="anonymous")
        if options:
            client.username_pw_set(options["username"], options["password"])
        answers = queue.Queue()
        client.on_connect = lambda *args, q=answers: q.put(args[3])
        client.connect(broker.host, broker.port)
        client.loop_start()
        try:
            assert answers.get(timeout=5).is_failure, options
        finally:
            stop(client)


def test_one_nodes_login_cannot_command_another_node(broker, rig):
    fog = FakeRelay("cougher.fog")
    rig.serve(broker, {"cougher.fog": fog}, name="other")
    other = rig.link(broker)
    other.attach("other", "cougher.fog", timeout_s=3.0)  # its boot, as an engine knows it
    boot = other.node("other").boot
    node_x = attacker(broker, NODE, "node-x")  # node bench's login, and the lab's key
    topic = wire.node_topic("other", "cmd")
    try:
        publish(node_x, topic, wire.seal(NODE_KEY.encode(), topic, command(boot)))
        wait_for(lambda: "Denied PUBLISH" in broker.log_tail(200), 3.0,
                 "the broker's refusal")
        time.sleep(SETTLE_S)
    finally:
        stop(node_x)
    assert not fog.state and fog.calls == []
    assert not any("ignored" in line for line in rig.logs)  # the broker dropped it: not seen


def test_a_forged_reading_is_not_taken_by_the_engine(broker, rig):
    clock = OffsetClock()
    rig.serve(broker, {"sensors.pm-11": FakeSensor(clock)}, clock=clock)
    sensor = rig.open(rig.profile(broker, ["sensors.pm-11"]), "sensors.pm-11")
    link = sensor.link
    wait_for(lambda: sensor.read(), 3.0, "a reading")
    topic = wire.node_topic(NODE, "pm", "sensors.pm-11")
    forger = attacker(broker, NODE, "forger")
    try:
        seq = link._streams[(NODE, "sensors.pm-11")].last + 1
        fake = {"seq": seq, "boot": link.node(NODE).boot, "node_ns": clock.monotonic_ns(),
                "status": 0, "values": dict.fromkeys(
                    ("pm1_0", "pm2_5", "pm4_0", "pm10", "nc0_5", "nc1_0", "nc2_5", "nc4_0",
                     "nc10", "typical_size"), 999.0)}
        publish(forger, topic, wire.encode(fake))
        wait_for(lambda: link.unauthenticated >= 1, 3.0, "the forged reading dropped")
    finally:
        stop(forger)
    read = [sensor.read() for _ in range(5)]
    assert all(sample is None or sample.pm1_0 != 999.0 for sample in read)


# ---- the key ----------------------------------------------------------------------------------
def test_without_a_key_the_engine_and_the_node_refuse_in_one_line(broker, rig, tmp_path):
    profile = rig.profile(broker, ["cougher.fog"])
    no_key = {k: v for k, v in broker.login(ENGINE_USER).items() if k != wire.KEY_ENV}
    config = wire.BrokerConfig.from_settings(profile.broker, environ=no_key)
    with pytest.raises(DeviceError) as info:
        open_device("cougher.fog", profile.entry("cougher.fog"), DeviceContext(broker=config))
    message = str(info.value)
    assert "\n" not in message and wire.KEY_FILE_ENV in message and "cougher.fog" in message
    with pytest.raises(DeviceError, match=wire.KEY_FILE_ENV):
        NodeLink(config)
    with pytest.raises(DeviceError, match="no node key"):
        rig.serve(broker, {"cougher.fog": FakeRelay("cougher.fog")},
                  environ={k: v for k, v in broker.login(NODE).items() if k != wire.KEY_ENV})
    rig.servers.clear()


def test_a_key_file_others_can_read_is_refused_and_the_key_never_shows(tmp_path):
    key_file = tmp_path / "node.key"
    key_file.write_text(NODE_KEY + "\n")
    key_file.chmod(0o644)
    with pytest.raises(DeviceError, match=r"chmod 600") as info:
        wire.load_key({wire.KEY_FILE_ENV: str(key_file)})
    assert NODE_KEY not in str(info.value)
    key_file.chmod(0o600)
    assert wire.load_key({wire.KEY_FILE_ENV: str(key_file)}) == NODE_KEY.encode()
    with pytest.raises(DeviceError, match="shorter than 32"):
        wire.load_key({wire.KEY_ENV: "short"})
    config = wire.BrokerConfig.from_url("mqtt://127.0.0.1:1883", environ={
        wire.KEY_FILE_ENV: str(key_file), wire.USERNAME_ENV: "u", wire.PASSWORD_ENV: "secret-pw"})
    assert config.key == NODE_KEY.encode()
    assert NODE_KEY not in repr(config) and "secret-pw" not in repr(config)


def test_sequence_window_refuses_repeats_and_takes_a_late_one():
    window = wire.SeqWindow()
    assert [window.fresh(s) for s in (1, 2, 4, 3, 3, 2)] == [True, True, True, True, False,
                                                             False]
    assert window.fresh(100) and not window.fresh(100 - wire.SEQ_WINDOW)
    assert window.fresh(100 - wire.SEQ_WINDOW + 1)


def test_seal_covers_the_topic_and_every_field():
    key = NODE_KEY.encode()
    body = wire.decode(wire.seal(key, CMD, command("b00t")))
    assert wire.verified(key, CMD, body)
    assert not wire.verified(key, wire.node_topic("other", "cmd"), body)  # not for another node
    for field, value in (("seq", 2), ("boot", "other"), ("args", {"on": False})):
        assert not wire.verified(key, CMD, {**body, field: value}), field
    assert not wire.verified(key, CMD, {k: v for k, v in body.items() if k != "mac"})


def test_the_engine_reads_the_key_file_its_profile_names(broker, rig, tmp_path, monkeypatch):
    from aerosafe_daq.protocol import load_profile

    monkeypatch.delenv(wire.KEY_ENV)
    key = tmp_path / "engine" / "secrets" / "node.key"
    key.parent.mkdir(parents=True)
    key.write_text(NODE_KEY + "\n")
    key.chmod(0o600)
    fog = FakeRelay("cougher.fog")
    rig.serve(broker, {"cougher.fog": fog})
    profile = tmp_path / "engine" / "engine.yaml"
    ca = f", ca_certs: '{broker.ca_path}'" if broker.tls else ""
    profile.write_text(f"name: engine\nbroker: {{url: '{broker.url}', key_file: "
                       f"secrets/node.key{ca}}}\ncougher:\n  fog: {{driver: node, node: {NODE}, "
                       "device: cougher.fog, online: 3 s}\n")
    loaded = load_profile(profile)
    no_key = {k: v for k, v in broker.login(ENGINE_USER).items() if k != wire.KEY_ENV}
    config = wire.BrokerConfig.from_settings(loaded.broker, environ=no_key)
    assert config.key == NODE_KEY.encode() and NODE_KEY not in repr(config)
    relay = open_device("cougher.fog", loaded.entry("cougher.fog"), DeviceContext(broker=config))
    rig.devices.append(relay)
    relay.connect()
    relay.set(True)
    assert fog.state  # the answer came: the node ran it
    relay.set(False)
