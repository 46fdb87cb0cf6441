"""A profile's remote devices (``driver: node``) and its broker are checked when it loads:
what a lab writes wrong is a ProtocolError at the line it wrote, and credentials never come
from the file. No broker is needed here."""

from __future__ import annotations

import re

import pytest

from aerosafe_daq.devices.base import DeviceError
from aerosafe_daq.devices.registry import context_for
from aerosafe_daq.errors import ProtocolError
from aerosafe_daq.protocol import load_profile, load_testbed
from aerosafe_daq.remote.wire import BrokerConfig
from tests.conftest import PROTOCOLS, assert_problem, line_of, problems_of

TESTBED = load_testbed(PROTOCOLS / "testbeds" / "chamber-3x3.yaml")
FOG = "  fog: {driver: node, node: bench, device: cougher.fog}"
ENV = {"AEROSAFE_MQTT_USERNAME": "u", "AEROSAFE_MQTT_PASSWORD": "p"}


@pytest.fixture(autouse=True)
def node_key_in_the_environment(monkeypatch):
    """The node key from the environment, as a lab may give it (test_profile_keys.py checks
    a profile that names none, or its key_file)."""
    monkeypatch.setenv("AEROSAFE_NODE_KEY", "6b65" * 16)


def profile(lab, body: str, broker: str | None = "mqtt://127.0.0.1:1883"):
    """Write devices/remote.yaml: a name, ``broker: <broker>`` unless None, then ``body``."""
    head = "name: remote\n" + (f"broker: {broker}\n" if broker is not None else "")
    return lab.write("devices/remote.yaml", head + body.strip("\n") + "\n")


def test_a_node_device_without_a_broker_says_to_add_one(lab):
    path = profile(lab, f"cougher:\n{FOG}\n", broker=None)
    problems = problems_of(load_profile, path, TESTBED)
    assert_problem(problems, path, line_of(path, "fog:"), "add broker: mqtt://HOST:PORT")
    assert len(problems) == 1


def test_a_node_device_of_another_kind_is_refused_naming_both_kinds(lab):
    path = profile(lab, "sensors:\n  pm-11: {driver: node, node: bench, device: cougher.fog}\n")
    problems = problems_of(load_profile, path, TESTBED)
    line = line_of(path, "pm-11")
    assert_problem(problems, path, line, "sensors.pm-11 is a sensor")
    assert_problem(problems, path, line, "'cougher.fog' is a relay")


def test_a_node_device_that_is_no_role_at_all_is_refused(lab):
    path = profile(lab, "cougher:\n  fog: {driver: node, node: bench, device: fog}\n")
    problems = problems_of(load_profile, path, TESTBED)
    assert_problem(problems, path, line_of(path, "fog:"), "is no role of a node")


def test_the_sensors_wildcard_cannot_be_one_node_device(lab):
    path = profile(lab, '''sensors:\n  "*": {driver: node, node: bench, device: sensors.pm-11}\n''')
    problems = problems_of(load_profile, path, TESTBED)
    assert_problem(problems, path, line_of(path, '"*"'), "name each remote sensor")


@pytest.mark.parametrize("key", ["password", "username"])
def test_credentials_in_the_broker_entry_are_refused(lab, key):
    path = profile(lab, f"cougher:\n{FOG}\n",
                   broker=f'{{url: "mqtt://127.0.0.1:1883", {key}: hunter2}}')
    problems = problems_of(load_profile, path, TESTBED)
    assert_problem(problems, path, line_of(path, "broker:"), "credentials never go in a profile")
    assert not any("hunter2" in p.message for p in problems)  # not echoed into logs


@pytest.mark.parametrize("url", ['"http://x"', '"x:1883"', '"mqtt:/x"'])
def test_a_broker_that_is_not_an_mqtt_url_is_refused(lab, url):
    path = profile(lab, f"cougher:\n{FOG}\n", broker=url)
    problems = problems_of(load_profile, path, TESTBED)
    assert_problem(problems, path, line_of(path, "broker:"), "broker")


@pytest.mark.parametrize(("url", "fragment"), [
    ("mqtt://user:secret@127.0.0.1:1883", "credentials never go in the URL"),
    ("mqtt://127.0.0.1:99999", "port is not a number"),
    ("mqtt://127.0.0.1/lab", "no path"),
])
def test_a_broker_url_the_client_cannot_use_is_refused_at_load(lab, url, fragment):
    path = profile(lab, f"cougher:\n{FOG}\n", broker=f'"{url}"')
    problems = problems_of(load_profile, path, TESTBED)
    assert_problem(problems, path, line_of(path, "broker:"), fragment)


def test_a_bare_string_broker_works_and_its_credentials_come_from_the_environment(lab):
    path = profile(lab, f"cougher:\n{FOG}\n", broker="mqtt://broker.lab:1884")
    loaded = load_profile(path, TESTBED)
    assert loaded.broker.url == "mqtt://broker.lab:1884"
    config = BrokerConfig.from_settings(loaded.broker, environ=ENV)
    assert (config.host, config.port, config.tls) == ("broker.lab", 1884, False)
    assert (config.username, config.password) == ("u", "p")
    assert BrokerConfig.from_settings(loaded.broker, environ={}).username is None


def test_the_broker_entry_names_its_own_environment_variables_and_tls(lab, tmp_path):
    ca = tmp_path / "ca.crt"
    path = profile(lab, f"cougher:\n{FOG}\n", broker=(
        f'{{url: "mqtts://broker.lab", username_env: LAB_USER, password_env: LAB_PW, '
        f'ca_certs: "{ca}", keepalive: 5 s}}'))
    config = BrokerConfig.from_settings(load_profile(path, TESTBED).broker,
        environ={"LAB_USER": "node", "LAB_PW": "pw", **ENV})
    assert (config.username, config.password) == ("node", "pw")
    assert (config.tls, config.port, config.ca_certs, config.keepalive_s) == (
        True, 8883, str(ca), 5)


def test_a_profile_with_node_devices_is_not_all_simulated(lab, monkeypatch):
    path = profile(lab, f'sensors:\n  "*": {{driver: sim}}\ncougher:\n{FOG}\n')
    loaded = load_profile(path, TESTBED)
    assert not loaded.all_simulated
    with pytest.raises(DeviceError, match="cougher.fog"):  # no virtual clock for a real lab
        context_for(loaded, TESTBED, real_time=False)
    monkeypatch.setenv("AEROSAFE_MQTT_USERNAME", "u")
    monkeypatch.setenv("AEROSAFE_MQTT_PASSWORD", "p")
    context = context_for(loaded, TESTBED)  # what a node device connects with
    assert BrokerConfig.from_settings(context.broker, context.environ) == \
        BrokerConfig("127.0.0.1", 1883, username="u", password="p")


def test_a_node_device_profile_without_a_testbed_is_still_checked(lab):
    path = profile(lab, f"cougher:\n{FOG}\n", broker=None)
    with pytest.raises(ProtocolError, match="add broker: mqtt://HOST:PORT"):
        load_profile(path)


# ---- BrokerConfig.from_url ------------------------------------------------------------------
@pytest.mark.parametrize(("url", "fragment"), [
    ("mqtt://user@host:1883", "credentials never go in the URL"),
    ("mqtt://user:pw@host:1883", "AEROSAFE_MQTT_USERNAME and AEROSAFE_MQTT_PASSWORD"),
    ("mqtt://host:99999", "the port is not a number from 1 to 65535"),
    ("mqtt://host:http", "the port is not a number from 1 to 65535"),
    ("mqtt://host:0", "the port is not a number from 1 to 65535"),
    ("mqtt://host:1883/lab", "no path after HOST:PORT"),
    ("http://host:1883", "write mqtt://HOST:PORT"),
    ("mqtt://:1883", "write mqtt://HOST:PORT"),
])
def test_from_url_refuses(url, fragment):
    with pytest.raises(DeviceError, match=re.escape(fragment)):
        BrokerConfig.from_url(url, environ={})


@pytest.mark.parametrize(("url", "tls", "port"), [
    ("mqtt://host", False, 1883),
    ("mqtts://host", True, 8883),
    ("mqtts://host:9000", True, 9000),
    ("mqtt://host:1884/", False, 1884),
])
def test_from_url_default_ports(url, tls, port):
    config = BrokerConfig.from_url(url, environ={})
    assert (config.host, config.tls, config.port) == ("host", tls, port)
    assert config.url == f"{'mqtts' if tls else 'mqtt'}://host:{port}"


def test_from_url_a_ca_bundle_means_tls():
    config = BrokerConfig.from_url("mqtt://host", environ={}, ca_certs="/etc/lab-ca.crt")
    assert (config.tls, config.port, config.url) == (True, 8883, "mqtts://host:8883")


def test_from_url_a_password_without_a_user_name_is_refused():
    with pytest.raises(DeviceError, match="AEROSAFE_MQTT_PASSWORD is set but "
                                          "AEROSAFE_MQTT_USERNAME is not"):
        BrokerConfig.from_url("mqtt://host", environ={"AEROSAFE_MQTT_PASSWORD": "p"})
    alone = BrokerConfig.from_url("mqtt://host", environ={"AEROSAFE_MQTT_USERNAME": "u"})
    assert (alone.username, alone.password) == ("u", None)


def test_from_url_reads_the_process_environment_by_default(monkeypatch):
    monkeypatch.setenv("AEROSAFE_MQTT_USERNAME", "envuser")
    monkeypatch.delenv("AEROSAFE_MQTT_PASSWORD", raising=False)
    assert BrokerConfig.from_url("mqtt://host").username == "envuser"
