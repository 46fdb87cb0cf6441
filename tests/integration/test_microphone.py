"""The sounddevice microphone driver through the real PortAudio/ALSA path, on an injected file.

PortAudio reads ALSA's configuration once, when it initialises, and sounddevice initialises it
at import; so the fake device's HOME must be set before PortAudio starts. The captures run in
one child process started with the fake device's environment (:func:`_child_main`), which saves
what it saw for the tests below to check. Re-initialising PortAudio inside pytest with
sounddevice's private ``_terminate()``/``_initialize()`` also works with PortAudio 19.6 (it frees
ALSA's configuration cache on terminate), but it leans on a private API and on that build
detail, and would swap the audio system under anything else in the process: the child does not.

The fake device is not paced in real time, so with the default drift limit its stamps are
re-anchored onto the host clock; the frame-clock scenario raises the limit to see pure
frame-count stamps. The :class:`FrameStamper` rules are checked directly, without PortAudio.
"""

from __future__ import annotations

import ctypes.util
import importlib.util
import json
import os
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path

import numpy as np
import pytest

from aerosafe_daq.clock import RealClock
from aerosafe_daq.devices.base import AudioBlock, DeviceError, DeviceNotConnectedError
from aerosafe_daq.devices.microphone import FrameStamper, SoundDeviceMicrophone
from aerosafe_daq.devices.registry import DeviceContext, open_device
from aerosafe_daq.protocol.profile import SoundDeviceMicrophone as MicSettings
from aerosafe_daq.sim.emulators.alsa_mic import DEVICE, fake_alsa_mic, pattern, write_raw

REPO = Path(__file__).resolve().parents[2]
FRAMES = 32000  # the injected file: 2 s at 16 kHz
SAMPLERATE = 16000
BLOCK_FRAMES = 1600  # block: 0.1 s
CAPTURE_TIMEOUT_S = 10.0
CHILD_TIMEOUT_S = 30.0  # normally about 2 s
LIMIT_NS = 20_000_000  # the driver's default drift limit
CHILD = ("import sys; from tests.integration.test_microphone import _child_main; "
         "_child_main(sys.argv[1])")


# -- the child process: every scenario through PortAudio, once ------------------------------

def _settings(**changes: object) -> MicSettings:
    return MicSettings(**{"driver": "sounddevice", "device": DEVICE, "block": "0.1 s",
                          **changes})


def _native_threads(settle_to: int | None = None) -> int:
    """OS threads of this process; with ``settle_to``, wait up to 1 s for the count to get there
    (a joined thread's OS thread ends a moment after ``join()`` returns)."""
    deadline = time.monotonic() + 1.0
    while True:
        count = len(os.listdir("/proc/self/task"))
        if settle_to is None or count <= settle_to or time.monotonic() > deadline:
            return count
        time.sleep(0.01)


def _record(mic: SoundDeviceMicrophone, out: Path, name: str, *, delay_s: float = 0.0,
            fail_first: bool = False) -> dict:
    """Connect, capture until the whole file came through (or a timeout), stop, close."""
    blocks: list[AudioBlock] = []
    done = threading.Event()

    def on_block(block: AudioBlock) -> None:
        blocks.append(block)
        if block.first_frame + len(block.frames) >= FRAMES or len(blocks) >= 40:
            done.set()
        if fail_first and len(blocks) == 1:
            raise RuntimeError("a consumer bug")
        time.sleep(delay_s)

    mic.connect()
    native_before = _native_threads()
    t0_ns = time.monotonic_ns()
    mic.start(on_block)
    arrived = done.wait(CAPTURE_TIMEOUT_S)
    mic.stop()
    t1_ns = time.monotonic_ns()
    stats, info = mic.stats(), mic.describe().to_dict()
    mic.close()
    mic.close()  # twice is harmless
    in_file = [b for b in blocks if b.first_frame + len(b.frames) <= FRAMES]
    np.savez(out / f"{name}.npz", frames=np.concatenate([b.frames for b in in_file]),
             first_frames=np.array([b.first_frame for b in in_file]))
    return {"arrived": arrived, "t0_ns": t0_ns, "t1_ns": t1_ns, "stats": stats, "info": info,
            "first_frames": [b.first_frame for b in blocks], "adc_ns": [b.adc_ns for b in blocks],
            "lengths": [len(b.frames) for b in blocks], "overflow": [b.overflow for b in blocks],
            "shapes": sorted({tuple(b.frames.shape) for b in blocks}),
            "dtypes": sorted({str(b.frames.dtype) for b in blocks}),
            "threads": [t.name for t in threading.enumerate()],
            "native_threads": [native_before, _native_threads(settle_to=native_before)],
            "stream_left": mic._stream is not None}


def _connect_error(settings: MicSettings) -> dict:
    mic = SoundDeviceMicrophone("microphone", settings, DeviceContext())
    try:
        mic.connect()
    except DeviceError as exc:
        return {"type": type(exc).__name__, "message": str(exc),
                "not_connected": isinstance(exc, DeviceNotConnectedError),
                "connection_error": isinstance(exc, ConnectionError)}
    finally:
        mic.close()
    return {"type": None, "product": mic.describe().product}


def _child_main(out_dir: str) -> None:
    out = Path(out_dir)
    context = DeviceContext(clock=RealClock())
    scenarios = {
        "capture": lambda: _record(
            open_device("microphone", _settings(), context), out, "capture"),
        "capture_48k": lambda: _record(
            open_device("microphone", _settings(samplerate=48000), context), out, "capture_48k"),
        "frame_clock": lambda: _record(SoundDeviceMicrophone(
            "microphone", _settings(), context, drift_limit_s=3600.0), out, "frame_clock"),
        "slow": lambda: _record(SoundDeviceMicrophone(
            "microphone", _settings(), context, queue_s=0.5), out, "slow", delay_s=0.02),
        "raising": lambda: _record(SoundDeviceMicrophone(
            "microphone", _settings(), context), out, "raising", fail_first=True),
        "missing": lambda: _connect_error(_settings(device="no-such-mic")),
        "bad_index": lambda: _connect_error(_settings(device=99)),
        "bad_rate": lambda: _connect_error(_settings(samplerate=768000)),
        "bad_channels": lambda: _connect_error(_settings(channels=200)),
        "default": lambda: _connect_error(_settings(device=None)),
    }
    results = {}
    for name, run in scenarios.items():
        try:
            results[name] = run()
        except Exception:
            results[name] = {"error": traceback.format_exc()}
    (out / "results.json").write_text(json.dumps(results))


# -- the parent: run the child once, check what it saw --------------------------------------

@pytest.fixture(scope="module")
def child(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    if importlib.util.find_spec("sounddevice") is None:
        pytest.skip("sounddevice is not installed: pip install -e '.[hw]'")
    if ctypes.util.find_library("portaudio") is None:
        pytest.skip("PortAudio library not found: apt-get install libportaudio2")
    home, out = tmp_path_factory.mktemp("home"), tmp_path_factory.mktemp("captures")
    with fake_alsa_mic(home, pattern(FRAMES)) as mic:
        proc = subprocess.run([sys.executable, "-c", CHILD, str(out)], cwd=REPO, env=mic.env,
                              capture_output=True, text=True, timeout=CHILD_TIMEOUT_S)
    if proc.returncode != 0:
        pytest.fail(f"capture child failed (rc {proc.returncode}):\n{proc.stderr[-4000:]}")
    return json.loads((out / "results.json").read_text()), out


def _scenario(child: tuple[dict, Path], name: str) -> dict:
    result = child[0][name]
    assert "error" not in result, f"scenario {name} raised:\n{result['error']}"
    return result


def _in_file(child: tuple[dict, Path], name: str) -> tuple[np.ndarray, np.ndarray]:
    saved = np.load(child[1] / f"{name}.npz")
    return saved["frames"], saved["first_frames"]


def _gaps(result: dict) -> list[int]:
    ends = np.add(result["first_frames"], result["lengths"])
    return list(np.subtract(result["first_frames"][1:], ends[:-1]))


def test_capture_delivers_four_channel_int16_blocks_of_block_seconds(child):
    result = _scenario(child, "capture")
    assert result["arrived"], "the file's frames did not all arrive"
    assert result["shapes"] == [[BLOCK_FRAMES, 4]]
    assert result["dtypes"] == ["int16"]


def test_a_48_khz_array_delivers_its_blocks_unchanged_too(child):
    result = _scenario(child, "capture_48k")
    assert result["arrived"] and result["shapes"] == [[4800, 4]]
    assert result["info"]["detail"]["samplerate_hz"] == 48000
    frames, first_frames = _in_file(child, "capture_48k")
    assert list(first_frames) == list(range(0, len(frames), 4800)) and len(frames) >= 4 * 4800
    np.testing.assert_array_equal(frames, pattern(FRAMES)[:len(frames)])


def test_injected_samples_arrive_unchanged_and_in_order(child):
    frames, first_frames = _in_file(child, "capture")
    assert list(first_frames) == list(range(0, FRAMES, BLOCK_FRAMES))
    np.testing.assert_array_equal(frames, pattern(FRAMES))


def test_first_frame_counts_without_gaps_and_any_later_drop_is_flagged_and_counted(child):
    result = _scenario(child, "capture")
    whole_file = FRAMES // BLOCK_FRAMES
    assert result["first_frames"][:whole_file] == list(range(0, FRAMES, BLOCK_FRAMES))
    assert not any(result["overflow"][:whole_file])
    _assert_drops_accounted(result)


def _assert_drops_accounted(result: dict) -> None:
    gaps, stats = _gaps(result), result["stats"]
    assert min(gaps, default=0) >= 0, "blocks came out of order"
    flagged_by_portaudio = stats["overflows"] + stats["underflows"]
    for gap, flagged in zip(gaps, result["overflow"][1:], strict=True):
        assert flagged or gap == 0, f"a gap of {gap} frames with overflow=False"
        assert gap > 0 or not flagged or flagged_by_portaudio, "overflow=True with no cause"
    last_end = result["first_frames"][-1] + result["lengths"][-1]
    lost_after = stats["frames_captured"] - last_end
    assert sum(gaps) + lost_after == stats["dropped_frames"]
    assert stats["dropped_frames"] == stats["dropped_blocks"] * BLOCK_FRAMES
    assert stats["blocks_delivered"] == len(result["first_frames"])


def test_adc_ns_advances_by_frames_over_samplerate_between_reanchors(child):
    result = _scenario(child, "frame_clock")
    adc_ns, first_frames = np.array(result["adc_ns"]), np.array(result["first_frames"])
    expected = adc_ns[0] + (first_frames - first_frames[0]) * 1_000_000_000 // SAMPLERATE
    np.testing.assert_array_equal(adc_ns, expected)
    assert result["stats"]["reanchors"] == 0
    assert result["t0_ns"] <= adc_ns[0] <= result["t1_ns"]


def test_unpaced_device_is_reanchored_onto_the_host_clock(child):
    # The file arrives far faster than 16 kHz: frame-count stamps would run seconds ahead.
    result = _scenario(child, "capture")
    adc_ns = np.array(result["adc_ns"])
    assert result["stats"]["reanchors"] > 0
    assert adc_ns.min() >= result["t0_ns"]
    assert adc_ns.max() <= result["t1_ns"] + LIMIT_NS
    assert np.diff(adc_ns).min() >= -LIMIT_NS


def test_stop_then_close_leaves_no_thread_and_no_stream(child):
    for name in ("capture", "frame_clock", "slow", "raising"):
        result = _scenario(child, name)
        assert result["threads"] == ["MainThread"], name
        before, after = result["native_threads"]
        assert after == before, f"{name}: {after - before} native threads left running"
        assert not result["stream_left"]


def test_slow_callback_does_not_stall_portaudio_and_drops_are_counted_and_flagged(child):
    result = _scenario(child, "slow")
    stats = result["stats"]
    assert stats["dropped_blocks"] > 0
    assert stats["frames_captured"] > 2 * sum(result["lengths"])  # PortAudio went on regardless
    assert any(result["overflow"])
    _assert_drops_accounted(result)
    frames, first_frames = _in_file(child, "slow")
    expected = pattern(FRAMES)
    for i, first in enumerate(first_frames):  # blocks after a gap still hold their own frames
        block = frames[i * BLOCK_FRAMES:(i + 1) * BLOCK_FRAMES]
        np.testing.assert_array_equal(block, expected[first:first + BLOCK_FRAMES])


def test_raising_callback_is_counted_and_capture_goes_on(child):
    result = _scenario(child, "raising")
    assert result["stats"]["callback_errors"] == 1
    assert result["arrived"]
    frames, _ = _in_file(child, "raising")
    np.testing.assert_array_equal(frames, pattern(FRAMES))


def test_describe_names_device_host_api_channels_and_rate(child):
    info = _scenario(child, "capture")["info"]
    assert (info["driver"], info["role"], info["product"]) == ("sounddevice", "microphone",
                                                              DEVICE)
    assert info["detail"]["hostapi"] == "ALSA"
    assert (info["detail"]["channels"], info["detail"]["samplerate_hz"]) == (4, SAMPLERATE)


def test_missing_device_raises_not_connected_listing_the_inputs_found(child):
    error = _scenario(child, "missing")
    assert error["type"] == "DeviceNotConnectedError" and error["connection_error"]
    assert "'no-such-mic'" in error["message"]
    assert f"input devices found: [0] {DEVICE}" in error["message"]
    assert "device:" in error["message"] and "\n" not in error["message"]


def test_device_index_not_there_raises_not_connected(child):
    error = _scenario(child, "bad_index")
    assert error["not_connected"] and "index 99" in error["message"]


def test_unsupported_samplerate_raises_device_error_saying_what_to_set(child):
    error = _scenario(child, "bad_rate")
    assert error["type"] == "DeviceError" and not error["not_connected"]
    assert "768000 Hz" in error["message"] and "Invalid sample rate" in error["message"]
    assert "samplerate:" in error["message"] and "\n" not in error["message"]


def test_too_many_channels_raises_device_error_saying_what_the_device_has(child):
    error = _scenario(child, "bad_channels")
    assert error["type"] == "DeviceError"
    assert "has 128 input channels" in error["message"] and "asks for 200" in error["message"]


def test_no_device_in_profile_uses_portaudios_default_input(child):
    assert _scenario(child, "default") == {"type": None, "product": DEVICE}


# -- without PortAudio ----------------------------------------------------------------------

def test_start_before_connect_raises_not_connected():
    mic = SoundDeviceMicrophone("microphone", _settings(), DeviceContext())
    with pytest.raises(DeviceNotConnectedError, match="connect"):
        mic.start(lambda block: None)


def _run_stamper(stamper: FrameStamper, estimates_ns: np.ndarray,
                 lost: set[int] = frozenset()) -> np.ndarray:
    return np.array([stamper.stamp(k * BLOCK_FRAMES, int(e), k in lost)
                     for k, e in enumerate(estimates_ns)])


def test_stamper_ignores_late_jitter_and_stamps_by_frame_count():
    true_ns = 5_000_000_000 + np.arange(600) * 100_000_000
    jitter = np.random.default_rng(1).uniform(0, 15e6, 600).astype(np.int64)
    jitter[0] = 0
    jitter[300] = 80_000_000  # one callback held up for 80 ms
    stamper = FrameStamper(SAMPLERATE, LIMIT_NS)
    np.testing.assert_array_equal(_run_stamper(stamper, true_ns + jitter), true_ns)
    assert stamper.reanchors == 0


def test_stamper_reanchors_at_once_when_estimates_come_early():
    estimates = 1_000_000_000 + np.arange(20) * 100_000_000
    estimates[10:] -= 30_000_000  # the converter is 30 ms ahead of the count from here on
    stamper = FrameStamper(SAMPLERATE, LIMIT_NS)
    stamps = _run_stamper(stamper, estimates)
    np.testing.assert_array_equal(stamps, estimates)
    assert stamper.reanchors == 1


def test_stamper_follows_lasting_lateness_by_the_smallest_lag():
    estimates = np.arange(30) * 100_000_000
    estimates[10:] += 30_000_000 + np.tile([9_000_000, 0, 4_000_000], 7)[:20]
    stamper = FrameStamper(SAMPLERATE, LIMIT_NS)
    stamps = _run_stamper(stamper, estimates)
    persist_blocks = 5  # LATE_PERSIST_S 0.5 s of 0.1 s blocks
    np.testing.assert_array_equal(stamps[:10 + persist_blocks], np.arange(15) * 100_000_000)
    np.testing.assert_array_equal(stamps[10 + persist_blocks:],
                                  np.arange(15, 30) * 100_000_000 + 30_000_000)
    assert stamper.reanchors == 1


def test_stamper_reanchors_after_a_portaudio_overflow():
    estimates = np.arange(10) * 100_000_000
    estimates[5:] += 5_000_000  # 5 ms of frames lost in the overflow: within the drift limit
    stamper = FrameStamper(SAMPLERATE, LIMIT_NS)
    np.testing.assert_array_equal(_run_stamper(stamper, estimates, lost={5}), estimates)
    assert stamper.reanchors == 1


@pytest.mark.parametrize("ppm", [-100, 100])
def test_stamper_keeps_a_drifting_converter_within_the_limit_for_an_hour(ppm):
    blocks = 36_000
    true_ns = (np.arange(blocks) * 100_000_000 * (1 + ppm * 1e-6)).astype(np.int64)
    jitter = np.random.default_rng(2).uniform(0, 5e6, blocks).astype(np.int64)
    jitter[0] = 0
    stamper = FrameStamper(SAMPLERATE, LIMIT_NS)
    error = _run_stamper(stamper, true_ns + jitter) - true_ns
    assert np.abs(error).max() <= LIMIT_NS + 5_000_000
    assert stamper.reanchors >= 10  # 360 ms of drift in an hour: it had to follow


def test_fake_mic_writes_interleaved_int16_and_removes_its_files(tmp_path):
    samples = pattern(8, 4)
    assert len({tuple(samples[:, c]) for c in range(4)}) == 4
    with fake_alsa_mic(tmp_path, samples) as mic:
        raw = np.frombuffer(mic.raw_path.read_bytes(), dtype="<i2").reshape(8, 4)
        np.testing.assert_array_equal(raw, samples)
        assert f'infile "{mic.raw_path}"' in mic.asoundrc_path.read_text()
        assert mic.env["HOME"] == str(tmp_path.resolve())
        with pytest.raises(FileExistsError), fake_alsa_mic(tmp_path, samples):
            pass
    assert list(tmp_path.iterdir()) == []


def test_write_raw_refuses_samples_that_are_not_int16_frames(tmp_path):
    with pytest.raises(ValueError, match="shape"):
        write_raw(tmp_path / "x.raw", np.zeros(8, dtype=np.int16))
    with pytest.raises(ValueError, match="int16"):
        write_raw(tmp_path / "x.raw", np.full((4, 4), 40000))
