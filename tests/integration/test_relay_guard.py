"""The relay guard (``aerosafe_daq.devices.guard``): relays off when the engine dies, kill -9
included, measured at the LCUS board emulator (its frames are stamped with the host's
``monotonic_ns`` at arrival, the same clock this test reads when it sends the signal)."""

from __future__ import annotations

import json
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from aerosafe_daq.devices import guard as guard_module
from aerosafe_daq.devices import relay as relay_module
from aerosafe_daq.devices.ac import RelayAc
from aerosafe_daq.devices.base import DeviceNotConnectedError
from aerosafe_daq.devices.guard import GuardedRelay, GuardError
from aerosafe_daq.devices.registry import DeviceContext, context_for, open_device
from aerosafe_daq.devices.relay import LcusRelay
from aerosafe_daq.protocol import load_profile, profile
from aerosafe_daq.sim.emulators.lcus import LcusEmulator
from tests.emulated_lab import REPO, write_protocol

pytest.importorskip("serial", reason="needs the hw extra (pyserial)")

OFF_TARGET_MS, OFF_BROKEN_MS = 100.0, 2000.0
"""The engine's death to the OFF frame at the board: the target, and what only a bug reaches."""
GUARDED = DeviceContext(guard=True)

PARENT = """
import sys, time
from aerosafe_daq.devices.registry import DeviceContext, open_device
from aerosafe_daq.protocol import profile
settings = profile.LcusRelay(driver="relay-lcus", port=sys.argv[1], channel=1)
fog = open_device("cougher.fog", settings, DeviceContext(guard=True))
fog.connect()
fog.set(True)
print(fog.guard_pid, flush=True)
time.sleep(60)
"""
"""A tiny engine: opens the fog relay through a guard, switches it on and waits to be killed."""


def lcus(port: str, channel: int = 1, **extra) -> profile.LcusRelay:
    return profile.LcusRelay(driver="relay-lcus", port=port, channel=channel, **extra)


@pytest.fixture(autouse=True)
def no_leaks():
    """Every test closes its relays: no guard, reader thread or open relay is left."""
    before = set(threading.enumerate())
    yield
    deadline = time.monotonic() + 2.0
    while set(threading.enumerate()) - before and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not set(threading.enumerate()) - before
    assert not relay_module._OPEN
    assert guard_module._Guard._current is None


@pytest.fixture
def board():
    with LcusEmulator(channels=2) as emulator:
        yield emulator


def off_after_ms(board: LcusEmulator, channel: int, since_ns: int) -> float:
    """When ``channel`` went off after ``since_ns`` (ms after it); fails if it did not."""
    assert board.wait_for(lambda: not board.is_on(channel), timeout_s=OFF_BROKEN_MS / 1e3), \
        f"channel {channel} still on {OFF_BROKEN_MS:g} ms after the engine died"
    return (board.states(channel)[-1].monotonic_ns - since_ns) / 1e6


def gone(pid: int, timeout_s: float = 2.0) -> bool:
    """The process exited (a zombie waiting for its new parent counts)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            return True
        if state in ("Z", "X"):
            return True
        time.sleep(0.01)
    return False


def children(pid: int) -> list[int]:
    text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    return [int(p) for p in text.split()]


# -- the guard alone ---------------------------------------------------------------------------
def test_guard_switches_off_when_its_stdin_closes_and_says_so_once(board):
    guard = subprocess.Popen([sys.executable, "-m", "aerosafe_daq.devices.guard",
                              "--parent", str(os.getpid())], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             start_new_session=True, cwd=REPO)
    try:
        assert json.loads(guard.stdout.readline())["ok"]
        for request in ({"id": 1, "cmd": "open", "relay": 1, "role": "cougher.fog",
                         "driver": "relay-lcus", "settings": lcus(board.port).model_dump()},
                        {"id": 2, "cmd": "set", "relay": 1, "on": True}):
            guard.stdin.write(json.dumps(request).encode() + b"\n")
            guard.stdin.flush()
            answer = json.loads(guard.stdout.readline())
            assert answer["ok"] and answer["id"] == request["id"], answer
        assert answer["state"] is True and board.wait_for(lambda: board.is_on(1))
        closed_ns = time.monotonic_ns()
        guard.stdin.close()
        off_ms = off_after_ms(board, 1, closed_ns)
        assert guard.wait(timeout=5) == 0
        lines = guard.stderr.read().decode().splitlines()
    finally:
        if guard.poll() is None:
            guard.kill()
            guard.wait()
        guard.stdout.close()
        guard.stderr.close()
    assert len(lines) == 1 and "switched cougher.fog off" in lines[0], lines
    assert off_ms < OFF_BROKEN_MS


def test_kill_9_of_the_process_that_started_the_guard_switches_its_relay_off(board, timing):
    parent = subprocess.Popen([sys.executable, "-c", PARENT, board.port], cwd=REPO,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        guard_pid = int(parent.stdout.readline() or 0)
        assert guard_pid and board.is_on(1), parent.stderr.read()
        killed_ns = time.monotonic_ns()
        parent.kill()
        off_ms = off_after_ms(board, 1, killed_ns)
        _, err = parent.communicate(timeout=10)  # the guard holds stderr until it exits
    finally:
        if parent.poll() is None:
            parent.kill()
        parent.wait()
    timing("kill -9 of a guard's parent to the relay off at the board", off_ms,
           OFF_TARGET_MS, OFF_BROKEN_MS)
    assert gone(guard_pid)
    assert "is gone with relays open: switched cougher.fog off" in err, err
    assert "Traceback" not in err, err


# -- the engine's side -------------------------------------------------------------------------
def test_guarded_relays_share_one_guard_and_keep_the_driver_rules(board, timing):
    with open_device("cougher.fog", lcus(board.port), GUARDED) as fog, \
            open_device("cougher.compressor", lcus(board.port, 2, max_on="0.3 s"),
                        GUARDED) as valve:
        assert isinstance(fog, GuardedRelay) and fog.guard_pid == valve.guard_pid
        info = fog.describe()
        assert (info.driver, info.product) == ("relay-lcus", "LCUS USB relay board")
        assert info.detail["port"] == board.port and info.detail["max_on_s"] == 30.0
        guarded = _edge_times_ms(fog)
        fog.pulse(0.05)
        valve.set(True)  # the guard's own watchdog switches it off after 0.3 s
        assert board.wait_for(lambda: board.is_on(2))
        assert board.wait_for(lambda: not board.is_on(2), timeout_s=2.0)
        assert valve.state is False and valve.watchdog_trips == 1
        guard_pid = fog.guard_pid
    assert gone(guard_pid), "the guard outlived its last relay"
    assert not board.is_on(1) and not board.is_on(2)
    with LcusRelay("cougher.fog", lcus(board.port), DeviceContext()) as direct:
        in_process = _edge_times_ms(direct)
    overhead = statistics.median(guarded) - statistics.median(in_process)
    timing("relay edge through the guard minus in-process, median", overhead, 1.0, 50.0)


def _edge_times_ms(relay, edges: int = 40) -> list[float]:
    times = []
    for i in range(edges):
        began = time.perf_counter()
        relay.set(i % 2 == 0)
        times.append((time.perf_counter() - began) * 1e3)
    return times


def test_guard_that_cannot_open_the_port_raises_the_drivers_own_error(board):
    missing = lcus("/dev/serial/by-id/usb-nothing-here")
    with pytest.raises(DeviceNotConnectedError) as direct:
        LcusRelay("cougher.fog", missing, DeviceContext()).connect()
    with pytest.raises(DeviceNotConnectedError) as guarded:
        open_device("cougher.fog", missing, GUARDED).connect()
    assert type(guarded.value) is type(direct.value)
    assert str(guarded.value) == str(direct.value)
    assert "\n" not in str(guarded.value)


def test_guard_ignores_sigint_and_switches_off_on_sigterm(board):
    with open_device("cougher.fog", lcus(board.port), GUARDED) as fog:
        fog.set(True)
        os.kill(fog.guard_pid, signal.SIGINT)  # a Ctrl-C is the engine's to act on
        time.sleep(0.2)
        assert fog.state is True and board.is_on(1)
        fog.set(False)
        fog.set(True)
        os.kill(fog.guard_pid, signal.SIGTERM)
        assert board.wait_for(lambda: not board.is_on(1))
        with pytest.raises(GuardError, match="exited with code 0"):
            fog.set(True)


def test_guard_killed_under_a_live_engine_loses_the_relays_and_switches_them_off_here(board):
    with open_device("cougher.fog", lcus(board.port), GUARDED) as fog:
        fog.set(True)
        os.kill(fog.guard_pid, signal.SIGKILL)
        assert board.wait_for(lambda: not board.is_on(1)), "not switched off from the engine"
        with pytest.raises(GuardError, match="killed by SIGKILL: the relays it held are lost"):
            fog.set(True)
        fog.set(False)  # known off: the engine's safety switch-off does not fail
        assert fog.off_after_loss and fog.state is False
    assert not board.is_on(1)


def test_guard_killed_before_it_answers_leaves_the_relay_known_off(board, caplog):
    """The engine's switch-off after a failed switching waits for its own switching off
    from here, instead of reporting a relay it cannot switch off."""
    with open_device("cougher.fog", lcus(board.port), GUARDED) as fog:
        fog.set(True)
        os.kill(fog.guard_pid, signal.SIGSTOP)  # the next command gets no answer
        threading.Timer(0.2, os.kill, (fog.guard_pid, signal.SIGKILL)).start()
        with pytest.raises(GuardError, match="killed by SIGKILL"):
            fog.set(True)
        assert fog.off_after_loss
        deadline = time.monotonic() + 2.0  # the emulator reads the OFF frame in its own thread
        while board.is_on(1) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not board.is_on(1)
    assert "could not switch" not in caplog.text


def test_guard_that_cannot_start_is_one_clear_error(board, monkeypatch):
    monkeypatch.setattr(guard_module, "MODULE", "aerosafe_daq.devices.no_such_guard")
    with pytest.raises(GuardError) as info:
        open_device("cougher.fog", lcus(board.port), GUARDED).connect()
    message = str(info.value)
    assert message.startswith("cougher.fog: the relay guard did not start (it exited with code")
    assert "guard: false" in message and "\n" not in message


def test_guard_false_opens_in_process_and_a_hand_built_context_never_guards(board, lab):
    assert isinstance(open_device("cougher.fog", lcus(board.port, guard=False), GUARDED),
                      LcusRelay)
    assert isinstance(open_device("cougher.fog", lcus(board.port), DeviceContext()), LcusRelay)
    ac = RelayAc("ac", lcus(board.port, 2), GUARDED)
    assert isinstance(ac.relay, GuardedRelay)
    assert not isinstance(RelayAc("ac", lcus(board.port, 2, guard=False), GUARDED).relay,
                          GuardedRelay)
    written = lab.write("devices/guard-off.yaml", f"""
    name: guard-off
    cougher:
      fog: {{driver: relay-lcus, port: {board.port}, guard: false}}
      compressor: {{driver: relay-lcus, port: {board.port}, channel: 2}}
    """)
    loaded = load_profile(written)
    assert loaded.cougher.fog.guard is False and loaded.cougher.compressor.guard is True
    assert "guard" not in loaded.model_dump()["cougher"]["fog"]  # not hashed, not recorded
    assert context_for(loaded, None).guard


# -- a whole run -------------------------------------------------------------------------------
def _profile(folder: Path, port: str) -> Path:
    """Every device sim but the fog and compressor relays, on the LCUS board emulator."""
    path = folder / "guarded.yaml"
    path.write_text(f"""name: guarded
sensors:
  "*": {{driver: sim}}
cougher:
  rover: {{driver: sim, speed: 20 m/s}}
  fog: {{driver: relay-lcus, port: {port}, channel: 1}}
  compressor: {{driver: relay-lcus, port: {port}, channel: 2}}
purifier:
  rover: {{driver: sim, speed: 20 m/s}}
  fan: {{driver: sim, model: core-200s}}
ac: {{driver: sim}}
""")
    return path


def _start_run(tmp_path: Path, board: LcusEmulator, fog: str) -> subprocess.Popen:
    protocol = write_protocol(tmp_path / "fog.yaml", trials=1, baseline="0.5 s", record="1 s",
                              count=1, fog=fog)
    command = [sys.executable, "-m", "aerosafe_daq", "run", str(protocol), "--devices",
               str(_profile(tmp_path, board.port)), "--out", str(tmp_path / "session")]
    return subprocess.Popen(command, cwd=REPO, stdin=subprocess.DEVNULL,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_fog(board: LcusEmulator, run: subprocess.Popen) -> None:
    deadline = time.monotonic() + 60
    while not board.wait_for(lambda: board.is_on(1), timeout_s=0.1):
        assert run.poll() is None, run.communicate()
        assert time.monotonic() < deadline, "no fog relay within 60 s"


def test_kill_9_of_aerosafe_run_during_the_fog_switches_the_relays_off(tmp_path, board,
                                                                       timing):
    run = _start_run(tmp_path, board, fog="20 s")  # a fog phase long enough to kill it in
    try:
        _wait_for_fog(board, run)
        on = [ch for ch in (1, 2) if board.is_on(ch)]
        killed_ns = time.monotonic_ns()
        os.kill(run.pid, signal.SIGKILL)
        latencies = [off_after_ms(board, ch, killed_ns) for ch in on]
        _, err = run.communicate(timeout=10)
    finally:
        if run.poll() is None:
            run.kill()
        run.wait()
    assert run.returncode == -signal.SIGKILL and on == [1]
    timing("kill -9 of aerosafe run to the fog relay off at the board", max(latencies),
           OFF_TARGET_MS, OFF_BROKEN_MS)
    assert err.count("aerosafe relay guard:") == 1, err
    assert "switched cougher.fog, cougher.compressor off" in err and "Traceback" not in err, err
    assert not board.is_on(1) and not board.is_on(2)


@pytest.mark.slow
def test_guard_killed_during_a_run_stops_it_as_a_lost_board(tmp_path, board):
    run = _start_run(tmp_path, board, fog="1.5 s")
    try:
        _wait_for_fog(board, run)
        (guard_pid,) = children(run.pid)
        os.kill(guard_pid, signal.SIGKILL)
        assert board.wait_for(lambda: not board.is_on(1)), "the engine left the fog on"
        out, err = run.communicate(timeout=60)
    finally:
        if run.poll() is None:
            run.kill()
        run.wait()
    assert run.returncode == 1, out + err
    assert "the relay guard" in out + err and "killed by SIGKILL" in out + err
    assert "aerosafe run --resume" in out + err
    assert [ch for ch in (1, 2) if board.is_on(ch)] == []
    assert all(not on for _, on in board.states(2))  # the cough never came
