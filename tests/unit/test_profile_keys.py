"""The profile names where the node key and the rover agents' token are (``broker: {key_file:
...}``, a ``rover-agent`` entry's ``token_file``), relative to the profile or ``~/``; a profile
that needs one and names none, with none in the environment either, is refused at its line.
The secrets themselves are never read at load, shown, hashed or recorded."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from aerosafe_daq.agent import TOKEN_ENV, TOKEN_FILE_ENV, load_token
from aerosafe_daq.cli.app import app
from aerosafe_daq.protocol import load_profile, load_protocol, load_testbed
from aerosafe_daq.remote.wire import KEY_ENV, KEY_FILE_ENV, BrokerConfig
from tests.conftest import PROTOCOLS, assert_problem, line_of, problems_of

TESTBED = load_testbed(PROTOCOLS / "testbeds" / "chamber-3x3.yaml")
FOG = "cougher:\n  fog: {driver: node, node: bench, device: cougher.fog}\n"
ROVER = "cougher:\n  rover: {driver: rover-agent, address: 192.168.1.21:7300%s}\n"
KEY = "6b65" * 16
TOKEN = "746f" * 16


@pytest.fixture(autouse=True)
def no_secrets_in_the_environment(monkeypatch):
    for name in (KEY_ENV, KEY_FILE_ENV, TOKEN_ENV, TOKEN_FILE_ENV):
        monkeypatch.delenv(name, raising=False)


def secret(path, text):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text + "\n")
    path.chmod(0o600)
    return path


@pytest.mark.parametrize("broker", ["broker: mqtt://127.0.0.1:1883",
                                    "broker:\n  url: mqtt://127.0.0.1:1883"])
def test_node_devices_without_a_node_key_are_refused_at_the_broker_line(lab, broker):
    path = lab.write("devices/remote.yaml", f"name: remote\n{broker}\n{FOG}")
    problems = problems_of(load_profile, path, TESTBED)
    assert_problem(problems, path, line_of(path, "broker:"), "add key_file:")
    assert len(problems) == 1


@pytest.mark.parametrize("env", [KEY_ENV, KEY_FILE_ENV])
def test_a_node_key_in_the_environment_is_enough(lab, monkeypatch, env):
    monkeypatch.setenv(env, KEY if env == KEY_ENV else "/not/read/at/load")
    path = lab.write("devices/remote.yaml", f"name: remote\nbroker: mqtt://127.0.0.1:1883\n{FOG}")
    assert load_profile(path, TESTBED).broker.key_file is None


def test_a_broker_without_node_devices_needs_no_key(lab):
    path = lab.write("devices/node.yaml", "name: pi\nbroker: mqtt://127.0.0.1:1883\n"
                     "cougher:\n  fog: {driver: sim}\n")
    load_profile(path, TESTBED)


def test_a_key_file_relative_to_the_profile_is_read_from_beside_it(lab, tmp_path, monkeypatch):
    secret(lab.root / "devices" / "keys" / "node.key", KEY)
    path = lab.write("devices/remote.yaml", "name: remote\nbroker: {url: mqtt://127.0.0.1:1883, "
                     f"key_file: keys/node.key}}\n{FOG}")
    monkeypatch.chdir(tmp_path)  # not from the working directory
    loaded = load_profile(path, TESTBED)
    assert loaded.broker.key_file == str((lab.root / "devices" / "keys" / "node.key").resolve())
    assert BrokerConfig.from_settings(loaded.broker, environ={}).key == KEY.encode()


def test_a_key_file_under_home_is_expanded(lab, tmp_path, monkeypatch):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    key = secret(tmp_path / "home" / ".config" / "aerosafe" / "node.key", KEY)
    path = lab.write("devices/remote.yaml", "name: remote\nbroker: {url: mqtt://127.0.0.1:1883, "
                     f"key_file: ~/.config/aerosafe/node.key}}\n{FOG}")
    assert load_profile(path, TESTBED).broker.key_file == str(key.resolve())


def test_a_rover_agent_without_a_token_is_refused_at_its_line(lab):
    path = lab.write("devices/rover.yaml", "name: rover\n" + ROVER % "")
    problems = problems_of(load_profile, path, TESTBED)
    assert_problem(problems, path, line_of(path, "rover:"), "add token_file:")


def test_a_rover_agent_token_from_the_environment_or_beside_the_profile(lab, monkeypatch):
    token = secret(lab.root / "devices" / "agent-token", TOKEN)
    path = lab.write("devices/rover.yaml", "name: rover\n" + ROVER % ", token_file: agent-token")
    entry = load_profile(path, TESTBED).cougher.rover
    assert entry.token_file == str(token.resolve())
    assert load_token({}, entry.token_file) == TOKEN  # what the driver sends
    monkeypatch.setenv(TOKEN_FILE_ENV, str(token))
    bare = lab.write("devices/bare.yaml", "name: rover\n" + ROVER % "")
    assert load_profile(bare, TESTBED).cougher.rover.token_file is None


def test_the_protocol_hash_is_the_same_whether_a_profile_names_its_secrets_or_not(lab):
    secret(lab.root / "devices" / "node.key", KEY)
    plain = lab.short_protocol(baseline="1 s", record="1 s", fog="0.5 s")
    fast = (lab.root / "devices" / "fast.yaml").read_text()
    lab.write("devices/fast.yaml", fast + "broker: {url: mqtt://127.0.0.1:1883}\n")
    before = load_protocol(plain)
    lab.write("devices/fast.yaml", fast + "broker: {url: mqtt://127.0.0.1:1883, "
              "key_file: node.key}\n")
    named = load_protocol(plain)
    assert named.profile.broker.key_file  # set, and still
    assert named.protocol_hash == before.protocol_hash
    assert "key_file" not in json.dumps(named.profile.model_dump(mode="json"))


def test_a_shipped_protocol_hashes_no_secret_fields():
    plan = load_protocol(PROTOCOLS / "quickstart.yaml")
    dumped = json.dumps(plan.profile.model_dump(mode="json"))
    assert "key_file" not in dumped and "token_file" not in dumped
    lab = load_profile(PROTOCOLS / "devices" / "lab.yaml")  # it names its token files
    assert lab.cougher.rover.token_file and "token_file" not in json.dumps(
        lab.model_dump(mode="json"))


def test_the_key_never_shows_in_validate_plan_or_session_json(lab, tmp_path):
    secret(lab.root / "devices" / "node.key", KEY)
    protocol = lab.short_protocol(baseline="1 s", record="1 s", fog="0.5 s")
    fast = (lab.root / "devices" / "fast.yaml").read_text()
    profile = lab.write("devices/fast.yaml", fast + "broker: {url: mqtt://127.0.0.1:1883, "
                        "key_file: node.key}\n")
    runner = CliRunner()
    for args in (["validate", str(protocol), str(profile)], ["plan", str(protocol)],
                 ["plan", str(protocol), "--json"]):
        result = runner.invoke(app, args)
        assert result.exit_code == 0, result.output
        assert KEY not in result.output
    out = tmp_path / "session"
    result = runner.invoke(app, ["run", str(protocol), "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert KEY not in result.output
    session = (out / "session.json").read_text()
    assert KEY not in session and "node.key" not in session
