"""The test broker harness works with paho-mqtt: round trip, restart, passwords, TLS."""

from __future__ import annotations

import queue
import threading
from pathlib import Path

import paho.mqtt.client as mqtt
import pytest

from tests.mqtt_broker import Broker, mosquitto_path

WAIT_S = 5.0

pytestmark = pytest.mark.skipif(
    mosquitto_path() is None,
    reason="needs the mosquitto broker: install the Debian package mosquitto (CI does)")


class Client:
    """A paho client on a loop thread, its CONNACKs and messages put on queues."""

    def __init__(self, client_id: str, *, username: str | None = None,
                 password: str | None = None, ca_path: Path | None = None):
        self.connacks: queue.Queue = queue.Queue()
        self.messages: queue.Queue = queue.Queue()
        self.subscribed = threading.Event()
        self.topics: list[str] = []
        self.paho = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=client_id)
        self.paho.reconnect_delay_set(min_delay=0.1, max_delay=0.5)
        if username is not None:
            self.paho.username_pw_set(username, password)
        if ca_path is not None:
            self.paho.tls_set(ca_certs=str(ca_path))
        self.paho.on_connect = self._on_connect
        self.paho.on_subscribe = lambda *_: self.subscribed.set()
        self.paho.on_message = lambda _c, _u, message: self.messages.put(
            (message.topic, message.payload))

    def _on_connect(self, client, _userdata, _flags, reason_code, _properties) -> None:
        if not reason_code.is_failure:  # subscriptions do not outlive a broker restart
            for topic in self.topics:
                client.subscribe(topic, qos=1)
        self.connacks.put(reason_code)

    def connect(self, broker: Broker) -> mqtt.ReasonCode:
        self.paho.connect(broker.host, broker.port, keepalive=5)
        self.paho.loop_start()
        return self.connacks.get(timeout=WAIT_S)

    def subscribe(self, topic: str) -> None:
        self.topics.append(topic)
        self.subscribed.clear()
        self.paho.subscribe(topic, qos=1)
        assert self.subscribed.wait(WAIT_S)

    def close(self) -> None:
        self.paho.disconnect()  # also stops paho retrying a refused connect
        self.paho.loop_stop()


@pytest.fixture
def clients():
    made: list[Client] = []

    def make(client_id: str, **options) -> Client:
        made.append(Client(client_id, **options))
        return made[-1]

    yield make
    for client in made:
        client.close()


def round_trip(sender: Client, receiver: Client, topic: str, payload: bytes) -> None:
    sender.paho.publish(topic, payload, qos=1).wait_for_publish(WAIT_S)
    assert receiver.messages.get(timeout=WAIT_S) == (topic, payload)


def test_publish_subscribe_round_trip(broker, clients):
    assert broker.url == f"mqtt://127.0.0.1:{broker.port}"
    node, host = clients("node"), clients("host")
    assert not node.connect(broker).is_failure
    assert not host.connect(broker).is_failure
    host.subscribe("aerosafe/+/state")
    round_trip(node, host, "aerosafe/relay/state", b'{"on": true}')


@pytest.mark.parametrize("how", ["restart", "kill"])
def test_clients_reconnect_to_the_same_port(broker, clients, how):
    port = broker.port
    node, host = clients("node"), clients("host")
    node.connect(broker)
    host.connect(broker)
    host.subscribe("aerosafe/node")
    host.subscribed.clear()
    if how == "restart":
        broker.restart()
    else:  # the broker disappears, and comes back while its old port is in TIME_WAIT
        broker.kill()
        broker.start()
    assert broker.port == port
    assert not node.connacks.get(timeout=WAIT_S).is_failure
    assert not host.connacks.get(timeout=WAIT_S).is_failure
    assert host.subscribed.wait(WAIT_S)
    round_trip(node, host, "aerosafe/node", b"back")


def test_password_file_refuses_a_wrong_password(tmp_path, clients):
    with Broker(tmp_path / "broker", users={"node": "right", "host": "other"}) as broker:
        refused = clients("intruder", username="node", password="wrong").connect(broker)
        assert refused.is_failure
        # mosquitto 2.0 answers a wrong password with "not authorized" (v3.1.1 CONNACK 5)
        assert refused.getName() in ("Not authorized", "Bad user name or password")
        assert clients("anonymous").connect(broker).is_failure
        assert not clients("node", username="node", password="right").connect(broker).is_failure


def test_tls_listener_with_the_throwaway_ca(tmp_path, clients):
    with Broker(tmp_path / "broker", tls=True) as broker:
        assert broker.url == f"mqtts://127.0.0.1:{broker.port}"
        assert broker.ca_path is not None and broker.ca_path.exists()
        node = clients("node", ca_path=broker.ca_path)
        assert not node.connect(broker).is_failure
        node.subscribe("aerosafe/tls")
        round_trip(node, node, "aerosafe/tls", b"sealed")
