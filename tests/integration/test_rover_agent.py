"""The ``rover-agent`` driver against ``aerosafe agent`` (sim backend), over real sockets.

The agent runs in a thread on 127.0.0.1 (port 0) with the sim backend on the chamber's
``furnished`` layout, where a box stands on cell [1, 0] and a cabinet on [1, 2]; the rover
starts at [0, 0]. Every agent takes only requests with its token (:data:`TOKEN`); every test
leaves no thread behind.
"""

from __future__ import annotations

import json
import os
import re
import select
import socket
import subprocess
import sys
import threading
import time

import pytest
import typer
from typer.testing import CliRunner

from aerosafe_daq.agent import TOKEN_ENV
from aerosafe_daq.agent.backends import SimBackend
from aerosafe_daq.agent.server import AgentServer, SerialAgentServer
from aerosafe_daq.cli.agent import register
from aerosafe_daq.devices.base import (
    DeviceError,
    DeviceNotConnectedError,
    DeviceTimeoutError,
    Pose,
    Rover,
)
from aerosafe_daq.devices.registry import DeviceContext, open_device
from aerosafe_daq.devices.rover import AgentRover
from aerosafe_daq.protocol import load_testbed
from aerosafe_daq.protocol.profile import AgentRover as AgentRoverSettings
from tests.conftest import PROTOCOLS, REPO

TESTBED_FILE = PROTOCOLS / "testbeds" / "chamber-3x3.yaml"
LAYOUT = "furnished"
FAST_M_PER_S = 10.0
SLOW_M_PER_S = 2.0
START = (0, 0)
TOKEN = "70ce" * 16


@pytest.fixture(scope="module")
def testbed():
    return load_testbed(TESTBED_FILE)


@pytest.fixture(autouse=True)
def no_threads_left():
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 2.0
    while True:
        left = [t.name for t in threading.enumerate() if t not in before and t.is_alive()]
        if not left or time.monotonic() > deadline:
            break
        time.sleep(0.01)
    assert not left, f"threads still running after the test: {left}"


def start_agent(testbed, speed_m_per_s: float = FAST_M_PER_S, port: int = 0) -> AgentServer:
    backend = SimBackend(testbed, speed_m_per_s=speed_m_per_s, start_cell=START, layout=LAYOUT)
    return AgentServer(backend, "127.0.0.1", port, token=TOKEN).start()


def address_of(server: AgentServer) -> str:
    host, port = server.address
    return f"{host}:{port}"


def rover_at(address: str, timeout: str = "5 s", token: str | None = TOKEN) -> AgentRover:
    settings = AgentRoverSettings(driver="rover-agent", address=address, timeout=timeout)
    environ = {TOKEN_ENV: token} if token else {}
    return open_device("purifier.rover", settings, DeviceContext(environ=environ))


@pytest.fixture
def agent(testbed):
    server = start_agent(testbed)
    yield server
    server.close()


@pytest.fixture
def slow_agent(testbed):
    server = start_agent(testbed, SLOW_M_PER_S)
    yield server
    server.close()


@pytest.fixture
def rover(agent):
    with rover_at(address_of(agent)) as device:
        yield device


def wait_until_driving(rover: AgentRover) -> None:
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        pose = rover.pose()
        if pose.moving and (pose.x_m, pose.y_m) != (0.5, 0.5):
            return
        time.sleep(0.005)
    raise AssertionError("the rover never started driving")


def goto_in_thread(rover: AgentRover, cell, heading="N"):
    outcome: dict = {}

    def drive() -> None:
        try:
            outcome["pose"] = rover.goto(cell, heading)
        except DeviceError as exc:
            outcome["error"] = exc

    thread = threading.Thread(target=drive)
    thread.start()
    return thread, outcome


# ---- the protocol through the client --------------------------------------------------------
def test_ping_measures_round_trip_and_describe_names_the_agent(rover, agent):
    assert isinstance(rover, AgentRover) and isinstance(rover, Rover)
    assert 0 < rover.ping() < 0.5
    info = rover.describe()
    assert info.driver == "rover-agent" and info.role == "purifier.rover"
    assert info.detail["address"] == address_of(agent)
    assert info.detail["agent"]["backend"] == "sim"
    assert info.detail["agent"]["detail"]["layout"] == LAYOUT
    assert info.firmware.startswith("aerosafe-daq ")


def test_goto_arrives_at_the_cell_facing_the_heading(rover, testbed):
    x_m, y_m = testbed.cell_center_m((2, 2))
    arrived = rover.goto((2, 2), "W")
    assert arrived == Pose((2, 2), "W", moving=False, x_m=x_m, y_m=y_m)
    assert rover.pose() == arrived


def test_travel_time_is_the_path_around_furniture_over_the_speed(rover, testbed):
    path_m = testbed.path_length_m(START, (2, 0), LAYOUT)
    assert path_m == 4.0  # the box on [1, 0] doubles the straight 2 m
    began = time.monotonic()
    rover.goto((2, 0), "S")
    elapsed_s = time.monotonic() - began
    expected_s = path_m / FAST_M_PER_S
    assert 0.95 * expected_s <= elapsed_s <= expected_s + 0.3


def test_sim_route_has_the_testbed_path_length_between_every_pair(testbed):
    backend = SimBackend(testbed, start_cell=START, layout=LAYOUT)
    cells = testbed.accessible_cells(LAYOUT)
    for start in cells:
        for goal in cells:
            route = backend.route(start, goal)
            steps = len(route) - 1
            assert steps * 1.0 == testbed.path_length_m(start, goal, LAYOUT), (start, goal)
            assert all(c in cells for c in route)


def test_cell_under_furniture_or_off_the_grid_is_refused(rover):
    with pytest.raises(DeviceError) as under:
        rover.goto((1, 0), "N")
    assert under.value.code == "unreachable_cell"
    assert "cardboard-box" in str(under.value) and "purifier.rover" in str(under.value)
    with pytest.raises(DeviceError) as outside:
        rover.goto((3, 0), "N")
    assert outside.value.code == "unreachable_cell" and "outside" in str(outside.value)
    assert not isinstance(outside.value, DeviceTimeoutError)
    assert rover.pose().cell == START


def test_stop_preempts_a_running_goto(slow_agent):
    with rover_at(address_of(slow_agent)) as rover:
        began = time.monotonic()
        thread, outcome = goto_in_thread(rover, (2, 0))  # 4 m at 2 m/s: 2 s
        wait_until_driving(rover)
        rover.stop()
        thread.join(3)
        assert time.monotonic() - began < 1.0
        assert outcome["error"].code == "stopped"
        halted = rover.pose()
        assert not halted.moving and halted.cell != (2, 0)
        time.sleep(0.05)
        assert rover.pose() == halted  # it stays where it stopped


def test_goto_timeout_stops_the_rover_and_raises(slow_agent):
    with rover_at(address_of(slow_agent)) as rover:
        began = time.monotonic()
        with pytest.raises(DeviceTimeoutError) as info:
            rover.goto((2, 0), "N", timeout_s=0.2)
        assert 0.2 <= time.monotonic() - began < 1.0
        assert info.value.code == "timeout" and "stopped at" in str(info.value)
        halted = rover.pose()
        time.sleep(0.05)
        assert rover.pose() == halted and not halted.moving and halted.cell != (2, 0)


def test_second_goto_while_driving_is_busy_and_any_client_can_stop(slow_agent):
    address = address_of(slow_agent)
    with rover_at(address) as first, rover_at(address) as second:
        thread, outcome = goto_in_thread(first, (2, 0))
        wait_until_driving(first)
        with pytest.raises(DeviceError) as busy:
            second.goto((0, 1), "N")
        assert busy.value.code == "busy"
        second.stop()
        thread.join(3)
        assert outcome["error"].code == "stopped"


def test_silent_agent_times_out_the_goto_and_is_sent_stop(monkeypatch):
    monkeypatch.setattr(AgentRover, "GOTO_GRACE_S", 0.2)
    with SilentAgent() as fake, rover_at(fake.address) as rover:
        began = time.monotonic()
        with pytest.raises(DeviceTimeoutError) as info:
            rover.goto((1, 1), "N", timeout_s=0.2)
        assert 0.4 <= time.monotonic() - began < 1.5
        assert fake.commands[-2:] == ["goto", "stop"]
        assert "stopped at [0, 0]" in str(info.value)


# ---- the wire, from a raw socket -------------------------------------------------------------
def test_malformed_lines_get_null_id_errors_and_the_connection_stays(agent):
    with socket.create_connection(agent.address, timeout=2) as sock:
        stream = sock.makefile("rwb")

        def ask(line: bytes) -> dict:
            stream.write(line + b"\n")
            stream.flush()
            return json.loads(stream.readline())

        for junk in (b"not json", b"\xff\xfe", b"[1, 2]", b"x" * 5000,
                     b'{"id": "seven", "cmd": "ping"}'):
            answer = ask(junk)
            assert answer["id"] is None and answer["ok"] is False, junk[:20]
            assert answer["error"]["code"] == "bad_request"
        token = f', "token": "{TOKEN}"}}'.encode()
        assert ask(b'{"id": 9, "cmd": "ping"' + token)["ok"] is True
        assert ask(b'{"id": 10, "cmd": "jump"' + token)["error"]["code"] == "unknown_cmd"
        bad_cell = ask(b'{"id": 11, "cmd": "goto", "cell": [1], "heading": "N"' + token)
        assert (bad_cell["id"], bad_cell["error"]["code"]) == (11, "bad_request")
        assert ask(b'{"id": 12, "cmd": "pose"' + token)["pose"]["cell"] == list(START)


# ---- the token, the connection cap, idle connections -----------------------------------------
def read_answers(sock: socket.socket, timeout_s: float = 3.0) -> tuple[list[dict], bool]:
    """The answers on ``sock`` until the agent closes it or ``timeout_s`` pass; and whether
    it closed it."""
    sock.settimeout(timeout_s)
    data = b""
    try:
        while chunk := sock.recv(4096):
            data += chunk
    except TimeoutError:
        return [json.loads(line) for line in data.splitlines()], False
    return [json.loads(line) for line in data.splitlines()], True


def test_a_wrong_or_missing_token_is_refused_and_nothing_moves(agent):
    address = address_of(agent)
    with pytest.raises(DeviceNotConnectedError) as wrong:
        rover_at(address, token="f" * 64).connect()
    message = str(wrong.value)
    assert "unauthorized" in message and "wrong token" in message
    assert TOKEN_ENV + "_FILE" in message and "f" * 64 not in message
    with pytest.raises(DeviceNotConnectedError, match="no token to send it"):
        rover_at(address, token=None).connect()
    for token in ("", f', "token": "{"0" * 64}"'):
        with socket.create_connection(agent.address, timeout=2) as sock:
            sock.sendall(b'{"id": 1, "cmd": "goto", "cell": [2, 2], "heading": "N"'
                         + token.encode() + b'}\n{"id": 2, "cmd": "stop"}\n')
            answers, closed = read_answers(sock)
        assert closed, "the agent kept a connection that sent no valid token"
        assert [(a["id"], a["error"]["code"]) for a in answers] == [(1, "unauthorized")]
    with rover_at(address) as rover:
        assert rover.pose() == Pose(START, "N", moving=False, x_m=0.5, y_m=0.5)


def test_connections_over_the_cap_are_refused_without_a_thread_each(testbed):
    tried = 60  # the review opened 300 and got 303 threads; cap + 52 show it, faster
    backend = SimBackend(testbed, start_cell=START, layout=LAYOUT)
    with AgentServer(backend, "127.0.0.1", 0, token=TOKEN) as server:
        server.start()
        cap = server.max_connections
        before = threading.active_count()
        socks = [socket.create_connection(server.address, timeout=3) for _ in range(tried)]
        try:
            outcomes = [read_answers(sock, 0.05 if i < cap else 3.0)
                        for i, sock in enumerate(socks)]
            threads = threading.active_count() - before
            refused = [a for a, closed in outcomes if closed]
            assert len(refused) == tried - cap and threads <= cap, (len(refused), threads)
            assert all(a[0]["error"]["code"] == "too_many_clients" for a in refused)
            assert f"at most {cap} connections" in refused[0][0]["error"]["message"]
            with pytest.raises(DeviceNotConnectedError, match="too_many|at most"):
                rover_at(address_of(server)).connect()
        finally:
            for sock in socks:
                sock.close()
        deadline = time.monotonic() + 3.0  # their places come free
        while threading.active_count() > before and time.monotonic() < deadline:
            time.sleep(0.01)
        with rover_at(address_of(server)) as rover:
            assert rover.ping() < 0.5


def test_an_idle_connection_is_closed_but_not_during_its_own_goto(testbed):
    backend = SimBackend(testbed, speed_m_per_s=5.0, start_cell=START, layout=LAYOUT)
    with AgentServer(backend, "127.0.0.1", 0, token=TOKEN, idle_timeout_s=0.3) as server:
        server.start()
        began = time.monotonic()
        with socket.create_connection(server.address, timeout=2) as silent:
            _, closed = read_answers(silent, 3.0)
        assert closed and 0.25 <= time.monotonic() - began < 2.0
        with socket.create_connection(server.address, timeout=2) as driving:
            driving.sendall(b'{"id": 1, "cmd": "goto", "cell": [2, 0], "heading": "S", '
                            b'"token": "' + TOKEN.encode() + b'"}\n')  # 0.8 s of driving
            answers, closed = read_answers(driving, 3.0)
        assert [(a["id"], a["ok"]) for a in answers] == [(1, True)], answers  # not cut short
        assert answers[0]["pose"]["cell"] == [2, 0] and closed  # then idle: closed
        with rover_at(address_of(server)) as rover:
            time.sleep(0.5)  # idle: the agent hangs up; the next request opens it again
            assert rover.pose().cell == (2, 0)


# ---- losing the agent ------------------------------------------------------------------------
def test_dropped_connection_is_reopened_once(testbed):
    first = start_agent(testbed)
    host, port = first.address
    rover = rover_at(f"{host}:{port}")
    rover.connect()
    try:
        first.close()
        second = start_agent(testbed, port=port)
        try:
            assert rover.ping() < 0.5
            assert rover.pose().cell == START
        finally:
            second.close()
    finally:
        rover.close()


def test_agent_gone_raises_not_connected_naming_the_address(testbed):
    server = start_agent(testbed)
    address = address_of(server)
    with rover_at(address) as rover:
        server.close()
        with pytest.raises(DeviceNotConnectedError) as info:
            rover.ping()
        assert address in str(info.value) and isinstance(info.value, ConnectionError)
    with pytest.raises(DeviceNotConnectedError, match=re.escape(address)):
        rover_at(address).connect()


# ---- serial --------------------------------------------------------------------------------
def test_serial_address_speaks_the_same_protocol(agent, testbed):
    pytest.importorskip("serial")
    host, port = agent.address
    with rover_at(f"serial:socket://{host}:{port}") as rover:
        assert rover.ping() < 0.5
        assert rover.goto((0, 1), "E").cell == (0, 1)


def test_agent_serves_a_serial_port(testbed):
    pytest.importorskip("serial")
    master, slave = os.openpty()
    backend = SimBackend(testbed, start_cell=START, layout=LAYOUT)
    try:
        with SerialAgentServer(backend, os.ttyname(slave), token=TOKEN).start():
            os.write(master, b'garbage\n{"id": 1, "cmd": "ping", "token": "'
                     + TOKEN.encode() + b'"}\n')
            answers = [json.loads(line) for line in read_lines(master, 2)]
        assert answers[0]["id"] is None and answers[0]["error"]["code"] == "bad_request"
        assert answers[1]["id"] == 1 and answers[1]["ok"] is True
    finally:
        os.close(master)
        os.close(slave)


# ---- the command -----------------------------------------------------------------------------
def test_aerosafe_agent_command_serves_until_terminated(tmp_path):
    from aerosafe_daq.cli import app

    token_file = tmp_path / "config" / "agent-token"
    args = ["agent", "--listen", "127.0.0.1:0", "--backend", "sim", "--testbed", str(TESTBED_FILE),
            "--token-file", str(token_file)]
    wired = any((c.name or c.callback.__name__) == "agent" for c in app.registered_commands)
    command = ([sys.executable, "-m", "aerosafe_daq", *args] if wired
               else [sys.executable, "-c", FRESH_APP, *args])  # until cli/app.py registers it
    process = subprocess.Popen(command, cwd=REPO, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    try:
        ready, _, _ = select.select([process.stdout], [], [], 20)
        assert ready, "aerosafe agent printed nothing within 20 s"
        said = [process.stdout.readline(), process.stdout.readline()]  # printed together:
        # a new token's file, then where it serves
        assert f"wrote a new token to {token_file}" in said[0], said
        token = token_file.read_text().strip()
        assert len(token) == 64 and token not in "".join(said)  # the token is never printed
        assert token_file.stat().st_mode & 0o777 == 0o600
        found = re.search(r"serving on 127\.0\.0\.1:(\d+)", said[1])
        assert found, said
        with rover_at(f"127.0.0.1:{found.group(1)}", token=token) as rover:
            assert rover.ping() < 1.0
            assert rover.describe().detail["agent"]["detail"]["testbed"] == "chamber-3x3"
        process.terminate()
        rest, _ = process.communicate(timeout=10)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    assert process.returncode == 0, rest
    assert "aerosafe agent: stopped" in rest


def test_agent_command_refuses_a_start_cell_off_the_grid():
    app = typer.Typer()
    app.callback()(lambda: None)
    register(app)
    result = CliRunner().invoke(app, ["agent", "--testbed", str(TESTBED_FILE),
                                      "--start-cell", "5,5", "--listen", "127.0.0.1:0"])
    assert result.exit_code == 2
    assert "outside the 3 x 3 grid" in result.output and "Traceback" not in result.output


FRESH_APP = """
import typer
from aerosafe_daq.cli.agent import register
app = typer.Typer()
app.callback()(lambda: None)
register(app)
app()
"""


# ---- helpers ---------------------------------------------------------------------------------
def read_lines(fd: int, count: int, timeout_s: float = 3.0) -> list[bytes]:
    buffer, deadline = b"", time.monotonic() + timeout_s
    while buffer.count(b"\n") < count and time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], 0.1)
        if ready:
            buffer += os.read(fd, 4096)
    return [line.rstrip(b"\r") for line in buffer.split(b"\n")[:count]]


class SilentAgent:
    """A hung agent: answers ping and stop, never goto; records the commands it got."""

    def __init__(self):
        self._listener = socket.create_server(("127.0.0.1", 0))
        self.address = f"127.0.0.1:{self._listener.getsockname()[1]}"
        self.commands: list[str] = []
        self._thread = threading.Thread(target=self._serve)
        self._thread.start()

    def _serve(self) -> None:
        conn, _ = self._listener.accept()
        with conn, conn.makefile("rwb") as stream:
            for line in stream:
                request = json.loads(line)
                self.commands.append(request["cmd"])
                pose = {"cell": [0, 0], "heading": "N", "moving": False}
                if request["cmd"] != "goto":
                    stream.write(json.dumps({"id": request["id"], "ok": True, "pose": pose,
                                             "agent": {}}).encode() + b"\n")
                    stream.flush()

    def __enter__(self) -> SilentAgent:
        return self

    def __exit__(self, *exc: object) -> None:
        self._thread.join(5)  # ends when the client hangs up
        self._listener.close()
